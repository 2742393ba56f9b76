//! Muscle force laws and the two-muscle torque, with parameters derived from the preset so that the
//! linearization about (P0, ε0) reproduces Table 4.1's Kd and Kc.
//!
//! Derivation (Eq. 3.36–3.44): a muscle's force linearizes to δF = Ka·δP + Kb·δε, and the pair gives
//! Kc = Ka·r and Kd = −2·Kb·r²/Ln. So a law is consistent with the tables when, at (P0, ε0),
//! ∂F/∂P = Ka = Kc/r and ∂F/∂ε = Kb = −Kd·Ln/(2r²).
//!
//! - Experimental, Eq. 3.29, F = (aP + b)ε + (cP + d): §3.2 says the slope and the ε = 0 force both
//!   scale with pressure, so b = d = 0; then ∂F/∂ε = aP0 gives a = Kb/P0 and ∂F/∂P = aε0 + c gives
//!   c = Ka − a·ε0. For symmetric pressures the torque is then exactly Kc·ΔP − Kd·θ·(P1+P2)/(2P0).
//! - Theoretical, Eq. 3.27–3.28, F = A(B(1−ε)² − 1)P: with u = 1 − ε0, ∂F/∂ε = −2ABuP0 = Kb and
//!   ∂F/∂P = A(Bu² − 1) = Ka give AB = −Kb/(2uP0) and A = AB·u² − Ka. (The A, B so found do not
//!   correspond to one braid angle with Table 2.1's diameter: Fig. 3.5's point that theory and
//!   experiment disagree.)
//!
//! Muscles only pull: a negative force is clamped to zero.

use serde::Serialize;

use crate::muscle::MusclePreset;

/// Which law gives each muscle's force.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "law", rename_all = "snake_case")]
pub enum ForceLaw {
    /// Eq. 3.29 with coefficients a, b, c, d (SI: F in N, P in Pa).
    Experimental { a_m2: f64, b_n: f64, c_m2: f64, d_n: f64 },
    /// Eq. 3.27 with A (m²) and B (dimensionless).
    Theoretical { a_m2: f64, b: f64 },
}

impl ForceLaw {
    /// Eq. 3.29's coefficients for a preset (see the module docs).
    pub fn experimental(preset: &MusclePreset) -> ForceLaw {
        let (ka, kb, p0, eps0) = linearization_targets(preset);
        let a = kb / p0;
        ForceLaw::Experimental { a_m2: a, b_n: 0.0, c_m2: ka - a * eps0, d_n: 0.0 }
    }

    /// Eq. 3.27's A and B for a preset (see the module docs).
    pub fn theoretical(preset: &MusclePreset) -> ForceLaw {
        let (ka, kb, p0, eps0) = linearization_targets(preset);
        let u = 1.0 - eps0;
        let ab = -kb / (2.0 * u * p0);
        let a = ab * u * u - ka;
        ForceLaw::Theoretical { a_m2: a, b: ab / a }
    }

    /// Contraction force in newtons at gauge pressure `p_pa` and contraction ratio `eps`.
    #[inline]
    pub fn force_n(&self, p_pa: f64, eps: f64) -> f64 {
        let f = match *self {
            ForceLaw::Experimental { a_m2, b_n, c_m2, d_n } => (a_m2 * p_pa + b_n) * eps + (c_m2 * p_pa + d_n),
            ForceLaw::Theoretical { a_m2, b } => {
                let u = 1.0 - eps;
                a_m2 * (b * u * u - 1.0) * p_pa
            }
        };
        f.max(0.0)
    }
}

/// (Ka in m², Kb in N, P0 in Pa, ε0) that a force law must match at the operating point.
fn linearization_targets(preset: &MusclePreset) -> (f64, f64, f64, f64) {
    let p = &preset.pi;
    let ka = p.kc_m3 / p.r_m;
    let kb = -p.kd_nm_per_rad * p.ln_m / (2.0 * p.r_m * p.r_m);
    (ka, kb, preset.basic_pressure_pa(), preset.assumptions.operating_contraction)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::muscle::MuscleId;

    /// Numerical linearization of the two-muscle torque reproduces Table 4.1's Kc and Kd.
    #[test]
    fn both_laws_linearize_to_table_4_1() {
        for m in MuscleId::ALL {
            let preset = m.preset();
            let p = preset.pi;
            let p0 = preset.basic_pressure_pa();
            let eps0 = preset.assumptions.operating_contraction;
            for law in [ForceLaw::experimental(preset), ForceLaw::theoretical(preset)] {
                let torque = |theta: f64, dp: f64| {
                    let e = p.r_m * theta / p.ln_m;
                    p.r_m * (law.force_n(p0 + dp / 2.0, eps0 + e) - law.force_n(p0 - dp / 2.0, eps0 - e))
                };
                let h_theta = 1e-6;
                let h_dp = 1.0;
                let kd = -(torque(h_theta, 0.0) - torque(-h_theta, 0.0)) / (2.0 * h_theta);
                let kc = (torque(0.0, h_dp) - torque(0.0, -h_dp)) / (2.0 * h_dp);
                assert!(((kd - p.kd_nm_per_rad) / p.kd_nm_per_rad).abs() < 1e-6, "{m} {law:?}: Kd {kd}");
                assert!(((kc - p.kc_m3) / p.kc_m3).abs() < 1e-6, "{m} {law:?}: Kc {kc}");
                assert!(law.force_n(p0, eps0) > 0.0, "{m}: muscles are in tension at rest");
            }
            if let ForceLaw::Theoretical { a_m2, .. } = ForceLaw::theoretical(preset) {
                assert!(a_m2 > 0.0, "{m}");
            }
        }
    }
}
