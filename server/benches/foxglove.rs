//! Many Foxglove clients on a live run, against the real `muscle-lab` (release), printing JSON
//! figures: `CLIENTS` (default 200) clients offering `foxglove.sdk.v1` subscribe to
//! `/muscle_lab/samples` (one binary message a sample) while a 10 s, 1 kHz realtime run goes.
//! Targets: no watchdog trip (the run completes), every client gets every sample of the run (or a
//! warning status saying it fell behind), and the server's CPU time and peak memory.
//!
//! `cargo bench -p muscle-lab --bench foxglove` (`CLIENTS=…` changes the count)

use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

mod common;
use common::cpu_s;

fn status_kb(pid: u32, field: &str) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status.lines().find_map(|l| l.strip_prefix(field)?.trim().strip_suffix("kB")?.trim().parse().ok()).unwrap_or(0)
}

#[derive(Default, Debug)]
struct Client {
    run_samples: u64,
    in_order: bool,
    behind_warnings: u64,
}

async fn watch(url: String) -> Client {
    let mut client = Client { in_order: true, ..Client::default() };
    let mut request = url.into_client_request().expect("a URL");
    request.headers_mut().insert("sec-websocket-protocol", "foxglove.sdk.v1".parse().expect("a header"));
    let Ok((mut ws, _)) = tokio_tungstenite::connect_async(request).await else { return client };
    let subscribe = json!({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": 1}]});
    if ws.send(Message::Text(subscribe.to_string().into())).await.is_err() {
        return client;
    }
    let mut next_seq = 0u64;
    let mut in_run = false;
    while let Ok(Some(Ok(message))) = tokio::time::timeout(Duration::from_secs(5), ws.next()).await {
        match message {
            Message::Binary(data) if data.first() == Some(&1) => {
                // The sample's seq without parsing all of it: `{"seq":N,...`.
                let text = std::str::from_utf8(&data[13..]).unwrap_or("");
                let seq: Option<u64> = text.strip_prefix("{\"seq\":").and_then(|r| r.split(',').next()?.parse().ok());
                let Some(seq) = seq else { continue };
                if seq == 0 && text.contains("\"t_s\":0.0,") {
                    in_run = true;
                }
                if in_run {
                    client.in_order &= seq == next_seq;
                    next_seq = seq + 1;
                    client.run_samples += 1;
                    if seq == 9999 {
                        break;
                    }
                }
            }
            Message::Text(text) if text.contains("fell behind") => client.behind_warnings += 1,
            _ => {}
        }
    }
    client
}

#[tokio::main]
async fn main() {
    let clients = std::env::var("CLIENTS").ok().and_then(|v| v.parse().ok()).unwrap_or(200usize);
    let dir = tempfile::tempdir().unwrap();
    let server = common::BenchServer::start(dir.path(), &["--foxglove", "127.0.0.1:0"]);
    let (base, pid, http) = (server.base.clone(), server.pid(), server.client());
    let get = |path: String| {
        let (http, base) = (http.clone(), base.clone());
        async move { http.get(format!("{base}{path}")).send().await.unwrap().json::<Value>().await.unwrap() }
    };
    while get("/api/v1/rigs/sim".into()).await["loop"]["ticks"].as_u64().unwrap_or(0) == 0 {
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let url = format!("{}/?token={}", server.listening["foxglove"].as_str().expect("--foxglove"), server.token);
    let idle_kb = status_kb(pid, "VmRSS:");
    let watching: Vec<_> = (0..clients).map(|_| tokio::spawn(watch(url.clone()))).collect();
    tokio::time::sleep(Duration::from_secs(3)).await;
    let cpu_before = cpu_s(pid);
    let body = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi_ff"},
        "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 2}, "duration_s": 10});
    let created: Value =
        http.post(format!("{base}/api/v1/experiments")).json(&body).send().await.unwrap().json().await.unwrap();
    let id = created["run_id"].as_i64().expect("the realtime run starts");
    let mut watched = Vec::new();
    for w in watching {
        watched.push(w.await.unwrap());
    }
    let cpu_s_during_run = cpu_s(pid) - cpu_before;
    let run = loop {
        let run = get(format!("/api/v1/runs/{id}")).await;
        if !matches!(run["status"].as_str(), Some("queued" | "running")) {
            break run;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let rig = get("/api/v1/rigs/sim".into()).await;
    let report = json!({
        "foxglove_clients": clients,
        "realtime_run": {"status": run["status"], "end_reason": run["end_reason"], "archived_samples": run["sample_count"]},
        "clients_with_every_sample_in_order": watched.iter().filter(|c| c.run_samples == 10_000 && c.in_order).count(),
        "clients_warned_they_fell_behind": watched.iter().filter(|c| c.behind_warnings > 0).count(),
        "run_samples_per_client_min": watched.iter().map(|c| c.run_samples).min(),
        "server_cpu_s_during_the_10_s_run": cpu_s_during_run,
        "core_loop": rig["loop"],
        "rig_tripped": rig["tripped"],
        "server_idle_rss_mb": idle_kb as f64 / 1024.0,
        "server_peak_rss_mb": status_kb(pid, "VmHWM:") as f64 / 1024.0,
    });
    drop(server);
    println!("{}", serde_json::to_string_pretty(&report).unwrap());
}
