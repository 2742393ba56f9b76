//! The server's one error type at the HTTP boundary: every error is an RFC 9457 problem document.
//! Bad input is a 4xx that says what was wrong and is not logged; an internal fault is a generic 500,
//! logged once with its cause.

use axum::Json;
use axum::extract::rejection::{JsonRejection, PathRejection, QueryRejection};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde_json::json;

#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    #[error("{detail}")]
    BadRequest { title: &'static str, detail: String },
    #[error("{detail}")]
    Unprocessable { title: &'static str, detail: String, field: Option<String> },
    #[error("{0}")]
    NotFound(String),
    /// The pre-flight check says unsafe and the request did not acknowledge why: 422 with the check.
    #[error("{detail}")]
    Unsafe { detail: String, preflight: Box<serde_json::Value> },
    #[error("{detail}")]
    Conflict { detail: String, running_run: Option<i64> },
    /// Nobody signed in, or a token that is unknown, revoked or expired: 401.
    #[error("{0}")]
    Unauthorized(String),
    /// Signed in with too little role, or a cross-site request: 403.
    #[error("{0}")]
    Forbidden(String),
    /// Another user holds the rig's lease: 409 naming them in `holder`.
    #[error("{detail}")]
    Held { detail: String, holder: String },
    #[error("{0}")]
    Unavailable(String),
    /// Too much work queued: 429 with `Retry-After`.
    #[error("{detail}")]
    TooBusy { detail: String, retry_after_s: u64 },
    /// Not enough disk for what was asked: 507.
    #[error("{0}")]
    InsufficientStorage(String),
    /// A rejection with its own 4xx status (body too large: 413, wrong content type: 415, ...).
    #[error("{detail}")]
    Rejected { status: StatusCode, detail: String },
    /// The archive's data for the request does not read back (`archive::damage`): a 500 that says
    /// so, rather than the generic one, so the user knows to check and restore the archive.
    #[error("{0}")]
    Damaged(String),
    /// A request that would write, refused by the read-only rescue server (`--read-only`): 503.
    #[error("{0}")]
    ReadOnly(String),
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
}

impl ApiError {
    pub fn bad_request(detail: impl Into<String>) -> ApiError {
        ApiError::BadRequest { title: "Malformed request", detail: detail.into() }
    }

    pub fn invalid(detail: impl Into<String>, field: Option<String>) -> ApiError {
        ApiError::Unprocessable { title: "Invalid experiment or parameter", detail: detail.into(), field }
    }

    /// The same error about the `i`th description of a batch (its detail says which).
    pub fn in_experiment(self, i: usize) -> ApiError {
        match self {
            ApiError::Unprocessable { title, detail, field } => {
                ApiError::Unprocessable { title, detail: format!("experiment {i}: {detail}"), field }
            }
            ApiError::BadRequest { title, detail } => {
                ApiError::BadRequest { title, detail: format!("experiment {i}: {detail}") }
            }
            other => other,
        }
    }
}

impl From<JsonRejection> for ApiError {
    fn from(e: JsonRejection) -> ApiError {
        match e {
            // Not JSON, or JSON of the wrong shape: the client's request is malformed.
            JsonRejection::JsonSyntaxError(_) | JsonRejection::JsonDataError(_) => ApiError::bad_request(e.body_text()),
            // Too large (413), wrong content type (415), ...: axum's own status.
            other => ApiError::Rejected { status: other.status(), detail: other.body_text() },
        }
    }
}

impl From<PathRejection> for ApiError {
    fn from(e: PathRejection) -> ApiError {
        ApiError::Rejected { status: e.status(), detail: e.body_text() }
    }
}

impl From<QueryRejection> for ApiError {
    fn from(e: QueryRejection) -> ApiError {
        ApiError::Rejected { status: e.status(), detail: e.body_text() }
    }
}

impl From<sqlx::Error> for ApiError {
    fn from(e: sqlx::Error) -> ApiError {
        if let Some(why) = crate::archive::damage(&e) {
            return ApiError::Damaged(why);
        }
        ApiError::Internal(e.into())
    }
}

impl From<rt_core::SpecError> for ApiError {
    fn from(e: rt_core::SpecError) -> ApiError {
        match &e {
            rt_core::SpecError::Json(_) => {
                ApiError::BadRequest { title: "Malformed experiment description", detail: e.to_string() }
            }
            rt_core::SpecError::Invalid { field, .. } => {
                let field = Some(field.clone());
                ApiError::Unprocessable { title: "Invalid experiment description", detail: e.to_string(), field }
            }
        }
    }
}

impl ApiError {
    /// The HTTP status this error answers with.
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::BadRequest { .. } => StatusCode::BAD_REQUEST,
            ApiError::Unprocessable { .. } | ApiError::Unsafe { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            ApiError::Conflict { .. } | ApiError::Held { .. } => StatusCode::CONFLICT,
            ApiError::Unauthorized(_) => StatusCode::UNAUTHORIZED,
            ApiError::Forbidden(_) => StatusCode::FORBIDDEN,
            ApiError::Unavailable(_) | ApiError::ReadOnly(_) => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::TooBusy { .. } => StatusCode::TOO_MANY_REQUESTS,
            ApiError::InsufficientStorage(_) => StatusCode::INSUFFICIENT_STORAGE,
            ApiError::Rejected { status, .. } => *status,
            ApiError::Damaged(_) | ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.status();
        let (title, extra) = match &self {
            ApiError::BadRequest { title, .. } => (*title, json!({})),
            ApiError::Unprocessable { title, field, .. } => (*title, json!({ "field": field })),
            ApiError::NotFound(_) => ("Not found", json!({})),
            ApiError::Unsafe { preflight, .. } => {
                ("Unsafe by the pre-flight check", json!({"field": "acknowledge", "preflight": preflight}))
            }
            ApiError::Conflict { running_run, .. } => ("Conflict", json!({ "running_run": running_run })),
            ApiError::Unauthorized(_) => ("Not signed in", json!({})),
            ApiError::Forbidden(_) => ("Forbidden", json!({})),
            ApiError::Held { holder, .. } => ("The rig is controlled by another user", json!({ "holder": holder })),
            ApiError::Unavailable(_) => ("Rig unavailable", json!({})),
            ApiError::TooBusy { retry_after_s, .. } => {
                ("Too much work queued", json!({ "retry_after_s": retry_after_s }))
            }
            ApiError::InsufficientStorage(_) => ("Not enough disk", json!({})),
            ApiError::Rejected { .. } => ("Request refused", json!({})),
            ApiError::Damaged(why) => {
                tracing::error!("damaged archive: {why}");
                ("Archived data damaged", json!({}))
            }
            ApiError::ReadOnly(_) => ("Read-only rescue mode", json!({})),
            ApiError::Internal(e) => {
                tracing::error!("internal error: {e:#}");
                ("Internal error", json!({}))
            }
        };
        let detail = match &self {
            ApiError::Internal(_) => "the server failed; see its log".to_string(),
            other => other.to_string(),
        };
        let mut body = json!({ "type": "about:blank", "title": title, "status": status.as_u16(), "detail": detail });
        if let (Some(body), Some(extra)) = (body.as_object_mut(), extra.as_object()) {
            for (k, v) in extra {
                if !v.is_null() {
                    body.insert(k.clone(), v.clone());
                }
            }
        }
        let mut response = (status, Json(body)).into_response();
        let headers = response.headers_mut();
        headers
            .insert(axum::http::header::CONTENT_TYPE, axum::http::HeaderValue::from_static("application/problem+json"));
        if let ApiError::Unauthorized(_) = &self {
            headers.insert(
                axum::http::header::WWW_AUTHENTICATE,
                axum::http::HeaderValue::from_static("Bearer realm=\"muscle-lab\""),
            );
        }
        if let ApiError::TooBusy { retry_after_s, .. } = &self {
            headers.insert(axum::http::header::RETRY_AFTER, axum::http::HeaderValue::from(*retry_after_s));
        }
        response
    }
}

pub type ApiResult<T> = Result<T, ApiError>;
