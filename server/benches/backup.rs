//! A backup of a large archive while a run is archived: fills a data folder with simulated 1 kHz
//! runs until `archive.sqlite` is `SIZE_MB` (default 1024) MB, starts the real `muscle-lab`
//! (release) over it, launches a realtime step of `RUN_S` (default 60) s on its simulated rig, and
//! once that run is archiving runs `muscle-lab --data-dir DIR backup DEST`. Prints, as JSON, the
//! archive's size, the backup's own line (`bytes`, `runs`, `seconds`), the command's wall time, the
//! run's overruns and worst lateness (its `experiment_ended` event) with its `overrun_burst`
//! events, and the overruns of the bursts reported during the backup (from its start to a second
//! after its end: the hub reports them at most once a second). It needs about twice `SIZE_MB` of
//! free disk (archive and backup, in one temporary folder removed at the end).
//!
//! `cargo bench -p muscle-lab --bench backup` (`SIZE_MB=256 RUN_S=30 cargo bench …` for a quicker one)

use std::time::{Duration, Instant};

use serde_json::{Value, json};
use time::format_description::well_known::Rfc3339;

mod common;

fn env_u64(name: &str, default: u64) -> u64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// Archives hour-long simulated runs (the last one shorter) until the archive holds `bytes`.
async fn fill(dir: &std::path::Path, bytes: u64) -> (u64, u64) {
    use muscle_lab::status::{RunEnd, RunStatus};
    let archive = muscle_lab::archive::Archive::open(dir).await.unwrap();
    let spec = json!({"muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 2}, "duration_s": 3600});
    let size = || {
        let file = |suffix: &str| std::fs::metadata(dir.join(format!("archive.sqlite{suffix}"))).map_or(0, |m| m.len());
        file("") + file("-wal")
    };
    let (mut runs, mut samples) = (0, 0u64);
    while size() < bytes {
        let id = common::record_run(&archive, &spec).await;
        runs += 1;
        let batch = 100_000u64;
        for start in (0..3_600_000u64).step_by(batch as usize) {
            let chunk: Vec<rt_core::experiment::Sample> = (start..start + batch)
                .map(|seq| {
                    let t_s = seq as f64 * 1e-3;
                    let theta = 0.087 * (std::f64::consts::PI * t_s).sin() + (seq as f64 * 0.37).sin() * 1e-4;
                    rt_core::experiment::Sample {
                        seq,
                        t_s,
                        theta_rad: theta,
                        theta_ref_rad: theta * 1.01,
                        error_rad: theta * 0.01,
                        p1_pa: 206_842.0 + theta * 1e5,
                        p2_pa: 206_842.0 - theta * 1e5,
                        p1_cmd_pa: 206_842.0 + theta * 1.1e5,
                        p2_cmd_pa: 206_842.0 - theta * 1.1e5,
                        ..Default::default()
                    }
                })
                .collect();
            archive.append_samples(id, &chunk).await.unwrap();
            samples += batch;
            if size() >= bytes {
                break;
            }
        }
        archive.finish_run(id, RunStatus::Completed, RunEnd::Completed, None, &json!({}), &json!({})).await.unwrap();
    }
    archive.checkpoint_and_close().await.unwrap();
    (runs, samples)
}

#[tokio::main]
async fn main() {
    let size_mb = env_u64("SIZE_MB", 1024);
    let run_s = env_u64("RUN_S", 60);
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let started = Instant::now();
    let (runs, samples) = fill(&data, size_mb << 20).await;
    let filled_s = started.elapsed().as_secs_f64();
    let archive_bytes = std::fs::metadata(data.join("archive.sqlite")).unwrap().len();

    let server = common::BenchServer::start(&data, &[]);
    let client = server.client();
    let base = server.base.clone();
    let get = |path: String| {
        let client = client.clone();
        let url = format!("{base}{path}");
        async move { client.get(url).send().await.unwrap().json::<Value>().await.unwrap() }
    };
    let deadline = Instant::now() + Duration::from_secs(30);
    while get("/api/v1/rigs/sim".into()).await["connected"] != true {
        assert!(Instant::now() < deadline, "the simulated rig never connected");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let body = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": run_s});
    let created: Value =
        client.post(format!("{base}/api/v1/experiments")).json(&body).send().await.unwrap().json().await.unwrap();
    let id = created["run_id"].as_i64().unwrap_or_else(|| panic!("no run: {created}"));
    while get(format!("/api/v1/runs/{id}")).await["sample_count"].as_i64().unwrap_or(0) < 2000 {
        tokio::time::sleep(Duration::from_millis(100)).await;
    }

    let dest = dir.path().join("backup.sqlite");
    let began_at = time::OffsetDateTime::now_utc();
    let began = Instant::now();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_muscle-lab"))
        .arg("--data-dir")
        .arg(&data)
        .arg("backup")
        .arg(&dest)
        .env("RUST_LOG", "error")
        .output()
        .unwrap();
    let wall_s = began.elapsed().as_secs_f64();
    let ended_at = time::OffsetDateTime::now_utc();
    assert!(out.status.success(), "backup failed: {}", String::from_utf8_lossy(&out.stderr));
    let line: Value = serde_json::from_slice(&out.stdout).unwrap();
    let still_running = get(format!("/api/v1/runs/{id}")).await["status"] == "running";

    let run = loop {
        let run = get(format!("/api/v1/runs/{id}")).await;
        if !matches!(run["status"].as_str(), Some("queued" | "running")) {
            break run;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    let events = run["events"].as_array().cloned().unwrap_or_default();
    let of = |kind: &str| events.iter().filter(|e| e["kind"] == kind).cloned().collect::<Vec<_>>();
    // The hub reports overruns at most once a second, so a burst up to a second after the backup
    // may hold some of its ticks.
    let during = |e: &&Value| {
        let at = e["at"].as_str().and_then(|at| time::OffsetDateTime::parse(at, &Rfc3339).ok());
        at.is_some_and(|at| at >= began_at && at <= ended_at + time::Duration::seconds(1))
    };
    let bursts = of("overrun_burst");
    let overruns_during: u64 = bursts.iter().filter(during).filter_map(|e| e["body"]["count"].as_u64()).sum();
    let worst_during_us =
        bursts.iter().filter(during).filter_map(|e| e["body"]["worst_lateness_us"].as_f64()).fold(0.0, f64::max);
    drop(server);
    let report = json!({
        "archive_bytes": archive_bytes, "archive_runs": runs, "archive_samples": samples, "filled_in_s": filled_s,
        "backup": line, "backup_wall_s": wall_s, "run_still_running_when_backup_ended": still_running,
        "backup_began_at": began_at.format(&Rfc3339).unwrap(), "backup_ended_at": ended_at.format(&Rfc3339).unwrap(),
        "overruns_during_backup": overruns_during, "worst_lateness_during_backup_us": worst_during_us,
        "run": {"id": id, "duration_s": run_s, "status": run["status"], "sample_count": run["sample_count"],
                "experiment_ended": of("experiment_ended"), "overrun_bursts": of("overrun_burst")},
    });
    println!("{}", serde_json::to_string_pretty(&report).unwrap());
}
