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
use crate::spec::{ControllerSpec, Envelope, ExperimentSpec};
use crate::units::{pa_to_psi, rad_to_deg};

/// Version of the protocol; a hello with another version is refused.
pub const PROTOCOL_VERSION: u32 = 1;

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
}

impl ClientMessage {
    /// `Start` for a description (boxed: it is much the largest message).
    pub fn start(experiment: ExperimentSpec) -> ClientMessage {
        ClientMessage::Start { experiment: Box::new(experiment) }
    }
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
}

impl RigDescription {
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
}

/// Things that happen, in order.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum CoreEvent {
    ExperimentStarted {
        run: u64,
        total_ticks: u64,
    },
    ExperimentEnded {
        run: u64,
        reason: EndReason,
        samples: u64,
        trip: Option<Trip>,
    },
    Tripped {
        trip: Trip,
    },
    TripCleared,
    GainsChanged {
        run: u64,
    },
    /// Ticks that woke after their period had already ended, counted over a burst.
    OverrunBurst {
        count: u64,
    },
    /// Telemetry could not keep up and this many samples were lost (never expected).
    SamplesDropped {
        count: u64,
    },
}

/// What the core sends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum CoreMessage {
    Hello {
        protocol: u32,
        rig: RigDescription,
        role: Role,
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
    /// The command of that type was accepted.
    Ack {
        command: String,
    },
    /// A frame or command was refused; the connection stays open.
    Error {
        message: String,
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
            ClientMessage::Hello { protocol: PROTOCOL_VERSION, client: Some("test".into()) },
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
}
