//! Load test against the real `muscle-lab` (release) and its simulated rig, printing JSON figures:
//! 1,000 live viewers on a 10 s, 1 kHz realtime run while 200 simulate requests arrive at once.
//! Targets: no watchdog trip (the run completes), every viewer gets every sample (or a `gap`
//! notice saying what it missed), every simulate request answered (201, or 429 with Retry-After),
//! and the server's peak memory.
//!
//! `cargo bench -p muscle-lab --bench load` (`VIEWERS=… SIMULATIONS=…` change the counts)

use std::time::{Duration, Instant};

use futures_util::StreamExt;

mod common;
use serde_json::{Value, json};

fn count_env(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn status_kb(pid: u32, field: &str) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status.lines().find_map(|l| l.strip_prefix(field)?.trim().strip_suffix("kB")?.trim().parse().ok()).unwrap_or(0)
}

/// A number after `"key":` near the start of a frame (samples frames put their head first), so a
/// thousand viewers need not parse every column.
fn head_number(text: &str, key: &str) -> Option<i64> {
    let head = &text[..text.len().min(120)];
    let at = head.find(&format!("\"{key}\":"))? + key.len() + 3;
    let digits: String = head[at..].chars().take_while(|c| c.is_ascii_digit() || *c == '-').collect();
    digits.parse().ok()
}

#[derive(Default, Debug)]
struct Viewer {
    samples: u64,
    gap_notices: u64,
    dropped_samples: u64,
    saw_end: bool,
}

async fn watch(url: String, token: String, run_id: std::sync::Arc<tokio::sync::OnceCell<i64>>) -> Viewer {
    let mut viewer = Viewer::default();
    let Ok((mut ws, _)) = tokio_tungstenite::connect_async(common::ws_request(&url, &token)).await else {
        return viewer;
    };
    while let Ok(Some(Ok(message))) = tokio::time::timeout(Duration::from_secs(20), ws.next()).await {
        let Ok(text) = message.into_text() else { continue };
        if text.starts_with("{\"count\":") {
            if run_id.get().is_some_and(|id| head_number(&text, "run_id") == Some(*id)) {
                viewer.samples += head_number(&text, "count").unwrap_or(0) as u64;
            }
        } else if text.contains("\"type\":\"gap\"") {
            let gap: Value = serde_json::from_str(&text).unwrap_or_default();
            viewer.gap_notices += 1;
            viewer.dropped_samples += gap["dropped_samples"].as_u64().unwrap_or(0);
        } else if text.contains("experiment_ended") {
            viewer.saw_end = true;
            break;
        }
    }
    viewer
}

#[tokio::main]
async fn main() {
    let viewers = count_env("VIEWERS", 1000);
    let simulations = count_env("SIMULATIONS", 200);
    let dir = tempfile::tempdir().unwrap();
    let server = common::BenchServer::start(dir.path(), &[]);
    let base = server.base.clone();
    let pid = server.pid();
    let client = server.client();
    let get = |path: String| {
        let client = client.clone();
        let base = base.clone();
        async move { client.get(format!("{base}{path}")).send().await.unwrap().json::<Value>().await.unwrap() }
    };
    while get("/api/v1/rigs/sim".into()).await["loop"]["ticks"].as_u64().unwrap_or(0) == 0 {
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let idle_kb = status_kb(pid, "VmRSS:");

    // The viewers connect first and stay.
    let run_id = std::sync::Arc::new(tokio::sync::OnceCell::new());
    let ws_url = format!("{}/api/v1/rigs/sim/live?fps=30", base.replacen("http", "ws", 1));
    let mut watching = Vec::with_capacity(viewers);
    for _ in 0..viewers {
        watching.push(tokio::spawn(watch(ws_url.clone(), server.token.clone(), run_id.clone())));
    }
    tokio::time::sleep(Duration::from_secs(3)).await;

    let duration_s = 10.0;
    let body = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi_ff"},
        "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 2}, "duration_s": duration_s});
    let created: Value =
        client.post(format!("{base}/api/v1/experiments")).json(&body).send().await.unwrap().json().await.unwrap();
    let id = created["run_id"].as_i64().expect("the realtime run starts");
    run_id.set(id).unwrap();

    // Meanwhile, the simulate requests all at once.
    let started = Instant::now();
    let mut posts = Vec::with_capacity(simulations);
    for i in 0..simulations {
        let (client, base) = (client.clone(), base.clone());
        posts.push(tokio::spawn(async move {
            let body = json!({"mode": "simulate", "muscle": "am-02", "controller": {"kind": "pi", "kp": 60 + i},
                "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 10});
            let response = client.post(format!("{base}/api/v1/experiments")).json(&body).send().await.unwrap();
            let status = response.status().as_u16();
            let retry = response.headers().contains_key("retry-after");
            let body: Value = response.json().await.unwrap_or_default();
            (status, retry, body["run_id"].as_i64())
        }));
    }
    let mut answers = Vec::new();
    for p in posts {
        answers.push(p.await.unwrap());
    }
    let answered_s = started.elapsed().as_secs_f64();
    let accepted: Vec<i64> = answers.iter().filter_map(|a| a.2).collect();
    let mut watched = Vec::with_capacity(viewers);
    for w in watching {
        watched.push(w.await.unwrap());
    }
    let run = loop {
        let run = get(format!("/api/v1/runs/{id}")).await;
        if !matches!(run["status"].as_str(), Some("queued" | "running")) {
            break run;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    for sim in &accepted {
        while matches!(get(format!("/api/v1/runs/{sim}")).await["status"].as_str(), Some("queued" | "running")) {
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
    let simulated_s = started.elapsed().as_secs_f64();
    let peak_kb = status_kb(pid, "VmHWM:");
    let expected = (duration_s * 1000.0) as u64;
    let complete = watched.iter().filter(|v| v.samples == expected).count();
    let accounted = watched.iter().filter(|v| v.samples + v.dropped_samples >= expected).count();
    let rig = get("/api/v1/rigs/sim".into()).await;
    let report = json!({
        "viewers": viewers,
        "realtime_run": {"status": run["status"], "end_reason": run["end_reason"], "archived_samples": run["sample_count"]},
        "viewers_with_every_sample": complete,
        "viewers_with_every_sample_or_a_gap_notice_for_it": accounted,
        "viewers_that_saw_the_end": watched.iter().filter(|v| v.saw_end).count(),
        "samples_per_viewer_min": watched.iter().map(|v| v.samples).min(),
        "expected_samples": expected,
        "gap_notices": watched.iter().map(|v| v.gap_notices).sum::<u64>(),
        "simulate_requests": simulations,
        "simulate_accepted": accepted.len(),
        "simulate_refused_429_with_retry_after": answers.iter().filter(|a| a.0 == 429 && a.1).count(),
        "simulate_other_answers": answers.iter().filter(|a| a.0 != 201 && a.0 != 429).map(|a| a.0).collect::<Vec<_>>(),
        "simulate_all_answered_s": answered_s,
        "simulate_all_done_s": simulated_s,
        "core_loop": rig["loop"],
        "rig_tripped": rig["tripped"],
        "server_idle_rss_mb": idle_kb as f64 / 1024.0,
        "server_peak_rss_mb": peak_kb as f64 / 1024.0,
    });
    drop(server);
    println!("{}", serde_json::to_string_pretty(&report).unwrap());
}
