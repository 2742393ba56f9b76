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
    let client = reqwest::Client::new();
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
