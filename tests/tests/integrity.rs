//! Integrity at start (issue 21, item 5), on the real binary: a server refuses to start on an
//! archive SQLite reports damaged (exit code 2, naming the ways to recover); `muscle-lab check`
//! says what is damaged, beside a running server too; `--read-only` serves what can still be read,
//! sample for sample as before, and refuses every write; and a run whose samples do not read back
//! answers a problem document before the first byte of its download, never a 200 that breaks off.
//!
//! Two kinds of damage: pages of the sample chunks overwritten with garbage (SQLite sees it: the
//! start's `quick_check`), and a chunk whose blob does not decode (SQLite cannot see it: found when
//! a download or the check reads it).

use std::io::{Seek, SeekFrom, Write};
use std::path::Path;
use std::process::{Command, Output};
use std::time::Duration;

use reqwest::StatusCode;
use serde_json::{Value, json};
use sha2::{Digest, Sha256};
use system_tests::{Server, binary};

const PASSWORD: &str = "rescue-day-2026";

fn muscle_lab(data_dir: &Path, args: &[&str]) -> Output {
    Command::new(binary("muscle-lab"))
        .arg("--data-dir")
        .arg(data_dir)
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("muscle-lab runs")
}

fn sha256(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

fn archive_sha256(data_dir: &Path) -> String {
    sha256(&std::fs::read(data_dir.join("archive.sqlite")).expect("the archive"))
}

/// `muscle-lab check`'s JSON line and exit code.
fn check(data_dir: &Path) -> (Option<i32>, Value) {
    let out = muscle_lab(data_dir, &["check"]);
    let line = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("check prints one JSON line ({e}): {}", String::from_utf8_lossy(&out.stderr)));
    (out.status.code(), line)
}

/// A server on `data_dir` whose run ids are `[a, b]`: two realtime steps of 2 s, completed, and a
/// user `tech` (operator) with a password. The caller stops it.
async fn server_with_two_runs(data_dir: &Path) -> (Server, [i64; 2]) {
    let server = Server::start_in_with_args(data_dir, &[]);
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let (status, user) = server
        .post_json(&admin, "/api/v1/users", json!({"name": "tech", "role": "operator", "password": PASSWORD}))
        .await;
    assert!(status.is_success(), "{user}");
    let step = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 2});
    let mut ids = [0; 2];
    for id in &mut ids {
        let run = server.run_to_end(&admin, step.clone(), Duration::from_secs(30)).await;
        assert_eq!(run["status"], "completed", "{}", server.explain(&admin, &run).await);
        assert!(run["sample_count"].as_i64().unwrap_or(0) > 1500, "{run}");
        *id = run["id"].as_i64().expect("an id");
    }
    (server, ids)
}

/// What a download answered: its status, content type and whole body.
async fn download(server: &Server, client: &reqwest::Client, path: &str) -> (StatusCode, String, Vec<u8>) {
    let response = client.get(server.url(path)).send().await.expect("the server answers");
    let status = response.status();
    let kind = response.headers().get("content-type").and_then(|v| v.to_str().ok()).unwrap_or_default().to_string();
    // A body that breaks off mid-stream is an error here, and fails the test.
    let body = response.bytes().await.unwrap_or_else(|e| panic!("GET {path}: the body broke off: {e}")).to_vec();
    (status, kind, body)
}

/// The downloads of run `id` a user makes, by path.
fn downloads(id: i64) -> Vec<String> {
    ["samples?format=csv", "samples", "samples?max_points=100", "samples?format=csv&max_points=100", "mcap"]
        .iter()
        .map(|what| format!("/api/v1/runs/{id}/{what}"))
        .collect()
}

/// SHA-256 of every download of run `id` (each must answer 200 whole).
async fn digests(server: &Server, client: &reqwest::Client, id: i64) -> Vec<String> {
    let mut all = Vec::new();
    for path in downloads(id) {
        let (status, kind, body) = download(server, client, &path).await;
        assert_eq!(status, StatusCode::OK, "GET {path} ({kind}): {}", String::from_utf8_lossy(&body));
        all.push(sha256(&body));
    }
    all
}

/// Every download of run `id` is a 500 problem document saying its samples are damaged, whole
/// (no 200 that breaks off), and `says` is in its detail.
async fn assert_damaged_downloads(server: &Server, client: &reqwest::Client, id: i64, says: &str) {
    for path in downloads(id) {
        let (status, kind, body) = download(server, client, &path).await;
        let text = String::from_utf8_lossy(&body);
        assert_eq!(status, StatusCode::INTERNAL_SERVER_ERROR, "GET {path}: {text}");
        assert_eq!(kind, "application/problem+json", "GET {path}: {text}");
        let problem: Value = serde_json::from_slice(&body).unwrap_or_else(|e| panic!("GET {path}: {e}: {text}"));
        assert_eq!(problem["title"], "Archived data damaged", "GET {path}: {problem}");
        let detail = problem["detail"].as_str().unwrap_or_default();
        assert!(detail.contains(&format!("run {id}'s archived samples are damaged")), "GET {path}: {problem}");
        assert!(detail.contains(says), "GET {path}: {problem}");
    }
}

/// Overwrites one page of run `b`'s sample chunks with garbage: the first overflow page of a
/// chunk whose blob spans several, among the newest ones (run `b` was archived last; found with
/// SQLite's `dbstat`, whose overflow paths end in `+` and the page's place in its chain), so the
/// chain points nowhere. Not a chain's last page: SQLite never follows that one's pointer, and
/// garbage there is bytes overwritten in place, which only decoding finds (mid-stream).
/// Returns the page number.
async fn overwrite_a_page_of_the_last_run(data_dir: &Path) -> i64 {
    use sqlx::{ConnectOptions, Connection};
    let path = data_dir.join("archive.sqlite");
    let mut conn = sqlx::sqlite::SqliteConnectOptions::new().filename(&path).read_only(true).connect().await.unwrap();
    let page_size: i64 = sqlx::query_scalar("PRAGMA page_size").fetch_one(&mut conn).await.unwrap();
    let pages: Vec<i64> = sqlx::query_scalar(
        "SELECT first.pageno FROM dbstat first JOIN dbstat second
           ON second.name = first.name AND second.path = substr(first.path, 1, length(first.path) - 6) || '000001'
         WHERE first.name = 'sample_chunks' AND first.pagetype = 'overflow' AND first.path LIKE '%+000000'
         ORDER BY first.pageno DESC",
    )
    .fetch_all(&mut conn)
    .await
    .unwrap();
    conn.close().await.unwrap();
    assert!(pages.len() >= 3, "the runs' chunks span chains of overflow pages: {pages:?}");
    let page = pages[0];
    let mut file = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
    file.seek(SeekFrom::Start(((page - 1) * page_size) as u64)).unwrap();
    file.write_all(&vec![0xa5; page_size as usize]).unwrap();
    file.sync_all().unwrap();
    page
}

/// A `--read-only` server on `data_dir`, acting with `token` (made before the damage: the rescue
/// server cannot make one).
fn start_read_only(data_dir: &Path, token: &str) -> Server {
    let mut command = Command::new(binary("muscle-lab"));
    command.args(["--bind", "127.0.0.1:0", "--read-only", "--data-dir"]).arg(data_dir).env("RUST_LOG", "warn");
    Server::from_command(command, data_dir, token.to_string())
}

#[tokio::test]
async fn check_says_ok_beside_a_running_server_and_refuses_a_folder_without_an_archive() {
    let data = tempfile::tempdir().unwrap();
    let server = Server::start_in_with_args(data.path(), &[]);
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let step = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1});
    let run = server.run_to_end(&admin, step, Duration::from_secs(30)).await;
    assert_eq!(run["status"], "completed", "{}", server.explain(&admin, &run).await);

    let (code, line) = check(data.path());
    assert_eq!(code, Some(0), "{line}");
    assert_eq!(line["ok"], true, "{line}");
    assert_eq!(line["problems"], json!([]), "{line}");
    assert_eq!(line["archive"], data.path().join("archive.sqlite").to_str().unwrap(), "{line}");
    assert!(line["seconds"].as_f64().is_some_and(|s| s >= 0.0), "{line}");
    eprintln!("FIGURE check of a healthy archive beside a running server: {line}");
    // The server went on as before.
    assert_eq!(server.get_json(&admin, "/api/v1/rigs/sim").await["connected"], true);

    let empty = tempfile::tempdir().unwrap();
    let (code, line) = check(empty.path());
    assert_eq!(code, Some(2), "{line}");
    assert_eq!(line["ok"], false, "{line}");
    assert!(line["problems"][0].as_str().is_some_and(|p| p.starts_with("no archive")), "{line}");
    assert!(!empty.path().join("archive.sqlite").exists(), "check creates nothing");
}

#[tokio::test]
async fn a_damaged_page_stops_the_server_from_starting_and_read_only_mode_rescues_the_rest() {
    let data = tempfile::tempdir().unwrap();
    let (mut server, [a, b]) = server_with_two_runs(data.path()).await;
    let admin = server.client();
    let before = digests(&server, &admin, a).await;
    let token = server.token.clone();
    assert!(server.terminate(Duration::from_secs(20)).success());

    let page = overwrite_a_page_of_the_last_run(data.path()).await;
    let damaged = archive_sha256(data.path());

    // The server refuses to start, before it writes anything, and says how to recover.
    let out = muscle_lab(data.path(), &["--bind", "127.0.0.1:0"]);
    let said = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "page {page}: {said}");
    let archive = data.path().join("archive.sqlite");
    assert!(said.contains(&format!("the archive {} is damaged", archive.display())), "{said}");
    assert!(said.contains("quick_check"), "{said}");
    let dir = data.path().display();
    for recovery in [
        format!("muscle-lab --data-dir {dir} restore BACKUP --force"),
        format!("muscle-lab --data-dir {dir} --read-only"),
        format!("sqlite3 {} .recover", archive.display()),
    ] {
        assert!(said.contains(&recovery), "names {recovery:?}: {said}");
    }
    assert!(out.stdout.is_empty(), "it never said it listens: {}", String::from_utf8_lossy(&out.stdout));
    assert_eq!(archive_sha256(data.path()), damaged, "the refused start wrote nothing");
    eprintln!("FIGURE the refusal of a damaged archive:\n{said}");

    // The check says what SQLite found.
    let (code, line) = check(data.path());
    assert_eq!(code, Some(2), "{line}");
    assert_eq!(line["ok"], false, "{line}");
    assert!(line["problems"].as_array().is_some_and(|p| !p.is_empty() && p.len() <= 100), "{line}");

    // Read-only: the undamaged run reads back as before, the damaged one is a problem document.
    let mut rescue = start_read_only(data.path(), &token);
    let reader = rescue.client();
    assert_eq!(rescue.get_json(&reader, "/api/v1/rigs").await["rigs"], json!([]), "no rig in rescue mode");
    let runs = rescue.get_json(&reader, "/api/v1/runs").await;
    assert_eq!(runs["total"], 2, "{runs}");
    assert_eq!(digests(&rescue, &reader, a).await, before, "run {a} downloads byte for byte as before");
    assert_damaged_downloads(&rescue, &reader, b, "the archive file is damaged").await;
    let record = rescue.get_json(&reader, &format!("/api/v1/runs/{b}")).await;
    assert_eq!(record["status"], "completed", "the damaged run's record still reads: {record}");

    // Every write is refused, whoever asks, with a problem document that says why.
    let writes = [
        ("POST", "/api/v1/experiments".to_string(), json!({"mode": "simulate", "duration_s": 1})),
        ("PATCH", format!("/api/v1/runs/{a}"), json!({"notes": "rescued"})),
        ("POST", "/api/v1/tokens".to_string(), json!({"name": "more", "role": "viewer"})),
        ("POST", "/api/v1/rigs/sim/estop".to_string(), json!({})),
        ("POST", "/api/v1/users".to_string(), json!({"name": "x", "role": "viewer", "password": PASSWORD})),
    ];
    for (method, path, body) in &writes {
        let method = reqwest::Method::from_bytes(method.as_bytes()).unwrap();
        let response = reader.request(method.clone(), rescue.url(path)).json(body).send().await.unwrap();
        let status = response.status();
        let problem: Value = response.json().await.unwrap_or(Value::Null);
        assert_eq!(status, StatusCode::SERVICE_UNAVAILABLE, "{method} {path}: {problem}");
        assert_eq!(problem["title"], "Read-only rescue mode", "{method} {path}: {problem}");
        assert!(problem["detail"].as_str().is_some_and(|d| d.contains("--read-only")), "{problem}");
    }
    let nobody = reqwest::Client::new();
    let response = nobody.patch(rescue.url(&format!("/api/v1/runs/{a}"))).json(&json!({})).send().await.unwrap();
    assert_eq!(response.status(), StatusCode::UNAUTHORIZED, "who may not is told so first");

    // Signing in works (the session is in memory), and a signed-in write is refused too.
    let tech = reqwest::Client::builder().cookie_store(true).build().unwrap();
    let (status, me) = rescue.post_json(&tech, "/api/v1/session", json!({"user": "tech", "password": PASSWORD})).await;
    assert_eq!((status, me["name"].as_str()), (StatusCode::OK, Some("tech")), "{me}");
    let page = tech.get(rescue.url(&format!("/runs/{a}"))).send().await.unwrap();
    assert_eq!(page.status(), StatusCode::OK, "the run's page is served to the signed-in user");
    let response = tech.patch(rescue.url(&format!("/api/v1/runs/{a}"))).json(&json!({"notes": "x"})).send().await;
    assert_eq!(response.unwrap().status(), StatusCode::SERVICE_UNAVAILABLE);

    assert!(rescue.terminate(Duration::from_secs(10)).success());
    assert_eq!(archive_sha256(data.path()), damaged, "the rescue server wrote nothing into the archive");
}

#[tokio::test]
async fn a_chunk_that_does_not_decode_is_a_problem_document_before_the_first_byte() {
    let data = tempfile::tempdir().unwrap();
    let (mut server, [a, b]) = server_with_two_runs(data.path()).await;
    let admin = server.client();
    let before = digests(&server, &admin, a).await;
    let (_, _, head) = download(&server, &admin, &format!("/api/v1/runs/{b}/samples?format=csv&to_s=0.1")).await;
    assert!(server.terminate(Duration::from_secs(20)).success());

    // The last chunk of run b loses its last 8 bytes: SQLite has nothing to object to, so the
    // server starts; only reading the chunk shows it.
    {
        use sqlx::{ConnectOptions, Connection};
        let options = sqlx::sqlite::SqliteConnectOptions::new().filename(data.path().join("archive.sqlite"));
        let mut conn = options.connect().await.unwrap();
        let cut = sqlx::query(
            "UPDATE sample_chunks SET data = substr(data, 1, length(data) - 8)
             WHERE run_id = ?1 AND first_seq = (SELECT MAX(first_seq) FROM sample_chunks WHERE run_id = ?1)",
        )
        .bind(b)
        .execute(&mut conn)
        .await
        .unwrap();
        assert_eq!(cut.rows_affected(), 1);
        conn.close().await.unwrap();
    }
    let server = Server::start_in_with_args(data.path(), &[]);
    let admin = server.client();
    assert_eq!(digests(&server, &admin, a).await, before, "run {a} downloads byte for byte as before");
    assert_damaged_downloads(&server, &admin, b, "bytes, but its").await;
    let compared = admin.get(server.url(&format!("/api/v1/compare?runs={a},{b}"))).send().await.unwrap();
    assert_eq!(compared.status(), StatusCode::INTERNAL_SERVER_ERROR);
    let problem: Value = compared.json().await.unwrap();
    assert_eq!(problem["title"], "Archived data damaged", "{problem}");
    // The span before the damage still downloads, as it did.
    let (status, _, again) = download(&server, &admin, &format!("/api/v1/runs/{b}/samples?format=csv&to_s=0.1")).await;
    assert_eq!((status, sha256(&again)), (StatusCode::OK, sha256(&head)), "the undamaged span of run {b}");

    // The check finds the chunk, beside the running server.
    let (code, line) = check(data.path());
    assert_eq!(code, Some(2), "{line}");
    let problems = line["problems"].as_array().cloned().unwrap_or_default();
    assert_eq!(problems.len(), 1, "{line}");
    assert!(problems[0].as_str().is_some_and(|p| p.contains(&format!("run {b}'s archived samples"))), "{line}");
}
