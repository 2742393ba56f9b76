//! Metrics of a recorded run, computed from what the rig measured (encoder angle), never from the
//! simulator's hidden state, so they mean the same on hardware.
//!
//! - Steps: `delay_s` (reference step to 50 % of the amplitude), `rise_time_s` (10 % to 90 %),
//!   `overshoot_pct` (peak beyond the amplitude, % of it), `settling_time_s` (from the step until θ
//!   stays within ±2 % of the amplitude; absent if it never does), `steady_state_error_deg` (θr minus
//!   the mean θ over the last 10 % of the run).
//! - Tracking (sine, square, ramp, chirp): `max_error_deg` and `rms_error_deg` after the first period
//!   (sine, square), after the delay (ramp) or over the whole run (chirp); for sines also
//!   `phase_lag_s` and `amplitude_ratio` of θ against θr at the reference frequency, from their Fourier
//!   coefficients over whole periods after the first.
//! - Every run: `max_speed_rad_s`, the peak |dθ/dt| from a central difference over ±10 ms, wide enough
//!   that one encoder count (0.63 mrad) moves it by at most 0.031 rad/s.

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
}

/// Half-width of the speed estimator's window, seconds.
pub const SPEED_WINDOW_S: f64 = 0.010;

/// Computes the metrics that apply to the run's program.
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

/// Peak |dθ/dt| by central differences over ±[`SPEED_WINDOW_S`].
pub fn max_speed_rad_s(samples: &[Sample], dt_s: f64) -> Option<f64> {
    let w = ((SPEED_WINDOW_S / dt_s).round() as usize).max(1);
    if samples.len() <= 2 * w {
        return None;
    }
    let span = 2.0 * w as f64 * dt_s;
    samples.windows(2 * w + 1).map(|win| ((win[2 * w].theta_rad - win[0].theta_rad) / span).abs()).reduce(f64::max)
}

fn step_metrics(m: &mut Metrics, samples: &[Sample], amplitude: f64, delay_s: f64) {
    if amplitude == 0.0 || samples.is_empty() {
        return;
    }
    let after: Vec<&Sample> = samples.iter().filter(|s| s.t_s >= delay_s).collect();
    // Work in "fraction of the step" so negative steps read the same.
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

/// (phase lag in seconds, amplitude ratio) of θ against θr at 1/period, over whole periods after the
/// first. None if less than one whole period follows the first.
pub fn phase_and_ratio(samples: &[Sample], period_s: f64) -> Option<(f64, f64)> {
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
    // Phase of a·sin + b·cos is atan2(b, a); wrap into (−π, π].
    lag = (lag + PI).rem_euclid(TAU) - PI;
    Some((lag / w, yc.hypot(ys) / r_amp))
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
}
