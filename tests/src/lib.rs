//! Helpers shared by the system tests: building and locating the workspace's real binaries, so every
//! test runs the program a user runs.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

pub mod browser;
pub mod console;
pub mod engine;
pub mod postgres;

/// The workspace root (the parent of this crate's folder).
pub fn workspace_root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ lives inside the workspace")
}

/// Cargo's target folder: `CARGO_TARGET_DIR`, else the workspace's `target/`.
pub fn target_dir() -> PathBuf {
    std::env::var_os("CARGO_TARGET_DIR").map(PathBuf::from).unwrap_or_else(|| workspace_root().join("target"))
}

/// Path of a workspace binary, built (once per test process) with the cargo that runs the tests, in
/// the same profile and target folder, so `cargo test` alone is enough.
pub fn binary(name: &str) -> PathBuf {
    static BUILT: OnceLock<()> = OnceLock::new();
    BUILT.get_or_init(|| {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let status = Command::new(cargo)
            .args(["build", "--workspace", "--bins"])
            .current_dir(workspace_root())
            .status()
            .expect("cargo runs");
        assert!(status.success(), "building the workspace binaries failed");
    });
    let path = target_dir().join("debug").join(name);
    assert!(path.exists(), "{} was not built", path.display());
    path
}

/// The JSON lines a process printed on stdout after its first, as they arrive.
type Lines = std::sync::Arc<(std::sync::Mutex<Vec<serde_json::Value>>, std::sync::Condvar)>;

/// Every line a process printed on one stream, as they arrive.
type Text = std::sync::Arc<(std::sync::Mutex<Vec<String>>, std::sync::Condvar)>;

/// What a process printed: the JSON lines after the listening one, every line of its stdout (the
/// listening line first), and its stderr's lines when they were captured.
struct Printed {
    json: Lines,
    stdout: Text,
    stderr: Option<Text>,
}

/// Reads `stream`'s lines into `text` as they arrive (each also to this process's stderr when
/// `echo`, so a failing test still shows the log), and into `json` those that parse.
fn read_lines(stream: impl std::io::BufRead + Send + 'static, text: Text, json: Option<Lines>, echo: bool) {
    std::thread::spawn(move || {
        for line in stream.lines().map_while(Result::ok) {
            if echo {
                eprintln!("{line}");
            }
            if let Some(json) = &json
                && let Ok(value) = serde_json::from_str(&line)
            {
                json.0.lock().expect("lines").push(value);
                json.1.notify_all();
            }
            text.0.lock().expect("lines").push(line);
            text.1.notify_all();
        }
    });
}

/// Starts `command` and reads the one JSON line both binaries print once they listen; a thread
/// keeps reading what follows (the server's one-time sign-in link) into `Printed`. With
/// `capture_stderr`, its stderr is read line by line too (else it is this process's).
fn spawn_listening(mut command: Command, capture_stderr: bool) -> (std::process::Child, serde_json::Value, Printed) {
    use std::io::BufRead;
    let stderr = if capture_stderr { std::process::Stdio::piped() } else { std::process::Stdio::inherit() };
    let mut child = command.stdout(std::process::Stdio::piped()).stderr(stderr).spawn().expect("the binary starts");
    let stderr = child.stderr.take().map(|stderr| {
        let text: Text = Default::default();
        read_lines(std::io::BufReader::new(stderr), text.clone(), None, true);
        text
    });
    let stdout = child.stdout.take().expect("piped stdout");
    let mut reader = std::io::BufReader::new(stdout);
    let mut line = String::new();
    reader.read_line(&mut line).expect("a listening line");
    let listening = serde_json::from_str(&line).unwrap_or_else(|e| panic!("not a JSON listening line ({e}): {line}"));
    let (json, stdout): (Lines, Text) = Default::default();
    stdout.0.lock().expect("lines").push(line.trim_end().to_string());
    read_lines(reader, stdout.clone(), Some(json.clone()), false);
    (child, listening, Printed { json, stdout, stderr })
}

/// Creates an API token in `data_dir` with the real command line (`muscle-lab token create`) and
/// returns its secret.
pub fn create_token(data_dir: &Path, name: &str, role: &str) -> String {
    create_token_with(&binary("muscle-lab"), data_dir, name, role)
}

/// [`create_token`] with a given `muscle-lab` executable (an installed one).
pub fn create_token_with(muscle_lab: &Path, data_dir: &Path, name: &str, role: &str) -> String {
    let output = Command::new(muscle_lab)
        .arg("--data-dir")
        .arg(data_dir)
        .args(engine::archive_args(data_dir))
        .args(["token", "create", "--name", name, "--role", role])
        .env("RUST_LOG", "warn")
        .output()
        .expect("muscle-lab token create runs");
    assert!(output.status.success(), "token create failed: {}", String::from_utf8_lossy(&output.stderr));
    let line: serde_json::Value = serde_json::from_slice(&output.stdout).expect("one JSON line");
    line["token"].as_str().expect("a token").to_string()
}

/// A reqwest client that sends `Authorization: Bearer <token>` on every request.
pub fn client_with_token(token: &str) -> reqwest::Client {
    client_builder_with_token(token).build().expect("a client")
}

/// A reqwest client builder with `Authorization: Bearer <token>` set, for tests that configure more.
pub fn client_builder_with_token(token: &str) -> reqwest::ClientBuilder {
    let mut headers = reqwest::header::HeaderMap::new();
    let value = format!("Bearer {token}").parse().expect("a header value");
    headers.insert(reqwest::header::AUTHORIZATION, value);
    reqwest::Client::builder().default_headers(headers)
}

/// A running `rt-core serve` on a Unix socket in a temporary folder, killed on drop.
pub struct Core {
    pub child: std::process::Child,
    pub socket: PathBuf,
    /// The `{"listening": ...}` line the core printed when ready.
    pub listening: serde_json::Value,
    _dir: tempfile::TempDir,
}

impl Core {
    /// Starts the real core binary with `args` added, and waits until it listens.
    pub fn start(args: &[&str]) -> Core {
        let dir = tempfile::tempdir().expect("a temp dir");
        let socket = dir.path().join("core.sock");
        let mut command = Command::new(binary("rt-core"));
        command.args(["serve", "--socket", socket.to_str().expect("utf-8 path")]).args(args);
        let (child, listening, _) = spawn_listening(command, false);
        assert!(listening["listening"].is_object(), "unexpected first line: {listening}");
        Core { child, socket, listening, _dir: dir }
    }

    pub fn endpoint(&self) -> String {
        format!("unix:{}", self.socket.display())
    }

    /// The TCP endpoint, when started with `--tcp`.
    pub fn tcp_endpoint(&self) -> Option<String> {
        self.listening["listening"]["tcp"].as_str().map(|a| format!("tcp://{a}"))
    }

    /// Whether the process is still alive.
    pub fn is_running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }
}

impl Drop for Core {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A running `muscle-lab` on an ephemeral port with a temporary data folder, killed on drop. It
/// holds an admin API token made with `muscle-lab token create` before it started; `client()`
/// sends it.
pub struct Server {
    pub child: std::process::Child,
    pub base: String,
    pub data_dir: PathBuf,
    /// An admin token for this server's data folder.
    pub token: String,
    /// The Foxglove endpoint's URL (`ws://127.0.0.1:PORT`), when started with `--foxglove`.
    pub foxglove: Option<String>,
    lines: Lines,
    stdout: Text,
    stderr: Option<Text>,
    _dir: Option<tempfile::TempDir>,
}

impl Server {
    /// Starts the real server binary on 127.0.0.1:0 with a fresh data folder.
    pub fn start() -> Server {
        let dir = tempfile::tempdir().expect("a temp dir");
        let data_dir = dir.path().to_path_buf();
        let mut server = Server::start_in(&data_dir);
        server._dir = Some(dir);
        server
    }

    /// Starts the server with extra command-line arguments and a fresh data folder.
    pub fn start_with(args: &[&str]) -> Server {
        let dir = tempfile::tempdir().expect("a temp dir");
        let data_dir = dir.path().to_path_buf();
        let mut server = Server::start_in_with(&data_dir, args);
        server._dir = Some(dir);
        server
    }

    /// Starts the server over an existing data folder (which the caller keeps).
    pub fn start_in(data_dir: &Path) -> Server {
        Server::start_in_with(data_dir, &[])
    }

    /// Starts the server over an existing data folder on a given address (a restart where the
    /// browser expects it).
    pub fn start_bound(data_dir: &Path, addr: &str) -> Server {
        Server::spawn(data_dir, addr, &[])
    }

    fn spawn(data_dir: &Path, addr: &str, args: &[&str]) -> Server {
        let token = create_token(data_dir, "tests-admin", "admin");
        let mut command = Command::new(binary("muscle-lab"));
        command
            .args(["--bind", addr, "--data-dir"])
            .arg(data_dir)
            .args(engine::archive_args(data_dir))
            .args(args)
            .env("RUST_LOG", "warn");
        Server::from_command(command, data_dir, token)
    }

    /// Starts a server from `command`, a whole `muscle-lab … --bind … --data-dir DATA_DIR` command
    /// line (an installed binary, or one run in another mount namespace), whose admin token is
    /// `token`.
    pub fn from_command(command: Command, data_dir: &Path, token: String) -> Server {
        Server::from_command_capturing(command, data_dir, token, false)
    }

    /// Starts the server with `args`, a fresh data folder and `RUST_LOG=rust_log`, reading its
    /// stderr (the log) line by line: see [`Server::wait_for_log`] and [`Server::stdout_lines`].
    pub fn start_logging(args: &[&str], rust_log: &str) -> Server {
        let dir = tempfile::tempdir().expect("a temp dir");
        let data_dir = dir.path().to_path_buf();
        let token = create_token(&data_dir, "tests-admin", "admin");
        let mut command = Command::new(binary("muscle-lab"));
        command
            .args(["--bind", "127.0.0.1:0", "--data-dir"])
            .arg(&data_dir)
            .args(engine::archive_args(&data_dir))
            .args(args)
            .env("RUST_LOG", rust_log);
        let mut server = Server::from_command_capturing(command, &data_dir, token, true);
        server._dir = Some(dir);
        server
    }

    fn from_command_capturing(command: Command, data_dir: &Path, token: String, capture_stderr: bool) -> Server {
        let (child, listening, printed) = spawn_listening(command, capture_stderr);
        let Printed { json: lines, stdout, stderr } = printed;
        let addr = listening["listening"].as_str().expect("an address").to_string();
        let foxglove = listening["foxglove"].as_str().map(str::to_string);
        Server {
            child,
            base: format!("http://{addr}"),
            data_dir: data_dir.to_path_buf(),
            token,
            foxglove,
            lines,
            stdout,
            stderr,
            _dir: None,
        }
    }

    /// Every line the server printed on stdout so far, its listening line first.
    pub fn stdout_lines(&self) -> Vec<String> {
        self.stdout.0.lock().expect("lines").clone()
    }

    /// Waits up to `timeout` until the log (stderr; the server must have been started by
    /// [`Server::start_logging`]) has a line for which `found` holds, and returns that line.
    pub fn wait_for_log(&self, timeout: std::time::Duration, found: impl Fn(&str) -> bool) -> String {
        let (lines, arrived) = &**self.stderr.as_ref().expect("the server was started by start_logging");
        let lines = lines.lock().expect("lines");
        let (lines, _) = arrived.wait_timeout_while(lines, timeout, |l| !l.iter().any(|l| found(l))).expect("lines");
        match lines.iter().find(|l| found(l)) {
            Some(line) => line.clone(),
            None => panic!("no such line in the log within {timeout:?}:\n{}", lines.join("\n")),
        }
    }

    /// Every line of the log (stderr) so far ([`Server::start_logging`] only).
    pub fn log_lines(&self) -> Vec<String> {
        self.stderr.as_ref().expect("the server was started by start_logging").0.lock().expect("lines").clone()
    }

    /// A client that acts as this server's admin token.
    pub fn client(&self) -> reqwest::Client {
        client_with_token(&self.token)
    }

    /// A new token of `role` for this server (made with the real command line).
    pub fn token(&self, name: &str, role: &str) -> String {
        create_token(&self.data_dir, name, role)
    }

    /// The one-time sign-in link the server printed on its first start (waits up to 10 s for it).
    pub fn sign_in_url(&self) -> String {
        let (lines, arrived) = &*self.lines;
        let lines = lines.lock().expect("lines");
        let (lines, _) = arrived
            .wait_timeout_while(lines, std::time::Duration::from_secs(10), |l| {
                !l.iter().any(|v| v["sign_in_url"].is_string())
            })
            .expect("lines");
        let line = lines.iter().find(|v| v["sign_in_url"].is_string()).expect("the server printed a sign-in link");
        line["sign_in_url"].as_str().expect("a string").to_string()
    }

    /// A WebSocket handshake request for `path` carrying the admin token.
    pub fn ws_request(&self, path: &str) -> tokio_tungstenite::tungstenite::handshake::client::Request {
        use tokio_tungstenite::tungstenite::client::IntoClientRequest;
        let mut request = self.ws_url(path).into_client_request().expect("a WebSocket URL");
        let value = format!("Bearer {}", self.token).parse().expect("a header value");
        request.headers_mut().insert("authorization", value);
        request
    }

    /// The address it listens on (`127.0.0.1:PORT`).
    pub fn addr(&self) -> &str {
        self.base.trim_start_matches("http://")
    }

    fn start_in_with(data_dir: &Path, args: &[&str]) -> Server {
        Server::spawn(data_dir, "127.0.0.1:0", args)
    }

    /// Starts the server over an existing data folder (which the caller keeps) with extra arguments.
    /// `base` stays `http://…`; a test of `--tls-cert` makes its own `https://` URLs.
    pub fn start_in_with_args(data_dir: &Path, args: &[&str]) -> Server {
        Server::spawn(data_dir, "127.0.0.1:0", args)
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    pub fn ws_url(&self, path: &str) -> String {
        format!("{}{path}", self.base.replacen("http://", "ws://", 1))
    }

    /// Stops the server as an operator or systemd does (SIGTERM) and waits up to `within` for it
    /// to exit; its exit status (panics if it is still running then).
    pub fn terminate(&mut self, within: std::time::Duration) -> std::process::ExitStatus {
        let _ = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status();
        let deadline = std::time::Instant::now() + within;
        loop {
            if let Ok(Some(status)) = self.child.try_wait() {
                return status;
            }
            assert!(std::time::Instant::now() < deadline, "the server did not exit within {within:?} of SIGTERM");
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
    }

    /// Ends the server process (as a crash would).
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.kill();
    }
}

/// HTTP helpers for talking to a [`Server`] as a script would.
impl Server {
    /// `GET path` and its JSON body (Null if it has none).
    pub async fn get_json(&self, client: &reqwest::Client, path: &str) -> serde_json::Value {
        let response = client.get(self.url(path)).send().await.expect("the server answers");
        response.json().await.unwrap_or(serde_json::Value::Null)
    }

    /// `POST path` with a JSON body: the status and the JSON answer (Null if none).
    pub async fn post_json(
        &self,
        client: &reqwest::Client,
        path: &str,
        body: serde_json::Value,
    ) -> (reqwest::StatusCode, serde_json::Value) {
        let response = client.post(self.url(path)).json(&body).send().await.expect("the server answers");
        let status = response.status();
        (status, response.json().await.unwrap_or(serde_json::Value::Null))
    }

    /// `PUT path` with a JSON body: the status and the JSON answer (Null if none).
    pub async fn put_json(
        &self,
        client: &reqwest::Client,
        path: &str,
        body: serde_json::Value,
    ) -> (reqwest::StatusCode, serde_json::Value) {
        let response = client.put(self.url(path)).json(&body).send().await.expect("the server answers");
        let status = response.status();
        (status, response.json().await.unwrap_or(serde_json::Value::Null))
    }

    /// `POST /api/v1/experiments` (which must answer 201), then waits up to `timeout` for the run
    /// to end and returns it.
    pub async fn run_to_end(
        &self,
        client: &reqwest::Client,
        body: serde_json::Value,
        timeout: std::time::Duration,
    ) -> serde_json::Value {
        let (status, created) = self.post_json(client, "/api/v1/experiments", body).await;
        assert_eq!(status, reqwest::StatusCode::CREATED, "{created}");
        let id = created["run_id"].as_i64().expect("a run id");
        self.wait_for_run(client, id, timeout).await
    }

    /// How run `run` ended, in words, for an assertion's message: its status and end, and when the
    /// core's watchdog ended it, which side went silent and for how long (from its events), so a
    /// test that fails on a busy machine says why.
    pub async fn explain(&self, client: &reqwest::Client, run: &serde_json::Value) -> String {
        let Some(id) = run["id"].as_i64().or(run["run_id"].as_i64()) else { return format!("{run}") };
        let run = self.get_json(client, &format!("/api/v1/runs/{id}")).await;
        let ended = run["events"].as_array().and_then(|events| {
            events.iter().find(|e| e["kind"] == "experiment_ended").map(|e| {
                let silent = e["silent_side"].as_str().map(|s| format!(", silent side {s}: {}", e["detail"]));
                format!("core's end: {} {}{}", e["reason"], e["trip"], silent.unwrap_or_default())
            })
        });
        format!(
            "run {id} is {} (end {}, {}){}",
            run["status"],
            run["end_reason"],
            run["end_detail"],
            ended.map(|e| format!("; {e}")).unwrap_or_default()
        )
    }

    /// Waits until the simulated rig `sim` is connected and its loop reports ticks.
    pub async fn wait_for_rig(&self, client: &reqwest::Client) -> serde_json::Value {
        self.poll(client, "/api/v1/rigs/sim", std::time::Duration::from_secs(20), |rig| {
            rig["connected"] == true && rig["loop"]["ticks"].as_u64().unwrap_or(0) > 0
        })
        .await
    }

    /// Waits until run `id` has ended (neither queued nor running) and returns it.
    pub async fn wait_for_run(
        &self,
        client: &reqwest::Client,
        id: i64,
        timeout: std::time::Duration,
    ) -> serde_json::Value {
        self.poll(client, &format!("/api/v1/runs/{id}"), timeout, |run| {
            !matches!(run["status"].as_str(), Some("queued" | "running"))
        })
        .await
    }

    /// `GET path` every 50 ms until `done` holds of the answer; panics after `timeout`.
    pub async fn poll(
        &self,
        client: &reqwest::Client,
        path: &str,
        timeout: std::time::Duration,
        done: impl Fn(&serde_json::Value) -> bool,
    ) -> serde_json::Value {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            let value = self.get_json(client, path).await;
            if done(&value) {
                return value;
            }
            assert!(std::time::Instant::now() < deadline, "GET {path} never got there: {value}");
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
    }
}

/// The example virtual rig's file with both hardware safety lines wired (`[estop_input]` on DIO0,
/// `[enable_output]` on DIO1) and its E-STOP chain open from `open_s` to `close_s` of the board's
/// time, written into `dir`; its path.
pub fn virtual_rig_with_safety_lines(dir: &Path, open_s: f64, close_s: f64) -> PathBuf {
    let example = std::fs::read_to_string(workspace_root().join("examples/rigs/virtual-rub-125.toml"))
        .expect("the example rig file");
    let lines = "[estop_input]\nsubdevice = 2\nchannel = 0\n\n[enable_output]\nsubdevice = 2\nchannel = 1\n\n";
    let wired = example.replacen(
        "[daq]\nkind = \"virtual\"",
        &format!("{lines}[daq]\nkind = \"virtual\"\nestop_open_between_s = [{open_s:?}, {close_s:?}]"),
        1,
    );
    assert_ne!(wired, example, "the example's [daq] section");
    let file = dir.join("rig.toml");
    std::fs::write(&file, wired).expect("the rig file written");
    file
}

/// Whether this test may mount a tmpfs (root); outside CI a test that needs one is skipped without.
pub fn may_mount() -> bool {
    // SAFETY: geteuid has no preconditions.
    let root = unsafe { libc::geteuid() } == 0;
    if !root {
        assert!(std::env::var_os("CI").is_none_or(|v| v.is_empty()), "CI runs as root: the disk-full tests must run");
        eprintln!("SKIPPED: mounting a small tmpfs needs root");
    }
    root
}

/// A small tmpfs (a disk a test can fill in a moment), unmounted on drop.
pub struct SmallDisk {
    pub dir: tempfile::TempDir,
}

impl SmallDisk {
    pub fn mount(size_mib: u32) -> SmallDisk {
        let dir = tempfile::tempdir().expect("a temporary folder");
        let size = format!("size={size_mib}m");
        let status = Command::new("mount").args(["-t", "tmpfs", "-o", &size, "tmpfs"]).arg(dir.path()).status();
        assert!(status.is_ok_and(|s| s.success()), "mount -t tmpfs");
        SmallDisk { dir }
    }

    /// Fills it to the last byte.
    pub fn fill(&self) {
        let out = Command::new("dd")
            .args(["if=/dev/zero", "bs=1M"])
            .arg(format!("of={}", self.dir.path().join("filler").display()))
            .output()
            .expect("dd runs");
        assert!(String::from_utf8_lossy(&out.stderr).contains("No space left"), "the disk is full");
        // The last partial blocks too.
        let _ = Command::new("dd")
            .args(["if=/dev/zero", "bs=1"])
            .arg(format!("of={}", self.dir.path().join("filler2").display()))
            .output();
    }

    /// Gives back what [`SmallDisk::fill`] took.
    pub fn free(&self) {
        for filler in ["filler", "filler2"] {
            let _ = std::fs::remove_file(self.dir.path().join(filler));
        }
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(self.dir.path()).status();
    }
}

/// The reasons of a pre-flight check (`{"reasons": [...]}`) that make it unsafe, by rt-core's own
/// levels: what a request must acknowledge to go ahead.
pub fn unsafe_reasons(check: &serde_json::Value) -> Vec<serde_json::Value> {
    use rt_core::predict::{Level, Reason};
    let reasons = check["reasons"].as_array().into_iter().flatten();
    reasons
        .filter(|r| r.as_str().and_then(Reason::from_name).is_some_and(|r| r.level() == Level::Unsafe))
        .cloned()
        .collect()
}
