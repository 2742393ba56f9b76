//! The REST API under `/api/v1`: rigs and their saved parameters, presets, experiments, runs, batches,
//! analysis, comparison.
//! JSON in and out; every error a problem document (see `error`).

pub mod analysis;
pub mod batches;
pub mod experiments;
pub mod rigs;
pub mod runs;
pub mod streams;
