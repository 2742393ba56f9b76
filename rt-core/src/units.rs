//! Unit conversions used at the edges of the crate.
//!
//! Everything inside `rt-core` is SI (radians, pascals, seconds, newtons, metres). The report and the
//! technicians speak psi and degrees; convert with these helpers where values enter or leave.

/// Pascals in one pound-force per square inch (exact to the definition of the psi).
pub const PA_PER_PSI: f64 = 6_894.757_293_168;

/// Converts psi (gauge) to pascals.
#[inline]
pub fn psi_to_pa(psi: f64) -> f64 {
    psi * PA_PER_PSI
}

/// Converts pascals (gauge) to psi.
#[inline]
pub fn pa_to_psi(pa: f64) -> f64 {
    pa / PA_PER_PSI
}

/// Converts degrees to radians.
#[inline]
pub fn deg_to_rad(deg: f64) -> f64 {
    deg.to_radians()
}

/// Converts radians to degrees.
#[inline]
pub fn rad_to_deg(rad: f64) -> f64 {
    rad.to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn psi_round_trips_and_matches_the_kgf_figures_of_the_report() {
        // §3.2: 2, 3, 4 kgf/cm² are printed (truncated) as 28.4, 42.6, 56.8 psi.
        let kgf_per_cm2_in_pa = 98_066.5;
        for (kgf, psi) in [(2.0, 28.4), (3.0, 42.6), (4.0, 56.8)] {
            let got = pa_to_psi(kgf * kgf_per_cm2_in_pa);
            assert!((got - psi).abs() < 0.1, "{kgf} kgf/cm² = {got} psi, report {psi}");
        }
        assert!((pa_to_psi(psi_to_pa(37.5)) - 37.5).abs() < 1e-12);
    }
}
