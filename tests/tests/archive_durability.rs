//! The archive keeps what it is given, whatever happens around it: one server per data folder
//! (a second one is refused before it touches anything).

use std::process::Command;
use std::time::Duration;

use serde_json::json;
use system_tests::{Server, binary};

#[tokio::test]
async fn a_second_server_on_the_same_data_folder_is_refused_and_leaves_the_first_ones_run_alone() {
    let data = tempfile::tempdir().unwrap();
    let first = Server::start_in_with_args(data.path(), &[]);
    let admin = first.client();
    first.wait_for_rig(&admin).await;
    let body = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 4});
    let (status, created) = first.post_json(&admin, "/api/v1/experiments", body).await;
    assert!(status.is_success(), "{created}");
    let run_id = created["run_id"].as_i64().unwrap();
    first.poll(&admin, "/api/v1/rigs/sim", Duration::from_secs(10), |r| r["running_run"] == run_id).await;
    let queue_before = first.get_json(&admin, "/api/v1/rigs/sim/queue").await;

    let second = Command::new(binary("muscle-lab"))
        .arg("--data-dir")
        .arg(data.path())
        .args(["--bind", "127.0.0.1:0"])
        .output()
        .expect("the second server runs");
    let said = String::from_utf8_lossy(&second.stderr);
    assert_eq!(second.status.code(), Some(2), "{said}");
    let expected = format!("data folder {} is in use by pid {}", data.path().display(), first.child.id());
    assert!(said.contains(&expected), "{said}");

    // The first server's run went on to its end, recorded as it happened, its queue untouched.
    let run = first.wait_for_run(&admin, run_id, Duration::from_secs(20)).await;
    assert_eq!(run["status"], "completed", "{run}");
    let rig = first.get_json(&admin, "/api/v1/rigs/sim").await;
    assert_eq!(rig["connected"], true, "its core's socket is still its own: {rig}");
    assert_eq!(first.get_json(&admin, "/api/v1/rigs/sim/queue").await["state"], queue_before["state"]);
}
