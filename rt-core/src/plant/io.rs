//! The report's I/O chain (Tables 2.2–2.5) between the physics and the controller.
//!
//! - Encoder: 10,000 counts/rev, incremental (Table 2.4); modelled as rounding to the nearest count.
//! - Valves: command 0–10 V for 0–100 psi (Table 2.2, so Kv = 0.1 V/psi in §4.1's V = Kv·Pr), written
//!   by a 12-bit DAC (Table 2.5). The PCI-6024E's outputs are ±10 V, so one LSB is 4.88 mV = 0.049 psi.
//!   Accuracy 0.5 % FS: with noise on, each valve gets a constant offset drawn uniformly in ±0.5 psi.
//! - Pressure sensors: 0–1 MPa → 1–5 V (Table 2.3) on a 12-bit ADC; the board's ±5 V range fits 1–5 V
//!   best, so one LSB is 2.44 mV = 0.61 kPa = 0.089 psi. With noise on, white noise of σ = 1 LSB is
//!   added before conversion.
//!
//! Quantization and noise are switched separately; with both off the chain is ideal.

use rand::SeedableRng;
use rand_distr::{Distribution, Normal, Uniform};
use rand_pcg::Pcg64Mcg;

use crate::muscle::ENCODER_COUNT_RAD;
use crate::units::PA_PER_PSI;

/// Valve pressure range, Pa (Table 2.2: 100 psi).
pub const VALVE_FULL_SCALE_PA: f64 = 100.0 * PA_PER_PSI;
/// Valve command voltage at full scale (Table 2.2: 0–10 V).
pub const VALVE_FULL_SCALE_V: f64 = 10.0;
/// One DAC step: 12 bits over ±10 V.
pub const DAC_LSB_V: f64 = 20.0 / 4096.0;
/// Pressure sensor range, Pa (Table 2.3: 0–1 MPa).
pub const SENSOR_FULL_SCALE_PA: f64 = 1.0e6;
/// One ADC step: 12 bits over ±5 V.
pub const ADC_LSB_V: f64 = 10.0 / 4096.0;
// Reciprocals as constants: the hot path multiplies instead of dividing.
const COUNTS_PER_RAD: f64 = 1.0 / ENCODER_COUNT_RAD;
const VALVE_V_PER_PA: f64 = VALVE_FULL_SCALE_V / VALVE_FULL_SCALE_PA;
const VALVE_PA_PER_V: f64 = VALVE_FULL_SCALE_PA / VALVE_FULL_SCALE_V;
const DAC_CODES_PER_V: f64 = 4096.0 / 20.0;
const ADC_CODES_PER_V: f64 = 4096.0 / 10.0;
const SENSOR_V_PER_PA: f64 = 4.0 / SENSOR_FULL_SCALE_PA;
const SENSOR_PA_PER_V: f64 = SENSOR_FULL_SCALE_PA / 4.0;

/// Valve accuracy (Table 2.2: 0.5 % of full scale).
pub const VALVE_ACCURACY_PA: f64 = 0.005 * VALVE_FULL_SCALE_PA;

/// Rounds to the nearest integer (ties to even) without a libm call: adding and subtracting 1.5·2⁵²
/// leaves the integer part in the mantissa. Exact for |x| < 2⁵¹, far beyond any converter's range;
/// `f64::round` is a function call on baseline x86-64 and was a tenth of the simulator's time.
#[inline]
fn round_nearest(x: f64) -> f64 {
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    (x + MAGIC) - MAGIC
}

/// Switches of the I/O chain model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IoOptions {
    pub quantization: bool,
    pub noise: bool,
    pub seed: u64,
}

/// The I/O chain of one simulated rig: converters, their resolution and (seeded) errors.
#[derive(Debug, Clone)]
pub struct IoChain {
    quantization: bool,
    noise: bool,
    rng: Pcg64Mcg,
    sensor_noise: Normal<f64>,
    valve_offset_pa: [f64; 2],
}

impl IoChain {
    pub fn new(options: IoOptions) -> IoChain {
        let mut rng = Pcg64Mcg::seed_from_u64(options.seed);
        let mut valve_offset_pa = [0.0; 2];
        if options.noise {
            let offset =
                Uniform::new_inclusive(-VALVE_ACCURACY_PA, VALVE_ACCURACY_PA).expect("constant bounds are ordered");
            for o in &mut valve_offset_pa {
                *o = offset.sample(&mut rng);
            }
        }
        IoChain {
            quantization: options.quantization,
            noise: options.noise,
            rng,
            sensor_noise: Normal::new(0.0, ADC_LSB_V).expect("constant sigma is positive"),
            valve_offset_pa,
        }
    }

    /// The encoder's reading of the true angle.
    #[inline]
    pub fn encoder(&self, theta_rad: f64) -> f64 {
        if self.quantization { round_nearest(theta_rad * COUNTS_PER_RAD) * ENCODER_COUNT_RAD } else { theta_rad }
    }

    /// Converts a pressure command to the DAC voltage actually written (V = Kv·P, clamped to 0–10 V).
    #[inline]
    pub fn valve_volts(&self, command_pa: f64) -> f64 {
        let v = (command_pa * VALVE_V_PER_PA).clamp(0.0, VALVE_FULL_SCALE_V);
        if self.quantization { round_nearest(v * DAC_CODES_PER_V) * DAC_LSB_V } else { v }
    }

    /// The pressure valve `i` (0 or 1) delivers for a command voltage, including its accuracy error.
    #[inline]
    pub fn valve_output_pa(&self, i: usize, volts: f64) -> f64 {
        (volts * VALVE_PA_PER_V + self.valve_offset_pa[i]).clamp(0.0, VALVE_FULL_SCALE_PA)
    }

    /// A pressure sensor's reading (through its 1–5 V output and the ADC) of the true pressure.
    #[inline]
    pub fn pressure_sensor(&mut self, p_pa: f64) -> f64 {
        let mut v = 1.0 + p_pa * SENSOR_V_PER_PA;
        if self.noise {
            v += self.sensor_noise.sample(&mut self.rng);
        }
        if self.quantization {
            v = (round_nearest(v * ADC_CODES_PER_V) * ADC_LSB_V).clamp(-5.0, 5.0 - ADC_LSB_V);
        }
        (v - 1.0) * SENSOR_PA_PER_V
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chain(quantization: bool, noise: bool) -> IoChain {
        IoChain::new(IoOptions { quantization, noise, seed: 7 })
    }

    #[test]
    fn round_nearest_matches_round_half_even() {
        for x in [0.0, 0.4, 0.5, 0.6, 1.5, 2.5, -0.4, -0.6, -2.5, 4095.49, -123_456.7] {
            assert_eq!(round_nearest(x), x.round_ties_even(), "{x}");
        }
    }

    #[test]
    fn encoder_resolution_is_one_count() {
        let io = chain(true, false);
        let count = std::f64::consts::TAU / 10_000.0;
        assert_eq!(io.encoder(0.4 * count), 0.0);
        assert!((io.encoder(0.6 * count) - count).abs() < 1e-15);
        assert_eq!(chain(false, false).encoder(0.4 * count), 0.4 * count);
    }

    #[test]
    fn valve_chain_maps_100_psi_to_10_v_within_one_lsb() {
        let io = chain(true, false);
        let v = io.valve_volts(30.0 * PA_PER_PSI);
        assert!((v - 3.0).abs() <= DAC_LSB_V / 2.0);
        assert!((io.valve_output_pa(0, v) / PA_PER_PSI - 30.0).abs() < 0.03);
        assert_eq!(io.valve_volts(-5.0), 0.0);
        assert!(io.valve_volts(1e9) <= VALVE_FULL_SCALE_V);
    }

    #[test]
    fn pressure_sensor_resolution_is_about_0_09_psi() {
        let mut io = chain(true, false);
        let p = 31.234 * PA_PER_PSI;
        let err = (io.pressure_sensor(p) - p).abs() / PA_PER_PSI;
        assert!(err <= 0.045, "{err}");
    }

    #[test]
    fn valve_offsets_stay_within_the_accuracy_and_depend_on_the_seed() {
        let a = chain(false, true);
        let b = IoChain::new(IoOptions { quantization: false, noise: true, seed: 8 });
        for i in 0..2 {
            assert!(a.valve_offset_pa[i].abs() <= VALVE_ACCURACY_PA);
        }
        assert_ne!(a.valve_offset_pa, b.valve_offset_pa);
    }
}
