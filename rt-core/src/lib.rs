//! `rt-core`: the pure, deterministic heart of Muscle Lab.
//!
//! It models the report's one-link arm driven by two antagonistic McKibben muscles (muscle presets,
//! plant models, pneumatics, the I/O chain), runs the report's controllers and experiments tick by tick
//! on injected time, and turns recorded runs into metrics, identified parameters and loop margins.
//! It reads no clock, does no I/O and knows nothing of async runtimes, HTTP, SQL or MCAP.
//!
//! Start at [`runner::simulate`] for a whole run, or [`experiment::Experiment::tick`] for one tick.

pub mod analysis;
pub mod cli;
pub mod client;
pub mod controller;
pub mod error;
pub mod experiment;
pub mod identify;
pub mod metrics;
pub mod muscle;
pub mod plant;
pub mod protocol;
pub mod reference;
pub mod rig;
pub mod runner;
pub mod serve;
pub mod spec;
pub mod units;

pub use error::SpecError;
