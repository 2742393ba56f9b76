//! `muscle-lab migrate-archive --from DIR --to postgres://…`: a SQLite archive filled by a real
//! server moves into PostgreSQL, and a server on the PostgreSQL archive answers the same (runs,
//! samples byte for byte, the copied token); a second copy copies nothing; a copy killed partway
//! finishes when run again, every row arriving once; a database holding another archive's run 1
//! is refused (exit code 2) with nothing written, and so is the folder of a running server.
//! Skipped without PostgreSQL (not under CI).

use std::io::BufRead;
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::Duration;

use serde_json::{Value, json};
use system_tests::postgres::Postgres;
use system_tests::{Server, binary, client_with_token, engine};

/// A source data folder a real server filled, and what that server answered.
struct Source {
    dir: tempfile::TempDir,
    token: String,
    runs: Vec<i64>,
    answers: Answers,
}

/// What a server answers about its archive: the run list, each run, each run's samples as CSV, the
/// users.
#[derive(Debug, PartialEq)]
struct Answers {
    list: Value,
    runs: Vec<Value>,
    csv: Vec<Vec<u8>>,
    users: Value,
}

async fn answers(server: &Server, client: &reqwest::Client, runs: &[i64]) -> Answers {
    let list = server.get_json(client, "/api/v1/runs?limit=100").await;
    let mut each = Vec::new();
    let mut csv = Vec::new();
    for id in runs {
        each.push(server.get_json(client, &format!("/api/v1/runs/{id}")).await);
        let response =
            client.get(server.url(&format!("/api/v1/runs/{id}/samples?format=csv"))).send().await.expect("answers");
        assert_eq!(response.status(), 200, "run {id}'s samples");
        csv.push(response.bytes().await.expect("a body").to_vec());
    }
    let users = server.get_json(client, "/api/v1/users").await;
    Answers { list, runs: each, csv, users }
}

/// `runs` short simulated runs through a real server (one with notes and tags), a user added with
/// the command line; then the server is stopped.
async fn fill_source(runs: usize) -> Source {
    let dir = tempfile::tempdir().expect("a temp dir");
    let mut server = Server::start_in(dir.path());
    let client = server.client();
    let mut ids = Vec::new();
    for _ in 0..runs {
        let body = json!({"mode": "simulate", "muscle": "rub-125", "controller": {"kind": "pi"},
            "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 2});
        let run = server.run_to_end(&client, body, Duration::from_secs(60)).await;
        assert_eq!(run["status"], "completed", "{run}");
        assert!(run["sample_count"].as_i64().unwrap_or(0) > 0, "{run}");
        ids.push(run["id"].as_i64().expect("an id"));
    }
    let patched = client
        .patch(server.url(&format!("/api/v1/runs/{}", ids[0])))
        .json(&json!({"notes": "moved to PostgreSQL", "tags": ["migrated", "step"]}))
        .send()
        .await
        .expect("answers");
    assert_eq!(patched.status(), 200);
    let mut add = Command::new(binary("muscle-lab"))
        .arg("--data-dir")
        .arg(dir.path())
        .args(["user", "add", "alice", "--role", "operator"])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("muscle-lab user add runs");
    {
        use std::io::Write;
        let mut stdin = add.stdin.take().expect("piped stdin");
        writeln!(stdin, "correct horse battery").expect("the password written");
    }
    assert!(add.wait().expect("user add ends").success(), "user add");
    let answers = answers(&server, &client, &ids).await;
    assert_eq!(answers.list["runs"].as_array().map(Vec::len), Some(runs), "{}", answers.list);
    assert!(answers.users.to_string().contains("alice"), "{}", answers.users);
    assert!(server.terminate(Duration::from_secs(20)).success(), "the source server stops cleanly");
    let token = server.token.clone();
    drop(server);
    Source { dir, token, runs: ids, answers }
}

fn migrate(from: &Path, to: &str) -> Output {
    Command::new(binary("muscle-lab"))
        .arg("migrate-archive")
        .arg("--from")
        .arg(from)
        .args(["--to", to])
        .env("RUST_LOG", "warn")
        .output()
        .expect("muscle-lab migrate-archive runs")
}

/// A copy that must succeed: its JSON line.
fn migrated(from: &Path, to: &str) -> Value {
    let out = migrate(from, to);
    assert!(out.status.success(), "migrate-archive: {}", String::from_utf8_lossy(&out.stderr));
    let line: Value = serde_json::from_slice(&out.stdout).expect("one JSON line");
    assert_eq!(line["verified"], true, "{line}");
    line
}

/// Rows of `table` in `database`.
fn rows(pg: &Postgres, database: &str, table: &str) -> i64 {
    pg.psql(database, &format!("SELECT count(*) FROM {table}")).parse().expect("a count")
}

/// The source's sample chunks, counted in its SQLite file.
async fn source_chunks(dir: &Path) -> i64 {
    source_rows(dir, "sample_chunks").await
}

/// The rows of one of the source's tables, counted in its SQLite file.
async fn source_rows(dir: &Path, table: &str) -> i64 {
    use sqlx::ConnectOptions;
    let mut conn = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(dir.join("archive.sqlite"))
        .read_only(true)
        .connect()
        .await
        .expect("the source opens");
    sqlx::query_scalar(sqlx::AssertSqlSafe(format!("SELECT count(*) FROM {table}")))
        .fetch_one(&mut conn)
        .await
        .expect("a count")
}

fn skip() -> bool {
    if engine::on_postgres() {
        eprintln!("SKIPPED: the migration's source is a SQLite archive; this test runs once, on SQLite");
        return true;
    }
    false
}

#[tokio::test]
async fn a_sqlite_archive_moves_into_postgresql_and_a_server_there_answers_the_same() {
    if skip() {
        return;
    }
    let Some(pg) = Postgres::start() else { return };
    let source = fill_source(3).await;
    pg.create_database("moved");
    // Trust authentication takes any password; the output must not show it.
    let url = format!("postgres://postgres:hunter2@127.0.0.1:{}/moved", pg.port());

    let line = migrated(source.dir.path(), &url);
    eprintln!("FIGURE migrate-archive of 3 short runs: {line}");
    assert_eq!(line["from"], source.dir.path().join("archive.sqlite").to_str().unwrap(), "{line}");
    assert_eq!(line["to"], format!("postgres://postgres:***@127.0.0.1:{}/moved", pg.port()), "{line}");
    assert!(!line.to_string().contains("hunter2"), "{line}");
    assert_eq!(line["runs"], 3, "{line}");
    assert_eq!(line["copied"]["runs"], 3, "{line}");
    assert_eq!(line["copied"]["sample_chunks"].as_i64(), Some(source_chunks(source.dir.path()).await), "{line}");
    let users = source.answers.users.as_array().or(source.answers.users["users"].as_array()).map(Vec::len);
    assert_eq!(line["copied"]["users"].as_u64(), users.map(|n| n as u64), "the first start's admin and alice: {line}");
    assert!(line["copied"]["api_tokens"].as_i64() >= Some(1), "{line}");
    assert!(line["copied"]["audit"].as_i64() > Some(0), "{line}");
    assert!(line["bytes"].as_i64() > Some(0) && line["bytes"] == line["bytes_copied"], "{line}");
    assert!(line["not_copied"]["tower_sessions"].as_str().unwrap_or("").contains("sign in again"), "{line}");

    // A server on the PostgreSQL archive (a fresh data folder): the source's token works, and it
    // answers as the source's server did.
    let target_dir = tempfile::tempdir().unwrap();
    let target = Server::start_in_with_args(target_dir.path(), &["--database", &url]);
    let client = client_with_token(&source.token);
    let there = answers(&target, &client, &source.runs).await;
    assert_eq!(there.list, source.answers.list);
    for (i, id) in source.runs.iter().enumerate() {
        assert_eq!(there.runs[i], source.answers.runs[i], "run {id}");
        assert!(there.csv[i] == source.answers.csv[i], "run {id}'s samples CSV differs");
    }
    assert_eq!(there.users, source.answers.users);
    assert_eq!(there.runs[0]["notes"], "moved to PostgreSQL");

    // New rows get ids above the copied ones.
    let body = json!({"mode": "simulate", "muscle": "rub-125", "controller": {"kind": "pi"},
        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1});
    let (status, created) = target.post_json(&client, "/api/v1/experiments", body).await;
    assert_eq!(status, 201, "{created}");
    assert_eq!(created["run_id"].as_i64(), source.runs.iter().max().map(|m| m + 1), "{created}");
    let new_run = created["run_id"].as_i64().unwrap();
    target.wait_for_run(&client, new_run, Duration::from_secs(60)).await;

    // Again, beside the server: nothing new is copied, the copy still verifies.
    let again = migrated(source.dir.path(), &url);
    let copied = again["copied"].as_object().expect("copied by table");
    assert!(copied.values().all(|n| n == 0), "a second copy copies nothing: {again}");
    assert_eq!(again["skipped"]["runs"], 3, "{again}");
    assert_eq!(again["bytes_copied"], 0, "{again}");
    assert_eq!(rows(&pg, "moved", "runs"), 4);
}

#[tokio::test]
async fn a_killed_copy_resumes_and_another_archives_database_is_refused_untouched() {
    if skip() {
        return;
    }
    let Some(pg) = Postgres::start() else { return };
    let source = fill_source(3).await;
    let chunks = source_chunks(source.dir.path()).await;
    assert!(chunks >= 3, "each run has chunks: {chunks}");

    // The folder of a running server is refused (its archive is being written).
    let mut server = Server::start_in(source.dir.path());
    let busy = migrate(source.dir.path(), &pg.url("postgres"));
    let said = String::from_utf8_lossy(&busy.stderr);
    assert_eq!(busy.status.code(), Some(2), "{said}");
    assert!(said.contains(&format!("(pid {}) serves", server.child.id())), "{said}");
    server.wait_for_rig(&server.client()).await;
    let stopped = server.terminate(Duration::from_secs(20));
    assert!(stopped.success(), "the source server stops cleanly: {stopped}");
    drop(server);

    // A database holding another lab's run 1 is refused before anything is written.
    let other = pg.create_database("other");
    let scratch = tempfile::tempdir().unwrap();
    let listed = Command::new(binary("muscle-lab"))
        .arg("--data-dir")
        .arg(scratch.path())
        .args(["--database", &other, "user", "list"])
        .env("RUST_LOG", "warn")
        .output()
        .expect("muscle-lab runs");
    assert!(listed.status.success(), "migrating the other database: {}", String::from_utf8_lossy(&listed.stderr));
    pg.psql(
        "other",
        "INSERT INTO runs (id, muscle, mode, spec, reference_kind, software_version, rate_hz, created_at, status)
         VALUES (1, 'rub-125', 'simulate', '{}', 'step', '0.0.1', 1000, '2020-01-01T00:00:00Z', 'completed')",
    );
    let refused = migrate(source.dir.path(), &other);
    let said = String::from_utf8_lossy(&refused.stderr);
    assert_eq!(refused.status.code(), Some(2), "{said}");
    assert!(said.contains("another archive's rows") && said.contains("runs id 1"), "{said}");
    assert!(refused.stdout.is_empty(), "{}", String::from_utf8_lossy(&refused.stdout));
    for (table, expected) in
        [("runs", 1), ("sample_chunks", 0), ("events", 0), ("users", 0), ("api_tokens", 0), ("audit", 0)]
    {
        assert_eq!(rows(&pg, "other", table), expected, "{table} after the refusal");
    }

    // A copy killed after its second batch (the runs, then the first run's chunks) ...
    let url = pg.create_database("resumed");
    let mut child = Command::new(binary("muscle-lab"))
        .arg("migrate-archive")
        .arg("--from")
        .arg(source.dir.path())
        .args(["--to", &url])
        .env("RUST_LOG", "warn")
        .env("MUSCLE_LAB_MIGRATE_STALL_AFTER_BATCHES", "2")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("migrate-archive starts");
    let stderr = std::io::BufReader::new(child.stderr.take().expect("piped stderr"));
    let (said, lines) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in stderr.lines().map_while(Result::ok) {
            let _ = said.send(line);
        }
    });
    loop {
        let line = lines.recv_timeout(Duration::from_secs(60)).expect("the copy stalls after two batches");
        if line.contains("stalling after 2 batches") {
            break;
        }
    }
    child.kill().expect("killed");
    child.wait().expect("reaped");
    let partial = rows(&pg, "resumed", "sample_chunks");
    assert_eq!(rows(&pg, "resumed", "runs"), 3);
    assert!(partial > 0 && partial < chunks, "killed partway: {partial} of {chunks} chunks");
    assert_eq!(rows(&pg, "resumed", "events"), 0, "killed before the events");

    // ... finishes when run again, copying only what was missing.
    let line = migrated(source.dir.path(), &url);
    assert_eq!((&line["copied"]["runs"], &line["skipped"]["runs"]), (&json!(0), &json!(3)), "{line}");
    assert_eq!(line["copied"]["sample_chunks"].as_i64(), Some(chunks - partial), "{line}");
    assert_eq!(line["skipped"]["sample_chunks"].as_i64(), Some(partial), "{line}");
    // The source's events are the rig's (its core connecting, …), as many as the timing made.
    let events = source_rows(source.dir.path(), "events").await;
    assert_eq!(line["copied"]["events"].as_i64(), Some(events), "{line}");
    assert_eq!(rows(&pg, "resumed", "sample_chunks"), chunks);
    assert_eq!(rows(&pg, "resumed", "events"), events);
}
