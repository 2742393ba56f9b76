//! The audit log: one append-only row (triggers refuse UPDATE and DELETE) for every sign-in and every
//! request that changes something, with who, when, from where, what was asked, and what came of it.
//! The guard writes the rows of API requests before their reply leaves; the sign-in link and the
//! command line write their own.

use serde::{Deserialize, Serialize};
use sqlx::{QueryBuilder, Row, SqlitePool};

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
    /// `session`, `token`, `sign-in code`, `command line` or `none`.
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
pub async fn record(pool: &SqlitePool, entry: &Entry) -> sqlx::Result<()> {
    let entry = entry.bounded();
    sqlx::query(
        "INSERT INTO audit (at, actor, role, via, remote, action, rig, method, path, request, status, outcome, message)
         VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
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

pub async fn query(pool: &SqlitePool, filter: &Filter, limit: i64) -> sqlx::Result<Vec<Record>> {
    let mut q = QueryBuilder::new("SELECT * FROM audit WHERE 1 = 1");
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
        q.push(" AND julianday(at) >= julianday(").push_bind(from.clone()).push(")");
    }
    if let Some(to) = &filter.to {
        q.push(" AND julianday(at) < julianday(").push_bind(to.clone()).push(")");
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
pub async fn record_unauthenticated(pool: &SqlitePool, limiter: &Unauthenticated, entry: &Entry) {
    let (now, summary) = limiter.admit(entry, unix_minute());
    for entry in summary.iter().chain(now.then_some(entry)) {
        if let Err(e) = record(pool, entry).await {
            crate::coalesce::error("writing the audit log failed", || format!("{e}; entry {}", entry.brief()));
        }
    }
}

/// Writes the summaries of finished windows every minute, for ever.
pub async fn summarise_unauthenticated(pool: SqlitePool, limiter: std::sync::Arc<Unauthenticated>) {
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
