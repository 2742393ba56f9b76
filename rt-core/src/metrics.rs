//! Metrics of a recorded run, computed from what the rig measured (encoder angle), never from the
//! simulator's hidden state, so they mean the same on hardware.
//!
//! - Steps: `delay_s` (reference step to 50 % of the amplitude), `rise_time_s` (10 % to 90 %),
//!   `overshoot_pct` (peak beyond the amplitude, % of it), `settling_time_s` (from the step until θ
//!   stays within ±2 % of the amplitude; absent if it never does), `steady_state_error_deg` (θr minus
//!   the mean θ over the last 10 % of the run).
//! - Steps, honestly: `settled` (θ stays within the settling band, ±2 % of the step with a floor of
//!   [`SETTLING_BAND_FLOOR_COUNTS`] encoder counts, over the whole last 10 % of the record, and no
//!   sustained oscillation) and `sustained_oscillation` (amplitude and frequency, when the last third
//!   still swings beyond that band at a consistent frequency without dying away; see
//!   [`SwingDetector`], the code the pre-flight prediction shares, so a prediction and the archived
//!   run's badge cannot disagree).
//! - Tracking (sine, square, ramp, chirp): `max_error_deg` and `rms_error_deg` after the first period
//!   (sine, square), after the delay (ramp) or over the whole run (chirp); for sines also
//!   `phase_lag_s` and `amplitude_ratio` of θ against θr at the reference frequency, from their Fourier
//!   coefficients over whole periods after the first.
//! - Tracking, honestly: `sustained_oscillation` when the error, high-passed above the reference's
//!   frequency, keeps swinging over the last third at ≥ 3× the reference's frequency
//!   ([`TrackingSwing`], also the pre-flight prediction's), so a sine that rings at 8.5 Hz is not
//!   listed as a plain completed run.
//! - Every run: `max_speed_rad_s`, the peak |dθ/dt| from a central difference over ±10 ms, wide enough
//!   that one encoder count (0.63 mrad) moves it by at most 0.031 rad/s.
//!
//! One implementation, streaming: [`MetricsAccumulator`] takes the samples one by one in memory
//! independent of the run's length; [`compute`] feeds it a slice.

use std::f64::consts::{PI, TAU};

use serde::Serialize;

use crate::experiment::Sample;
use crate::reference::Reference;
use crate::spec::{ExperimentConfig, Program};

/// Metrics of one run; those that do not apply are absent.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Metrics {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub delay_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rise_time_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub overshoot_pct: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub settling_time_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub steady_state_error_deg: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_speed_rad_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_error_deg: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rms_error_deg: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub phase_lag_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub amplitude_ratio: Option<f64>,
    /// Steps: θ within the settling band over the whole last 10 % of the record and no sustained
    /// oscillation.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub settled: Option<bool>,
    /// Steps: the last third still swings beyond the settling band at a consistent frequency.
    /// Tracking (sine, square, ramp, chirp): the error, high-passed above the reference's frequency,
    /// does so at ≥ 3× the reference's frequency (see [`TrackingSwing`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sustained_oscillation: Option<Oscillation>,
}

/// A sustained oscillation: half its peak-to-peak and its dominant frequency.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Oscillation {
    /// Half the peak-to-peak of the swing over the window, degrees.
    pub amplitude_deg: f64,
    /// Dominant frequency from the swing's up-crossings of its centre, Hz.
    pub frequency_hz: f64,
}

/// Half-width of the settling band as a fraction of the step (or reference amplitude): ±2 %.
pub const SETTLING_BAND_FRACTION: f64 = 0.02;
/// Floor of the settling band's half-width in encoder counts (3 × 0.036° = 0.108°): a quantized
/// reading dithers by a count about any rest, and a 2 % band of a small step is narrower than that.
pub const SETTLING_BAND_FLOOR_COUNTS: f64 = 3.0;
/// A swing whose peak-to-peak over the window's second half is more than this many times the first
/// half's is growing; less than its inverse, dying away.
pub const SWING_GROWTH_RATIO: f64 = 1.5;
/// The two halves of the window must each show at least this many up-crossings ...
pub const MIN_UP_CROSSINGS_PER_HALF: u64 = 2;
/// ... and their frequencies must agree within this fraction of the whole window's.
pub const FREQUENCY_TOLERANCE: f64 = 0.25;

/// The settling band's half-width for a step (or reference) of `amplitude_rad`.
pub fn settling_band_rad(amplitude_rad: f64) -> f64 {
    (SETTLING_BAND_FRACTION * amplitude_rad.abs()).max(SETTLING_BAND_FLOOR_COUNTS * crate::muscle::ENCODER_COUNT_RAD)
}

/// First sample index of the window a [`SwingDetector`] watches in a record of `len`: the last third.
pub fn swing_window_from(len: u64) -> u64 {
    len - len / 3
}

/// What a [`SwingDetector`] saw over its window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Swing {
    /// Half the peak-to-peak over the window, in the signal's unit (rad).
    pub amplitude: f64,
    /// The dominant frequency, Hz, if the up-crossings give a consistent one (see
    /// [`SwingDetector`]).
    pub frequency_hz: Option<f64>,
    /// Peak-to-peak over the window's second half over that of its first (1 when both are 0).
    pub growth: f64,
    /// The band the swing is judged against (half-width).
    pub band: f64,
    /// Every value in the window was finite.
    pub finite: bool,
}

impl Swing {
    /// The swing cannot fit in the band, wherever its mean lies.
    pub fn beyond_band(&self) -> bool {
        !self.finite || self.amplitude > self.band
    }

    pub fn growing(&self) -> bool {
        !self.finite || self.growth > SWING_GROWTH_RATIO
    }

    pub fn dying_away(&self) -> bool {
        self.finite && self.growth < 1.0 / SWING_GROWTH_RATIO
    }

    /// Beyond the band at a consistent frequency and not dying away.
    pub fn sustained(&self) -> Option<Oscillation> {
        if !self.finite || !self.beyond_band() || self.dying_away() {
            return None;
        }
        self.frequency_hz.map(|f| Oscillation { amplitude_deg: self.amplitude.to_degrees(), frequency_hz: f })
    }
}

/// Watches one signal over the last third of a record of planned length (indices
/// [`swing_window_from`]`(len)..len`) in fixed memory: its extremes over each half of the window, and
/// its up-crossings of the window's running centre (the midpoint of the extremes so far) with a
/// hysteresis of half the band, so a one-count dither never counts. The frequency is
/// (up-crossings − 1) / (time from the first to the last); it is *consistent* when each half of
/// the window has at least [`MIN_UP_CROSSINGS_PER_HALF`] up-crossings and the halves' frequencies
/// agree within [`FREQUENCY_TOLERANCE`] of the whole's. A record cut short before its planned end
/// reports the part of the window it reached.
#[derive(Debug, Clone)]
pub struct SwingDetector {
    band: f64,
    from: u64,
    mid: u64,
    min: [f64; 2],
    max: [f64; 2],
    /// +1 above the centre + hysteresis, −1 below the centre − hysteresis, 0 not yet either.
    side: i8,
    /// Up-crossings per half: (count, first time, last time).
    ups: [(u64, f64, f64); 2],
    seen: u64,
    finite: bool,
}

impl SwingDetector {
    /// A detector judging against a band of half-width `band` over the last third of `planned_len`.
    pub fn new(band: f64, planned_len: u64) -> SwingDetector {
        let from = swing_window_from(planned_len);
        SwingDetector {
            band,
            from,
            mid: from + (planned_len - from) / 2,
            min: [f64::INFINITY; 2],
            max: [f64::NEG_INFINITY; 2],
            side: 0,
            ups: [(0, 0.0, 0.0); 2],
            seen: 0,
            finite: true,
        }
    }

    /// Takes the signal's value `x` at sample `index` (time `t_s`).
    #[inline]
    pub fn push(&mut self, index: u64, t_s: f64, x: f64) {
        if index < self.from {
            return;
        }
        if !x.is_finite() {
            self.finite = false;
            return;
        }
        self.seen += 1;
        let half = usize::from(index >= self.mid);
        self.min[half] = self.min[half].min(x);
        self.max[half] = self.max[half].max(x);
        let centre = 0.5 * (self.min[0].min(self.min[1]) + self.max[0].max(self.max[1]));
        let hysteresis = 0.5 * self.band;
        if x > centre + hysteresis {
            if self.side < 0 {
                let ups = &mut self.ups[half];
                if ups.0 == 0 {
                    ups.1 = t_s;
                }
                ups.0 += 1;
                ups.2 = t_s;
            }
            self.side = 1;
        } else if x < centre - hysteresis {
            self.side = -1;
        }
    }

    /// What the window showed; `None` if no sample reached it.
    pub fn finish(&self) -> Option<Swing> {
        if self.seen == 0 {
            return (!self.finite).then_some(Swing {
                amplitude: f64::INFINITY,
                frequency_hz: None,
                growth: f64::INFINITY,
                band: self.band,
                finite: false,
            });
        }
        let lo = self.min[0].min(self.min[1]);
        let hi = self.max[0].max(self.max[1]);
        let pp = |h: usize| if self.max[h] >= self.min[h] { self.max[h] - self.min[h] } else { 0.0 };
        let growth = match (pp(0), pp(1)) {
            (a, b) if a == 0.0 && b == 0.0 => 1.0,
            (a, b) => b / a,
        };
        let [(n0, first0, last0), (n1, first1, last1)] = self.ups;
        let rate = |n: u64, first: f64, last: f64| (n >= 2 && last > first).then(|| (n - 1) as f64 / (last - first));
        let first = if n0 > 0 { first0 } else { first1 };
        let last = if n1 > 0 { last1 } else { last0 };
        let whole = rate(n0 + n1, first, last);
        let frequency_hz = match (whole, rate(n0, first0, last0), rate(n1, first1, last1)) {
            (Some(f), Some(f0), Some(f1))
                if n0 >= MIN_UP_CROSSINGS_PER_HALF
                    && n1 >= MIN_UP_CROSSINGS_PER_HALF
                    && (f0 - f1).abs() <= FREQUENCY_TOLERANCE * f =>
            {
                Some(f)
            }
            _ => None,
        };
        Some(Swing { amplitude: 0.5 * (hi - lo), frequency_hz, growth, band: self.band, finite: self.finite })
    }
}

/// Tracking: the error's high-pass corner, in multiples of the reference's frequency.
pub const TRACKING_HIGH_PASS_MULTIPLE: f64 = 5.0;
/// Tracking: an oscillation counts at or above this multiple of the reference's frequency.
pub const TRACKING_OSCILLATION_MULTIPLE: f64 = 3.0;

/// A tracking run's (sine, square, ramp, chirp) oscillation, in fixed memory: the tracking error
/// e = θr − θ through a second-order high-pass at [`TRACKING_HIGH_PASS_MULTIPLE`] × the reference's
/// frequency (1/period; the chirp's highest; none for a ramp), so the error a lagging loop makes at
/// the reference's own frequency is filtered out and a loop's own oscillation is left, into a
/// [`SwingDetector`] against ±2 % of the reference's amplitude (with the floor). It oscillates when
/// the detector finds a sustained swing at ≥ [`TRACKING_OSCILLATION_MULTIPLE`] × the reference's
/// frequency (a square's ringing that lasts through its half-periods counts). The archived run's
/// `sustained_oscillation` and the pre-flight prediction both come from here.
#[derive(Debug, Clone)]
pub struct TrackingSwing {
    detector: SwingDetector,
    reference_hz: f64,
    /// Each first-order stage's coefficient τ/(τ + dt), 1 for no high-pass; its last input and output.
    a: f64,
    stages: [(f64, f64); 2],
    started: bool,
}

impl TrackingSwing {
    /// The detector for a tracking `reference` at a tick of `dt_s`, over the last third of
    /// `planned_len` samples; `None` for a step or no reference.
    pub fn new(reference: Reference, dt_s: f64, planned_len: u64) -> Option<TrackingSwing> {
        let (amplitude, reference_hz) = match reference {
            Reference::Sine { amplitude_rad, period_s, .. } | Reference::Square { amplitude_rad, period_s } => {
                (amplitude_rad, 1.0 / period_s)
            }
            Reference::Chirp { amplitude_rad, f0_hz, f1_hz, .. } => (amplitude_rad, f0_hz.max(f1_hz)),
            Reference::Ramp { amplitude_rad, .. } => (amplitude_rad, 0.0),
            Reference::Step { .. } | Reference::Zero => return None,
        };
        let a = if reference_hz > 0.0 {
            let tau = 1.0 / (TAU * TRACKING_HIGH_PASS_MULTIPLE * reference_hz);
            tau / (tau + dt_s)
        } else {
            1.0
        };
        Some(TrackingSwing {
            detector: SwingDetector::new(settling_band_rad(amplitude), planned_len),
            reference_hz,
            a,
            stages: [(0.0, 0.0); 2],
            started: false,
        })
    }

    /// Takes sample number `index` (from 0).
    pub fn push(&mut self, index: u64, s: &Sample) {
        let mut x = s.error_rad;
        if self.a < 1.0 {
            if !self.started {
                self.stages = [(x, 0.0), (0.0, 0.0)];
                self.started = true;
            }
            for (last_in, last_out) in &mut self.stages {
                let y = self.a * (*last_out + x - *last_in);
                (*last_in, *last_out) = (x, y);
                x = y;
            }
        }
        self.detector.push(index, s.t_s, x);
    }

    /// The high-passed error's swing over the last third; `None` before the window.
    pub fn swing(&self) -> Option<Swing> {
        self.detector.finish()
    }

    /// The loop's own sustained oscillation, at ≥ [`TRACKING_OSCILLATION_MULTIPLE`] × the
    /// reference's frequency; `None` when it tracks (or diverges: see [`Swing::growing`]).
    pub fn oscillation(&self) -> Option<Oscillation> {
        let swing = self.swing()?;
        if !swing.finite || (swing.beyond_band() && swing.growing()) {
            return None;
        }
        swing.sustained().filter(|o| o.frequency_hz >= TRACKING_OSCILLATION_MULTIPLE * self.reference_hz)
    }
}

/// Half-width of the speed estimator's window, seconds.
pub const SPEED_WINDOW_S: f64 = 0.010;

/// Most θ values a [`MetricsAccumulator`] keeps for a run that ends before its planned length (the
/// steady-state error is the mean over the last 10 % of what was recorded): 65,536 (512 KiB).
pub const TAIL_RING_CAP: usize = 1 << 16;

/// Computes the metrics that apply to the run's program: every sample through one
/// [`MetricsAccumulator`] told the record's length.
pub fn compute(config: &ExperimentConfig, samples: &[Sample]) -> Metrics {
    let mut acc = MetricsAccumulator::with_len(config, samples.len() as u64);
    samples.iter().for_each(|s| acc.push(s));
    acc.finish()
}

/// Peak |dθ/dt| by central differences over ±[`SPEED_WINDOW_S`].
pub fn max_speed_rad_s(samples: &[Sample], dt_s: f64) -> Option<f64> {
    let mut peak = SpeedPeak::new(dt_s);
    samples.iter().for_each(|s| peak.push(s.theta_rad));
    peak.peak
}

/// (phase lag in seconds, amplitude ratio) of θ against θr at 1/period, over whole periods after the
/// first. None if less than one whole period follows the first.
pub fn phase_and_ratio(samples: &[Sample], period_s: f64) -> Option<(f64, f64)> {
    let mut sums = PhaseSums::new(period_s);
    samples.iter().for_each(|s| sums.push(s));
    sums.finish()
}

/// The metrics of a run computed as its samples arrive (in time order), in memory fixed by the
/// configuration, never by the run's length: the speed window (2 × [`SPEED_WINDOW_S`] of θ), a few
/// scalars per metric, and for steps a ring of at most [`TAIL_RING_CAP`] θ values.
///
/// What depends on the run's end is decided up front from the planned number of samples (the
/// configuration's `total_ticks`, or the length given to [`MetricsAccumulator::with_len`]): the
/// steady-state error sums θ from the first sample of the last 10 %. A record of another length is
/// still exact while its last 10 % fits the ring (any run planned for at most 655,360 samples, and
/// any shorter record of a longer one); beyond that its steady-state error is the mean θ over the last
/// [`TAIL_RING_CAP`] samples. The sine's whole periods after the first are kept as sums per
/// period boundary, so a record cut short anywhere gives the batch formulas' answer.
///
/// [`compute`] is this accumulator over a slice: the results are the same, bit for bit.
#[derive(Debug, Clone)]
pub struct MetricsAccumulator {
    speed: SpeedPeak,
    kind: Kind,
    pushed: u64,
}

#[derive(Debug, Clone)]
enum Kind {
    /// Open-loop programs: speed only.
    None,
    Step(StepState),
    Tracking(TrackingError, Option<PhaseSums>, Option<TrackingSwing>),
}

impl MetricsAccumulator {
    /// An accumulator for a run of the configuration's planned length (`total_ticks` samples).
    pub fn new(config: &ExperimentConfig) -> MetricsAccumulator {
        MetricsAccumulator::with_len(config, config.total_ticks)
    }

    /// An accumulator for a record of `len` samples (a run that ended early, read back whole).
    pub fn with_len(config: &ExperimentConfig, len: u64) -> MetricsAccumulator {
        let kind = match config.program {
            Program::ClosedLoop { reference, .. } => {
                let swing = TrackingSwing::new(reference, config.dt_s(), len);
                match reference {
                    Reference::Step { amplitude_rad, delay_s } => {
                        Kind::Step(StepState::new(amplitude_rad, delay_s, len))
                    }
                    Reference::Sine { period_s, .. } => {
                        Kind::Tracking(TrackingError::new(period_s), Some(PhaseSums::new(period_s)), swing)
                    }
                    Reference::Square { period_s, .. } => Kind::Tracking(TrackingError::new(period_s), None, swing),
                    Reference::Ramp { delay_s, .. } => Kind::Tracking(TrackingError::new(delay_s), None, swing),
                    Reference::Chirp { .. } | Reference::Zero => Kind::Tracking(TrackingError::new(0.0), None, swing),
                }
            }
            Program::FreeVibration { .. } | Program::Static { .. } => Kind::None,
        };
        MetricsAccumulator { speed: SpeedPeak::new(config.dt_s()), kind, pushed: 0 }
    }

    /// Takes the run's next sample.
    pub fn push(&mut self, s: &Sample) {
        self.speed.push(s.theta_rad);
        match &mut self.kind {
            Kind::None => {}
            Kind::Step(step) => step.push(s, self.pushed),
            Kind::Tracking(errors, phase, swing) => {
                errors.push(s);
                if let Some(phase) = phase {
                    phase.push(s);
                }
                if let Some(swing) = swing {
                    swing.push(self.pushed, s);
                }
            }
        }
        self.pushed += 1;
    }

    /// Samples taken so far.
    pub fn pushed(&self) -> u64 {
        self.pushed
    }

    /// For steps, the swing of θ over the last third so far (what `settled` and
    /// `sustained_oscillation` are decided from); `None` for other programs or before the window.
    pub fn step_swing(&self) -> Option<Swing> {
        match &self.kind {
            Kind::Step(step) => step.swing(),
            _ => None,
        }
    }

    /// For tracking runs, the detector of the error's oscillation (what `sustained_oscillation` is
    /// decided from); `None` for steps and open-loop programs.
    pub fn tracking_swing(&self) -> Option<&TrackingSwing> {
        match &self.kind {
            Kind::Tracking(_, _, swing) => swing.as_ref(),
            _ => None,
        }
    }

    /// The metrics of the samples taken.
    pub fn finish(self) -> Metrics {
        let mut m = Metrics { max_speed_rad_s: self.speed.peak, ..Metrics::default() };
        match self.kind {
            Kind::None => {}
            Kind::Step(step) => step.finish(&mut m, self.pushed),
            Kind::Tracking(errors, phase, swing) => {
                errors.finish(&mut m);
                m.sustained_oscillation = swing.and_then(|w| w.oscillation());
                if let Some(phase) = phase {
                    let (lag, ratio) = phase.finish().unzip();
                    m.phase_lag_s = lag;
                    m.amplitude_ratio = ratio;
                }
            }
        }
        m
    }
}

/// Peak of |θ[k] − θ[k − 2w]| / (2w·dt) over a ring of the last 2w values of θ.
#[derive(Debug, Clone)]
struct SpeedPeak {
    ring: Vec<f64>,
    span: f64,
    seen: u64,
    peak: Option<f64>,
}

impl SpeedPeak {
    fn new(dt_s: f64) -> SpeedPeak {
        let w = ((SPEED_WINDOW_S / dt_s).round() as usize).max(1);
        SpeedPeak { ring: vec![0.0; 2 * w], span: 2.0 * w as f64 * dt_s, seen: 0, peak: None }
    }

    fn push(&mut self, theta: f64) {
        let i = (self.seen % self.ring.len() as u64) as usize;
        if self.seen >= self.ring.len() as u64 {
            let v = ((theta - self.ring[i]) / self.span).abs();
            self.peak = Some(self.peak.map_or(v, |p| p.max(v)));
        }
        self.ring[i] = theta;
        self.seen += 1;
    }
}

/// Step metrics: first crossings, peak, the last excursion outside ±2 %, and the mean θ of the last
/// 10 % of the record.
#[derive(Debug, Clone)]
struct StepState {
    amplitude: f64,
    delay_s: f64,
    t10: Option<f64>,
    t50: Option<f64>,
    t90: Option<f64>,
    /// Peak θ in fractions of the step.
    peak: f64,
    /// Whether a sample after the step was outside ±2 %, and the time of the first sample inside
    /// after the last one outside.
    outside_seen: bool,
    settled_at: Option<f64>,
    /// The planned record's length and the sum of θ from its last 10 %.
    planned_len: u64,
    tail_from: u64,
    tail_sum: f64,
    /// The last θ values, oldest first from `ring_next` once full.
    ring: Vec<f64>,
    ring_cap: usize,
    ring_next: usize,
    /// The settling band (with its floor), the index of the last sample outside it (before the step
    /// counts as outside), and the swing of the last third.
    band: f64,
    last_outside: Option<u64>,
    swing: SwingDetector,
}

/// Samples in the last 10 % of a record of `len` (at least one).
fn tail_len(len: u64) -> u64 {
    (len / 10).max(1)
}

impl StepState {
    fn new(amplitude: f64, delay_s: f64, planned_len: u64) -> StepState {
        let ring_cap = tail_len(planned_len).min(TAIL_RING_CAP as u64) as usize;
        StepState {
            amplitude,
            delay_s,
            t10: None,
            t50: None,
            t90: None,
            peak: f64::NEG_INFINITY,
            outside_seen: false,
            settled_at: None,
            planned_len,
            tail_from: planned_len.saturating_sub(tail_len(planned_len)),
            // −0.0 is the identity of +, as in `Iterator::sum`.
            tail_sum: -0.0,
            ring: Vec::with_capacity(ring_cap),
            ring_cap,
            ring_next: 0,
            band: settling_band_rad(amplitude),
            last_outside: None,
            swing: SwingDetector::new(settling_band_rad(amplitude), planned_len),
        }
    }

    /// Takes sample number `index` (from 0).
    fn push(&mut self, s: &Sample, index: u64) {
        if index >= self.tail_from {
            self.tail_sum += s.theta_rad;
        }
        if self.ring.len() < self.ring_cap {
            self.ring.push(s.theta_rad);
        } else if self.ring_cap > 0 {
            self.ring[self.ring_next] = s.theta_rad;
            self.ring_next = (self.ring_next + 1) % self.ring_cap;
        }
        // NaN counts as outside.
        let inside = (s.theta_rad - self.amplitude).abs() <= self.band;
        if s.t_s < self.delay_s || !inside {
            self.last_outside = Some(index);
        }
        self.swing.push(index, s.t_s, s.theta_rad);
        if s.t_s >= self.delay_s {
            self.push_after_step(s);
        }
    }

    /// (settled, sustained oscillation) of a record of `len` samples.
    fn verdict(&self, len: u64) -> (bool, Option<Oscillation>) {
        let sustained = self.swing.finish().and_then(|w| w.sustained());
        let tail_inside = self.last_outside.is_none_or(|i| i < len - tail_len(len));
        (tail_inside && sustained.is_none(), sustained)
    }

    /// The swing of the last third (what the prediction classifies on).
    fn swing(&self) -> Option<Swing> {
        self.swing.finish()
    }

    fn push_after_step(&mut self, s: &Sample) {
        // Work in "fraction of the step" so negative steps read the same.
        let frac = s.theta_rad / self.amplitude;
        let t = s.t_s - self.delay_s;
        for (level, first) in [(0.1, &mut self.t10), (0.5, &mut self.t50), (0.9, &mut self.t90)] {
            if first.is_none() && frac >= level {
                *first = Some(t);
            }
        }
        self.peak = f64::max(self.peak, frac);
        if (frac - 1.0).abs() > 0.02 {
            self.outside_seen = true;
            self.settled_at = None;
        } else if self.outside_seen && self.settled_at.is_none() {
            self.settled_at = Some(t);
        }
    }

    /// The mean θ over the last 10 % of a record of `len` samples.
    fn tail_mean(&self, len: u64) -> f64 {
        let n = tail_len(len);
        if len == self.planned_len {
            return self.tail_sum / n as f64;
        }
        // Oldest first; the last `n` of them if the ring holds that many, else all of it.
        let held = self.ring.len();
        let take = (n as usize).min(held);
        let oldest = if held < self.ring_cap { 0 } else { self.ring_next };
        let skip = held - take;
        let sum = (0..take).map(|i| self.ring[(oldest + skip + i) % held]).fold(-0.0, |a, b| a + b);
        sum / take as f64
    }

    fn finish(&self, m: &mut Metrics, len: u64) {
        if self.amplitude == 0.0 || len == 0 {
            return;
        }
        m.delay_s = self.t50;
        m.rise_time_s = self.t10.zip(self.t90).map(|(t10, t90)| t90 - t10);
        if self.peak.is_finite() {
            m.overshoot_pct = Some(((self.peak - 1.0) * 100.0).max(0.0));
        }
        m.settling_time_s = if self.outside_seen { self.settled_at } else { Some(0.0) };
        m.steady_state_error_deg = Some((self.amplitude - self.tail_mean(len)).to_degrees());
        let (settled, sustained) = self.verdict(len);
        m.settled = Some(settled);
        m.sustained_oscillation = sustained;
    }
}

/// Max and RMS of the tracking error from `from_s` on.
#[derive(Debug, Clone)]
struct TrackingError {
    from_s: f64,
    max: f64,
    sum_sq: f64,
    n: u64,
}

impl TrackingError {
    fn new(from_s: f64) -> TrackingError {
        TrackingError { from_s, max: 0.0, sum_sq: -0.0, n: 0 }
    }

    fn push(&mut self, s: &Sample) {
        if s.t_s >= self.from_s {
            let e = s.error_rad;
            self.max = self.max.max(e.abs());
            self.sum_sq += e * e;
            self.n += 1;
        }
    }

    fn finish(&self, m: &mut Metrics) {
        if self.n == 0 {
            return;
        }
        m.max_error_deg = Some(self.max.to_degrees());
        m.rms_error_deg = Some((self.sum_sq / self.n as f64).sqrt().to_degrees());
    }
}

/// Fourier sums of θr and θ at 1/period from t = period on, and their values at the two latest
/// period boundaries crossed, so the sums over whole periods after the first are known wherever the
/// record ends.
#[derive(Debug, Clone)]
struct PhaseSums {
    period_s: f64,
    w: f64,
    /// Sums over period ≤ t (< the next boundary): θr·cos, θr·sin, θ·cos, θ·sin.
    sums: [f64; 4],
    /// Whether a sample was added since the newest snapshot.
    added: bool,
    /// The next boundary not yet crossed: t = period + k·period.
    next_k: u64,
    next_boundary: f64,
    /// Sums over period ≤ t < period + k·period for k in `k_lo..=k_hi`: newest, then the one before.
    snapshots: [Option<PeriodSnapshot>; 2],
    t_end: Option<f64>,
}

#[derive(Debug, Clone, Copy)]
struct PeriodSnapshot {
    k_lo: u64,
    k_hi: u64,
    sums: [f64; 4],
}

impl PhaseSums {
    fn new(period_s: f64) -> PhaseSums {
        PhaseSums {
            period_s,
            w: TAU / period_s,
            sums: [0.0; 4],
            added: false,
            next_k: 1,
            next_boundary: period_s + period_s,
            snapshots: [None, None],
            t_end: None,
        }
    }

    fn push(&mut self, s: &Sample) {
        self.t_end = Some(s.t_s);
        while s.t_s.is_finite() && s.t_s >= self.next_boundary {
            match &mut self.snapshots[0] {
                Some(newest) if !self.added && newest.k_hi + 1 == self.next_k => newest.k_hi = self.next_k,
                _ => {
                    self.snapshots[1] = self.snapshots[0];
                    self.snapshots[0] = Some(PeriodSnapshot { k_lo: self.next_k, k_hi: self.next_k, sums: self.sums });
                    self.added = false;
                }
            }
            self.next_k += 1;
            self.next_boundary = self.period_s + self.next_k as f64 * self.period_s;
        }
        if s.t_s >= self.period_s {
            let (sin, cos) = (self.w * s.t_s).sin_cos();
            self.sums[0] += s.theta_ref_rad * cos;
            self.sums[1] += s.theta_ref_rad * sin;
            self.sums[2] += s.theta_rad * cos;
            self.sums[3] += s.theta_rad * sin;
            self.added = true;
        }
    }

    fn finish(&self) -> Option<(f64, f64)> {
        let period_s = self.period_s;
        let periods = ((self.t_end? - period_s) / period_s).floor();
        if periods < 1.0 {
            return None;
        }
        let k = periods as u64;
        // Every sample so far is before the next boundary, hence before period + k·period.
        let [rc, rs, yc, ys] = if k >= self.next_k {
            self.sums
        } else {
            self.snapshots.iter().flatten().find(|snap| (snap.k_lo..=snap.k_hi).contains(&k))?.sums
        };
        let r_amp = rc.hypot(rs);
        if r_amp == 0.0 {
            return None;
        }
        let mut lag = rc.atan2(rs) - yc.atan2(ys);
        // Phase of a·sin + b·cos is atan2(b, a); wrap into (−π, π].
        lag = (lag + PI).rem_euclid(TAU) - PI;
        Some((lag / self.w, yc.hypot(ys) / r_amp))
    }
}

/// The step metrics of a whole record (the unit tests' entry point).
#[cfg(test)]
fn step_metrics(m: &mut Metrics, samples: &[Sample], amplitude: f64, delay_s: f64) {
    let mut step = StepState::new(amplitude, delay_s, samples.len() as u64);
    for (i, s) in samples.iter().enumerate() {
        step.push(s, i as u64);
    }
    step.finish(m, samples.len() as u64);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn samples_from(dt: f64, n: usize, f: impl Fn(f64) -> (f64, f64)) -> Vec<Sample> {
        (0..n)
            .map(|k| {
                let t = k as f64 * dt;
                let (r, y) = f(t);
                Sample { seq: k as u64, t_s: t, theta_ref_rad: r, theta_rad: y, error_rad: r - y, ..Sample::default() }
            })
            .collect()
    }

    #[test]
    fn phase_lag_and_ratio_of_a_known_delayed_sine() {
        let (period, lag, ratio) = (2.0, 0.1, 0.8);
        let s = samples_from(1e-3, 8000, |t| {
            let r = (TAU * t / period).sin();
            (r, ratio * (TAU * (t - lag) / period).sin())
        });
        let (got_lag, got_ratio) = phase_and_ratio(&s, period).unwrap();
        assert!((got_lag - lag).abs() < 1e-3, "{got_lag}");
        assert!((got_ratio - ratio).abs() < 1e-3, "{got_ratio}");
    }

    #[test]
    fn step_metrics_of_a_known_second_order_response() {
        // Unit-damped-oscillator step: overshoot exp(−πζ/√(1−ζ²)).
        let (zeta, wn): (f64, f64) = (0.3, 20.0);
        let wd = wn * (1.0 - zeta * zeta).sqrt();
        let a = 0.1;
        let s = samples_from(1e-4, 40_000, |t| {
            let y = 1.0 - (-zeta * wn * t).exp() * ((wd * t).cos() + zeta * wn / wd * (wd * t).sin());
            (a, a * y)
        });
        let mut m = Metrics::default();
        step_metrics(&mut m, &s, a, 0.0);
        let expected_os = 100.0 * (-PI * zeta / (1.0 - zeta * zeta).sqrt()).exp();
        assert!((m.overshoot_pct.unwrap() - expected_os).abs() < 0.05, "{:?}", m.overshoot_pct);
        // 2 % settling of this response is close to 4/(ζωn) (envelope estimate), from below.
        let ts = m.settling_time_s.unwrap();
        assert!(ts > 0.4 && ts < 4.0 / (zeta * wn) * 1.05, "{ts}");
        assert!(m.steady_state_error_deg.unwrap().abs() < 1e-6);
        assert!(m.rise_time_s.unwrap() > 0.0 && m.delay_s.unwrap() > m.rise_time_s.unwrap() * 0.5);
    }

    #[test]
    fn speed_of_a_ramp_is_its_slope() {
        let s = samples_from(1e-3, 1000, |t| (0.0, 0.2 * t));
        assert!((max_speed_rad_s(&s, 1e-3).unwrap() - 0.2).abs() < 1e-9);
    }

    /// A sine tracked with a lag leaves an error at the reference's own frequency: no oscillation.
    /// The same with the loop's own 8.5 Hz ringing on it is one, at 8.5 Hz, whatever the lag.
    #[test]
    fn a_tracking_runs_oscillation_is_the_errors_swing_well_above_the_references_frequency() {
        let c = config(
            r#"{"muscle": "rub-125", "controller": {"kind": "pi"},
                "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 2}, "duration_s": 12}"#,
        );
        let amplitude = 5f64.to_radians();
        let lagging = |t: f64| {
            let r = amplitude * (TAU * t / 2.0).sin();
            (r, 0.8 * amplitude * (TAU * (t - 0.15) / 2.0).sin())
        };
        let calm = samples_from(c.dt_s(), c.total_ticks as usize, lagging);
        let m = compute(&c, &calm);
        assert!(m.rms_error_deg.is_some_and(|e| e > 1.0), "a real lag: {m:?}");
        assert_eq!(m.sustained_oscillation, None, "{m:?}");
        let ringing = samples_from(c.dt_s(), c.total_ticks as usize, |t| {
            let (r, y) = lagging(t);
            (r, y + 0.5f64.to_radians() * (TAU * 8.5 * t).sin())
        });
        let o = compute(&c, &ringing).sustained_oscillation.expect("the 8.5 Hz ringing");
        assert!((o.frequency_hz - 8.5).abs() < 0.3, "{o:?}");
        assert!(o.amplitude_deg > 0.3 && o.amplitude_deg < 0.8, "{o:?}");
        // Ringing that dies away within the run is no sustained oscillation.
        let dying = samples_from(c.dt_s(), c.total_ticks as usize, |t| {
            let (r, y) = lagging(t);
            (r, y + 0.5f64.to_radians() * (-t).exp() * (TAU * 8.5 * t).sin())
        });
        assert_eq!(compute(&c, &dying).sustained_oscillation, None);
    }

    /// On the simulator: RUB-125 with 300 psi/rad of Kp (4.6× Table 4.1's) rings at 8.5 Hz on a slow
    /// sine, with the valves' lag; Table 4.1's gains track it calmly. Steps are judged as before.
    #[test]
    fn simulated_sines_that_oscillate_carry_it_in_their_metrics_and_calm_ones_do_not() {
        let sine = |kp: &str| {
            config(&format!(
                r#"{{"muscle": "rub-125", "controller": {{"kind": "pi"{kp}}}, "plant": {{"noise": true}},
                    "reference": {{"kind": "sine", "amplitude_deg": 5, "period_s": 4}}, "duration_s": 8}}"#
            ))
        };
        let bad = sine(r#", "kp": 300"#);
        let m = compute(&bad, &crate::runner::simulate(&bad).samples);
        let o = m.sustained_oscillation.unwrap_or_else(|| panic!("RUB-125 Kp 300 sine: {m:?}"));
        assert!((o.frequency_hz - 8.5).abs() < 1.0, "{o:?}");
        let calm = sine("");
        let m = compute(&calm, &crate::runner::simulate(&calm).samples);
        assert_eq!(m.sustained_oscillation, None, "{m:?}");
        assert_eq!(m.settled, None, "settled stays a step's");
    }

    /// The batch formulas the accumulator replaced, verbatim, to hold it to them.
    mod batch {
        use super::super::*;

        pub fn compute(config: &ExperimentConfig, samples: &[Sample]) -> Metrics {
            let mut m = Metrics { max_speed_rad_s: max_speed_rad_s(samples, config.dt_s()), ..Metrics::default() };
            let Program::ClosedLoop { reference, .. } = config.program else {
                return m;
            };
            match reference {
                Reference::Step { amplitude_rad, delay_s } => step_metrics(&mut m, samples, amplitude_rad, delay_s),
                Reference::Sine { period_s, .. } => {
                    tracking_error(&mut m, samples, period_s);
                    let (lag, ratio) = phase_and_ratio(samples, period_s).unzip();
                    m.phase_lag_s = lag;
                    m.amplitude_ratio = ratio;
                }
                Reference::Square { period_s, .. } => tracking_error(&mut m, samples, period_s),
                Reference::Ramp { delay_s, .. } => tracking_error(&mut m, samples, delay_s),
                Reference::Chirp { .. } | Reference::Zero => tracking_error(&mut m, samples, 0.0),
            }
            m
        }

        fn max_speed_rad_s(samples: &[Sample], dt_s: f64) -> Option<f64> {
            let w = ((SPEED_WINDOW_S / dt_s).round() as usize).max(1);
            if samples.len() <= 2 * w {
                return None;
            }
            let span = 2.0 * w as f64 * dt_s;
            samples
                .windows(2 * w + 1)
                .map(|win| ((win[2 * w].theta_rad - win[0].theta_rad) / span).abs())
                .reduce(f64::max)
        }

        fn step_metrics(m: &mut Metrics, samples: &[Sample], amplitude: f64, delay_s: f64) {
            if amplitude == 0.0 || samples.is_empty() {
                return;
            }
            let after: Vec<&Sample> = samples.iter().filter(|s| s.t_s >= delay_s).collect();
            let frac = |s: &Sample| s.theta_rad / amplitude;
            let first_reaching = |level: f64| after.iter().find(|s| frac(s) >= level).map(|s| s.t_s - delay_s);
            m.delay_s = first_reaching(0.5);
            m.rise_time_s = first_reaching(0.1).zip(first_reaching(0.9)).map(|(t10, t90)| t90 - t10);
            let peak = after.iter().map(|s| frac(s)).fold(f64::NEG_INFINITY, f64::max);
            if peak.is_finite() {
                m.overshoot_pct = Some(((peak - 1.0) * 100.0).max(0.0));
            }
            let outside = after.iter().rposition(|s| (frac(s) - 1.0).abs() > 0.02);
            m.settling_time_s = match outside {
                None => Some(0.0),
                Some(i) if i + 1 < after.len() => Some(after[i + 1].t_s - delay_s),
                Some(_) => None,
            };
            let tail = &samples[samples.len() - (samples.len() / 10).max(1)..];
            let mean_theta = tail.iter().map(|s| s.theta_rad).sum::<f64>() / tail.len() as f64;
            m.steady_state_error_deg = Some((amplitude - mean_theta).to_degrees());
        }

        fn tracking_error(m: &mut Metrics, samples: &[Sample], from_s: f64) {
            let errors: Vec<f64> = samples.iter().filter(|s| s.t_s >= from_s).map(|s| s.error_rad).collect();
            if errors.is_empty() {
                return;
            }
            let max = errors.iter().fold(0.0f64, |a, e| a.max(e.abs()));
            let rms = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
            m.max_error_deg = Some(max.to_degrees());
            m.rms_error_deg = Some(rms.to_degrees());
        }

        fn phase_and_ratio(samples: &[Sample], period_s: f64) -> Option<(f64, f64)> {
            let t_end = samples.last()?.t_s;
            let periods = ((t_end - period_s) / period_s).floor();
            if periods < 1.0 {
                return None;
            }
            let (t0, t1) = (period_s, period_s + periods * period_s);
            let w = TAU / period_s;
            let (mut rc, mut rs, mut yc, mut ys) = (0.0, 0.0, 0.0, 0.0);
            for s in samples.iter().filter(|s| s.t_s >= t0 && s.t_s < t1) {
                let (sin, cos) = (w * s.t_s).sin_cos();
                rc += s.theta_ref_rad * cos;
                rs += s.theta_ref_rad * sin;
                yc += s.theta_rad * cos;
                ys += s.theta_rad * sin;
            }
            let r_amp = rc.hypot(rs);
            if r_amp == 0.0 {
                return None;
            }
            let mut lag = rc.atan2(rs) - yc.atan2(ys);
            lag = (lag + PI).rem_euclid(TAU) - PI;
            Some((lag / w, yc.hypot(ys) / r_amp))
        }
    }

    fn fields(m: &Metrics) -> [(&'static str, Option<f64>); 10] {
        [
            ("delay_s", m.delay_s),
            ("rise_time_s", m.rise_time_s),
            ("overshoot_pct", m.overshoot_pct),
            ("settling_time_s", m.settling_time_s),
            ("steady_state_error_deg", m.steady_state_error_deg),
            ("max_speed_rad_s", m.max_speed_rad_s),
            ("max_error_deg", m.max_error_deg),
            ("rms_error_deg", m.rms_error_deg),
            ("phase_lag_s", m.phase_lag_s),
            ("amplitude_ratio", m.amplitude_ratio),
        ]
    }

    /// Bit for bit (which is within 1e-12 relative, and more).
    fn assert_identical(got: &Metrics, want: &Metrics, what: &str) {
        for ((name, g), (_, w)) in fields(got).into_iter().zip(fields(want)) {
            assert_eq!(g.map(f64::to_bits), w.map(f64::to_bits), "{what}: {name}: {g:?} vs {w:?}");
        }
    }

    fn config(json: &str) -> ExperimentConfig {
        serde_json::from_str::<crate::spec::ExperimentSpec>(json).expect(json).resolve().expect(json)
    }

    const RUNS: [&str; 9] = [
        r#"{"muscle": "rub-125", "controller": {"kind": "pi", "kp": 65, "ki": 1000},
            "reference": {"kind": "step", "amplitude_deg": 5, "delay_s": 0.2}, "duration_s": 3, "seed": 3,
            "plant": {"noise": true}}"#,
        r#"{"muscle": "am-04", "controller": {"kind": "pi"},
            "reference": {"kind": "step", "amplitude_deg": -4}, "duration_s": 2, "rate_hz": 2000}"#,
        r#"{"muscle": "am-04", "controller": {"kind": "pi_ff"},
            "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 1.3}, "duration_s": 6}"#,
        r#"{"muscle": "rub-125", "controller": {"kind": "pi"},
            "reference": {"kind": "sine", "amplitude_deg": 3, "period_s": 0.5, "offset_deg": 1}, "duration_s": 4,
            "rate_hz": 500}"#,
        r#"{"muscle": "rub-125", "controller": {"kind": "pi"},
            "reference": {"kind": "ramp", "amplitude_deg": 6, "slope_deg_per_s": 10, "delay_s": 0.3}, "duration_s": 2}"#,
        r#"{"muscle": "am-02", "controller": {"kind": "pi"},
            "reference": {"kind": "square", "amplitude_deg": 3, "period_s": 1}, "duration_s": 3}"#,
        r#"{"muscle": "rub-125", "controller": {"kind": "pi_ff"},
            "reference": {"kind": "chirp", "amplitude_deg": 3, "f0_hz": 0.2, "f1_hz": 3}, "duration_s": 4}"#,
        r#"{"muscle": "rub-125", "reference": {"kind": "free_vibration", "initial_deg": 8}, "duration_s": 2}"#,
        r#"{"muscle": "am-02", "reference": {"kind": "static", "dp_psi": [-4, 0, 4], "hold_s": 0.5}}"#,
    ];

    #[test]
    fn the_accumulator_gives_the_batch_formulas_bit_for_bit_on_simulated_runs_of_every_kind() {
        for json in RUNS {
            let c = config(json);
            let run = crate::runner::simulate(&c);
            assert_eq!(run.samples.len() as u64, c.total_ticks, "{json}");
            let want = batch::compute(&c, &run.samples);
            assert_identical(&compute(&c, &run.samples), &want, json);
            // Fed one by one, planned from the configuration alone.
            let mut acc = MetricsAccumulator::new(&c);
            run.samples.iter().for_each(|s| acc.push(s));
            assert_eq!(acc.pushed(), c.total_ticks);
            assert_identical(&acc.finish(), &want, json);
        }
    }

    #[test]
    fn records_cut_short_anywhere_give_the_batch_formulas_answer() {
        for json in RUNS {
            let c = config(json);
            let run = crate::runner::simulate(&c);
            let n = run.samples.len();
            let cuts = [0, 1, 2, 19, 20, 21, 22, n / 7, n / 3, n / 2, 2 * n / 3, n - 1001, n - 1000, n - 999, n - 1];
            for cut in cuts {
                let record = &run.samples[..cut];
                let want = batch::compute(&c, record);
                let what = format!("{json} cut at {cut}");
                assert_identical(&compute(&c, record), &want, &what);
                // Without being told the length: the tail ring covers it.
                let mut acc = MetricsAccumulator::new(&c);
                record.iter().for_each(|s| acc.push(s));
                assert_identical(&acc.finish(), &want, &what);
            }
        }
    }

    #[test]
    fn a_long_record_cut_short_past_the_ring_keeps_its_documented_approximation() {
        // 1,000,000 planned samples of a synthetic step; cut at 800,000 the last 10 % (80,000) is
        // more than the ring holds, so the mean is over the last TAIL_RING_CAP samples.
        let c = config(
            r#"{"muscle": "rub-125", "controller": {"kind": "pi"},
                "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1000}"#,
        );
        assert_eq!(c.total_ticks, 1_000_000);
        let a = 5f64.to_radians();
        let s = samples_from(c.dt_s(), 800_000, |t| (a, a * (1.0 - (-t).exp()) + 1e-4 * (t / 100.0)));
        let mut acc = MetricsAccumulator::new(&c);
        s.iter().for_each(|x| acc.push(x));
        let got = acc.finish();
        let want = batch::compute(&c, &s);
        let held = &s[s.len() - TAIL_RING_CAP..];
        let mean = held.iter().map(|x| x.theta_rad).sum::<f64>() / held.len() as f64;
        assert_eq!(got.steady_state_error_deg, Some((a - mean).to_degrees()));
        assert!((got.steady_state_error_deg.unwrap() - want.steady_state_error_deg.unwrap()).abs() < 1e-3);
        // Told the length, it is exact.
        assert_identical(&compute(&c, &s), &want, "with_len");
        let mut other = want.clone();
        other.steady_state_error_deg = got.steady_state_error_deg;
        assert_identical(&got, &other, "everything else");
    }

    #[test]
    fn memory_is_fixed_by_the_configuration_not_the_run() {
        let c = config(
            r#"{"muscle": "rub-125", "controller": {"kind": "pi"},
                "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 3600, "rate_hz": 10000}"#,
        );
        assert_eq!(c.total_ticks, 36_000_000);
        let acc = MetricsAccumulator::new(&c);
        let Kind::Step(step) = &acc.kind else { panic!() };
        assert_eq!(step.ring.capacity(), TAIL_RING_CAP);
        assert_eq!(acc.speed.ring.len(), 200);
    }
}
