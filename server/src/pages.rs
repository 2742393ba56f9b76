//! The browser console's pages: askama templates from `web/templates`, compiled in, and the routes
//! of the console's embedded files (`crate::assets`).
//!
//! Pages carry only what the server knows cheaply (rig names, a run id); the scripts in
//! `web/static/js` fetch the rest from the REST API and the live WebSocket, as any client would.

use askama::Template;
use axum::Router;
use axum::extract::{Query, State};
use axum::http::StatusCode;
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use serde::Deserialize;

use crate::AppState;
use crate::auth::{Principal, Role, SESSION_BY_LINK, SESSION_USER_ID};
use crate::error::ApiError;
use crate::http::Path;

/// The navigation bar: (href, page key, label, admins only).
pub const NAV: &[(&str, &str, &str, bool)] = &[
    ("/", "console", "Console", false),
    ("/runs", "runs", "Runs", false),
    ("/compare", "compare", "Compare", false),
    ("/identify", "identify", "Identify", false),
    ("/batches", "batches", "Batches", false),
    ("/queue", "queue", "Queue", false),
    ("/admin", "admin", "Admin", true),
    ("/audit", "audit", "Audit", true),
];

/// Who is signed in, for the navigation bar (`page_guard` put it in the request).
pub struct Who(pub Option<Principal>);

impl<S: Send + Sync> axum::extract::FromRequestParts<S> for Who {
    type Rejection = std::convert::Infallible;

    async fn from_request_parts(parts: &mut axum::http::request::Parts, _: &S) -> Result<Who, Self::Rejection> {
        Ok(Who(parts.extensions.get::<Principal>().cloned()))
    }
}

impl Who {
    pub fn is_admin(&self) -> bool {
        self.0.as_ref().is_some_and(|p| p.role >= Role::Admin)
    }
}

/// The server's version, shown in every page's header.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

#[derive(Template)]
#[template(path = "console.html")]
struct ConsolePage {
    nav: &'static str,
    who: Who,
    rigs: Vec<String>,
}

#[derive(Template)]
#[template(path = "runs.html")]
struct RunsPage {
    nav: &'static str,
    who: Who,
}

#[derive(Template)]
#[template(path = "run.html")]
struct RunPage {
    nav: &'static str,
    who: Who,
    id: i64,
}

#[derive(Template)]
#[template(path = "compare.html")]
struct ComparePage {
    nav: &'static str,
    who: Who,
    runs: String,
}

#[derive(Template)]
#[template(path = "identify.html")]
struct IdentifyPage {
    nav: &'static str,
    who: Who,
    rigs: Vec<String>,
}

#[derive(Template)]
#[template(path = "batches.html")]
struct BatchesPage {
    nav: &'static str,
    who: Who,
    /// The rigs a sweep may run on in real time (through the rig's queue).
    rigs: Vec<String>,
}

#[derive(Template)]
#[template(path = "queue.html")]
struct QueuePage {
    nav: &'static str,
    who: Who,
    rigs: Vec<String>,
}

#[derive(Template)]
#[template(path = "admin.html")]
struct AdminPage {
    nav: &'static str,
    who: Who,
}

#[derive(Template)]
#[template(path = "audit.html")]
struct AuditPage {
    nav: &'static str,
    who: Who,
}

#[derive(Template)]
#[template(path = "login.html")]
struct LoginPage {
    nav: &'static str,
    who: Who,
    next: String,
}

#[derive(Template)]
#[template(path = "message.html")]
struct MessagePage {
    nav: &'static str,
    who: Who,
    title: &'static str,
    detail: String,
}

#[derive(Template)]
#[template(path = "not_found.html")]
struct NotFoundPage {
    nav: &'static str,
    who: Who,
    detail: String,
}

fn render(page: impl Template) -> Response {
    match page.render() {
        Ok(html) => Html(html).into_response(),
        Err(e) => ApiError::Internal(e.into()).into_response(),
    }
}

fn rig_names(state: &AppState) -> Vec<String> {
    state.rigs.keys().cloned().collect()
}

async fn console(State(state): State<AppState>, who: Who) -> Response {
    render(ConsolePage { nav: "console", who, rigs: rig_names(&state) })
}

async fn runs(who: Who) -> Response {
    render(RunsPage { nav: "runs", who })
}

async fn run(State(state): State<AppState>, who: Who, Path(id): Path<String>) -> Response {
    // A page, not the API: a bad id is an HTML page saying so, not a problem document.
    let Ok(id) = id.parse::<i64>() else {
        return not_found(who, format!("{id:?} is not a run number."));
    };
    match state.archive.run(id).await {
        Ok(Some(_)) => render(RunPage { nav: "runs", who, id }),
        Ok(None) => not_found(who, format!("There is no run {id} in the archive.")),
        Err(e) => ApiError::from(e).into_response(),
    }
}

#[derive(Deserialize)]
struct CompareQuery {
    runs: Option<String>,
}

async fn compare(who: Who, Query(q): Query<CompareQuery>) -> Response {
    // Only ids and commas reach the page; the script reports what the API says of them.
    let runs: String = q.runs.unwrap_or_default().chars().filter(|c| c.is_ascii_digit() || *c == ',').collect();
    render(ComparePage { nav: "compare", who, runs })
}

async fn identify(State(state): State<AppState>, who: Who) -> Response {
    render(IdentifyPage { nav: "identify", who, rigs: rig_names(&state) })
}

async fn batches(State(state): State<AppState>, who: Who) -> Response {
    render(BatchesPage { nav: "batches", who, rigs: rig_names(&state) })
}

async fn queue(State(state): State<AppState>, who: Who) -> Response {
    render(QueuePage { nav: "queue", who, rigs: rig_names(&state) })
}

async fn admin(who: Who) -> Response {
    if !who.is_admin() {
        return message_page(who, StatusCode::FORBIDDEN, "Admins only", "Users and tokens are for admins.");
    }
    render(AdminPage { nav: "admin", who })
}

async fn audit(who: Who) -> Response {
    if !who.is_admin() {
        return message_page(who, StatusCode::FORBIDDEN, "Admins only", "The audit log is for admins.");
    }
    render(AuditPage { nav: "audit", who })
}

#[derive(Deserialize)]
struct LoginQuery {
    next: Option<String>,
}

async fn login(Query(q): Query<LoginQuery>) -> Response {
    // Where to go after signing in: a path on this server, else the console.
    render(LoginPage { nav: "", who: Who(None), next: crate::auth::local_path(q.next.as_deref()) })
}

#[derive(Deserialize)]
struct SignInQuery {
    code: Option<String>,
}

/// The one-time link printed on first start (and made by admins): signs its user in, once.
async fn sign_in_link(
    State(state): State<AppState>,
    crate::auth::routes::Sessions(session): crate::auth::routes::Sessions,
    crate::auth::guard::Remote(remote): crate::auth::guard::Remote,
    Query(q): Query<SignInQuery>,
) -> Response {
    if state.read_only {
        let detail = "This server is in read-only rescue mode: a sign-in link cannot be used up. Sign in with your \
                      password, or use an API token.";
        return message_page(Who(None), StatusCode::SERVICE_UNAVAILABLE, "Read-only rescue mode", detail);
    }
    let user = match q.code.as_deref() {
        Some(code) => match state.accounts.redeem_sign_in_code(code).await {
            Ok(user) => user,
            Err(e) => return ApiError::from(e).into_response(),
        },
        None => None,
    };
    let entry = |actor: Option<String>, status: u16| crate::auth::audit::Entry {
        actor,
        role: None,
        via: "sign-in code".into(),
        remote: remote.clone(),
        action: "sign_in".into(),
        method: Some("GET".into()),
        path: Some("/sign-in".into()),
        status,
        ..Default::default()
    };
    let Some(user) = user else {
        crate::auth::audit::record_unauthenticated(&state.archive.pool, &state.unauthenticated, &entry(None, 401))
            .await;
        let detail = "This sign-in link has been used or has expired. Sign in with your password, or ask an admin.";
        return message_page(Who(None), StatusCode::UNAUTHORIZED, "Sign-in link not valid", detail);
    };
    let signed_in = async {
        session.cycle_id().await?;
        session.insert(SESSION_USER_ID, user.id).await?;
        session.insert(SESSION_BY_LINK, true).await
    };
    if let Err(e) = signed_in.await {
        return ApiError::Internal(anyhow::anyhow!("session store: {e}")).into_response();
    }
    let mut entry = entry(Some(user.name.clone()), 303);
    entry.role = Some(user.role.as_str().into());
    let _ = crate::auth::audit::record(&state.archive.pool, &entry).await;
    axum::response::Redirect::to("/").into_response()
}

fn message_page(who: Who, status: StatusCode, title: &'static str, detail: &str) -> Response {
    let mut response = render(MessagePage { nav: "", who, title, detail: detail.to_string() });
    *response.status_mut() = status;
    response
}

fn not_found(who: Who, detail: String) -> Response {
    let mut response = render(NotFoundPage { nav: "", who, detail });
    *response.status_mut() = StatusCode::NOT_FOUND;
    response
}

/// The pages and the console's embedded files (`assets`).
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/", get(console))
        .route("/runs", get(runs))
        .route("/runs/{id}", get(run))
        .route("/compare", get(compare))
        .route("/identify", get(identify))
        .route("/batches", get(batches))
        .route("/queue", get(queue))
        .route("/admin", get(admin))
        .route("/audit", get(audit))
        .route("/login", get(login))
        .route("/sign-in", get(sign_in_link))
        .route("/assets/{bundle}/{*path}", get(crate::assets::hashed))
        .route("/static/{*path}", get(crate::assets::unhashed_static))
        .route("/vendor/{*path}", get(crate::assets::unhashed_vendor))
        .fallback(|who: Who| async { not_found(who, "There is no such page here.".to_string()) })
}
