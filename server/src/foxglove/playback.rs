//! An archived run played back over the Foxglove protocol (`?replay=RUN_ID`): the MCAP export's
//! channels at the log times the export gives them, at a speed (0.1× to 10×), from a time, once or
//! looping. `foxglove.sdk.v1` clients also get playback control (play, pause, speed, seek; the
//! `playbackControl` capability, the run's time range in `serverInfo`, playback state messages);
//! `foxglove.websocket.v1` clients play at the URL's settings. Every connection is labelled replay
//! (`serverInfo` and a status message) so that it is never taken for the rig. The clock starts at
//! the first subscription.

use std::time::{Duration, Instant};

use axum::extract::ws::{Message, WebSocket};
use futures_util::StreamExt;
use serde_json::{Value, json};

use super::session::{EVENTS, LOG, SAMPLES, channels, feed_samples, on_subscription, send_on};
use crate::AppState;
use crate::archive::RunRecord;
use crate::mcap_export;
use crate::replay::{Cursor, Options};
use crate::sockets;
use foxglove_ws::{self as protocol, ClientBinary, ClientOp, PlaybackStatus};

const FPS: f64 = 30.0;

fn event_time_ns(event: &Value, start_ns: u64) -> u64 {
    event["at"]
        .as_str()
        .and_then(|a| time::OffsetDateTime::parse(a, &time::format_description::well_known::Rfc3339).ok())
        .map_or(start_ns, |t| t.unix_timestamp_nanos().max(0) as u64)
}

/// Plays `run` to a Foxglove client until it leaves, stops taking messages, goes silent, or loses
/// its sign-in (`credentials`).
pub async fn play(
    socket: WebSocket,
    state: AppState,
    run: RunRecord,
    options: Options,
    sdk: bool,
    credentials: crate::auth::guard::Credentials,
) {
    let (mut sink, mut incoming) = socket.split();
    let start_ns = mcap_export::start_ns(&run);
    let duration_s = run.sample_count as f64 / run.rate_hz;
    let end_ns = start_ns + (duration_s * 1e9) as u64;
    let mut events: Vec<(u64, Value)> = match state.archive.events(run.id).await {
        Ok(events) => events.into_iter().map(|e| (event_time_ns(&e, start_ns), e)).collect(),
        Err(_) => return,
    };
    events.sort_by_key(|e| e.0);
    let mut info = json!({
        "op": "serverInfo",
        "name": format!("muscle-lab {}: REPLAY of run {} (not the live rig)", env!("CARGO_PKG_VERSION"), run.id),
        "capabilities": if sdk { json!(["playbackControl"]) } else { json!([]) },
        "metadata": {"mode": "replay", "run_id": run.id.to_string(), "rig": run.rig.clone().unwrap_or_default(),
                     "duration_s": duration_s.to_string(), "speed": options.speed.to_string()},
        "sessionId": format!("replay-{}", run.id),
    });
    if sdk {
        info["dataStartTime"] = protocol::timestamp(start_ns);
        info["dataEndTime"] = protocol::timestamp(end_ns);
    }
    let label = format!("REPLAY of run {} at {}× — archived data, not the rig", run.id, options.speed);
    for text in [info.to_string(), channels(false).to_string(), protocol::status(protocol::INFO, &label)] {
        if !sockets::send(&mut sink, Message::Text(text.into())).await {
            return;
        }
    }
    let mut cursor = Cursor::new(state.archive.clone(), run.id);
    if cursor.seek(options.from_s, run.rate_hz).await.is_err() {
        return;
    }
    let mut subscriptions: Vec<(u32, u32)> = Vec::new();
    let mut speed = options.speed;
    // Run time now = `position_s` + (wall time since `since`) × speed, while playing.
    let mut position_s = options.from_s;
    let mut since = Instant::now();
    let mut paused = false;
    let mut ended = false;
    // The clock starts at the client's first subscription, so that nothing plays to nobody.
    let mut started = false;
    // The first event at or after run time `t_s`.
    let event_at = |t_s: f64| events.partition_point(|e| e.0 < start_ns + (t_s * 1e9) as u64);
    let mut next_event = event_at(position_s);
    let mut ticker = tokio::time::interval(Duration::from_secs_f64(1.0 / FPS));
    let mut watch = sockets::Watch::new(credentials, state.simulations.limits.socket_idle);
    loop {
        tokio::select! {
            // A revoked sign-in, a silent client: the socket ends (pings in between).
            watched = watch.next() => if !sockets::tend(&mut sink, watched).await { return },
            _ = ticker.tick() => {
                if paused || ended || !started {
                    continue;
                }
                let now_s = position_s + since.elapsed().as_secs_f64() * speed;
                let Ok(samples) = cursor.until(now_s).await else { return };
                let payloads: Vec<Vec<u8>> = samples.iter().map(|s| serde_json::to_vec(s).unwrap_or_default()).collect();
                let mut ok = feed_samples(&mut sink, &subscriptions, start_ns, &samples, &payloads).await;
                let now_ns = start_ns + (now_s.max(0.0) * 1e9) as u64;
                while ok && next_event < events.len() && (events[next_event].0 <= now_ns || cursor.finished()) {
                    let (at, event) = &events[next_event];
                    let log = mcap_export::log_message(event, *at).to_string().into_bytes();
                    ok = send_on(&mut sink, &subscriptions, EVENTS, *at, event.to_string().as_bytes()).await
                        && send_on(&mut sink, &subscriptions, LOG, *at, &log).await;
                    next_event += 1;
                }
                if !ok || !sockets::flush(&mut sink).await {
                    return;
                }
                if cursor.finished() {
                    if options.repeat {
                        if cursor.seek(options.from_s, run.rate_hz).await.is_err() {
                            return;
                        }
                        (position_s, since) = (options.from_s, Instant::now());
                        next_event = event_at(position_s);
                        continue;
                    }
                    ended = true;
                    let text = protocol::status(protocol::INFO, &format!("replay of run {} ended", run.id));
                    if !sockets::send(&mut sink, Message::Text(text.into())).await {
                        return;
                    }
                    let state = protocol::playback_state(PlaybackStatus::Ended, end_ns, speed as f32, false, "");
                    if sdk && !sockets::send(&mut sink, Message::Binary(state.into())).await {
                        return;
                    }
                }
            }
            message = incoming.next() => {
                watch.heard();
                let reply: Option<Message> = match message {
                    Some(Ok(Message::Text(text))) => match serde_json::from_str::<ClientOp>(text.as_str()) {
                        Ok(op @ (ClientOp::Subscribe { .. } | ClientOp::Unsubscribe { .. })) => {
                            let refused = on_subscription(&op, &[SAMPLES, EVENTS, LOG], &mut subscriptions);
                            if !started && !subscriptions.is_empty() {
                                (started, since) = (true, Instant::now());
                            }
                            refused.map(|t| Message::Text(t.into()))
                        }
                        Ok(_) => Some(Message::Text(protocol::status(protocol::ERROR, "a replay offers its channels and playback control only").into())),
                        Err(e) => Some(Message::Text(protocol::status(protocol::ERROR, &format!("a message this server does not take: {e}")).into())),
                    },
                    Some(Ok(Message::Binary(data))) => match ClientBinary::parse(&data) {
                        Ok(ClientBinary::Playback(request)) if sdk => {
                            let now_s = if paused || ended || !started { position_s } else { position_s + since.elapsed().as_secs_f64() * speed };
                            let mut problem = None;
                            let requested = f64::from(request.speed);
                            if requested.is_finite() && (0.1..=10.0).contains(&requested) {
                                speed = requested;
                            } else {
                                problem = Some(format!("playback speed {requested} refused: 0.1 to 10"));
                            }
                            position_s = now_s;
                            if let Some(seek_ns) = request.seek_ns {
                                position_s = (seek_ns.saturating_sub(start_ns) as f64 / 1e9).min(duration_s);
                                if cursor.seek(position_s, run.rate_hz).await.is_err() {
                                    return;
                                }
                                next_event = event_at(position_s);
                                ended = false;
                            }
                            if request.play && ended {
                                // Play after the end starts again from the beginning.
                                position_s = options.from_s;
                                if cursor.seek(position_s, run.rate_hz).await.is_err() {
                                    return;
                                }
                                next_event = event_at(position_s);
                                ended = false;
                            }
                            paused = !request.play;
                            (started, since) = (true, Instant::now());
                            if let Some(problem) = problem
                                && !sockets::send(&mut sink, Message::Text(protocol::status(protocol::ERROR, &problem).into())).await
                            {
                                return;
                            }
                            let status = if paused { PlaybackStatus::Paused } else { PlaybackStatus::Playing };
                            let now_ns = start_ns + (position_s * 1e9) as u64;
                            let state = protocol::playback_state(status, now_ns, speed as f32, request.seek_ns.is_some(), &request.request_id);
                            Some(Message::Binary(state.into()))
                        }
                        Ok(_) => Some(Message::Text(protocol::status(protocol::ERROR, "a replay takes playback control requests only (foxglove.sdk.v1)").into())),
                        Err(e) => Some(Message::Text(protocol::status(protocol::ERROR, &format!("a binary message refused: {e}")).into())),
                    },
                    Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return,
                    Some(Ok(_)) => None,
                };
                if let Some(reply) = reply
                    && !sockets::send(&mut sink, reply).await
                {
                    return;
                }
            }
        }
    }
}
