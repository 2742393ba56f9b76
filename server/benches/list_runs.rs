//! Listing and filtering a large archive, printing JSON figures: `RUNS` runs (default 100,000:
//! three rigs, three muscles, two controllers and references, mixed statuses, a tag on one in ten,
//! notes on one in five, created one a minute) are written straight into a fresh archive, then
//! the real `muscle-lab` (release) serves it and `GET /api/v1/runs` is asked `REQUESTS` times
//! (default 200) for each filter the runs list offers; each line gives the filter, its matches,
//! and the answer's p50/p99/max in ms (over HTTP, on loopback, one request at a time). Target
//! (issue 25): p99 < 100 ms on both engines.
//!
//! On PostgreSQL the table is ANALYZEd after the bulk load, as autovacuum would soon do.
//!
//! `cargo bench -p muscle-lab --bench list_runs` (SQLite), and with `DATABASE=postgres` a
//! throwaway PostgreSQL (`system_tests::postgres`), or `DATABASE=postgres://…` an empty database.

use std::time::Instant;

use muscle_lab::archive::Archive;
use muscle_lab::db::Statement;
use serde_json::{Value, json};

mod common;

fn count_env(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

const RIGS: [&str; 3] = ["rig-a", "rig-b", "rig-c"];
const MUSCLES: [&str; 3] = ["rub-125", "am-02", "am-04"];
const STATUSES: [&str; 5] = ["completed", "completed", "completed", "tripped", "interrupted"];

/// Writes `runs` runs in statements of 500 rows.
async fn fill(archive: &Archive, runs: usize) {
    for first in (0..runs).step_by(500) {
        let mut insert = Statement::new(
            "INSERT INTO runs (rig, muscle, mode, spec, controller_kind, reference_kind, software_version, rate_hz,
                               created_at, started_at, ended_at, status, metrics, notes, tags, sample_count, server)
             VALUES ",
        );
        for i in first..(first + 500).min(runs) {
            if i > first {
                insert.push(", ");
            }
            let (controller, reference) = if i % 2 == 0 { ("pi", "step") } else { ("pi_ff", "sine") };
            let spec = json!({"muscle": MUSCLES[i % 3], "controller": {"kind": controller, "kp": 40.0 + (i % 100) as f64},
                              "reference": {"kind": reference, "amplitude_deg": 5}, "duration_s": 10});
            let created = time_at(i as i64 * 60);
            let tags = if i % 10 == 0 { format!("[\"sweep-{}\"]", i / 1000) } else { "[]".to_string() };
            let notes = if i % 5 == 0 {
                format!("run {i}: gains from the step sweep, pressure {} psi", i % 40)
            } else {
                String::new()
            };
            insert.push("(");
            insert.push_bind(RIGS[(i / 3) % 3].to_string()).push(", ");
            insert.push_bind(MUSCLES[i % 3].to_string()).push(", 'simulate', ");
            insert.push_bind(spec.to_string()).push(", ");
            insert.push_bind(controller.to_string()).push(", ");
            insert.push_bind(reference.to_string()).push(", 'bench', 1000.0, ");
            insert.push_bind(created.clone()).push(", ");
            insert.push_bind(created.clone()).push(", ");
            insert.push_bind(created).push(", ");
            insert.push_bind(STATUSES[i % 5].to_string()).push(", ");
            insert.push_bind(r#"{"rise_time_s": 0.21, "overshoot_pct": 3.5, "iae_deg_s": 0.8}"#.to_string()).push(", ");
            insert.push_bind(notes).push(", ");
            insert.push_bind(tags).push(", 10000, 'bench')");
        }
        insert.build().execute(&archive.pool).await.expect("runs inserted");
    }
}

/// RFC 3339 (UTC) of 2026-01-01 plus `s` seconds, as the archive writes instants.
fn time_at(s: i64) -> String {
    let t = time::OffsetDateTime::from_unix_timestamp(1_767_225_600 + s).expect("a time");
    t.format(&time::format_description::well_known::Rfc3339).expect("RFC 3339")
}

#[tokio::main]
async fn main() {
    let runs = count_env("RUNS", 100_000);
    let requests = count_env("REQUESTS", 200);
    let dir = tempfile::tempdir().expect("a data folder");
    let asked = std::env::var("DATABASE").unwrap_or_default();
    let cluster = (asked == "postgres").then(|| {
        system_tests::postgres::Postgres::start().expect("no PostgreSQL: install it, or give DATABASE=postgres://…")
    });
    let database = match &cluster {
        Some(pg) => Some(pg.create_database("list")),
        None => (!asked.is_empty()).then_some(asked),
    };
    let engine = if database.is_some() { "postgres" } else { "sqlite" };
    let filled = Instant::now();
    {
        let archive = match &database {
            Some(url) => Archive::open_postgres(url, dir.path()).await,
            None => Archive::open(dir.path()).await,
        }
        .expect("the archive opens");
        fill(&archive, runs).await;
        if database.is_some() {
            // What autovacuum does soon after a bulk load; an archive that grows a run at a time
            // keeps its statistics current the same way.
            sqlx::query("ANALYZE").execute(&archive.pool).await.expect("ANALYZE");
        }
        archive.checkpoint_and_close().await.expect("the archive closes");
    }
    eprintln!("{runs} runs written in {:.1} s", filled.elapsed().as_secs_f64());
    let server = common::BenchServer::start_on(dir.path(), database.as_deref(), &["--no-rigs"]);
    let client = server.client();
    let middle = time_at(runs as i64 * 30);
    let filters: Vec<(&str, String)> = vec![
        ("newest page", String::new()),
        ("rig", "rig=rig-b".into()),
        ("muscle and controller", "muscle=am-02&controller=pi_ff".into()),
        ("status (rare)", "status=interrupted".into()),
        ("tag", "tag=sweep-42".into()),
        ("text in notes", "text=pressure%2015%20psi".into()),
        ("from (half the archive)", format!("from={middle}")),
        ("rig and status, deep page", "rig=rig-c&status=completed&offset=20000".into()),
        ("deep page", format!("offset={}", runs.saturating_sub(100))),
    ];
    for (name, query) in filters {
        let url = format!("{}/api/v1/runs?{query}", server.base);
        let mut ms = Vec::with_capacity(requests);
        let mut total = Value::Null;
        for _ in 0..requests {
            let started = Instant::now();
            let answer: Value = client.get(&url).send().await.expect("GET /runs answers").json().await.expect("JSON");
            ms.push(started.elapsed().as_secs_f64() * 1000.0);
            total = answer["total"].clone();
        }
        ms.sort_by(f64::total_cmp);
        let at = |q: f64| (ms[((ms.len() - 1) as f64 * q).round() as usize] * 10.0).round() / 10.0;
        println!(
            "{}",
            json!({"bench": "list_runs", "engine": engine, "archived_runs": runs, "filter": name, "query": query,
                   "matches": total, "requests": requests, "p50_ms": at(0.5), "p99_ms": at(0.99), "max_ms": at(1.0)})
        );
    }
}
