//! MCAP recordings of archived runs: `json` messages with `jsonschema` schemas, log times in
//! nanoseconds since the Unix epoch (run start + t), the description and metrics as metadata. Written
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

fn sample_schema() -> serde_json::Value {
    let number = json!({"type": "number"});
    let mut properties = serde_json::Map::new();
    for name in crate::archive::COLUMNS {
        properties.insert(name.to_string(), number.clone());
    }
    json!({"title": "rt_core::experiment::Sample", "description": "One tick of a Muscle Lab run, SI units",
           "type": "object", "properties": properties, "required": crate::archive::COLUMNS})
}

fn start_ns(run: &RunRecord) -> u64 {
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
    }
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
        ],
    ))?;
    writer.write_metadata(&metadata(
        "metrics",
        vec![("metrics", run.metrics.to_string()), ("identification", run.identification.to_string())],
    ))?;
    writer.finish()?;
    let mut sink = writer.into_inner();
    sink.flush()?;
    Ok(())
}
