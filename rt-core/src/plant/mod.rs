//! The simulated rig: link mechanics, muscle forces, pneumatics and the I/O chain.
//!
//! Mechanics (Eq. 3.45): J·θ'' + c·θ' = M, with M from
//! - [`PlantModel::Linear`], Eq. 3.43/3.46: M = Kc·(P1 − P2) − Kd·θ, or
//! - [`PlantModel::Nonlinear`]: M = (F1 − F2)·r with F from a [`ForceLaw`] and ε1,2 = ε0 ± rθ/Ln.
//!
//! Pressures follow their valves through [`PressureDynamics`] (solved exactly over a tick), the
//! mechanics are integrated with classical RK4 over the tick, and the controller sees the world through
//! the [`IoChain`]. The true parameters are Table 4.1's J, c, Kd and Kc, unless the description gives
//! identified ones (`plant.kd_nm_per_rad`, `c_nm_s_per_rad`, `kc_m3`).

pub mod force;
pub mod io;
pub mod pneumatics;

use serde::{Deserialize, Serialize};

pub use force::ForceLaw;
pub use io::{IoChain, IoOptions};
pub use pneumatics::PressureDynamics;

use crate::muscle::MusclePreset;
use crate::rig::{PressureCommand, Rig, RigFault, SensorReading, ValveOutput};

/// Which equation of motion the simulator integrates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum PlantModel {
    Linear,
    Nonlinear,
}

/// A fully resolved plant description (SI), built from a preset plus the experiment's overrides.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PlantConfig {
    pub model: PlantModel,
    pub force_law: ForceLaw,
    pub j_kg_m2: f64,
    pub c_nm_s_per_rad: f64,
    pub kd_nm_per_rad: f64,
    pub kc_m3: f64,
    pub r_m: f64,
    pub ln_m: f64,
    pub operating_contraction: f64,
    /// Basic pressure both muscles start at and the safe state returns to.
    pub basic_pressure_pa: f64,
    /// The highest pressure a valve is commanded to (the lower bound is 0 Pa gauge).
    pub max_pressure_pa: f64,
    pub pressure: PressureDynamicsConfig,
    pub quantization: bool,
    pub noise: bool,
    pub seed: u64,
}

/// Serializable mirror of [`PressureDynamics`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PressureDynamicsConfig {
    pub lag_s: f64,
    /// `None` means no flow limit.
    pub max_rate_pa_per_s: Option<f64>,
}

impl PlantConfig {
    /// The preset's plant with its default assumptions: nonlinear, experimental force law, quantized
    /// I/O, no noise.
    pub fn from_preset(preset: &MusclePreset) -> PlantConfig {
        let a = &preset.assumptions;
        PlantConfig {
            model: PlantModel::Nonlinear,
            force_law: ForceLaw::experimental(preset),
            j_kg_m2: preset.pi.j_kg_m2,
            c_nm_s_per_rad: preset.pi.c_nm_s_per_rad,
            kd_nm_per_rad: preset.pi.kd_nm_per_rad,
            kc_m3: preset.pi.kc_m3,
            r_m: preset.pi.r_m,
            ln_m: preset.pi.ln_m,
            operating_contraction: a.operating_contraction,
            basic_pressure_pa: preset.basic_pressure_pa(),
            max_pressure_pa: crate::units::psi_to_pa(a.max_pressure_psi),
            pressure: PressureDynamicsConfig {
                lag_s: a.pressure_lag_s,
                max_rate_pa_per_s: Some(crate::units::psi_to_pa(a.max_pressure_rate_psi_per_s)),
            },
            quantization: true,
            noise: false,
            seed: 0,
        }
    }

    pub fn pressure_dynamics(&self) -> PressureDynamics {
        PressureDynamics {
            lag_s: self.pressure.lag_s,
            max_rate_pa_per_s: self.pressure.max_rate_pa_per_s.unwrap_or(f64::INFINITY),
        }
    }
}

/// The true (unmeasured) state of the simulated rig, for tests and for checking identification.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct PlantState {
    pub theta_rad: f64,
    pub omega_rad_s: f64,
    pub p1_pa: f64,
    pub p2_pa: f64,
}

/// The simulated rig.
#[derive(Debug, Clone)]
pub struct SimRig {
    config: PlantConfig,
    dynamics: PressureDynamics,
    io: IoChain,
    state: PlantState,
    /// Pressures the valves currently deliver.
    valve_pa: [f64; 2],
    /// (dt, exp(−dt/τ), exp(−dt/2τ)) of the last `advance`, so a fixed-rate run computes them once.
    decay_cache: (f64, f64, f64),
    /// 1/J and r/Ln, precomputed: divisions dominate the RK4 otherwise.
    inv_j: f64,
    r_over_ln: f64,
    /// Whether the flow limit bound either muscle at the start of the last `advance`.
    flow_limited: bool,
}

impl SimRig {
    /// A rig at rest at θ = 0 with both muscles and valves at P0.
    pub fn new(config: PlantConfig) -> SimRig {
        let p0 = config.basic_pressure_pa;
        SimRig {
            dynamics: config.pressure_dynamics(),
            io: IoChain::new(IoOptions { quantization: config.quantization, noise: config.noise, seed: config.seed }),
            state: PlantState { theta_rad: 0.0, omega_rad_s: 0.0, p1_pa: p0, p2_pa: p0 },
            valve_pa: [p0, p0],
            decay_cache: (f64::NAN, 0.0, 0.0),
            inv_j: 1.0 / config.j_kg_m2,
            r_over_ln: config.r_m / config.ln_m,
            flow_limited: false,
            config,
        }
    }

    /// Holds the link at `theta_rad`, at rest (the start of a free-vibration test).
    fn hold_at(&mut self, theta_rad: f64) {
        self.state.theta_rad = theta_rad;
        self.state.omega_rad_s = 0.0;
    }

    pub fn state(&self) -> PlantState {
        self.state
    }

    /// Whether the valves' flow limit bound either muscle's pressure over the last
    /// [`advance`](Rig::advance) (its gap to the valve was wider than the lag closes within the rate
    /// limit when the tick began). False before the first advance and without a flow limit.
    pub fn flow_limited(&self) -> bool {
        self.flow_limited
    }

    /// Net torque on the link, N·m, without damping.
    #[inline]
    fn torque_nm(&self, theta: f64, p1: f64, p2: f64) -> f64 {
        let c = &self.config;
        match c.model {
            PlantModel::Linear => c.kc_m3 * (p1 - p2) - c.kd_nm_per_rad * theta,
            PlantModel::Nonlinear => {
                let d_eps = self.r_over_ln * theta;
                let f1 = c.force_law.force_n(p1, c.operating_contraction + d_eps);
                let f2 = c.force_law.force_n(p2, c.operating_contraction - d_eps);
                (f1 - f2) * c.r_m
            }
        }
    }

    #[inline]
    fn acceleration(&self, theta: f64, omega: f64, p: (f64, f64)) -> f64 {
        (self.torque_nm(theta, p.0, p.1) - self.config.c_nm_s_per_rad * omega) * self.inv_j
    }
}

impl Rig for SimRig {
    fn read_sensors(&mut self) -> Result<SensorReading, RigFault> {
        Ok(SensorReading {
            theta_rad: self.io.encoder(self.state.theta_rad),
            p1_pa: self.io.pressure_sensor(self.state.p1_pa),
            p2_pa: self.io.pressure_sensor(self.state.p2_pa),
        })
    }

    fn write_valves(&mut self, command: PressureCommand) -> Result<ValveOutput, RigFault> {
        let max = self.config.max_pressure_pa;
        let v1 = self.io.valve_volts(command.p1_pa.clamp(0.0, max));
        let v2 = self.io.valve_volts(command.p2_pa.clamp(0.0, max));
        self.valve_pa = [self.io.valve_output_pa(0, v1), self.io.valve_output_pa(1, v2)];
        Ok(ValveOutput { v1_volts: v1, v2_volts: v2 })
    }

    fn safe_command(&self) -> PressureCommand {
        let p0 = self.config.basic_pressure_pa;
        PressureCommand { p1_pa: p0, p2_pa: p0 }
    }

    fn place_link(&mut self, theta_rad: f64) -> bool {
        self.hold_at(theta_rad);
        true
    }

    fn advance(&mut self, dt_s: f64) {
        let s = self.state;
        let d = &self.dynamics;
        let [t1, t2] = self.valve_pa;
        let half = dt_s / 2.0;
        if self.decay_cache.0 != dt_s {
            self.decay_cache = (dt_s, d.decay(dt_s), d.decay(half));
        }
        let (_, full_decay, half_decay) = self.decay_cache;
        self.flow_limited = d.rate_limited(s.p1_pa, t1) || d.rate_limited(s.p2_pa, t2);
        let p_start = (s.p1_pa, s.p2_pa);
        let p_mid =
            (d.advance_with_decay(s.p1_pa, t1, half, half_decay), d.advance_with_decay(s.p2_pa, t2, half, half_decay));
        let p_end =
            (d.advance_with_decay(s.p1_pa, t1, dt_s, full_decay), d.advance_with_decay(s.p2_pa, t2, dt_s, full_decay));

        let (x, v) = (s.theta_rad, s.omega_rad_s);
        let k1x = v;
        let k1v = self.acceleration(x, v, p_start);
        let k2x = v + half * k1v;
        let k2v = self.acceleration(x + half * k1x, k2x, p_mid);
        let k3x = v + half * k2v;
        let k3v = self.acceleration(x + half * k2x, k3x, p_mid);
        let k4x = v + dt_s * k3v;
        let k4v = self.acceleration(x + dt_s * k3x, k4x, p_end);

        self.state = PlantState {
            theta_rad: x + dt_s / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x),
            omega_rad_s: v + dt_s / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v),
            p1_pa: p_end.0,
            p2_pa: p_end.1,
        };
    }
}

impl PlantConfig {
    /// The plant's small-signal stiffness and pressure gain about θ = 0 with both muscles at P0:
    /// (Kd in N·m/rad, Kc in m³), found by central differences of the torque this model integrates.
    /// For the presets at their own P0 these are Table 4.1's Kd and Kc.
    pub fn linearized(&self) -> (f64, f64) {
        let rig = SimRig::new(*self);
        let p0 = self.basic_pressure_pa;
        let (h_theta, h_dp) = (1e-6, 1.0);
        let kd = -(rig.torque_nm(h_theta, p0, p0) - rig.torque_nm(-h_theta, p0, p0)) / (2.0 * h_theta);
        let kc = (rig.torque_nm(0.0, p0 + h_dp / 2.0, p0 - h_dp / 2.0)
            - rig.torque_nm(0.0, p0 - h_dp / 2.0, p0 + h_dp / 2.0))
            / (2.0 * h_dp);
        (kd, kc)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::muscle::MuscleId;

    /// The free response of the linear plant matches the analytic damped oscillation.
    #[test]
    fn linear_free_vibration_matches_the_analytic_solution() {
        let preset = MuscleId::Rub125.preset();
        let mut config = PlantConfig::from_preset(preset);
        config.model = PlantModel::Linear;
        config.quantization = false;
        let mut rig = SimRig::new(config);
        let theta0 = 0.05;
        rig.hold_at(theta0);
        let dt = 1e-3;
        let (j, c, k) = (config.j_kg_m2, config.c_nm_s_per_rad, config.kd_nm_per_rad);
        let wn = (k / j).sqrt();
        let zeta = c / (2.0 * (j * k).sqrt());
        let wd = wn * (1.0 - zeta * zeta).sqrt();
        for i in 1..=500 {
            rig.advance(dt);
            let t = i as f64 * dt;
            let exact = theta0 * (-zeta * wn * t).exp() * ((wd * t).cos() + zeta * wn / wd * (wd * t).sin());
            assert!((rig.state().theta_rad - exact).abs() < 1e-6, "t = {t}");
        }
    }

    /// Both models agree for small symmetric motions.
    #[test]
    fn nonlinear_and_linear_agree_near_the_operating_point() {
        for m in MuscleId::ALL {
            let mut nl_cfg = PlantConfig::from_preset(m.preset());
            nl_cfg.quantization = false;
            let lin_cfg = PlantConfig { model: PlantModel::Linear, ..nl_cfg };
            let (mut lin, mut nl) = (SimRig::new(lin_cfg), SimRig::new(nl_cfg));
            let p0 = lin_cfg.basic_pressure_pa;
            let cmd = PressureCommand { p1_pa: p0 + 5_000.0, p2_pa: p0 - 5_000.0 };
            for _ in 0..2000 {
                lin.write_valves(cmd).unwrap();
                nl.write_valves(cmd).unwrap();
                lin.advance(1e-3);
                nl.advance(1e-3);
            }
            let (a, b) = (lin.state().theta_rad, nl.state().theta_rad);
            assert!((a - b).abs() < 1e-3 * a.abs(), "{m}: {a} vs {b}");
            let expected = lin_cfg.kc_m3 * 10_000.0 / lin_cfg.kd_nm_per_rad;
            assert!((a - expected).abs() < 0.01 * expected, "{m}: {a} vs static {expected}");
        }
    }
}
