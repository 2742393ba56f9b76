//! `POST /experiments`: a simulated run on a worker, or a realtime one through `crate::launch`.

use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;
use serde_json::{Value, json};

use crate::AppState;
use crate::auth::Caller;
use crate::error::{ApiError, ApiResult};
use crate::http::Body;
use crate::openapi::RunCreated;
use crate::simulate;

/// `POST /experiments`: the description of `rt-core simulate` plus `rig` and `mode`.
#[utoipa::path(
    post,
    path = "/experiments",
    tag = "runs",
    request_body(content = crate::openapi::ExperimentRequest, content_type = "application/json"),
    responses(
        (status = 201, description = "Run created (simulated in the background, or launched on the rig)", body = crate::openapi::RunCreated),
        (status = 409, description = "The rig already runs an experiment (running_run names it)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid experiment description or mode, or more samples than a run may have, or a simulated run larger than the simulation queue holds even when empty (it can never fit; field duration_s)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 429, description = "The simulation queue is full, and the run would fit once it drains, or (realtime) the server's pre-flight dry runs stayed busy for 30 s (Retry-After says when to try again)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 503, description = "The rig is not connected, or its core refused or did not answer the start", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 507, description = "The archive's disk has no room for the run", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged)", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::JsonBodyErrors,
        crate::http::NoSuchRig
    )
)]
pub async fn post_experiment(
    State(state): State<AppState>,
    Caller(caller): Caller,
    Body(mut body): Body,
) -> ApiResult<(StatusCode, Json<RunCreated>)> {
    let object = body.as_object_mut().ok_or_else(|| ApiError::bad_request("the body must be a JSON object"))?;
    let mode = object.remove("mode").unwrap_or(json!("simulate"));
    let rig_name = object.remove("rig");
    let run_id = match mode.as_str() {
        Some("simulate") => {
            let (spec, config) = simulate::prepare(&body)?;
            let ticket = state.simulations.admit(&state.archive, &[&config], None)?.pop().expect("one ticket a run");
            let run_id = simulate::create(&state.archive, &body, &spec, &config, None, &caller.name).await?;
            let queue = state.simulations.clone();
            tokio::spawn(simulate::run_on_worker(state.archive.clone(), queue, ticket, run_id, config));
            run_id
        }
        Some("realtime") => {
            let name = rig_name
                .as_ref()
                .and_then(Value::as_str)
                .ok_or_else(|| ApiError::invalid("a realtime experiment needs \"rig\"", Some("rig".into())))?;
            // The queue holds the rig while it runs, its rests between runs included.
            let queue_running = state.queues.state(name).await?.0 == crate::queue::QueueState::Running;
            if let Some(item) = state.queues.running_item(name).or(queue_running.then_some(0)) {
                return Err(ApiError::Conflict {
                    detail: if item > 0 {
                        format!("rig {name} is running its queue (item {item}): add this to the queue, or pause it")
                    } else {
                        format!(
                            "rig {name} is running its queue (resting between runs): add this to the queue, or pause it"
                        )
                    },
                    running_run: None,
                });
            }
            crate::launch::launch_realtime(&state, name, body, &caller, None, None).await?
        }
        _ => return Err(ApiError::invalid("mode must be \"realtime\" or \"simulate\"", Some("mode".into()))),
    };
    Ok((StatusCode::CREATED, Json(RunCreated { run_id })))
}
