//! The audit log: one append-only row (triggers refuse UPDATE and DELETE) for every sign-in and every
//! request that changes something, with who, when, from where, what was asked, and what came of it.
//! The guard writes the rows of API requests before their reply leaves; the sign-in link and the
//! command line write their own.

use serde::{Deserialize, Serialize};
use sqlx::{QueryBuilder, Row, SqlitePool};

/// Longest request summary kept (bytes of JSON).
pub const MAX_REQUEST_BYTES: usize = 4096;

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

pub async fn record(pool: &SqlitePool, entry: &Entry) -> sqlx::Result<()> {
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
