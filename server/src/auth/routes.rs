//! The REST routes of accounts: signing in and out, users, API tokens, the audit log and rigs'
//! leases. Who may call each is in `policy`; the guard has already checked it when these run.

use axum::Json;
use axum::extract::{FromRequestParts, State};
use axum::http::StatusCode;
use axum::http::request::Parts;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use tower_sessions::Session;

use super::audit::{self, Filter, Record};
use super::guard::{AuditNote, Remote};
use super::lease::{LeaseKind, LeaseView};
use super::{Caller, Role, SESSION_BY_LINK, SESSION_USER_ID, TokenInfo, User, UserChange, Via};
use crate::AppState;
use crate::error::{ApiError, ApiResult};
use crate::http::{Body, Path, Query, RigParam};

fn session_of(parts: &Parts) -> Result<Session, ApiError> {
    parts.extensions.get::<Session>().cloned().ok_or_else(|| ApiError::Internal(anyhow::anyhow!("no session layer")))
}

/// The session of a request (every request has one; a cookie is set only once it holds something).
pub struct Sessions(pub Session);

impl<S: Send + Sync> FromRequestParts<S> for Sessions {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, _state: &S) -> Result<Sessions, ApiError> {
        session_of(parts).map(Sessions)
    }
}

fn session_error(e: tower_sessions::session::Error) -> ApiError {
    ApiError::Internal(anyhow::anyhow!("session store: {e}"))
}

fn with_note(response: impl IntoResponse, note: AuditNote) -> Response {
    let mut response = response.into_response();
    response.extensions_mut().insert(note);
    response
}

/// `POST /session`: a user name and password.
#[derive(Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SignIn {
    pub user: String,
    pub password: String,
    /// Where the console was sent from (`/login?next=…`); the answer's `next` is it if it is a path
    /// on this server, else `/`.
    #[serde(default)]
    pub next: Option<String>,
}

/// Who is signed in (or which token is used).
#[derive(Serialize, utoipa::ToSchema)]
pub struct Me {
    pub name: String,
    pub role: Role,
    pub via: Via,
    /// Whether the user has a password (one signed in by a one-time link has none until they set
    /// it, `PUT /session/password`); null for a token that acts as no user.
    pub password_set: Option<bool>,
    /// This session was signed in by a one-time link: its user may set a password without the
    /// current one (until they do).
    pub by_link: bool,
}

/// A sign-in's answer: who, and where the browser goes next.
#[derive(Serialize, utoipa::ToSchema)]
pub struct SignedIn {
    #[serde(flatten)]
    pub me: Me,
    /// A path on this server (the request's `next` if it was one, else `/`), never another site.
    pub next: String,
}

/// The user a request's session is signed in as, if any (and not disabled).
async fn session_user(state: &AppState, session: &Session) -> Result<Option<User>, ApiError> {
    let id: Option<i64> = session.get(SESSION_USER_ID).await.map_err(session_error)?;
    let Some(id) = id else { return Ok(None) };
    Ok(state.accounts.user_by_id(id).await?.filter(|u| !u.disabled))
}

#[utoipa::path(
    post,
    path = "/session",
    tag = "accounts",
    request_body(content = SignIn, content_type = "application/json"),
    responses(
        (status = 200, description = "Signed in: the session cookie is set (HttpOnly, SameSite=Strict)", body = SignedIn),
        (status = 401, description = "Wrong user name or password", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 429, description = "This address failed for this user name 5 times or more and must wait (1 s, doubling per failure, at most 15 min), or the name had 300 failures this hour, or the address 30 this minute; Retry-After says when to try again", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::JsonBodyErrors
    )
)]
pub async fn sign_in(
    State(state): State<AppState>,
    Sessions(session): Sessions,
    Remote(address): Remote,
    Body(body): Body<SignIn>,
) -> Response {
    let note = AuditNote { actor: Some(body.user.clone()), ..AuditNote::default() };
    let result = async {
        // A client signed in as this user already is not held back by guessers elsewhere.
        let current = session_user(&state, &session).await?;
        let signed_in_as_user = current.is_some_and(|u| u.name == body.user);
        // Before any password is checked: a guesser is made to wait, the owner elsewhere is not.
        let attempt = state.sign_ins.attempt(&body.user, address.as_deref(), signed_in_as_user)?;
        // No user has a longer name (1 to 64 characters): no account to look up or hash to check.
        if body.user.chars().count() > 64 {
            return Err(ApiError::Unauthorized("wrong user name or password".into()));
        }
        let user = state.accounts.check_password(&body.user, &body.password).await?;
        let user = user.ok_or_else(|| ApiError::Unauthorized("wrong user name or password".into()))?;
        attempt.succeeded();
        // A new session id on every sign-in (no fixation).
        session.cycle_id().await.map_err(session_error)?;
        session.insert(SESSION_USER_ID, user.id).await.map_err(session_error)?;
        session.remove::<bool>(SESSION_BY_LINK).await.map_err(session_error)?;
        let password_set = Some(user.has_password);
        let me = Me { name: user.name, role: user.role, via: Via::Session, password_set, by_link: false };
        Ok::<_, ApiError>(Json(SignedIn { me, next: super::local_path(body.next.as_deref()) }))
    }
    .await;
    with_note(result, note)
}

#[utoipa::path(
    get,
    path = "/session",
    tag = "accounts",
    responses((status = 200, description = "Who this request acts as", body = Me))
)]
pub async fn who_am_i(
    State(state): State<AppState>,
    Sessions(session): Sessions,
    Caller(caller): Caller,
) -> ApiResult<Json<Me>> {
    // A token made on the command line acts as `token:NAME`, which no user is called.
    let password_set = state.accounts.user_by_name(&caller.name).await?.map(|u| u.has_password);
    let by_link = caller.via == Via::Session && by_link(&session).await?;
    Ok(Json(Me { name: caller.name, role: caller.role, via: caller.via, password_set, by_link }))
}

async fn by_link(session: &Session) -> Result<bool, ApiError> {
    Ok(session.get::<bool>(SESSION_BY_LINK).await.map_err(session_error)?.unwrap_or(false))
}

/// `PUT /session/password`: the signed-in user's new password.
#[derive(Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PasswordChange {
    /// At least 8 characters.
    #[schema(min_length = 8)]
    pub password: String,
    /// The password now, when the user has one (not needed in a session signed in by a one-time
    /// link, the way back for a user who lost theirs).
    #[serde(default)]
    pub current_password: Option<String>,
}

#[utoipa::path(
    put,
    path = "/session/password",
    tag = "accounts",
    request_body(content = PasswordChange, content_type = "application/json"),
    responses(
        (status = 200, description = "The password is set; every other session of the user has ended", body = Me),
        (status = 403, description = "Not a signed-in session (a token cannot set a password), or a wrong current_password", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "A short password, or current_password missing for a user who has one (in a session not signed in by a one-time link)", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::JsonBodyErrors
    )
)]
pub async fn set_password(
    State(state): State<AppState>,
    Sessions(session): Sessions,
    Caller(caller): Caller,
    Body(body): Body<PasswordChange>,
) -> ApiResult<Json<Me>> {
    let user = match caller.via {
        Via::Session => session_user(&state, &session).await?,
        Via::Token => None,
    };
    let Some(user) = user else {
        return Err(ApiError::Forbidden("a password is set from a signed-in session, not with a token".into()));
    };
    if user.has_password && !by_link(&session).await? {
        let Some(current) = &body.current_password else {
            return Err(ApiError::invalid(
                "current_password is needed to change a password",
                Some("current_password".into()),
            ));
        };
        if state.accounts.check_password(&user.name, current).await?.is_none() {
            return Err(ApiError::Forbidden("current_password is not this user's password".into()));
        }
    }
    let keep = session.id().map(|id| id.to_string());
    let user = state.accounts.set_password(user.id, &body.password, keep.as_deref()).await?;
    // The link's licence is used up: a further change needs the password just set.
    session.remove::<bool>(SESSION_BY_LINK).await.map_err(session_error)?;
    let password_set = Some(user.has_password);
    Ok(Json(Me { name: user.name, role: user.role, via: Via::Session, password_set, by_link: false }))
}

#[utoipa::path(
    delete,
    path = "/session",
    tag = "accounts",
    responses((status = 200, description = "Signed out: the session is gone", body = Object))
)]
pub async fn sign_out(Sessions(session): Sessions, Caller(caller): Caller) -> ApiResult<Json<serde_json::Value>> {
    let had_session = caller.via == Via::Session;
    if had_session {
        session.flush().await.map_err(session_error)?;
    }
    Ok(Json(serde_json::json!({ "signed_out": had_session })))
}

#[derive(Serialize, utoipa::ToSchema)]
pub struct UserList {
    pub users: Vec<User>,
}

/// `POST /users`.
#[derive(Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewUser {
    /// 1 to 64 letters, digits, `.`, `_` or `-`.
    #[schema(pattern = "^[A-Za-z0-9._-]{1,64}$")]
    pub name: String,
    pub role: Role,
    /// At least 8 characters.
    #[schema(min_length = 8)]
    pub password: String,
}

#[utoipa::path(
    get,
    path = "/users",
    tag = "accounts",
    responses((status = 200, description = "Every user", body = UserList))
)]
pub async fn list_users(State(state): State<AppState>) -> ApiResult<Json<UserList>> {
    Ok(Json(UserList { users: state.accounts.users().await? }))
}

#[utoipa::path(
    post,
    path = "/users",
    tag = "accounts",
    request_body(content = NewUser, content_type = "application/json"),
    responses(
        (status = 201, description = "The user", body = User),
        (status = 409, description = "A user of that name exists", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "A bad name or a short password", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::JsonBodyErrors
    )
)]
pub async fn add_user(State(state): State<AppState>, Body(body): Body<NewUser>) -> ApiResult<(StatusCode, Json<User>)> {
    let user = state.accounts.add_user(&body.name, body.role, Some(&body.password)).await?;
    Ok((StatusCode::CREATED, Json(user)))
}

#[utoipa::path(
    patch,
    path = "/users/{name}",
    tag = "accounts",
    params(("name" = String, Path, description = "User name")),
    request_body(content = UserChange, content_type = "application/json"),
    responses(
        (status = 200, description = "The changed user; a new password or a disable ends the user's sessions (but the caller's own)", body = User),
        (status = 404, description = "No such user", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 409, description = "The last admin cannot be demoted or disabled", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "A short password", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::JsonBodyErrors
    )
)]
pub async fn change_user(
    State(state): State<AppState>,
    Sessions(session): Sessions,
    Path(name): Path<String>,
    Body(change): Body<UserChange>,
) -> ApiResult<Json<User>> {
    // An admin who changes their own password stays signed in here; their other sessions end.
    let keep = session.id().map(|id| id.to_string());
    state.accounts.change_user(&name, &change, keep.as_deref()).await.map(Json).map_err(|e| match e {
        super::AccountError::NoSuchUser(name) => ApiError::NotFound(format!("no user named {name:?}")),
        e => e.into(),
    })
}

#[derive(Serialize, utoipa::ToSchema)]
pub struct TokenList {
    pub tokens: Vec<TokenInfo>,
}

/// `POST /tokens`.
#[derive(Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewToken {
    /// 1 to 64 characters (not all blank), for people to tell tokens apart.
    #[schema(min_length = 1, max_length = 64, pattern = "\\S")]
    pub name: String,
    pub role: Role,
    /// Days until it expires (1..=3650); without, it lasts until revoked.
    #[schema(minimum = 1, maximum = 3650, value_type = Option<u32>)]
    #[serde(default, deserialize_with = "crate::http::whole_number")]
    pub expires_days: Option<u32>,
    /// The user it acts as (never above their role; disabled with them). Without, it acts as
    /// `token:NAME`.
    pub user: Option<String>,
}

/// A new token: `token` is the secret, shown this once.
#[derive(Serialize, utoipa::ToSchema)]
pub struct TokenCreated {
    pub token: String,
    #[serde(flatten)]
    pub info: TokenInfo,
}

#[utoipa::path(
    get,
    path = "/tokens",
    tag = "accounts",
    responses((status = 200, description = "Every API token (never their secrets)", body = TokenList))
)]
pub async fn list_tokens(State(state): State<AppState>) -> ApiResult<Json<TokenList>> {
    Ok(Json(TokenList { tokens: state.accounts.tokens().await? }))
}

#[utoipa::path(
    post,
    path = "/tokens",
    tag = "accounts",
    request_body(content = NewToken, content_type = "application/json"),
    responses(
        (status = 201, description = "The token; its secret is shown only now", body = TokenCreated),
        (status = 422, description = "A bad name or expiry", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::JsonBodyErrors
    )
)]
pub async fn create_token(
    State(state): State<AppState>,
    Caller(caller): Caller,
    Body(body): Body<NewToken>,
) -> ApiResult<(StatusCode, Json<TokenCreated>)> {
    // Made by whoever asked (the admin signed in on the Admin page), whomever it acts as.
    let made_by = Some(caller.name.as_str());
    let (info, token) =
        state.accounts.create_token(&body.name, body.role, body.user.as_deref(), made_by, body.expires_days).await?;
    Ok((StatusCode::CREATED, Json(TokenCreated { token, info })))
}

#[utoipa::path(
    delete,
    path = "/tokens/{id}",
    tag = "accounts",
    params(("id" = i64, Path, description = "Token id")),
    responses(
        (status = 200, description = "Revoked: it is refused from now on", body = TokenInfo),
        (status = 400, description = "An id that is not a number", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such token", body = crate::http::Problem, content_type = "application/problem+json")
    )
)]
pub async fn revoke_token(State(state): State<AppState>, Path(id): Path<i64>) -> ApiResult<Json<TokenInfo>> {
    let token = state.accounts.revoke_token(id).await?;
    token.map(Json).ok_or_else(|| ApiError::NotFound(format!("no token {id}")))
}

#[derive(Serialize, utoipa::ToSchema)]
pub struct AuditList {
    pub entries: Vec<Record>,
}

#[utoipa::path(
    get,
    path = "/audit",
    tag = "accounts",
    params(Filter),
    responses(
        (status = 200, description = "Audit entries, newest first. Rows are never changed; a server started with --audit-retention-days deletes those older than that itself, each pruning an `audit_pruned` entry", body = AuditList),
        (status = 400, description = "A query string that does not parse", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "limit outside 1..=1000, or from/to that is not an RFC 3339 time or a date", body = crate::http::Problem, content_type = "application/problem+json")
    )
)]
pub async fn list_audit(State(state): State<AppState>, Query(filter): Query<Filter>) -> ApiResult<Json<AuditList>> {
    let filter = filter.without_empty();
    let limit = crate::http::list_limit_or(filter.limit, super::audit::DEFAULT_AUDIT_LIMIT)?;
    if filter.outcome.as_deref().is_some_and(|o| !matches!(o, "ok" | "refused" | "failed")) {
        return Err(ApiError::invalid("outcome must be ok, refused or failed", Some("outcome".into())));
    }
    for (name, value) in [("from", &filter.from), ("to", &filter.to)] {
        if let Some(value) = value
            && !is_time(value)
        {
            let detail = format!("{name} must be an RFC 3339 time or a date (2026-12-16), not {value:?}");
            return Err(ApiError::invalid(detail, Some(name.into())));
        }
    }
    Ok(Json(AuditList { entries: audit::query(&state.archive.pool, &filter, limit).await? }))
}

/// Whether `value` is an RFC 3339 time or a date (2026-12-16): what the time filters take.
pub(crate) fn is_time(value: &str) -> bool {
    use time::format_description::well_known::Rfc3339;
    let parses = |v: &str| time::OffsetDateTime::parse(v, &Rfc3339).is_ok();
    parses(value) || (value.len() == 10 && parses(&format!("{value}T00:00:00Z")))
}

/// A rig's lease: null when nobody holds it.
#[derive(Serialize, utoipa::ToSchema)]
pub struct LeaseState {
    pub rig: String,
    pub lease: Option<LeaseView>,
    /// Seconds of silence after which a lease lapses.
    pub timeout_s: f64,
}

/// `POST /rigs/{rig}/lease`.
#[derive(Deserialize, Default, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LeaseRequest {
    /// An admin takes the rig from whoever holds it (recorded in the audit log).
    #[serde(default)]
    pub take_over: bool,
}

#[utoipa::path(
    get,
    path = "/rigs/{rig}/lease",
    tag = "rigs",
    params(("rig" = String, Path, description = "Rig name")),
    responses(
        (status = 200, description = "Who controls the rig", body = LeaseState),
        crate::http::NoSuchRig
    )
)]
pub async fn get_lease(State(state): State<AppState>, RigParam(handle): RigParam) -> ApiResult<Json<LeaseState>> {
    let timeout_s = state.leases.timeout().as_secs_f64();
    Ok(Json(LeaseState { lease: state.leases.current(&handle.name), rig: handle.name.clone(), timeout_s }))
}

#[utoipa::path(
    post,
    path = "/rigs/{rig}/lease",
    tag = "rigs",
    params(("rig" = String, Path, description = "Rig name")),
    request_body(content = LeaseRequest, content_type = "application/json"),
    responses(
        (status = 200, description = "The caller controls the rig (taken, renewed or taken over)", body = LeaseView),
        (status = 403, description = "take_over without being an admin", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 409, description = "Another user controls the rig (holder names them)", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::JsonBodyErrors,
        crate::http::NoSuchRig
    )
)]
pub async fn take_lease(
    State(state): State<AppState>,
    Caller(caller): Caller,
    RigParam(handle): RigParam,
    body: axum::body::Bytes,
) -> ApiResult<Response> {
    let rig = handle.name.as_str();
    // The console's heartbeat sends no body; a body is a `LeaseRequest`.
    let request: LeaseRequest = if body.iter().all(u8::is_ascii_whitespace) {
        LeaseRequest::default()
    } else {
        serde_json::from_slice(&body).map_err(|e| ApiError::bad_request(format!("invalid lease request: {e}")))?
    };
    if !request.take_over {
        let before = state.leases.current(rig);
        let lease = state.leases.claim(rig, &caller, LeaseKind::Console)?;
        // The heartbeat of a console whose user holds the lease already: the same lease, renewed.
        let renewed = before.is_some_and(|before| before.since == lease.since && before.holder == lease.holder);
        return Ok(with_note(Json(lease), AuditNote { unchanged: renewed, ..AuditNote::default() }));
    }
    if caller.role < Role::Admin {
        return Err(ApiError::Forbidden(format!("{} is not an admin; only an admin takes a lease over", caller.name)));
    }
    let taken = state.leases.take_over(rig, &caller);
    let message = taken.from.as_ref().map(|from| format!("took rig {rig} over from {from}"));
    let note = AuditNote { action: Some("lease_takeover"), message, ..AuditNote::default() };
    if let Some(from) = &taken.from {
        let event = serde_json::json!({"by": caller.name, "from": from});
        state.archive.add_event(None, Some(rig), "lease_takeover", &event).await?;
    }
    Ok(with_note(Json(taken.lease), note))
}

#[utoipa::path(
    delete,
    path = "/rigs/{rig}/lease",
    tag = "rigs",
    params(("rig" = String, Path, description = "Rig name")),
    responses(
        (status = 200, description = "Released (or nothing was held)", body = Object),
        (status = 409, description = "Another user controls the rig", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::NoSuchRig
    )
)]
pub async fn release_lease(
    State(state): State<AppState>,
    Caller(caller): Caller,
    RigParam(handle): RigParam,
) -> ApiResult<Json<serde_json::Value>> {
    let rig = handle.name.as_str();
    let released = state.leases.release(rig, &caller)?;
    Ok(Json(serde_json::json!({ "rig": rig, "released": released })))
}
