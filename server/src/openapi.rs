//! The OpenAPI 3.1 document of the REST API, generated from the code: the paths of the one
//! `OpenApiRouter` that `crate::api()` registers the routes in (the handlers' `#[utoipa::path]`
//! annotations in `api`), rt-core's description and result types (its `openapi` feature), and the
//! schemas below for the bodies the handlers build as JSON. Served at `GET /api/v1/openapi.json`.

use std::collections::BTreeMap;

use rt_core::analysis::{LoopAnalysis, Pole};
use rt_core::controller::{ErrorAgainst, FeedForward, Gains};
use rt_core::identify::{Identification, StaticPoint};
use rt_core::metrics::Metrics;
use rt_core::muscle::MuscleId;
use rt_core::plant::PlantModel;
use rt_core::spec::{ControllerSpec, ExperimentSpec, ForceLawName, LimitsSpec, PlantSpec, ReferenceSpec, WrittenSpec};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::openapi::RefOr;
use utoipa::openapi::schema::{AdditionalProperties, ArrayBuilder, ObjectBuilder, Schema, SchemaType, Type};
use utoipa::{OpenApi, ToSchema};

use crate::archive::{RigParameters, RunRecord};
use crate::http::Problem;
use crate::preflight::AssumedModel;

/// The API document.
#[derive(OpenApi)]
#[openapi(
    info(
        title = "Muscle Lab API",
        description = "The muscle-lab console server's REST API. Every error is an RFC 9457 problem document (`application/problem+json`)."
    ),
    components(schemas(
        Problem,
        ExperimentRequest,
        AnalysisRequest,
        Mode,
        SampleFormat,
        ExperimentSpec,
        ControllerSpec,
        ReferenceSpec,
        PlantSpec,
        LimitsSpec,
        ForceLawName,
        MuscleId,
        PlantModel,
        ErrorAgainst,
        Gains,
        FeedForward,
        Metrics,
        Identification,
        StaticPoint,
        LoopAnalysis,
        Pole,
        RunRecord,
        RigParameters,
    ))
)]
pub struct ApiDoc;

/// The document: `ApiDoc` plus the paths and schemas of every route `crate::api()` registers,
/// built once (it only changes with the binary).
pub fn document() -> &'static Value {
    static DOCUMENT: std::sync::LazyLock<Value> = std::sync::LazyLock::new(|| {
        let mut document = crate::api().into_openapi();
        close_tagged_variants(&mut document);
        let mut document = serde_json::to_value(document).expect("the document serializes");
        add_links(&mut document);
        add_security(&mut document);
        document
    });
    &DOCUMENT
}

/// rt-core's internally tagged enums refuse unknown fields (`deny_unknown_fields`), which utoipa
/// does not state for their variants: say so, so that a schema-valid variant is one serde accepts.
fn close_tagged_variants(document: &mut utoipa::openapi::OpenApi) {
    let Some(components) = document.components.as_mut() else { return };
    for name in [ControllerSpec::name(), ReferenceSpec::name()] {
        if let Some(RefOr::T(Schema::OneOf(one_of))) = components.schemas.get_mut(name.as_ref()) {
            for variant in &mut one_of.items {
                if let RefOr::T(Schema::Object(object)) = variant {
                    object.additional_properties = Some(Box::new(AdditionalProperties::FreeForm(false)));
                }
            }
        }
    }
}

/// OpenAPI links from where an id is made to where it is used (clients, and fuzzers' stateful
/// phases, follow them): a created run to the run's routes, a created batch to its status, the rig
/// list to a rig's routes. Written into the JSON, since utoipa 5 spells a link's `operationId`
/// `operation_id`.
fn add_links(document: &mut Value) {
    type Links<'a> = (&'a str, &'a str, &'a str, &'a [&'a str], &'a str, &'a str);
    let links: [Links; 3] = [
        (
            "/api/v1/experiments",
            "post",
            "201",
            &["get_run", "patch_run", "get_samples", "get_mcap"],
            "id",
            "$response.body#/run_id",
        ),
        ("/api/v1/batches", "post", "202", &["get_batch"], "id", "$response.body#/batch_id"),
        (
            "/api/v1/rigs",
            "get",
            "200",
            &["get_rig", "get_rig_parameters", "put_rig_parameters", "put_gains", "rig_command"],
            "rig",
            "$response.body#/rigs/0/name",
        ),
    ];
    for (path, method, status, targets, parameter, value) in links {
        let response = &mut document["paths"][path][method]["responses"][status];
        assert!(response.is_object(), "no response {status} of {method} {path} to link from");
        for target in targets {
            response["links"][*target] = serde_json::json!({"operationId": target, "parameters": {parameter: value}});
        }
    }
}

/// Who may call each operation, from the one access policy (`auth::policy`): the security schemes
/// (a bearer token, or the session cookie), each operation's `security` (the scopes are the role it
/// needs) and its 401 and 403 answers.
fn add_security(document: &mut Value) {
    use crate::auth::policy::{Need, RULES};
    document["components"]["securitySchemes"] = serde_json::json!({
        "bearer": {"type": "http", "scheme": "bearer", "description": "An API token (`muscle-lab token create`, or the Admin page)"},
        "session": {"type": "apiKey", "in": "cookie", "name": "muscle_lab_session", "description": "The console's session after signing in"}
    });
    let problem = |description: &str| serde_json::json!({"description": description, "content": {"application/problem+json": {"schema": {"$ref": "#/components/schemas/Problem"}}}});
    for rule in RULES {
        let operation = &mut document["paths"][rule.path][rule.method.to_lowercase()];
        if !operation.is_object() {
            continue; // the policy test reports it
        }
        let roles: Vec<&str> = match rule.need {
            Need::Public => {
                operation["security"] = serde_json::json!([]);
                continue;
            }
            Need::Role(role) => vec![role.as_str()],
            Need::RigCommand => vec!["viewer (estop)", "operator (stop, clear-trip)"],
        };
        operation["security"] = serde_json::json!([{"bearer": roles}, {"session": roles}]);
        let responses = &mut operation["responses"];
        if responses.get("401").is_none() {
            responses["401"] = problem("Not signed in, or a token that is unknown, revoked or expired");
        }
        if responses.get("403").is_none() {
            responses["403"] = problem("A role too low for this, or a cross-site request");
        }
        let changes_rig = matches!(rule.audit, Some("launch" | "gains" | "rig_command"));
        if changes_rig {
            let conflict = &mut responses["409"]["description"];
            let text = conflict.as_str().unwrap_or("Conflict").to_string();
            *conflict = Value::String(format!("{text}; or another user controls the rig (holder names them)"));
        }
    }
}

/// Serves [`document`].
#[utoipa::path(
    get,
    path = "/openapi.json",
    tag = "meta",
    responses(
        (status = 200, description = "This OpenAPI 3.1 document, with an ETag (it changes only with the server's version)", body = Object),
        (status = 304, description = "The document the client holds (If-None-Match) is this one")
    )
)]
pub async fn openapi_json(headers: axum::http::HeaderMap) -> axum::response::Response {
    use axum::http::{StatusCode, header};
    use axum::response::IntoResponse;
    use sha2::Digest;
    // Every page reads the contract: serialized once, and not sent again to a client that has it.
    static SERVED: std::sync::LazyLock<(String, String)> = std::sync::LazyLock::new(|| {
        let text = document().to_string();
        let digest = sha2::Sha256::digest(text.as_bytes());
        let tag: String = digest.iter().take(12).map(|b| format!("{b:02x}")).collect();
        (text, format!("\"{tag}\""))
    });
    let (text, etag) = &*SERVED;
    let held = headers.get_all(header::IF_NONE_MATCH).iter().filter_map(|v| v.to_str().ok());
    let cached = held.flat_map(|v| v.split(',')).any(|t| t.trim() == etag || t.trim() == "*");
    let tag = [(header::ETAG, etag.clone()), (header::CACHE_CONTROL, "no-cache".to_string())];
    if cached {
        return (StatusCode::NOT_MODIFIED, tag).into_response();
    }
    (tag, [(header::CONTENT_TYPE, "application/json")], text.clone()).into_response()
}

/// `GET /rigs`.
#[derive(Serialize, ToSchema)]
pub struct RigList {
    pub rigs: Vec<Rig>,
}

/// A rig as `GET /rigs/{rig}` shows it: what the rig says of itself, and who controls it.
#[derive(Serialize, ToSchema)]
pub struct Rig {
    #[serde(flatten)]
    pub rig: crate::rigs::RigView,
    /// Who controls the rig (null when nobody holds its lease).
    pub lease: Option<crate::auth::lease::LeaseView>,
}

/// `PUT /rigs/{rig}/gains`: a controller, bare or as `{"controller": ...}` with what the pre-flight
/// check may assume (an unsafe change is refused unless `acknowledge` names its reasons). The bare
/// form is read as `{"controller": <the body>}`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GainsRequest {
    pub controller: ControllerSpec,
    pub acknowledge: Option<Vec<rt_core::predict::Reason>>,
    pub model: Option<AssumedModel>,
}

/// The body, in either form, read as [`crate::http::Typed`] reads one (a 422's `field` is where:
/// `controller.kp`, `acknowledge`).
impl<S: Send + Sync> axum::extract::FromRequest<S> for GainsRequest {
    type Rejection = crate::error::ApiError;

    async fn from_request(request: axum::extract::Request, state: &S) -> Result<GainsRequest, Self::Rejection> {
        let crate::http::Body(body) = crate::http::Body::<Value>::from_request(request, state).await?;
        if !body.is_object() {
            return Err(crate::error::ApiError::bad_request("the body must be a JSON object"));
        }
        let wrapped = if body.get("controller").is_some() { body } else { serde_json::json!({ "controller": body }) };
        crate::http::read_object(wrapped)
    }
}

impl GainsRequest {
    /// What the pre-flight check is told.
    pub fn assumptions(&mut self) -> crate::preflight::Assumptions {
        crate::preflight::Assumptions {
            acknowledge: self.acknowledge.take().unwrap_or_default(),
            model: self.model.take().unwrap_or_default(),
        }
    }
}

/// [`GainsRequest`]'s two forms: the object, or a bare controller.
impl utoipa::PartialSchema for GainsRequest {
    fn schema() -> RefOr<Schema> {
        let reason = <rt_core::predict::Reason as utoipa::PartialSchema>::schema();
        let acknowledge = ArrayBuilder::new().items(reason).description(Some(
            "Reasons of an unsafe pre-flight verdict the operator accepts (e.g. `sustained_oscillation`).",
        ));
        let wrapped = ObjectBuilder::new()
            .property("controller", RefOr::Ref(utoipa::openapi::Ref::from_schema_name(ControllerSpec::name())))
            .required("controller")
            .property("acknowledge", or_null(acknowledge))
            .property("model", or_null(<AssumedModel as utoipa::PartialSchema>::schema()))
            .additional_properties(Some(AdditionalProperties::FreeForm(false)));
        let bare = RefOr::Ref(utoipa::openapi::Ref::from_schema_name(ControllerSpec::name()));
        utoipa::openapi::schema::OneOfBuilder::new().item(wrapped).item(bare).into()
    }
}

/// `schema`, or null (an `Option` serde reads from null too).
fn or_null(schema: impl Into<RefOr<Schema>>) -> RefOr<Schema> {
    let one_of =
        utoipa::openapi::schema::OneOfBuilder::new().item(schema).item(ObjectBuilder::new().schema_type(Type::Null));
    RefOr::T(Schema::OneOf(one_of.build()))
}

impl ToSchema for GainsRequest {
    fn schemas(schemas: &mut Vec<(String, RefOr<Schema>)>) {
        schemas.push((ControllerSpec::name().into(), <ControllerSpec as utoipa::PartialSchema>::schema()));
        <ControllerSpec as ToSchema>::schemas(schemas);
    }
}

/// The gains sent to the running experiment.
#[derive(Serialize, ToSchema)]
pub struct GainsChanged {
    pub rig: String,
    pub run_id: i64,
    pub controller: ControllerSpec,
    pub gains_si: Gains,
    /// Always true: the core acknowledged the change (a refusal is a problem document instead).
    pub acknowledged: bool,
    /// The run time, seconds, of the latest sample when the core acknowledged it.
    pub t_s: f64,
    /// What the server could not record yet (the archive refused it: a full disk): held and
    /// retried until it is in the run's record. Empty when everything was recorded. The change
    /// itself was applied either way.
    pub warnings: Vec<String>,
}

/// A rig command of `POST /rigs/{rig}/{command}`.
#[derive(Serialize, ToSchema, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum RigCommand {
    Stop,
    Estop,
    ClearTrip,
    /// A hardware rig's zero procedure: the arm at its rest position, both muscles at the rest
    /// pressure; refused while a run is going and on the simulator.
    Zero,
}

/// `POST /rigs/{rig}/zero`'s optional body (unknown fields are refused, as the server does).
#[derive(Serialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ZeroRequest {
    /// The pressure both muscles are at during the procedure, psi (default: the rig's safe outputs).
    #[schema(minimum = 0, maximum = 150)]
    pub rest_pressure_psi: Option<f64>,
}

/// The command was sent to the core.
#[derive(Serialize, ToSchema)]
pub struct CommandSent {
    pub rig: String,
    pub command: RigCommand,
    /// Always true: the command reached the core.
    pub sent: bool,
    /// Always true: the core acknowledged it (a refusal is a problem document instead).
    pub acknowledged: bool,
    /// For `zero`: what the core measured at rest and uses from now on.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub zero: Option<rt_core::rig::ZeroResult>,
}

/// `PUT /rigs/{rig}/parameters`: identified parameters to save as the rig's own. Every number is
/// finite and within its range; absent or null optional fields are not saved.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RigParametersRequest {
    /// N·m/rad, 0.001 to 10,000.
    #[schema(minimum = 1.0e-3, maximum = 1.0e4)]
    pub kd_nm_per_rad: f64,
    /// N·m·s/rad, 1e-6 to 1,000.
    #[schema(minimum = 1.0e-6, maximum = 1.0e3)]
    pub c_nm_s_per_rad: f64,
    /// m³, 1e-9 to 1.
    #[schema(minimum = 1.0e-9, maximum = 1.0)]
    pub kc_m3: Option<f64>,
    /// rad/Pa, 1e-12 to 0.01; positive in rt-core's sign convention (Table 3.2 prints it negative).
    #[schema(minimum = 1.0e-12, maximum = 1.0e-2)]
    pub theta_per_dp_rad_per_pa: Option<f64>,
    /// Ids of existing runs the parameters were identified from (at most 100).
    #[schema(max_items = 100)]
    #[serde(default, deserialize_with = "crate::http::whole_numbers")]
    pub source_runs: Option<Vec<i64>>,
}

/// `GET /rigs/{rig}/parameters`: a [`RigParameters`], or nulls when nothing was saved for the rig.
#[derive(Serialize, ToSchema)]
pub struct SavedRigParameters {
    pub rig: String,
    /// Null when nothing was saved.
    #[schema(required = true, value_type = Option<Object>)]
    pub parameters: Option<Value>,
    /// Empty when nothing was saved.
    pub source_runs: Vec<i64>,
    /// RFC 3339, UTC; null when nothing was saved.
    #[schema(required = true)]
    pub saved_at: Option<String>,
    /// The identified parameters the rig's file gives (SI: kd_nm_per_rad, c_nm_s_per_rad, kc_m3),
    /// which the pre-flight model uses for any parameter not saved; absent for the simulator or a
    /// file without them.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub rig_file: Option<Value>,
}

/// `GET /presets`.
#[derive(Serialize, ToSchema)]
pub struct Presets {
    /// rt-core's muscle presets (the report's tables), one per muscle.
    #[schema(value_type = Vec<Object>)]
    pub presets: Vec<rt_core::muscle::MusclePreset>,
    pub sign_convention: &'static str,
}

/// Where an experiment runs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    #[default]
    Simulate,
    Realtime,
}

/// `POST /experiments`: rt-core's description, as written, plus where it runs (`mode`, `rig`) and
/// what the pre-flight check of a realtime launch is told (`acknowledge`, `model`). Its schema is one
/// of two: a simulation (`mode` absent or `simulate`, `muscle` required) or a realtime run (`mode`
/// `realtime`, `rig` required, `muscle` and `rate_hz` defaulting to the rig's); both have
/// `ExperimentSpec`'s properties, and unknown fields are still refused (when the description is
/// parsed: [`WrittenSpec::parse`]).
#[derive(Debug, Deserialize)]
pub struct ExperimentRequest {
    #[serde(default)]
    pub mode: Mode,
    pub rig: Option<String>,
    #[serde(default)]
    pub acknowledge: Vec<rt_core::predict::Reason>,
    pub model: Option<AssumedModel>,
    #[serde(flatten)]
    pub description: WrittenSpec,
}

impl ExperimentRequest {
    /// What the pre-flight check is told, for a realtime launch; a simulation is judged by its own
    /// plant, so telling it anything is a mistake (422 naming the field).
    pub fn assumptions(&mut self) -> crate::preflight::Assumptions {
        crate::preflight::Assumptions {
            acknowledge: std::mem::take(&mut self.acknowledge),
            model: self.model.take().unwrap_or_default(),
        }
    }
}

/// `ExperimentSpec`'s object schema with `mode` and `rig` added: `mode` one of `modes` (required
/// when `mode_required`), `rig` required when `rig_required`, `muscle` required when
/// `muscle_required`.
fn spec_with_mode(modes: &[&str], mode_required: bool, rig_required: bool, muscle_required: bool) -> RefOr<Schema> {
    let mut schema = <ExperimentSpec as utoipa::PartialSchema>::schema();
    if let RefOr::T(Schema::Object(object)) = &mut schema {
        if !muscle_required {
            object.required.retain(|name| name != "muscle");
        }
        let mode = ObjectBuilder::new()
            .schema_type(Type::String)
            .enum_values(Some(modes.iter().copied()))
            .description(Some("Where the experiment runs; `simulate` unless given."));
        object.properties.insert("mode".into(), mode.into());
        let rig = ObjectBuilder::new().schema_type(Type::String).description(Some("The rig a realtime run uses."));
        object.properties.insert("rig".into(), rig.into());
        if mode_required {
            object.required.push("mode".into());
        }
        if rig_required {
            object.required.push("rig".into());
        }
    }
    if rig_required {
        with_assumptions(
            &mut schema,
            "Reasons of an unsafe pre-flight verdict the operator accepts; without them an unsafe launch is a 422.",
        );
    }
    schema
}

/// `schema` (an object) with what the pre-flight check of a realtime launch may be told.
fn with_assumptions(schema: &mut RefOr<Schema>, acknowledge: &'static str) {
    if let RefOr::T(Schema::Object(object)) = schema {
        let reason = <rt_core::predict::Reason as utoipa::PartialSchema>::schema();
        let acknowledge = ArrayBuilder::new().items(reason).description(Some(acknowledge));
        object.properties.insert("acknowledge".into(), acknowledge.into());
        object.properties.insert("model".into(), or_null(<AssumedModel as utoipa::PartialSchema>::schema()));
    }
}

impl utoipa::PartialSchema for ExperimentRequest {
    fn schema() -> RefOr<Schema> {
        let simulate = spec_with_mode(&["simulate"], false, false, true);
        let realtime = spec_with_mode(&["realtime"], true, true, false);
        utoipa::openapi::schema::OneOfBuilder::new()
            .item(simulate)
            .item(realtime)
            .description(Some(
                "An experiment description (ExperimentSpec) plus where to run it: simulated (`muscle` required), \
                 or realtime on `rig` (`muscle` and `rate_hz` default to the rig's).",
            ))
            .into()
    }
}

impl ToSchema for ExperimentRequest {
    fn schemas(schemas: &mut Vec<(String, RefOr<Schema>)>) {
        schemas.push((ExperimentSpec::name().into(), <ExperimentSpec as utoipa::PartialSchema>::schema()));
        <ExperimentSpec as ToSchema>::schemas(schemas);
    }
}

/// `POST /analysis`: an [`ExperimentSpec`] (`muscle` required), judged on its own plant; a launch's
/// `mode`, `rig` and `acknowledge` are accepted and ignored, so that a launch's body may be checked
/// as it is, but not its `model`: the check would pass it over, so it is refused (422), and the
/// assumed lag goes in `plant.pressure_lag_s`.
#[derive(Debug, Deserialize)]
#[serde(transparent)]
pub struct AnalysisRequest(pub ExperimentRequest);

impl utoipa::PartialSchema for AnalysisRequest {
    fn schema() -> RefOr<Schema> {
        let mut schema = spec_with_mode(&["simulate", "realtime"], false, false, true);
        if let RefOr::T(Schema::Object(object)) = &mut schema {
            let reason = <rt_core::predict::Reason as utoipa::PartialSchema>::schema();
            let acknowledge = ArrayBuilder::new()
                .items(reason)
                .description(Some("Accepted and ignored: the check judges, it does not launch."));
            object.properties.insert("acknowledge".into(), acknowledge.into());
        }
        schema
    }
}

impl ToSchema for AnalysisRequest {
    fn schemas(schemas: &mut Vec<(String, RefOr<Schema>)>) {
        <ExperimentRequest as ToSchema>::schemas(schemas);
    }
}

/// A run was created.
#[derive(Serialize, ToSchema)]
pub struct RunCreated {
    pub run_id: i64,
}

/// `GET /runs`.
#[derive(Serialize, ToSchema)]
pub struct RunList {
    pub runs: Vec<RunRecord>,
    /// Matching runs, before `limit` and `offset`.
    pub total: i64,
    pub limit: i64,
    pub offset: i64,
}

/// `GET /runs/{id}`: the run and its events.
#[derive(Serialize, ToSchema)]
pub struct RunWithEvents {
    #[serde(flatten)]
    pub run: RunRecord,
    /// The run's events, in order: `{at, kind, ...}`.
    #[schema(value_type = Vec<Object>)]
    pub events: Vec<Value>,
    /// Every live gain change the core acknowledged, in order.
    pub gain_history: Vec<GainChange>,
}

/// One live gain change of a run.
#[derive(Serialize, ToSchema)]
pub struct GainChange {
    /// The run time, seconds, of the latest sample when the core acknowledged it.
    pub t_s: f64,
    /// The controller after the change, as requested.
    #[schema(value_type = Object)]
    pub gains: Value,
    /// The controller before it (the launch's, or the previous change's).
    #[schema(value_type = Object)]
    pub before: Value,
}

/// `PATCH /runs/{id}`: only notes and tags can change.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RunPatch {
    /// At most 100,000 characters.
    #[schema(max_length = 100_000)]
    pub notes: Option<String>,
    /// At most 100 tags of 1 to 100 characters.
    #[schema(schema_with = tags_schema)]
    pub tags: Option<Vec<String>>,
}

/// `RunPatch::tags`: null, or at most 100 tags of 1 to 100 characters.
fn tags_schema() -> Schema {
    let tag = ObjectBuilder::new().schema_type(Type::String).min_length(Some(1)).max_length(Some(100));
    ArrayBuilder::new()
        .schema_type(SchemaType::from_iter([Type::Array, Type::Null]))
        .items(tag)
        .max_items(Some(100))
        .description(Some("At most 100 tags of 1 to 100 characters."))
        .into()
}

/// The format of `GET /runs/{id}/samples`.
#[derive(Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum SampleFormat {
    Json,
    Csv,
}

/// `GET /runs/{id}/samples` as JSON: one array per series (`t_s`, `theta_deg`, `theta_ref_deg`,
/// `error_deg`, `p1_psi`, `p2_psi`, `p1_cmd_psi`, `p2_cmd_psi`, `v1_volts`, `v2_volts`, `u_p_psi`,
/// `u_i_psi`, `u_ff_psi`, `seq`).
#[derive(Serialize, ToSchema)]
pub struct SampleColumns {
    pub run_id: i64,
    /// Samples in the time window, before downsampling.
    pub total_samples: u64,
    /// Samples the whole run holds.
    pub run_samples: u64,
    pub returned: u64,
    #[serde(flatten)]
    pub series: BTreeMap<String, Vec<f64>>,
}

/// `POST /batches`: an explicit list of descriptions, or a grid over numeric fields (dotted paths,
/// e.g. `controller.kp`) of a base description (at most [`crate::simulate::MAX_BATCH_RUNS`] runs),
/// and where the batch runs: simulated on every core (`mode` absent or `simulate`), or queued on a
/// rig (`mode` `realtime` with `rig`, and the queue's `repeat`, `rest_s` and `tag`).
#[derive(Debug, Deserialize)]
pub struct BatchRequest {
    #[serde(default)]
    pub mode: Mode,
    pub rig: Option<String>,
    #[serde(default, deserialize_with = "crate::http::whole_number")]
    pub repeat: Option<u32>,
    pub rest_s: Option<f64>,
    pub tag: Option<String>,
    /// `experiments`, or `base` and `grid`, as written: a grid edits its base by path, and
    /// [`crate::simulate::expand`] judges the sweep, naming what is wrong in it.
    #[serde(flatten)]
    pub sweep: serde_json::Map<String, Value>,
}

impl BatchRequest {
    /// The batch as it was asked for, which the archive keeps (`GET /batches` shows it).
    pub fn asked(&self) -> Value {
        let mut asked = self.sweep.clone();
        asked.insert("mode".into(), serde_json::json!(self.mode));
        let options = [
            ("rig", serde_json::json!(self.rig)),
            ("repeat", serde_json::json!(self.repeat)),
            ("rest_s", serde_json::json!(self.rest_s)),
            ("tag", serde_json::json!(self.tag)),
        ];
        asked.extend(options.into_iter().filter(|(_, value)| !value.is_null()).map(|(k, v)| (k.to_string(), v)));
        Value::Object(asked)
    }
}

/// [`BatchRequest`]'s two forms, each with where it runs.
impl utoipa::PartialSchema for BatchRequest {
    fn schema() -> RefOr<Schema> {
        let spec = || RefOr::Ref(utoipa::openapi::Ref::from_schema_name(ExperimentSpec::name()));
        let options = || {
            ObjectBuilder::new()
                .property("mode", or_null(RefOr::Ref(utoipa::openapi::Ref::from_schema_name(Mode::name()))))
                .property("rig", or_null(ObjectBuilder::new().schema_type(Type::String)))
                .property(
                    "repeat",
                    or_null(
                        ObjectBuilder::new()
                            .schema_type(Type::Integer)
                            .minimum(Some(1))
                            .maximum(Some(crate::queue::MAX_REPEAT)),
                    ),
                )
                .property(
                    "rest_s",
                    or_null(
                        ObjectBuilder::new()
                            .schema_type(Type::Number)
                            .minimum(Some(0))
                            .maximum(Some(crate::queue::MAX_REST_S)),
                    ),
                )
                .property("tag", or_null(ObjectBuilder::new().schema_type(Type::String)))
        };
        let list = options().property("experiments", ArrayBuilder::new().items(spec())).required("experiments");
        let grid = options()
            .property("base", spec())
            .property(
                "grid",
                ObjectBuilder::new().additional_properties(Some(
                    ArrayBuilder::new().items(ObjectBuilder::new().schema_type(Type::Number)),
                )),
            )
            .required("base")
            .required("grid");
        utoipa::openapi::schema::OneOfBuilder::new().item(list).item(grid).into()
    }
}

impl ToSchema for BatchRequest {
    fn schemas(schemas: &mut Vec<(String, RefOr<Schema>)>) {
        schemas.push((ExperimentSpec::name().into(), <ExperimentSpec as utoipa::PartialSchema>::schema()));
        <ExperimentSpec as ToSchema>::schemas(schemas);
        schemas.push((Mode::name().into(), <Mode as utoipa::PartialSchema>::schema()));
    }
}

/// A batch was accepted; its runs simulate in the background.
#[derive(Serialize, ToSchema)]
pub struct BatchCreated {
    pub batch_id: i64,
    /// A realtime batch: the rig's queue item that runs it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub queue_item: Option<i64>,
}

/// `GET /batches`.
#[derive(Serialize, ToSchema)]
pub struct BatchList {
    pub batches: Vec<crate::archive::BatchSummary>,
}

/// `GET /batches/{id}`.
#[derive(Serialize, ToSchema)]
pub struct BatchStatus {
    pub batch_id: i64,
    /// `running`, `completed`, or `incomplete` (a realtime batch whose queue item was removed or
    /// failed before all its runs: no more will come).
    pub status: String,
    pub total: i64,
    /// Runs neither queued nor running.
    pub done: i64,
    /// The grid's values per path (null for a list batch).
    #[schema(value_type = Option<BTreeMap<String, Vec<f64>>>)]
    pub grid: Value,
    pub runs: Vec<BatchRun>,
}

/// One run of a batch.
#[derive(Serialize, ToSchema)]
pub struct BatchRun {
    pub run_id: i64,
    pub status: crate::status::RunStatus,
    /// The run's value of each grid path (a list batch has none).
    pub params: BTreeMap<String, Option<f64>>,
    /// The run's metrics, once it has them.
    pub metrics: Value,
}

/// Any JSON object.
#[derive(Serialize, ToSchema)]
#[schema(value_type = Object)]
pub struct Object(pub serde_json::Map<String, Value>);

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use rt_core::spec::*;
    use serde_json::Value;

    /// Every numeric bound the document states for a description (its fields, controller, reference,
    /// plant and limits), as `Schema[.kind].field.bound`.
    fn stated_bounds(document: &Value) -> BTreeMap<String, f64> {
        let mut found = BTreeMap::new();
        for name in ["ExperimentSpec", "ControllerSpec", "ReferenceSpec", "PlantSpec", "LimitsSpec"] {
            let schema = &document["components"]["schemas"][name];
            let variants: Vec<(String, &Value)> = match schema["oneOf"].as_array() {
                Some(variants) => variants
                    .iter()
                    .map(|v| (format!("{name}.{}.", v["properties"]["kind"]["enum"][0].as_str().unwrap_or("?")), v))
                    .collect(),
                None => vec![(format!("{name}."), schema)],
            };
            for (prefix, variant) in variants {
                for (field, property) in variant["properties"].as_object().into_iter().flatten() {
                    for bound in ["minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum", "minItems", "maxItems"]
                    {
                        if let Some(value) = property[bound].as_f64() {
                            found.insert(format!("{prefix}{field}.{bound}"), value);
                        }
                    }
                }
            }
        }
        found
    }

    /// The bounds the document gives are the very constants rt-core checks with: a bound written in
    /// a schema attribute that drifts from the code, or a new bound no one named here, fails.
    #[test]
    fn every_bound_the_document_states_is_rt_cores_constant() {
        let gains = |law: &str, names: &[&str]| -> Vec<(String, f64)> {
            names
                .iter()
                .flat_map(|g| {
                    [
                        (format!("ControllerSpec.{law}.{g}.minimum"), 0.0),
                        (format!("ControllerSpec.{law}.{g}.maximum"), MAX_GAIN),
                    ]
                })
                .collect()
        };
        let mut expected: BTreeMap<String, f64> = [
            ("ExperimentSpec.duration_s.exclusiveMinimum", 0.0),
            ("ExperimentSpec.duration_s.maximum", MAX_DURATION_S),
            ("ExperimentSpec.rate_hz.minimum", MIN_RATE_HZ),
            ("ExperimentSpec.rate_hz.maximum", MAX_RATE_HZ),
            // A u64.
            ("ExperimentSpec.seed.minimum", 0.0),
            ("ExperimentSpec.basic_pressure_psi.minimum", MIN_VALVE_PSI),
            ("ExperimentSpec.basic_pressure_psi.maximum", MAX_VALVE_PSI),
            ("ControllerSpec.pi_ff.lpf_tau_s.minimum", MIN_LPF_TAU_S),
            ("ControllerSpec.pi_ff.lpf_tau_s.maximum", MAX_LPF_TAU_S),
            ("ReferenceSpec.step.delay_s.minimum", 0.0),
            ("ReferenceSpec.sine.period_s.exclusiveMinimum", 0.0),
            ("ReferenceSpec.sine.period_s.maximum", MAX_DURATION_S),
            ("ReferenceSpec.ramp.slope_deg_per_s.minimum", MIN_SLOPE_DEG_PER_S),
            ("ReferenceSpec.ramp.slope_deg_per_s.maximum", MAX_SLOPE_DEG_PER_S),
            ("ReferenceSpec.ramp.delay_s.minimum", 0.0),
            ("ReferenceSpec.square.period_s.exclusiveMinimum", 0.0),
            ("ReferenceSpec.square.period_s.maximum", MAX_DURATION_S),
            ("ReferenceSpec.chirp.f0_hz.minimum", 0.0),
            ("ReferenceSpec.chirp.f0_hz.maximum", MAX_CHIRP_HZ),
            ("ReferenceSpec.chirp.f1_hz.minimum", 0.0),
            ("ReferenceSpec.chirp.f1_hz.maximum", MAX_CHIRP_HZ),
            ("ReferenceSpec.chirp.sweep_s.exclusiveMinimum", 0.0),
            ("ReferenceSpec.chirp.sweep_s.maximum", MAX_DURATION_S),
            ("ReferenceSpec.static.dp_psi.minItems", 1.0),
            ("ReferenceSpec.static.dp_psi.maxItems", MAX_STATIC_STEPS as f64),
            ("ReferenceSpec.static.hold_s.exclusiveMinimum", 0.0),
            ("ReferenceSpec.static.hold_s.maximum", MAX_HOLD_S),
            ("PlantSpec.pressure_lag_s.minimum", 0.0),
            ("PlantSpec.pressure_lag_s.maximum", MAX_PRESSURE_LAG_S),
            ("PlantSpec.max_pressure_rate_psi_per_s.minimum", MIN_PRESSURE_RATE_PSI_PER_S),
            ("PlantSpec.max_pressure_rate_psi_per_s.maximum", MAX_PRESSURE_RATE_PSI_PER_S),
            ("PlantSpec.max_pressure_psi.minimum", MIN_VALVE_PSI),
            ("PlantSpec.max_pressure_psi.maximum", MAX_VALVE_PSI),
            ("PlantSpec.kd_nm_per_rad.minimum", IdentifiedParameters::MIN_KD_NM_PER_RAD),
            ("PlantSpec.kd_nm_per_rad.maximum", IdentifiedParameters::MAX_KD_NM_PER_RAD),
            ("PlantSpec.c_nm_s_per_rad.minimum", IdentifiedParameters::MIN_C_NM_S_PER_RAD),
            ("PlantSpec.c_nm_s_per_rad.maximum", IdentifiedParameters::MAX_C_NM_S_PER_RAD),
            ("PlantSpec.kc_m3.minimum", IdentifiedParameters::MIN_KC_M3),
            ("PlantSpec.kc_m3.maximum", IdentifiedParameters::MAX_KC_M3),
            ("LimitsSpec.max_angle_deg.minimum", MIN_ANGLE_LIMIT_DEG),
            // Above the basic pressure, which is at least the valves' lowest.
            ("LimitsSpec.max_pressure_psi.exclusiveMinimum", MIN_VALVE_PSI),
            ("LimitsSpec.max_pressure_psi.maximum", MAX_ENVELOPE_PSI),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        expected.extend(gains("pi", &["kp", "ki"]));
        expected.extend(gains("pi_ff", &["kp", "ki", "kfp", "kfv"]));
        let document = serde_json::to_value(super::document()).expect("the document serializes");
        let stated = stated_bounds(&document);
        let unnamed: Vec<&String> = stated.keys().filter(|k| !expected.contains_key(*k)).collect();
        assert!(
            unnamed.is_empty(),
            "bounds the document states that no rt-core constant is checked against: {unnamed:?}"
        );
        for (key, constant) in &expected {
            assert_eq!(stated.get(key), Some(constant), "{key}: the document's bound is not rt-core's constant");
        }
    }

    /// Every list's `limit` parameter states the bound `http::list_limit` enforces.
    #[test]
    fn every_limit_parameter_states_the_list_limit() {
        let document = serde_json::to_value(super::document()).expect("the document serializes");
        let mut seen = 0;
        for (path, item) in document["paths"].as_object().into_iter().flatten() {
            for parameter in item["get"]["parameters"].as_array().into_iter().flatten() {
                if parameter["name"] == "limit" {
                    seen += 1;
                    let maximum = parameter["schema"]["maximum"].as_i64();
                    assert_eq!(maximum, Some(crate::http::MAX_LIST_LIMIT), "{path}: {parameter}");
                }
            }
        }
        assert!(seen >= 3, "runs, batches and the audit log are lists: {seen}");
    }

    /// A queue item's and a realtime batch's `repeat` and `rest_s` state the queue's own bounds.
    #[test]
    fn the_queues_bounds_are_stated_as_the_queue_enforces_them() {
        let document = serde_json::to_value(super::document()).expect("the document serializes");
        let schemas = &document["components"]["schemas"];
        let item = &schemas["NewItem"]["properties"];
        let maximum = |schema: &Value| {
            // An optional field is the bound's schema, or that or null.
            let bounded = schema["oneOf"].as_array().and_then(|one_of| one_of.first()).unwrap_or(schema);
            bounded["maximum"].as_f64()
        };
        let expected = (Some(f64::from(crate::queue::MAX_REPEAT)), Some(crate::queue::MAX_REST_S));
        assert_eq!((maximum(&item["repeat"]), maximum(&item["rest_s"])), expected, "{item}");
        let forms = schemas["BatchRequest"]["oneOf"].as_array().expect("a list or a grid");
        for form in forms {
            let properties = &form["properties"];
            assert_eq!((maximum(&properties["repeat"]), maximum(&properties["rest_s"])), expected, "{form}");
        }
    }

    /// What `GET /rigs/{rig}` answers is what the document says it answers, field for field: the
    /// response is the documented type itself, so the two cannot drift apart.
    #[tokio::test]
    async fn a_described_rig_has_exactly_the_documented_fields() {
        let rig = crate::rigs::RigHandle::new(
            "bench".into(),
            crate::rigs::RigSource::Remote { endpoint: "tcp://127.0.0.1:7000".into() },
        );
        let shown = serde_json::to_value(super::Rig { rig: rig.describe().await, lease: None }).expect("serializes");
        let shown: std::collections::BTreeSet<&str> =
            shown.as_object().expect("an object").keys().map(String::as_str).collect();
        let document = serde_json::to_value(super::document()).expect("the document serializes");
        let schemas = &document["components"]["schemas"];
        let mut documented = std::collections::BTreeSet::new();
        for part in schemas["Rig"]["allOf"].as_array().expect("Rig is the view and its lease") {
            let part = match part["$ref"].as_str() {
                Some(reference) => &schemas[reference.trim_start_matches("#/components/schemas/")],
                None => part,
            };
            documented.extend(part["properties"].as_object().expect("properties").keys().map(String::as_str));
        }
        assert_eq!(shown, documented);
    }
}
