//! Reference signals θr(t) of the closed-loop experiments. Pure functions of time since the start of
//! the experiment, in radians.

use std::f64::consts::TAU;

use serde::Serialize;

/// A reference trajectory, SI.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Reference {
    /// θr = A for t ≥ delay, 0 before.
    Step { amplitude_rad: f64, delay_s: f64 },
    /// θr = A·sin(2πt/T) + offset.
    Sine { amplitude_rad: f64, period_s: f64, offset_rad: f64 },
    /// θr rises at `slope` from `delay` until it reaches A, then holds.
    Ramp { amplitude_rad: f64, slope_rad_per_s: f64, delay_s: f64 },
    /// θr = +A for the first half of each period, −A for the second.
    Square { amplitude_rad: f64, period_s: f64 },
    /// Linear frequency sweep from f0 to f1 over `sweep_s`: θr = A·sin(2π(f0·t + (f1−f0)·t²/(2·sweep))).
    Chirp { amplitude_rad: f64, f0_hz: f64, f1_hz: f64, sweep_s: f64 },
    /// θr = 0 (open-loop experiments).
    Zero,
}

impl Reference {
    /// θr at `t_s` seconds after the start.
    #[inline]
    pub fn at(&self, t_s: f64) -> f64 {
        match *self {
            Reference::Step { amplitude_rad, delay_s } => {
                if t_s >= delay_s {
                    amplitude_rad
                } else {
                    0.0
                }
            }
            Reference::Sine { amplitude_rad, period_s, offset_rad } => {
                offset_rad + amplitude_rad * (TAU * t_s / period_s).sin()
            }
            Reference::Ramp { amplitude_rad, slope_rad_per_s, delay_s } => {
                let travelled = (t_s - delay_s).max(0.0) * slope_rad_per_s;
                travelled.min(amplitude_rad.abs()) * amplitude_rad.signum()
            }
            Reference::Square { amplitude_rad, period_s } => {
                if (t_s / period_s).fract() < 0.5 {
                    amplitude_rad
                } else {
                    -amplitude_rad
                }
            }
            Reference::Chirp { amplitude_rad, f0_hz, f1_hz, sweep_s } => {
                let t = t_s.min(sweep_s);
                let phase = f0_hz * t + (f1_hz - f0_hz) * t * t / (2.0 * sweep_s);
                amplitude_rad * (TAU * phase).sin()
            }
            Reference::Zero => 0.0,
        }
    }

    /// The largest |θr| the reference reaches.
    pub fn peak_rad(&self) -> f64 {
        match *self {
            Reference::Sine { amplitude_rad, offset_rad, .. } => amplitude_rad.abs() + offset_rad.abs(),
            Reference::Step { amplitude_rad, .. }
            | Reference::Ramp { amplitude_rad, .. }
            | Reference::Square { amplitude_rad, .. }
            | Reference::Chirp { amplitude_rad, .. } => amplitude_rad.abs(),
            Reference::Zero => 0.0,
        }
    }

    /// The single frequency of a periodic reference, Hz (used for phase lag and amplitude ratio).
    pub fn period_s(&self) -> Option<f64> {
        match *self {
            Reference::Sine { period_s, .. } | Reference::Square { period_s, .. } => Some(period_s),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn references_take_their_documented_values() {
        let step = Reference::Step { amplitude_rad: 0.1, delay_s: 0.5 };
        assert_eq!((step.at(0.49), step.at(0.5)), (0.0, 0.1));
        let sine = Reference::Sine { amplitude_rad: 0.1, period_s: 2.0, offset_rad: 0.0 };
        assert!((sine.at(0.5) - 0.1).abs() < 1e-12 && sine.at(0.0) == 0.0);
        let ramp = Reference::Ramp { amplitude_rad: -0.1, slope_rad_per_s: 0.2, delay_s: 1.0 };
        assert!((ramp.at(1.25) + 0.05).abs() < 1e-12 && (ramp.at(9.0) + 0.1).abs() < 1e-12);
        let square = Reference::Square { amplitude_rad: 0.1, period_s: 1.0 };
        assert_eq!((square.at(0.0), square.at(0.6), square.at(1.1)), (0.1, -0.1, 0.1));
        let chirp = Reference::Chirp { amplitude_rad: 0.1, f0_hz: 1.0, f1_hz: 3.0, sweep_s: 2.0 };
        // Instantaneous frequency f0 + (f1−f0)t/T: a quarter period at t ≈ 0.25 s.
        assert!(chirp.at(0.0) == 0.0 && chirp.at(0.236).abs() > 0.099);
        assert_eq!(Reference::Zero.at(3.0), 0.0);
    }
}
