//! An upgrade in place: today's server opens an archive the previous release (0.1.0 before
//! migration 0007) wrote, migrates it at start, and reads back every run, sample and account as
//! they were. `tests/fixtures/archive-0.1.0.sqlite` was written by that release's binary: a 1.5 s
//! realtime step (tagged, with notes), a simulated sine, and a token `fixture`.

use std::time::Duration;

use rt_core::units::{pa_to_psi, rad_to_deg};
use sha2::{Digest, Sha256};
use system_tests::{Server, client_with_token, workspace_root};

/// The fixture's API token (it is valid only in the fixture's copy of the archive).
const FIXTURE_TOKEN: &str = "mlt_4c2e4451cb96da7b98d19639db086e621eb1047a134d7727840b547d395d924b";

/// SHA-256 of each run's CSV export as the previous release served it.
const CSV_SHA256: [(i64, &str); 2] = [
    (1, "3d7244cf16a1a467d6d13c49543d39c3ebdd987c72535c50216e64467fd13b68"),
    (2, "11cfe9bddc448d35a084727b33f4338d12725937a7ab30c131d35301295d5b0f"),
];

#[tokio::test]
async fn an_archive_written_by_the_previous_release_opens_migrated_with_every_run_as_it_was() {
    let data = tempfile::tempdir().unwrap();
    std::fs::copy(workspace_root().join("tests/fixtures/archive-0.1.0.sqlite"), data.path().join("archive.sqlite"))
        .unwrap();
    let server = Server::start_in(data.path());
    let old = client_with_token(FIXTURE_TOKEN);

    let run = server.get_json(&old, "/api/v1/runs/1").await;
    assert_eq!(
        (run["status"].as_str(), run["sample_count"].as_i64(), run["launched_by"].as_str()),
        (Some("completed"), Some(1500), Some("token:fixture")),
        "{run}"
    );
    assert_eq!(run["notes"], "written by 0.1.0 before migration 0007", "{run}");
    assert_eq!(run["tags"], serde_json::json!(["fixture"]), "{run}");
    assert_eq!(run["metrics"]["settled"], true, "{run}");
    // What the old release did not record is null, not made up.
    assert!(run["git_commit"].is_null() && run["core_version"].is_null(), "{run}");
    let sim = server.get_json(&old, "/api/v1/runs/2").await;
    assert_eq!((sim["mode"].as_str(), sim["reference_kind"].as_str()), (Some("simulate"), Some("sine")), "{sim}");
    for (id, expected) in CSV_SHA256 {
        let csv = old.get(server.url(&format!("/api/v1/runs/{id}/samples?format=csv"))).send().await.unwrap();
        assert_eq!(csv.status(), 200);
        let digest: String = Sha256::digest(csv.bytes().await.unwrap()).iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(digest, expected, "run {id}'s samples read back byte for byte");
    }

    // The upgraded archive takes new runs, which record what produced them.
    let http = server.client();
    server.wait_for_rig(&http).await;
    let body = serde_json::json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
        "reference": {"kind": "step", "amplitude_deg": 2}, "duration_s": 0.5});
    let new = server.run_to_end(&http, body, Duration::from_secs(30)).await;
    assert_eq!(new["id"], 3, "{new}");
    assert!(new["git_commit"].is_string() && new["core_version"].is_string(), "{new}");
}

/// The previous releases archived an E-STOPped run as `stopped`, like a normal Stop; migration
/// 0009 makes it `tripped` (end reason `estop`), so `?status=tripped` finds every safety stop.
#[tokio::test]
async fn an_estopped_run_the_previous_release_called_stopped_reads_tripped_after_the_upgrade() {
    let data = tempfile::tempdir().unwrap();
    let archive = data.path().join("archive.sqlite");
    std::fs::copy(workspace_root().join("tests/fixtures/archive-0.1.0.sqlite"), &archive).unwrap();
    // As 0.1.0 recorded an E-STOP: run 1 ended `stopped` / `estop`.
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}", archive.display())).await.expect("the fixture opens");
    sqlx::query("UPDATE runs SET status = 'stopped', end_reason = 'estop' WHERE id = 1").execute(&pool).await.unwrap();
    pool.close().await;
    let server = Server::start_in(data.path());
    let old = client_with_token(FIXTURE_TOKEN);
    let run = server.get_json(&old, "/api/v1/runs/1").await;
    assert_eq!((run["status"].as_str(), run["end_reason"].as_str()), (Some("tripped"), Some("estop")), "{run}");
    let tripped = server.get_json(&old, "/api/v1/runs?status=tripped").await;
    let ids: Vec<i64> = tripped["runs"].as_array().unwrap().iter().filter_map(|r| r["id"].as_i64()).collect();
    assert_eq!(ids, vec![1], "{tripped}");
    // A run that completed stays completed.
    assert_eq!(server.get_json(&old, "/api/v1/runs/2").await["status"], "completed");
}

/// A stored SI value to the API's unit.
type ToApi = fn(f64) -> f64;

/// Each JSON series of `GET /runs/{id}/samples` as (name, its column in a stored chunk, the unit
/// conversion the API applies): chunks hold `rt_core::experiment::Sample`'s fields in SI as
/// little-endian f64 columns, in this storage order (server/src/archive.rs, `COLUMNS`).
const SERIES_FROM_COLUMN: [(&str, usize, ToApi); 14] = [
    ("t_s", 0, |v| v),
    ("theta_ref_deg", 1, rad_to_deg),
    ("theta_deg", 2, rad_to_deg),
    ("error_deg", 3, rad_to_deg),
    ("p1_cmd_psi", 4, pa_to_psi),
    ("p2_cmd_psi", 5, pa_to_psi),
    ("p1_psi", 6, pa_to_psi),
    ("p2_psi", 7, pa_to_psi),
    ("v1_volts", 8, |v| v),
    ("v2_volts", 9, |v| v),
    ("u_p_psi", 10, pa_to_psi),
    ("u_i_psi", 11, pa_to_psi),
    ("u_ff_psi", 12, pa_to_psi),
    ("seq", 13, |v| v),
];

/// A stored chunk: `(run_id, first_seq, count, data)`.
type Chunk = (i64, i64, i64, Vec<u8>);

/// Every stored chunk, in key order.
async fn chunks(archive: &std::path::Path) -> Vec<Chunk> {
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}", archive.display())).await.expect("the archive opens");
    let rows = sqlx::query_as("SELECT run_id, first_seq, count, data FROM sample_chunks ORDER BY run_id, first_seq")
        .fetch_all(&pool)
        .await
        .unwrap();
    pool.close().await;
    rows
}

/// Migration 0012 rebuilds `sample_chunks`, written WITHOUT ROWID until then (each ~112 KB chunk
/// inside its key's b-tree), as a rowid table with a unique index on its key. An archive whose
/// chunks the previous release wrote keeps every chunk byte for byte, and the API reads back every
/// sample of every run as the chunks hold it.
#[tokio::test]
async fn chunks_written_before_the_rowid_rebuild_read_back_every_sample_after_it() {
    let data = tempfile::tempdir().unwrap();
    let archive = data.path().join("archive.sqlite");
    std::fs::copy(workspace_root().join("tests/fixtures/archive-0.1.0.sqlite"), &archive).unwrap();
    let before = chunks(&archive).await;
    assert!(before.len() > 2 && before.iter().any(|c| c.1 > 0), "the fixture holds runs of several chunks");

    let mut server = Server::start_in(data.path());
    let old = client_with_token(FIXTURE_TOKEN);
    for run_id in [1, 2] {
        let got = server.get_json(&old, &format!("/api/v1/runs/{run_id}/samples")).await;
        let stored: Vec<&Chunk> = before.iter().filter(|c| c.0 == run_id).collect();
        let samples: i64 = stored.iter().map(|c| c.2).sum();
        assert_eq!(got["returned"].as_i64(), Some(samples), "run {run_id}: every sample");
        for (name, column, to_api) in SERIES_FROM_COLUMN {
            let expected: Vec<f64> = stored
                .iter()
                .flat_map(|(_, _, count, data)| {
                    let count = *count as usize;
                    (0..count).map(move |i| {
                        let at = (column * count + i) * 8;
                        to_api(f64::from_le_bytes(data[at..at + 8].try_into().unwrap()))
                    })
                })
                .collect();
            let served: Vec<f64> = got[name].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            assert!(served == expected, "run {run_id}'s {name} reads back as stored");
        }
    }
    server.terminate(Duration::from_secs(10));

    assert_eq!(chunks(&archive).await, before, "every chunk kept byte for byte");
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}", archive.display())).await.unwrap();
    let (sql,): (String,) =
        sqlx::query_as("SELECT sql FROM sqlite_master WHERE type = 'table' AND name = 'sample_chunks'")
            .fetch_one(&pool)
            .await
            .unwrap();
    assert!(!sql.to_uppercase().contains("WITHOUT ROWID"), "a rowid table now: {sql}");
    let key: Vec<(String,)> = sqlx::query_as(
        "SELECT ii.name FROM pragma_index_list('sample_chunks') il, pragma_index_info(il.name) ii
         WHERE il.\"unique\" = 1 ORDER BY ii.seqno",
    )
    .fetch_all(&pool)
    .await
    .unwrap();
    assert_eq!(key, vec![("run_id".to_string(),), ("first_seq".to_string(),)], "its key is a unique index");
    // The foreign key came through the rebuild: deleting a run deletes its chunks.
    sqlx::query("PRAGMA foreign_keys = ON").execute(&pool).await.unwrap();
    sqlx::query("DELETE FROM events WHERE run_id = 2").execute(&pool).await.unwrap();
    sqlx::query("DELETE FROM runs WHERE id = 2").execute(&pool).await.unwrap();
    let (left,): (i64,) =
        sqlx::query_as("SELECT count(*) FROM sample_chunks WHERE run_id = 2").fetch_one(&pool).await.unwrap();
    assert_eq!(left, 0, "ON DELETE CASCADE kept");
    pool.close().await;
}
