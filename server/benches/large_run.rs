//! Memory of serving a long run: archives a 1-hour, 1 kHz run (3.6 M samples) straight into a data
//! folder, starts the real `muscle-lab` (release) over it, and prints, as JSON, the server's peak
//! RSS above idle (from /proc: VmHWM after resetting it, minus VmRSS at idle) while it serves
//! `GET /runs/{id}/samples?max_points=2000`, a 60 s full-resolution span, the whole run as CSV, the
//! MCAP download, and a comparison of the run with itself. Target for max_points=2000: under 100 MB
//! above idle.
//!
//! `cargo bench -p muscle-lab --bench large_run`

use std::time::Instant;

use futures_util::StreamExt;

mod common;
use serde_json::{Value, json};

const HOUR_SAMPLES: u64 = 3_600_000;

fn status_kb(pid: u32, field: &str) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("the server's /proc status");
    status
        .lines()
        .find_map(|l| l.strip_prefix(field)?.trim().strip_suffix("kB")?.trim().parse().ok())
        .expect("a kB figure")
}

/// Resets the process's peak RSS (VmHWM) to its current RSS.
fn reset_peak(pid: u32) {
    std::fs::write(format!("/proc/{pid}/clear_refs"), "5").expect("reset VmHWM");
}

async fn archive_an_hour(dir: &std::path::Path) -> i64 {
    let archive = muscle_lab::archive::Archive::open(dir).await.unwrap();
    let spec = json!({"muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 2}, "duration_s": 3600});
    let id = common::record_run(&archive, &spec).await;
    let batch = 100_000u64;
    for start in (0..HOUR_SAMPLES).step_by(batch as usize) {
        let samples: Vec<rt_core::experiment::Sample> = (start..start + batch)
            .map(|seq| {
                let t_s = seq as f64 * 1e-3;
                let theta = 0.087 * (std::f64::consts::PI * t_s).sin();
                rt_core::experiment::Sample {
                    seq,
                    t_s,
                    theta_rad: theta,
                    theta_ref_rad: theta * 1.01,
                    p1_pa: 206_842.0 + theta * 1e5,
                    p2_pa: 206_842.0 - theta * 1e5,
                    ..Default::default()
                }
            })
            .collect();
        archive.append_samples(id, &samples).await.unwrap();
    }
    use muscle_lab::status::{RunEnd, RunStatus};
    archive.finish_run(id, RunStatus::Completed, RunEnd::Completed, None, &json!({}), &json!({})).await.unwrap();
    archive.pool.close().await;
    id
}

/// Streams `path`'s body to nowhere; returns its bytes, seconds and the server's peak RSS above idle (MB).
async fn measure(client: &reqwest::Client, base: &str, pid: u32, idle_kb: u64, path: &str) -> Value {
    reset_peak(pid);
    let start = Instant::now();
    let response = client.get(format!("{base}{path}")).send().await.unwrap();
    let status = response.status().as_u16();
    let mut stream = response.bytes_stream();
    let mut bytes = 0usize;
    while let Some(piece) = stream.next().await {
        bytes += piece.expect("the whole body").len();
    }
    let seconds = start.elapsed().as_secs_f64();
    let peak_kb = status_kb(pid, "VmHWM:");
    json!({"request": path, "status": status, "bytes": bytes, "seconds": seconds,
           "peak_rss_above_idle_mb": (peak_kb.saturating_sub(idle_kb)) as f64 / 1024.0})
}

#[tokio::main]
async fn main() {
    let dir = tempfile::tempdir().unwrap();
    let started = Instant::now();
    let id = archive_an_hour(dir.path()).await;
    let archived_s = started.elapsed().as_secs_f64();
    let server = common::BenchServer::start(dir.path(), &[]);
    let base = server.base.clone();
    let client = server.client();
    let pid = server.pid();
    // Idle: after the server has answered a first request and settled.
    let _ = client.get(format!("{base}/api/v1/runs/{id}")).send().await.unwrap().bytes().await;
    tokio::time::sleep(std::time::Duration::from_secs(1)).await;
    let idle_kb = status_kb(pid, "VmRSS:");
    let mut figures = Vec::new();
    for path in [
        format!("/api/v1/runs/{id}/samples?max_points=2000"),
        format!("/api/v1/runs/{id}/samples?max_points=2000&from_s=1800&to_s=1860"),
        format!("/api/v1/runs/{id}/samples?from_s=1800&to_s=1860"),
        format!("/api/v1/runs/{id}/samples?format=csv"),
        format!("/api/v1/runs/{id}/mcap"),
        format!("/api/v1/compare?runs={id},{id}"),
    ] {
        figures.push(measure(&client, &base, pid, idle_kb, &path).await);
    }
    drop(server);
    let report = json!({"run_samples": HOUR_SAMPLES, "archived_in_s": archived_s,
                        "idle_rss_mb": idle_kb as f64 / 1024.0, "requests": figures});
    println!("{}", serde_json::to_string_pretty(&report).unwrap());
}
