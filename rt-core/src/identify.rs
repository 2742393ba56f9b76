//! Identification, as the report did it by hand (§3.2–3.3), from recorded runs.
//!
//! - Free vibration (Eq. 3.47–3.53): the damped period T from the zero crossings (a straight-line fit
//!   of crossing time against index), ζ from the logarithmic decrement of the half-cycle peaks (a
//!   straight-line fit of ln|peak|), then ωn = (2π/T)/√(1−ζ²), Kd = J·ωn², c = 2·J·ζ·ωn. The report
//!   set ωn = 2π/T (its Kd is then low by the factor 1−ζ², 2–4 %) and misprinted Eq. 3.53 as
//!   4πζJ/T²; its tables use c = 4πζJ/T. The report's Kd formula is also given, for comparison.
//! - Static test (Eq. 3.54–3.56): the settled θ and ΔP = P1 − P2 (both measured) over the second half
//!   of each hold, θ/ΔP as the least-squares slope (with intercept), and Kc = (θ/ΔP)·Kd.
//! - Force law (Eq. 3.29): a, b, c, d from (P, ε, F) data by linear least squares, with the fit error
//!   as Fig. 3.7 shows it (percent of the measured force).

use std::f64::consts::{PI, TAU};

use nalgebra::{DMatrix, DVector};
use serde::Serialize;

use crate::experiment::Sample;
use crate::muscle::ENCODER_COUNT_RAD;
use crate::spec::{ExperimentConfig, Program};
use crate::units::{pa_to_psi, rad_to_deg};

/// Identified parameters of a run; those that do not apply are absent.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Identification {
    /// Damped period of the free vibration.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub period_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub damping_ratio: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub natural_frequency_hz: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub kd_nm_per_rad: Option<f64>,
    /// Kd by the report's own formula 4π²J/T² (ωn taken as 2π/T).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub kd_report_formula_nm_per_rad: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub c_nm_s_per_rad: Option<f64>,
    /// Positive in this crate's sign convention (Table 3.2 prints it negative).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub theta_per_dp_rad_per_pa: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub kc_m3: Option<f64>,
    /// The Kd used for Kc: identified in the same session, or Table 4.1's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub kc_from_kd_nm_per_rad: Option<f64>,
    /// Settled points of a static test (Fig. 3.14).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub static_points: Option<Vec<StaticPoint>>,
}

/// One settled step of a static test.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct StaticPoint {
    pub dp_psi: f64,
    pub theta_deg: f64,
}

/// Identification failed: the record does not hold what the method needs.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum IdentifyError {
    #[error("the free vibration shows fewer than {needed} usable half-cycles (found {found})")]
    TooFewCycles { needed: usize, found: usize },
    #[error("the static test needs at least two distinct pressure differences")]
    TooFewSteps,
}

/// Free-vibration estimate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FreeVibrationFit {
    pub period_s: f64,
    pub damping_ratio: f64,
    pub natural_frequency_rad_s: f64,
    pub kd_nm_per_rad: f64,
    pub kd_report_formula_nm_per_rad: f64,
    pub c_nm_s_per_rad: f64,
}

/// Identifies what the run's program allows, with the plant's J (and, for a static test on its own,
/// the plant's Kd: Table 4.1's unless the description gave an identified one).
pub fn from_run(config: &ExperimentConfig, samples: &[Sample]) -> Identification {
    match &config.program {
        Program::FreeVibration { .. } => match free_vibration(samples, config.plant.j_kg_m2) {
            Ok(fit) => Identification {
                period_s: Some(fit.period_s),
                damping_ratio: Some(fit.damping_ratio),
                natural_frequency_hz: Some(fit.natural_frequency_rad_s / TAU),
                kd_nm_per_rad: Some(fit.kd_nm_per_rad),
                kd_report_formula_nm_per_rad: Some(fit.kd_report_formula_nm_per_rad),
                c_nm_s_per_rad: Some(fit.c_nm_s_per_rad),
                ..Identification::default()
            },
            Err(_) => Identification::default(),
        },
        Program::Static { hold_s, .. } => {
            let points = static_points(samples, *hold_s);
            let kd = config.plant.kd_nm_per_rad;
            let slope = theta_per_dp(&points).ok();
            Identification {
                theta_per_dp_rad_per_pa: slope,
                kc_m3: slope.map(|s| s * kd),
                kc_from_kd_nm_per_rad: slope.map(|_| kd),
                static_points: Some(
                    points
                        .iter()
                        .map(|(dp, theta)| StaticPoint { dp_psi: pa_to_psi(*dp), theta_deg: rad_to_deg(*theta) })
                        .collect(),
                ),
                ..Identification::default()
            }
        }
        Program::ClosedLoop { .. } => Identification::default(),
    }
}

/// Identifies T, ζ, Kd and c from a free-vibration record (measured θ), given the inertia J.
pub fn free_vibration(samples: &[Sample], j_kg_m2: f64) -> Result<FreeVibrationFit, IdentifyError> {
    const NEEDED: usize = 3;
    let too_few = |found| IdentifyError::TooFewCycles { needed: NEEDED, found };
    if samples.len() < 3 {
        return Err(too_few(0));
    }
    // Equilibrium: the mean of the last fifth, where the motion has died down.
    let tail = &samples[samples.len() * 4 / 5..];
    let eq = tail.iter().map(|s| s.theta_rad).sum::<f64>() / tail.len() as f64;
    let first = (samples[0].theta_rad - eq).abs();
    // Peaks below this are dominated by encoder quantization (±½ count is ±2.5 % at 20 counts).
    let floor = (20.0 * ENCODER_COUNT_RAD).max(0.03 * first);

    // Half-cycles: runs of samples on one side of the equilibrium; a crossing is taken at the linear
    // interpolation between the last sample on one side and the first on the other.
    let mut crossings: Vec<f64> = Vec::new();
    let mut peaks: Vec<f64> = vec![first];
    let mut side = (samples[0].theta_rad - eq).signum();
    let mut peak = 0.0f64;
    for pair in samples.windows(2) {
        let (a, b) = (pair[0].theta_rad - eq, pair[1].theta_rad - eq);
        peak = peak.max(b.abs());
        if b.signum() != side && b != 0.0 {
            let frac = a / (a - b);
            crossings.push(pair[0].t_s + frac * (pair[1].t_s - pair[0].t_s));
            if crossings.len() > 1 {
                peaks.push(peak);
            }
            side = b.signum();
            peak = b.abs();
        }
    }
    // Keep the strong part of the record: crossings framed by peaks above the floor.
    let usable = peaks.iter().take_while(|p| **p >= floor).count();
    if usable < NEEDED {
        return Err(too_few(usable));
    }
    let peaks = &peaks[..usable];
    let crossings = &crossings[..usable.min(crossings.len())];
    if crossings.len() < 2 {
        return Err(too_few(crossings.len()));
    }

    let half_period = line_fit(crossings.iter().enumerate().map(|(i, t)| (i as f64, *t))).0;
    let period_s = 2.0 * half_period;
    let decay_per_half = -line_fit(peaks.iter().enumerate().map(|(i, p)| (i as f64, p.ln()))).0;
    let delta = 2.0 * decay_per_half;
    let zeta = delta / (4.0 * PI * PI + delta * delta).sqrt();
    let wd = TAU / period_s;
    let wn = wd / (1.0 - zeta * zeta).sqrt();
    Ok(FreeVibrationFit {
        period_s,
        damping_ratio: zeta,
        natural_frequency_rad_s: wn,
        kd_nm_per_rad: j_kg_m2 * wn * wn,
        kd_report_formula_nm_per_rad: 4.0 * PI * PI * j_kg_m2 / (period_s * period_s),
        c_nm_s_per_rad: 2.0 * j_kg_m2 * zeta * wn,
    })
}

/// Settled (ΔP in Pa, θ in rad) of each hold of a static staircase: means over the hold's second half.
pub fn static_points(samples: &[Sample], hold_s: f64) -> Vec<(f64, f64)> {
    let mut points = Vec::new();
    let mut step = 0usize;
    let (mut sum_dp, mut sum_theta, mut n) = (0.0, 0.0, 0usize);
    for s in samples {
        let this_step = (s.t_s / hold_s + 1e-9) as usize;
        if this_step != step {
            if n > 0 {
                points.push((sum_dp / n as f64, sum_theta / n as f64));
            }
            (step, sum_dp, sum_theta, n) = (this_step, 0.0, 0.0, 0);
        }
        if s.t_s - step as f64 * hold_s >= 0.5 * hold_s {
            sum_dp += s.p1_pa - s.p2_pa;
            sum_theta += s.theta_rad;
            n += 1;
        }
    }
    if n > 0 {
        points.push((sum_dp / n as f64, sum_theta / n as f64));
    }
    points
}

/// θ/ΔP (rad/Pa) as the least-squares slope through static points.
pub fn theta_per_dp(points: &[(f64, f64)]) -> Result<f64, IdentifyError> {
    let distinct = points.iter().any(|(dp, _)| (dp - points[0].0).abs() > 1.0);
    if points.len() < 2 || !distinct {
        return Err(IdentifyError::TooFewSteps);
    }
    Ok(line_fit(points.iter().copied()).0)
}

/// Least-squares straight line y = slope·x + intercept: (slope, intercept).
fn line_fit(points: impl Iterator<Item = (f64, f64)> + Clone) -> (f64, f64) {
    let n = points.clone().count() as f64;
    let (sx, sy) = points.clone().fold((0.0, 0.0), |(a, b), (x, y)| (a + x, b + y));
    let (mx, my) = (sx / n, sy / n);
    let (sxy, sxx) = points.fold((0.0, 0.0), |(a, b), (x, y)| (a + (x - mx) * (y - my), b + (x - mx) * (x - mx)));
    let slope = sxy / sxx;
    (slope, my - slope * mx)
}

/// One (pressure, contraction, force) measurement of a muscle, SI.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ForcePoint {
    pub p_pa: f64,
    pub contraction: f64,
    pub force_n: f64,
}

/// Eq. 3.29 fitted to data: F = (aP + b)ε + (cP + d), SI, with the fit error of Fig. 3.7.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ForceFit {
    pub a_m2: f64,
    pub b_n: f64,
    pub c_m2: f64,
    pub d_n: f64,
    /// Largest |F_fit − F| as a percentage of F, over points with F > 0.
    pub max_error_pct: f64,
    pub rms_error_n: f64,
}

/// Fits Eq. 3.29 to (P, ε, F) data by linear least squares (SVD). Needs at least four points that
/// span two pressures and two contractions.
pub fn fit_force_law(points: &[ForcePoint]) -> Option<ForceFit> {
    if points.len() < 4 {
        return None;
    }
    // Scale pressure to kPa-ish magnitudes so the columns are comparable.
    let scale = 1.0e5;
    let a = DMatrix::from_fn(points.len(), 4, |i, j| {
        let p = points[i].p_pa / scale;
        let e = points[i].contraction;
        [p * e, e, p, 1.0][j]
    });
    let b = DVector::from_iterator(points.len(), points.iter().map(|p| p.force_n));
    let x = a.clone().svd(true, true).solve(&b, 1e-12).ok()?;
    if x.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let residual = &a * &x - &b;
    let max_error_pct = points
        .iter()
        .zip(residual.iter())
        .filter(|(p, _)| p.force_n > 0.0)
        .map(|(p, r)| (r / p.force_n).abs() * 100.0)
        .fold(0.0, f64::max);
    let rms_error_n = (residual.norm_squared() / points.len() as f64).sqrt();
    Some(ForceFit { a_m2: x[0] / scale, b_n: x[1], c_m2: x[2] / scale, d_n: x[3], max_error_pct, rms_error_n })
}

/// (P, ε, F) data from a force law over a grid of Table 3.1's pressure and contraction ranges: what
/// the report's force/contraction experiment would have measured on a muscle obeying that law.
pub fn force_data(
    law: &crate::plant::ForceLaw,
    pressures_psi: [f64; 2],
    contractions: [f64; 2],
    n: usize,
) -> Vec<ForcePoint> {
    let lerp = |r: [f64; 2], i: usize| r[0] + (r[1] - r[0]) * i as f64 / (n.max(2) - 1) as f64;
    let mut data = Vec::with_capacity(n * n);
    for i in 0..n {
        let p_pa = crate::units::psi_to_pa(lerp(pressures_psi, i));
        for k in 0..n {
            let contraction = lerp(contractions, k);
            data.push(ForcePoint { p_pa, contraction, force_n: law.force_n(p_pa, contraction) });
        }
    }
    data
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::muscle::MuscleId;
    use crate::plant::ForceLaw;

    #[test]
    fn force_fit_recovers_eq_3_29_exactly_and_measures_the_theoretical_law() {
        for m in MuscleId::ALL {
            let preset = m.preset();
            let tc = preset.test_conditions;
            let law = ForceLaw::experimental(preset);
            let fit = fit_force_law(&force_data(&law, tc.pressure_range_psi, tc.contraction_range, 6)).unwrap();
            let ForceLaw::Experimental { a_m2, c_m2, .. } = law else { unreachable!() };
            assert!((fit.a_m2 - a_m2).abs() < 1e-9 * a_m2.abs(), "{m}: a {} vs {a_m2}", fit.a_m2);
            assert!((fit.c_m2 - c_m2).abs() < 1e-9 * c_m2.abs(), "{m}");
            assert!(fit.b_n.abs() < 1e-6 && fit.d_n.abs() < 1e-3 && fit.max_error_pct < 1e-6, "{m}: {fit:?}");

            // The theoretical law is curved in ε: a straight-line fit leaves a visible error.
            let theory = ForceLaw::theoretical(preset);
            let fit = fit_force_law(&force_data(&theory, tc.pressure_range_psi, tc.contraction_range, 6)).unwrap();
            assert!(fit.max_error_pct > 0.01 && fit.rms_error_n > 0.0, "{m}: {fit:?}");
        }
    }

    #[test]
    fn too_short_records_are_refused() {
        assert!(free_vibration(&[], 0.029).is_err());
        assert_eq!(theta_per_dp(&[(1000.0, 0.1)]), Err(IdentifyError::TooFewSteps));
    }
}
