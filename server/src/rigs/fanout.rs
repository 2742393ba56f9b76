//! A rig's live frames, made once per rig and rate rather than once per client: a [`Fanout`] runs
//! one producer task per rate in use (fps rounded to whole frames per second) that batches the
//! rig's telemetry, serializes each frame once, and broadcasts the text (a shared buffer) to every
//! client at that rate (`crate::live` serves them).

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::ws::Utf8Bytes;
use rt_core::experiment::Sample;
use serde_json::{Value, json};
use tokio::sync::broadcast::{self, error::RecvError};

use super::{LiveItem, RigHandle};
use crate::series;

/// Frames a client may fall behind before it loses some.
pub const CLIENT_QUEUE_FRAMES: usize = 256;
/// One serialized frame, with what a client needs to notice what it missed.
#[derive(Debug)]
pub struct Frame {
    pub text: Utf8Bytes,
    /// For a `samples` frame: its run, first sequence number and count.
    pub samples: Option<(Option<i64>, u64, u64)>,
}

/// The rig's live frames at each rate in use, and the number of clients watching.
#[derive(Default)]
pub struct Fanout {
    rates: std::sync::Mutex<HashMap<u32, broadcast::Sender<Arc<Frame>>>>,
}

impl Fanout {
    /// The frames at `fps` (rounded to a whole rate), starting that rate's producer if none runs.
    pub fn subscribe(&self, rig: &Arc<RigHandle>, fps: f64) -> broadcast::Receiver<Arc<Frame>> {
        let rate = (fps.round() as u32).max(1);
        let mut rates = self.rates.lock().expect("not poisoned");
        if let Some(tx) = rates.get(&rate) {
            return tx.subscribe();
        }
        let (tx, rx) = broadcast::channel(CLIENT_QUEUE_FRAMES);
        rates.insert(rate, tx.clone());
        tokio::spawn(produce(rig.clone(), rate, tx));
        rx
    }

    /// Ends the producer of `rate` when nobody listens any more; true if it should stop.
    fn retire_if_unwatched(&self, rate: u32, tx: &broadcast::Sender<Arc<Frame>>) -> bool {
        let mut rates = self.rates.lock().expect("not poisoned");
        if tx.receiver_count() == 0 {
            rates.remove(&rate);
            return true;
        }
        false
    }
}

/// The producer of one rate: batches the rig's telemetry and serializes each frame once.
async fn produce(rig: Arc<RigHandle>, rate: u32, tx: broadcast::Sender<Arc<Frame>>) {
    let mut live = rig.live.subscribe();
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / f64::from(rate)));
    let mut batch: Vec<Sample> = Vec::new();
    let mut batch_run: Option<i64> = None;
    loop {
        let mut frames: Vec<Frame> = Vec::new();
        tokio::select! {
            item = live.recv() => match item {
                Ok(LiveItem::Samples { run_id, samples, .. }) => {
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
                    frames.push(text_frame(json!({"type": "event", "event": event})));
                }
                Ok(LiveItem::Status(status)) => frames.push(text_frame(json!({"type": "status", "rig": status}))),
                // The producer fell behind the rig (never expected): clients see the hole in the
                // sequence numbers as a gap.
                Err(RecvError::Lagged(_)) => batch.clear(),
                Err(RecvError::Closed) => return,
            },
            _ = tick.tick() => {
                if !batch.is_empty() {
                    frames.push(samples_frame(batch_run, &batch));
                    batch.clear();
                }
                if rig.fanout.retire_if_unwatched(rate, &tx) {
                    return;
                }
            }
        }
        for frame in frames {
            let _ = tx.send(Arc::new(frame)); // no receivers: retired on the next tick
        }
    }
}

pub fn text_frame(value: Value) -> Frame {
    Frame { text: value.to_string().into(), samples: None }
}

/// A `samples` frame; its `type`, `run_id`, `first_seq` and `count` come first, so a client can
/// read them without parsing the columns.
pub fn samples_frame(run_id: Option<i64>, samples: &[Sample]) -> Frame {
    let first_seq = samples.first().map_or(0, |s| s.seq);
    let count = samples.len() as u64;
    let head = json!({"type": "samples", "run_id": run_id, "first_seq": first_seq, "count": count}).to_string();
    let columns = Value::Object(series::columns(samples)).to_string();
    // Join the two objects: the head without its closing brace, the columns without their opening one.
    let text = format!("{},{}", &head[..head.len() - 1], &columns[1..]);
    Frame { text: text.into(), samples: Some((run_id, first_seq, count)) }
}
