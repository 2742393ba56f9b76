//! MCAP recordings of archived runs: `json` messages with `jsonschema` schemas, log times in
//! nanoseconds since the Unix epoch (run start + t), the description, metrics and gains as metadata,
//! and the run's events twice: as they are (`/muscle_lab/events`) and as `foxglove.Log` messages
//! (`/muscle_lab/log`), which Foxglove's Log panel shows beside the plots. Written
//! without seeking into a channel, chunk by chunk from the archive, so a long run is never held in
//! memory.

use std::collections::BTreeMap;
use std::io::Write;

use mcap::records::MessageHeader;
use mcap::write::{NoSeek, WriteOptions};
use serde_json::json;

use crate::archive::{Archive, RunRecord};
use crate::download::BlockingBodyWriter;

/// Topic and schema of the samples channel.
pub const SAMPLES_TOPIC: &str = "/muscle_lab/samples";
pub const EVENTS_TOPIC: &str = "/muscle_lab/events";
/// The events as `foxglove.Log` messages.
pub const LOG_TOPIC: &str = "/muscle_lab/log";

/// Foxglove's `foxglove.Log` schema (its published JSON Schema, trimmed to what we write).
pub(crate) fn log_schema() -> serde_json::Value {
    json!({
        "title": "foxglove.Log", "description": "A log message", "type": "object",
        "properties": {
            "timestamp": {"type": "object", "title": "time", "properties": {
                "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}},
            "level": {"title": "foxglove.LogLevel", "description": "Log level",
                      "oneOf": [{"title": "UNKNOWN", "const": 0}, {"title": "DEBUG", "const": 1}, {"title": "INFO", "const": 2},
                                {"title": "WARNING", "const": 3}, {"title": "ERROR", "const": 4}, {"title": "FATAL", "const": 5}]},
            "message": {"type": "string"}, "name": {"type": "string"}, "file": {"type": "string"},
            "line": {"type": "integer", "minimum": 0}
        }
    })
}

/// An event as a `foxglove.Log` message at `time_ns`: trips, refusals and failures are warnings.
pub(crate) fn log_message(event: &serde_json::Value, time_ns: u64) -> serde_json::Value {
    let kind = event["kind"].as_str().unwrap_or("event");
    let body = &event["body"];
    let warning =
        matches!(kind, "tripped" | "archive_failed" | "queue_paused" | "error" | "core_restarted" | "overrun_burst");
    let detail = match kind {
        "gains_applied" => format!("gains changed at {:.3} s: {}", body["t_s"].as_f64().unwrap_or(0.0), body["gains"]),
        "tripped" => format!("tripped: {}", body["trip"]),
        "experiment_ended" => format!("ended: {}", body["reason"].as_str().unwrap_or("?")),
        "preflight" => format!("pre-flight verdict {}", body["verdict"].as_str().unwrap_or("?")),
        _ => body.to_string(),
    };
    json!({
        "timestamp": {"sec": time_ns / 1_000_000_000, "nsec": time_ns % 1_000_000_000},
        "level": if warning { 3 } else { 2 },
        "message": format!("{kind}: {detail}"),
        "name": "muscle_lab", "file": "", "line": 0
    })
}

pub(crate) fn sample_schema() -> serde_json::Value {
    let number = json!({"type": "number"});
    let mut properties = serde_json::Map::new();
    for name in crate::archive::COLUMNS {
        properties.insert(name.to_string(), number.clone());
    }
    json!({"title": "rt_core::experiment::Sample", "description": "One tick of a Muscle Lab run, SI units",
           "type": "object", "properties": properties, "required": crate::archive::COLUMNS})
}

pub(crate) fn start_ns(run: &RunRecord) -> u64 {
    let started = run.started_at.as_deref().unwrap_or(&run.created_at);
    time::OffsetDateTime::parse(started, &time::format_description::well_known::Rfc3339)
        .map(|t| t.unix_timestamp_nanos().max(0) as u64)
        .unwrap_or(0)
}

/// Streams a run as MCAP into `tx`. Runs on a blocking thread; reads the archive chunk by chunk.
pub fn write_run(
    archive: Archive,
    run: RunRecord,
    events: Vec<serde_json::Value>,
    body: BlockingBodyWriter,
) -> anyhow::Result<()> {
    let handle = tokio::runtime::Handle::current();
    let sink = NoSeek::new(body);
    let mut writer = WriteOptions::new()
        .profile("")
        .library(concat!("muscle-lab/", env!("CARGO_PKG_VERSION")))
        .disable_seeking(true)
        .create(sink)?;
    let schema = serde_json::to_vec(&sample_schema())?;
    let sample_schema_id = writer.add_schema("muscle_lab.Sample", "jsonschema", &schema)?;
    let samples_channel = writer.add_channel(sample_schema_id, SAMPLES_TOPIC, "json", &BTreeMap::new())?;
    let event_schema = serde_json::to_vec(&json!({"title": "muscle_lab.Event", "type": "object"}))?;
    let event_schema_id = writer.add_schema("muscle_lab.Event", "jsonschema", &event_schema)?;
    let events_channel = writer.add_channel(event_schema_id, EVENTS_TOPIC, "json", &BTreeMap::new())?;
    let log_schema_id = writer.add_schema("foxglove.Log", "jsonschema", &serde_json::to_vec(&log_schema())?)?;
    let log_channel = writer.add_channel(log_schema_id, LOG_TOPIC, "json", &BTreeMap::new())?;

    let start = start_ns(&run);
    let mut after = -1i64;
    let mut sequence = 0u32;
    while let Some(chunk) = handle.block_on(archive.sample_chunk_after(run.id, after))? {
        for s in &chunk {
            let data = serde_json::to_vec(s)?; // the Sample's own fields, as the schema names them
            let time = start + (s.t_s * 1e9).round() as u64;
            writer.write_to_known_channel(
                &MessageHeader { channel_id: samples_channel, sequence, log_time: time, publish_time: time },
                &data,
            )?;
            sequence = sequence.wrapping_add(1);
        }
        after = chunk.last().map_or(after, |s| s.seq as i64);
    }
    for (i, event) in events.iter().enumerate() {
        let at = event["at"]
            .as_str()
            .and_then(|a| time::OffsetDateTime::parse(a, &time::format_description::well_known::Rfc3339).ok());
        let time = at.map_or(start, |t| t.unix_timestamp_nanos().max(0) as u64);
        let data = serde_json::to_vec(event)?;
        writer.write_to_known_channel(
            &MessageHeader { channel_id: events_channel, sequence: i as u32, log_time: time, publish_time: time },
            &data,
        )?;
        let log = serde_json::to_vec(&log_message(event, time))?;
        writer.write_to_known_channel(
            &MessageHeader { channel_id: log_channel, sequence: i as u32, log_time: time, publish_time: time },
            &log,
        )?;
    }
    // The gains the run started with and every change, for a layout to show what changed when.
    let changes: Vec<serde_json::Value> = events
        .iter()
        .filter(|e| e["kind"] == "gains_applied")
        .map(|e| json!({"t_s": e["body"]["t_s"], "gains": e["body"]["gains"]}))
        .collect();
    let metadata = |name: &str, pairs: Vec<(&str, String)>| mcap::records::Metadata {
        name: name.to_string(),
        metadata: pairs.into_iter().map(|(k, v)| (k.to_string(), v)).collect(),
    };
    writer.write_metadata(&metadata(
        "experiment",
        vec![
            ("run_id", run.id.to_string()),
            ("description", run.spec.to_string()),
            ("muscle", run.muscle.clone()),
            ("mode", run.mode.clone()),
            ("status", serde_json::to_value(run.status)?.as_str().unwrap_or_default().to_string()),
            ("software_version", run.software_version.clone()),
            ("git_commit", run.git_commit.clone().unwrap_or_default()),
            ("core_version", run.core_version.clone().unwrap_or_default()),
            ("rig_file_sha256", run.rig_file_sha256.clone().unwrap_or_default()),
        ],
    ))?;
    writer.write_metadata(&metadata(
        "metrics",
        vec![("metrics", run.metrics.to_string()), ("identification", run.identification.to_string())],
    ))?;
    writer.write_metadata(&metadata(
        "gains",
        vec![
            ("initial", run.spec["controller"].to_string()),
            ("changes", serde_json::Value::Array(changes).to_string()),
        ],
    ))?;
    writer.finish()?;
    let mut sink = writer.into_inner();
    sink.flush()?;
    Ok(())
}
