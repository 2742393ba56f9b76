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

/// The database of `data_dir` in the shared cluster, created on first use.
fn database_of(data_dir: &Path) -> String {
    static DATABASES: OnceLock<Mutex<HashMap<PathBuf, String>>> = OnceLock::new();
    let mut databases = DATABASES.get_or_init(Default::default).lock().unwrap_or_else(|e| e.into_inner());
    let key = data_dir.canonicalize().unwrap_or_else(|_| data_dir.to_path_buf());
    let next = databases.len();
    databases.entry(key).or_insert_with(|| cluster().create_database(&format!("archive_{next}"))).clone()
}

/// The arguments that put `data_dir`'s archive where this test process keeps archives: none for
/// SQLite, `--database URL` for PostgreSQL.
pub fn archive_args(data_dir: &Path) -> Vec<OsString> {
    if on_postgres() { vec!["--database".into(), database_of(data_dir).into()] } else { Vec::new() }
}
