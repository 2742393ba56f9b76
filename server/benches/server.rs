//! Server benchmarks against the real `muscle-lab` binary (release build), printing JSON figures:
//! - batch throughput: simulated 10 s runs per second through `POST /batches` (target ≥ 50/s);
//! - live fan-out: 1, 10 and 100 WebSocket clients on a 1 kHz realtime run: samples/s each, and the
//!   core's overruns meanwhile (target: none caused);
//! - archive ingest: samples/s into SQLite through `Archive::append_samples` (target ≥ 100,000/s);
//! - `/compare` of two 60 s runs at 1 kHz (target ≤ 50 ms).
//!
//! `cargo bench -p muscle-lab --bench server`

use std::time::{Duration, Instant};

use futures_util::StreamExt;
use serde_json::{Value, json};

mod common;

struct Server {
    /// Kept for its drop, which ends the server.
    _inner: common::BenchServer,
    base: String,
    token: String,
    _dir: tempfile::TempDir,
}

fn start() -> Server {
    let dir = tempfile::tempdir().unwrap();
    let inner = common::BenchServer::start(dir.path(), &[]);
    Server { base: inner.base.clone(), token: inner.token.clone(), _inner: inner, _dir: dir }
}

async fn json(client: &reqwest::Client, url: String) -> Value {
    client.get(url).send().await.unwrap().json().await.unwrap()
}

async fn wait_rig(client: &reqwest::Client, s: &Server) -> Value {
    loop {
        let rig = json(client, format!("{}/api/v1/rigs/sim", s.base)).await;
        if rig["connected"] == true && rig["loop"]["ticks"].as_u64().unwrap_or(0) > 0 {
            return rig;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn wait_run(client: &reqwest::Client, s: &Server, id: i64) -> Value {
    loop {
        let run = json(client, format!("{}/api/v1/runs/{id}", s.base)).await;
        if !matches!(run["status"].as_str(), Some("queued" | "running")) {
            return run;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

async fn batch_throughput(client: &reqwest::Client, s: &Server, runs: usize) -> Value {
    let kp: Vec<f64> = (0..runs).map(|i| 40.0 + i as f64).collect();
    let request = json!({"base": {"muscle": "rub-125", "controller": {"kind": "pi"},
        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 10}, "grid": {"controller.kp": kp}});
    let start = Instant::now();
    let created: Value =
        client.post(format!("{}/api/v1/batches", s.base)).json(&request).send().await.unwrap().json().await.unwrap();
    let id = created["batch_id"].as_i64().unwrap();
    loop {
        let b = json(client, format!("{}/api/v1/batches/{id}", s.base)).await;
        if b["status"] == "completed" {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let secs = start.elapsed().as_secs_f64();
    json!({"runs": runs, "seconds": secs, "runs_per_s": runs as f64 / secs})
}

async fn fan_out(client: &reqwest::Client, s: &Server, clients: usize) -> Value {
    let before = wait_rig(client, s).await;
    let ws_url = format!("{}/api/v1/rigs/sim/live", s.base.replacen("http", "ws", 1));
    let mut sockets = Vec::new();
    for _ in 0..clients {
        sockets.push(tokio_tungstenite::connect_async(common::ws_request(&ws_url, &s.token)).await.unwrap().0);
    }
    let duration = 5.0;
    let body = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi_ff"},
        "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 2}, "duration_s": duration});
    let created: Value =
        client.post(format!("{}/api/v1/experiments", s.base)).json(&body).send().await.unwrap().json().await.unwrap();
    let run_id = created["run_id"].as_i64().unwrap();
    let start = Instant::now();
    let mut handles = Vec::new();
    for mut ws in sockets {
        handles.push(tokio::spawn(async move {
            let mut samples = 0u64;
            let mut gaps = 0u64;
            while let Ok(Some(Ok(m))) = tokio::time::timeout(Duration::from_secs(3), ws.next()).await {
                let Ok(text) = m.into_text() else { continue };
                let frame: Value = serde_json::from_str(&text).unwrap_or(Value::Null);
                match frame["type"].as_str() {
                    Some("samples") if frame["run_id"] == run_id => samples += frame["count"].as_u64().unwrap_or(0),
                    Some("gap") => gaps += 1,
                    Some("event") if frame["event"]["kind"] == "experiment_ended" => break,
                    _ => {}
                }
            }
            (samples, gaps)
        }));
    }
    let mut per_client = Vec::new();
    for h in handles {
        per_client.push(h.await.unwrap());
    }
    let elapsed = start.elapsed().as_secs_f64();
    wait_run(client, s, run_id).await;
    tokio::time::sleep(Duration::from_millis(1200)).await;
    let after = json(client, format!("{}/api/v1/rigs/sim", s.base)).await;
    let min = per_client.iter().map(|p| p.0).min().unwrap_or(0);
    json!({
        "clients": clients,
        "samples_per_client_min": min,
        "expected": (duration * 1000.0) as u64,
        "samples_per_s_per_client": min as f64 / elapsed.max(duration),
        "gap_notices": per_client.iter().map(|p| p.1).sum::<u64>(),
        "core_overruns_last_interval_before": before["loop"]["overruns"],
        "core_overruns_last_interval_after": after["loop"]["overruns"],
        "core_p99_us_after": after["loop"]["p99_us"],
    })
}

async fn compare_latency(client: &reqwest::Client, s: &Server) -> Value {
    let mut ids = Vec::new();
    for kind in ["pi", "pi_ff"] {
        let body = json!({"mode": "simulate", "muscle": "rub-125", "controller": {"kind": kind},
            "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 2}, "duration_s": 60});
        let created: Value = client
            .post(format!("{}/api/v1/experiments", s.base))
            .json(&body)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let id = created["run_id"].as_i64().unwrap();
        wait_run(client, s, id).await;
        ids.push(id);
    }
    let url = format!("{}/api/v1/compare?runs={},{}", s.base, ids[0], ids[1]);
    let mut times = Vec::new();
    for _ in 0..10 {
        let t = Instant::now();
        let body = client.get(&url).send().await.unwrap().bytes().await.unwrap();
        times.push(t.elapsed().as_secs_f64() * 1e3);
        assert!(body.len() > 1000);
    }
    times.sort_by(f64::total_cmp);
    json!({"runs": ids, "samples_each": 60_000, "median_ms": times[5], "max_ms": times[9]})
}

async fn ingest() -> Value {
    let dir = tempfile::tempdir().unwrap();
    let archive = muscle_lab::archive::Archive::open(dir.path()).await.unwrap();
    let spec = json!({});
    let id = common::record_run(&archive, &spec).await;
    let total = 1_000_000usize;
    let batch = 250;
    let start = Instant::now();
    let mut seq = 0u64;
    while (seq as usize) < total {
        let samples: Vec<rt_core::experiment::Sample> = (0..batch)
            .map(|i| rt_core::experiment::Sample {
                seq: seq + i as u64,
                t_s: (seq + i as u64) as f64 * 1e-3,
                ..Default::default()
            })
            .collect();
        archive.append_samples(id, &samples).await.unwrap();
        seq += batch as u64;
    }
    let secs = start.elapsed().as_secs_f64();
    json!({"samples": total, "batch": batch, "seconds": secs, "samples_per_s": total as f64 / secs})
}

#[tokio::main]
async fn main() {
    let server = start();
    let client = common::client(&server.token);
    wait_rig(&client, &server).await;
    let mut report = serde_json::Map::new();
    report.insert("archive_ingest".into(), ingest().await);
    report.insert("batch_throughput".into(), batch_throughput(&client, &server, 200).await);
    report.insert("compare_two_60s_runs".into(), compare_latency(&client, &server).await);
    let mut fan = Vec::new();
    for clients in [1, 10, 100] {
        fan.push(fan_out(&client, &server, clients).await);
    }
    report.insert("live_fan_out".into(), Value::Array(fan));
    println!("{}", serde_json::to_string_pretty(&Value::Object(report)).unwrap());
}
