//! `POST /experiments`: a simulated run on a worker, or a realtime one through `crate::launch`.

use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;

use crate::AppState;
use crate::auth::Caller;
use crate::error::{ApiError, ApiResult};
use crate::http::Typed;
use crate::openapi::{ExperimentRequest, Mode, RunCreated};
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
    Typed(mut request): Typed<ExperimentRequest>,
) -> ApiResult<(StatusCode, Json<RunCreated>)> {
    let run_id = match request.mode {
        Mode::Simulate => {
            // A simulation is judged by its own plant: there is nothing to acknowledge or assume.
            for (given, field) in [(!request.acknowledge.is_empty(), "acknowledge"), (request.model.is_some(), "model")]
            {
                if given {
                    let detail = format!("{field} is for realtime launches (mode \"realtime\"); a simulation has none");
                    return Err(ApiError::invalid(detail, Some(field.into())));
                }
            }
            let written = &request.description;
            let (spec, config) = simulate::prepare(written)?;
            let ticket = state.simulations.admit(&state.archive, &[&config], None)?.pop().expect("one ticket a run");
            let run_id =
                simulate::create(&state.archive, &written.to_value(), &spec, &config, None, &caller.name).await?;
            let queue = state.simulations.clone();
            tokio::spawn(simulate::run_on_worker(state.archive.clone(), queue, ticket, run_id, config));
            run_id
        }
        Mode::Realtime => {
            let name = request
                .rig
                .clone()
                .ok_or_else(|| ApiError::invalid("a realtime experiment needs \"rig\"", Some("rig".into())))?;
            // The queue holds the rig while it runs, its rests between runs included.
            let queue_running = state.queues.state(&name).await?.0 == crate::queue::QueueState::Running;
            if let Some(item) = state.queues.running_item(&name).or(queue_running.then_some(0)) {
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
            let assumptions = request.assumptions();
            let launch = crate::launch::Launch::requested(request.description, assumptions);
            crate::launch::launch_realtime(&state, &name, launch, &caller).await?
        }
    };
    Ok((StatusCode::CREATED, Json(RunCreated { run_id })))
}
