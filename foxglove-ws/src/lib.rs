//! The Foxglove WebSocket protocol's messages, as far as Muscle Lab's server speaks it: JSON text
//! messages tagged by `op`, and the little-endian binary ones (opcode byte first). Pure: no sockets
//! here, and nothing of the server's (its `foxglove` module holds a session's state).
//!
//! `foxglove.websocket.v1` (Lichtblick, PlotJuggler's bridge, npm `@foxglove/ws-protocol`) and
//! `foxglove.sdk.v1` (the current Foxglove app and SDKs) share these messages; the SDK's adds
//! playback control (client opcode 3, server opcode 5), which only `foxglove.sdk.v1` clients get.

use serde::{Deserialize, Serialize};
use serde_json::Value;

/// The subprotocols accepted, most preferred first.
pub const SUBPROTOCOLS: [&str; 2] = [SDK_V1, WEBSOCKET_V1];
pub const SDK_V1: &str = "foxglove.sdk.v1";
pub const WEBSOCKET_V1: &str = "foxglove.websocket.v1";

/// Status levels of a `status` message.
pub const INFO: u8 = 0;
pub const WARNING: u8 = 1;
pub const ERROR: u8 = 2;

/// Server binary opcodes.
const MESSAGE_DATA: u8 = 1;
const SERVICE_CALL_RESPONSE: u8 = 3;
const PLAYBACK_STATE: u8 = 5;
/// Client binary opcodes.
const SERVICE_CALL_REQUEST: u8 = 2;
const PLAYBACK_CONTROL_REQUEST: u8 = 3;

/// The subprotocol to answer with, from the client's `Sec-WebSocket-Protocol` offers.
pub fn choose_subprotocol<'a>(offered: impl IntoIterator<Item = &'a str>) -> Option<&'static str> {
    let offered: Vec<&str> = offered.into_iter().flat_map(|h| h.split(',')).map(str::trim).collect();
    SUBPROTOCOLS.into_iter().find(|ours| offered.contains(ours))
}

/// A channel as `advertise` lists it.
#[derive(Debug, Clone, Serialize)]
#[serde(rename_all = "camelCase")]
pub struct Channel {
    pub id: u32,
    pub topic: String,
    pub encoding: &'static str,
    pub schema_name: &'static str,
    pub schema: String,
    pub schema_encoding: &'static str,
}

/// A service as `advertiseServices` lists it: JSON in, JSON out.
#[derive(Debug, Clone, Serialize)]
pub struct Service {
    pub id: u32,
    pub name: String,
    #[serde(rename = "type")]
    pub kind: &'static str,
    pub request: ServiceSchema,
    pub response: ServiceSchema,
}

#[derive(Debug, Clone, Serialize)]
#[serde(rename_all = "camelCase")]
pub struct ServiceSchema {
    pub encoding: &'static str,
    pub schema_name: &'static str,
    pub schema_encoding: &'static str,
    pub schema: String,
}

/// A parameter: a name and a JSON value.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Parameter {
    pub name: String,
    #[serde(default)]
    pub value: Value,
}

/// What a client sends as text.
#[derive(Debug, Deserialize)]
#[serde(tag = "op", rename_all = "camelCase")]
pub enum ClientOp {
    Subscribe {
        subscriptions: Vec<Subscription>,
    },
    Unsubscribe {
        #[serde(rename = "subscriptionIds")]
        subscription_ids: Vec<u32>,
    },
    GetParameters {
        #[serde(rename = "parameterNames")]
        parameter_names: Vec<String>,
        id: Option<String>,
    },
    SetParameters {
        parameters: Vec<Parameter>,
        id: Option<String>,
    },
    SubscribeParameterUpdates {
        #[serde(rename = "parameterNames")]
        parameter_names: Vec<String>,
    },
    UnsubscribeParameterUpdates {
        #[serde(rename = "parameterNames")]
        parameter_names: Vec<String>,
    },
    /// Anything else a client may send (client publishing, connection graph, assets): refused.
    #[serde(other)]
    Unsupported,
}

#[derive(Debug, Deserialize)]
#[serde(rename_all = "camelCase")]
pub struct Subscription {
    pub id: u32,
    pub channel_id: u32,
}

/// What a client sends as binary.
#[derive(Debug, PartialEq)]
pub enum ClientBinary {
    ServiceCall { service_id: u32, call_id: u32, encoding: String, payload: Vec<u8> },
    Playback(PlaybackRequest),
}

/// Playback control (`foxglove.sdk.v1`): play or pause at a speed, perhaps seeking (log time, ns).
#[derive(Debug, Clone, PartialEq)]
pub struct PlaybackRequest {
    pub play: bool,
    pub speed: f32,
    pub seek_ns: Option<u64>,
    pub request_id: String,
}

/// A binary message that is not one of the two the server takes.
#[derive(Debug, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct BadBinary(pub String);

struct Reader<'a>(&'a [u8]);

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], BadBinary> {
        if self.0.len() < n {
            return Err(BadBinary(format!("the message ends {} bytes early", n - self.0.len())));
        }
        let (head, rest) = self.0.split_at(n);
        self.0 = rest;
        Ok(head)
    }
    fn u8(&mut self) -> Result<u8, BadBinary> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> Result<u32, BadBinary> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }
    fn u64(&mut self) -> Result<u64, BadBinary> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().expect("8 bytes")))
    }
    fn f32(&mut self) -> Result<f32, BadBinary> {
        Ok(f32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }
    fn string(&mut self, len: u32) -> Result<String, BadBinary> {
        let bytes = self.take(len as usize)?;
        String::from_utf8(bytes.to_vec()).map_err(|_| BadBinary("a string that is not UTF-8".into()))
    }
}

impl ClientBinary {
    pub fn parse(data: &[u8]) -> Result<ClientBinary, BadBinary> {
        let mut r = Reader(data);
        match r.u8()? {
            SERVICE_CALL_REQUEST => {
                let (service_id, call_id, encoding_len) = (r.u32()?, r.u32()?, r.u32()?);
                let encoding = r.string(encoding_len)?;
                Ok(ClientBinary::ServiceCall { service_id, call_id, encoding, payload: r.0.to_vec() })
            }
            PLAYBACK_CONTROL_REQUEST => {
                let command = r.u8()?;
                if command > 1 {
                    return Err(BadBinary(format!("playback command {command} (0 play, 1 pause)")));
                }
                let speed = r.f32()?;
                let had_seek = r.u8()? != 0;
                let seek = r.u64()?;
                let len = r.u32()?;
                let request_id = r.string(len)?;
                Ok(ClientBinary::Playback(PlaybackRequest {
                    play: command == 0,
                    speed,
                    seek_ns: had_seek.then_some(seek),
                    request_id,
                }))
            }
            1 => Err(BadBinary("client publishing is not offered (no clientPublish capability)".into())),
            other => Err(BadBinary(format!("unknown binary opcode {other}"))),
        }
    }
}

/// A message on a subscription: opcode 1, subscription id, log time (ns since the Unix epoch), payload.
pub fn message_data(subscription: u32, log_time_ns: u64, payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(13 + payload.len());
    out.push(MESSAGE_DATA);
    out.extend_from_slice(&subscription.to_le_bytes());
    out.extend_from_slice(&log_time_ns.to_le_bytes());
    out.extend_from_slice(payload);
    out
}

/// A service's answer: opcode 3, service id, call id, encoding, payload.
pub fn service_call_response(service_id: u32, call_id: u32, payload: &[u8]) -> Vec<u8> {
    let encoding = b"json";
    let mut out = Vec::with_capacity(17 + payload.len());
    out.push(SERVICE_CALL_RESPONSE);
    out.extend_from_slice(&service_id.to_le_bytes());
    out.extend_from_slice(&call_id.to_le_bytes());
    out.extend_from_slice(&(encoding.len() as u32).to_le_bytes());
    out.extend_from_slice(encoding);
    out.extend_from_slice(payload);
    out
}

/// Playback status codes of a playback state message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlaybackStatus {
    Playing = 0,
    Paused = 1,
    Ended = 3,
}

/// Where playback is (`foxglove.sdk.v1`): opcode 5, status, time (ns), speed, whether it seeked,
/// and the request it answers (empty when none).
pub fn playback_state(status: PlaybackStatus, time_ns: u64, speed: f32, did_seek: bool, request_id: &str) -> Vec<u8> {
    let mut out = Vec::with_capacity(19 + request_id.len());
    out.push(PLAYBACK_STATE);
    out.push(status as u8);
    out.extend_from_slice(&time_ns.to_le_bytes());
    out.extend_from_slice(&speed.to_le_bytes());
    out.push(u8::from(did_seek));
    out.extend_from_slice(&(request_id.len() as u32).to_le_bytes());
    out.extend_from_slice(request_id.as_bytes());
    out
}

/// A time as `serverInfo`'s `dataStartTime` and `dataEndTime` give it.
pub fn timestamp(ns: u64) -> Value {
    serde_json::json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000})
}

/// A `status` message.
pub fn status(level: u8, message: &str) -> String {
    serde_json::json!({"op": "status", "level": level, "message": message}).to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sdk_subprotocol_is_preferred_and_an_unknown_offer_is_refused() {
        assert_eq!(choose_subprotocol(["foxglove.websocket.v1, foxglove.sdk.v1"]), Some(SDK_V1));
        assert_eq!(choose_subprotocol(["x", "foxglove.websocket.v1"]), Some(WEBSOCKET_V1));
        assert_eq!(choose_subprotocol(["foxglove.sdk.v1.1"]), None, "no prefix matches");
        assert_eq!(choose_subprotocol([]), None);
    }

    #[test]
    fn a_service_call_and_a_playback_request_parse_and_short_ones_are_refused() {
        let mut call = vec![2];
        for n in [7u32, 9, 4] {
            call.extend_from_slice(&n.to_le_bytes());
        }
        call.extend_from_slice(b"json{}");
        assert_eq!(
            ClientBinary::parse(&call),
            Ok(ClientBinary::ServiceCall {
                service_id: 7,
                call_id: 9,
                encoding: "json".into(),
                payload: b"{}".to_vec()
            })
        );
        assert!(ClientBinary::parse(&call[..10]).is_err());
        let mut play = vec![3, 1];
        play.extend_from_slice(&2.0f32.to_le_bytes());
        play.push(1);
        play.extend_from_slice(&1_500_000_000u64.to_le_bytes());
        play.extend_from_slice(&2u32.to_le_bytes());
        play.extend_from_slice(b"r1");
        let parsed = ClientBinary::parse(&play).expect("parses");
        assert_eq!(
            parsed,
            ClientBinary::Playback(PlaybackRequest {
                play: false,
                speed: 2.0,
                seek_ns: Some(1_500_000_000),
                request_id: "r1".into()
            })
        );
        assert!(ClientBinary::parse(&[9]).is_err());
        assert!(ClientBinary::parse(&[]).is_err());
    }

    #[test]
    fn message_data_is_opcode_subscription_time_payload() {
        let out = message_data(5, 0x0102_0304_0506_0708, b"{}");
        assert_eq!(out, [1, 5, 0, 0, 0, 8, 7, 6, 5, 4, 3, 2, 1, b'{', b'}']);
        let state = playback_state(PlaybackStatus::Ended, 10, 1.0, true, "");
        assert_eq!((state[0], state[1], state.len()), (5, 3, 19));
    }
}
