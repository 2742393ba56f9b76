//! The browser console's pages: askama templates from `web/templates`, the console's own static
//! files from `web/static`, and the npm libraries of `web/package-lock.json` that `build.rs` embeds.
//!
//! Pages carry only what the server knows cheaply (rig names, a run id); the scripts in
//! `web/static/js` fetch the rest from the REST API and the live WebSocket, as any client would.

use std::path::PathBuf;

use askama::Template;
use axum::Router;
use axum::extract::{Query, State};
use axum::http::{StatusCode, header};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use serde::Deserialize;

use crate::AppState;
use crate::api::Path;
use crate::error::ApiError;

/// The navigation bar: (href, page key, label).
pub const NAV: &[(&str, &str, &str)] = &[
    ("/", "console", "Console"),
    ("/runs", "runs", "Runs"),
    ("/compare", "compare", "Compare"),
    ("/identify", "identify", "Identify"),
    ("/batches", "batches", "Batches"),
];

/// The server's version, shown in every page's header.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

#[derive(Template)]
#[template(path = "console.html")]
struct ConsolePage {
    nav: &'static str,
    rigs: Vec<String>,
}

#[derive(Template)]
#[template(path = "runs.html")]
struct RunsPage {
    nav: &'static str,
}

#[derive(Template)]
#[template(path = "run.html")]
struct RunPage {
    nav: &'static str,
    id: i64,
}

#[derive(Template)]
#[template(path = "compare.html")]
struct ComparePage {
    nav: &'static str,
    runs: String,
}

#[derive(Template)]
#[template(path = "identify.html")]
struct IdentifyPage {
    nav: &'static str,
    rigs: Vec<String>,
}

#[derive(Template)]
#[template(path = "batches.html")]
struct BatchesPage {
    nav: &'static str,
}

#[derive(Template)]
#[template(path = "not_found.html")]
struct NotFoundPage {
    nav: &'static str,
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

async fn console(State(state): State<AppState>) -> Response {
    render(ConsolePage { nav: "console", rigs: rig_names(&state) })
}

async fn runs() -> Response {
    render(RunsPage { nav: "runs" })
}

async fn run(State(state): State<AppState>, Path(id): Path<String>) -> Response {
    // A page, not the API: a bad id is an HTML page saying so, not a problem document.
    let Ok(id) = id.parse::<i64>() else {
        return not_found(format!("{id:?} is not a run number."));
    };
    match state.archive.run(id).await {
        Ok(Some(_)) => render(RunPage { nav: "runs", id }),
        Ok(None) => not_found(format!("There is no run {id} in the archive.")),
        Err(e) => ApiError::from(e).into_response(),
    }
}

#[derive(Deserialize)]
struct CompareQuery {
    runs: Option<String>,
}

async fn compare(Query(q): Query<CompareQuery>) -> Response {
    // Only ids and commas reach the page; the script reports what the API says of them.
    let runs: String = q.runs.unwrap_or_default().chars().filter(|c| c.is_ascii_digit() || *c == ',').collect();
    render(ComparePage { nav: "compare", runs })
}

async fn identify(State(state): State<AppState>) -> Response {
    render(IdentifyPage { nav: "identify", rigs: rig_names(&state) })
}

async fn batches() -> Response {
    render(BatchesPage { nav: "batches" })
}

fn not_found(detail: String) -> Response {
    let mut response = render(NotFoundPage { nav: "", detail });
    *response.status_mut() = StatusCode::NOT_FOUND;
    response
}

/// An npm library file embedded at build time, cached by browsers for a day (it changes only with
/// the lockfile, and then with the server's version).
fn vendored(content_type: &'static str, body: &'static [u8]) -> Response {
    ([(header::CONTENT_TYPE, content_type), (header::CACHE_CONTROL, "public, max-age=86400")], body).into_response()
}

async fn uplot_js() -> Response {
    vendored("text/javascript", include_bytes!(concat!(env!("OUT_DIR"), "/uplot.iife.min.js")))
}

async fn uplot_css() -> Response {
    vendored("text/css", include_bytes!(concat!(env!("OUT_DIR"), "/uplot.min.css")))
}

/// The pages, `/static` and `/vendor`.
pub fn router(static_dir: PathBuf) -> Router<AppState> {
    Router::new()
        .route("/", get(console))
        .route("/runs", get(runs))
        .route("/runs/{id}", get(run))
        .route("/compare", get(compare))
        .route("/identify", get(identify))
        .route("/batches", get(batches))
        .route("/vendor/uplot.iife.min.js", get(uplot_js))
        .route("/vendor/uplot.min.css", get(uplot_css))
        .nest_service("/static", tower_http::services::ServeDir::new(static_dir))
        .fallback(|| async { not_found("There is no such page here.".to_string()) })
}
