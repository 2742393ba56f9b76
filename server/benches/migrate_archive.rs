//! `migrate-archive` throughput: fills a data folder with simulated 1 kHz runs of `RUN_S` (default
//! 60) s until `archive.sqlite` is `SIZE_MB` (default 1024) MB, then runs the real `muscle-lab
//! migrate-archive --from DIR --to URL` (release) into an empty PostgreSQL database, and a second
//! time (nothing to copy: the cost of a re-run's checks and verification). Prints, as JSON, the
//! archive's size, both runs' lines and wall times, and the first's MB/s (sample bytes over wall
//! time, verification included) and runs/s.
//!
//! The database: `MUSCLE_LAB_BENCH_DATABASE=postgres://…` (an empty database), else a throwaway
//! cluster this bench starts (`initdb` and `pg_ctl` from `PATH` or the newest
//! `/usr/lib/postgresql/*/bin`, on a free port of 127.0.0.1, fsync off, as the `postgres` user
//! under root) and deletes at the end. It needs about twice `SIZE_MB` of free disk.
//!
//! `cargo bench -p muscle-lab --bench migrate_archive` (`SIZE_MB=64 cargo bench …` for a quick one)

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use serde_json::{Value, json};

mod common;

fn env_u64(name: &str, default: u64) -> u64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// Archives `run_s`-second simulated runs until the archive holds `bytes`; (runs, samples).
async fn fill(dir: &Path, bytes: u64, run_s: u64) -> (u64, u64) {
    use muscle_lab::status::{RunEnd, RunStatus};
    let archive = muscle_lab::archive::Archive::open(dir).await.unwrap();
    let spec = json!({"muscle": "rub-125", "controller": {"kind": "pi"},
        "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 2}, "duration_s": run_s});
    let size = || {
        let file = |suffix: &str| std::fs::metadata(dir.join(format!("archive.sqlite{suffix}"))).map_or(0, |m| m.len());
        file("") + file("-wal")
    };
    let (mut runs, mut samples) = (0, 0u64);
    let per_run = run_s * 1000;
    while size() < bytes {
        let id = common::record_run(&archive, &spec).await;
        runs += 1;
        let batch = 20_000u64.min(per_run);
        for start in (0..per_run).step_by(batch as usize) {
            let chunk: Vec<rt_core::experiment::Sample> = (start..(start + batch).min(per_run))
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
            samples += chunk.len() as u64;
            archive.append_samples(id, &chunk).await.unwrap();
        }
        archive.add_event(Some(id), None, "note", &json!({"bench": true})).await.unwrap();
        archive.finish_run(id, RunStatus::Completed, RunEnd::Completed, None, &json!({}), &json!({})).await.unwrap();
    }
    archive.checkpoint_and_close().await.unwrap();
    (runs, samples)
}

/// A throwaway PostgreSQL cluster in `dir`, stopped on drop.
struct Cluster {
    bin: PathBuf,
    data: PathBuf,
    port: u16,
    run_as: Option<(u32, u32)>,
}

impl Cluster {
    fn start(dir: &Path) -> Cluster {
        let bin = binaries().expect("no PostgreSQL: install it, or give MUSCLE_LAB_BENCH_DATABASE=postgres://…");
        let run_as = postgres_user();
        let data = dir.join("pg");
        let sockets = dir.join("pg-sockets");
        std::fs::create_dir_all(&sockets).unwrap();
        if let Some((uid, gid)) = run_as {
            std::os::unix::fs::chown(dir, Some(uid), Some(gid)).unwrap();
            std::os::unix::fs::chown(&sockets, Some(uid), Some(gid)).unwrap();
        }
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let cluster = Cluster { bin, data, port, run_as };
        cluster.run("initdb", &["-D", cluster.data.to_str().unwrap(), "--auth=trust", "-U", "postgres", "--no-sync"]);
        let conf = format!(
            "\nlisten_addresses = '127.0.0.1'\nport = {port}\nunix_socket_directories = '{}'\nfsync = off\n\
             synchronous_commit = off\nfull_page_writes = off\nmax_wal_size = 4GB\n",
            sockets.display()
        );
        let path = cluster.data.join("postgresql.conf");
        let text = std::fs::read_to_string(&path).unwrap() + &conf;
        std::fs::write(&path, text).unwrap();
        let log = dir.join("pg.log");
        cluster.run("pg_ctl", &["-D", cluster.data.to_str().unwrap(), "-l", log.to_str().unwrap(), "-w", "start"]);
        cluster
    }

    fn run(&self, program: &str, args: &[&str]) {
        let mut command = Command::new(self.bin.join(program));
        command.args(args).current_dir(self.data.parent().unwrap());
        if let Some((uid, gid)) = self.run_as {
            command.uid(uid).gid(gid).env("HOME", self.data.parent().unwrap());
        }
        let out = command.output().unwrap();
        assert!(out.status.success(), "{program}: {}", String::from_utf8_lossy(&out.stderr));
    }

    fn url(&self) -> String {
        format!("postgres://postgres@127.0.0.1:{}/postgres", self.port)
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let mut command = Command::new(self.bin.join("pg_ctl"));
        command.arg("-D").arg(&self.data).args(["-m", "immediate", "-w", "stop"]);
        if let Some((uid, gid)) = self.run_as {
            command.uid(uid).gid(gid);
        }
        let _ = command.output();
    }
}

/// The folder of `initdb` and `pg_ctl`: on `PATH`, else the newest `/usr/lib/postgresql/*/bin`.
fn binaries() -> Option<PathBuf> {
    let complete = |dir: &Path| dir.join("initdb").is_file() && dir.join("pg_ctl").is_file();
    let on_path = std::env::var_os("PATH")
        .and_then(|path| std::env::split_paths(&path).find(|dir| complete(dir)))
        .filter(|dir| complete(dir));
    on_path.or_else(|| {
        let mut versions: Vec<(u32, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
            .ok()?
            .filter_map(|e| {
                let e = e.ok()?;
                Some((e.file_name().to_str()?.parse().ok()?, e.path().join("bin")))
            })
            .filter(|(_, bin)| complete(bin))
            .collect();
        versions.sort();
        versions.pop().map(|(_, bin)| bin)
    })
}

/// As root, the `postgres` user's uid and gid (PostgreSQL refuses to run as root).
fn postgres_user() -> Option<(u32, u32)> {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        return None;
    }
    let passwd = std::fs::read_to_string("/etc/passwd").unwrap();
    let line = passwd.lines().find(|l| l.starts_with("postgres:")).expect("a postgres user to run PostgreSQL as");
    let fields: Vec<&str> = line.split(':').collect();
    Some((fields[2].parse().unwrap(), fields[3].parse().unwrap()))
}

/// `muscle-lab migrate-archive`: its JSON line and wall time.
fn migrate(data: &Path, url: &str) -> (Value, f64) {
    let began = Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_muscle-lab"))
        .arg("migrate-archive")
        .arg("--from")
        .arg(data)
        .args(["--to", url])
        .env("RUST_LOG", "error")
        .output()
        .unwrap();
    let wall_s = began.elapsed().as_secs_f64();
    assert!(out.status.success(), "migrate-archive failed: {}", String::from_utf8_lossy(&out.stderr));
    (serde_json::from_slice(&out.stdout).unwrap(), wall_s)
}

#[tokio::main]
async fn main() {
    let size_mb = env_u64("SIZE_MB", 1024);
    let run_s = env_u64("RUN_S", 60);
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let started = Instant::now();
    let (runs, samples) = fill(&data, size_mb << 20, run_s).await;
    let filled_s = started.elapsed().as_secs_f64();
    let archive_bytes = std::fs::metadata(data.join("archive.sqlite")).unwrap().len();

    let cluster;
    let url = match std::env::var("MUSCLE_LAB_BENCH_DATABASE") {
        Ok(url) => url,
        Err(_) => {
            cluster = Cluster::start(&dir.path().join("cluster"));
            cluster.url()
        }
    };
    let (first, first_s) = migrate(&data, &url);
    let (second, second_s) = migrate(&data, &url);
    let bytes = first["bytes"].as_f64().unwrap_or(0.0);
    let report = json!({
        "archive_bytes": archive_bytes, "archive_runs": runs, "archive_samples": samples, "run_s": run_s,
        "filled_in_s": filled_s,
        "first": first, "first_wall_s": first_s,
        "mb_per_s": bytes / 1e6 / first_s, "runs_per_s": runs as f64 / first_s,
        "second": second, "second_wall_s": second_s,
    });
    println!("{}", serde_json::to_string_pretty(&report).unwrap());
}
