//! The ground floor of the HTTP edge, which every route module builds on and which depends on none
//! of them: axum's extractors with their rejections turned into problem documents, the rig a path
//! names, list limits, number formats, and the problem document's schema.

use std::sync::Arc;

use axum::Json;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::ToSchema;

use crate::AppState;
use crate::error::{ApiError, ApiResult};
use crate::rigs::RigHandle;

// The extractors handlers use: axum's, with their rejections turned into problem documents (see
// the `From` impls in `error`).

/// A JSON body.
#[derive(axum::extract::FromRequest)]
#[from_request(via(Json), rejection(ApiError))]
pub struct Body<T = Value>(pub T);

/// Path parameters (`/runs/abc` is a 400 problem document).
#[derive(axum::extract::FromRequestParts)]
#[from_request(via(axum::extract::Path), rejection(ApiError))]
pub struct Path<T>(pub T);

/// A query string (`limit=abc` is a 400 problem document).
#[derive(axum::extract::FromRequestParts)]
#[from_request(via(axum::extract::Query), rejection(ApiError))]
pub struct Query<T>(pub T);

/// Most items one page of a list holds (`limit`).
pub const MAX_LIST_LIMIT: i64 = 1000;
/// A page's items unless `limit` says otherwise.
pub const DEFAULT_LIST_LIMIT: i64 = 50;

/// A list's `limit`: [`DEFAULT_LIST_LIMIT`] unless given, at most [`MAX_LIST_LIMIT`].
pub fn list_limit(limit: Option<i64>) -> ApiResult<i64> {
    list_limit_or(limit, DEFAULT_LIST_LIMIT)
}

/// [`list_limit`] with a default of its own.
pub fn list_limit_or(limit: Option<i64>, default: i64) -> ApiResult<i64> {
    let limit = limit.unwrap_or(default);
    if !(1..=MAX_LIST_LIMIT).contains(&limit) {
        return Err(ApiError::invalid(format!("limit must be 1..={MAX_LIST_LIMIT}"), Some("limit".into())));
    }
    Ok(limit)
}

/// The rig named `name`, or a 404 problem saying so (every route with `{rig}` comes here).
pub fn rig(state: &AppState, name: &str) -> ApiResult<Arc<RigHandle>> {
    state.rigs.get(name).cloned().ok_or_else(|| ApiError::NotFound(format!("no rig named {name:?}")))
}

/// A JSON object body of type `T`, read once at the edge: a body that is not a JSON object is a 400
/// (413 too large, 415 not `application/json`), and an object of the wrong shape a 422 whose `field` is where it went
/// wrong (`notes`, `model.pressure_lag_s`, `tags` for any of its items, or the unknown or missing
/// field's name).
pub struct Typed<T>(pub T);

impl<S: Send + Sync, T: serde::de::DeserializeOwned> axum::extract::FromRequest<S> for Typed<T> {
    type Rejection = ApiError;

    async fn from_request(request: axum::extract::Request, state: &S) -> Result<Typed<T>, ApiError> {
        let Body(value) = Body::<Value>::from_request(request, state).await?;
        read_object(value).map(Typed)
    }
}

/// A JSON object read into `T` as [`Typed`] reads a body: not an object is a 400, the wrong shape a
/// 422 naming where.
pub fn read_object<T: serde::de::DeserializeOwned>(value: Value) -> ApiResult<T> {
    // Every typed body is an object (serde would also read a struct from an array).
    if !value.is_object() {
        return Err(ApiError::bad_request("the body must be a JSON object"));
    }
    serde_path_to_error::deserialize(value).map_err(|e| {
        // The field, as the API's problems name fields: dotted, without an item's index
        // (`tags`, not `tags[3]`).
        let path = e.path().to_string();
        let path = path.split('[').next().unwrap_or_default().to_string();
        let detail = e.inner().to_string();
        let field = if path == "." { unknown_field(&detail) } else { Some(path) };
        ApiError::invalid(detail, field)
    })
}

/// The name in serde's "unknown field `x`, expected ..." or "missing field `x`" (the root has no
/// path of its own).
fn unknown_field(detail: &str) -> Option<String> {
    let rest = detail.strip_prefix("unknown field `").or_else(|| detail.strip_prefix("missing field `"))?;
    Some(rest[..rest.find('`')?].to_string())
}

/// The rig a route's `{rig}` names (404 when there is none): `RigParam(rig)` in a handler's
/// arguments instead of looking it up by hand.
pub struct RigParam(pub Arc<RigHandle>);

impl axum::extract::FromRequestParts<AppState> for RigParam {
    type Rejection = ApiError;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        state: &AppState,
    ) -> Result<RigParam, ApiError> {
        let params = axum::extract::RawPathParams::from_request_parts(parts, state)
            .await
            .map_err(|e| ApiError::bad_request(format!("path parameters: {e}")))?;
        let name = params
            .iter()
            .find(|(k, _)| *k == "rig")
            .map(|(_, v)| v.to_string())
            .ok_or_else(|| ApiError::Internal(anyhow::anyhow!("RigParam on a route without {{rig}}")))?;
        rig(state, &name).map(RigParam)
    }
}

/// A whole number written `3` or `3.0` (as JSON allows), for optional fields.
pub fn whole_number<'de, D: serde::Deserializer<'de>>(deserializer: D) -> Result<Option<u32>, D::Error> {
    let Some(x) = Option::<f64>::deserialize(deserializer)? else { return Ok(None) };
    if x.fract() != 0.0 || !(0.0..=f64::from(u32::MAX)).contains(&x) {
        return Err(serde::de::Error::custom(format!("expected a whole number, not {x}")));
    }
    Ok(Some(x as u32))
}

/// [`whole_number`] for a required field.
pub fn whole_number_required<'de, D: serde::Deserializer<'de>>(deserializer: D) -> Result<u32, D::Error> {
    whole_number(deserializer)?.ok_or_else(|| serde::de::Error::custom("expected a whole number"))
}

/// An RFC 9457 problem document, as `error::ApiError` renders every error.
#[derive(Serialize, ToSchema)]
pub struct Problem {
    /// Always `about:blank`.
    #[serde(rename = "type")]
    pub type_: String,
    pub title: String,
    /// The HTTP status code.
    pub status: u16,
    pub detail: String,
    /// The offending field or parameter (422 only, when known).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
    /// The run that holds the rig (409 only, when one does).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub running_run: Option<i64>,
}

/// Ids written as JSON allows (`3` or `3.0`), for an optional list.
pub fn whole_numbers<'de, D: serde::Deserializer<'de>>(deserializer: D) -> Result<Option<Vec<i64>>, D::Error> {
    let Some(numbers) = Option::<Vec<f64>>::deserialize(deserializer)? else { return Ok(None) };
    numbers
        .into_iter()
        .map(|x| {
            if x.fract() == 0.0 && x.abs() < 9.0e15 {
                Ok(x as i64)
            } else {
                Err(serde::de::Error::custom(format!("expected a run id (a whole number), not {x}")))
            }
        })
        .collect::<Result<Vec<i64>, D::Error>>()
        .map(Some)
}

// The responses many routes share, written once: a route lists the set instead of its lines.

/// What a route that takes a JSON body answers to a body it cannot read.
#[derive(utoipa::IntoResponses)]
#[allow(dead_code)] // documents responses; never constructed
pub enum JsonBodyErrors {
    #[response(status = 400, description = "Malformed JSON body", content_type = "application/problem+json")]
    Malformed(Problem),
    #[response(status = 413, description = "Body larger than 2 MiB", content_type = "application/problem+json")]
    TooLarge(Problem),
    #[response(
        status = 415,
        description = "Body not sent as application/json",
        content_type = "application/problem+json"
    )]
    NotJson(Problem),
}

/// [`JsonBodyErrors`] for a route that says more of its 400 itself.
#[derive(utoipa::IntoResponses)]
#[allow(dead_code)] // documents responses; never constructed
pub enum BodySizeAndType {
    #[response(status = 413, description = "Body larger than 2 MiB", content_type = "application/problem+json")]
    TooLarge(Problem),
    #[response(
        status = 415,
        description = "Body not sent as application/json",
        content_type = "application/problem+json"
    )]
    NotJson(Problem),
}

/// What a route with `{rig}` answers when there is no such rig.
#[derive(utoipa::IntoResponses)]
#[allow(dead_code)] // documents responses; never constructed
pub enum NoSuchRig {
    #[response(status = 404, description = "No such rig", content_type = "application/problem+json")]
    NotFound(Problem),
}

/// What a route with a run's `{id}` answers when there is no such run.
#[derive(utoipa::IntoResponses)]
#[allow(dead_code)] // documents responses; never constructed
pub enum NoSuchRun {
    #[response(status = 404, description = "No such run", content_type = "application/problem+json")]
    NotFound(Problem),
}
