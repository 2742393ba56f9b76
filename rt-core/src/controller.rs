//! The report's position controllers, PI (Eq. 4.1–4.2) and PI + feed-forward (§4.2, Fig. 4.2), in SI.
//!
//! δPr = Kp·θe + Ki·∫θe dt [+ Kfp·θf + Kfv·θf'],  Pr1 = P0 + δPr/2,  Pr2 = P0 − δPr/2
//!
//! θf is θr through a first-order low-pass (τ = 0.125 s in the report). Its derivative is taken from the
//! filter equation, θf' = (θr − θf)/τ, so no numerical differentiation is needed. Fig. 4.2 is lost from
//! the text, so the PI error is taken against either the raw or the filtered reference
//! ([`ErrorAgainst`]). The default is `Filtered`: the feed-forward then drives the link along θf and the
//! PI only corrects the deviation from that same signal, instead of fighting the filter's lag; on the
//! simulated rig it tracks the report's 2 s sines best (RUB-125 max error 0.76° vs 1.21° with `Raw`,
//! AM-02 3.50° vs 4.00°; see `tests/report_ground_truth.rs`).
//!
//! δPr is saturated symmetrically so both commands stay in [0, Pmax]; the integrator stops while the
//! output is saturated in the direction the error pushes (conditional-integration anti-windup). Gains
//! change between two ticks without a bump: the integrator absorbs the jump in the other terms.
//!
//! `update` allocates nothing and reads no clock: it is called on the real-time path.

use serde::{Deserialize, Serialize};

use crate::rig::PressureCommand;

/// Which reference the PI error is taken against in PI + feed-forward.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum ErrorAgainst {
    /// θe = θr − θ.
    Raw,
    /// θe = θf − θ.
    #[default]
    Filtered,
}

/// Feed-forward part of the gains, SI.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct FeedForward {
    pub kfp_pa_per_rad: f64,
    pub kfv_pa_s_per_rad: f64,
    pub lpf_tau_s: f64,
    pub error_against: ErrorAgainst,
}

/// Controller gains, SI (Pa/rad, Pa/(rad·s), Pa·s/rad).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Gains {
    pub kp_pa_per_rad: f64,
    pub ki_pa_per_rad_s: f64,
    /// `None` for plain PI.
    pub feed_forward: Option<FeedForward>,
}

/// The terms that made up one output, Pa (δPr = p + i + ff before saturation).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct ControlTerms {
    pub p_pa: f64,
    pub i_pa: f64,
    pub ff_pa: f64,
}

/// One controller output.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ControlOutput {
    pub command: PressureCommand,
    /// Saturated pressure difference δPr, Pa.
    pub delta_p_pa: f64,
    pub terms: ControlTerms,
    pub filtered_reference_rad: f64,
    pub saturated: bool,
}

/// Low-pass time constant used when the controller has no feed-forward (only for the filtered
/// reference it reports and keeps ready for a switch to feed-forward).
const DEFAULT_LPF_TAU_S: f64 = 0.125;

/// A running PI or PI + feed-forward controller.
#[derive(Debug, Clone)]
pub struct Controller {
    gains: Gains,
    dt_s: f64,
    basic_pressure_pa: f64,
    max_delta_pa: f64,
    lpf_alpha: f64,
    integral_pa: f64,
    filtered_ref_rad: f64,
    last_ref_rad: f64,
    last_theta_rad: f64,
    started: bool,
}

impl Controller {
    /// A controller ticking every `dt_s` seconds around `basic_pressure_pa`, with commands kept in
    /// [0, `max_pressure_pa`].
    pub fn new(gains: Gains, dt_s: f64, basic_pressure_pa: f64, max_pressure_pa: f64) -> Controller {
        let max_delta_pa = 2.0 * basic_pressure_pa.min(max_pressure_pa - basic_pressure_pa).max(0.0);
        Controller {
            lpf_alpha: lpf_alpha(&gains, dt_s),
            gains,
            dt_s,
            basic_pressure_pa,
            max_delta_pa,
            integral_pa: 0.0,
            filtered_ref_rad: 0.0,
            last_ref_rad: 0.0,
            last_theta_rad: 0.0,
            started: false,
        }
    }

    /// Replaces the gains between two ticks without a step in the output.
    pub fn set_gains(&mut self, gains: Gains) {
        if self.started {
            let before = self.unsaturated_without_integral(&self.gains, self.last_ref_rad, self.last_theta_rad);
            let after = self.unsaturated_without_integral(&gains, self.last_ref_rad, self.last_theta_rad);
            self.integral_pa += before - after;
        }
        self.lpf_alpha = lpf_alpha(&gains, self.dt_s);
        self.gains = gains;
    }

    /// Computes the valve commands for this tick from the reference and the measured angle.
    #[inline]
    pub fn update(&mut self, theta_ref_rad: f64, theta_rad: f64) -> ControlOutput {
        if !self.started {
            // Start the filter where the link is, so a rig at rest sees no jump.
            self.filtered_ref_rad = theta_rad;
            self.started = true;
        }
        self.filtered_ref_rad += self.lpf_alpha * (theta_ref_rad - self.filtered_ref_rad);
        self.last_ref_rad = theta_ref_rad;
        self.last_theta_rad = theta_rad;

        let error = self.error(&self.gains, theta_ref_rad, theta_rad);
        let p_pa = self.gains.kp_pa_per_rad * error;
        let ff_pa = self.feed_forward_pa(&self.gains, theta_ref_rad);
        let i_pa = self.integral_pa;
        let unsaturated = p_pa + i_pa + ff_pa;
        let delta_p_pa = unsaturated.clamp(-self.max_delta_pa, self.max_delta_pa);
        let saturated = delta_p_pa != unsaturated;

        let winding_up =
            (unsaturated > self.max_delta_pa && error > 0.0) || (unsaturated < -self.max_delta_pa && error < 0.0);
        if !winding_up {
            self.integral_pa = (self.integral_pa + self.gains.ki_pa_per_rad_s * error * self.dt_s)
                .clamp(-self.max_delta_pa, self.max_delta_pa);
        }

        let p0 = self.basic_pressure_pa;
        ControlOutput {
            command: PressureCommand { p1_pa: p0 + delta_p_pa / 2.0, p2_pa: p0 - delta_p_pa / 2.0 },
            delta_p_pa,
            terms: ControlTerms { p_pa, i_pa, ff_pa },
            filtered_reference_rad: self.filtered_ref_rad,
            saturated,
        }
    }

    #[inline]
    fn error(&self, gains: &Gains, theta_ref_rad: f64, theta_rad: f64) -> f64 {
        match gains.feed_forward {
            Some(FeedForward { error_against: ErrorAgainst::Filtered, .. }) => self.filtered_ref_rad - theta_rad,
            _ => theta_ref_rad - theta_rad,
        }
    }

    #[inline]
    fn feed_forward_pa(&self, gains: &Gains, theta_ref_rad: f64) -> f64 {
        match gains.feed_forward {
            Some(ff) => {
                let rate = (theta_ref_rad - self.filtered_ref_rad) * ff.lpf_tau_s.recip();
                ff.kfp_pa_per_rad * self.filtered_ref_rad + ff.kfv_pa_s_per_rad * rate
            }
            None => 0.0,
        }
    }

    fn unsaturated_without_integral(&self, gains: &Gains, theta_ref_rad: f64, theta_rad: f64) -> f64 {
        gains.kp_pa_per_rad * self.error(gains, theta_ref_rad, theta_rad) + self.feed_forward_pa(gains, theta_ref_rad)
    }
}

fn lpf_alpha(gains: &Gains, dt_s: f64) -> f64 {
    let tau = gains.feed_forward.map_or(DEFAULT_LPF_TAU_S, |ff| ff.lpf_tau_s);
    1.0 - (-dt_s / tau).exp()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::units::PA_PER_PSI;

    const P0: f64 = 30.0 * PA_PER_PSI;
    const PMAX: f64 = 50.0 * PA_PER_PSI;

    fn pi(kp_psi: f64, ki_psi: f64) -> Gains {
        Gains { kp_pa_per_rad: kp_psi * PA_PER_PSI, ki_pa_per_rad_s: ki_psi * PA_PER_PSI, feed_forward: None }
    }

    #[test]
    fn pi_law_matches_eq_4_1_and_4_2() {
        let mut c = Controller::new(pi(65.0, 1000.0), 1e-3, P0, PMAX);
        let out = c.update(0.01, 0.0);
        // First tick: integral still empty, δPr = Kp·θe.
        assert!((out.delta_p_pa - 65.0 * PA_PER_PSI * 0.01).abs() < 1e-9);
        assert!((out.command.p1_pa - (P0 + out.delta_p_pa / 2.0)).abs() < 1e-9);
        assert!((out.command.p2_pa - (P0 - out.delta_p_pa / 2.0)).abs() < 1e-9);
        let out = c.update(0.01, 0.0);
        assert!((out.terms.i_pa - 1000.0 * PA_PER_PSI * 0.01 * 1e-3).abs() < 1e-9);
    }

    #[test]
    fn output_saturates_and_integrator_does_not_wind_up() {
        let mut c = Controller::new(pi(65.0, 1000.0), 1e-3, P0, PMAX);
        for _ in 0..10_000 {
            let out = c.update(1.0, 0.0);
            assert!(out.command.p1_pa <= PMAX + 1e-9 && out.command.p2_pa >= -1e-9);
        }
        // Proportional alone saturates: the integrator never moved.
        let out = c.update(1.0, 0.0);
        assert!(out.saturated);
        assert_eq!(out.terms.i_pa, 0.0);
        // Once the error reverses the output leaves saturation at once.
        let out = c.update(0.0, 0.01);
        assert!(!out.saturated && out.delta_p_pa < 0.0);
    }

    #[test]
    fn gain_changes_are_bumpless() {
        let ff = FeedForward {
            kfp_pa_per_rad: 100.0 * PA_PER_PSI,
            kfv_pa_s_per_rad: 20.0 * PA_PER_PSI,
            lpf_tau_s: 0.125,
            error_against: ErrorAgainst::Raw,
        };
        let mut c = Controller::new(pi(65.0, 1000.0), 1e-3, P0, PMAX);
        let mut last = 0.0;
        for k in 0..200 {
            last = c.update(0.02 * (k as f64 * 0.01).sin(), 0.001).delta_p_pa;
        }
        c.set_gains(Gains { kp_pa_per_rad: 200.0 * PA_PER_PSI, ki_pa_per_rad_s: 50.0, feed_forward: Some(ff) });
        let next = c.update(0.02 * (200.0f64 * 0.01).sin(), 0.001).delta_p_pa;
        // The output moves by one tick's worth of change, not by ΔKp·e or the feed-forward term.
        assert!((next - last).abs() < 0.05 * PA_PER_PSI, "{last} -> {next}");
    }

    #[test]
    fn feed_forward_holds_the_static_inverse_in_steady_state() {
        let ff = FeedForward {
            kfp_pa_per_rad: 72.0 * PA_PER_PSI,
            kfv_pa_s_per_rad: 20.0 * PA_PER_PSI,
            lpf_tau_s: 0.125,
            error_against: ErrorAgainst::Filtered,
        };
        let mut c =
            Controller::new(Gains { kp_pa_per_rad: 0.0, ki_pa_per_rad_s: 0.0, feed_forward: Some(ff) }, 1e-3, P0, PMAX);
        let mut out = ControlOutput::default();
        for _ in 0..5_000 {
            out = c.update(0.05, 0.0);
        }
        assert!((out.filtered_reference_rad - 0.05).abs() < 1e-9);
        assert!((out.delta_p_pa - 72.0 * PA_PER_PSI * 0.05).abs() < 1e-3);
    }
}
