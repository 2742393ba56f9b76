//! Which engine the servers the harness starts keep their archive in. By default each data folder
//! has its SQLite file; with `MUSCLE_LAB_TEST_ENGINE=postgres` (CI runs the contract tests a
//! second time so) each data folder gets its own database in one PostgreSQL cluster that the test
//! process starts on first use ([`crate::postgres::Postgres`]) and stops when it exits, so that
//! the same tests judge both engines.

use std::collections::HashMap;
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use crate::postgres::Postgres;

/// Whether this test process runs its servers on PostgreSQL (`MUSCLE_LAB_TEST_ENGINE=postgres`).
pub fn on_postgres() -> bool {
    std::env::var("MUSCLE_LAB_TEST_ENGINE").is_ok_and(|v| v == "postgres")
}

/// The cluster this process's servers share, started on first use; its stop is registered with
/// `atexit`, since statics are never dropped.
fn cluster() -> &'static Postgres {
    static CLUSTER: OnceLock<Postgres> = OnceLock::new();
    CLUSTER.get_or_init(|| {
        let cluster =
            Postgres::start().expect("MUSCLE_LAB_TEST_ENGINE=postgres, but there is no PostgreSQL to run the tests on");
        extern "C" fn stop_at_exit() {
            if let Some(cluster) = CLUSTER.get() {
                cluster.stop();
                let _ = std::fs::remove_dir_all(cluster.dir());
            }
        }
        // SAFETY: registers a plain function with no arguments; it runs once, at exit.
        unsafe { libc::atexit(stop_at_exit) };
        cluster
    })
}

/// The PostgreSQL database each data folder's archive is kept in, when not the folder's SQLite.
fn databases() -> std::sync::MutexGuard<'static, HashMap<PathBuf, String>> {
    static DATABASES: OnceLock<Mutex<HashMap<PathBuf, String>>> = OnceLock::new();
    DATABASES.get_or_init(Default::default).lock().unwrap_or_else(|e| e.into_inner())
}

fn key(data_dir: &Path) -> PathBuf {
    data_dir.canonicalize().unwrap_or_else(|_| data_dir.to_path_buf())
}

/// From now on, the servers and commands the harness runs on `data_dir` keep its archive in the
/// PostgreSQL database `url` (a test of PostgreSQL itself, with its own cluster).
pub fn keep_archive_in(data_dir: &Path, url: &str) {
    databases().insert(key(data_dir), url.to_string());
}

/// The arguments that put `data_dir`'s archive where this test process keeps archives: none for
/// SQLite, `--database URL` for PostgreSQL (a database of its own in the shared cluster, made on
/// first use, or the one [`keep_archive_in`] named).
pub fn archive_args(data_dir: &Path) -> Vec<OsString> {
    let mut databases = databases();
    let next = databases.len();
    let url = match databases.get(&key(data_dir)) {
        Some(url) => url.clone(),
        None if on_postgres() => {
            let url = cluster().create_database(&format!("archive_{next}"));
            databases.insert(key(data_dir), url.clone());
            url
        }
        None => return Vec::new(),
    };
    vec!["--database".into(), url.into()]
}
