//! Identification.
use serde::Serialize;

use crate::experiment::Sample;
use crate::spec::ExperimentConfig;

#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Identification {}

pub fn from_run(_config: &ExperimentConfig, _samples: &[Sample]) -> Identification {
    Identification {}
}
