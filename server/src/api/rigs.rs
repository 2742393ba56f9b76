//! `/rigs`: the rigs, their gains, commands (stop, E-STOP, clear-trip, zero) and saved parameters, and
//! the presets the console offers.

use axum::Json;
use axum::extract::State;
use rt_core::protocol::ClientMessage;
use serde::Deserialize;
use serde_json::{Value, json};

use super::runs::run_or_404;
use crate::AppState;
use crate::archive::RigParameters;
use crate::auth::Caller;
use crate::auth::lease::LeaseKind;
use crate::error::{ApiError, ApiResult};
use crate::http::{Path, RigParam, Typed, rig};
use crate::openapi::{CommandSent, GainsChanged, GainsRequest, Presets, RigCommand, RigList, SavedRigParameters};
use crate::preflight;
use crate::rigs::RigHandle;

#[utoipa::path(
    get,
    path = "/rigs",
    tag = "rigs",
    responses(
        (status = 200, description = "The supervised and remote rigs", body = crate::openapi::RigList)
    )
)]
pub async fn list_rigs(State(state): State<AppState>) -> Json<RigList> {
    let mut rigs = Vec::new();
    for rig in state.rigs.values() {
        rigs.push(describe(&state, rig).await);
    }
    Json(RigList { rigs })
}

#[utoipa::path(
    get,
    path = "/rigs/{rig}",
    tag = "rigs",
    params(("rig" = String, Path, description = "Rig name")),
    responses(
        (status = 200, description = "The rig", body = crate::openapi::Rig),
        crate::http::NoSuchRig
    )
)]
pub async fn get_rig(State(state): State<AppState>, RigParam(rig): RigParam) -> ApiResult<Json<crate::openapi::Rig>> {
    Ok(Json(describe(&state, &rig).await))
}

/// A rig as the API shows it: the supervisor's view and who holds its lease.
async fn describe(state: &AppState, rig: &RigHandle) -> crate::openapi::Rig {
    crate::openapi::Rig { rig: rig.describe().await, lease: state.leases.current(&rig.name) }
}

#[utoipa::path(
    put,
    path = "/rigs/{rig}/gains",
    tag = "rigs",
    params(("rig" = String, Path, description = "Rig name")),
    request_body(content = crate::openapi::GainsRequest, content_type = "application/json"),
    responses(
        (status = 200, description = "Gains sent to the running experiment", body = crate::openapi::GainsChanged),
        (status = 409, description = "The rig runs no experiment", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid controller or gains", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 429, description = "The server's pre-flight dry runs stayed busy for 30 s (Retry-After: 1)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 503, description = "The rig is not connected", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::JsonBodyErrors,
        crate::http::NoSuchRig
    )
)]
pub async fn put_gains(
    State(state): State<AppState>,
    Caller(caller): Caller,
    RigParam(rig): RigParam,
    request: GainsRequest,
) -> ApiResult<Json<GainsChanged>> {
    let changed = change_gains(&state, &caller, &rig, request).await;
    match changed {
        Ok(changed) => {
            // Bookkeeping after the act: the core has applied the gains.
            tracing::info!(
                rig = changed.rig.as_str(),
                run_id = changed.run_id,
                controller_kind = changed.controller.kind(),
                by = crate::logging::name(&caller.name).as_str(),
                t_s = changed.t_s,
                "gains changed"
            );
            Ok(Json(changed))
        }
        Err(e) => {
            crate::launch::refused("gain change", &rig.name, &caller, None, &e);
            Err(e)
        }
    }
}

/// `PUT /rigs/{rig}/gains`: the lease, the gains, the pre-flight check, then the core's change.
async fn change_gains(
    state: &AppState,
    caller: &crate::auth::Principal,
    rig: &RigHandle,
    mut request: GainsRequest,
) -> ApiResult<GainsChanged> {
    let name = rig.name.clone();
    state.leases.claim(&name, caller, LeaseKind::Request)?;
    let assumptions = request.assumptions();
    let controller = request.controller;
    let muscle = rig.description().await.map(|d| d.muscle);
    let muscle = muscle.ok_or_else(|| ApiError::Unavailable(format!("rig {name} is not connected")))?;
    let gains = controller.resolve(muscle.preset())?;
    let (_, checked) = check_change(state, rig, &controller, &assumptions, preflight::ACTING_PATIENCE).await?;
    checked.enforce("the gain change", &assumptions.acknowledge)?;
    // The core has acknowledged the change: from here on the reply is a success, and what the
    // archive does not take yet is held, retried and named in `warnings`.
    let (run_id, t_s, warning) = rig.apply_gains(&state.archive, controller.clone()).await?;
    let event = checked.event("gains", &assumptions.acknowledge);
    let preflight_warning = rig.record_event(&state.archive, Some(run_id), "preflight", event).await;
    let warnings = warning.into_iter().chain(preflight_warning).collect();
    Ok(GainsChanged { rig: name, run_id, controller, gains_si: gains, acknowledged: true, t_s, warnings })
}

/// The pre-flight check of changing the running run's gains to `controller` now: the run's own
/// description on the rig's model with those gains, dry-run from the run's time now with the gains
/// it has until then. Returns the run's id and the check; 409 when no closed-loop run is going.
async fn check_change(
    state: &AppState,
    rig: &RigHandle,
    controller: &rt_core::spec::ControllerSpec,
    assumptions: &preflight::Assumptions,
    patience: std::time::Duration,
) -> ApiResult<(i64, preflight::Preflight)> {
    let name = &rig.name;
    let Some((running, gains_now, t_s)) = rig.running_gains().await else {
        return Err(ApiError::Conflict {
            detail: format!("rig {name} runs no closed-loop experiment to change gains of"),
            running_run: None,
        });
    };
    let run = run_or_404(state, running).await?;
    let running_spec: rt_core::spec::ExperimentSpec =
        serde_json::from_value(run.spec.clone()).map_err(|e| anyhow::anyhow!("run {running}'s archived spec: {e}"))?;
    let with_gains = rt_core::spec::ExperimentSpec { controller: Some(controller.clone()), ..running_spec };
    let rig_file = rig.description().await.map(|d| d.identified);
    let model = preflight::on_rig_model(&state.archive, name, rig_file.as_ref(), &with_gains, assumptions).await?;
    let config = model.resolve()?;
    let before = gains_now.resolve(config.muscle.preset())?;
    let change = rt_core::predict::GainChange { before, at_s: t_s };
    Ok((running, state.dry_runs.check_change(config, change, patience).await?))
}

#[utoipa::path(
    post,
    path = "/rigs/{rig}/gains/check",
    tag = "rigs",
    params(("rig" = String, Path, description = "Rig name")),
    request_body(content = crate::openapi::GainsRequest, content_type = "application/json", description = "The gains PUT /rigs/{rig}/gains would send; acknowledge and model as there (acknowledge is ignored)"),
    responses(
        (status = 200, description = "What changing the running run's gains to these now would do: the pre-flight check of the run's own description with these gains, dry-run from the run's time now (prediction.from_s) with its gains until then; changes nothing", body = crate::preflight::Preflight),
        (status = 409, description = "The rig runs no closed-loop experiment", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid controller, gains or assumed lag", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 429, description = "The server's pre-flight dry runs stayed busy for 2 s (Retry-After: 1)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 503, description = "The rig is not connected", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::JsonBodyErrors,
        crate::http::NoSuchRig
    )
)]
pub async fn check_gains(
    State(state): State<AppState>,
    RigParam(rig): RigParam,
    mut request: GainsRequest,
) -> ApiResult<Json<preflight::Preflight>> {
    let assumptions = request.assumptions();
    let (_, checked) =
        check_change(&state, &rig, &request.controller, &assumptions, preflight::ANALYSIS_PATIENCE).await?;
    Ok(Json(checked))
}

#[utoipa::path(
    post,
    path = "/rigs/{rig}/{command}",
    tag = "rigs",
    params(("rig" = String, Path, description = "Rig name"), ("command" = crate::openapi::RigCommand, Path, description = "stop, estop, clear-trip or zero")),
    request_body(content = Option<crate::openapi::ZeroRequest>, content_type = "application/json", description = "Only `zero` reads a body (optional); the other commands ignore theirs"),
    responses(
        (status = 200, description = "The core acknowledged the command (for zero, with what it measured)", body = crate::openapi::CommandSent),
        (status = 400, description = "A zero body that is not a ZeroRequest", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such rig or command", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 409, description = "The core refused it: this server only observes the rig (another client controls it), nothing to stop, or a run is going (zero)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "zero on a simulated rig, or a rest pressure out of range", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 503, description = "The rig is not connected, or its core did not answer within 2 s", body = crate::http::Problem, content_type = "application/problem+json")
    )
)]
pub async fn rig_command(
    State(state): State<AppState>,
    Caller(caller): Caller,
    Path((name, command)): Path<(String, String)>,
    body: axum::body::Bytes,
) -> ApiResult<Json<CommandSent>> {
    let rig = rig(&state, &name)?;
    let (command, message) = match command.as_str() {
        "stop" => (RigCommand::Stop, ClientMessage::Stop),
        "estop" => (RigCommand::Estop, ClientMessage::Estop),
        "clear-trip" => (RigCommand::ClearTrip, ClientMessage::ClearTrip),
        "zero" => (RigCommand::Zero, ClientMessage::Zero { rest_pressure_psi: zero_request(&body)? }),
        other => {
            return Err(ApiError::NotFound(format!("no rig command {other:?} (stop, estop, clear-trip, zero)")));
        }
    };
    // E-STOP is never gated, by role or by lease; a stop or clear-trip is the lease holder's.
    if command != RigCommand::Estop {
        state.leases.claim(&name, &caller, LeaseKind::Request)?;
    }
    // The answer says what the core did: its acknowledgement, or why not (409, 503).
    let acked = rig.request_acked(message).await;
    log_command(&name, &command, &caller, &acked);
    let acked = acked?;
    Ok(Json(CommandSent { rig: name, command, sent: true, acknowledged: true, zero: acked.zero }))
}

/// One line for a rig command, once the core has answered it: an E-STOP at WARN (an unanswered
/// one at ERROR), the others at INFO. The line is written by a task of its own, so that the
/// command's answer never waits on the log's writer (a full pipe to journald).
fn log_command(
    rig: &str,
    command: &RigCommand,
    caller: &crate::auth::Principal,
    acked: &ApiResult<crate::rigs::Acked>,
) {
    let words = |v: serde_json::Result<Value>| v.ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default();
    let (command, via) = (words(serde_json::to_value(command)), words(serde_json::to_value(caller.via)));
    let (rig, by) = (rig.to_string(), crate::logging::name(&caller.name));
    let failure = acked.as_ref().err().map(|e| (e.status().as_u16(), crate::logging::why(&e.to_string())));
    let log = move || {
        let (rig, by, via, command) = (rig.as_str(), by.as_str(), via.as_str(), command.as_str());
        match (&failure, command == "estop") {
            (None, true) => tracing::warn!(rig, by, via, command, "E-STOP"),
            (None, false) => tracing::info!(rig, by, via, command, "rig command"),
            (Some((status, why)), true) => {
                tracing::error!(rig, by, via, command, status, why = why.as_str(), "E-STOP not acknowledged")
            }
            (Some((status, why)), false) => {
                tracing::warn!(rig, by, via, command, status, why = why.as_str(), "rig command refused")
            }
        }
    };
    match tokio::runtime::Handle::try_current() {
        Ok(runtime) => drop(runtime.spawn(async move { log() })),
        Err(_) => log(),
    }
}

/// `zero`'s optional body: `{"rest_pressure_psi": P}` (default: the rig's safe outputs). Other
/// commands ignore their body, as forms send one.
fn zero_request(body: &[u8]) -> ApiResult<Option<f64>> {
    if body.iter().all(u8::is_ascii_whitespace) {
        return Ok(None);
    }
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Zero {
        rest_pressure_psi: Option<f64>,
    }
    // `null` is no request, as the document allows.
    let zero: Option<Zero> =
        serde_json::from_slice(body).map_err(|e| ApiError::bad_request(format!("invalid zero request: {e}")))?;
    let Some(zero) = zero else { return Ok(None) };
    if zero.rest_pressure_psi.is_some_and(|p| !(p.is_finite() && (0.0..=150.0).contains(&p))) {
        return Err(ApiError::invalid("rest_pressure_psi must be 0..=150", Some("rest_pressure_psi".into())));
    }
    Ok(zero.rest_pressure_psi)
}

/// The fields of `PUT /rigs/{rig}/parameters`: name, and whether it is required. Every number is
/// finite and positive (θ/ΔP in rt-core's sign convention, where it is positive).
/// Most source runs a save may name.
const MAX_SOURCE_RUNS: usize = 100;
/// The range of θ/ΔP accepted, rad/Pa (the muscles' are 0.7–2e-6; rt-core checks the others').
const THETA_PER_DP_RAD_PER_PA: std::ops::RangeInclusive<f64> = 1e-12..=1e-2;

/// The parameters object to save and its source runs, validated (but for the runs' existence)
/// against the ranges every later stability check and description applies (rt-core's, once).
fn rig_parameters_from(request: crate::openapi::RigParametersRequest) -> ApiResult<(Value, Vec<i64>)> {
    if let Some(theta) = request.theta_per_dp_rad_per_pa
        && !THETA_PER_DP_RAD_PER_PA.contains(&theta)
    {
        let (lo, hi) = (THETA_PER_DP_RAD_PER_PA.start(), THETA_PER_DP_RAD_PER_PA.end());
        return Err(ApiError::invalid(
            format!("theta_per_dp_rad_per_pa must be within {lo:e}..={hi} rad/Pa, not {theta:e}"),
            Some("theta_per_dp_rad_per_pa".into()),
        ));
    }
    let identified = rt_core::spec::IdentifiedParameters {
        kd_nm_per_rad: Some(request.kd_nm_per_rad),
        c_nm_s_per_rad: Some(request.c_nm_s_per_rad),
        kc_m3: request.kc_m3,
    };
    identified.validate()?;
    let source_runs = request.source_runs.unwrap_or_default();
    if source_runs.len() > MAX_SOURCE_RUNS {
        return Err(ApiError::invalid(format!("at most {MAX_SOURCE_RUNS} source runs"), Some("source_runs".into())));
    }
    // rt-core's names for the model's parameters (absent ones are not saved), and θ/ΔP beside them.
    let mut parameters = match serde_json::to_value(identified).map_err(anyhow::Error::from)? {
        Value::Object(parameters) => parameters,
        _ => serde_json::Map::new(),
    };
    if let Some(theta) = request.theta_per_dp_rad_per_pa {
        parameters.insert("theta_per_dp_rad_per_pa".into(), json!(theta));
    }
    Ok((Value::Object(parameters), source_runs))
}

#[utoipa::path(
    get,
    path = "/rigs/{rig}/parameters",
    tag = "rigs",
    params(("rig" = String, Path, description = "Rig name")),
    responses(
        (status = 200, description = "The parameters saved as the rig's own (parameters and saved_at null, source_runs empty, when none were saved), and those its rig file gives", body = crate::openapi::SavedRigParameters),
        (status = 500, description = "Internal error (logged)", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::NoSuchRig
    )
)]
pub async fn get_rig_parameters(
    State(state): State<AppState>,
    RigParam(handle): RigParam,
) -> ApiResult<Json<SavedRigParameters>> {
    let name = handle.name.as_str();
    // What the rig file gives, for what nothing was saved for (the pre-flight model's fallback).
    let identified = handle.description().await.map(|d| d.identified).unwrap_or_default();
    let rig_file = (identified != Default::default()).then(|| serde_json::to_value(identified).unwrap_or_default());
    Ok(Json(match state.archive.rig_parameters(name).await? {
        Some(saved) => SavedRigParameters {
            rig: saved.rig,
            parameters: Some(saved.parameters),
            source_runs: saved.source_runs,
            saved_at: Some(saved.saved_at),
            rig_file,
        },
        None => SavedRigParameters {
            rig: name.to_string(),
            parameters: None,
            source_runs: Vec::new(),
            saved_at: None,
            rig_file,
        },
    }))
}

/// `PUT /rigs/{rig}/parameters`: the Identify page saves identified Kd, c (and Kc, θ/ΔP) as the
/// rig's parameters, replacing what was saved before.
#[utoipa::path(
    put,
    path = "/rigs/{rig}/parameters",
    tag = "rigs",
    params(("rig" = String, Path, description = "Rig name")),
    request_body(content = crate::openapi::RigParametersRequest, content_type = "application/json"),
    responses(
        (status = 200, description = "The saved parameters", body = crate::archive::RigParameters),
        (status = 400, description = "Malformed JSON body, or not an object", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Unknown field, a parameter missing, not finite or not positive, or a source run that does not exist (field names it)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged)", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::BodySizeAndType,
        crate::http::NoSuchRig
    )
)]
pub async fn put_rig_parameters(
    State(state): State<AppState>,
    RigParam(rig): RigParam,
    Typed(request): Typed<crate::openapi::RigParametersRequest>,
) -> ApiResult<Json<RigParameters>> {
    let name = rig.name.clone();
    let (parameters, source_runs) = rig_parameters_from(request)?;
    for id in &source_runs {
        if state.archive.run(*id).await?.is_none() {
            return Err(ApiError::invalid(format!("source run {id} does not exist"), Some("source_runs".into())));
        }
    }
    let saved = state.archive.save_rig_parameters(&name, &parameters, &source_runs).await?;
    Ok(Json(saved))
}

#[utoipa::path(
    get,
    path = "/presets",
    tag = "rigs",
    responses(
        (status = 200, description = "The muscle presets and the sign convention", body = crate::openapi::Presets)
    )
)]
pub async fn presets() -> Json<Presets> {
    let presets = rt_core::muscle::MuscleId::ALL.iter().map(|m| *m.preset()).collect();
    Json(Presets { presets, sign_convention: rt_core::muscle::SIGN_CONVENTION })
}
