//! Throughput of simulated runs, printing JSON figures: the real `muscle-lab` (release) over a fresh
//! data folder takes `SWEEPS` batches (default 3) of `RUNS` simulated 10 s, 1 kHz step runs (default
//! 500, a grid over `controller.kp`) through `POST /batches`, one after the other; each prints its
//! runs a second, from the POST until `GET /batches/{id}` says `completed`, and the server's CPU time
//! a run (user + system, from /proc). Then `muscle-lab rt-core simulate` runs a 1000 s simulated
//! step as a whole process (`LONG_RUNS` times, default 3), printing each run's wall time and
//! real-time factor. Targets (issue 25): ≥ 150 runs/s on the 2-core reference machine, and a
//! 1000 s run at ≥ 10,000× real time. Figures depend on what else the machine runs: compare the
//! server's CPU time a run when it is shared.
//!
//! `DATABASE=postgres` keeps the archive in a throwaway PostgreSQL (`system_tests::postgres`), or
//! `DATABASE=postgres://…` in that (empty) database; `WORKERS=N` (default 0) then starts N
//! `muscle-lab worker`s on this machine beside the server, which take the batch's jobs with it
//! (their CPU time is reported too).
//!
//! `cargo bench -p muscle-lab --bench sweep`
//! `DATABASE=postgres WORKERS=2 LONG_RUNS=0 cargo bench -p muscle-lab --bench sweep`

use std::time::{Duration, Instant};

mod common;
use common::cpu_s;
use serde_json::{Value, json};

fn count_env(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn step(duration_s: f64) -> Value {
    json!({"muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5},
           "duration_s": duration_s})
}

#[tokio::main]
async fn main() {
    let sweeps = count_env("SWEEPS", 3);
    let runs = count_env("RUNS", 500);
    let long_runs = count_env("LONG_RUNS", 3);
    let dir = tempfile::tempdir().expect("a data folder");
    let asked = std::env::var("DATABASE").unwrap_or_default();
    let cluster = (asked == "postgres").then(|| {
        system_tests::postgres::Postgres::start().expect("no PostgreSQL: install it, or give DATABASE=postgres://…")
    });
    let database = match &cluster {
        Some(pg) => Some(pg.create_database("sweep")),
        None => (!asked.is_empty()).then_some(asked),
    };
    let engine = if database.is_some() { "postgres" } else { "sqlite" };
    let server = common::BenchServer::start_on(dir.path(), database.as_deref(), &[]);
    let workers: Vec<common::BenchWorker> = match &database {
        Some(url) => (1..=count_env("WORKERS", 0)).map(|i| common::BenchWorker::start(url, &format!("w{i}"))).collect(),
        None => Vec::new(),
    };
    let worker_cpu_s = || workers.iter().map(|w| cpu_s(w.child.id())).sum::<f64>();
    let client = server.client();
    let base = server.base.clone();
    let pid = server.pid();
    for sweep in 1..=sweeps {
        let grid: Vec<f64> = (0..runs).map(|i| 40.0 + i as f64 * 0.1).collect();
        let body = json!({"base": step(10.0), "grid": {"controller.kp": grid}});
        let (started, cpu_before, workers_before) = (Instant::now(), cpu_s(pid), worker_cpu_s());
        let created: Value = client
            .post(format!("{base}/api/v1/batches"))
            .json(&body)
            .send()
            .await
            .expect("POST /batches answers")
            .json()
            .await
            .expect("a JSON batch");
        let id = created["batch_id"].as_i64().unwrap_or_else(|| panic!("a batch id: {created}"));
        loop {
            let batch: Value = client
                .get(format!("{base}/api/v1/batches/{id}"))
                .send()
                .await
                .expect("GET /batches/{id} answers")
                .json()
                .await
                .expect("a JSON batch");
            if batch["status"] == "completed" {
                break;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let seconds = started.elapsed().as_secs_f64();
        let cpu_ms_per_run = (cpu_s(pid) - cpu_before) * 1000.0 / runs as f64;
        let workers_ms_per_run = (worker_cpu_s() - workers_before) * 1000.0 / runs as f64;
        println!(
            "{}",
            json!({"bench": "sweep", "engine": engine, "workers": workers.len(), "sweep": sweep, "runs": runs,
                   "simulated_s_each": 10.0,
                   "seconds": (seconds * 100.0).round() / 100.0,
                   "runs_per_s": (runs as f64 / seconds * 10.0).round() / 10.0,
                   "server_cpu_ms_per_run": (cpu_ms_per_run * 10.0).round() / 10.0,
                   "workers_cpu_ms_per_run": (workers_ms_per_run * 10.0).round() / 10.0})
        );
    }
    drop(workers);
    drop(server);
    // The sweeps' archive (over a GB) goes, and its pages are written out, before the long runs:
    // measured here is the process, not the kernel still flushing the last bench.
    drop(dir);
    let _ = std::process::Command::new("sync").status();

    let dir = tempfile::tempdir().expect("a folder");
    let description = dir.path().join("long.json");
    std::fs::write(&description, step(1000.0).to_string()).expect("the description is written");
    for _ in 0..long_runs {
        let started = Instant::now();
        let output = std::process::Command::new(env!("CARGO_BIN_EXE_muscle-lab"))
            .args(["rt-core", "simulate"])
            .arg(&description)
            .output()
            .expect("muscle-lab rt-core simulate runs");
        let seconds = started.elapsed().as_secs_f64();
        let summary: Value = serde_json::from_slice(&output.stdout).expect("a JSON summary");
        assert_eq!(summary["samples"], 1_000_000, "the whole run: {summary}");
        println!(
            "{}",
            json!({"bench": "simulate_1000_s", "process": "muscle-lab rt-core simulate",
                   "wall_s": (seconds * 1000.0).round() / 1000.0,
                   "real_time_factor": (1000.0 / seconds).round()})
        );
    }
}
