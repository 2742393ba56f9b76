//! The rig file (TOML): what one rig is and how it is wired, validated into the SI [`RigConfig`]
//! that `rt-core serve --rig-file FILE` runs.
//!
//! A file names the rig, its muscle preset (and optionally identified parameters), its loop rate and
//! watchdog, its envelope (never wider than the preset's), the safe outputs, and the channel map with
//! calibration: the encoder on a counter (counts per revolution, direction, zero), the two pressure
//! sensors on analog inputs (range, volts → psi gain and offset, the volts a working sensor can read),
//! the two valve commands on analog outputs (psi → volts, the report's Kv = 0.1 V/psi), and the
//! `[daq]` board with its own settings, and the optional hardware safety lines of a real rig: the
//! E-STOP chain on a digital input (`[estop_input]`) and the valves' power-relay charge pump on a
//! digital output (`[enable_output]`). Every refusal names the key (`envelope.max_pressure_psi`).
//! Pure: parsing text, no file or clock (the caller reads the file).

use std::path::PathBuf;

use serde::Deserialize;

use crate::error::RigFileError;
use crate::muscle::MuscleId;
use crate::rig::PressureCommand;
use crate::spec::{IdentifiedParameters, MAX_RATE_HZ, MIN_RATE_HZ};
use crate::units::{PA_PER_PSI, psi_to_pa};

/// The file as written (psi, volts, degrees, milliseconds), before validation.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigFile {
    pub name: String,
    pub muscle: MuscleSection,
    #[serde(default = "default_rate_hz")]
    pub rate_hz: f64,
    #[serde(default = "default_watchdog_ms")]
    pub watchdog_ms: f64,
    #[serde(default)]
    pub envelope: EnvelopeSection,
    #[serde(default)]
    pub safe: SafeSection,
    pub encoder: EncoderSection,
    pub sensors: Pair<SensorSection>,
    pub valves: Pair<ValveSection>,
    /// The rig's hardware E-STOP chain on a digital input (optional).
    #[serde(default)]
    pub estop_input: Option<EstopInputSection>,
    /// The charge pump that holds the valves' power relay on (optional).
    #[serde(default)]
    pub enable_output: Option<EnableOutputSection>,
    pub daq: DaqSection,
}

fn default_rate_hz() -> f64 {
    crate::spec::DEFAULT_RATE_HZ
}

fn default_watchdog_ms() -> f64 {
    250.0
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MuscleSection {
    /// `rub-125`, `am-02` or `am-04`.
    pub preset: String,
    /// Identified parameters of this rig (SI), replacing the table's where given.
    #[serde(default)]
    pub identified: Option<IdentifiedSection>,
}

#[derive(Debug, Clone, Copy, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IdentifiedSection {
    pub kd_nm_per_rad: Option<f64>,
    pub c_nm_s_per_rad: Option<f64>,
    pub kc_m3: Option<f64>,
}

/// Envelope limits; each defaults to the preset's and may only narrow it.
#[derive(Debug, Clone, Copy, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvelopeSection {
    pub max_angle_deg: Option<f64>,
    pub max_pressure_psi: Option<f64>,
}

/// The pressures the valves are commanded to whenever no experiment runs and on every exit; each
/// defaults to the preset's basic pressure P0.
#[derive(Debug, Clone, Copy, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SafeSection {
    pub p1_psi: Option<f64>,
    pub p2_psi: Option<f64>,
}

/// One thing per muscle: `p1` and `p2`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pair<T> {
    pub p1: T,
    pub p2: T,
}

/// The encoder on a counter in quadrature mode.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderSection {
    pub subdevice: u32,
    pub channel: u32,
    /// Counts per revolution of the link as the counter counts them (10,000 for the report's encoder).
    pub counts_per_rev: f64,
    /// +1 when counts increase in the direction muscle 1 pulls (positive θ), −1 otherwise.
    pub direction: i32,
    /// The count at the rest position (θ = 0); the zero procedure measures it.
    #[serde(default)]
    pub zero_counts: i64,
}

/// A pressure sensor on an analog input: psi = `psi_per_v` · V + `offset_psi`.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorSection {
    pub subdevice: u32,
    pub channel: u32,
    /// The input range to use, volts (the board's ±5 V: `[-5.0, 5.0]`).
    pub range_v: [f64; 2],
    pub psi_per_v: f64,
    pub offset_psi: f64,
    /// What a working, powered sensor can read, volts (the DP2-4's 1–5 V output with its tolerance);
    /// a reading outside it refuses the start and trips a run.
    pub valid_v: [f64; 2],
}

/// A valve command on an analog output: V = `v_per_psi` · psi + `offset_v`.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValveSection {
    pub subdevice: u32,
    pub channel: u32,
    /// The output range to use, volts (the board's ±10 V: `[-10.0, 10.0]`).
    pub range_v: [f64; 2],
    /// Kv: 0.1 V/psi for the report's valves (0–10 V for 0–100 psi).
    pub v_per_psi: f64,
    #[serde(default)]
    pub offset_v: f64,
    /// The highest pressure ever commanded; defaults to, and may not exceed, the preset's valve limit.
    pub max_psi: Option<f64>,
}

/// The hardware E-STOP chain: normally closed buttons in series into a digital input, which reads
/// `closed_level` while every button is released. Any other reading (or a failed read) is an open
/// chain: a running experiment ends on that tick and the trip `hardware_estop` latches.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EstopInputSection {
    pub subdevice: u32,
    pub channel: u32,
    /// `"high"` (default: the chain pulls the line up to +5 V, a pull-down holds it low once open)
    /// or `"low"`.
    #[serde(default = "default_closed_level")]
    pub closed_level: String,
}

fn default_closed_level() -> String {
    "high".into()
}

/// The valves' power enable: a digital output the core toggles (a charge pump) while it runs and is
/// armed, into an external retriggerable watchdog relay that drops the valves' power when the
/// toggling stops (the core tripped, hung or gone). Held low otherwise.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnableOutputSection {
    pub subdevice: u32,
    pub channel: u32,
    /// The charge pump's half-period in loop ticks (default 1: a 500 Hz square wave at 1 kHz).
    #[serde(default = "default_toggle_every_ticks")]
    pub toggle_every_ticks: u32,
}

fn default_toggle_every_ticks() -> u32 {
    1
}

/// The most ticks between two edges of the charge pump.
pub const MAX_TOGGLE_EVERY_TICKS: u32 = 1000;

/// The board and its own settings.
#[derive(Debug, Clone, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum DaqSection {
    /// A board in software with the simulator behind it (encoder counts, 12-bit codes, clipping).
    Virtual {
        /// Record every output write (t_s, channel, volts) to this CSV file.
        #[serde(default)]
        log_csv: Option<PathBuf>,
        /// Every read fails from this board time on (a test's injected fault).
        #[serde(default)]
        fail_reads_after_s: Option<f64>,
        /// Channels that are not connected: `"encoder"` (its reads fail), `"sensors.p1"`,
        /// `"sensors.p2"` (they read 0 V).
        #[serde(default)]
        unplugged: Vec<String>,
        /// The counter's count with the link at rest (an incremental encoder counts from wherever it
        /// was at power-on); the zero procedure finds it.
        #[serde(default)]
        counter_at_rest: i64,
        /// Each sensor's zero-point error, volts (the DP2-4 allows 5 % of its span).
        #[serde(default)]
        sensor_zero_error_v: [f64; 2],
        /// The E-STOP chain is open from the first to the second board time, seconds (a button
        /// pressed, then released; a test's setting). Needs an `[estop_input]`.
        #[serde(default)]
        estop_open_between_s: Option<[f64; 2]>,
        /// The simulated watchdog relay on the enable line keeps the valves powered for this long
        /// after the line's last edge, board time (default 20 ms). With no `[enable_output]` the
        /// valves are always powered.
        #[serde(default = "default_relay_hold_ms")]
        relay_hold_ms: f64,
    },
    /// Linux comedi through libcomedi (rt-core built with the `comedi` feature).
    Comedi {
        #[serde(default = "default_comedi_device")]
        device: PathBuf,
        /// Analog input reference: `"diff"` (default), `"ground"` or `"common"`.
        #[serde(default = "default_aref")]
        analog_reference: String,
    },
    /// Ethernet I/O modules over Modbus/TCP (not implemented yet: refused at start).
    ModbusTcp {
        address: String,
        #[serde(default)]
        unit_id: u8,
    },
}

fn default_comedi_device() -> PathBuf {
    PathBuf::from("/dev/comedi0")
}

fn default_aref() -> String {
    "diff".into()
}

fn default_relay_hold_ms() -> f64 {
    20.0
}

/// A board channel: subdevice and channel number.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChannelAddr {
    pub subdevice: u32,
    pub channel: u32,
}

impl std::fmt::Display for ChannelAddr {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "subdevice {} channel {}", self.subdevice, self.channel)
    }
}

/// The encoder's calibration: θ = `rad_per_count` · (counts − `zero_counts`) (direction included).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EncoderCal {
    pub channel: ChannelAddr,
    pub rad_per_count: f64,
    pub zero_counts: i64,
}

impl EncoderCal {
    #[inline]
    pub fn theta_rad(&self, counts: i64) -> f64 {
        (counts - self.zero_counts) as f64 * self.rad_per_count
    }
}

/// A pressure sensor's calibration: p = `pa_per_v` · V + `offset_pa`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorCal {
    pub channel: ChannelAddr,
    pub range_v: (f64, f64),
    pub pa_per_v: f64,
    pub offset_pa: f64,
    pub valid_v: (f64, f64),
}

impl SensorCal {
    #[inline]
    pub fn pressure_pa(&self, volts: f64) -> f64 {
        self.pa_per_v * volts + self.offset_pa
    }

    #[inline]
    pub fn is_valid(&self, volts: f64) -> bool {
        volts >= self.valid_v.0 && volts <= self.valid_v.1
    }
}

/// A valve command's calibration: V = `v_per_pa` · p + `offset_v`, p clamped to 0..=`max_pa`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValveCal {
    pub channel: ChannelAddr,
    pub range_v: (f64, f64),
    pub v_per_pa: f64,
    pub offset_v: f64,
    pub max_pa: f64,
}

impl ValveCal {
    #[inline]
    pub fn volts(&self, command_pa: f64) -> f64 {
        self.v_per_pa * command_pa.clamp(0.0, self.max_pa) + self.offset_v
    }
}

/// Everything the hardware rig needs to turn raw board values into SI and back.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    pub encoder: EncoderCal,
    pub sensors: [SensorCal; 2],
    pub valves: [ValveCal; 2],
    pub safe: PressureCommand,
}

/// The E-STOP chain's input: the level it reads while the chain is closed (every button released).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EstopLine {
    pub channel: ChannelAddr,
    pub closed_level: bool,
}

/// The valves' power enable: the charge pump's line and half-period in ticks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EnableLine {
    pub channel: ChannelAddr,
    pub toggle_every_ticks: u32,
}

/// A real rig's hardware safety lines; each is optional (none: the rig has no such wiring).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SafetyLines {
    pub estop: Option<EstopLine>,
    pub enable: Option<EnableLine>,
}

/// A validated rig file, SI.
#[derive(Debug, Clone)]
pub struct RigConfig {
    pub name: String,
    pub muscle: MuscleId,
    pub identified: IdentifiedParameters,
    pub rate_hz: f64,
    pub watchdog_s: f64,
    pub max_angle_deg: f64,
    pub max_pressure_psi: f64,
    pub calibration: Calibration,
    /// The E-STOP chain's input and the valves' power enable, where wired.
    pub safety: SafetyLines,
    pub daq: DaqSection,
    /// The SHA-256 of the file's text (hex), which the core announces and every run records.
    pub file_sha256: String,
}

impl RigConfig {
    /// The board's kind as the rig file names it (`virtual`, `comedi`, `modbus-tcp`): the
    /// description's `backend`.
    pub fn backend(&self) -> &'static str {
        match self.daq {
            DaqSection::Virtual { .. } => "virtual",
            DaqSection::Comedi { .. } => "comedi",
            DaqSection::ModbusTcp { .. } => "modbus-tcp",
        }
    }
}

fn invalid(key: impl Into<String>, message: impl Into<String>) -> RigFileError {
    let key = key.into();
    let message = format!("{key} {}", message.into());
    RigFileError::Invalid { key, message }
}

fn finite(key: &str, value: f64) -> Result<f64, RigFileError> {
    if value.is_finite() { Ok(value) } else { Err(invalid(key, format!("= {value} must be a finite number"))) }
}

fn ordered(key: &str, [lo, hi]: [f64; 2]) -> Result<(f64, f64), RigFileError> {
    finite(key, lo)?;
    finite(key, hi)?;
    if lo >= hi {
        return Err(invalid(key, format!("= [{lo}, {hi}] must be [low, high] with low < high")));
    }
    Ok((lo, hi))
}

/// Parses and validates a rig file's text.
pub fn parse(text: &str) -> Result<RigConfig, RigFileError> {
    let file: RigFile = toml::from_str(text).map_err(|e| RigFileError::Toml(e.to_string()))?;
    let mut config = file.validate()?;
    config.file_sha256 = crate::build_info::sha256_hex(text.as_bytes());
    Ok(config)
}

impl RigFile {
    /// Checks every key and converts to SI; the first problem found is refused, naming its key.
    pub fn validate(&self) -> Result<RigConfig, RigFileError> {
        let name_ok = !self.name.is_empty()
            && self.name.len() <= 64
            && self.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        if !name_ok {
            return Err(invalid("name", format!("= {:?} must be 1 to 64 letters, digits, '-' or '_'", self.name)));
        }
        let muscle = MuscleId::from_name(&self.muscle.preset).ok_or_else(|| {
            invalid("muscle.preset", format!("= {:?} is not a preset (rub-125, am-02, am-04)", self.muscle.preset))
        })?;
        let preset = muscle.preset();
        let label = preset.id.name().to_uppercase();
        let identified = self.muscle.identified.unwrap_or_default();
        let identified = IdentifiedParameters {
            kd_nm_per_rad: identified.kd_nm_per_rad,
            c_nm_s_per_rad: identified.c_nm_s_per_rad,
            kc_m3: identified.kc_m3,
        };
        identified.validate().map_err(|e| {
            let key = format!("muscle.identified.{}", e.field().unwrap_or("?"));
            let text = e.to_string();
            let text = text.split_once(": ").map_or(text.as_str(), |(_, m)| m).to_string();
            invalid(key, format!("= {text}"))
        })?;
        let rate_hz = finite("rate_hz", self.rate_hz)?;
        if !(MIN_RATE_HZ..=MAX_RATE_HZ).contains(&rate_hz) {
            return Err(invalid("rate_hz", format!("= {rate_hz} is outside {MIN_RATE_HZ}..={MAX_RATE_HZ} Hz")));
        }
        let watchdog_ms = finite("watchdog_ms", self.watchdog_ms)?;
        if !(10.0..=60_000.0).contains(&watchdog_ms) {
            return Err(invalid("watchdog_ms", format!("= {watchdog_ms} is outside 10..=60000 ms")));
        }

        let preset_angle = preset.default_max_angle_deg();
        let preset_pressure = preset.default_max_pressure_psi();
        let max_angle_deg = self.envelope.max_angle_deg.unwrap_or(preset_angle);
        let max_pressure_psi = self.envelope.max_pressure_psi.unwrap_or(preset_pressure);
        for (key, value, limit, unit) in [
            ("envelope.max_angle_deg", max_angle_deg, preset_angle, "°"),
            ("envelope.max_pressure_psi", max_pressure_psi, preset_pressure, " psi"),
        ] {
            finite(key, value)?;
            if value <= 0.0 {
                return Err(invalid(key, format!("= {value} must be above 0")));
            }
            if value > limit {
                return Err(invalid(key, format!("= {value} is wider than the {label} preset's {limit}{unit}")));
            }
        }

        let p0_psi = preset.assumptions.basic_pressure_psi;
        let valve_limit_psi = preset.assumptions.max_pressure_psi;
        let mut safe = [0.0; 2];
        for (i, (key, value)) in
            [("safe.p1_psi", self.safe.p1_psi), ("safe.p2_psi", self.safe.p2_psi)].into_iter().enumerate()
        {
            let value = finite(key, value.unwrap_or(p0_psi))?;
            if !(0.0..=valve_limit_psi.min(max_pressure_psi)).contains(&value) {
                let max = valve_limit_psi.min(max_pressure_psi);
                return Err(invalid(
                    key,
                    format!("= {value} is outside 0..={max} psi (the valve and envelope limits)"),
                ));
            }
            safe[i] = psi_to_pa(value);
        }

        let e = &self.encoder;
        let counts_per_rev = finite("encoder.counts_per_rev", e.counts_per_rev)?;
        if !(1.0..=1e9).contains(&counts_per_rev) {
            return Err(invalid("encoder.counts_per_rev", format!("= {counts_per_rev} is outside 1..=1e9")));
        }
        if e.direction != 1 && e.direction != -1 {
            return Err(invalid("encoder.direction", format!("= {} must be 1 or -1", e.direction)));
        }
        let encoder = EncoderCal {
            channel: ChannelAddr { subdevice: e.subdevice, channel: e.channel },
            rad_per_count: f64::from(e.direction) * std::f64::consts::TAU / counts_per_rev,
            zero_counts: e.zero_counts,
        };

        let sensor = |key: &str, s: &SensorSection| -> Result<SensorCal, RigFileError> {
            let range_v = ordered(&format!("{key}.range_v"), s.range_v)?;
            let valid_v = ordered(&format!("{key}.valid_v"), s.valid_v)?;
            if valid_v.0 < range_v.0 || valid_v.1 > range_v.1 {
                return Err(invalid(
                    format!("{key}.valid_v"),
                    format!(
                        "= {:?} must lie inside range_v {:?}: a clipped reading cannot be told apart",
                        s.valid_v, s.range_v
                    ),
                ));
            }
            let psi_per_v = finite(&format!("{key}.psi_per_v"), s.psi_per_v)?;
            if psi_per_v == 0.0 {
                return Err(invalid(format!("{key}.psi_per_v"), "= 0 cannot measure a pressure"));
            }
            let offset_psi = finite(&format!("{key}.offset_psi"), s.offset_psi)?;
            Ok(SensorCal {
                channel: ChannelAddr { subdevice: s.subdevice, channel: s.channel },
                range_v,
                pa_per_v: psi_per_v * PA_PER_PSI,
                offset_pa: offset_psi * PA_PER_PSI,
                valid_v,
            })
        };
        let sensors = [sensor("sensors.p1", &self.sensors.p1)?, sensor("sensors.p2", &self.sensors.p2)?];

        let valve = |key: &str, v: &ValveSection| -> Result<ValveCal, RigFileError> {
            let range_v = ordered(&format!("{key}.range_v"), v.range_v)?;
            let v_per_psi = finite(&format!("{key}.v_per_psi"), v.v_per_psi)?;
            if v_per_psi <= 0.0 {
                return Err(invalid(format!("{key}.v_per_psi"), format!("= {v_per_psi} must be above 0")));
            }
            let offset_v = finite(&format!("{key}.offset_v"), v.offset_v)?;
            let max_psi = finite(&format!("{key}.max_psi"), v.max_psi.unwrap_or(valve_limit_psi))?;
            if !(0.0..=valve_limit_psi).contains(&max_psi) || max_psi == 0.0 {
                return Err(invalid(
                    format!("{key}.max_psi"),
                    format!("= {max_psi} must be above 0 and at most the {label} preset's {valve_limit_psi} psi"),
                ));
            }
            for (psi, what) in [(0.0, "0 psi"), (max_psi, "max_psi")] {
                let volts = v_per_psi * psi + offset_v;
                if volts < range_v.0 || volts > range_v.1 {
                    return Err(invalid(
                        format!("{key}.v_per_psi"),
                        format!(
                            "= {v_per_psi} with offset_v {offset_v} puts {what} at {volts} V, outside range_v {:?}",
                            v.range_v
                        ),
                    ));
                }
            }
            Ok(ValveCal {
                channel: ChannelAddr { subdevice: v.subdevice, channel: v.channel },
                range_v,
                v_per_pa: v_per_psi / PA_PER_PSI,
                offset_v,
                max_pa: psi_to_pa(max_psi),
            })
        };
        let valves = [valve("valves.p1", &self.valves.p1)?, valve("valves.p2", &self.valves.p2)?];

        if sensors[0].channel == sensors[1].channel {
            return Err(invalid(
                "sensors.p2.channel",
                format!("is {}, the same input as sensors.p1", sensors[1].channel),
            ));
        }
        if valves[0].channel == valves[1].channel {
            return Err(invalid(
                "valves.p2.channel",
                format!("is {}, the same output as valves.p1", valves[1].channel),
            ));
        }

        let safety = self.safety_lines(rate_hz, &encoder, &sensors, &valves)?;

        match &self.daq {
            DaqSection::Virtual {
                fail_reads_after_s,
                unplugged,
                sensor_zero_error_v,
                estop_open_between_s,
                relay_hold_ms,
                ..
            } => {
                if let Some(between) = estop_open_between_s {
                    let (open_s, _) = ordered("daq.estop_open_between_s", *between)?;
                    if open_s < 0.0 {
                        return Err(invalid("daq.estop_open_between_s", format!("= {between:?} must start from 0 s")));
                    }
                    if safety.estop.is_none() {
                        return Err(invalid(
                            "daq.estop_open_between_s",
                            "needs an [estop_input]: the board can only open a chain the rig has",
                        ));
                    }
                }
                let hold_ms = finite("daq.relay_hold_ms", *relay_hold_ms)?;
                if !(1.0..=1000.0).contains(&hold_ms) {
                    return Err(invalid("daq.relay_hold_ms", format!("= {hold_ms} is outside 1..=1000 ms")));
                }
                if let Some(enable) = safety.enable {
                    let half_period_ms = f64::from(enable.toggle_every_ticks) * 1000.0 / rate_hz;
                    if half_period_ms >= hold_ms {
                        return Err(invalid(
                            "daq.relay_hold_ms",
                            format!(
                                "= {hold_ms} is not longer than the charge pump's half-period ({half_period_ms} ms: \
                                 enable_output.toggle_every_ticks at rate_hz): the relay would drop between edges"
                            ),
                        ));
                    }
                }
                if let Some(bad) = sensor_zero_error_v.iter().find(|v| !(v.is_finite() && v.abs() <= 0.5)) {
                    return Err(invalid("daq.sensor_zero_error_v", format!("has {bad}; each must be within ±0.5 V")));
                }
                if let Some(t) = fail_reads_after_s
                    && !(t.is_finite() && *t >= 0.0)
                {
                    return Err(invalid("daq.fail_reads_after_s", format!("= {t} must be a time from 0 s")));
                }
                if let Some(bad) =
                    unplugged.iter().find(|u| !["encoder", "sensors.p1", "sensors.p2"].contains(&u.as_str()))
                {
                    return Err(invalid(
                        "daq.unplugged",
                        format!("names {bad:?}; only \"encoder\", \"sensors.p1\" and \"sensors.p2\" can be unplugged"),
                    ));
                }
            }
            DaqSection::Comedi { analog_reference, .. } => {
                if !["diff", "ground", "common"].contains(&analog_reference.as_str()) {
                    return Err(invalid(
                        "daq.analog_reference",
                        format!("= {analog_reference:?} must be \"diff\", \"ground\" or \"common\""),
                    ));
                }
            }
            DaqSection::ModbusTcp { .. } => {}
        }

        Ok(RigConfig {
            name: self.name.clone(),
            muscle,
            identified,
            rate_hz,
            watchdog_s: watchdog_ms / 1000.0,
            max_angle_deg,
            max_pressure_psi,
            calibration: Calibration {
                encoder,
                sensors,
                valves,
                safe: PressureCommand { p1_pa: safe[0], p2_pa: safe[1] },
            },
            safety,
            daq: self.daq.clone(),
            // `parse` has the text; a config validated from a `RigFile` value alone has none.
            file_sha256: String::new(),
        })
    }

    /// The `[estop_input]` and `[enable_output]` sections: levels and half-period checked, and
    /// neither on the other's line nor on one the encoder, the sensors or the valves use.
    fn safety_lines(
        &self,
        rate_hz: f64,
        encoder: &EncoderCal,
        sensors: &[SensorCal; 2],
        valves: &[ValveCal; 2],
    ) -> Result<SafetyLines, RigFileError> {
        let estop = match &self.estop_input {
            Some(e) => {
                let closed_level = match e.closed_level.as_str() {
                    "high" => true,
                    "low" => false,
                    other => {
                        return Err(invalid(
                            "estop_input.closed_level",
                            format!("= {other:?} must be \"high\" or \"low\""),
                        ));
                    }
                };
                Some(EstopLine { channel: ChannelAddr { subdevice: e.subdevice, channel: e.channel }, closed_level })
            }
            None => None,
        };
        let enable = match &self.enable_output {
            Some(e) => {
                if !(1..=MAX_TOGGLE_EVERY_TICKS).contains(&e.toggle_every_ticks) {
                    return Err(invalid(
                        "enable_output.toggle_every_ticks",
                        format!("= {} is outside 1..={MAX_TOGGLE_EVERY_TICKS}", e.toggle_every_ticks),
                    ));
                }
                let half_period_s = f64::from(e.toggle_every_ticks) / rate_hz;
                if half_period_s > 0.1 {
                    return Err(invalid(
                        "enable_output.toggle_every_ticks",
                        format!(
                            "= {} is {} ms between edges at {rate_hz} Hz: at most 100 ms, so a watchdog relay can \
                             tell a hung core quickly",
                            e.toggle_every_ticks,
                            half_period_s * 1e3
                        ),
                    ));
                }
                Some(EnableLine {
                    channel: ChannelAddr { subdevice: e.subdevice, channel: e.channel },
                    toggle_every_ticks: e.toggle_every_ticks,
                })
            }
            None => None,
        };
        if let (Some(estop), Some(enable)) = (estop, enable)
            && estop.channel == enable.channel
        {
            return Err(invalid(
                "enable_output.channel",
                format!("is {}, the same line as estop_input", enable.channel),
            ));
        }
        // The lines the rig's other channels use. On the E Series (the PCI-6024E, and the virtual
        // board that behaves like it) an encoder on counter N also takes DIO line 6 + N (subdevice 2)
        // as its up/down input: the encoder's channel B.
        let mut used = vec![
            ("encoder", encoder.channel),
            ("sensors.p1", sensors[0].channel),
            ("sensors.p2", sensors[1].channel),
            ("valves.p1", valves[0].channel),
            ("valves.p2", valves[1].channel),
        ];
        if matches!(self.daq, DaqSection::Virtual { .. } | DaqSection::Comedi { .. }) && encoder.channel.channel < 2 {
            let b = ChannelAddr { subdevice: 2, channel: 6 + encoder.channel.channel };
            used.push(("encoder (its channel B, the counter's up/down line)", b));
        }
        for (key, line) in [("estop_input", estop.map(|e| e.channel)), ("enable_output", enable.map(|e| e.channel))] {
            let Some(line) = line else { continue };
            if let Some((user, _)) = used.iter().find(|(_, c)| *c == line) {
                return Err(invalid(format!("{key}.channel"), format!("is {line}, which {user} uses")));
            }
        }
        Ok(SafetyLines { estop, enable })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const VIRTUAL: &str = include_str!("../../examples/rigs/virtual-rub-125.toml");
    const COMEDI: &str = include_str!("../../examples/rigs/ni-pci-6024e-rub-125.toml");

    fn with(text: &str, from: &str, to: &str) -> String {
        assert!(text.contains(from), "the example has {from:?}");
        text.replacen(from, to, 1)
    }

    fn refusal(text: &str) -> (String, String) {
        match parse(text) {
            Ok(_) => panic!("accepted"),
            Err(RigFileError::Invalid { key, message }) => (key, message),
            Err(other) => (String::new(), other.to_string()),
        }
    }

    #[test]
    fn the_examples_parse_with_the_reports_calibration() {
        for text in [VIRTUAL, COMEDI] {
            let rig = parse(text).unwrap();
            assert_eq!(rig.muscle, MuscleId::Rub125);
            let c = rig.calibration;
            // Kv = 0.1 V/psi: 30 psi is 3 V.
            assert!((c.valves[0].volts(psi_to_pa(30.0)) - 3.0).abs() < 1e-12);
            // The DP2-4: 1 V is 0 Pa, 5 V is 1 MPa.
            assert!(c.sensors[0].pressure_pa(1.0).abs() < 1.0);
            assert!((c.sensors[1].pressure_pa(5.0) - 1.0e6).abs() < 5.0);
            // 10,000 counts a revolution.
            assert!((c.encoder.theta_rad(c.encoder.zero_counts + 2500) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
            assert_eq!(c.safe, PressureCommand { p1_pa: psi_to_pa(30.0), p2_pa: psi_to_pa(30.0) });
        }
        assert_eq!(parse(COMEDI).unwrap().backend(), "comedi");
    }

    #[test]
    fn calibration_applies_direction_zero_and_clamps_commands() {
        let text = with(&with(VIRTUAL, "direction = 1", "direction = -1"), "zero_counts = 0", "zero_counts = 100");
        let e = parse(&text).unwrap().calibration.encoder;
        assert!((e.theta_rad(100)).abs() < 1e-15);
        assert!((e.theta_rad(110) + 10.0 * std::f64::consts::TAU / 10_000.0).abs() < 1e-15);
        let v = parse(VIRTUAL).unwrap().calibration.valves[0];
        assert_eq!(v.volts(-1000.0), 0.0);
        assert!((v.volts(psi_to_pa(500.0)) - 5.0).abs() < 1e-12, "clamped to max_psi = 50");
    }

    #[test]
    fn a_wider_envelope_than_the_presets_is_refused_naming_the_key() {
        let (key, message) = refusal(&with(VIRTUAL, "max_pressure_psi = 55", "max_pressure_psi = 80"));
        assert_eq!(key, "envelope.max_pressure_psi");
        assert_eq!(message, "envelope.max_pressure_psi = 80 is wider than the RUB-125 preset's 55 psi");
        let (key, _) = refusal(&with(VIRTUAL, "max_angle_deg = 21", "max_angle_deg = 90"));
        assert_eq!(key, "envelope.max_angle_deg");
    }

    #[test]
    fn every_unsafe_or_malformed_value_names_its_key() {
        for (from, to, key) in [
            ("preset = \"rub-125\"", "preset = \"rub-999\"", "muscle.preset"),
            ("rate_hz = 1000", "rate_hz = 50", "rate_hz"),
            ("watchdog_ms = 250", "watchdog_ms = 0", "watchdog_ms"),
            ("p1_psi = 30", "p1_psi = 70", "safe.p1_psi"),
            ("direction = 1", "direction = 2", "encoder.direction"),
            ("counts_per_rev = 10000", "counts_per_rev = 0", "encoder.counts_per_rev"),
            ("valid_v = [0.8, 5.0]", "valid_v = [0.8, 6.0]", "sensors.p1.valid_v"),
            ("psi_per_v = 36.259434433", "psi_per_v = 0", "sensors.p1.psi_per_v"),
            ("v_per_psi = 0.1", "v_per_psi = 0.5", "valves.p1.v_per_psi"),
            ("max_psi = 50", "max_psi = 60", "valves.p1.max_psi"),
            ("kind = \"virtual\"", "kind = \"virtual\"\nunplugged = [\"valves\"]", "daq.unplugged"),
        ] {
            let (got, message) = refusal(&with(VIRTUAL, from, to));
            assert_eq!(got, key, "{to}: {message}");
            assert!(message.starts_with(key), "{message}");
        }
        let same = with(VIRTUAL, "channel = 1 # p2 sensor", "channel = 0 # p2 sensor");
        assert_eq!(refusal(&same).0, "sensors.p2.channel");
    }

    #[test]
    fn unknown_keys_and_kinds_are_refused_by_name() {
        let (_, message) = refusal(&with(VIRTUAL, "rate_hz = 1000", "rate_hz = 1000\nrate = 5"));
        assert!(message.contains("rate"), "{message}");
        let (_, message) = refusal(&with(VIRTUAL, "kind = \"virtual\"", "kind = \"ni-daqmx\""));
        assert!(message.contains("ni-daqmx") && message.contains("kind"), "{message}");
        let (_, message) = refusal(&with(VIRTUAL, "[encoder]", "[encodr]"));
        assert!(message.contains("encodr"), "{message}");
    }

    /// Both safety lines, on DIO0 and DIO1 of the 6024E's digital subdevice, before `[daq]`.
    const SAFETY_LINES: &str =
        "[estop_input]\nsubdevice = 2\nchannel = 0\n\n[enable_output]\nsubdevice = 2\nchannel = 1\n\n[daq]";

    #[test]
    fn the_safety_lines_are_optional_and_default_to_a_high_chain_and_a_pump_every_tick() {
        assert_eq!(parse(VIRTUAL).unwrap().safety, SafetyLines::default(), "none in the virtual example");
        let rig = parse(&with(VIRTUAL, "[daq]", SAFETY_LINES)).unwrap();
        let dio = |channel| ChannelAddr { subdevice: 2, channel };
        assert_eq!(rig.safety.estop, Some(EstopLine { channel: dio(0), closed_level: true }));
        assert_eq!(rig.safety.enable, Some(EnableLine { channel: dio(1), toggle_every_ticks: 1 }));
        let low = with(
            &with(VIRTUAL, "[daq]", SAFETY_LINES),
            "channel = 0\n\n[enable",
            "channel = 0\nclosed_level = \"low\"\n\n[enable",
        );
        assert_eq!(parse(&low).unwrap().safety.estop.map(|e| e.closed_level), Some(false));
        // The comedi example wires both (HARDWARE.md).
        let comedi = parse(COMEDI).unwrap().safety;
        assert_eq!((comedi.estop.map(|e| e.channel), comedi.enable.map(|e| e.channel)), (Some(dio(0)), Some(dio(1))));
    }

    #[test]
    fn a_safety_line_on_another_channels_line_or_out_of_range_is_refused_naming_its_key() {
        let wired = with(VIRTUAL, "[daq]", SAFETY_LINES);
        for (from, to, key) in [
            ("channel = 0\n\n[enable", "channel = 0\nclosed_level = \"on\"\n\n[enable", "estop_input.closed_level"),
            (
                "channel = 1\n\n[daq]",
                "channel = 1\ntoggle_every_ticks = 0\n\n[daq]",
                "enable_output.toggle_every_ticks",
            ),
            (
                "channel = 1\n\n[daq]",
                "channel = 1\ntoggle_every_ticks = 500\n\n[daq]",
                "enable_output.toggle_every_ticks",
            ),
            // The same line twice.
            ("channel = 1\n\n[daq]", "channel = 0\n\n[daq]", "enable_output.channel"),
            // On valve 1's analog output, and on the encoder's channel B (DIO6: counter 0's up/down).
            ("subdevice = 2\nchannel = 0\n\n[enable", "subdevice = 1\nchannel = 0\n\n[enable", "estop_input.channel"),
            ("channel = 1\n\n[daq]", "channel = 6\n\n[daq]", "enable_output.channel"),
            // The virtual board's settings.
            ("kind = \"virtual\"", "kind = \"virtual\"\nrelay_hold_ms = 0.5", "daq.relay_hold_ms"),
            ("kind = \"virtual\"", "kind = \"virtual\"\nestop_open_between_s = [2.0, 1.0]", "daq.estop_open_between_s"),
        ] {
            let (got, message) = refusal(&with(&wired, from, to));
            assert_eq!(got, key, "{to}: {message}");
            assert!(message.starts_with(key), "{message}");
        }
        let (_, message) = refusal(&with(&wired, "channel = 1\n\n[daq]", "channel = 0\n\n[daq]"));
        assert_eq!(message, "enable_output.channel is subdevice 2 channel 0, the same line as estop_input");
        let (_, message) = refusal(&with(&wired, "channel = 1\n\n[daq]", "channel = 6\n\n[daq]"));
        assert!(message.contains("channel B"), "{message}");
        // A relay that holds no longer than the pump's half-period would drop between edges.
        let slow = with(&wired, "channel = 1\n\n[daq]", "channel = 1\ntoggle_every_ticks = 20\n\n[daq]");
        assert_eq!(refusal(&slow).0, "daq.relay_hold_ms");
        assert!(parse(&with(&slow, "kind = \"virtual\"", "kind = \"virtual\"\nrelay_hold_ms = 50")).is_ok());
        // The board can only open a chain the rig has.
        let unwired = with(VIRTUAL, "kind = \"virtual\"", "kind = \"virtual\"\nestop_open_between_s = [1.0, 2.0]");
        assert_eq!(refusal(&unwired).0, "daq.estop_open_between_s");
        let (_, message) = refusal(&with(&wired, "[estop_input]\nsubdevice", "[estop_input]\npin = 3\nsubdevice"));
        assert!(message.contains("pin"), "{message}");
    }
}
