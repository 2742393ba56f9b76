//! What a start does with what the last run of the server left outside the archive, before the
//! archive calls anything interrupted: the close records that waited in the spill folder are
//! applied (each run keeps the end it really had), and spilled samples are imported (only those the
//! archive lacks; a file goes once imported, and one the archive still refuses waits for the next
//! start).

use std::path::Path;

use crate::archive::Archive;
use rt_core::experiment::Sample;

use crate::spill::{CloseRecord, IMPORT_BATCH};

/// At start, before runs left open are called interrupted: closes each run whose close record
/// waited in the spill folder, as it ended. Returns the runs closed.
pub async fn apply_close_records(archive: &Archive) -> anyhow::Result<Vec<i64>> {
    let spill = archive.spill();
    spill.remove_stale_reservations();
    let mut closed = Vec::new();
    for (run_id, path) in spill.runs_with("-close.json") {
        let text = std::fs::read(&path).unwrap_or_default();
        if text.is_empty() {
            // Room for a close that was never needed (the process ended while the run ran).
            let _ = std::fs::remove_file(&path);
            continue;
        }
        let record: CloseRecord = match serde_json::from_slice(&text) {
            Ok(record) => record,
            Err(e) => {
                tracing::error!("{}: not a close record ({e}); left where it is", path.display());
                continue;
            }
        };
        if record.run_id != run_id {
            tracing::error!("{}: the record is of run {}; left where it is", path.display(), record.run_id);
            continue;
        }
        if archive.close_from_record(&record).await? {
            tracing::warn!("run {run_id}: closed from its close record in {}", path.display());
            closed.push(run_id);
        }
        let _ = std::fs::remove_file(&path);
    }
    Ok(closed)
}

/// At start, once every run is closed: imports each spill file's samples the archive lacks into
/// their run, then deletes the file. A file the archive will not take (still full) stays for the
/// next start. Returns (run, samples imported) for each file imported.
pub async fn import_spilled_samples(archive: &Archive) -> Vec<(i64, u64)> {
    let mut imported = Vec::new();
    for (run_id, path) in archive.spill().runs_with("-samples.csv") {
        match import_file(archive, run_id, &path).await {
            Ok(count) => {
                let _ = std::fs::remove_file(&path);
                if count > 0 {
                    let body = serde_json::json!({"kind": "spill_imported", "spill_file": path, "samples": count});
                    let _ = archive.add_event(Some(run_id), None, "spill_imported", &body).await;
                    tracing::warn!("run {run_id}: {count} spilled samples imported from {}", path.display());
                    imported.push((run_id, count));
                }
            }
            Err(e) => tracing::error!(
                "run {run_id}: importing its spilled samples from {} failed ({e:#}); the file stays for the next start",
                path.display()
            ),
        }
    }
    imported
}

async fn import_file(archive: &Archive, run_id: i64, path: &Path) -> anyhow::Result<u64> {
    use anyhow::Context;
    if std::fs::metadata(path)?.len() == 0 {
        return Ok(0);
    }
    anyhow::ensure!(archive.run(run_id).await?.is_some(), "the archive has no run {run_id}");
    let archived = archive.archived_seq_ranges(run_id).await?;
    // Sorted by first sequence number, so the one chunk that could hold `seq` is found by halving.
    let is_archived = |seq: u64| {
        let after = archived.partition_point(|(first, _)| *first <= seq);
        after > 0 && seq < archived[after - 1].0 + archived[after - 1].1
    };
    let mut rows = csv::Reader::from_path(path).context("opening it")?;
    let (mut batch, mut count) = (Vec::with_capacity(IMPORT_BATCH), 0u64);
    for (line, row) in rows.deserialize::<Sample>().enumerate() {
        match row {
            Ok(sample) if !is_archived(sample.seq) => batch.push(sample),
            Ok(_) => {}
            // A row cut short by a crash mid-write: the rows before it are whole.
            Err(e) => {
                tracing::warn!(
                    "{}: row {} is not a sample ({e}); the rows after it are skipped",
                    path.display(),
                    line + 2
                );
                break;
            }
        }
        if batch.len() == IMPORT_BATCH {
            archive.append_samples(run_id, &batch).await?;
            count += batch.len() as u64;
            batch.clear();
        }
    }
    archive.append_samples(run_id, &batch).await?;
    Ok(count + batch.len() as u64)
}
