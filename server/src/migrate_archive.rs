//! `muscle-lab migrate-archive --from DIR --to postgres://…`: copies a data folder's SQLite archive
//! into a PostgreSQL archive, keeping every id, then proves the copy.
//!
//! The source is opened read-only (nothing in it is written, not even its journal mode) and must
//! have every migration this build has; the target is opened, and migrated, as a server opens it
//! ([`Archive::open_postgres`]). Before anything is written, the target's rows under the source's
//! ids are compared with the source's (a run's creation time and muscle, a user's name, ...): rows
//! of another archive under the same ids refuse the copy ([`Unusable`], exit code 2).
//!
//! The tables are copied in foreign-key order, each in batches that commit as they go; a row whose
//! key the target already holds is skipped (`ON CONFLICT DO NOTHING`), and a run's sample chunks
//! are copied by `(run_id, first_seq)`, so a copy that was killed continues where it stopped when
//! run again, and a second run copies nothing. Until a copy has printed its line, the target is not
//! whole (a killed copy's runs may lack samples): serve it only then. The audit retention cutoff
//! and the authority epoch take the later (greater) of the two; sign-in sessions are not copied
//! (people sign in again). Afterwards each identity restarts above the copied ids, and the copy is
//! verified: every table holds each of the source's keys, and every run's samples hash (SHA-256
//! over its chunks in `first_seq` order) the same on both sides.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use futures_util::TryStreamExt;
use sha2::{Digest, Sha256};
use sqlx::{Connection, Row};

use muscle_lab::archive::{Archive, Unusable};
use muscle_lab::db::{Engine, Native, redacted};

/// A table the copy knows: its primary key, and the columns that tell one archive's row from
/// another's under the same key (never edited once written).
struct Table {
    name: &'static str,
    key: &'static str,
    identity: &'static [&'static str],
}

/// Every table of the archive but sign-in sessions, parents before children (`runs.queue_item`
/// refers to `queue_items`, `queue_items.batch_id` to `batches`, `sign_in_codes` to `users`).
const TABLES: &[Table] = &[
    Table { name: "batches", key: "id", identity: &["created_at"] },
    Table { name: "queue_items", key: "id", identity: &["created_at", "rig"] },
    Table { name: "runs", key: "id", identity: &["created_at", "muscle"] },
    Table { name: "sample_chunks", key: "", identity: &[] },
    Table { name: "events", key: "id", identity: &["at", "kind"] },
    Table { name: "rig_parameters", key: "rig", identity: &[] },
    Table { name: "users", key: "id", identity: &["name", "created_at"] },
    Table { name: "api_tokens", key: "id", identity: &["secret_sha256"] },
    Table { name: "sign_in_codes", key: "code_sha256", identity: &["user_id"] },
    Table { name: "audit", key: "id", identity: &["at", "action"] },
    Table { name: "audit_retention", key: "id", identity: &[] },
    Table { name: "queue_state", key: "rig", identity: &[] },
    Table { name: "authority_epoch", key: "id", identity: &[] },
];

/// Tables of the source that are not copied, and why.
const NOT_COPIED: &[(&str, &str)] = &[
    ("tower_sessions", "sign-in sessions: people sign in again"),
    ("rig_owners", "which server drives each rig: each server names itself when it starts on the new archive"),
    ("sim_jobs", "PostgreSQL's simulation jobs: a SQLite archive's batches ran in its server and left none"),
];

/// Rows of a table per batch (one statement, committed on its own).
const ROWS_PER_BATCH: i64 = 500;
/// Sample bytes per batch of chunks (one transaction): a few of the ~112 kB chunks.
const CHUNK_BYTES_PER_BATCH: i64 = 8 << 20;

/// Chunks per batch at most (PostgreSQL takes at most 65535 parameters a statement; a chunk has 4).
const CHUNKS_PER_BATCH: usize = 2_000;

/// A hidden switch for the tests of a resumed copy: after this many batches that wrote rows, the
/// copy says so on stderr and waits forever, to be killed there.
const STALL_VARIABLE: &str = "MUSCLE_LAB_MIGRATE_STALL_AFTER_BATCHES";

/// What a finished copy prints (one JSON line).
#[derive(Debug, serde::Serialize)]
pub struct Migrated {
    /// The source archive file.
    pub from: PathBuf,
    /// The target, its password redacted.
    pub to: String,
    /// The source's runs, each verified.
    pub runs: i64,
    /// Rows newly copied by this run, by table.
    pub copied: BTreeMap<&'static str, u64>,
    /// Rows the target already held, by table.
    pub skipped: BTreeMap<&'static str, u64>,
    /// The source's sample bytes (every run's chunks), verified.
    pub bytes: i64,
    /// Sample bytes this run copied.
    pub bytes_copied: i64,
    /// The source's tables that are not copied, and why.
    pub not_copied: BTreeMap<&'static str, &'static str>,
    pub seconds: f64,
    pub verified: bool,
}

/// One column's value on its way from SQLite to PostgreSQL, typed as the target's column is.
enum Value {
    Int(Option<i64>),
    Real(Option<f64>),
    Text(Option<String>),
    Bytes(Option<Vec<u8>>),
}

/// A PostgreSQL column's type, as far as the copy cares.
#[derive(Clone, Copy)]
enum Kind {
    Int,
    Real,
    Text,
    Bytes,
}

/// Copies the archive of the data folder `from` into the PostgreSQL database `to`, then verifies it.
pub async fn migrate(from: &Path, to: &str) -> anyhow::Result<Migrated> {
    let start = Instant::now();
    let named = redacted(to);
    if Engine::of_url(to) != Some(Engine::Postgres) {
        return Err(Unusable(format!(
            "--to takes a PostgreSQL URL (postgres://USER@HOST:PORT/DATABASE), not {named:?}"
        ))
        .into());
    }
    let path = from.join("archive.sqlite");
    if !path.is_file() {
        return Err(Unusable(format!("no archive {} to migrate", path.display())).into());
    }
    // Held to the end: a server starting on the folder meanwhile is refused.
    let _lock = no_server_on(from)?;
    let mut source = open_source(&path).await?;
    let scratch = tempfile_dir()?;
    let target = Archive::open_postgres(to, &scratch).await.with_context(|| format!("opening {named}"));
    let _ = std::fs::remove_dir_all(&scratch);
    let target = target?;
    let Native::Postgres(pg) = target.native.clone() else {
        anyhow::bail!("{named} did not open as PostgreSQL");
    };
    let mut copy = Copy { source: &mut source, pg: &pg, named: &named, batches: 0, stall_after: stall_after() };
    let columns = copy.columns().await?;
    copy.refuse_another_archive().await?;
    let mut copied = BTreeMap::new();
    let mut skipped = BTreeMap::new();
    let mut bytes_copied = 0;
    for table in TABLES {
        let (new, old) = match table.name {
            "sample_chunks" => {
                let (new, old, bytes) = copy.chunks().await?;
                bytes_copied = bytes;
                (new, old)
            }
            "audit_retention" => copy.audit_retention().await?,
            "authority_epoch" => copy.authority_epoch().await?,
            _ => copy.rows(table, &columns[table.name]).await?,
        };
        tracing::info!(table = table.name, copied = new, skipped = old, "migrate-archive copied a table");
        copied.insert(table.name, new);
        skipped.insert(table.name, old);
    }
    copy.restart_identities().await?;
    let (runs, bytes) = copy.verify().await?;
    target.pool.close().await;
    target.native.close().await;
    let _ = source.close().await;
    Ok(Migrated {
        from: path,
        to: named,
        runs,
        copied,
        skipped,
        bytes,
        bytes_copied,
        not_copied: NOT_COPIED.iter().copied().collect(),
        seconds: start.elapsed().as_secs_f64(),
        verified: true,
    })
}

/// A shared lock on the folder's `lock` (a server holds it exclusively while it serves), so that
/// the copy reads an archive nobody writes.
fn no_server_on(dir: &Path) -> anyhow::Result<Option<std::fs::File>> {
    let path = dir.join("lock");
    let file = match std::fs::File::open(&path) {
        Ok(file) => file,
        // No server ever ran here (a backup's folder, say), or the lock is not ours to read.
        Err(_) => return Ok(None),
    };
    match file.try_lock_shared() {
        Ok(()) => Ok(Some(file)),
        Err(std::fs::TryLockError::WouldBlock) => {
            let pid = std::fs::read_to_string(&path).unwrap_or_default();
            let pid = pid.trim().parse::<u32>().map_or("unknown".to_string(), |p| p.to_string());
            Err(Unusable(format!(
                "a muscle-lab server (pid {pid}) serves {}: stop it before migrating its archive",
                dir.display()
            ))
            .into())
        }
        Err(std::fs::TryLockError::Error(e)) => Err(e).with_context(|| format!("locking {}", path.display())),
    }
}

/// The source on a read-only connection (no journal-mode change, nothing created), refused
/// unless its schema has every migration this build has, and no table this copy does not know.
async fn open_source(path: &Path) -> anyhow::Result<sqlx::SqliteConnection> {
    use sqlx::ConnectOptions;
    let mut conn = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(path)
        .read_only(true)
        .busy_timeout(std::time::Duration::from_secs(30))
        .connect()
        .await
        .with_context(|| format!("opening {} read-only", path.display()))?;
    let applied: Vec<i64> = sqlx::query_scalar("SELECT version FROM _sqlx_migrations WHERE success = 1")
        .fetch_all(&mut conn)
        .await
        .with_context(|| format!("reading the schema version of {}", path.display()))?;
    let known = sqlx::migrate!("../migrations");
    let missing: Vec<String> = known
        .iter()
        .filter(|m| !m.migration_type.is_down_migration() && !applied.contains(&m.version))
        .map(|m| format!("{} {}", m.version, m.description))
        .collect();
    if !missing.is_empty() {
        return Err(Unusable(format!(
            "{}'s schema is older than this muscle-lab's (migrations not applied: {}); migrate-archive never writes \
             its source: start this muscle-lab on the folder once (it migrates the archive), then migrate it",
            path.display(),
            missing.join(", ")
        ))
        .into());
    }
    let newer: Vec<i64> = applied.iter().copied().filter(|v| !known.iter().any(|m| m.version == *v)).collect();
    if !newer.is_empty() {
        return Err(Unusable(format!(
            "{} was migrated by a newer muscle-lab (migrations {newer:?}); migrate it with that one",
            path.display()
        ))
        .into());
    }
    let tables: Vec<String> = sqlx::query_scalar(
        "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%' AND name != '_sqlx_migrations'",
    )
    .fetch_all(&mut conn)
    .await?;
    let unknown: Vec<&String> = tables
        .iter()
        .filter(|t| !TABLES.iter().any(|k| k.name == *t) && !NOT_COPIED.iter().any(|(n, _)| n == t))
        .collect();
    anyhow::ensure!(unknown.is_empty(), "{} has tables migrate-archive does not know: {unknown:?}", path.display());
    Ok(conn)
}

/// A scratch folder for the target archive's own files (it keeps none the copy needs).
fn tempfile_dir() -> anyhow::Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("muscle-lab-migrate-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}

fn stall_after() -> Option<u64> {
    std::env::var(STALL_VARIABLE).ok().and_then(|v| v.parse().ok())
}

/// `name` quoted as an identifier (both engines read double quotes).
fn quoted(name: &str) -> String {
    format!("\"{}\"", name.replace('"', "\"\""))
}

/// The SQL of a row's identity as one text, the same on both engines.
fn identity_sql(columns: &[&str]) -> String {
    if columns.is_empty() {
        return "''".to_string();
    }
    let parts: Vec<String> = columns.iter().map(|c| format!("COALESCE(CAST({} AS TEXT), '')", quoted(c))).collect();
    parts.join(" || '|' || ")
}

/// One copy in progress.
struct Copy<'a> {
    source: &'a mut sqlx::SqliteConnection,
    pg: &'a sqlx::PgPool,
    named: &'a str,
    /// Batches that wrote rows, for the stall switch.
    batches: u64,
    stall_after: Option<u64>,
}

impl Copy<'_> {
    /// Each table's columns, in the target's order, with the target's types; refused when the two
    /// sides' columns differ (a schema this build does not hold the same).
    async fn columns(&mut self) -> anyhow::Result<HashMap<&'static str, Vec<(String, Kind)>>> {
        let mut all = HashMap::new();
        for table in TABLES {
            let rows = sqlx::query(
                "SELECT column_name::text, data_type::text FROM information_schema.columns
                 WHERE table_schema = current_schema() AND table_name = $1 ORDER BY ordinal_position",
            )
            .bind(table.name)
            .fetch_all(self.pg)
            .await
            .with_context(|| format!("reading {}'s columns in {}", table.name, self.named))?;
            let mut target = Vec::new();
            for row in rows {
                let (name, kind): (String, String) = (row.get(0), row.get(1));
                let kind = match kind.as_str() {
                    "bigint" | "integer" | "smallint" => Kind::Int,
                    "double precision" | "real" => Kind::Real,
                    "text" | "character varying" => Kind::Text,
                    "bytea" => Kind::Bytes,
                    other => anyhow::bail!(
                        "{}.{name} in {} has a type the copy does not know: {other}",
                        table.name,
                        self.named
                    ),
                };
                target.push((name, kind));
            }
            let mut source: Vec<String> = sqlx::query_scalar("SELECT name FROM pragma_table_info($1)")
                .bind(table.name)
                .fetch_all(&mut *self.source)
                .await?;
            let mut names: Vec<String> = target.iter().map(|(n, _)| n.clone()).collect();
            source.sort();
            names.sort();
            anyhow::ensure!(
                source == names,
                "table {}'s columns differ: the SQLite archive has {source:?}, {} has {names:?}",
                table.name,
                self.named
            );
            all.insert(table.name, target);
        }
        Ok(all)
    }

    /// Refuses (before anything is written) a target holding other rows under the source's keys:
    /// another archive's runs, a user of the same name under another id.
    async fn refuse_another_archive(&mut self) -> anyhow::Result<()> {
        let mut clashes = Vec::new();
        for table in TABLES.iter().filter(|t| !t.identity.is_empty()) {
            let sql = format!(
                "SELECT CAST({key} AS TEXT), {identity} FROM {name}",
                key = quoted(table.key),
                identity = identity_sql(table.identity),
                name = table.name
            );
            let theirs: HashMap<String, String> = sqlx::query_as(sqlx::AssertSqlSafe(sql.clone()))
                .fetch_all(self.pg)
                .await
                .with_context(|| format!("reading {}'s {}", self.named, table.name))?
                .into_iter()
                .collect();
            if theirs.is_empty() {
                continue;
            }
            let mut ours = sqlx::query_as::<_, (String, String)>(sqlx::AssertSqlSafe(sql)).fetch(&mut *self.source);
            while let Some((key, identity)) = ours.try_next().await? {
                match theirs.get(&key) {
                    Some(other) if *other != identity => {
                        clashes.push(format!(
                            "{} {} {key} is {other:?} there but {identity:?} here",
                            table.name, table.key
                        ));
                    }
                    _ => {}
                }
            }
        }
        // Unique besides the id: a name (a token's secret) under another id would be skipped.
        for (table, unique) in [("users", "name"), ("api_tokens", "secret_sha256")] {
            let sql = format!("SELECT {unique}, id FROM {table}");
            let theirs: HashMap<String, i64> =
                sqlx::query_as(sqlx::AssertSqlSafe(sql.clone())).fetch_all(self.pg).await?.into_iter().collect();
            let ours: Vec<(String, i64)> =
                sqlx::query_as(sqlx::AssertSqlSafe(sql)).fetch_all(&mut *self.source).await?;
            for (value, id) in ours {
                if let Some(other) = theirs.get(&value).filter(|other| **other != id) {
                    let shown = if unique == "name" { value.clone() } else { "(a secret)".to_string() };
                    clashes.push(format!("{table} {unique} {shown} is id {other} there but id {id} here"));
                }
            }
        }
        if clashes.is_empty() {
            return Ok(());
        }
        let count = clashes.len();
        clashes.truncate(5);
        Err(Unusable(format!(
            "{} holds another archive's rows under this archive's ids ({count} clash(es), e.g. {}); nothing was copied: \
             migrate into an empty database, or into the one an earlier migrate-archive of this folder filled",
            self.named,
            clashes.join("; ")
        ))
        .into())
    }

    /// After each batch that wrote: the tests' stall switch.
    async fn wrote_a_batch(&mut self) {
        self.batches += 1;
        if self.stall_after.is_some_and(|n| self.batches >= n) {
            eprintln!("migrate-archive: stalling after {} batches ({STALL_VARIABLE})", self.batches);
            std::future::pending::<()>().await;
        }
    }

    /// Copies a table's rows in key order, a batch at a time; (copied, skipped).
    async fn rows(&mut self, table: &Table, columns: &[(String, Kind)]) -> anyhow::Result<(u64, u64)> {
        let list: Vec<String> = columns.iter().map(|(n, _)| quoted(n)).collect();
        let list = list.join(", ");
        let key = quoted(table.key);
        let key_at = columns.iter().position(|(n, _)| n == table.key).context("the key is a column")?;
        let (mut copied, mut skipped) = (0, 0);
        let mut after: Option<Value> = None;
        loop {
            let mut select = format!("SELECT {list} FROM {} ", table.name);
            if after.is_some() {
                select.push_str(&format!("WHERE {key} > $1 "));
            }
            select.push_str(&format!("ORDER BY {key} LIMIT {ROWS_PER_BATCH}"));
            let mut query = sqlx::query(sqlx::AssertSqlSafe(select));
            query = match &after {
                Some(Value::Int(v)) => query.bind(*v),
                Some(Value::Text(v)) => query.bind(v.clone()),
                Some(_) => anyhow::bail!("{}'s key is neither an integer nor text", table.name),
                None => query,
            };
            let rows = query
                .fetch_all(&mut *self.source)
                .await
                .with_context(|| format!("reading {} from the SQLite archive", table.name))?;
            if rows.is_empty() {
                return Ok((copied, skipped));
            }
            let mut values: Vec<Vec<Value>> = Vec::with_capacity(rows.len());
            for row in &rows {
                let mut one = Vec::with_capacity(columns.len());
                for (i, (name, kind)) in columns.iter().enumerate() {
                    let read = |e: sqlx::Error| anyhow::anyhow!("reading {}.{name}: {e}", table.name);
                    // Unchecked: SQLite's column types are affinities; the target's type decides.
                    one.push(match kind {
                        Kind::Int => Value::Int(row.try_get_unchecked(i).map_err(read)?),
                        Kind::Real => Value::Real(row.try_get_unchecked(i).map_err(read)?),
                        Kind::Text => Value::Text(row.try_get_unchecked(i).map_err(read)?),
                        Kind::Bytes => Value::Bytes(row.try_get_unchecked(i).map_err(read)?),
                    });
                }
                values.push(one);
            }
            let last = values.last().map(|row| match &row[key_at] {
                Value::Int(v) => Value::Int(*v),
                Value::Text(v) => Value::Text(v.clone()),
                Value::Real(v) => Value::Real(*v),
                Value::Bytes(v) => Value::Bytes(v.clone()),
            });
            let count = values.len() as u64;
            let mut insert = sqlx::QueryBuilder::<sqlx::Postgres>::new(format!("INSERT INTO {} ({list}) ", table.name));
            insert.push_values(values, |mut b, row| {
                for value in row {
                    match value {
                        Value::Int(v) => b.push_bind(v),
                        Value::Real(v) => b.push_bind(v),
                        Value::Text(v) => b.push_bind(v),
                        Value::Bytes(v) => b.push_bind(v),
                    };
                }
            });
            insert.push(" ON CONFLICT DO NOTHING");
            let done = insert
                .build()
                .execute(self.pg)
                .await
                .with_context(|| format!("copying {} into {}", table.name, self.named))?
                .rows_affected();
            copied += done;
            skipped += count - done;
            if done > 0 {
                self.wrote_a_batch().await;
            }
            after = last;
        }
    }

    /// Copies every run's sample chunks the target lacks, by `(run_id, first_seq)`, a few
    /// megabytes per transaction; (copied, skipped, bytes copied).
    async fn chunks(&mut self) -> anyhow::Result<(u64, u64, i64)> {
        let runs: Vec<i64> = sqlx::query_scalar("SELECT id FROM runs ORDER BY id").fetch_all(&mut *self.source).await?;
        let (mut copied, mut skipped, mut bytes) = (0, 0, 0);
        for run in runs {
            let there: std::collections::HashSet<i64> =
                sqlx::query_scalar("SELECT first_seq FROM sample_chunks WHERE run_id = $1")
                    .bind(run)
                    .fetch_all(self.pg)
                    .await?
                    .into_iter()
                    .collect();
            let here: Vec<(i64, i64)> = sqlx::query_as(
                "SELECT first_seq, length(data) FROM sample_chunks WHERE run_id = $1 ORDER BY first_seq",
            )
            .bind(run)
            .fetch_all(&mut *self.source)
            .await
            .with_context(|| format!("reading run {run}'s sample chunks"))?;
            skipped += here.iter().filter(|(seq, _)| there.contains(seq)).count() as u64;
            let missing: Vec<(i64, i64)> = here.into_iter().filter(|(seq, _)| !there.contains(seq)).collect();
            // Batches of consecutive missing chunks, each under CHUNK_BYTES_PER_BATCH (or one chunk).
            let mut batches: Vec<Vec<i64>> = Vec::new();
            let mut size = 0;
            for (seq, length) in missing {
                match batches.last_mut() {
                    Some(batch) if size + length <= CHUNK_BYTES_PER_BATCH && batch.len() < CHUNKS_PER_BATCH => {
                        batch.push(seq);
                        size += length;
                    }
                    _ => {
                        batches.push(vec![seq]);
                        size = length;
                    }
                }
            }
            for batch in batches {
                let (first, last) = (batch[0], batch[batch.len() - 1]);
                let rows: Vec<(i64, i64, Vec<u8>)> = sqlx::query_as(
                    "SELECT first_seq, count, data FROM sample_chunks
                     WHERE run_id = $1 AND first_seq BETWEEN $2 AND $3 ORDER BY first_seq",
                )
                .bind(run)
                .bind(first)
                .bind(last)
                .fetch_all(&mut *self.source)
                .await
                .with_context(|| format!("reading run {run}'s sample chunks"))?;
                let rows: Vec<_> = rows.into_iter().filter(|(seq, ..)| batch.binary_search(seq).is_ok()).collect();
                let length: i64 = rows.iter().map(|(_, _, data)| data.len() as i64).sum();
                let mut insert = sqlx::QueryBuilder::<sqlx::Postgres>::new(
                    "INSERT INTO sample_chunks (run_id, first_seq, count, data) ",
                );
                insert.push_values(rows, |mut b, (seq, count, data)| {
                    b.push_bind(run).push_bind(seq).push_bind(count).push_bind(data);
                });
                insert.push(" ON CONFLICT DO NOTHING");
                let done = insert
                    .build()
                    .execute(self.pg)
                    .await
                    .with_context(|| format!("copying run {run}'s sample chunks into {}", self.named))?
                    .rows_affected();
                copied += done;
                skipped += batch.len() as u64 - done;
                bytes += length;
                self.wrote_a_batch().await;
            }
        }
        Ok((copied, skipped, bytes))
    }

    /// The cutoff of audit rows the server may prune: the later of the two (the target's triggers
    /// refuse one within the last day; the source's never is).
    async fn audit_retention(&mut self) -> anyhow::Result<(u64, u64)> {
        let ours: Option<String> = sqlx::query_scalar("SELECT keep_after FROM audit_retention WHERE id = 1")
            .fetch_optional(&mut *self.source)
            .await?;
        let Some(ours) = ours else { return Ok((0, 0)) };
        sqlx::query("INSERT INTO audit_retention (id, keep_after) VALUES (1, $1) ON CONFLICT DO NOTHING")
            .bind(&ours)
            .execute(self.pg)
            .await
            .with_context(|| format!("copying the audit retention cutoff {ours} into {}", self.named))?;
        let moved = sqlx::query(
            "UPDATE audit_retention SET keep_after = $1 WHERE id = 1 AND keep_after::timestamptz < $1::timestamptz",
        )
        .bind(&ours)
        .execute(self.pg)
        .await
        .with_context(|| format!("copying the audit retention cutoff {ours} into {}", self.named))?
        .rows_affected();
        Ok((moved, 1 - moved.min(1)))
    }

    /// The authority epoch: the greater of the two (it only ever grows; servers watch it move).
    async fn authority_epoch(&mut self) -> anyhow::Result<(u64, u64)> {
        let ours: Option<i64> = sqlx::query_scalar("SELECT epoch FROM authority_epoch WHERE id = 1")
            .fetch_optional(&mut *self.source)
            .await?;
        let Some(ours) = ours else { return Ok((0, 0)) };
        sqlx::query("INSERT INTO authority_epoch (id, epoch) VALUES (1, 0) ON CONFLICT DO NOTHING")
            .execute(self.pg)
            .await?;
        let moved = sqlx::query("UPDATE authority_epoch SET epoch = $1 WHERE id = 1 AND epoch < $1")
            .bind(ours)
            .execute(self.pg)
            .await?
            .rows_affected();
        Ok((moved, 1 - moved.min(1)))
    }

    /// Every identity continues above the highest id its table now holds (and never goes back).
    async fn restart_identities(&mut self) -> anyhow::Result<()> {
        for table in TABLES.iter().filter(|t| t.key == "id") {
            let sequence: Option<String> = sqlx::query_scalar("SELECT pg_get_serial_sequence($1, 'id')")
                .bind(table.name)
                .fetch_one(self.pg)
                .await?;
            let Some(sequence) = sequence else { continue };
            let max: i64 =
                sqlx::query_scalar(sqlx::AssertSqlSafe(format!("SELECT COALESCE(MAX(id), 0) FROM {}", table.name)))
                    .fetch_one(self.pg)
                    .await?;
            let (last, called): (i64, bool) =
                sqlx::query_as(sqlx::AssertSqlSafe(format!("SELECT last_value, is_called FROM {sequence}")))
                    .fetch_one(self.pg)
                    .await?;
            let used = if called { last } else { last - 1 };
            sqlx::query("SELECT setval($1::regclass, $2, false)")
                .bind(&sequence)
                .bind(max.max(used) + 1)
                .execute(self.pg)
                .await
                .with_context(|| format!("restarting {}'s ids in {}", table.name, self.named))?;
        }
        Ok(())
    }

    /// Every table holds each of the source's keys, and every run's samples hash the same on both
    /// sides; (runs, sample bytes).
    async fn verify(&mut self) -> anyhow::Result<(i64, i64)> {
        for table in TABLES.iter().filter(|t| !t.key.is_empty()) {
            let sql = format!("SELECT CAST({} AS TEXT) FROM {}", quoted(table.key), table.name);
            let keys: Vec<String> = sqlx::query_scalar(sqlx::AssertSqlSafe(sql)).fetch_all(&mut *self.source).await?;
            let mut found = 0;
            for page in keys.chunks(10_000) {
                let sql = format!("SELECT count(*) FROM {} WHERE {} = ANY($1)", table.name, quoted(table.key));
                let query = sqlx::query_scalar::<_, i64>(sqlx::AssertSqlSafe(sql));
                // Integer keys as integers, so that the primary key's index answers.
                let query = if table.key == "id" {
                    let ids: Vec<i64> = page.iter().filter_map(|k| k.parse().ok()).collect();
                    query.bind(ids)
                } else {
                    query.bind(page)
                };
                found += query.fetch_one(self.pg).await? as usize;
            }
            anyhow::ensure!(
                found == keys.len(),
                "verifying the copy: {} holds {found} of the SQLite archive's {} {} rows",
                self.named,
                keys.len(),
                table.name
            );
        }
        let runs: Vec<i64> = sqlx::query_scalar("SELECT id FROM runs ORDER BY id").fetch_all(&mut *self.source).await?;
        let mut differ = Vec::new();
        let mut bytes = 0;
        for &run in &runs {
            let sql = "SELECT first_seq, count, data FROM sample_chunks WHERE run_id = $1 ORDER BY first_seq";
            let (ours, chunks, length) = digest(sqlx::query_as(sql).bind(run).fetch(&mut *self.source))
                .await
                .with_context(|| format!("hashing run {run}"))?;
            let (theirs, their_chunks, _) = digest(sqlx::query_as(sql).bind(run).fetch(self.pg))
                .await
                .with_context(|| format!("hashing run {run} in {}", self.named))?;
            bytes += length;
            if ours != theirs {
                differ.push(format!("run {run} ({chunks} chunks here, {their_chunks} there)"));
            }
        }
        anyhow::ensure!(
            differ.is_empty(),
            "verifying the copy: the samples of {} differ in {} from the SQLite archive's (SHA-256 over their chunks); \
             run migrate-archive again to copy what is missing",
            differ.join(", "),
            self.named
        );
        Ok((runs.len() as i64, bytes))
    }
}

/// SHA-256 over a run's chunks in `first_seq` order (first_seq and count as little-endian i64,
/// then the data), with the chunks and bytes counted.
async fn digest<S>(mut chunks: S) -> sqlx::Result<(String, u64, i64)>
where
    S: futures_util::Stream<Item = sqlx::Result<(i64, i64, Vec<u8>)>> + Unpin,
{
    let mut hash = Sha256::new();
    let (mut count, mut bytes) = (0, 0);
    while let Some((first_seq, samples, data)) = chunks.try_next().await? {
        hash.update(first_seq.to_le_bytes());
        hash.update(samples.to_le_bytes());
        hash.update(&data);
        count += 1;
        bytes += data.len() as i64;
    }
    let hex: String = hash.finalize().iter().map(|b| format!("{b:02x}")).collect();
    Ok((hex, count, bytes))
}
