//! Replay of an archived run over WebSocket (`GET /runs/{id}/replay`), in the live view's own frame
//! format, so what draws the rig live draws its past: at a chosen speed (0.1× to 10×), from a
//! chosen time, once or looping, with `pause`, `play`, `seek` and `speed` sent by the client.
//!
//! Frames: first `{"type": "replay", "state": "playing", ...}` (the run, its duration and sample
//! count), then `samples` frames about 30 a second, and `{"type": "replay", "state": "ended"}` at
//! the end (or `"looped"` when it starts again). Every frame says `"replay": true` in its head so it
//! is never taken for the rig.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use axum::extract::ws::{Message, WebSocket};
use futures_util::{SinkExt, StreamExt};
use rt_core::experiment::Sample;
use serde::Deserialize;
use serde_json::{Value, json};

use crate::archive::{Archive, RunRecord};
use crate::error::ApiError;
use crate::sockets;

/// Frames a second while playing.
const FPS: f64 = 30.0;

/// `GET /runs/{id}/replay` options.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct ReplayQuery {
    /// Playback speed (0.1..=10, default 1).
    #[param(minimum = 0.1, maximum = 10)]
    pub speed: Option<f64>,
    /// Start at this run time, seconds (default 0).
    #[param(minimum = 0)]
    pub from_s: Option<f64>,
    /// Start again from `from_s` at the end (default false).
    #[serde(rename = "loop")]
    #[param(rename = "loop")]
    pub repeat: Option<bool>,
}

/// The options, checked (422 naming the field).
pub struct Options {
    pub speed: f64,
    pub from_s: f64,
    pub repeat: bool,
}

impl ReplayQuery {
    pub fn check(&self) -> Result<Options, ApiError> {
        let speed = self.speed.unwrap_or(1.0);
        if !(speed.is_finite() && (0.1..=10.0).contains(&speed)) {
            return Err(ApiError::invalid("speed must be 0.1..=10", Some("speed".into())));
        }
        let from_s = self.from_s.unwrap_or(0.0);
        if !(from_s.is_finite() && from_s >= 0.0) {
            return Err(ApiError::invalid("from_s must be 0 or more", Some("from_s".into())));
        }
        Ok(Options { speed, from_s, repeat: self.repeat.unwrap_or(false) })
    }
}

/// What the client may send while it watches.
#[derive(Debug, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
enum Control {
    Pause,
    Play,
    Seek { t_s: f64 },
    Speed { speed: f64 },
}

/// The run's samples in order, read chunk by chunk as playback needs them.
pub(crate) struct Cursor {
    archive: Archive,
    run_id: i64,
    after_seq: i64,
    buffer: VecDeque<Sample>,
    exhausted: bool,
}

impl Cursor {
    pub(crate) fn new(archive: Archive, run_id: i64) -> Cursor {
        Cursor { archive, run_id, after_seq: -1, buffer: VecDeque::new(), exhausted: false }
    }

    /// Whether every sample has been taken.
    pub(crate) fn finished(&self) -> bool {
        self.exhausted && self.buffer.is_empty()
    }

    /// Starts again at run time `t_s` (the chunk holding it, then skipping what comes before).
    pub(crate) async fn seek(&mut self, t_s: f64, rate_hz: f64) -> sqlx::Result<()> {
        let seq = (t_s * rate_hz).max(0.0) as u64;
        let start = self.archive.chunk_start_for(self.run_id, seq).await?;
        self.after_seq = start as i64 - 1;
        self.buffer.clear();
        self.exhausted = false;
        while let Some(first) = self.peek().await? {
            if first.t_s >= t_s - 1e-9 {
                break;
            }
            self.buffer.pop_front();
        }
        Ok(())
    }

    async fn peek(&mut self) -> sqlx::Result<Option<Sample>> {
        if self.buffer.is_empty() && !self.exhausted {
            match self.archive.sample_chunk_after(self.run_id, self.after_seq).await? {
                Some(chunk) if !chunk.is_empty() => {
                    self.after_seq = chunk.last().map_or(self.after_seq, |s| s.seq as i64);
                    self.buffer.extend(chunk);
                }
                _ => self.exhausted = true,
            }
        }
        Ok(self.buffer.front().copied())
    }

    /// The samples up to run time `t_s`, in order.
    pub(crate) async fn until(&mut self, t_s: f64) -> sqlx::Result<Vec<Sample>> {
        let mut out = Vec::new();
        while let Some(next) = self.peek().await? {
            if next.t_s > t_s + 1e-9 {
                break;
            }
            out.extend(self.buffer.pop_front());
        }
        Ok(out)
    }
}

fn frame(run_id: i64, samples: &[Sample]) -> String {
    let first_seq = samples.first().map_or(0, |s| s.seq);
    let head =
        json!({"type": "samples", "replay": true, "run_id": run_id, "first_seq": first_seq, "count": samples.len()})
            .to_string();
    let columns = Value::Object(crate::series::columns(samples)).to_string();
    format!("{},{}", &head[..head.len() - 1], &columns[1..])
}

/// Plays `run` to one client until it leaves (or the run ends and it does not loop, or the client
/// stops taking frames, goes silent, or loses its sign-in).
pub async fn stream(
    socket: WebSocket,
    archive: Archive,
    run: RunRecord,
    options: Options,
    credentials: crate::auth::guard::Credentials,
    idle_limit: Duration,
) {
    let (mut sink, mut incoming) = socket.split();
    let duration_s = run.sample_count as f64 / run.rate_hz;
    let mut speed = options.speed;
    let head = |state: &str, position_s: f64, speed: f64| {
        json!({"type": "replay", "replay": true, "state": state, "run_id": run.id, "speed": speed, "position_s": position_s,
               "duration_s": duration_s, "sample_count": run.sample_count, "rate_hz": run.rate_hz})
        .to_string()
    };
    let mut cursor = Cursor::new(archive, run.id);
    if cursor.seek(options.from_s, run.rate_hz).await.is_err() {
        return;
    }
    if !sockets::send(&mut sink, Message::Text(head("playing", options.from_s, speed).into())).await {
        return;
    }
    // Run time now = `position_s` + (wall time since `since`) × speed, while playing.
    let mut position_s = options.from_s;
    let mut since = Instant::now();
    let mut paused = false;
    let mut ticker = tokio::time::interval(Duration::from_secs_f64(1.0 / FPS));
    let mut watch = sockets::Watch::new(credentials, idle_limit);
    loop {
        tokio::select! {
            // A revoked sign-in, a silent client: the socket ends (pings in between).
            watched = watch.next() => if !sockets::tend(&mut sink, watched).await { return },
            _ = ticker.tick() => {
                if paused {
                    continue;
                }
                let now_s = position_s + since.elapsed().as_secs_f64() * speed;
                let Ok(samples) = cursor.until(now_s).await else { return };
                if !samples.is_empty() && !sockets::send(&mut sink, Message::Text(frame(run.id, &samples).into())).await {
                    return;
                }
                if cursor.exhausted && cursor.buffer.is_empty() {
                    if !options.repeat {
                        let _ = sockets::send(&mut sink, Message::Text(head("ended", duration_s, speed).into())).await;
                        let _ = sink.close().await;
                        return;
                    }
                    if cursor.seek(options.from_s, run.rate_hz).await.is_err()
                        || !sockets::send(&mut sink, Message::Text(head("looped", options.from_s, speed).into())).await
                    {
                        return;
                    }
                    position_s = options.from_s;
                    since = Instant::now();
                }
            }
            message = incoming.next() => {
                let text = match message {
                    Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return,
                    Some(Ok(Message::Text(text))) => {
                        watch.heard();
                        text
                    }
                    _ => {
                        watch.heard();
                        continue;
                    }
                };
                let now_s = position_s + if paused { 0.0 } else { since.elapsed().as_secs_f64() * speed };
                let reply = match serde_json::from_str::<Control>(text.as_str()) {
                    Ok(Control::Pause) => {
                        (position_s, since, paused) = (now_s, Instant::now(), true);
                        head("paused", now_s, speed)
                    }
                    Ok(Control::Play) => {
                        (position_s, since, paused) = (now_s, Instant::now(), false);
                        head("playing", now_s, speed)
                    }
                    Ok(Control::Speed { speed: s }) if s.is_finite() && (0.1..=10.0).contains(&s) => {
                        (position_s, since, speed) = (now_s, Instant::now(), s);
                        head(if paused { "paused" } else { "playing" }, now_s, speed)
                    }
                    Ok(Control::Seek { t_s }) if t_s.is_finite() && t_s >= 0.0 => {
                        if cursor.seek(t_s, run.rate_hz).await.is_err() {
                            return;
                        }
                        (position_s, since) = (t_s, Instant::now());
                        head(if paused { "paused" } else { "playing" }, t_s, speed)
                    }
                    Ok(_) => json!({"type": "error", "replay": true, "detail": "speed must be 0.1..=10 and t_s 0 or more"}).to_string(),
                    Err(e) => json!({"type": "error", "replay": true,
                                     "detail": format!("send pause, play, {{\"type\": \"seek\", \"t_s\": S}} or {{\"type\": \"speed\", \"speed\": X}}: {e}")}).to_string(),
                };
                if !sockets::send(&mut sink, Message::Text(reply.into())).await {
                    return;
                }
            }
        }
    }
}
