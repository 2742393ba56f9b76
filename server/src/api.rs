//! The REST API under `/api/v1`: rigs and their saved parameters, presets, experiments, runs, batches,
//! analysis, comparison.
//! JSON in and out; every error a problem document (see `error`).

use axum::Json;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::{State, WebSocketUpgrade};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use rt_core::protocol::ClientMessage;
use rt_core::spec::ControllerSpec;
use serde::Deserialize;
use serde_json::{Value, json};

use crate::AppState;
use crate::archive::{RigParameters, RunFilter, RunRecord};
use crate::auth::Caller;
use crate::auth::lease::LeaseKind;
use crate::error::{ApiError, ApiResult};
use crate::http::{Body, Path, Query, list_limit, rig};
use crate::openapi::{
    BatchCreated, BatchList, BatchRun, BatchStatus, CommandSent, GainChange, GainsChanged, Presets, RigCommand,
    RigList, RunCreated, RunList, RunWithEvents, SampleColumns, SavedRigParameters,
};
use crate::rigs::RigHandle;
use crate::status::RunStatus;
use crate::{download, live, mcap_export, preflight, replay, series, simulate};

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
        (status = 404, description = "No such rig", body = crate::http::Problem, content_type = "application/problem+json")
    )
)]
pub async fn get_rig(State(state): State<AppState>, Path(name): Path<String>) -> ApiResult<Json<Value>> {
    let rig = rig(&state, &name)?;
    Ok(Json(describe(&state, &rig).await))
}

/// A rig as the API shows it: the supervisor's view and who holds its lease.
async fn describe(state: &AppState, rig: &RigHandle) -> Value {
    let mut described = rig.describe().await;
    described["lease"] = json!(state.leases.current(&rig.name));
    described
}

#[utoipa::path(
    put,
    path = "/rigs/{rig}/gains",
    tag = "rigs",
    params(("rig" = String, Path, description = "Rig name")),
    request_body(content = crate::openapi::GainsRequest, content_type = "application/json"),
    responses(
        (status = 200, description = "Gains sent to the running experiment", body = crate::openapi::GainsChanged),
        (status = 400, description = "Malformed JSON body", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body larger than 2 MiB", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 415, description = "Body not sent as application/json", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such rig", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 409, description = "The rig runs no experiment", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid controller or gains", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 429, description = "The server's pre-flight dry runs stayed busy for 30 s (Retry-After: 1)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 503, description = "The rig is not connected", body = crate::http::Problem, content_type = "application/problem+json")
    )
)]
pub async fn put_gains(
    State(state): State<AppState>,
    Caller(caller): Caller,
    Path(name): Path<String>,
    Body(body): Body,
) -> ApiResult<Json<GainsChanged>> {
    let rig = rig(&state, &name)?;
    state.leases.claim(&name, &caller, LeaseKind::Request)?;
    let mut body = body;
    let assumptions = preflight::Assumptions::take_from(&mut body)?;
    let controller: ControllerSpec = serde_json::from_value(body.get("controller").cloned().unwrap_or(body))
        .map_err(|e| ApiError::invalid(format!("invalid controller: {e}"), Some("controller".into())))?;
    let muscle = rig.description().await.map(|d| d.muscle);
    let muscle = muscle.ok_or_else(|| ApiError::Unavailable(format!("rig {name} is not connected")))?;
    let gains = controller.resolve(muscle.preset())?;
    let Some(running) = rig.running_run().await else {
        return Err(ApiError::Conflict {
            detail: format!("rig {name} runs no experiment to change gains of"),
            running_run: None,
        });
    };
    // The same pre-flight check as a launch: the running experiment with these gains, from its start.
    let run = run_or_404(&state, running).await?;
    let mut with_gains = run.spec.clone();
    with_gains["controller"] = serde_json::to_value(&controller).map_err(anyhow::Error::from)?;
    let rig_file = rig.description().await.map(|d| d.identified);
    let model = preflight::on_rig_model(&state.archive, &name, rig_file.as_ref(), &with_gains, &assumptions).await?;
    let checked = state.dry_runs.check(simulate::prepare(&model)?.1, preflight::ACTING_PATIENCE).await?;
    checked.enforce("the gain change", &assumptions.acknowledge)?;
    // The core has acknowledged the change: from here on the reply is a success, and what the
    // archive does not take yet is held, retried and named in `warnings`.
    let (run_id, t_s, warning) = rig.apply_gains(&state.archive, controller.clone()).await?;
    let event = checked.event("gains", &assumptions.acknowledge);
    let preflight_warning = rig.record_event(&state.archive, Some(run_id), "preflight", event).await;
    let warnings = warning.into_iter().chain(preflight_warning).collect();
    Ok(Json(GainsChanged { rig: name, run_id, controller, gains_si: gains, acknowledged: true, t_s, warnings }))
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
    let acked = rig.request_acked(message).await?;
    Ok(Json(CommandSent { rig: name, command, sent: true, acknowledged: true, zero: acked.zero }))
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
const RIG_PARAMETERS: [(&str, bool); 4] =
    [("kd_nm_per_rad", true), ("c_nm_s_per_rad", true), ("kc_m3", false), ("theta_per_dp_rad_per_pa", false)];

/// An integral JSON number (`3` or `3.0`) that fits an i64.
fn integral_i64(value: &Value) -> Option<i64> {
    value.as_i64().or_else(|| {
        let x = value.as_f64()?;
        (x.fract() == 0.0 && x.abs() < 9.0e15).then_some(x as i64)
    })
}

/// Most source runs a save may name.
const MAX_SOURCE_RUNS: usize = 100;

/// The parameters object and source run ids of a `PUT /rigs/{rig}/parameters` body, validated (but
/// for the runs' existence).
fn rig_parameters_from(body: &Value) -> ApiResult<(Value, Vec<i64>)> {
    let object = body.as_object().ok_or_else(|| ApiError::bad_request("the body must be a JSON object"))?;
    if let Some(key) = object.keys().find(|k| *k != "source_runs" && !RIG_PARAMETERS.iter().any(|(n, _)| n == k)) {
        return Err(ApiError::invalid(
            format!(
                "unknown field {key:?}: give kd_nm_per_rad, c_nm_s_per_rad, kc_m3, theta_per_dp_rad_per_pa, source_runs"
            ),
            Some(key.clone()),
        ));
    }
    let mut parameters = serde_json::Map::new();
    for (name, required) in RIG_PARAMETERS {
        match object.get(name) {
            None | Some(Value::Null) if !required => {}
            None | Some(Value::Null) => {
                return Err(ApiError::invalid(format!("{name} is required"), Some(name.into())));
            }
            Some(value) => match value.as_f64() {
                // θ/ΔP's range here (rt-core checks the others'): the muscles' are 0.7–2e-6 rad/Pa.
                Some(x) if name == "theta_per_dp_rad_per_pa" && !(1e-12..=1e-2).contains(&x) => {
                    return Err(ApiError::invalid(
                        format!("{name} must be within 1e-12..=0.01 rad/Pa, not {value}"),
                        Some(name.into()),
                    ));
                }
                Some(x) if x.is_finite() && x > 0.0 => {
                    parameters.insert(name.into(), json!(x));
                }
                _ => {
                    return Err(ApiError::invalid(
                        format!("{name} must be a finite number > 0, not {value}"),
                        Some(name.into()),
                    ));
                }
            },
        }
    }
    // The same ranges every later stability check and description applies (rt-core's, once).
    let number = |name: &str| parameters.get(name).and_then(Value::as_f64);
    rt_core::spec::IdentifiedParameters {
        kd_nm_per_rad: number("kd_nm_per_rad"),
        c_nm_s_per_rad: number("c_nm_s_per_rad"),
        kc_m3: number("kc_m3"),
    }
    .validate()?;
    let source_runs: Vec<i64> = match object.get("source_runs") {
        None | Some(Value::Null) => Vec::new(),
        Some(v) => {
            let not_ids = || ApiError::invalid("source_runs must be an array of run ids", Some("source_runs".into()));
            let items = v.as_array().ok_or_else(not_ids)?;
            // A JSON integer may be written 3.0: any integral number that fits is an id.
            items.iter().map(|id| integral_i64(id).ok_or_else(not_ids)).collect::<ApiResult<_>>()?
        }
    };
    if source_runs.len() > MAX_SOURCE_RUNS {
        return Err(ApiError::invalid(format!("at most {MAX_SOURCE_RUNS} source runs"), Some("source_runs".into())));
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
        (status = 404, description = "No such rig", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged)", body = crate::http::Problem, content_type = "application/problem+json")
    )
)]
pub async fn get_rig_parameters(
    State(state): State<AppState>,
    Path(name): Path<String>,
) -> ApiResult<Json<SavedRigParameters>> {
    let handle = rig(&state, &name)?;
    // What the rig file gives, for what nothing was saved for (the pre-flight model's fallback).
    let identified = handle.description().await.map(|d| d.identified).unwrap_or_default();
    let rig_file = (identified != Default::default()).then(|| serde_json::to_value(identified).unwrap_or_default());
    Ok(Json(match state.archive.rig_parameters(&name).await? {
        Some(saved) => SavedRigParameters {
            rig: saved.rig,
            parameters: Some(saved.parameters),
            source_runs: saved.source_runs,
            saved_at: Some(saved.saved_at),
            rig_file,
        },
        None => SavedRigParameters { rig: name, parameters: None, source_runs: Vec::new(), saved_at: None, rig_file },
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
        (status = 413, description = "Body larger than 2 MiB", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 415, description = "Body not sent as application/json", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such rig", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Unknown field, a parameter missing, not finite or not positive, or a source run that does not exist (field names it)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged)", body = crate::http::Problem, content_type = "application/problem+json")
    )
)]
pub async fn put_rig_parameters(
    State(state): State<AppState>,
    Path(name): Path<String>,
    Body(body): Body,
) -> ApiResult<Json<RigParameters>> {
    rig(&state, &name)?;
    let (parameters, source_runs) = rig_parameters_from(&body)?;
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

/// `POST /experiments`: the description of `rt-core simulate` plus `rig` and `mode`.
#[utoipa::path(
    post,
    path = "/experiments",
    tag = "runs",
    request_body(content = crate::openapi::ExperimentRequest, content_type = "application/json"),
    responses(
        (status = 201, description = "Run created (simulated in the background, or launched on the rig)", body = crate::openapi::RunCreated),
        (status = 400, description = "Malformed JSON body", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body larger than 2 MiB", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 415, description = "Body not sent as application/json", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such rig", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 409, description = "The rig already runs an experiment (running_run names it)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid experiment description or mode, or more samples than a run may have, or a simulated run larger than the simulation queue holds even when empty (it can never fit; field duration_s)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 429, description = "The simulation queue is full, and the run would fit once it drains, or (realtime) the server's pre-flight dry runs stayed busy for 30 s (Retry-After says when to try again)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 503, description = "The rig is not connected, or its core refused or did not answer the start", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 507, description = "The archive's disk has no room for the run", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged)", body = crate::http::Problem, content_type = "application/problem+json")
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

#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct RunsQuery {
    muscle: Option<String>,
    /// `pi`, `pi_ff`, or `none` for open-loop runs.
    controller: Option<String>,
    reference: Option<String>,
    /// queued, running, completed, stopped, tripped, aborted or interrupted.
    #[param(value_type = Option<RunStatus>)]
    status: Option<String>,
    tag: Option<String>,
    text: Option<String>,
    from: Option<String>,
    to: Option<String>,
    rig: Option<String>,
    batch: Option<i64>,
    /// At most this many, newest first (1..=1000, default 50).
    #[param(minimum = 1, maximum = 1000)]
    limit: Option<i64>,
    /// Skip this many (default 0).
    #[param(minimum = 0)]
    offset: Option<i64>,
}

#[utoipa::path(
    get,
    path = "/runs",
    tag = "runs",
    params(RunsQuery),
    responses(
        (status = 200, description = "Matching runs, newest first", body = crate::openapi::RunList),
        (status = 400, description = "Query string that does not parse", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "limit outside 1..=1000, offset negative, from/to that is not an RFC 3339 time or a date, or text with control characters", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged)", body = crate::http::Problem, content_type = "application/problem+json")
    )
)]
pub async fn list_runs(State(state): State<AppState>, Query(q): Query<RunsQuery>) -> ApiResult<Json<RunList>> {
    let limit = list_limit(q.limit)?;
    let offset = q.offset.unwrap_or(0);
    if offset < 0 {
        return Err(ApiError::invalid("offset must be ≥ 0", Some("offset".into())));
    }
    // An empty filter is no filter (as a form sends it); one that is not what it names would match
    // everything (`from=%` sorts before every time).
    let given = |v: Option<String>| v.filter(|v| !v.is_empty());
    let q = RunsQuery { from: given(q.from), to: given(q.to), text: given(q.text), ..q };
    for (name, value) in [("from", &q.from), ("to", &q.to)] {
        if let Some(value) = value
            && !crate::auth::routes::is_time(value)
        {
            let detail = format!("{name} must be an RFC 3339 time or a date (2026-12-16), not {value:?}");
            return Err(ApiError::invalid(detail, Some(name.into())));
        }
    }
    if q.text.as_deref().is_some_and(|t| t.chars().any(char::is_control)) {
        return Err(ApiError::invalid("text must not contain control characters", Some("text".into())));
    }
    let filter = RunFilter {
        muscle: q.muscle,
        controller: q.controller,
        reference: q.reference,
        status: q.status.map(|s| serde_json::from_value::<RunStatus>(json!(s))).transpose().map_err(|_| {
            ApiError::invalid(
                "status must be one of queued, running, completed, stopped, tripped, aborted, interrupted",
                Some("status".into()),
            )
        })?,
        tag: q.tag,
        text: q.text,
        from: q.from,
        to: q.to,
        rig: q.rig,
        batch_id: q.batch,
        limit,
        offset,
    };
    let (runs, total) = state.archive.runs(&filter).await?;
    Ok(Json(RunList { runs, total, limit, offset }))
}

async fn run_or_404(state: &AppState, id: i64) -> ApiResult<crate::archive::RunRecord> {
    state.archive.run(id).await?.ok_or_else(|| ApiError::NotFound(format!("no run {id}")))
}

#[utoipa::path(
    get,
    path = "/runs/{id}",
    tag = "runs",
    params(("id" = i64, Path, description = "Run id")),
    responses(
        (status = 200, description = "The run and its events", body = crate::openapi::RunWithEvents),
        (status = 400, description = "Path id that is not an integer", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged)", body = crate::http::Problem, content_type = "application/problem+json")
    )
)]
pub async fn get_run(State(state): State<AppState>, Path(id): Path<i64>) -> ApiResult<Json<RunWithEvents>> {
    let run = run_or_404(&state, id).await?;
    let events = state.archive.events(id).await?;
    // Every live gain change the core acknowledged, in order: when (run time) and the gains after it.
    let gain_history = events
        .iter()
        .filter(|e| e["kind"] == "gains_applied")
        .map(|e| GainChange {
            t_s: e["body"]["t_s"].as_f64().unwrap_or(0.0),
            gains: e["body"]["gains"].clone(),
            before: e["body"]["before"].clone(),
        })
        .collect();
    Ok(Json(RunWithEvents { run, events, gain_history }))
}

#[utoipa::path(
    patch,
    path = "/runs/{id}",
    tag = "runs",
    params(("id" = i64, Path, description = "Run id")),
    request_body(content = crate::openapi::RunPatch, content_type = "application/json"),
    responses(
        (status = 200, description = "The updated run", body = crate::archive::RunRecord),
        (status = 400, description = "Malformed JSON body, or not an object, or a path id that is not an integer", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body larger than 2 MiB", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 415, description = "Body not sent as application/json", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Unknown field, or notes or tags out of bounds", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged)", body = crate::http::Problem, content_type = "application/problem+json")
    )
)]
pub async fn patch_run(
    State(state): State<AppState>,
    Path(id): Path<i64>,
    Body(body): Body,
) -> ApiResult<Json<RunRecord>> {
    let object = body.as_object().ok_or_else(|| ApiError::bad_request("the body must be a JSON object"))?;
    if let Some(key) = object.keys().find(|k| *k != "notes" && *k != "tags") {
        return Err(ApiError::invalid(
            format!("unknown field {key:?}: only notes and tags can change"),
            Some(key.clone()),
        ));
    }
    // null is no change, like an absent field.
    let notes = match object.get("notes") {
        None | Some(Value::Null) => None,
        Some(Value::String(s)) if s.chars().count() <= 100_000 => Some(s.as_str()),
        Some(_) => {
            return Err(ApiError::invalid(
                "notes must be a string of at most 100,000 characters",
                Some("notes".into()),
            ));
        }
    };
    let tags: Option<Vec<String>> = match object.get("tags") {
        None | Some(Value::Null) => None,
        Some(v) => {
            let tags: Vec<String> = serde_json::from_value(v.clone())
                .map_err(|_| ApiError::invalid("tags must be an array of strings", Some("tags".into())))?;
            if tags.len() > 100 || tags.iter().any(|t| t.is_empty() || t.chars().count() > 100) {
                return Err(ApiError::invalid("at most 100 tags of 1 to 100 characters", Some("tags".into())));
            }
            Some(tags)
        }
    };
    if !state.archive.update_notes_tags(id, notes, tags.as_deref()).await? {
        return Err(ApiError::NotFound(format!("no run {id}")));
    }
    Ok(Json(run_or_404(&state, id).await?))
}

#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct SamplesQuery {
    /// `json` (default: columns) or `csv` (a header row, then one row per sample; streamed, any length).
    #[param(value_type = Option<crate::openapi::SampleFormat>)]
    format: Option<String>,
    /// Downsample to at most this many samples, keeping each time bucket's extremes of θ (4..=100000).
    /// Without it, JSON returns every sample of the span, at most 2,000,000 (422 past that).
    #[param(minimum = 4, maximum = 100000)]
    max_points: Option<usize>,
    /// Start of the span, seconds from the run's start (default: its start).
    from_s: Option<f64>,
    /// End of the span, seconds (default: its end); not before `from_s`.
    to_s: Option<f64>,
}

#[utoipa::path(
    get,
    path = "/runs/{id}/samples",
    tag = "runs",
    params(("id" = i64, Path, description = "Run id"), SamplesQuery),
    responses(
        (status = 200, description = "The run's samples: columns as JSON, or CSV with a header row", content((crate::openapi::SampleColumns = "application/json"), (String = "text/csv"))),
        (status = 400, description = "Query string that does not parse", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "max_points outside 4..=100000, from_s after to_s, unknown format, or a full-resolution JSON span of more than 2,000,000 samples", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged), or the run's archived samples are damaged (title `Archived data damaged`, said before the first byte)", body = crate::http::Problem, content_type = "application/problem+json")
    )
)]
pub async fn get_samples(
    State(state): State<AppState>,
    Path(id): Path<i64>,
    Query(q): Query<SamplesQuery>,
) -> ApiResult<Response> {
    let run = run_or_404(&state, id).await?;
    let span = download::Span { from_s: q.from_s.unwrap_or(f64::NEG_INFINITY), to_s: q.to_s.unwrap_or(f64::INFINITY) };
    if span.from_s.is_nan() || span.to_s.is_nan() || span.from_s > span.to_s {
        return Err(ApiError::invalid("from_s must not be after to_s", Some("from_s".into())));
    }
    let request = download::SamplesRequest { run_id: id, rate_hz: run.rate_hz, run_samples: run.sample_count, span };
    let csv = match q.format.as_deref() {
        None | Some("json") => false,
        Some("csv") => true,
        Some(other) => return Err(ApiError::invalid(format!("format {other:?}: json or csv"), Some("format".into()))),
    };
    if let Some(max) = q.max_points {
        if !(4..=download::MAX_POINTS).contains(&max) {
            return Err(ApiError::invalid(
                format!("max_points must be 4..={}", download::MAX_POINTS),
                Some("max_points".into()),
            ));
        }
        let (samples, in_span) = download::downsampled(&state.archive, &request, max).await?;
        if csv {
            let (tx, body) = download::channel_body();
            tokio::spawn(download::csv_of(samples, download::BodyWriter::new(tx)));
            return Ok(csv_response(id, body));
        }
        let series =
            series::SERIES.iter().map(|(name, f)| (name.to_string(), samples.iter().map(f).collect())).collect();
        // `total_samples` counts the span's samples before downsampling (all of the run's without a span).
        let body = SampleColumns {
            run_id: id,
            total_samples: in_span as u64,
            run_samples: run.sample_count as u64,
            returned: samples.len() as u64,
            series,
        };
        return Ok(Json(body).into_response());
    }
    // Full resolution as JSON: bounded by what the span holds (sample `seq` is at `seq / rate_hz`).
    let last_s = (run.sample_count.max(1) - 1) as f64 / run.rate_hz;
    let in_span = ((span.to_s.min(last_s) - span.from_s.max(0.0)) * run.rate_hz).floor() + 1.0;
    if !csv && in_span > download::MAX_JSON_SAMPLES as f64 {
        return Err(ApiError::Rejected {
            status: StatusCode::UNPROCESSABLE_ENTITY,
            detail: format!(
                "the span holds about {in_span:.0} samples; JSON at full resolution returns at most {}: \
                 ask for max_points, a shorter span (from_s, to_s) or format=csv",
                download::MAX_JSON_SAMPLES
            ),
        });
    }
    // Damage the archive already shows is a problem document, never a 200 that breaks off.
    download::verify(&state.archive, &request).await?;
    let (tx, body) = download::channel_body();
    let out = download::BodyWriter::new(tx);
    let archive = state.archive.clone();
    if csv {
        tokio::spawn(download::csv(archive, request, out));
        return Ok(csv_response(id, body));
    }
    tokio::spawn(download::json_full(archive, request, out));
    Ok(([(header::CONTENT_TYPE, "application/json")], body).into_response())
}

fn csv_response(id: i64, body: axum::body::Body) -> Response {
    let disposition = format!("attachment; filename=\"run-{id}.csv\"");
    ([(header::CONTENT_TYPE, "text/csv".to_string()), (header::CONTENT_DISPOSITION, disposition)], body).into_response()
}

#[utoipa::path(
    get,
    path = "/runs/{id}/mcap",
    tag = "runs",
    params(("id" = i64, Path, description = "Run id")),
    responses(
        (status = 200, description = "The run as an MCAP file (streamed)", content_type = "application/octet-stream"),
        (status = 400, description = "Path id that is not an integer", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged), or the run's archived samples are damaged (title `Archived data damaged`, said before the first byte)", body = crate::http::Problem, content_type = "application/problem+json")
    )
)]
pub async fn get_mcap(State(state): State<AppState>, Path(id): Path<i64>) -> ApiResult<Response> {
    let run = run_or_404(&state, id).await?;
    let events = state.archive.events(id).await?;
    // As for samples: a damaged run is refused before the first byte (the whole run is exported).
    state.archive.verify_chunks(id, i64::MIN, i64::MAX).await?;
    let (tx, body) = download::channel_body();
    let archive = state.archive.clone();
    tokio::task::spawn_blocking(move || {
        if let Err(e) = mcap_export::write_run(archive, run, events, download::BlockingBodyWriter::new(tx)) {
            tracing::warn!("MCAP export of run {id} ended early: {e:#}");
        }
    });
    let disposition = format!("attachment; filename=\"run-{id}.mcap\"");
    Ok((
        [(header::CONTENT_TYPE, "application/octet-stream".to_string()), (header::CONTENT_DISPOSITION, disposition)],
        body,
    )
        .into_response())
}

#[utoipa::path(
    post,
    path = "/batches",
    tag = "batches",
    request_body(content = crate::openapi::BatchRequest, content_type = "application/json"),
    responses(
        (status = 202, description = "Batch accepted; its runs simulate in the background, or (mode realtime) run from the rig's queue", body = crate::openapi::BatchCreated),
        (status = 404, description = "A realtime batch's rig does not exist", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 503, description = "A realtime batch's rig is not connected", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 400, description = "Malformed JSON body", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body larger than 2 MiB", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 415, description = "Body not sent as application/json", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid list, grid or description, or more runs or samples than the simulation queue holds even when empty (they can never fit; field names the grid or experiments) (nothing runs)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 429, description = "The simulation queue is full, and the batch would fit once it drains (Retry-After says when to try again; a batch is admitted whole or not at all)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 507, description = "The archive's disk has no room for the batch", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged)", body = crate::http::Problem, content_type = "application/problem+json")
    )
)]
pub async fn post_batch(
    State(state): State<AppState>,
    Caller(caller): Caller,
    Body(body): Body,
) -> ApiResult<(StatusCode, Json<BatchCreated>)> {
    if body.get("mode").and_then(Value::as_str) == Some("realtime") {
        return realtime_batch(&state, &caller, body).await;
    }
    if body.get("mode").is_some_and(|m| m != "simulate") {
        return Err(ApiError::invalid("mode must be \"simulate\" or \"realtime\"", Some("mode".into())));
    }
    let batch_id = simulate::start_batch(&state.archive, &body, &state.simulations, &caller.name).await?;
    Ok((StatusCode::ACCEPTED, Json(BatchCreated { batch_id, queue_item: None })))
}

/// A realtime sweep: the batch's experiments queued on its rig as one item (with `repeat`, `rest_s`
/// and `tag` as the queue takes them); its runs belong to the batch as they are launched.
async fn realtime_batch(
    state: &AppState,
    caller: &crate::auth::Principal,
    body: Value,
) -> ApiResult<(StatusCode, Json<BatchCreated>)> {
    let name = body
        .get("rig")
        .and_then(Value::as_str)
        .ok_or_else(|| ApiError::invalid("a realtime batch needs \"rig\"", Some("rig".into())))?
        .to_string();
    rig(state, &name)?;
    let mut sweep = body.clone();
    let object = sweep.as_object_mut().ok_or_else(|| ApiError::bad_request("the body must be a JSON object"))?;
    let take = |object: &mut serde_json::Map<String, Value>, key: &str| object.remove(key);
    for key in ["mode", "rig"] {
        take(object, key);
    }
    let item = crate::queue::NewItem {
        experiment: None,
        repeat: take(object, "repeat")
            .map(|r| {
                r.as_u64()
                    .and_then(|r| u32::try_from(r).ok())
                    .ok_or_else(|| ApiError::invalid("repeat must be 1..=100", Some("repeat".into())))
            })
            .transpose()?,
        rest_s: take(object, "rest_s")
            .map(|r| r.as_f64().ok_or_else(|| ApiError::invalid("rest_s must be a number", Some("rest_s".into()))))
            .transpose()?,
        tag: take(object, "tag").and_then(|t| t.as_str().map(str::to_string)),
        sweep: Some(sweep),
    };
    let (created, batch_id) = crate::queue::enqueue(state, &name, &item, caller, Some(&body)).await?;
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

#[utoipa::path(
    post,
    path = "/analysis",
    tag = "analysis",
    request_body(content = crate::openapi::AnalysisRequest, description = "An experiment description; rig and mode are ignored", content_type = "application/json"),
    responses(
        (status = 200, description = "The pre-flight check: poles and margins of the linearized loop, a dry run of the experiment on the nonlinear simulator (class, metrics, trace), and the one verdict (ok, caution, unsafe) with its reasons; thresholds: a gain margin below 2 dB or a phase margin below 5 degrees, or more than 25 % of ticks saturated, or a step not settled, is caution; an unstable linear loop, a sustained oscillation, divergence or an envelope trip is unsafe", body = crate::preflight::Preflight),
        (status = 400, description = "Malformed JSON body", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body larger than 2 MiB", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 415, description = "Body not sent as application/json", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid experiment description, or a dry run of more than 1,000,000 ticks (field duration_s)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 429, description = "The server's pre-flight dry runs stayed busy for 2 s (Retry-After: 1)", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged)", body = crate::http::Problem, content_type = "application/problem+json")
    )
)]
pub async fn post_analysis(State(state): State<AppState>, Body(body): Body) -> ApiResult<Json<preflight::Preflight>> {
    let mut body = body;
    if let Some(o) = body.as_object_mut() {
        o.remove("rig");
        o.remove("mode");
        o.remove("acknowledge");
    }
    let (_, config) = simulate::prepare(&body)?;
    preflight::check_analysis_budget(&config)?;
    Ok(Json(state.dry_runs.check(config, preflight::ANALYSIS_PATIENCE).await?))
}

#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct CompareQuery {
    /// 1 to 12 run ids, comma-separated.
    #[param(required = true, pattern = r"^[0-9]{1,18}(,[0-9]{1,18}){0,11}$")]
    runs: Option<String>,
    /// Points of the common time base (2..=20000, default 5000).
    #[param(minimum = 2, maximum = 20000)]
    max_points: Option<usize>,
}

/// Most points of a comparison's time base.
const MAX_COMPARE_POINTS: usize = 20_000;

#[utoipa::path(
    get,
    path = "/compare",
    tag = "runs",
    params(CompareQuery),
    responses(
        (status = 200, description = "The runs' series on a common time base, differences and metric deltas", body = series::Comparison),
        (status = 400, description = "Query string that does not parse", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "runs missing, not ids, or not 1 to 12 of them; max_points outside 2..=20000", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged)", body = crate::http::Problem, content_type = "application/problem+json")
    )
)]
pub async fn compare(
    State(state): State<AppState>,
    Query(q): Query<CompareQuery>,
) -> ApiResult<Json<series::Comparison>> {
    let list = q.runs.ok_or_else(|| ApiError::invalid("give runs=a,b,...", Some("runs".into())))?;
    let ids: Vec<i64> = list
        .split(',')
        .map(|s| {
            s.trim()
                .parse::<i64>()
                .map_err(|_| ApiError::invalid(format!("{s:?} is not a run id"), Some("runs".into())))
        })
        .collect::<Result<_, _>>()?;
    if !(1..=12).contains(&ids.len()) {
        return Err(ApiError::invalid("compare 1 to 12 runs", Some("runs".into())));
    }
    let max_points = q.max_points.unwrap_or(5000);
    if !(2..=MAX_COMPARE_POINTS).contains(&max_points) {
        return Err(ApiError::invalid(
            format!("max_points must be 2..={MAX_COMPARE_POINTS}"),
            Some("max_points".into()),
        ));
    }
    // Each run streams once through a resampler onto the common time base, so memory is the
    // answer's size, whatever the runs' lengths; a client that leaves cancels it between chunks.
    let mut runs = Vec::with_capacity(ids.len());
    for id in &ids {
        let run = run_or_404(&state, *id).await?;
        let span = state.archive.time_span(*id).await?;
        runs.push((run, span));
    }
    let usable: Vec<(f64, f64)> =
        runs.iter().filter_map(|(run, span)| span.filter(|s| s.1 > s.0).map(|s| (s.1, 1.0 / run.rate_hz))).collect();
    let t = series::time_base(&usable, max_points);
    let mut compared = Vec::with_capacity(runs.len());
    for (run, span) in runs {
        let mut columns = Vec::new();
        if span.is_some_and(|s| s.1 > s.0) {
            let mut resampler = series::Resampler::new(&t);
            let all = download::Span { from_s: f64::NEG_INFINITY, to_s: f64::INFINITY };
            let mut cursor = download::SpanCursor::new(&state.archive, run.id, run.rate_hz, all).await?;
            while let Some(chunk) = cursor.next().await? {
                chunk.iter().for_each(|s| resampler.push(s));
            }
            columns = resampler.finish();
        }
        compared.push(series::Compared { id: run.id, columns, metrics: run.metrics });
    }
    Ok(Json(series::compare(&compared, &t)))
}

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
        (status = 404, description = "No such rig", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "fps outside 1..=200", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 503, description = "Too many live clients already (2000)", body = crate::http::Problem, content_type = "application/problem+json")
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
        (status = 404, description = "No such run", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "speed outside 0.1..=10, or a negative from_s", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 503, description = "Every viewer place is taken (--max-viewers)", body = crate::http::Problem, content_type = "application/problem+json")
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
