//! Pre-flight prediction: a dry run of the exact experiment on the simulator, classified, and the one
//! verdict the console shows from it and the linear loop analysis together. Pure and deterministic:
//! no I/O, no clock; the same configuration gives the same prediction, bit for bit.
//!
//! # Why a dry run
//!
//! [`crate::analysis`] linearizes the loop, so it cannot see the valves' flow limit or the pressure
//! saturation. Table 4.2's gains on RUB-125 have margins of 9 dB and 12.8° there, yet a 5° step
//! limit-cycles between 0° and ~10.5° at ~9 Hz: the flow limit acts as a rate limiter whose phase
//! lag closes the loop's small phase margin at large swings. Only running the nonlinear loop shows it.
//!
//! # The dry run ([`dry_run_config`])
//!
//! The given configuration (the user's description with the rig's identified parameters and lag) with
//! these forced, everything else (gains, reference, duration, rate, lag, identified Kd/c/Kc, force
//! law, P0, quantization, envelope, seed) kept:
//! - `plant.model` nonlinear (the linear model drops the force law's large-signal shape);
//! - the flow limit on: a description that switched it off gets the preset's assumed rate;
//! - `plant.noise` off (a prediction must not depend on one draw of the noise);
//! - the valves' saturation at `plant.max_pressure_pa` and the safety envelope are always part of the
//!   run (the controller and [`crate::experiment::Experiment`] apply them).
//!
//! Its cost is the simulator's plus the classifiers' (a few scalars per tick), so linear in the
//! duration; memory is fixed (the metrics accumulator, [`TRACE_MAX_POINTS`] of trace).
//!
//! # Classification ([`Outcome`]), in this order
//!
//! 1. `trips` {limit, t_s}: the run crossed the envelope (angle or pressure), with the trip reason.
//! 2. Steps, on θ, from the metrics' own detection ([`crate::metrics::SwingDetector`], so the
//!    prediction and the archived run's `settled` / `sustained_oscillation` cannot disagree). The
//!    settling band is ±2 % of the step with a floor of 3 encoder counts (0.108°):
//!    - `diverges`: θ not finite, or the swing over the last third is beyond the band and its
//!      peak-to-peak over the third's second half is more than 1.5× the first half's;
//!    - `sustained_oscillation` {amplitude_deg, frequency_hz}: over the last third, half the
//!      peak-to-peak of θ exceeds the band (so θ cannot stay in the band wherever its mean is), the
//!      up-crossings of the swing's centre (hysteresis half the band) give a consistent frequency
//!      (≥ 2 up-crossings in each half of the third, the halves' frequencies within 25 % of the
//!      whole's) and the swing is not dying away (second half's peak-to-peak ≥ 1/1.5 of the first's);
//!    - `settles` if the metrics say `settled` (θ in the band over the whole last 10 %);
//!    - `slow` otherwise: no sustained oscillation, but not within the band at the end.
//! 3. Sine, square, ramp, chirp, on the tracking error e = θr − θ through a second-order high-pass at
//!    5× the reference's frequency (1/period; the chirp's highest; none for a ramp), judged by the same
//!    detector against ±2 % of the reference's amplitude (same floor): `diverges` as above;
//!    `sustained_oscillation` when the detector finds one at ≥ 3× the reference's frequency (a
//!    square's ringing that lasts through its half-periods counts); else it tracks (`settles`).
//! 4. Free vibration and static (open loop): only `trips` or saturation are judged; else `settles`.
//!
//! Then a run that would be `settles` is `saturated` {fraction} when more than
//! [`SATURATED_FRACTION`] of its ticks had a command at a limit ([`Experiment::saturated`]) or the flow
//! limit binding ([`crate::plant::SimRig::flow_limited`]). A step that settles is judged on its ticks
//! until it settled, so the fraction does not fall as the run goes on at rest after it. Every
//! prediction also carries that `saturated_fraction`.
//!
//! A live gain change ([`predict_change`]) is dry-run from the running run's time now: its gains
//! until then, the new ones after, and its saturation judged from the change on.
//!
//! # The verdict ([`verdict`])
//!
//! `unsafe` when the linear loop is unstable (`unstable_linear`) or the dry run does not settle onto
//! the reference (`sustained_oscillation`, `diverges`, `trips_envelope`); `caution` for a small
//! margin (`small_gain_margin` below [`SMALL_GAIN_MARGIN_DB`], `small_phase_margin` below
//! [`SMALL_PHASE_MARGIN_DEG`], `high_sensitivity` for a sensitivity peak above
//! [`MAX_SENSITIVITY_PEAK`], judged on a stable linear loop), a saturated fraction above
//! [`SATURATED_FRACTION`] (`saturated`, whatever the class) or `slow`; `ok` otherwise. Reason names are
//! a contract (requests acknowledge them by name): extend, never rename.

use serde::{Deserialize, Serialize};

use crate::analysis::LoopAnalysis;
use crate::controller::Gains;
use crate::experiment::{Experiment, Sample, Status, TripReason};
use crate::metrics::{Metrics, MetricsAccumulator, Swing, TrackingSwing};
use crate::plant::PlantModel;
use crate::reference::Reference;
use crate::rig::Rig;
use crate::runner::rig_for;
use crate::spec::{ExperimentConfig, Program};
use crate::units::psi_to_pa;

/// Beyond this fraction of ticks at a limit a settling run is `saturated`, and the verdict cautions.
pub const SATURATED_FRACTION: f64 = 0.25;
/// A gain margin below this (dB) on a stable linear loop cautions (the common floor of practice).
pub const SMALL_GAIN_MARGIN_DB: f64 = 6.0;
/// A phase margin below this (degrees) on a stable linear loop cautions (the common floor of
/// practice is 30° to 45°).
pub const SMALL_PHASE_MARGIN_DEG: f64 = 30.0;
/// A sensitivity peak Ms above this on a stable linear loop cautions (the Nyquist curve passes
/// within 1/Ms of −1: a gain margin of at most 6 dB and a phase margin of at most 29°).
pub const MAX_SENSITIVITY_PEAK: f64 = 2.0;
/// Most points of a prediction's trace.
pub const TRACE_MAX_POINTS: usize = 500;
pub use crate::metrics::{TRACKING_HIGH_PASS_MULTIPLE, TRACKING_OSCILLATION_MULTIPLE};

/// What the dry run did.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(tag = "class", rename_all = "snake_case")]
pub enum Outcome {
    /// Steps: within the settling band at the end and staying there; tracking: no oscillation;
    /// open loop: completed inside the envelope.
    Settles,
    /// Still swinging beyond the band over the last third at a consistent frequency.
    SustainedOscillation { amplitude_deg: f64, frequency_hz: f64 },
    /// The swing grows through the last third (or θ stopped being finite).
    Diverges,
    /// The envelope tripped the run.
    Trips { limit: TripReason, t_s: f64 },
    /// Would settle, but more than [`SATURATED_FRACTION`] of the ticks were at a limit.
    Saturated { fraction: f64 },
    /// A step that neither oscillates nor is within the band at the end.
    Slow,
}

/// θ and θr of the dry run, downsampled to at most [`TRACE_MAX_POINTS`], keeping each bucket's
/// extremes of θ in time order.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Trace {
    pub t_s: Vec<f64>,
    pub theta_deg: Vec<f64>,
    pub theta_ref_deg: Vec<f64>,
}

/// A prediction: the class (flattened: `"class"` and its fields), the fraction of ticks at a limit,
/// the dry run's metrics and its trace.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Prediction {
    #[serde(flatten)]
    pub outcome: Outcome,
    /// Fraction of ticks with a command at a limit or the flow limit binding, 0..=1, from `from_s`.
    pub saturated_fraction: f64,
    /// The run time the dry run judges from, seconds: 0 for a launch, the run's time now for a
    /// live gain change.
    pub from_s: f64,
    pub metrics: Metrics,
    pub trace: Trace,
}

/// The configuration the dry run uses (see the module docs for what is forced).
pub fn dry_run_config(config: &ExperimentConfig) -> ExperimentConfig {
    let mut dry = config.clone();
    dry.plant.model = PlantModel::Nonlinear;
    dry.plant.noise = false;
    if dry.plant.pressure.max_rate_pa_per_s.is_none() {
        dry.plant.pressure.max_rate_pa_per_s =
            Some(psi_to_pa(config.muscle.preset().assumptions.max_pressure_rate_psi_per_s));
    }
    dry
}

/// A live gain change to dry-run: the run had `before` until `at_s` (its time now), and the
/// configuration's gains from then on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GainChange {
    pub before: Gains,
    pub at_s: f64,
}

/// Dry-runs the experiment and classifies it.
pub fn predict(config: &ExperimentConfig) -> Prediction {
    predict_from(config, None)
}

/// Dry-runs a running experiment whose gains change to the configuration's at `change.at_s`: its
/// gains until then are `change.before`, and saturation is judged from the change on (the run's
/// past is not the new gains' doing). The gains it has now stand for any earlier changes, whose
/// history the dry run does not replay. The class is still the whole run's, so a step that the new
/// gains set oscillating is judged on its last third as any step is.
pub fn predict_change(config: &ExperimentConfig, change: &GainChange) -> Prediction {
    predict_from(config, Some(change))
}

fn predict_from(config: &ExperimentConfig, change: Option<&GainChange>) -> Prediction {
    let dry = dry_run_config(config);
    let mut rig = rig_for(&dry);
    let mut experiment = Experiment::new(&dry);
    let mut metrics = MetricsAccumulator::new(&dry);
    let mut trace = TraceBuilder::new(dry.total_ticks);
    let dt = dry.dt_s();
    // Which ticks were limited, one bit each, so a settled step is judged on its transient alone.
    let mut limited = vec![0u64; (dry.total_ticks as usize).div_ceil(64).max(1)];
    let mut mark = |index: u64, at_limit: bool| {
        if at_limit && let Some(word) = limited.get_mut((index / 64) as usize) {
            *word |= 1 << (index % 64);
        }
    };
    // The tick from which the configuration's gains act (0 for a launch).
    let change_tick = change.map_or(0, |c| ((c.at_s.max(0.0) * dry.rate_hz).round() as u64).min(dry.total_ticks));
    let new_gains = match (&dry.program, change) {
        (Program::ClosedLoop { gains, .. }, Some(c)) if change_tick > 0 => {
            experiment.set_gains(c.before);
            Some(*gains)
        }
        _ => None,
    };
    let mut index = 0u64;
    let status = loop {
        if index == change_tick
            && let Some(gains) = new_gains
        {
            experiment.set_gains(gains);
        }
        let outcome = experiment.tick(&mut rig);
        let s = &outcome.sample;
        metrics.push(s);
        trace.push(s);
        let command_limited = experiment.saturated();
        if let Some(status) = outcome.ended {
            mark(index, command_limited);
            index += 1;
            break status;
        }
        rig.advance(dt);
        mark(index, command_limited || rig.flow_limited());
        index += 1;
    };
    let step_swing = metrics.step_swing();
    let tracking = metrics.tracking_swing().map(classify_tracking);
    let metrics = metrics.finish();
    let from = change_tick.min(index.saturating_sub(1));
    let to = judged_until(&dry, &metrics, index, from);
    let saturated_fraction = count_ones(&limited, from, to) as f64 / (to - from) as f64;
    let outcome = match status {
        Status::Tripped { trip } => Outcome::Trips { limit: trip.reason, t_s: trip.t_s },
        _ => match &dry.program {
            Program::ClosedLoop { reference: Reference::Step { .. }, .. } => classify_step(&metrics, step_swing),
            Program::ClosedLoop { .. } => tracking.unwrap_or(Outcome::Settles),
            Program::FreeVibration { .. } | Program::Static { .. } => Outcome::Settles,
        },
    };
    let outcome = match outcome {
        Outcome::Settles if saturated_fraction > SATURATED_FRACTION => {
            Outcome::Saturated { fraction: saturated_fraction }
        }
        other => other,
    };
    let from_s = from as f64 / dry.rate_hz;
    Prediction { outcome, saturated_fraction, from_s, metrics, trace: trace.finish() }
}

/// The end (exclusive) of the ticks a dry run's saturation is judged on, from tick `from`: a settled
/// step's until it settled, if that is after `from`; every tick to the end otherwise. At least one.
fn judged_until(dry: &ExperimentConfig, metrics: &Metrics, ticks: u64, from: u64) -> u64 {
    let settled_at = match &dry.program {
        Program::ClosedLoop { reference: Reference::Step { delay_s, .. }, .. } if metrics.settled == Some(true) => {
            metrics.settling_time_s.map(|settling_s| ((delay_s + settling_s) * dry.rate_hz).ceil() as u64)
        }
        _ => None,
    };
    let end = settled_at.filter(|&t| t > from).unwrap_or(ticks).min(ticks);
    end.max(from + 1)
}

/// How many bits of `bits` (tick i is bit i % 64 of word i / 64) are set in `from..to`.
fn count_ones(bits: &[u64], from: u64, to: u64) -> u64 {
    (from..to).filter(|&i| bits.get((i / 64) as usize).is_some_and(|w| w & (1 << (i % 64)) != 0)).count() as u64
}

/// A step's class from its metrics (`settled`, `sustained_oscillation`) and the swing they came from.
fn classify_step(metrics: &Metrics, swing: Option<Swing>) -> Outcome {
    let growing = swing.is_some_and(|w| w.beyond_band() && w.growing());
    match metrics.sustained_oscillation {
        _ if swing.is_some_and(|w| !w.finite) || growing => Outcome::Diverges,
        Some(o) => Outcome::SustainedOscillation { amplitude_deg: o.amplitude_deg, frequency_hz: o.frequency_hz },
        None if metrics.settled == Some(true) => Outcome::Settles,
        None => Outcome::Slow,
    }
}

/// A tracking run's class from the metrics' own detection of its error's swing (the archived
/// run's `sustained_oscillation` comes from the very same [`TrackingSwing`]).
fn classify_tracking(tracking: &TrackingSwing) -> Outcome {
    let Some(swing) = tracking.swing() else {
        return Outcome::Settles;
    };
    if !swing.finite || (swing.beyond_band() && swing.growing()) {
        return Outcome::Diverges;
    }
    match tracking.oscillation() {
        Some(o) => Outcome::SustainedOscillation { amplitude_deg: o.amplitude_deg, frequency_hz: o.frequency_hz },
        None => Outcome::Settles,
    }
}

/// Buckets of ⌈len / (max/2)⌉ samples, each giving its lowest and highest θ in time order.
struct TraceBuilder {
    bucket: u64,
    in_bucket: u64,
    lo: Option<Sample>,
    hi: Option<Sample>,
    trace: Trace,
}

impl TraceBuilder {
    fn new(planned_len: u64) -> TraceBuilder {
        let buckets = (TRACE_MAX_POINTS / 2) as u64;
        let bucket = planned_len.div_ceil(buckets).max(1);
        let cap = TRACE_MAX_POINTS.min(2 * planned_len as usize);
        TraceBuilder {
            bucket,
            in_bucket: 0,
            lo: None,
            hi: None,
            trace: Trace {
                t_s: Vec::with_capacity(cap),
                theta_deg: Vec::with_capacity(cap),
                theta_ref_deg: Vec::with_capacity(cap),
            },
        }
    }

    fn push(&mut self, s: &Sample) {
        if self.lo.is_none_or(|lo| s.theta_rad < lo.theta_rad) {
            self.lo = Some(*s);
        }
        if self.hi.is_none_or(|hi| s.theta_rad > hi.theta_rad) {
            self.hi = Some(*s);
        }
        self.in_bucket += 1;
        if self.in_bucket == self.bucket {
            self.flush();
        }
    }

    fn flush(&mut self) {
        let (Some(lo), Some(hi)) = (self.lo.take(), self.hi.take()) else {
            return;
        };
        self.in_bucket = 0;
        let (first, second) = if lo.seq <= hi.seq { (lo, hi) } else { (hi, lo) };
        self.emit(&first);
        if second.seq != first.seq {
            self.emit(&second);
        }
    }

    fn emit(&mut self, s: &Sample) {
        if self.trace.t_s.len() < TRACE_MAX_POINTS {
            self.trace.t_s.push(s.t_s);
            self.trace.theta_deg.push(s.theta_rad.to_degrees());
            self.trace.theta_ref_deg.push(s.theta_ref_rad.to_degrees());
        }
    }

    fn finish(mut self) -> Trace {
        self.flush();
        self.trace
    }
}

/// The console's one answer before launch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Level {
    Ok,
    Caution,
    Unsafe,
}

/// Why a verdict is what it is. The snake_case names are a contract: requests acknowledge reasons
/// by them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Reason {
    /// The linearized loop is unstable.
    UnstableLinear,
    /// The dry run still swings beyond the settling band at its end.
    SustainedOscillation,
    /// The dry run's swing grows.
    Diverges,
    /// The dry run trips the envelope.
    TripsEnvelope,
    /// More than [`SATURATED_FRACTION`] of the dry run's ticks were at a limit.
    Saturated,
    /// The dry run's step is not within the band at its end (without oscillating).
    Slow,
    /// Gain margin below [`SMALL_GAIN_MARGIN_DB`].
    SmallGainMargin,
    /// Phase margin below [`SMALL_PHASE_MARGIN_DEG`].
    SmallPhaseMargin,
    /// Sensitivity peak Ms above [`MAX_SENSITIVITY_PEAK`].
    HighSensitivity,
}

impl Reason {
    pub const ALL: [Reason; 9] = [
        Reason::UnstableLinear,
        Reason::SustainedOscillation,
        Reason::Diverges,
        Reason::TripsEnvelope,
        Reason::Saturated,
        Reason::Slow,
        Reason::SmallGainMargin,
        Reason::SmallPhaseMargin,
        Reason::HighSensitivity,
    ];

    /// The reason's name on the wire.
    pub fn as_str(self) -> &'static str {
        match self {
            Reason::UnstableLinear => "unstable_linear",
            Reason::SustainedOscillation => "sustained_oscillation",
            Reason::Diverges => "diverges",
            Reason::TripsEnvelope => "trips_envelope",
            Reason::Saturated => "saturated",
            Reason::Slow => "slow",
            Reason::SmallGainMargin => "small_gain_margin",
            Reason::SmallPhaseMargin => "small_phase_margin",
            Reason::HighSensitivity => "high_sensitivity",
        }
    }

    /// Looks a reason up by its wire name.
    pub fn from_name(name: &str) -> Option<Reason> {
        Reason::ALL.into_iter().find(|r| r.as_str() == name)
    }

    /// The level this reason alone calls for.
    pub fn level(self) -> Level {
        match self {
            Reason::UnstableLinear | Reason::SustainedOscillation | Reason::Diverges | Reason::TripsEnvelope => {
                Level::Unsafe
            }
            Reason::Saturated
            | Reason::Slow
            | Reason::SmallGainMargin
            | Reason::SmallPhaseMargin
            | Reason::HighSensitivity => Level::Caution,
        }
    }
}

/// The verdict and every reason for it, in [`Reason::ALL`]'s order.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Verdict {
    pub verdict: Level,
    pub reasons: Vec<Reason>,
}

/// Combines the linear loop's analysis and the dry run's prediction into one verdict (rules in the
/// module docs).
pub fn verdict(analysis: &LoopAnalysis, prediction: &Prediction) -> Verdict {
    let mut reasons = Vec::new();
    if !analysis.stable {
        reasons.push(Reason::UnstableLinear);
    }
    match prediction.outcome {
        Outcome::SustainedOscillation { .. } => reasons.push(Reason::SustainedOscillation),
        Outcome::Diverges => reasons.push(Reason::Diverges),
        Outcome::Trips { .. } => reasons.push(Reason::TripsEnvelope),
        Outcome::Slow => reasons.push(Reason::Slow),
        Outcome::Settles | Outcome::Saturated { .. } => {}
    }
    if prediction.saturated_fraction > SATURATED_FRACTION {
        reasons.push(Reason::Saturated);
    }
    if analysis.stable {
        if analysis.gain_margin_db.is_some_and(|gm| gm < SMALL_GAIN_MARGIN_DB) {
            reasons.push(Reason::SmallGainMargin);
        }
        if analysis.phase_margin_deg.is_some_and(|pm| pm < SMALL_PHASE_MARGIN_DEG) {
            reasons.push(Reason::SmallPhaseMargin);
        }
        if analysis.sensitivity_peak.is_some_and(|ms| ms > MAX_SENSITIVITY_PEAK) {
            reasons.push(Reason::HighSensitivity);
        }
    }
    reasons.sort();
    let verdict = reasons.iter().map(|r| r.level()).max().unwrap_or(Level::Ok);
    Verdict { verdict, reasons }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::analysis::analyze;
    use crate::spec::ExperimentSpec;

    fn config(json: &str) -> ExperimentConfig {
        serde_json::from_str::<ExperimentSpec>(json).expect(json).resolve().expect(json)
    }

    /// A settled step's saturation is judged on its transient: the same 5° step has the same
    /// fraction and the same verdict however long the run goes on at rest after it settles.
    #[test]
    fn a_settled_steps_saturation_does_not_depend_on_how_long_it_rests_after() {
        let step = |duration_s: f64| {
            config(&format!(
                r#"{{"muscle": "rub-125", "controller": {{"kind": "pi"}},
                    "reference": {{"kind": "step", "amplitude_deg": 5}}, "duration_s": {duration_s}}}"#
            ))
        };
        let judged: Vec<(f64, Verdict)> = [2.0, 3.0, 6.0]
            .into_iter()
            .map(|d| {
                let c = step(d);
                let p = predict(&c);
                assert_eq!(p.metrics.settled, Some(true), "{d} s: the step settles");
                (p.saturated_fraction, verdict(&analyze(&c), &p))
            })
            .collect();
        for pair in judged.windows(2) {
            assert!((pair[0].0 - pair[1].0).abs() < 1e-9, "{judged:?}");
            assert_eq!(pair[0].1, pair[1].1, "{judged:?}");
        }
        assert!(judged[0].0 > 0.0, "the valves do saturate during the step: {judged:?}");
    }

    fn gains_of(c: &ExperimentConfig) -> Gains {
        let Program::ClosedLoop { gains, .. } = c.program else { panic!("closed loop") };
        gains
    }

    /// A change to the gains the run already has is the launch's dry run, bit for bit, save that
    /// its saturation is judged from the change on.
    #[test]
    fn a_change_to_the_same_gains_runs_as_the_launch_did() {
        let c = config(
            r#"{"muscle": "am-02", "controller": {"kind": "pi"}, "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 2}, "duration_s": 4}"#,
        );
        let launch = predict(&c);
        let change = predict_change(&c, &GainChange { before: gains_of(&c), at_s: 1.5 });
        assert_eq!(change.trace, launch.trace);
        assert_eq!(change.metrics, launch.metrics);
        assert_eq!(std::mem::discriminant(&change.outcome), std::mem::discriminant(&launch.outcome));
        assert_eq!((launch.from_s, change.from_s), (0.0, 1.5));
        assert_eq!(predict_change(&c, &GainChange { before: gains_of(&c), at_s: 0.0 }), launch);
    }

    /// The dry run of a change follows the run's own gains until its time now and the new ones
    /// after: θ is the old gains' until then and parts from it after.
    #[test]
    fn a_live_change_is_dry_run_from_the_runs_time_now() {
        let written = |kp: f64| {
            config(&format!(
                r#"{{"muscle": "am-02", "controller": {{"kind": "pi", "kp": {kp}}},
                    "reference": {{"kind": "sine", "amplitude_deg": 5, "period_s": 2}}, "duration_s": 4}}"#
            ))
        };
        let (old, new) = (written(65.0), written(400.0));
        let before = predict(&old);
        let change = predict_change(&new, &GainChange { before: gains_of(&old), at_s: 2.0 });
        let from_start = predict(&new);
        let split = before.trace.t_s.iter().position(|&t| t >= 1.9).expect("a point before the change");
        assert_eq!(change.trace.theta_deg[..split], before.trace.theta_deg[..split], "the old gains until the change");
        assert_ne!(change.trace.theta_deg[..split], from_start.trace.theta_deg[..split], "not the new gains' start");
        let after = |p: &Prediction| p.trace.theta_deg.last().copied().unwrap_or_default();
        assert_ne!(after(&change), after(&before), "the new gains act after the change");
    }

    /// A step whose valves saturate while it moves is `saturated` from its start, but a change of
    /// gains once it rests is judged on what follows the change.
    #[test]
    fn a_change_is_not_blamed_for_the_saturation_before_it() {
        let c = config(
            r#"{"muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 10}, "duration_s": 4}"#,
        );
        let launch = predict(&c);
        assert!(launch.saturated_fraction > SATURATED_FRACTION, "the launch saturates: {launch:?}");
        let change = predict_change(&c, &GainChange { before: gains_of(&c), at_s: 3.0 });
        assert!(
            change.saturated_fraction < SATURATED_FRACTION,
            "at rest after the change: {}",
            change.saturated_fraction
        );
        assert_eq!(change.outcome, Outcome::Settles);
    }

    /// Table 4.1's RUB-125 gains with a 1 ms valve lag: margins of about 5 dB and 9° are stable but
    /// far below practice, and the verdict says so with each reason.
    #[test]
    fn margins_below_practice_caution_with_each_reason() {
        let c = config(
            r#"{"muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5},
                "duration_s": 3, "plant": {"pressure_lag_s": 0.001}}"#,
        );
        let a = analyze(&c);
        assert!(a.stable, "{a:?}");
        let v = verdict(&a, &predict(&c));
        assert!(v.verdict >= Level::Caution, "{v:?} for {a:?}");
        for reason in [Reason::SmallGainMargin, Reason::SmallPhaseMargin, Reason::HighSensitivity] {
            assert!(v.reasons.contains(&reason), "{reason:?} missing from {v:?} for {a:?}");
        }
    }

    #[test]
    fn the_dry_run_forces_the_nonlinear_flow_limited_noiseless_plant_and_keeps_the_rest() {
        let c = config(
            r#"{"muscle": "am-02", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 3},
                "duration_s": 2, "seed": 9, "plant": {"model": "linear", "flow_limit": false, "noise": true,
                "pressure_lag_s": 0.004, "kd_nm_per_rad": 30}}"#,
        );
        let dry = dry_run_config(&c);
        assert_eq!(dry.plant.model, PlantModel::Nonlinear);
        assert!(!dry.plant.noise);
        let rate = psi_to_pa(crate::muscle::MuscleId::Am02.preset().assumptions.max_pressure_rate_psi_per_s);
        assert_eq!(dry.plant.pressure.max_rate_pa_per_s, Some(rate));
        assert_eq!((dry.plant.pressure.lag_s, dry.plant.kd_nm_per_rad, dry.plant.seed), (0.004, 30.0, 9));
        assert_eq!((&dry.program, dry.envelope, dry.total_ticks), (&c.program, c.envelope, c.total_ticks));
    }

    #[test]
    fn the_trace_keeps_extremes_within_its_cap() {
        let c = config(
            r#"{"muscle": "rub-125", "controller": {"kind": "pi_ff"}, "reference": {"kind": "step", "amplitude_deg": 5},
                "duration_s": 3}"#,
        );
        let p = predict(&c);
        let t = &p.trace;
        assert!(t.t_s.len() <= TRACE_MAX_POINTS && t.t_s.len() > TRACE_MAX_POINTS - 10, "{}", t.t_s.len());
        assert!(t.t_s.windows(2).all(|w| w[0] < w[1]), "time order");
        assert_eq!((t.theta_deg.len(), t.theta_ref_deg.len()), (t.t_s.len(), t.t_s.len()));
        let run = crate::runner::simulate(&dry_run_config(&c));
        let max = run.samples.iter().map(|s| s.theta_rad.to_degrees()).fold(f64::MIN, f64::max);
        let min = run.samples.iter().map(|s| s.theta_rad.to_degrees()).fold(f64::MAX, f64::min);
        assert_eq!(t.theta_deg.iter().copied().fold(f64::MIN, f64::max), max);
        assert_eq!(t.theta_deg.iter().copied().fold(f64::MAX, f64::min), min);
        // A short run is kept whole.
        let short = config(
            r#"{"muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 1},
                "duration_s": 0.2}"#,
        );
        assert_eq!(predict(&short).trace.t_s.len(), 200);
    }

    #[test]
    fn reasons_have_stable_names_and_round_trip() {
        for r in Reason::ALL {
            assert_eq!(serde_json::to_value(r).unwrap(), serde_json::Value::from(r.as_str()));
            assert_eq!(Reason::from_name(r.as_str()), Some(r));
            assert_eq!(serde_json::from_value::<Reason>(r.as_str().into()).unwrap(), r);
        }
    }

    #[test]
    fn the_json_shape_flattens_the_class() {
        let c = config(
            r#"{"muscle": "rub-125", "controller": {"kind": "pi_ff"}, "reference": {"kind": "step", "amplitude_deg": 5},
                "duration_s": 4}"#,
        );
        let p = predict(&c);
        let v = serde_json::to_value(&p).unwrap();
        assert_eq!(v["class"], "sustained_oscillation", "{}", v["class"]);
        assert!(v["amplitude_deg"].is_f64() && v["frequency_hz"].is_f64() && v["saturated_fraction"].is_f64());
        assert!(v["metrics"]["sustained_oscillation"]["frequency_hz"].is_f64());
        assert_eq!(v["metrics"]["settled"], false);
        assert!(v["trace"]["t_s"].is_array() && v["trace"]["theta_ref_deg"].is_array());
        let verdict = verdict(&analyze(&c), &p);
        let v = serde_json::to_value(&verdict).unwrap();
        assert_eq!(v["verdict"], "unsafe");
        assert!(v["reasons"].as_array().unwrap().contains(&"sustained_oscillation".into()), "{v}");
    }

    #[test]
    fn open_loop_programs_settle_or_trip() {
        let free = config(
            r#"{"muscle": "rub-125", "reference": {"kind": "free_vibration", "initial_deg": 8}, "duration_s": 2}"#,
        );
        assert_eq!(predict(&free).outcome, Outcome::Settles);
        let narrow = config(
            r#"{"muscle": "rub-125", "reference": {"kind": "static", "dp_psi": [16], "hold_s": 1},
                "limits": {"max_angle_deg": 1}}"#,
        );
        let p = predict(&narrow);
        assert!(
            matches!(p.outcome, Outcome::Trips { limit: TripReason::AngleLimit, t_s } if t_s > 0.0),
            "{:?}",
            p.outcome
        );
        assert_eq!(verdict(&analyze(&narrow), &p).verdict, Level::Unsafe);
    }
}
