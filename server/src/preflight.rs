//! The pre-flight check the server enforces: the linear loop's margins and a dry run of the exact
//! experiment on the rig's model (`rt_core::predict`), combined into one verdict (`ok`, `caution`,
//! `unsafe`). `POST /analysis` answers it; a realtime launch or a live gain change whose verdict is
//! `unsafe` is refused with a 422 carrying the verdict unless the request acknowledges every reason
//! that makes it unsafe (`"acknowledge": ["sustained_oscillation"]`). A `caution` verdict is
//! accepted; every verdict and acknowledgement is recorded in the run's events.
//!
//! The rig's model is its preset with the parameters saved as the rig's own (identified Kd, c, Kc)
//! when there are any, and the valve lag the request assumes (`"model": {"pressure_lag_s": ...}`,
//! else the preset's assumption).

use rt_core::analysis::LoopAnalysis;
use rt_core::predict::{Level, Prediction, Reason};
use rt_core::spec::ExperimentConfig;
use serde::Serialize;
use serde_json::{Value, json};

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
    /// Checks a configuration (the loop analysis and the dry run; a few milliseconds, on a blocking
    /// thread).
    pub async fn of(config: ExperimentConfig) -> Result<Preflight, ApiError> {
        let checked = tokio::task::spawn_blocking(move || {
            let analysis = rt_core::analysis::analyze(&config);
            let prediction = rt_core::predict::predict(&config);
            let verdict = rt_core::predict::verdict(&analysis, &prediction);
            Preflight { analysis, prediction, verdict: verdict.verdict, reasons: verdict.reasons }
        });
        Ok(checked.await.map_err(anyhow::Error::from)?)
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

/// What a request says about the check: the reasons it acknowledges (`acknowledge`) and the valve lag
/// it assumes (`model.pressure_lag_s`), both taken out of the body (the description has neither).
#[derive(Debug, Default, Clone)]
pub struct Assumptions {
    pub acknowledge: Vec<Reason>,
    pub pressure_lag_s: Option<f64>,
}

impl Assumptions {
    pub fn take_from(body: &mut Value) -> Result<Assumptions, ApiError> {
        let Some(object) = body.as_object_mut() else { return Ok(Assumptions::default()) };
        let mut assumptions = Assumptions::default();
        if let Some(list) = object.remove("acknowledge") {
            let names = list.as_array().ok_or_else(|| {
                ApiError::invalid("acknowledge must be an array of reason names", Some("acknowledge".into()))
            })?;
            for name in names {
                let reason = name.as_str().and_then(Reason::from_name).ok_or_else(|| {
                    let known: Vec<&str> = Reason::ALL.iter().map(|r| r.as_str()).collect();
                    ApiError::invalid(
                        format!("acknowledge: {name} is not a reason (one of {})", known.join(", ")),
                        Some("acknowledge".into()),
                    )
                })?;
                assumptions.acknowledge.push(reason);
            }
        }
        if let Some(model) = object.remove("model") {
            let lag = model.get("pressure_lag_s");
            match lag.and_then(Value::as_f64) {
                Some(lag) if lag.is_finite() && (0.0..=1.0).contains(&lag) => assumptions.pressure_lag_s = Some(lag),
                None if lag.is_none() || lag == Some(&Value::Null) => {}
                _ => {
                    return Err(ApiError::invalid(
                        "model.pressure_lag_s must be a number of seconds, 0 to 1",
                        Some("model.pressure_lag_s".into()),
                    ));
                }
            }
        }
        Ok(assumptions)
    }
}

/// The rig's model of a description meant for it: the description with a `plant` block holding,
/// parameter by parameter, the rig's saved ones, else those its rig file gives (`rig_file`, from the
/// core's description), else none (Table 4.1's), and the assumed lag, ready for `simulate::prepare`.
pub async fn on_rig_model(
    archive: &Archive,
    rig: &str,
    rig_file: Option<&rt_core::spec::IdentifiedParameters>,
    spec_json: &Value,
    assumptions: &Assumptions,
) -> Result<Value, ApiError> {
    let mut model = spec_json.clone();
    let mut plant = serde_json::Map::new();
    if let Some(file) = rig_file.and_then(|f| serde_json::to_value(f).ok()).and_then(|v| v.as_object().cloned()) {
        plant.extend(file);
    }
    if let Some(saved) = archive.rig_parameters(rig).await? {
        for key in ["kd_nm_per_rad", "c_nm_s_per_rad", "kc_m3"] {
            if let Some(v) = saved.parameters.get(key).filter(|v| v.is_number()) {
                plant.insert(key.into(), v.clone());
            }
        }
    }
    if let Some(lag) = assumptions.pressure_lag_s {
        plant.insert("pressure_lag_s".into(), json!(lag));
    }
    if let Some(object) = model.as_object_mut() {
        object.insert("plant".into(), Value::Object(plant));
    }
    Ok(model)
}
