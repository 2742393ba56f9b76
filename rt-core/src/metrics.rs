//! Metrics of a recorded run.
use serde::Serialize;

use crate::experiment::Sample;
use crate::spec::ExperimentConfig;

#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Metrics {}

pub fn compute(_config: &ExperimentConfig, _samples: &[Sample]) -> Metrics {
    Metrics {}
}
