//! The WebSocket routes: a rig's live stream and an archived run's replay.

use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::{State, WebSocketUpgrade};
use axum::response::Response;
use serde::Deserialize;

use super::runs::run_or_404;
use crate::AppState;
use crate::auth::Caller;
use crate::error::{ApiError, ApiResult};
use crate::http::{Path, Query, rig};
use crate::{live, replay};

#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct LiveQuery {
    /// Frames a second (1..=200, default 30).
    #[param(minimum = 1, maximum = 200)]
    fps: Option<f64>,
}

#[utoipa::path(
    get,
    path = "/rigs/{rig}/live",
    tag = "rigs",
    params(("rig" = String, Path, description = "Rig name"), LiveQuery),
    responses(
        (status = 101, description = "WebSocket upgrade: the rig's live stream"),
        (status = 400, description = "Query string that does not parse, or not a WebSocket upgrade", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "fps outside 1..=200", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 429, description = "This user or token holds its share of live connections already (--max-viewers-per-principal); Retry-After says when to try again", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 503, description = "Every viewer place is taken (--max-viewers)", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::NoSuchRig
    )
)]
pub async fn live(
    State(state): State<AppState>,
    Path(name): Path<String>,
    Query(q): Query<LiveQuery>,
    headers: axum::http::HeaderMap,
    session: Option<axum::Extension<tower_sessions::Session>>,
    Caller(caller): Caller,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> ApiResult<Response> {
    let rig = rig(&state, &name)?;
    let fps = q.fps.unwrap_or(30.0);
    if !(fps.is_finite() && (1.0..=200.0).contains(&fps)) {
        return Err(ApiError::invalid("fps must be 1..=200", Some("fps".into())));
    }
    let seat = state.viewers.take(&caller)?;
    // A plain GET (or a broken upgrade) gets a problem document saying what this route is.
    let ws = ws.map_err(|e| ApiError::Rejected {
        status: e.status(),
        detail: format!("{}: this route is the rig's live WebSocket (see PROTOCOL.md)", e.body_text()),
    })?;
    let ws = ws.max_message_size(live::CONTROL_MESSAGE_BYTES).max_frame_size(live::CONTROL_MESSAGE_BYTES);
    let credentials = crate::auth::guard::Credentials::new(&state, headers, session.map(|s| s.0));
    let idle = state.simulations.limits.socket_idle;
    Ok(ws.on_upgrade(move |socket| live::stream(socket, rig, fps, seat, credentials, idle)))
}

#[utoipa::path(
    get,
    path = "/runs/{id}/replay",
    tag = "runs",
    params(("id" = i64, Path, description = "Run id"), replay::ReplayQuery),
    responses(
        (status = 101, description = "WebSocket upgrade: the run played back in the live view's frames (see server/src/replay.rs)"),
        (status = 400, description = "Query string that does not parse, or not a WebSocket upgrade", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "speed outside 0.1..=10, or a negative from_s", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 429, description = "This user or token holds its share of live connections already (--max-viewers-per-principal); Retry-After says when to try again", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 503, description = "Every viewer place is taken (--max-viewers)", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::NoSuchRun
    )
)]
pub async fn replay_run(
    State(state): State<AppState>,
    Path(id): Path<i64>,
    Query(q): Query<replay::ReplayQuery>,
    headers: axum::http::HeaderMap,
    session: Option<axum::Extension<tower_sessions::Session>>,
    Caller(caller): Caller,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> ApiResult<Response> {
    let run = run_or_404(&state, id).await?;
    let options = q.check()?;
    let ws = ws.map_err(|e| ApiError::Rejected {
        status: e.status(),
        detail: format!("{}: this route replays the run over a WebSocket", e.body_text()),
    })?;
    // A replay is a viewer like any other: it takes one of the `--max-viewers` places.
    let seat = state.viewers.take(&caller)?;
    let ws = ws.max_message_size(live::CONTROL_MESSAGE_BYTES).max_frame_size(live::CONTROL_MESSAGE_BYTES);
    let archive = state.archive.clone();
    let credentials = crate::auth::guard::Credentials::new(&state, headers, session.map(|s| s.0));
    let idle = state.simulations.limits.socket_idle;
    Ok(ws.on_upgrade(move |socket| async move {
        replay::stream(socket, archive, run, options, credentials, idle).await;
        drop(seat);
    }))
}
