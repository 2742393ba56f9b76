//! The live WebSocket `/api/v1/rigs/{rig}/live`: JSON text frames with a `type` — `status`, `event`,
//! `samples` (columnar, every sample, batched at the client's `?fps=` rate, default 30) and `gap`
//! (frames this client was too slow for). Each client has its own bounded view of the rig's broadcast
//! channel, so a slow one loses frames without slowing the core or the others.

use std::sync::Arc;
use std::time::Duration;

use axum::extract::ws::{Message, WebSocket};
use futures_util::{SinkExt, StreamExt};
use rt_core::experiment::Sample;
use serde_json::{Value, json};
use tokio::sync::broadcast::error::RecvError;

use crate::rigs::{LiveItem, RigHandle};
use crate::series;

pub async fn stream(socket: WebSocket, rig: Arc<RigHandle>, fps: f64) {
    let (mut sink, mut incoming) = socket.split();
    let mut live = rig.live.subscribe();
    let hello = json!({"type": "status", "rig": rig.describe().await});
    if sink.send(Message::Text(hello.to_string().into())).await.is_err() {
        return;
    }
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / fps));
    let mut batch: Vec<Sample> = Vec::new();
    let mut batch_run: Option<i64> = None;
    loop {
        let frame: Option<Value> = tokio::select! {
            item = live.recv() => match item {
                Ok(LiveItem::Samples { run_id, samples, .. }) => {
                    if run_id != batch_run && !batch.is_empty() {
                        let frame = samples_frame(batch_run, &batch);
                        batch.clear();
                        batch_run = run_id;
                        Some(frame)
                    } else {
                        batch_run = run_id;
                        batch.extend_from_slice(&samples);
                        None
                    }
                }
                Ok(LiveItem::Event(event)) => {
                    // Samples that came before the event go out before it.
                    if !batch.is_empty() {
                        let frame = samples_frame(batch_run, &batch);
                        batch.clear();
                        if sink.send(Message::Text(frame.to_string().into())).await.is_err() {
                            break;
                        }
                    }
                    Some(json!({"type": "event", "event": event}))
                }
                Ok(LiveItem::Status(status)) => Some(json!({"type": "status", "rig": status})),
                Err(RecvError::Lagged(missed)) => {
                    batch.clear();
                    Some(json!({"type": "gap", "missed_frames": missed}))
                }
                Err(RecvError::Closed) => break,
            },
            _ = tick.tick() => {
                if batch.is_empty() {
                    None
                } else {
                    let frame = samples_frame(batch_run, &batch);
                    batch.clear();
                    Some(frame)
                }
            }
            message = incoming.next() => match message {
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                _ => None,
            },
        };
        if let Some(frame) = frame
            && sink.send(Message::Text(frame.to_string().into())).await.is_err()
        {
            break;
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
