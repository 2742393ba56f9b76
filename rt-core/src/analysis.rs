//! Loop analysis of the linearized, sampled position loop: closed-loop poles, stability and the
//! gain, phase and delay margins the console shows before a technician launches an experiment.
//!
//! # Model
//!
//! The plant is linearized about θ = 0 with both muscles at P0 ([`PlantConfig::linearized`] gives Kd
//! and Kc). With x = [θ (rad), ω (rad/s), ΔP (Pa)]:
//!
//! - J·ω' = Kc·ΔP − Kd·θ − c·ω,
//! - τ·ΔP' = ΔPcmd − ΔP: both muscles share the first-order lag τ and the commands are symmetric
//!   (P0 ± ΔPcmd/2), so the difference lags its command with the same τ. With τ = 0 the state is
//!   dropped and ΔP = ΔPcmd (two states).
//!
//! Left out, because they are large-signal effects that a small-signal analysis cannot see: the valves'
//! flow limit (a rate limit on the pressures), the output saturation and its anti-windup, encoder and
//! DAC quantization, and the nonlinear force law beyond its slope at the operating point. Margins are
//! therefore those of small motions about θ = 0; a large step can still saturate or slew-limit.
//!
//! # Sampling
//!
//! The controller ([`crate::controller`]) reads θ at t_k and holds its output over [t_k, t_k + Ts)
//! (zero-order hold, Ts = 1/rate). The plant is discretized exactly: Φ = e^{A·Ts}, Γ = ∫₀^Ts e^{Aσ}dσ·B,
//! from one matrix exponential (Padé 13 with scaling and squaring) of the augmented matrix
//! [[A, I, B], [0, 0, 0]]·Ts, which also yields Ψ = ∫₀^Ts e^{Aσ}dσ, so that Φ − I = A·Ψ is known
//! without cancellation for the frequency response. The PI law per tick is
//! u_k = Kp·e_k + I_k, I_{k+1} = I_k + Ki·Ts·e_k, e_k = r_k − θ_k. Feed-forward and the "filtered"
//! error option act on the reference only, so they do not change the loop. With Ki = 0 the integrator
//! never moves and is left out (Kp = Ki = 0 gives the plant's own poles).
//!
//! # Results
//!
//! - Closed-loop poles: eigenvalues z of the closed-loop matrix on [x; I] (balanced, then Schur),
//!   reported as continuous equivalents s = ln(z)/Ts. Stable iff every |z| < 1.
//! - Open loop L(z) = C(z)·P(z), P(z) = Cy(zI − Φ)⁻¹Γ, C(z) = Kp + Ki·Ts/(z − 1), evaluated on
//!   z = e^{jωTs} over a dense log grid from 0.01 rad/s to just below Nyquist (π/Ts), with crossings
//!   refined by bisection:
//!   - gain margin, at each phase crossover (Im L changes sign with Re L < 0, and at Nyquist itself if
//!     L(−1) < 0): −20·log10|L|; the one of smallest magnitude is reported (as MATLAB's `margin`);
//!   - phase margin, at each gain crossover (|L| = 1): 180° + arg L wrapped to (−180°, 180°]; the
//!     smallest is reported, with its frequency;
//!   - delay margin: the smallest PM/ω_c over the crossovers with PM > 0 (if a stable loop has only
//!     crossovers with PM ≤ 0, their phase is taken modulo 360°); 0 for an unstable loop.
//! - Open-loop programs (free vibration, static staircase) have no controller: the plant's own poles,
//!   no margins.
//!
//! Nothing here panics on finite input: a model whose numbers overflow gives `stable = false`, no
//! poles, an infinite spectral radius and no margins; non-finite points of the frequency response are
//! skipped.

use nalgebra::{Complex, DMatrix, DVector, Schur};
use serde::Serialize;

use crate::controller::Gains;
use crate::plant::PlantConfig;
use crate::spec::{ExperimentConfig, Program};

/// A closed-loop (or plant) pole as its continuous equivalent s = ln(z)/Ts, rad/s.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Pole {
    pub re: f64,
    pub im: f64,
}

/// What the console shows about a loop before launch.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct LoopAnalysis {
    /// Every pole of the sampled loop lies strictly inside the unit circle.
    pub stable: bool,
    /// Continuous equivalents of the sampled poles, least damped (largest real part) first.
    pub poles: Vec<Pole>,
    /// Gain margin, dB (negative: the loop needs less gain to be stable); `None` without a phase
    /// crossover or without a controller.
    pub gain_margin_db: Option<f64>,
    /// Phase margin, degrees; `None` if |L| never crosses 1 or without a controller.
    pub phase_margin_deg: Option<f64>,
    /// Extra pure delay the loop tolerates, seconds; 0 if unstable.
    pub delay_margin_s: Option<f64>,
    /// largest |z| of the sampled closed loop (stability radius), handy for tests
    pub spectral_radius: f64,
    /// Gain-crossover frequency of the reported phase margin, Hz.
    pub crossover_hz: Option<f64>,
    /// Phase-crossover frequency of the reported gain margin, Hz.
    pub phase_crossover_hz: Option<f64>,
    /// The sensitivity peak Ms = max over ω of |1 / (1 + L(e^{jωT}))| (1/Ms is the Nyquist curve's
    /// nearest distance to −1, which covers gain and phase at once); `None` for an unstable loop or
    /// without a controller.
    pub sensitivity_peak: Option<f64>,
}

impl LoopAnalysis {
    /// The answer for a model whose numbers could not be evaluated.
    fn degenerate() -> LoopAnalysis {
        LoopAnalysis {
            stable: false,
            poles: Vec::new(),
            gain_margin_db: None,
            phase_margin_deg: None,
            delay_margin_s: None,
            sensitivity_peak: None,
            spectral_radius: f64::INFINITY,
            crossover_hz: None,
            phase_crossover_hz: None,
        }
    }
}

/// Analyzes an experiment's loop: closed-loop programs through [`analyze_loop`], open-loop programs as
/// the plant alone.
pub fn analyze(config: &ExperimentConfig) -> LoopAnalysis {
    match &config.program {
        Program::ClosedLoop { gains, .. } => analyze_loop(&config.plant, gains, config.rate_hz),
        Program::FreeVibration { .. } | Program::Static { .. } => analyze_open_loop(&config.plant, config.rate_hz),
    }
}

/// Analyzes the PI loop (the PI part of `gains`) around the linearized `plant` sampled at `rate_hz`.
pub fn analyze_loop(plant: &PlantConfig, gains: &Gains, rate_hz: f64) -> LoopAnalysis {
    let Some(sampled) = SampledPlant::new(plant, rate_hz) else {
        return LoopAnalysis::degenerate();
    };
    let (kp, ki) = (gains.kp_pa_per_rad, gains.ki_pa_per_rad_s);
    if !(kp.is_finite() && ki.is_finite()) {
        return LoopAnalysis::degenerate();
    }
    let Some((poles, spectral_radius)) = poles_of(sampled.closed_loop_matrix(kp, ki), sampled.ts) else {
        return LoopAnalysis::degenerate();
    };
    let stable = spectral_radius < 1.0;
    let margins = Margins::of(&sampled, kp, ki, stable);
    LoopAnalysis {
        stable,
        poles,
        gain_margin_db: margins.gain_margin_db,
        phase_margin_deg: margins.phase_margin_deg,
        delay_margin_s: margins.delay_margin_s,
        sensitivity_peak: margins.sensitivity_peak,
        spectral_radius,
        crossover_hz: margins.crossover_hz,
        phase_crossover_hz: margins.phase_crossover_hz,
    }
}

/// The plant alone, sampled at `rate_hz`: its poles and stability, no margins.
fn analyze_open_loop(plant: &PlantConfig, rate_hz: f64) -> LoopAnalysis {
    let Some(sampled) = SampledPlant::new(plant, rate_hz) else {
        return LoopAnalysis::degenerate();
    };
    let Some((poles, spectral_radius)) = poles_of(sampled.phi.clone(), sampled.ts) else {
        return LoopAnalysis::degenerate();
    };
    LoopAnalysis { stable: spectral_radius < 1.0, poles, spectral_radius, ..LoopAnalysis::degenerate() }
}

/// The linear plant discretized with a zero-order hold. θ is state 0 (Cy = e₀ᵀ).
#[derive(Debug, Clone)]
struct SampledPlant {
    ts: f64,
    phi: DMatrix<f64>,
    /// Φ − I, computed as A·Ψ.
    phi_minus_i: DMatrix<f64>,
    gamma: DVector<f64>,
}

impl SampledPlant {
    fn new(plant: &PlantConfig, rate_hz: f64) -> Option<SampledPlant> {
        let ts = 1.0 / rate_hz;
        if !(ts.is_finite() && ts > 0.0) {
            return None;
        }
        let (a, b) = continuous_model(plant)?;
        let n = a.nrows();
        // exp([[A, I, B], [0, 0, 0]]·Ts) = [[Φ, Ψ, Ψ·B], [0, I, 0], [0, 0, 1]].
        let mut m = DMatrix::zeros(2 * n + 1, 2 * n + 1);
        m.view_mut((0, 0), (n, n)).copy_from(&(&a * ts));
        for i in 0..n {
            m[(i, n + i)] = ts;
            m[(i, 2 * n)] = b[i] * ts;
        }
        let e = expm(&m)?;
        let phi = e.view((0, 0), (n, n)).into_owned();
        let psi = e.view((0, n), (n, n)).into_owned();
        let gamma = e.view((0, 2 * n), (n, 1)).column(0).into_owned();
        let phi_minus_i = &a * &psi;
        let finite = phi.iter().chain(phi_minus_i.iter()).chain(gamma.iter()).all(|v| v.is_finite());
        finite.then_some(SampledPlant { ts, phi, phi_minus_i, gamma })
    }

    fn n(&self) -> usize {
        self.phi.nrows()
    }

    /// The sampled closed loop on [x; I] with r = 0: x⁺ = Φx + Γu, u = −Kp·θ + I, I⁺ = I − Ki·Ts·θ.
    /// Without integral action the integrator state is left out.
    fn closed_loop_matrix(&self, kp: f64, ki: f64) -> DMatrix<f64> {
        let n = self.n();
        let size = if ki != 0.0 { n + 1 } else { n };
        let mut m = DMatrix::zeros(size, size);
        m.view_mut((0, 0), (n, n)).copy_from(&self.phi);
        for i in 0..n {
            m[(i, 0)] -= kp * self.gamma[i];
        }
        if ki != 0.0 {
            for i in 0..n {
                m[(i, n)] = self.gamma[i];
            }
            m[(n, 0)] = -ki * self.ts;
            m[(n, n)] = 1.0;
        }
        m
    }
}

/// (A, B) of the linear plant, input ΔPcmd; `None` if the numbers are not finite.
fn continuous_model(plant: &PlantConfig) -> Option<(DMatrix<f64>, DVector<f64>)> {
    let (kd, kc) = plant.linearized();
    let (j, c, tau) = (plant.j_kg_m2, plant.c_nm_s_per_rad, plant.pressure.lag_s);
    let (a, b) = if tau == 0.0 {
        (DMatrix::from_row_slice(2, 2, &[0.0, 1.0, -kd / j, -c / j]), DVector::from_column_slice(&[0.0, kc / j]))
    } else {
        (
            DMatrix::from_row_slice(3, 3, &[0.0, 1.0, 0.0, -kd / j, -c / j, kc / j, 0.0, 0.0, -1.0 / tau]),
            DVector::from_column_slice(&[0.0, 0.0, 1.0 / tau]),
        )
    };
    let finite = a.iter().chain(b.iter()).all(|v| v.is_finite());
    finite.then_some((a, b))
}

/// Matrix exponential by Padé 13 with scaling and squaring (Higham 2005), for any finite matrix.
/// `None` if the result overflows or the Padé denominator cannot be solved.
fn expm(a: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    const B: [f64; 14] = [
        64_764_752_532_480_000.0,
        32_382_376_266_240_000.0,
        7_771_770_303_897_600.0,
        1_187_353_796_428_800.0,
        129_060_195_264_000.0,
        10_559_470_521_600.0,
        670_442_572_800.0,
        33_522_128_640.0,
        1_323_241_920.0,
        40_840_800.0,
        960_960.0,
        16_380.0,
        182.0,
        1.0,
    ];
    const THETA_13: f64 = 5.371_920_351_148_152;
    let n = a.nrows();
    let norm = a.column_iter().map(|c| c.iter().map(|v| v.abs()).sum::<f64>()).fold(0.0, f64::max);
    if !norm.is_finite() {
        return None;
    }
    let s = if norm > THETA_13 { (norm / THETA_13).log2().ceil().max(0.0) as i32 } else { 0 };
    let a = a * 2f64.powi(-s);
    let id = DMatrix::<f64>::identity(n, n);
    let a2 = &a * &a;
    let a4 = &a2 * &a2;
    let a6 = &a4 * &a2;
    let u_inner = &a6 * (&a6 * B[13] + &a4 * B[11] + &a2 * B[9]) + &a6 * B[7] + &a4 * B[5] + &a2 * B[3] + &id * B[1];
    let u = &a * u_inner;
    let v = &a6 * (&a6 * B[12] + &a4 * B[10] + &a2 * B[8]) + &a6 * B[6] + &a4 * B[4] + &a2 * B[2] + &id * B[0];
    let mut r = (&v - &u).lu().solve(&(&v + &u))?;
    for _ in 0..s {
        r = &r * &r;
        if !r.iter().all(|x| x.is_finite()) {
            return None;
        }
    }
    r.iter().all(|x| x.is_finite()).then_some(r)
}

/// Balances `m` in place by powers of two (Parlett–Reinsch, as LAPACK's `dgebal` without
/// permutations): m ← D⁻¹·m·D. Returns the diagonal of D. Entries must be finite.
fn balance(m: &mut DMatrix<f64>) -> Vec<f64> {
    let n = m.nrows();
    let mut d = vec![1.0; n];
    for _sweep in 0..64 {
        let mut converged = true;
        for i in 0..n {
            let (mut c, mut r) = (0.0, 0.0);
            for j in (0..n).filter(|&j| j != i) {
                c += m[(j, i)].abs();
                r += m[(i, j)].abs();
            }
            if c == 0.0 || r == 0.0 || !(c.is_finite() && r.is_finite()) {
                continue;
            }
            let s = c + r;
            let mut f = 1.0;
            let (mut cc, mut guard) = (c, 0);
            while cc < r / 2.0 && guard < 2100 {
                f *= 2.0;
                cc *= 4.0;
                guard += 1;
            }
            while cc > r * 2.0 && guard < 4200 {
                f /= 2.0;
                cc /= 4.0;
                guard += 1;
            }
            if (cc + r) / f < 0.95 * s && f.is_finite() && f > 0.0 {
                converged = false;
                d[i] *= f;
                for j in 0..n {
                    m[(i, j)] /= f;
                    m[(j, i)] *= f;
                }
            }
        }
        if converged {
            break;
        }
    }
    d
}

/// Eigenvalues of a real sampled-system matrix as continuous poles (sorted, least damped first) and
/// the spectral radius. `None` if the matrix is not finite or the Schur iteration fails.
fn poles_of(mut m: DMatrix<f64>, ts: f64) -> Option<(Vec<Pole>, f64)> {
    if !m.iter().all(|v| v.is_finite()) {
        return None;
    }
    balance(&mut m);
    let n = m.nrows();
    let schur = Schur::try_new(m, f64::EPSILON, 1000 * n.max(1))?;
    let z = schur.complex_eigenvalues();
    if !z.iter().all(|z| z.re.is_finite() && z.im.is_finite()) {
        return None;
    }
    let radius = z.iter().map(|z| z.norm()).fold(0.0, f64::max);
    let mut poles: Vec<Pole> = z
        .iter()
        .map(|z| {
            // ln|z| of a pole at the origin (a lag much faster than a tick) would be −∞: clamp.
            let re = z.norm().max(f64::MIN_POSITIVE).ln() / ts;
            let im = z.im.atan2(z.re) / ts;
            Pole { re, im }
        })
        .collect();
    poles.sort_by(|a, b| b.re.total_cmp(&a.re).then(a.im.total_cmp(&b.im)));
    Some((poles, radius))
}

/// Number of points of the frequency grid.
const GRID_POINTS: usize = 3000;
/// Lowest frequency examined, rad/s.
const OMEGA_MIN: f64 = 0.01;
/// Bisection steps to refine a crossing (the bracket shrinks far below the grid's 0.3 % spacing).
const BISECTIONS: usize = 48;

/// L(e^{jωTs}) of the sampled loop, evaluated on a balanced copy of the plant.
struct OpenLoop {
    n: usize,
    ts: f64,
    /// D⁻¹(Φ − I)D.
    phi_minus_i: [[f64; 3]; 3],
    /// D⁻¹Γ.
    gamma: [f64; 3],
    /// Cy·D = D₀₀.
    cy: f64,
    kp: f64,
    ki: f64,
}

impl OpenLoop {
    fn new(p: &SampledPlant, kp: f64, ki: f64) -> OpenLoop {
        let n = p.n();
        let mut m = p.phi_minus_i.clone();
        let d = balance(&mut m);
        let mut phi_minus_i = [[0.0; 3]; 3];
        let mut gamma = [0.0; 3];
        for i in 0..n {
            for j in 0..n {
                phi_minus_i[i][j] = m[(i, j)];
            }
            gamma[i] = p.gamma[i] / d[i];
        }
        OpenLoop { n, ts: p.ts, phi_minus_i, gamma, cy: d[0], kp, ki }
    }

    /// L at ω rad/s, or `None` where it is not finite (a plant pole on the unit circle).
    fn at(&self, omega: f64) -> Option<Complex<f64>> {
        let w = omega * self.ts;
        let half = (w / 2.0).sin();
        // z − 1 without cancellation.
        let zm1 = Complex::new(-2.0 * half * half, w.sin());
        let n = self.n;
        let zero = Complex::new(0.0, 0.0);
        let mut a = [[zero; 3]; 3];
        let mut v = [zero; 3];
        for (i, row) in a.iter_mut().enumerate().take(n) {
            for (x, phi) in row.iter_mut().zip(&self.phi_minus_i[i]) {
                *x = Complex::new(-phi, 0.0);
            }
            row[i] += zm1;
            v[i] = Complex::new(self.gamma[i], 0.0);
        }
        // Gaussian elimination with partial pivoting.
        for k in 0..n {
            let p = (k..n).max_by(|&x, &y| a[x][k].norm().total_cmp(&a[y][k].norm()))?;
            if a[p][k].norm() == 0.0 {
                return None;
            }
            a.swap(k, p);
            v.swap(k, p);
            let (top, bottom) = a.split_at_mut(k + 1);
            let pivot = &top[k];
            let (v_top, v_bottom) = v.split_at_mut(k + 1);
            for (row, vi) in bottom.iter_mut().zip(v_bottom.iter_mut()).take(n - k - 1) {
                let f = row[k] / pivot[k];
                for (x, p) in row[k..n].iter_mut().zip(&pivot[k..n]) {
                    *x -= f * p;
                }
                *vi -= f * v_top[k];
            }
        }
        for k in (0..n).rev() {
            let s: Complex<f64> = a[k][k + 1..n].iter().zip(&v[k + 1..n]).map(|(x, y)| x * y).sum();
            v[k] = (v[k] - s) / a[k][k];
        }
        let plant = v[0] * self.cy;
        let controller = if self.ki != 0.0 {
            Complex::new(self.kp, 0.0) + self.ki * self.ts / zm1
        } else {
            Complex::new(self.kp, 0.0)
        };
        let l = controller * plant;
        (l.re.is_finite() && l.im.is_finite()).then_some(l)
    }

    /// Bisects [lo, hi] (log-frequency) for the sign change of `f(L)`; returns ω and L there.
    fn refine(&self, mut lo: f64, mut hi: f64, f: impl Fn(Complex<f64>) -> f64) -> Option<(f64, Complex<f64>)> {
        let f_lo = f(self.at(lo)?);
        for _ in 0..BISECTIONS {
            let mid = (lo * hi).sqrt();
            let f_mid = f(self.at(mid)?);
            if (f_mid >= 0.0) == (f_lo >= 0.0) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let omega = (lo * hi).sqrt();
        Some((omega, self.at(omega)?))
    }
}

#[derive(Debug, Default)]
struct Margins {
    gain_margin_db: Option<f64>,
    phase_margin_deg: Option<f64>,
    delay_margin_s: Option<f64>,
    crossover_hz: Option<f64>,
    phase_crossover_hz: Option<f64>,
    sensitivity_peak: Option<f64>,
}

impl Margins {
    fn of(p: &SampledPlant, kp: f64, ki: f64, stable: bool) -> Margins {
        let open = OpenLoop::new(p, kp, ki);
        let nyquist = std::f64::consts::PI / p.ts;
        let w_min = OMEGA_MIN.min(nyquist * 1e-6);
        let w_max = nyquist * (1.0 - 1e-7);
        let ratio = (w_max / w_min).ln() / (GRID_POINTS - 1) as f64;
        let grid: Vec<(f64, Option<Complex<f64>>)> = (0..GRID_POINTS)
            .map(|i| {
                let w = if i + 1 == GRID_POINTS { w_max } else { w_min * (ratio * i as f64).exp() };
                (w, open.at(w))
            })
            .collect();

        // (ω, PM°) at each gain crossover, (ω, GM dB) at each phase crossover.
        let mut gain_crossovers: Vec<(f64, f64)> = Vec::new();
        let mut phase_crossovers: Vec<(f64, f64)> = Vec::new();
        let log_mag = |l: Complex<f64>| l.norm().ln();
        for pair in grid.windows(2) {
            let ((w0, Some(l0)), (w1, Some(l1))) = (pair[0], pair[1]) else {
                continue;
            };
            let (m0, m1) = (log_mag(l0), log_mag(l1));
            if m0.is_finite()
                && m1.is_finite()
                && (m0 >= 0.0) != (m1 >= 0.0)
                && let Some((w, l)) = open.refine(w0, w1, log_mag)
            {
                let pm = wrap_deg(180.0 + l.im.atan2(l.re).to_degrees());
                gain_crossovers.push((w, pm));
            }
            if (l0.im >= 0.0) != (l1.im >= 0.0)
                && let Some((w, l)) = open.refine(w0, w1, |l| l.im)
                && l.re < 0.0
                && l.norm() > 0.0
            {
                phase_crossovers.push((w, -20.0 * l.norm().log10()));
            }
        }
        // At Nyquist L is real: a negative value is a phase crossover (the pole that a larger gain would
        // push out of the unit circle at z = −1).
        if let Some(l) = open.at(nyquist)
            && l.re < 0.0
        {
            phase_crossovers.push((nyquist, -20.0 * l.re.abs().log10()));
        }

        let phase_crossovers: Vec<(f64, f64)> = phase_crossovers.into_iter().filter(|(_, g)| g.is_finite()).collect();
        let gm = phase_crossovers.iter().copied().min_by(|a, b| a.1.abs().total_cmp(&b.1.abs()));
        let gain_crossovers: Vec<(f64, f64)> = gain_crossovers.into_iter().filter(|(_, pm)| pm.is_finite()).collect();
        let pm = gain_crossovers.iter().copied().min_by(|a, b| a.1.total_cmp(&b.1));

        let delay_margin_s = if !stable {
            Some(0.0)
        } else if gain_crossovers.is_empty() {
            None
        } else {
            let positive = gain_crossovers.iter().filter(|(_, pm)| *pm > 0.0);
            let from_positive = positive.map(|(w, pm)| pm.to_radians() / w).min_by(f64::total_cmp);
            from_positive.or_else(|| {
                gain_crossovers.iter().map(|(w, pm)| pm.rem_euclid(360.0).to_radians() / w).min_by(f64::total_cmp)
            })
        };

        let hz = |w: f64| w / std::f64::consts::TAU;
        let sensitivity_peak = if stable { sensitivity_peak(&open, &grid) } else { None };
        Margins {
            sensitivity_peak,
            gain_margin_db: gm.map(|g| g.1),
            phase_margin_deg: pm.map(|p| p.1),
            delay_margin_s,
            crossover_hz: pm.map(|p| hz(p.0)),
            phase_crossover_hz: gm.map(|g| hz(g.0)),
        }
    }
}

/// Ms on the grid, refined by a golden-section search between the best point's neighbours.
fn sensitivity_peak(open: &OpenLoop, grid: &[(f64, Option<Complex<f64>>)]) -> Option<f64> {
    let distance = |l: Complex<f64>| (l + 1.0).norm();
    let (best, _) = grid
        .iter()
        .enumerate()
        .filter_map(|(i, (_, l))| l.map(|l| (i, distance(l))))
        .filter(|(_, d)| d.is_finite())
        .min_by(|a, b| a.1.total_cmp(&b.1))?;
    let (mut lo, mut hi) = (grid[best.saturating_sub(1)].0.ln(), grid[(best + 1).min(grid.len() - 1)].0.ln());
    let at = |log_w: f64| open.at(log_w.exp()).map_or(f64::INFINITY, distance);
    let golden = (5f64.sqrt() - 1.0) / 2.0;
    for _ in 0..BISECTIONS {
        let (a, b) = (hi - golden * (hi - lo), lo + golden * (hi - lo));
        if at(a) < at(b) {
            hi = b;
        } else {
            lo = a;
        }
    }
    let nearest = at((lo + hi) / 2.0).min(grid[best].1.map_or(f64::INFINITY, distance));
    (nearest > 0.0 && nearest.is_finite()).then(|| 1.0 / nearest)
}

/// Wraps degrees to (−180, 180].
fn wrap_deg(deg: f64) -> f64 {
    let w = deg.rem_euclid(360.0);
    if w > 180.0 { w - 360.0 } else { w }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::muscle::MuscleId;
    use crate::plant::PlantModel;
    use crate::units::PA_PER_PSI;

    fn plant(m: MuscleId, lag_s: f64) -> PlantConfig {
        let mut p = PlantConfig::from_preset(m.preset());
        p.model = PlantModel::Linear;
        p.quantization = false;
        p.pressure.lag_s = lag_s;
        p.pressure.max_rate_pa_per_s = None;
        p
    }

    fn pi(kp_psi: f64, ki_psi: f64) -> Gains {
        Gains { kp_pa_per_rad: kp_psi * PA_PER_PSI, ki_pa_per_rad_s: ki_psi * PA_PER_PSI, feed_forward: None }
    }

    fn table_4_1(m: MuscleId) -> Gains {
        let p = &m.preset().pi;
        pi(p.kp_psi_per_rad, p.ki_psi_per_rad_s)
    }

    /// Roots of J s³ + c s² + (Kd + Kp·Kc) s + Ki·Kc from the companion matrix.
    fn continuous_roots(p: &PlantConfig, g: &Gains) -> Vec<Complex<f64>> {
        let (kd, kc) = p.linearized();
        let j = p.j_kg_m2;
        let (a2, a1, a0) = (p.c_nm_s_per_rad / j, (kd + g.kp_pa_per_rad * kc) / j, g.ki_pa_per_rad_s * kc / j);
        let companion = DMatrix::from_row_slice(3, 3, &[0.0, 1.0, 0.0, 0.0, 0.0, 1.0, -a0, -a1, -a2]);
        companion.complex_eigenvalues().iter().copied().collect()
    }

    fn routh_stable(p: &PlantConfig, g: &Gains) -> bool {
        let (kd, kc) = p.linearized();
        let (a3, a2, a1, a0) = (p.j_kg_m2, p.c_nm_s_per_rad, kd + g.kp_pa_per_rad * kc, g.ki_pa_per_rad_s * kc);
        a3 > 0.0 && a2 > 0.0 && a1 > 0.0 && a0 > 0.0 && a2 * a1 > a3 * a0
    }

    #[test]
    fn own_expm_matches_nalgebra_and_the_scalar_case() {
        let m = DMatrix::from_row_slice(3, 3, &[0.1, 2.0, -0.3, -4.0, -0.5, 1.0, 0.0, 0.7, -9.0]);
        let ours = expm(&m).unwrap();
        let theirs = m.exp();
        assert!((&ours - &theirs).norm() < 1e-12 * theirs.norm(), "{ours} vs {theirs}");
        let big = DMatrix::from_row_slice(1, 1, &[-30.0]);
        assert!((expm(&big).unwrap()[(0, 0)] - (-30.0f64).exp()).abs() < 1e-25);
        assert!(expm(&DMatrix::from_row_slice(1, 1, &[1e300])).is_none());
    }

    #[test]
    fn discretization_matches_the_closed_form_of_the_pressure_lag() {
        let p = plant(MuscleId::Rub125, 0.004);
        let s = SampledPlant::new(&p, 1000.0).unwrap();
        let decay = (-1e-3f64 / 0.004).exp();
        assert!((s.phi[(2, 2)] - decay).abs() < 1e-14);
        assert!((s.gamma[2] - (1.0 - decay)).abs() < 1e-14);
        assert!((s.phi_minus_i[(2, 2)] - (decay - 1.0)).abs() < 1e-16);
    }

    /// At 10 kHz without lag the sampled loop is nearly the continuous one.
    #[test]
    fn fast_sampling_without_lag_approaches_the_continuous_cubic() {
        for m in MuscleId::ALL {
            let p = plant(m, 0.0);
            let g = table_4_1(m);
            let a = analyze_loop(&p, &g, 10_000.0);
            assert_eq!(a.poles.len(), 3, "{m}");
            for root in continuous_roots(&p, &g) {
                let closest =
                    a.poles.iter().map(|q| (Complex::new(q.re, q.im) - root).norm()).fold(f64::INFINITY, f64::min);
                assert!(closest < 0.01 * root.norm(), "{m}: {root} vs {:?}", a.poles);
            }
            assert_eq!(a.stable, continuous_roots(&p, &g).iter().all(|r| r.re < 0.0), "{m}");
        }
    }

    #[test]
    fn routh_hurwitz_agrees_with_the_sampled_loop_at_high_rate() {
        let mut checked = [0, 0];
        for m in MuscleId::ALL {
            let p = plant(m, 0.0);
            let base = table_4_1(m);
            for (kp_mul, ki_mul) in
                [(1.0, 1.0), (0.1, 1.0), (0.1, 3.0), (0.2, 5.0), (2.0, 1.0), (1.0, 10.0), (0.0, 0.5)]
            {
                let g = pi(base.kp_pa_per_rad / PA_PER_PSI * kp_mul, base.ki_pa_per_rad_s / PA_PER_PSI * ki_mul);
                // Skip gain sets the sampling could tip either way.
                let (kd, kc) = p.linearized();
                let (a3, a2, a1, a0) = (p.j_kg_m2, p.c_nm_s_per_rad, kd + g.kp_pa_per_rad * kc, g.ki_pa_per_rad_s * kc);
                if ((a2 * a1 - a3 * a0) / (a3 * a0)).abs() < 0.05 {
                    continue;
                }
                let expected = routh_stable(&p, &g);
                let a = analyze_loop(&p, &g, 10_000.0);
                assert_eq!(a.stable, expected, "{m} ×({kp_mul}, {ki_mul}): radius {}", a.spectral_radius);
                checked[expected as usize] += 1;
            }
        }
        assert!(checked[0] >= 3 && checked[1] >= 3, "{checked:?}");
    }

    /// Ms bounds both margins (GM ≥ Ms/(Ms−1), PM ≥ 2·asin(1/(2·Ms))), is at least 1 wherever the
    /// loop has a crossover, grows as the gain nears the stability limit, and is absent once the
    /// loop is unstable.
    #[test]
    fn the_sensitivity_peak_bounds_both_margins_and_grows_toward_instability() {
        let g = table_4_1(MuscleId::Rub125);
        let scaled = |f: f64| Gains {
            kp_pa_per_rad: g.kp_pa_per_rad * f,
            ki_pa_per_rad_s: g.ki_pa_per_rad_s * f,
            feed_forward: None,
        };
        let mut peaks = Vec::new();
        for m in MuscleId::ALL {
            for lag in [0.0, 0.001, 0.005] {
                let a = analyze_loop(&plant(m, lag), &table_4_1(m), 1000.0);
                if !a.stable {
                    assert_eq!(a.sensitivity_peak, None, "{m} lag {lag}: {a:?}");
                    continue;
                }
                let ms = a.sensitivity_peak.expect("a stable loop has a peak");
                assert!(ms >= 1.0, "{m} lag {lag}: Ms {ms}");
                if let Some(gm) = a.gain_margin_db {
                    let bound = 20.0 * (ms / (ms - 1.0)).log10();
                    assert!(gm >= bound - 1e-6, "{m} lag {lag}: GM {gm} dB below Ms's bound {bound}");
                }
                if let Some(pm) = a.phase_margin_deg {
                    let bound = 2.0 * (1.0 / (2.0 * ms)).asin().to_degrees();
                    assert!(pm >= bound - 1e-6, "{m} lag {lag}: PM {pm}° below Ms's bound {bound}");
                }
            }
        }
        let p = plant(MuscleId::Rub125, 0.001);
        let gm = analyze_loop(&p, &g, 1000.0).gain_margin_db.expect("a gain margin");
        let limit = 10f64.powf(gm / 20.0);
        for f in [0.25, 0.5, 0.8, 0.95] {
            peaks.push(analyze_loop(&p, &scaled(limit * f), 1000.0).sensitivity_peak.expect("stable"));
        }
        assert!(peaks.windows(2).all(|w| w[1] > w[0]), "Ms grows toward the limit: {peaks:?}");
        assert!(peaks[3] > 10.0, "5 % below the limit the curve passes close to −1: {peaks:?}");
        assert_eq!(analyze_loop(&p, &scaled(limit * 1.05), 1000.0).sensitivity_peak, None);
    }

    #[test]
    fn margins_are_sensible() {
        let p = plant(MuscleId::Rub125, 0.001);
        let stable = analyze_loop(&p, &table_4_1(MuscleId::Rub125), 1000.0);
        assert!(stable.stable);
        let (gm, pm, dm) =
            (stable.gain_margin_db.unwrap(), stable.phase_margin_deg.unwrap(), stable.delay_margin_s.unwrap());
        assert!(gm > 0.0 && pm > 0.0 && dm > 0.0, "{stable:?}");
        // Raising the gain by a bit less than the gain margin keeps it stable, a bit more does not.
        let k = 10f64.powf(gm / 20.0);
        let g = table_4_1(MuscleId::Rub125);
        let scaled = |f: f64| Gains {
            kp_pa_per_rad: g.kp_pa_per_rad * f,
            ki_pa_per_rad_s: g.ki_pa_per_rad_s * f,
            feed_forward: None,
        };
        assert!(analyze_loop(&p, &scaled(k * 0.98), 1000.0).stable);
        let over = analyze_loop(&p, &scaled(k * 1.02), 1000.0);
        assert!(!over.stable);
        assert!(over.gain_margin_db.unwrap() < 0.0 || over.phase_margin_deg.unwrap() < 0.0, "{over:?}");
        assert_eq!(over.delay_margin_s, Some(0.0));
        // The delay margin is the phase margin over the crossover frequency.
        let wc = stable.crossover_hz.unwrap() * std::f64::consts::TAU;
        assert!((dm - pm.to_radians() / wc).abs() < 1e-12);

        // A large lag destabilizes the Table 4.1 loop.
        let laggy = analyze_loop(&plant(MuscleId::Rub125, 0.05), &table_4_1(MuscleId::Rub125), 1000.0);
        assert!(!laggy.stable);
        assert!(laggy.gain_margin_db.unwrap() < 0.0 || laggy.phase_margin_deg.unwrap() < 0.0, "{laggy:?}");
    }

    /// A pure delay of whole ticks (a shift register on the command, modelled exactly) is tolerated up
    /// to the delay margin and not one tick beyond.
    #[test]
    fn delay_margin_matches_added_sample_delays() {
        for m in MuscleId::ALL {
            let p = plant(m, 0.002);
            let g = table_4_1(m);
            let a = analyze_loop(&p, &g, 1000.0);
            let dm = a.delay_margin_s.unwrap();
            let s = SampledPlant::new(&p, 1000.0).unwrap();
            // Delay the command by d ticks with a shift register: states n+1..=n+d hold u_{k−1}..u_{k−d}.
            let stable_with_delay = |d: usize| {
                let n = s.n();
                let size = n + 1 + d;
                let mut m = DMatrix::zeros(size, size);
                m.view_mut((0, 0), (n, n)).copy_from(&s.phi);
                // u_k = −Kp θ + I, written into `row` scaled by `scale`.
                let u_row = |m: &mut DMatrix<f64>, row: usize, scale: f64| {
                    m[(row, 0)] += -g.kp_pa_per_rad * scale;
                    m[(row, n)] += scale;
                };
                if d == 0 {
                    for i in 0..n {
                        u_row(&mut m, i, s.gamma[i]);
                    }
                } else {
                    for i in 0..n {
                        m[(i, n + d)] = s.gamma[i];
                    }
                    u_row(&mut m, n + 1, 1.0);
                    for k in 1..d {
                        m[(n + 1 + k, n + k)] = 1.0;
                    }
                }
                m[(n, 0)] = -g.ki_pa_per_rad_s * s.ts;
                m[(n, n)] = 1.0;
                poles_of(m, s.ts).unwrap().1 < 1.0
            };
            // An extra d-tick delay multiplies L by e^{−jωd·Ts} exactly: the edge is at d·Ts = delay margin.
            let ticks = dm / s.ts;
            assert!(ticks >= 1.0, "{m}: {ticks}");
            assert!(stable_with_delay(ticks.floor() as usize), "{m}: dm {dm}");
            assert!(!stable_with_delay(ticks.floor() as usize + 1), "{m}: dm {dm}");
        }
    }

    #[test]
    fn open_loop_programs_and_zero_gains_give_the_plant_poles() {
        let p = plant(MuscleId::Am04, 0.001);
        let zero = analyze_loop(&p, &pi(0.0, 0.0), 1000.0);
        assert!(zero.stable);
        assert_eq!(zero.poles.len(), 3);
        assert_eq!((zero.gain_margin_db, zero.phase_margin_deg, zero.delay_margin_s), (None, None, None));
        let open = analyze_open_loop(&p, 1000.0);
        assert_eq!(open.poles, zero.poles);
        // The mechanical pair: ωn = √(Kd/J), ζ from c.
        let (j, c, k) = (p.j_kg_m2, p.c_nm_s_per_rad, p.kd_nm_per_rad);
        let wd = (k / j - (c / (2.0 * j)).powi(2)).sqrt();
        let pair = open.poles.iter().find(|q| q.im > 0.0).unwrap();
        assert!((pair.re + c / (2.0 * j)).abs() < 1e-6 && (pair.im - wd).abs() < 1e-6, "{pair:?}");
    }

    #[test]
    fn no_panics_on_extreme_finite_input() {
        let p = plant(MuscleId::Rub125, 0.001);
        for (kp, ki) in [(1e12, 1e12), (1e300, 0.0), (-1e5, 3.0), (0.0, 1e300), (1e-300, 1e-300)] {
            let a = analyze_loop(&p, &Gains { kp_pa_per_rad: kp, ki_pa_per_rad_s: ki, feed_forward: None }, 1000.0);
            assert!(!a.spectral_radius.is_nan(), "{kp} {ki}: {a:?}");
        }
        let mut weird = p;
        weird.pressure.lag_s = 1e-300;
        let _ = analyze_loop(&weird, &table_4_1(MuscleId::Rub125), 1000.0);
        weird.j_kg_m2 = 0.0;
        assert!(!analyze_loop(&weird, &table_4_1(MuscleId::Rub125), 1000.0).stable);
        weird.j_kg_m2 = 1e-300;
        let _ = analyze_loop(&weird, &table_4_1(MuscleId::Rub125), 1e-300);
        let _ = analyze_loop(&p, &table_4_1(MuscleId::Rub125), 0.0);
        let _ = analyze_loop(&p, &table_4_1(MuscleId::Rub125), 1e300);
        let mut undamped = p;
        undamped.c_nm_s_per_rad = 0.0;
        let _ = analyze_loop(&undamped, &table_4_1(MuscleId::Rub125), 1000.0);
    }
}
