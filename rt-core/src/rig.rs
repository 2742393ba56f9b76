//! The boundary between the control code and a rig: what an experiment reads and writes each tick.
//!
//! The simulator ([`crate::plant::SimRig`]) implements [`Rig`]; so does [`crate::daq::HardwareRig`]
//! on any data-acquisition board (the report's NI PCI-6024E through comedi, or the virtual board), so
//! controllers and experiments never know which one they drive. Implementations must not allocate or block in
//! `read_sensors`/`write_valves`: they are called on the real-time path.

use serde::{Deserialize, Serialize};

/// What the rig's sensors report at one instant, converted to SI.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct SensorReading {
    /// Link angle from the encoder, radians (positive in the direction muscle 1 pulls).
    pub theta_rad: f64,
    /// Gauge pressure in muscle 1 from its sensor, pascals.
    pub p1_pa: f64,
    /// Gauge pressure in muscle 2 from its sensor, pascals.
    pub p2_pa: f64,
}

/// Pressure commands for the two proportional valves, pascals (gauge).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PressureCommand {
    pub p1_pa: f64,
    pub p2_pa: f64,
}

/// What actually went out to the valves after conversion (V = Kv·Pr) and the DAC, volts.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ValveOutput {
    pub v1_volts: f64,
    pub v2_volts: f64,
}

/// A fault reported by a rig's I/O. Copy and allocation-free so it can cross the real-time path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum RigFault {
    #[error("sensor read failed")]
    SensorRead,
    #[error("valve write failed")]
    ValveWrite,
    /// The data-acquisition board failed a read or write, or a sensor read outside its physical
    /// range (a hardware rig); a run trips with reason `daq_error`.
    #[error("DAQ error")]
    Daq,
}

/// The hardware E-STOP chain as its input reads it: closed while every button is released, open
/// once one is pressed (or a wire is cut). Serialized `"closed"` / `"open"` (the core's state).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum ChainState {
    Closed,
    Open,
}

/// What a zero procedure measured at rest and now uses: the encoder count that is θ = 0, and each
/// sensor's offset so that it reads the rest pressure. Copy, so it can cross the real-time path.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ZeroResult {
    /// The encoder's count at rest: θ = 0 from now on (the rig file's `encoder.zero_counts`).
    pub zero_counts: i64,
    /// What θ read at rest before, degrees.
    pub theta_before_deg: f64,
    /// The pressures the muscles were at (the rest pressure), psi.
    pub rest_p1_psi: f64,
    pub rest_p2_psi: f64,
    /// The sensors' voltages at rest.
    pub p1_v: f64,
    pub p2_v: f64,
    /// What the sensors read at rest before, psi.
    pub p1_before_psi: f64,
    pub p2_before_psi: f64,
    /// The sensors' new offsets (the rig file's `sensors.pN.offset_psi`), psi.
    pub p1_offset_psi: f64,
    pub p2_offset_psi: f64,
}

/// Why a rig did not zero.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ZeroError {
    /// A simulated rig has no encoder zero or sensor offsets to record.
    #[error("this rig has no zero procedure (it is simulated)")]
    Unsupported,
    /// A read failed, or a sensor read outside its physical range.
    #[error("a channel read failed or a sensor read outside its physical range")]
    Fault,
    /// A sensor's offset would move by more than its zero-point tolerance: the muscles are not at
    /// the rest pressure given, or the sensor is faulty.
    #[error(
        "a sensor's offset would move by more than its zero-point tolerance (7.25 psi): is it at the rest pressure?"
    )]
    OffsetTooLarge,
}

/// A one-link, two-muscle rig: the simulator or real hardware.
pub trait Rig {
    /// Samples the encoder and both pressure sensors.
    fn read_sensors(&mut self) -> Result<SensorReading, RigFault>;

    /// Sends pressure commands to the valves (saturated to the valve range by the implementation) and
    /// returns the voltages written.
    fn write_valves(&mut self, command: PressureCommand) -> Result<ValveOutput, RigFault>;

    /// The command of the safe state: both muscles at the basic pressure P0, so the link rests at its
    /// neutral angle with no stored pressure difference.
    fn safe_command(&self) -> PressureCommand;

    /// Lets `dt_s` seconds of rig time pass. A simulator integrates its physics here; hardware,
    /// where time passes by itself, does nothing.
    fn advance(&mut self, dt_s: f64) {
        let _ = dt_s;
    }

    /// Puts the link at `theta_rad`, at rest, for a free-vibration test. A simulator can; on hardware
    /// the technician holds the link by hand, so the default says it cannot (returns false).
    fn place_link(&mut self, theta_rad: f64) -> bool {
        let _ = theta_rad;
        false
    }

    /// The zero procedure, with the link at its rest position and the muscles at `rest` (gauge
    /// pressures): takes the encoder's count as θ = 0 and sets the sensors' offsets so they read
    /// `rest`, from now on. Called on the real-time thread between runs: no allocation. A simulator
    /// has nothing to zero (the default).
    fn zero(&mut self, rest: PressureCommand) -> Result<ZeroResult, ZeroError> {
        let _ = rest;
        Err(ZeroError::Unsupported)
    }

    /// Reads the rig's hardware E-STOP chain, every tick (the real-time path: no allocation).
    /// `None` when the rig has none wired (the simulator; a rig file without `[estop_input]`); a
    /// failed read is an error, which the loop treats as an open chain.
    fn estop_chain(&mut self) -> Option<Result<ChainState, RigFault>> {
        None
    }

    /// Drives the valves' power enable once a tick: while `armed` the charge pump toggles (every
    /// `toggle_every_ticks` calls), otherwise the line is held low and an external watchdog relay
    /// drops the valves' power. `None` when the rig has no enable line wired (nothing done); a
    /// failed write is an error.
    fn drive_enable(&mut self, armed: bool) -> Option<Result<(), RigFault>> {
        let _ = armed;
        None
    }
}
