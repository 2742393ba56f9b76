//! What the server benchmarks share: the real `muscle-lab` (release) started over a data folder
//! on an ephemeral port, killed on drop.

// Each bench compiles this module on its own and uses a part of it.
#![allow(dead_code)]

use std::io::BufRead;
use std::path::Path;
use std::process::{Child, Command, Stdio};

/// A running server, its base URL and an admin token for it.
pub struct BenchServer {
    pub child: Child,
    pub base: String,
    pub token: String,
    /// The server's `{"listening": …}` line (with `foxglove` when started with `--foxglove`).
    pub listening: serde_json::Value,
}

/// An admin token for `data_dir`'s archive (or `database`'s), made with `muscle-lab token create`.
fn create_token(data_dir: &Path, database: Option<&str>) -> String {
    let output = Command::new(env!("CARGO_BIN_EXE_muscle-lab"))
        .arg("--data-dir")
        .arg(data_dir)
        .args(database.map(|url| ["--database", url]).into_iter().flatten())
        .args(["token", "create", "--name", "bench", "--role", "admin"])
        .env("RUST_LOG", "error")
        .output()
        .expect("token create runs");
    let line: serde_json::Value = serde_json::from_slice(&output.stdout).expect("a JSON token line");
    line["token"].as_str().expect("a token").to_string()
}

/// A client sending `Authorization: Bearer <token>`.
pub fn client(token: &str) -> reqwest::Client {
    let mut headers = reqwest::header::HeaderMap::new();
    headers.insert(reqwest::header::AUTHORIZATION, format!("Bearer {token}").parse().expect("a header"));
    reqwest::Client::builder().default_headers(headers).build().expect("a client")
}

/// A WebSocket handshake for `url` carrying the token.
pub fn ws_request(url: &str, token: &str) -> tokio_tungstenite::tungstenite::handshake::client::Request {
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let mut request = url.into_client_request().expect("a WebSocket URL");
    request.headers_mut().insert("authorization", format!("Bearer {token}").parse().expect("a header"));
    request
}

impl BenchServer {
    /// Starts the server over `data_dir` with `args` added, and waits until it listens.
    pub fn start(data_dir: &Path, args: &[&str]) -> BenchServer {
        BenchServer::start_on(data_dir, None, args)
    }

    /// As [`BenchServer::start`], keeping the archive in PostgreSQL `database` when given.
    pub fn start_on(data_dir: &Path, database: Option<&str>, args: &[&str]) -> BenchServer {
        let token = create_token(data_dir, database);
        let mut child = Command::new(env!("CARGO_BIN_EXE_muscle-lab"))
            .args(["--bind", "127.0.0.1:0", "--data-dir"])
            .arg(data_dir)
            .args(database.map(|url| ["--database", url]).into_iter().flatten())
            .args(args)
            .env("RUST_LOG", "error")
            .stdout(Stdio::piped())
            .spawn()
            .expect("the server starts");
        let mut line = String::new();
        let stdout = child.stdout.take().expect("piped stdout");
        std::io::BufReader::new(stdout).read_line(&mut line).expect("a listening line");
        let listening: serde_json::Value = serde_json::from_str(&line).expect("a JSON listening line");
        let base = format!("http://{}", listening["listening"].as_str().expect("an address"));
        BenchServer { child, base, token, listening }
    }

    pub fn client(&self) -> reqwest::Client {
        client(&self.token)
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }
}

impl Drop for BenchServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Records a running simulated RUB-125 run at 1 kHz described by `spec`, to fill with samples.
pub async fn record_run(archive: &muscle_lab::archive::Archive, spec: &serde_json::Value) -> i64 {
    archive
        .create_run(muscle_lab::archive::NewRun {
            rig: None,
            muscle: "rub-125",
            mode: "simulate",
            spec,
            controller_kind: spec["controller"]["kind"].as_str(),
            reference_kind: spec["reference"]["kind"].as_str().unwrap_or("step"),
            rate_hz: 1000.0,
            status: muscle_lab::status::RunStatus::Running,
            batch_id: None,
            launched_by: None,
            queue_item: None,
            core_version: None,
            rig_file_sha256: None,
        })
        .await
        .expect("a run is recorded")
}

/// The process's CPU time so far (user + system), in seconds.
pub fn cpu_s(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).expect("the process's /proc stat");
    // The fields after the command's closing parenthesis; utime and stime are the 14th and 15th.
    let after = &stat[stat.rfind(')').expect("a /proc stat line") + 2..];
    let fields: Vec<&str> = after.split_whitespace().collect();
    let ticks: f64 = fields[11].parse::<f64>().expect("utime") + fields[12].parse::<f64>().expect("stime");
    // SAFETY: sysconf only reads a configuration value.
    ticks / unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64
}

/// A `muscle-lab worker` on the PostgreSQL archive `database`, ready (it printed its line); killed on drop.
pub struct BenchWorker {
    pub child: Child,
}

impl BenchWorker {
    pub fn start(database: &str, name: &str) -> BenchWorker {
        let mut child = Command::new(env!("CARGO_BIN_EXE_muscle-lab"))
            .args(["worker", "--database", database, "--name", name])
            .env("RUST_LOG", "error")
            .stdout(Stdio::piped())
            .spawn()
            .expect("the worker starts");
        let mut line = String::new();
        let stdout = child.stdout.take().expect("piped stdout");
        std::io::BufReader::new(stdout).read_line(&mut line).expect("a ready line");
        let ready: serde_json::Value = serde_json::from_str(&line).expect("a JSON ready line");
        assert_eq!(ready["worker"], name, "{ready}");
        BenchWorker { child }
    }
}

impl Drop for BenchWorker {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
