//! The hardware seam: a [`Daq`] board (raw counter counts and analog codes with their ranges) and
//! [`HardwareRig`], the one [`Rig`] on top of any board (calibration, scaling, safe outputs, the
//! start checks), so a backend is only the board's I/O.
//!
//! Backends: [`virtual_board`] (the simulator behind a board that behaves like the report's NI
//! PCI-6024E at the raw level) and, with the `comedi` feature, `comedi` (Linux comedi through
//! libcomedi). This is part of the crate's I/O edge: a board touches devices (and the virtual one a
//! log file, through [`csv_log`]). On the real-time path (`read_sensors`, `write_valves`, `advance`)
//! nothing here allocates or locks: the calibration and the channels' ranges are resolved at open.

pub mod csv_log;
pub mod virtual_board;

#[cfg(feature = "comedi")]
pub mod comedi;

use std::path::Path;

use crate::rig::{ChainState, PressureCommand, Rig, RigFault, SensorReading, ValveOutput, ZeroError, ZeroResult};
use crate::rigfile::{Calibration, ChannelAddr, DaqSection, RigConfig, SafetyLines};
use crate::units::pa_to_psi;

/// One analog range of a board channel: codes `0..=max_code` span `min_v..max_v`, one code being
/// (max − min)/(max_code + 1) volts (the converter's true step: the top code is one step below
/// `max_v`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AnalogRange {
    /// The board's own index of this range (comedi's range number).
    pub index: u32,
    pub min_v: f64,
    pub max_v: f64,
    pub max_code: u32,
}

impl AnalogRange {
    #[inline]
    pub fn lsb_v(&self) -> f64 {
        (self.max_v - self.min_v) / (f64::from(self.max_code) + 1.0)
    }

    /// The voltage a code stands for.
    #[inline]
    pub fn volts(&self, code: u32) -> f64 {
        self.min_v + f64::from(code.min(self.max_code)) * self.lsb_v()
    }

    /// The nearest code to `volts`, clipped to the range.
    #[inline]
    pub fn code(&self, volts: f64) -> u32 {
        let code = ((volts - self.min_v) / self.lsb_v()).round();
        if code.is_nan() { 0 } else { code.clamp(0.0, f64::from(self.max_code)) as u32 }
    }
}

/// Whether a channel is read or written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    Input,
    Output,
}

/// A failed board operation on the real-time path (allocation-free).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DaqFault {
    #[error("board read failed")]
    Read,
    #[error("board write failed")]
    Write,
}

/// Why a board or a hardware rig could not start; names the rig file's key it is about.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{key}: {message}")]
pub struct DaqError {
    pub key: String,
    pub message: String,
}

impl DaqError {
    pub fn new(key: impl Into<String>, message: impl Into<String>) -> DaqError {
        DaqError { key: key.into(), message: message.into() }
    }
}

/// A data-acquisition board: raw codes, ranges and digital levels, nothing else. The set-up methods
/// run before the loop; `read_counter`, `read_analog`, `write_analog`, `read_digital`,
/// `write_digital` and `elapse` run on the real-time path and must not allocate, lock or block
/// beyond the board's own I/O.
pub trait Daq: Send {
    /// The rig file's `daq.kind` of this board.
    fn kind(&self) -> &'static str;

    /// Sets a counter channel up to count a quadrature encoder (X4).
    fn configure_encoder(&mut self, channel: ChannelAddr) -> Result<(), DaqError>;

    /// The board's range of `channel` that is exactly `want_v` (volts).
    fn analog_range(
        &mut self,
        channel: ChannelAddr,
        direction: Direction,
        want_v: (f64, f64),
    ) -> Result<AnalogRange, DaqError>;

    /// The counter's count (sign-extended).
    fn read_counter(&mut self, channel: ChannelAddr) -> Result<i64, DaqFault>;

    /// One conversion of an analog input.
    fn read_analog(&mut self, channel: ChannelAddr, range: &AnalogRange) -> Result<u32, DaqFault>;

    /// Writes an analog output.
    fn write_analog(&mut self, channel: ChannelAddr, range: &AnalogRange, code: u32) -> Result<(), DaqFault>;

    /// Sets a digital line up as an input or an output (the rig's E-STOP chain and valve power
    /// enable). A board without digital lines refuses, naming its kind.
    fn configure_digital(&mut self, channel: ChannelAddr, direction: Direction) -> Result<(), DaqError> {
        let _ = direction;
        Err(DaqError::new("channel", format!("{channel}: a {} board has no digital lines", self.kind())))
    }

    /// The level of a digital input (true: high).
    fn read_digital(&mut self, channel: ChannelAddr) -> Result<bool, DaqFault> {
        let _ = channel;
        Err(DaqFault::Read)
    }

    /// Sets a digital output's level (true: high).
    fn write_digital(&mut self, channel: ChannelAddr, high: bool) -> Result<(), DaqFault> {
        let _ = (channel, high);
        Err(DaqFault::Write)
    }

    /// Lets `dt_s` of the board's world pass: a real board's moves by itself (nothing to do), the
    /// virtual board's simulator integrates.
    fn elapse(&mut self, dt_s: f64) {
        let _ = dt_s;
    }

    /// Puts the link at `theta_rad`, at rest (a virtual board can; a real one cannot).
    fn place_link(&mut self, theta_rad: f64) -> bool {
        let _ = theta_rad;
        false
    }
}

impl<D: Daq + ?Sized> Daq for Box<D> {
    fn kind(&self) -> &'static str {
        (**self).kind()
    }
    fn configure_encoder(&mut self, channel: ChannelAddr) -> Result<(), DaqError> {
        (**self).configure_encoder(channel)
    }
    fn analog_range(&mut self, c: ChannelAddr, d: Direction, want_v: (f64, f64)) -> Result<AnalogRange, DaqError> {
        (**self).analog_range(c, d, want_v)
    }
    #[inline]
    fn read_counter(&mut self, channel: ChannelAddr) -> Result<i64, DaqFault> {
        (**self).read_counter(channel)
    }
    #[inline]
    fn read_analog(&mut self, channel: ChannelAddr, range: &AnalogRange) -> Result<u32, DaqFault> {
        (**self).read_analog(channel, range)
    }
    #[inline]
    fn write_analog(&mut self, channel: ChannelAddr, range: &AnalogRange, code: u32) -> Result<(), DaqFault> {
        (**self).write_analog(channel, range, code)
    }
    fn configure_digital(&mut self, channel: ChannelAddr, direction: Direction) -> Result<(), DaqError> {
        (**self).configure_digital(channel, direction)
    }
    #[inline]
    fn read_digital(&mut self, channel: ChannelAddr) -> Result<bool, DaqFault> {
        (**self).read_digital(channel)
    }
    #[inline]
    fn write_digital(&mut self, channel: ChannelAddr, high: bool) -> Result<(), DaqFault> {
        (**self).write_digital(channel, high)
    }
    fn elapse(&mut self, dt_s: f64) {
        (**self).elapse(dt_s)
    }
    fn place_link(&mut self, theta_rad: f64) -> bool {
        (**self).place_link(theta_rad)
    }
}

/// What the rig reads at rest, raw and calibrated: the zero procedure's measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RestReading {
    pub encoder_counts: i64,
    pub sensor_v: [f64; 2],
    pub reading: SensorReading,
}

const SENSOR_KEYS: [&str; 2] = ["sensors.p1", "sensors.p2"];
const VALVE_KEYS: [&str; 2] = ["valves.p1", "valves.p2"];

/// A rig on a [`Daq`] board: θ from the counter, pressures from the analog inputs, commands to the
/// analog outputs, all through the rig file's calibration; and, where the rig file wires them, the
/// E-STOP chain on a digital input and the valves' power enable (a charge pump) on a digital output.
/// Its safe outputs are written, and its enable line is set low, when it opens, when the loop ends
/// and when it is dropped (also while a panic unwinds the loop thread); the safe outputs also
/// whenever the loop holds the safe state.
pub struct HardwareRig<D: Daq> {
    daq: D,
    cal: Calibration,
    safety: SafetyLines,
    sensor_ranges: [AnalogRange; 2],
    valve_ranges: [AnalogRange; 2],
    /// The enable line's level as last written, and the armed calls since its last edge.
    enable_high: bool,
    enable_calls: u32,
}

impl<D: Daq> HardwareRig<D> {
    /// Opens the rig on `daq` without safety lines ([`HardwareRig::open_with_safety`]).
    pub fn open(daq: D, cal: Calibration) -> Result<HardwareRig<D>, DaqError> {
        HardwareRig::open_with_safety(daq, cal, SafetyLines::default())
    }

    /// Opens the rig on `daq`: resolves the channels' ranges, writes the safe outputs, sets the
    /// enable line (if any) up as an output, low, and the E-STOP chain's (if any) as an input, sets
    /// the counter up, and refuses to start when a channel read fails or a sensor reads outside its
    /// physical range (naming the rig file's key). An open chain does not refuse the start: the loop
    /// trips on its first tick.
    pub fn open_with_safety(mut daq: D, cal: Calibration, safety: SafetyLines) -> Result<HardwareRig<D>, DaqError> {
        let mut valve_ranges = [AnalogRange { index: 0, min_v: 0.0, max_v: 1.0, max_code: 1 }; 2];
        for i in 0..2 {
            let range = daq
                .analog_range(cal.valves[i].channel, Direction::Output, cal.valves[i].range_v)
                .map_err(|e| DaqError::new(format!("{}.range_v", VALVE_KEYS[i]), e.message))?;
            valve_ranges[i] = range;
        }
        let mut sensor_ranges = valve_ranges;
        for i in 0..2 {
            let range = daq
                .analog_range(cal.sensors[i].channel, Direction::Input, cal.sensors[i].range_v)
                .map_err(|e| DaqError::new(format!("{}.range_v", SENSOR_KEYS[i]), e.message))?;
            sensor_ranges[i] = range;
        }
        let mut rig =
            HardwareRig { daq, cal, safety, sensor_ranges, valve_ranges, enable_high: false, enable_calls: 0 };
        let safe = rig.cal.safe;
        for (i, p) in [safe.p1_pa, safe.p2_pa].into_iter().enumerate() {
            rig.write_valve(i, p)
                .map_err(|_| DaqError::new(VALVE_KEYS[i], format!("writing {} failed", rig.cal.valves[i].channel)))?;
        }
        if let Some(enable) = safety.enable {
            let key = "enable_output";
            rig.daq.configure_digital(enable.channel, Direction::Output).map_err(|e| DaqError::new(key, e.message))?;
            rig.daq
                .write_digital(enable.channel, false)
                .map_err(|_| DaqError::new(key, format!("writing {} failed", enable.channel)))?;
        }
        if let Some(estop) = safety.estop {
            let key = "estop_input";
            rig.daq.configure_digital(estop.channel, Direction::Input).map_err(|e| DaqError::new(key, e.message))?;
            rig.daq
                .read_digital(estop.channel)
                .map_err(|_| DaqError::new(key, format!("reading {} failed", estop.channel)))?;
        }
        let encoder = rig.cal.encoder.channel;
        rig.daq.configure_encoder(encoder).map_err(|e| DaqError::new("encoder", e.message))?;
        rig.rest_reading()?;
        Ok(rig)
    }

    /// Reads every channel once and checks it, as at start: the zero procedure's measurement.
    pub fn rest_reading(&mut self) -> Result<RestReading, DaqError> {
        let encoder = self.cal.encoder.channel;
        let encoder_counts = self
            .daq
            .read_counter(encoder)
            .map_err(|_| DaqError::new("encoder", format!("reading the counter ({encoder}) failed")))?;
        let mut sensor_v = [0.0; 2];
        for (i, v) in sensor_v.iter_mut().enumerate() {
            let s = self.cal.sensors[i];
            let code = self
                .daq
                .read_analog(s.channel, &self.sensor_ranges[i])
                .map_err(|_| DaqError::new(SENSOR_KEYS[i], format!("reading {} failed", s.channel)))?;
            *v = self.sensor_ranges[i].volts(code);
            if !s.is_valid(*v) {
                return Err(DaqError::new(
                    SENSOR_KEYS[i],
                    format!(
                        "reads {:.3} V ({} code {code}), outside its physical range {}..={} V (valid_v): is the \
                         sensor powered and wired?",
                        *v, s.channel, s.valid_v.0, s.valid_v.1
                    ),
                ));
            }
        }
        let reading = SensorReading {
            theta_rad: self.cal.encoder.theta_rad(encoder_counts),
            p1_pa: self.cal.sensors[0].pressure_pa(sensor_v[0]),
            p2_pa: self.cal.sensors[1].pressure_pa(sensor_v[1]),
        };
        Ok(RestReading { encoder_counts, sensor_v, reading })
    }

    pub fn calibration(&self) -> &Calibration {
        &self.cal
    }

    /// Replaces the calibration (after a zero procedure); channels and ranges stay as opened.
    pub fn set_zero(&mut self, zero_counts: i64, offset_pa: [f64; 2]) {
        self.cal.encoder.zero_counts = zero_counts;
        for (s, offset) in self.cal.sensors.iter_mut().zip(offset_pa) {
            s.offset_pa = offset;
        }
    }

    pub fn daq(&self) -> &D {
        &self.daq
    }

    /// The safety lines the rig drives.
    pub fn safety(&self) -> SafetyLines {
        self.safety
    }

    /// Sets the enable line low (the valves' power relay drops), if there is one.
    fn enable_low(&mut self) -> Result<(), DaqFault> {
        let Some(enable) = self.safety.enable else { return Ok(()) };
        self.enable_calls = 0;
        self.enable_high = false;
        self.daq.write_digital(enable.channel, false)
    }

    /// Writes valve `i`'s command; returns the volts the written code stands for.
    #[inline]
    fn write_valve(&mut self, i: usize, command_pa: f64) -> Result<f64, DaqFault> {
        let v = &self.cal.valves[i];
        let range = &self.valve_ranges[i];
        let code = range.code(v.volts(command_pa));
        self.daq.write_analog(v.channel, range, code)?;
        Ok(range.volts(code))
    }

    #[inline]
    fn read_pressure_pa(&mut self, i: usize) -> Result<f64, RigFault> {
        let s = &self.cal.sensors[i];
        let range = &self.sensor_ranges[i];
        let code = self.daq.read_analog(s.channel, range).map_err(|_| RigFault::Daq)?;
        let volts = range.volts(code);
        if !s.is_valid(volts) {
            return Err(RigFault::Daq);
        }
        Ok(s.pressure_pa(volts))
    }
}

impl<D: Daq> Rig for HardwareRig<D> {
    fn read_sensors(&mut self) -> Result<SensorReading, RigFault> {
        let counts = self.daq.read_counter(self.cal.encoder.channel).map_err(|_| RigFault::Daq)?;
        Ok(SensorReading {
            theta_rad: self.cal.encoder.theta_rad(counts),
            p1_pa: self.read_pressure_pa(0)?,
            p2_pa: self.read_pressure_pa(1)?,
        })
    }

    fn write_valves(&mut self, command: PressureCommand) -> Result<ValveOutput, RigFault> {
        // Both outputs are written even when the first fails, so one bad channel never leaves the
        // other muscle at an old command.
        let v1 = self.write_valve(0, command.p1_pa);
        let v2 = self.write_valve(1, command.p2_pa);
        match (v1, v2) {
            (Ok(v1_volts), Ok(v2_volts)) => Ok(ValveOutput { v1_volts, v2_volts }),
            _ => Err(RigFault::Daq),
        }
    }

    fn safe_command(&self) -> PressureCommand {
        self.cal.safe
    }

    fn advance(&mut self, dt_s: f64) {
        self.daq.elapse(dt_s);
    }

    fn place_link(&mut self, theta_rad: f64) -> bool {
        self.daq.place_link(theta_rad)
    }

    #[inline]
    fn estop_chain(&mut self) -> Option<Result<ChainState, RigFault>> {
        let estop = self.safety.estop?;
        Some(match self.daq.read_digital(estop.channel) {
            Ok(level) if level == estop.closed_level => Ok(ChainState::Closed),
            Ok(_) => Ok(ChainState::Open),
            Err(_) => Err(RigFault::Daq),
        })
    }

    #[inline]
    fn drive_enable(&mut self, armed: bool) -> Option<Result<(), RigFault>> {
        let enable = self.safety.enable?;
        if !armed {
            // Held low: written on the edge only (the line keeps its level).
            if !self.enable_high {
                self.enable_calls = 0;
                return Some(Ok(()));
            }
            return Some(self.enable_low().map_err(|_| RigFault::Daq));
        }
        self.enable_calls += 1;
        if self.enable_calls < enable.toggle_every_ticks {
            return Some(Ok(()));
        }
        self.enable_calls = 0;
        self.enable_high = !self.enable_high;
        Some(self.daq.write_digital(enable.channel, self.enable_high).map_err(|_| RigFault::Daq))
    }

    fn zero(&mut self, rest: PressureCommand) -> Result<ZeroResult, ZeroError> {
        let counts = self.daq.read_counter(self.cal.encoder.channel).map_err(|_| ZeroError::Fault)?;
        let rest_pa = [rest.p1_pa, rest.p2_pa];
        let mut volts = [0.0; 2];
        let mut before_pa = [0.0; 2];
        let mut offset_pa = [0.0; 2];
        for i in 0..2 {
            let s = self.cal.sensors[i];
            let code = self.daq.read_analog(s.channel, &self.sensor_ranges[i]).map_err(|_| ZeroError::Fault)?;
            volts[i] = self.sensor_ranges[i].volts(code);
            if !s.is_valid(volts[i]) {
                return Err(ZeroError::Fault);
            }
            before_pa[i] = s.pressure_pa(volts[i]);
            offset_pa[i] = rest_pa[i] - s.pa_per_v * volts[i];
            if (offset_pa[i] - s.offset_pa).abs() > MAX_ZERO_SHIFT_PA {
                return Err(ZeroError::OffsetTooLarge);
            }
        }
        let theta_before_deg = self.cal.encoder.theta_rad(counts).to_degrees();
        self.set_zero(counts, offset_pa);
        Ok(ZeroResult {
            zero_counts: counts,
            theta_before_deg,
            rest_p1_psi: pa_to_psi(rest_pa[0]),
            rest_p2_psi: pa_to_psi(rest_pa[1]),
            p1_v: volts[0],
            p2_v: volts[1],
            p1_before_psi: pa_to_psi(before_pa[0]),
            p2_before_psi: pa_to_psi(before_pa[1]),
            p1_offset_psi: pa_to_psi(offset_pa[0]),
            p2_offset_psi: pa_to_psi(offset_pa[1]),
        })
    }
}

/// The most a zero may move a sensor's offset: the DP2-4's zero-point tolerance, 5 % of its
/// 0–1 MPa span (7.25 psi).
pub const MAX_ZERO_SHIFT_PA: f64 = 0.05 * 1.0e6;

impl<D: Daq> Drop for HardwareRig<D> {
    fn drop(&mut self) {
        let safe = self.cal.safe;
        let _ = self.write_valve(0, safe.p1_pa);
        let _ = self.write_valve(1, safe.p2_pa);
        let _ = self.enable_low();
    }
}

/// Opens the board a rig file names and the hardware rig on it. Relative paths in the `[daq]`
/// settings (`log_csv`) are taken from `base_dir`, the rig file's folder.
pub fn open(config: &RigConfig, base_dir: &Path) -> Result<HardwareRig<Box<dyn Daq>>, DaqError> {
    let daq: Box<dyn Daq> = match &config.daq {
        DaqSection::Virtual { log_csv, .. } => {
            let log_csv = log_csv.as_ref().map(|p| base_dir.join(p));
            let Some(options) = virtual_board::VirtualOptions::of(config, log_csv.as_deref()) else {
                unreachable!("a virtual [daq] section gives virtual options")
            };
            let board = virtual_board::VirtualBoard::new(options)?;
            Box::new(board)
        }
        #[cfg(feature = "comedi")]
        DaqSection::Comedi { device, analog_reference } => {
            Box::new(comedi::ComediBoard::open(device, analog_reference)?)
        }
        #[cfg(not(feature = "comedi"))]
        DaqSection::Comedi { .. } => {
            return Err(DaqError::new(
                "daq.kind",
                "= \"comedi\" needs rt-core built with the `comedi` feature (cargo build -p rt-core --features comedi)",
            ));
        }
        DaqSection::ModbusTcp { .. } => {
            return Err(DaqError::new("daq.kind", "= \"modbus-tcp\" is not implemented yet"));
        }
    };
    HardwareRig::open_with_safety(daq, config.calibration, config.safety)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn analog_ranges_have_the_converters_true_step_and_clip() {
        let ai = AnalogRange { index: 1, min_v: -5.0, max_v: 5.0, max_code: 4095 };
        assert_eq!(ai.lsb_v(), 10.0 / 4096.0);
        assert_eq!(ai.code(0.0), 2048);
        assert_eq!(ai.volts(2048), 0.0);
        assert_eq!(ai.code(7.0), 4095, "clipped high");
        assert_eq!(ai.code(-7.0), 0, "clipped low");
        assert_eq!(ai.code(f64::NAN), 0);
        assert!((ai.volts(4095) - (5.0 - ai.lsb_v())).abs() < 1e-12);
        let ao = AnalogRange { index: 0, min_v: -10.0, max_v: 10.0, max_code: 4095 };
        // 3 V (30 psi at Kv = 0.1) is within half a step.
        assert!((ao.volts(ao.code(3.0)) - 3.0).abs() <= ao.lsb_v() / 2.0);
    }

    /// A read error during a run trips it with reason `daq_error`, on a tick that commands the safe
    /// outputs; the run was controlling until then.
    #[test]
    fn a_read_error_during_a_run_trips_it_daq_error_and_commands_the_safe_outputs() {
        use crate::experiment::{Experiment, Status, TripReason};
        let text = include_str!("../../../examples/rigs/virtual-rub-125.toml").replacen(
            "kind = \"virtual\"",
            "kind = \"virtual\"\nfail_reads_after_s = 0.3",
            1,
        );
        let config = crate::rigfile::parse(&text).unwrap();
        let mut rig = open(&config, Path::new(".")).unwrap();
        let spec: crate::spec::ExperimentSpec = serde_json::from_value(serde_json::json!({
            "muscle": "rub-125", "controller": {"kind": "pi"},
            "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 2
        }))
        .unwrap();
        let mut experiment = Experiment::new(&spec.resolve().unwrap());
        let mut samples = Vec::new();
        loop {
            let outcome = experiment.tick(&mut rig);
            samples.push(outcome.sample);
            rig.advance(1e-3);
            if outcome.ended.is_some() {
                break;
            }
        }
        let Status::Tripped { trip } = experiment.status() else { panic!("{:?}", experiment.status()) };
        assert_eq!(trip.reason, TripReason::DaqError);
        assert_eq!(trip.reason.as_str(), "daq_error");
        assert!((trip.t_s - 0.3).abs() < 2e-3, "{}", trip.t_s);
        let safe = config.calibration.safe;
        let last = samples.last().unwrap();
        assert_eq!((last.p1_cmd_pa, last.p2_cmd_pa), (safe.p1_pa, safe.p2_pa));
        assert!(samples[samples.len() - 2].p1_cmd_pa != safe.p1_pa, "controlling until then");
        // 3 V is 30 psi at Kv = 0.1 V/psi, within one DAC step.
        assert!((last.v1_volts - 3.0).abs() < 20.0 / 4096.0, "{}", last.v1_volts);
    }
}
