//! Backup and restore while running: `muscle-lab backup DEST` beside a server that archives a live
//! run, `muscle-lab restore SRC` into a fresh folder, and every run completed in the backup reads
//! back sample for sample; what either command refuses (exit code 2) leaves everything as it was.

use std::path::Path;
use std::process::{Command, Output};
use std::time::Duration;

use serde_json::{Value, json};
use sha2::{Digest, Sha256};
use system_tests::{Server, binary};

fn muscle_lab(data_dir: &Path, args: &[&str], paths: &[&Path]) -> Output {
    Command::new(binary("muscle-lab"))
        .arg("--data-dir")
        .arg(data_dir)
        .args(args)
        .args(paths)
        .env("RUST_LOG", "warn")
        .output()
        .expect("muscle-lab runs")
}

fn sha256(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// The names in a folder, sorted.
fn listing(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> =
        std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    names
}

/// SHA-256 of run `id`'s samples as the server's CSV export serves them.
async fn samples_sha256(server: &Server, client: &reqwest::Client, id: i64) -> String {
    let response = client.get(server.url(&format!("/api/v1/runs/{id}/samples?format=csv"))).send().await.unwrap();
    assert_eq!(response.status(), 200, "run {id}'s samples");
    sha256(&response.bytes().await.unwrap())
}

fn step(duration_s: f64) -> Value {
    json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": duration_s})
}

#[tokio::test]
async fn a_backup_taken_during_a_live_run_restores_into_a_fresh_folder_with_every_completed_run_identical() {
    let source_dir = tempfile::tempdir().unwrap();
    let source = Server::start_in_with_args(source_dir.path(), &[]);
    let admin = source.client();
    source.wait_for_rig(&admin).await;
    for _ in 0..2 {
        let run = source.run_to_end(&admin, step(2.0), Duration::from_secs(30)).await;
        assert_eq!(run["status"], "completed", "{}", source.explain(&admin, &run).await);
    }

    // A 10 s run, being archived while the backup is taken.
    let (status, created) = source.post_json(&admin, "/api/v1/experiments", step(10.0)).await;
    assert!(status.is_success(), "{created}");
    let live = created["run_id"].as_i64().unwrap();
    source
        .poll(&admin, &format!("/api/v1/runs/{live}"), Duration::from_secs(10), |r| {
            r["status"] == "running" && r["sample_count"].as_i64().unwrap_or(0) > 1000
        })
        .await;
    let backups = tempfile::tempdir().unwrap();
    let dest = backups.path().join("lab.sqlite");
    let out = muscle_lab(source_dir.path(), &["backup"], &[&dest]);
    assert!(out.status.success(), "backup: {}", String::from_utf8_lossy(&out.stderr));
    let line: Value = serde_json::from_slice(&out.stdout).expect("one JSON line");
    assert_eq!(line["backup"], dest.to_str().unwrap(), "{line}");
    assert_eq!(line["runs"], 3, "{line}");
    assert_eq!(line["bytes"].as_u64(), Some(std::fs::metadata(&dest).unwrap().len()), "{line}");
    assert!(line["seconds"].as_f64().is_some_and(|s| s >= 0.0), "{line}");
    eprintln!("FIGURE backup during a live run: {line}");
    assert!(!backups.path().join("lab.sqlite.partial").exists(), "no partial file is left");
    let during = source.get_json(&admin, &format!("/api/v1/runs/{live}")).await;
    assert_eq!(during["status"], "running", "the backup was taken while the run was archived: {during}");

    // An existing destination is refused and left as it was.
    let before = sha256(&std::fs::read(&dest).unwrap());
    let again = muscle_lab(source_dir.path(), &["backup"], &[&dest]);
    let said = String::from_utf8_lossy(&again.stderr);
    assert_eq!(again.status.code(), Some(2), "{said}");
    assert!(said.contains("exists"), "{said}");
    assert_eq!(sha256(&std::fs::read(&dest).unwrap()), before);

    // A restore into the folder a server serves is refused before it touches anything.
    let archive_before = listing(source_dir.path());
    let busy = muscle_lab(source_dir.path(), &["restore", "--force"], &[&dest]);
    let said = String::from_utf8_lossy(&busy.stderr);
    assert_eq!(busy.status.code(), Some(2), "{said}");
    assert!(said.contains(&format!("is in use by pid {}", source.child.id())), "{said}");
    assert_eq!(listing(source_dir.path()), archive_before);

    // A file that is not an archive is refused and the folder stays untouched.
    let target_dir = tempfile::tempdir().unwrap();
    let text = backups.path().join("notes.txt");
    std::fs::write(&text, "not an archive\n").unwrap();
    let refused = muscle_lab(target_dir.path(), &["restore"], &[&text]);
    let said = String::from_utf8_lossy(&refused.stderr);
    assert_eq!(refused.status.code(), Some(2), "{said}");
    assert!(said.contains("is not a Muscle Lab archive"), "{said}");
    assert!(listing(target_dir.path()).is_empty(), "{:?}", listing(target_dir.path()));

    // The backup restores into the fresh folder, with no server on it; then one starts there.
    let restored = muscle_lab(target_dir.path(), &["restore"], &[&dest]);
    assert!(restored.status.success(), "restore: {}", String::from_utf8_lossy(&restored.stderr));
    let line: Value = serde_json::from_slice(&restored.stdout).expect("one JSON line");
    assert_eq!((&line["restored"], &line["runs"]), (&json!(dest.to_str().unwrap()), &json!(3)), "{line}");
    let target = Server::start_in_with_args(target_dir.path(), &[]);
    let copy = target.client();

    let list = target.get_json(&copy, "/api/v1/runs?status=completed&limit=100").await;
    let completed: Vec<i64> = list["runs"].as_array().unwrap().iter().map(|r| r["id"].as_i64().unwrap()).collect();
    assert_eq!(completed.len(), 2, "the two runs completed before the backup: {list}");
    for id in completed {
        let (original, restored) = (
            source.get_json(&admin, &format!("/api/v1/runs/{id}")).await,
            target.get_json(&copy, &format!("/api/v1/runs/{id}")).await,
        );
        assert!(original["sample_count"].as_i64().unwrap() > 1000, "{original}");
        for field in ["status", "sample_count", "metrics", "spec", "started_at", "ended_at", "events"] {
            assert_eq!(original[field], restored[field], "run {id}'s {field}");
        }
        assert_eq!(
            samples_sha256(&source, &admin, id).await,
            samples_sha256(&target, &copy, id).await,
            "run {id} reads back sample for sample"
        );
    }
    // The run that was live at the backup is what was archived by then, closed by the restored
    // server's start like any run a server left running.
    let partial = target.get_json(&copy, &format!("/api/v1/runs/{live}")).await;
    assert_eq!(
        (partial["status"].as_str(), partial["end_reason"].as_str()),
        (Some("interrupted"), Some("server_restarted")),
        "{partial}"
    );
    assert!(partial["sample_count"].as_i64().unwrap() > 1000, "{partial}");
}
