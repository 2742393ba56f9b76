//! `muscle-lab --foxglove ADDR`: one rig live (or one archived run played back) over the Foxglove
//! WebSocket protocol, on its own listener, for Foxglove, Lichtblick and PlotJuggler.
//!
//! A connection is `ws://ADDR/?token=T[&rig=NAME]` (a live rig; the server's first rig by default)
//! or `ws://ADDR/?token=T&replay=RUN_ID[&speed=X&from_s=S&loop=true]` (an archived run). Its
//! channels carry the MCAP export's topics and schemas (`/muscle_lab/samples` one message per
//! sample, log time in ns since the Unix epoch = run start + t; `/muscle_lab/events`;
//! `/muscle_lab/log` as `foxglove.Log`) plus `/muscle_lab/status` live, so a layout made on a
//! recording works live.
//!
//! The credential is the API token (no cookie is ever read here, so a web page cannot ride on a
//! signed-in browser; hence no Origin check). Whatever changes the rig — setting the gains
//! parameters, the `estop`, `stop` and `start` services — is sent as the REST request it stands
//! for, through the API's own router with the client's token ([`Api`]): the same roles, leases,
//! pre-flight check and audit log, and the answer says what the API answered.
//!
//! The protocol is implemented here on axum's WebSocket: the Foxglove SDK crate (0.30) serves only
//! `foxglove.sdk.v1`/`v1.1` and has no hook to authenticate a connection, and Lichtblick and
//! `@foxglove/ws-protocol` speak `foxglove.websocket.v1`. See the `foxglove-ws` crate.

use std::net::SocketAddr;
use std::sync::Arc;

use axum::Router;
use axum::body::Body;
use axum::extract::ws::WebSocketUpgrade;
use axum::extract::{ConnectInfo, Query, State};
use axum::http::{HeaderMap, Method, Request, StatusCode, header};
use axum::response::Response;
use rt_core::spec::ControllerSpec;
use serde::Deserialize;
use serde_json::{Value, json};
use tower::ServiceExt;

use crate::AppState;
use crate::auth::{Principal, Role};
use crate::error::ApiError;

mod playback;
mod session;

use foxglove_ws as protocol;

/// The live status channel's topic (the others are the MCAP export's).
pub const STATUS_TOPIC: &str = "/muscle_lab/status";
/// Parameter names: `/muscle_lab/gains/<field>` for each field of the running run's controller
/// (report units: kp psi/rad, ki psi/(rad·s), kfp psi/rad, kfv psi·s/rad, lpf_tau_s s).
pub const GAINS_PREFIX: &str = "/muscle_lab/gains/";
/// The run the rig is executing (read-only).
pub const RUNNING_RUN: &str = "/muscle_lab/running_run";

/// Serves the endpoint on `listener` until the process ends; `api` is the server's own router.
pub async fn serve(
    state: AppState,
    api: Router,
    listener: tokio::net::TcpListener,
    tls: Option<axum_server::tls_rustls::RustlsConfig>,
) -> anyhow::Result<()> {
    let endpoint = Arc::new(Endpoint { state, api });
    let app = Router::new().fallback(connect).with_state(endpoint).into_make_service_with_connect_info::<SocketAddr>();
    match tls {
        Some(tls) => axum_server::from_tcp_rustls(listener.into_std()?, tls)?.serve(app).await?,
        None => axum::serve(listener, app).await?,
    }
    Ok(())
}

struct Endpoint {
    state: AppState,
    api: Router,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ConnectQuery {
    token: Option<String>,
    rig: Option<String>,
    replay: Option<i64>,
    speed: Option<f64>,
    from_s: Option<f64>,
    #[serde(rename = "loop")]
    repeat: Option<bool>,
}

async fn connect(
    State(endpoint): State<Arc<Endpoint>>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
    query: Result<Query<ConnectQuery>, axum::extract::rejection::QueryRejection>,
    headers: HeaderMap,
    upgrade: Result<WebSocketUpgrade, axum::extract::ws::rejection::WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let Query(query) = query.map_err(|e| {
        ApiError::bad_request(format!("{}: the URL takes token, rig, replay, speed, from_s and loop", e.body_text()))
    })?;
    let bearer = crate::auth::guard::bearer_token(&headers)?.map(str::to_string);
    let token = query.token.clone().or(bearer).ok_or_else(|| {
        ApiError::Unauthorized("connect with ?token=<API token> in the URL (muscle-lab token create)".into())
    })?;
    let principal = endpoint.state.accounts.token_principal(&token).await?;
    let offered = headers.get_all(header::SEC_WEBSOCKET_PROTOCOL).iter().filter_map(|v| v.to_str().ok());
    let subprotocol = protocol::choose_subprotocol(offered).ok_or_else(|| {
        ApiError::bad_request(format!("offer the WebSocket subprotocol {}", protocol::SUBPROTOCOLS.join(" or ")))
    })?;
    let upgrade = upgrade.map_err(|e| ApiError::Rejected {
        status: e.status(),
        detail: format!("{}: this is the Foxglove WebSocket endpoint", e.body_text()),
    })?;
    let seat = endpoint.state.viewers.take(&principal)?;
    // The same token, checked again whenever accounts change: a revoked one ends the session.
    let mut shown = HeaderMap::new();
    let bearer = format!("Bearer {token}").parse().map_err(|_| ApiError::bad_request("a token that is not text"))?;
    shown.insert(header::AUTHORIZATION, bearer);
    let credentials = crate::auth::guard::Credentials::new(&endpoint.state, shown, None);
    let api = Api { router: endpoint.api.clone(), token, peer };
    let state = endpoint.state.clone();
    let sdk = subprotocol == protocol::SDK_V1;
    // A message is at most what a REST body may be (a service call's experiment description).
    let upgrade =
        upgrade.protocols([subprotocol]).max_message_size(crate::MAX_BODY_BYTES).max_frame_size(crate::MAX_BODY_BYTES);
    if let Some(run_id) = query.replay {
        let run = state.archive.run(run_id).await?.ok_or_else(|| ApiError::NotFound(format!("no run {run_id}")))?;
        let options =
            crate::replay::ReplayQuery { speed: query.speed, from_s: query.from_s, repeat: query.repeat }.check()?;
        if run.sample_count == 0 {
            return Err(ApiError::Conflict {
                detail: format!("run {run_id} has no samples to play"),
                running_run: None,
            });
        }
        return Ok(upgrade.on_upgrade(move |socket| async move {
            playback::play(socket, state, run, options, sdk, credentials).await;
            drop(seat);
        }));
    }
    if query.speed.is_some() || query.from_s.is_some() || query.repeat.is_some() {
        return Err(ApiError::invalid("speed, from_s and loop go with replay=RUN_ID", Some("replay".into())));
    }
    let name = match &query.rig {
        Some(name) => name.clone(),
        None => state.rigs.keys().next().cloned().ok_or_else(|| ApiError::NotFound("this server has no rig".into()))?,
    };
    let rig = crate::http::rig(&state, &name)?;
    Ok(upgrade.on_upgrade(move |socket| async move {
        session::live(socket, session::Live { state, rig, principal, api, sdk, credentials }).await;
        drop(seat);
    }))
}

/// The REST API, called with the Foxglove client's token, so that what it does there is exactly
/// what the same request to the API would do (guards, audit, lease, pre-flight).
#[derive(Clone)]
pub struct Api {
    router: Router,
    token: String,
    peer: SocketAddr,
}

/// The API's answer: its status and JSON body.
#[derive(Debug)]
pub struct Answer {
    pub status: StatusCode,
    pub body: Value,
}

impl Answer {
    /// What went wrong, as one line for a Foxglove status or service failure: the problem's detail.
    pub fn refusal(&self) -> String {
        let detail = self.body["detail"].as_str().unwrap_or("no detail");
        format!("{} {}: {detail}", self.status.as_u16(), self.status.canonical_reason().unwrap_or(""))
    }
}

impl Api {
    pub async fn call(&self, method: Method, path: &str, body: Option<&Value>) -> Answer {
        let request = Request::builder()
            .method(method)
            .uri(path)
            .header(header::HOST, "localhost")
            .header(header::AUTHORIZATION, format!("Bearer {}", self.token))
            .header(header::CONTENT_TYPE, "application/json")
            .extension(ConnectInfo(self.peer))
            .body(body.map_or_else(Body::empty, |b| Body::from(b.to_string())));
        let request = match request {
            Ok(request) => request,
            Err(e) => return Answer { status: StatusCode::BAD_REQUEST, body: json!({"detail": e.to_string()}) },
        };
        let response = match self.router.clone().oneshot(request).await {
            Ok(response) => response,
            Err(never) => match never {},
        };
        let status = response.status();
        let bytes = axum::body::to_bytes(response.into_body(), 4 << 20).await.unwrap_or_default();
        Answer { status, body: serde_json::from_slice(&bytes).unwrap_or(Value::Null) }
    }
}

/// The gains parameters of a running run: its controller with the preset's defaults filled in,
/// one parameter a field, plus the run's id.
pub fn gain_parameters(
    running: Option<(i64, ControllerSpec)>,
    muscle: Option<rt_core::muscle::MuscleId>,
) -> Vec<protocol::Parameter> {
    let mut out = vec![protocol::Parameter { name: RUNNING_RUN.into(), value: json!(running.as_ref().map(|r| r.0)) }];
    let (Some((_, controller)), Some(muscle)) = (running, muscle) else { return out };
    let filled = serde_json::to_value(controller.with_preset_defaults(muscle.preset())).unwrap_or(Value::Null);
    if let Value::Object(fields) = filled {
        for (field, value) in fields {
            out.push(protocol::Parameter { name: format!("{GAINS_PREFIX}{field}"), value });
        }
    }
    out
}

/// Whether `name` is a parameter some run may have (the fields of `ControllerSpec`).
pub fn known_parameter(name: &str) -> bool {
    const FIELDS: [&str; 7] = ["kind", "kp", "ki", "kfp", "kfv", "lpf_tau_s", "error_against"];
    name == RUNNING_RUN || name.strip_prefix(GAINS_PREFIX).is_some_and(|f| FIELDS.contains(&f))
}

/// The controller with `changes` applied, as `PUT /rigs/{rig}/gains` takes it; or why not.
pub fn changed_gains(current: &[protocol::Parameter], changes: &[protocol::Parameter]) -> Result<Value, String> {
    let mut controller = serde_json::Map::new();
    for p in current {
        if let Some(field) = p.name.strip_prefix(GAINS_PREFIX) {
            controller.insert(field.to_string(), p.value.clone());
        }
    }
    if controller.is_empty() {
        return Err("the rig runs no closed-loop experiment: there are no gains to set".into());
    }
    for change in changes {
        let Some(field) = change.name.strip_prefix(GAINS_PREFIX) else {
            return Err(format!("{} cannot be set (only {GAINS_PREFIX}* can)", change.name));
        };
        if field == "kind" || field == "error_against" {
            return Err(format!("{} is read-only: launch a new run to change the controller", change.name));
        }
        if !controller.contains_key(field) {
            return Err(format!("{} is not a gain of this run's controller", change.name));
        }
        if !change.value.is_number() {
            return Err(format!("{} must be a number, not {}", change.name, change.value));
        }
        controller.insert(field.to_string(), change.value.clone());
    }
    Ok(json!({"controller": controller}))
}

/// Whether `role` may call the service `name`: E-STOP is everyone's, stop and start an operator's.
pub fn may_call(role: Role, service: &str) -> bool {
    service == "estop" || role >= Role::Operator
}

/// Who is connected, for `serverInfo`.
pub fn who(principal: &Principal) -> String {
    format!("{} ({})", principal.name, principal.role.as_str())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rt_core::muscle::MuscleId;

    #[test]
    fn gains_show_as_parameters_with_the_tables_filling_what_the_run_omitted() {
        let params =
            gain_parameters(Some((7, ControllerSpec::Pi { kp: Some(50.0), ki: None })), Some(MuscleId::Rub125));
        let value = |name: &str| params.iter().find(|p| p.name == name).map(|p| p.value.clone());
        assert_eq!(value(RUNNING_RUN), Some(json!(7)));
        assert_eq!(value("/muscle_lab/gains/kp"), Some(json!(50.0)));
        assert_eq!(value("/muscle_lab/gains/ki"), Some(json!(MuscleId::Rub125.preset().pi.ki_psi_per_rad_s)));
        assert_eq!(gain_parameters(None, Some(MuscleId::Rub125)).len(), 1, "no run, no gains");
    }

    #[test]
    fn a_gain_change_keeps_the_other_gains_and_refuses_what_is_not_a_gain() {
        let current =
            gain_parameters(Some((7, ControllerSpec::Pi { kp: Some(50.0), ki: Some(9.0) })), Some(MuscleId::Rub125));
        let set =
            |name: &str, value: Value| changed_gains(&current, &[protocol::Parameter { name: name.into(), value }]);
        assert_eq!(
            set("/muscle_lab/gains/kp", json!(60)),
            Ok(json!({"controller": {"kind": "pi", "kp": 60, "ki": 9.0}}))
        );
        assert!(set("/muscle_lab/gains/kind", json!("pi_ff")).unwrap_err().contains("read-only"));
        assert!(set("/muscle_lab/gains/kfp", json!(1)).unwrap_err().contains("not a gain"));
        assert!(set("/muscle_lab/gains/kp", json!("fast")).unwrap_err().contains("number"));
        assert!(set(RUNNING_RUN, json!(3)).is_err());
        assert!(changed_gains(&gain_parameters(None, None), &[]).is_err(), "no run, nothing to set");
    }
}
