//! The `muscle-lab` binary: parse the command line, then [`muscle_lab::run`]. `muscle-lab rt-core …`
//! runs the real-time core's own command line (that is how the server spawns its simulated rig's
//! core from the same executable).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;

#[derive(Parser)]
#[command(name = "muscle-lab", version, about = "Muscle Lab console server")]
struct Cli {
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1:8080")]
    bind: String,
    /// Where the archive and sockets live.
    #[arg(long, default_value = "./data")]
    data_dir: PathBuf,
    /// A core running elsewhere, as NAME=tcp://HOST:PORT (repeatable). Without any, the server runs
    /// the built-in simulated RUB-125 rig `sim`.
    #[arg(long = "rig", value_name = "NAME=tcp://HOST:PORT")]
    rigs: Vec<String>,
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
}

fn main() -> ExitCode {
    let args: Vec<_> = std::env::args_os().collect();
    if args.get(1).is_some_and(|a| a == "rt-core") {
        return rt_core::cli::main_with_args(args.into_iter().skip(1));
    }
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    match serve(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("muscle-lab: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn serve(cli: Cli) -> anyhow::Result<()> {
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
        let taken = (remote_rigs.is_empty() && rig.name == "sim")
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
    let limits = muscle_lab::simulate::Limits {
        max_queued_runs: cli.max_queued_runs,
        max_queued_samples: cli.max_queued_samples,
        disk_reserve_bytes: cli.disk_reserve_mib.saturating_mul(1 << 20),
        max_viewers: cli.max_viewers,
    };
    let config = muscle_lab::Config { data_dir: cli.data_dir, remote_rigs, rig_files, limits };
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        let listener =
            tokio::net::TcpListener::bind(&cli.bind).await.with_context(|| format!("binding {}", cli.bind))?;
        println!("{}", serde_json::json!({"listening": listener.local_addr()?.to_string()}));
        muscle_lab::run(config, listener).await
    })
}
