//! Runs a whole experiment on the simulated rig as fast as possible, on simulated time, and summarizes
//! it. Deterministic: the same configuration (seed included) gives bit-identical samples.

use serde::Serialize;

use crate::experiment::{Experiment, Sample, Status};
use crate::identify::{self, Identification};
use crate::metrics::{self, Metrics};
use crate::plant::SimRig;
use crate::rig::Rig;
use crate::spec::ExperimentConfig;

/// The recorded run.
#[derive(Debug, Clone)]
pub struct RunOutput {
    pub samples: Vec<Sample>,
    pub status: Status,
}

/// Builds the simulated rig an experiment runs on, placed as the program needs (a free-vibration test
/// starts with the link held at its initial angle).
pub fn rig_for(config: &ExperimentConfig) -> SimRig {
    let mut rig = SimRig::new(config.plant);
    if let Some(theta) = config.program.start_angle_rad() {
        rig.place_link(theta);
    }
    rig
}

/// Runs the experiment to its end (completion or trip) and returns every sample.
pub fn simulate(config: &ExperimentConfig) -> RunOutput {
    let mut samples = Vec::with_capacity(config.total_ticks as usize);
    advise_huge_pages(&mut samples);
    let status = simulate_with(config, |s| samples.push(*s));
    RunOutput { samples, status }
}

/// Asks the kernel to back a large sample buffer with transparent huge pages (where the kernel
/// gives them on request, `madvise` mode): a 1000 s run's 112 MB otherwise costs ~28,000 page
/// faults and their unmapping, nearly as much time as the physics. Small buffers are left alone.
fn advise_huge_pages<T>(buffer: &mut Vec<T>) {
    const HUGE_PAGE: usize = 2 << 20;
    let bytes = buffer.capacity() * std::mem::size_of::<T>();
    if bytes < 8 * HUGE_PAGE {
        return;
    }
    let start = buffer.as_mut_ptr() as usize;
    let (first, end) = (start.next_multiple_of(HUGE_PAGE), (start + bytes) & !(HUGE_PAGE - 1));
    if end > first {
        // SAFETY: the range lies inside the buffer's own allocation, none of it touched yet; the
        // advice changes how it is backed, never its contents. A refusal leaves it as it was.
        unsafe { libc::madvise(first as *mut libc::c_void, end - first, libc::MADV_HUGEPAGE) };
    }
}

/// Runs the experiment, handing each sample to `sink` as it is produced. Returns the final status.
pub fn simulate_with(config: &ExperimentConfig, mut sink: impl FnMut(&Sample)) -> Status {
    let mut rig = rig_for(config);
    let mut experiment = Experiment::new(config);
    let dt = config.dt_s();
    loop {
        let outcome = experiment.tick(&mut rig);
        sink(&outcome.sample);
        if let Some(status) = outcome.ended {
            return status;
        }
        rig.advance(dt);
    }
}

/// The result `rt-core simulate` prints: field names are a contract with users' scripts.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    /// `"completed"`, `"tripped"` or `"stopped"`.
    pub status: &'static str,
    /// The trip reason (`"angle_limit"`, `"pressure_limit"`, `"rig_fault"`), or null.
    pub trip: Option<&'static str>,
    /// Human-readable account of the trip, or null.
    pub trip_message: Option<String>,
    /// Number of samples recorded.
    pub samples: usize,
    pub metrics: Metrics,
    pub identification: Identification,
}

impl RunSummary {
    pub fn new(config: &ExperimentConfig, samples: &[Sample], status: Status) -> RunSummary {
        let (status_name, trip, trip_message) = match status {
            Status::Completed | Status::Running => ("completed", None, None),
            Status::Tripped { trip } => ("tripped", Some(trip.reason.as_str()), Some(trip.to_string())),
            Status::Stopped { .. } => ("stopped", None, None),
        };
        RunSummary {
            status: status_name,
            trip,
            trip_message,
            samples: samples.len(),
            metrics: metrics::compute(config, samples),
            identification: identify::from_run(config, samples),
        }
    }
}
