//! The SQLite archive: runs, their events, every sample in chunks, and the parameters saved as each
//! rig's own.
//!
//! A chunk is `count` consecutive samples stored as 14 little-endian f64 columns (in [`COLUMNS`]
//! order: the fields of `rt_core::experiment::Sample` with `seq` last; migration 0001's comment says
//! "field order", and migrations are never edited), so ingest is one row per ~1000 samples and a
//! run reads back in a handful of rows. Queries are runtime-checked (`sqlx::query`), so building
//! needs no database.

use std::path::Path;

use crate::db::{Engine, Pool, Statement};
use rt_core::experiment::Sample;
use serde::Serialize;
use sqlx::Row;
use sqlx::sqlite::SqliteConnectOptions;

use crate::status::{RunEnd, RunStatus};

/// Columns of a chunk, in storage order.
pub const COLUMNS: [&str; 14] = [
    "t_s",
    "theta_ref_rad",
    "theta_rad",
    "error_rad",
    "p1_cmd_pa",
    "p2_cmd_pa",
    "p1_pa",
    "p2_pa",
    "v1_volts",
    "v2_volts",
    "u_p_pa",
    "u_i_pa",
    "u_ff_pa",
    "seq",
];

/// A sample's values in [`COLUMNS`] order.
pub fn fields(s: &Sample) -> [f64; 14] {
    [
        s.t_s,
        s.theta_ref_rad,
        s.theta_rad,
        s.error_rad,
        s.p1_cmd_pa,
        s.p2_cmd_pa,
        s.p1_pa,
        s.p2_pa,
        s.v1_volts,
        s.v2_volts,
        s.u_p_pa,
        s.u_i_pa,
        s.u_ff_pa,
        s.seq as f64,
    ]
}

/// Encodes consecutive samples as one chunk.
pub fn encode_chunk(samples: &[Sample]) -> Vec<u8> {
    // Column-major: sample i's field c goes at (c * count + i) * 8. Each sample's fields are read
    // once (building them per column made this a tenth of a simulated sweep's server time).
    let count = samples.len();
    let mut data = vec![0u8; count * 14 * 8];
    for (i, s) in samples.iter().enumerate() {
        for (column, value) in fields(s).iter().enumerate() {
            let at = (column * count + i) * 8;
            data[at..at + 8].copy_from_slice(&value.to_le_bytes());
        }
    }
    data
}

/// Decodes a chunk of `count` samples; None if the blob is not that size.
pub fn decode_chunk(data: &[u8], count: usize) -> Option<Vec<Sample>> {
    if count.checked_mul(14 * 8) != Some(data.len()) {
        return None;
    }
    let value = |column: usize, i: usize| {
        let at = (column * count + i) * 8;
        f64::from_le_bytes(data[at..at + 8].try_into().expect("8 bytes"))
    };
    Some(
        (0..count)
            .map(|i| Sample {
                t_s: value(0, i),
                theta_ref_rad: value(1, i),
                theta_rad: value(2, i),
                error_rad: value(3, i),
                p1_cmd_pa: value(4, i),
                p2_cmd_pa: value(5, i),
                p1_pa: value(6, i),
                p2_pa: value(7, i),
                v1_volts: value(8, i),
                v2_volts: value(9, i),
                u_p_pa: value(10, i),
                u_i_pa: value(11, i),
                u_ff_pa: value(12, i),
                seq: value(13, i) as u64,
            })
            .collect(),
    )
}

/// Now, RFC 3339 in UTC.
pub fn now() -> String {
    time::OffsetDateTime::now_utc().format(&time::format_description::well_known::Rfc3339).expect("formats")
}

/// The RFC 3339 time `seconds` after `at`.
fn after_seconds(at: &str, seconds: f64) -> Option<String> {
    use time::format_description::well_known::Rfc3339;
    let at = time::OffsetDateTime::parse(at, &Rfc3339).ok()?;
    (at + time::Duration::seconds_f64(seconds)).format(&Rfc3339).ok()
}

/// Bytes a chunk of `count` samples takes: 14 columns of 8 bytes.
const SAMPLE_BYTES: i64 = 14 * 8;

/// A run's archived samples that do not read back: a chunk of the wrong size, or pages SQLite
/// reports corrupt. Carried inside `sqlx::Error::Decode`, so every reader of chunks passes it on as
/// it passes any archive error, and the API answers it with a problem document that says so
/// ([`damage`]) instead of a generic 500 or, worse, a download that silently ends early.
#[derive(Debug, thiserror::Error)]
#[error("run {run_id}'s archived samples are damaged: {detail}")]
pub struct Damaged {
    pub run_id: i64,
    pub detail: String,
}

fn damaged(run_id: i64, detail: String) -> sqlx::Error {
    sqlx::Error::Decode(Box::new(Damaged { run_id, detail }))
}

/// `e`, as [`Damaged`] samples of run `run_id` when SQLite says the file is damaged (so the answer
/// names the run), else unchanged.
fn of_run(run_id: i64, e: sqlx::Error) -> sqlx::Error {
    match &e {
        sqlx::Error::Database(_) => match damage(&e) {
            Some(why) => damaged(run_id, why),
            None => e,
        },
        _ => e,
    }
}

fn size_mismatch(first_seq: i64, count: i64, bytes: i64) -> String {
    format!(
        "the chunk from sample {first_seq} is {bytes} bytes, but its {count} samples take {}",
        count.saturating_mul(SAMPLE_BYTES)
    )
}

/// A `count, data, first_seq` row of `sample_chunks` decoded, or [`Damaged`].
fn decoded(run_id: i64, row: &crate::db::Row) -> sqlx::Result<Vec<Sample>> {
    let (count, data, first_seq): (i64, Vec<u8>, i64) = (row.try_get(0)?, row.try_get(1)?, row.try_get(2)?);
    let samples = usize::try_from(count).ok().and_then(|n| decode_chunk(&data, n));
    let samples = samples.ok_or_else(|| damaged(run_id, size_mismatch(first_seq, count, data.len() as i64)))?;
    // A chunk's samples are numbered from its first_seq on, one by one: anything else is damage
    // SQLite could not see (bytes overwritten in place), and a reader that followed such numbers
    // backwards would read the same chunks for ever.
    match samples.iter().enumerate().find(|(i, s)| s.seq as i64 != first_seq + *i as i64) {
        Some((i, s)) => Err(damaged(
            run_id,
            format!("the chunk from sample {first_seq} holds sample number {} at its place {i}", s.seq),
        )),
        None => Ok(samples),
    }
}

/// What is damaged, in words, if `e` says the archive is: [`Damaged`] samples, or SQLite's
/// `SQLITE_CORRUPT` / `SQLITE_NOTADB` (primary codes 11 and 26, whatever the extended code).
pub fn damage(e: &sqlx::Error) -> Option<String> {
    match e {
        sqlx::Error::Decode(inner) => inner.downcast_ref::<Damaged>().map(Damaged::to_string),
        sqlx::Error::Database(db) => {
            let code = db.code().and_then(|c| c.parse::<i64>().ok())?;
            matches!(code & 0xff, 11 | 26).then(|| format!("the archive file is damaged: {}", db.message()))
        }
        _ => None,
    }
}

/// Creates the session table (tower-sessions' store's own migration) beside the archive's, for
/// `auth`'s sessions; an ended session moves the authority epoch (migration 0010) as an account
/// change does.
async fn migrate_sessions(pool: &Pool, native: &crate::db::Native) -> sqlx::Result<()> {
    native.session_store().migrate().await?;
    let trigger = match Engine::of(pool) {
        Engine::Sqlite => {
            "CREATE TRIGGER IF NOT EXISTS authority_session_ended AFTER DELETE ON tower_sessions
             BEGIN UPDATE authority_epoch SET epoch = epoch + 1; END"
        }
        // The function is migrations/postgres/0010's.
        Engine::Postgres => {
            "CREATE OR REPLACE TRIGGER authority_session_ended AFTER DELETE ON tower_sessions.session
             FOR EACH ROW EXECUTE FUNCTION authority_moved()"
        }
    };
    sqlx::query(trigger).execute(pool).await?;
    Ok(())
}

#[derive(Clone)]
pub struct Archive {
    pub pool: Pool,
    /// The engine's own pool, for tower-sessions' store.
    pub native: crate::db::Native,
    /// The data folder the archive lives in.
    pub dir: std::path::PathBuf,
    /// Where a realtime run's samples and close wait when this archive refuses them.
    spill: crate::spill::SpillDir,
    /// The server this process is (`--server-name`), recorded with each run it creates.
    server: Option<std::sync::Arc<str>>,
}

/// A new run to record.
pub struct NewRun<'a> {
    pub rig: Option<&'a str>,
    pub muscle: &'a str,
    pub mode: &'a str,
    pub spec: &'a serde_json::Value,
    pub controller_kind: Option<&'a str>,
    pub reference_kind: &'a str,
    pub rate_hz: f64,
    pub status: RunStatus,
    pub batch_id: Option<i64>,
    /// Who launched it (a user name, or `token:NAME`).
    pub launched_by: Option<&'a str>,
    /// The queue item it was launched for.
    pub queue_item: Option<i64>,
    /// The core's build and its rig file's SHA-256, from the core's hello (realtime runs).
    pub core_version: Option<&'a str>,
    pub rig_file_sha256: Option<&'a str>,
}

/// A run as the API shows it.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct RunRecord {
    pub id: i64,
    pub rig: Option<String>,
    pub muscle: String,
    pub mode: String,
    pub status: RunStatus,
    pub end_reason: Option<RunEnd>,
    /// What a person should know about the end: a core's refusal, the error that aborted it.
    pub end_detail: Option<String>,
    /// How many times its gains were changed during the run (see `gain_history` of `GET /runs/{id}`).
    pub gain_changes: i64,
    pub spec: serde_json::Value,
    pub controller_kind: Option<String>,
    pub reference_kind: String,
    /// The server's version (`0.1.0`) ...
    pub software_version: String,
    /// ... and the git commit it was built from (`unknown` if built outside a checkout; null for
    /// runs archived before 0.1.0 recorded it).
    pub git_commit: Option<String>,
    /// The build of the core that ran it, `0.1.0 (commit …)` (realtime runs; for a simulated run,
    /// the server's own).
    pub core_version: Option<String>,
    /// The SHA-256 (hex) of the rig file the core drove (hardware rigs; null for the simulator).
    pub rig_file_sha256: Option<String>,
    pub rate_hz: f64,
    pub created_at: String,
    pub started_at: Option<String>,
    pub ended_at: Option<String>,
    pub metrics: serde_json::Value,
    pub identification: serde_json::Value,
    pub notes: String,
    pub tags: Vec<String>,
    pub sample_count: i64,
    pub batch_id: Option<i64>,
    /// Who launched it: a user name, or `token:NAME` (null for runs from before accounts).
    pub launched_by: Option<String>,
}

/// Parameters saved as a rig's own, as the API shows them.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct RigParameters {
    pub rig: String,
    /// The parameters by name, SI with the unit in the name (`kd_nm_per_rad`, `c_nm_s_per_rad`, and
    /// `kc_m3`, `theta_per_dp_rad_per_pa` when saved).
    #[schema(value_type = Object)]
    pub parameters: serde_json::Value,
    /// The runs they were identified from.
    pub source_runs: Vec<i64>,
    /// RFC 3339, UTC.
    pub saved_at: String,
}

/// Filters of `GET /runs`.
#[derive(Debug, Default, Clone)]
pub struct RunFilter {
    pub muscle: Option<String>,
    pub controller: Option<String>,
    pub reference: Option<String>,
    pub status: Option<RunStatus>,
    pub tag: Option<String>,
    pub text: Option<String>,
    pub from: Option<String>,
    pub to: Option<String>,
    pub rig: Option<String>,
    pub batch_id: Option<i64>,
    pub limit: i64,
    pub offset: i64,
}

impl Archive {
    /// Opens (creating if needed) the archive in `dir/archive.sqlite`, in WAL mode, and migrates it.
    /// The folder is made owner-only (0700) and so is the database (0600; SQLite gives its WAL
    /// and shared-memory files the database's mode): runs and rig parameters are the lab's data.
    pub async fn open(dir: &Path) -> anyhow::Result<Archive> {
        use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
        std::fs::create_dir_all(dir)?;
        std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700))?;
        let path = dir.join("archive.sqlite");
        std::fs::OpenOptions::new().create(true).append(true).mode(0o600).open(&path)?;
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600))?;
        let url = crate::db::sqlite_url(&path, false).map_err(anyhow::Error::msg)?;
        let pool = crate::db::connect(&url, 4, crate::db::SQLITE_SETUP).await?;
        sqlx::migrate!("../migrations").run(&pool).await?;
        let native = crate::db::Native::sqlite(&path, false).await?;
        migrate_sessions(&pool, &native).await?;
        let spill = crate::spill::SpillDir::new(dir.join("spill"), dir);
        Ok(Archive { pool, native, dir: dir.to_path_buf(), spill, server: None })
    }

    /// Opens the archive where `--database` says, keeping this server's own files in `dir`.
    pub async fn open_at(location: &crate::db::Location, dir: &Path) -> anyhow::Result<Archive> {
        match location {
            crate::db::Location::Folder => Archive::open(dir).await,
            crate::db::Location::Postgres(url) => Archive::open_postgres(url, dir).await,
        }
    }

    /// Opens the PostgreSQL archive `url` (`--database`) and migrates it; the data folder `dir`
    /// still keeps this server's own files (spilled samples, its secret, its lock).
    pub async fn open_postgres(url: &str, dir: &Path) -> anyhow::Result<Archive> {
        use anyhow::Context;
        use std::os::unix::fs::PermissionsExt;
        std::fs::create_dir_all(dir)?;
        std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700))?;
        let named = crate::db::redacted(url);
        let pool = crate::db::connect(url, 8, crate::db::POSTGRES_SETUP)
            .await
            .with_context(|| format!("connecting to {named}"))?;
        sqlx::migrate!("../migrations/postgres").run(&pool).await.with_context(|| format!("migrating {named}"))?;
        let native = crate::db::Native::postgres(url).await.with_context(|| format!("connecting to {named}"))?;
        migrate_sessions(&pool, &native).await.with_context(|| format!("migrating {named}'s sessions"))?;
        let spill = crate::spill::SpillDir::new(dir.join("spill"), dir);
        Ok(Archive { pool, native, dir: dir.to_path_buf(), spill, server: None })
    }

    /// The engine the archive is kept in.
    pub fn engine(&self) -> Engine {
        Engine::of(&self.pool)
    }

    /// The runs this archive creates are `server`'s, and the runs it finds left running are
    /// interrupted only if they were `server`'s (or archived before servers were named).
    pub fn with_server(mut self, server: &str) -> Archive {
        self.server = Some(server.into());
        self
    }

    /// Spill files go to `dir` (`--spill-dir`) rather than the data folder's `spill/`.
    pub fn with_spill_dir(mut self, dir: std::path::PathBuf) -> Archive {
        self.spill = crate::spill::SpillDir::new(dir, &self.dir);
        self
    }

    /// Where a realtime run's samples and close wait when this archive refuses them.
    pub fn spill(&self) -> &crate::spill::SpillDir {
        &self.spill
    }

    /// Closes run `record.run_id` as its close record says, with the record's events, in one
    /// transaction, if the archive still has it open (`ended_at` unset): applying a record twice
    /// changes nothing. Whether it closed the run.
    pub async fn close_from_record(&self, record: &crate::spill::CloseRecord) -> sqlx::Result<bool> {
        let mut tx = self.pool.begin().await?;
        let closed = sqlx::query(
            "UPDATE runs SET status = $1, end_reason = $2, end_detail = $3, ended_at = $4, metrics = $5, identification = $6
             WHERE id = $7 AND ended_at IS NULL",
        )
        .bind(record.status)
        .bind(record.end_reason)
        .bind(&record.end_detail)
        .bind(&record.ended_at)
        .bind(record.metrics.to_string())
        .bind(record.identification.to_string())
        .bind(record.run_id)
        .execute(&mut *tx)
        .await?
        .rows_affected()
            > 0;
        if closed {
            let rig: Option<String> = sqlx::query_scalar("SELECT rig FROM runs WHERE id = $1")
                .bind(record.run_id)
                .fetch_one(&mut *tx)
                .await?;
            for event in &record.events {
                sqlx::query("INSERT INTO events (run_id, rig, at, kind, body) VALUES ($1, $2, $3, $4, $5)")
                    .bind(record.run_id)
                    .bind(&rig)
                    .bind(&event.at)
                    .bind(&event.kind)
                    .bind(event.body.to_string())
                    .execute(&mut *tx)
                    .await?;
            }
        }
        tx.commit().await?;
        Ok(closed)
    }

    /// The (first sequence number, count) of each archived sample chunk of a run, in order.
    pub async fn archived_seq_ranges(&self, run_id: i64) -> sqlx::Result<Vec<(u64, u64)>> {
        let rows: Vec<(i64, i64)> =
            sqlx::query_as("SELECT first_seq, count FROM sample_chunks WHERE run_id = $1 ORDER BY first_seq")
                .bind(run_id)
                .fetch_all(&self.pool)
                .await?;
        Ok(rows.into_iter().map(|(first, count)| (first.max(0) as u64, count.max(0) as u64)).collect())
    }

    /// Opens the archive in `dir` for the read-only rescue server (`--read-only`): SQLite's read-only
    /// mode, no journal-mode change, no migration, nothing created; so a damaged archive is
    /// served as it is and never written into. Refused ([`Unusable`]) when there is no archive, or
    /// when its schema lacks a migration this build needs (a read-only server cannot migrate it:
    /// start once normally, or use the `muscle-lab` that wrote it).
    pub async fn open_read_only(dir: &Path) -> anyhow::Result<Archive> {
        use anyhow::Context;
        let path = dir.join("archive.sqlite");
        if !path.is_file() {
            return Err(Unusable(format!("no archive {} to serve read-only", path.display())).into());
        }
        let url = crate::db::sqlite_url(&path, true).map_err(anyhow::Error::msg)?;
        let pool = crate::db::connect(&url, 4, crate::db::SQLITE_READ_ONLY_SETUP)
            .await
            .with_context(|| format!("opening {} read-only", path.display()))?;
        let applied: Vec<i64> = sqlx::query_scalar("SELECT version FROM _sqlx_migrations WHERE success = 1")
            .fetch_all(&pool)
            .await
            .with_context(|| format!("reading the schema version of {}", path.display()))?;
        let missing: Vec<String> = sqlx::migrate!("../migrations")
            .iter()
            .filter(|m| !m.migration_type.is_down_migration() && !applied.contains(&m.version))
            .map(|m| format!("{} {}", m.version, m.description))
            .collect();
        if !missing.is_empty() {
            pool.close().await;
            return Err(Unusable(format!(
                "{}'s schema is older than this muscle-lab needs (migrations not applied: {}); --read-only never \
                 migrates: serve it with the muscle-lab that wrote it, or start once without --read-only to migrate",
                path.display(),
                missing.join(", ")
            ))
            .into());
        }
        let native = crate::db::Native::sqlite(&path, true).await?;
        let spill = crate::spill::SpillDir::new(dir.join("spill"), dir);
        Ok(Archive { pool, native, dir: dir.to_path_buf(), spill, server: None })
    }

    /// Marks runs left `running` (or `queued`) by a previous process as `interrupted`, keeping their
    /// data. Returns how many.
    /// Another server's runs, on a PostgreSQL archive many share, are its own to settle. A SQLite
    /// archive has one server, its folder's (the folder's lock): every run left running is its
    /// own, whatever the folder was called when it ran (a restored backup, a moved folder).
    /// A simulation job still to do is not cut short by a restart: a worker (`crate::jobs`) runs it.
    pub async fn interrupt_leftovers(&self) -> sqlx::Result<u64> {
        let only_of = match self.engine() {
            Engine::Sqlite => None,
            Engine::Postgres => self.server.as_deref(),
        };
        let leftovers = sqlx::query(
            "SELECT id, COALESCE(started_at, created_at) FROM runs
             WHERE status IN ('running', 'queued') AND ($1 IS NULL OR server IS NULL OR server = $1)
               AND NOT EXISTS (SELECT 1 FROM sim_jobs j WHERE j.run_id = runs.id AND j.done_at IS NULL)",
        )
        .bind(only_of)
        .fetch_all(&self.pool)
        .await?;
        for row in &leftovers {
            let (id, started): (i64, String) = (row.get(0), row.get(1));
            // It ended when its last archived sample was taken, not when the server came back.
            // A damaged run is still closed (at its start); its samples stay as they are.
            let last_s = match self.time_span(id).await {
                Ok(span) => span.map_or(0.0, |(_, last)| last),
                Err(e) => match damage(&e) {
                    Some(why) => {
                        tracing::warn!("run {id} left running: its last sample cannot be read ({why})");
                        0.0
                    }
                    None => return Err(e),
                },
            };
            sqlx::query(
                "UPDATE runs SET status = 'interrupted', end_reason = 'server_restarted', ended_at = $1 WHERE id = $2",
            )
            .bind(after_seconds(&started, last_s).unwrap_or(started))
            .bind(id)
            .execute(&self.pool)
            .await?;
        }
        Ok(leftovers.len() as u64)
    }

    pub async fn create_run(&self, run: NewRun<'_>) -> sqlx::Result<i64> {
        let now = now();
        let started = (run.status == RunStatus::Running).then(|| now.clone());
        let row = sqlx::query(
            "INSERT INTO runs (rig, muscle, mode, spec, controller_kind, reference_kind, software_version,
                               rate_hz, created_at, started_at, status, batch_id, launched_by, queue_item,
                               git_commit, core_version, rig_file_sha256, server)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, $16, $17, $18) RETURNING id",
        )
        .bind(run.rig)
        .bind(run.muscle)
        .bind(run.mode)
        .bind(run.spec.to_string())
        .bind(run.controller_kind)
        .bind(run.reference_kind)
        .bind(rt_core::build_info::VERSION)
        .bind(run.rate_hz)
        .bind(&now)
        .bind(started)
        .bind(run.status)
        .bind(run.batch_id)
        .bind(run.launched_by)
        .bind(run.queue_item)
        .bind(rt_core::build_info::GIT_COMMIT)
        .bind(run.core_version.unwrap_or(rt_core::build_info::LONG_VERSION))
        .bind(run.rig_file_sha256)
        .bind(self.server.as_deref())
        .fetch_one(&self.pool)
        .await?;
        row.try_get(0)
    }

    /// Realtime runs the archive still calls running (a clean stop waits for them to close).
    pub async fn running_realtime_runs(&self) -> sqlx::Result<i64> {
        sqlx::query_scalar("SELECT COUNT(*) FROM runs WHERE mode = 'realtime' AND status IN ('queued', 'running')")
            .fetch_one(&self.pool)
            .await
    }

    /// Makes every commit so far survive a power cut. With `synchronous = NORMAL` in WAL mode a
    /// commit is safe from a crash of this process at once, but reaches the disk only when the WAL
    /// is synced, which SQLite does at a checkpoint; a closed run is checkpointed so that its
    /// record is on the disk. PASSIVE: it never waits for readers or writers.
    /// PostgreSQL's commits are durable as they return.
    pub async fn make_durable(&self) -> sqlx::Result<()> {
        match self.engine() {
            Engine::Sqlite => sqlx::query("PRAGMA wal_checkpoint(PASSIVE)").execute(&self.pool).await.map(|_| ()),
            Engine::Postgres => Ok(()),
        }
    }

    /// Moves everything in the write-ahead log into the database file and closes the pool: what
    /// a clean stop leaves is `archive.sqlite` alone, whatever happens to the `-wal` file after.
    pub async fn checkpoint_and_close(&self) -> sqlx::Result<()> {
        self.native.close().await;
        if self.engine() == Engine::Sqlite {
            sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)").execute(&self.pool).await?;
        }
        self.pool.close().await;
        Ok(())
    }

    pub async fn mark_running(&self, id: i64) -> sqlx::Result<()> {
        sqlx::query("UPDATE runs SET status = 'running', started_at = $1 WHERE id = $2")
            .bind(now())
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// Appends samples (consecutive, in order) to a run.
    pub async fn append_samples(&self, id: i64, samples: &[Sample]) -> sqlx::Result<()> {
        if samples.is_empty() {
            return Ok(());
        }
        let mut tx = self.pool.begin().await?;
        insert_samples(&mut tx, id, samples).await?;
        tx.commit().await
    }

    pub async fn finish_run(
        &self,
        id: i64,
        status: RunStatus,
        end: RunEnd,
        detail: Option<&str>,
        metrics: &serde_json::Value,
        identification: &serde_json::Value,
    ) -> sqlx::Result<()> {
        let mut conn = self.pool.acquire().await?;
        write_finish(&mut conn, id, &RunClose { status, end, detail, metrics, identification }).await
    }

    pub async fn add_event(
        &self,
        run_id: Option<i64>,
        rig: Option<&str>,
        kind: &str,
        body: &serde_json::Value,
    ) -> sqlx::Result<()> {
        sqlx::query("INSERT INTO events (run_id, rig, at, kind, body) VALUES ($1, $2, $3, $4, $5)")
            .bind(run_id)
            .bind(rig)
            .bind(now())
            .bind(kind)
            .bind(body.to_string())
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    pub async fn events(&self, run_id: i64) -> sqlx::Result<Vec<serde_json::Value>> {
        let rows = sqlx::query("SELECT at, kind, body FROM events WHERE run_id = $1 ORDER BY id")
            .bind(run_id)
            .fetch_all(&self.pool)
            .await?;
        Ok(rows
            .iter()
            .map(|r| {
                let body: String = r.get(2);
                serde_json::json!({
                    "at": r.get::<String, _>(0),
                    "kind": r.get::<String, _>(1),
                    "body": serde_json::from_str::<serde_json::Value>(&body).unwrap_or(serde_json::Value::Null),
                })
            })
            .collect())
    }

    pub async fn run(&self, id: i64) -> sqlx::Result<Option<RunRecord>> {
        let row = sqlx::query(sqlx::AssertSqlSafe(format!("SELECT {RUN_COLUMNS} FROM runs WHERE id = $1")))
            .bind(id)
            .fetch_optional(&self.pool)
            .await?;
        Ok(row.as_ref().map(run_from_row))
    }

    pub async fn update_notes_tags(&self, id: i64, notes: Option<&str>, tags: Option<&[String]>) -> sqlx::Result<bool> {
        let tags = tags.map(|t| serde_json::to_string(t).expect("strings serialize"));
        let done = sqlx::query("UPDATE runs SET notes = COALESCE($1, notes), tags = COALESCE($2, tags) WHERE id = $3")
            .bind(notes)
            .bind(tags)
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(done.rows_affected() == 1)
    }

    /// Runs matching `filter`, newest first, and the total count before pagination.
    pub async fn runs(&self, filter: &RunFilter) -> sqlx::Result<(Vec<RunRecord>, i64)> {
        let engine = self.engine();
        let mut count = Statement::new("SELECT COUNT(*) FROM runs WHERE 1 = 1");
        push_filter(&mut count, filter, engine);
        let total: i64 = count.build().fetch_one(&self.pool).await?.get(0);
        // The page's ids first, then their columns: the per-run subqueries of RUN_COLUMNS run for
        // the page alone, not for every row a deep OFFSET skips.
        let mut query =
            Statement::new(format!("SELECT {RUN_COLUMNS} FROM runs WHERE id IN (SELECT id FROM runs WHERE 1 = 1"));
        push_filter(&mut query, filter, engine);
        query.push(" ORDER BY id DESC LIMIT ").push_bind(filter.limit).push(" OFFSET ").push_bind(filter.offset);
        query.push(") ORDER BY id DESC");
        let rows = query.build().fetch_all(&self.pool).await?;
        Ok((rows.iter().map(run_from_row).collect(), total))
    }

    /// The chunk rows of a run in order, for streaming without holding the run in memory.
    pub async fn sample_chunk_after(&self, id: i64, after_seq: i64) -> sqlx::Result<Option<Vec<Sample>>> {
        let row = sqlx::query(
            "SELECT count, data, first_seq FROM sample_chunks WHERE run_id = $1 AND first_seq > $2 ORDER BY first_seq LIMIT 1",
        )
        .bind(id)
        .bind(after_seq)
        .fetch_optional(&self.pool)
        .await
        .map_err(|e| of_run(id, e))?;
        row.map(|row| decoded(id, &row)).transpose()
    }

    /// The first sequence number from which to read a run so that no sample at or after `seq` is
    /// missed: the first sequence of the chunk that holds `seq` (0 when none does).
    pub async fn chunk_start_for(&self, id: i64, seq: u64) -> sqlx::Result<u64> {
        let row = sqlx::query(
            "SELECT first_seq FROM sample_chunks WHERE run_id = $1 AND first_seq <= $2 ORDER BY first_seq DESC LIMIT 1",
        )
        .bind(id)
        .bind(seq as i64)
        .fetch_optional(&self.pool)
        .await
        .map_err(|e| of_run(id, e))?;
        Ok(row.map_or(0, |row| row.get::<i64, _>(0) as u64))
    }

    /// The run's first and last archived samples' times, if it has any.
    pub async fn time_span(&self, id: i64) -> sqlx::Result<Option<(f64, f64)>> {
        let first = "SELECT count, data, first_seq FROM sample_chunks WHERE run_id = $1 ORDER BY first_seq ASC LIMIT 1";
        let last = "SELECT count, data, first_seq FROM sample_chunks WHERE run_id = $1 ORDER BY first_seq DESC LIMIT 1";
        let (Some(first), Some(last)) = (self.one_chunk(first, id).await?, self.one_chunk(last, id).await?) else {
            return Ok(None);
        };
        Ok(first.first().zip(last.last()).map(|(a, b)| (a.t_s, b.t_s)))
    }

    async fn one_chunk(&self, sql: &'static str, id: i64) -> sqlx::Result<Option<Vec<Sample>>> {
        let row = sqlx::query(sql).bind(id).fetch_optional(&self.pool).await.map_err(|e| of_run(id, e))?;
        row.map(|row| decoded(id, &row)).transpose()
    }

    /// Reads every chunk of run `id` that starts within `from_seq..=to_seq` through SQLite, without
    /// decoding or keeping it (one chunk in memory at a time, inside SQLite), so that a download can
    /// refuse a damaged run with a problem document before its first byte rather than break off
    /// mid-stream: a chunk whose size is not its count's ([`Damaged`]), or whose pages SQLite
    /// cannot read (a broken overflow chain: `SQLITE_CORRUPT`, also reported as [`Damaged`]). It
    /// costs one read of the span's pages; bytes overwritten in place with the right length cannot
    /// be seen (chunks carry no checksum).
    pub async fn verify_chunks(&self, id: i64, from_seq: i64, to_seq: i64) -> sqlx::Result<()> {
        // The never-true read of the whole blob makes SQLite walk its overflow pages; `length`
        // alone reads only the record's header.
        let engine = self.engine();
        let length = engine.blob_length("data");
        let bad = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT first_seq, count, {length} FROM sample_chunks
             WHERE run_id = $1 AND first_seq BETWEEN $2 AND $3
               AND ({length} != count * 112 OR {})
             ORDER BY first_seq LIMIT 1",
            engine.blob_read_fails("data")
        )))
        .bind(id)
        .bind(from_seq)
        .bind(to_seq)
        .fetch_optional(&self.pool)
        .await
        .map_err(|e| of_run(id, e))?;
        match bad {
            None => Ok(()),
            Some(row) => {
                let (first_seq, count, bytes): (i64, i64, i64) = (row.get(0), row.get(1), row.get(2));
                Err(damaged(id, size_mismatch(first_seq, count, bytes)))
            }
        }
    }

    pub async fn create_batch(&self, total: i64, request: &serde_json::Value) -> sqlx::Result<i64> {
        let row = sqlx::query(
            "INSERT INTO batches (created_at, status, total, request) VALUES ($1, 'running', $2, $3) RETURNING id",
        )
        .bind(now())
        .bind(total)
        .bind(request.to_string())
        .fetch_one(&self.pool)
        .await?;
        row.try_get(0)
    }

    /// Saves `parameters` (a JSON object) as `rig`'s own, replacing what was saved before.
    pub async fn save_rig_parameters(
        &self,
        rig: &str,
        parameters: &serde_json::Value,
        source_runs: &[i64],
    ) -> sqlx::Result<RigParameters> {
        let saved = RigParameters {
            rig: rig.to_string(),
            parameters: parameters.clone(),
            source_runs: source_runs.to_vec(),
            saved_at: now(),
        };
        sqlx::query(
            "INSERT INTO rig_parameters (rig, parameters, source_runs, saved_at) VALUES ($1, $2, $3, $4)
             ON CONFLICT (rig) DO UPDATE
             SET parameters = excluded.parameters, source_runs = excluded.source_runs, saved_at = excluded.saved_at",
        )
        .bind(&saved.rig)
        .bind(saved.parameters.to_string())
        .bind(serde_json::to_string(&saved.source_runs).expect("ids serialize"))
        .bind(&saved.saved_at)
        .execute(&self.pool)
        .await?;
        Ok(saved)
    }

    /// The parameters saved as `rig`'s own, if any.
    pub async fn rig_parameters(&self, rig: &str) -> sqlx::Result<Option<RigParameters>> {
        let row = sqlx::query("SELECT rig, parameters, source_runs, saved_at FROM rig_parameters WHERE rig = $1")
            .bind(rig)
            .fetch_optional(&self.pool)
            .await?;
        Ok(row.map(|r| RigParameters {
            rig: r.get("rig"),
            parameters: json_column(&r, "parameters"),
            source_runs: serde_json::from_str(&r.get::<String, _>("source_runs")).unwrap_or_default(),
            saved_at: r.get("saved_at"),
        }))
    }

    /// The newest batches first: id, created_at, status, total, done (runs neither queued nor
    /// running) and the request they were made from.
    pub async fn batches(&self, limit: i64) -> sqlx::Result<Vec<BatchSummary>> {
        let query = format!("{BATCH_SELECT} ORDER BY id DESC LIMIT $1");
        let rows = sqlx::query(sqlx::AssertSqlSafe(query)).bind(limit).fetch_all(&self.pool).await?;
        Ok(rows.iter().map(batch_from_row).collect())
    }

    /// One batch, as `batches` lists it.
    pub async fn batch(&self, id: i64) -> sqlx::Result<Option<BatchSummary>> {
        let query = format!("{BATCH_SELECT} WHERE id = $1");
        let row = sqlx::query(sqlx::AssertSqlSafe(query)).bind(id).fetch_optional(&self.pool).await?;
        Ok(row.as_ref().map(batch_from_row))
    }
}

/// How a run ended, as [`Archive::finish_run`] records it.
pub struct RunClose<'a> {
    pub status: RunStatus,
    pub end: RunEnd,
    pub detail: Option<&'a str>,
    pub metrics: &'a serde_json::Value,
    pub identification: &'a serde_json::Value,
}

/// Appends samples (consecutive, in order) to a run on `conn`, a transaction's when they must land
/// with something else (a simulation job's close, `jobs`).
pub async fn insert_samples(conn: &mut sqlx::AnyConnection, id: i64, samples: &[Sample]) -> sqlx::Result<()> {
    for chunk in samples.chunks(1000) {
        sqlx::query("INSERT INTO sample_chunks (run_id, first_seq, count, data) VALUES ($1, $2, $3, $4)")
            .bind(id)
            .bind(chunk[0].seq as i64)
            .bind(chunk.len() as i64)
            .bind(encode_chunk(chunk))
            .execute(&mut *conn)
            .await?;
    }
    sqlx::query("UPDATE runs SET sample_count = sample_count + $1 WHERE id = $2")
        .bind(samples.len() as i64)
        .bind(id)
        .execute(&mut *conn)
        .await?;
    Ok(())
}

/// Records how a run ended on `conn`.
pub async fn write_finish(conn: &mut sqlx::AnyConnection, id: i64, close: &RunClose<'_>) -> sqlx::Result<()> {
    sqlx::query(
        "UPDATE runs SET status = $1, end_reason = $2, end_detail = $3, ended_at = $4, metrics = $5, identification = $6
         WHERE id = $7",
    )
    .bind(close.status)
    .bind(close.end)
    .bind(close.detail)
    .bind(now())
    .bind(close.metrics.to_string())
    .bind(close.identification.to_string())
    .bind(id)
    .execute(&mut *conn)
    .await?;
    Ok(())
}

/// A batch with its progress counted from its runs, and its status derived from that: `completed`
/// once every run has ended (also those a restart interrupted); `incomplete` when its queue item
/// was removed or failed before all its runs, so that no more will come. The table's `status`
/// column is written `running` at creation and no longer read.
const BATCH_SELECT: &str = "SELECT id, created_at, total, request, done,
    CASE WHEN done >= total THEN 'completed'
         WHEN NOT EXISTS (SELECT 1 FROM runs r WHERE r.batch_id = b.id AND r.status IN ('queued', 'running'))
              AND EXISTS (SELECT 1 FROM queue_items q WHERE q.batch_id = b.id AND q.status IN ('removed', 'failed', 'skipped'))
         THEN 'incomplete'
         ELSE 'running' END AS status
    FROM (SELECT b.id AS id, b.created_at AS created_at, b.total AS total, b.request AS request,
          (SELECT COUNT(*) FROM runs r WHERE r.batch_id = b.id AND r.status NOT IN ('queued', 'running')) AS done
          FROM batches b) b";

fn batch_from_row(r: &crate::db::Row) -> BatchSummary {
    BatchSummary {
        batch_id: r.get("id"),
        created_at: r.get("created_at"),
        status: r.get("status"),
        total: r.get("total"),
        done: r.get("done"),
        request: json_column(r, "request"),
    }
}

/// A batch as `GET /batches` lists it.
#[derive(Debug, Clone, serde::Serialize, utoipa::ToSchema)]
pub struct BatchSummary {
    pub batch_id: i64,
    pub created_at: String,
    /// `running`, `completed`, or `incomplete` (a realtime batch whose queue item was removed or
    /// failed before all its runs: no more will come).
    pub status: String,
    pub total: i64,
    /// Runs neither queued nor running.
    pub done: i64,
    /// The request the batch was made from: `base` and `grid`, or `experiments`.
    #[schema(value_type = Object)]
    pub request: serde_json::Value,
}

const RUN_COLUMNS: &str = "id, rig, muscle, mode, status, end_reason, end_detail, spec, controller_kind, reference_kind, \
    (SELECT COUNT(*) FROM events e WHERE e.run_id = runs.id AND e.kind = 'gains_applied') AS gain_changes, \
    software_version, git_commit, core_version, rig_file_sha256, rate_hz, created_at, started_at, ended_at, metrics, identification, notes, tags, sample_count, batch_id, launched_by";

fn json_column(row: &crate::db::Row, name: &str) -> serde_json::Value {
    row.get::<Option<String>, _>(name)
        .and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or(serde_json::Value::Object(Default::default()))
}

fn run_from_row(row: &crate::db::Row) -> RunRecord {
    RunRecord {
        id: row.get("id"),
        rig: row.get("rig"),
        muscle: row.get("muscle"),
        mode: row.get("mode"),
        status: row.get("status"),
        end_reason: row.get("end_reason"),
        end_detail: row.get("end_detail"),
        launched_by: row.get("launched_by"),
        gain_changes: row.get("gain_changes"),
        spec: json_column(row, "spec"),
        controller_kind: row.get("controller_kind"),
        reference_kind: row.get("reference_kind"),
        software_version: row.get("software_version"),
        git_commit: row.get("git_commit"),
        core_version: row.get("core_version"),
        rig_file_sha256: row.get("rig_file_sha256"),
        rate_hz: row.get("rate_hz"),
        created_at: row.get("created_at"),
        started_at: row.get("started_at"),
        ended_at: row.get("ended_at"),
        metrics: json_column(row, "metrics"),
        identification: json_column(row, "identification"),
        notes: row.get("notes"),
        tags: serde_json::from_str(&row.get::<String, _>("tags")).unwrap_or_default(),
        sample_count: row.get("sample_count"),
        batch_id: row.get("batch_id"),
    }
}

fn push_filter(q: &mut Statement, f: &RunFilter, engine: Engine) {
    let eq = |q: &mut Statement, column: &str, value: &Option<String>| {
        if let Some(v) = value {
            q.push(&format!(" AND {column} = ")).push_bind(v.clone());
        }
    };
    eq(q, "muscle", &f.muscle);
    match f.controller.as_deref() {
        // Open-loop runs (free vibration, static) have no controller.
        Some("none") => {
            q.push(" AND controller_kind IS NULL");
        }
        _ => eq(q, "controller_kind", &f.controller),
    }
    eq(q, "reference_kind", &f.reference);
    if let Some(status) = f.status {
        q.push(" AND status = ").push_bind(status);
    }
    eq(q, "rig", &f.rig);
    if let Some(tag) = &f.tag {
        // A tag that JSON writes as it is appears verbatim in the array's text: a substring test
        // (cheap) rules out most runs before their JSON is parsed. LIKE's pattern is a superset
        // (SQLite's ignores ASCII case); the JSON test decides.
        if !tag.chars().any(|c| c == '"' || c == '\\' || c.is_control()) {
            q.push(" AND runs.tags LIKE ")
                .push_bind(format!("%{}%", tag.replace('%', "\\%").replace('_', "\\_")))
                .push(" ESCAPE '\\'");
        }
        let tag = q.bind(tag.clone());
        q.push(" AND ").push(&engine.json_array_holds("runs.tags", &tag));
    }
    if let Some(text) = &f.text {
        q.push(&format!(" AND notes {} ", engine.like()))
            .push_bind(format!("%{}%", text.replace('%', "\\%").replace('_', "\\_")))
            .push(" ESCAPE '\\'");
    }
    if let Some(from) = &f.from {
        q.push(" AND created_at >= ").push_bind(from.clone());
    }
    if let Some(to) = &f.to {
        q.push(" AND created_at <= ").push_bind(to.clone());
    }
    if let Some(batch) = f.batch_id {
        q.push(" AND batch_id = ").push_bind(batch);
    }
}

/// A backup or restore refused for its input (the destination exists, the source is not an archive,
/// the archive is missing), an archive the start's integrity check or `check` finds damaged, or one
/// `--read-only` cannot serve: the command line's exit code 2.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct Unusable(pub String);

/// Problems SQLite reports at most, by the `check` command and in the start's refusal.
pub const MAX_PROBLEMS: usize = 100;
/// Problems the start's refusal quotes.
const START_PROBLEMS: usize = 5;

/// What SQLite says of the archive file `path` on a connection that writes nothing (read-only;
/// it reads a crashed server's write-ahead log like any reader): `PRAGMA quick_check` (`full`:
/// `integrity_check`, which also checks indexes against their tables) and, with `chunks`, every
/// sample chunk whose size is not its count's, a damage SQLite cannot see. At most `limit` lines;
/// none when it is sound. Corruption that stops the check itself (`file is not a database`) is a
/// problem line too; any other failure (permissions) is an error.
pub async fn problems(path: &Path, full: bool, chunks: bool, limit: usize) -> anyhow::Result<Vec<String>> {
    use anyhow::Context;
    use sqlx::{ConnectOptions, Connection};
    let opened = SqliteConnectOptions::new()
        .filename(path)
        .read_only(true)
        .busy_timeout(std::time::Duration::from_secs(30))
        .connect()
        .await;
    let mut conn = match opened {
        Ok(conn) => conn,
        Err(e) => match damage(&e) {
            Some(why) => return Ok(vec![why]),
            None => return Err(e).with_context(|| format!("opening {} read-only", path.display())),
        },
    };
    let pragma = if full { "integrity_check" } else { "quick_check" };
    let limit = limit.max(1);
    let mut found = Vec::new();
    let checked: sqlx::Result<Vec<String>> =
        sqlx::query_scalar(sqlx::AssertSqlSafe(format!("PRAGMA {pragma}({limit})"))).fetch_all(&mut conn).await;
    match checked {
        Ok(lines) if lines == ["ok"] => {}
        Ok(lines) => found.extend(lines),
        Err(e) => match damage(&e) {
            Some(why) => found.push(why),
            None => return Err(e).with_context(|| format!("PRAGMA {pragma} of {}", path.display())),
        },
    }
    if chunks && found.len() < limit {
        let sizes = sqlx::query(
            "SELECT run_id, first_seq, count, length(data) FROM sample_chunks WHERE length(data) != count * 112
             ORDER BY run_id, first_seq LIMIT $1",
        )
        .bind((limit - found.len()) as i64)
        .fetch_all(&mut conn)
        .await;
        match sizes {
            Ok(rows) => found.extend(rows.iter().map(|row| {
                let (run_id, first_seq, count, bytes): (i64, i64, i64, i64) =
                    (row.get(0), row.get(1), row.get(2), row.get(3));
                Damaged { run_id, detail: size_mismatch(first_seq, count, bytes) }.to_string()
            })),
            Err(e) => match damage(&e) {
                Some(why) => found.push(format!("reading the sample chunks: {why}")),
                // An archive without the table yet (a fresh one) has nothing to check there.
                None if e.to_string().contains("no such table") => {}
                None => return Err(e).with_context(|| format!("reading the sample chunks of {}", path.display())),
            },
        }
    }
    let _ = conn.close().await;
    found.truncate(limit);
    Ok(found)
}

/// The start's integrity check (`PRAGMA quick_check`), before the server migrates or writes
/// anything: a server writing into a damaged file can spread the damage (a page SQLite reuses, a
/// b-tree it rebalances), and its users would see runs vanish or downloads break with no word of
/// why. Refused with [`Unusable`] (exit code 2), quoting SQLite's first problems and the ways to
/// recover. `read_only` (the rescue server) only warns: it is what the refusal recommends. A folder
/// without an archive (or with an empty file: a fresh start) passes.
pub async fn check_at_start(dir: &Path, read_only: bool) -> anyhow::Result<()> {
    let path = dir.join("archive.sqlite");
    if !std::fs::metadata(&path).is_ok_and(|m| m.is_file() && m.len() > 0) {
        return Ok(());
    }
    let started = std::time::Instant::now();
    let found = problems(&path, false, false, START_PROBLEMS + 1).await?;
    tracing::debug!("quick_check of {} took {:?}", path.display(), started.elapsed());
    if found.is_empty() {
        return Ok(());
    }
    let quoted: Vec<&str> = found.iter().take(START_PROBLEMS).map(String::as_str).collect();
    let more = if found.len() > START_PROBLEMS { "\n  … (more: muscle-lab --data-dir DIR check)" } else { "" };
    if read_only {
        tracing::warn!(
            "{} is damaged (PRAGMA quick_check: {}); serving read-only what can be read",
            path.display(),
            quoted.join("; ")
        );
        return Ok(());
    }
    let dir = dir.display();
    Err(Unusable(format!(
        "the archive {} is damaged; PRAGMA quick_check says:\n  {}{more}\n\
         The server does not start on a damaged archive (it would write into it). To recover:\n\
         - restore a backup (the damaged archive is kept aside): muscle-lab --data-dir {dir} restore BACKUP --force\n\
         - or rescue what can still be read: muscle-lab --data-dir {dir} --read-only (serves the runs and their \
         downloads, changes nothing), or try a backup of it: muscle-lab --data-dir {dir} backup DEST\n\
         - as a last resort: sqlite3 {} .recover | sqlite3 recovered.sqlite, then restore recovered.sqlite\n\
         The whole check: muscle-lab --data-dir {dir} check",
        path.display(),
        quoted.join("\n  "),
        path.display(),
    ))
    .into())
}

/// What the `check` command found.
#[derive(Debug, Clone, Serialize)]
pub struct CheckReport {
    pub archive: std::path::PathBuf,
    pub ok: bool,
    /// SQLite's `integrity_check` lines, then the chunks whose size is wrong (at most
    /// [`MAX_PROBLEMS`]).
    pub problems: Vec<String>,
    pub seconds: f64,
}

/// `muscle-lab check`: the full `PRAGMA integrity_check` of `dir/archive.sqlite` and the chunk size
/// scan, on a read-only connection and without the data folder's lock, so it runs beside a
/// serving `muscle-lab` (a read transaction: the server goes on writing). A missing archive is a
/// report with `ok: false`.
pub async fn check(dir: &Path) -> anyhow::Result<CheckReport> {
    let started = std::time::Instant::now();
    let archive = dir.join("archive.sqlite");
    let problems = if archive.is_file() {
        problems(&archive, true, true, MAX_PROBLEMS).await?
    } else {
        vec![format!("no archive {}", archive.display())]
    };
    Ok(CheckReport { archive, ok: problems.is_empty(), problems, seconds: started.elapsed().as_secs_f64() })
}

/// What [`backup`] wrote.
#[derive(Debug, Clone, Serialize)]
pub struct BackupDone {
    pub bytes: u64,
    /// The runs in the backup (counted in the written file).
    pub runs: i64,
}

/// `path` with `suffix` appended to its file name (`archive.sqlite` + `-wal`).
fn with_suffix(path: &Path, suffix: &str) -> std::path::PathBuf {
    let mut name = path.as_os_str().to_os_string();
    name.push(suffix);
    name.into()
}

/// Fsyncs a folder, so a rename in it survives a power cut.
fn sync_dir(dir: &Path) -> std::io::Result<()> {
    std::fs::File::open(if dir.as_os_str().is_empty() { Path::new(".") } else { dir })?.sync_all()
}

/// Opens an archive file for reading only, changing nothing beside it: `immutable` (no locks, no
/// `-shm`), which is right for a file no one writes (a backup; never the live archive).
async fn open_file_read_only(path: &Path) -> sqlx::Result<sqlx::SqliteConnection> {
    use sqlx::ConnectOptions;
    SqliteConnectOptions::new().filename(path).read_only(true).immutable(true).connect().await
}

/// Backs the archive in `dir` up into the new file `dest`: `VACUUM INTO` on a read-only connection
/// to `dir/archive.sqlite`, which copies one consistent snapshot (a read transaction in WAL mode:
/// the server goes on writing, and nothing it commits later is in the copy) into a compact
/// single-file database. It needs no lock on the data folder, so it runs beside a serving
/// `muscle-lab`. It writes `dest.partial` and renames it once complete and fsynced, so `dest` is
/// never half a file; it refuses an existing `dest` (or `dest.partial`: a backup under way or one
/// that crashed) and a folder without an archive ([`Unusable`]).
pub async fn backup(dir: &Path, dest: &Path) -> anyhow::Result<BackupDone> {
    use anyhow::Context;
    use sqlx::{ConnectOptions, Connection};
    use std::os::unix::fs::OpenOptionsExt;
    let source = dir.join("archive.sqlite");
    if !source.is_file() {
        return Err(Unusable(format!("no archive {} to back up", source.display())).into());
    }
    if dest.symlink_metadata().is_ok() {
        return Err(Unusable(format!("{} exists; a backup never replaces a file", dest.display())).into());
    }
    let partial = with_suffix(dest, ".partial");
    // An empty file VACUUM INTO fills (it accepts one), made owner-only: it holds the lab's data.
    match std::fs::OpenOptions::new().write(true).create_new(true).mode(0o600).open(&partial) {
        Ok(_) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
            return Err(Unusable(format!(
                "{} exists: another backup to {} is under way, or one was interrupted (remove it then)",
                partial.display(),
                dest.display()
            ))
            .into());
        }
        Err(e) => return Err(e).with_context(|| format!("creating {}", partial.display())),
    }
    let written = async {
        // Read-only, no journal-mode change, no migration: this connection writes nothing to the
        // archive. The busy timeout rides over a writer's momentary lock (a checkpoint, recovery).
        let mut conn = SqliteConnectOptions::new()
            .filename(&source)
            .read_only(true)
            .busy_timeout(std::time::Duration::from_secs(30))
            .connect()
            .await
            .with_context(|| format!("opening {}", source.display()))?;
        let into = partial.to_str().with_context(|| format!("{} is not UTF-8", partial.display()))?;
        sqlx::query("VACUUM INTO ?")
            .bind(into)
            .execute(&mut conn)
            .await
            .with_context(|| format!("VACUUM INTO {}", partial.display()))?;
        conn.close().await?;
        std::fs::File::open(&partial)
            .and_then(|f| f.sync_all())
            .with_context(|| format!("fsyncing {}", partial.display()))?;
        let mut copy = open_file_read_only(&partial).await.with_context(|| format!("opening {}", partial.display()))?;
        let runs: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM runs")
            .fetch_one(&mut copy)
            .await
            .with_context(|| format!("counting the runs in {}", partial.display()))?;
        copy.close().await?;
        if dest.symlink_metadata().is_ok() {
            return Err(Unusable(format!("{} appeared during the backup; it is left alone", dest.display())).into());
        }
        std::fs::rename(&partial, dest)
            .with_context(|| format!("renaming {} to {}", partial.display(), dest.display()))?;
        sync_dir(dest.parent().unwrap_or(Path::new(".")))
            .with_context(|| format!("fsyncing {}'s folder", dest.display()))?;
        let bytes = std::fs::metadata(dest).with_context(|| format!("reading {}", dest.display()))?.len();
        anyhow::Ok(BackupDone { bytes, runs })
    }
    .await;
    if written.is_err() {
        // Our own unfinished file (never `dest`).
        let _ = std::fs::remove_file(&partial);
    }
    written
}

/// Checks that `src` is an archive a server can open: a single-file SQLite database (no
/// write-ahead log beside it, which a plain copy would lose) whose `PRAGMA integrity_check` is `ok`
/// and which has the archive's tables (`runs`, `_sqlx_migrations`). Returns its run count; any
/// failure is [`Unusable`]. It opens `src` immutable and read-only: nothing is written beside it.
pub async fn check_backup(src: &Path) -> Result<i64, Unusable> {
    use sqlx::Connection;
    let unusable = |why: String| Unusable(format!("{} is not a Muscle Lab archive: {why}", src.display()));
    match std::fs::metadata(src) {
        Ok(m) if m.is_file() => {}
        Ok(_) => return Err(unusable("not a file".into())),
        Err(e) => return Err(Unusable(format!("{}: {e}", src.display()))),
    }
    let wal = with_suffix(src, "-wal");
    if std::fs::metadata(&wal).is_ok_and(|m| m.len() > 0) {
        return Err(Unusable(format!(
            "{} has a write-ahead log beside it ({}): it is a live archive or was not closed; make a backup of it \
             with `muscle-lab --data-dir DIR backup DEST`",
            src.display(),
            wal.display()
        )));
    }
    let mut conn = open_file_read_only(src).await.map_err(|e| unusable(e.to_string()))?;
    let checked = async {
        let verdict: Vec<String> = sqlx::query_scalar("PRAGMA integrity_check").fetch_all(&mut conn).await?;
        if verdict != ["ok"] {
            return Ok(Err(unusable(format!("integrity_check says {}", verdict.join("; ")))));
        }
        for table in ["runs", "_sqlx_migrations"] {
            let found: i64 =
                sqlx::query_scalar("SELECT COUNT(*) FROM sqlite_schema WHERE type = 'table' AND name = $1")
                    .bind(table)
                    .fetch_one(&mut conn)
                    .await?;
            if found == 0 {
                return Ok(Err(unusable(format!("it has no table {table}"))));
            }
        }
        let runs: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM runs").fetch_one(&mut conn).await?;
        sqlx::Result::Ok(Ok(runs))
    }
    .await;
    let _ = conn.close().await;
    checked.map_err(|e: sqlx::Error| unusable(e.to_string()))?
}

/// What [`restore`] did.
#[derive(Debug, Clone, Serialize)]
pub struct RestoreDone {
    pub runs: i64,
    /// Where the archive it replaced went (with `--force`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub previous: Option<std::path::PathBuf>,
}

/// Restores the backup `src` as `dir/archive.sqlite`. `src` is checked first ([`check_backup`], so a
/// refused one leaves the folder as it was), then `lock` takes the data folder's lock, held until
/// the end (no server may run on it); an archive already there (or a
/// `-wal`/`-shm` of one) is refused unless `force`, and then moved aside, never deleted, to
/// `archive.sqlite.before-restore-<unix_time>` with its `-wal` and `-shm` renamed alike (so SQLite
/// still opens it whole). The copy goes to `archive.sqlite.partial`, is fsynced and renamed; the next
/// server start migrates an older backup as usual.
pub async fn restore<Lock>(
    dir: &Path,
    src: &Path,
    force: bool,
    unix_time: u64,
    lock: impl FnOnce() -> anyhow::Result<Lock>,
) -> anyhow::Result<RestoreDone> {
    use anyhow::Context;
    use std::os::unix::fs::PermissionsExt;
    let runs = check_backup(src).await?;
    let _lock = lock()?;
    let target = dir.join("archive.sqlite");
    let companions = ["", "-wal", "-shm"];
    let present: Vec<&str> =
        companions.iter().copied().filter(|s| with_suffix(&target, s).symlink_metadata().is_ok()).collect();
    if !present.is_empty() && !force {
        return Err(Unusable(format!(
            "{} already holds an archive ({}); restore replaces it only with --force, which keeps it as \
             archive.sqlite.before-restore-<unix time>",
            dir.display(),
            present.iter().map(|s| format!("archive.sqlite{s}")).collect::<Vec<_>>().join(", ")
        ))
        .into());
    }
    std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700))
        .with_context(|| format!("making {} owner-only", dir.display()))?;
    let partial = dir.join("archive.sqlite.partial");
    let copied = (|| {
        std::fs::copy(src, &partial).with_context(|| format!("copying {} to {}", src.display(), partial.display()))?;
        std::fs::set_permissions(&partial, std::fs::Permissions::from_mode(0o600))?;
        std::fs::File::open(&partial)?.sync_all().with_context(|| format!("fsyncing {}", partial.display()))
    })();
    if let Err(e) = copied {
        let _ = std::fs::remove_file(&partial);
        return Err(e);
    }
    let mut previous = None;
    if !present.is_empty() {
        let aside = dir.join(format!("archive.sqlite.before-restore-{unix_time}"));
        anyhow::ensure!(
            companions.iter().all(|s| with_suffix(&aside, s).symlink_metadata().is_err()),
            "{} exists already; try again in a second",
            aside.display()
        );
        for suffix in present {
            let (from, to) = (with_suffix(&target, suffix), with_suffix(&aside, suffix));
            std::fs::rename(&from, &to).with_context(|| format!("moving {} to {}", from.display(), to.display()))?;
        }
        previous = Some(aside);
    }
    std::fs::rename(&partial, &target)
        .with_context(|| format!("renaming {} to {}", partial.display(), target.display()))?;
    sync_dir(dir).with_context(|| format!("fsyncing {}", dir.display()))?;
    Ok(RestoreDone { runs, previous })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_round_trip_bit_for_bit() {
        let samples: Vec<Sample> = (0..37)
            .map(|i| Sample {
                seq: 100 + i,
                t_s: i as f64 * 1e-3,
                theta_rad: (i as f64).sin(),
                u_ff_pa: -1.5e-300,
                ..Sample::default()
            })
            .collect();
        let data = encode_chunk(&samples);
        assert_eq!(decode_chunk(&data, samples.len()).unwrap(), samples);
        assert!(decode_chunk(&data, samples.len() + 1).is_none());
        // The layout archives already hold: little-endian f64 columns in `fields` order.
        let at = |column: usize, i: usize| f64::from_le_bytes(data[(column * 37 + i) * 8..][..8].try_into().unwrap());
        assert_eq!((at(0, 5), at(2, 7), at(13, 36)), (samples[5].t_s, samples[7].theta_rad, 136.0));
    }

    /// The tag filter matches whole tags only, case and all, whatever characters they hold: the
    /// substring test that rules runs out first never lets a near miss through.
    #[tokio::test]
    async fn the_tag_filter_matches_whole_tags_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let archive = Archive::open(dir.path()).await.unwrap();
        let spec = serde_json::json!({});
        let tags = ["sweep-42", "sweep-4", "Sweep-42", "a\"b", "50%_off", "xzy", "x_y", "back\\slash"];
        let mut ids = Vec::new();
        for tag in tags {
            let run = NewRun {
                rig: None,
                muscle: "rub-125",
                mode: "simulate",
                spec: &spec,
                controller_kind: None,
                reference_kind: "step",
                rate_hz: 1000.0,
                status: RunStatus::Completed,
                batch_id: None,
                launched_by: None,
                queue_item: None,
                core_version: None,
                rig_file_sha256: None,
            };
            let id = archive.create_run(run).await.unwrap();
            assert!(archive.update_notes_tags(id, None, Some(&[tag.to_string(), "other".to_string()])).await.unwrap());
            ids.push(id);
        }
        for (i, tag) in tags.iter().enumerate() {
            let filter = RunFilter { tag: Some(tag.to_string()), limit: 100, ..RunFilter::default() };
            let (found, total) = archive.runs(&filter).await.unwrap();
            assert_eq!((found.iter().map(|r| r.id).collect::<Vec<_>>(), total), (vec![ids[i]], 1), "tag {tag}");
        }
        for near_miss in ["sweep", "weep-42", "x", "%", "_"] {
            let filter = RunFilter { tag: Some(near_miss.to_string()), limit: 100, ..RunFilter::default() };
            assert_eq!(archive.runs(&filter).await.unwrap().1, 0, "tag {near_miss}");
        }
    }

    /// A chunk cut short reads back as [`Damaged`] (never as the run's end), is found before a
    /// download starts and by the check, and a run left running with it is still closed at start.
    #[tokio::test]
    async fn a_chunk_of_the_wrong_size_is_damage_everywhere_it_is_read() {
        let dir = tempfile::tempdir().unwrap();
        let archive = Archive::open(dir.path()).await.unwrap();
        let spec = serde_json::json!({});
        let run = NewRun {
            rig: None,
            muscle: "rub-125",
            mode: "simulate",
            spec: &spec,
            controller_kind: None,
            reference_kind: "step",
            rate_hz: 1000.0,
            status: RunStatus::Running,
            batch_id: None,
            launched_by: None,
            queue_item: None,
            core_version: None,
            rig_file_sha256: None,
        };
        let id = archive.create_run(run).await.unwrap();
        let samples: Vec<Sample> =
            (0..2500).map(|i| Sample { seq: i, t_s: i as f64 * 1e-3, ..Sample::default() }).collect();
        archive.append_samples(id, &samples).await.unwrap();
        assert!(archive.verify_chunks(id, i64::MIN, i64::MAX).await.is_ok());
        assert!(check(dir.path()).await.unwrap().ok);
        sqlx::query("UPDATE sample_chunks SET data = substr(data, 1, 800) WHERE run_id = $1 AND first_seq = 1000")
            .bind(id)
            .execute(&archive.pool)
            .await
            .unwrap();
        let first = archive.sample_chunk_after(id, -1).await.unwrap().unwrap();
        assert_eq!(first.len(), 1000, "the chunk before the damage reads as ever");
        let e = archive.sample_chunk_after(id, 999).await.unwrap_err();
        let why = damage(&e).expect("damage");
        assert!(why.contains(&format!("run {id}")) && why.contains("800 bytes"), "{why}");
        assert!(archive.verify_chunks(id, 0, 999).await.is_ok(), "the span before it is sound");
        let e = archive.verify_chunks(id, 0, i64::MAX).await.unwrap_err();
        assert!(damage(&e).is_some_and(|w| w.contains("sample 1000")), "{e}");
        let report = check(dir.path()).await.unwrap();
        assert!(!report.ok && report.problems.len() == 1, "{report:?}");
        assert!(report.problems[0].contains("the chunk from sample 1000 is 800 bytes"), "{report:?}");
        assert_eq!(archive.interrupt_leftovers().await.unwrap(), 1);
        let missing = check(&dir.path().join("nowhere")).await.unwrap();
        assert!(!missing.ok && missing.problems[0].starts_with("no archive"), "{missing:?}");
        // Bytes overwritten in place at the right length: the sample numbers no longer follow the
        // chunk's first one, and the chunk is damage rather than samples a reader would follow back.
        let mut data: Vec<u8> =
            sqlx::query_scalar("SELECT data FROM sample_chunks WHERE run_id = $1 AND first_seq = 0")
                .bind(id)
                .fetch_one(&archive.pool)
                .await
                .unwrap();
        let last_seq_at = data.len() - 8;
        data[last_seq_at..].copy_from_slice(&[0xa5; 8]);
        sqlx::query("UPDATE sample_chunks SET data = $1 WHERE run_id = $2 AND first_seq = 0")
            .bind(data)
            .bind(id)
            .execute(&archive.pool)
            .await
            .unwrap();
        let e = archive.sample_chunk_after(id, -1).await.unwrap_err();
        let why = damage(&e).expect("damage");
        assert!(why.contains("the chunk from sample 0 holds sample number 0 at its place 999"), "{why}");
    }

    /// The rescue server's archive never migrates: one whose schema lacks a migration this build
    /// needs is refused, naming it, and left as it was; a current one opens and refuses writes.
    #[tokio::test]
    async fn read_only_refuses_an_older_schema_and_never_writes() {
        let dir = tempfile::tempdir().unwrap();
        let missing = Archive::open_read_only(dir.path()).await.err().expect("no archive: refused");
        assert!(missing.downcast_ref::<Unusable>().is_some(), "{missing:#}");
        let archive = Archive::open(dir.path()).await.unwrap();
        archive.checkpoint_and_close().await.unwrap();
        let rescue = Archive::open_read_only(dir.path()).await.unwrap();
        let write = sqlx::query("UPDATE runs SET notes = 'x'").execute(&rescue.pool).await;
        assert!(write.is_err(), "a read-only archive refuses writes");
        rescue.pool.close().await;
        let archive = Archive::open(dir.path()).await.unwrap();
        sqlx::query("DELETE FROM _sqlx_migrations WHERE version = 9").execute(&archive.pool).await.unwrap();
        archive.checkpoint_and_close().await.unwrap();
        let refused = Archive::open_read_only(dir.path()).await.err().expect("an older schema: refused");
        let said = refused.downcast_ref::<Unusable>().map(|u| u.0.clone()).unwrap_or_else(|| format!("{refused:#}"));
        assert!(said.contains("older than this muscle-lab needs") && said.contains("9 estop"), "{said}");
    }

    /// A file that is not SQLite at all is damage too: the start refuses it with the way out, and
    /// the check says so; an empty file (a fresh start) passes.
    #[tokio::test]
    async fn a_file_that_is_not_a_database_is_refused_at_start() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("archive.sqlite"), "").unwrap();
        check_at_start(dir.path(), false).await.unwrap();
        std::fs::write(dir.path().join("archive.sqlite"), vec![0x5a; 8192]).unwrap();
        let refused = check_at_start(dir.path(), false).await.unwrap_err();
        let said = refused.downcast_ref::<Unusable>().map(|u| u.0.clone()).unwrap_or_else(|| format!("{refused:#}"));
        assert!(said.contains("is damaged") && said.contains("--read-only"), "{said}");
        assert!(check_at_start(dir.path(), true).await.is_ok(), "the rescue server only warns");
        let report = check(dir.path()).await.unwrap();
        assert!(!report.ok && report.problems[0].contains("not a database"), "{report:?}");
    }

    /// `--force` keeps the archive it replaces, with its write-ahead log, under one new name; a
    /// leftover `DEST.partial` is refused rather than deleted.
    #[tokio::test]
    async fn a_forced_restore_moves_the_old_archive_and_its_log_aside_and_a_backup_never_clobbers() {
        let dir = tempfile::tempdir().unwrap();
        let (data, other) = (dir.path().join("data"), dir.path().join("other"));
        let archive = Archive::open(&data).await.unwrap();
        let spec = serde_json::json!({});
        let run = NewRun {
            rig: None,
            muscle: "rub-125",
            mode: "simulate",
            spec: &spec,
            controller_kind: None,
            reference_kind: "step",
            rate_hz: 1000.0,
            status: RunStatus::Completed,
            batch_id: None,
            launched_by: None,
            queue_item: None,
            core_version: None,
            rig_file_sha256: None,
        };
        archive.create_run(run).await.unwrap();
        let dest = dir.path().join("backup.sqlite");
        assert_eq!(backup(&data, &dest).await.unwrap().runs, 1);
        assert!(backup(&data, &dest).await.unwrap_err().downcast_ref::<Unusable>().is_some());
        std::fs::write(with_suffix(&dir.path().join("b2"), ".partial"), "").unwrap();
        let refused = backup(&data, &dir.path().join("b2")).await.unwrap_err();
        assert!(refused.downcast_ref::<Unusable>().is_some(), "{refused:#}");
        assert!(!dir.path().join("b2").exists());

        // Left open, as a crashed server leaves it: its -wal and -shm are there too.
        let _open = Archive::open(&other).await.unwrap();
        let no_lock = || anyhow::Ok(());
        let refused = restore(&other, &dest, false, 7, no_lock).await.unwrap_err();
        assert!(refused.downcast_ref::<Unusable>().is_some(), "{refused:#}");
        let present: Vec<bool> =
            ["", "-wal", "-shm"].iter().map(|s| with_suffix(&other.join("archive.sqlite"), s).exists()).collect();
        assert_eq!(present, [true, true, true]);
        let done = restore(&other, &dest, true, 7, no_lock).await.unwrap();
        assert_eq!(done.runs, 1);
        let aside = other.join("archive.sqlite.before-restore-7");
        assert_eq!(done.previous.as_deref(), Some(aside.as_path()));
        for (suffix, was) in ["", "-wal", "-shm"].iter().zip(present) {
            assert_eq!(with_suffix(&aside, suffix).exists(), was, "{suffix}");
        }
        assert!(!other.join("archive.sqlite-wal").exists() && !other.join("archive.sqlite.partial").exists());
        assert_eq!(check_backup(&other.join("archive.sqlite")).await.unwrap(), 1);
    }
}
