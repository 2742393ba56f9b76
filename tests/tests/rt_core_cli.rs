//! `rt-core simulate` and `rt-core analyze` as a script uses them: JSON in, JSON out, exit codes.

use std::io::Write;
use std::process::{Command, Output, Stdio};

use system_tests::{binary, workspace_root};

fn rt_core(args: &[&str], stdin: &str) -> Output {
    let mut child = Command::new(binary("rt-core"))
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("rt-core starts");
    child.stdin.take().unwrap().write_all(stdin.as_bytes()).unwrap();
    child.wait_with_output().unwrap()
}

fn json(out: &Output) -> serde_json::Value {
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("stdout is JSON")
}

#[test]
fn the_shipped_example_simulates_and_writes_its_samples() {
    let example = workspace_root().join("examples/step-rub125.json");
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("samples.csv");
    let out = rt_core(&["simulate", example.to_str().unwrap(), "--samples-csv", csv.to_str().unwrap()], "");
    let result = json(&out);
    assert_eq!(result["status"], "completed");
    assert_eq!(result["trip"], serde_json::Value::Null);
    assert_eq!(result["samples"], 3000);
    let overshoot = result["metrics"]["overshoot_pct"].as_f64().unwrap();
    assert!(overshoot > 0.0 && overshoot < 100.0, "{result}");
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert!(lines.next().unwrap().starts_with("seq,t_s,theta_ref_rad,theta_rad"));
    assert_eq!(lines.count(), 3000);
}

/// The issue's own example (2 ms lag) rings far more than the shipped default (1 ms): what the loop
/// analysis predicts (phase margin 4.9° against 8.8°).
#[test]
fn more_pressure_lag_means_more_overshoot() {
    let overshoot = |file: &str| {
        let path = workspace_root().join("examples").join(file);
        json(&rt_core(&["simulate", path.to_str().unwrap()], ""))["metrics"]["overshoot_pct"].as_f64().unwrap()
    };
    let (fast, slow) = (overshoot("step-rub125.json"), overshoot("step-rub125-lag-2ms.json"));
    assert!(slow > 2.0 * fast, "1 ms: {fast} %, 2 ms: {slow} %");
}

#[test]
fn stdin_descriptions_and_identification_results() {
    let out = rt_core(
        &["simulate", "-"],
        r#"{"muscle": "am-02", "reference": {"kind": "free_vibration", "initial_deg": 10}, "duration_s": 3}"#,
    );
    let result = json(&out);
    let kd = result["identification"]["kd_nm_per_rad"].as_f64().unwrap();
    assert!((kd - 12.72).abs() / 12.72 < 0.03, "{result}");
    assert!(result["identification"]["c_nm_s_per_rad"].as_f64().is_some());
}

#[test]
fn bad_descriptions_exit_2_with_a_message_and_no_panic() {
    let cases = [
        ("not json", "invalid experiment description"),
        (
            r#"{"muscle": "rub-125", "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1, "controller": {"kind": "pid"}}"#,
            "unknown variant `pid`",
        ),
        (
            r#"{"muscle": "rub-125", "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1, "controller": {"kind": "pi", "kp": 1e400}}"#,
            "number out of range",
        ),
        (
            r#"{"muscle": "rub-125", "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": -1, "controller": {"kind": "pi"}}"#,
            "duration_s",
        ),
        (
            r#"{"muscle": "rub-125", "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1, "controller": {"kind": "pi"}, "extra": true}"#,
            "unknown field `extra`",
        ),
    ];
    for subcommand in ["simulate", "analyze"] {
        for (input, expected) in cases {
            let out = rt_core(&[subcommand, "-"], input);
            let stderr = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(2), "{subcommand} {input}: {stderr}");
            assert!(stderr.contains(expected), "{subcommand} {input}: {stderr}");
            assert!(!stderr.contains("panicked"), "{stderr}");
            assert!(out.stdout.is_empty());
        }
    }
    let out = rt_core(&["simulate", "/no/such/file.json"], "");
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn analyze_reports_stability_and_margins() {
    let out = rt_core(
        &["analyze", "-"],
        r#"{"muscle": "am-02", "controller": {"kind": "pi", "kp": 120, "ki": 1300}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 3}"#,
    );
    let result = json(&out);
    assert_eq!(result["stable"], true, "{result}");
    assert!(result["poles"].as_array().unwrap().len() >= 3);
    assert!(result["phase_margin_deg"].as_f64().unwrap() > 0.0);
    assert!(result["gain_margin_db"].as_f64().unwrap() > 0.0);
    assert!(result["delay_margin_s"].as_f64().unwrap() > 0.0);

    let out = rt_core(
        &["analyze", "-"],
        r#"{"muscle": "rub-125", "controller": {"kind": "pi", "kp": 65, "ki": 1000}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 3, "plant": {"pressure_lag_s": 0.05}}"#,
    );
    assert_eq!(json(&out)["stable"], false);
}
