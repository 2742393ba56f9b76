//! Build script: installs the browser libraries pinned by `web/package-lock.json` (`npm ci`) when
//! they are missing or older than the lockfile, and copies the files the pages load into
//! `OUT_DIR/vendor`, where `assets` embeds them beside `web/static`. So `cargo run` is all a fresh
//! machine needs, and the binary serves the exact versions of the lockfile. Also rebuilds when a
//! migration or a file of `web/static` is added, so `sqlx::migrate!` and `rust-embed` embed it.

use std::path::{Path, PathBuf};
use std::process::Command;

/// Files of npm packages the pages load: (path under `web/node_modules`, name in `OUT_DIR`).
const VENDORED: &[(&str, &str)] =
    &[("uplot/dist/uPlot.iife.min.js", "uplot.iife.min.js"), ("uplot/dist/uPlot.min.css", "uplot.min.css")];

fn main() {
    println!("cargo:rerun-if-changed=../migrations");
    let web = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets it")).join("../web");
    let lockfile = web.join("package-lock.json");
    let installed = web.join("node_modules/.package-lock.json");
    println!("cargo:rerun-if-changed={}", lockfile.display());
    println!("cargo:rerun-if-changed={}", installed.display());
    if !installed.exists() || modified(&installed) < modified(&lockfile) || missing_any(&web) {
        npm_ci(&web);
    }
    println!("cargo:rerun-if-changed=../web/static");
    let out = PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets it")).join("vendor");
    if let Err(e) = std::fs::create_dir_all(&out) {
        panic!("cannot create {}: {e}", out.display());
    }
    for (from, to) in VENDORED {
        let from = web.join("node_modules").join(from);
        println!("cargo:rerun-if-changed={}", from.display());
        if let Err(e) = std::fs::copy(&from, out.join(to)) {
            panic!("cannot copy {}: {e} (run `npm ci` in web/)", from.display());
        }
    }
}

fn modified(path: &Path) -> std::time::SystemTime {
    std::fs::metadata(path).and_then(|m| m.modified()).unwrap_or(std::time::SystemTime::UNIX_EPOCH)
}

fn missing_any(web: &Path) -> bool {
    VENDORED.iter().any(|(from, _)| !web.join("node_modules").join(from).exists())
}

fn npm_ci(web: &Path) {
    let status = Command::new("npm")
        .args(["ci", "--no-audit", "--no-fund", "--ignore-scripts", "--loglevel=error"])
        .current_dir(web)
        .status();
    match status {
        Ok(s) if s.success() => {}
        Ok(s) => panic!("`npm ci` in {} failed ({s}); the console's pages need web/node_modules", web.display()),
        Err(e) => panic!("cannot run npm ({e}): install Node.js and npm (Debian: apt-get install npm)"),
    }
}
