//! A hardware rig as a technician runs it: `muscle-lab --rig-file examples/rigs/virtual-rub-125.toml`
//! supervises `rt-core serve --rig-file` for the rig file (the virtual board: the whole hardware path
//! without the board), beside the simulated rig, and a bad rig file stops the server at start with a
//! message naming the key.

use std::process::Command;
use std::time::Duration;

use serde_json::{Value, json};
use system_tests::{Server, binary, workspace_root};

const RIG: &str = "virtual-rub-125";

#[tokio::test]
async fn a_step_through_a_rig_file_on_the_virtual_board_delivers_every_sample() {
    let file = workspace_root().join("examples/rigs/virtual-rub-125.toml");
    let server = Server::start_with(&["--rig-file", file.to_str().expect("utf-8 path")]);
    let client = server.client();
    let rig = server
        .poll(&client, &format!("/api/v1/rigs/{RIG}"), Duration::from_secs(20), |rig| {
            rig["connected"] == true && rig["loop"]["ticks"].as_u64().unwrap_or(0) > 0
        })
        .await;
    assert_eq!(rig["rig"]["backend"], "virtual", "{rig}");
    assert_eq!(rig["rig"]["rate_hz"], 1000.0, "{rig}");
    assert!(rig["source"].as_str().is_some_and(|s| s.starts_with("rig file ")), "{rig}");
    // Beside the simulated rig.
    server.wait_for_rig(&client).await;

    let body = json!({"rig": RIG, "mode": "realtime", "controller": {"kind": "pi"},
                      "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 2});
    let run = server.run_to_end(&client, body, Duration::from_secs(20)).await;
    assert_eq!(run["status"], "completed", "{run}");
    let duration_s = 2.0;
    let rate_hz = 1000.0;
    assert_eq!(run["sample_count"], duration_s * rate_hz, "sample count = duration × rate: {run}");

    let id = run["id"].as_i64().or_else(|| run["run_id"].as_i64()).expect("a run id");
    let samples: Value = server.get_json(&client, &format!("/api/v1/runs/{id}/samples")).await;
    let t_s: Vec<f64> = samples["t_s"].as_array().expect("t_s").iter().map(|t| t.as_f64().unwrap()).collect();
    assert_eq!(t_s.len(), 2000);
    assert_eq!(t_s[0], 0.0);
    for pair in t_s.windows(2) {
        assert!((pair[1] - pair[0] - 1.0 / rate_hz).abs() < 1e-9, "a gap in the sequence: {pair:?}");
    }
    let theta_deg = samples["theta_deg"].as_array().expect("theta_deg");
    let last = theta_deg.last().and_then(Value::as_f64).expect("a last angle");
    assert!((last - 5.0).abs() < 1.0, "the step reached 5°: {last}");
}

/// Killing the server (SIGKILL) mid-run: its rig file's core sees its parent gone, ends the run on a
/// tick commanding the safe outputs and exits; the board's log ends with them.
#[tokio::test]
async fn killing_the_server_leaves_the_safe_outputs_last_in_the_boards_log() {
    let example = std::fs::read_to_string(workspace_root().join("examples/rigs/virtual-rub-125.toml")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("valves.csv");
    let daq = format!("kind = \"virtual\"\nlog_csv = {:?}", log.display().to_string());
    let file = dir.path().join("rig.toml");
    std::fs::write(&file, example.replacen("kind = \"virtual\"", &daq, 1)).unwrap();
    let mut server = Server::start_with(&["--rig-file", file.to_str().expect("utf-8 path")]);
    let client = server.client();
    let rig = server
        .poll(&client, &format!("/api/v1/rigs/{RIG}"), Duration::from_secs(20), |rig| {
            rig["connected"] == true && rig["core_pid"].as_u64().is_some()
        })
        .await;
    let core_pid = rig["core_pid"].as_u64().expect("the core's pid");
    let body = json!({"rig": RIG, "mode": "realtime", "controller": {"kind": "pi"},
                      "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 30});
    let (status, created) = server.post_json(&client, "/api/v1/experiments", body).await;
    assert_eq!(status, reqwest::StatusCode::CREATED, "{created}");
    let id = created["run_id"].as_i64().expect("a run id");
    server
        .poll(&client, &format!("/api/v1/runs/{id}"), Duration::from_secs(10), |run| {
            run["sample_count"].as_u64().unwrap_or(0) > 300
        })
        .await;
    server.kill();

    let core = std::path::PathBuf::from(format!("/proc/{core_pid}"));
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    while core.exists() && std::fs::read_to_string(core.join("stat")).is_ok_and(|s| !s.contains(") Z ")) {
        assert!(std::time::Instant::now() < deadline, "the core outlived its server");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let text = std::fs::read_to_string(&log).expect("the board's log");
    let rows: Vec<(u32, f64)> = text
        .lines()
        .skip(1)
        .filter(|l| !l.starts_with('#'))
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[1].parse().unwrap(), f[2].parse().unwrap())
        })
        .collect();
    for channel in [0, 1] {
        let written: Vec<f64> = rows.iter().filter(|r| r.0 == channel).map(|r| r.1).collect();
        let last = *written.last().expect("writes to the valve");
        assert!((last - 3.0).abs() <= 10.0 / 4096.0, "channel {channel} ended at {last} V, not the safe 3 V");
        assert!(written.iter().any(|v| (v - 3.0).abs() > 0.05), "channel {channel} never left the safe output");
    }
}

#[test]
fn a_bad_rig_file_stops_the_server_with_a_message_naming_the_key() {
    let example = std::fs::read_to_string(workspace_root().join("examples/rigs/virtual-rub-125.toml")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    for (from, to, expected) in [
        (
            "max_pressure_psi = 55",
            "max_pressure_psi = 80",
            "rig file: envelope.max_pressure_psi = 80 is wider than the RUB-125 preset's 55 psi",
        ),
        ("direction = 1", "direction = 3", "rig file: encoder.direction = 3 must be 1 or -1"),
        ("[daq]", "[daq]\nspeed = 3", "speed"),
    ] {
        let path = dir.path().join("bad.toml");
        std::fs::write(&path, example.replacen(from, to, 1)).unwrap();
        let out = Command::new(binary("muscle-lab"))
            .args(["--bind", "127.0.0.1:0", "--data-dir"])
            .arg(dir.path())
            .arg("--rig-file")
            .arg(&path)
            .output()
            .expect("muscle-lab runs");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{to}: started anyway");
        assert!(stderr.contains(expected), "{to}: {stderr}");
        assert!(stderr.contains("--rig-file"), "{to}: {stderr}");
        assert!(!String::from_utf8_lossy(&out.stdout).contains("listening"), "{to}: it never listened");
    }
}

/// The zero procedure from the console's API: the arm at rest, the core measures the encoder count
/// and the sensors' offsets, answers with them, records a `zeroed` event and the audit log the
/// request; the simulated rig has nothing to zero and says so.
#[tokio::test]
async fn the_zero_procedure_answers_what_it_measured_and_is_recorded() {
    let file = workspace_root().join("examples/rigs/virtual-rub-125.toml");
    let server = Server::start_with(&["--rig-file", file.to_str().expect("utf-8 path")]);
    let client = server.client();
    server
        .poll(&client, &format!("/api/v1/rigs/{RIG}"), Duration::from_secs(20), |rig| {
            rig["connected"] == true && rig["loop"]["ticks"].as_u64().unwrap_or(0) > 0
        })
        .await;
    let (status, reply) = server.post_json(&client, &format!("/api/v1/rigs/{RIG}/zero"), json!({})).await;
    assert_eq!(status, reqwest::StatusCode::OK, "{reply}");
    assert_eq!((reply["command"].as_str(), reply["acknowledged"].as_bool()), (Some("zero"), Some(true)), "{reply}");
    let zero = &reply["zero"];
    assert!(zero["zero_counts"].is_i64() && zero["p1_offset_psi"].is_f64(), "what was measured: {reply}");
    // At rest the arm is at θ ≈ 0 and both sensors read about the rest pressure (the safe outputs).
    assert!(zero["theta_before_deg"].as_f64().is_some_and(|t| t.abs() < 0.5), "{zero}");
    let audit = server.get_json(&client, "/api/v1/audit?action=zero").await;
    assert_eq!(audit["entries"][0]["outcome"], "ok", "{audit}");
    let (status, refused) = server.post_json(&client, "/api/v1/rigs/sim/zero", json!({})).await;
    assert_eq!(status, reqwest::StatusCode::UNPROCESSABLE_ENTITY, "the simulator has no zero: {refused}");
    // A JSON `null` body is no request (the document allows it; schemathesis sent it).
    let (status, refused) = server.post_json(&client, "/api/v1/rigs/sim/zero", Value::Null).await;
    assert_eq!(status, reqwest::StatusCode::UNPROCESSABLE_ENTITY, "null is no request, not malformed: {refused}");
    let (status, refused) =
        server.post_json(&client, &format!("/api/v1/rigs/{RIG}/zero"), json!({"rest_pressure_psi": -3})).await;
    assert_eq!(status, reqwest::StatusCode::UNPROCESSABLE_ENTITY, "{refused}");
    assert_eq!(refused["field"], "rest_pressure_psi", "{refused}");
}

/// A rig file's identified parameters are the rig's model until the server has saved its own: the
/// pre-flight check of a launch on it predicts with them (so its verdict is about the plant the
/// rig runs), and `GET /rigs/{rig}/parameters` shows them for the console's own check.
#[tokio::test]
async fn a_rig_files_identified_parameters_are_the_preflight_model() {
    let example = std::fs::read_to_string(workspace_root().join("examples/rigs/virtual-rub-125.toml")).unwrap();
    let stiffer = example.replacen(
        "# [muscle.identified]\n# kd_nm_per_rad = 99.5",
        "[muscle.identified]\nkd_nm_per_rad = 160",
        1,
    );
    assert_ne!(stiffer, example, "the example still has its commented identified section");
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("rig.toml");
    std::fs::write(&file, stiffer).unwrap();
    let server = Server::start_with(&["--rig-file", file.to_str().expect("utf-8 path")]);
    let client = server.client();
    server.poll(&client, &format!("/api/v1/rigs/{RIG}"), Duration::from_secs(20), |rig| rig["connected"] == true).await;
    let parameters = server.get_json(&client, &format!("/api/v1/rigs/{RIG}/parameters")).await;
    assert_eq!((&parameters["parameters"], &parameters["rig_file"]), (&Value::Null, &json!({"kd_nm_per_rad": 160.0})));
    server.wait_for_rig(&client).await;
    let sim = server.get_json(&client, "/api/v1/rigs/sim/parameters").await;
    assert!(sim.get("rig_file").is_none(), "the simulator has no rig file: {sim}");

    let description =
        json!({"controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 2});
    let mut launch = description.clone();
    launch["rig"] = json!(RIG);
    launch["mode"] = json!("realtime");
    let run = server.run_to_end(&client, launch, Duration::from_secs(30)).await;
    assert_eq!(run["status"], "completed", "{run}");
    let checked =
        run["events"].as_array().into_iter().flatten().find(|e| e["kind"] == "preflight").expect("a pre-flight event");
    let predicted = |plant: Value| {
        let mut body = description.clone();
        body["muscle"] = json!("rub-125");
        body["rate_hz"] = json!(1000);
        body["plant"] = plant;
        let (server, client) = (&server, &client);
        async move {
            let (status, analysis) = server.post_json(client, "/api/v1/analysis", body).await;
            assert_eq!(status, reqwest::StatusCode::OK, "{analysis}");
            let mut prediction = analysis["prediction"].clone();
            prediction.as_object_mut().expect("a prediction").remove("trace");
            prediction
        }
    };
    let body = checked["body"].clone();
    let event = if body.is_object() && body.get("prediction").is_some() { body } else { checked.clone() };
    assert_eq!(event["prediction"], predicted(json!({"kd_nm_per_rad": 160})).await, "predicted with the rig file's Kd");
    assert_ne!(event["prediction"], predicted(json!({})).await, "not with Table 4.1's");
    let error = run["metrics"]["model_error_rms_deg"].as_f64().expect("a model error");
    eprintln!("FIGURE pre-flight on a rig file's Kd 160: the run's θ against the prediction, RMS {error:.3}°");
}

/// A real rig's hardware safety lines on the virtual board: the E-STOP chain (`[estop_input]`) and
/// the valves' power relay's charge pump (`[enable_output]`). The chain opens 6 s into the board's
/// life, mid-run, and closes again at 10 s: the run ends `estop` with the trip `hardware_estop` and
/// the lines' edges among its events, the rig shows the chain open and the valve power off, and a
/// clear-trip is refused (409) while the chain is open and works once it has closed.
#[tokio::test]
async fn the_rigs_own_estop_chain_ends_a_run_and_holds_the_trip_until_it_closes() {
    let dir = tempfile::tempdir().unwrap();
    let file = system_tests::virtual_rig_with_safety_lines(dir.path(), 6.0, 10.0);
    let server = Server::start_with(&["--rig-file", file.to_str().expect("utf-8 path")]);
    let client = server.client();
    let path = format!("/api/v1/rigs/{RIG}");
    let rig = server
        .poll(&client, &path, Duration::from_secs(20), |rig| {
            rig["connected"] == true && rig["estop_input"] == "closed" && rig["valve_power"] == "enabled"
        })
        .await;
    assert_eq!(rig["rig"]["safety_lines"], json!({"estop_input": true, "enable_output": true}), "{rig}");
    assert_eq!((&rig["state"]["estop_input"], &rig["tripped"]), (&json!("closed"), &json!(false)), "{rig}");

    let body = json!({"rig": RIG, "mode": "realtime", "controller": {"kind": "pi"},
                      "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 30});
    let (status, created) = server.post_json(&client, "/api/v1/experiments", body).await;
    assert_eq!(status, reqwest::StatusCode::CREATED, "launched before the chain opens: {created}");
    let id = created["run_id"].as_i64().expect("a run id");
    let run = server.wait_for_run(&client, id, Duration::from_secs(20)).await;
    assert_eq!((&run["status"], &run["end_reason"]), (&json!("tripped"), &json!("estop")), "{run}");
    let detail = run["end_detail"].as_str().unwrap_or_default();
    assert!(detail.starts_with("the hardware E-STOP chain opened at t = "), "{run}");
    let events = run["events"].as_array().expect("the run's events");
    let has = |kind: &str, field: &str, value: Value| {
        events.iter().any(|e| e["kind"] == kind && (e["body"][field] == value || e[field] == value))
    };
    assert!(has("estop_input", "open", json!(true)), "the chain's edge: {events:?}");
    assert!(has("valve_power", "enabled", json!(false)), "the valves' power off: {events:?}");
    let ended = events.iter().find(|e| e["kind"] == "experiment_ended").expect("its end");
    let ended = if ended["body"].is_object() { &ended["body"] } else { ended };
    assert_eq!((&ended["reason"], &ended["trip"]["reason"]), (&json!("estop"), &json!("hardware_estop")), "{ended}");

    let rig = server.poll(&client, &path, Duration::from_secs(5), |rig| rig["valve_power"] == "off").await;
    assert_eq!((&rig["estop_input"], &rig["trip"]["reason"]), (&json!("open"), &json!("hardware_estop")), "{rig}");
    let clear = format!("/api/v1/rigs/{RIG}/clear-trip");
    let (status, refused) = server.post_json(&client, &clear, json!({})).await;
    assert_eq!(status, reqwest::StatusCode::CONFLICT, "refused while the chain is open: {refused}");
    assert!(refused["detail"].as_str().is_some_and(|d| d.contains("E-STOP chain is open")), "{refused}");

    let rig = server.poll(&client, &path, Duration::from_secs(15), |rig| rig["estop_input"] == "closed").await;
    assert_eq!(rig["tripped"], true, "a closed chain clears nothing by itself: {rig}");
    let (status, cleared) = server.post_json(&client, &clear, json!({})).await;
    assert_eq!(status, reqwest::StatusCode::OK, "{cleared}");
    server
        .poll(&client, &path, Duration::from_secs(5), |rig| rig["tripped"] == false && rig["valve_power"] == "enabled")
        .await;
}
