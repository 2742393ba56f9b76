//! Sweeps beyond one machine: a batch's simulated runs on a PostgreSQL archive are jobs that the
//! server and `muscle-lab worker` processes take with `SKIP LOCKED`. A worker frozen mid-sweep
//! (SIGSTOP, as a machine that hangs) has its jobs taken again by another; when it thaws and
//! answers late, it writes nothing: every run is archived exactly once.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use system_tests::Server;
use system_tests::postgres::Postgres;

/// A `muscle-lab worker` on `url`, and the line it printed once ready.
struct Worker {
    child: Child,
    lines: std::sync::mpsc::Receiver<String>,
}

impl Worker {
    fn start(url: &str, name: &str, retake_after_s: &str) -> Worker {
        let mut child = Command::new(system_tests::binary("muscle-lab"))
            .args(["worker", "--database", url, "--name", name, "--slots", "2", "--retake-after-s", retake_after_s])
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .spawn()
            .expect("muscle-lab worker starts");
        let stdout = child.stdout.take().unwrap();
        let (send, lines) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                let _ = send.send(line);
            }
        });
        let worker = Worker { child, lines };
        let ready: Value = serde_json::from_str(&worker.line(Duration::from_secs(30))).expect("a JSON line");
        assert_eq!((ready["worker"].as_str(), ready["slots"].as_u64()), (Some(name), Some(2)), "{ready}");
        assert!(!ready["database"].as_str().unwrap_or("").is_empty(), "{ready}");
        worker
    }

    fn line(&self, within: Duration) -> String {
        self.lines.recv_timeout(within).expect("the worker prints a line")
    }

    fn signal(&self, name: &str) {
        let status = Command::new("kill").args([&format!("-{name}"), &self.child.id().to_string()]).status().unwrap();
        assert!(status.success(), "kill -{name}");
    }

    /// Stops it (SIGTERM) and returns the runs it says it archived.
    fn stop(mut self) -> u64 {
        self.signal("TERM");
        let said: Value = serde_json::from_str(&self.line(Duration::from_secs(30))).expect("a JSON line");
        assert!(self.child.wait().unwrap().success(), "the worker exits cleanly");
        said["archived"].as_u64().expect("its count")
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[tokio::test]
async fn a_200_run_batch_spreads_over_two_workers_and_every_run_is_archived_once() {
    let Some(pg) = Postgres::start() else { return };
    let url = pg.create_database("sweep");
    let dir = tempfile::tempdir().unwrap();
    system_tests::engine::keep_archive_in(dir.path(), &url);
    let server = Server::start_in_with_args(dir.path(), &["--no-rigs", "--server-name", "server"]);
    let client = server.client();
    let w1 = Worker::start(&url, "w1", "1");
    let w2 = Worker::start(&url, "w2", "1");

    let kp: Vec<f64> = (0..200).map(|i| 20.0 + f64::from(i)).collect();
    let batch = json!({"base": {"muscle": "rub-125", "controller": {"kind": "pi", "ki": 30},
                                "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 5},
                       "grid": {"controller.kp": kp}});
    let (status, created) = server.post_json(&client, "/api/v1/batches", batch).await;
    assert_eq!(status, 202, "{created}");
    let batch_id = created["batch_id"].as_i64().unwrap();

    // Freeze w1 once it is at work: the jobs it holds go silent, and w2 takes them again.
    let started = Instant::now();
    while pg.psql("sweep", "SELECT COUNT(*) FROM sim_jobs WHERE done_by = 'w1'").parse::<u32>().unwrap() < 3 {
        assert!(started.elapsed() < Duration::from_secs(60), "w1 took no job");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    w1.signal("STOP");
    let held = pg.psql("sweep", "SELECT COUNT(*) FROM sim_jobs WHERE taken_by = 'w1' AND done_at IS NULL");

    // Generous: 200 debug-build runs, a 15 s retake and a 10 s idle-in-transaction kill, on a
    // machine that may be running the rest of the suite.
    let done = server
        .poll(&client, &format!("/api/v1/batches/{batch_id}"), Duration::from_secs(400), |b| b["status"] == "completed")
        .await;
    assert_eq!((done["total"].as_i64(), done["done"].as_i64()), (Some(200), Some(200)), "{done}");
    // w1 thaws and answers for the jobs it held: they were archived by another, so it writes nothing.
    w1.signal("CONT");
    tokio::time::sleep(Duration::from_secs(2)).await;

    let runs = |sql: &str| pg.psql("sweep", &sql.replace("BATCH", &batch_id.to_string()));
    assert_eq!(runs("SELECT COUNT(*) FROM runs WHERE batch_id = BATCH AND status = 'completed'"), "200");
    assert_eq!(runs("SELECT COUNT(DISTINCT sample_count) FROM runs WHERE batch_id = BATCH"), "1", "one length");
    assert_eq!(runs("SELECT MIN(sample_count) FROM runs WHERE batch_id = BATCH"), "5000");
    assert_eq!(
        runs(
            "SELECT COUNT(*) FROM runs r WHERE batch_id = BATCH
             AND sample_count <> (SELECT COALESCE(SUM(count), 0) FROM sample_chunks c WHERE c.run_id = r.id)"
        ),
        "0",
        "a run's chunks hold its samples once"
    );
    assert_eq!(runs("SELECT COUNT(*) FROM sim_jobs WHERE done_at IS NULL"), "0");
    let by: Vec<String> = runs("SELECT done_by || '=' || COUNT(*) FROM sim_jobs GROUP BY done_by ORDER BY done_by")
        .lines()
        .map(String::from)
        .collect();
    let count_of = |name: &str| {
        by.iter().find_map(|l| l.strip_prefix(&format!("{name}="))).map_or(0, |n| n.parse::<u64>().unwrap())
    };
    assert!(count_of("w1") >= 3 && count_of("w2") > 0, "both workers archived runs: {by:?}");
    assert_eq!(count_of("w1") + count_of("w2") + count_of("server"), 200, "{by:?}");
    let retaken = runs("SELECT COUNT(*) FROM sim_jobs WHERE attempt > 1");
    eprintln!("archived by {by:?}; w1 held {held} job(s) when frozen; {retaken} job(s) taken again");
    assert!(retaken.parse::<u64>().unwrap() >= held.parse::<u64>().unwrap(), "w1's held jobs were taken again");

    // Each worker's own count agrees with the archive's.
    let (a1, a2) = (w1.stop(), w2.stop());
    assert_eq!((a1, a2), (count_of("w1"), count_of("w2")), "{by:?}");
}

#[test]
fn a_worker_needs_a_postgresql_archive() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(system_tests::binary("muscle-lab"))
        .arg("--data-dir")
        .arg(dir.path())
        .arg("worker")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(said.contains("give --database postgres://"), "{said}");
}
