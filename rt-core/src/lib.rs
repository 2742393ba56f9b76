//! `rt-core`: the pure, deterministic heart of Muscle Lab.
//!
//! It models the report's one-link arm driven by two antagonistic McKibben muscles (muscle presets,
//! plant models, pneumatics, the I/O chain), runs the report's controllers and experiments tick by tick
//! on injected time, and turns recorded runs into metrics, identified parameters and loop margins.
//! Its pure modules read no clock and do no I/O; `serve` (the real-time process), `client` (its
//! protocol client) and `cli` are the I/O edge. None of it knows async runtimes, HTTP, SQL or MCAP.
//!
//! Start at [`runner::simulate`] for a whole run, or [`experiment::Experiment::tick`] for one tick.

pub mod analysis;
pub mod build_info;
pub mod cli;
pub mod client;
pub mod controller;
pub mod daq;
pub mod error;
pub mod experiment;
pub mod identify;
pub mod link;
pub mod metrics;
pub mod muscle;
pub mod plant;
pub mod predict;
pub mod protocol;
pub mod reference;
pub mod rig;
pub mod rigfile;
pub mod runner;
pub mod serve;
pub mod spec;
pub mod units;

pub use error::{RigFileError, SpecError};
