//! The live WebSocket `/api/v1/rigs/{rig}/live`: JSON text frames with a `type` — `status`, `event`,
//! `samples` (columnar, every sample, batched at the client's `?fps=` rate, default 30) and `gap`
//! (what this client was too slow to receive).
//!
//! Each client has two tasks: a collector that turns the rig's broadcast into frames, and a writer
//! that sends them. Between them sits a bounded queue of [`CLIENT_QUEUE_FRAMES`]: when a client reads
//! too slowly the queue fills, frames are dropped and counted, and a `gap` frame tells the client
//! what it missed once it catches up. The rig's broadcast, the core and other clients never wait.

use std::sync::Arc;
use std::time::Duration;

use axum::extract::ws::{Message, WebSocket};
use futures_util::{SinkExt, StreamExt};
use rt_core::experiment::Sample;
use serde_json::{Value, json};
use tokio::sync::broadcast::error::RecvError;
use tokio::sync::mpsc::{self, error::TrySendError};

use crate::rigs::{LiveItem, RigHandle};
use crate::series;

/// Frames queued for one client before its frames are dropped.
pub const CLIENT_QUEUE_FRAMES: usize = 64;

pub async fn stream(socket: WebSocket, rig: Arc<RigHandle>, fps: f64) {
    let (mut sink, mut incoming) = socket.split();
    let hello = json!({"type": "status", "rig": rig.describe().await});
    if sink.send(Message::Text(hello.to_string().into())).await.is_err() {
        return;
    }
    let (tx, mut rx) = mpsc::channel::<String>(CLIENT_QUEUE_FRAMES);
    let collector = tokio::spawn(collect(rig, fps, tx));
    loop {
        tokio::select! {
            frame = rx.recv() => match frame {
                Some(frame) => {
                    if sink.send(Message::Text(frame.into())).await.is_err() {
                        break;
                    }
                }
                None => break,
            },
            message = incoming.next() => match message {
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                _ => {}
            },
        }
    }
    collector.abort();
}

/// What a client has not received.
#[derive(Default)]
struct Dropped {
    frames: u64,
    samples: u64,
}

/// Queues a frame without waiting; a full queue drops it (and remembers), and the next frame that
/// fits is preceded by a `gap` notice. A frame is serialized only once it has a place in the queue.
/// Returns false once the client has gone.
fn offer(tx: &mpsc::Sender<String>, dropped: &mut Dropped, frame: &Value) -> bool {
    if dropped.frames > 0 {
        match tx.try_reserve() {
            Ok(permit) => {
                let gap = json!({"type": "gap", "dropped_frames": dropped.frames, "dropped_samples": dropped.samples});
                permit.send(gap.to_string());
                *dropped = Dropped::default();
            }
            Err(TrySendError::Full(())) => {
                count(dropped, frame);
                return true;
            }
            Err(TrySendError::Closed(())) => return false,
        }
    }
    match tx.try_reserve() {
        Ok(permit) => {
            permit.send(frame.to_string());
            true
        }
        Err(TrySendError::Full(())) => {
            count(dropped, frame);
            true
        }
        Err(TrySendError::Closed(())) => false,
    }
}

fn count(dropped: &mut Dropped, frame: &Value) {
    dropped.frames += 1;
    dropped.samples += frame["count"].as_u64().unwrap_or(0);
}

async fn collect(rig: Arc<RigHandle>, fps: f64, tx: mpsc::Sender<String>) {
    let mut live = rig.live.subscribe();
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / fps));
    let mut batch: Vec<Sample> = Vec::new();
    let mut batch_run: Option<i64> = None;
    let mut dropped = Dropped::default();
    loop {
        let mut frames: Vec<Value> = Vec::new();
        tokio::select! {
            item = live.recv() => match item {
                Ok(LiveItem::Samples { run_id, samples }) => {
                    if run_id != batch_run && !batch.is_empty() {
                        frames.push(samples_frame(batch_run, &batch));
                        batch.clear();
                    }
                    batch_run = run_id;
                    batch.extend_from_slice(&samples);
                }
                Ok(LiveItem::Event(event)) => {
                    // Samples that came before the event go out before it.
                    if !batch.is_empty() {
                        frames.push(samples_frame(batch_run, &batch));
                        batch.clear();
                    }
                    frames.push(json!({"type": "event", "event": event}));
                }
                Ok(LiveItem::Status(status)) => frames.push(json!({"type": "status", "rig": status})),
                Err(RecvError::Lagged(missed)) => {
                    dropped.frames += missed;
                    batch.clear();
                }
                Err(RecvError::Closed) => return,
            },
            _ = tick.tick() => {
                if !batch.is_empty() {
                    frames.push(samples_frame(batch_run, &batch));
                    batch.clear();
                }
            }
        }
        for frame in &frames {
            if !offer(&tx, &mut dropped, frame) {
                return;
            }
        }
    }
}

fn samples_frame(run_id: Option<i64>, samples: &[Sample]) -> Value {
    let mut frame = series::columns(samples);
    frame.insert("type".into(), json!("samples"));
    frame.insert("run_id".into(), json!(run_id));
    frame.insert("first_seq".into(), json!(samples.first().map_or(0, |s| s.seq)));
    frame.insert("count".into(), json!(samples.len()));
    Value::Object(frame)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(count: u64) -> Value {
        json!({"type": "samples", "count": count})
    }

    #[test]
    fn a_full_queue_drops_frames_and_the_next_one_that_fits_follows_a_gap_notice() {
        let (tx, mut rx) = mpsc::channel(2);
        let mut dropped = Dropped::default();
        for _ in 0..5 {
            assert!(offer(&tx, &mut dropped, &frame(10)));
        }
        assert_eq!((dropped.frames, dropped.samples), (3, 30));
        // The client catches up: first the gap notice, then the frame.
        rx.try_recv().unwrap();
        rx.try_recv().unwrap();
        assert!(offer(&tx, &mut dropped, &frame(7)));
        let gap: Value = serde_json::from_str(&rx.try_recv().unwrap()).unwrap();
        assert_eq!(gap, json!({"type": "gap", "dropped_frames": 3, "dropped_samples": 30}));
        let next: Value = serde_json::from_str(&rx.try_recv().unwrap()).unwrap();
        assert_eq!(next["count"], 7);
        assert_eq!(dropped.frames, 0);
        drop(rx);
        assert!(!offer(&tx, &mut dropped, &frame(1)), "a client that went away ends its collector");
    }
}
