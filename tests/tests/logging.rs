//! The server's log as operations read it: `--log-format json` writes one JSON object a line on
//! stderr with the event's fields flattened (a launch naming its rig and run, a refusal with its
//! status, the run's end with its status and end reason, the E-STOP, a queue's pause), the default
//! text format a human line, and stdout keeps only what it always held (the listening line and the
//! first start's sign-in link).

use std::time::Duration;

use reqwest::StatusCode;
use serde_json::{Value, json};
use system_tests::Server;

fn step(duration_s: f64) -> Value {
    json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
           "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": duration_s})
}

const PATIENCE: Duration = Duration::from_secs(10);

/// The first log line that is JSON and of which `found` holds, waited for.
fn json_line(server: &Server, found: impl Fn(&Value) -> bool) -> Value {
    let found = |line: &str| serde_json::from_str::<Value>(line).is_ok_and(|v| found(&v));
    serde_json::from_str(&server.wait_for_log(PATIENCE, found)).expect("JSON")
}

/// The first JSON log line whose `message` is `message`, waited for.
fn message(server: &Server, message: &str) -> Value {
    json_line(server, |v| v["message"] == message)
}

#[tokio::test]
async fn the_json_log_has_a_line_for_each_launch_refusal_end_estop_and_pause() {
    let server = Server::start_logging(&["--log-format", "json"], "info");
    let client = server.client();
    server.wait_for_rig(&client).await;

    let (status, body) = server.post_json(&client, "/api/v1/experiments", step(10.0)).await;
    assert_eq!(status, StatusCode::CREATED, "{body}");
    let run_id = body["run_id"].as_i64().unwrap();
    let launched = json_line(&server, |v| v["message"] == "run launched" && v["run_id"] == run_id);
    assert_eq!(launched["level"], "INFO", "{launched}");
    assert_eq!(launched["target"], "muscle_lab::launch", "{launched}");
    assert!(launched["timestamp"].is_string(), "{launched}");
    assert_eq!(launched["rig"], "sim", "{launched}");
    assert_eq!(launched["mode"], "realtime", "{launched}");
    assert_eq!(launched["launched_by"], "token:tests-admin", "{launched}");
    assert_eq!(launched["reference_kind"], "step", "{launched}");
    assert_eq!(launched["controller_kind"], "pi", "{launched}");
    assert!(launched.get("queue_item").is_none(), "no queue launched it: {launched}");

    // A second launch during the run is refused: one line with the answer's status.
    let (status, _) = server.post_json(&client, "/api/v1/experiments", step(1.0)).await;
    assert_eq!(status, StatusCode::CONFLICT);
    let refused = message(&server, "launch refused");
    assert_eq!((refused["level"].as_str(), refused["status"].as_u64()), (Some("WARN"), Some(409)), "{refused}");
    assert_eq!(refused["rig"], "sim", "{refused}");
    assert!(refused["why"].as_str().unwrap().contains(&format!("run {run_id}")), "{refused}");

    tokio::time::sleep(Duration::from_millis(300)).await;
    let (status, _) = server.post_json(&client, "/api/v1/rigs/sim/estop", json!({})).await;
    assert_eq!(status, StatusCode::OK);
    let estop = message(&server, "E-STOP");
    assert_eq!((estop["level"].as_str(), estop["rig"].as_str()), (Some("WARN"), Some("sim")), "{estop}");
    assert_eq!((estop["by"].as_str(), estop["via"].as_str()), (Some("token:tests-admin"), Some("token")), "{estop}");
    let ended = json_line(&server, |v| v["message"] == "run ended" && v["run_id"] == run_id);
    assert_eq!(ended["level"], "WARN", "a safety stop is a warning: {ended}");
    assert_eq!((ended["status"].as_str(), ended["end_reason"].as_str()), (Some("tripped"), Some("estop")), "{ended}");
    assert_eq!((ended["rig"].as_str(), ended["archived"].as_bool()), (Some("sim"), Some(true)), "{ended}");

    // A gain change with no run going is refused, as a launch is.
    let (status, _) = server.put_json(&client, "/api/v1/rigs/sim/gains", json!({"controller": {"kind": "pi"}})).await;
    assert_eq!(status, StatusCode::CONFLICT);
    let refused = message(&server, "gain change refused");
    assert_eq!((refused["status"].as_u64(), refused["what"].as_str()), (Some(409), Some("gain change")), "{refused}");

    // The rig is tripped: a queued item's launch is refused, naming the item, and the queue pauses.
    let item = json!({"experiment": {"controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1}});
    let (status, created) = server.post_json(&client, "/api/v1/rigs/sim/queue", item).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    let item_id = created["item_id"].as_i64().unwrap();
    let refused = json_line(&server, |v| v["message"] == "launch refused" && v["queue_item"] == item_id);
    assert!(refused["why"].as_str().unwrap().contains("tripped"), "{refused}");
    let paused = message(&server, "queue paused");
    assert_eq!(paused["rig"], "sim", "{paused}");
    assert!(paused["why"].as_str().unwrap().contains(&format!("item {item_id}: the launch was refused")), "{paused}");
    let (status, body) = server.post_json(&client, "/api/v1/rigs/sim/queue/pause", json!({})).await;
    assert_eq!(status, StatusCode::OK, "{body}");
    json_line(&server, |v| v["message"] == "queue paused" && v["why"] == "paused by token:tests-admin");

    // Every line of the server's own is one JSON object (the supervised core's warnings, from
    // another process on the same stderr, are its plain `rt-core: ...` lines).
    for line in server.log_lines().iter().filter(|l| !l.starts_with("rt-core:")) {
        let value: Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("not JSON ({e}): {line}"));
        assert!(value["level"].is_string() && value["message"].is_string(), "{line}");
    }
    // Standard output holds what it always held: the listening line and the first start's link.
    let stdout = server.stdout_lines();
    assert!(serde_json::from_str::<Value>(&stdout[0]).unwrap()["listening"].is_string(), "{stdout:?}");
    for line in &stdout[1..] {
        let value: Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("stdout: not JSON ({e}): {line}"));
        assert!(value["sign_in_url"].is_string() && value.get("level").is_none(), "stdout: {line}");
    }
}

#[tokio::test]
async fn the_text_log_has_a_human_line_for_a_launch_and_its_end() {
    let server = Server::start_logging(&[], "info");
    let client = server.client();
    server.wait_for_rig(&client).await;
    let run = server.run_to_end(&client, step(0.5), PATIENCE).await;
    assert_eq!(run["status"], "completed", "{}", server.explain(&client, &run).await);
    let id = run["id"].as_i64().unwrap();
    let launched = server.wait_for_log(PATIENCE, |l| l.contains("run launched") && l.contains(&format!("run_id={id}")));
    assert!(launched.contains("INFO") && launched.contains("rig=\"sim\""), "{launched}");
    assert!(serde_json::from_str::<Value>(&launched).is_err(), "a human line: {launched}");
    let ended = server.wait_for_log(PATIENCE, |l| l.contains("run ended") && l.contains(&format!("run_id={id}")));
    assert!(ended.contains("INFO") && ended.contains("status=\"completed\""), "{ended}");
    assert!(server.stdout_lines().iter().all(|l| !l.contains("run launched")), "the log is not on stdout");
}
