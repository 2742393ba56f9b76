//! A lab with several rig PCs and one PostgreSQL archive: two servers, each driving its own
//! simulated rig, and an archive-only server (`--no-rigs`) that shows every rig's runs. Each rig
//! has one server at a time (a third asking for a held rig is refused with the holder's name), and
//! killing one server mid-run leaves the other's run alone, the killed one's `interrupted` when it
//! comes back.

use std::time::Duration;

use serde_json::{Value, json};
use system_tests::Server;
use system_tests::postgres::Postgres;

fn step(rig: &str, duration_s: f64) -> Value {
    json!({"rig": rig, "mode": "realtime", "controller": {"kind": "pi"},
           "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": duration_s})
}

/// A server on `url` in the data folder `dir` (which the caller keeps), with `args`.
fn server_on(url: &str, dir: &std::path::Path, args: &[&str]) -> Server {
    system_tests::engine::keep_archive_in(dir, url);
    Server::start_in_with_args(dir, args)
}

async fn wait_for_rig(server: &Server, client: &reqwest::Client, rig: &str) {
    server
        .poll(client, &format!("/api/v1/rigs/{rig}"), Duration::from_secs(30), |r| {
            r["connected"] == true && r["loop"]["ticks"].as_u64().unwrap_or(0) > 0
        })
        .await;
}

#[tokio::test]
async fn two_rig_servers_and_an_archive_only_one_share_a_postgresql_archive() {
    let Some(pg) = Postgres::start() else { return };
    let url = pg.create_database("lab");
    let (dir_a, dir_b, dir_c) =
        (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let mut a = server_on(&url, dir_a.path(), &["--sim-rig", "rig-a", "--server-name", "pc-a"]);
    let b = server_on(&url, dir_b.path(), &["--sim-rig", "rig-b", "--server-name", "pc-b"]);
    let (client_a, client_b) = (a.client(), b.client());
    wait_for_rig(&a, &client_a, "rig-a").await;
    wait_for_rig(&b, &client_b, "rig-b").await;

    // A third server asking for rig-a is refused, naming the server that drives it.
    let dir_d = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(system_tests::binary("muscle-lab"))
        .args(["--bind", "127.0.0.1:0", "--data-dir"])
        .arg(dir_d.path())
        .args(["--database", &url, "--sim-rig", "rig-a", "--server-name", "pc-d"])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(!out.status.success(), "a second owner of rig-a started");
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(said.contains("rig rig-a is driven by another server, pc-a"), "{said}");

    // Realtime runs on both rigs archive every sample.
    let (status, run_a) = a.post_json(&client_a, "/api/v1/experiments", step("rig-a", 1.5)).await;
    assert_eq!(status, 201, "{run_a}");
    let (status, run_b) = b.post_json(&client_b, "/api/v1/experiments", step("rig-b", 1.5)).await;
    assert_eq!(status, 201, "{run_b}");
    let (id_a, id_b) = (run_a["run_id"].as_i64().unwrap(), run_b["run_id"].as_i64().unwrap());
    assert_ne!(id_a, id_b, "run ids are unique across servers");
    for (server, client, id) in [(&a, &client_a, id_a), (&b, &client_b, id_b)] {
        let run = server.wait_for_run(client, id, Duration::from_secs(20)).await;
        assert_eq!((run["status"].as_str(), run["sample_count"].as_i64()), (Some("completed"), Some(1500)), "{run}");
    }

    // The archive-only server lists, filters and compares both rigs' runs, and serves their samples.
    let c = server_on(&url, dir_c.path(), &["--no-rigs", "--server-name", "archive"]);
    let client_c = c.client();
    let rigs: Value = c.get_json(&client_c, "/api/v1/rigs").await;
    assert_eq!(rigs["rigs"].as_array().map(Vec::len), Some(0), "an archive-only server drives no rig: {rigs}");
    let all: Value = c.get_json(&client_c, "/api/v1/runs").await;
    assert_eq!(all["total"], 2, "{all}");
    for (rig, id) in [("rig-a", id_a), ("rig-b", id_b)] {
        let runs: Value = c.get_json(&client_c, &format!("/api/v1/runs?rig={rig}")).await;
        assert_eq!(runs["runs"][0]["id"], id, "{runs}");
        let csv = client_c.get(c.url(&format!("/api/v1/runs/{id}/samples?format=csv"))).send().await.unwrap();
        assert_eq!(csv.text().await.unwrap().lines().count(), 1501);
    }
    let compared = client_c.get(c.url(&format!("/api/v1/compare?runs={id_a},{id_b}"))).send().await.unwrap();
    assert_eq!(compared.status(), 200);

    // Killing server A mid-run leaves B's run alone; A's is interrupted when A comes back, B's
    // long run is not (it is not A's to settle).
    let (_, long_a) = a.post_json(&client_a, "/api/v1/experiments", step("rig-a", 30.0)).await;
    let (_, long_b) = b.post_json(&client_b, "/api/v1/experiments", step("rig-b", 4.0)).await;
    let (long_a, long_b) = (long_a["run_id"].as_i64().unwrap(), long_b["run_id"].as_i64().unwrap());
    tokio::time::sleep(Duration::from_millis(1500)).await;
    a.kill();
    let a = server_on(&url, dir_a.path(), &["--sim-rig", "rig-a", "--server-name", "pc-a"]);
    let run: Value = a.get_json(&client_a, &format!("/api/v1/runs/{long_a}")).await;
    assert_eq!(run["status"], "interrupted", "{run}");
    let run = b.wait_for_run(&client_b, long_b, Duration::from_secs(20)).await;
    assert_eq!((run["status"].as_str(), run["sample_count"].as_i64()), (Some("completed"), Some(4000)), "{run}");
    assert_eq!(pg.psql("lab", "SELECT server FROM rig_owners WHERE rig = 'rig-a'"), "pc-a");
}
