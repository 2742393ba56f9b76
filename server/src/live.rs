//! The live WebSocket `/api/v1/rigs/{rig}/live`: JSON text frames with a `type` — `status`, `event`,
//! `samples` (columnar, every sample, batched at the client's `?fps=` rate, default 30) and `gap`
//! (what this client was too slow to receive).
//!
//! Frames are made once per rig and rate, not once per client (`rigs::fanout`); a client's task only
//! copies references onto its socket. A client that reads too slowly falls behind the broadcast's
//! buffer of `rigs::fanout::CLIENT_QUEUE_FRAMES`, loses frames, and gets a `gap`
//! frame saying how many frames and samples it missed; the rig's link, the core and the other
//! clients never wait for it. At most [`MAX_CLIENTS`] clients watch at once (503 past that; `--max-viewers`),
//! and [`MAX_CLIENTS_EACH`] of them per principal (429; `--max-viewers-per-principal`).

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::ws::{Message, WebSocket};
use futures_util::StreamExt;
use serde_json::json;
use tokio::sync::broadcast::error::RecvError;

use crate::auth::PrincipalId;
use crate::error::ApiError;
use crate::rigs::RigHandle;
use crate::rigs::fanout::{Frame, samples_frame};
use crate::sockets;

/// Largest message a live or replay client may send: its controls are a few bytes.
pub const CONTROL_MESSAGE_BYTES: usize = 64 * 1024;
/// Most live clients the server serves at once, unless configured otherwise.
pub const MAX_CLIENTS: usize = 2000;
/// Most of them one principal (a user, or a token without one) may hold, unless configured otherwise.
pub const MAX_CLIENTS_EACH: usize = 50;

/// The server's live clients across all rigs (live streams, replays, Foxglove sessions): at most
/// `max` in all and `max_each` per principal, so that one token cannot take every seat.
pub struct Seats {
    taken: std::sync::Mutex<SeatCount>,
    max: usize,
    max_each: usize,
}

#[derive(Default)]
struct SeatCount {
    all: usize,
    by_principal: HashMap<PrincipalId, usize>,
}

/// A client's place among the [`Seats`], given back when it leaves.
pub struct Seat {
    seats: Arc<Seats>,
    holder: PrincipalId,
}

impl Seats {
    pub fn new(max: usize, max_each: usize) -> Arc<Seats> {
        Arc::new(Seats { taken: Default::default(), max, max_each })
    }

    fn count(&self) -> std::sync::MutexGuard<'_, SeatCount> {
        self.taken.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// A seat for `holder`: 429 when they hold `max_each` already, 503 when every seat is taken.
    pub fn take(self: &Arc<Self>, holder: &crate::auth::Principal) -> Result<Seat, ApiError> {
        let mut count = self.count();
        let theirs = count.by_principal.get(&holder.id).copied().unwrap_or(0);
        if theirs >= self.max_each {
            return Err(ApiError::TooBusy {
                detail: format!(
                    "{} has {theirs} live connections open already, the most one sign-in may hold                      (--max-viewers-per-principal); close one first",
                    holder.name
                ),
                retry_after_s: 5,
            });
        }
        if count.all >= self.max {
            return Err(ApiError::Unavailable(format!(
                "{} live clients are watching already; try again later",
                self.max
            )));
        }
        count.all += 1;
        *count.by_principal.entry(holder.id).or_default() += 1;
        Ok(Seat { seats: self.clone(), holder: holder.id })
    }
}

impl Drop for Seat {
    fn drop(&mut self) {
        let mut count = self.seats.count();
        count.all = count.all.saturating_sub(1);
        if let Some(n) = count.by_principal.get_mut(&self.holder) {
            *n -= 1;
            if *n == 0 {
                count.by_principal.remove(&self.holder);
            }
        }
    }
}

/// Serves one client until it leaves, stops taking frames, goes silent, or loses its sign-in.
pub async fn stream(
    socket: WebSocket,
    rig: Arc<RigHandle>,
    fps: f64,
    seat: Seat,
    credentials: crate::auth::guard::Credentials,
    idle_limit: Duration,
) {
    let _seat = seat;
    let (mut sink, mut incoming) = socket.split();
    let mut frames = rig.fanout.subscribe(&rig, fps);
    let hello = json!({"type": "status", "rig": rig.describe().await});
    if !sockets::send(&mut sink, Message::Text(hello.to_string().into())).await {
        return;
    }
    // The recent past first, so a reload shows the rig as it just was rather than a blank plot.
    let (run_id, recent) = rig.recent();
    if !recent.is_empty() && !sockets::send(&mut sink, Message::Text(samples_frame(run_id, &recent).text)).await {
        return;
    }
    let mut missed = Missed::default();
    let mut watch = sockets::Watch::new(credentials, idle_limit);
    loop {
        tokio::select! {
            frame = frames.recv() => {
                let frame = match frame {
                    Ok(frame) => frame,
                    Err(RecvError::Lagged(n)) => {
                        missed.frames += n;
                        continue;
                    }
                    Err(RecvError::Closed) => break,
                };
                if let Some(gap) = missed.before(&frame)
                    && !sockets::send(&mut sink, Message::Text(gap.into())).await
                {
                    break;
                }
                if !sockets::send(&mut sink, Message::Text(frame.text.clone())).await {
                    break;
                }
            }
            message = incoming.next() => match message {
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                _ => watch.heard(),
            },
            // A revoked sign-in, a silent client: the socket ends (pings in between).
            watched = watch.next() => if !sockets::tend(&mut sink, watched).await { break },
        }
    }
}

/// What a client has not received: frames it fell behind by, and the samples they held (from the
/// sequence numbers: the next samples frame of a run says where the client is).
#[derive(Default)]
struct Missed {
    frames: u64,
    /// The run and next sequence number expected.
    next: Option<(Option<i64>, u64)>,
}

impl Missed {
    /// The `gap` frame to send before `frame`, if anything was missed.
    fn before(&mut self, frame: &Frame) -> Option<String> {
        let mut samples = 0;
        // Runs number their samples densely; the rig at rest (no run) reports every 50th tick.
        if let Some((run @ Some(_), first_seq, count)) = frame.samples {
            if let Some((expected_run, expected)) = self.next
                && expected_run == run
            {
                samples = first_seq.saturating_sub(expected);
            }
            self.next = Some((run, first_seq + count));
        }
        if self.frames == 0 && samples == 0 {
            return None;
        }
        let gap = json!({"type": "gap", "dropped_frames": self.frames, "dropped_samples": samples});
        self.frames = 0;
        Some(gap.to_string())
    }
}

#[cfg(test)]
mod tests {
    use rt_core::experiment::Sample;
    use serde_json::Value;

    use super::*;
    use crate::rigs::fanout::text_frame;

    fn samples(run: i64, first_seq: u64, count: u64) -> Frame {
        let batch: Vec<Sample> =
            (first_seq..first_seq + count).map(|seq| Sample { seq, ..Sample::default() }).collect();
        samples_frame(Some(run), &batch)
    }

    #[test]
    fn a_samples_frame_is_one_object_with_its_head_first() {
        let frame = samples(3, 10, 2);
        let value: Value = serde_json::from_str(frame.text.as_str()).expect("JSON");
        assert_eq!(
            (&value["type"], &value["run_id"], &value["first_seq"], &value["count"]),
            (&json!("samples"), &json!(3), &json!(10), &json!(2))
        );
        assert_eq!(value["seq"], json!([10.0, 11.0]));
        assert!(
            frame.text.as_str().starts_with(r#"{"count":2,"first_seq":10,"run_id":3,"type":"samples","#),
            "{}",
            frame.text.as_str()
        );
    }

    #[test]
    fn a_client_that_fell_behind_is_told_how_many_frames_and_samples_it_missed() {
        let mut missed = Missed::default();
        assert_eq!(missed.before(&samples(1, 0, 10)), None, "the first frame");
        assert_eq!(missed.before(&samples(1, 10, 10)), None, "in sequence");
        missed.frames = 3;
        let gap: Value = serde_json::from_str(&missed.before(&samples(1, 50, 10)).expect("a gap")).expect("JSON");
        assert_eq!(gap, json!({"type": "gap", "dropped_frames": 3, "dropped_samples": 30}));
        assert_eq!(missed.before(&samples(2, 0, 5)), None, "a new run starts afresh");
        assert_eq!(missed.before(&text_frame(json!({"type": "event"}))), None);
    }
}
