//! The `rt-core` command line: simulate, analyze, presets, serve, bench-loop. It lives in the library
//! so that `muscle-lab` can spawn its core as `muscle-lab rt-core serve …` from its own executable,
//! the same command as `rt-core serve …`, with nothing else to build.
//!
//! Exit codes: 0 on success, 2 when the description (or the command line) is unusable, 1 when
//! something else fails (for example the CSV file cannot be written).

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use crate::runner::{self, RunSummary};
use crate::spec::{DEFAULT_RATE_HZ, ExperimentConfig, ExperimentSpec, MAX_RATE_HZ, MIN_RATE_HZ};
use anyhow::Context;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "rt-core", version = crate::build_info::LONG_VERSION, about = "Muscle Lab real-time core: simulator, controllers and loop analysis")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run one experiment (JSON description from FILE, or `-` for stdin) and print its result as JSON.
    Simulate {
        /// The experiment description, or `-` to read it from stdin.
        file: String,
        /// Also write every sample to this CSV file (SI units, one row per tick).
        #[arg(long, value_name = "PATH")]
        samples_csv: Option<PathBuf>,
    },
    /// Print the loop analysis (poles, stability, margins) of an experiment description as JSON.
    Analyze {
        /// The experiment description, or `-` to read it from stdin.
        file: String,
    },
    /// Print the muscle presets (every figure of the report's tables, and the assumptions) as JSON.
    Presets,
    /// Drive a rig in real time and serve one controlling client (plus observers) over the wire
    /// protocol (PROTOCOL.md). Prints one JSON line with the listening addresses once ready.
    Serve {
        /// Unix socket to listen on.
        #[arg(long, value_name = "PATH")]
        socket: Option<PathBuf>,
        /// TCP address to listen on (e.g. 127.0.0.1:7400; port 0 picks a free one).
        #[arg(long, value_name = "ADDR")]
        tcp: Option<String>,
        /// The rig's name.
        #[arg(long, default_value = "sim")]
        name: String,
        /// The simulated rig's muscle preset.
        #[arg(long, default_value = "rub-125")]
        muscle: String,
        /// Loop rate, Hz (100 to 10,000).
        #[arg(long, default_value_t = DEFAULT_RATE_HZ)]
        rate: f64,
        /// Heartbeat timeout during experiments, milliseconds.
        #[arg(long, default_value_t = 250.0)]
        watchdog_ms: f64,
        /// Do not ask for SCHED_FIFO and mlockall.
        #[arg(long)]
        no_realtime: bool,
        /// Exit, leaving the rig safe, once the process with this id is no longer the parent.
        #[arg(long, value_name = "PID")]
        parent_pid: Option<u32>,
        /// Drive the hardware rig this TOML file describes (name, muscle, rate, watchdog, envelope, safe
        /// outputs, channel map and calibration, `[daq]` board) instead of the simulator; the file's
        /// name, muscle, rate and watchdog replace --name, --muscle, --rate and --watchdog-ms.
        #[arg(long, value_name = "FILE")]
        rig_file: Option<PathBuf>,
        /// A file holding the shared secret every client must prove (a Noise handshake with it as
        /// the pre-shared key; it never crosses the wire), after which the link is encrypted. Needed
        /// for a --tcp address that is not loopback. The muscle-lab server keeps its own in
        /// `DATA_DIR/core.token`.
        #[arg(long, value_name = "PATH")]
        token_file: Option<PathBuf>,
        /// The one client key that may control the rig (64 hex digits; the muscle-lab server's is in
        /// `DATA_DIR/core-link.pub`): any other client that proves the secret only observes (and may
        /// E-STOP). Without it the first client to say hello controls.
        #[arg(long, value_name = "HEX", requires = "token_file", conflicts_with = "controller_key_file")]
        controller_key: Option<String>,
        /// As --controller-key, read from a file (e.g. a copy of the server's `core-link.pub`).
        #[arg(long, value_name = "PATH", requires = "token_file")]
        controller_key_file: Option<PathBuf>,
        /// Keep the trip latch in this file across restarts: a trip stays until `clear_trip`, and
        /// a start after a core that did not end cleanly (a crash, a kill, its server gone) is
        /// tripped `core_restarted`. The muscle-lab server gives its cores `DATA_DIR/NAME.latch`.
        #[arg(long, value_name = "PATH")]
        latch_file: Option<PathBuf>,
    },
    /// E-STOP a core directly, with no server in between (the rig PC's own way to stop when the
    /// web side is unreachable): the core trips on its next tick and stays latched until a clear.
    /// Prints `{"rig": …, "acknowledged": true, "latency_ms": …}`; exit code 1 if not acknowledged.
    Estop {
        /// The core's Unix socket (the server's is `DATA_DIR/sim.sock`, `DATA_DIR/rig-NAME.sock`).
        #[arg(long, value_name = "PATH", required_unless_present = "tcp")]
        socket: Option<PathBuf>,
        /// Or its TCP address, HOST:PORT.
        #[arg(long, value_name = "ADDR", conflicts_with = "socket")]
        tcp: Option<String>,
        /// The core's shared secret (the server's is `DATA_DIR/core.token`).
        #[arg(long, value_name = "PATH")]
        token_file: Option<PathBuf>,
        /// How long to wait for the acknowledgement, milliseconds.
        #[arg(long, default_value_t = 2000)]
        timeout_ms: u64,
    },
    /// Run the zero procedure on a hardware rig's core (the link at rest, the muscles at the rest
    /// pressure) as its controlling client, and print what was measured as JSON.
    Zero {
        /// The core: `unix:PATH` (or a path) or `tcp://HOST:PORT`.
        endpoint: String,
        /// The muscles' pressure at rest, psi (default: the rig's safe outputs, which it holds).
        #[arg(long, value_name = "PSI")]
        rest_pressure_psi: Option<f64>,
    },
    /// Measure the real loop's wake-up jitter against a bare clock_nanosleep loop at the same rate;
    /// with --rig-file, the loop's lateness on that rig file's hardware rig against the simulated rig,
    /// in one run, at the file's rate.
    BenchLoop {
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        #[arg(long, default_value_t = DEFAULT_RATE_HZ)]
        rate: f64,
        /// Do not ask for SCHED_FIFO and mlockall.
        #[arg(long)]
        no_realtime: bool,
        /// Compare the hardware rig this file describes (e.g. the virtual board) with the simulated rig.
        #[arg(long, value_name = "FILE")]
        rig_file: Option<PathBuf>,
    },
}

/// A failure that is the user's to fix (exit code 2).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct UsageError(String);

/// Runs the command line on `args` (the first item is the program name, as in `std::env::args`).
pub fn main_with_args<I, T>(args: I) -> ExitCode
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    let cli = match Cli::try_parse_from(args) {
        Ok(cli) => cli,
        Err(e) => {
            let _ = e.print();
            return ExitCode::from(if e.use_stderr() { 2 } else { 0 });
        }
    };
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("rt-core: {err:#}");
            if err.downcast_ref::<UsageError>().is_some() { ExitCode::from(2) } else { ExitCode::FAILURE }
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Simulate { file, samples_csv } => {
            let config = load(&file)?;
            let run = runner::simulate(&config);
            if let Some(path) = samples_csv {
                write_csv(&path, &run.samples).with_context(|| format!("writing samples to {}", path.display()))?;
            }
            print_json(&RunSummary::new(&config, &run.samples, run.status))
        }
        Command::Analyze { file } => {
            let config = load(&file)?;
            print_json(&crate::analysis::analyze(&config))
        }
        Command::Serve {
            socket,
            tcp,
            name,
            muscle,
            rate,
            watchdog_ms,
            no_realtime,
            parent_pid,
            rig_file,
            token_file,
            controller_key,
            controller_key_file,
            latch_file,
        } => {
            let rig = match &rig_file {
                Some(path) => Some(load_rig_file(path)?),
                None => None,
            };
            let token = match token_file {
                Some(path) => Some(read_secret(&path)?),
                None => None,
            };
            let controller_key = match (controller_key, controller_key_file) {
                (Some(hex), _) => Some(
                    crate::link::public_key_from_hex(&hex).map_err(|e| UsageError(format!("--controller-key: {e}")))?,
                ),
                (None, Some(path)) => {
                    let text = std::fs::read_to_string(&path)
                        .map_err(|e| UsageError(format!("--controller-key-file {}: {e}", path.display())))?;
                    Some(
                        crate::link::public_key_from_hex(&text)
                            .map_err(|e| UsageError(format!("--controller-key-file {}: {e}", path.display())))?,
                    )
                }
                (None, None) => None,
            };
            let muscle = crate::muscle::MuscleId::from_name(&muscle)
                .ok_or_else(|| UsageError(format!("unknown muscle {muscle:?} (rub-125, am-02, am-04)")))?;
            if !(watchdog_ms.is_finite() && (10.0..=60_000.0).contains(&watchdog_ms)) {
                return Err(UsageError("--watchdog-ms must be between 10 and 60000".into()).into());
            }
            let options = crate::serve::ServeOptions {
                name,
                muscle,
                rate_hz: rate,
                watchdog_s: watchdog_ms / 1000.0,
                unix_socket: socket,
                tcp,
                realtime: !no_realtime,
                parent_pid,
                token,
                controller_key,
                latch_file,
            };
            let print_listening = |listening: &crate::serve::Listening| {
                let line = serde_json::json!({
                    "listening": {
                        "socket": listening.unix_socket.as_ref().map(|p| p.display().to_string()),
                        "tcp": listening.tcp.map(|a| a.to_string()),
                    }
                });
                // The parent reads this line; if it is already gone, --parent-pid ends this core.
                let _ = writeln!(std::io::stdout().lock(), "{line}");
            };
            let served = match (&rig, &rig_file) {
                (Some(config), Some(path)) => {
                    let base = path.parent().unwrap_or(Path::new("."));
                    crate::serve::serve_rig_file(options, config, base, print_listening)
                }
                _ => crate::serve::serve(options, print_listening),
            };
            served.map_err(|e| match e {
                crate::serve::ServeError::Listen { .. } | crate::serve::ServeError::Panicked => anyhow::Error::new(e),
                other => UsageError(other.to_string()).into(),
            })
        }
        Command::BenchLoop { seconds, rate, no_realtime, rig_file } => {
            let valid = (0.1..=3600.0).contains(&seconds) && (MIN_RATE_HZ..=MAX_RATE_HZ).contains(&rate);
            if !valid {
                return Err(UsageError("--seconds must be 0.1..=3600 and --rate 100..=10000".into()).into());
            }
            if let Some(path) = rig_file {
                let config = load_rig_file(&path)?;
                let base = path.parent().unwrap_or(Path::new("."));
                let report = crate::serve::bench_rig(&config, base, seconds, !no_realtime)
                    .map_err(|e| UsageError(e.to_string()))?;
                return print_json(&report);
            }
            print_json(&crate::serve::bench_loop(seconds, rate, !no_realtime))
        }
        Command::Estop { socket, tcp, token_file, timeout_ms } => {
            let endpoint = match (socket, tcp) {
                (Some(path), _) => format!("unix:{}", path.display()),
                (None, Some(addr)) => format!("tcp://{addr}"),
                (None, None) => return Err(UsageError("give --socket PATH or --tcp ADDR".into()).into()),
            };
            let token = match token_file {
                Some(path) => Some(read_secret(&path)?),
                None => None,
            };
            let ack = crate::client::estop(&endpoint, token.as_deref(), std::time::Duration::from_millis(timeout_ms))
                .with_context(|| format!("E-STOP of the core at {endpoint}"))?;
            print_json(&ack)
        }
        Command::Zero { endpoint, rest_pressure_psi } => {
            let zero = zero(&endpoint, rest_pressure_psi)?;
            print_json(&zero)
        }
        Command::Presets => {
            let presets: Vec<_> = crate::muscle::MuscleId::ALL.iter().map(|m| m.preset()).collect();
            print_json(&presets)
        }
    }
}

fn load(file: &str) -> anyhow::Result<ExperimentConfig> {
    let text = if file == "-" {
        let mut s = String::new();
        std::io::stdin().read_to_string(&mut s).map_err(|e| UsageError(format!("reading stdin: {e}")))?;
        s
    } else {
        std::fs::read_to_string(file).map_err(|e| UsageError(format!("reading {file}: {e}")))?
    };
    let spec: ExperimentSpec =
        serde_json::from_str(&text).map_err(|e| UsageError(format!("{file}: {}", crate::SpecError::from(e))))?;
    spec.resolve().map_err(|e| UsageError(format!("{file}: {e}")).into())
}

/// Connects as the controlling client, sends `zero` and waits for its answer.
fn zero(endpoint: &str, rest_pressure_psi: Option<f64>) -> anyhow::Result<crate::rig::ZeroResult> {
    use crate::protocol::{ClientMessage, CoreMessage, Role};
    let mut client = crate::client::Client::connect(endpoint, "rt-core zero")?;
    if client.role != Role::Control {
        anyhow::bail!("another client controls the core at {endpoint} (a server?): zero needs control");
    }
    client.send_request(1, &ClientMessage::Zero { rest_pressure_psi })?;
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(3);
    while std::time::Instant::now() < deadline {
        match client.recv_timeout(std::time::Duration::from_millis(50)) {
            Some(CoreMessage::Ack { id: Some(1), zero: Some(zero), .. }) => return Ok(zero),
            Some(CoreMessage::Error { id: Some(1), message, .. }) => anyhow::bail!("the core refused: {message}"),
            _ => {}
        }
    }
    anyhow::bail!("the core did not answer the zero request within 3 s")
}

/// A core's shared secret from `--token-file` (at least 16 characters).
fn read_secret(path: &Path) -> anyhow::Result<String> {
    let secret =
        std::fs::read_to_string(path).map_err(|e| UsageError(format!("--token-file {}: {e}", path.display())))?;
    let secret = secret.trim().to_string();
    if secret.len() < 16 {
        return Err(UsageError(format!(
            "--token-file {}: the secret must have at least 16 characters",
            path.display()
        ))
        .into());
    }
    Ok(secret)
}

/// Reads and validates a rig file; a refusal is a usage error whose message names the key.
fn load_rig_file(path: &Path) -> anyhow::Result<crate::rigfile::RigConfig> {
    let text = std::fs::read_to_string(path).map_err(|e| UsageError(format!("reading {}: {e}", path.display())))?;
    crate::rigfile::parse(&text).map_err(|e| UsageError(format!("{}: {e}", path.display())).into())
}

fn write_csv(path: &Path, samples: &[crate::experiment::Sample]) -> anyhow::Result<()> {
    let mut writer = csv::Writer::from_path(path)?;
    for sample in samples {
        writer.serialize(sample)?;
    }
    writer.flush()?;
    Ok(())
}

/// Prints a result; a closed stdout (the reader went away) is an error, not a panic.
fn print_json(value: &impl serde::Serialize) -> anyhow::Result<()> {
    let mut out = std::io::stdout().lock();
    writeln!(out, "{}", serde_json::to_string_pretty(value)?).context("cannot write to stdout")?;
    Ok(())
}
