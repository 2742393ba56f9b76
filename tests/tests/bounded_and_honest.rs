//! The server under what a hostile week of lab use does to it: downloads through compressing
//! clients read back by independent readers, huge requests, and refusals that must say what
//! happened. Each test talks to the real `muscle-lab` binary as a client would.

use std::time::Duration;

use reqwest::StatusCode;
use reqwest::header::{ACCEPT_ENCODING, CONTENT_ENCODING};
use rt_core::protocol::{ClientMessage, ClientRequest, CoreMessage, ErrorCode, FrameDecoder, PROTOCOL_VERSION, Role};
use serde_json::{Value, json};
use system_tests::Server;

/// Content codings a browser or script may ask for; `identity` is no compression.
const ENCODINGS: [&str; 4] = ["identity", "gzip", "br", "deflate"];

/// A client that asks for `encoding` alone and decodes it, as a browser does.
fn decoding_client(server: &Server, encoding: &str) -> reqwest::Client {
    system_tests::client_builder_with_token(&server.token)
        .gzip(encoding == "gzip")
        .brotli(encoding == "br")
        .deflate(encoding == "deflate")
        .build()
        .expect("a client")
}

/// The body as sent: the `Content-Encoding` the server chose and the raw bytes, not decoded.
async fn raw(server: &Server, path: &str, encoding: &str) -> (Option<String>, Vec<u8>) {
    let client = system_tests::client_builder_with_token(&server.token)
        .no_gzip()
        .no_brotli()
        .no_deflate()
        .build()
        .expect("a client");
    let response =
        client.get(server.url(path)).header(ACCEPT_ENCODING, encoding).send().await.expect("the server answers");
    assert_eq!(response.status(), StatusCode::OK, "GET {path} with {encoding}");
    let coding = response.headers().get(CONTENT_ENCODING).and_then(|v| v.to_str().ok()).map(str::to_string);
    (
        coding,
        response.bytes().await.unwrap_or_else(|e| panic!("GET {path} with {encoding} stopped short: {e}")).to_vec(),
    )
}

/// The body through a client that asks for `encoding` and decodes it; a body cut short fails.
async fn decoded(server: &Server, path: &str, encoding: &str) -> Vec<u8> {
    let response = decoding_client(server, encoding).get(server.url(path)).send().await.expect("the server answers");
    assert_eq!(response.status(), StatusCode::OK, "GET {path} with {encoding}");
    response.bytes().await.unwrap_or_else(|e| panic!("GET {path} with {encoding} stopped short: {e}")).to_vec()
}

/// Reads an MCAP file with the reference Python reader (`tests/tools/check_mcap.py`); `None` when
/// Python's `mcap` package is missing outside CI (under `CI` that is a failure).
fn python_mcap_reader(bytes: &[u8]) -> Option<Value> {
    let file = tempfile::NamedTempFile::new().expect("a temp file");
    std::fs::write(file.path(), bytes).expect("write the download");
    let script = system_tests::workspace_root().join("tests/tools/check_mcap.py");
    let output = std::process::Command::new("python3").arg(script).arg(file.path()).output();
    match output {
        Ok(out) if out.status.success() => Some(serde_json::from_slice(&out.stdout).expect("one JSON line")),
        other => {
            let why = match other {
                Ok(out) => String::from_utf8_lossy(&out.stderr).into_owned(),
                Err(e) => e.to_string(),
            };
            assert!(std::env::var_os("CI").is_none(), "CI needs python3 with the mcap package: {why}");
            eprintln!("skipping the Python MCAP reader: {why}");
            None
        }
    }
}

async fn simulated_run(server: &Server, client: &reqwest::Client, duration_s: f64) -> i64 {
    let body = json!({"mode": "simulate", "muscle": "rub-125", "controller": {"kind": "pi"},
                      "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": duration_s});
    let run = server.run_to_end(client, body, Duration::from_secs(60)).await;
    assert_eq!(run["status"], "completed", "{run}");
    run["id"].as_i64().expect("a run id")
}

#[tokio::test]
async fn every_download_arrives_whole_under_every_content_coding() {
    let server = Server::start();
    let client = server.client();
    // 20 s at 1 kHz: an MCAP of several MB, streamed in many pieces.
    let id = simulated_run(&server, &client, 20.0).await;
    let mcap_path = format!("/api/v1/runs/{id}/mcap");
    let csv_path = format!("/api/v1/runs/{id}/samples?format=csv");
    let json_path = format!("/api/v1/runs/{id}/samples");
    let reference_mcap = decoded(&server, &mcap_path, "identity").await;
    for encoding in ENCODINGS {
        // The server compresses as asked (or not at all for identity)...
        let (coding, bytes) = raw(&server, &mcap_path, encoding).await;
        if encoding == "identity" {
            assert_eq!(coding, None);
        } else {
            assert_eq!(coding.as_deref(), Some(encoding), "the MCAP is sent {encoding}-coded");
            assert!(bytes.len() < reference_mcap.len(), "{encoding} makes it smaller");
        }
        // ...and a decoding client gets the whole file: every sample, summary and metadata.
        let mcap = decoded(&server, &mcap_path, encoding).await;
        assert_eq!(mcap, reference_mcap, "the MCAP through {encoding} is the identity download");
        let summary = mcap::Summary::read(&mcap).expect("a readable MCAP").expect("with a summary");
        assert_eq!(summary.stats.expect("stats").channel_count, 3, "samples, events and their foxglove.Log twin");
        if let Some(checked) = python_mcap_reader(&mcap) {
            assert_eq!(checked["counts"]["/muscle_lab/samples"], 20_000, "{checked}");
            assert_eq!(
                (&checked["first_seq"], &checked["last_seq"], &checked["gaps"]),
                (&json!(0), &json!(19_999), &json!(0))
            );
            assert_eq!(checked["metadata"], json!(["experiment", "metrics", "gains"]));
            let initial: Value =
                serde_json::from_str(checked["gains"]["initial"].as_str().expect("gains")).expect("JSON");
            assert_eq!(initial["kind"], "pi", "{checked}");
        }

        if encoding == "identity" {
            // Every download is named after its run.
            for (path, name) in [(&csv_path, format!("run-{id}.csv")), (&mcap_path, format!("run-{id}.mcap"))] {
                let response = client.get(server.url(path)).send().await.expect("an answer");
                let disposition = response
                    .headers()
                    .get("content-disposition")
                    .and_then(|v| v.to_str().ok())
                    .unwrap_or("")
                    .to_string();
                assert!(disposition.contains(&name), "{path}: {disposition}");
            }
        }
        let csv = String::from_utf8(decoded(&server, &csv_path, encoding).await).expect("UTF-8 CSV");
        let rows: Vec<&str> = csv.lines().collect();
        assert_eq!(rows.len(), 20_001, "a header and every sample through {encoding}");
        assert!(rows[0].starts_with("t_s,theta_deg"), "{}", rows[0]);
        assert!(rows[20_000].split(',').count() == rows[0].split(',').count(), "the last row is whole");

        let columns: Value = serde_json::from_slice(&decoded(&server, &json_path, encoding).await).expect("JSON");
        assert_eq!(columns["t_s"].as_array().map(Vec::len), Some(20_000), "every sample through {encoding}");
        assert_eq!(columns["total_samples"], 20_000);
    }
}

#[tokio::test]
async fn a_small_body_naming_a_huge_grid_is_refused_by_its_count() {
    let server = Server::start();
    let client = server.client();
    let axis: Vec<u32> = (0..10_000).collect();
    let body = json!({"base": {"muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}},
                      "grid": {"controller.kp": axis, "controller.ki": axis}});
    let (status, problem) = server.post_json(&client, "/api/v1/batches", body).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{problem}");
    assert_eq!(problem["field"], "grid");
    let detail = problem["detail"].as_str().unwrap_or_default();
    assert!(
        detail.contains("100000000 runs") && detail.contains("at most 10000"),
        "names the count and the cap: {detail}"
    );
    // Nothing was recorded, and the server is still answering.
    let batches = server.get_json(&client, "/api/v1/batches").await;
    assert_eq!(batches["batches"], json!([]), "{batches}");
}

#[tokio::test]
async fn the_live_route_answers_plain_requests_and_unknown_rigs_with_problem_documents() {
    let server = Server::start();
    let client = server.client();
    for (path, status) in [("/api/v1/rigs/sim/live", 400), ("/api/v1/rigs/nope/live", 404)] {
        let response = client.get(server.url(path)).send().await.expect("an answer");
        assert_eq!(response.status().as_u16(), status, "GET {path}");
        let kind = response.headers().get("content-type").and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
        assert_eq!(kind, "application/problem+json", "GET {path}");
        let problem: Value = response.json().await.expect("a JSON body");
        assert_eq!(problem["status"], status, "{problem}");
        assert!(problem["detail"].as_str().is_some_and(|d| !d.is_empty()), "{problem}");
    }
}

#[tokio::test]
async fn the_archive_is_readable_by_its_owner_alone() {
    use std::os::unix::fs::PermissionsExt;
    let server = Server::start();
    let client = server.client();
    simulated_run(&server, &client, 0.5).await;
    let mode = |path: &std::path::Path| std::fs::metadata(path).expect("exists").permissions().mode() & 0o777;
    assert_eq!(mode(&server.data_dir), 0o700, "the data folder");
    for file in ["archive.sqlite", "archive.sqlite-wal", "archive.sqlite-shm"] {
        assert_eq!(mode(&server.data_dir.join(file)), 0o600, "{file}");
    }
}

#[tokio::test]
async fn an_interrupted_run_ends_when_its_last_sample_was_taken() {
    let dir = tempfile::tempdir().expect("a temp dir");
    let mut server = Server::start_in(dir.path());
    let client = server.client();
    server.wait_for_rig(&client).await;
    let body = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
                      "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 30});
    let (status, created) = server.post_json(&client, "/api/v1/experiments", body).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    let id = created["run_id"].as_i64().expect("a run id");
    tokio::time::sleep(Duration::from_millis(1500)).await;
    server.kill();
    // The server stays down a while: that time is not part of the run.
    tokio::time::sleep(Duration::from_secs(3)).await;
    let server = Server::start_in(dir.path());
    let run = server.get_json(&client, &format!("/api/v1/runs/{id}")).await;
    assert_eq!((&run["status"], &run["end_reason"]), (&json!("interrupted"), &json!("server_restarted")), "{run}");
    let parse = |key: &str| {
        let text = run[key].as_str().unwrap_or_else(|| panic!("{key} in {run}"));
        time::OffsetDateTime::parse(text, &time::format_description::well_known::Rfc3339).expect("RFC 3339")
    };
    let lasted = (parse("ended_at") - parse("started_at")).as_seconds_f64();
    let sampled = run["sample_count"].as_f64().unwrap_or(0.0) / 1000.0;
    assert!(sampled > 0.5, "{run}");
    assert!((lasted - sampled).abs() < 0.3, "ended {lasted:.2} s after its start, its samples span {sampled:.2} s");
}

/// Makes the archive refuse every new sample chunk from now on (as a full disk would), through
/// SQLite itself from outside the server.
fn archive_refuses_samples(data_dir: &std::path::Path) {
    let sql = "CREATE TRIGGER refuse_samples BEFORE INSERT ON sample_chunks BEGIN SELECT RAISE(ABORT, 'disk full (test)'); END";
    let status = std::process::Command::new("python3")
        .args([
            "-c",
            "import sqlite3, sys; c = sqlite3.connect(sys.argv[1], timeout=10); c.execute(sys.argv[2]); c.commit()",
        ])
        .arg(data_dir.join("archive.sqlite"))
        .arg(sql)
        .status()
        .expect("python3 runs");
    assert!(status.success(), "the trigger is installed");
}

#[tokio::test]
async fn samples_the_archive_refuses_are_held_then_spilled_and_the_run_stops_safely() {
    let server = Server::start();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let body = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
                      "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 20});
    let (status, created) = server.post_json(&client, "/api/v1/experiments", body).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    let id = created["run_id"].as_i64().expect("a run id");
    tokio::time::sleep(Duration::from_millis(1000)).await;
    archive_refuses_samples(&server.data_dir);
    // Held and retried for 2 s, then the run is stopped: long before its 20 s.
    let run = server.wait_for_run(&client, id, Duration::from_secs(8)).await;
    assert_eq!((&run["status"], &run["end_reason"]), (&json!("aborted"), &json!("archive_failed")), "{run}");
    let events = run["events"].as_array().expect("events");
    let failed = events.iter().find(|e| e["kind"] == "archive_failed").unwrap_or_else(|| panic!("{events:?}"));
    let spill =
        failed["body"]["spill_file"].as_str().unwrap_or_else(|| panic!("the event names the spill file: {failed}"));
    assert!(spill.starts_with(server.data_dir.to_str().expect("a path")), "{spill}");
    // Not one sample lost: the archive's and the spill file's together are 0, 1, 2, ... to the end.
    let archived = run["sample_count"].as_u64().expect("a count");
    let text = std::fs::read_to_string(spill).expect("the spill file");
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("a header").split(',').collect();
    let seq_column = header.iter().position(|c| *c == "seq").expect("a seq column");
    let spilled: Vec<u64> = lines
        .map(|l| l.split(',').nth(seq_column).and_then(|v| v.parse::<f64>().ok()).expect("a seq") as u64)
        .collect();
    assert!(archived >= 500 && !spilled.is_empty(), "{archived} archived, {} spilled", spilled.len());
    assert_eq!(spilled[0], archived, "the spill starts where the archive stopped");
    assert!(spilled.windows(2).all(|w| w[1] == w[0] + 1), "no gap in the spill file");
    // The run stopped, so the rig is at rest, not tripped.
    let rig = server.get_json(&client, "/api/v1/rigs/sim").await;
    assert_eq!((&rig["running_run"], &rig["tripped"]), (&Value::Null, &json!(false)), "{rig}");
}

fn sweep(runs: usize, duration_s: f64) -> Value {
    let kp: Vec<f64> = (0..runs).map(|i| 40.0 + i as f64).collect();
    json!({"base": {"muscle": "am-02", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5},
                    "duration_s": duration_s}, "grid": {"controller.kp": kp}})
}

#[tokio::test]
async fn simulated_work_is_bounded_per_run_in_the_queue_and_on_disk() {
    let server = Server::start_with(&["--max-queued-runs", "4", "--max-queued-samples", "2000000"]);
    let client = server.client();
    // One run may not cost more than its budget: 3600 s at 10 kHz is 36 M samples.
    let huge = json!({"mode": "simulate", "muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5},
                      "duration_s": 3600, "rate_hz": 10000});
    let (status, problem) = server.post_json(&client, "/api/v1/experiments", huge).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{problem}");
    assert_eq!(problem["field"], "duration_s");
    assert!(problem["detail"].as_str().unwrap_or_default().contains("36000000 samples"), "{problem}");

    // More than the queue holds even when empty can never fit: refused whole, as invalid, with no
    // time to come back (waiting would not help).
    let never_fit = [
        (sweep(5, 2.0), "5 runs of at most 4"),
        // 3 runs of 800 s at 1 kHz: 2.4 M samples of a queue of 2 M.
        (sweep(3, 800.0), "2400000 samples of at most 2000000"),
    ];
    for (body, says) in never_fit {
        let response = client.post(server.url("/api/v1/batches")).json(&body).send().await.expect("an answer");
        assert_eq!(response.status(), StatusCode::UNPROCESSABLE_ENTITY, "{says}");
        assert!(response.headers().get("retry-after").is_none(), "no Retry-After for what can never fit: {says}");
        let problem: Value = response.json().await.expect("a problem document");
        let detail = problem["detail"].as_str().unwrap_or_default();
        assert!(detail.contains(says) && detail.contains("can never fit"), "{problem}");
        assert_eq!(problem["field"], "grid", "{problem}");
    }
    assert_eq!(server.get_json(&client, "/api/v1/runs").await["total"], 0, "nothing of it was recorded");

    // What fits is accepted, and its places come back when it ends: the same again fits after.
    for _ in 0..2 {
        let (status, created) = server.post_json(&client, "/api/v1/batches", sweep(4, 0.5)).await;
        assert_eq!(status, StatusCode::ACCEPTED, "{created}");
        let id = created["batch_id"].as_i64().expect("a batch id");
        server
            .poll(&client, &format!("/api/v1/batches/{id}"), Duration::from_secs(30), |b| b["status"] == "completed")
            .await;
    }

    // What would fit, arriving while the queue is full, is told when to come back: 4 long runs fill
    // it, and one more is a 429 with Retry-After.
    let (status, created) = server.post_json(&client, "/api/v1/batches", sweep(4, 300.0)).await;
    assert_eq!(status, StatusCode::ACCEPTED, "{created}");
    let response = client.post(server.url("/api/v1/batches")).json(&sweep(1, 2.0)).send().await.expect("an answer");
    assert_eq!(response.status(), StatusCode::TOO_MANY_REQUESTS);
    let retry = response.headers().get("retry-after").and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<u64>().ok());
    assert!(retry.is_some_and(|s| s >= 1), "Retry-After in seconds: {retry:?}");
    let problem: Value = response.json().await.expect("a problem document");
    assert!(problem["detail"].as_str().unwrap_or_default().contains("5 runs of at most 4"), "{problem}");
    assert!(problem["detail"].as_str().unwrap_or_default().contains("queue is full"), "{problem}");
}

/// A viewer may ask for pre-flight checks, but not for unbounded CPU: a dry run longer than a
/// simulated run's budget is a 422 naming `duration_s`, the checks within it go a few at a time
/// server-wide (the others are told to retry), and the server answers everyone meanwhile.
#[tokio::test]
async fn a_viewers_pre_flight_checks_are_bounded_and_the_server_stays_responsive() {
    let server = Server::start();
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let viewer = system_tests::client_with_token(&server.token("vera", "viewer"));
    let check = |duration_s: f64, rate_hz: f64| {
        json!({"muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5},
               "duration_s": duration_s, "rate_hz": rate_hz})
    };
    let ask = |body: Value| {
        let (viewer, url) = (viewer.clone(), server.url("/api/v1/analysis"));
        tokio::spawn(async move {
            let response = viewer.post(url).json(&body).send().await.expect("an answer");
            let retry = response.headers().get("retry-after").and_then(|v| v.to_str().ok()).map(str::to_string);
            let kind = response.headers().get("content-type").and_then(|v| v.to_str().ok()).map(str::to_string);
            (response.status(), retry, kind, response.json::<Value>().await.unwrap_or(Value::Null))
        })
    };
    // 36 M ticks a request (3600 s at 10 kHz), several at once: each refused before any dry run.
    let huge: Vec<_> = (0..6).map(|_| ask(check(3600.0, 10_000.0))).collect();
    // And several at the budget (1 M ticks) at once, while the console keeps reading.
    let at_budget: Vec<_> = (0..8).map(|_| ask(check(1000.0, 1000.0))).collect();
    let mut reads = 0;
    while !at_budget.iter().all(|t| t.is_finished()) {
        let asked = std::time::Instant::now();
        let response = tokio::time::timeout(Duration::from_secs(2), viewer.get(server.url("/api/v1/rigs")).send())
            .await
            .expect("GET /api/v1/rigs answers within 2 s while the checks run")
            .expect("an answer");
        assert_eq!(response.status(), StatusCode::OK);
        assert!(asked.elapsed() < Duration::from_secs(2), "answered after {:?}", asked.elapsed());
        reads += 1;
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(reads > 0, "the server was read while the checks ran");
    for task in huge {
        let (status, retry, _, problem) = task.await.expect("the request");
        assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{problem}");
        assert_eq!((&problem["field"], retry), (&json!("duration_s"), None), "{problem}");
        let detail = problem["detail"].as_str().unwrap_or_default();
        assert!(detail.contains("36000000 ticks") && detail.contains("at most 1000000"), "{problem}");
    }
    let mut checked = 0;
    for task in at_budget {
        let (status, retry, kind, answer) = task.await.expect("the request");
        match status {
            StatusCode::OK => {
                assert!(answer["verdict"].is_string(), "{answer}");
                checked += 1;
            }
            // Told to come back: the dry-run places were taken for longer than the request waits.
            StatusCode::TOO_MANY_REQUESTS => {
                assert_eq!(retry.as_deref(), Some("1"), "{answer}");
                assert_eq!(kind.as_deref(), Some("application/problem+json"), "{answer}");
                assert!(answer["detail"].as_str().unwrap_or_default().contains("dry runs are busy"), "{answer}");
            }
            other => panic!("a check at the budget is done or told to retry, not {other}: {answer}"),
        }
    }
    assert!(checked >= 1, "the first check at the budget is done");
    // The places are given back: a check after them is done at once.
    let (status, answer) = server.post_json(&viewer, "/api/v1/analysis", check(5.0, 1000.0)).await;
    assert_eq!(status, StatusCode::OK, "{answer}");
}

#[tokio::test]
async fn runs_that_would_not_fit_on_disk_are_refused_up_front() {
    // Keep a petabyte free: no disk here has room for anything more.
    let server = Server::start_with(&["--disk-reserve-mib", "1000000000"]);
    let client = server.client();
    server.wait_for_rig(&client).await;
    for body in [
        json!({"mode": "simulate", "muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1}),
        json!({"mode": "realtime", "rig": "sim", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1}),
    ] {
        let (status, problem) = server.post_json(&client, "/api/v1/experiments", body).await;
        assert_eq!(status, StatusCode::INSUFFICIENT_STORAGE, "{problem}");
        assert!(problem["detail"].as_str().unwrap_or_default().contains("MB free"), "{problem}");
    }
    let (status, problem) = server.post_json(&client, "/api/v1/batches", sweep(2, 1.0)).await;
    assert_eq!(status, StatusCode::INSUFFICIENT_STORAGE, "{problem}");
    assert_eq!(server.get_json(&client, "/api/v1/runs").await["total"], 0, "nothing was recorded");
}

#[tokio::test]
async fn a_command_reply_says_what_the_core_did_and_control_is_reclaimed() {
    let core = system_tests::Core::start(&["--tcp", "127.0.0.1:0"]);
    let endpoint = core.tcp_endpoint().expect("a TCP core");
    // Another client holds control of the core before the server connects.
    let holder = rt_core::client::Client::connect(&endpoint, "another console").expect("control");
    assert_eq!(holder.role, rt_core::protocol::Role::Control);
    let server = Server::start_with(&["--rig", &format!("lab={endpoint}")]);
    let client = server.client();
    let rig = server.poll(&client, "/api/v1/rigs/lab", Duration::from_secs(10), |r| r["connected"] == true).await;
    assert_eq!(rig["role"], "observer", "the console can tell it only observes: {rig}");

    // E-STOP is never gated by role: the core obeys it and the reply says so.
    let (status, reply) = server.post_json(&client, "/api/v1/rigs/lab/estop", json!({})).await;
    assert_eq!(status, StatusCode::OK, "{reply}");
    assert_eq!((&reply["sent"], &reply["acknowledged"]), (&json!(true), &json!(true)));
    server.poll(&client, "/api/v1/rigs/lab", Duration::from_secs(5), |r| r["tripped"] == true).await;
    // Anything else the core refuses, and the reply is that refusal, not "sent".
    let (status, problem) = server.post_json(&client, "/api/v1/rigs/lab/clear-trip", json!({})).await;
    assert_eq!(status, StatusCode::CONFLICT, "{problem}");
    assert!(problem["detail"].as_str().unwrap_or_default().contains("read-only"), "{problem}");
    let launch = json!({"rig": "lab", "mode": "realtime", "controller": {"kind": "pi"},
                        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1});
    let (status, problem) = server.post_json(&client, "/api/v1/experiments", launch.clone()).await;
    assert_eq!(status, StatusCode::CONFLICT, "{problem}");
    assert!(problem["detail"].as_str().unwrap_or_default().contains("only observes"), "{problem}");

    // The other client leaves: the server takes control and its commands are obeyed.
    drop(holder);
    server.poll(&client, "/api/v1/rigs/lab", Duration::from_secs(10), |r| r["role"] == "control").await;
    let (status, reply) = server.post_json(&client, "/api/v1/rigs/lab/clear-trip", json!({})).await;
    assert_eq!(status, StatusCode::OK, "{reply}");
    assert_eq!(reply["acknowledged"], true);
    let (status, problem) = server.post_json(&client, "/api/v1/rigs/lab/stop", json!({})).await;
    assert_eq!(status, StatusCode::CONFLICT, "nothing to stop, and the core says so: {problem}");
    let run = server.run_to_end(&client, launch, Duration::from_secs(10)).await;
    assert_eq!(run["status"], "completed", "{run}");
}

/// A stand-in core on TCP that speaks the real protocol (rt-core's codec) and answers every
/// `start` with the next of `refusals` (`None`: no answer at all), so each refusal path can be
/// driven end to end. Returns its endpoint.
fn refusing_core(refusals: Vec<Option<(ErrorCode, Option<&'static str>)>>) -> String {
    use std::io::{Read, Write};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("a port");
    let endpoint = format!("tcp://{}", listener.local_addr().expect("an address"));
    std::thread::spawn(move || {
        let rig = rt_core::serve::describe_sim("fake", rt_core::muscle::MuscleId::Rub125, 1000.0, 0.25);
        let mut refusals = refusals.into_iter();
        // A core without a secret, as the real one: what does not parse (the server's offer of
        // the link's handshake) gets a plain error, and the server comes again in plain frames.
        for mut stream in listener.incoming().flatten() {
            let mut decoder = FrameDecoder::new();
            let mut buffer = [0u8; 65536];
            'connection: while let Ok(n @ 1..) = stream.read(&mut buffer) {
                decoder.push(&buffer[..n]);
                while let Some(frame) = decoder.next_message::<ClientRequest>() {
                    let reply = match frame {
                        Err(e) => {
                            Some(CoreMessage::Error { code: e.code(), message: e.to_string(), field: None, id: None })
                        }
                        Ok(ClientRequest { id, message: ClientMessage::Hello { .. } }) => Some(CoreMessage::Hello {
                            protocol: PROTOCOL_VERSION,
                            rig: rig.clone(),
                            role: Role::Control,
                            id,
                        }),
                        Ok(ClientRequest { id, message: ClientMessage::Start { .. } }) => {
                            refusals.next().flatten().map(|(code, field)| CoreMessage::Error {
                                code,
                                message: format!("start: refused by the stand-in core ({code:?})"),
                                field: field.map(str::to_string),
                                id,
                            })
                        }
                        Ok(_) => None,
                    };
                    if let Some(reply) = reply
                        && stream.write_all(&rt_core::protocol::encode(&reply)).is_err()
                    {
                        break 'connection;
                    }
                }
            }
        }
    });
    endpoint
}

#[tokio::test]
async fn every_start_the_core_refuses_ends_aborted_with_its_reason_at_once() {
    let cases = [
        (Some((ErrorCode::Busy, None)), 409),
        (Some((ErrorCode::Tripped, None)), 409),
        (Some((ErrorCode::Invalid, Some("reference.amplitude_deg"))), 422),
        (Some((ErrorCode::WrongRig, Some("muscle"))), 422),
        (Some((ErrorCode::QueueFull, None)), 503),
        (Some((ErrorCode::ShuttingDown, None)), 503),
        (None, 503),
    ];
    let endpoint = refusing_core(cases.iter().map(|(refusal, _)| *refusal).collect());
    let server = Server::start_with(&["--rig", &format!("lab={endpoint}")]);
    let client = server.client();
    server.poll(&client, "/api/v1/rigs/lab", Duration::from_secs(10), |r| r["connected"] == true).await;
    let launch = json!({"rig": "lab", "mode": "realtime", "controller": {"kind": "pi"},
                        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1});
    for (i, (refusal, status)) in cases.into_iter().enumerate() {
        let asked = std::time::Instant::now();
        let (got, problem) = server.post_json(&client, "/api/v1/experiments", launch.clone()).await;
        assert_eq!(got.as_u16(), status, "{refusal:?}: {problem}");
        if let Some((_, Some(field))) = refusal {
            assert_eq!(problem["field"], field, "{problem}");
        }
        // The run it recorded is already closed, with the core's reason (or the silence).
        let runs = server.get_json(&client, "/api/v1/runs?limit=1").await;
        let run = &runs["runs"][0];
        assert_eq!(runs["total"], i + 1, "{runs}");
        assert_eq!(run["status"], "aborted", "{refusal:?}: {run}");
        assert_eq!(run["end_reason"], "refused", "{run}");
        let reason = run["end_detail"].as_str().unwrap_or_default();
        match refusal {
            Some(_) => assert!(reason.contains("refused by the stand-in core"), "{reason}"),
            None => assert!(reason.contains("did not answer"), "{reason}"),
        }
        let waited = asked.elapsed();
        let limit = if refusal.is_some() { Duration::from_secs(1) } else { Duration::from_secs(3) };
        assert!(waited < limit, "{refusal:?} answered after {waited:?}");
        let rig = server.get_json(&client, "/api/v1/rigs/lab").await;
        assert_eq!(rig["running_run"], Value::Null, "the rig is free again: {rig}");
    }
}

#[tokio::test]
async fn rig_parameters_are_held_to_the_ranges_every_stability_check_applies() {
    let server = Server::start();
    let client = server.client();
    let stiff = json!({"kd_nm_per_rad": 2e4, "c_nm_s_per_rad": 0.476, "kc_m3": 1.644e-4});
    let (status, problem) = server.put_json(&client, "/api/v1/rigs/sim/parameters", stiff).await;
    assert_eq!((status, &problem["field"]), (StatusCode::UNPROCESSABLE_ENTITY, &json!("kd_nm_per_rad")), "{problem}");
    // The smallest double is no rig's value either, in any field.
    let base =
        json!({"kd_nm_per_rad": 82.2, "c_nm_s_per_rad": 0.476, "kc_m3": 1.644e-4, "theta_per_dp_rad_per_pa": 2e-6});
    for field in ["kd_nm_per_rad", "c_nm_s_per_rad", "kc_m3", "theta_per_dp_rad_per_pa"] {
        let mut tiny = base.clone();
        tiny[field] = json!(5e-324);
        let (status, problem) = server.put_json(&client, "/api/v1/rigs/sim/parameters", tiny).await;
        assert_eq!((status, &problem["field"]), (StatusCode::UNPROCESSABLE_ENTITY, &json!(field)), "{problem}");
    }
    let (status, saved) = server.put_json(&client, "/api/v1/rigs/sim/parameters", base).await;
    assert_eq!(status, StatusCode::OK, "the report's values are accepted: {saved}");
    // What is saved, a stability check with it accepts.
    let fine = json!({"kd_nm_per_rad": 9e3, "c_nm_s_per_rad": 0.476, "kc_m3": 1.644e-4});
    let (status, saved) = server.put_json(&client, "/api/v1/rigs/sim/parameters", fine.clone()).await;
    assert_eq!(status, StatusCode::OK, "{saved}");
    let analysis = json!({"muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5},
                          "duration_s": 3, "plant": fine});
    let (status, answer) = server.post_json(&client, "/api/v1/analysis", analysis).await;
    assert_eq!(status, StatusCode::OK, "{answer}");
}

#[tokio::test]
async fn a_realtime_run_is_marked_running_with_its_start_time() {
    let server = Server::start();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let body = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
                      "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1});
    let (status, created) = server.post_json(&client, "/api/v1/experiments", body).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    let id = created["run_id"].as_i64().expect("a run id");
    let running =
        server.poll(&client, &format!("/api/v1/runs/{id}"), Duration::from_secs(5), |r| r["status"] != "queued").await;
    assert!(running["started_at"].is_string(), "{running}");
    let run = server.wait_for_run(&client, id, Duration::from_secs(10)).await;
    assert_eq!(run["status"], "completed", "{run}");
}

#[tokio::test]
async fn live_viewers_past_the_cap_get_503_and_a_place_frees_when_one_leaves() {
    let server = Server::start_with(&["--max-viewers", "2"]);
    let client = server.client();
    server.wait_for_rig(&client).await;
    let ws_path = "/api/v1/rigs/sim/live";
    let first = tokio_tungstenite::connect_async(server.ws_request(ws_path)).await.expect("a first viewer").0;
    let _second = tokio_tungstenite::connect_async(server.ws_request(ws_path)).await.expect("a second viewer").0;
    match tokio_tungstenite::connect_async(server.ws_request(ws_path)).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(response)) => {
            assert_eq!(response.status().as_u16(), 503);
            let body = response.body().as_deref().map(String::from_utf8_lossy).unwrap_or_default().to_string();
            assert!(body.contains("2 live clients are watching already"), "{body}");
        }
        other => panic!("a third viewer must be refused with 503: {:?}", other.map(|_| ())),
    }
    drop(first);
    // The server notices the close and gives the place back.
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    loop {
        if tokio_tungstenite::connect_async(server.ws_request(ws_path)).await.is_ok() {
            break;
        }
        assert!(std::time::Instant::now() < deadline, "the place never came back");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// A realtime run with a gain change and an E-STOP: its MCAP carries the events as `foxglove.Log`
/// messages (the trip a warning) and the gains, initial and changed, as metadata, read back by the
/// reference Python reader.
#[tokio::test]
async fn an_mcap_shows_foxglove_what_changed_when() {
    let server = Server::start();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let body = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
                      "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 20});
    let (status, created) = server.post_json(&client, "/api/v1/experiments", body).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    let id = created["run_id"].as_i64().expect("a run");
    server.poll(&client, "/api/v1/rigs/sim", Duration::from_secs(10), |r| r["running_run"] == id).await;
    let (status, changed) =
        server.put_json(&client, "/api/v1/rigs/sim/gains", json!({"kind": "pi", "kp": 50, "ki": 900})).await;
    assert_eq!(status, StatusCode::OK, "{changed}");
    let (status, _) = server.post_json(&client, "/api/v1/rigs/sim/estop", json!({})).await;
    assert_eq!(status, StatusCode::OK);
    let run = server.wait_for_run(&client, id, Duration::from_secs(20)).await;
    let events = run["events"].as_array().map_or(0, Vec::len);
    let mcap = client.get(server.url(&format!("/api/v1/runs/{id}/mcap"))).send().await.expect("an answer");
    let bytes = mcap.bytes().await.expect("the file").to_vec();
    let Some(checked) = python_mcap_reader(&bytes) else { return };
    assert_eq!(checked["schemas"]["/muscle_lab/log"], "foxglove.Log", "{checked}");
    assert_eq!(checked["counts"]["/muscle_lab/log"], events, "one log line an event: {checked}");
    assert!(
        checked["log_levels"].as_array().is_some_and(|l| l.contains(&json!(3)) && l.contains(&json!(2))),
        "{checked}"
    );
    let changes: Value = serde_json::from_str(checked["gains"]["changes"].as_str().expect("changes")).expect("JSON");
    assert_eq!(changes.as_array().map(Vec::len), Some(1), "{changes}");
    assert_eq!(changes[0]["gains"]["kp"], 50.0, "{changes}");
}
