//! `muscle-lab` as technicians' scripts use it: the real binary on an ephemeral port with a temporary
//! database and its real rt-core child, driven over HTTP and WebSocket.

use std::time::{Duration, Instant};

use futures_util::StreamExt;
use reqwest::StatusCode;
use serde_json::{Value, json};
use system_tests::Server;

fn step(duration_s: f64) -> Value {
    json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
           "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": duration_s})
}

#[tokio::test]
async fn a_realtime_step_streams_live_and_archives_every_sample() {
    let server = Server::start();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let (mut ws, _) =
        tokio_tungstenite::connect_async(server.ws_request("/api/v1/rigs/sim/live?fps=30")).await.unwrap();
    let (status, body) = server.post_json(&client, "/api/v1/experiments", step(2.0)).await;
    assert_eq!(status, StatusCode::CREATED, "{body}");
    let run_id = body["run_id"].as_i64().unwrap();

    // A second launch during the run is refused, naming the running run.
    let (status, problem) = server.post_json(&client, "/api/v1/experiments", step(1.0)).await;
    assert_eq!(status, StatusCode::CONFLICT, "{problem}");
    assert_eq!(problem["running_run"], run_id);
    assert!(problem["detail"].as_str().unwrap().contains(&run_id.to_string()));

    let mut live_samples = 0usize;
    let mut frames = 0;
    let mut next_seq = None;
    let deadline = Instant::now() + Duration::from_secs(10);
    while Instant::now() < deadline {
        let Ok(Some(Ok(message))) = tokio::time::timeout(Duration::from_secs(1), ws.next()).await else { continue };
        let Ok(text) = message.into_text() else { continue };
        let frame: Value = serde_json::from_str(&text).unwrap();
        match frame["type"].as_str() {
            Some("samples") if frame["run_id"] == run_id => {
                let first = frame["first_seq"].as_u64().unwrap();
                if let Some(expected) = next_seq {
                    assert_eq!(first, expected, "live frames skip no sample");
                }
                let n = frame["theta_deg"].as_array().unwrap().len();
                assert_eq!(frame["t_s"].as_array().unwrap().len(), n);
                assert_eq!(frame["p1_psi"].as_array().unwrap().len(), n);
                next_seq = Some(first + n as u64);
                live_samples += n;
                frames += 1;
            }
            Some("event") if frame["event"]["kind"] == "experiment_ended" => break,
            _ => {}
        }
    }
    assert_eq!(live_samples, 2000, "every sample reaches the live view");
    assert!(frames >= 30, "batched at about 30 frames/s over 2 s: {frames}");

    let run = server.wait_for_run(&client, run_id, Duration::from_secs(10)).await;
    assert_eq!(run["status"], "completed", "{run}");
    assert_eq!(run["sample_count"], 2000);
    assert_eq!(run["mode"], "realtime");
    assert!(run["metrics"]["overshoot_pct"].as_f64().is_some(), "{run}");
    assert!(run["events"].as_array().unwrap().iter().any(|e| e["kind"] == "experiment_ended"));

    let samples: Value = server.get_json(&client, &format!("/api/v1/runs/{run_id}/samples")).await;
    assert_eq!(samples["theta_deg"].as_array().unwrap().len(), 2000);
    let small: Value = server.get_json(&client, &format!("/api/v1/runs/{run_id}/samples?max_points=100")).await;
    assert!(small["t_s"].as_array().unwrap().len() <= 100);
    let csv = client
        .get(server.url(&format!("/api/v1/runs/{run_id}/samples?format=csv")))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert_eq!(csv.lines().count(), 2001);
}

#[tokio::test]
async fn estop_stops_the_run_and_trips_the_rig_until_cleared() {
    let server = Server::start();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let (_, body) = server.post_json(&client, "/api/v1/experiments", step(10.0)).await;
    let run_id = body["run_id"].as_i64().unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (status, _) = server.post_json(&client, "/api/v1/rigs/sim/estop", json!({})).await;
    assert_eq!(status, StatusCode::OK);
    let run = server.wait_for_run(&client, run_id, Duration::from_secs(5)).await;
    assert_eq!((run["status"].as_str(), run["end_reason"].as_str()), (Some("tripped"), Some("estop")), "{run}");
    let count = run["sample_count"].as_i64().unwrap();
    assert!(count > 300 && count < 10_000, "{count}");

    let rig = server.poll(&client, "/api/v1/rigs/sim", Duration::from_secs(3), |rig| rig["tripped"] == true).await;
    assert_eq!(rig["trip"]["reason"], "estop");
    // The audit log files the launch (its rig in the body) and the E-STOP (in the path) under the rig.
    for action in ["launch", "estop"] {
        let audit = server.get_json(&client, &format!("/api/v1/audit?rig=sim&action={action}")).await;
        assert_eq!(audit["entries"].as_array().map(Vec::len), Some(1), "{action}: {audit}");
    }
    let (status, problem) = server.post_json(&client, "/api/v1/experiments", step(1.0)).await;
    assert_eq!(status, StatusCode::CONFLICT, "{problem}");
    assert!(problem["detail"].as_str().unwrap().contains("tripped"));
    server.post_json(&client, "/api/v1/rigs/sim/clear-trip", json!({})).await;
    let deadline = Instant::now() + Duration::from_secs(3);
    loop {
        let (status, body) = server.post_json(&client, "/api/v1/experiments", step(0.5)).await;
        if status == StatusCode::CREATED {
            let run = server.wait_for_run(&client, body["run_id"].as_i64().unwrap(), Duration::from_secs(5)).await;
            assert_eq!(run["status"], "completed");
            break;
        }
        assert!(Instant::now() < deadline, "still refused after clear-trip: {body}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

#[tokio::test]
async fn a_5_by_10_gain_sweep_runs_in_parallel_and_reports_each_run() {
    let server = Server::start();
    let client = server.client();
    let kp: Vec<f64> = (1..=5).map(|i| 20.0 * i as f64).collect();
    let ki: Vec<f64> = (1..=10).map(|i| 150.0 * i as f64).collect();
    let request = json!({"base": {"muscle": "am-02", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 3},
                         "grid": {"controller.kp": kp, "controller.ki": ki}});
    let (status, body) = server.post_json(&client, "/api/v1/batches", request).await;
    assert_eq!(status, StatusCode::ACCEPTED, "{body}");
    let batch_id = body["batch_id"].as_i64().unwrap();
    let batch = server
        .poll(&client, &format!("/api/v1/batches/{batch_id}"), Duration::from_secs(60), |b| b["status"] == "completed")
        .await;
    assert_eq!((batch["total"].as_i64(), batch["done"].as_i64()), (Some(50), Some(50)));
    let runs = batch["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 50);
    let mut grid = std::collections::BTreeSet::new();
    for run in runs {
        assert_eq!(run["status"], "completed", "{run}");
        assert!(run["metrics"]["overshoot_pct"].as_f64().is_some(), "{run}");
        grid.insert((
            run["params"]["controller.kp"].as_f64().unwrap() as i64,
            run["params"]["controller.ki"].as_f64().unwrap() as i64,
        ));
    }
    assert_eq!(grid.len(), 50, "every grid point ran once");
    let listed: Value = server.get_json(&client, &format!("/api/v1/runs?batch={batch_id}&limit=100")).await;
    assert_eq!(listed["total"], 50);
    assert_eq!(batch["grid"]["controller.kp"], json!(kp), "the grid's values come back");
    // The list of batches, newest first, with progress and the request.
    let batches = server.get_json(&client, "/api/v1/batches").await;
    let first = &batches["batches"][0];
    assert_eq!(
        (first["batch_id"].as_i64(), first["total"].as_i64(), first["done"].as_i64()),
        (Some(batch_id), Some(50), Some(50))
    );
    assert_eq!((&first["status"], &first["request"]["base"]["muscle"]), (&json!("completed"), &json!("am-02")));
    let refused = client.get(server.url("/api/v1/batches?limit=0")).send().await.unwrap();
    assert_eq!(refused.status(), StatusCode::UNPROCESSABLE_ENTITY);
}

#[tokio::test]
async fn compare_aligns_two_runs_with_deltas_and_differences() {
    let server = Server::start();
    let client = server.client();
    let mut ids = Vec::new();
    for kind in ["pi", "pi_ff"] {
        let body = json!({"mode": "simulate", "muscle": "rub-125", "controller": {"kind": kind},
                          "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 2}, "duration_s": 4});
        let run = server.run_to_end(&client, body, Duration::from_secs(10)).await;
        assert_eq!(run["status"], "completed");
        ids.push(run["id"].as_i64().unwrap());
    }
    let cmp = server.get_json(&client, &format!("/api/v1/compare?runs={},{}", ids[0], ids[1])).await;
    let t = cmp["t_s"].as_array().unwrap();
    assert!(t.len() > 1000 && t[0] == 0.0, "{}", t.len());
    assert_eq!(cmp["runs"].as_array().unwrap().len(), 2);
    let diff = cmp["differences"][0]["theta_deg"].as_array().unwrap();
    assert_eq!(diff.len(), t.len());
    assert!(diff.iter().any(|d| d.as_f64().unwrap().abs() > 0.1), "the controllers differ");
    let delta = cmp["metrics"][1]["delta"]["rms_error_deg"].as_f64().unwrap();
    assert!(delta < 0.0, "feed-forward lowers the RMS error: {delta}");
    assert_eq!(cmp["metrics"][0]["delta"]["rms_error_deg"], 0.0);
}

#[tokio::test]
async fn an_mcap_download_holds_every_sample_and_the_metadata() {
    let server = Server::start();
    let client = server.client();
    let body = json!({"mode": "simulate", "muscle": "am-04", "controller": {"kind": "pi"},
                      "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 3});
    let (_, created) = server.post_json(&client, "/api/v1/experiments", body).await;
    let id = created["run_id"].as_i64().unwrap();
    server.wait_for_run(&client, id, Duration::from_secs(10)).await;
    let bytes = client.get(server.url(&format!("/api/v1/runs/{id}/mcap"))).send().await.unwrap().bytes().await.unwrap();
    let mut seqs = Vec::new();
    for message in mcap::MessageStream::new(&bytes).unwrap() {
        let message = message.unwrap();
        if message.channel.topic == "/muscle_lab/samples" {
            assert_eq!(message.channel.message_encoding, "json");
            assert_eq!(message.channel.schema.as_ref().unwrap().encoding, "jsonschema");
            let sample: Value = serde_json::from_slice(&message.data).unwrap();
            seqs.push(sample["seq"].as_f64().unwrap() as u64);
        }
    }
    assert_eq!(seqs, (0..3000).collect::<Vec<u64>>());
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary section");
    assert!(summary.stats.unwrap().message_count >= 3000);
}

#[tokio::test]
async fn bad_input_gets_a_problem_document_with_a_4xx_status() {
    let server = Server::start();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let base = || json!({"mode": "simulate", "muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1});
    let with = |path: &[&str], value: Value| {
        let mut b = base();
        let mut node = &mut b;
        for p in &path[..path.len() - 1] {
            node = &mut node[*p];
        }
        node[path[path.len() - 1]] = value;
        b
    };
    let cases: Vec<(&str, reqwest::RequestBuilder, u16)> = vec![
        ("malformed JSON", client.post(server.url("/api/v1/experiments")).header("content-type", "application/json").body("{not json"), 400),
        ("wrong type", client.post(server.url("/api/v1/experiments")).json(&with(&["duration_s"], json!("long"))), 400),
        ("unknown muscle", client.post(server.url("/api/v1/experiments")).json(&with(&["muscle"], json!("am-99"))), 400),
        ("unknown kind", client.post(server.url("/api/v1/experiments")).json(&with(&["reference", "kind"], json!("wobble"))), 400),
        ("negative gain", client.post(server.url("/api/v1/experiments")).json(&with(&["controller", "kp"], json!(-5))), 422),
        ("huge gain", client.post(server.url("/api/v1/experiments")).json(&with(&["controller", "ki"], json!(1e12))), 422),
        ("non-finite number", client.post(server.url("/api/v1/experiments")).header("content-type", "application/json").body(r#"{"mode":"simulate","muscle":"rub-125","controller":{"kind":"pi","kp":1e999},"reference":{"kind":"step","amplitude_deg":5},"duration_s":1}"#), 400),
        ("duration too long", client.post(server.url("/api/v1/experiments")).json(&with(&["duration_s"], json!(1e6))), 422),
        ("amplitude outside the envelope", client.post(server.url("/api/v1/experiments")).json(&with(&["reference", "amplitude_deg"], json!(60))), 422),
        ("bad mode", client.post(server.url("/api/v1/experiments")).json(&with(&["mode"], json!("dream"))), 422),
        ("unknown rig", client.post(server.url("/api/v1/experiments")).json(&with(&["mode"], json!("realtime")).as_object().map(|o| { let mut o = o.clone(); o.insert("rig".into(), json!("nope")); Value::Object(o) }).unwrap()), 404),
        ("unknown run", client.get(server.url("/api/v1/runs/999999")), 404),
        ("a run id that is no number", client.get(server.url("/api/v1/runs/abc")), 400),
        ("a limit that is no number", client.get(server.url("/api/v1/runs?limit=abc")), 400),
        ("a limit out of range", client.get(server.url("/api/v1/runs?limit=0")), 422),
        ("a negative offset", client.get(server.url("/api/v1/runs?offset=-1")), 422),
        ("limits wider than the rig's envelope", client.post(server.url("/api/v1/experiments")).json(&json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1, "limits": {"max_angle_deg": 30}})), 422),
        ("bad batch grid", client.post(server.url("/api/v1/batches")).json(&json!({"base": base(), "grid": {"controller.kp": []}})), 422),
        ("bad compare list", client.get(server.url("/api/v1/compare?runs=1,x")), 422),
        ("bad gains", client.put(server.url("/api/v1/rigs/sim/gains")).json(&json!({"controller": {"kind": "pi", "kp": f64::MAX}})), 422),
        ("a plant block on a real rig", client.post(server.url("/api/v1/experiments")).json(&json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1, "plant": {"pressure_lag_s": 0.01}})), 422),
        ("patching the spec", client.patch(server.url("/api/v1/runs/1")).json(&json!({"spec": {}})), 422),
        // Last: the server closes a connection whose body it refused to read.
        ("body too large", client.post(server.url("/api/v1/experiments")).header("content-type", "application/json").body(vec![b' '; 3 * 1024 * 1024]), 413),
    ];
    for (name, request, expected) in cases {
        let response = request.send().await.unwrap();
        let status = response.status().as_u16();
        let content_type = response.headers().get("content-type").map(|v| v.to_str().unwrap().to_string());
        let body: Value = response.json().await.unwrap_or(Value::Null);
        assert_eq!(status, expected, "{name}: {body}");
        assert_eq!(content_type.as_deref(), Some("application/problem+json"), "{name}");
        assert_eq!(body["status"], expected, "{name}: {body}");
        assert!(body["title"].is_string() && body["detail"].as_str().is_some_and(|d| !d.is_empty()), "{name}: {body}");
    }
}

#[tokio::test]
async fn a_killed_core_aborts_its_run_and_is_restarted_tripped_until_cleared() {
    let server = Server::start();
    let client = server.client();
    let rig = server.wait_for_rig(&client).await;
    let pid = rig["core_pid"].as_u64().unwrap();
    let (_, body) = server.post_json(&client, "/api/v1/experiments", step(10.0)).await;
    let run_id = body["run_id"].as_i64().unwrap();
    tokio::time::sleep(Duration::from_millis(1500)).await;
    std::process::Command::new("kill").args(["-9", &pid.to_string()]).status().unwrap();
    // From the moment the new core is connected, nothing of the dead one (its running run, its
    // armed state) may pass for the new one's: polled as fast as a script could.
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    loop {
        let rig = server.get_json(&client, "/api/v1/rigs/sim").await;
        if rig["connected"] == true && rig["core_pid"].as_u64().is_some_and(|p| p != pid) {
            let state = &rig["state"];
            assert!(
                state.is_null() || state["trip"]["reason"] == "core_restarted",
                "a new core shown with the old one's state: {rig}"
            );
            if !state.is_null() {
                break;
            }
        }
        assert!(std::time::Instant::now() < deadline, "the core came back: {rig}");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let run = server.wait_for_run(&client, run_id, Duration::from_secs(10)).await;
    assert_eq!(run["status"], "aborted", "{run}");
    assert!(run["sample_count"].as_i64().unwrap() > 500, "the samples before the crash are kept: {run}");
    let rig = server.wait_for_rig(&client).await;
    assert_eq!(rig["restarts"], 1);
    assert_ne!(rig["core_pid"].as_u64().unwrap(), pid);
    // The respawned core comes back tripped: nothing runs until someone has looked.
    assert_eq!((&rig["tripped"], &rig["state"]["trip"]["reason"]), (&json!(true), &json!("core_restarted")), "{rig}");
    let (status, refused) = server.post_json(&client, "/api/v1/experiments", step(0.3)).await;
    assert_eq!(status, StatusCode::CONFLICT, "{refused}");
    assert!(refused["detail"].as_str().unwrap_or("").contains("core_restarted"), "{refused}");
    let (status, _) = server.post_json(&client, "/api/v1/rigs/sim/clear-trip", json!({})).await;
    assert_eq!(status, StatusCode::OK);
    let (status, _) = server.post_json(&client, "/api/v1/experiments", step(0.3)).await;
    assert_eq!(status, StatusCode::CREATED);
}

#[tokio::test]
async fn a_restart_over_a_running_run_marks_it_interrupted_with_its_data() {
    let dir = tempfile::tempdir().unwrap();
    let mut server = Server::start_in(dir.path());
    let client = server.client();
    server.wait_for_rig(&client).await;
    let (_, body) = server.post_json(&client, "/api/v1/experiments", step(30.0)).await;
    let run_id = body["run_id"].as_i64().unwrap();
    tokio::time::sleep(Duration::from_millis(2000)).await;
    server.kill();
    let server = Server::start_in(dir.path());
    let run: Value = server.get_json(&client, &format!("/api/v1/runs/{run_id}")).await;
    assert_eq!(run["status"], "interrupted", "{run}");
    let kept = run["sample_count"].as_i64().unwrap();
    assert!(kept >= 1000, "at most about a second is lost: {kept} of ~2000 samples kept");
    let patched: Value = client
        .patch(server.url(&format!("/api/v1/runs/{run_id}")))
        .json(&json!({"notes": "server crashed during this run", "tags": ["crash", "rub-125"]}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(patched["tags"], json!(["crash", "rub-125"]));
    let found: Value = server.get_json(&client, "/api/v1/runs?tag=crash&text=crashed").await;
    assert_eq!(found["total"], 1);
}

#[tokio::test]
async fn a_live_client_that_reads_nothing_slows_nobody() {
    let server = Server::start();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let ws_path = "/api/v1/rigs/sim/live?fps=200";
    let (mut fast, _) = tokio_tungstenite::connect_async(server.ws_request(ws_path)).await.unwrap();
    let (slow, _) = tokio_tungstenite::connect_async(server.ws_request(ws_path)).await.unwrap();
    let (_, body) = server.post_json(&client, "/api/v1/experiments", step(8.0)).await;
    let run_id = body["run_id"].as_i64().unwrap();

    // The fast client reads everything while the slow one reads nothing.
    let fast_reader = tokio::spawn(async move {
        let mut samples = 0u64;
        while let Ok(Some(Ok(m))) = tokio::time::timeout(Duration::from_secs(5), fast.next()).await {
            let frame: Value = serde_json::from_str(&m.into_text().unwrap_or_default()).unwrap_or(Value::Null);
            if frame["type"] == "samples" && frame["run_id"] == run_id {
                samples += frame["count"].as_u64().unwrap();
            }
            if frame["type"] == "event" && frame["event"]["kind"] == "experiment_ended" {
                break;
            }
        }
        samples
    });
    let run = server.wait_for_run(&client, run_id, Duration::from_secs(20)).await;
    assert_eq!(run["status"], "completed");
    assert_eq!(fast_reader.await.unwrap(), 8000, "the fast client got every sample");

    drop(slow);
    assert_eq!(run["sample_count"], 8000, "and the archive lost nothing");
}

/// `PUT path` with a JSON body: the status and the JSON answer (Null if none).
#[tokio::test]
async fn identified_parameters_are_saved_as_the_rigs_own() {
    let server = Server::start();
    let client = server.client();
    let path = "/api/v1/rigs/sim/parameters";
    let none: Value = server.get_json(&client, path).await;
    assert_eq!(none, json!({"rig": "sim", "parameters": null, "source_runs": [], "saved_at": null}));

    let vibration = json!({"mode": "simulate", "muscle": "rub-125",
                           "reference": {"kind": "free_vibration", "initial_deg": 10}, "duration_s": 3});
    let run = server.run_to_end(&client, vibration, Duration::from_secs(10)).await;
    let id = run["id"].as_i64().unwrap();
    assert_eq!(run["status"], "completed", "{run}");
    let (kd, c) = (&run["identification"]["kd_nm_per_rad"], &run["identification"]["c_nm_s_per_rad"]);
    assert!(kd.as_f64().is_some_and(|kd| kd > 0.0) && c.as_f64().is_some_and(|c| c > 0.0), "{run}");

    let (status, saved) =
        server.put_json(&client, path, json!({"kd_nm_per_rad": kd, "c_nm_s_per_rad": c, "source_runs": [id]})).await;
    assert_eq!(status, StatusCode::OK, "{saved}");
    assert_eq!(saved["parameters"], json!({"kd_nm_per_rad": kd, "c_nm_s_per_rad": c}));
    assert_eq!((&saved["rig"], &saved["source_runs"]), (&json!("sim"), &json!([id])));
    assert!(saved["saved_at"].as_str().is_some_and(|t| t.ends_with('Z')), "{saved}");
    assert_eq!(server.get_json(&client, path).await, saved);

    // A later save replaces the first, optional parameters included.
    let all = json!({"kd_nm_per_rad": 1.5, "c_nm_s_per_rad": 0.02, "kc_m3": 3e-7, "theta_per_dp_rad_per_pa": 1e-5});
    let (status, replaced) = server.put_json(&client, path, all.clone()).await;
    assert_eq!(status, StatusCode::OK, "{replaced}");
    assert_eq!((&replaced["parameters"], &replaced["source_runs"]), (&all, &json!([])));
    assert_eq!(server.get_json(&client, path).await, replaced);

    // A valid body with `changes` applied (a null value removes the field).
    let with = |changes: Value| {
        let mut body = json!({"kd_nm_per_rad": 1.5, "c_nm_s_per_rad": 0.02});
        for (k, v) in changes.as_object().unwrap() {
            match v {
                Value::Null => body.as_object_mut().unwrap().remove(k),
                v => body.as_object_mut().unwrap().insert(k.clone(), v.clone()),
            };
        }
        body
    };
    let refused = [
        ("negative kd", with(json!({"kd_nm_per_rad": -1})), 422, Some("kd_nm_per_rad")),
        ("zero c", with(json!({"c_nm_s_per_rad": 0})), 422, Some("c_nm_s_per_rad")),
        ("missing c", with(json!({"c_nm_s_per_rad": null})), 422, Some("c_nm_s_per_rad")),
        ("kc not a number", with(json!({"kc_m3": "big"})), 422, Some("kc_m3")),
        ("unknown field", with(json!({"j_kg_m2": 1})), 422, Some("j_kg_m2")),
        ("unknown source run", with(json!({"source_runs": [id, 999_999]})), 422, Some("source_runs")),
        ("source runs not ids", with(json!({"source_runs": ["a"]})), 422, Some("source_runs")),
        ("not an object", json!([1.5, 0.02]), 400, None),
    ];
    for (name, body, expected, field) in refused {
        let (status, problem) = server.put_json(&client, path, body).await;
        assert_eq!(status.as_u16(), expected, "{name}: {problem}");
        assert_eq!(problem["field"].as_str(), field, "{name}: {problem}");
        if name == "unknown source run" {
            assert!(problem["detail"].as_str().unwrap().contains("999999"), "{name}: {problem}");
        }
    }
    assert_eq!(server.get_json(&client, path).await, replaced, "refused saves change nothing");

    let response = client.get(server.url("/api/v1/rigs/nope/parameters")).send().await.unwrap();
    assert_eq!(response.status(), StatusCode::NOT_FOUND);
    assert_eq!(response.headers()["content-type"], "application/problem+json");
    let (status, problem) = server.put_json(&client, "/api/v1/rigs/nope/parameters", json!({})).await;
    assert_eq!(status, StatusCode::NOT_FOUND, "{problem}");

    // The static segment does not shadow the rig commands beside it: the stop reaches the core,
    // which says there is nothing to stop.
    server.wait_for_rig(&client).await;
    let (status, problem) = server.post_json(&client, "/api/v1/rigs/sim/stop", json!({})).await;
    assert_eq!(status, StatusCode::CONFLICT, "{problem}");
    assert!(problem["detail"].as_str().unwrap_or_default().contains("stop: no experiment is running"), "{problem}");
}

#[tokio::test]
async fn a_realtime_free_vibration_on_the_rig_is_released_and_identified() {
    let server = Server::start();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let body = json!({"rig": "sim", "mode": "realtime", "reference": {"kind": "free_vibration", "initial_deg": 10}, "duration_s": 3});
    let run = server.run_to_end(&client, body, Duration::from_secs(20)).await;
    assert_eq!(run["status"], "completed", "{run}");
    // The core released the link from 10° (the rig's first sample), and Table 3.2's RUB-125 Kd and
    // c come back from the decay.
    let samples = server.get_json(&client, &format!("/api/v1/runs/{}/samples?max_points=10", run["id"])).await;
    assert!((samples["theta_deg"][0].as_f64().unwrap() - 10.0).abs() < 0.1, "{samples}");
    let kd = run["identification"]["kd_nm_per_rad"].as_f64().unwrap_or(0.0);
    let c = run["identification"]["c_nm_s_per_rad"].as_f64().unwrap_or(0.0);
    assert!((kd - 82.2).abs() / 82.2 < 0.02, "Kd {kd}: {run}");
    assert!((c - 0.476).abs() / 0.476 < 0.05, "c {c}: {run}");
    // Open-loop runs are found by controller=none.
    let open_loop = server.get_json(&client, "/api/v1/runs?controller=none").await;
    assert_eq!((open_loop["total"].as_i64(), &open_loop["runs"][0]["id"]), (Some(1), &run["id"]), "{open_loop}");
    let closed_loop = server.get_json(&client, "/api/v1/runs?controller=pi").await;
    assert_eq!(closed_loop["total"], 0, "{closed_loop}");
}

#[tokio::test]
async fn the_stability_check_takes_identified_parameters_in_place_of_the_tables() {
    let server = Server::start();
    let client = server.client();
    let body = |plant: Value| {
        json!({"muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5},
               "duration_s": 3, "plant": plant})
    };
    let (status, table) = server.post_json(&client, "/api/v1/analysis", body(json!({}))).await;
    assert_eq!(status, StatusCode::OK, "{table}");
    let (status, soft) = server.post_json(&client, "/api/v1/analysis", body(json!({"kd_nm_per_rad": 30.0}))).await;
    assert_eq!(status, StatusCode::OK, "{soft}");
    let (pm_table, pm_soft) = (table["phase_margin_deg"].as_f64().unwrap(), soft["phase_margin_deg"].as_f64().unwrap());
    assert!((pm_table - 8.8).abs() < 0.1, "Table 4.1: {table}");
    assert!((pm_soft - pm_table).abs() > 1.0, "a softer spring moves the margin: {pm_soft} vs {pm_table}");
    let (status, problem) = server.post_json(&client, "/api/v1/analysis", body(json!({"c_nm_s_per_rad": -1}))).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{problem}");
    assert_eq!(problem["field"], "plant.c_nm_s_per_rad", "{problem}");
}

/// A run's samples read back as CSV (the report's units) and turned into rt-core samples.
async fn samples_from_csv(server: &Server, client: &reqwest::Client, run_id: i64) -> Vec<rt_core::experiment::Sample> {
    let url = server.url(&format!("/api/v1/runs/{run_id}/samples?format=csv"));
    let csv = client.get(url).send().await.unwrap().text().await.unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let column = |name: &str| header.iter().position(|h| *h == name).unwrap_or_else(|| panic!("{name}: {header:?}"));
    let (t, theta, theta_ref, error, seq) =
        (column("t_s"), column("theta_deg"), column("theta_ref_deg"), column("error_deg"), column("seq"));
    lines
        .map(|line| {
            let v: Vec<f64> = line.split(',').map(|x| x.parse().unwrap()).collect();
            rt_core::experiment::Sample {
                seq: v[seq] as u64,
                t_s: v[t],
                theta_rad: v[theta].to_radians(),
                theta_ref_rad: v[theta_ref].to_radians(),
                error_rad: v[error].to_radians(),
                ..Default::default()
            }
        })
        .collect()
}

/// The metrics the server archived at the end of a run equal rt-core's batch `compute` of the
/// samples read back (within 1e-9: the CSV is in degrees), field for field.
fn assert_archived_metrics_match(run: &Value, samples: &[rt_core::experiment::Sample]) {
    let spec: rt_core::spec::ExperimentSpec = serde_json::from_value(run["spec"].clone()).unwrap();
    let config = spec.resolve().unwrap();
    let want = serde_json::to_value(rt_core::metrics::compute(&config, samples)).unwrap();
    let (got, want) = (run["metrics"].as_object().unwrap(), want.as_object().unwrap());
    // rt-core's metrics, plus the server's comparison with the launch's prediction.
    let server_keys = ["model_error_rms_deg", "overruns", "worst_lateness_us"];
    let rt_core_keys: Vec<&String> = got.keys().filter(|k| !server_keys.contains(&k.as_str())).collect();
    assert_eq!(rt_core_keys, want.keys().collect::<Vec<_>>(), "{run}");
    assert!(got.contains_key("model_error_rms_deg"), "a realtime run is compared with its prediction: {run}");
    for (name, w) in want {
        match (got[name].as_f64(), w.as_f64()) {
            (Some(g), Some(w)) => {
                assert!((g - w).abs() <= 1e-9 * w.abs().max(1.0), "{name}: archived {g}, recomputed {w}")
            }
            _ => assert_eq!(&got[name], w, "{name}"),
        }
    }
}

#[tokio::test]
async fn end_of_run_metrics_are_the_streaming_pass_over_the_archived_samples() {
    let server = Server::start();
    let client = server.client();
    server.wait_for_rig(&client).await;
    // A whole 3 s step: 3 chunks of 1000 samples and more (the archive writes every 250 ms).
    let run = server.run_to_end(&client, step(3.0), Duration::from_secs(20)).await;
    assert_eq!((run["status"].as_str(), run["sample_count"].as_i64()), (Some("completed"), Some(3000)), "{run}");
    let samples = samples_from_csv(&server, &client, run["id"].as_i64().unwrap()).await;
    assert_eq!(samples.len(), 3000);
    assert!(samples.windows(2).all(|w| w[1].seq == w[0].seq + 1), "in order, none missing");
    for name in
        ["delay_s", "rise_time_s", "overshoot_pct", "settling_time_s", "steady_state_error_deg", "max_speed_rad_s"]
    {
        assert!(run["metrics"][name].is_f64(), "{name}: {run}");
    }
    assert_archived_metrics_match(&run, &samples);

    // A run stopped early: "the last 10 %" is of what was recorded.
    let (status, body) = server.post_json(&client, "/api/v1/experiments", step(10.0)).await;
    assert_eq!(status, StatusCode::CREATED, "{body}");
    let run_id = body["run_id"].as_i64().unwrap();
    tokio::time::sleep(Duration::from_millis(1200)).await;
    let (status, _) = server.post_json(&client, "/api/v1/rigs/sim/stop", json!({})).await;
    assert_eq!(status, StatusCode::OK);
    let run = server.wait_for_run(&client, run_id, Duration::from_secs(10)).await;
    assert_eq!(run["status"], "stopped", "{run}");
    let samples = samples_from_csv(&server, &client, run_id).await;
    assert_eq!(samples.len() as i64, run["sample_count"].as_i64().unwrap());
    assert!(samples.len() > 500 && samples.len() < 10_000, "{}", samples.len());
    assert_archived_metrics_match(&run, &samples);
}

/// A run filter that is not what it names is refused (422 naming it), never read as "everything":
/// `from=%` sorted before every time, and a NUL in `text` ended the pattern.
#[tokio::test]
async fn run_filters_that_are_not_what_they_name_get_422() {
    let server = Server::start();
    let client = server.client();
    let simulated = json!({"mode": "simulate", "muscle": "rub-125", "controller": {"kind": "pi"},
                           "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 0.2});
    let (status, created) = server.post_json(&client, "/api/v1/experiments", simulated).await;
    assert!(status.is_success(), "{created}");
    for (query, field) in [
        ("from=%25", "from"),
        ("to=yesterday", "to"),
        ("from=2026-13-45", "from"),
        ("text=%00", "text"),
        ("text=a%0Ab", "text"),
    ] {
        let response = client.get(server.url(&format!("/api/v1/runs?{query}"))).send().await.unwrap();
        assert_eq!(response.status(), StatusCode::UNPROCESSABLE_ENTITY, "{query}");
        let problem: Value = response.json().await.unwrap();
        assert_eq!(problem["field"], field, "{query}: {problem}");
    }
    for (query, total) in
        [("from=2000-01-01", 1), ("to=2000-01-01T00:00:00Z", 0), ("text=nothing-like-it", 0), ("from=&to=&text=", 1)]
    {
        let list = server.get_json(&client, &format!("/api/v1/runs?{query}")).await;
        assert_eq!(list["total"], total, "{query}: {list}");
    }
}
