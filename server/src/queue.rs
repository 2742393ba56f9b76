//! Each rig's experiment queue: items (one realtime experiment, or a sweep, repeated) kept in the
//! archive, run one experiment after another by one worker per rig, as the user who queued them.
//!
//! Unattended means careful: the queue pauses (saying why, and recording a `queue_paused` event) on
//! any run that does not complete and settle, and on a launch the server refuses; after a restart
//! it comes back paused. It never resumes by itself. Between runs the rig rests `rest_s`.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crate::db::Pool;
use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;
use rt_core::spec::WrittenSpec;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use sqlx::Row;
use tokio::sync::Notify;

use crate::AppState;
use crate::auth::Caller;
use crate::auth::authority::Owner;
use crate::auth::lease::LeaseKind;
use crate::auth::{Principal, PrincipalId, Role, Via};
use crate::error::{ApiError, ApiResult};
use crate::http::{Body, Path, RigParam};
use crate::status::RunStatus;

/// Most times an item may run its experiments (`repeat`).
pub const MAX_REPEAT: u32 = 100;
/// Longest rest after each of an item's runs, seconds (`rest_s`).
pub const MAX_REST_S: f64 = 600.0;

/// Most experiments one queue item may expand to (repeats included).
pub const MAX_ITEM_EXPERIMENTS: usize = 10_000;
/// How often the worker looks at a running run (the idle time between runs is about this).
const POLL: Duration = Duration::from_millis(50);

/// The queues of every rig: the worker's wake-ups and which item each is running.
pub struct Queues {
    pool: Pool,
    wake: Mutex<HashMap<String, Arc<Notify>>>,
    running: Mutex<HashMap<String, i64>>,
}

/// A queue's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum QueueState {
    Idle,
    Running,
    Paused,
}

/// One item as `GET /rigs/{rig}/queue` shows it.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct QueueItem {
    pub item_id: i64,
    /// queued, running, done, failed, skipped or removed.
    pub status: String,
    /// 1, 2, … among the items still to run; null for finished ones.
    pub position: Option<usize>,
    pub run_ids: Vec<i64>,
    /// How many experiments it expands to, and how many have been launched.
    pub experiments: usize,
    pub launched: usize,
    /// What it runs: the experiment running or next to run (the last one, once finished), as it
    /// was queued (without `rig` and `mode`; with the rig's muscle and rate filled in).
    #[schema(value_type = Option<Object>)]
    pub experiment: Option<Value>,
    /// Seconds its remaining experiments take, rests included.
    pub estimated_s: f64,
    pub rest_s: f64,
    pub tag: Option<String>,
    pub owner: String,
    pub created_at: String,
    pub ended_at: Option<String>,
    pub detail: Option<String>,
}

/// `GET /rigs/{rig}/queue`.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct QueueView {
    pub rig: String,
    pub state: QueueState,
    pub paused_reason: Option<String>,
    /// The items still to run in order, then the last 100 finished ones, newest first.
    pub items: Vec<QueueItem>,
    /// Seconds until the queue is through, if it runs without pausing.
    pub estimated_s: f64,
}

/// `POST /rigs/{rig}/queue`: `experiment` (a realtime description, without `rig` and `mode`) or
/// `sweep` (`{"base", "grid"}` or `{"experiments"}`, as `POST /batches`).
#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewItem {
    #[schema(value_type = Option<Object>)]
    pub experiment: Option<Value>,
    #[schema(value_type = Option<Object>)]
    pub sweep: Option<Value>,
    /// Run it this many times (1..=[`MAX_REPEAT`], default 1).
    #[schema(minimum = 1, maximum = 100, value_type = Option<u32>)]
    #[serde(default, deserialize_with = "crate::http::whole_number")]
    pub repeat: Option<u32>,
    /// Seconds the rig rests (safe state) after each of its runs (0..=[`MAX_REST_S`], default 0).
    #[schema(minimum = 0, maximum = 600)]
    pub rest_s: Option<f64>,
    pub tag: Option<String>,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct ItemCreated {
    pub item_id: i64,
    pub experiments: usize,
    pub estimated_s: f64,
}

/// `PATCH /rigs/{rig}/queue/{item_id}`: its new place among the items still to run (1 is next).
#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct MoveItem {
    #[schema(minimum = 1, value_type = u32)]
    #[serde(deserialize_with = "crate::http::whole_number_required")]
    pub position: u32,
}

struct Item {
    id: i64,
    status: String,
    experiments: Vec<Value>,
    next_index: usize,
    run_ids: Vec<i64>,
    rest_s: f64,
    tag: Option<String>,
    owner: String,
    owner_role: String,
    owner_user_id: Option<i64>,
    owner_token_id: Option<i64>,
    created_at: String,
    ended_at: Option<String>,
    detail: Option<String>,
    batch_id: Option<i64>,
}

fn item_from(row: &crate::db::Row) -> Item {
    let json = |name: &str| serde_json::from_str::<Value>(row.get::<&str, _>(name)).unwrap_or(Value::Null);
    Item {
        id: row.get("id"),
        status: row.get("status"),
        experiments: json("experiments").as_array().cloned().unwrap_or_default(),
        next_index: row.get::<i64, _>("next_index").max(0) as usize,
        run_ids: serde_json::from_value(json("run_ids")).unwrap_or_default(),
        rest_s: row.get("rest_s"),
        tag: row.get("tag"),
        owner: row.get("owner"),
        owner_role: row.get("owner_role"),
        owner_user_id: row.get("owner_user_id"),
        owner_token_id: row.get("owner_token_id"),
        created_at: row.get("created_at"),
        ended_at: row.get("ended_at"),
        detail: row.get("detail"),
        batch_id: row.get("batch_id"),
    }
}

fn duration_of(experiment: &Value) -> f64 {
    experiment["duration_s"].as_f64().unwrap_or(0.0)
}

impl Item {
    /// Who queued it: a user (whatever credential they used), else the token itself.
    fn owner_id(&self) -> PrincipalId {
        match (self.owner_user_id, self.owner_token_id) {
            (Some(user), _) => PrincipalId::User(user),
            (None, Some(token)) => PrincipalId::Token(token),
            (None, None) => PrincipalId::Legacy,
        }
    }

    /// Whether `caller` is who queued it (by id; items archived before ids, by name).
    fn is_owned_by(&self, caller: &Principal) -> bool {
        match self.owner_id() {
            PrincipalId::Legacy => self.owner == caller.name,
            id => id == caller.id,
        }
    }

    fn owner(&self) -> Owner {
        Owner {
            name: self.owner.clone(),
            id: self.owner_id(),
            token_id: self.owner_token_id,
            role: Role::parse(&self.owner_role).unwrap_or(Role::Operator),
        }
    }

    /// The experiment running now or next, else (finished) the last one launched.
    fn current_experiment(&self) -> Option<&Value> {
        let at = if self.status == "running" { self.next_index.saturating_sub(1) } else { self.next_index };
        self.experiments.get(at).or_else(|| self.experiments.last())
    }

    /// Seconds its experiments still take, the one running now counted whole.
    fn remaining_s(&self) -> f64 {
        let from = if self.status == "running" { self.next_index.saturating_sub(1) } else { self.next_index };
        self.experiments.iter().skip(from).map(|e| duration_of(e) + self.rest_s).sum()
    }

    fn view(&self, position: Option<usize>) -> QueueItem {
        QueueItem {
            item_id: self.id,
            status: self.status.clone(),
            position,
            run_ids: self.run_ids.clone(),
            experiments: self.experiments.len(),
            launched: self.next_index,
            experiment: self.current_experiment().cloned(),
            estimated_s: if position.is_some() { self.remaining_s() } else { 0.0 },
            rest_s: self.rest_s,
            tag: self.tag.clone(),
            owner: self.owner.clone(),
            created_at: self.created_at.clone(),
            ended_at: self.ended_at.clone(),
            detail: self.detail.clone(),
        }
    }
}

impl Queues {
    pub fn new(pool: Pool) -> Queues {
        Queues { pool, wake: Mutex::new(HashMap::new()), running: Mutex::new(HashMap::new()) }
    }

    fn wake(&self, rig: &str) -> Arc<Notify> {
        self.wake.lock().unwrap_or_else(|e| e.into_inner()).entry(rig.to_string()).or_default().clone()
    }

    /// The item the rig's queue is running now, if any.
    pub fn running_item(&self, rig: &str) -> Option<i64> {
        self.running.lock().unwrap_or_else(|e| e.into_inner()).get(rig).copied()
    }

    fn set_running(&self, rig: &str, item: Option<i64>) {
        let mut running = self.running.lock().unwrap_or_else(|e| e.into_inner());
        match item {
            Some(id) => running.insert(rig.to_string(), id),
            None => running.remove(rig),
        };
    }

    /// After a restart: items that were running are queued again, with every run launched for them
    /// (the archive's `queue_item`, so one launched just before the crash counts too; interrupted,
    /// it is not run again), and every queue that was running comes back paused. The item is marked
    /// as having lost a run only when its last run really was interrupted: a run that completed just
    /// before the crash, before the queue could record it, counts as done.
    ///
    /// Call after [`crate::archive::Archive::interrupt_leftovers`], which settles the runs' statuses.
    /// Only `rigs`' queues, this server's: on an archive many servers share, the others' are theirs.
    pub async fn recover(&self, rigs: &[String]) -> sqlx::Result<()> {
        let engine = crate::db::Engine::of(&self.pool);
        let run_ids = engine.json_array_of("id", "FROM runs WHERE queue_item = queue_items.id ORDER BY id");
        let last_run = engine.json_array_last_int("queue_items.run_ids");
        for rig in rigs {
            let mut tx = self.pool.begin().await?;
            sqlx::query(sqlx::AssertSqlSafe(format!(
                "UPDATE queue_items SET
                   run_ids = {run_ids},
                   next_index = (SELECT COUNT(*) FROM runs WHERE queue_item = queue_items.id)
                 WHERE status = 'running' AND rig = $1"
            )))
            .bind(rig)
            .execute(&mut *tx)
            .await?;
            sqlx::query(sqlx::AssertSqlSafe(format!(
                "UPDATE queue_items SET
                   detail = 'its run ' || {last_run} || ' was interrupted by a server restart'
                 WHERE status = 'running' AND rig = $1
                   AND (SELECT status FROM runs WHERE id = {last_run}) = 'interrupted'"
            )))
            .bind(rig)
            .execute(&mut *tx)
            .await?;
            // A claim whose launch the restart cut short is no one's now.
            sqlx::query(
                "UPDATE queue_items SET status = 'queued', claimed_index = NULL WHERE status = 'running' AND rig = $1",
            )
            .bind(rig)
            .execute(&mut *tx)
            .await?;
            sqlx::query(
                "UPDATE queue_state SET state = 'paused', paused_reason = 'the server restarted: check the rig, then resume'
                 WHERE state = 'running' AND rig = $1",
            )
            .bind(rig)
            .execute(&mut *tx)
            .await?;
            tx.commit().await?;
        }
        Ok(())
    }

    /// The queue's state and, when paused, why.
    pub async fn state(&self, rig: &str) -> sqlx::Result<(QueueState, Option<String>)> {
        let row = sqlx::query("SELECT state, paused_reason FROM queue_state WHERE rig = $1")
            .bind(rig)
            .fetch_optional(&self.pool)
            .await?;
        Ok(match row {
            Some(row) => {
                let state = match row.get::<&str, _>("state") {
                    "running" => QueueState::Running,
                    "paused" => QueueState::Paused,
                    _ => QueueState::Idle,
                };
                (state, row.get("paused_reason"))
            }
            None => (QueueState::Idle, None),
        })
    }

    async fn set_state(&self, rig: &str, state: QueueState, reason: Option<&str>) -> sqlx::Result<()> {
        let name = match state {
            QueueState::Idle => "idle",
            QueueState::Running => "running",
            QueueState::Paused => "paused",
        };
        sqlx::query(
            "INSERT INTO queue_state (rig, state, paused_reason) VALUES ($1, $2, $3)
             ON CONFLICT (rig) DO UPDATE SET state = excluded.state, paused_reason = excluded.paused_reason",
        )
        .bind(rig)
        .bind(name)
        .bind(reason)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    async fn pending(&self, rig: &str) -> sqlx::Result<Vec<Item>> {
        let rows = sqlx::query(
            "SELECT * FROM queue_items WHERE rig = $1 AND status IN ('queued', 'running') ORDER BY position, id",
        )
        .bind(rig)
        .fetch_all(&self.pool)
        .await?;
        Ok(rows.iter().map(item_from).collect())
    }

    async fn item(&self, rig: &str, id: i64) -> sqlx::Result<Option<Item>> {
        let row = sqlx::query("SELECT * FROM queue_items WHERE rig = $1 AND id = $2")
            .bind(rig)
            .bind(id)
            .fetch_optional(&self.pool)
            .await?;
        Ok(row.as_ref().map(item_from))
    }

    async fn finish(&self, id: i64, status: &str, detail: Option<&str>) -> sqlx::Result<()> {
        sqlx::query("UPDATE queue_items SET status = $1, ended_at = $2, detail = COALESCE($3, detail) WHERE id = $4")
            .bind(status)
            .bind(crate::archive::now())
            .bind(detail)
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// Claims the launch of item `id`'s experiment `index` for this worker: true for exactly one
    /// claimant however many workers race for it. On PostgreSQL the row is taken `FOR UPDATE SKIP
    /// LOCKED`, so a loser skips it instead of waiting, and the winner's claim is what every later
    /// reader sees; SQLite has one writer at a time.
    pub async fn claim(&self, id: i64, index: usize) -> sqlx::Result<bool> {
        let lock = match crate::db::Engine::of(&self.pool) {
            crate::db::Engine::Postgres => " FOR UPDATE SKIP LOCKED",
            crate::db::Engine::Sqlite => "",
        };
        let claimed = sqlx::query(sqlx::AssertSqlSafe(format!(
            "UPDATE queue_items SET status = 'running', claimed_index = $2
             WHERE id = (SELECT id FROM queue_items
                         WHERE id = $1 AND status IN ('queued', 'running') AND next_index = $2
                           AND (claimed_index IS NULL OR claimed_index < $2){lock})"
        )))
        .bind(id)
        .bind(index as i64)
        .execute(&self.pool)
        .await?;
        Ok(claimed.rows_affected() == 1)
    }

    async fn set_item_status(&self, id: i64, status: &str) -> sqlx::Result<()> {
        sqlx::query("UPDATE queue_items SET status = $1 WHERE id = $2")
            .bind(status)
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// Records a launched run: it counts as launched whatever its end, so a restart never runs it twice.
    async fn launched(&self, item: &Item, run_id: i64) -> sqlx::Result<()> {
        let mut run_ids = item.run_ids.clone();
        run_ids.push(run_id);
        sqlx::query("UPDATE queue_items SET next_index = next_index + 1, run_ids = $1 WHERE id = $2")
            .bind(serde_json::to_string(&run_ids).unwrap_or_else(|_| "[]".into()))
            .bind(item.id)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    pub async fn view(&self, rig: &str) -> sqlx::Result<QueueView> {
        let (state, paused_reason) = self.state(rig).await?;
        let pending = self.pending(rig).await?;
        let estimated_s = pending.iter().map(Item::remaining_s).sum();
        let mut items: Vec<QueueItem> = pending.iter().enumerate().map(|(i, item)| item.view(Some(i + 1))).collect();
        let done = sqlx::query(
            "SELECT * FROM queue_items WHERE rig = $1 AND status NOT IN ('queued', 'running') ORDER BY id DESC LIMIT 100",
        )
        .bind(rig)
        .fetch_all(&self.pool)
        .await?;
        items.extend(done.iter().map(|row| item_from(row).view(None)));
        Ok(QueueView { rig: rig.to_string(), state, paused_reason, items, estimated_s })
    }

    /// Pauses the queue (after the run going now), saying why; a `queue_paused` event records it.
    async fn pause(&self, state: &AppState, rig: &str, reason: &str) -> sqlx::Result<()> {
        self.set_state(rig, QueueState::Paused, Some(reason)).await?;
        let event = json!({"kind": "queue_paused", "reason": reason});
        state.archive.add_event(None, Some(rig), "queue_paused", &event).await?;
        tracing::warn!(rig, why = crate::logging::why(reason).as_str(), "queue paused");
        Ok(())
    }
}

/// What the worker does next.
enum Step {
    Wait,
    Run { item: Box<Item>, experiment: Value },
}

async fn next_step(state: &AppState, rig: &str) -> sqlx::Result<Step> {
    let queues = &state.queues;
    if queues.state(rig).await?.0 != QueueState::Running {
        return Ok(Step::Wait);
    }
    for item in queues.pending(rig).await? {
        match item.experiments.get(item.next_index).cloned() {
            Some(experiment) => return Ok(Step::Run { item: Box::new(item), experiment }),
            // Done only if every run of it went well; a run's trouble is in its detail.
            None => queues.finish(item.id, if item.detail.is_some() { "failed" } else { "done" }, None).await?,
        }
    }
    queues.set_state(rig, QueueState::Idle, None).await?;
    Ok(Step::Wait)
}

/// One rule for who may act on a rig's queue: an admin; the owner of the item acted on (`item`);
/// or whoever holds the rig's lease (taking it when it is free). Anyone else gets 409 naming the
/// holder, as a stop or a gain change does.
fn may_act_on_queue(state: &AppState, rig: &str, caller: &Principal, item: Option<&Item>) -> ApiResult<()> {
    if caller.role >= Role::Admin || item.is_some_and(|item| item.is_owned_by(caller)) {
        return Ok(());
    }
    state.leases.claim(rig, caller, LeaseKind::Request).map(|_| ())
}

/// An item whose owner may no longer launch: it fails, the queue pauses saying why, and the audit
/// log records the refusal (as the server's own act).
async fn refuse_lapsed(state: &AppState, rig: &str, item: &Item, why: &str) -> sqlx::Result<()> {
    let queues = &state.queues;
    queues.set_running(rig, None);
    let reason = format!("item {}: not launched: its owner may no longer launch ({why})", item.id);
    queues.finish(item.id, "failed", Some(&reason)).await?;
    let entry = crate::auth::audit::Entry {
        actor: Some(item.owner.clone()),
        role: Some(item.owner_role.clone()),
        via: "server".into(),
        action: "queue_launch".into(),
        rig: Some(rig.to_string()),
        status: 403,
        message: Some(reason.clone()),
        ..Default::default()
    };
    if let Err(e) = crate::auth::audit::record(&state.archive.pool, &entry).await {
        crate::coalesce::error("audit", || format!("recording a refused queue launch: {e}"));
    }
    queues.pause(state, rig, &format!("{reason}: check the queue, then resume")).await
}

/// Why a run should pause an unattended queue, if it should.
fn trouble(run: &crate::archive::RunRecord) -> Option<String> {
    if run.status != RunStatus::Completed {
        let words = |v: Value| v.as_str().unwrap_or("?").to_string();
        let status = words(serde_json::to_value(run.status).unwrap_or_default());
        let end = run.end_reason.map(|e| format!(" ({})", words(serde_json::to_value(e).unwrap_or_default())));
        return Some(format!("run {} ended {status}{}", run.id, end.unwrap_or_default()));
    }
    if run.metrics.get("settled") == Some(&Value::Bool(false)) {
        return Some(format!("run {} did not settle", run.id));
    }
    // A tracking run (sine, square, chirp) has no settling: its trouble is an oscillation.
    if let Some(o) = run.metrics.get("sustained_oscillation").filter(|o| !o.is_null()) {
        let (amplitude, hz) =
            (o["amplitude_deg"].as_f64().unwrap_or(f64::NAN), o["frequency_hz"].as_f64().unwrap_or(f64::NAN));
        return Some(format!("run {} kept oscillating ({amplitude:.2}° at {hz:.1} Hz)", run.id));
    }
    None
}

/// One rig's queue worker, for as long as the server runs.
pub async fn worker(state: AppState, rig: String) {
    let wake = state.queues.wake(&rig);
    loop {
        let step = match next_step(&state, &rig).await {
            Ok(step) => step,
            Err(e) => {
                tracing::error!("rig {rig}: queue: {e}");
                tokio::time::sleep(Duration::from_secs(1)).await;
                continue;
            }
        };
        let Step::Run { item, experiment } = step else {
            // Woken by every change; a second's timeout is only a safety net.
            let _ = tokio::time::timeout(Duration::from_secs(1), wake.notified()).await;
            continue;
        };
        if let Err(e) = run_one(&state, &rig, item, experiment).await {
            tracing::error!("rig {rig}: queue: {e}");
        }
    }
}

/// An item's stored description as the launch service takes it, with the acknowledgement and model
/// it was queued with.
fn stored_launch(experiment: Value, item: &Item) -> ApiResult<crate::launch::Launch> {
    let mut written = WrittenSpec::try_from(experiment)?;
    let assumptions = crate::preflight::Assumptions::take_from(&mut written)?;
    Ok(crate::launch::Launch { written, assumptions, queue_item: Some(item.id), batch_id: item.batch_id })
}

async fn run_one(state: &AppState, rig: &str, item: Box<Item>, experiment: Value) -> sqlx::Result<()> {
    let queues = &state.queues;
    if !queues.claim(item.id, item.next_index).await? {
        // Another worker launches this one.
        return Ok(());
    }
    queues.set_running(rig, Some(item.id));
    // The owner's authority now, not when the item was queued: a disabled, demoted or revoked
    // owner's items do not run.
    let owner = item.owner();
    let role = match state.accounts.authority_now(&owner).await? {
        Ok(role) if role >= Role::Operator => role,
        Ok(role) => {
            let why = format!("{} is now a {}, who may not launch", item.owner, role.as_str());
            return refuse_lapsed(state, rig, &item, &why).await;
        }
        Err(why) => return refuse_lapsed(state, rig, &item, &why).await,
    };
    let owner = Principal { name: owner.name, role, via: Via::Token, id: owner.id, token_id: owner.token_id };
    let launched = match stored_launch(experiment, &item) {
        Ok(launch) => crate::launch::launch_realtime(state, rig, launch, &owner).await,
        Err(e) => Err(e),
    };
    let run_id = match launched {
        Ok(run_id) => run_id,
        Err(e) => {
            queues.set_running(rig, None);
            let reason = format!("item {}: the launch was refused: {e}", item.id);
            queues.finish(item.id, "failed", Some(&reason)).await?;
            return queues.pause(state, rig, &reason).await;
        }
    };
    queues.launched(&item, run_id).await?;
    if let Some(tag) = &item.tag {
        let _ = state.archive.update_notes_tags(run_id, None, Some(std::slice::from_ref(tag))).await;
    }
    // Wait for the run's end (the launch keeps the owner's lease while it runs).
    let run = loop {
        tokio::time::sleep(POLL).await;
        match state.archive.run(run_id).await? {
            Some(run) if !matches!(run.status, RunStatus::Queued | RunStatus::Running) => break run,
            Some(_) => {}
            None => return Err(sqlx::Error::Protocol(format!("run {run_id} vanished from the archive"))),
        }
    };
    queues.set_running(rig, None);
    let last = item.next_index + 1 >= item.experiments.len();
    if let Some(reason) = trouble(&run) {
        queues.set_item_status(item.id, "queued").await?;
        sqlx::query("UPDATE queue_items SET detail = $1 WHERE id = $2")
            .bind(&reason)
            .bind(item.id)
            .execute(&queues.pool)
            .await?;
        if last {
            queues.finish(item.id, "failed", Some(&reason)).await?;
        }
        // An abort or a pause already said why; do not overwrite it.
        if queues.state(rig).await?.0 == QueueState::Running {
            queues.pause(state, rig, &format!("{reason}: check the rig, then resume")).await?;
        }
        return Ok(());
    }
    if last {
        queues.finish(item.id, if item.detail.is_some() { "failed" } else { "done" }, None).await?;
    } else {
        queues.set_item_status(item.id, "queued").await?;
    }
    // The rig returns to rest in its safe state, then rests `rest_s`, before the next run.
    let waited = wait_for_rest(state, rig).await;
    if item.rest_s > 0.0 {
        tokio::time::sleep(Duration::from_secs_f64(item.rest_s)).await;
    }
    let event = json!({"kind": "queue_rested", "item": item.id, "after_run": run_id,
                       "returned_to_rest_s": waited.as_secs_f64(), "rest_s": item.rest_s});
    state.archive.add_event(Some(run_id), Some(rig), "queue_rested", &event).await?;
    Ok(())
}

/// Within this of θ = 0, and moving less than this between two readings, the arm is at rest.
const REST_DEG: f64 = 0.3;
const STILL_DEG: f64 = 0.05;
/// The longest the queue waits for the arm to come to rest.
const REST_TIMEOUT: Duration = Duration::from_secs(10);

/// Waits until the arm is back at rest (the rig holds its safe state after a run): how long it took.
async fn wait_for_rest(state: &AppState, rig: &str) -> Duration {
    let started = std::time::Instant::now();
    let Some(handle) = state.rigs.get(rig) else { return Duration::ZERO };
    let mut previous: Option<f64> = None;
    let mut still = 0;
    while started.elapsed() < REST_TIMEOUT {
        let theta = handle.core_state().await.map(|c| c.theta_deg);
        if let (Some(theta), Some(before)) = (theta, previous)
            && theta.abs() < REST_DEG
            && (theta - before).abs() < STILL_DEG
        {
            still += 1;
            if still >= 3 {
                break;
            }
        } else {
            still = 0;
        }
        previous = theta;
        tokio::time::sleep(POLL).await;
    }
    started.elapsed()
}

// ---------------------------------------------------------------- the REST routes

/// The realtime descriptions an item expands to, each checked against the rig's start rules.
async fn expand_item(state: &AppState, rig: &str, item: &NewItem) -> ApiResult<Vec<Value>> {
    let base = match (&item.experiment, &item.sweep) {
        (Some(experiment), None) => vec![experiment.clone()],
        (None, Some(sweep)) => crate::simulate::expand(sweep)?,
        _ => return Err(ApiError::invalid("give exactly one of experiment and sweep", Some("experiment".into()))),
    };
    let repeat = item.repeat.unwrap_or(1);
    if !(1..=MAX_REPEAT).contains(&repeat) {
        return Err(ApiError::invalid(format!("repeat must be 1..={MAX_REPEAT}"), Some("repeat".into())));
    }
    let total = base.len() * repeat as usize;
    if total > MAX_ITEM_EXPERIMENTS {
        return Err(ApiError::invalid(
            format!(
                "{} experiments × repeat {repeat} = {total}: an item holds at most {MAX_ITEM_EXPERIMENTS}",
                base.len()
            ),
            Some("repeat".into()),
        ));
    }
    let handle = crate::http::rig(state, rig)?;
    let description = handle.description().await;
    let description = description.ok_or_else(|| ApiError::Unavailable(format!("rig {rig} is not connected")))?;
    let mut checked = Vec::with_capacity(base.len());
    for (i, experiment) in base.into_iter().enumerate() {
        let mut experiment = WrittenSpec::try_from(experiment).map_err(|_| {
            ApiError::invalid(format!("experiment {i} must be a JSON object"), Some("experiment".into()))
        })?;
        experiment.take("mode");
        experiment.take("rig");
        description.complete(&mut experiment);
        let mut spec_json = experiment.clone();
        crate::preflight::Assumptions::take_from(&mut spec_json).map_err(|e| e.in_experiment(i))?;
        // The item's schema leaves descriptions free-form: one that does not parse is a 422 naming it.
        let spec = spec_json.parse().map_err(|e| {
            ApiError::invalid(format!("experiment {i}: not a description: {e}"), Some("experiment".into()))
        })?;
        let config = description.check_start(&spec).map_err(|e| ApiError::from(e).in_experiment(i))?;
        crate::simulate::check_budget(&config, crate::simulate::MAX_REALTIME_SAMPLES)
            .map_err(|e| e.in_experiment(i))?;
        checked.push(experiment.to_value());
    }
    let mut all = Vec::with_capacity(total);
    for _ in 0..repeat {
        all.extend(checked.iter().cloned());
    }
    Ok(all)
}

#[utoipa::path(
    get,
    path = "/rigs/{rig}/queue",
    tag = "queue",
    params(("rig" = String, Path, description = "Rig name")),
    responses(
        (status = 200, description = "The rig's queue: its state, the items still to run, then the finished ones", body = QueueView),
        crate::http::NoSuchRig
    )
)]
pub async fn get_queue(State(state): State<AppState>, RigParam(handle): RigParam) -> ApiResult<Json<QueueView>> {
    let rig = handle.name.as_str();
    Ok(Json(state.queues.view(rig).await?))
}

#[utoipa::path(
    post,
    path = "/rigs/{rig}/queue",
    tag = "queue",
    params(("rig" = String, Path, description = "Rig name")),
    request_body(content = NewItem, content_type = "application/json"),
    responses(
        (status = 201, description = "Queued; it runs when the queue is running and its turn comes", body = ItemCreated),
        (status = 422, description = "A description the rig cannot run, or too many experiments", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 429, description = "The rig's queue holds 1000 items, or 10,000 waiting experiments, already (Retry-After says when to try again)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 503, description = "The rig is not connected", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::JsonBodyErrors,
        crate::http::NoSuchRig
    )
)]
pub async fn add_item(
    State(state): State<AppState>,
    Caller(caller): Caller,
    RigParam(handle): RigParam,
    Body(item): Body<NewItem>,
) -> ApiResult<(StatusCode, Json<ItemCreated>)> {
    let rig = handle.name.as_str();
    let (created, _) = enqueue(&state, rig, &item, &caller, None).await?;
    Ok((StatusCode::CREATED, Json(created)))
}

/// Most items waiting in one rig's queue (more get 429).
pub const MAX_PENDING_ITEMS: i64 = 1000;
/// Most experiments waiting in one rig's queue, all items together (more get 429): a day and more
/// of 10 s runs, and a bound on what the queue's page and worker read (every waiting description).
pub const MAX_PENDING_EXPERIMENTS: i64 = 10_000;

/// Validates and queues `item` on `rig` as `caller`; with `batch`, as a realtime batch (the batch is
/// recorded with this request and its runs carry its id). The item, and the batch's id.
pub async fn enqueue(
    state: &AppState,
    rig: &str,
    item: &NewItem,
    caller: &Principal,
    batch: Option<&Value>,
) -> ApiResult<(ItemCreated, Option<i64>)> {
    let rest_s = item.rest_s.unwrap_or(0.0);
    if !(rest_s.is_finite() && (0.0..=MAX_REST_S).contains(&rest_s)) {
        return Err(ApiError::invalid(format!("rest_s must be 0..={MAX_REST_S}"), Some("rest_s".into())));
    }
    // What waits already: items, and the experiments they have still to launch.
    let row = sqlx::query(sqlx::AssertSqlSafe(format!(
        "SELECT COUNT(*), CAST(COALESCE(SUM({} - next_index), 0) AS BIGINT) FROM queue_items
         WHERE rig = $1 AND status IN ('queued', 'running')",
        crate::db::Engine::of(&state.archive.pool).json_array_length("experiments")
    )))
    .bind(rig)
    .fetch_one(&state.archive.pool)
    .await?;
    let (pending, waiting): (i64, i64) = (row.get(0), row.get(1));
    if pending >= MAX_PENDING_ITEMS {
        return Err(ApiError::TooBusy {
            detail: format!("rig {rig}'s queue holds {pending} items, the most it takes"),
            retry_after_s: 60,
        });
    }
    let experiments = expand_item(state, rig, item).await?;
    if waiting + experiments.len() as i64 > MAX_PENDING_EXPERIMENTS {
        return Err(ApiError::TooBusy {
            detail: format!(
                "rig {rig}'s queue has {waiting} experiments waiting; {} more would pass the {MAX_PENDING_EXPERIMENTS} it takes",
                experiments.len()
            ),
            retry_after_s: 60,
        });
    }
    let batch_id = match batch {
        Some(request) => Some(state.archive.create_batch(experiments.len() as i64, request).await?),
        None => None,
    };
    let request = json!({"experiment": item.experiment, "sweep": item.sweep, "repeat": item.repeat, "rest_s": item.rest_s, "tag": item.tag});
    let row = sqlx::query(
        "INSERT INTO queue_items (rig, position, status, request, experiments, rest_s, tag, owner, owner_role,
                                  owner_user_id, owner_token_id, created_at, batch_id)
         VALUES ($1, (SELECT COALESCE(MAX(position), 0) + 1 FROM queue_items WHERE rig = $2), 'queued', $3, $4, $5, $6, $7, $8, $9, $10, $11, $12)
         RETURNING id",
    )
    .bind(rig)
    .bind(rig)
    .bind(request.to_string())
    .bind(Value::Array(experiments.clone()).to_string())
    .bind(rest_s)
    .bind(&item.tag)
    .bind(&caller.name)
    .bind(caller.role.as_str())
    .bind(match caller.id {
        PrincipalId::User(id) => Some(id),
        _ => None,
    })
    .bind(caller.token_id)
    .bind(crate::archive::now())
    .bind(batch_id)
    .fetch_one(&state.archive.pool)
    .await?;
    let estimated_s = experiments.iter().map(|e| duration_of(e) + rest_s).sum();
    // An idle queue starts on its own; a paused one waits for a resume.
    if state.queues.state(rig).await?.0 == QueueState::Idle {
        state.queues.set_state(rig, QueueState::Running, None).await?;
    }
    state.queues.wake(rig).notify_one();
    Ok((ItemCreated { item_id: row.get(0), experiments: experiments.len(), estimated_s }, batch_id))
}

#[utoipa::path(
    patch,
    path = "/rigs/{rig}/queue/{item_id}",
    tag = "queue",
    params(("rig" = String, Path, description = "Rig name"), ("item_id" = i64, Path, description = "Queue item")),
    request_body(content = MoveItem, content_type = "application/json"),
    responses(
        (status = 200, description = "Moved: the queue as it is now", body = QueueView),
        (status = 400, description = "Malformed JSON body or item id", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such rig or item", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 409, description = "The item is running or finished", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::BodySizeAndType
    )
)]
pub async fn move_item(
    State(state): State<AppState>,
    Caller(caller): Caller,
    RigParam(handle): RigParam,
    Path((_, item_id)): Path<(String, i64)>,
    Body(moved): Body<MoveItem>,
) -> ApiResult<Json<QueueView>> {
    let rig = handle.name.as_str();
    let item =
        state.queues.item(rig, item_id).await?.ok_or_else(|| ApiError::NotFound(format!("no item {item_id}")))?;
    may_act_on_queue(&state, rig, &caller, Some(&item))?;
    if item.status != "queued" || state.queues.running_item(rig) == Some(item_id) {
        return Err(ApiError::Conflict {
            detail: format!("item {item_id} is {}: it cannot move", item.status),
            running_run: None,
        });
    }
    let mut order: Vec<i64> =
        state.queues.pending(rig).await?.iter().map(|i| i.id).filter(|id| *id != item_id).collect();
    if moved.position < 1 {
        return Err(ApiError::invalid("position must be 1 or more (1 is next)", Some("position".into())));
    }
    let at = (moved.position as usize).clamp(1, order.len() + 1) - 1;
    // The running item stays first.
    let at = match state.queues.running_item(rig) {
        Some(running) if order.first() == Some(&running) => at.max(1),
        _ => at,
    };
    order.insert(at.min(order.len()), item_id);
    let mut tx = state.archive.pool.begin().await?;
    for (i, id) in order.iter().enumerate() {
        sqlx::query("UPDATE queue_items SET position = $1 WHERE id = $2")
            .bind(i as f64 + 1.0)
            .bind(id)
            .execute(&mut *tx)
            .await?;
    }
    tx.commit().await?;
    Ok(Json(state.queues.view(rig).await?))
}

#[utoipa::path(
    delete,
    path = "/rigs/{rig}/queue/{item_id}",
    tag = "queue",
    params(("rig" = String, Path, description = "Rig name"), ("item_id" = i64, Path, description = "Queue item")),
    responses(
        (status = 200, description = "Removed: the queue as it is now", body = QueueView),
        (status = 400, description = "An item id that is not a number", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such rig or item", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 409, description = "The item is running (abort the queue) or finished", body = crate::http::Problem, content_type = "application/problem+json")
    )
)]
pub async fn remove_item(
    State(state): State<AppState>,
    Caller(caller): Caller,
    RigParam(handle): RigParam,
    Path((_, item_id)): Path<(String, i64)>,
) -> ApiResult<Json<QueueView>> {
    let rig = handle.name.as_str();
    let item =
        state.queues.item(rig, item_id).await?.ok_or_else(|| ApiError::NotFound(format!("no item {item_id}")))?;
    may_act_on_queue(&state, rig, &caller, Some(&item))?;
    if item.status != "queued" || state.queues.running_item(rig) == Some(item_id) {
        let detail =
            format!("item {item_id} is {}: only a queued item is removed (abort stops a running one)", item.status);
        return Err(ApiError::Conflict { detail, running_run: None });
    }
    state.queues.finish(item_id, "removed", None).await?;
    Ok(Json(state.queues.view(rig).await?))
}

#[utoipa::path(
    post,
    path = "/rigs/{rig}/queue/pause",
    tag = "queue",
    params(("rig" = String, Path, description = "Rig name")),
    responses(
        (status = 200, description = "Paused: no new run starts (the one going now finishes)", body = QueueView),
        crate::http::NoSuchRig
    )
)]
pub async fn pause_queue(
    State(state): State<AppState>,
    Caller(caller): Caller,
    RigParam(handle): RigParam,
) -> ApiResult<Json<QueueView>> {
    let rig = handle.name.as_str();
    may_act_on_queue(&state, rig, &caller, None)?;
    state.queues.pause(&state, rig, &format!("paused by {}", caller.name)).await?;
    Ok(Json(state.queues.view(rig).await?))
}

#[utoipa::path(
    post,
    path = "/rigs/{rig}/queue/resume",
    tag = "queue",
    params(("rig" = String, Path, description = "Rig name")),
    responses(
        (status = 200, description = "Running: the next item's next experiment starts", body = QueueView),
        crate::http::NoSuchRig
    )
)]
pub async fn resume_queue(
    State(state): State<AppState>,
    Caller(caller): Caller,
    RigParam(handle): RigParam,
) -> ApiResult<Json<QueueView>> {
    let rig = handle.name.as_str();
    // Resuming runs the next item as its owner: only they (holding the lease) or an admin may. An
    // admin resuming somebody else's items hands the rig to the queue (their lease, if they hold
    // it, is given back, so that the owner's launch takes it).
    let pending = state.queues.pending(rig).await?;
    if caller.role >= Role::Admin
        && let Some(next) = pending.first()
        && !next.is_owned_by(&caller)
    {
        state.leases.release_own(rig, &caller);
    }
    if caller.role < Role::Admin
        && let Some(next) = pending.first()
    {
        if !next.is_owned_by(&caller) {
            return Err(ApiError::Conflict {
                detail: format!(
                    "the next item ({}) is {}'s: they or an admin resume the queue (it runs their items as them)",
                    next.id, next.owner
                ),
                running_run: None,
            });
        }
        state.leases.claim(rig, &caller, LeaseKind::Request)?;
    }
    state.queues.set_state(rig, QueueState::Running, None).await?;
    state.queues.wake(rig).notify_one();
    Ok(Json(state.queues.view(rig).await?))
}

#[utoipa::path(
    post,
    path = "/rigs/{rig}/queue/abort",
    tag = "queue",
    params(("rig" = String, Path, description = "Rig name")),
    responses(
        (status = 200, description = "Paused, and the queue's run going now stopped (safe state)", body = QueueView),
        (status = 503, description = "The rig's core did not answer the stop", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::NoSuchRig
    )
)]
pub async fn abort_queue(
    State(state): State<AppState>,
    Caller(caller): Caller,
    RigParam(handle): RigParam,
) -> ApiResult<Json<QueueView>> {
    let rig = handle.name.as_str();
    may_act_on_queue(&state, rig, &caller, None)?;
    state.queues.pause(&state, rig, &format!("aborted by {}", caller.name)).await?;
    if state.queues.running_item(rig).is_some() && handle.running_run().await.is_some() {
        handle.request(rt_core::protocol::ClientMessage::Stop).await?;
    }
    Ok(Json(state.queues.view(rig).await?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::archive::{Archive, NewRun};
    use crate::status::RunStatus;

    /// An item on rig `sim` of `tech`'s, at `position`, in `status`, expanding to `experiments`
    /// (empty descriptions); its id.
    async fn item_of(pool: &crate::db::Pool, position: f64, status: &str, experiments: usize) -> i64 {
        sqlx::query_scalar(
            "INSERT INTO queue_items (rig, position, status, request, experiments, owner, owner_role, created_at)
             VALUES ('sim', $1, $2, '{}', $3, 'tech', 'operator', '2026-12-17T00:00:00Z') RETURNING id",
        )
        .bind(position)
        .bind(status)
        .bind(serde_json::to_string(&vec![json!({}); experiments]).expect("serializes"))
        .fetch_one(pool)
        .await
        .expect("an item")
    }

    /// An item the queue was running when the server died, with one run launched for it whose
    /// status is `run_status` when the archive comes back (before `interrupt_leftovers`).
    async fn crashed_item(archive: &Archive, run_status: RunStatus) -> i64 {
        let item = item_of(&archive.pool, 1.0, "running", 2).await;
        let spec = json!({});
        let run = NewRun {
            rig: Some("sim"),
            muscle: "rub-125",
            mode: "realtime",
            spec: &spec,
            controller_kind: Some("pi"),
            reference_kind: "step",
            rate_hz: 1000.0,
            status: run_status,
            batch_id: None,
            launched_by: Some("tech"),
            queue_item: Some(item),
            core_version: None,
            rig_file_sha256: None,
        };
        archive.create_run(run).await.expect("a run");
        item
    }

    async fn item_after_recovery(run_status: RunStatus) -> (String, Option<String>, i64) {
        let dir = tempfile::tempdir().expect("a temp dir");
        let archive = Archive::open(dir.path()).await.expect("an archive");
        let item = crashed_item(&archive, run_status).await;
        archive.interrupt_leftovers().await.expect("leftovers settled");
        Queues::new(archive.pool.clone()).recover(&["sim".to_string()]).await.expect("recovered");
        let row = sqlx::query("SELECT status, detail, next_index FROM queue_items WHERE id = $1")
            .bind(item)
            .fetch_one(&archive.pool)
            .await
            .expect("the item");
        (row.get("status"), row.get("detail"), row.get("next_index"))
    }

    #[tokio::test]
    async fn a_run_cut_by_the_crash_is_reported_interrupted_and_not_repeated() {
        let (status, detail, next_index) = item_after_recovery(RunStatus::Running).await;
        assert_eq!((status.as_str(), next_index), ("queued", 1));
        assert!(detail.as_deref().is_some_and(|d| d.contains("interrupted")), "{detail:?}");
    }

    #[tokio::test]
    async fn a_run_that_completed_just_before_the_crash_is_not_called_interrupted() {
        let (status, detail, next_index) = item_after_recovery(RunStatus::Completed).await;
        assert_eq!((status.as_str(), next_index), ("queued", 1));
        assert_eq!(detail, None, "the run completed: nothing went wrong with it");
    }

    /// Two servers' workers (each its own pool) racing, in opposite orders, to claim the launch of
    /// each of 100 items: every item is launched by exactly one.
    async fn a_hundred_items_raced_for_by_two_workers_are_each_claimed_once(one: Archive, two: Archive) {
        let mut ids = Vec::new();
        for i in 0..100 {
            let id = item_of(&one.pool, f64::from(i), "queued", 1).await;
            ids.push(id);
        }
        let race = |archive: Archive, ids: Vec<i64>| {
            tokio::spawn(async move {
                let queues = Queues::new(archive.pool.clone());
                let mut won = Vec::new();
                for id in ids {
                    if queues.claim(id, 0).await.expect("a claim is answered") {
                        won.push(id);
                    }
                }
                won
            })
        };
        let reversed: Vec<i64> = ids.iter().rev().copied().collect();
        let (a, b) = (race(one, ids.clone()), race(two, reversed));
        let (mut a, b) = (a.await.unwrap(), b.await.unwrap());
        assert!(
            a.iter().all(|id| !b.contains(id)),
            "an item was claimed by both: {:?}",
            a.iter().filter(|id| b.contains(id)).collect::<Vec<_>>()
        );
        a.extend(b);
        a.sort_unstable();
        assert_eq!(a, ids, "every item is claimed by one of them");
    }

    #[tokio::test]
    async fn on_postgresql_no_item_is_launched_twice_by_two_servers_racing_for_it() {
        let Some(pg) = system_tests::postgres::Postgres::start() else { return };
        let url = pg.create_database("race");
        let (d1, d2) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let one = Archive::open_postgres(&url, d1.path()).await.expect("server one's archive");
        let two = Archive::open_postgres(&url, d2.path()).await.expect("server two's archive");
        a_hundred_items_raced_for_by_two_workers_are_each_claimed_once(one, two).await;
    }

    #[tokio::test]
    async fn on_sqlite_no_item_is_launched_twice_by_two_pools_racing_for_it() {
        let dir = tempfile::tempdir().unwrap();
        let one = Archive::open(dir.path()).await.expect("an archive");
        let two = Archive::open(dir.path()).await.expect("the same archive again");
        a_hundred_items_raced_for_by_two_workers_are_each_claimed_once(one, two).await;
    }

    #[tokio::test]
    async fn a_claimed_launch_is_not_claimed_again_and_the_next_experiment_is() {
        let dir = tempfile::tempdir().unwrap();
        let archive = Archive::open(dir.path()).await.expect("an archive");
        let queues = Queues::new(archive.pool.clone());
        let id = item_of(&archive.pool, 1.0, "queued", 2).await;
        assert!(queues.claim(id, 0).await.unwrap());
        assert!(!queues.claim(id, 0).await.unwrap(), "claimed twice");
        assert!(!queues.claim(id, 1).await.unwrap(), "experiment 1 before experiment 0 was launched");
        sqlx::query("UPDATE queue_items SET next_index = 1, status = 'queued' WHERE id = $1")
            .bind(id)
            .execute(&archive.pool)
            .await
            .unwrap();
        assert!(queues.claim(id, 1).await.unwrap());
        // A restart frees a claim whose launch it cut short (and counts the runs really launched:
        // none here, so experiment 0 is next again).
        sqlx::query("UPDATE queue_items SET status = 'running' WHERE id = $1")
            .bind(id)
            .execute(&archive.pool)
            .await
            .unwrap();
        queues.recover(&["sim".to_string()]).await.unwrap();
        assert!(queues.claim(id, 0).await.unwrap(), "a claim survives no restart");
    }
}
