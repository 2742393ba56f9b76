//! The report's three muscles as presets: every figure its tables give, plus the assumptions the
//! simulator needs and the report does not state (each with its source).
//!
//! Tables are transcribed as printed; where a printed value is a rounded copy of another table (Table
//! 3.2 vs Table 4.1) both are kept, and the simulator uses Table 4.1.

use serde::{Deserialize, Serialize};

use crate::units::{PA_PER_PSI, rad_to_deg};

/// One of the report's muscles. Serialized as its preset name (`"rub-125"`, `"am-02"`, `"am-04"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub enum MuscleId {
    #[serde(rename = "rub-125")]
    Rub125,
    #[serde(rename = "am-02")]
    Am02,
    #[serde(rename = "am-04")]
    Am04,
}

impl MuscleId {
    /// All presets, in the order the report's tables list them (Table 4.1).
    pub const ALL: [MuscleId; 3] = [MuscleId::Rub125, MuscleId::Am02, MuscleId::Am04];

    /// The preset name used on the command line and over the wire.
    pub fn name(self) -> &'static str {
        match self {
            MuscleId::Rub125 => "rub-125",
            MuscleId::Am02 => "am-02",
            MuscleId::Am04 => "am-04",
        }
    }

    /// Looks a preset up by its name (case-insensitive).
    pub fn from_name(name: &str) -> Option<MuscleId> {
        Self::ALL.into_iter().find(|m| m.name().eq_ignore_ascii_case(name))
    }

    /// The preset's figures.
    pub fn preset(self) -> &'static MusclePreset {
        match self {
            MuscleId::Rub125 => &RUB_125,
            MuscleId::Am02 => &AM_02,
            MuscleId::Am04 => &AM_04,
        }
    }
}

impl std::fmt::Display for MuscleId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Table 2.1: the manufacturer's specification.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Specification {
    pub manufacturer: &'static str,
    pub length_mm: f64,
    pub diameter_mm: f64,
    /// "Load pulled at 50 psi".
    pub load_at_50_psi_lbf: f64,
    /// "Percent contraction per given load": this contraction ratio ...
    pub rated_contraction: f64,
    /// ... with this load.
    pub rated_contraction_load_lbf: f64,
}

/// Table 3.1: the conditions of the force/contraction experiment.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TestConditions {
    pub pressure_range_psi: [f64; 2],
    /// Contraction ratios over which Eq. 3.29 fits the data.
    pub contraction_range: [f64; 2],
    /// The muscle's total stroke, as contraction ratios.
    pub total_stroke: [f64; 2],
}

/// Table 3.2: the parameters identified by free vibration, as printed (θ/ΔP with the report's sign).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FreeVibrationIdentified {
    pub kd_nm_per_rad: f64,
    pub c_nm_s_per_rad: f64,
    /// Negative as printed: the report's encoder counts the other way than this crate's θ (see
    /// [`SIGN_CONVENTION`]).
    pub theta_per_dp_rad_per_pa: f64,
}

/// Table 4.1: the parameters used for PI control.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PiParameters {
    /// Link and pulley inertia; printed once and shared by the three muscles.
    pub j_kg_m2: f64,
    /// Pulley radius; printed once and shared.
    pub r_m: f64,
    /// Natural length of the muscle in the fixture.
    pub ln_m: f64,
    pub c_nm_s_per_rad: f64,
    /// Damped period of the free vibration.
    pub period_s: f64,
    pub damping_ratio: f64,
    pub kc_m3: f64,
    pub kd_nm_per_rad: f64,
    pub kp_psi_per_rad: f64,
    pub ki_psi_per_rad_s: f64,
}

/// Table 4.2: the gains of PI control with feed-forward compensation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FeedForwardParameters {
    pub kfp_psi_per_rad: f64,
    pub kfv_psi_s_per_rad: f64,
    pub kp_psi_per_rad: f64,
    pub ki_psi_per_rad_s: f64,
    /// §4.2: "a low pass filter was added with a time constant T = 0.125 seconds".
    pub lpf_tau_s: f64,
}

/// What the simulator needs and the report does not print. Each field documents its source.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Assumptions {
    /// Basic pressure P0 of both muscles. §4.1 states "the basic pressure around 35 psi" for AM-04;
    /// for RUB-125 and AM-02 the middle of Table 3.1's 20–40 psi range.
    pub basic_pressure_psi: f64,
    /// Operating contraction ε0 at P0 and θ = 0: the middle of Table 3.1's linear range.
    pub operating_contraction: f64,
    /// Highest pressure the valves are commanded to: Table 2.1 rates every muscle at 50 psi.
    pub max_pressure_psi: f64,
    /// Flow limit, as the fastest rate of change of a muscle's pressure: AM-04's is
    /// [`AM04_PRESSURE_RATE_PSI_PER_S`] (from §4.1's 8.64 mm/s); the others are scaled by internal
    /// volume (∝ D²·L from Table 2.1), RUB-125 ×15.9 and AM-02 ×11.9.
    pub max_pressure_rate_psi_per_s: f64,
    /// First-order pressure lag of valve plus muscle volume used by default. Not in the report: 1 ms
    /// for RUB-125 and AM-02 (their Table 4.1 loops tolerate up to 3.3 ms and any lag respectively),
    /// [`AM04_PRESSURE_LAG_S`] for AM-04. See `analysis` for the margins these leave.
    pub pressure_lag_s: f64,
}

/// Everything known about one muscle of the report.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MusclePreset {
    pub id: MuscleId,
    pub specification: Specification,
    pub test_conditions: TestConditions,
    pub free_vibration: FreeVibrationIdentified,
    pub pi: PiParameters,
    pub feed_forward: FeedForwardParameters,
    pub assumptions: Assumptions,
}

/// The sign convention of this crate, for documentation and for the API's preset listing.
pub const SIGN_CONVENTION: &str = "θ is positive in the direction muscle 1 pulls; ΔP = P1 − P2; \
    Kc > 0 so that the report's PI law (δPr = Kp·θe + …, Pr1 = P0 + δPr/2) is negative feedback. \
    Table 3.2 prints θ/ΔP < 0 because the report's encoder counted the other way; \
    identification here reports θ/ΔP > 0.";

/// Encoder resolution of Table 2.4: 10,000 counts per revolution.
pub const ENCODER_COUNTS_PER_REV: f64 = 10_000.0;

/// One encoder count in radians.
pub const ENCODER_COUNT_RAD: f64 = std::f64::consts::TAU / ENCODER_COUNTS_PER_REV;

/// §4.1: AM-04's largest contraction velocity at about 35 psi basic pressure.
pub const AM04_MAX_CONTRACTION_SPEED_M_PER_S: f64 = 8.64e-3;

impl MusclePreset {
    /// Basic pressure P0 in pascals.
    pub fn basic_pressure_pa(&self) -> f64 {
        self.assumptions.basic_pressure_psi * PA_PER_PSI
    }

    /// The link angle at which one of the muscles reaches the end of its total stroke (Table 3.1),
    /// starting from ε0: |θ| = min(ε0 − ε_min, ε_max − ε0)·Ln / r.
    pub fn stroke_limit_rad(&self) -> f64 {
        let eps0 = self.assumptions.operating_contraction;
        let [lo, hi] = self.test_conditions.total_stroke;
        (eps0 - lo).min(hi - eps0) * self.pi.ln_m / self.pi.r_m
    }

    /// Default angle envelope: 80 % of the stroke limit, rounded down to a whole degree.
    pub fn default_max_angle_deg(&self) -> f64 {
        (0.8 * rad_to_deg(self.stroke_limit_rad())).floor()
    }

    /// Default pressure envelope: 5 psi above the commanded maximum, so only a fault (not saturation)
    /// trips it.
    pub fn default_max_pressure_psi(&self) -> f64 {
        self.assumptions.max_pressure_psi + 5.0
    }

    /// The inverse static gain Kd/Kc converted to psi/rad: the feed-forward gain that holds θ in
    /// steady state without feedback.
    pub fn static_inverse_gain_psi_per_rad(&self) -> f64 {
        self.pi.kd_nm_per_rad / self.pi.kc_m3 / PA_PER_PSI
    }
}

const J_KG_M2: f64 = 0.029;
const R_M: f64 = 0.045;
const LPF_TAU_S: f64 = 0.125;

/// Bridgestone RUB-125.
pub static RUB_125: MusclePreset = MusclePreset {
    id: MuscleId::Rub125,
    specification: Specification {
        manufacturer: "Bridgestone",
        length_mm: 280.0,
        diameter_mm: 15.0,
        load_at_50_psi_lbf: 140.0,
        rated_contraction: 0.20,
        rated_contraction_load_lbf: 30.8,
    },
    test_conditions: TestConditions {
        pressure_range_psi: [20.0, 40.0],
        contraction_range: [0.02, 0.196],
        total_stroke: [0.0, 0.2],
    },
    free_vibration: FreeVibrationIdentified {
        kd_nm_per_rad: 82.2,
        c_nm_s_per_rad: 0.476,
        theta_per_dp_rad_per_pa: -2.0e-6,
    },
    pi: PiParameters {
        j_kg_m2: J_KG_M2,
        r_m: R_M,
        ln_m: 0.225,
        c_nm_s_per_rad: 0.476,
        period_s: 0.118,
        damping_ratio: 0.154,
        kc_m3: 1.644e-4,
        kd_nm_per_rad: 82.22,
        kp_psi_per_rad: 65.0,
        ki_psi_per_rad_s: 1000.0,
    },
    feed_forward: FeedForwardParameters {
        kfp_psi_per_rad: 100.0,
        kfv_psi_s_per_rad: 20.0,
        kp_psi_per_rad: 100.0,
        ki_psi_per_rad_s: 20.0,
        lpf_tau_s: LPF_TAU_S,
    },
    assumptions: Assumptions {
        basic_pressure_psi: 30.0,
        operating_contraction: 0.108,
        max_pressure_psi: 50.0,
        max_pressure_rate_psi_per_s: AM04_PRESSURE_RATE_PSI_PER_S * 15.9,
        pressure_lag_s: DEFAULT_PRESSURE_LAG_S,
    },
};

/// Shadow Robot AM-02.
pub static AM_02: MusclePreset = MusclePreset {
    id: MuscleId::Am02,
    specification: Specification {
        manufacturer: "Shadow Robot Co.",
        length_mm: 210.0,
        diameter_mm: 20.0,
        load_at_50_psi_lbf: 45.0,
        rated_contraction: 0.25,
        rated_contraction_load_lbf: 25.0,
    },
    test_conditions: TestConditions {
        pressure_range_psi: [20.0, 40.0],
        contraction_range: [0.167, 0.233],
        total_stroke: [0.0, 0.3],
    },
    free_vibration: FreeVibrationIdentified {
        kd_nm_per_rad: 12.7,
        c_nm_s_per_rad: 0.243,
        theta_per_dp_rad_per_pa: -6.76e-7,
    },
    pi: PiParameters {
        j_kg_m2: J_KG_M2,
        r_m: R_M,
        ln_m: 0.160,
        c_nm_s_per_rad: 0.243,
        period_s: 0.3,
        damping_ratio: 0.2,
        kc_m3: 8.599e-6,
        kd_nm_per_rad: 12.72,
        kp_psi_per_rad: 120.0,
        ki_psi_per_rad_s: 1300.0,
    },
    feed_forward: FeedForwardParameters {
        kfp_psi_per_rad: 245.0,
        kfv_psi_s_per_rad: 45.0,
        kp_psi_per_rad: 120.0,
        ki_psi_per_rad_s: 280.0,
        lpf_tau_s: LPF_TAU_S,
    },
    assumptions: Assumptions {
        basic_pressure_psi: 30.0,
        operating_contraction: 0.200,
        max_pressure_psi: 50.0,
        max_pressure_rate_psi_per_s: AM04_PRESSURE_RATE_PSI_PER_S * 11.9,
        pressure_lag_s: DEFAULT_PRESSURE_LAG_S,
    },
};

/// Shadow Robot AM-04.
pub static AM_04: MusclePreset = MusclePreset {
    id: MuscleId::Am04,
    specification: Specification {
        manufacturer: "Shadow Robot Co.",
        length_mm: 400.0,
        diameter_mm: 50.0,
        load_at_50_psi_lbf: 300.0,
        rated_contraction: 0.25,
        rated_contraction_load_lbf: 150.0,
    },
    test_conditions: TestConditions {
        pressure_range_psi: [20.0, 50.0],
        contraction_range: [0.20, 0.270],
        total_stroke: [0.0, 0.3],
    },
    free_vibration: FreeVibrationIdentified {
        kd_nm_per_rad: 114.5,
        c_nm_s_per_rad: 0.605,
        theta_per_dp_rad_per_pa: -1.77e-6,
    },
    pi: PiParameters {
        j_kg_m2: J_KG_M2,
        r_m: R_M,
        ln_m: 0.358,
        c_nm_s_per_rad: 0.605,
        period_s: 0.1,
        damping_ratio: 0.166,
        kc_m3: 2.029e-4,
        kd_nm_per_rad: 114.49,
        kp_psi_per_rad: 100.0,
        ki_psi_per_rad_s: 800.0,
    },
    feed_forward: FeedForwardParameters {
        kfp_psi_per_rad: 102.0,
        kfv_psi_s_per_rad: 45.0,
        kp_psi_per_rad: 1500.0,
        ki_psi_per_rad_s: 3800.0,
        lpf_tau_s: LPF_TAU_S,
    },
    assumptions: Assumptions {
        basic_pressure_psi: 35.0,
        operating_contraction: 0.235,
        max_pressure_psi: 50.0,
        max_pressure_rate_psi_per_s: AM04_PRESSURE_RATE_PSI_PER_S,
        pressure_lag_s: AM04_PRESSURE_LAG_S,
    },
};

/// Default pressure lag of RUB-125 and AM-02 (see [`Assumptions::pressure_lag_s`]).
pub const DEFAULT_PRESSURE_LAG_S: f64 = 0.001;

/// AM-04's flow limit as a pressure rate: 3 psi/s. Its Table 4.1 PI step then contracts at up to
/// 7.1 mm/s (0.157 rad/s at the link, ringing included), under §4.1's 8.64 mm/s, while the report's
/// 4 s, 5° sine (0.137 rad/s peak) remains mostly feasible (amplitude ratio 0.68 under PI). A faster
/// limit breaks the 8.64 mm/s bound at the step's reversal, where the pressure slope flips.
pub const AM04_PRESSURE_RATE_PSI_PER_S: f64 = 3.0;

/// AM-04's pressure lag: 80 ms, for "the large air capacity of the muscle and the small inlet" (§4.1),
/// 16× RUB-125's volume. The Table 4.1 PI loop is stable for lags under 3.2 ms or over 54 ms (see
/// `analysis`); only the long one fits a muscle this large, and it is what keeps the rate-limited
/// valve from sustaining a 10 Hz limit cycle (with a 1 ms lag it rings at ±0.3° for ever).
pub const AM04_PRESSURE_LAG_S: f64 = 0.080;

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn rel(a: f64, b: f64) -> f64 {
        ((a - b) / b).abs()
    }

    /// The relations the report used to compute its tables hold for every preset.
    #[test]
    fn table_relations_hold_for_every_preset() {
        for m in MuscleId::ALL {
            let p = m.preset().pi;
            let kd = 4.0 * PI * PI * p.j_kg_m2 / (p.period_s * p.period_s);
            let c = 4.0 * PI * p.damping_ratio * p.j_kg_m2 / p.period_s;
            let kc = m.preset().free_vibration.theta_per_dp_rad_per_pa.abs() * p.kd_nm_per_rad;
            assert!(rel(kd, p.kd_nm_per_rad) < 1e-3, "{m}: Kd {kd} vs {}", p.kd_nm_per_rad);
            assert!(rel(c, p.c_nm_s_per_rad) < 2e-3, "{m}: c {c} vs {}", p.c_nm_s_per_rad);
            // θ/ΔP is printed with three significant figures, so Kc agrees to that.
            assert!(rel(kc, p.kc_m3) < 2e-3, "{m}: Kc {kc} vs {}", p.kc_m3);
            // Table 3.2 is Table 4.1 rounded.
            let fv = m.preset().free_vibration;
            assert!(rel(fv.kd_nm_per_rad, p.kd_nm_per_rad) < 2e-3);
            assert_eq!(fv.c_nm_s_per_rad, p.c_nm_s_per_rad);
            // Table 4.2's Kfp is 1.1–1.4 × the static inverse gain Kd/Kc: hand-tuned around it.
            let kfp_ratio = m.preset().feed_forward.kfp_psi_per_rad / m.preset().static_inverse_gain_psi_per_rad();
            assert!((1.1..1.4).contains(&kfp_ratio), "{m}: Kfp / (Kd/Kc) = {kfp_ratio}");
        }
    }

    /// The misprinted Eq. 3.53 (c = 4πζJ/T²) does not reproduce the tables; the corrected one does.
    #[test]
    fn printed_eq_3_53_does_not_reproduce_the_tables() {
        for m in MuscleId::ALL {
            let p = m.preset().pi;
            let misprinted = 4.0 * PI * p.damping_ratio * p.j_kg_m2 / (p.period_s * p.period_s);
            assert!(rel(misprinted, p.c_nm_s_per_rad) > 1.0, "{m}");
        }
    }

    #[test]
    fn names_round_trip() {
        for m in MuscleId::ALL {
            assert_eq!(MuscleId::from_name(m.name()), Some(m));
            assert_eq!(serde_json::to_string(&m).unwrap(), format!("\"{}\"", m.name()));
        }
        assert_eq!(MuscleId::from_name("AM-04"), Some(MuscleId::Am04));
        assert_eq!(MuscleId::from_name("am-03"), None);
    }

    #[test]
    fn operating_point_lies_inside_the_linear_ranges() {
        for m in MuscleId::ALL {
            let p = m.preset();
            let [lo, hi] = p.test_conditions.contraction_range;
            assert!((lo..=hi).contains(&p.assumptions.operating_contraction), "{m}");
            let [plo, phi] = p.test_conditions.pressure_range_psi;
            assert!((plo..=phi).contains(&p.assumptions.basic_pressure_psi), "{m}");
            assert!(p.default_max_angle_deg() >= 10.0, "{m}: {}", p.default_max_angle_deg());
        }
    }
}
