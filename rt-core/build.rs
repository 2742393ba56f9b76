//! Records the git commit the crate is built from (for `--version` and every archived run), and
//! links libcomedi (Debian's `libcomedi-dev`) when the `comedi` feature is on.
//!
//! The commit is `MUSCLE_LAB_GIT_COMMIT` when set (a container build without `.git` passes it as a
//! build argument), else `git rev-parse HEAD` of the checkout, else `unknown`.

use std::path::Path;
use std::process::Command;

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=MUSCLE_LAB_GIT_COMMIT");
    if std::env::var_os("CARGO_FEATURE_COMEDI").is_some() {
        println!("cargo:rustc-link-lib=comedi");
    }
    let commit = std::env::var("MUSCLE_LAB_GIT_COMMIT")
        .ok()
        .filter(|c| !c.trim().is_empty())
        .or_else(git_commit)
        .unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=MUSCLE_LAB_GIT_COMMIT={}", commit.trim());
}

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// HEAD's commit, and the files whose change moves it (only those that exist: a missing one would
/// make cargo rerun this script, and rebuild everything after it, on every build).
fn git_commit() -> Option<String> {
    let git_dir = git(&["rev-parse", "--absolute-git-dir"])?;
    let git_dir = Path::new(&git_dir);
    let mut watched = vec![git_dir.join("HEAD"), git_dir.join("packed-refs")];
    if let Some(reference) = git(&["symbolic-ref", "-q", "HEAD"]) {
        watched.push(git_dir.join(reference));
    }
    for file in watched.iter().filter(|f| f.exists()) {
        println!("cargo:rerun-if-changed={}", file.display());
    }
    git(&["rev-parse", "HEAD"]).filter(|c| c.len() >= 7)
}
