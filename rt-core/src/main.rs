//! The `rt-core` command line: run one experiment on the simulator, or analyse its loop.
//!
//! Exit codes: 0 on success, 2 when the description (or the command line) is unusable, 1 when
//! something else fails (for example the CSV file cannot be written).

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use rt_core::runner::{self, RunSummary};
use rt_core::spec::{ExperimentConfig, ExperimentSpec};

#[derive(Parser)]
#[command(
    name = "rt-core",
    version,
    about = "Muscle Lab real-time core: simulator, controllers and loop analysis"
)]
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
}

/// A failure that is the user's to fix (exit code 2).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct UsageError(String);

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("rt-core: {err:#}");
            if err.downcast_ref::<UsageError>().is_some() {
                ExitCode::from(2)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Simulate { file, samples_csv } => {
            let config = load(&file)?;
            let run = runner::simulate(&config);
            if let Some(path) = samples_csv {
                write_csv(&path, &run.samples)
                    .with_context(|| format!("writing samples to {}", path.display()))?;
            }
            print_json(&RunSummary::new(&config, &run.samples, run.status))
        }
        Command::Analyze { file } => {
            let config = load(&file)?;
            print_json(&rt_core::analysis::analyze(&config))
        }
        Command::Presets => {
            let presets: Vec<_> = rt_core::muscle::MuscleId::ALL
                .iter()
                .map(|m| m.preset())
                .collect();
            print_json(&presets)
        }
    }
}

fn load(file: &str) -> anyhow::Result<ExperimentConfig> {
    let text = if file == "-" {
        let mut s = String::new();
        std::io::stdin()
            .read_to_string(&mut s)
            .map_err(|e| UsageError(format!("reading stdin: {e}")))?;
        s
    } else {
        std::fs::read_to_string(file).map_err(|e| UsageError(format!("reading {file}: {e}")))?
    };
    let spec: ExperimentSpec = serde_json::from_str(&text)
        .map_err(|e| UsageError(format!("{file}: {}", rt_core::SpecError::from(e))))?;
    spec.resolve()
        .map_err(|e| UsageError(format!("{file}: {e}")).into())
}

fn write_csv(path: &Path, samples: &[rt_core::experiment::Sample]) -> anyhow::Result<()> {
    let mut writer = csv::Writer::from_path(path)?;
    for sample in samples {
        writer.serialize(sample)?;
    }
    writer.flush()?;
    Ok(())
}

fn print_json(value: &impl serde::Serialize) -> anyhow::Result<()> {
    println!("{}", serde_json::to_string_pretty(value)?);
    Ok(())
}
