//! A throwaway PostgreSQL cluster for the system tests of the PostgreSQL archive: `initdb` into a
//! temporary folder and `pg_ctl start` on a free port of 127.0.0.1, with trust authentication for
//! the `postgres` role, stopped (`pg_ctl stop -m immediate`) and deleted on drop, a panicking test
//! included. The binaries are `initdb` on `PATH` or the newest `/usr/lib/postgresql/*/bin`; without
//! them a test is skipped, except under CI (`CI` set), where `.ci/run` installs Debian's
//! `postgresql` and a missing server is a failure. PostgreSQL refuses to run as root, so as root the
//! server's processes run as the `postgres` system user (Debian's package creates it).

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// How many ports a start tries: another process may take the free port between our probe and the
/// server's bind.
const START_ATTEMPTS: usize = 5;

/// How many of the server log's last lines a failure to start shows.
const LOG_TAIL_LINES: usize = 40;

/// One running PostgreSQL cluster in a temporary folder, stopped and deleted on drop.
pub struct Postgres {
    bin: PathBuf,
    data: PathBuf,
    log: PathBuf,
    port: u16,
    pid: u32,
    run_as: Option<RunAs>,
    // Declared last so the folder goes after the server has stopped.
    dir: tempfile::TempDir,
}

/// The user the server's processes run as when the tests run as root.
#[derive(Clone, Copy)]
struct RunAs {
    uid: u32,
    gid: u32,
}

impl Postgres {
    /// Initialises and starts a fresh cluster; `None` (after saying why on stderr) when no PostgreSQL
    /// is installed and this is not CI. Panics when the binaries are there but the cluster does
    /// not start, with the server log's tail.
    pub fn start() -> Option<Postgres> {
        let Some(bin) = find_binaries() else {
            let ci = std::env::var_os("CI").is_some_and(|v| !v.is_empty());
            assert!(
                !ci,
                "CI must test the PostgreSQL archive: no initdb on PATH or in /usr/lib/postgresql/*/bin (.ci/run installs Debian's postgresql)"
            );
            eprintln!(
                "SKIPPED: no PostgreSQL (no initdb on PATH or in /usr/lib/postgresql/*/bin); install Debian's postgresql to run this test"
            );
            return None;
        };
        let run_as = run_as();
        let dir = tempfile::Builder::new().prefix("muscle-lab-pg").tempdir().expect("a temporary folder");
        if let Some(user) = run_as {
            std::os::unix::fs::chown(dir.path(), Some(user.uid), Some(user.gid)).expect("the folder given to postgres");
        }
        let data = dir.path().join("data");
        let sockets = dir.path().join("sockets");
        let log = dir.path().join("postgres.log");
        let mut cluster = Postgres { bin, data, log, port: 0, pid: 0, run_as, dir };
        cluster.init(&sockets);
        for attempt in 1..=START_ATTEMPTS {
            cluster.port = free_port();
            match cluster.pg_ctl_start() {
                Ok(pid) => {
                    cluster.pid = pid;
                    return Some(cluster);
                }
                Err(why) if attempt < START_ATTEMPTS && port_taken(&why) => {
                    eprintln!("PostgreSQL could not bind port {}, trying another", cluster.port);
                }
                Err(why) => panic!("PostgreSQL did not start on port {}: {why}", cluster.port),
            }
        }
        unreachable!("the last attempt returns or panics")
    }

    /// `initdb` (trust authentication, superuser `postgres`, UTF-8, no locale) and the settings
    /// every start uses: TCP on 127.0.0.1 only, the unix socket in `sockets`, no fsync.
    fn init(&self, sockets: &Path) {
        std::fs::create_dir(sockets).expect("the socket folder");
        if let Some(user) = self.run_as {
            std::os::unix::fs::chown(sockets, Some(user.uid), Some(user.gid))
                .expect("the socket folder given to postgres");
        }
        let mut initdb = self.server_command("initdb");
        initdb.arg("-D").arg(&self.data).args([
            "--auth=trust",
            "-U",
            "postgres",
            "-E",
            "UTF8",
            "--no-locale",
            "--no-sync",
        ]);
        run(&mut initdb).expect_success(&format!(
            "initdb in {} (as root, the `postgres` user must be able to reach the temporary folder)",
            self.dir.path().display()
        ));
        // In the configuration rather than on pg_ctl's `-o`, which goes through a shell.
        let socket_dir = sockets.to_str().expect("a UTF-8 temporary folder").replace('\'', "''");
        let settings = format!(
            "\n# system-tests\nlisten_addresses = '127.0.0.1'\nunix_socket_directories = '{socket_dir}'\nfsync = off\nsynchronous_commit = off\nfull_page_writes = off\nmax_connections = 200\n"
        );
        let conf = self.data.join("postgresql.conf");
        let mut text = std::fs::read_to_string(&conf).expect("initdb wrote postgresql.conf");
        text.push_str(&settings);
        std::fs::write(&conf, text).expect("postgresql.conf written");
    }

    /// `pg_ctl start` on `self.port`, waiting until the server accepts connections; the
    /// postmaster's pid, or why it did not start (pg_ctl's words and the log's tail).
    fn pg_ctl_start(&self) -> Result<u32, String> {
        // Each attempt's log on its own, so an earlier attempt's words do not decide this one's retry
        // (truncated, never created here: as root, postgres must own it to write it).
        if self.log.exists() {
            let _ = std::fs::write(&self.log, "");
        }
        let mut pg_ctl = self.server_command("pg_ctl");
        pg_ctl
            .arg("-D")
            .arg(&self.data)
            .arg("-l")
            .arg(&self.log)
            .args(["-w", "-t", "60", "-o"])
            .arg(format!("-p {}", self.port))
            .arg("start");
        let output = run(&mut pg_ctl);
        if !output.status.success() {
            return Err(format!("{}\nthe server log's tail:\n{}", output.describe(), self.log_tail()));
        }
        let pid_file = std::fs::read_to_string(self.data.join("postmaster.pid"))
            .map_err(|e| format!("pg_ctl started it but postmaster.pid is unreadable: {e}"))?;
        pid_file
            .lines()
            .next()
            .and_then(|line| line.trim().parse().ok())
            .ok_or_else(|| format!("no pid in postmaster.pid: {pid_file:?}"))
    }

    /// The TCP port it listens on (127.0.0.1).
    pub fn port(&self) -> u16 {
        self.port
    }

    /// The postmaster's process id.
    pub fn pid(&self) -> u32 {
        self.pid
    }

    /// The temporary folder holding the cluster (gone after drop).
    pub fn dir(&self) -> &Path {
        self.dir.path()
    }

    /// The URL of `database` as the superuser `postgres` over TCP (trust authentication, no password).
    pub fn url(&self, database: &str) -> String {
        format!("postgres://postgres@127.0.0.1:{}/{database}", self.port)
    }

    /// Creates the empty database `name` and returns its URL.
    pub fn create_database(&self, name: &str) -> String {
        let quoted = format!("\"{}\"", name.replace('"', "\"\""));
        self.psql("postgres", &format!("CREATE DATABASE {quoted}"));
        self.url(name)
    }

    /// A psql command (the one beside the server, else the one on `PATH`), with no arguments yet.
    pub fn psql_command(&self) -> Command {
        psql_command(&self.bin)
    }

    /// Runs `sql` in `database` with psql over TCP and returns what it printed (unaligned, tuples
    /// only: one line per row, columns separated by `|`), trimmed; panics when it fails.
    pub fn psql(&self, database: &str, sql: &str) -> String {
        self.try_psql(database, sql).unwrap_or_else(|e| panic!("psql {sql:?} in {database} failed: {e}"))
    }

    /// [`Postgres::psql`], with psql's error message when the statement fails.
    pub fn try_psql(&self, database: &str, sql: &str) -> Result<String, String> {
        let output = psql_command(&self.bin)
            .args(["-X", "-q", "-A", "-t", "-v", "ON_ERROR_STOP=1", "-h", "127.0.0.1", "-U", "postgres"])
            .arg("-p")
            .arg(self.port.to_string())
            .arg("-d")
            .arg(database)
            .arg("-c")
            .arg(sql)
            .output()
            .expect("psql runs");
        if output.status.success() {
            Ok(String::from_utf8_lossy(&output.stdout).trim().to_string())
        } else {
            Err(String::from_utf8_lossy(&output.stderr).trim().to_string())
        }
    }

    /// The last lines of the server's log.
    pub fn log_tail(&self) -> String {
        let text =
            std::fs::read_to_string(&self.log).unwrap_or_else(|e| format!("(no log at {}: {e})", self.log.display()));
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(LOG_TAIL_LINES)..].join("\n")
    }

    /// The server binary `program`, to run in the temporary folder, as the `postgres` user when the
    /// tests run as root.
    fn server_command(&self, program: &str) -> Command {
        let mut command = Command::new(self.bin.join(program));
        command.current_dir(self.dir.path());
        if let Some(user) = self.run_as {
            command.uid(user.uid).gid(user.gid).env("HOME", self.dir.path()).env("USER", "postgres");
        }
        command
    }
}

impl Drop for Postgres {
    fn drop(&mut self) {
        self.stop();
    }
}

impl Postgres {
    /// Stops the server (`pg_ctl stop -m immediate`, else SIGKILL); drop does, and so does the
    /// exit of a test process whose cluster is a static ([`crate::engine`]), which then also
    /// deletes the folder.
    pub fn stop(&self) {
        let mut pg_ctl = self.server_command("pg_ctl");
        pg_ctl.arg("-D").arg(&self.data).args(["-m", "immediate", "-w", "-t", "30", "stop"]);
        // No panic here: a drop while a test unwinds would abort and hide the test's own failure.
        let stopped = pg_ctl.output().map_or_else(|e| format!("pg_ctl did not run: {e}"), |o| o.describe());
        if self.pid != 0 && process_running(self.pid) {
            // pg_ctl failed or timed out: leave no server behind.
            eprintln!("pg_ctl stop did not stop PostgreSQL ({stopped}); killing it");
            // SAFETY: kill has no memory preconditions; the pid is the postmaster we started.
            unsafe { libc::kill(self.pid as libc::pid_t, libc::SIGKILL) };
        }
    }
}

/// Whether process `pid` exists and is not a zombie (a stopped server the container's init has not
/// reaped yet is gone).
pub fn process_running(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        // The state follows the command name, which is in parentheses and may hold spaces.
        Ok(stat) => {
            stat.rsplit_once(')').and_then(|(_, rest)| rest.split_whitespace().next()).is_some_and(|s| s != "Z")
        }
        Err(_) => false,
    }
}

/// The folder of PostgreSQL's server binaries: that of `initdb` on `PATH` (through symlinks, so
/// `pg_ctl` and `postgres` are beside it), else the newest `/usr/lib/postgresql/VERSION/bin`.
fn find_binaries() -> Option<PathBuf> {
    let complete = |dir: &Path| ["initdb", "pg_ctl", "postgres"].iter().all(|b| dir.join(b).is_file());
    let on_path = std::env::var_os("PATH").and_then(|path| {
        std::env::split_paths(&path)
            .map(|dir| dir.join("initdb"))
            .filter(|initdb| initdb.is_file())
            .find_map(|initdb| std::fs::canonicalize(initdb).ok()?.parent().map(Path::to_path_buf))
            .filter(|dir| complete(dir))
    });
    on_path.or_else(|| {
        let versions = std::fs::read_dir("/usr/lib/postgresql").ok()?;
        versions
            .filter_map(|entry| {
                let entry = entry.ok()?;
                let version: u32 = entry.file_name().to_str()?.parse().ok()?;
                Some((version, entry.path().join("bin")))
            })
            .filter(|(_, bin)| complete(bin))
            .max_by_key(|(version, _)| *version)
            .map(|(_, bin)| bin)
    })
}

/// psql: the one beside the server binaries, else the one on `PATH` (Debian's wrapper).
fn psql_command(bin: &Path) -> Command {
    let beside = bin.join("psql");
    Command::new(if beside.is_file() { beside } else { PathBuf::from("psql") })
}

/// As root, the `postgres` system user to run the server as (PostgreSQL refuses root); `None`
/// otherwise. Panics with what to do when the user is missing.
fn run_as() -> Option<RunAs> {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        return None;
    }
    let name = std::ffi::CString::new("postgres").expect("no NUL");
    // SAFETY: a zeroed passwd is a valid out-parameter; getpwnam_r (reentrant: tests run on many
    // threads) fills it with pointers into `buffer`, which outlives the read below.
    let mut entry: libc::passwd = unsafe { std::mem::zeroed() };
    let mut buffer = vec![0 as libc::c_char; 16 * 1024];
    let mut found: *mut libc::passwd = std::ptr::null_mut();
    // SAFETY: every pointer is valid for the call; the length is the buffer's.
    let error = unsafe { libc::getpwnam_r(name.as_ptr(), &mut entry, buffer.as_mut_ptr(), buffer.len(), &mut found) };
    assert!(
        error == 0 && !found.is_null(),
        "the tests run as root and PostgreSQL refuses root, but there is no `postgres` user to run it as (getpwnam_r: {error}): install Debian's postgresql (it creates one) or `useradd --system postgres`"
    );
    let (uid, gid) = (entry.pw_uid, entry.pw_gid);
    Some(RunAs { uid, gid })
}

/// Runs `command` to its end; panics when it cannot start.
fn run(command: &mut Command) -> Output {
    command.output().unwrap_or_else(|e| panic!("{command:?} could not run: {e}"))
}

/// A port of 127.0.0.1 free a moment ago (the kernel's pick for port 0).
fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port");
    listener.local_addr().expect("its address").port()
}

/// Whether a failed start's words say its port was taken (then another port may succeed).
fn port_taken(why: &str) -> bool {
    ["Address already in use", "could not bind", "could not create any TCP/IP sockets"]
        .iter()
        .any(|sign| why.contains(sign))
}

/// A finished command's status and output in words, for failure messages.
trait Describe {
    fn describe(&self) -> String;
    fn expect_success(&self, what: &str);
}

impl Describe for Output {
    fn describe(&self) -> String {
        format!(
            "{}; stdout: {}; stderr: {}",
            self.status,
            String::from_utf8_lossy(&self.stdout).trim(),
            String::from_utf8_lossy(&self.stderr).trim()
        )
    }

    fn expect_success(&self, what: &str) {
        assert!(self.status.success(), "{what} failed: {}", self.describe());
    }
}
