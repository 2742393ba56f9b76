//! The PostgreSQL harness (`system_tests::postgres`) the archive's PostgreSQL tests stand on: a real
//! cluster whose databases are apart, reachable by its URL over TCP, and gone after drop (a
//! panicking test's included). Skipped without PostgreSQL, except under CI.

use std::time::Duration;
use system_tests::postgres::{Postgres, process_running};

/// Whether something accepts TCP connections on 127.0.0.1:`port`.
fn listening(port: u16) -> bool {
    let addr = std::net::SocketAddr::from(([127, 0, 0, 1], port));
    std::net::TcpStream::connect_timeout(&addr, Duration::from_secs(2)).is_ok()
}

#[test]
fn two_databases_of_one_cluster_keep_their_tables_apart() {
    let Some(pg) = Postgres::start() else { return };
    let first = pg.create_database("archive_one");
    let second = pg.create_database("archive_two");
    assert_eq!(first, format!("postgres://postgres@127.0.0.1:{}/archive_one", pg.port()));
    assert_eq!(second, pg.url("archive_two"));
    let names = pg.psql("postgres", "SELECT datname FROM pg_database WHERE datname LIKE 'archive_%' ORDER BY datname");
    assert_eq!(names, "archive_one\narchive_two");

    pg.psql("archive_one", "CREATE TABLE runs (id bigint PRIMARY KEY, label text NOT NULL)");
    pg.psql("archive_one", "INSERT INTO runs VALUES (1, 'step 10°'), (2, 'sine')");
    assert_eq!(pg.psql("archive_one", "SELECT id, label FROM runs ORDER BY id"), "1|step 10°\n2|sine");

    let elsewhere = pg.try_psql("archive_two", "SELECT count(*) FROM runs");
    let error = elsewhere.expect_err("the second database has no table `runs`");
    assert!(error.contains("relation \"runs\" does not exist"), "{error}");
    // And the second is usable on its own: the same name holds its own rows.
    pg.psql("archive_two", "CREATE TABLE runs (id bigint PRIMARY KEY)");
    assert_eq!(pg.psql("archive_two", "SELECT count(*) FROM runs"), "0");
    assert_eq!(pg.psql("archive_one", "SELECT count(*) FROM runs"), "2");
}

#[test]
fn its_url_connects_psql_over_tcp_as_postgres() {
    let Some(pg) = Postgres::start() else { return };
    let url = pg.create_database("by_url");
    let output = pg
        .psql_command()
        .args(["-X", "-A", "-t", "-v", "ON_ERROR_STOP=1", "-c"])
        .arg("SELECT current_database(), current_user, host(inet_server_addr()), inet_server_port(), version()")
        .arg(&url)
        .env_remove("PGHOST")
        .env_remove("PGPORT")
        .output()
        .expect("psql runs");
    let printed = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "psql {url}: {}", String::from_utf8_lossy(&output.stderr));
    let fields: Vec<&str> = printed.trim().split('|').collect();
    // inet_server_addr is null over a unix socket: an address proves TCP.
    assert_eq!(fields[..4], ["by_url", "postgres", "127.0.0.1", &pg.port().to_string()], "{printed}");
    assert!(fields[4].starts_with("PostgreSQL "), "{printed}");
}

#[test]
fn dropping_the_cluster_stops_its_server_and_deletes_its_folder() {
    let Some(pg) = Postgres::start() else { return };
    let (port, pid, dir) = (pg.port(), pg.pid(), pg.dir().to_path_buf());
    assert!(listening(port), "the server listens on {port} while it lives");
    assert!(process_running(pid), "the postmaster {pid} runs while it lives");
    assert!(dir.join("data/PG_VERSION").is_file(), "the cluster is in {}", dir.display());
    drop(pg);
    assert!(!process_running(pid), "the postmaster {pid} still runs after drop");
    assert!(!listening(port), "something still listens on {port} after drop");
    assert!(!dir.exists(), "{} is still there after drop", dir.display());
}

#[test]
fn a_test_that_panics_leaves_no_server_behind() {
    let started = std::sync::Mutex::new(None);
    let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        let Some(pg) = Postgres::start() else { return };
        *started.lock().expect("not poisoned") = Some((pg.port(), pg.pid()));
        panic!("an intended panic, as a failing assertion would: this test checks what it leaves behind");
    }));
    let Some((port, pid)) = started.into_inner().expect("not poisoned") else { return };
    assert!(outcome.is_err(), "the test panicked");
    assert!(!process_running(pid), "the postmaster {pid} outlived the panicking test");
    assert!(!listening(port), "something still listens on {port} after the panic");
}
