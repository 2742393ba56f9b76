//! Pneumatic dynamics of one muscle: the proportional valve and the muscle volume lumped into a
//! first-order pressure lag with a flow limit.
//!
//! dP/dt = clamp((P_valve − P)/τ, −Ṗmax, +Ṗmax)
//!
//! The lag τ stands for valve response plus filling the muscle's volume; the rate limit Ṗmax stands for
//! the valve's limited flow into a large volume, which the report saw on AM-04 (§4.1: it "contracts at
//! its maximum velocity", 8.64 mm/s). With the valve output held over a tick the equation has a
//! closed-form solution, used here so the integration is exact and cheap.

/// Parameters of the pressure dynamics, SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PressureDynamics {
    /// First-order time constant, seconds; 0 means the pressure follows the valve at the rate limit.
    pub lag_s: f64,
    /// Largest |dP/dt|, Pa/s; `f64::INFINITY` for no flow limit.
    pub max_rate_pa_per_s: f64,
}

impl PressureDynamics {
    /// The pressure `h` seconds later, starting from `p_pa` with the valve holding `target_pa`.
    pub fn advance(&self, p_pa: f64, target_pa: f64, h_s: f64) -> f64 {
        self.advance_with_decay(p_pa, target_pa, h_s, self.decay(h_s))
    }

    /// exp(−h/τ): the fraction of a pressure gap left after `h_s` in the linear (unlimited) regime.
    pub fn decay(&self, h_s: f64) -> f64 {
        if self.lag_s == 0.0 { 0.0 } else { (-h_s / self.lag_s).exp() }
    }

    /// Whether the flow limit binds for a muscle at `p_pa` whose valve holds `target_pa`: the gap is
    /// wider than the lag alone would close under the rate limit (always, for a gap, with no lag).
    #[inline]
    pub fn rate_limited(&self, p_pa: f64, target_pa: f64) -> bool {
        (target_pa - p_pa).abs() > self.max_rate_pa_per_s * self.lag_s
    }

    /// [`advance`](Self::advance) with `decay_h = self.decay(h_s)` computed once by the caller, which
    /// spares an `exp` per call on the simulator's hot path.
    #[inline]
    pub fn advance_with_decay(&self, p_pa: f64, target_pa: f64, h_s: f64, decay_h: f64) -> f64 {
        let gap = target_pa - p_pa;
        if gap == 0.0 || h_s <= 0.0 {
            return p_pa;
        }
        let dir = gap.signum();
        let mag = gap.abs();
        if self.max_rate_pa_per_s == f64::INFINITY {
            return target_pa - gap * decay_h;
        }
        // Below this gap the lag's own rate, gap/τ, is under the flow limit.
        let linear_gap = self.max_rate_pa_per_s * self.lag_s;
        let mut remaining = h_s;
        if mag > linear_gap {
            let slew_time = (mag - linear_gap) / self.max_rate_pa_per_s;
            if slew_time >= remaining {
                return p_pa + dir * self.max_rate_pa_per_s * remaining;
            }
            remaining -= slew_time;
            if self.lag_s == 0.0 {
                return target_pa;
            }
            return target_pa - dir * linear_gap * (-remaining / self.lag_s).exp();
        }
        target_pa - gap * decay_h
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn euler(d: &PressureDynamics, mut p: f64, target: f64, h: f64) -> f64 {
        let n = 100_000;
        let dt = h / n as f64;
        for _ in 0..n {
            let rate = if d.lag_s == 0.0 {
                (target - p).signum() * d.max_rate_pa_per_s
            } else {
                ((target - p) / d.lag_s).clamp(-d.max_rate_pa_per_s, d.max_rate_pa_per_s)
            };
            let next = p + rate * dt;
            p = if (target - p) * (target - next) < 0.0 { target } else { next };
        }
        p
    }

    #[test]
    fn closed_form_matches_fine_integration() {
        let cases = [
            (0.002, 50_000.0, 0.0, 30_000.0, 0.001),
            (0.002, 50_000.0, 0.0, 30_000.0, 0.1),
            (0.005, f64::INFINITY, 10_000.0, -5_000.0, 0.003),
            (0.0, 27_000.0, 0.0, 10.0, 0.01),
            (0.0, 27_000.0, 0.0, 1_000.0, 0.01),
            (0.001, 27_000.0, 5_000.0, 4_000.0, 0.002),
        ];
        for (lag_s, rate, p, target, h) in cases {
            let d = PressureDynamics { lag_s, max_rate_pa_per_s: rate };
            let exact = d.advance(p, target, h);
            let approx = euler(&d, p, target, h);
            assert!((exact - approx).abs() < 1.0, "{d:?} {p}->{target} in {h}: {exact} vs {approx}");
        }
    }

    #[test]
    fn flow_limit_bounds_the_rate() {
        let d = PressureDynamics { lag_s: 0.001, max_rate_pa_per_s: 27_000.0 };
        let p = d.advance(0.0, 100_000.0, 0.5);
        assert!((p - 13_500.0).abs() < 1e-9);
        assert!(d.rate_limited(0.0, 100_000.0) && !d.rate_limited(0.0, 20.0));
        let unlimited = PressureDynamics { lag_s: 0.001, max_rate_pa_per_s: f64::INFINITY };
        assert!(!unlimited.rate_limited(0.0, 1e9));
        let no_lag = PressureDynamics { lag_s: 0.0, ..unlimited };
        assert!(!no_lag.rate_limited(0.0, 1e9), "no limit at all");
    }
}
