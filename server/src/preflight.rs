//! The pre-flight check the server enforces: the linear loop's margins and a dry run of the exact
//! experiment on the rig's model (`rt_core::predict`), combined into one verdict (`ok`, `caution`,
//! `unsafe`). `POST /analysis` answers it; a realtime launch or a live gain change (dry-run from the run's time now) whose verdict is
//! `unsafe` is refused with a 422 carrying the verdict unless the request acknowledges every reason
//! that makes it unsafe (`"acknowledge": ["sustained_oscillation"]`). A `caution` verdict is
//! accepted; every verdict and acknowledgement is recorded in the run's events.
//!
//! The rig's model is its preset with the parameters saved as the rig's own (identified Kd, c, Kc)
//! when there are any, and the valve lag the request assumes (`"model": {"pressure_lag_s": ...}`,
//! else the preset's assumption).

use std::sync::Arc;
use std::time::Duration;

use rt_core::analysis::LoopAnalysis;
use rt_core::predict::{GainChange, Level, Prediction, Reason};
use rt_core::spec::{ExperimentConfig, ExperimentSpec, IdentifiedParameters, PlantSpec, WrittenSpec};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use tokio::sync::Semaphore;

use crate::archive::Archive;
use crate::error::ApiError;

/// What a pre-flight check found.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Preflight {
    #[serde(flatten)]
    pub analysis: LoopAnalysis,
    pub prediction: Prediction,
    /// `ok`, `caution` or `unsafe` (thresholds in `rt_core::predict`).
    pub verdict: Level,
    /// Why, by stable names a request may acknowledge.
    pub reasons: Vec<Reason>,
}

impl Preflight {
    /// Checks a configuration: the loop analysis and the dry run, on the calling thread (CPU work
    /// linear in the run's ticks; the server goes through [`DryRuns::check`]).
    pub fn compute(config: &ExperimentConfig) -> Preflight {
        Preflight::judge(config, rt_core::predict::predict(config))
    }

    /// Checks a live change of a running run to `config`'s gains: the loop analysis of the new
    /// gains, and the dry run from the run's time now (`change`).
    pub fn compute_change(config: &ExperimentConfig, change: &GainChange) -> Preflight {
        Preflight::judge(config, rt_core::predict::predict_change(config, change))
    }

    fn judge(config: &ExperimentConfig, prediction: Prediction) -> Preflight {
        let analysis = rt_core::analysis::analyze(config);
        let verdict = rt_core::predict::verdict(&analysis, &prediction);
        Preflight { analysis, prediction, verdict: verdict.verdict, reasons: verdict.reasons }
    }

    /// The reasons that make it unsafe and were not acknowledged.
    pub fn unacknowledged(&self, acknowledged: &[Reason]) -> Vec<Reason> {
        self.reasons.iter().copied().filter(|r| r.level() == Level::Unsafe && !acknowledged.contains(r)).collect()
    }

    /// Refuses (422 with the verdict) unless every reason that makes it unsafe is acknowledged.
    pub fn enforce(&self, what: &str, acknowledged: &[Reason]) -> Result<(), ApiError> {
        let missing = self.unacknowledged(acknowledged);
        if missing.is_empty() {
            return Ok(());
        }
        let names: Vec<&str> = missing.iter().map(|r| r.as_str()).collect();
        Err(ApiError::Unsafe {
            detail: format!(
                "{what} refused: the pre-flight check says unsafe ({}); to go ahead anyway, send \"acknowledge\": {:?}",
                names.join(", "),
                names
            ),
            preflight: Box::new(self.summary()),
        })
    }

    /// The verdict, reasons and what the dry run does, without its trace (for problems and lists).
    pub fn summary(&self) -> Value {
        let mut prediction = serde_json::to_value(&self.prediction).unwrap_or_default();
        if let Some(p) = prediction.as_object_mut() {
            p.remove("trace");
        }
        json!({"verdict": self.verdict, "reasons": self.reasons, "prediction": prediction,
               "gain_margin_db": self.analysis.gain_margin_db, "phase_margin_deg": self.analysis.phase_margin_deg})
    }

    /// The run event that records this check and what was acknowledged (with the predicted trace,
    /// so the run page can show measured against predicted).
    pub fn event(&self, what: &str, acknowledged: &[Reason]) -> Value {
        let mut event = self.summary();
        event["kind"] = json!("preflight");
        event["for"] = json!(what);
        event["acknowledged"] = json!(acknowledged);
        event["trace"] = serde_json::to_value(&self.prediction.trace).unwrap_or_default();
        event
    }
}

/// Most ticks the dry run of one `POST /analysis` may simulate: the per-run sample budget of a
/// simulated run (`simulate::MAX_SIMULATED_SAMPLES`), so a check costs at most what a simulated run
/// may (about a tenth of a second of one core). A realtime launch and a live gain change check their
/// whole run (at most `simulate::MAX_REALTIME_SAMPLES`), through the same [`DryRuns`].
pub const MAX_ANALYSIS_TICKS: u64 = crate::simulate::MAX_SIMULATED_SAMPLES;

/// How long `POST /analysis` (anyone signed in, a viewer too) waits for a dry-run place before its
/// 429: short, so a flood of checks is refused rather than queued, and whoever waits behind it
/// (a launch, a gain change) waits at most this long for those ahead of it.
pub const ANALYSIS_PATIENCE: Duration = Duration::from_secs(2);

/// How long a realtime launch or a live gain change (an operator's, holding the rig's lease) waits
/// for a dry-run place before its 429.
pub const ACTING_PATIENCE: Duration = Duration::from_secs(30);

/// The server's pre-flight dry runs: at most `limit` at once, server-wide (half the cores, at least
/// one), so checks never take the cores a realtime run's supervision and the archive need. A caller
/// waits for a place in arrival order for at most its patience ([`ANALYSIS_PATIENCE`],
/// [`ACTING_PATIENCE`]), then is refused with a 429 (`Retry-After: 1`) problem document. A place is
/// held until the dry run ends, even when its client has gone (the CPU work cannot be stopped).
pub struct DryRuns {
    places: Arc<Semaphore>,
    limit: usize,
}

impl DryRuns {
    /// Places for a machine with `cores` cores: half of them, at least one.
    pub fn for_cores(cores: usize) -> DryRuns {
        let limit = (cores / 2).max(1);
        DryRuns { places: Arc::new(Semaphore::new(limit)), limit }
    }

    /// How many dry runs may go at once.
    pub fn limit(&self) -> usize {
        self.limit
    }

    /// The pre-flight check of `config` on a blocking thread, once a place is free (429 if none
    /// frees within `patience`).
    pub async fn check(&self, config: ExperimentConfig, patience: Duration) -> Result<Preflight, ApiError> {
        self.check_from(config, None, patience).await
    }

    /// [`DryRuns::check`] of a live change to `config`'s gains (see [`Preflight::compute_change`]).
    pub async fn check_change(
        &self,
        config: ExperimentConfig,
        change: GainChange,
        patience: Duration,
    ) -> Result<Preflight, ApiError> {
        self.check_from(config, Some(change), patience).await
    }

    async fn check_from(
        &self,
        config: ExperimentConfig,
        change: Option<GainChange>,
        patience: Duration,
    ) -> Result<Preflight, ApiError> {
        let place = match tokio::time::timeout(patience, self.places.clone().acquire_owned()).await {
            Ok(Ok(place)) => place,
            Ok(Err(closed)) => return Err(ApiError::Internal(anyhow::anyhow!("the dry-run places: {closed}"))),
            Err(_) => {
                return Err(ApiError::TooBusy {
                    detail: format!(
                        "the server's pre-flight dry runs are busy (at most {} at once; none was free within {} s); \
                         retry shortly",
                        self.limit,
                        patience.as_secs()
                    ),
                    retry_after_s: 1,
                });
            }
        };
        let checked = tokio::task::spawn_blocking(move || {
            let _place = place;
            match change {
                Some(change) => Preflight::compute_change(&config, &change),
                None => Preflight::compute(&config),
            }
        });
        Ok(checked.await.map_err(anyhow::Error::from)?)
    }
}

/// A dry run `POST /analysis` may ask for: at most [`MAX_ANALYSIS_TICKS`] ticks (422 naming
/// `duration_s` otherwise).
pub fn check_analysis_budget(config: &ExperimentConfig) -> Result<(), ApiError> {
    if config.total_ticks > MAX_ANALYSIS_TICKS {
        return Err(ApiError::invalid(
            format!(
                "{} s at {} Hz is {} ticks; a pre-flight check (POST /analysis) dry-runs at most {MAX_ANALYSIS_TICKS}: \
                 shorten it or lower rate_hz (a realtime launch still checks its whole run)",
                config.duration_s, config.rate_hz, config.total_ticks
            ),
            Some("duration_s".into()),
        ));
    }
    Ok(())
}

/// What a request says about the check: the reasons it acknowledges (`acknowledge`) and what it
/// assumes of the rig beyond its saved parameters (`model`). A launch's body carries them beside its
/// description, a gain change beside its controller; a queued item keeps them in its description,
/// and [`Assumptions::take_from`] takes them out again when it runs.
#[derive(Debug, Default, Clone, Deserialize)]
pub struct Assumptions {
    /// Reasons of an unsafe pre-flight verdict the operator accepts (e.g. `sustained_oscillation`).
    #[serde(default)]
    pub acknowledge: Vec<Reason>,
    #[serde(default)]
    pub model: AssumedModel,
}

/// What the pre-flight check assumes of the rig beyond its saved parameters.
#[derive(Debug, Default, Clone, Copy, PartialEq, Deserialize, Serialize, utoipa::ToSchema)]
pub struct AssumedModel {
    /// The valves' first-order lag, seconds (0 to [`MAX_ASSUMED_LAG_S`]; default the preset's
    /// assumption).
    #[schema(minimum = 0.0, maximum = 1.0)]
    #[serde(default, deserialize_with = "assumed_lag")]
    pub pressure_lag_s: Option<f64>,
}

/// Longest valve lag a request may assume, seconds.
pub const MAX_ASSUMED_LAG_S: f64 = 1.0;

fn assumed_lag<'de, D: serde::Deserializer<'de>>(deserializer: D) -> Result<Option<f64>, D::Error> {
    match Option::<f64>::deserialize(deserializer)? {
        Some(lag) if !(0.0..=MAX_ASSUMED_LAG_S).contains(&lag) => {
            Err(serde::de::Error::custom(format!("must be a number of seconds, 0 to {MAX_ASSUMED_LAG_S}, not {lag}")))
        }
        lag => Ok(lag),
    }
}

impl Assumptions {
    /// Takes `acknowledge` and `model` out of a stored description (a queued item's), read as a
    /// request's are (422 naming the field when they are not what they should be).
    pub fn take_from(written: &mut WrittenSpec) -> Result<Assumptions, ApiError> {
        let mut own = serde_json::Map::new();
        for key in ["acknowledge", "model"] {
            if let Some(value) = written.take(key) {
                own.insert(key.into(), value);
            }
        }
        crate::http::read_object(Value::Object(own))
    }
}

/// The rig's model of a description meant for it: the description on `PlantSpec::of_rig`, whose
/// parameters are, one by one, the rig's saved ones, else those its rig file gives (`rig_file`, from
/// the core's description), else none (Table 4.1's), with the assumed lag.
pub async fn on_rig_model(
    archive: &Archive,
    rig: &str,
    rig_file: Option<&IdentifiedParameters>,
    spec: &ExperimentSpec,
    assumptions: &Assumptions,
) -> Result<ExperimentSpec, ApiError> {
    // Saved parameters were checked when saved; θ/ΔP beside them is no model parameter.
    let saved = archive.rig_parameters(rig).await?.and_then(|saved| serde_json::from_value(saved.parameters).ok());
    let identified = rig_file.copied().unwrap_or_default().overlaid(saved.unwrap_or_default());
    Ok(ExperimentSpec { plant: PlantSpec::of_rig(identified, assumptions.model.pressure_lag_s), ..spec.clone() })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(duration_s: f64) -> ExperimentConfig {
        let spec = json!({"muscle": "rub-125", "controller": {"kind": "pi"},
                          "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": duration_s});
        crate::simulate::prepare(&WrittenSpec::try_from(spec).expect("an object")).expect("a description").1
    }

    #[test]
    fn dry_runs_take_half_the_cores_and_at_least_one() {
        assert_eq!([1, 2, 3, 8].map(|n| DryRuns::for_cores(n).limit()), [1, 1, 1, 4]);
    }

    #[tokio::test]
    async fn a_check_waits_its_patience_for_a_place_then_is_told_to_retry() {
        let dry_runs = DryRuns::for_cores(2);
        let taken = dry_runs.places.clone().acquire_owned().await.expect("the one place");
        let Err(ApiError::TooBusy { detail, retry_after_s }) =
            dry_runs.check(config(1.0), Duration::from_millis(20)).await
        else {
            panic!("refused while the place is taken")
        };
        assert!(detail.contains("at most 1 at once") && retry_after_s == 1, "{detail}");
        drop(taken);
        let checked = dry_runs.check(config(1.0), Duration::from_millis(20)).await.expect("a free place");
        assert!(!checked.prediction.trace.t_s.is_empty(), "the dry run ran");
        assert_eq!(dry_runs.places.available_permits(), 1, "the place is given back");
    }

    #[test]
    fn an_analysis_may_dry_run_the_budget_of_a_simulated_run_and_no_more() {
        assert!(check_analysis_budget(&config(1000.0)).is_ok(), "1000 s at 1 kHz is the budget");
        let Err(ApiError::Unprocessable { detail, field, .. }) = check_analysis_budget(&config(1000.5)) else {
            panic!("over the budget")
        };
        assert_eq!(field.as_deref(), Some("duration_s"));
        assert!(detail.contains("1000500 ticks") && detail.contains("at most 1000000"), "{detail}");
    }

    /// The rig's model takes its saved parameters over its rig file's, one by one, and ignores
    /// θ/ΔP saved beside them and whatever plant the description asked for.
    #[tokio::test]
    async fn the_rigs_model_is_its_saved_parameters_over_its_files() {
        let dir = tempfile::tempdir().expect("a temp dir");
        let archive = Archive::open(dir.path()).await.expect("an archive");
        let saved = json!({"kd_nm_per_rad": 60.0, "theta_per_dp_rad_per_pa": 2e-6});
        archive.save_rig_parameters("bench", &saved, &[]).await.expect("saved");
        let file = IdentifiedParameters { kd_nm_per_rad: Some(80.0), c_nm_s_per_rad: Some(0.5), kc_m3: None };
        let asked: ExperimentSpec = serde_json::from_value(json!({"muscle": "rub-125", "controller": {"kind": "pi"},
            "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1, "plant": {"noise": true}}))
        .expect("a description");
        let assumptions = Assumptions { model: AssumedModel { pressure_lag_s: Some(0.01) }, ..Assumptions::default() };
        let model = on_rig_model(&archive, "bench", Some(&file), &asked, &assumptions).await.expect("a model");
        assert_eq!(
            model.plant,
            PlantSpec::of_rig(
                file.overlaid(IdentifiedParameters { kd_nm_per_rad: Some(60.0), ..IdentifiedParameters::default() }),
                Some(0.01)
            )
        );
        assert_eq!(
            (model.plant.kd_nm_per_rad, model.plant.c_nm_s_per_rad, model.plant.noise),
            (Some(60.0), Some(0.5), None)
        );
        assert_eq!(model.reference, asked.reference, "only the plant is the rig's");
    }
}
