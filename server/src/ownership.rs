//! Which server drives each rig when many share one archive (`--database postgres://…`): a rig has
//! exactly one owner at a time. On PostgreSQL the ownership is a session advisory lock per rig,
//! held on a connection of its own for as long as the server runs and released by PostgreSQL when
//! that session ends (an exit, a crash, a cut cable); a second server asking for a held rig is
//! refused with the holder's name, which the `rig_owners` row keeps. On SQLite one server owns the
//! data folder (its lock file) and so every rig in it; the row is written all the same, so both
//! engines tell the same story.

use sqlx::{Connection, Row};

use crate::archive::Archive;
use crate::db::Engine;

/// Who this server is, as the archive records it (`runs.server`, `rig_owners`).
#[derive(Debug, Clone)]
pub struct ServerIdentity {
    /// `--server-name`, by default `HOST:DATA_DIR`: stable across restarts of one data folder, so a
    /// server that comes back knows its own runs.
    pub name: String,
    /// Where it serves the console.
    pub url: String,
}

impl ServerIdentity {
    /// The default name of the server on `data_dir`: this host's name and the folder.
    pub fn default_name(data_dir: &std::path::Path) -> String {
        let dir = data_dir.canonicalize().unwrap_or_else(|_| data_dir.to_path_buf());
        format!("{}:{}", hostname(), dir.display())
    }
}

/// This machine's host name (localhost when it has none).
pub fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .ok()
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "localhost".to_string())
}

/// A rig another server owns.
#[derive(Debug, thiserror::Error)]
#[error(
    "rig {rig} is driven by another server, {holder}{since}: each rig has one server at a time; stop that one, \
     or give this server other rigs (--rig, --rig-file, --sim-rig) or none (--no-rigs)"
)]
pub struct RigTaken {
    pub rig: String,
    /// The holder's name, URL and process, as it recorded them.
    pub holder: String,
    since: String,
}

/// The rigs this server owns, for as long as it is kept: on PostgreSQL, the connection holding
/// their locks (a task checks it every [`CHECK_EVERY`] and says so loudly if it is lost).
pub struct Owned {
    _watch: Option<tokio::task::JoinHandle<()>>,
}

/// How often the lock connection is checked.
pub const CHECK_EVERY: std::time::Duration = std::time::Duration::from_secs(5);

/// The advisory lock class of rigs (the first key of PostgreSQL's two-key locks; the second is the
/// hash of the rig's name).
const RIG_LOCK_CLASS: i32 = 0x6d6c_6162; // "mlab"

/// Takes `rigs` for `me`, or refuses with the first that another server holds (taking none).
pub async fn claim(archive: &Archive, me: &ServerIdentity, rigs: &[String]) -> anyhow::Result<Owned> {
    let watch = match archive.engine() {
        Engine::Sqlite => None,
        Engine::Postgres => Some(lock_on_postgres(archive, rigs).await?),
    };
    for rig in rigs {
        sqlx::query(
            "INSERT INTO rig_owners (rig, server, url, pid, since) VALUES ($1, $2, $3, $4, $5)
             ON CONFLICT (rig) DO UPDATE
             SET server = excluded.server, url = excluded.url, pid = excluded.pid, since = excluded.since",
        )
        .bind(rig)
        .bind(&me.name)
        .bind(&me.url)
        .bind(i64::from(std::process::id()))
        .bind(crate::archive::now())
        .execute(&archive.pool)
        .await?;
    }
    Ok(Owned { _watch: watch })
}

/// Locks every rig on a connection of its own, then keeps that connection (and so the locks) in
/// a task for the server's life.
async fn lock_on_postgres(archive: &Archive, rigs: &[String]) -> anyhow::Result<tokio::task::JoinHandle<()>> {
    let url = archive.pool.connect_options().database_url.to_string();
    let mut conn = sqlx::AnyConnection::connect(&url).await?;
    for rig in rigs {
        let taken: bool = sqlx::query_scalar("SELECT pg_try_advisory_lock($1, hashtext($2))")
            .bind(RIG_LOCK_CLASS)
            .bind(rig)
            .fetch_one(&mut conn)
            .await?;
        if !taken {
            let holder = sqlx::query("SELECT server, url, pid, since FROM rig_owners WHERE rig = $1")
                .bind(rig)
                .fetch_optional(&archive.pool)
                .await?;
            let (holder, since) = match holder {
                Some(row) => (
                    format!(
                        "{} ({}, pid {})",
                        row.get::<String, _>("server"),
                        row.get::<String, _>("url"),
                        row.get::<i64, _>("pid")
                    ),
                    format!(" since {}", row.get::<String, _>("since")),
                ),
                None => ("one that has not named itself yet".to_string(), String::new()),
            };
            // Dropping the connection releases whatever this loop took.
            return Err(RigTaken { rig: rig.clone(), holder, since }.into());
        }
    }
    Ok(tokio::spawn(async move {
        let mut every = tokio::time::interval(CHECK_EVERY);
        loop {
            every.tick().await;
            if let Err(e) = conn.ping().await {
                // The session, and with it the locks, is gone: another server may now take these
                // rigs while this one drives them. Nothing here can take them back safely.
                tracing::error!(
                    "the connection holding this server's rig locks is lost ({e}): another server may now take its \
                     rigs; restart this server"
                );
                return;
            }
        }
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_default_name_is_the_host_and_the_folder() {
        let dir = tempfile::tempdir().unwrap();
        let name = ServerIdentity::default_name(dir.path());
        assert!(name.ends_with(&dir.path().canonicalize().unwrap().display().to_string()), "{name}");
        assert!(name.starts_with(&hostname()));
    }
}
