//! The wire protocol between `rt-core serve` and its one controlling server (plus read-only
//! observers): messages and the frame codec. Pure: it turns bytes into messages and back, and does no
//! I/O itself; `serve` and `client` are the two ends that move the bytes, and both use this module, so
//! the protocol has exactly one implementation. `PROTOCOL.md` at the repository root documents it.
//!
//! A frame is a 4-byte big-endian payload length followed by that many bytes of UTF-8 JSON, one
//! message with a `"type"` tag. Frames over [`MAX_FRAME_BYTES`] are refused and skipped, so the stream
//! stays in step.

use serde::{Deserialize, Serialize};

use crate::error::SpecError;
use crate::experiment::{Sample, Trip};
use crate::muscle::MuscleId;
use crate::spec::{ControllerSpec, Envelope, ExperimentConfig, ExperimentSpec, PlantSpec};
use crate::units::{pa_to_psi, rad_to_deg};

/// Version of the protocol; a hello with another version is refused.
pub const PROTOCOL_VERSION: u32 = 2;

/// Why a realtime description may not carry a `plant` block.
pub const PLANT_ON_A_RIG: &str =
    "plant: a realtime experiment runs on the rig's own plant; vary the plant in simulate mode";

/// Largest payload accepted, bytes.
pub const MAX_FRAME_BYTES: usize = 1 << 20;

/// What a client sends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ClientMessage {
    /// Must be the first message; the reply says whether this client controls the rig or observes.
    Hello {
        protocol: u32,
        #[serde(default)]
        client: Option<String>,
        /// The core's shared secret, when it was started with `--token-file`: a hello without it
        /// (or with another) is refused with `unauthorized`.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        token: Option<String>,
    },
    /// Replaces the running experiment's gains between two ticks, bumplessly.
    SetGains { controller: ControllerSpec },
    /// Starts an experiment (the description of `rt-core simulate`) on the rig.
    Start { experiment: Box<ExperimentSpec> },
    /// Ends the running experiment; the rig goes to its safe state.
    Stop,
    /// Emergency stop: safe state on the next tick, latched as a trip until cleared.
    Estop,
    /// Clears a latched trip so experiments can start again.
    ClearTrip,
    /// Keeps the watchdog fed while an experiment runs.
    Heartbeat,
    /// The zero procedure (hardware rigs; refused while a run is going): with the link at its rest
    /// position and both muscles at `rest_pressure_psi` (default: the rig's safe outputs, which it
    /// holds at rest), record the encoder's count as θ = 0 and the sensors' offsets. Acked with what
    /// was measured (`zero`), and announced to every client as a `zeroed` event.
    Zero {
        #[serde(default)]
        rest_pressure_psi: Option<f64>,
    },
}

impl ClientMessage {
    /// `Start` for a description (boxed: it is much the largest message).
    pub fn start(experiment: ExperimentSpec) -> ClientMessage {
        ClientMessage::Start { experiment: Box::new(experiment) }
    }

    /// The `type` tag, which acks name as their `command`.
    pub fn command(&self) -> &'static str {
        match self {
            ClientMessage::Hello { .. } => "hello",
            ClientMessage::SetGains { .. } => "set_gains",
            ClientMessage::Start { .. } => "start",
            ClientMessage::Stop => "stop",
            ClientMessage::Estop => "estop",
            ClientMessage::ClearTrip => "clear_trip",
            ClientMessage::Heartbeat => "heartbeat",
            ClientMessage::Zero { .. } => "zero",
        }
    }
}

/// One frame from a client: a message and, optionally, the request id its reply (`ack` or `error`)
/// will carry back. `{"type": "stop", "id": 7}`; a frame without `id` is a request without one.
/// Deserialized by hand (take `id` out, then decode the rest as a [`ClientMessage`]), so unknown
/// fields are refused on every message: serde's `deny_unknown_fields` lets them through on
/// fieldless messages such as `stop`, and would not work at all behind `flatten`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClientRequest {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub id: Option<u64>,
    #[serde(flatten)]
    pub message: ClientMessage,
}

impl<'de> Deserialize<'de> for ClientRequest {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<ClientRequest, D::Error> {
        use serde::de::Error;
        let mut object = serde_json::Map::<String, serde_json::Value>::deserialize(deserializer)?;
        let id = match object.remove("id") {
            None | Some(serde_json::Value::Null) => None,
            Some(id) => Some(u64::deserialize(id).map_err(|e| D::Error::custom(format!("id: {e}")))?),
        };
        let extra = object.keys().find(|k| *k != "type").cloned();
        let message = ClientMessage::deserialize(serde_json::Value::Object(object)).map_err(D::Error::custom)?;
        let fieldless = matches!(
            message,
            ClientMessage::Stop | ClientMessage::Estop | ClientMessage::ClearTrip | ClientMessage::Heartbeat
        );
        if let Some(field) = extra.filter(|_| fieldless) {
            let message = format!("unknown field `{field}`: `{}` has no fields but `id`", message.command());
            return Err(D::Error::custom(message));
        }
        Ok(ClientRequest { id, message })
    }
}

/// Encodes `message` as a request frame carrying `id` (without copying the message).
pub fn encode_request(id: Option<u64>, message: &ClientMessage) -> Vec<u8> {
    #[derive(Serialize)]
    struct Borrowed<'a> {
        #[serde(skip_serializing_if = "Option::is_none")]
        id: Option<u64>,
        #[serde(flatten)]
        message: &'a ClientMessage,
    }
    encode(&Borrowed { id, message })
}

/// The `id` of a payload that did not decode as a request, when it has a readable one, so that even
/// a malformed request's error names it.
pub fn salvage_id(payload: &[u8]) -> Option<u64> {
    #[derive(Deserialize)]
    struct IdOnly {
        #[serde(default)]
        id: Option<u64>,
    }
    serde_json::from_slice::<IdOnly>(payload).ok().and_then(|x| x.id)
}

/// What an `error` reply is about, for programs; every refusal has exactly one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// The payload is not JSON or not a known message (unknown type or field, wrong type; a
    /// description that does not parse is one too).
    Malformed,
    /// The frame is longer than [`MAX_FRAME_BYTES`]; its bytes were skipped.
    Oversized,
    /// The frame stayed incomplete for 1 s and was dropped.
    Truncated,
    /// A command before `hello`, a second `hello`, or a `hello` of another protocol version.
    Protocol,
    /// An observer's command: another client controls the rig.
    ReadOnly,
    /// The loop's command queue is full (64 commands waiting); nothing was done.
    QueueFull,
    /// `start` while a run is going.
    Busy,
    /// `start` while a trip is latched: `clear_trip` first.
    Tripped,
    /// A description or gains that parse but fail validation (`field` names the culprit).
    Invalid,
    /// A description this rig cannot run as written: another muscle, another `rate_hz`, a `plant`
    /// block, or limits wider than the rig's envelope (`field` names which).
    WrongRig,
    /// `set_gains` or `stop` with no run going.
    NoRun,
    /// `set_gains` while the running experiment is open loop (free vibration, static).
    OpenLoop,
    /// `start` while the core is exiting.
    ShuttingDown,
    /// A hardware rig's board failed a read (a `zero`), or a sensor read outside its physical range.
    DaqError,
    /// A hello without the core's shared secret (`serve --token-file`), or with another one.
    Unauthorized,
}

/// Whether a connection may command the rig.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    Control,
    Observer,
}

/// The rig a core drives, as announced in its hello.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RigDescription {
    pub name: String,
    pub muscle: MuscleId,
    /// `"simulator"` or the hardware backend's name.
    pub backend: String,
    pub rate_hz: f64,
    pub watchdog_s: f64,
    /// The rig's safety envelope: experiments may narrow it (`limits`), and a start that would widen
    /// it is refused.
    pub max_angle_deg: f64,
    pub max_pressure_psi: f64,
    pub basic_pressure_psi: f64,
    /// The plant parameters the rig file gives (SI; each absent one is Table 4.1's): what the
    /// rig's plant is believed to be, for a pre-flight model, until the server has saved its own.
    /// Empty for the simulator, whose plant is the preset's. Older cores do not send it.
    #[serde(default)]
    pub identified: crate::spec::IdentifiedParameters,
    /// The core's build, `0.1.0 (commit …)` ([`crate::build_info::LONG_VERSION`]); older cores do
    /// not send it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub core_version: Option<String>,
    /// The SHA-256 of the rig file the core drives (hex), so a run says exactly which file; none
    /// for the simulator.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rig_file_sha256: Option<String>,
    /// Which hardware safety lines the rig file wires (absent when none is, and from older cores).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub safety_lines: Option<SafetyLinesWired>,
}

/// A hardware rig's safety lines, as its hello announces them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct SafetyLinesWired {
    /// The E-STOP chain on a digital input (`[estop_input]`): the state reports `estop_input`.
    #[serde(default)]
    pub estop_input: bool,
    /// The valves' power enable, a charge pump on a digital output (`[enable_output]`): the state
    /// reports `valve_power`.
    #[serde(default)]
    pub enable_output: bool,
}

/// Why [`RigDescription::check_start`] refused a description; the same refusal an `error` reply
/// carries.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{message}")]
pub struct StartRefusal {
    /// [`ErrorCode::WrongRig`] or [`ErrorCode::Invalid`].
    pub code: ErrorCode,
    /// The offending field's dotted path, when known (`muscle`, `limits.max_angle_deg`).
    pub field: Option<String>,
    /// What is wrong, for people; it starts with the field.
    pub message: String,
}

impl RigDescription {
    /// `written` as it runs on this rig: the rig's muscle and rate where the description names
    /// none (one that names them is held to the rig's by [`RigDescription::check_start`]).
    pub fn complete(&self, written: &mut crate::spec::WrittenSpec) {
        written.0.entry("muscle").or_insert_with(|| serde_json::json!(self.muscle));
        written.0.entry("rate_hz").or_insert_with(|| serde_json::json!(self.rate_hz));
    }

    /// The start rules, in one place: whether this rig may run `spec`, and if so its resolved
    /// configuration (at the rig's rate when the description names none). Refused with
    /// [`ErrorCode::WrongRig`] for another muscle, a `plant` block, another `rate_hz` or limits wider
    /// than the rig's envelope, and [`ErrorCode::Invalid`] for a description that fails validation.
    /// Whether the rig is free (not running, not tripped) is the core's state, not a rule of the
    /// description; the core checks it when the start reaches its loop.
    pub fn check_start(&self, spec: &ExperimentSpec) -> Result<ExperimentConfig, StartRefusal> {
        let wrong_rig = |field: &str, message: String| StartRefusal {
            code: ErrorCode::WrongRig,
            field: Some(field.to_string()),
            message: format!("{field}: {message}"),
        };
        if spec.muscle != self.muscle {
            return Err(wrong_rig(
                "muscle",
                format!("rig {} has {} muscles, not {}", self.name, self.muscle, spec.muscle),
            ));
        }
        if spec.plant != PlantSpec::default() {
            return Err(StartRefusal {
                code: ErrorCode::WrongRig,
                field: Some("plant".into()),
                message: PLANT_ON_A_RIG.into(),
            });
        }
        if let Some(rate) = spec.rate_hz
            && rate != self.rate_hz
        {
            return Err(wrong_rig("rate_hz", format!("rig {} runs at {} Hz, not {rate}", self.name, self.rate_hz)));
        }
        let mut at_rig_rate = spec.clone();
        at_rig_rate.rate_hz = Some(self.rate_hz);
        let config = at_rig_rate.resolve().map_err(|e| StartRefusal {
            code: ErrorCode::Invalid,
            field: e.field().map(str::to_string),
            message: e.to_string(),
        })?;
        self.check_envelope(&config.envelope).map_err(|e| StartRefusal {
            code: ErrorCode::WrongRig,
            field: e.field().map(str::to_string),
            message: e.to_string(),
        })?;
        Ok(config)
    }

    /// Refuses an envelope wider than the rig's: a description may narrow it, never widen it.
    pub fn check_envelope(&self, envelope: &Envelope) -> Result<(), SpecError> {
        let angle_deg = rad_to_deg(envelope.max_angle_rad);
        if angle_deg > self.max_angle_deg + 1e-9 {
            let message = format!("{angle_deg}° is wider than rig {}'s {}°", self.name, self.max_angle_deg);
            return Err(SpecError::invalid("limits.max_angle_deg", message));
        }
        let pressure_psi = pa_to_psi(envelope.max_pressure_pa);
        if pressure_psi > self.max_pressure_psi + 1e-9 {
            let message = format!("{pressure_psi} psi is above rig {}'s {} psi", self.name, self.max_pressure_psi);
            return Err(SpecError::invalid("limits.max_pressure_psi", message));
        }
        Ok(())
    }
}

/// Loop timing over the last reporting interval; wake-up latency is |actual − intended wake-up|.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LoopStats {
    pub ticks: u64,
    pub overruns: u64,
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
    /// Measured period between wake-ups.
    pub period_p50_us: f64,
    pub period_p99_us: f64,
    pub period_p999_us: f64,
    pub period_max_us: f64,
}

/// What the core is doing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CoreState {
    /// The run id of the experiment in progress, if any.
    pub running: Option<u64>,
    /// The latched trip, if any.
    pub trip: Option<Trip>,
    /// The latest sensor reading in the report's units.
    pub theta_deg: f64,
    pub p1_psi: f64,
    pub p2_psi: f64,
    /// The hardware E-STOP chain, `closed` or `open`; absent when the rig has none (and from older
    /// cores).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estop_input: Option<crate::rig::ChainState>,
    /// Whether the core drives the valves' power enable (`enabled`: the charge pump runs, armed) or
    /// holds it low (`off`); absent when the rig has no enable line (and from older cores).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub valve_power: Option<ValvePower>,
}

/// The valves' power as the core drives it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum ValvePower {
    /// The charge pump runs: the watchdog relay holds the valves' power on.
    Enabled,
    /// The enable line is held low: the relay drops the valves' power.
    Off,
}

/// Why an experiment ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EndReason {
    Completed,
    Stopped,
    Estop,
    Watchdog,
    Tripped,
    /// The core is exiting (signal, its server gone, a fault): the rig was made safe first.
    Shutdown,
}

/// Things that happen, in order.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum CoreEvent {
    /// A zero procedure was recorded (what it measured and now uses).
    Zeroed {
        zero: crate::rig::ZeroResult,
    },
    ExperimentStarted {
        run: u64,
        total_ticks: u64,
    },
    /// `overruns` and `worst_lateness_us` (the worst wake-up lateness) are over the run's ticks.
    ExperimentEnded {
        run: u64,
        reason: EndReason,
        samples: u64,
        trip: Option<Trip>,
        overruns: u64,
        worst_lateness_us: f64,
    },
    Tripped {
        trip: Trip,
    },
    TripCleared,
    GainsChanged {
        run: u64,
    },
    /// Ticks that finished after their period had ended: `count` since the last such event (at most
    /// one a second), and the worst wake-up lateness among them.
    OverrunBurst {
        count: u64,
        worst_lateness_us: f64,
    },
    /// Telemetry could not keep up and this many samples were lost (never expected).
    SamplesDropped {
        count: u64,
    },
    /// The hardware E-STOP chain changed (and its first reading): `open` true when a button is
    /// pressed or the input failed a read.
    EstopInput {
        open: bool,
    },
    /// The core started (`enabled`) or stopped driving the valves' power enable (and its first
    /// state).
    ValvePower {
        enabled: bool,
    },
}

/// What the core sends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum CoreMessage {
    /// The answer to a `hello`, with its request id.
    Hello {
        protocol: u32,
        rig: RigDescription,
        role: Role,
        #[serde(default)]
        id: Option<u64>,
    },
    /// Consecutive samples of run `run`, starting at sequence number `first_seq`.
    Samples {
        run: u64,
        first_seq: u64,
        samples: Vec<Sample>,
    },
    Event {
        event: CoreEvent,
    },
    Stats {
        stats: LoopStats,
        state: CoreState,
    },
    /// The rig's sensors while no experiment runs, 20 times a second: core time (`t_s`, seconds
    /// since it started), angle and pressures (SI). The rig holds its safe command meanwhile.
    Reading {
        t_s: f64,
        theta_rad: f64,
        p1_pa: f64,
        p2_pa: f64,
    },
    /// The command of that type (request `id`) was accepted; for `start`, `run` is the run it
    /// started; for `zero`, `zero` is what was measured.
    Ack {
        command: String,
        #[serde(default)]
        id: Option<u64>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        run: Option<u64>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        zero: Option<crate::rig::ZeroResult>,
    },
    /// A frame or command (request `id`, when it had a readable one) was refused; the connection
    /// stays open.
    Error {
        code: ErrorCode,
        message: String,
        /// The offending field of a description or gains, when known.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        field: Option<String>,
        #[serde(default)]
        id: Option<u64>,
    },
}

/// Encodes one message as a frame.
pub fn encode<M: Serialize>(message: &M) -> Vec<u8> {
    let mut frame = vec![0u8; 4];
    serde_json::to_writer(&mut frame, message).expect("protocol messages always serialize");
    let len = (frame.len() - 4) as u32;
    frame[..4].copy_from_slice(&len.to_be_bytes());
    frame
}

/// A frame that could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("frame of {len} bytes exceeds the {MAX_FRAME_BYTES}-byte limit; skipped")]
    Oversized { len: usize },
    #[error("malformed frame: {0}")]
    Malformed(String),
}

impl FrameError {
    pub fn code(&self) -> ErrorCode {
        match self {
            FrameError::Oversized { .. } => ErrorCode::Oversized,
            FrameError::Malformed(_) => ErrorCode::Malformed,
        }
    }
}

/// Splits a byte stream into frames, whatever sizes the bytes arrive in.
#[derive(Debug, Default)]
pub struct FrameDecoder {
    buffer: Vec<u8>,
    /// Bytes of an oversized frame still to discard.
    skipping: usize,
}

impl FrameDecoder {
    pub fn new() -> FrameDecoder {
        FrameDecoder::default()
    }

    /// Adds bytes read from the stream.
    pub fn push(&mut self, mut bytes: &[u8]) {
        if self.skipping > 0 {
            let skip = self.skipping.min(bytes.len());
            self.skipping -= skip;
            bytes = &bytes[skip..];
        }
        self.buffer.extend_from_slice(bytes);
    }

    /// Bytes received and held back as part of an incomplete frame.
    pub fn pending(&self) -> usize {
        self.buffer.len()
    }

    /// Bytes of a refused (oversized) frame still to arrive and be discarded.
    pub fn skipping(&self) -> usize {
        self.skipping
    }

    /// Whether a frame has begun but not ended (a frame that stays so is truncated).
    pub fn mid_frame(&self) -> bool {
        !self.buffer.is_empty() || self.skipping > 0
    }

    /// Drops an incomplete frame, after the connection judged it truncated.
    pub fn reset(&mut self) {
        self.buffer.clear();
        self.skipping = 0;
    }

    /// The next complete frame's payload, an error for a refused frame, or None if more bytes are
    /// needed.
    pub fn next_frame(&mut self) -> Option<Result<Vec<u8>, FrameError>> {
        if self.buffer.len() < 4 {
            return None;
        }
        let len = u32::from_be_bytes([self.buffer[0], self.buffer[1], self.buffer[2], self.buffer[3]]) as usize;
        if len > MAX_FRAME_BYTES {
            let available = self.buffer.len() - 4;
            let dropped = available.min(len);
            self.skipping = len - dropped;
            self.buffer.drain(..4 + dropped);
            return Some(Err(FrameError::Oversized { len }));
        }
        if self.buffer.len() < 4 + len {
            return None;
        }
        let payload = self.buffer[4..4 + len].to_vec();
        self.buffer.drain(..4 + len);
        Some(Ok(payload))
    }

    /// The next complete frame decoded as a message of type `M`.
    pub fn next_message<M: for<'de> Deserialize<'de>>(&mut self) -> Option<Result<M, FrameError>> {
        self.next_frame().map(|frame| {
            frame.and_then(|payload| serde_json::from_slice(&payload).map_err(|e| FrameError::Malformed(e.to_string())))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_whatever_the_chunking() {
        let messages = vec![
            ClientMessage::Hello { protocol: PROTOCOL_VERSION, client: Some("test".into()), token: None },
            ClientMessage::Heartbeat,
            ClientMessage::Estop,
        ];
        let bytes: Vec<u8> = messages.iter().flat_map(encode).collect();
        for chunk in [1, 3, 7, bytes.len()] {
            let mut decoder = FrameDecoder::new();
            let mut got = Vec::new();
            for piece in bytes.chunks(chunk) {
                decoder.push(piece);
                while let Some(m) = decoder.next_message::<ClientMessage>() {
                    got.push(m.unwrap());
                }
            }
            assert_eq!(got, messages, "chunk {chunk}");
            assert_eq!(decoder.pending(), 0);
        }
    }

    #[test]
    fn oversized_frames_are_skipped_and_the_stream_stays_in_step() {
        let mut decoder = FrameDecoder::new();
        let len = (MAX_FRAME_BYTES + 10) as u32;
        decoder.push(&len.to_be_bytes());
        decoder.push(&vec![b'x'; 1000]);
        assert_eq!(decoder.next_frame(), Some(Err(FrameError::Oversized { len: len as usize })));
        // Found by the fuzzer: bytes still owed are not bytes held.
        assert_eq!(decoder.pending(), 0);
        assert_eq!(decoder.skipping(), MAX_FRAME_BYTES + 10 - 1000);
        assert!(decoder.mid_frame());
        decoder.push(&vec![b'x'; MAX_FRAME_BYTES + 10 - 1000]);
        decoder.push(&encode(&ClientMessage::Heartbeat));
        assert_eq!(decoder.next_message::<ClientMessage>(), Some(Ok(ClientMessage::Heartbeat)));
    }

    #[test]
    fn malformed_payloads_are_errors_not_panics() {
        let mut decoder = FrameDecoder::new();
        for payload in [&b"not json"[..], b"{\"type\": \"launch_missiles\"}", b"\xff\xfe"] {
            decoder.push(&(payload.len() as u32).to_be_bytes());
            decoder.push(payload);
            assert!(matches!(decoder.next_message::<ClientMessage>(), Some(Err(FrameError::Malformed(_)))));
        }
    }

    fn request(json: serde_json::Value) -> Result<ClientRequest, String> {
        let payload = serde_json::to_vec(&json).unwrap();
        let mut decoder = FrameDecoder::new();
        decoder.push(&(payload.len() as u32).to_be_bytes());
        decoder.push(&payload);
        decoder.next_message::<ClientRequest>().expect("a whole frame").map_err(|e| e.to_string())
    }

    fn step_json() -> serde_json::Value {
        serde_json::json!({"muscle": "rub-125", "controller": {"kind": "pi"},
            "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1})
    }

    #[test]
    fn requests_carry_an_optional_id_and_unknown_fields_are_still_refused() {
        let start = request(serde_json::json!({"type": "start", "id": 7, "experiment": step_json()})).unwrap();
        assert_eq!(start.id, Some(7));
        assert!(matches!(&start.message, ClientMessage::Start { experiment } if experiment.duration_s == Some(1.0)));
        let stop = request(serde_json::json!({"type": "stop"})).unwrap();
        assert_eq!(stop, ClientRequest { id: None, message: ClientMessage::Stop });
        let hello = request(serde_json::json!({"type": "hello", "protocol": 2, "id": 1})).unwrap();
        assert_eq!(
            hello,
            ClientRequest { id: Some(1), message: ClientMessage::Hello { protocol: 2, client: None, token: None } }
        );
        for kind in ["heartbeat", "estop", "clear_trip"] {
            assert_eq!(request(serde_json::json!({"type": kind, "id": 9})).unwrap().id, Some(9), "{kind}");
        }
        let gains = serde_json::json!({"type": "set_gains", "id": 8, "controller": {"kind": "pi", "kp": 70}});
        assert!(matches!(
            request(gains).unwrap(),
            ClientRequest { id: Some(8), message: ClientMessage::SetGains { .. } }
        ));

        let mut colourful = step_json();
        colourful["colour"] = serde_json::json!(1);
        for (json, needle) in [
            (serde_json::json!({"type": "stop", "id": 3, "bogus": 1}), "bogus"),
            (serde_json::json!({"type": "set_gains", "controller": {"kind": "pi"}, "gain": 1}), "gain"),
            (serde_json::json!({"type": "start", "id": 7, "experiment": colourful}), "colour"),
            (serde_json::json!({"type": "stop", "id": -1}), "id"),
            (serde_json::json!({"type": "stop", "id": "seven"}), "id"),
            (serde_json::json!({"type": "launch", "id": 1}), "launch"),
            (serde_json::json!({"id": 1}), "type"),
        ] {
            let err = request(json.clone()).expect_err(&json.to_string());
            assert!(err.contains(needle), "{json}: {err}");
        }
    }

    #[test]
    fn a_request_encoded_with_an_id_decodes_to_the_same_request() {
        for (id, message) in [
            (Some(7), ClientMessage::start(serde_json::from_value(step_json()).unwrap())),
            (None, ClientMessage::Estop),
            (Some(u64::MAX), ClientMessage::Heartbeat),
        ] {
            let mut decoder = FrameDecoder::new();
            decoder.push(&encode_request(id, &message));
            let got = decoder.next_message::<ClientRequest>().unwrap().unwrap();
            assert_eq!(got, ClientRequest { id, message: message.clone() });
            assert_eq!(encode(&got), encode_request(id, &message), "one encoding");
        }
        // A v1-style message is a request without an id.
        let mut decoder = FrameDecoder::new();
        decoder.push(&encode(&ClientMessage::Stop));
        assert_eq!(
            decoder.next_message::<ClientRequest>(),
            Some(Ok(ClientRequest { id: None, message: ClientMessage::Stop }))
        );
    }

    #[test]
    fn zero_requests_parse_with_or_without_a_rest_pressure() {
        let parse = |json: serde_json::Value| serde_json::from_value::<ClientRequest>(json).unwrap();
        assert_eq!(
            parse(serde_json::json!({"type": "zero", "id": 3})),
            ClientRequest { id: Some(3), message: ClientMessage::Zero { rest_pressure_psi: None } }
        );
        assert_eq!(
            parse(serde_json::json!({"type": "zero", "rest_pressure_psi": 0})).message,
            ClientMessage::Zero { rest_pressure_psi: Some(0.0) }
        );
        assert!(serde_json::from_value::<ClientRequest>(serde_json::json!({"type": "zero", "psi": 1})).is_err());
    }

    #[test]
    fn replies_name_their_request_and_errors_carry_a_snake_case_code() {
        let ack = CoreMessage::Ack { command: "start".into(), id: Some(7), run: Some(3), zero: None };
        assert_eq!(
            serde_json::to_value(&ack).unwrap(),
            serde_json::json!({"type": "ack", "command": "start", "id": 7, "run": 3})
        );
        let ack = CoreMessage::Ack { command: "stop".into(), id: None, run: None, zero: None };
        assert_eq!(
            serde_json::to_value(&ack).unwrap(),
            serde_json::json!({"type": "ack", "command": "stop", "id": null})
        );
        let error = CoreMessage::Error {
            code: ErrorCode::WrongRig,
            message: "muscle: no".into(),
            field: Some("muscle".into()),
            id: Some(4),
        };
        let json = serde_json::json!({"type": "error", "code": "wrong_rig", "message": "muscle: no", "field": "muscle", "id": 4});
        assert_eq!(serde_json::to_value(&error).unwrap(), json);
        assert_eq!(serde_json::from_value::<CoreMessage>(json).unwrap(), error);
        for (code, name) in [
            (ErrorCode::ReadOnly, "read_only"),
            (ErrorCode::QueueFull, "queue_full"),
            (ErrorCode::NoRun, "no_run"),
            (ErrorCode::OpenLoop, "open_loop"),
            (ErrorCode::DaqError, "daq_error"),
            (ErrorCode::Unauthorized, "unauthorized"),
        ] {
            assert_eq!(serde_json::to_value(code).unwrap(), serde_json::json!(name));
        }
    }

    #[test]
    fn a_malformed_requests_id_is_salvaged_when_readable() {
        assert_eq!(salvage_id(br#"{"type": "start", "id": 12, "experiment": {"colour": 1}}"#), Some(12));
        assert_eq!(salvage_id(br#"{"type": "stop"}"#), None);
        assert_eq!(salvage_id(br#"{"id": "twelve"}"#), None);
        assert_eq!(salvage_id(b"not json"), None);
    }

    fn rig() -> RigDescription {
        crate::serve::describe_sim("sim", MuscleId::Rub125, 2000.0, 0.25)
    }

    fn refusal(edit: impl FnOnce(&mut serde_json::Value)) -> StartRefusal {
        let mut json = step_json();
        edit(&mut json);
        rig().check_start(&serde_json::from_value(json).unwrap()).unwrap_err()
    }

    #[test]
    fn the_start_rules_refuse_each_wrong_description_with_its_code_and_field() {
        let config = rig().check_start(&serde_json::from_value(step_json()).unwrap()).unwrap();
        assert_eq!(config.rate_hz, 2000.0, "the rig's rate when the description names none");
        assert_eq!(config.total_ticks, 2000);

        let r = refusal(|j| j["muscle"] = "am-04".into());
        assert_eq!((r.code, r.field.as_deref()), (ErrorCode::WrongRig, Some("muscle")), "{r}");
        let r = refusal(|j| j["plant"] = serde_json::json!({"noise": true}));
        assert_eq!(
            (r.code, r.field.as_deref(), r.message.as_str()),
            (ErrorCode::WrongRig, Some("plant"), PLANT_ON_A_RIG)
        );
        let r = refusal(|j| j["rate_hz"] = 1000.into());
        assert_eq!((r.code, r.field.as_deref()), (ErrorCode::WrongRig, Some("rate_hz")), "{r}");
        let r = refusal(|j| j["limits"] = serde_json::json!({"max_angle_deg": rig().max_angle_deg + 1.0}));
        assert_eq!((r.code, r.field.as_deref()), (ErrorCode::WrongRig, Some("limits.max_angle_deg")), "{r}");
        let r = refusal(|j| j["reference"]["amplitude_deg"] = 45.into());
        assert_eq!((r.code, r.field.as_deref()), (ErrorCode::Invalid, Some("reference.amplitude_deg")), "{r}");
        assert!(r.message.starts_with("reference.amplitude_deg: "), "{r}");
        // Narrower limits are the description's to choose.
        let mut narrow = step_json();
        narrow["limits"] = serde_json::json!({"max_angle_deg": 10});
        assert!(rig().check_start(&serde_json::from_value(narrow).unwrap()).is_ok());
    }

    /// A realtime description may leave out the rig's muscle and rate; one that names another
    /// muscle keeps it, and the start rules refuse it.
    #[test]
    fn a_written_description_is_completed_with_the_rigs_muscle_and_rate_only_where_it_names_none() {
        let written = |json: serde_json::Value| crate::spec::WrittenSpec::try_from(json).unwrap();
        let mut bare = step_json();
        bare.as_object_mut().unwrap().remove("muscle");
        let mut bare = written(bare);
        rig().complete(&mut bare);
        let spec = bare.parse().unwrap();
        assert_eq!((spec.muscle, spec.rate_hz), (MuscleId::Rub125, Some(2000.0)));
        rig().check_start(&spec).expect("a description for this rig");

        let mut other =
            written(serde_json::json!({"muscle": "am-04", "reference": {"kind": "step", "amplitude_deg": 5}}));
        rig().complete(&mut other);
        let spec = other.parse().unwrap();
        assert_eq!(spec.muscle, MuscleId::Am04, "the description's own muscle is kept");
        assert_eq!(rig().check_start(&spec).unwrap_err().code, ErrorCode::WrongRig);

        let unknown = written(serde_json::json!({"muscle": "rub-125", "reference": {"kind": "step"}, "kp": 3}));
        assert!(unknown.parse().unwrap_err().to_string().contains("unknown field `kp`"));
        assert!(crate::spec::WrittenSpec::try_from(serde_json::json!([1])).is_err(), "not an object");
    }

    /// The safety lines' state and events: snake_case, absent when not wired, and a state or hello
    /// without them (an older core's, the simulator's) still parses.
    #[test]
    fn the_safety_lines_are_optional_on_the_wire() {
        use crate::rig::ChainState;
        let mut state = CoreState {
            running: None,
            trip: None,
            theta_deg: 0.0,
            p1_psi: 30.0,
            p2_psi: 30.0,
            estop_input: None,
            valve_power: None,
        };
        let bare = serde_json::to_value(state).unwrap();
        assert!(bare.get("estop_input").is_none() && bare.get("valve_power").is_none(), "{bare}");
        assert_eq!(serde_json::from_value::<CoreState>(bare).unwrap(), state);
        state.estop_input = Some(ChainState::Open);
        state.valve_power = Some(ValvePower::Off);
        let wired = serde_json::to_value(state).unwrap();
        assert_eq!(
            (&wired["estop_input"], &wired["valve_power"]),
            (&serde_json::json!("open"), &serde_json::json!("off"))
        );
        assert_eq!(serde_json::from_value::<CoreState>(wired).unwrap(), state);
        for (event, json) in [
            (CoreEvent::EstopInput { open: true }, serde_json::json!({"kind": "estop_input", "open": true})),
            (CoreEvent::ValvePower { enabled: false }, serde_json::json!({"kind": "valve_power", "enabled": false})),
        ] {
            assert_eq!(serde_json::to_value(event).unwrap(), json);
            assert_eq!(serde_json::from_value::<CoreEvent>(json).unwrap(), event);
        }
        let mut hello = serde_json::to_value(rig()).unwrap();
        assert!(hello.get("safety_lines").is_none(), "the simulator has none: {hello}");
        hello["safety_lines"] = serde_json::json!({"estop_input": true});
        let described = serde_json::from_value::<RigDescription>(hello).unwrap();
        assert_eq!(described.safety_lines, Some(SafetyLinesWired { estop_input: true, enable_output: false }));
    }
}
