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
    // Both held records arrive, each on its own retry: the change, and its pre-flight check beside
    // the launch's.
    let checks = |run: &serde_json::Value| {
        run["events"].as_array().map_or(0, |e| e.iter().filter(|e| e["kind"] == "preflight").count())
    };
    let run = server
        .poll(&admin, &format!("/api/v1/runs/{run_id}"), Duration::from_secs(10), |r| {
            r["gain_history"].as_array().is_some_and(|h| !h.is_empty()) && checks(r) == 2
        })
        .await;
    let change = &run["gain_history"][0];
    assert_eq!((&change["gains"]["kp"], &change["gains"]["ki"]), (&json!(60.0), &json!(900.0)), "{run}");
    assert_eq!(checks(&run), 2, "{run}");
    let (status, _) = server.post_json(&admin, "/api/v1/rigs/sim/stop", json!({})).await;
    assert!(status.is_success());
}

/// The sequence numbers in a CSV (a download or a spill file) with a `seq` column.
fn seqs_in_csv(text: &str) -> Vec<u64> {
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let Some(column) = header.iter().position(|c| *c == "seq") else { return Vec::new() };
    lines.map(|l| l.split(',').nth(column).and_then(|v| v.parse::<f64>().ok()).expect("a seq") as u64).collect()
}

/// Every sample the core produced, once: `archived` and `spilled` together are 0, 1, … `produced - 1`.
fn assert_every_sample_once(archived: &[u64], spilled: &[u64], produced: u64) {
    let mut all: Vec<u64> = archived.iter().chain(spilled).copied().collect();
    all.sort_unstable();
    let unique = all.windows(2).all(|w| w[0] != w[1]);
    assert!(unique, "no sample is both archived and spilled");
    assert_eq!(all.len() as u64, produced, "{} archived + {} spilled = produced", archived.len(), spilled.len());
    assert!(all.iter().enumerate().all(|(i, s)| *s == i as u64), "no gap");
}

/// The archived samples' sequence numbers of run `id` (its CSV download).
async fn archived_seqs(server: &Server, client: &reqwest::Client, id: i64) -> Vec<u64> {
    let csv = client.get(server.url(&format!("/api/v1/runs/{id}/samples?format=csv"))).send().await.unwrap();
    assert_eq!(csv.status(), 200);
    seqs_in_csv(&csv.text().await.unwrap())
}

/// How many samples the core said it produced for the run (its `experiment_ended` event).
fn produced(run: &serde_json::Value) -> u64 {
    let events = run["events"].as_array().expect("events");
    let ended = events.iter().find(|e| e["kind"] == "experiment_ended").unwrap_or_else(|| panic!("{events:?}"));
    ended["body"]["samples"].as_u64().unwrap_or_else(|| panic!("{ended}"))
}

/// A disk that fills to the last byte in the middle of a run: the run stops `aborted` /
/// `archive_failed` and is closed (its spill file had its room kept from launch, the archive's
/// reserve lets the close in), and not one sample is lost — the archived and the spilled make
/// exactly what the core produced; the next start imports the spilled ones into the archive.
#[tokio::test]
async fn a_disk_that_fills_mid_run_loses_no_sample_and_the_run_is_closed() {
    if !system_tests::may_mount() {
        return;
    }
    let disk = system_tests::SmallDisk::mount(64);
    let data = disk.dir.path().join("data");
    let mut server = Server::start_in_with_args(&data, &["--disk-reserve-mib", "0"]);
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let body = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 40});
    let (status, created) = server.post_json(&admin, "/api/v1/experiments", body).await;
    assert!(status.is_success(), "{created}");
    let id = created["run_id"].as_i64().unwrap();
    server.poll(&admin, "/api/v1/rigs/sim", Duration::from_secs(10), |r| r["running_run"] == id).await;
    tokio::time::sleep(Duration::from_secs(3)).await;
    disk.fill();

    let run = server.wait_for_run(&admin, id, Duration::from_secs(30)).await;
    assert_eq!((&run["status"], &run["end_reason"]), (&json!("aborted"), &json!("archive_failed")), "{run}");
    assert!(run["ended_at"].is_string(), "the run is closed: {run}");
    let rig = server.get_json(&admin, "/api/v1/rigs/sim").await;
    assert_eq!(rig["running_run"], serde_json::Value::Null, "{rig}");
    let failed = run["events"].as_array().unwrap().iter().find(|e| e["kind"] == "archive_failed").cloned();
    let failed = failed.unwrap_or_else(|| panic!("an archive_failed event: {run}"));
    assert_eq!(failed["body"]["spill_written"], true, "{failed}");
    let spill_file = failed["body"]["spill_file"].as_str().unwrap().to_string();
    assert!(spill_file.starts_with(data.to_str().unwrap()), "{spill_file}");

    let produced = produced(&run);
    let archived = archived_seqs(&server, &admin, id).await;
    let spilled = seqs_in_csv(&std::fs::read_to_string(&spill_file).unwrap());
    assert_eq!(archived.len() as i64, run["sample_count"].as_i64().unwrap(), "{run}");
    assert_every_sample_once(&archived, &spilled, produced);
    assert!(archived.len() > 2000 && spilled.len() > 1000, "{} archived, {} spilled", archived.len(), spilled.len());
    eprintln!(
        "FIGURE disk full mid-run: produced {produced}, archived {}, spilled {} (to {spill_file}), lost {}",
        archived.len(),
        spilled.len(),
        produced as usize - archived.len() - spilled.len()
    );
    // Room again, and a restart: the spilled samples are imported and the spill file goes.
    disk.free();
    assert!(server.terminate(Duration::from_secs(20)).success());
    let server = Server::start_in_with_args(&data, &["--disk-reserve-mib", "0"]);
    let admin = server.client();
    let run = server.get_json(&admin, &format!("/api/v1/runs/{id}")).await;
    assert_eq!(run["sample_count"].as_u64(), Some(produced), "{run}");
    assert_every_sample_once(&archived_seqs(&server, &admin, id).await, &[], produced);
    assert!(run["events"].as_array().unwrap().iter().any(|e| e["kind"] == "spill_imported"), "{run}");
    assert!(!std::path::Path::new(&spill_file).exists(), "the imported spill file is gone");
}

/// Makes the archive refuse what a full disk refuses, through SQLite from outside the server:
/// every new sample chunk, and with `close` every run's close.
fn archive_refuses(data_dir: &std::path::Path, close: bool) {
    let mut sql = "CREATE TRIGGER refuse_samples BEFORE INSERT ON sample_chunks BEGIN SELECT RAISE(ABORT, 'disk full (test)'); END;"
        .to_string();
    if close {
        sql += "CREATE TRIGGER refuse_close BEFORE UPDATE OF ended_at ON runs BEGIN SELECT RAISE(ABORT, 'disk full (test)'); END;";
    }
    sqlite(data_dir, &sql);
}

fn sqlite(data_dir: &std::path::Path, sql: &str) {
    let status = Command::new("python3")
        .args(["-c", "import sqlite3, sys; c = sqlite3.connect(sys.argv[1], timeout=10); c.executescript(sys.argv[2]); c.commit()"])
        .arg(data_dir.join("archive.sqlite"))
        .arg(sql)
        .status()
        .expect("python3 runs");
    assert!(status.success(), "{sql}");
}

/// When the archive takes neither the samples nor the close, the close waits in its record in the
/// spill folder: the rig is at rest at once, the close is retried, and a server killed meanwhile
/// applies it at its next start (the run ends `aborted`/`archive_failed` as it ended, not
/// `interrupted`), with every sample archived or imported from the spill file.
#[tokio::test]
async fn a_close_the_archive_refuses_waits_in_the_spill_folder_and_the_next_start_applies_it() {
    let data = tempfile::tempdir().unwrap();
    let mut server = Server::start_in_with_args(data.path(), &[]);
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let body = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 30});
    let (status, created) = server.post_json(&admin, "/api/v1/experiments", body).await;
    assert!(status.is_success(), "{created}");
    let id = created["run_id"].as_i64().unwrap();
    server.poll(&admin, "/api/v1/rigs/sim", Duration::from_secs(10), |r| r["running_run"] == id).await;
    tokio::time::sleep(Duration::from_secs(1)).await;
    archive_refuses(data.path(), true);

    // Stopped after the 2 s grace; the rig is at rest though the archive still says running.
    server.poll(&admin, "/api/v1/rigs/sim", Duration::from_secs(10), |r| r["running_run"].is_null()).await;
    let close_file = data.path().join(format!("spill/run-{id}-close.json"));
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    let record: serde_json::Value = loop {
        let text = std::fs::read(&close_file).unwrap_or_default();
        if let Ok(record) = serde_json::from_slice(&text) {
            break record;
        }
        assert!(std::time::Instant::now() < deadline, "no close record in {}", close_file.display());
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!((&record["status"], &record["end_reason"]), (&json!("aborted"), &json!("archive_failed")), "{record}");
    let still = server.get_json(&admin, &format!("/api/v1/runs/{id}")).await;
    assert_eq!(still["status"], "running", "the archive refused the close: {still}");
    let spill_file = data.path().join(format!("spill/run-{id}-samples.csv"));
    let spilled = seqs_in_csv(&std::fs::read_to_string(&spill_file).unwrap());

    // Killed while the close waits; the archive takes writes again before the next start.
    server.kill();
    sqlite(data.path(), "DROP TRIGGER refuse_samples; DROP TRIGGER refuse_close;");
    let server = Server::start_in_with_args(data.path(), &[]);
    let admin = server.client();
    let run = server.get_json(&admin, &format!("/api/v1/runs/{id}")).await;
    assert_eq!((&run["status"], &run["end_reason"]), (&json!("aborted"), &json!("archive_failed")), "{run}");
    assert_eq!(run["ended_at"], record["ended_at"], "it ended when it ended, not at the restart");
    let produced = produced(&run);
    assert_every_sample_once(&archived_seqs(&server, &admin, id).await, &[], produced);
    assert!(!spilled.is_empty() && spilled.len() < produced as usize, "{} of {produced} spilled", spilled.len());
    assert!(!close_file.exists() && !spill_file.exists(), "both applied, both gone");
}

/// A realtime run keeps room for all its samples outside the archive from its launch to its end
/// (`--spill-dir`, here another small disk): a run whose samples would not fit there is refused
/// before it starts (507), one that fits holds its room while it runs and gives it all back when
/// it ends with nothing spilled.
#[tokio::test]
async fn a_run_keeps_room_for_its_samples_from_launch_to_end_or_is_refused_up_front() {
    use std::os::unix::fs::MetadataExt;
    if !system_tests::may_mount() {
        return;
    }
    let spill_disk = system_tests::SmallDisk::mount(16);
    let data = tempfile::tempdir().unwrap();
    let spill_dir = spill_disk.dir.path().to_str().unwrap();
    let server = Server::start_in_with_args(data.path(), &["--spill-dir", spill_dir]);
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let step = |duration_s: f64| {
        json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
               "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": duration_s})
    };
    // 60 s at 1 kHz: room for 60,000 samples is about 21 MB, more than the 16 MiB disk.
    let (status, problem) = server.post_json(&admin, "/api/v1/experiments", step(60.0)).await;
    assert_eq!(status, 507, "{problem}");
    let detail = problem["detail"].as_str().unwrap_or_default();
    assert!(detail.contains(spill_dir) && detail.contains("--spill-dir"), "{problem}");
    assert_eq!(server.get_json(&admin, "/api/v1/runs").await["total"], 0, "nothing was recorded");

    let (status, created) = server.post_json(&admin, "/api/v1/experiments", step(6.0)).await;
    assert!(status.is_success(), "{created}");
    let id = created["run_id"].as_i64().unwrap();
    let spill_file = spill_disk.dir.path().join(format!("run-{id}-samples.csv"));
    let metadata = std::fs::metadata(&spill_file).expect("the run's spill file");
    let kept = metadata.blocks() * 512;
    assert!(kept >= 6000 * 300, "room for 6,000 samples is kept: {kept} bytes");
    // The lab's data, like the archive: the owner's alone.
    assert_eq!(metadata.mode() & 0o777, 0o600);
    assert_eq!(std::fs::metadata(spill_disk.dir.path()).unwrap().mode() & 0o777, 0o700);
    let run = server.wait_for_run(&admin, id, Duration::from_secs(30)).await;
    assert_eq!(run["status"], "completed", "{run}");
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    while spill_file.exists() {
        assert!(std::time::Instant::now() < deadline, "the room is given back at the run's end");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(std::fs::read_dir(spill_disk.dir.path()).unwrap().count(), 0, "nothing is left in the spill folder");
}
