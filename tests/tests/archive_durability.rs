//! The archive keeps what it is given, whatever happens around it: one server per data folder
//! (a second one is refused before it touches anything).

use std::process::Command;
use std::time::Duration;

use serde_json::json;
use system_tests::{Server, binary};

#[tokio::test]
async fn a_second_server_on_the_same_data_folder_is_refused_and_leaves_the_first_ones_run_alone() {
    let data = tempfile::tempdir().unwrap();
    let first = Server::start_in_with_args(data.path(), &[]);
    let admin = first.client();
    first.wait_for_rig(&admin).await;
    let body = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 4});
    let (status, created) = first.post_json(&admin, "/api/v1/experiments", body).await;
    assert!(status.is_success(), "{created}");
    let run_id = created["run_id"].as_i64().unwrap();
    first.poll(&admin, "/api/v1/rigs/sim", Duration::from_secs(10), |r| r["running_run"] == run_id).await;
    let queue_before = first.get_json(&admin, "/api/v1/rigs/sim/queue").await;

    let second = Command::new(binary("muscle-lab"))
        .arg("--data-dir")
        .arg(data.path())
        .args(["--bind", "127.0.0.1:0"])
        .output()
        .expect("the second server runs");
    let said = String::from_utf8_lossy(&second.stderr);
    assert_eq!(second.status.code(), Some(2), "{said}");
    let expected = format!("data folder {} is in use by pid {}", data.path().display(), first.child.id());
    assert!(said.contains(&expected), "{said}");

    // The first server's run went on to its end, recorded as it happened, its queue untouched.
    let run = first.wait_for_run(&admin, run_id, Duration::from_secs(20)).await;
    assert_eq!(run["status"], "completed", "{run}");
    let rig = first.get_json(&admin, "/api/v1/rigs/sim").await;
    assert_eq!(rig["connected"], true, "its core's socket is still its own: {rig}");
    assert_eq!(first.get_json(&admin, "/api/v1/rigs/sim/queue").await["state"], queue_before["state"]);
}

/// The SHA-256 of a run's samples as CSV, and the run's record.
async fn run_digest(server: &Server, client: &reqwest::Client, id: i64) -> (String, serde_json::Value) {
    use sha2::{Digest, Sha256};
    let csv = client.get(server.url(&format!("/api/v1/runs/{id}/samples?format=csv"))).send().await.unwrap();
    assert_eq!(csv.status(), 200);
    let body = csv.bytes().await.unwrap();
    let digest = Sha256::digest(&body).iter().map(|b| format!("{b:02x}")).collect();
    (digest, server.get_json(client, &format!("/api/v1/runs/{id}")).await)
}

/// A clean stop (SIGTERM) checkpoints the WAL into `archive.sqlite` and closes it: a backup or
/// clean-up that then deletes `archive.sqlite-wal` loses nothing, not a chunk, not a status.
#[tokio::test]
async fn after_a_sigterm_the_archive_file_alone_holds_every_run_sample_for_sample() {
    let data = tempfile::tempdir().unwrap();
    let mut server = Server::start_in_with_args(data.path(), &[]);
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let step = |duration_s: f64| {
        json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
               "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": duration_s})
    };
    let done = server.run_to_end(&admin, step(2.0), Duration::from_secs(30)).await;
    let done_id = done["id"].as_i64().unwrap();
    let (done_digest, _) = run_digest(&server, &admin, done_id).await;
    // A second run is going when the server is told to stop.
    let (status, created) = server.post_json(&admin, "/api/v1/experiments", step(30.0)).await;
    assert!(status.is_success(), "{created}");
    let cut_id = created["run_id"].as_i64().unwrap();
    server.poll(&admin, "/api/v1/rigs/sim", Duration::from_secs(10), |r| r["running_run"] == cut_id).await;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let exit = server.terminate(Duration::from_secs(20));
    assert!(exit.success(), "a clean stop: {exit}");

    let wal = data.path().join("archive.sqlite-wal");
    let wal_len = std::fs::metadata(&wal).map(|m| m.len()).unwrap_or(0);
    assert_eq!(wal_len, 0, "the WAL was checkpointed into the archive and truncated");
    let _ = std::fs::remove_file(&wal);
    let _ = std::fs::remove_file(data.path().join("archive.sqlite-shm"));

    let server = Server::start_in_with_args(data.path(), &[]);
    let admin = server.client();
    let (digest, run) = run_digest(&server, &admin, done_id).await;
    assert_eq!(run["status"], "completed", "{run}");
    assert_eq!(digest, done_digest, "the completed run reads back byte for byte");
    // The cut run was closed by the stop itself (not left running for a restart to interrupt),
    // and every sample it counted is there.
    let (_, cut) = run_digest(&server, &admin, cut_id).await;
    assert_eq!(
        (cut["status"].as_str(), cut["end_reason"].as_str()),
        (Some("interrupted"), Some("core_shutdown")),
        "{cut}"
    );
    assert!(cut["ended_at"].is_string(), "{cut}");
    let counted = cut["sample_count"].as_i64().unwrap();
    let csv = admin.get(server.url(&format!("/api/v1/runs/{cut_id}/samples?format=csv"))).send().await.unwrap();
    let rows = csv.text().await.unwrap().lines().count() as i64 - 1;
    assert_eq!(rows, counted, "{cut}");
    assert!(counted > 1000, "the 1.5 s it ran: {counted}");
}

/// A closed run is checkpointed into `archive.sqlite`: what a power cut leaves (the database file,
/// without the WAL's unsynced tail) already holds it, completed, every sample.
#[tokio::test]
async fn a_closed_run_is_in_the_database_file_itself_not_only_in_the_wal() {
    let data = tempfile::tempdir().unwrap();
    let server = Server::start_in_with_args(data.path(), &[]);
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let body = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1.5});
    let run = server.run_to_end(&admin, body, Duration::from_secs(30)).await;
    let (id, samples) = (run["id"].as_i64().unwrap(), run["sample_count"].as_i64().unwrap());
    // The file alone, as if the WAL were lost; copied while the server runs, so a copy caught in
    // the middle of the checkpoint's writes is taken again.
    let copy = data.path().join("power-cut.sqlite");
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    let found = loop {
        std::fs::copy(data.path().join("archive.sqlite"), &copy).unwrap();
        let url = format!("sqlite://{}?mode=ro&immutable=1", copy.display());
        let read = async {
            let pool = sqlx::SqlitePool::connect(&url).await?;
            let row: Option<(String, i64)> = sqlx::query_as(
                "SELECT r.status, (SELECT COALESCE(SUM(count), 0) FROM sample_chunks WHERE run_id = r.id) FROM runs r WHERE r.id = ?",
            )
            .bind(id)
            .fetch_optional(&pool)
            .await?;
            pool.close().await;
            Ok::<_, sqlx::Error>(row)
        };
        match read.await {
            Ok(Some(row)) if row.0 == "completed" && row.1 == samples => break row,
            other if std::time::Instant::now() > deadline => panic!("the database file alone holds {other:?}"),
            _ => tokio::time::sleep(Duration::from_millis(200)).await,
        }
    };
    assert_eq!(found, ("completed".to_string(), samples));
}

/// A gain change the core acknowledged is a success even when the archive refuses its record
/// (here a trigger stands for a full disk): the reply says so in `warnings`, and the change
/// reaches the run's `gain_history` once the archive takes writes again.
#[tokio::test]
async fn an_acknowledged_gain_change_the_archive_refuses_answers_200_and_reaches_the_gain_history_later() {
    let data = tempfile::tempdir().unwrap();
    let server = Server::start_in_with_args(data.path(), &[]);
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let body = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 30});
    let (status, created) = server.post_json(&admin, "/api/v1/experiments", body).await;
    assert!(status.is_success(), "{created}");
    let run_id = created["run_id"].as_i64().unwrap();
    server.poll(&admin, "/api/v1/rigs/sim", Duration::from_secs(10), |r| r["running_run"] == run_id).await;

    let url = format!("sqlite://{}", data.path().join("archive.sqlite").display());
    let archive = sqlx::SqlitePool::connect(&url).await.expect("the archive opens beside the server");
    sqlx::query(
        "CREATE TRIGGER full_disk BEFORE INSERT ON events WHEN NEW.kind IN ('gains_applied', 'preflight')
         BEGIN SELECT RAISE(ABORT, 'database or disk is full'); END",
    )
    .execute(&archive)
    .await
    .unwrap();
    let (status, changed) =
        server.put_json(&admin, "/api/v1/rigs/sim/gains", json!({"kind": "pi", "kp": 60, "ki": 900})).await;
    assert_eq!((status.as_u16(), &changed["acknowledged"]), (200, &json!(true)), "{changed}");
    let warnings = changed["warnings"].as_array().cloned().unwrap_or_default();
    assert_eq!(warnings.len(), 2, "the change's record and its pre-flight check wait: {changed}");
    assert!(warnings[0].as_str().unwrap().contains("disk is full"), "{changed}");
    let run = server.get_json(&admin, &format!("/api/v1/runs/{run_id}")).await;
    assert_eq!(run["gain_history"], json!([]), "not recorded yet: {run}");

    sqlx::query("DROP TRIGGER full_disk").execute(&archive).await.unwrap();
    let run = server
        .poll(&admin, &format!("/api/v1/runs/{run_id}"), Duration::from_secs(10), |r| {
            r["gain_history"].as_array().is_some_and(|h| !h.is_empty())
        })
        .await;
    let change = &run["gain_history"][0];
    assert_eq!((&change["gains"]["kp"], &change["gains"]["ki"]), (&json!(60.0), &json!(900.0)), "{run}");
    // The launch's pre-flight check and the change's, which waited with it.
    let checks = run["events"].as_array().unwrap().iter().filter(|e| e["kind"] == "preflight").count();
    assert_eq!(checks, 2, "{run}");
    let (status, _) = server.post_json(&admin, "/api/v1/rigs/sim/stop", json!({})).await;
    assert!(status.is_success());
}
