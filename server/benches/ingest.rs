//! Sustained ingest into one PostgreSQL archive, printing JSON figures: `SERVERS` real `muscle-lab`
//! servers (release, default 3), each driving its own simulated rig at 1 kHz, run a realtime
//! `DURATION_S` (default 60) step at once, all archived into one database. Each line gives a
//! server's samples expected and archived (lost = the difference), its core's loop overruns and
//! worst lateness (the run's metrics), and its CPU time; a last line gives the whole ingest rate
//! and the database's size. Target (issue 25): 0 lost samples.
//!
//! `cargo bench -p muscle-lab --bench ingest` (a throwaway PostgreSQL, `system_tests::postgres`),
//! or with `DATABASE=postgres://…` an empty database.

use std::time::{Duration, Instant};

use serde_json::{Value, json};

mod common;
use common::cpu_s;

fn count_env(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

async fn get(client: &reqwest::Client, url: &str) -> Value {
    client.get(url).send().await.expect("GET answers").json().await.expect("JSON")
}

#[tokio::main]
async fn main() {
    let servers = count_env("SERVERS", 3);
    let duration_s = count_env("DURATION_S", 60);
    let asked = std::env::var("DATABASE").unwrap_or_default();
    let cluster = asked.is_empty().then(|| system_tests::postgres::Postgres::start().expect("no PostgreSQL"));
    let database = match &cluster {
        Some(pg) => pg.create_database("ingest"),
        None => asked,
    };
    let dirs: Vec<tempfile::TempDir> = (0..servers).map(|_| tempfile::tempdir().expect("a data folder")).collect();
    let running: Vec<(String, common::BenchServer)> = dirs
        .iter()
        .enumerate()
        .map(|(i, dir)| {
            let rig = format!("rig-{}", i + 1);
            let name = format!("pc-{}", i + 1);
            let server = common::BenchServer::start_on(
                dir.path(),
                Some(&database),
                &["--sim-rig", &rig, "--server-name", &name],
            );
            (rig, server)
        })
        .collect();
    let clients: Vec<reqwest::Client> = running.iter().map(|(_, s)| s.client()).collect();
    for ((rig, server), client) in running.iter().zip(&clients) {
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            let status = get(client, &format!("{}/api/v1/rigs/{rig}", server.base)).await;
            if status["connected"] == true && status["loop"]["ticks"].as_u64().unwrap_or(0) > 0 {
                break;
            }
            assert!(Instant::now() < deadline, "{rig} never connected: {status}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
    let cpu_before: Vec<f64> = running.iter().map(|(_, s)| cpu_s(s.pid())).collect();
    let started = Instant::now();
    let mut runs = Vec::new();
    for ((rig, server), client) in running.iter().zip(&clients) {
        let body = json!({"rig": rig, "mode": "realtime", "controller": {"kind": "pi"},
                          "reference": {"kind": "step", "amplitude_deg": 5},
                          "duration_s": duration_s});
        let created: Value = client
            .post(format!("{}/api/v1/experiments", server.base))
            .json(&body)
            .send()
            .await
            .expect("POST /experiments answers")
            .json()
            .await
            .expect("JSON");
        runs.push(created["run_id"].as_i64().unwrap_or_else(|| panic!("a run: {created}")));
    }
    let mut archived_total = 0;
    for (((rig, server), client), (run_id, cpu_before)) in running.iter().zip(&clients).zip(runs.iter().zip(cpu_before))
    {
        let deadline = Instant::now() + Duration::from_secs(duration_s as u64 * 3 + 60);
        let run = loop {
            let run = get(client, &format!("{}/api/v1/runs/{run_id}", server.base)).await;
            if !matches!(run["status"].as_str(), Some("queued" | "running")) {
                break run;
            }
            assert!(Instant::now() < deadline, "run {run_id} never ended: {run}");
            tokio::time::sleep(Duration::from_millis(200)).await;
        };
        let expected = duration_s as i64 * 1000;
        let archived = run["sample_count"].as_i64().unwrap_or(0);
        archived_total += archived;
        println!(
            "{}",
            json!({"bench": "ingest", "rig": rig, "run_id": run_id, "status": run["status"], "rate_hz": 1000,
                   "samples_expected": expected, "samples_archived": archived, "lost": expected - archived,
                   "overruns": run["metrics"]["overruns"], "worst_lateness_us": run["metrics"]["worst_lateness_us"],
                   "server_cpu_s": ((cpu_s(server.pid()) - cpu_before) * 100.0).round() / 100.0})
        );
    }
    let seconds = started.elapsed().as_secs_f64();
    let size = cluster.as_ref().map(|pg| pg.psql("ingest", "SELECT pg_database_size('ingest')"));
    println!(
        "{}",
        json!({"bench": "ingest", "servers": servers, "duration_s": duration_s, "samples_archived": archived_total,
               "wall_s": (seconds * 10.0).round() / 10.0, "database_bytes": size})
    );
}
