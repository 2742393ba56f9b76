//! An upgrade in place: today's server opens an archive the previous release (0.1.0 before
//! migration 0007) wrote, migrates it at start, and reads back every run, sample and account as
//! they were. `tests/fixtures/archive-0.1.0.sqlite` was written by that release's binary: a 1.5 s
//! realtime step (tagged, with notes), a simulated sine, and a token `fixture`.

use std::time::Duration;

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
