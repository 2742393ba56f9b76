//! `POST /analysis`: the pre-flight check of a description without running it.

use axum::Json;
use axum::extract::State;

use crate::AppState;
use crate::error::{ApiError, ApiResult};
use crate::http::Typed;
use crate::openapi::AnalysisRequest;
use crate::{preflight, simulate};

#[utoipa::path(
    post,
    path = "/analysis",
    tag = "analysis",
    request_body(content = crate::openapi::AnalysisRequest, description = "An experiment description; rig, mode and acknowledge are ignored, model refused (the lag goes in plant)", content_type = "application/json"),
    responses(
        (status = 200, description = "The pre-flight check: poles and margins of the linearized loop, a dry run of the experiment on the nonlinear simulator (class, metrics, trace), and the one verdict (ok, caution, unsafe) with its reasons; thresholds: a gain margin below 6 dB, a phase margin below 30 degrees or a sensitivity peak Ms above 2, or more than 25 % of ticks saturated (a settled step's until it settled), or a step not settled, is caution; an unstable linear loop, a sustained oscillation, divergence or an envelope trip is unsafe", body = crate::preflight::Preflight),
        (status = 422, description = "Invalid experiment description, a launch's model (field model: the lag goes in plant.pressure_lag_s), or a dry run of more than 1,000,000 ticks (field duration_s)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 429, description = "The server's pre-flight dry runs stayed busy for 2 s (Retry-After: 1)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged)", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::JsonBodyErrors
    )
)]
pub async fn post_analysis(
    State(state): State<AppState>,
    Typed(AnalysisRequest(request)): Typed<AnalysisRequest>,
) -> ApiResult<Json<preflight::Preflight>> {
    if request.model.is_some() {
        return Err(ApiError::invalid(
            "model is a launch's assumption about its rig; the check judges the description's own plant: \
             give the valve lag as plant.pressure_lag_s",
            Some("model".into()),
        ));
    }
    let (_, config) = simulate::prepare(&request.description)?;
    preflight::check_analysis_budget(&config)?;
    Ok(Json(state.dry_runs.check(config, preflight::ANALYSIS_PATIENCE).await?))
}
