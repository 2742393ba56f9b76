//! The pre-flight check as scripts meet it: `POST /analysis` gives one verdict that agrees with
//! what the simulator then does, and the server refuses an unsafe launch or gain change unless the
//! request acknowledges why, recording every verdict in the run's events.

use std::time::Duration;

use reqwest::StatusCode;
use serde_json::{Value, json};
use system_tests::Server;

fn step(controller: Value) -> Value {
    json!({"muscle": "rub-125", "controller": controller, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 5})
}

fn realtime(controller: Value, duration_s: f64) -> Value {
    json!({"rig": "sim", "mode": "realtime", "controller": controller,
           "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": duration_s})
}

#[tokio::test]
async fn the_verdict_sees_the_limit_cycle_the_margins_miss() {
    let server = Server::start();
    let client = server.client();
    // Table 4.2 on RUB-125: the linear loop has 9 dB and 12.8°, but the step limit-cycles.
    let (status, check) = server.post_json(&client, "/api/v1/analysis", step(json!({"kind": "pi_ff"}))).await;
    assert_eq!(status, StatusCode::OK, "{check}");
    assert_eq!(check["stable"], true, "the linear loop alone looks fine: {check}");
    assert_eq!(check["verdict"], "unsafe", "{}", check["reasons"]);
    assert!(check["reasons"].as_array().expect("reasons").contains(&json!("sustained_oscillation")), "{check}");
    assert_eq!(check["prediction"]["class"], "sustained_oscillation");
    let hz = check["prediction"]["frequency_hz"].as_f64().expect("a frequency");
    assert!((7.0..11.0).contains(&hz), "at about the lightly damped mode: {hz} Hz");
    assert!(check["prediction"]["trace"]["theta_deg"].as_array().is_some_and(|t| t.len() > 100 && t.len() <= 500));
    // And the simulator agrees: the same description run in full never settles.
    let mut body = step(json!({"kind": "pi_ff"}));
    body["mode"] = json!("simulate");
    let run = server.run_to_end(&client, body, Duration::from_secs(30)).await;
    assert_eq!(run["metrics"]["settled"], false, "{}", run["metrics"]);
    assert!(run["metrics"]["sustained_oscillation"]["frequency_hz"].as_f64().is_some_and(|f| (f - hz).abs() < 0.5));
    // Table 4.1 settles (its valves at a limit for much of the way), with margins below practice's:
    // a caution, which a launch does not need to acknowledge.
    let (_, check) = server.post_json(&client, "/api/v1/analysis", step(json!({"kind": "pi"}))).await;
    assert_eq!(
        (&check["verdict"], &check["prediction"]["metrics"]["settled"]),
        (&json!("caution"), &json!(true)),
        "{check}"
    );
    assert!(["settles", "saturated"].contains(&check["prediction"]["class"].as_str().unwrap_or_default()), "{check}");
    let reasons = check["reasons"].as_array().expect("reasons");
    assert!(reasons.iter().all(|r| r != "sustained_oscillation" && r != "unstable_linear"), "{check}");
    assert!(check["sensitivity_peak"].as_f64().is_some_and(|ms| ms > 2.0), "{check}");
}

#[tokio::test]
async fn an_unsafe_launch_is_refused_unless_acknowledged_and_the_verdict_is_recorded() {
    let server = Server::start();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let (status, problem) =
        server.post_json(&client, "/api/v1/experiments", realtime(json!({"kind": "pi_ff"}), 2.0)).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{problem}");
    assert_eq!(
        (&problem["field"], &problem["preflight"]["verdict"]),
        (&json!("acknowledge"), &json!("unsafe")),
        "{problem}"
    );
    assert!(problem["detail"].as_str().unwrap_or_default().contains("sustained_oscillation"), "{problem}");
    assert_eq!(server.get_json(&client, "/api/v1/runs").await["total"], 0, "nothing launched");

    let mut acknowledged = realtime(json!({"kind": "pi_ff"}), 2.0);
    acknowledged["acknowledge"] = json!(["sustained_oscillation"]);
    let (status, created) = server.post_json(&client, "/api/v1/experiments", acknowledged).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    let id = created["run_id"].as_i64().expect("a run id");
    let run = server.wait_for_run(&client, id, Duration::from_secs(15)).await;
    let preflight = run["events"].as_array().expect("events").iter().find(|e| e["kind"] == "preflight").cloned();
    let preflight = preflight.unwrap_or_else(|| panic!("the verdict is in the run's events: {}", run["events"]));
    assert_eq!(
        (&preflight["body"]["verdict"], &preflight["body"]["acknowledged"]),
        (&json!("unsafe"), &json!(["sustained_oscillation"]))
    );
    // The rig did what the check said: it never settled.
    assert_eq!(run["metrics"]["settled"], false, "{}", run["metrics"]);
    // An unknown reason is a clear 422.
    let mut wrong = realtime(json!({"kind": "pi"}), 1.0);
    wrong["acknowledge"] = json!(["it_is_fine"]);
    let (status, problem) = server.post_json(&client, "/api/v1/experiments", wrong).await;
    assert_eq!((status, &problem["field"]), (StatusCode::UNPROCESSABLE_ENTITY, &json!("acknowledge")), "{problem}");
}

#[tokio::test]
async fn an_unsafe_gain_change_is_refused_unless_acknowledged() {
    let server = Server::start();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let (status, created) =
        server.post_json(&client, "/api/v1/experiments", realtime(json!({"kind": "pi"}), 20.0)).await;
    assert_eq!(status, StatusCode::CREATED, "Table 4.1 is ok: {created}");
    let id = created["run_id"].as_i64().expect("a run id");
    tokio::time::sleep(Duration::from_millis(500)).await;
    let risky = json!({"controller": {"kind": "pi", "kp": 650, "ki": 10000}});
    let (status, problem) = server.put_json(&client, "/api/v1/rigs/sim/gains", risky.clone()).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{problem}");
    assert_eq!(problem["preflight"]["verdict"], "unsafe", "{problem}");
    let run = server.get_json(&client, &format!("/api/v1/runs/{id}")).await;
    assert_eq!(run["gain_history"], json!([]), "nothing applied: {}", run["gain_history"]);
    // Acknowledging exactly the reasons it gave lets it through, and it is recorded.
    let unsafe_reasons = system_tests::unsafe_reasons(&problem["preflight"]);
    let mut acknowledged = risky;
    acknowledged["acknowledge"] = json!(unsafe_reasons);
    let (status, applied) = server.put_json(&client, "/api/v1/rigs/sim/gains", acknowledged).await;
    assert_eq!(status, StatusCode::OK, "{applied}");
    let (status, _) = server.post_json(&client, "/api/v1/rigs/sim/stop", json!({})).await;
    assert!(status == StatusCode::OK || status == StatusCode::CONFLICT, "the run stops (or tripped already)");
    let run = server.wait_for_run(&client, id, Duration::from_secs(10)).await;
    assert_eq!(run["gain_history"].as_array().map(Vec::len), Some(1), "{}", run["gain_history"]);
    let checks: Vec<&Value> =
        run["events"].as_array().expect("events").iter().filter(|e| e["kind"] == "preflight").collect();
    assert_eq!(checks.len(), 2, "the launch's check and the gain change's: {checks:?}");
    assert_eq!(checks[1]["body"]["for"], "gains");
}

/// A live gain change is judged as what it is: the running run's own experiment, from its time now
/// with the gains it had until then. The valves of a 10° step saturate while it moves (its launch's
/// check says `saturated`); the same gains sent once it rests are not blamed for that past, and the
/// check and the change say from when they judged.
#[tokio::test]
async fn a_gain_change_is_judged_from_the_runs_time_now() {
    let server = Server::start();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let gains = json!({"controller": {"kind": "pi"}});
    let (status, problem) = server.post_json(&client, "/api/v1/rigs/sim/gains/check", gains.clone()).await;
    assert_eq!(status, StatusCode::CONFLICT, "no run to change: {problem}");
    let mut body = realtime(json!({"kind": "pi"}), 8.0);
    body["reference"]["amplitude_deg"] = json!(10);
    let (status, created) = server.post_json(&client, "/api/v1/experiments", body).await;
    assert_eq!(status, StatusCode::CREATED, "a caution launches: {created}");
    let id = created["run_id"].as_i64().expect("a run id");
    tokio::time::sleep(Duration::from_millis(3500)).await;
    let (status, check) = server.post_json(&client, "/api/v1/rigs/sim/gains/check", gains.clone()).await;
    assert_eq!(status, StatusCode::OK, "{check}");
    let from_s = check["prediction"]["from_s"].as_f64().expect("from_s");
    assert!((2.5..8.0).contains(&from_s), "judged from the run's time now: {from_s}");
    assert!(!check["reasons"].as_array().expect("reasons").contains(&json!("saturated")), "{}", check["reasons"]);
    let (status, changed) = server.put_json(&client, "/api/v1/rigs/sim/gains", gains).await;
    assert_eq!(status, StatusCode::OK, "{changed}");
    let run = server.wait_for_run(&client, id, Duration::from_secs(15)).await;
    let checks: Vec<&Value> =
        run["events"].as_array().expect("events").iter().filter(|e| e["kind"] == "preflight").collect();
    assert_eq!(checks.len(), 2, "the launch's check and the change's: {checks:?}");
    let (launch, change) = (&checks[0]["body"], &checks[1]["body"]);
    assert_eq!(launch["prediction"]["from_s"], 0.0, "{launch}");
    assert!(launch["reasons"].as_array().expect("reasons").contains(&json!("saturated")), "the launch's: {launch}");
    assert!(change["prediction"]["from_s"].as_f64().is_some_and(|t| t >= from_s), "{change}");
    assert!(!change["reasons"].as_array().expect("reasons").contains(&json!("saturated")), "{change}");
}

#[tokio::test]
async fn the_prediction_of_a_step_matches_what_the_rig_then_does() {
    let server = Server::start();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let run = server.run_to_end(&client, realtime(json!({"kind": "pi"}), 3.0), Duration::from_secs(20)).await;
    assert_eq!(run["status"], "completed", "{run}");
    let preflight = run["events"].as_array().expect("events").iter().find(|e| e["kind"] == "preflight").cloned();
    let trace = preflight.expect("a preflight event")["body"]["trace"].clone();
    let id = run["id"].as_i64().expect("an id");
    let samples = server.get_json(&client, &format!("/api/v1/runs/{id}/samples")).await;
    let (t, theta) = (samples["t_s"].as_array().expect("t"), samples["theta_deg"].as_array().expect("θ"));
    let (pt, ptheta) = (trace["t_s"].as_array().expect("t"), trace["theta_deg"].as_array().expect("θ"));
    // The measured angle at each predicted point (same tick times: every 1 ms from 0).
    let mut squares = 0.0;
    for (t_pred, theta_pred) in pt.iter().zip(ptheta) {
        let k = (t_pred.as_f64().expect("t") * 1000.0).round() as usize;
        let measured = theta[k.min(theta.len() - 1)].as_f64().expect("θ");
        assert!((t[k.min(t.len() - 1)].as_f64().expect("t") - t_pred.as_f64().expect("t")).abs() < 1e-9);
        squares += (measured - theta_pred.as_f64().expect("θ")).powi(2);
    }
    let rms = (squares / pt.len() as f64).sqrt();
    eprintln!("FIGURE model error of the prediction on the simulated rig: {rms:.4}° rms over {} points", pt.len());
    assert!(rms < 0.1, "the prediction follows the rig within the noise and quantization: {rms}°");
    assert!(run["metrics"]["model_error_rms_deg"].as_f64().is_some_and(|m| m < 0.1), "{}", run["metrics"]);
}
