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
//! `cargo bench -p muscle-lab --bench sweep`

use std::time::{Duration, Instant};

mod common;
use serde_json::{Value, json};

fn count_env(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// The process's CPU time so far (user + system), in seconds.
fn cpu_s(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).expect("the server's /proc stat");
    // The fields after the command's closing parenthesis; utime and stime are the 14th and 15th.
    let after = &stat[stat.rfind(')').expect("a /proc stat line") + 2..];
    let fields: Vec<&str> = after.split_whitespace().collect();
    let ticks: f64 = fields[11].parse::<f64>().expect("utime") + fields[12].parse::<f64>().expect("stime");
    // SAFETY: sysconf only reads a configuration value.
    ticks / unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64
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
    let server = common::BenchServer::start(dir.path(), &[]);
    let client = server.client();
    let base = server.base.clone();
    let pid = server.pid();
    for sweep in 1..=sweeps {
        let grid: Vec<f64> = (0..runs).map(|i| 40.0 + i as f64 * 0.1).collect();
        let body = json!({"base": step(10.0), "grid": {"controller.kp": grid}});
        let (started, cpu_before) = (Instant::now(), cpu_s(pid));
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
        println!(
            "{}",
            json!({"bench": "sweep", "sweep": sweep, "runs": runs, "simulated_s_each": 10.0,
                   "seconds": (seconds * 100.0).round() / 100.0,
                   "runs_per_s": (runs as f64 / seconds * 10.0).round() / 10.0,
                   "server_cpu_ms_per_run": (cpu_ms_per_run * 10.0).round() / 10.0})
        );
    }
    drop(server);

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
