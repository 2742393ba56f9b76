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
//! The digital lines are subdevice 2 (DIO0–7). The rig file's safety lines are wired too: the E-STOP
//! chain reads its `closed_level` (other inputs read low, as with a pull-down), and behind the
//! enable line is an external charge-pump watchdog relay: the valves have power only while the line
//! has had an edge within the last `relay_hold_ms` of board time; without power they deliver
//! nothing and the muscles vent (the simulator's commands go to 0). With no `[enable_output]` the
//! valves always have power.
//!
//! Test settings: `fail_reads_after_s` (every read fails from that board time on), `unplugged`
//! (`encoder`: its reads fail; a sensor: reads 0 V), `counter_at_rest` and `sensor_zero_error_v`
//! (what a zero procedure finds), `estop_open_between_s` (the chain opens and closes again at those
//! board times), `relay_hold_ms`, and `log_csv` (every output write, digital ones and the relay's
//! edges too, see [`super::csv_log`]).

use std::path::Path;

use crate::muscle::ENCODER_COUNT_RAD;
use crate::plant::{PlantConfig, SimRig};
use crate::rig::{PressureCommand, Rig};
use crate::rigfile::{ChannelAddr, DaqSection, RigConfig};

use super::csv_log::{CsvLog, LogChannel, OutputWrite};
use super::{AnalogRange, Daq, DaqError, DaqFault, Direction};

pub const AI_SUBDEVICE: u32 = 0;
pub const AO_SUBDEVICE: u32 = 1;
pub const COUNTER_SUBDEVICE: u32 = 11;
pub const DIO_SUBDEVICE: u32 = 2;
const DIO_CHANNELS: usize = 8;
/// The digital lines' high level, volts (TTL), as the log shows it.
const DIO_HIGH_V: f64 = 5.0;
/// The valves' supply through the relay's contact, volts, as the log shows it.
const VALVE_SUPPLY_V: f64 = 24.0;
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
    /// The E-STOP chain is open from the first board time to the second (seconds).
    pub estop_open_between_s: Option<[f64; 2]>,
    /// How long the watchdog relay holds the valves' power after the enable line's last edge.
    pub relay_hold_s: f64,
}

impl<'a> VirtualOptions<'a> {
    /// The options a rig file's virtual `[daq]` section gives, with the board's log at `log_csv`
    /// (already taken from the rig file's folder); None for a `[daq]` of another kind.
    pub fn of(config: &'a RigConfig, log_csv: Option<&'a Path>) -> Option<VirtualOptions<'a>> {
        let DaqSection::Virtual {
            fail_reads_after_s,
            unplugged,
            counter_at_rest,
            sensor_zero_error_v,
            estop_open_between_s,
            relay_hold_ms,
            ..
        } = &config.daq
        else {
            return None;
        };
        Some(VirtualOptions {
            config,
            log_csv,
            fail_reads_after_s: *fail_reads_after_s,
            unplugged,
            counter_at_rest: *counter_at_rest,
            sensor_zero_error_v: *sensor_zero_error_v,
            estop_open_between_s: *estop_open_between_s,
            relay_hold_s: relay_hold_ms / 1000.0,
        })
    }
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
    /// How each digital line is set up (None: not configured) and the outputs' levels.
    dio_direction: [Option<Direction>; DIO_CHANNELS],
    dio_high: [bool; DIO_CHANNELS],
    /// The E-STOP chain's input line, its level while closed, and when it is open.
    estop: Option<(ChannelAddr, bool)>,
    estop_open_s: (f64, f64),
    /// The enable line the watchdog relay watches (None: the valves always have power), the board
    /// time of its last edge, how long the relay holds, and whether the valves have power.
    enable: Option<ChannelAddr>,
    last_edge_s: f64,
    relay_hold_s: f64,
    powered: bool,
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
            dio_direction: [None; DIO_CHANNELS],
            dio_high: [false; DIO_CHANNELS],
            estop: c.safety.estop.map(|e| (e.channel, e.closed_level)),
            estop_open_s: options.estop_open_between_s.map_or((f64::INFINITY, f64::INFINITY), |[a, b]| (a, b)),
            enable: c.safety.enable.map(|e| e.channel),
            last_edge_s: f64::NEG_INFINITY,
            relay_hold_s: options.relay_hold_s,
            // A watchdog relay is off at power-on, until the charge pump runs.
            powered: c.safety.enable.is_none(),
            log,
        })
    }

    /// Whether the valves have power (the watchdog relay's contact is closed).
    pub fn valves_powered(&self) -> bool {
        self.powered
    }

    /// The level of digital output `channel` as last written (false for any other line).
    pub fn digital_output(&self, channel: u32) -> bool {
        self.dio_high.get(channel as usize).copied().unwrap_or(false)
    }

    /// The line's index if `channel` is one of the board's digital lines.
    fn dio_index(channel: ChannelAddr) -> Option<usize> {
        (channel.subdevice == DIO_SUBDEVICE && (channel.channel as usize) < DIO_CHANNELS)
            .then_some(channel.channel as usize)
    }

    /// The relay at board time `t_s`: powered while the enable line had an edge within its hold
    /// time. On a change the valves' delivered pressures follow and the log records the edge.
    fn update_relay(&mut self, t_s: f64) {
        // (A nanosecond's slack for the board time's rounding.)
        let powered = self.enable.is_none() || t_s - self.last_edge_s <= self.relay_hold_s + 1e-9;
        if powered != self.powered {
            self.powered = powered;
            self.command_valves();
            if let Some(log) = &mut self.log {
                let volts = if powered { VALVE_SUPPLY_V } else { 0.0 };
                log.push(OutputWrite { t_s, channel: LogChannel::ValvePower, volts });
            }
        }
    }

    /// What the valves deliver: 0–100 psi for 0–10 V with power, nothing without (the simulator
    /// clamps to its muscles' limit).
    fn command_valves(&mut self) {
        let p = |v: f64| if self.powered { (v * VALVE_PA_PER_V).max(0.0) } else { 0.0 };
        let command = PressureCommand { p1_pa: p(self.valve_v[0]), p2_pa: p(self.valve_v[1]) };
        let _ = self.sim.write_valves(command);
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
        self.command_valves();
        if let Some(log) = &mut self.log {
            log.push(OutputWrite { t_s: self.t_s, channel: LogChannel::Analog(channel.channel), volts });
        }
        Ok(())
    }

    fn configure_digital(&mut self, channel: ChannelAddr, direction: Direction) -> Result<(), DaqError> {
        let Some(i) = VirtualBoard::dio_index(channel) else {
            return Err(DaqError::new(
                "channel",
                format!("{channel} is not a digital line (the board's are subdevice {DIO_SUBDEVICE} channels 0..8)"),
            ));
        };
        self.dio_direction[i] = Some(direction);
        Ok(())
    }

    fn read_digital(&mut self, channel: ChannelAddr) -> Result<bool, DaqFault> {
        let Some(i) = VirtualBoard::dio_index(channel) else { return Err(DaqFault::Read) };
        if self.reads_fail() || self.dio_direction[i].is_none() {
            return Err(DaqFault::Read);
        }
        if self.dio_direction[i] == Some(Direction::Output) {
            return Ok(self.dio_high[i]);
        }
        Ok(match self.estop {
            Some((line, closed_level)) if line == channel => {
                let open = self.t_s >= self.estop_open_s.0 && self.t_s < self.estop_open_s.1;
                closed_level != open
            }
            // Nothing else is wired to the inputs: the pull-downs hold them low.
            _ => false,
        })
    }

    fn write_digital(&mut self, channel: ChannelAddr, high: bool) -> Result<(), DaqFault> {
        let Some(i) = VirtualBoard::dio_index(channel) else { return Err(DaqFault::Write) };
        if self.dio_direction[i] != Some(Direction::Output) {
            return Err(DaqFault::Write);
        }
        let edge = self.dio_high[i] != high;
        self.dio_high[i] = high;
        if let Some(log) = &mut self.log {
            let volts = if high { DIO_HIGH_V } else { 0.0 };
            log.push(OutputWrite { t_s: self.t_s, channel: LogChannel::Digital(channel.channel), volts });
        }
        if edge && self.enable == Some(channel) {
            // The watchdog relay is retriggered by every edge of the charge pump.
            self.last_edge_s = self.t_s;
            self.update_relay(self.t_s);
        }
        Ok(())
    }

    fn elapse(&mut self, dt_s: f64) {
        let mut left = dt_s;
        let mut t_s = self.t_s;
        while left > 1e-12 {
            let step = left.min(self.period_s);
            self.sim.advance(step);
            left -= step;
            t_s += step;
            self.update_relay(t_s);
        }
        self.t_s += dt_s;
    }

    fn place_link(&mut self, theta_rad: f64) -> bool {
        self.sim.place_link(theta_rad)
    }
}

/// A rig file's text with both safety lines wired (DIO0: the chain, DIO1: the enable) and `daq`
/// added to its `[daq]` settings, for tests.
#[cfg(test)]
pub(crate) fn with_safety_lines(text: &str, daq: &str) -> String {
    let lines = "[estop_input]\nsubdevice = 2\nchannel = 0\n\n[enable_output]\nsubdevice = 2\nchannel = 1\n\n";
    text.replacen("[daq]\nkind = \"virtual\"", &format!("{lines}[daq]\nkind = \"virtual\"\n{daq}"), 1)
}

/// The hardware rig on the virtual board a rig file's text describes (its board's log to `log_csv`),
/// for tests.
#[cfg(test)]
pub(crate) fn test_rig(text: &str, log_csv: Option<&Path>) -> (RigConfig, super::HardwareRig<VirtualBoard>) {
    let config = crate::rigfile::parse(text).unwrap();
    let board = VirtualBoard::new(VirtualOptions::of(&config, log_csv).expect("a virtual rig file")).unwrap();
    let rig = super::HardwareRig::open_with_safety(board, config.calibration, config.safety).unwrap();
    (config, rig)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::daq::HardwareRig;
    use crate::rig::Rig;

    const VIRTUAL: &str = include_str!("../../../examples/rigs/virtual-rub-125.toml");

    fn make(text: &str) -> (RigConfig, VirtualBoard) {
        let config = crate::rigfile::parse(text).unwrap();
        let options = VirtualOptions::of(&config, None).expect("a virtual example");
        let board = VirtualBoard::new(VirtualOptions { fail_reads_after_s: None, ..options }).unwrap();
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

    /// With an enable line, the valves have power only while the charge pump toggles: a stalled loop
    /// (the rig driven without `drive_enable`) loses it after `relay_hold_ms` and the muscles vent;
    /// the pump's return brings it back. Every digital write and the relay's edges are in the log.
    #[test]
    fn the_watchdog_relay_drops_valve_power_when_the_charge_pump_stops_and_the_muscles_vent() {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("log.csv");
        let (config, mut rig) = test_rig(&with_safety_lines(VIRTUAL, ""), Some(&log));
        assert!(!rig.daq().valves_powered(), "the relay is off at power-on");
        assert!(!rig.daq().digital_output(1), "the enable line is low at open");
        let safe = config.calibration.safe;
        let p0 = safe.p1_pa;
        let tick = |rig: &mut HardwareRig<VirtualBoard>, pump: bool| {
            rig.read_sensors().unwrap();
            rig.write_valves(safe).unwrap();
            if pump {
                assert_eq!(rig.drive_enable(true), Some(Ok(())));
            }
            rig.advance(1e-3);
        };
        let mut levels = Vec::new();
        for _ in 0..200 {
            tick(&mut rig, true);
            levels.push(rig.daq().digital_output(1));
            assert!(rig.daq().valves_powered());
        }
        assert!(levels.windows(2).all(|w| w[0] != w[1]), "toggled every call: {levels:?}");
        assert!((rig.daq().sim().state().p1_pa - p0).abs() < 1000.0, "the muscles hold P0 with power");
        // The loop stalls: sensors read and valves written, the pump not driven.
        // (The valves' flow limit vents 30 psi in about 0.65 s.)
        for ms in 1..=800 {
            tick(&mut rig, false);
            // The last edge was at most 1 ms before the stall: power for 20 ms more, then none.
            assert_eq!(rig.daq().valves_powered(), ms < 20, "at {ms} ms");
        }
        let vented = rig.daq().sim().state();
        assert!(vented.p1_pa < 0.1 * p0 && vented.p2_pa < 0.1 * p0, "the muscles vented: {vented:?}");
        // The pump again: power on the first edge.
        tick(&mut rig, true);
        assert!(rig.daq().valves_powered());
        // Disarmed: held low, no power once the relay lets go.
        for _ in 0..30 {
            rig.read_sensors().unwrap();
            assert_eq!(rig.drive_enable(false), Some(Ok(())));
            assert!(!rig.daq().digital_output(1));
            rig.advance(1e-3);
        }
        assert!(!rig.daq().valves_powered());
        drop(rig);
        let text = std::fs::read_to_string(&log).unwrap();
        let rows = |channel: &str| text.lines().filter(|l| l.split(',').nth(1) == Some(channel)).count();
        assert_eq!(rows("dio1"), 1 + 200 + 1 + 1 + 1, "low at open, 200 edges, one more, low at disarm, at drop");
        assert_eq!(rows("valve_power"), 4, "on, off after the stall, on, off once disarmed:\n{text}");
        assert!(text.contains(",valve_power,24.000000") && text.contains(",dio1,5.000000"), "{text}");
    }

    /// Without `[enable_output]` the valves always have power (the behaviour of every rig file
    /// before the safety lines), and the loop's calls do nothing.
    #[test]
    fn without_an_enable_line_the_valves_always_have_power() {
        let (_, mut rig) = test_rig(VIRTUAL, None);
        assert!(rig.daq().valves_powered());
        assert_eq!((rig.drive_enable(true), rig.estop_chain()), (None, None));
        for _ in 0..100 {
            rig.advance(1e-3);
        }
        assert!(rig.daq().valves_powered());
    }

    /// The chain reads its closed level outside `estop_open_between_s` and the other inside it; a
    /// failed read is an error (the loop takes it as open).
    #[test]
    fn the_chain_opens_and_closes_at_the_board_times_given() {
        use crate::rig::ChainState;
        let text = with_safety_lines(VIRTUAL, "estop_open_between_s = [0.010, 0.020]\nfail_reads_after_s = 0.030");
        let (_, mut rig) = test_rig(&text, None);
        let mut states = Vec::new();
        for _ in 0..35 {
            states.push(rig.estop_chain().unwrap());
            rig.advance(1e-3);
        }
        assert!(states[..10].iter().all(|s| *s == Ok(ChainState::Closed)), "{states:?}");
        assert!(states[10..20].iter().all(|s| *s == Ok(ChainState::Open)), "{states:?}");
        assert!(states[20..30].iter().all(|s| *s == Ok(ChainState::Closed)), "{states:?}");
        assert!(states[30..].iter().all(|s| s.is_err()), "{states:?}");
        // A chain that reads low while closed.
        let low = with_safety_lines(VIRTUAL, "").replacen(
            "channel = 0\n\n[enable",
            "channel = 0\nclosed_level = \"low\"\n\n[enable",
            1,
        );
        let (_, mut rig) = test_rig(&low, None);
        assert_eq!(rig.estop_chain(), Some(Ok(ChainState::Closed)));
        // A line the board lacks refuses the open, naming the key.
        let text =
            with_safety_lines(VIRTUAL, "").replacen("subdevice = 2\nchannel = 1", "subdevice = 3\nchannel = 1", 1);
        let config = crate::rigfile::parse(&text).unwrap();
        let (_, board) = make(VIRTUAL);
        let Err(e) = HardwareRig::open_with_safety(board, config.calibration, config.safety) else { panic!("opened") };
        assert_eq!(e.key, "enable_output", "{e}");
    }
}
