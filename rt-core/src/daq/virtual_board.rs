//! The virtual board: a [`Daq`] that behaves like the report's NI PCI-6024E at the raw level, with the
//! simulator behind it, so the whole hardware path (channel map, calibration, the Skip policy, safe
//! outputs, read errors) runs end to end without the board.
//!
//! The board: analog inputs on subdevice 0 (16 channels, 12 bits, ranges ±10, ±5, ±0.5, ±0.05 V),
//! analog outputs on subdevice 1 (2 channels, 12 bits, ±10 V), the encoder on counter subdevice 11
//! (X4 quadrature, 24 bits). It is wired as the rig file's channel map says: the encoder (10,000
//! counts a revolution, counting up as θ grows) on the encoder's counter, the two SUNX DP2-4 sensors
//! (0–1 MPa → 1–5 V) on the sensors' inputs, the two valves (0–10 V → 0–100 psi) on the valves'
//! outputs; any other input reads 0 V. Behind the wires is [`SimRig`] with an ideal I/O chain: the
//! quantization and clipping are the board's. Its world moves when the loop lets time pass
//! ([`Daq::elapse`], in steps of at most one period, also over skipped periods).
//!
//! Test settings: `fail_reads_after_s` (every read fails from that board time on), `unplugged`
//! (`encoder`: its reads fail; a sensor: reads 0 V), `counter_at_rest` and `sensor_zero_error_v`
//! (what a zero procedure finds), and `log_csv` (every output write, see [`super::csv_log`]).

use std::path::Path;

use crate::muscle::ENCODER_COUNT_RAD;
use crate::plant::{PlantConfig, SimRig};
use crate::rig::{PressureCommand, Rig};
use crate::rigfile::{ChannelAddr, RigConfig};

use super::csv_log::{CsvLog, OutputWrite};
use super::{AnalogRange, Daq, DaqError, DaqFault, Direction};

pub const AI_SUBDEVICE: u32 = 0;
pub const AO_SUBDEVICE: u32 = 1;
pub const COUNTER_SUBDEVICE: u32 = 11;
const AI_CHANNELS: u32 = 16;
const AO_CHANNELS: u32 = 2;
const COUNTERS: u32 = 2;
/// The 6024E's input ranges (bipolar, volts), in comedi's order.
const AI_RANGES_V: [f64; 4] = [10.0, 5.0, 0.5, 0.05];
const MAX_CODE: u32 = 4095;
/// DP2-4: 1 V at 0 Pa, 4 V span for 1 MPa.
const SENSOR_V_AT_ZERO: f64 = 1.0;
const SENSOR_V_PER_PA: f64 = 4.0 / 1.0e6;
/// Valves: 0–10 V for 0–100 psi.
const VALVE_PA_PER_V: f64 = 10.0 * crate::units::PA_PER_PSI;
/// The counter is 24 bits wide and wraps.
const COUNTER_MODULUS: i64 = 1 << 24;

/// What the virtual board is built from.
pub struct VirtualOptions<'a> {
    pub config: &'a RigConfig,
    pub log_csv: Option<&'a Path>,
    pub fail_reads_after_s: Option<f64>,
    pub unplugged: &'a [String],
    pub counter_at_rest: i64,
    pub sensor_zero_error_v: [f64; 2],
}

pub struct VirtualBoard {
    sim: SimRig,
    encoder: ChannelAddr,
    sensors: [ChannelAddr; 2],
    valves: [ChannelAddr; 2],
    encoder_unplugged: bool,
    sensor_unplugged: [bool; 2],
    fail_reads_after_s: f64,
    counter_at_rest: i64,
    sensor_zero_error_v: [f64; 2],
    period_s: f64,
    t_s: f64,
    valve_v: [f64; 2],
    log: Option<CsvLog>,
}

impl VirtualBoard {
    pub fn new(options: VirtualOptions<'_>) -> Result<VirtualBoard, DaqError> {
        let c = options.config;
        let mut preset = *c.muscle.preset();
        let id = c.identified;
        preset.pi.kd_nm_per_rad = id.kd_nm_per_rad.unwrap_or(preset.pi.kd_nm_per_rad);
        preset.pi.c_nm_s_per_rad = id.c_nm_s_per_rad.unwrap_or(preset.pi.c_nm_s_per_rad);
        preset.pi.kc_m3 = id.kc_m3.unwrap_or(preset.pi.kc_m3);
        let mut plant = PlantConfig::from_preset(&preset);
        plant.quantization = false;
        plant.noise = false;
        let log = match options.log_csv {
            Some(path) => Some(
                CsvLog::create(path)
                    .map_err(|e| DaqError::new("daq.log_csv", format!("cannot write {}: {e}", path.display())))?,
            ),
            None => None,
        };
        let cal = &c.calibration;
        let is = |name: &str| options.unplugged.iter().any(|u| u == name);
        let p0_v = plant.basic_pressure_pa / VALVE_PA_PER_V;
        Ok(VirtualBoard {
            sim: SimRig::new(plant),
            encoder: cal.encoder.channel,
            sensors: [cal.sensors[0].channel, cal.sensors[1].channel],
            valves: [cal.valves[0].channel, cal.valves[1].channel],
            encoder_unplugged: is("encoder"),
            sensor_unplugged: [is("sensors.p1"), is("sensors.p2")],
            fail_reads_after_s: options.fail_reads_after_s.unwrap_or(f64::INFINITY),
            counter_at_rest: options.counter_at_rest,
            sensor_zero_error_v: options.sensor_zero_error_v,
            period_s: 1.0 / c.rate_hz,
            t_s: 0.0,
            valve_v: [p0_v; 2],
            log,
        })
    }

    /// The board's time: how much the loop has let pass.
    pub fn time_s(&self) -> f64 {
        self.t_s
    }

    /// The simulator behind the board (its true state, for tests).
    pub fn sim(&self) -> &SimRig {
        &self.sim
    }

    fn reads_fail(&self) -> bool {
        self.t_s >= self.fail_reads_after_s
    }
}

impl Daq for VirtualBoard {
    fn kind(&self) -> &'static str {
        "virtual"
    }

    fn configure_encoder(&mut self, channel: ChannelAddr) -> Result<(), DaqError> {
        if channel.subdevice != COUNTER_SUBDEVICE || channel.channel >= COUNTERS {
            return Err(DaqError::new(
                "encoder",
                format!("{channel} is not a counter (the board's are subdevice {COUNTER_SUBDEVICE} channels 0 and 1)"),
            ));
        }
        Ok(())
    }

    fn analog_range(
        &mut self,
        channel: ChannelAddr,
        direction: Direction,
        want_v: (f64, f64),
    ) -> Result<AnalogRange, DaqError> {
        let (subdevice, channels, ranges): (u32, u32, &[f64]) = match direction {
            Direction::Input => (AI_SUBDEVICE, AI_CHANNELS, &AI_RANGES_V),
            Direction::Output => (AO_SUBDEVICE, AO_CHANNELS, &[10.0]),
        };
        if channel.subdevice != subdevice || channel.channel >= channels {
            let what = if direction == Direction::Input { "an analog input" } else { "an analog output" };
            return Err(DaqError::new(
                "channel",
                format!("{channel} is not {what} (subdevice {subdevice} channels 0..{channels})"),
            ));
        }
        let index = ranges.iter().position(|&r| want_v == (-r, r)).ok_or_else(|| {
            let have: Vec<String> = ranges.iter().map(|r| format!("[-{r}, {r}]")).collect();
            DaqError::new("range_v", format!("= {want_v:?} is not a range of {channel} (it has {})", have.join(", ")))
        })?;
        Ok(AnalogRange { index: index as u32, min_v: want_v.0, max_v: want_v.1, max_code: MAX_CODE })
    }

    fn read_counter(&mut self, channel: ChannelAddr) -> Result<i64, DaqFault> {
        if self.reads_fail() || self.encoder_unplugged || channel != self.encoder {
            return Err(DaqFault::Read);
        }
        let counts = (self.sim.state().theta_rad / ENCODER_COUNT_RAD).round() as i64 + self.counter_at_rest;
        // The 24-bit counter as comedi reports it, sign-extended.
        let raw = counts.rem_euclid(COUNTER_MODULUS);
        Ok(if raw >= COUNTER_MODULUS / 2 { raw - COUNTER_MODULUS } else { raw })
    }

    fn read_analog(&mut self, channel: ChannelAddr, range: &AnalogRange) -> Result<u32, DaqFault> {
        if self.reads_fail() {
            return Err(DaqFault::Read);
        }
        let state = self.sim.state();
        let volts = if channel == self.sensors[0] && !self.sensor_unplugged[0] {
            SENSOR_V_AT_ZERO + self.sensor_zero_error_v[0] + state.p1_pa * SENSOR_V_PER_PA
        } else if channel == self.sensors[1] && !self.sensor_unplugged[1] {
            SENSOR_V_AT_ZERO + self.sensor_zero_error_v[1] + state.p2_pa * SENSOR_V_PER_PA
        } else {
            0.0
        };
        Ok(range.code(volts))
    }

    fn write_analog(&mut self, channel: ChannelAddr, range: &AnalogRange, code: u32) -> Result<(), DaqFault> {
        let volts = range.volts(code);
        let Some(i) = self.valves.iter().position(|&v| v == channel) else {
            return Err(DaqFault::Write);
        };
        self.valve_v[i] = volts;
        // The valves deliver 0–100 psi for 0–10 V; the simulator clamps to its muscles' limit.
        let p = |v: f64| (v * VALVE_PA_PER_V).max(0.0);
        let _ = self.sim.write_valves(PressureCommand { p1_pa: p(self.valve_v[0]), p2_pa: p(self.valve_v[1]) });
        if let Some(log) = &mut self.log {
            log.push(OutputWrite { t_s: self.t_s, channel: channel.channel, volts });
        }
        Ok(())
    }

    fn elapse(&mut self, dt_s: f64) {
        let mut left = dt_s;
        while left > 1e-12 {
            let step = left.min(self.period_s);
            self.sim.advance(step);
            left -= step;
        }
        self.t_s += dt_s;
    }

    fn place_link(&mut self, theta_rad: f64) -> bool {
        self.sim.place_link(theta_rad)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::daq::HardwareRig;
    use crate::rig::Rig;

    const VIRTUAL: &str = include_str!("../../../examples/rigs/virtual-rub-125.toml");

    fn make(text: &str) -> (RigConfig, VirtualBoard) {
        let config = crate::rigfile::parse(text).unwrap();
        let crate::rigfile::DaqSection::Virtual { unplugged, counter_at_rest, sensor_zero_error_v, .. } = &config.daq
        else {
            unreachable!("a virtual example")
        };
        let board = VirtualBoard::new(VirtualOptions {
            config: &config,
            log_csv: None,
            fail_reads_after_s: None,
            unplugged,
            counter_at_rest: *counter_at_rest,
            sensor_zero_error_v: *sensor_zero_error_v,
        })
        .unwrap();
        (config, board)
    }

    #[test]
    fn the_hardware_rig_reads_the_simulators_state_through_codes_and_counts() {
        let (config, board) = make(VIRTUAL);
        let mut rig = HardwareRig::open(board, config.calibration).unwrap();
        rig.place_link(0.01);
        let r = rig.read_sensors().unwrap();
        // Within one encoder count and one ADC step (0.61 kPa) of the truth.
        assert!((r.theta_rad - 0.01).abs() <= ENCODER_COUNT_RAD / 2.0 + 1e-12, "{}", r.theta_rad);
        let p0 = config.calibration.safe.p1_pa;
        assert!((r.p1_pa - p0).abs() < 650.0 && (r.p2_pa - p0).abs() < 650.0, "{r:?}");
        // 40 psi out is 4 V, within one DAC step (4.88 mV).
        let out = rig.write_valves(PressureCommand { p1_pa: 40.0 * 6894.757, p2_pa: 0.0 }).unwrap();
        assert!((out.v1_volts - 4.0).abs() < 20.0 / 4096.0, "{out:?}");
        assert!(out.v2_volts.abs() < 20.0 / 4096.0, "{out:?}");
        for _ in 0..200 {
            rig.advance(1e-3);
        }
        assert!(rig.daq().sim().state().p1_pa > p0, "the valve's pressure reached the muscle");
        assert!(rig.daq().time_s() > 0.199);
    }

    #[test]
    fn the_counter_wraps_at_24_bits_sign_extended() {
        let (config, mut board) = make(VIRTUAL);
        board.place_link(-0.02);
        let counts = board.read_counter(config.calibration.encoder.channel).unwrap();
        assert_eq!(counts, (-0.02 / ENCODER_COUNT_RAD).round() as i64);
    }

    #[test]
    fn start_is_refused_for_an_unplugged_sensor_or_encoder_naming_it() {
        for (unplugged, key) in [("sensors.p2", "sensors.p2"), ("encoder", "encoder")] {
            let text = VIRTUAL.replacen(
                "kind = \"virtual\"",
                &format!("kind = \"virtual\"\nunplugged = [\"{unplugged}\"]"),
                1,
            );
            let (config, board) = make(&text);
            let Err(e) = HardwareRig::open(board, config.calibration) else { panic!("{unplugged}: opened") };
            assert_eq!(e.key, key, "{e}");
            if key == "sensors.p2" {
                assert!(e.message.contains("outside its physical range"), "{e}");
            }
        }
    }

    #[test]
    fn a_channel_the_board_lacks_is_refused_at_open() {
        let text = VIRTUAL.replacen("subdevice = 11", "subdevice = 3", 1);
        let (config, board) = make(&text);
        let Err(e) = HardwareRig::open(board, config.calibration) else { panic!("opened") };
        assert_eq!(e.key, "encoder", "{e}");
        let text = VIRTUAL.replacen("range_v = [-5.0, 5.0]", "range_v = [-6.0, 6.0]", 1);
        let (config, board) = make(&text);
        let Err(e) = HardwareRig::open(board, config.calibration) else { panic!("opened") };
        assert_eq!(e.key, "sensors.p1.range_v", "{e}");
    }

    /// The zero procedure takes the rest count as θ = 0 and sets the offsets so the sensors read
    /// the rest pressure; one far from the sensors' tolerance is refused and changes nothing.
    #[test]
    fn the_zero_procedure_records_the_rest_count_and_the_sensor_offsets() {
        let text = VIRTUAL.replacen(
            "kind = \"virtual\"",
            "kind = \"virtual\"\ncounter_at_rest = 1234\nsensor_zero_error_v = [0.05, -0.04]",
            1,
        );
        let (config, board) = make(&text);
        let mut rig = HardwareRig::open(board, config.calibration).unwrap();
        let before = rig.read_sensors().unwrap();
        assert!((before.theta_rad - 1234.0 * ENCODER_COUNT_RAD).abs() < 1e-9, "{before:?}");
        let p0 = config.calibration.safe.p1_pa;
        // 0.05 V is 1.8 psi (12.5 kPa) of zero error.
        assert!((before.p1_pa - p0 - 12_500.0).abs() < 700.0, "{before:?}");
        let far = PressureCommand { p1_pa: 0.0, p2_pa: 0.0 };
        assert_eq!(rig.zero(far), Err(crate::rig::ZeroError::OffsetTooLarge));
        assert_eq!(rig.read_sensors().unwrap(), before, "a refused zero changes nothing");
        let zero = rig.zero(rig.safe_command()).unwrap();
        assert_eq!(zero.zero_counts, 1234);
        assert!((zero.theta_before_deg - (1234.0 * ENCODER_COUNT_RAD).to_degrees()).abs() < 1e-9);
        assert!((zero.p1_v - 1.87).abs() < 0.01, "{zero:?}");
        let after = rig.read_sensors().unwrap();
        assert_eq!(after.theta_rad, 0.0);
        assert!((after.p1_pa - p0).abs() < 1e-6 && (after.p2_pa - p0).abs() < 1e-6, "{after:?}");
        assert_eq!(rig.calibration().encoder.zero_counts, 1234);
    }
}
