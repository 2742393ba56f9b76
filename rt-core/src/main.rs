//! The `rt-core` binary: a thin shell over [`rt_core::cli`].

fn main() -> std::process::ExitCode {
    rt_core::cli::main_with_args(std::env::args_os())
}
