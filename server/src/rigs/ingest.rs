//! A run's samples on their way into the archive (held, retried, spilled; never dropped), and
//! closing a run with its metrics.

use std::time::Duration;

use rt_core::experiment::Sample;
use rt_core::protocol::ClientMessage;
use rt_core::spec::ExperimentConfig;
use serde_json::json;

use super::{ActiveRun, LiveItem, RigHandle, with_run};
use crate::archive::Archive;
use crate::spill::{CloseRecord, EndEvent};
use crate::status::{RunEnd, RunStatus};

/// How long the archive may refuse a run's samples (held and retried meanwhile) before the run is
/// stopped and its samples spilled to a file.
const ARCHIVE_GRACE: Duration = Duration::from_secs(2);

/// The running run's samples on their way to the archive. None is ever dropped: when the archive
/// refuses them they are held and retried; after [`ARCHIVE_GRACE`] of refusals the run is stopped
/// (safe state), the held samples and every later one of the run go to a CSV file in the data
/// folder's `spill/`, and the run's events say so.
#[derive(Default)]
pub(super) struct Ingest {
    pub(super) samples: Vec<Sample>,
    /// Since when the archive has refused them.
    failing_since: Option<std::time::Instant>,
}

impl Ingest {
    /// Archives the held samples (retrying later if the archive refuses them).
    pub(super) async fn flush(&mut self, rig: &RigHandle, archive: &Archive) {
        self.flush_or_spill(rig, archive, false).await;
    }

    /// As `flush`, for the last time for this run: what the archive refuses is spilled at once.
    pub(super) async fn flush_last(&mut self, rig: &RigHandle, archive: &Archive) {
        self.flush_or_spill(rig, archive, true).await;
    }

    async fn flush_or_spill(&mut self, rig: &RigHandle, archive: &Archive, last: bool) {
        if self.samples.is_empty() {
            return;
        }
        let active =
            rig.state.lock().await.active.as_ref().map(|a| (a.run_id, a.archive_failed.is_some(), a.spill.clone()));
        let Some((run_id, spilling, spill)) = active else {
            self.samples.clear(); // samples of no archived run (the rig at rest)
            return;
        };
        if spilling {
            if let Err(e) = spill.lock().expect("not poisoned").append(&self.samples) {
                tracing::error!("rig {}: spilling run {run_id}'s samples failed: {e}", rig.name);
            }
            self.samples.clear();
            return;
        }
        let Err(e) = archive.append_samples(run_id, &self.samples).await else {
            self.samples.clear();
            self.failing_since = None;
            return;
        };
        let since = *self.failing_since.get_or_insert_with(|| {
            tracing::error!("rig {}: the archive refuses run {run_id}'s samples ({e}); holding them", rig.name);
            std::time::Instant::now()
        });
        if since.elapsed() < ARCHIVE_GRACE && !last {
            return;
        }
        let spilled = self.samples.len();
        let (path, written) = {
            let mut spill = spill.lock().expect("not poisoned");
            let written = spill.append(&self.samples);
            (spill.samples_path().to_path_buf(), written)
        };
        self.samples.clear();
        self.failing_since = None;
        let event = json!({"kind": "archive_failed", "error": e.to_string(), "spill_file": path,
                           "spilled_samples": spilled, "spill_written": written.is_ok()});
        // Recorded with the run's close, which has room kept for it whatever the disk.
        if let Some(active) = rig.state.lock().await.active.as_mut().filter(|a| a.run_id == run_id) {
            active.archive_failed =
                Some(EndEvent { at: crate::archive::now(), kind: "archive_failed".into(), body: event.clone() });
        }
        let _ = rig.send(ClientMessage::Stop);
        tracing::error!("rig {}: run {run_id} stopped: the archive refused its samples; {event}", rig.name);
        let _ = rig.live.send(LiveItem::Event(with_run(event, Some(run_id))));
    }

    pub(super) fn failing(&self) -> bool {
        self.failing_since.is_some()
    }
}

/// How a run ended, for [`end_run`].
pub(super) struct Ending<'a> {
    pub status: RunStatus,
    pub end: RunEnd,
    /// The core's account of the run's loop (`overruns`, `worst_lateness_us`), kept with its
    /// metrics so a run that suffered late ticks says so.
    pub timing: Option<serde_json::Value>,
    pub detail: Option<&'a str>,
    /// The event that tells the end, recorded with the close.
    pub event: Option<EndEvent>,
}

/// How often a close the archive refused is tried again.
const CLOSE_RETRY: Duration = Duration::from_secs(2);

/// Closes a run: metrics from the archived samples in one streaming pass, then the final status.
/// A close the archive refuses (a full disk) waits in the run's close record (room kept at launch)
/// while the archive's reserve is given back and the close retried, here every [`CLOSE_RETRY`]
/// and at the next start from the record.
pub(super) async fn end_run(rig: &RigHandle, archive: &Archive, active: &ActiveRun, ending: Ending<'_>) {
    let Ending { status, end, timing, detail, event } = ending;
    let (metrics, identification, model_error) = match run_analysis(archive, active.run_id, &active.config).await {
        Ok(RunAnalysis { metrics, identification, identify_skipped, model_error_rms_deg }) => {
            if let Some(samples) = identify_skipped {
                tracing::warn!(
                    "rig {}: run {} has {samples} samples, more than {IDENTIFY_MAX_S} s worth: identification skipped",
                    rig.name,
                    active.run_id
                );
            }
            (metrics, identification, model_error_rms_deg)
        }
        Err(e) => {
            tracing::error!("rig {}: reading run {}'s samples for its metrics failed: {e}", rig.name, active.run_id);
            Default::default()
        }
    };
    let mut metrics = serde_json::to_value(metrics).unwrap_or_default();
    if let (Some(error), Some(m)) = (model_error, metrics.as_object_mut()) {
        m.insert("model_error_rms_deg".into(), json!(error));
    }
    if let (Some(serde_json::Value::Object(timing)), Some(m)) = (timing, metrics.as_object_mut()) {
        m.extend(timing.into_iter().filter(|(_, v)| !v.is_null()));
    }
    let identification = serde_json::to_value(identification).unwrap_or_default();
    let record = CloseRecord {
        run_id: active.run_id,
        status,
        end_reason: end,
        end_detail: detail.map(str::to_string),
        ended_at: crate::archive::now(),
        metrics,
        identification,
        events: active.archive_failed.iter().cloned().chain(event).collect(),
    };
    let refused = match archive.close_from_record(&record).await {
        Ok(_) => None,
        Err(e) => {
            tracing::error!(
                "rig {}: closing run {} failed ({e}); its close waits in the spill folder",
                rig.name,
                record.run_id
            );
            if let Err(e) = active.spill.lock().expect("not poisoned").write_close(&record) {
                tracing::error!("rig {}: writing run {}'s close record failed: {e}", rig.name, record.run_id);
            }
            if archive.spill().release_archive_reserve() {
                tracing::warn!(
                    "rig {}: the archive's reserve is given back to its disk for run {}'s close",
                    rig.name,
                    record.run_id
                );
            }
            archive.close_from_record(&record).await.err()
        }
    };
    log_end(&rig.name, &record, refused.is_none());
    if refused.is_none() {
        active.spill.lock().expect("not poisoned").finish();
        if let Err(e) = archive.make_durable().await {
            let run = active.run_id;
            crate::coalesce::error("archive checkpoint", || format!("after closing run {run}: {e}"));
        }
        return;
    }
    // The archive's disk is full to the last byte: keep trying (the record keeps it meanwhile).
    let (name, archive, spill) = (rig.name.clone(), archive.clone(), active.spill.clone());
    tokio::spawn(async move {
        loop {
            tokio::time::sleep(CLOSE_RETRY).await;
            match archive.close_from_record(&record).await {
                Ok(_) => {
                    tracing::warn!("rig {name}: run {} is closed at last", record.run_id);
                    spill.lock().expect("not poisoned").finish();
                    return;
                }
                Err(e) => crate::coalesce::error("run close", || format!("rig {name}: run {}: {e}", record.run_id)),
            }
        }
    });
}

/// One line for a run's end, once its close is archived (or waits in the spill folder): a safety
/// stop (a trip, the watchdog, an E-STOP) or a fault at WARN, a run that completed or was stopped
/// at INFO.
fn log_end(rig: &str, record: &CloseRecord, archived: bool) {
    let (status, end_reason) = (crate::status::name(record.status), crate::status::name(record.end_reason));
    let (status, end_reason) = (status.as_str(), end_reason.as_str());
    let detail = record.end_detail.as_deref().map(crate::logging::why);
    let (run_id, detail) = (record.run_id, detail.as_deref());
    if matches!(record.status, RunStatus::Completed | RunStatus::Stopped) {
        tracing::info!(rig, run_id, status, end_reason, detail, archived, "run ended");
    } else {
        tracing::warn!(rig, run_id, status, end_reason, detail, archived, "run ended");
    }
}

/// Identification reads a whole record; only free-vibration and static runs of at most this many
/// seconds are gathered for it (both are short by nature: seconds, or steps × hold).
pub const IDENTIFY_MAX_S: f64 = 600.0;

/// What the end of a run computes from its archived samples.
#[derive(Debug, Default)]
pub struct RunAnalysis {
    pub metrics: rt_core::metrics::Metrics,
    pub identification: rt_core::identify::Identification,
    /// The run's sample count when it was too long to identify.
    pub identify_skipped: Option<u64>,
    /// RMS of measured minus predicted θ, degrees, over the launch's pre-flight trace (its points are
    /// ticks of the dry run): how far the rig departs from its model.
    pub model_error_rms_deg: Option<f64>,
}

/// A run's metrics from one pass over its archived chunks (memory: one chunk and the accumulator,
/// whatever the run's length) and, for free-vibration and static runs of at most
/// [`IDENTIFY_MAX_S`], its identification from the samples gathered on the way.
pub async fn run_analysis(archive: &Archive, run_id: i64, config: &ExperimentConfig) -> sqlx::Result<RunAnalysis> {
    use rt_core::spec::Program;
    let recorded = archive.run(run_id).await?.map_or(0, |r| r.sample_count.max(0) as u64);
    let mut metrics = rt_core::metrics::MetricsAccumulator::with_len(config, recorded);
    let identifies = matches!(config.program, Program::FreeVibration { .. } | Program::Static { .. });
    let identify_cap = (IDENTIFY_MAX_S * config.rate_hz).floor() as u64;
    let mut identify_skipped = (identifies && recorded > identify_cap).then_some(recorded);
    let mut gathered: Option<Vec<Sample>> =
        (identifies && identify_skipped.is_none()).then(|| Vec::with_capacity(recorded as usize));
    let predicted = predicted_theta_by_tick(archive, run_id, config.rate_hz).await?;
    let (mut error_squares, mut error_points) = (0.0, 0usize);
    let everything = crate::download::Span { from_s: f64::NEG_INFINITY, to_s: f64::INFINITY };
    let mut cursor = crate::download::SpanCursor::new(archive, run_id, config.rate_hz, everything).await?;
    while let Some(chunk) = cursor.next().await? {
        chunk.iter().for_each(|s| metrics.push(s));
        for s in &chunk {
            if let Some(theta_deg) = predicted.get(&s.seq) {
                error_squares += (rt_core::units::rad_to_deg(s.theta_rad) - theta_deg).powi(2);
                error_points += 1;
            }
        }
        if let Some(samples) = &mut gathered {
            if samples.len() + chunk.len() > identify_cap as usize {
                gathered = None;
                identify_skipped = Some(recorded.max(identify_cap + 1));
            } else {
                samples.extend_from_slice(&chunk);
            }
        }
    }
    let metrics = metrics.finish();
    let identification = match gathered {
        Some(samples) => {
            let config = config.clone();
            tokio::task::spawn_blocking(move || rt_core::identify::from_run(&config, &samples))
                .await
                .unwrap_or_default()
        }
        None => rt_core::identify::Identification::default(),
    };
    let model_error_rms_deg = (error_points > 0).then(|| (error_squares / error_points as f64).sqrt());
    Ok(RunAnalysis { metrics, identification, identify_skipped, model_error_rms_deg })
}

/// The launch's predicted θ (degrees) by tick, from its `preflight` event's trace (≤ 500 points).
async fn predicted_theta_by_tick(
    archive: &Archive,
    run_id: i64,
    rate_hz: f64,
) -> sqlx::Result<std::collections::HashMap<u64, f64>> {
    let events = archive.events(run_id).await?;
    let launch = events.iter().find(|e| e["kind"] == "preflight" && e["body"]["for"] == "launch");
    let Some(trace) = launch.map(|e| &e["body"]["trace"]) else { return Ok(Default::default()) };
    let (Some(t), Some(theta)) = (trace["t_s"].as_array(), trace["theta_deg"].as_array()) else {
        return Ok(Default::default());
    };
    Ok(t.iter()
        .zip(theta)
        .filter_map(|(t, theta)| Some(((t.as_f64()? * rate_hz).round() as u64, theta.as_f64()?)))
        .collect())
}
