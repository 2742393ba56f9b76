//! Helpers shared by the system tests: building and locating the workspace's real binaries, so every
//! test runs the program a user runs.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// The workspace root (the parent of this crate's folder).
pub fn workspace_root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ lives inside the workspace")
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
    let target =
        std::env::var_os("CARGO_TARGET_DIR").map(PathBuf::from).unwrap_or_else(|| workspace_root().join("target"));
    let path = target.join("debug").join(name);
    assert!(path.exists(), "{} was not built", path.display());
    path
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
        use std::io::BufRead;
        let dir = tempfile::tempdir().expect("a temp dir");
        let socket = dir.path().join("core.sock");
        let mut child = Command::new(binary("rt-core"))
            .args(["serve", "--socket", socket.to_str().expect("utf-8 path")])
            .args(args)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::inherit())
            .spawn()
            .expect("rt-core serve starts");
        let stdout = child.stdout.take().expect("piped stdout");
        let mut line = String::new();
        std::io::BufReader::new(stdout).read_line(&mut line).expect("a listening line");
        let listening: serde_json::Value = serde_json::from_str(&line).expect("a JSON listening line");
        assert!(listening["listening"].is_object(), "unexpected first line: {line}");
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

/// A running `muscle-lab` on an ephemeral port with a temporary data folder, killed on drop.
pub struct Server {
    pub child: std::process::Child,
    pub base: String,
    pub data_dir: PathBuf,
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

    /// Starts the server over an existing data folder (which the caller keeps).
    pub fn start_in(data_dir: &Path) -> Server {
        use std::io::BufRead;
        let mut child = Command::new(binary("muscle-lab"))
            .args(["--bind", "127.0.0.1:0", "--data-dir"])
            .arg(data_dir)
            .env("RUST_LOG", "warn")
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::inherit())
            .spawn()
            .expect("muscle-lab starts");
        let stdout = child.stdout.take().expect("piped stdout");
        let mut line = String::new();
        std::io::BufReader::new(stdout).read_line(&mut line).expect("a listening line");
        let listening: serde_json::Value = serde_json::from_str(&line).expect("a JSON listening line");
        let addr = listening["listening"].as_str().expect("an address").to_string();
        Server { child, base: format!("http://{addr}"), data_dir: data_dir.to_path_buf(), _dir: None }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    pub fn ws_url(&self, path: &str) -> String {
        format!("{}{path}", self.base.replacen("http://", "ws://", 1))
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
