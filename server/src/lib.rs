//! `muscle-lab`: the console server. It supervises the rigs' real-time cores, archives every run in
//! SQLite, and serves the REST API, the live WebSocket, MCAP downloads and the web pages.
//!
//! Start at [`run`] (what `main` calls) and [`app`] (the router). It knows no physics beyond what
//! `rt-core` exports.

pub mod api;
pub mod archive;
pub mod assets;
pub mod auth;
pub mod coalesce;
pub mod db;
pub mod download;
pub mod error;
pub mod foxglove;
pub mod http;
pub mod jobs;
pub mod launch;
pub mod listen;
pub mod live;
pub mod logging;
pub mod mcap_export;
pub mod openapi;
pub mod ownership;
pub mod pages;
pub mod preflight;
pub mod queue;
pub mod recovery;
pub mod replay;
pub mod rigs;
pub mod secret;
pub mod series;
pub mod simulate;
pub mod sockets;
pub mod spill;
pub mod status;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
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
    /// Users, tokens and sign-in codes.
    pub accounts: auth::Accounts,
    /// Who controls each rig.
    pub leases: Arc<auth::lease::Leases>,
    /// The names and origins this server answers to.
    pub security: Arc<auth::guard::Security>,
    /// Each rig's experiment queue.
    pub queues: Arc<queue::Queues>,
    /// Sign-in attempts per user name and client address.
    pub sign_ins: Arc<auth::throttle::SignInThrottle>,
    /// Refused unauthenticated requests, summarised into the audit log per address and minute.
    pub unauthenticated: Arc<auth::audit::Unauthenticated>,
    /// The read-only rescue server (`--read-only`): the access guard refuses every request that
    /// would write (503), writes no audit row, and sessions live in memory.
    pub read_only: bool,
    /// Bumped whenever the archive's authority epoch moves (a user, a token or a session changed,
    /// by anyone: `auth::watch_authority`): every open socket then checks its sign-in again and
    /// closes if it no longer holds (`auth::guard::Credentials::revocation`).
    pub authority: Arc<tokio::sync::watch::Sender<u64>>,
    /// The pre-flight dry runs: a few at once, server-wide.
    pub dry_runs: Arc<preflight::DryRuns>,
}

impl AppState {
    /// The state over `archive` and `rigs`, with `workers` simulation workers.
    pub fn new(
        archive: Archive,
        rigs: BTreeMap<String, Arc<RigHandle>>,
        workers: usize,
        limits: simulate::Limits,
        security: auth::guard::Security,
        lease_timeout: std::time::Duration,
    ) -> AppState {
        AppState {
            accounts: auth::Accounts::new(archive.pool.clone()),
            queues: Arc::new(queue::Queues::new(archive.pool.clone())),
            archive,
            rigs: Arc::new(rigs),
            simulations: simulate::SimQueue::new(workers, limits),
            viewers: live::Seats::new(limits.max_viewers, limits.max_viewers_each),
            leases: Arc::new(auth::lease::Leases::new(lease_timeout)),
            security: Arc::new(security),
            sign_ins: Arc::default(),
            unauthenticated: Arc::default(),
            read_only: false,
            authority: Arc::new(tokio::sync::watch::channel(0).0),
            dry_runs: Arc::new(preflight::DryRuns::for_cores(workers)),
        }
    }
}

/// The server's configuration, from the command line.
#[derive(Clone)]
pub struct Config {
    pub data_dir: PathBuf,
    /// Where the archive lives (`--database`): the data folder's SQLite file, or PostgreSQL.
    pub database: db::Location,
    /// Who this server is in the archive (`--server-name`; see [`ownership::ServerIdentity`]).
    pub server_name: String,
    /// The built-in simulated rig's name, when this server runs one (no `--rig` nor `--no-rigs`).
    pub sim_rig: Option<String>,
    /// `NAME=tcp://HOST:PORT` rigs; when empty, a simulated RUB-125 rig named `sim` is supervised.
    pub remote_rigs: Vec<(String, String)>,
    /// Hardware rigs from rig files (`--rig-file FILE`): (the file's rig name, muscle, path), each
    /// supervised as a core `rt-core serve --rig-file FILE`.
    pub rig_files: Vec<(String, String, PathBuf)>,
    /// What the server admits.
    pub limits: simulate::Limits,
    /// The URLs people reach the server at (`--public-url`): their hosts and origins are accepted
    /// beside the loopback names.
    pub public_urls: Vec<url::Url>,
    /// Serve HTTPS with this (from `--tls-cert` and `--tls-key`, see [`load_tls`]); cookies are then
    /// `Secure`.
    pub tls: Option<axum_server::tls_rustls::RustlsConfig>,
    /// Silence after which a rig's lease lapses.
    pub lease_timeout: std::time::Duration,
    /// What each HTTP connection may take (timeouts, per address, in all).
    pub connections: listen::ConnLimits,
    /// The core the supervised rigs run (`--core-bin`): none for this executable's own
    /// (`muscle-lab rt-core serve`), so an installed `muscle-lab` needs nothing beside it.
    pub core_bin: Option<PathBuf>,
    /// Days of audit log kept (`--audit-retention-days`, at least 1): the server deletes older rows at
    /// start and every hour (`auth::audit::prune`). None keeps every row.
    pub audit_retention_days: Option<u32>,
    /// Where realtime runs keep room for their samples and close outside the archive
    /// (`--spill-dir`); none for `DATA_DIR/spill`.
    pub spill_dir: Option<PathBuf>,
    /// Serve a damaged archive read-only to rescue it (`--read-only`, see [`run`]).
    pub read_only: bool,
}

/// Reads a PEM certificate chain and private key for HTTPS.
pub async fn load_tls(
    cert: &std::path::Path,
    key: &std::path::Path,
) -> anyhow::Result<axum_server::tls_rustls::RustlsConfig> {
    axum_server::tls_rustls::RustlsConfig::from_pem_file(cert, key)
        .await
        .with_context(|| format!("reading --tls-cert {} and --tls-key {}", cert.display(), key.display()))
}

/// The REST API under `/api/v1`, every route registered once: this one `OpenApiRouter` is both the
/// axum router `app()` serves and the paths of the OpenAPI document (`openapi::document`), so the
/// two cannot disagree. Handlers of one path share a `routes!`.
pub fn api() -> OpenApiRouter<AppState> {
    let v1 = OpenApiRouter::new()
        .routes(routes!(api::rigs::list_rigs))
        .routes(routes!(api::rigs::get_rig))
        .routes(routes!(api::rigs::put_gains))
        .routes(routes!(api::rigs::check_gains))
        .routes(routes!(api::streams::live))
        .routes(routes!(api::rigs::get_rig_parameters, api::rigs::put_rig_parameters))
        .routes(routes!(api::rigs::rig_command))
        .routes(routes!(api::rigs::presets))
        .routes(routes!(api::experiments::post_experiment))
        .routes(routes!(api::runs::list_runs))
        .routes(routes!(api::runs::get_run, api::runs::patch_run))
        .routes(routes!(api::runs::get_samples))
        .routes(routes!(api::runs::get_mcap))
        .routes(routes!(api::streams::replay_run))
        .routes(routes!(api::batches::list_batches, api::batches::post_batch))
        .routes(routes!(api::batches::get_batch))
        .routes(routes!(api::analysis::post_analysis))
        .routes(routes!(api::runs::compare))
        .routes(routes!(auth::routes::get_lease, auth::routes::take_lease, auth::routes::release_lease))
        .routes(routes!(auth::routes::sign_in, auth::routes::who_am_i, auth::routes::sign_out))
        .routes(routes!(auth::routes::set_password))
        .routes(routes!(auth::routes::list_users, auth::routes::add_user))
        .routes(routes!(auth::routes::change_user))
        .routes(routes!(auth::routes::list_tokens, auth::routes::create_token))
        .routes(routes!(auth::routes::revoke_token))
        .routes(routes!(auth::routes::list_audit))
        .routes(routes!(queue::get_queue, queue::add_item))
        .routes(routes!(queue::move_item, queue::remove_item))
        .routes(routes!(queue::pause_queue))
        .routes(routes!(queue::resume_queue))
        .routes(routes!(queue::abort_queue))
        .routes(routes!(openapi::openapi_json))
        .fallback(|| async { error::ApiError::NotFound("no such API route".into()) });
    OpenApiRouter::with_openapi(openapi::ApiDoc::openapi()).nest("/api/v1", v1)
}

/// The router: pages, static assets and the API, behind the guards of `auth::guard` (Host and
/// Origin on everything, sign-in on pages, the access policy and audit log on the API) and the
/// session cookie (HttpOnly, SameSite=Strict, Secure under TLS; sessions in the archive's SQLite).
pub fn app(state: AppState) -> Router {
    use axum::middleware::from_fn_with_state;
    let (api, _document) = api().split_for_parts();
    fn sessions<S: tower_sessions::SessionStore + Clone>(
        store: S,
        tls: bool,
    ) -> tower_sessions::SessionManagerLayer<S> {
        tower_sessions::SessionManagerLayer::new(store)
            .with_name("muscle_lab_session")
            .with_http_only(true)
            .with_same_site(tower_sessions::cookie::SameSite::Strict)
            .with_secure(tls)
            .with_expiry(tower_sessions::Expiry::OnInactivity(time::Duration::hours(12)))
    }
    let router = Router::new()
        .merge(pages::router().route_layer(from_fn_with_state(state.clone(), auth::guard::page_guard)))
        .merge(api.route_layer(from_fn_with_state(state.clone(), auth::guard::access_guard)))
        .layer(DefaultBodyLimit::max(MAX_BODY_BYTES));
    // The rescue server cannot write sessions into the archive: it keeps them in memory.
    let router = if state.read_only {
        router.layer(sessions(auth::MemorySessions::default(), state.security.tls))
    } else {
        router.layer(sessions(auth::session_store(&state.archive.native), state.security.tls))
    };
    router
        .layer(from_fn_with_state(state.clone(), auth::guard::transport_guard))
        .layer(tower_http::compression::CompressionLayer::new())
        .layer(tower_http::trace::TraceLayer::new_for_http())
        .with_state(state)
}

/// Opens the archive, starts the rigs' supervisors and serves on `listener` (and the Foxglove
/// endpoint on `foxglove`, if given) until the process ends.
pub async fn run(
    config: Config,
    listener: tokio::net::TcpListener,
    foxglove: Option<tokio::net::TcpListener>,
) -> anyhow::Result<()> {
    if config.read_only {
        return run_read_only(config, listener, foxglove).await;
    }
    let mut archive = Archive::open_at(&config.database, &config.data_dir).await?.with_server(&config.server_name);
    if let Some(dir) = &config.spill_dir {
        archive = archive.with_spill_dir(dir.clone());
    }
    let rigs = rig_handles(&config);
    let address = listener.local_addr()?;
    // This server's rigs are its own before anything of theirs is settled or started: on an archive
    // many servers share, a rig another server drives is refused here, naming that server.
    let me = ownership::ServerIdentity { name: config.server_name.clone(), url: base_url(&config, address) };
    let names: Vec<String> = rigs.keys().cloned().collect();
    let _owned = ownership::claim(&archive, &me, &names).await?;
    // Runs whose close waited in the spill folder end as they ended; only the rest were cut short.
    let closed = recovery::apply_close_records(&archive).await?;
    if !closed.is_empty() {
        tracing::warn!("run(s) {closed:?} closed from the close records their server left in the spill folder");
    }
    let interrupted = archive.interrupt_leftovers().await?;
    if interrupted > 0 {
        tracing::warn!("{interrupted} run(s) left running by a previous server are now interrupted");
    }
    recovery::import_spilled_samples(&archive).await;
    if let Err(e) = archive.spill().keep_archive_reserve() {
        tracing::warn!("{e}: realtime runs are refused (507) until there is room");
    }
    let core_secret = rigs::CoreSecret::load_or_create(&config.data_dir)?;
    for rig in rigs.values() {
        tokio::spawn(rigs::supervise(rig.clone(), archive.clone(), core_secret.clone()));
    }
    let workers = std::thread::available_parallelism().map_or(2, |n| n.get());
    let security = auth::guard::Security::new(address.port(), config.tls.is_some(), &config.public_urls);
    tokio::spawn(auth::delete_expired_sessions(archive.native.clone()));
    let state = AppState::new(archive, rigs, workers, config.limits, security, config.lease_timeout);
    let accounts = state.accounts.clone();
    tokio::spawn(auth::watch_authority(state.archive.pool.clone(), state.authority.clone()));
    tokio::spawn(auth::audit::summarise_unauthenticated(state.archive.pool.clone(), state.unauthenticated.clone()));
    if let Some(days) = config.audit_retention_days {
        tokio::spawn(auth::audit::prune_every_hour(state.archive.pool.clone(), days));
    }
    // On PostgreSQL a batch's simulated runs are jobs that this server takes beside any `muscle-lab
    // worker`; it stops taking them as it stops (`_stop_jobs` dropped), and a job it held then is
    // taken again by another.
    let (_stop_jobs, jobs_stop) = tokio::sync::watch::channel(false);
    if state.archive.engine() == db::Engine::Postgres {
        let taker = jobs::Taker {
            name: config.server_name.clone(),
            slots: jobs::default_slots(),
            retake_after: jobs::RETAKE_AFTER,
        };
        tokio::spawn(jobs::work(state.archive.pool.clone(), taker, jobs_stop));
    }
    // Queues come back paused after a restart; one worker per rig runs them.
    state.queues.recover(&names).await?;
    for name in state.rigs.keys() {
        tokio::spawn(queue::worker(state.clone(), name.clone()));
    }
    let base = base_url(&config, address);
    // A fresh data folder: an admin, and a one-time sign-in link for them (as Jupyter prints its token).
    if let Some(url) = auth::bootstrap_admin(&accounts, &base).await? {
        print_line(&serde_json::json!({"sign_in_url": url, "user": "admin"}).to_string());
        // The code is a password: stdout only (journald keeps stderr, and logs are shared).
        tracing::info!("first start: the one-time sign-in link for admin (valid 24 h) is on standard output");
    }
    tracing::info!("listening on {base}");
    let signal = serve_until_signalled(&state, &config, listener, foxglove).await?;
    tracing::info!("{signal}: stopping the rigs' cores cleanly");
    stop(&state).await;
    Ok(())
}

/// The rigs `config` names (the simulated one, rig files, remote cores), none started yet.
fn rig_handles(config: &Config) -> BTreeMap<String, Arc<RigHandle>> {
    let mut rigs = BTreeMap::new();
    if let Some(name) = &config.sim_rig {
        // `muscle-lab estop sim` finds the simulated rig `sim` at sim.sock, any other rig at rig-NAME.sock.
        let socket =
            config.data_dir.join(if name == "sim" { "sim.sock".to_string() } else { format!("rig-{name}.sock") });
        rigs.insert(
            name.clone(),
            RigHandle::new(
                name.clone(),
                RigSource::Supervised {
                    socket,
                    muscle: "rub-125".into(),
                    rig_file: None,
                    core_bin: config.core_bin.clone(),
                },
            ),
        );
    }
    for (name, muscle, path) in &config.rig_files {
        let socket = config.data_dir.join(format!("rig-{name}.sock"));
        let source = RigSource::Supervised {
            socket,
            muscle: muscle.clone(),
            rig_file: Some(path.clone()),
            core_bin: config.core_bin.clone(),
        };
        rigs.insert(name.clone(), RigHandle::new(name.clone(), source));
    }
    for (name, endpoint) in &config.remote_rigs {
        rigs.insert(name.clone(), RigHandle::new(name.clone(), RigSource::Remote { endpoint: endpoint.clone() }));
    }
    rigs
}

/// Serves the router on `listener` (and the Foxglove endpoint on `foxglove`) until SIGTERM or
/// SIGINT, which it names.
async fn serve_until_signalled(
    state: &AppState,
    config: &Config,
    listener: tokio::net::TcpListener,
    foxglove: Option<tokio::net::TcpListener>,
) -> anyhow::Result<&'static str> {
    let router = app(state.clone());
    if let Some(listener) = foxglove {
        let (state, router, tls) = (state.clone(), router.clone(), config.tls.clone());
        tokio::spawn(async move {
            if let Err(e) = foxglove::serve(state, router, listener, tls).await {
                tracing::error!("the Foxglove endpoint stopped: {e:#}");
            }
        });
    }
    let served = listen::serve(listener, router, config.tls.clone(), config.connections);
    tokio::select! {
        result = served => result.map(|()| "the listener ended"),
        signal = stop_signal() => Ok(signal),
    }
}

/// The read-only rescue server (`--read-only`), for an archive the start's integrity check refused:
/// the archive opened read-only ([`Archive::open_read_only`]: no migration), and nothing that
/// writes at start: no leftover runs interrupted, no queue recovered, no first-start admin, no
/// session or audit clean-up, no core token; no rig is supervised at all (there is nothing to
/// archive a run into), so the rig list is empty and nothing can actuate. It serves the pages, the
/// runs and their downloads (a damaged run's answer is a problem document), sign-in with a password
/// (sessions in memory, gone at stop) and API tokens (their last use is not noted).
async fn run_read_only(
    config: Config,
    listener: tokio::net::TcpListener,
    foxglove: Option<tokio::net::TcpListener>,
) -> anyhow::Result<()> {
    let archive = Archive::open_read_only(&config.data_dir).await?;
    let workers = std::thread::available_parallelism().map_or(2, |n| n.get());
    let address = listener.local_addr()?;
    let security = auth::guard::Security::new(address.port(), config.tls.is_some(), &config.public_urls);
    let mut state = AppState::new(archive, BTreeMap::new(), workers, config.limits, security, config.lease_timeout);
    state.accounts = state.accounts.without_bookkeeping();
    state.read_only = true;
    tracing::warn!(
        "read-only rescue mode on {}: no rigs, nothing is written; download what you need or take a backup \
         (muscle-lab --data-dir DIR backup DEST), then restore",
        config.data_dir.display()
    );
    tracing::info!("listening on {}", base_url(&config, address));
    let signal = serve_until_signalled(&state, &config, listener, foxglove).await?;
    tracing::info!("{signal}: stopping");
    state.archive.pool.close().await;
    Ok(())
}

/// SIGTERM or SIGINT, whichever comes first, by name.
/// Waits for SIGTERM or SIGINT and names it.
pub async fn stop_signal() -> &'static str {
    use tokio::signal::unix::{SignalKind, signal};
    match (signal(SignalKind::terminate()), signal(SignalKind::interrupt())) {
        (Ok(mut term), Ok(mut int)) => tokio::select! {
            _ = term.recv() => "SIGTERM",
            _ = int.recv() => "SIGINT",
        },
        _ => std::future::pending().await,
    }
}

/// A clean stop: every supervised core ends cleanly (its run ends on a tick commanding the safe
/// state, its latch file records a clean stop, so the next start is armed unless tripped), the
/// runs they end are closed, and the archive's write-ahead log is checkpointed into the database
/// file, so a stopped server's data folder holds everything in `archive.sqlite` itself.
async fn stop(state: &AppState) {
    let cores = state.rigs.values().map(|rig| rig.stop_core(std::time::Duration::from_secs(5)));
    futures_util::future::join_all(cores).await;
    let deadline = tokio::time::Instant::now() + std::time::Duration::from_secs(5);
    while tokio::time::Instant::now() < deadline && state.archive.running_realtime_runs().await.unwrap_or(0) > 0 {
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    if let Err(e) = state.archive.checkpoint_and_close().await {
        tracing::error!("checkpointing the archive at stop failed: {e}");
    }
}

/// Where people reach this server: the first `--public-url`, else the address it listens on.
fn base_url(config: &Config, address: std::net::SocketAddr) -> String {
    if let Some(url) = config.public_urls.first() {
        return url.as_str().trim_end_matches('/').to_string();
    }
    let scheme = if config.tls.is_some() { "https" } else { "http" };
    let host = if address.ip().is_unspecified() { "localhost".to_string() } else { address.to_string() };
    if address.ip().is_unspecified() {
        format!("{scheme}://{host}:{}", address.port())
    } else {
        format!("{scheme}://{host}")
    }
}

/// One line on stdout, where scripts read it; a closed stdout is not the server's problem.
pub fn print_line(line: &str) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{line}").and_then(|()| out.flush());
}
