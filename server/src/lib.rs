//! `muscle-lab`: the console server. It supervises the rigs' real-time cores, archives every run in
//! SQLite, and serves the REST API, the live WebSocket, MCAP downloads and the web pages.
//!
//! Start at [`run`] (what `main` calls) and [`app`] (the router). It knows no physics beyond what
//! `rt-core` exports.

pub mod api;
pub mod archive;
pub mod download;
pub mod error;
pub mod live;
pub mod mcap_export;
pub mod openapi;
pub mod pages;
pub mod preflight;
pub mod rigs;
pub mod series;
pub mod simulate;
pub mod status;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use axum::Router;
use axum::extract::DefaultBodyLimit;
use utoipa::OpenApi;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::archive::Archive;
use crate::rigs::{RigHandle, RigSource};

/// Largest request body accepted (a batch of descriptions fits easily).
pub const MAX_BODY_BYTES: usize = 2 * 1024 * 1024;

/// Everything the handlers share.
#[derive(Clone)]
pub struct AppState {
    pub archive: Archive,
    pub rigs: Arc<BTreeMap<String, Arc<RigHandle>>>,
    /// The simulation workers (one per core) and their bounded queue.
    pub simulations: Arc<simulate::SimQueue>,
    /// The live WebSocket's places.
    pub viewers: Arc<live::Seats>,
}

/// The server's configuration, from the command line.
#[derive(Debug, Clone)]
pub struct Config {
    pub data_dir: PathBuf,
    /// `NAME=tcp://HOST:PORT` rigs; when empty, a simulated RUB-125 rig named `sim` is supervised.
    pub remote_rigs: Vec<(String, String)>,
    /// Hardware rigs from rig files (`--rig-file FILE`): (the file's rig name, muscle, path), each
    /// supervised as a core `rt-core serve --rig-file FILE`.
    pub rig_files: Vec<(String, String, PathBuf)>,
    /// What the server admits.
    pub limits: simulate::Limits,
}

/// The REST API under `/api/v1`, every route registered once: this one `OpenApiRouter` is both the
/// axum router `app()` serves and the paths of the OpenAPI document (`openapi::document`), so the
/// two cannot disagree. Handlers of one path share a `routes!`.
pub fn api() -> OpenApiRouter<AppState> {
    let v1 = OpenApiRouter::new()
        .routes(routes!(api::list_rigs))
        .routes(routes!(api::get_rig))
        .routes(routes!(api::put_gains))
        .routes(routes!(api::live))
        .routes(routes!(api::get_rig_parameters, api::put_rig_parameters))
        .routes(routes!(api::rig_command))
        .routes(routes!(api::presets))
        .routes(routes!(api::post_experiment))
        .routes(routes!(api::list_runs))
        .routes(routes!(api::get_run, api::patch_run))
        .routes(routes!(api::get_samples))
        .routes(routes!(api::get_mcap))
        .routes(routes!(api::list_batches, api::post_batch))
        .routes(routes!(api::get_batch))
        .routes(routes!(api::post_analysis))
        .routes(routes!(api::compare))
        .routes(routes!(openapi::openapi_json))
        .fallback(|| async { error::ApiError::NotFound("no such API route".into()) });
    OpenApiRouter::with_openapi(openapi::ApiDoc::openapi()).nest("/api/v1", v1)
}

/// The router: pages, static assets and the API.
pub fn app(state: AppState, static_dir: PathBuf) -> Router {
    let (api, _document) = api().split_for_parts();
    Router::new()
        .merge(pages::router(static_dir))
        .merge(api)
        .layer(DefaultBodyLimit::max(MAX_BODY_BYTES))
        .layer(tower_http::compression::CompressionLayer::new())
        .layer(tower_http::trace::TraceLayer::new_for_http())
        .with_state(state)
}

/// Opens the archive, starts the rigs' supervisors and serves on `listener` until the process ends.
pub async fn run(config: Config, listener: tokio::net::TcpListener) -> anyhow::Result<()> {
    let archive = Archive::open(&config.data_dir).await?;
    let interrupted = archive.interrupt_leftovers().await?;
    if interrupted > 0 {
        tracing::warn!("{interrupted} run(s) left running by a previous server are now interrupted");
    }
    let mut rigs = BTreeMap::new();
    if config.remote_rigs.is_empty() {
        let socket = config.data_dir.join("sim.sock");
        rigs.insert(
            "sim".to_string(),
            RigHandle::new("sim".into(), RigSource::Supervised { socket, muscle: "rub-125".into(), rig_file: None }),
        );
    }
    for (name, muscle, path) in &config.rig_files {
        let socket = config.data_dir.join(format!("rig-{name}.sock"));
        let source = RigSource::Supervised { socket, muscle: muscle.clone(), rig_file: Some(path.clone()) };
        rigs.insert(name.clone(), RigHandle::new(name.clone(), source));
    }
    for (name, endpoint) in &config.remote_rigs {
        rigs.insert(name.clone(), RigHandle::new(name.clone(), RigSource::Remote { endpoint: endpoint.clone() }));
    }
    for rig in rigs.values() {
        tokio::spawn(rigs::supervise(rig.clone(), archive.clone()));
    }
    let workers = std::thread::available_parallelism().map_or(2, |n| n.get());
    let state = AppState {
        archive,
        rigs: Arc::new(rigs),
        simulations: simulate::SimQueue::new(workers, config.limits),
        viewers: live::Seats::new(config.limits.max_viewers),
    };
    let static_dir = static_dir();
    tracing::info!("listening on http://{}", listener.local_addr()?);
    axum::serve(listener, app(state, static_dir)).await?;
    Ok(())
}

/// The `web/static` folder of the source tree the binary was built from.
pub fn static_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../web/static")
}
