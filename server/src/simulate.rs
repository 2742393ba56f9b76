//! Simulated runs in this process: one run, or a batch of them in parallel on every core. Each run is
//! archived like a realtime one (mode `simulate`). Admission is bounded ([`SimQueue`]): a per-run
//! sample budget, a cap on queued runs and samples (429 with `Retry-After` past it; 422 for work
//! larger than a cap by itself, which could never fit), and room on disk for what is accepted.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use rt_core::runner::{self, RunSummary};
use rt_core::spec::{ExperimentConfig, ExperimentSpec, WrittenSpec};
use serde_json::{Value, json};
use tokio::sync::Semaphore;

use crate::archive::{Archive, NewRun, RunClose};
use crate::error::ApiError;
use crate::status::{RunEnd, RunStatus};
use rt_core::experiment::Sample;

/// Validates a description for simulation: the config, ready to run.
pub fn prepare(written: &WrittenSpec) -> Result<(ExperimentSpec, ExperimentConfig), ApiError> {
    let spec = written.parse()?;
    let config = spec.resolve()?;
    Ok((spec, config))
}

/// Records a new simulated run (status `running`) and returns its id.
pub async fn create(
    archive: &Archive,
    spec_json: &Value,
    spec: &ExperimentSpec,
    config: &ExperimentConfig,
    batch_id: Option<i64>,
    launched_by: &str,
) -> Result<i64, ApiError> {
    record(archive, spec_json, spec, config, batch_id, launched_by, RunStatus::Running).await
}

/// Records a new simulated run with `status` (`queued` for a job a worker will take).
pub async fn record(
    archive: &Archive,
    spec_json: &Value,
    spec: &ExperimentSpec,
    config: &ExperimentConfig,
    batch_id: Option<i64>,
    launched_by: &str,
    status: RunStatus,
) -> Result<i64, ApiError> {
    Ok(archive
        .create_run(NewRun {
            rig: None,
            muscle: config.muscle.name(),
            mode: "simulate",
            spec: spec_json,
            controller_kind: spec.controller.as_ref().map(|c| c.kind()),
            reference_kind: spec.reference.kind(),
            rate_hz: config.rate_hz,
            status,
            batch_id,
            launched_by: Some(launched_by),
            queue_item: None,
            core_version: None,
            rig_file_sha256: None,
        })
        .await?)
}

/// Most samples one simulated run may produce (it is held in memory while it runs: ~112 MB).
pub const MAX_SIMULATED_SAMPLES: u64 = 1_000_000;
/// Most samples one realtime run may produce (10 hours at 1 kHz; they stream to the archive).
pub const MAX_REALTIME_SAMPLES: u64 = 36_000_000;
/// Archive bytes per sample (14 f64 columns plus SQLite's overhead), for the disk-space check.
pub const BYTES_PER_SAMPLE: u64 = 120;

/// What the server admits (the command line can change these); see ARCHITECTURE.md's resource limits.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Most simulated runs waiting or running at once.
    pub max_queued_runs: u64,
    /// Most samples the waiting and running simulated runs may add up to.
    pub max_queued_samples: u64,
    /// Disk space always left free on the archive's disk.
    pub disk_reserve_bytes: u64,
    /// Most live WebSocket clients at once.
    pub max_viewers: usize,
    /// Most of them one principal may hold.
    pub max_viewers_each: usize,
    /// Longest a WebSocket client may stay silent (it answers pings) before it is dropped.
    pub socket_idle: std::time::Duration,
}

impl Default for Limits {
    fn default() -> Limits {
        Limits {
            max_queued_runs: 20_000,
            max_queued_samples: 200_000_000,
            disk_reserve_bytes: 256 * 1024 * 1024,
            max_viewers: crate::live::MAX_CLIENTS,
            max_viewers_each: crate::live::MAX_CLIENTS_EACH,
            socket_idle: crate::sockets::IDLE_LIMIT,
        }
    }
}

/// The simulation workers (a permit per core) and what is queued for them.
pub struct SimQueue {
    pub limits: Limits,
    workers: Arc<Semaphore>,
    /// Runs simulated or simulating whose samples are not archived yet, at most two per worker: a
    /// run gives its worker back once simulated, so the next simulates while SQLite, one writer at
    /// a time, takes this one's samples (a writer waiting on its lock sleeps, and held the worker
    /// meanwhile), and memory stays a few runs' samples.
    holding: Arc<Semaphore>,
    worker_count: u64,
    queued_runs: AtomicU64,
    queued_samples: AtomicU64,
}

/// A run's place in the queue, given back when it ends.
pub struct Ticket {
    queue: Arc<SimQueue>,
    samples: u64,
}

impl Drop for Ticket {
    fn drop(&mut self) {
        self.queue.queued_runs.fetch_sub(1, Ordering::AcqRel);
        self.queue.queued_samples.fetch_sub(self.samples, Ordering::AcqRel);
    }
}

impl SimQueue {
    pub fn new(worker_count: usize, limits: Limits) -> Arc<SimQueue> {
        Arc::new(SimQueue {
            limits,
            workers: Arc::new(Semaphore::new(worker_count)),
            holding: Arc::new(Semaphore::new(2 * worker_count)),
            worker_count: worker_count as u64,
            queued_runs: AtomicU64::new(0),
            queued_samples: AtomicU64::new(0),
        })
    }

    /// Admits runs of these configs (all or none): each within the sample budget, the runs together
    /// within the queue's caps — 422 when they exceed a cap by themselves (they could never fit, so
    /// waiting would not help; `field` names what sets their size, for a single run its `duration_s`
    /// when it is the samples), 429 with `Retry-After` when they would fit once the queue drains —
    /// and the archive's disk with room for what the queue will write.
    pub fn admit(
        self: &Arc<Self>,
        archive: &Archive,
        configs: &[&ExperimentConfig],
        field: Option<&str>,
    ) -> Result<Vec<Ticket>, ApiError> {
        self.admit_beside(archive, configs, field, (0, 0))
    }

    /// As [`SimQueue::admit`], with `elsewhere` (runs, samples) already waiting outside this
    /// process: the jobs of a PostgreSQL archive (`crate::jobs::pending`), counted against the caps.
    pub fn admit_beside(
        self: &Arc<Self>,
        archive: &Archive,
        configs: &[&ExperimentConfig],
        field: Option<&str>,
        elsewhere: (u64, u64),
    ) -> Result<Vec<Ticket>, ApiError> {
        for (i, config) in configs.iter().enumerate() {
            check_budget(config, MAX_SIMULATED_SAMPLES)
                .map_err(|e| if configs.len() > 1 { e.in_experiment(i) } else { e })?;
        }
        let runs = configs.len() as u64;
        let samples: u64 = configs.iter().map(|c| c.total_ticks).sum();
        let Limits { max_queued_runs, max_queued_samples, .. } = self.limits;
        if runs > max_queued_runs {
            return Err(ApiError::invalid(
                format!(
                    "these can never fit the simulation queue: {runs} runs of at most {max_queued_runs} it holds \
                     (--max-queued-runs) even when empty; send at most {max_queued_runs} at a time"
                ),
                field.map(str::to_string),
            ));
        }
        if samples > max_queued_samples {
            return Err(ApiError::invalid(
                format!(
                    "these can never fit the simulation queue: {samples} samples of at most {max_queued_samples} \
                     it holds (--max-queued-samples) even when empty; shorten them or send fewer at a time"
                ),
                Some(field.unwrap_or("duration_s").to_string()),
            ));
        }
        let queued_runs = self.queued_runs.fetch_add(runs, Ordering::AcqRel) + runs + elsewhere.0;
        let queued_samples = self.queued_samples.fetch_add(samples, Ordering::AcqRel) + samples + elsewhere.1;
        let tickets: Vec<Ticket> =
            configs.iter().map(|c| Ticket { queue: self.clone(), samples: c.total_ticks }).collect(); // from here, an early return gives the places back
        if queued_runs > max_queued_runs || queued_samples > max_queued_samples {
            // The workers run about two million samples a second each.
            let retry_after_s = (queued_samples / (self.worker_count.max(1) * 2_000_000)).clamp(1, 3600);
            return Err(ApiError::TooBusy {
                detail: format!(
                    "the simulation queue is full ({queued_runs} runs of at most {max_queued_runs}, \
                     {queued_samples} samples of at most {max_queued_samples}, with these); retry later"
                ),
                retry_after_s,
            });
        }
        check_disk(archive, queued_samples, self.limits.disk_reserve_bytes)?;
        Ok(tickets)
    }
}

/// A run's samples within `max` (422 naming duration_s otherwise).
pub fn check_budget(config: &ExperimentConfig, max: u64) -> Result<(), ApiError> {
    if config.total_ticks > max {
        return Err(ApiError::invalid(
            format!(
                "{} s at {} Hz is {} samples; a run may have at most {max}: shorten it or lower rate_hz",
                config.duration_s, config.rate_hz, config.total_ticks
            ),
            Some("duration_s".into()),
        ));
    }
    Ok(())
}

/// Room on the archive's disk for `samples` more samples and the reserve (507 otherwise).
pub fn check_disk(archive: &Archive, samples: u64, reserve_bytes: u64) -> Result<(), ApiError> {
    let needed = samples.saturating_mul(BYTES_PER_SAMPLE).saturating_add(reserve_bytes);
    let free = fs4::available_space(&archive.dir).map_err(|e| anyhow::anyhow!("free space of the data folder: {e}"))?;
    if free < needed {
        return Err(ApiError::InsufficientStorage(format!(
            "the archive's disk has {} MB free; these runs need about {} MB (with {} MB kept free)",
            free / 1_000_000,
            needed / 1_000_000,
            reserve_bytes / 1_000_000
        )));
    }
    Ok(())
}

/// Runs a recorded simulated run on one of the workers, archiving its samples, metrics and status;
/// a run that fails ends `aborted` rather than staying `running`.
pub async fn run_on_worker(
    archive: Archive,
    queue: Arc<SimQueue>,
    ticket: Ticket,
    run_id: i64,
    config: ExperimentConfig,
) {
    let _ticket = ticket;
    let _holding = queue.holding.clone().acquire_owned().await;
    if let Err(e) = execute(&archive, &queue, run_id, config).await {
        tracing::error!("simulated run {run_id} failed: {e:#}");
        let detail = format!("{e:#}");
        let _ = archive
            .finish_run(run_id, RunStatus::Aborted, RunEnd::SimulationFailed, Some(&detail), &json!({}), &json!({}))
            .await;
    }
}

/// Runs a recorded simulated run to its end and archives samples, metrics and status.
async fn execute(archive: &Archive, queue: &SimQueue, run_id: i64, config: ExperimentConfig) -> anyhow::Result<()> {
    let worker = queue.workers.clone().acquire_owned().await?;
    let run = simulate_off_runtime(config).await?;
    drop(worker);
    archive.append_samples(run_id, &run.samples).await?;
    let close = run.close();
    archive.finish_run(run_id, close.status, close.end, close.detail, close.metrics, close.identification).await?;
    Ok(())
}

/// A simulated run's samples and how it ended, ready to archive.
pub struct Simulated {
    pub samples: Vec<Sample>,
    pub status: RunStatus,
    pub end: RunEnd,
    pub metrics: Value,
    pub identification: Value,
}

impl Simulated {
    /// How the run ended, as the archive records it.
    pub fn close(&self) -> RunClose<'_> {
        RunClose {
            status: self.status,
            end: self.end,
            detail: None,
            metrics: &self.metrics,
            identification: &self.identification,
        }
    }
}

/// Simulates `config` to its end on a blocking thread (the physics never runs on the runtime's).
pub async fn simulate_off_runtime(config: ExperimentConfig) -> anyhow::Result<Simulated> {
    let (samples, summary, run_status) = tokio::task::spawn_blocking(move || {
        let run = runner::simulate(&config);
        let summary = RunSummary::new(&config, &run.samples, run.status);
        (run.samples, summary, run.status)
    })
    .await?;
    let (status, end) = match run_status {
        rt_core::experiment::Status::Tripped { trip } => (RunStatus::Tripped, RunEnd::of_trip(trip.reason)),
        _ => (RunStatus::Completed, RunEnd::Completed),
    };
    Ok(Simulated {
        samples,
        status,
        end,
        metrics: serde_json::to_value(&summary.metrics)?,
        identification: serde_json::to_value(&summary.identification)?,
    })
}

/// Sets the number at dotted `path` (e.g. `controller.kp`) in a description.
pub fn set_path(spec: &mut Value, path: &str, value: f64) -> Result<(), ApiError> {
    let mut node = spec;
    let parts: Vec<&str> = path.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(ApiError::invalid(
            format!("grid path {path:?} is not a dotted field path"),
            Some(format!("grid.{path}")),
        ));
    }
    for part in &parts[..parts.len() - 1] {
        node = node
            .as_object_mut()
            .ok_or_else(|| {
                ApiError::invalid(
                    format!("grid path {path:?} does not lead into an object"),
                    Some(format!("grid.{path}")),
                )
            })?
            .entry(part.to_string())
            .or_insert_with(|| json!({}));
    }
    let object = node.as_object_mut().ok_or_else(|| {
        ApiError::invalid(format!("grid path {path:?} does not lead into an object"), Some(format!("grid.{path}")))
    })?;
    object.insert(parts[parts.len() - 1].to_string(), json!(value));
    Ok(())
}

/// The number at dotted `path`, if any.
pub fn get_path(spec: &Value, path: &str) -> Option<f64> {
    path.split('.').try_fold(spec, |node, part| node.get(part)).and_then(Value::as_f64)
}

/// Most runs one batch may hold.
pub const MAX_BATCH_RUNS: usize = 10_000;

/// Expands a batch request into descriptions: an explicit list, or the cartesian product of a grid
/// over numeric fields of a base description. A grid's size is counted before anything is built,
/// so a small body naming a huge grid is refused at once.
pub fn expand(request: &Value) -> Result<Vec<Value>, ApiError> {
    if let Some(list) = request.get("experiments") {
        let list = list
            .as_array()
            .ok_or_else(|| ApiError::invalid("experiments must be an array", Some("experiments".into())))?;
        if list.is_empty() || list.len() > MAX_BATCH_RUNS {
            return Err(ApiError::invalid(
                format!("experiments must hold 1 to {MAX_BATCH_RUNS} descriptions, not {}", list.len()),
                Some("experiments".into()),
            ));
        }
        return Ok(list.clone());
    }
    let (Some(base), Some(grid)) = (request.get("base"), request.get("grid")) else {
        return Err(ApiError::invalid("give {\"experiments\": [...]} or {\"base\": {...}, \"grid\": {...}}", None));
    };
    let grid =
        grid.as_object().ok_or_else(|| ApiError::invalid("grid must be an object of arrays", Some("grid".into())))?;
    if grid.is_empty() {
        return Err(ApiError::invalid("grid must name at least one field", Some("grid".into())));
    }
    let mut axes = Vec::with_capacity(grid.len());
    for (path, values) in grid {
        let field = || Some(format!("grid.{path}"));
        let values = values
            .as_array()
            .filter(|v| !v.is_empty())
            .ok_or_else(|| ApiError::invalid(format!("grid.{path} must be a non-empty array of numbers"), field()))?;
        let numbers = values
            .iter()
            .map(|v| v.as_f64().ok_or_else(|| ApiError::invalid(format!("grid.{path} holds a non-number"), field())))
            .collect::<Result<Vec<f64>, _>>()?;
        axes.push((path, numbers));
    }
    // The product, saturating: 10,000 × 10,000 must not overflow on the way to its refusal.
    let count = axes.iter().fold(1usize, |n, (_, values)| n.saturating_mul(values.len()));
    if count > MAX_BATCH_RUNS {
        let sizes: Vec<String> = axes.iter().map(|(_, v)| v.len().to_string()).collect();
        return Err(ApiError::invalid(
            format!("the grid expands to {} = {count} runs; a batch holds at most {MAX_BATCH_RUNS}", sizes.join(" × ")),
            Some("grid".into()),
        ));
    }
    let mut specs = vec![base.clone()];
    for (path, values) in axes {
        let mut next = Vec::with_capacity(specs.len() * values.len());
        for spec in &specs {
            for &value in &values {
                let mut s = spec.clone();
                set_path(&mut s, path, value)?;
                next.push(s);
            }
        }
        specs = next;
    }
    Ok(specs)
}

/// A batch's descriptions, every one validated: nothing runs if one is bad.
pub struct PreparedBatch {
    /// Each run's description as written, parsed, and resolved.
    pub runs: Vec<(Value, ExperimentSpec, ExperimentConfig)>,
    /// What a refusal of the batch's size names: `grid` or `experiments`.
    pub field: &'static str,
}

impl PreparedBatch {
    /// The runs' configs, for admission.
    pub fn configs(&self) -> Vec<&ExperimentConfig> {
        self.runs.iter().map(|p| &p.2).collect()
    }
}

/// Expands a batch request and validates every description it makes.
pub fn prepare_batch(request: &Value) -> Result<PreparedBatch, ApiError> {
    let specs = expand(request)?;
    let grid = request.get("experiments").is_none();
    let mut runs = Vec::with_capacity(specs.len());
    for (i, spec_json) in specs.iter().enumerate() {
        let (spec, config) = WrittenSpec::try_from(spec_json.clone())
            .map_err(ApiError::from)
            .and_then(|written| prepare(&written))
            .map_err(|e| match e {
                // A grid's path that names no field of a description is the grid's fault: its base with
                // that path set does not parse (the base alone is a description the schema states).
                ApiError::BadRequest { detail, .. } if grid => ApiError::invalid(
                    format!("the base with the grid's values set is not a description: {detail}"),
                    Some("grid".into()),
                ),
                e => e,
            })
            .map_err(|e| e.in_experiment(i))?;
        runs.push((spec_json.clone(), spec, config));
    }
    Ok(PreparedBatch { runs, field: if grid { "grid" } else { "experiments" } })
}

/// Starts a batch in this process: records the batch and its runs, then simulates them on all
/// cores in the background (a PostgreSQL archive's batches are jobs instead: `crate::jobs`).
pub async fn start_batch(
    archive: &Archive,
    request: &Value,
    batch: PreparedBatch,
    queue: &Arc<SimQueue>,
    launched_by: &str,
) -> Result<i64, ApiError> {
    let tickets = queue.admit(archive, &batch.configs(), Some(batch.field))?;
    let batch_id = archive.create_batch(batch.runs.len() as i64, request).await?;
    let mut runs = Vec::with_capacity(batch.runs.len());
    for (spec_json, spec, config) in batch.runs {
        let run_id = create(archive, &spec_json, &spec, &config, Some(batch_id), launched_by).await?;
        runs.push((run_id, config));
    }
    // The batch's status follows its runs (see `archive::BATCH_SELECT`): nothing waits for them.
    for ((run_id, config), ticket) in runs.into_iter().zip(tickets) {
        tokio::spawn(run_on_worker(archive.clone(), queue.clone(), ticket, run_id, config));
    }
    Ok(batch_id)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_grid_expands_to_its_cartesian_product() {
        let request = json!({"base": {"muscle": "rub-125", "controller": {"kind": "pi"}},
                             "grid": {"controller.kp": [1, 2, 3], "controller.ki": [10, 20]}});
        let specs = expand(&request).unwrap();
        assert_eq!(specs.len(), 6);
        let pairs: Vec<(f64, f64)> = specs
            .iter()
            .map(|s| (get_path(s, "controller.kp").unwrap(), get_path(s, "controller.ki").unwrap()))
            .collect();
        assert!(pairs.contains(&(3.0, 10.0)) && pairs.contains(&(1.0, 20.0)));
        assert!(expand(&json!({"base": {}, "grid": {"a": []}})).is_err());
        assert!(expand(&json!({"base": {}, "grid": {"a": ["x"]}})).is_err());
    }

    #[test]
    fn a_huge_grid_is_refused_by_its_count_before_anything_is_built() {
        let axis: Vec<f64> = (0..10_000).map(f64::from).collect();
        let request = json!({"base": {"muscle": "rub-125"}, "grid": {"controller.kp": axis, "controller.ki": axis}});
        let Err(ApiError::Unprocessable { detail, field, .. }) = expand(&request) else { panic!("refused") };
        assert!(detail.contains("10000 × 10000 = 100000000 runs") && detail.contains("at most 10000"), "{detail}");
        assert_eq!(field.as_deref(), Some("grid"));
        let at_cap =
            json!({"base": {}, "grid": {"a": (0..100).collect::<Vec<i32>>(), "b": (0..100).collect::<Vec<i32>>()}});
        assert_eq!(expand(&at_cap).map(|s| s.len()).ok(), Some(10_000));
    }
}
