//! Audit retention as an admin meets it: a server started with `--audit-retention-days 30` deletes
//! the audit rows older than 30 days itself (and says so in an `audit_pruned` row), keeps the rest;
//! a server without the flag deletes nothing; a retention of 0 days or of words is refused at start.

use std::path::Path;
use std::time::Duration;

use serde_json::Value;
use system_tests::{Server, binary, create_token};

/// A data folder whose archive (made and migrated by the real command line) holds two audit rows
/// dated 40 and 2 days ago, as a server that ran that long would have left them.
async fn archive_with_old_rows(data_dir: &Path) {
    create_token(data_dir, "setup", "admin");
    let url = format!("sqlite://{}", data_dir.join("archive.sqlite").display());
    let pool = sqlx::SqlitePool::connect(&url).await.expect("the archive opens");
    for (days, action) in [(40, "test_40_days_ago"), (2, "test_2_days_ago")] {
        let at = time::OffsetDateTime::now_utc() - time::Duration::days(days);
        let at = at.format(&time::format_description::well_known::Rfc3339).expect("formats");
        sqlx::query(
            "INSERT INTO audit (at, actor, role, via, action, method, path, status, outcome)
             VALUES (?, 'ana', 'operator', 'session', ?, 'POST', '/api/v1/experiments', 201, 'ok')",
        )
        .bind(at)
        .bind(action)
        .execute(&pool)
        .await
        .expect("an old row");
    }
    pool.close().await;
}

/// The actions of the server's whole audit log (as an admin reads it).
async fn actions(server: &Server) -> Vec<String> {
    let audit = server.get_json(&server.client(), "/api/v1/audit?limit=1000").await;
    let entries = audit["entries"].as_array().unwrap_or_else(|| panic!("{audit}"));
    entries.iter().filter_map(|e| e["action"].as_str().map(str::to_string)).collect()
}

#[tokio::test]
async fn the_server_deletes_audit_rows_older_than_its_retention_and_only_with_the_flag() {
    let data = tempfile::tempdir().expect("a temp dir");
    archive_with_old_rows(data.path()).await;

    // Without the flag, every row is kept.
    let mut server = Server::start_in(data.path());
    server.wait_for_rig(&server.client()).await;
    let kept = actions(&server).await;
    assert!(kept.iter().any(|a| a == "test_40_days_ago") && kept.iter().any(|a| a == "test_2_days_ago"), "{kept:?}");
    assert!(!kept.iter().any(|a| a == "audit_pruned"), "{kept:?}");
    server.kill();

    // With 30 days, the server prunes at start: the 40-day row goes, the 2-day row stays.
    let server = Server::start_in_with_args(data.path(), &["--audit-retention-days", "30"]);
    let client = server.client();
    let said = server
        .poll(&client, "/api/v1/audit?action=audit_pruned", Duration::from_secs(20), |audit| {
            audit["entries"].as_array().is_some_and(|e| !e.is_empty())
        })
        .await;
    let pruned: &Value = &said["entries"][0];
    assert_eq!(pruned["via"], "server", "{pruned}");
    assert!(pruned["request"]["deleted"].as_u64().is_some_and(|n| n >= 1), "{pruned}");
    let before = pruned["request"]["before"].as_str().unwrap_or_else(|| panic!("{pruned}"));
    let before = time::OffsetDateTime::parse(before, &time::format_description::well_known::Rfc3339).expect("RFC 3339");
    let age = time::OffsetDateTime::now_utc() - before;
    assert!((age - time::Duration::days(30)).abs() < time::Duration::minutes(5), "the cutoff is 30 days ago: {pruned}");
    let left = actions(&server).await;
    assert!(!left.iter().any(|a| a == "test_40_days_ago"), "{left:?}");
    assert!(left.iter().any(|a| a == "test_2_days_ago"), "{left:?}");
    // The rows of today (the command line's token, this server's requests) are all there.
    assert!(left.iter().any(|a| a == "token_create"), "{left:?}");
}

#[test]
fn a_retention_of_zero_days_or_of_words_is_refused_at_start() {
    let data = tempfile::tempdir().expect("a temp dir");
    for days in ["0", "thirty", "-1", "36501"] {
        let output = std::process::Command::new(binary("muscle-lab"))
            .args(["--bind", "127.0.0.1:0", "--data-dir"])
            .arg(data.path())
            .arg(format!("--audit-retention-days={days}"))
            .output()
            .expect("muscle-lab runs");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(output.status.code(), Some(2), "--audit-retention-days {days}: {stderr}");
        assert!(stderr.contains("--audit-retention-days"), "{stderr}");
    }
    assert!(!data.path().join("archive.sqlite").exists(), "refused before anything is made");
}

/// A console's heartbeat renews the lease its user holds every few seconds: taking the lease is a
/// row, each renewal is not (they once wrote a row every 10 s for as long as a console was open),
/// and taking it again once it was released is a row again.
#[tokio::test]
async fn renewing_a_held_lease_writes_no_audit_row() {
    let server = Server::start();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let takes = || async {
        let audit = server.get_json(&client, "/api/v1/audit?action=lease_take").await;
        audit["entries"].as_array().map_or(0, Vec::len)
    };
    for _ in 0..4 {
        let (status, lease) = server.post_json(&client, "/api/v1/rigs/sim/lease", serde_json::json!({})).await;
        assert!(status.is_success(), "{lease}");
    }
    assert_eq!(takes().await, 1, "one take, three renewals");
    let released = client.delete(server.url("/api/v1/rigs/sim/lease")).send().await.expect("released");
    assert!(released.status().is_success());
    let (status, _) = server.post_json(&client, "/api/v1/rigs/sim/lease", serde_json::json!({})).await;
    assert!(status.is_success());
    assert_eq!(takes().await, 2, "a new take after a release is a row");
}
