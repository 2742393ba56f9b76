//! Experiment descriptions: the JSON that `rt-core simulate`, the wire protocol and the server's API
//! share, and its validation into a resolved, SI [`ExperimentConfig`].
//!
//! Field names are a contract with users' scripts: extend, never rename. Defaults:
//! - `rate_hz` 1000 (the report gives no controller rate; 1 kHz assumed), 100–10,000 accepted;
//! - `seed` 0; `basic_pressure_psi` the preset's P0;
//! - `controller` gains omitted take the report's tables (4.1 for `pi`, 4.2 for `pi_ff`), `lpf_tau_s`
//!   0.125 s, `error_against` `"filtered"`;
//! - `plant`: `model` `"nonlinear"`, `force_law` `"experimental"` (Eq. 3.29), `pressure_lag_s` and
//!   `max_pressure_rate_psi_per_s` the preset's assumptions, `flow_limit` true, `max_pressure_psi` 50,
//!   `quantization` true, `noise` false;
//! - `limits`: `max_angle_deg` 80 % of the stroke limit, `max_pressure_psi` 5 psi over the command
//!   maximum;
//! - `duration_s` is required, except for `static`, where it defaults to one `hold_s` per step.

use serde::{Deserialize, Serialize};

use crate::controller::{ErrorAgainst, FeedForward, Gains};
use crate::error::SpecError;
use crate::muscle::{MuscleId, MusclePreset};
use crate::plant::{ForceLaw, PlantConfig, PlantModel};
use crate::reference::Reference;
use crate::units::{deg_to_rad, psi_to_pa, rad_to_deg};

/// An experiment as users write it (degrees, psi, seconds).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct ExperimentSpec {
    pub muscle: MuscleId,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub controller: Option<ControllerSpec>,
    pub reference: ReferenceSpec,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(exclusive_minimum = 0.0, maximum = 3600.0))]
    pub duration_s: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(minimum = 100.0, maximum = 10000.0))]
    pub rate_hz: Option<f64>,
    /// Any integer from 0 (JSON may write it `7.0`).
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "integral_u64")]
    pub seed: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(minimum = 1.0, maximum = 100.0))]
    pub basic_pressure_psi: Option<f64>,
    #[serde(default)]
    pub plant: PlantSpec,
    #[serde(default)]
    pub limits: LimitsSpec,
}

/// Controller and gains in the report's units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ControllerSpec {
    /// Eq. 4.1: kp in psi/rad, ki in psi/(rad·s).
    Pi {
        #[serde(default)]
        #[cfg_attr(feature = "openapi", schema(minimum = 0.0, maximum = 100000.0))]
        kp: Option<f64>,
        #[serde(default)]
        #[cfg_attr(feature = "openapi", schema(minimum = 0.0, maximum = 100000.0))]
        ki: Option<f64>,
    },
    /// §4.2: kfp in psi/rad, kfv in psi·s/rad, plus PI.
    PiFf {
        #[serde(default)]
        #[cfg_attr(feature = "openapi", schema(minimum = 0.0, maximum = 100000.0))]
        kp: Option<f64>,
        #[serde(default)]
        #[cfg_attr(feature = "openapi", schema(minimum = 0.0, maximum = 100000.0))]
        ki: Option<f64>,
        #[serde(default)]
        #[cfg_attr(feature = "openapi", schema(minimum = 0.0, maximum = 100000.0))]
        kfp: Option<f64>,
        #[serde(default)]
        #[cfg_attr(feature = "openapi", schema(minimum = 0.0, maximum = 100000.0))]
        kfv: Option<f64>,
        #[serde(default)]
        #[cfg_attr(feature = "openapi", schema(minimum = 0.001, maximum = 10.0))]
        lpf_tau_s: Option<f64>,
        #[serde(default)]
        error_against: ErrorAgainst,
    },
}

/// The reference or open-loop program, in degrees, psi and seconds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ReferenceSpec {
    Step {
        amplitude_deg: f64,
        #[serde(default)]
        #[cfg_attr(feature = "openapi", schema(minimum = 0.0))]
        delay_s: f64,
    },
    Sine {
        amplitude_deg: f64,
        #[cfg_attr(feature = "openapi", schema(exclusive_minimum = 0.0, maximum = 3600.0))]
        period_s: f64,
        #[serde(default)]
        offset_deg: f64,
    },
    Ramp {
        amplitude_deg: f64,
        #[cfg_attr(feature = "openapi", schema(minimum = 0.001, maximum = 1000.0))]
        slope_deg_per_s: f64,
        #[serde(default)]
        #[cfg_attr(feature = "openapi", schema(minimum = 0.0))]
        delay_s: f64,
    },
    Square {
        amplitude_deg: f64,
        #[cfg_attr(feature = "openapi", schema(exclusive_minimum = 0.0, maximum = 3600.0))]
        period_s: f64,
    },
    Chirp {
        amplitude_deg: f64,
        #[cfg_attr(feature = "openapi", schema(minimum = 0.0, maximum = 1000.0))]
        f0_hz: f64,
        #[cfg_attr(feature = "openapi", schema(minimum = 0.0, maximum = 1000.0))]
        f1_hz: f64,
        /// Defaults to the whole duration.
        #[serde(default)]
        #[cfg_attr(feature = "openapi", schema(exclusive_minimum = 0.0, maximum = 3600.0))]
        sweep_s: Option<f64>,
    },
    /// §3.3.2: both muscles at P0, the link released from `initial_deg`.
    FreeVibration { initial_deg: f64 },
    /// Eq. 3.54–3.56: a staircase of pressure differences, each held `hold_s`.
    Static {
        #[cfg_attr(feature = "openapi", schema(min_items = 1, max_items = 1000))]
        dp_psi: Vec<f64>,
        #[cfg_attr(feature = "openapi", schema(exclusive_minimum = 0.0, maximum = 600.0))]
        hold_s: f64,
    },
}

impl ControllerSpec {
    /// The `kind` tag.
    pub fn kind(&self) -> &'static str {
        match self {
            ControllerSpec::Pi { .. } => "pi",
            ControllerSpec::PiFf { .. } => "pi_ff",
        }
    }

    /// The same controller with every omitted gain filled in from the preset's tables (4.1 for
    /// `pi`, 4.2 for `pi_ff`), still in the report's psi units: the gains a run actually has.
    pub fn with_preset_defaults(&self, preset: &MusclePreset) -> ControllerSpec {
        match self {
            ControllerSpec::Pi { kp, ki } => ControllerSpec::Pi {
                kp: Some(kp.unwrap_or(preset.pi.kp_psi_per_rad)),
                ki: Some(ki.unwrap_or(preset.pi.ki_psi_per_rad_s)),
            },
            ControllerSpec::PiFf { kp, ki, kfp, kfv, lpf_tau_s, error_against } => {
                let ff = preset.feed_forward;
                ControllerSpec::PiFf {
                    kp: Some(kp.unwrap_or(ff.kp_psi_per_rad)),
                    ki: Some(ki.unwrap_or(ff.ki_psi_per_rad_s)),
                    kfp: Some(kfp.unwrap_or(ff.kfp_psi_per_rad)),
                    kfv: Some(kfv.unwrap_or(ff.kfv_psi_s_per_rad)),
                    lpf_tau_s: Some(lpf_tau_s.unwrap_or(ff.lpf_tau_s)),
                    error_against: *error_against,
                }
            }
        }
    }

    /// Validates the gains and converts them to SI; omitted gains take the preset's tables (4.1 for
    /// `pi`, 4.2 for `pi_ff`).
    pub fn resolve(&self, preset: &MusclePreset) -> Result<Gains, SpecError> {
        let gain = |field: &str, value: Option<f64>, default: f64| -> Result<f64, SpecError> {
            let v = value.unwrap_or(default);
            check_range(field, v, 0.0, MAX_GAIN, "in the report's psi units")?;
            Ok(psi_to_pa(v))
        };
        match self {
            ControllerSpec::Pi { kp, ki } => Ok(Gains {
                kp_pa_per_rad: gain("controller.kp", *kp, preset.pi.kp_psi_per_rad)?,
                ki_pa_per_rad_s: gain("controller.ki", *ki, preset.pi.ki_psi_per_rad_s)?,
                feed_forward: None,
            }),
            ControllerSpec::PiFf { kp, ki, kfp, kfv, lpf_tau_s, error_against } => {
                let ff = preset.feed_forward;
                let lpf_tau_s = lpf_tau_s.unwrap_or(ff.lpf_tau_s);
                check_range("controller.lpf_tau_s", lpf_tau_s, MIN_LPF_TAU_S, MAX_LPF_TAU_S, "s")?;
                Ok(Gains {
                    kp_pa_per_rad: gain("controller.kp", *kp, ff.kp_psi_per_rad)?,
                    ki_pa_per_rad_s: gain("controller.ki", *ki, ff.ki_psi_per_rad_s)?,
                    feed_forward: Some(FeedForward {
                        kfp_pa_per_rad: gain("controller.kfp", *kfp, ff.kfp_psi_per_rad)?,
                        kfv_pa_s_per_rad: gain("controller.kfv", *kfv, ff.kfv_psi_s_per_rad)?,
                        lpf_tau_s,
                        error_against: *error_against,
                    }),
                })
            }
        }
    }
}

impl ReferenceSpec {
    /// The `kind` tag, for listings and filters.
    pub fn kind(&self) -> &'static str {
        match self {
            ReferenceSpec::Step { .. } => "step",
            ReferenceSpec::Sine { .. } => "sine",
            ReferenceSpec::Ramp { .. } => "ramp",
            ReferenceSpec::Square { .. } => "square",
            ReferenceSpec::Chirp { .. } => "chirp",
            ReferenceSpec::FreeVibration { .. } => "free_vibration",
            ReferenceSpec::Static { .. } => "static",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum ForceLawName {
    Experimental,
    Theoretical,
}

/// Simulator overrides. Every field is optional (see the module docs for defaults).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields, default)]
pub struct PlantSpec {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model: Option<PlantModel>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub force_law: Option<ForceLawName>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(minimum = 0.0, maximum = 1.0))]
    pub pressure_lag_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(minimum = 0.001, maximum = 100000.0))]
    pub max_pressure_rate_psi_per_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub flow_limit: Option<bool>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(minimum = 1.0, maximum = 100.0))]
    pub max_pressure_psi: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub quantization: Option<bool>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub noise: Option<bool>,
    /// Identified parameters in place of Table 4.1's (e.g. a rig's, from `/identify`): the
    /// mechanics use them and the nonlinear force laws are re-derived to linearize to them.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(minimum = 0.001, maximum = 10000.0))]
    pub kd_nm_per_rad: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(minimum = 0.000001, maximum = 1000.0))]
    pub c_nm_s_per_rad: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(minimum = 0.000000001, maximum = 1.0))]
    pub kc_m3: Option<f64>,
}

/// Safety envelope overrides; crossing one trips the rig to its safe state.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields, default)]
pub struct LimitsSpec {
    #[serde(skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(minimum = 0.1))]
    pub max_angle_deg: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(exclusive_minimum = 1.0, maximum = 145.0))]
    pub max_pressure_psi: Option<f64>,
}

/// The safety envelope, SI. Checked on measured values every tick.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Envelope {
    pub max_angle_rad: f64,
    pub max_pressure_pa: f64,
}

/// What an experiment does, resolved to SI.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Program {
    ClosedLoop { gains: Gains, reference: Reference },
    FreeVibration { initial_rad: f64 },
    Static { dp_pa: Vec<f64>, hold_s: f64 },
}

impl Program {
    /// Where the link must be placed, at rest, before the first tick: a free-vibration test's
    /// release angle.
    pub fn start_angle_rad(&self) -> Option<f64> {
        match self {
            Program::FreeVibration { initial_rad } => Some(*initial_rad),
            _ => None,
        }
    }
}

/// A validated experiment, SI, ready to run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ExperimentConfig {
    pub muscle: MuscleId,
    pub plant: PlantConfig,
    pub program: Program,
    pub envelope: Envelope,
    pub rate_hz: f64,
    pub duration_s: f64,
    /// Number of ticks, and so of samples: round(duration × rate).
    pub total_ticks: u64,
}

impl ExperimentConfig {
    pub fn dt_s(&self) -> f64 {
        1.0 / self.rate_hz
    }
}

/// Identified plant parameters, SI, each optional: what `/identify` measures, what a rig saves as its
/// own, and what a description's `plant` block may give in place of Table 4.1's. One set of ranges,
/// [`IdentifiedParameters::validate`], serves all three.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct IdentifiedParameters {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kd_nm_per_rad: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub c_nm_s_per_rad: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kc_m3: Option<f64>,
}

impl PlantSpec {
    /// The model of a rig whose identified parameters are `identified` (Table 4.1's where one is
    /// not given), its valves assumed to lag `pressure_lag_s`, nothing else overridden: what the
    /// pre-flight check dry-runs a rig's experiments on, whatever plant the description asked for.
    pub fn of_rig(identified: IdentifiedParameters, pressure_lag_s: Option<f64>) -> PlantSpec {
        PlantSpec {
            kd_nm_per_rad: identified.kd_nm_per_rad,
            c_nm_s_per_rad: identified.c_nm_s_per_rad,
            kc_m3: identified.kc_m3,
            pressure_lag_s,
            ..PlantSpec::default()
        }
    }
}

impl IdentifiedParameters {
    /// These parameters with each one `over` gives in its place (a rig's saved parameters over
    /// those its rig file gives).
    pub fn overlaid(self, over: IdentifiedParameters) -> IdentifiedParameters {
        IdentifiedParameters {
            kd_nm_per_rad: over.kd_nm_per_rad.or(self.kd_nm_per_rad),
            c_nm_s_per_rad: over.c_nm_s_per_rad.or(self.c_nm_s_per_rad),
            kc_m3: over.kc_m3.or(self.kc_m3),
        }
    }

    /// Largest stiffness Kd accepted, N·m/rad.
    pub const MAX_KD_NM_PER_RAD: f64 = 1e4;
    /// Largest damping c accepted, N·m·s/rad.
    pub const MAX_C_NM_S_PER_RAD: f64 = 1e3;
    /// Largest torque-per-pressure Kc accepted, m³.
    pub const MAX_KC_M3: f64 = 1.0;
    /// Smallest values accepted, four to five orders of magnitude below the three muscles' (Kd
    /// 12.7–82 N·m/rad, c 0.24–0.48 N·m·s/rad, Kc ~1.6e-4 m³): a value like 5e-324 is a typo or a
    /// probe, never a rig, and would make every stability check meaningless.
    pub const MIN_KD_NM_PER_RAD: f64 = 1e-3;
    pub const MIN_C_NM_S_PER_RAD: f64 = 1e-6;
    pub const MIN_KC_M3: f64 = 1e-9;

    /// Refuses a value that is not finite or outside its range; the error names the field as this
    /// struct spells it (`kd_nm_per_rad`; a description's errors say `plant.kd_nm_per_rad`).
    pub fn validate(&self) -> Result<(), SpecError> {
        for (field, value, min, max) in [
            ("kd_nm_per_rad", self.kd_nm_per_rad, Self::MIN_KD_NM_PER_RAD, Self::MAX_KD_NM_PER_RAD),
            ("c_nm_s_per_rad", self.c_nm_s_per_rad, Self::MIN_C_NM_S_PER_RAD, Self::MAX_C_NM_S_PER_RAD),
            ("kc_m3", self.kc_m3, Self::MIN_KC_M3, Self::MAX_KC_M3),
        ] {
            if let Some(value) = value {
                check_finite(field, value)?;
                if !(min..=max).contains(&value) {
                    return Err(SpecError::invalid(
                        field,
                        format!("{value} must be above 0: at least {min} and at most {max} (SI)"),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Default controller rate (an assumption: the report does not state one).
pub const DEFAULT_RATE_HZ: f64 = 1000.0;
pub const MIN_RATE_HZ: f64 = 100.0;
pub const MAX_RATE_HZ: f64 = 10_000.0;
/// Longest experiment accepted, seconds.
pub const MAX_DURATION_S: f64 = 3600.0;
/// Largest gain accepted, in the report's units (psi/rad and kin).
pub const MAX_GAIN: f64 = 1.0e5;
/// The feed-forward's low-pass time constant accepted, s.
pub const MIN_LPF_TAU_S: f64 = 1e-3;
pub const MAX_LPF_TAU_S: f64 = 10.0;
/// The ramp slopes accepted, °/s.
pub const MIN_SLOPE_DEG_PER_S: f64 = 1e-3;
pub const MAX_SLOPE_DEG_PER_S: f64 = 1000.0;
/// Highest chirp frequency at the highest rate: a tenth of the rate (the check uses the run's own).
pub const MAX_CHIRP_HZ: f64 = MAX_RATE_HZ / 10.0;
/// Longest hold of one step of a static staircase, s, and the most steps.
pub const MAX_HOLD_S: f64 = 600.0;
pub const MAX_STATIC_STEPS: usize = 1000;
/// Longest first-order valve lag a plant may assume, s.
pub const MAX_PRESSURE_LAG_S: f64 = 1.0;
/// The valves' slew rates a plant may assume, psi/s.
pub const MIN_PRESSURE_RATE_PSI_PER_S: f64 = 1e-3;
pub const MAX_PRESSURE_RATE_PSI_PER_S: f64 = 1e5;
/// The valves' range, psi: a plant's `max_pressure_psi` and the basic pressure P0 lie in it.
pub const MIN_VALVE_PSI: f64 = 1.0;
pub const MAX_VALVE_PSI: f64 = 100.0;
/// Highest pressure envelope accepted, psi (the sensors' range).
pub const MAX_ENVELOPE_PSI: f64 = 145.0;
/// Smallest angle envelope accepted, °.
pub const MIN_ANGLE_LIMIT_DEG: f64 = 0.1;

/// A description as its author wrote it: the JSON object the archive keeps and a grid edits by
/// dotted path (`controller.kp`), read into an [`ExperimentSpec`] once, when it is judged
/// ([`WrittenSpec::parse`]). A realtime one may leave out what its rig supplies
/// ([`crate::protocol::RigDescription::complete`]).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct WrittenSpec(pub serde_json::Map<String, serde_json::Value>);

impl WrittenSpec {
    /// The description, parsed (unknown fields refused, as [`ExperimentSpec`] does), not yet
    /// validated: [`ExperimentSpec::resolve`] does that.
    pub fn parse(&self) -> Result<ExperimentSpec, SpecError> {
        Ok(ExperimentSpec::deserialize(serde_json::Value::Object(self.0.clone()))?)
    }

    /// The description as a JSON value, as the archive stores it.
    pub fn to_value(&self) -> serde_json::Value {
        serde_json::Value::Object(self.0.clone())
    }

    /// Takes `key` out of the description (a request's own fields, such as `acknowledge`, that
    /// were stored with it).
    pub fn take(&mut self, key: &str) -> Option<serde_json::Value> {
        self.0.remove(key)
    }
}

impl TryFrom<serde_json::Value> for WrittenSpec {
    type Error = SpecError;

    /// A description must be a JSON object.
    fn try_from(value: serde_json::Value) -> Result<WrittenSpec, SpecError> {
        match value {
            serde_json::Value::Object(object) => Ok(WrittenSpec(object)),
            other => Err(SpecError::Json(serde::de::Error::invalid_type(
                serde::de::Unexpected::Other(json_kind(&other)),
                &"an experiment description (a JSON object)",
            ))),
        }
    }
}

fn json_kind(value: &serde_json::Value) -> &'static str {
    match value {
        serde_json::Value::Null => "null",
        serde_json::Value::Bool(_) => "a boolean",
        serde_json::Value::Number(_) => "a number",
        serde_json::Value::String(_) => "a string",
        serde_json::Value::Array(_) => "an array",
        serde_json::Value::Object(_) => "an object",
    }
}

impl ExperimentSpec {
    /// Parses and validates a JSON description.
    pub fn from_json(text: &str) -> Result<ExperimentSpec, SpecError> {
        let spec: ExperimentSpec = serde_json::from_str(text)?;
        spec.resolve()?;
        Ok(spec)
    }

    /// Validates the description and resolves it to SI with every default filled in.
    pub fn resolve(&self) -> Result<ExperimentConfig, SpecError> {
        let preset = self.muscle.preset();
        let rate_hz = self.rate_hz.unwrap_or(DEFAULT_RATE_HZ);
        check_range("rate_hz", rate_hz, MIN_RATE_HZ, MAX_RATE_HZ, "Hz")?;
        let dt = 1.0 / rate_hz;

        let plant = self.resolve_plant(preset)?;
        let envelope = self.resolve_envelope(preset, &plant)?;
        let p0 = plant.basic_pressure_pa;

        let duration_s = match (&self.reference, self.duration_s) {
            (ReferenceSpec::Static { dp_psi, hold_s }, None) => dp_psi.len() as f64 * hold_s,
            (_, Some(d)) => d,
            (_, None) => return Err(SpecError::invalid("duration_s", "is required (seconds)")),
        };
        check_range("duration_s", duration_s, 10.0 * dt, MAX_DURATION_S, "s")?;
        let total_ticks = (duration_s * rate_hz).round() as u64;

        let max_angle_deg = rad_to_deg(envelope.max_angle_rad);
        let check_amplitude = |field: &str, deg: f64| -> Result<(), SpecError> {
            check_finite(field, deg)?;
            if deg.abs() > max_angle_deg {
                return Err(SpecError::invalid(
                    field,
                    format!("{deg}° is outside the rig's angle envelope of ±{max_angle_deg}°"),
                ));
            }
            Ok(())
        };
        let check_period = |field: &str, period: f64| check_range(field, period, 10.0 * dt, MAX_DURATION_S, "s");
        let check_delay = |field: &str, delay: f64| check_range(field, delay, 0.0, duration_s, "s");

        let reference = match self.reference {
            ReferenceSpec::Step { amplitude_deg, delay_s } => {
                check_amplitude("reference.amplitude_deg", amplitude_deg)?;
                check_delay("reference.delay_s", delay_s)?;
                Some(Reference::Step { amplitude_rad: deg_to_rad(amplitude_deg), delay_s })
            }
            ReferenceSpec::Sine { amplitude_deg, period_s, offset_deg } => {
                check_finite("reference.offset_deg", offset_deg)?;
                check_amplitude("reference.amplitude_deg", amplitude_deg.abs() + offset_deg.abs())?;
                check_period("reference.period_s", period_s)?;
                Some(Reference::Sine {
                    amplitude_rad: deg_to_rad(amplitude_deg),
                    period_s,
                    offset_rad: deg_to_rad(offset_deg),
                })
            }
            ReferenceSpec::Ramp { amplitude_deg, slope_deg_per_s, delay_s } => {
                check_amplitude("reference.amplitude_deg", amplitude_deg)?;
                check_range(
                    "reference.slope_deg_per_s",
                    slope_deg_per_s,
                    MIN_SLOPE_DEG_PER_S,
                    MAX_SLOPE_DEG_PER_S,
                    "°/s",
                )?;
                check_delay("reference.delay_s", delay_s)?;
                Some(Reference::Ramp {
                    amplitude_rad: deg_to_rad(amplitude_deg),
                    slope_rad_per_s: deg_to_rad(slope_deg_per_s),
                    delay_s,
                })
            }
            ReferenceSpec::Square { amplitude_deg, period_s } => {
                check_amplitude("reference.amplitude_deg", amplitude_deg)?;
                check_period("reference.period_s", period_s)?;
                Some(Reference::Square { amplitude_rad: deg_to_rad(amplitude_deg), period_s })
            }
            ReferenceSpec::Chirp { amplitude_deg, f0_hz, f1_hz, sweep_s } => {
                check_amplitude("reference.amplitude_deg", amplitude_deg)?;
                let f_max = rate_hz / 10.0;
                check_range("reference.f0_hz", f0_hz, 0.0, f_max, "Hz")?;
                check_range("reference.f1_hz", f1_hz, 0.0, f_max, "Hz")?;
                let sweep_s = sweep_s.unwrap_or(duration_s);
                check_range("reference.sweep_s", sweep_s, 10.0 * dt, MAX_DURATION_S, "s")?;
                Some(Reference::Chirp { amplitude_rad: deg_to_rad(amplitude_deg), f0_hz, f1_hz, sweep_s })
            }
            ReferenceSpec::FreeVibration { .. } | ReferenceSpec::Static { .. } => None,
        };

        let program = match (&self.reference, reference) {
            (_, Some(reference)) => {
                let gains = self.resolve_gains(preset)?;
                Program::ClosedLoop { gains, reference }
            }
            (ReferenceSpec::FreeVibration { initial_deg }, None) => {
                self.forbid_controller()?;
                check_amplitude("reference.initial_deg", *initial_deg)?;
                if *initial_deg == 0.0 {
                    return Err(SpecError::invalid("reference.initial_deg", "must be non-zero to excite a vibration"));
                }
                Program::FreeVibration { initial_rad: deg_to_rad(*initial_deg) }
            }
            (ReferenceSpec::Static { dp_psi, hold_s }, None) => {
                self.forbid_controller()?;
                if dp_psi.is_empty() || dp_psi.len() > MAX_STATIC_STEPS {
                    let detail = format!("must hold 1 to {MAX_STATIC_STEPS} pressure differences");
                    return Err(SpecError::invalid("reference.dp_psi", detail));
                }
                check_range("reference.hold_s", *hold_s, 10.0 * dt, MAX_HOLD_S, "s")?;
                let reach = 2.0 * crate::units::pa_to_psi(p0.min(plant.max_pressure_pa - p0));
                for (i, dp) in dp_psi.iter().enumerate() {
                    check_range(&format!("reference.dp_psi[{i}]"), *dp, -reach, reach, "psi")?;
                }
                let needed = dp_psi.len() as f64 * hold_s;
                if duration_s + 0.5 * dt < needed {
                    return Err(SpecError::invalid(
                        "duration_s",
                        format!("{duration_s} s is shorter than the staircase ({needed} s)"),
                    ));
                }
                Program::Static { dp_pa: dp_psi.iter().map(|dp| psi_to_pa(*dp)).collect(), hold_s: *hold_s }
            }
            (_, None) => unreachable!("closed-loop references always resolve"),
        };

        Ok(ExperimentConfig { muscle: self.muscle, plant, program, envelope, rate_hz, duration_s, total_ticks })
    }

    fn forbid_controller(&self) -> Result<(), SpecError> {
        if self.controller.is_some() {
            return Err(SpecError::invalid(
                "controller",
                format!("a {} experiment runs open loop: omit the controller", self.reference.kind()),
            ));
        }
        Ok(())
    }

    fn resolve_gains(&self, preset: &MusclePreset) -> Result<Gains, SpecError> {
        match &self.controller {
            None => Err(SpecError::invalid(
                "controller",
                format!("a {} experiment needs a controller (kind \"pi\" or \"pi_ff\")", self.reference.kind()),
            )),
            Some(controller) => controller.resolve(preset),
        }
    }

    fn resolve_plant(&self, preset: &MusclePreset) -> Result<PlantConfig, SpecError> {
        let p = &self.plant;
        // Identified parameters replace the table's before anything is derived from them.
        let identified_parameters =
            IdentifiedParameters { kd_nm_per_rad: p.kd_nm_per_rad, c_nm_s_per_rad: p.c_nm_s_per_rad, kc_m3: p.kc_m3 };
        identified_parameters.validate().map_err(|e| e.within("plant"))?;
        let mut identified = *preset;
        identified.pi.kd_nm_per_rad = p.kd_nm_per_rad.unwrap_or(identified.pi.kd_nm_per_rad);
        identified.pi.c_nm_s_per_rad = p.c_nm_s_per_rad.unwrap_or(identified.pi.c_nm_s_per_rad);
        identified.pi.kc_m3 = p.kc_m3.unwrap_or(identified.pi.kc_m3);
        let preset = &identified;
        let mut plant = PlantConfig::from_preset(preset);
        if let Some(model) = p.model {
            plant.model = model;
        }
        if p.force_law == Some(ForceLawName::Theoretical) {
            plant.force_law = ForceLaw::theoretical(preset);
        }
        if let Some(lag) = p.pressure_lag_s {
            check_range("plant.pressure_lag_s", lag, 0.0, MAX_PRESSURE_LAG_S, "s")?;
            plant.pressure.lag_s = lag;
        }
        if let Some(rate) = p.max_pressure_rate_psi_per_s {
            check_range(
                "plant.max_pressure_rate_psi_per_s",
                rate,
                MIN_PRESSURE_RATE_PSI_PER_S,
                MAX_PRESSURE_RATE_PSI_PER_S,
                "psi/s",
            )?;
            plant.pressure.max_rate_pa_per_s = Some(psi_to_pa(rate));
        }
        if p.flow_limit == Some(false) {
            plant.pressure.max_rate_pa_per_s = None;
        }
        if let Some(max) = p.max_pressure_psi {
            check_range("plant.max_pressure_psi", max, MIN_VALVE_PSI, MAX_VALVE_PSI, "psi (the valves' range)")?;
            plant.max_pressure_pa = psi_to_pa(max);
        }
        if let Some(p0) = self.basic_pressure_psi {
            check_range("basic_pressure_psi", p0, MIN_VALVE_PSI, MAX_VALVE_PSI, "psi")?;
            plant.basic_pressure_pa = psi_to_pa(p0);
        }
        if plant.basic_pressure_pa >= plant.max_pressure_pa {
            return Err(SpecError::invalid(
                "basic_pressure_psi",
                "the basic pressure must be below the maximum commanded pressure (plant.max_pressure_psi)",
            ));
        }
        plant.quantization = p.quantization.unwrap_or(plant.quantization);
        plant.noise = p.noise.unwrap_or(plant.noise);
        plant.seed = self.seed.unwrap_or(0);
        Ok(plant)
    }

    fn resolve_envelope(&self, preset: &MusclePreset, plant: &PlantConfig) -> Result<Envelope, SpecError> {
        let stroke_deg = rad_to_deg(preset.stroke_limit_rad());
        let max_angle_deg = self.limits.max_angle_deg.unwrap_or(preset.default_max_angle_deg());
        check_range(
            "limits.max_angle_deg",
            max_angle_deg,
            MIN_ANGLE_LIMIT_DEG,
            stroke_deg.floor(),
            "° (the muscles' stroke)",
        )?;
        let p0_psi = crate::units::pa_to_psi(plant.basic_pressure_pa);
        let default_max_pressure = crate::units::pa_to_psi(plant.max_pressure_pa) + 5.0;
        let max_pressure_psi = self.limits.max_pressure_psi.unwrap_or(default_max_pressure);
        check_finite("limits.max_pressure_psi", max_pressure_psi)?;
        if max_pressure_psi <= p0_psi || max_pressure_psi > MAX_ENVELOPE_PSI {
            return Err(SpecError::invalid(
                "limits.max_pressure_psi",
                format!(
                    "must lie above the basic pressure ({p0_psi} psi) and within the sensors' {MAX_ENVELOPE_PSI} psi"
                ),
            ));
        }
        Ok(Envelope { max_angle_rad: deg_to_rad(max_angle_deg), max_pressure_pa: psi_to_pa(max_pressure_psi) })
    }
}

/// An optional u64 that JSON may write as an integral number (`7` or `7.0`, as JSON Schema's
/// `integer` allows).
fn integral_u64<'de, D: serde::Deserializer<'de>>(deserializer: D) -> Result<Option<u64>, D::Error> {
    use serde::de::Error;
    match Option::<serde_json::Number>::deserialize(deserializer)? {
        None => Ok(None),
        Some(n) => match n.as_u64() {
            Some(v) => Ok(Some(v)),
            None => match n.as_f64() {
                Some(x) if x.fract() == 0.0 && (0.0..1.8e19).contains(&x) => Ok(Some(x as u64)),
                _ => Err(D::Error::custom(format!("invalid seed {n}, expected an integer from 0"))),
            },
        },
    }
}

fn check_finite(field: &str, value: f64) -> Result<(), SpecError> {
    if value.is_finite() { Ok(()) } else { Err(SpecError::invalid(field, "must be a finite number")) }
}

fn check_range(field: &str, value: f64, min: f64, max: f64, unit: &str) -> Result<(), SpecError> {
    check_finite(field, value)?;
    if value < min || value > max {
        return Err(SpecError::invalid(field, format!("{value} is outside {min}..={max} {unit}")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn resolve(json: &str) -> Result<ExperimentConfig, SpecError> {
        serde_json::from_str::<ExperimentSpec>(json)?.resolve()
    }

    #[test]
    fn the_issue_example_resolves_with_documented_defaults() {
        let c = resolve(
            r#"{"muscle": "rub-125", "controller": {"kind": "pi", "kp": 65, "ki": 1000},
                "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 3, "rate_hz": 1000,
                "seed": 1, "plant": {"model": "nonlinear", "pressure_lag_s": 0.002}}"#,
        )
        .unwrap();
        assert_eq!(c.total_ticks, 3000);
        assert_eq!(c.plant.pressure.lag_s, 0.002);
        assert_eq!(c.plant.seed, 1);
        assert!(c.plant.quantization && !c.plant.noise);
        let Program::ClosedLoop { gains, .. } = c.program else { panic!() };
        assert!((gains.kp_pa_per_rad - 65.0 * crate::units::PA_PER_PSI).abs() < 1e-9);
    }

    #[test]
    fn omitted_gains_come_from_the_tables() {
        let c = resolve(r#"{"muscle": "am-04", "controller": {"kind": "pi_ff"}, "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 4}, "duration_s": 8}"#).unwrap();
        let Program::ClosedLoop { gains, .. } = c.program else { panic!() };
        assert!((gains.kp_pa_per_rad / crate::units::PA_PER_PSI - 1500.0).abs() < 1e-9);
        assert_eq!(gains.feed_forward.unwrap().error_against, ErrorAgainst::Filtered);
    }

    #[test]
    fn filled_in_gains_are_the_ones_resolve_uses() {
        let preset = MuscleId::Am04.preset();
        let given = ControllerSpec::PiFf {
            kp: Some(900.0),
            ki: None,
            kfp: None,
            kfv: None,
            lpf_tau_s: None,
            error_against: ErrorAgainst::Filtered,
        };
        let filled = given.with_preset_defaults(preset);
        let ControllerSpec::PiFf { kp, ki, .. } = filled else { panic!("still pi_ff") };
        assert_eq!((kp, ki), (Some(900.0), Some(preset.feed_forward.ki_psi_per_rad_s)));
        assert_eq!(filled.resolve(preset).unwrap(), given.resolve(preset).unwrap());
    }

    /// Identified Kd, c and Kc replace Table 4.1's, and the nonlinear plant is re-derived to match
    /// them: a simulated static test then measures θ/ΔP = Kc/Kd of the overrides, not the table's.
    #[test]
    fn identified_parameters_replace_the_tables_and_the_plant_follows_them() {
        let c = resolve(
            r#"{"muscle": "rub-125", "reference": {"kind": "static", "dp_psi": [-4, -2, 2, 4], "hold_s": 1.5},
                "duration_s": 6, "plant": {"kd_nm_per_rad": 100, "c_nm_s_per_rad": 0.6, "kc_m3": 2.5e-4}}"#,
        )
        .unwrap();
        assert_eq!((c.plant.kd_nm_per_rad, c.plant.c_nm_s_per_rad, c.plant.kc_m3), (100.0, 0.6, 2.5e-4));
        let run = crate::runner::simulate(&c);
        let slope = crate::identify::from_run(&c, &run.samples).theta_per_dp_rad_per_pa.expect("a static fit");
        let expected = 2.5e-4 / 100.0;
        assert!((slope - expected).abs() / expected < 0.02, "θ/ΔP {slope:e}, expected {expected:e}");
        let table = PlantConfig::from_preset(MuscleId::Rub125.preset());
        assert!((slope - table.kc_m3 / table.kd_nm_per_rad).abs() / expected > 0.1, "not the table's");
    }

    /// The ranges a rig's saved parameters are held to are the description's.
    #[test]
    fn identified_parameters_share_the_descriptions_ranges() {
        let table = MuscleId::Rub125.preset().pi;
        let ok = IdentifiedParameters {
            kd_nm_per_rad: Some(table.kd_nm_per_rad),
            c_nm_s_per_rad: Some(table.c_nm_s_per_rad),
            kc_m3: None,
        };
        assert!(ok.validate().is_ok());
        assert!(IdentifiedParameters::default().validate().is_ok(), "every field is optional");
        let stiff = IdentifiedParameters { kd_nm_per_rad: Some(2e4), ..ok };
        let err = stiff.validate().unwrap_err();
        assert_eq!(err.field(), Some("kd_nm_per_rad"), "{err}");
        assert!(err.to_string().contains("at most 10000"), "{err}");
        for bad in [f64::NAN, f64::INFINITY, 0.0, -1.0, 1e3 + 1.0] {
            let err = IdentifiedParameters { c_nm_s_per_rad: Some(bad), ..ok }.validate().unwrap_err();
            assert_eq!(err.field(), Some("c_nm_s_per_rad"), "{bad}: {err}");
        }
        let err = IdentifiedParameters { kc_m3: Some(2.0), ..ok }.validate().unwrap_err();
        assert_eq!(err.field(), Some("kc_m3"));
        // The description refuses the same value, naming it within its plant block.
        let json = r#"{"muscle": "rub-125", "controller": {"kind": "pi"}, "duration_s": 1,
            "reference": {"kind": "step", "amplitude_deg": 5}, "plant": {"kd_nm_per_rad": 2e4}}"#;
        let err = resolve(json).unwrap_err();
        assert_eq!(err.field(), Some("plant.kd_nm_per_rad"), "{err}");
    }

    /// Each bad description is refused with a message naming what is wrong.
    #[test]
    fn bad_descriptions_are_refused_with_the_field_named() {
        let base = r#""muscle": "rub-125", "controller": {"kind": "pi"}, "duration_s": 1"#;
        let cases = [
            (format!(r#"{{{base}, "reference": {{"kind": "step", "amplitude_deg": 5}}, "colour": 1}}"#), "unknown field `colour`"),
            (format!(r#"{{{base}, "reference": {{"kind": "wobble"}}}}"#), "unknown variant `wobble`"),
            (r#"{"muscle": "am-03", "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1}"#.into(), "unknown variant `am-03`"),
            (format!(r#"{{{base}, "reference": {{"kind": "step", "amplitude_deg": 45}}}}"#), "reference.amplitude_deg"),
            (format!(r#"{{{base}, "reference": {{"kind": "step", "amplitude_deg": 5}}, "rate_hz": 1e6}}"#), "rate_hz"),
            (format!(r#"{{{base}, "reference": {{"kind": "step", "amplitude_deg": 1e999}}}}"#), "number out of range"),
            (r#"{"muscle": "rub-125", "controller": {"kind": "pi", "kp": -3}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1}"#.into(), "controller.kp"),
            (r#"{"muscle": "rub-125", "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1}"#.into(), "needs a controller"),
            (r#"{"muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "free_vibration", "initial_deg": 5}, "duration_s": 1}"#.into(), "open loop"),
            (r#"{"muscle": "rub-125", "reference": {"kind": "static", "dp_psi": [100], "hold_s": 1}}"#.into(), "reference.dp_psi[0]"),
            (r#"{"muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}}"#.into(), "duration_s: is required"),
            (format!(r#"{{{base}, "reference": {{"kind": "step", "amplitude_deg": 5}}, "plant": {{"pressure_lag_s": "fast"}}}}"#), "invalid type"),
            (format!(r#"{{{base}, "reference": {{"kind": "step", "amplitude_deg": 5}}, "limits": {{"max_pressure_psi": 10}}}}"#), "limits.max_pressure_psi"),
            (format!(r#"{{{base}, "reference": {{"kind": "step", "amplitude_deg": 5}}, "plant": {{"kd_nm_per_rad": 0}}}}"#), "plant.kd_nm_per_rad: 0 must be above 0"),
            (format!(r#"{{{base}, "reference": {{"kind": "step", "amplitude_deg": 5}}, "plant": {{"kc_m3": -1e-4}}}}"#), "plant.kc_m3"),
        ];
        for (json, expected) in cases {
            let err = resolve(&json).expect_err(&json).to_string();
            assert!(err.contains(expected), "{json}\n  gave: {err}\n  expected: {expected}");
        }
    }

    #[test]
    fn a_rigs_model_takes_its_saved_parameters_over_its_files_and_nothing_of_the_request() {
        let file = IdentifiedParameters { kd_nm_per_rad: Some(80.0), c_nm_s_per_rad: Some(0.5), kc_m3: None };
        let saved = IdentifiedParameters { kd_nm_per_rad: Some(60.0), c_nm_s_per_rad: None, kc_m3: Some(2e-4) };
        let plant = PlantSpec::of_rig(file.overlaid(saved), Some(0.02));
        assert_eq!(
            (plant.kd_nm_per_rad, plant.c_nm_s_per_rad, plant.kc_m3, plant.pressure_lag_s),
            (Some(60.0), Some(0.5), Some(2e-4), Some(0.02))
        );
        assert_eq!(PlantSpec { noise: None, ..plant.clone() }, plant, "no other override");
        assert_eq!(PlantSpec::of_rig(IdentifiedParameters::default(), None), PlantSpec::default());
    }
}
