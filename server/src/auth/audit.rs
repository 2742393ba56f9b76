//! The audit log: one append-only row (triggers refuse UPDATE, and DELETE of any row not older
//! than the retention cutoff) for every sign-in and every request that changes something, with who,
//! when, from where, what was asked, and what came of it. The guard writes the rows of API requests
//! before their reply leaves; the sign-in link and the command line write their own.
//!
//! Retention (`--audit-retention-days N`, default keep all) is the server's own: [`prune`] moves the
//! cutoff (`audit_retention`, migration 0008, which refuses one within the last day) to N days ago and
//! deletes the older rows in bounded batches, at start and every hour ([`prune_every_hour`]).

use crate::db::{Engine, Pool, Statement};
use serde::{Deserialize, Serialize};
use sqlx::Row;

/// Longest request summary kept (bytes of JSON).
pub const MAX_REQUEST_BYTES: usize = 4096;
/// Longest name, address, action, rig, method, path or message kept in a row (bytes; longer ones
/// are cut, marked `…`): whatever a client sends, a row stays small.
pub const MAX_FIELD_BYTES: usize = 256;

/// One row to append.
#[derive(Debug, Clone, Default)]
pub struct Entry {
    pub actor: Option<String>,
    pub role: Option<String>,
    /// `session`, `token`, `sign-in code`, `command line`, `server` (its own bookkeeping) or `none`.
    pub via: String,
    pub remote: Option<String>,
    pub action: String,
    pub rig: Option<String>,
    pub method: Option<String>,
    pub path: Option<String>,
    pub request: Option<String>,
    pub status: u16,
    pub message: Option<String>,
}

impl Entry {
    /// The entry with every field cut to its bound.
    pub fn bounded(&self) -> Entry {
        let field = |s: &Option<String>| s.as_deref().map(|s| crate::coalesce::truncated(s, MAX_FIELD_BYTES));
        Entry {
            actor: field(&self.actor),
            role: field(&self.role),
            via: crate::coalesce::truncated(&self.via, MAX_FIELD_BYTES),
            remote: field(&self.remote),
            action: crate::coalesce::truncated(&self.action, MAX_FIELD_BYTES),
            rig: field(&self.rig),
            method: field(&self.method),
            path: field(&self.path),
            request: self.request.as_deref().map(|s| crate::coalesce::truncated(s, MAX_REQUEST_BYTES)),
            status: self.status,
            message: field(&self.message),
        }
    }

    /// The entry in a few words, for a log line (bounded).
    pub fn brief(&self) -> String {
        let e = self.bounded();
        format!(
            "{} {} by {} → {}",
            e.action,
            e.path.unwrap_or_default(),
            e.actor.unwrap_or_else(|| "-".into()),
            e.status
        )
    }
}

/// A row as `GET /audit` shows it.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Record {
    pub id: i64,
    pub at: String,
    pub actor: Option<String>,
    pub role: Option<String>,
    pub via: String,
    pub remote: Option<String>,
    pub action: String,
    pub rig: Option<String>,
    pub method: Option<String>,
    pub path: Option<String>,
    /// What was asked (the JSON body, passwords removed).
    pub request: Option<serde_json::Value>,
    pub status: i64,
    /// `ok` (2xx), `refused` (4xx) or `failed` (5xx).
    #[schema(value_type = AuditOutcome)]
    pub outcome: String,
    pub message: Option<String>,
}

/// `GET /audit` filters.
#[derive(Debug, Default, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct Filter {
    pub actor: Option<String>,
    pub action: Option<String>,
    pub rig: Option<String>,
    /// ok, refused or failed.
    #[param(value_type = Option<AuditOutcome>)]
    pub outcome: Option<String>,
    /// From this time (RFC 3339, or a date), inclusive.
    pub from: Option<String>,
    /// Until this time (RFC 3339, or a date), exclusive.
    pub to: Option<String>,
    /// At most this many, newest first (1..=1000, default 100).
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<i64>,
}

/// What came of a request (named apart from rt-core's prediction `Outcome` in the document).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum AuditOutcome {
    Ok,
    Refused,
    Failed,
}

impl Filter {
    /// The filter with empty text fields (`?actor=`) taken as absent, as a form sends them
    /// (`outcome` is one of three words; empty is not one).
    pub fn without_empty(self) -> Filter {
        let some = |s: Option<String>| s.filter(|s| !s.is_empty());
        Filter {
            actor: some(self.actor),
            action: some(self.action),
            rig: some(self.rig),
            outcome: self.outcome,
            from: some(self.from),
            to: some(self.to),
            limit: self.limit,
        }
    }
}

pub fn outcome(status: u16) -> &'static str {
    match status {
        200..=399 => "ok",
        400..=499 => "refused",
        _ => "failed",
    }
}

/// What a request body says, for the log: its JSON with every `password` removed, or its size when
/// larger than [`MAX_REQUEST_BYTES`] or not JSON.
pub fn summarize_request(body: &[u8]) -> Option<String> {
    if body.is_empty() {
        return None;
    }
    // Far too large to keep: not worth parsing only to drop it.
    if body.len() > 16 * MAX_REQUEST_BYTES {
        return Some(serde_json::json!({"bytes": body.len(), "truncated": true}).to_string());
    }
    let Ok(mut value) = serde_json::from_slice::<serde_json::Value>(body) else {
        return Some(serde_json::json!({"bytes": body.len(), "json": false}).to_string());
    };
    redact(&mut value);
    let text = value.to_string();
    if text.len() > MAX_REQUEST_BYTES {
        return Some(serde_json::json!({"bytes": body.len(), "truncated": true}).to_string());
    }
    Some(text)
}

fn redact(value: &mut serde_json::Value) {
    match value {
        serde_json::Value::Object(map) => {
            for (key, v) in map.iter_mut() {
                if key.contains("password") || key == "token" {
                    *v = serde_json::Value::String("(removed)".into());
                } else {
                    redact(v);
                }
            }
        }
        serde_json::Value::Array(items) => items.iter_mut().for_each(redact),
        _ => {}
    }
}

/// Appends `entry`, every field bounded ([`MAX_FIELD_BYTES`], [`MAX_REQUEST_BYTES`]).
pub async fn record(pool: &Pool, entry: &Entry) -> sqlx::Result<()> {
    let entry = entry.bounded();
    sqlx::query(
        "INSERT INTO audit (at, actor, role, via, remote, action, rig, method, path, request, status, outcome, message)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13)",
    )
    .bind(crate::archive::now())
    .bind(&entry.actor)
    .bind(&entry.role)
    .bind(&entry.via)
    .bind(&entry.remote)
    .bind(&entry.action)
    .bind(&entry.rig)
    .bind(&entry.method)
    .bind(&entry.path)
    .bind(&entry.request)
    .bind(i64::from(entry.status))
    .bind(outcome(entry.status))
    .bind(&entry.message)
    .execute(pool)
    .await?;
    Ok(())
}

/// The audit log's page size unless `limit` says otherwise (`GET /audit`).
pub const DEFAULT_AUDIT_LIMIT: i64 = 100;

pub async fn query(pool: &Pool, filter: &Filter, limit: i64) -> sqlx::Result<Vec<Record>> {
    let engine = Engine::of(pool);
    let mut q = Statement::new("SELECT * FROM audit WHERE 1 = 1");
    if let Some(actor) = &filter.actor {
        q.push(" AND actor = ").push_bind(actor.clone());
    }
    if let Some(action) = &filter.action {
        q.push(" AND action = ").push_bind(action.clone());
    }
    if let Some(rig) = &filter.rig {
        q.push(" AND rig = ").push_bind(rig.clone());
    }
    if let Some(outcome) = &filter.outcome {
        q.push(" AND outcome = ").push_bind(outcome.clone());
    }
    if let Some(from) = &filter.from {
        let from = q.bind(from.clone());
        q.push(&format!(" AND {} >= {}", engine.instant("at"), engine.instant(&from)));
    }
    if let Some(to) = &filter.to {
        let to = q.bind(to.clone());
        q.push(&format!(" AND {} < {}", engine.instant("at"), engine.instant(&to)));
    }
    q.push(" ORDER BY id DESC LIMIT ").push_bind(limit);
    let rows = q.build().fetch_all(pool).await?;
    Ok(rows
        .iter()
        .map(|row| Record {
            id: row.get("id"),
            at: row.get("at"),
            actor: row.get("actor"),
            role: row.get("role"),
            via: row.get("via"),
            remote: row.get("remote"),
            action: row.get("action"),
            rig: row.get("rig"),
            method: row.get("method"),
            path: row.get("path"),
            request: row.get::<Option<String>, _>("request").and_then(|s| serde_json::from_str(&s).ok()),
            status: row.get("status"),
            outcome: row.get("outcome"),
            message: row.get("message"),
        })
        .collect())
}

/// Most rows one DELETE of [`prune`] takes, so it holds the archive's write lock only briefly and
/// the audit row of an E-STOP (written before its reply) never waits long behind it.
pub const PRUNE_BATCH_ROWS: i64 = 2_000;

/// Pause between two batches of [`prune`], so other writers get the lock in between.
pub const PRUNE_PAUSE: std::time::Duration = std::time::Duration::from_millis(20);

/// How often the server prunes (and once at start).
pub const PRUNE_EVERY: std::time::Duration = std::time::Duration::from_secs(3600);

/// The cutoff of a retention of `days` days at `now`: RFC 3339 in UTC, whole seconds.
pub fn retention_cutoff(now: time::OffsetDateTime, days: u32) -> String {
    let cutoff = now.to_offset(time::UtcOffset::UTC) - time::Duration::days(i64::from(days.max(1)));
    cutoff
        .replace_nanosecond(0)
        .unwrap_or(cutoff)
        .format(&time::format_description::well_known::Rfc3339)
        .expect("formats")
}

/// What one [`prune`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Pruned {
    pub deleted: u64,
    /// The cutoff: every row older than it is gone.
    pub before: String,
}

/// Keeps `days` days of audit log: sets the cutoff to `days` days ago (the archive refuses one
/// within the last day), deletes the rows older than it, at most [`PRUNE_BATCH_ROWS`] a statement
/// with a [`PRUNE_PAUSE`] between, and, when it deleted any, appends one `audit_pruned` row (via
/// `server`) saying how many and before when.
pub async fn prune(pool: &Pool, days: u32) -> sqlx::Result<Pruned> {
    let before = retention_cutoff(time::OffsetDateTime::now_utc(), days);
    sqlx::query(
        "INSERT INTO audit_retention (id, keep_after) VALUES (1, $1)
         ON CONFLICT (id) DO UPDATE SET keep_after = excluded.keep_after",
    )
    .bind(&before)
    .execute(pool)
    .await?;
    let mut deleted = 0;
    loop {
        // The text range walks the `at` index in order (bounded work a batch); julianday is the
        // trigger's own test, so no row is picked that it would refuse (which would undo the batch).
        let engine = Engine::of(pool);
        let batch = sqlx::query(sqlx::AssertSqlSafe(format!(
            "DELETE FROM audit WHERE id IN (
                 SELECT id FROM audit WHERE at < $1 AND {} < {} ORDER BY at LIMIT $2)",
            engine.instant("at"),
            engine.instant("$1")
        )))
        .bind(&before)
        .bind(PRUNE_BATCH_ROWS)
        .execute(pool)
        .await?
        .rows_affected();
        deleted += batch;
        if batch < PRUNE_BATCH_ROWS as u64 {
            break;
        }
        tokio::time::sleep(PRUNE_PAUSE).await;
    }
    if deleted > 0 {
        let entry = Entry {
            via: "server".into(),
            action: "audit_pruned".into(),
            request: Some(serde_json::json!({"deleted": deleted, "before": before}).to_string()),
            status: 200,
            message: Some(format!("{deleted} audit rows older than {before} deleted (--audit-retention-days {days})")),
            ..Default::default()
        };
        record(pool, &entry).await?;
    }
    Ok(Pruned { deleted, before })
}

/// [`prune`] at start and then every [`PRUNE_EVERY`], for ever; a failure is logged (coalesced)
/// and tried again next time. It runs on a task of its own, so no command ever waits for it.
pub async fn prune_every_hour(pool: Pool, days: u32) {
    let mut every = tokio::time::interval(PRUNE_EVERY);
    every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        every.tick().await;
        match prune(&pool, days).await {
            Ok(Pruned { deleted: 0, .. }) => {}
            Ok(Pruned { deleted, before }) => {
                tracing::info!("audit retention: deleted {deleted} rows older than {before}")
            }
            Err(e) => crate::coalesce::error("pruning the audit log failed", || format!("{e}; tried again in an hour")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passwords_never_reach_the_log_and_large_bodies_are_sized() {
        let s = summarize_request(br#"{"user":"ann","password":"hunter2hunter2","nested":{"new_password":"x"}}"#);
        let s = s.unwrap();
        assert!(!s.contains("hunter2") && s.contains("ann") && !s.contains("\"x\""), "{s}");
        let big = serde_json::json!({"notes": "x".repeat(10_000)}).to_string();
        assert!(summarize_request(big.as_bytes()).unwrap().contains("truncated"));
        assert_eq!(summarize_request(b""), None);
    }
}

/// Addresses whose refused unauthenticated requests are counted apart; past these, the rest share
/// one count (`(other addresses)`), so the table's memory is bounded whoever sends.
pub const MAX_SUMMARISED_ADDRESSES: usize = 4096;

/// Refused unauthenticated requests an address may add to the log one by one in a minute (so an
/// admin sees exactly what a guesser tried, within the sign-in throttle's ten a minute a name).
pub const INDIVIDUAL_PER_MINUTE: u64 = 20;

/// Refused requests of nobody signed in (a bad token, a failed or throttled sign-in), summarised:
/// the first [`INDIVIDUAL_PER_MINUTE`] from an address in a minute are written as they come; the
/// rest of that minute are counted, and one row says how many once the minute is over. An
/// attacker without an account thus adds at most 21 small rows a minute per address to the log.
#[derive(Default)]
pub struct Unauthenticated {
    windows: std::sync::Mutex<std::collections::HashMap<String, Window>>,
}

struct Window {
    minute: i64,
    written: u64,
    left_out: u64,
    /// The first entry of the window (bounded), the model of its summary row.
    first: Entry,
}

/// The current minute since the Unix epoch.
pub fn unix_minute() -> i64 {
    time::OffsetDateTime::now_utc().unix_timestamp().div_euclid(60)
}

impl Unauthenticated {
    /// Counts `entry` (a refused unauthenticated request) at `minute`: whether to write it now,
    /// and the summary of its address's last window if that is over.
    pub fn admit(&self, entry: &Entry, minute: i64) -> (bool, Option<Entry>) {
        let mut windows = self.windows.lock().unwrap_or_else(|e| e.into_inner());
        let mut key = entry.remote.clone().unwrap_or_default();
        if !windows.contains_key(&key) && windows.len() >= MAX_SUMMARISED_ADDRESSES {
            key = "(other addresses)".into();
        }
        let fresh = || Window { minute, written: 1, left_out: 0, first: entry.bounded() };
        match windows.get_mut(&key) {
            Some(window) if window.minute == minute && window.written < INDIVIDUAL_PER_MINUTE => {
                window.written += 1;
                (true, None)
            }
            Some(window) if window.minute == minute => {
                window.left_out += 1;
                (false, None)
            }
            Some(window) => {
                let ended = std::mem::replace(window, fresh());
                (true, summary(ended))
            }
            None => {
                windows.insert(key, fresh());
                (true, None)
            }
        }
    }

    /// The summaries of every window over by `minute`, which are then forgotten.
    pub fn finished(&self, minute: i64) -> Vec<Entry> {
        let mut windows = self.windows.lock().unwrap_or_else(|e| e.into_inner());
        let over: Vec<String> = windows.iter().filter(|(_, w)| w.minute < minute).map(|(k, _)| k.clone()).collect();
        over.into_iter().filter_map(|k| windows.remove(&k)).filter_map(summary).collect()
    }
}

/// The row saying how many were left out of a window, if any were.
fn summary(window: Window) -> Option<Entry> {
    (window.left_out > 0).then(|| Entry {
        actor: None,
        role: None,
        message: Some(format!(
            "{} more refused requests like this from {} in the minute from {} (not written one by one)",
            window.left_out,
            window.first.remote.as_deref().unwrap_or("an unknown address"),
            time::OffsetDateTime::from_unix_timestamp(window.minute * 60)
                .ok()
                .and_then(|t| t.format(&time::format_description::well_known::Rfc3339).ok())
                .unwrap_or_default()
        )),
        action: "refused_unauthenticated".into(),
        request: None,
        ..window.first
    })
}

/// Appends a refused unauthenticated request's row through `limiter` (see [`Unauthenticated`]);
/// a failure to write is logged (coalesced) and never changes the answer.
pub async fn record_unauthenticated(pool: &Pool, limiter: &Unauthenticated, entry: &Entry) {
    let (now, summary) = limiter.admit(entry, unix_minute());
    for entry in summary.iter().chain(now.then_some(entry)) {
        if let Err(e) = record(pool, entry).await {
            crate::coalesce::error("writing the audit log failed", || format!("{e}; entry {}", entry.brief()));
        }
    }
}

/// Writes the summaries of finished windows every minute, for ever.
pub async fn summarise_unauthenticated(pool: Pool, limiter: std::sync::Arc<Unauthenticated>) {
    let mut every = tokio::time::interval(std::time::Duration::from_secs(60));
    loop {
        every.tick().await;
        for entry in limiter.finished(unix_minute()) {
            if let Err(e) = record(&pool, &entry).await {
                crate::coalesce::error("writing the audit log failed", || format!("{e}; entry {}", entry.brief()));
            }
        }
    }
}

#[cfg(test)]
mod bounds {
    use super::*;

    #[test]
    fn a_2_mib_user_name_is_kept_as_256_bytes() {
        let entry = Entry { actor: Some("a".repeat(2 << 20)), path: Some("/x".repeat(40_000)), ..Default::default() };
        let bounded = entry.bounded();
        assert!(bounded.actor.unwrap().len() <= MAX_FIELD_BYTES);
        assert!(bounded.path.unwrap().len() <= MAX_FIELD_BYTES);
    }

    #[test]
    fn refused_requests_of_one_address_make_at_most_21_rows_a_minute() {
        let limiter = Unauthenticated::default();
        let entry = |remote: &str| Entry {
            remote: Some(remote.into()),
            action: "sign_in".into(),
            status: 401,
            ..Default::default()
        };
        let (now, summary) = limiter.admit(&entry("10.0.0.1"), 100);
        assert!(now && summary.is_none());
        for _ in 1..INDIVIDUAL_PER_MINUTE {
            assert!(limiter.admit(&entry("10.0.0.1"), 100).0, "the first ones are written one by one");
        }
        for _ in 0..999 {
            assert!(!limiter.admit(&entry("10.0.0.1"), 100).0);
        }
        assert!(limiter.admit(&entry("10.0.0.2"), 100).0, "another address is apart");
        // The next minute: written again, with the summary of the last.
        let (now, summary) = limiter.admit(&entry("10.0.0.1"), 101);
        assert!(now);
        let summary = summary.expect("a summary");
        assert!(summary.message.unwrap().starts_with("999 more refused requests like this from 10.0.0.1"));
        // Windows over are summarised by the minute's task (only those with something left out).
        assert!(limiter.finished(102).is_empty());
        // Past the address cap, new addresses share one window.
        for i in 0..(MAX_SUMMARISED_ADDRESSES + 10) {
            limiter.admit(&entry(&format!("10.1.{}.{}", i / 256, i % 256)), 200);
        }
        assert!(limiter.windows.lock().unwrap().len() <= MAX_SUMMARISED_ADDRESSES + 1);
    }
}

#[cfg(test)]
mod retention {
    use super::*;

    async fn archive() -> (tempfile::TempDir, Pool) {
        let dir = tempfile::tempdir().expect("a temp dir");
        let archive = crate::archive::Archive::open(dir.path()).await.expect("an archive");
        (dir, archive.pool)
    }

    /// A row dated `days_ago` days ago (and `hours_ago` hours more); its id.
    async fn row(pool: &Pool, action: &str, days_ago: i64, hours_ago: i64) -> i64 {
        let at = time::OffsetDateTime::now_utc() - time::Duration::days(days_ago) - time::Duration::hours(hours_ago);
        let at = at.format(&time::format_description::well_known::Rfc3339).expect("formats");
        sqlx::query(
            "INSERT INTO audit (at, via, action, status, outcome) VALUES ($1, 'none', $2, 200, 'ok') RETURNING id",
        )
        .bind(at)
        .bind(action)
        .fetch_one(pool)
        .await
        .expect("inserted")
        .get(0)
    }

    async fn delete(pool: &Pool, id: i64) -> Result<u64, String> {
        sqlx::query("DELETE FROM audit WHERE id = $1")
            .bind(id)
            .execute(pool)
            .await
            .map(|done| done.rows_affected())
            .map_err(|e| e.to_string())
    }

    async fn set_cutoff(pool: &Pool, at: time::OffsetDateTime) -> Result<(), String> {
        let at = at.format(&time::format_description::well_known::Rfc3339).expect("formats");
        sqlx::query("UPDATE audit_retention SET keep_after = $1 WHERE id = 1")
            .bind(at)
            .execute(pool)
            .await
            .map(drop)
            .map_err(|e| e.to_string())
    }

    #[tokio::test]
    async fn only_rows_older_than_the_cutoff_may_be_deleted_and_the_cutoff_spares_the_last_day() {
        let (_dir, pool) = archive().await;
        let old = row(&pool, "old", 40, 0).await;
        let recent = row(&pool, "recent", 2, 0).await;
        let now = time::OffsetDateTime::now_utc();

        // Keep all (a fresh archive's cutoff): nothing may go, however old.
        let refused = delete(&pool, old).await.expect_err("refused");
        assert!(refused.contains("only rows older than the retention cutoff may be deleted"), "{refused}");

        set_cutoff(&pool, now - time::Duration::days(30)).await.expect("30 days ago is a cutoff");
        assert_eq!(delete(&pool, old).await, Ok(1), "the 40-day row is older than the cutoff");
        let refused = delete(&pool, recent).await.expect_err("refused");
        assert!(refused.contains("append-only"), "{refused}");

        // No cutoff reaches into the last day, nor is it anything but a time.
        for cutoff in [now - time::Duration::hours(23), now, now + time::Duration::days(1)] {
            let refused = set_cutoff(&pool, cutoff).await.expect_err("refused");
            assert!(refused.contains("at least one day ago"), "{cutoff}: {refused}");
        }
        let refused = sqlx::query("UPDATE audit_retention SET keep_after = 'soon'").execute(&pool).await;
        assert!(refused.is_err(), "a cutoff that is not a time");
        set_cutoff(&pool, now - time::Duration::hours(25)).await.expect("25 hours ago is a cutoff");
        assert_eq!(delete(&pool, recent).await, Ok(1), "2 days old, older than the cutoff");

        // A row is never changed, cutoff or not.
        let kept = row(&pool, "kept", 3, 0).await;
        let refused = sqlx::query("UPDATE audit SET action = 'forged' WHERE id = $1").bind(kept).execute(&pool).await;
        assert!(refused.expect_err("refused").to_string().contains("append-only"));
    }

    #[tokio::test]
    async fn prune_deletes_in_batches_what_is_older_than_its_days_and_says_so() {
        let (_dir, pool) = archive().await;
        let total = PRUNE_BATCH_ROWS + 5;
        sqlx::query(
            "WITH RECURSIVE n(i) AS (SELECT 1 UNION ALL SELECT i + 1 FROM n WHERE i < $1)
             INSERT INTO audit (at, via, action, status, outcome)
             SELECT strftime('%Y-%m-%dT%H:%M:%fZ', 'now', '-40 days', '-' || i || ' seconds'), 'none', 'old', 200, 'ok' FROM n",
        )
        .bind(total)
        .execute(&pool)
        .await
        .expect("old rows");
        let recent = row(&pool, "recent", 2, 0).await;
        let yesterday = row(&pool, "yesterday", 1, 1).await;

        let pruned = prune(&pool, 30).await.expect("pruned");
        assert_eq!(pruned.deleted, total as u64, "{pruned:?}");
        let left: Vec<(i64, String)> =
            sqlx::query_as("SELECT id, action FROM audit ORDER BY id").fetch_all(&pool).await.expect("rows");
        assert_eq!(left[..2], [(recent, "recent".into()), (yesterday, "yesterday".into())], "{left:?}");
        let said = query(&pool, &Filter { action: Some("audit_pruned".into()), ..Default::default() }, 10)
            .await
            .expect("the log");
        assert_eq!(said.len(), 1, "{said:?}");
        assert_eq!(said[0].via, "server");
        assert_eq!(said[0].request, Some(serde_json::json!({"deleted": total, "before": pruned.before})));

        // Nothing older left: nothing deleted, nothing said.
        assert_eq!(prune(&pool, 30).await.expect("pruned").deleted, 0);
        assert_eq!(
            prune(&pool, 1).await.expect("pruned").deleted,
            2,
            "a day's retention: the 2-day row and the 25 h one"
        );
        let left: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM audit WHERE action = 'audit_pruned'")
            .fetch_one(&pool)
            .await
            .expect("a count");
        assert_eq!(left, 2, "one row for each prune that deleted any");
    }

    #[test]
    fn the_cutoff_is_whole_seconds_days_ago_in_utc() {
        let now = time::OffsetDateTime::parse(
            "2026-12-18T01:21:36.123456789+02:00",
            &time::format_description::well_known::Rfc3339,
        )
        .expect("parses");
        assert_eq!(retention_cutoff(now, 30), "2026-11-17T23:21:36Z");
    }
}
