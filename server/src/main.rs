//! The `muscle-lab` binary: parse the command line, then serve ([`muscle_lab::run`]) or administer
//! the data folder's accounts (`user add`, `token create`, ...). `muscle-lab rt-core …` runs the
//! real-time core's own command line (that is how the server spawns its simulated rig's core from
//! the same executable).

use std::io::{BufRead, IsTerminal};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use muscle_lab::auth::{Accounts, Role, audit};
use muscle_lab::print_line;

mod migrate_archive;

#[derive(Parser)]
#[command(name = "muscle-lab", version = rt_core::build_info::LONG_VERSION, about = "Muscle Lab console server")]
struct Cli {
    /// Address to listen on. Anything but a loopback address needs TLS (or --insecure-http).
    #[arg(long, default_value = "127.0.0.1:8080")]
    bind: String,
    /// Where the archive and sockets live.
    #[arg(long, default_value = "./data", global = true)]
    data_dir: PathBuf,
    /// Keep the archive in this PostgreSQL database (postgres://USER[:PASSWORD]@HOST:PORT/DATABASE)
    /// instead of the data folder's SQLite file, so that a lab's rig servers share one archive:
    /// runs, queues, users, tokens, sessions and the audit. The data folder still holds this
    /// server's sockets, secret and spill files. The password may come from PGPASSWORD instead.
    #[arg(long, value_name = "URL", global = true)]
    database: Option<String>,
    /// A core running elsewhere, as NAME=tcp://HOST:PORT (repeatable). Without any, the server runs
    /// the built-in simulated RUB-125 rig `sim`.
    #[arg(long = "rig", value_name = "NAME=tcp://HOST:PORT")]
    rigs: Vec<String>,
    /// The name of the built-in simulated rig (when no --rig is given): on an archive several servers
    /// share, each server's simulated rig needs its own name.
    #[arg(long, value_name = "NAME", default_value = "sim")]
    sim_rig: String,
    /// Serve the archive alone: no simulated rig, no cores, no queues. With --database, one such
    /// server shows the runs of every rig in the lab.
    #[arg(long, conflicts_with_all = ["rigs", "rig_files"])]
    no_rigs: bool,
    /// This server's name in the archive (each run records the server that ran it, and each rig the
    /// server that drives it). Default: HOST:DATA_DIR, the same across restarts of one data folder.
    #[arg(long, value_name = "NAME")]
    server_name: Option<String>,
    /// A hardware rig described by a rig file (TOML; repeatable; see HARDWARE.md): the server
    /// supervises a core `rt-core serve --rig-file FILE` for it, named by the file, beside the
    /// simulated rig and the `--rig`s. A malformed or unsafe file is refused here, naming the key.
    #[arg(long = "rig-file", value_name = "FILE")]
    rig_files: Vec<PathBuf>,
    /// Most simulated runs waiting or running at once (more get 429 with Retry-After).
    #[arg(long, default_value_t = muscle_lab::simulate::Limits::default().max_queued_runs)]
    max_queued_runs: u64,
    /// Most samples the waiting and running simulated runs may add up to.
    #[arg(long, default_value_t = muscle_lab::simulate::Limits::default().max_queued_samples)]
    max_queued_samples: u64,
    /// Disk space (MiB) always left free: runs that would eat into it are refused up front (507).
    #[arg(long, default_value_t = muscle_lab::simulate::Limits::default().disk_reserve_bytes >> 20)]
    disk_reserve_mib: u64,
    /// Most live WebSocket clients at once (more get 503).
    #[arg(long, default_value_t = muscle_lab::live::MAX_CLIENTS)]
    max_viewers: usize,
    /// Most live WebSocket clients one user (or one token without a user) may hold (more get 429).
    #[arg(long, default_value_t = muscle_lab::live::MAX_CLIENTS_EACH)]
    max_viewers_per_principal: usize,
    /// Seconds a WebSocket client may stay silent (clients answer the server's pings by
    /// themselves) before the server drops it.
    #[arg(long, default_value_t = muscle_lab::sockets::IDLE_LIMIT.as_secs_f64())]
    socket_idle_s: f64,
    /// A URL people reach this server at (repeatable), e.g. https://rig1.lab.example:8443: its host
    /// is accepted in `Host` and its origin in `Origin`, beside the loopback names.
    #[arg(long = "public-url", value_name = "URL")]
    public_urls: Vec<url::Url>,
    /// PEM certificate chain: serve HTTPS (with --tls-key).
    #[arg(long, requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Serve plain HTTP on a non-loopback address anyway (passwords and tokens then cross the
    /// network in the clear).
    #[arg(long)]
    insecure_http: bool,
    /// Also serve the rigs over the Foxglove WebSocket protocol on this address (Foxglove's usual
    /// port is 8765), for Foxglove, Lichtblick and PlotJuggler: ws://ADDR/?token=API_TOKEN[&rig=NAME].
    /// The same rule as --bind: a non-loopback address needs TLS (or --insecure-http).
    #[arg(long, value_name = "ADDR")]
    foxglove: Option<String>,
    /// Seconds of silence after which a rig's lease lapses.
    #[arg(long, default_value_t = 30.0)]
    lease_timeout_s: f64,
    /// Most HTTP connections one client address may hold at once (more are refused at accept; a
    /// request's headers must also arrive within 10 s, and all connections together stay under
    /// the file-descriptor limit less a reserve).
    #[arg(long, default_value_t = muscle_lab::listen::DEFAULT_PER_ADDRESS)]
    max_connections_per_address: usize,
    /// The `rt-core` executable to run the supervised rigs' cores with (a path, or a name looked up
    /// on PATH), e.g. one built with the comedi backend. Without it the server runs the core built
    /// into itself (`muscle-lab rt-core serve`), so it needs nothing beside it.
    #[arg(long, value_name = "PATH")]
    core_bin: Option<PathBuf>,
    /// Where a realtime run keeps room, from its launch to its end, for all its samples (about
    /// 350 bytes each) and its close, in case the archive's disk fills: another disk makes the
    /// archive's full disk cost nothing. Default: DATA_DIR/spill.
    #[arg(long, value_name = "DIR")]
    spill_dir: Option<PathBuf>,
    /// Days of audit log to keep (1 to 36500): the server itself deletes older rows at start and
    /// every hour, in small batches, and logs each pruning as an `audit_pruned` row. Without it,
    /// every row is kept. The archive never lets a row of the last day be deleted.
    #[arg(long, value_name = "DAYS", value_parser = clap::value_parser!(u32).range(1..=36_500))]
    audit_retention_days: Option<u32>,
    /// Rescue mode for a damaged archive: open it read-only (never migrated, never written), start
    /// no rig, and serve the runs, their pages and downloads; every request that would write is
    /// refused with 503. Sign-in works (sessions are kept in memory); API tokens too.
    #[arg(long)]
    read_only: bool,
    /// How the log on standard error is written: `text` (human lines) or `json` (one JSON object a
    /// line, the event's fields at its top level: `rig`, `run_id`, ...). `RUST_LOG` filters it
    /// (default `info`). Standard output is never the log's.
    #[arg(long, value_enum, default_value_t = muscle_lab::logging::LogFormat::Text, global = true)]
    log_format: muscle_lab::logging::LogFormat,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Users of the console.
    User {
        #[command(subcommand)]
        action: UserAction,
    },
    /// API tokens for scripts.
    Token {
        #[command(subcommand)]
        action: TokenAction,
    },
    /// Backs the archive (`DATA_DIR/archive.sqlite`) up into the new file DEST, consistent while a
    /// server runs and archives (SQLite's `VACUUM INTO` on a read-only connection; no lock taken).
    /// Refuses an existing DEST (exit code 2). Prints `{"backup": DEST, "bytes": N, "runs": R,
    /// "seconds": S}`.
    Backup { dest: PathBuf },
    /// Restores a backup as the data folder's archive; no server may be running on the folder (it
    /// takes the folder's lock). SRC is checked first (integrity, the archive's tables). Prints
    /// `{"restored": SRC, "runs": R}`; the next server start migrates an older backup.
    Restore {
        src: PathBuf,
        /// Replace an archive already in the folder; it is kept as
        /// `archive.sqlite.before-restore-<unix time>`, never deleted.
        #[arg(long)]
        force: bool,
    },
    /// Checks the archive's integrity (SQLite's full `PRAGMA integrity_check`, and every sample
    /// chunk's size) on a read-only connection, beside a running server (no lock taken). Prints
    /// `{"archive": PATH, "ok": BOOL, "problems": [...], "seconds": S}` (at most 100 problems);
    /// exit code 2 when the archive is damaged or missing.
    Check,
    /// Prints a new one-time sign-in link for user NAME (valid 24 h, once), as
    /// `{"sign_in_url": …, "code": …, "user": NAME, "expires_at": …}` on standard output only: for
    /// a user who lost their password. Works beside a running server.
    SignInLink {
        name: String,
        /// Where people reach the server (the link's start).
        #[arg(long, default_value = "http://127.0.0.1:8080")]
        base_url: url::Url,
    },
    /// E-STOP a rig this server supervises by talking straight to its core over the local socket
    /// in the data folder (no HTTP, no archive): for the technician at the rig PC when the web
    /// side is unreachable. Prints `{"rig": …, "acknowledged": true, "latency_ms": …}`.
    Estop {
        /// The rig: `sim`, or a `--rig-file` rig's name.
        #[arg(default_value = "sim")]
        rig: String,
    },
    /// Copies the SQLite archive of the data folder --from into the PostgreSQL database --to
    /// (migrated first), keeping every id; no server may serve --from meanwhile. Idempotent and
    /// resumable: rows the target holds are skipped, so a killed copy continues when run again
    /// (serve the target only once a copy has finished and printed its line). A target holding
    /// another archive's rows under the same ids is refused (exit code 2) before anything is
    /// written. Sign-in sessions are not copied (people sign in again). Every run's samples are
    /// hashed on both sides afterwards. Prints `{"from": …, "to": …, "runs": N, "copied": {TABLE:
    /// ROWS}, "skipped": {…}, "bytes": B, "seconds": S, "verified": true}`.
    /// Takes the simulated runs of batches from the PostgreSQL archive --database and runs them on
    /// this machine, beside the server and any other worker: a large sweep spreads over every
    /// machine that runs one. Each job is taken by one worker (`FOR UPDATE SKIP LOCKED`), kept
    /// alive by a heartbeat, taken again when its worker falls silent, and archived exactly once.
    /// Prints `{"worker": NAME, "database": …, "slots": N}` once ready; SIGTERM or SIGINT stops
    /// it after the jobs it holds, then it prints `{"worker": NAME, "archived": RUNS}`.
    Worker {
        /// This worker's name in the archive (each job records who ran it). Default: HOST:worker-PID.
        #[arg(long, value_name = "NAME")]
        name: Option<String>,
        /// Jobs run at once. Default: two for each of this machine's cores.
        #[arg(long, value_parser = clap::value_parser!(u32).range(1..=1024))]
        slots: Option<u32>,
        /// Seconds a job's worker may be silent (it beats every 2 s) before another takes the job again.
        #[arg(long, default_value_t = muscle_lab::jobs::RETAKE_AFTER.as_secs_f64())]
        retake_after_s: f64,
    },
    MigrateArchive {
        /// The data folder holding archive.sqlite.
        #[arg(long, value_name = "DIR")]
        from: PathBuf,
        /// The PostgreSQL database: postgres://USER[:PASSWORD]@HOST:PORT/DATABASE.
        #[arg(long, value_name = "URL")]
        to: String,
    },
}

#[derive(Subcommand)]
enum UserAction {
    /// Adds a user; the password is prompted for, or read as one line from standard input.
    Add {
        name: String,
        #[arg(long, value_enum)]
        role: Role,
    },
    /// Sets a user's password (prompted for, or one line from standard input) and ends the user's
    /// sessions.
    Passwd { name: String },
    /// Lists the users as JSON lines.
    List,
}

#[derive(Subcommand)]
enum TokenAction {
    /// Creates a token and prints `{"token": "..."}` (the only time the secret is shown).
    Create {
        #[arg(long)]
        name: String,
        #[arg(long, value_enum)]
        role: Role,
        /// Days until it expires; without, it lasts until revoked.
        #[arg(long)]
        expires_days: Option<u32>,
        /// The user it acts as (never above their role); without, it acts as `token:NAME`.
        #[arg(long)]
        user: Option<String>,
    },
    /// Lists the tokens as JSON lines (never their secrets).
    List,
    /// Revokes a token at once.
    Revoke { id: i64 },
}

fn main() -> ExitCode {
    // glibc raises its mmap threshold after large frees, and then keeps large request buffers in
    // each thread's arena; a fixed threshold returns them to the system when freed, so a flood of
    // large requests does not leave the server's memory high.
    // SAFETY: mallopt is safe to call at any time; it only tunes the allocator.
    unsafe { libc::mallopt(libc::M_MMAP_THRESHOLD, 256 * 1024) };
    let args: Vec<_> = std::env::args_os().collect();
    if args.get(1).is_some_and(|a| a == "rt-core") {
        return rt_core::cli::main_with_args(args.into_iter().skip(1));
    }
    let cli = Cli::parse();
    // E-STOP first, before a runtime, a log or the archive: it needs nothing but the core.
    if let Some(Command::Estop { rig }) = &cli.command {
        return match estop(&cli.data_dir, rig) {
            Ok(ack) => {
                print_line(&serde_json::to_string(&ack).unwrap_or_default());
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("muscle-lab: {e:#}");
                ExitCode::FAILURE
            }
        };
    }
    let _log = muscle_lab::logging::init(cli.log_format);
    let database = match muscle_lab::db::Location::parse(cli.database.as_deref()) {
        Ok(database) => database,
        Err(e) => {
            eprintln!("muscle-lab: {e}");
            return ExitCode::from(2);
        }
    };
    let result = tokio::runtime::Runtime::new().context("starting the async runtime").and_then(|runtime| {
        runtime.block_on(async {
            match cli.command {
                Some(Command::User { ref action }) => user(&cli.data_dir, &database, action).await,
                Some(Command::Token { ref action }) => token(&cli.data_dir, &database, action).await,
                Some(Command::Backup { ref dest }) => backup(&cli.data_dir, dest).await,
                Some(Command::Restore { ref src, force }) => restore(&cli.data_dir, src, force).await,
                Some(Command::Check) => check(&cli.data_dir).await,
                Some(Command::SignInLink { ref name, ref base_url }) => {
                    sign_in_link(&cli.data_dir, &database, name, base_url).await
                }
                Some(Command::MigrateArchive { ref from, ref to }) => {
                    let done = migrate_archive::migrate(from, to).await?;
                    print_line(&serde_json::to_string(&done)?);
                    Ok(())
                }
                Some(Command::Worker { ref name, slots, retake_after_s }) => {
                    worker(&database, name.as_deref(), slots, retake_after_s).await
                }
                Some(Command::Estop { .. }) => unreachable!("handled before the runtime starts"),
                None => serve(cli, database).await,
            }
        })
    });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("muscle-lab: {e:#}");
            let unusable = e.downcast_ref::<DataDirInUse>().is_some()
                || e.downcast_ref::<muscle_lab::archive::Unusable>().is_some();
            if unusable { ExitCode::from(2) } else { ExitCode::FAILURE }
        }
    }
}

/// `muscle-lab worker`: takes simulation jobs from the PostgreSQL archive until signalled.
async fn worker(
    database: &muscle_lab::db::Location,
    name: Option<&str>,
    slots: Option<u32>,
    retake_after_s: f64,
) -> anyhow::Result<()> {
    let muscle_lab::db::Location::Postgres(url) = database else {
        anyhow::bail!(
            "muscle-lab worker takes jobs from a PostgreSQL archive: give --database postgres://…; \
             a SQLite archive's batches run in its server"
        );
    };
    if !(retake_after_s.is_finite() && retake_after_s >= 0.1) {
        anyhow::bail!("--retake-after-s must be at least 0.1 s, not {retake_after_s}");
    }
    let slots = slots.map_or_else(muscle_lab::jobs::default_slots, |n| n as usize);
    let name = name.map_or_else(muscle_lab::jobs::default_name, str::to_string);
    let pool = muscle_lab::jobs::connect(url, slots).await?;
    let taker = muscle_lab::jobs::Taker {
        name: name.clone(),
        slots,
        retake_after: std::time::Duration::from_secs_f64(retake_after_s),
    };
    let (stop, stopped) = tokio::sync::watch::channel(false);
    let working = tokio::spawn(muscle_lab::jobs::work(pool, taker, stopped));
    print_line(
        &serde_json::json!({"worker": name, "database": muscle_lab::db::redacted(url), "slots": slots}).to_string(),
    );
    let signal = muscle_lab::stop_signal().await;
    tracing::info!("{signal}: finishing the jobs this worker holds");
    let _ = stop.send(true);
    let archived = working.await.context("the worker's slots")?;
    print_line(&serde_json::json!({"worker": name, "archived": archived}).to_string());
    Ok(())
}

/// Another server serves this data folder (exit code 2).
#[derive(Debug, thiserror::Error)]
#[error("data folder {dir} is in use by pid {pid} (another muscle-lab serves it; stop that one first)")]
struct DataDirInUse {
    dir: String,
    pid: String,
}

/// Takes the data folder's lock (`DATA_DIR/lock`, an exclusive advisory lock the kernel drops when
/// the process ends, however it ends) and writes this process's pid into it for the next one to
/// name. The command-line tools (`user`, `token`, `sign-in-link`, `estop`, `backup`) work beside a
/// running server and take no lock; `restore` takes it.
fn lock_data_dir(dir: &std::path::Path) -> anyhow::Result<std::fs::File> {
    use std::io::{Read, Seek, Write};
    std::fs::create_dir_all(dir).with_context(|| format!("creating the data folder {}", dir.display()))?;
    let path = dir.join("lock");
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .with_context(|| format!("opening {}", path.display()))?;
    match file.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let mut pid = String::new();
            let _ = file.read_to_string(&mut pid);
            let pid = pid.trim();
            let pid = if pid.is_empty() { "unknown".to_string() } else { pid_named(pid) };
            return Err(DataDirInUse { dir: dir.display().to_string(), pid }.into());
        }
        Err(std::fs::TryLockError::Error(e)) => {
            return Err(e).with_context(|| format!("locking {}", path.display()));
        }
    }
    file.set_len(0).and_then(|()| file.rewind()).with_context(|| format!("writing {}", path.display()))?;
    writeln!(file, "{}", std::process::id()).with_context(|| format!("writing {}", path.display()))?;
    Ok(file)
}

/// The pid a lock file names, if it is one (a file anyone could write is quoted with care).
fn pid_named(text: &str) -> String {
    match text.parse::<u32>() {
        Ok(pid) => pid.to_string(),
        Err(_) => "unknown".to_string(),
    }
}

/// `muscle-lab estop RIG`: the core's socket and secret are the data folder's (`sim.sock` or
/// `rig-NAME.sock`, `core.token`), as the server made them.
fn estop(data_dir: &std::path::Path, rig: &str) -> anyhow::Result<rt_core::client::EstopAck> {
    let socket = data_dir.join(if rig == "sim" { "sim.sock".to_string() } else { format!("rig-{rig}.sock") });
    anyhow::ensure!(
        socket.exists(),
        "no core socket {} for rig {rig:?}: is the server running on this data folder, and is {rig:?} one of its \
         supervised rigs? (a remote core: rt-core estop --tcp HOST:PORT --token-file FILE)",
        socket.display()
    );
    let secret = std::fs::read_to_string(data_dir.join("core.token"))
        .with_context(|| format!("reading {}", data_dir.join("core.token").display()))?;
    let endpoint = format!("unix:{}", socket.display());
    rt_core::client::estop(&endpoint, Some(secret.trim()), std::time::Duration::from_secs(2))
        .with_context(|| format!("E-STOP of rig {rig:?} at {endpoint}"))
}

/// `--core-bin`: refused at start unless it runs and says it is an `rt-core` of the same version,
/// so a wrong path is one clear error here rather than a rig that keeps failing to start.
fn check_core_bin(bin: &std::path::Path) -> anyhow::Result<PathBuf> {
    let out = std::process::Command::new(bin)
        .arg("--version")
        .output()
        .with_context(|| format!("--core-bin {}: cannot run it", bin.display()))?;
    let said = String::from_utf8_lossy(&out.stdout);
    let expected = format!("rt-core {}", rt_core::build_info::VERSION);
    anyhow::ensure!(
        out.status.success() && said.starts_with(&expected),
        "--core-bin {}: expected an `{expected} …`, it says {:?}",
        bin.display(),
        said.lines().next().unwrap_or_default()
    );
    Ok(bin.to_path_buf())
}

async fn serve(cli: Cli, database: muscle_lab::db::Location) -> anyhow::Result<()> {
    // Held until the server exits: a second server on this folder would interrupt this one's runs,
    // replace its cores' sockets and run a second queue worker over the same rows.
    let _folder = lock_data_dir(&cli.data_dir)?;
    anyhow::ensure!(
        !(cli.read_only && database != muscle_lab::db::Location::Folder),
        "--read-only rescues a damaged SQLite archive in the data folder; it does not take --database"
    );
    // Before anything opens the archive to write: a damaged one is refused (exit code 2).
    if database == muscle_lab::db::Location::Folder {
        muscle_lab::archive::check_at_start(&cli.data_dir, cli.read_only).await?;
    }
    let mut remote_rigs = Vec::new();
    for rig in &cli.rigs {
        let (name, endpoint) =
            rig.split_once('=').with_context(|| format!("--rig {rig:?}: expected NAME=tcp://HOST:PORT"))?;
        anyhow::ensure!(
            !name.is_empty() && endpoint.starts_with("tcp://"),
            "--rig {rig:?}: expected NAME=tcp://HOST:PORT"
        );
        remote_rigs.push((name.to_string(), endpoint.to_string()));
    }
    let mut rig_files: Vec<(String, String, PathBuf)> = Vec::new();
    for path in &cli.rig_files {
        let text = std::fs::read_to_string(path).with_context(|| format!("--rig-file {}", path.display()))?;
        let rig = rt_core::rigfile::parse(&text).with_context(|| format!("--rig-file {}", path.display()))?;
        let taken = (remote_rigs.is_empty() && rig.name == cli.sim_rig)
            || remote_rigs.iter().any(|(n, _)| *n == rig.name)
            || rig_files.iter().any(|(n, ..)| *n == rig.name);
        anyhow::ensure!(
            !taken,
            "--rig-file {}: rig name {:?} is already taken by another rig",
            path.display(),
            rig.name
        );
        let path = path.canonicalize().with_context(|| format!("--rig-file {}", path.display()))?;
        rig_files.push((rig.name, rig.muscle.name().to_string(), path));
    }
    anyhow::ensure!(
        cli.lease_timeout_s.is_finite() && (0.1..=3600.0).contains(&cli.lease_timeout_s),
        "--lease-timeout-s must be 0.1..=3600"
    );
    anyhow::ensure!(
        cli.socket_idle_s.is_finite() && (1.0..=3600.0).contains(&cli.socket_idle_s),
        "--socket-idle-s must be 1..=3600"
    );
    anyhow::ensure!(cli.max_viewers_per_principal >= 1, "--max-viewers-per-principal must be at least 1");
    let tls = match (&cli.tls_cert, &cli.tls_key) {
        (Some(cert), Some(key)) => Some(muscle_lab::load_tls(cert, key).await?),
        _ => None,
    };
    let limits = muscle_lab::simulate::Limits {
        max_queued_runs: cli.max_queued_runs,
        max_queued_samples: cli.max_queued_samples,
        disk_reserve_bytes: cli.disk_reserve_mib.saturating_mul(1 << 20),
        max_viewers: cli.max_viewers,
        max_viewers_each: cli.max_viewers_per_principal,
        socket_idle: std::time::Duration::from_secs_f64(cli.socket_idle_s),
    };
    let listener = tokio::net::TcpListener::bind(&cli.bind).await.with_context(|| format!("binding {}", cli.bind))?;
    let address: SocketAddr = listener.local_addr()?;
    // Passwords, cookies and tokens must not cross a network in the clear unless asked for.
    anyhow::ensure!(
        address.ip().is_loopback() || tls.is_some() || cli.insecure_http,
        "refusing to serve plain HTTP on {address}, which is not a loopback address: give --tls-cert and \
         --tls-key, or --insecure-http to accept the risk"
    );
    let core_bin = match &cli.core_bin {
        Some(bin) => Some(check_core_bin(bin)?),
        None => None,
    };
    anyhow::ensure!(
        !cli.sim_rig.is_empty()
            && cli.sim_rig.len() <= 64
            && cli.sim_rig.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_'),
        "--sim-rig {:?}: a rig name is 1 to 64 letters, digits, '-' or '_'",
        cli.sim_rig
    );
    let server_name =
        cli.server_name.clone().unwrap_or_else(|| muscle_lab::ownership::ServerIdentity::default_name(&cli.data_dir));
    let sim_rig = (remote_rigs.is_empty() && !cli.no_rigs).then(|| cli.sim_rig.clone());
    let config = muscle_lab::Config {
        data_dir: cli.data_dir,
        database,
        server_name,
        sim_rig,
        remote_rigs,
        rig_files,
        limits,
        public_urls: cli.public_urls,
        tls,
        lease_timeout: std::time::Duration::from_secs_f64(cli.lease_timeout_s),
        core_bin,
        audit_retention_days: cli.audit_retention_days,
        spill_dir: cli.spill_dir,
        connections: muscle_lab::listen::ConnLimits::for_this_process(cli.max_connections_per_address.max(1)),
        read_only: cli.read_only,
    };
    let foxglove = match &cli.foxglove {
        Some(bind) => {
            let listener =
                tokio::net::TcpListener::bind(bind).await.with_context(|| format!("binding --foxglove {bind}"))?;
            let address = listener.local_addr()?;
            anyhow::ensure!(
                address.ip().is_loopback() || config.tls.is_some() || cli.insecure_http,
                "refusing to serve the Foxglove endpoint in the clear on {address}, which is not a loopback \
                 address: give --tls-cert and --tls-key, or --insecure-http to accept the risk"
            );
            Some(listener)
        }
        None => None,
    };
    let mut listening = serde_json::json!({"listening": address.to_string()});
    if let Some(listener) = &foxglove {
        let scheme = if config.tls.is_some() { "wss" } else { "ws" };
        listening["foxglove"] = serde_json::json!(format!("{scheme}://{}", listener.local_addr()?));
    }
    print_line(&listening.to_string());
    muscle_lab::run(config, listener, foxglove).await
}

async fn open(
    data_dir: &std::path::Path,
    database: &muscle_lab::db::Location,
) -> anyhow::Result<(muscle_lab::archive::Archive, Accounts)> {
    let archive = muscle_lab::archive::Archive::open_at(database, data_dir)
        .await
        .with_context(|| format!("opening the archive {}", database.describe(data_dir)))?;
    let accounts = Accounts::new(archive.pool.clone());
    Ok((archive, accounts))
}

/// The audit row of an administration command (who: the operating system's user).
async fn audit_cli(archive: &muscle_lab::archive::Archive, action: &str, request: serde_json::Value, status: u16) {
    let entry = audit::Entry {
        actor: std::env::var("USER").ok().map(|u| format!("os:{u}")),
        via: "command line".into(),
        action: action.into(),
        request: Some(request.to_string()),
        status,
        ..audit::Entry::default()
    };
    if let Err(e) = audit::record(&archive.pool, &entry).await {
        eprintln!("muscle-lab: writing the audit log failed: {e}");
    }
}

/// `result`, with its audit row: 201 when it worked, 422 when the account rules refused it.
async fn audited<T>(
    archive: &muscle_lab::archive::Archive,
    action: &str,
    request: serde_json::Value,
    result: Result<T, muscle_lab::auth::AccountError>,
) -> anyhow::Result<T> {
    audit_cli(archive, action, request, if result.is_ok() { 201 } else { 422 }).await;
    Ok(result?)
}

fn read_password() -> anyhow::Result<String> {
    let stdin = std::io::stdin();
    if stdin.is_terminal() {
        // Prompted without echo; piped standard input is read as one line.
        return rpassword::prompt_password("Password (at least 8 characters): ").context("reading the password");
    }
    let mut line = String::new();
    stdin.lock().read_line(&mut line).context("reading the password from standard input")?;
    Ok(line.trim_end_matches(['\n', '\r']).to_string())
}

async fn user(
    data_dir: &std::path::Path,
    database: &muscle_lab::db::Location,
    action: &UserAction,
) -> anyhow::Result<()> {
    let (archive, accounts) = open(data_dir, database).await?;
    match action {
        UserAction::Add { name, role } => {
            let password = read_password()?;
            let request = serde_json::json!({"name": name, "role": role});
            let user =
                audited(&archive, "user_add", request, accounts.add_user(name, *role, Some(&password)).await).await?;
            print_line(&serde_json::to_string(&user)?);
            Ok(())
        }
        UserAction::Passwd { name } => {
            let password = read_password()?;
            let set = accounts.set_password_of(name, &password).await;
            let user = audited(&archive, "user_passwd", serde_json::json!({"name": name}), set).await?;
            print_line(&serde_json::to_string(&user)?);
            Ok(())
        }
        UserAction::List => {
            for user in accounts.users().await? {
                print_line(&serde_json::to_string(&user)?);
            }
            Ok(())
        }
    }
}

async fn token(
    data_dir: &std::path::Path,
    database: &muscle_lab::db::Location,
    action: &TokenAction,
) -> anyhow::Result<()> {
    let (archive, accounts) = open(data_dir, database).await?;
    match action {
        TokenAction::Create { name, role, expires_days, user } => {
            let request = serde_json::json!({"name": name, "role": role, "expires_days": expires_days, "user": user});
            let created = accounts.create_token(name, *role, user.as_deref(), None, *expires_days).await;
            let (_, token) = audited(&archive, "token_create", request, created).await?;
            print_line(&serde_json::json!({ "token": token }).to_string());
            Ok(())
        }
        TokenAction::List => {
            for token in accounts.tokens().await? {
                print_line(&serde_json::to_string(&token)?);
            }
            Ok(())
        }
        TokenAction::Revoke { id } => {
            let revoked = accounts.revoke_token(*id).await?;
            audit_cli(
                &archive,
                "token_revoke",
                serde_json::json!({"id": id}),
                if revoked.is_some() { 200 } else { 404 },
            )
            .await;
            let revoked = revoked.with_context(|| format!("no token {id}"))?;
            print_line(&serde_json::to_string(&revoked)?);
            Ok(())
        }
    }
}

/// `muscle-lab sign-in-link NAME`: the first start's kind of link, for any enabled user; the code
/// goes to standard output only (never a log).
async fn sign_in_link(
    data_dir: &std::path::Path,
    database: &muscle_lab::db::Location,
    name: &str,
    base_url: &url::Url,
) -> anyhow::Result<()> {
    let (archive, accounts) = open(data_dir, database).await?;
    let ttl = time::Duration::hours(24);
    let code = accounts.sign_in_code_for(name, ttl).await;
    let code = audited(&archive, "sign_in_link", serde_json::json!({"name": name}), code).await?;
    let url = format!("{}/sign-in?code={code}", base_url.as_str().trim_end_matches('/'));
    let expires_at = muscle_lab::auth::timestamp(time::OffsetDateTime::now_utc() + ttl);
    print_line(
        &serde_json::json!({"sign_in_url": url, "code": code, "user": name, "expires_at": expires_at}).to_string(),
    );
    Ok(())
}

/// `muscle-lab backup DEST`: beside a running server, without its lock.
async fn backup(data_dir: &std::path::Path, dest: &std::path::Path) -> anyhow::Result<()> {
    let start = std::time::Instant::now();
    let done = muscle_lab::archive::backup(data_dir, dest)
        .await
        .with_context(|| format!("backing {} up to {}", data_dir.display(), dest.display()))?;
    let line = serde_json::json!({"backup": dest, "bytes": done.bytes, "runs": done.runs,
        "seconds": start.elapsed().as_secs_f64()});
    print_line(&line.to_string());
    Ok(())
}

/// `muscle-lab restore SRC [--force]`: only into a folder no server serves (its lock).
async fn restore(data_dir: &std::path::Path, src: &std::path::Path, force: bool) -> anyhow::Result<()> {
    let unix_time = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let done = muscle_lab::archive::restore(data_dir, src, force, unix_time, || lock_data_dir(data_dir))
        .await
        .with_context(|| format!("restoring {} into {}", src.display(), data_dir.display()))?;
    let mut line = serde_json::json!({"restored": src, "runs": done.runs});
    if let Some(previous) = &done.previous {
        line["previous"] = serde_json::json!(previous);
    }
    print_line(&line.to_string());
    Ok(())
}

/// `muscle-lab check`: beside a running server, without its lock; exit code 2 unless sound.
async fn check(data_dir: &std::path::Path) -> anyhow::Result<()> {
    let report = muscle_lab::archive::check(data_dir).await?;
    print_line(&serde_json::to_string(&report)?);
    if report.ok {
        return Ok(());
    }
    let first = report.problems.first().map_or("", String::as_str);
    Err(muscle_lab::archive::Unusable(format!(
        "{} failed its check ({} problem(s); the first: {first}); to recover, restore a backup \
         (muscle-lab --data-dir DIR restore BACKUP --force) or rescue what can be read (muscle-lab --data-dir DIR \
         --read-only); README's \"Integrity\" says more",
        report.archive.display(),
        report.problems.len()
    ))
    .into())
}
