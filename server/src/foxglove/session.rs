//! One live Foxglove connection to a rig: advertises the channels, services and parameters, forwards
//! the rig's telemetry to what the client subscribed to, and turns parameter sets and service calls
//! into REST requests ([`super::Api`]) whose answers it reports back. API calls run on their own
//! tasks so that telemetry keeps flowing while a pre-flight check or an E-STOP is answered.

use std::collections::BTreeSet;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::ws::{Message, WebSocket};
use axum::http::Method;
use futures_util::StreamExt;
use serde_json::{Value, json};
use tokio::sync::broadcast::error::RecvError;
use tokio::sync::mpsc;

use super::{Api, gain_parameters};
use crate::AppState;
use crate::auth::Principal;
use crate::mcap_export;
use crate::rigs::{LiveItem, RigHandle};
use crate::sockets::{self, Sink};
use foxglove_ws::{self as protocol, ClientBinary, ClientOp, Parameter};
use rt_core::experiment::Sample;

/// Channel ids (the same on every connection).
pub const SAMPLES: u32 = 1;
pub const STATUS: u32 = 2;
pub const EVENTS: u32 = 3;
pub const LOG: u32 = 4;

/// Parameter sets and service calls a connection may have waiting for the API at once (E-STOP is
/// never held back by this).
const CALLS_IN_FLIGHT: usize = 4;

/// Service ids and names.
const SERVICES: [(u32, &str); 3] = [(1, "estop"), (2, "stop"), (3, "start")];

pub struct Live {
    pub state: AppState,
    pub rig: Arc<RigHandle>,
    pub principal: Principal,
    pub api: Api,
    pub sdk: bool,
    /// The client's token, checked again when accounts change (a revoked one ends the session).
    pub credentials: crate::auth::guard::Credentials,
}

/// The channels: the MCAP export's three, and live also the rig's status.
pub fn channels(live: bool) -> Value {
    let channel = |id, topic: &str, schema_name, schema: Value| protocol::Channel {
        id,
        topic: topic.to_string(),
        encoding: "json",
        schema_name,
        schema: schema.to_string(),
        schema_encoding: "jsonschema",
    };
    let mut list = vec![
        channel(SAMPLES, mcap_export::SAMPLES_TOPIC, "muscle_lab.Sample", mcap_export::sample_schema()),
        channel(
            EVENTS,
            mcap_export::EVENTS_TOPIC,
            "muscle_lab.Event",
            json!({"title": "muscle_lab.Event", "type": "object"}),
        ),
        channel(LOG, mcap_export::LOG_TOPIC, "foxglove.Log", mcap_export::log_schema()),
    ];
    if live {
        let status = json!({"title": "muscle_lab.Status", "type": "object",
                            "description": "The rig's core state, loop statistics and running run, about once a second"});
        list.push(channel(STATUS, super::STATUS_TOPIC, "muscle_lab.Status", status));
    }
    json!({"op": "advertise", "channels": list})
}

fn services(principal: &Principal) -> Value {
    let object = |title: &str, description: &str| {
        json!({"title": title, "type": "object", "description": description}).to_string()
    };
    let list: Vec<protocol::Service> = SERVICES
        .iter()
        .filter(|(_, name)| super::may_call(principal.role, name))
        .map(|&(id, name)| {
            let request = match name {
                "start" => object(
                    "muscle_lab.Experiment",
                    "A realtime experiment on this rig: the body of POST /api/v1/experiments without rig and mode \
                     (controller, reference, duration_s, ...; degrees, psi and seconds)",
                ),
                _ => object("muscle_lab.Empty", "No fields"),
            };
            protocol::Service {
                id,
                name: format!("/muscle_lab/{name}"),
                kind: "muscle_lab/RigCommand",
                request: protocol::ServiceSchema {
                    encoding: "json",
                    schema_name: "muscle_lab.Request",
                    schema_encoding: "jsonschema",
                    schema: request,
                },
                response: protocol::ServiceSchema {
                    encoding: "json",
                    schema_name: "muscle_lab.Response",
                    schema_encoding: "jsonschema",
                    schema: object("muscle_lab.Response", "What the REST API answered"),
                },
            }
        })
        .collect();
    json!({"op": "advertiseServices", "services": list})
}

async fn send_text(sink: &mut Sink, text: String) -> bool {
    sockets::send(sink, Message::Text(text.into())).await
}

fn parameter_values(parameters: &[Parameter], id: Option<&str>) -> String {
    let mut message = json!({"op": "parameterValues", "parameters": parameters});
    if let Some(id) = id {
        message["id"] = json!(id);
    }
    message.to_string()
}

async fn current_parameters(rig: &RigHandle) -> Vec<Parameter> {
    let muscle = rig.description().await.map(|d| d.muscle);
    gain_parameters(rig.running_gains().await.map(|(run, gains, _)| (run, gains)), muscle)
}

fn pick(parameters: &[Parameter], names: &[String]) -> Vec<Parameter> {
    if names.is_empty() {
        return parameters.to_vec();
    }
    parameters.iter().filter(|p| names.contains(&p.name)).cloned().collect()
}

/// Log times of one run's samples: its start (as the MCAP export has it) + t.
struct Anchor {
    run_id: Option<i64>,
    start_ns: u64,
}

fn now_ns() -> u64 {
    time::OffsetDateTime::now_utc().unix_timestamp_nanos().max(0) as u64
}

pub async fn live(socket: WebSocket, live: Live) {
    let Live { state, rig, principal, api, sdk, credentials } = live;
    let (mut sink, mut incoming) = socket.split();
    let mut feed = rig.live.subscribe();
    let muscle = rig.description().await.and_then(|d| serde_json::to_value(d.muscle).ok());
    let muscle = muscle.and_then(|m| m.as_str().map(str::to_string)).unwrap_or_default();
    let info = json!({
        "op": "serverInfo",
        "name": format!("muscle-lab {}: rig {}", env!("CARGO_PKG_VERSION"), rig.name),
        "capabilities": ["parameters", "parametersSubscribe", "services"],
        "supportedEncodings": ["json"],
        "metadata": {"rig": rig.name, "muscle": muscle, "mode": "live", "user": super::who(&principal),
                     "subprotocol": if sdk { protocol::SDK_V1 } else { protocol::WEBSOCKET_V1 },
                     "parameters": "/muscle_lab/gains/*: kp psi/rad, ki psi/(rad·s), kfp psi/rad, kfv psi·s/rad, lpf_tau_s s"},
        "sessionId": now_ns().to_string(),
    });
    for text in [info.to_string(), channels(true).to_string(), services(&principal).to_string()] {
        if !send_text(&mut sink, text).await {
            return;
        }
    }
    let mut subscriptions: Vec<(u32, u32)> = Vec::new();
    let mut watched_parameters: BTreeSet<String> = BTreeSet::new();
    let mut last_parameters = current_parameters(&rig).await;
    let (answers, mut answered) = mpsc::channel::<Vec<Message>>(64);
    let calls = Arc::new(tokio::sync::Semaphore::new(CALLS_IN_FLIGHT));
    let mut anchor: Option<Anchor> = None;
    let mut parameter_check = tokio::time::interval(Duration::from_millis(250));
    let mut watch = sockets::Watch::new(credentials, state.simulations.limits.socket_idle);
    loop {
        tokio::select! {
            item = feed.recv() => {
                let sent = match item {
                    Ok(LiveItem::Samples { run_id, samples, json }) => {
                        if samples.is_empty() || !subscriptions.iter().any(|s| s.1 == SAMPLES) {
                            continue;
                        }
                        if anchor.as_ref().is_none_or(|a| a.run_id != run_id) {
                            let first_t_s = samples[0].t_s;
                            let fallback = now_ns().saturating_sub((first_t_s * 1e9) as u64);
                            let start_ns = match run_id {
                                Some(id) => match state.archive.run(id).await {
                                    Ok(Some(run)) if run.started_at.is_some() => mcap_export::start_ns(&run),
                                    _ => fallback,
                                },
                                None => fallback,
                            };
                            anchor = Some(Anchor { run_id, start_ns });
                        }
                        let start_ns = anchor.as_ref().map_or(0, |a| a.start_ns);
                        let encoded = crate::rigs::samples_json(&samples, &json);
                        feed_samples(&mut sink, &subscriptions, start_ns, &samples, encoded).await
                            && sockets::flush(&mut sink).await
                    }
                    Ok(LiveItem::Status(status)) => {
                        let payload = status.to_string().into_bytes();
                        send_on(&mut sink, &subscriptions, STATUS, now_ns(), &payload).await
                    }
                    Ok(LiveItem::Event(event)) => {
                        let at = now_ns();
                        let log = mcap_export::log_message(&event, at).to_string().into_bytes();
                        send_on(&mut sink, &subscriptions, EVENTS, at, event.to_string().as_bytes()).await
                            && send_on(&mut sink, &subscriptions, LOG, at, &log).await
                    }
                    Err(RecvError::Lagged(missed)) => {
                        let message = format!("this connection fell behind the rig: {missed} telemetry batches were lost");
                        send_text(&mut sink, protocol::status(protocol::WARNING, &message)).await
                    }
                    Err(RecvError::Closed) => false,
                };
                if !sent {
                    return;
                }
            }
            // A revoked sign-in, a silent client: the socket ends (pings in between).
            watched = watch.next() => if !sockets::tend(&mut sink, watched).await { return },
            _ = parameter_check.tick() => {
                // Gains change by this client, another, the console or a run's start and end.
                if watched_parameters.is_empty() {
                    continue;
                }
                let now = current_parameters(&rig).await;
                let changed: Vec<Parameter> = now
                    .iter()
                    .filter(|p| watched_parameters.contains(&p.name) && !last_parameters.contains(p))
                    .cloned()
                    .collect();
                let gone: Vec<Parameter> = last_parameters
                    .iter()
                    .filter(|p| watched_parameters.contains(&p.name) && !now.iter().any(|n| n.name == p.name))
                    .map(|p| Parameter { name: p.name.clone(), value: Value::Null })
                    .collect();
                last_parameters = now;
                let update: Vec<Parameter> = changed.into_iter().chain(gone).collect();
                if !update.is_empty() && !send_text(&mut sink, parameter_values(&update, None)).await {
                    return;
                }
            }
            Some(messages) = answered.recv() => {
                for message in messages {
                    if !sockets::send(&mut sink, message).await {
                        return;
                    }
                }
            }
            message = incoming.next() => {
                watch.heard();
                let reply = match message {
                    Some(Ok(Message::Text(text))) => match serde_json::from_str::<ClientOp>(text.as_str()) {
                        Ok(op) => on_op(op, &rig, &api, (&answers, &calls), &mut subscriptions, &mut watched_parameters).await,
                        Err(e) => Some(protocol::status(protocol::ERROR, &format!("a message this server does not take: {e}"))),
                    },
                    Some(Ok(Message::Binary(data))) => match ClientBinary::parse(&data) {
                        Ok(ClientBinary::ServiceCall { service_id, call_id, encoding, payload }) => {
                            call_service(&rig, &api, &principal, (&answers, &calls), service_id, call_id, &encoding, &payload)
                        }
                        Ok(ClientBinary::Playback(_)) => Some(protocol::status(
                            protocol::ERROR,
                            "playback control is for archived runs: connect with ?replay=RUN_ID",
                        )),
                        Err(e) => Some(protocol::status(protocol::ERROR, &format!("a binary message refused: {e}"))),
                    },
                    Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return,
                    Some(Ok(_)) => None,
                };
                if let Some(text) = reply
                    && !send_text(&mut sink, text).await
                {
                    return;
                }
            }
        }
    }
}

/// Queues `payload` (unflushed) on every subscription of `channel`; false when the socket is gone.
async fn feed_on(sink: &mut Sink, subscriptions: &[(u32, u32)], channel: u32, log_time: u64, payload: &[u8]) -> bool {
    for &(subscription, _) in subscriptions.iter().filter(|s| s.1 == channel) {
        let frame = protocol::message_data(subscription, log_time, payload);
        if !sockets::feed(sink, Message::Binary(frame.into())).await {
            return false;
        }
    }
    true
}

/// Sends `payload` to every subscription of `channel`; false when the socket is gone.
pub async fn send_on(
    sink: &mut Sink,
    subscriptions: &[(u32, u32)],
    channel: u32,
    log_time: u64,
    payload: &[u8],
) -> bool {
    feed_on(sink, subscriptions, channel, log_time, payload).await && sockets::flush(sink).await
}

/// Queues (unflushed) each sample, as its JSON `payloads`, on the samples channel's subscriptions,
/// at log time `start_ns` + t: the MCAP export's times. Live and playback share it.
pub async fn feed_samples(
    sink: &mut Sink,
    subscriptions: &[(u32, u32)],
    start_ns: u64,
    samples: &[Sample],
    payloads: &[Vec<u8>],
) -> bool {
    for (sample, payload) in samples.iter().zip(payloads) {
        let log_time = start_ns + (sample.t_s * 1e9).round() as u64;
        if !feed_on(sink, subscriptions, SAMPLES, log_time, payload).await {
            return false;
        }
    }
    true
}

/// Subscribing and unsubscribing (shared with playback); the error to report, if any. One
/// subscription a channel: a second would only send every message twice (and a client asking for
/// thousands would make the server send thousands of copies).
pub fn on_subscription(op: &ClientOp, valid: &[u32], subscriptions: &mut Vec<(u32, u32)>) -> Option<String> {
    match op {
        ClientOp::Subscribe { subscriptions: wanted } => {
            let mut refused = Vec::new();
            for s in wanted {
                if !valid.contains(&s.channel_id) {
                    refused.push(format!("no channel {}", s.channel_id));
                } else if let Some((id, _)) = subscriptions.iter().find(|(_, c)| *c == s.channel_id) {
                    if *id != s.id {
                        refused.push(format!("channel {} is subscribed already, as {id}", s.channel_id));
                    }
                } else if subscriptions.iter().any(|(id, _)| *id == s.id) {
                    refused.push(format!("subscription id {} is in use", s.id));
                } else {
                    subscriptions.push((s.id, s.channel_id));
                }
            }
            (!refused.is_empty()).then(|| protocol::status(protocol::ERROR, &refused.join("; ")))
        }
        ClientOp::Unsubscribe { subscription_ids } => {
            subscriptions.retain(|(id, _)| !subscription_ids.contains(id));
            None
        }
        _ => None,
    }
}

/// Where API calls answer, and the places for them.
type Calls<'a> = (&'a mpsc::Sender<Vec<Message>>, &'a Arc<tokio::sync::Semaphore>);

fn too_many_calls() -> String {
    format!("{CALLS_IN_FLIGHT} requests of this connection are waiting for their answers already: wait for one")
}

async fn on_op(
    op: ClientOp,
    rig: &Arc<RigHandle>,
    api: &Api,
    (answers, calls): Calls<'_>,
    subscriptions: &mut Vec<(u32, u32)>,
    watched: &mut BTreeSet<String>,
) -> Option<String> {
    match op {
        ClientOp::Subscribe { .. } | ClientOp::Unsubscribe { .. } => {
            on_subscription(&op, &[SAMPLES, STATUS, EVENTS, LOG], subscriptions)
        }
        ClientOp::GetParameters { parameter_names, id } => {
            Some(parameter_values(&pick(&current_parameters(rig).await, &parameter_names), id.as_deref()))
        }
        ClientOp::SubscribeParameterUpdates { parameter_names } => {
            let current = current_parameters(rig).await;
            let names: Vec<String> = if parameter_names.is_empty() {
                current.iter().map(|p| p.name.clone()).collect()
            } else {
                parameter_names
            };
            // Only names a run can have: a client cannot grow this set without end.
            let (known, unknown): (Vec<String>, Vec<String>) =
                names.into_iter().partition(|n| super::known_parameter(n));
            watched.extend(known);
            unknown.first().map(|first| {
                let first: String = first.chars().take(80).collect();
                let message = format!("{} names are no parameter of this server (such as {first:?})", unknown.len());
                protocol::status(protocol::WARNING, &message)
            })
        }
        ClientOp::UnsubscribeParameterUpdates { parameter_names } => {
            watched.retain(|n| !parameter_names.contains(n));
            None
        }
        ClientOp::SetParameters { parameters, id } => {
            let Ok(permit) = calls.clone().try_acquire_owned() else {
                return Some(protocol::status(protocol::ERROR, &format!("gains not changed: {}", too_many_calls())));
            };
            let (rig, api, answers) = (rig.clone(), api.clone(), answers.clone());
            tokio::spawn(async move {
                let _permit = permit;
                let names: Vec<String> = parameters.iter().map(|p| p.name.clone()).collect();
                let current = current_parameters(&rig).await;
                let mut replies = Vec::new();
                match super::changed_gains(&current, &parameters) {
                    Err(why) => replies.push(protocol::status(protocol::ERROR, &format!("gains not changed: {why}"))),
                    Ok(body) => {
                        let path = format!("/api/v1/rigs/{}/gains", rig.name);
                        let answer = api.call(Method::PUT, &path, Some(&body)).await;
                        if !answer.status.is_success() {
                            let why = format!("gains not changed: {}", answer.refusal());
                            replies.push(protocol::status(protocol::ERROR, &why));
                        }
                    }
                }
                replies.push(parameter_values(&pick(&current_parameters(&rig).await, &names), id.as_deref()));
                let _ = answers.send(replies.into_iter().map(|t| Message::Text(t.into())).collect()).await;
            });
            None
        }
        ClientOp::Unsupported => Some(protocol::status(
            protocol::ERROR,
            "this server offers subscribing, parameters and services only (no client publishing, connection graph or assets)",
        )),
    }
}

#[allow(clippy::too_many_arguments)]
fn call_service(
    rig: &Arc<RigHandle>,
    api: &Api,
    principal: &Principal,
    (answers, calls): Calls<'_>,
    service_id: u32,
    call_id: u32,
    encoding: &str,
    payload: &[u8],
) -> Option<String> {
    let failure = move |message: String| {
        json!({"op": "serviceCallFailure", "serviceId": service_id, "callId": call_id, "message": message}).to_string()
    };
    let Some(&(_, name)) =
        SERVICES.iter().find(|(id, name)| *id == service_id && super::may_call(principal.role, name))
    else {
        return Some(failure(format!("no service {service_id} for {}", super::who(principal))));
    };
    if encoding != "json" {
        return Some(failure(format!("the request must be encoded json, not {encoding:?}")));
    }
    let request: Value = if payload.iter().all(u8::is_ascii_whitespace) {
        json!({})
    } else {
        match serde_json::from_slice(payload) {
            Ok(Value::Object(o)) => Value::Object(o),
            Ok(_) => return Some(failure("the request must be a JSON object".into())),
            Err(e) => return Some(failure(format!("the request is not JSON: {e}"))),
        }
    };
    let (path, body) = match name {
        "start" => {
            if request.get("rig").is_some_and(|r| r != rig.name.as_str())
                || request.get("mode").is_some_and(|m| m != "realtime")
            {
                return Some(failure(format!(
                    "start runs a realtime experiment on rig {}: leave out rig and mode",
                    rig.name
                )));
            }
            let mut body = request;
            body["rig"] = json!(rig.name);
            body["mode"] = json!("realtime");
            ("/api/v1/experiments".to_string(), body)
        }
        command => (format!("/api/v1/rigs/{}/{command}", rig.name), json!({})),
    };
    let permit = match calls.clone().try_acquire_owned() {
        Ok(permit) => Some(permit),
        Err(_) if name == "estop" => None,
        Err(_) => return Some(failure(too_many_calls())),
    };
    let (api, answers) = (api.clone(), answers.clone());
    tokio::spawn(async move {
        let _permit = permit;
        let answer = api.call(Method::POST, &path, Some(&body)).await;
        let message = if answer.status.is_success() {
            let payload = answer.body.to_string().into_bytes();
            Message::Binary(protocol::service_call_response(service_id, call_id, &payload).into())
        } else {
            Message::Text(failure(answer.refusal()).into())
        };
        let _ = answers.send(vec![message]).await;
    });
    None
}
