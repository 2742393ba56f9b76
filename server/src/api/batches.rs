//! `/batches`: sweeps and lists of experiments, simulated on the workers or queued on a rig.

use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;
use serde::Deserialize;
use serde_json::Value;

use crate::AppState;
use crate::archive::RunFilter;
use crate::auth::Caller;
use crate::db::Engine;
use crate::error::{ApiError, ApiResult};
use crate::http::{Path, Query, Typed, list_limit, rig};
use crate::openapi::{BatchCreated, BatchList, BatchRequest, BatchRun, BatchStatus, Mode};
use crate::{jobs, simulate};

#[utoipa::path(
    post,
    path = "/batches",
    tag = "batches",
    request_body(content = crate::openapi::BatchRequest, content_type = "application/json"),
    responses(
        (status = 202, description = "Batch accepted; its runs simulate in the background, or (mode realtime) run from the rig's queue", body = crate::openapi::BatchCreated),
        (status = 404, description = "A realtime batch's rig does not exist", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 503, description = "A realtime batch's rig is not connected", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid list, grid or description, or more runs or samples than the simulation queue holds even when empty (they can never fit; field names the grid or experiments) (nothing runs)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 429, description = "The simulation queue is full, and the batch would fit once it drains (Retry-After says when to try again; a batch is admitted whole or not at all)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 507, description = "The archive's disk has no room for the batch", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged)", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::JsonBodyErrors
    )
)]
pub async fn post_batch(
    State(state): State<AppState>,
    Caller(caller): Caller,
    Typed(request): Typed<BatchRequest>,
) -> ApiResult<(StatusCode, Json<BatchCreated>)> {
    if request.mode == Mode::Realtime {
        return realtime_batch(&state, &caller, request).await;
    }
    let asked = request.asked();
    let batch = simulate::prepare_batch(&asked)?;
    let batch_id = match state.archive.engine() {
        Engine::Sqlite => {
            simulate::start_batch(&state.archive, &asked, batch, &state.simulations, &caller.name).await?
        }
        Engine::Postgres => jobs::start_batch(&state.archive, &asked, batch, &state.simulations, &caller.name).await?,
    };
    Ok((StatusCode::ACCEPTED, Json(BatchCreated { batch_id, queue_item: None })))
}

/// A realtime sweep: the batch's experiments queued on its rig as one item (with `repeat`, `rest_s`
/// and `tag` as the queue takes them); its runs belong to the batch as they are launched.
async fn realtime_batch(
    state: &AppState,
    caller: &crate::auth::Principal,
    request: BatchRequest,
) -> ApiResult<(StatusCode, Json<BatchCreated>)> {
    let name =
        request.rig.clone().ok_or_else(|| ApiError::invalid("a realtime batch needs \"rig\"", Some("rig".into())))?;
    rig(state, &name)?;
    let asked = request.asked();
    let sweep = Value::Object(request.sweep);
    let item = crate::queue::NewItem {
        experiment: None,
        repeat: request.repeat,
        rest_s: request.rest_s,
        tag: request.tag,
        sweep: Some(sweep),
    };
    let (created, batch_id) = crate::queue::enqueue(state, &name, &item, caller, Some(&asked)).await?;
    let batch_id =
        batch_id.ok_or_else(|| ApiError::Internal(anyhow::anyhow!("a realtime batch without a batch id")))?;
    Ok((StatusCode::ACCEPTED, Json(BatchCreated { batch_id, queue_item: Some(created.item_id) })))
}

#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct BatchesQuery {
    /// At most this many, newest first (1..=1000, default 50).
    #[param(minimum = 1, maximum = 1000)]
    limit: Option<i64>,
}

#[utoipa::path(
    get,
    path = "/batches",
    tag = "batches",
    params(BatchesQuery),
    responses(
        (status = 200, description = "Batches, newest first, with their progress and request", body = crate::openapi::BatchList),
        (status = 400, description = "Query string that does not parse", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "limit outside 1..=1000", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged)", body = crate::http::Problem, content_type = "application/problem+json")
    )
)]
pub async fn list_batches(State(state): State<AppState>, Query(q): Query<BatchesQuery>) -> ApiResult<Json<BatchList>> {
    let limit = list_limit(q.limit)?;
    Ok(Json(BatchList { batches: state.archive.batches(limit).await? }))
}

#[utoipa::path(
    get,
    path = "/batches/{id}",
    tag = "batches",
    params(("id" = i64, Path, description = "Batch id")),
    responses(
        (status = 200, description = "The batch and its runs", body = crate::openapi::BatchStatus),
        (status = 400, description = "Path id that is not an integer", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such batch", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged)", body = crate::http::Problem, content_type = "application/problem+json")
    )
)]
pub async fn get_batch(State(state): State<AppState>, Path(id): Path<i64>) -> ApiResult<Json<BatchStatus>> {
    let batch = state.archive.batch(id).await?.ok_or_else(|| ApiError::NotFound(format!("no batch {id}")))?;
    let grid = batch.request.get("grid").cloned().unwrap_or(Value::Null);
    let grid_paths: Vec<String> = grid.as_object().map(|g| g.keys().cloned().collect()).unwrap_or_default();
    let filter = RunFilter { batch_id: Some(id), limit: 10_000, ..RunFilter::default() };
    let (mut runs, _) = state.archive.runs(&filter).await?;
    runs.sort_by_key(|r| r.id);
    let runs: Vec<BatchRun> = runs
        .into_iter()
        .map(|r| {
            let params = grid_paths.iter().map(|p| (p.clone(), simulate::get_path(&r.spec, p))).collect();
            BatchRun { run_id: r.id, status: r.status, params, metrics: r.metrics }
        })
        .collect();
    Ok(Json(BatchStatus { batch_id: id, status: batch.status, total: batch.total, done: batch.done, grid, runs }))
}
