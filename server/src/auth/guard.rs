//! The middleware between the network and the handlers.
//!
//! - [`transport_guard`] (every request): the `Host` must be one of this server's names (DNS
//!   rebinding), and a state-changing request or a WebSocket upgrade that a browser sends from
//!   another origin is refused (cross-site request forgery): by its `Origin`, else its
//!   `Sec-Fetch-Site`, else its `Referer`; a request with none of them (a script) is not refused.
//! - [`access_guard`] (every `/api/v1` route, after routing): who is asking (a bearer token or the
//!   session cookie), whether the route's [`policy`](super::policy) lets their role, and, for every
//!   audited route, the audit row — written before the reply leaves, whatever the outcome.
//! - [`page_guard`] (the pages): sends whoever is not signed in to `/login`.

use std::collections::BTreeSet;
use std::net::SocketAddr;

use axum::body::Body;
use axum::extract::{ConnectInfo, MatchedPath, RawPathParams, Request, State};
use axum::http::{HeaderMap, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Redirect, Response};
use tower_sessions::Session;

use super::audit::{self, Entry};
use super::policy::{self, Need};
use super::{Principal, Role, SESSION_USER_ID, Via};
use crate::AppState;
use crate::error::ApiError;

/// The names and origins this server answers to.
#[derive(Debug, Clone)]
pub struct Security {
    /// Host names (lowercase, no port) accepted in `Host`.
    pub hosts: BTreeSet<String>,
    /// Origins (`scheme://host[:port]`) a browser may send state-changing requests from.
    pub origins: BTreeSet<String>,
    /// Served over TLS: cookies are `Secure`.
    pub tls: bool,
}

/// Loopback names: always accepted.
pub const LOOPBACK_NAMES: [&str; 3] = ["localhost", "127.0.0.1", "[::1]"];

impl Security {
    /// Loopback names on `port`, plus the origins of the `--public-url`s.
    pub fn new(port: u16, tls: bool, public_urls: &[url::Url]) -> Security {
        let scheme = if tls { "https" } else { "http" };
        let default_port = if tls { 443 } else { 80 };
        let mut hosts = BTreeSet::new();
        let mut origins = BTreeSet::new();
        for name in LOOPBACK_NAMES {
            hosts.insert(name.to_string());
            origins.insert(if port == default_port {
                format!("{scheme}://{name}")
            } else {
                format!("{scheme}://{name}:{port}")
            });
        }
        for url in public_urls {
            if let Some(host) = url.host_str() {
                hosts.insert(host.to_ascii_lowercase());
                origins.insert(url.origin().ascii_serialization());
            }
        }
        Security { hosts, origins, tls }
    }
}

/// The host name of a `Host` header value (`[::1]:8080` → `[::1]`, `Lab.example:80` → `lab.example`),
/// parsed as a URL's host and port (the `url` crate) and given back only if that is all the value
/// is: `[::1]evil.com`, a user part or a path is no host at all.
fn host_name(value: &str) -> Option<String> {
    let value = value.trim();
    let url = url::Url::parse(&format!("http://{value}/")).ok()?;
    let host = url.host_str()?.to_ascii_lowercase();
    let whole = match url.port() {
        Some(port) => format!("{host}:{port}"),
        None => host.clone(),
    };
    let plain = url.username().is_empty() && url.password().is_none() && url.path() == "/";
    // The URL drops a default port (`:80`) it was given.
    (plain && (value.eq_ignore_ascii_case(&whole) || value.eq_ignore_ascii_case(&format!("{host}:80")))).then_some(host)
}

fn is_websocket_upgrade(headers: &HeaderMap) -> bool {
    headers.get(header::UPGRADE).and_then(|v| v.to_str().ok()).is_some_and(|v| v.eq_ignore_ascii_case("websocket"))
}

/// Why a request's `Host` or `Origin` is refused, if it is.
pub fn transport_refusal(
    security: &Security,
    method: &Method,
    authority: Option<&str>,
    headers: &HeaderMap,
) -> Option<ApiError> {
    // HTTP/2 (over TLS) names the host in the `:authority` pseudo-header, which is the URI's.
    let host = headers.get(header::HOST).and_then(|v| v.to_str().ok()).or(authority);
    let Some(host) = host.map(host_name) else {
        return Some(ApiError::bad_request("the request has no Host header"));
    };
    match host {
        Some(host) if security.hosts.contains(&host) => {}
        Some(host) => {
            return Some(ApiError::Rejected {
                status: StatusCode::MISDIRECTED_REQUEST,
                detail: format!(
                    "Host {host:?} is not a name of this server (loopback names, and those of --public-url)"
                ),
            });
        }
        None => return Some(ApiError::bad_request("the Host header is not a host name with an optional port")),
    }
    let changes = !matches!(*method, Method::GET | Method::HEAD | Method::OPTIONS) || is_websocket_upgrade(headers);
    if !changes {
        return None;
    }
    if let Some(origin) = headers.get(header::ORIGIN) {
        let origin = origin.to_str().unwrap_or("(not text)").to_ascii_lowercase();
        if !security.origins.contains(&origin) {
            return Some(ApiError::Forbidden(format!(
                "cross-origin request refused: Origin {origin:?} is not this server's (see --public-url)"
            )));
        }
    } else if let Some(site) = headers.get("sec-fetch-site") {
        // No Origin: what the browser says of the request's site, when it says it. Only this origin
        // (`same-origin`) or the user (`none`: typed, bookmarked) may change anything; a sibling
        // site (`same-site`) is another origin too.
        let site = site.to_str().unwrap_or("(not text)").to_ascii_lowercase();
        if site != "same-origin" && site != "none" {
            return Some(ApiError::Forbidden(format!(
                "cross-site request refused: it has no Origin and Sec-Fetch-Site {site:?} (only same-origin \
                 requests may change anything)"
            )));
        }
    } else if let Some(referer) = headers.get(header::REFERER) {
        // Neither: the page the request came from, if the client names one, must be this server's.
        // A client that sends none of the three (a script with a token, curl) is not a browser on
        // another site.
        let origin = referer
            .to_str()
            .ok()
            .and_then(|r| url::Url::parse(r).ok())
            .map(|u| u.origin().ascii_serialization().to_ascii_lowercase());
        match origin {
            Some(origin) if security.origins.contains(&origin) => {}
            Some(origin) => {
                return Some(ApiError::Forbidden(format!(
                    "cross-origin request refused: it has no Origin and its Referer is from {origin:?}, not this \
                     server (see --public-url)"
                )));
            }
            None => {
                return Some(ApiError::Forbidden(
                    "cross-origin request refused: it has no Origin and its Referer is not a URL".into(),
                ));
            }
        }
    }
    None
}

/// Host and Origin checks, before anything else.
pub async fn transport_guard(State(state): State<AppState>, request: Request, next: Next) -> Response {
    let authority = request.uri().authority().map(|a| a.as_str());
    if let Some(refusal) = transport_refusal(&state.security, request.method(), authority, request.headers()) {
        return refusal.into_response();
    }
    next.run(request).await
}

/// The `Authorization: Bearer` token, if the header is there; a 401 if it is there but not that.
pub fn bearer_token(headers: &HeaderMap) -> Result<Option<&str>, ApiError> {
    let Some(authorization) = headers.get(header::AUTHORIZATION) else { return Ok(None) };
    authorization
        .to_str()
        .ok()
        .and_then(|v| v.strip_prefix("Bearer ").or_else(|| v.strip_prefix("bearer ")))
        .map(|t| Some(t.trim()))
        .ok_or_else(|| ApiError::Unauthorized("Authorization must be \"Bearer <token>\"".into()))
}

/// Who the request is from: a bearer token (a bad one is a 401 whatever else the request carries),
/// else the session's user, else nobody.
pub async fn principal_of(
    state: &AppState,
    headers: &HeaderMap,
    session: Option<&Session>,
) -> Result<Option<Principal>, ApiError> {
    if let Some(token) = bearer_token(headers)? {
        return state.accounts.token_principal(token).await.map(Some);
    }
    let Some(session) = session else { return Ok(None) };
    let user_id: Option<i64> =
        session.get(SESSION_USER_ID).await.map_err(|e| ApiError::Internal(anyhow::anyhow!("session store: {e}")))?;
    let Some(user_id) = user_id else { return Ok(None) };
    let principal = user_principal(state, user_id).await?;
    if principal.is_none() {
        // A disabled or deleted user's sessions end at their next request.
        let _ = session.flush().await;
    }
    Ok(principal)
}

/// The enabled user `user_id` as a principal; `None` if disabled or deleted.
async fn user_principal(state: &AppState, user_id: i64) -> Result<Option<Principal>, ApiError> {
    Ok(match state.accounts.user_by_id(user_id).await? {
        Some(user) if !user.disabled => Some(Principal {
            id: crate::auth::PrincipalId::User(user.id),
            name: user.name,
            role: user.role,
            via: Via::Session,
            token_id: None,
        }),
        _ => None,
    })
}

/// A socket's sign-in as it was shown when the socket opened (its headers and session), so that
/// the socket can be checked again when accounts change ([`crate::AppState::authority`]).
#[derive(Clone)]
pub struct Credentials {
    state: AppState,
    headers: HeaderMap,
    session: Option<Session>,
}

impl Credentials {
    pub fn new(state: &AppState, headers: HeaderMap, session: Option<Session>) -> Credentials {
        Credentials { state: state.clone(), headers, session }
    }

    /// Who the same sign-in is now. A session is read from the store again (the socket's copy is
    /// what it loaded when it opened): signed out, ended by a password change, or expired, it is
    /// nobody. The rescue server's sessions live in memory, in that copy.
    async fn principal_now(&self) -> Result<Option<Principal>, ApiError> {
        let stored = self.session.as_ref().and_then(Session::id);
        match stored {
            Some(id) if bearer_token(&self.headers)?.is_none() && !self.state.read_only => {
                match crate::auth::session_user_now(&self.state.archive.native, &id).await? {
                    Some(user_id) => user_principal(&self.state, user_id).await,
                    None => Ok(None),
                }
            }
            _ => principal_of(&self.state, &self.headers, self.session.as_ref()).await,
        }
    }

    /// Whether the same sign-in still gives at least `role` (a revoked token, a disabled or demoted
    /// user, an ended session: no).
    pub async fn still_gives(&self, role: crate::auth::Role) -> bool {
        matches!(self.principal_now().await, Ok(Some(p)) if p.role >= role)
    }

    /// The close frame that ends a socket whose sign-in no longer gives a viewer's rights, if it
    /// no longer does.
    pub async fn revoked(&self) -> Option<axum::extract::ws::Message> {
        use axum::extract::ws::{CloseFrame, Message, close_code};
        if self.still_gives(crate::auth::Role::Viewer).await {
            return None;
        }
        Some(Message::Close(Some(CloseFrame { code: close_code::POLICY, reason: "your sign-in was revoked".into() })))
    }

    /// Resolves, with the close frame to send, once the sign-in no longer holds: every socket
    /// (live, replay, Foxglove) waits on this beside its work and ends when it resolves.
    pub async fn revocation(&self) -> axum::extract::ws::Message {
        let mut changes = self.state.authority.subscribe();
        loop {
            if changes.changed().await.is_err() {
                // The server is going away; nothing will be revoked any more.
                std::future::pending::<()>().await;
            }
            if let Some(close) = self.revoked().await {
                return close;
            }
        }
    }
}

/// What a handler adds to its request's audit row (put in the response's extensions).
#[derive(Debug, Clone, Default)]
pub struct AuditNote {
    /// The actor when nobody is signed in yet (the name a sign-in tried).
    pub actor: Option<String>,
    /// A more precise action than the route's (`lease_takeover`).
    pub action: Option<&'static str>,
    /// What happened, in words (`took the lease from alice`).
    pub message: Option<String>,
    /// Nothing changed that a row would record (a console's heartbeat renewing the lease its user
    /// already holds): a success writes no row.
    pub unchanged: bool,
}

/// The rig a JSON body names at its top level (`"rig": "sim"`), if it does.
fn rig_named_by(body: &[u8]) -> Option<String> {
    let value: serde_json::Value = serde_json::from_slice(body).ok()?;
    value.get("rig")?.as_str().map(str::to_string)
}

fn remote_of(request: &Request) -> Option<String> {
    request.extensions().get::<ConnectInfo<SocketAddr>>().map(|c| c.0.ip().to_string())
}

/// The client's address, when the server knows it (not in in-process tests).
pub struct Remote(pub Option<String>);

impl<S: Send + Sync> axum::extract::FromRequestParts<S> for Remote {
    type Rejection = std::convert::Infallible;

    async fn from_request_parts(parts: &mut axum::http::request::Parts, _: &S) -> Result<Remote, Self::Rejection> {
        Ok(Remote(parts.extensions.get::<ConnectInfo<SocketAddr>>().map(|c| c.0.ip().to_string())))
    }
}

/// Authentication, authorization and the audit row of every `/api/v1` route.
pub async fn access_guard(
    State(state): State<AppState>,
    params: RawPathParams,
    request: Request,
    next: Next,
) -> Response {
    let method = request.method().as_str().to_string();
    let Some(matched) = request.extensions().get::<MatchedPath>().map(|m| m.as_str().to_string()) else {
        return next.run(request).await;
    };
    // HEAD is GET without the body (axum answers it wherever it answers GET).
    let rule_method = if method == "HEAD" { "GET" } else { method.as_str() };
    let Some(rule) = policy::rule_for(rule_method, &matched) else {
        // A method the path does not have: 405, said here so that nothing without a rule runs (the
        // policy test keeps every routed method covered).
        let allowed: Vec<&str> = policy::RULES.iter().filter(|r| r.path == matched).map(|r| r.method).collect();
        if allowed.is_empty() {
            return ApiError::Internal(anyhow::anyhow!("no access rule for {method} {matched}")).into_response();
        }
        let mut response = ApiError::Rejected {
            status: StatusCode::METHOD_NOT_ALLOWED,
            detail: format!("{matched} answers {}", allowed.join(", ")),
        }
        .into_response();
        if let Ok(value) = allowed.join(", ").parse() {
            response.headers_mut().insert(header::ALLOW, value);
        }
        return response;
    };
    let param = |name: &str| params.iter().find(|(k, _)| *k == name).map(|(_, v)| v.to_string());
    let command = param("command");
    let session = request.extensions().get::<Session>().cloned();
    let needed = rule.need.role(command.as_deref());
    let (principal, allowed) = match principal_of(&state, request.headers(), session.as_ref()).await {
        Err(refusal) => (None, Err(refusal)),
        Ok(principal) => {
            let allowed = match (&principal, needed) {
                (_, None) => Ok(()),
                (None, Some(_)) => Err(ApiError::Unauthorized(
                    "sign in, or send Authorization: Bearer <token> (muscle-lab token create)".into(),
                )),
                (Some(p), Some(needed)) if p.role >= needed => Ok(()),
                (Some(p), Some(needed)) => Err(ApiError::Forbidden(format!(
                    "{} is {} {}; {method} {matched} needs {}",
                    p.name,
                    article(p.role),
                    p.role.as_str(),
                    needed.as_str()
                ))),
            };
            (principal, allowed)
        }
    };
    // The read-only rescue server refuses every route that writes (exactly the audited ones, by the
    // policy's own test) before its handler runs; but signing in and out, whose sessions it keeps
    // in memory. Here, once, rather than in each handler.
    if state.read_only && rule.audit.is_some() && rule.path != "/api/v1/session" {
        if let Err(refusal) = allowed {
            return refusal.into_response();
        }
        return ApiError::ReadOnly(format!(
            "{method} {matched} is refused: this server is in read-only rescue mode (--read-only) and changes \
             nothing (no rigs, no runs, no accounts); it serves the archive's runs and downloads. Restore the \
             archive, then start the server without --read-only"
        ))
        .into_response();
    }
    let Some(action) = rule.audit else {
        return match allowed {
            Ok(()) => next.run(with_principal(request, principal)).await,
            Err(refusal) => refusal.into_response(),
        };
    };
    let action = if rule.need == Need::RigCommand { command.clone().unwrap_or_default() } else { action.to_string() };
    let remote = remote_of(&request);
    let path = request.uri().path().to_string();
    // The body, read here to log what was asked (the extractors' own limit is the same).
    let (parts, body) = request.into_parts();
    let bytes = match axum::body::to_bytes(body, crate::MAX_BODY_BYTES).await {
        Ok(bytes) => bytes,
        Err(_) => {
            let refusal = ApiError::Rejected {
                status: StatusCode::PAYLOAD_TOO_LARGE,
                detail: format!("the body is larger than {} bytes", crate::MAX_BODY_BYTES),
            };
            return refusal.into_response();
        }
    };
    let summary = audit::summarize_request(&bytes);
    let rig_in_body = param("rig").is_none().then(|| rig_named_by(&bytes)).flatten();
    let request = Request::from_parts(parts, Body::from(bytes));
    let response = match allowed {
        Ok(()) => next.run(with_principal(request, principal.clone())).await,
        Err(refusal) => refusal.into_response(),
    };
    let note = response.extensions().get::<AuditNote>().cloned().unwrap_or_default();
    let status = response.status();
    if note.unchanged && status.is_success() {
        return response;
    }
    // The reply's detail when it is a refusal or a failure (problem documents are small).
    let (response, message) = if status.is_client_error() || status.is_server_error() {
        let (parts, body) = response.into_parts();
        let bytes = axum::body::to_bytes(body, 64 * 1024).await.unwrap_or_default();
        let detail = serde_json::from_slice::<serde_json::Value>(&bytes)
            .ok()
            .and_then(|v| v.get("detail").and_then(|d| d.as_str()).map(str::to_string));
        (Response::from_parts(parts, Body::from(bytes)), detail)
    } else {
        (response, None)
    };
    let entry = Entry {
        actor: principal.as_ref().map(|p| p.name.clone()).or(note.actor),
        role: principal.as_ref().map(|p| p.role.as_str().to_string()),
        via: match &principal {
            Some(p) if p.via == Via::Token => "token",
            Some(_) => "session",
            None => "none",
        }
        .into(),
        remote,
        action: note.action.map(str::to_string).unwrap_or(action),
        // A launch or a batch names its rig in the body, not the path.
        rig: param("rig").or(rig_in_body),
        method: Some(method),
        path: Some(path),
        request: summary,
        status: status.as_u16(),
        message: note.message.or(message),
    };
    // The action happened (or was refused) already: an unwritable log must not change the answer,
    // but it must be seen (once a second at most: a flood on a full disk would flood the log).
    if state.read_only {
        // Nothing is written in rescue mode, the audit log included (only sign-ins and sign-outs get here).
        tracing::info!("read-only: {} (not in the audit log)", entry.brief());
    } else if principal.is_none() && status.is_client_error() {
        audit::record_unauthenticated(&state.archive.pool, &state.unauthenticated, &entry).await;
    } else if let Err(e) = audit::record(&state.archive.pool, &entry).await {
        crate::coalesce::error("writing the audit log failed", || format!("{e}; entry {}", entry.brief()));
    }
    response
}

fn article(role: Role) -> &'static str {
    if role == Role::Admin || role == Role::Operator { "an" } else { "a" }
}

fn with_principal(mut request: Request, principal: Option<Principal>) -> Request {
    if let Some(principal) = principal {
        request.extensions_mut().insert(principal);
    }
    request
}

/// The pages a visitor may see before signing in.
fn page_is_public(path: &str) -> bool {
    path == "/login"
        || path == "/sign-in"
        || path.starts_with("/assets/")
        || path.starts_with("/static/")
        || path.starts_with("/vendor/")
}

/// Sends a visitor who is not signed in to `/login?next=…`; puts the principal in the request for
/// the page's navigation bar.
pub async fn page_guard(State(state): State<AppState>, mut request: Request, next: Next) -> Response {
    if page_is_public(request.uri().path()) {
        return next.run(request).await;
    }
    let session = request.extensions().get::<Session>().cloned();
    match principal_of(&state, request.headers(), session.as_ref()).await {
        Ok(Some(principal)) => {
            request.extensions_mut().insert(principal);
            next.run(request).await
        }
        Ok(None) => {
            let next_path = request.uri().path_and_query().map(|p| p.as_str()).unwrap_or("/");
            let target = url::form_urlencoded::Serializer::new(String::new()).append_pair("next", next_path).finish();
            Redirect::to(&format!("/login?{target}")).into_response()
        }
        Err(e) => e.into_response(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(pairs: &[(&'static str, &'static str)]) -> HeaderMap {
        let mut map = HeaderMap::new();
        for (k, v) in pairs {
            map.insert(*k, v.parse().unwrap());
        }
        map
    }

    #[test]
    fn host_names_lose_their_port_and_case() {
        assert_eq!(host_name("LocalHost:8080").as_deref(), Some("localhost"));
        assert_eq!(host_name("[::1]:8080").as_deref(), Some("[::1]"));
        assert_eq!(host_name("127.0.0.1").as_deref(), Some("127.0.0.1"));
        // Not a host with a port: nothing to compare with this server's names.
        for bad in ["[::1]evil.com", "[::1]:8080evil", "localhost@evil.com", "user@localhost", "local host", ""] {
            assert_eq!(host_name(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn foreign_hosts_and_cross_site_writes_are_refused() {
        let url = url::Url::parse("https://lab.example.org").unwrap();
        let security = Security::new(8080, false, &[url]);
        let ok = headers(&[("host", "127.0.0.1:8080")]);
        assert!(transport_refusal(&security, &Method::POST, None, &ok).is_none(), "scripts send no Origin");
        assert!(transport_refusal(&security, &Method::GET, None, &headers(&[("host", "lab.example.org")])).is_none());
        let rebinding = headers(&[("host", "evil.example:8080")]);
        assert!(transport_refusal(&security, &Method::GET, None, &rebinding).is_some());
        let forged = headers(&[("host", "127.0.0.1:8080"), ("origin", "http://evil.example")]);
        assert!(transport_refusal(&security, &Method::POST, None, &forged).is_some());
        assert!(transport_refusal(&security, &Method::GET, None, &forged).is_none(), "reads are not state changes");
        let upgrade =
            headers(&[("host", "127.0.0.1:8080"), ("origin", "http://evil.example"), ("upgrade", "websocket")]);
        assert!(transport_refusal(&security, &Method::GET, None, &upgrade).is_some());
        let h2 = HeaderMap::new();
        assert!(transport_refusal(&security, &Method::GET, Some("localhost:8080"), &h2).is_none(), "HTTP/2");
        assert!(transport_refusal(&security, &Method::GET, Some("evil.example"), &h2).is_some(), "HTTP/2");
        let same = headers(&[("host", "localhost:8080"), ("origin", "http://localhost:8080")]);
        assert!(transport_refusal(&security, &Method::POST, None, &same).is_none());
        let public = headers(&[("host", "lab.example.org"), ("origin", "https://lab.example.org")]);
        assert!(transport_refusal(&security, &Method::POST, None, &public).is_none());
        let other_port = headers(&[("host", "localhost:8080"), ("origin", "http://localhost:3000")]);
        assert!(transport_refusal(&security, &Method::POST, None, &other_port).is_some());
    }

    #[test]
    fn without_origin_sec_fetch_site_then_referer_decide() {
        let url = url::Url::parse("https://lab.example.org").unwrap();
        let security = Security::new(8080, false, &[url]);
        let refused = |pairs: &[(&'static str, &'static str)], method: &Method| {
            let mut all = vec![("host", "localhost:8080")];
            all.extend_from_slice(pairs);
            transport_refusal(&security, method, None, &headers(&all))
        };
        // The browser's word on the site: only this origin, or the user, may change anything.
        for site in ["cross-site", "same-site", "Cross-Site", "something-new"] {
            let why = refused(&[("sec-fetch-site", site)], &Method::POST);
            assert!(matches!(&why, Some(ApiError::Forbidden(d)) if d.contains("Sec-Fetch-Site")), "{site}: {why:?}");
            assert!(refused(&[("sec-fetch-site", site)], &Method::GET).is_none(), "{site}: reads are not changes");
        }
        for site in ["same-origin", "none"] {
            assert!(refused(&[("sec-fetch-site", site)], &Method::POST).is_none(), "{site}");
        }
        // It outranks a Referer (which a page may strip or fake less well).
        let cross_site_with_our_referer = [("sec-fetch-site", "cross-site"), ("referer", "http://localhost:8080/")];
        assert!(refused(&cross_site_with_our_referer, &Method::POST).is_some());
        // Else the page it came from.
        for referer in
            ["http://evil.example/attack.html", "http://localhost:3000/", "https://localhost:8080/", "not a url"]
        {
            let why = refused(&[("referer", referer)], &Method::DELETE);
            assert!(matches!(&why, Some(ApiError::Forbidden(d)) if d.contains("Referer")), "{referer}: {why:?}");
            assert!(refused(&[("referer", referer)], &Method::GET).is_none(), "{referer}: reads are not changes");
        }
        for referer in
            ["http://localhost:8080/console?rig=sim", "http://127.0.0.1:8080/", "https://lab.example.org/runs/4"]
        {
            assert!(refused(&[("referer", referer)], &Method::POST).is_none(), "{referer}");
        }
        let upgrade = [("upgrade", "websocket"), ("referer", "http://evil.example/")];
        assert!(refused(&upgrade, &Method::GET).is_some(), "a WebSocket upgrade is checked as a change");
        // A script sends none of them: not refused.
        assert!(refused(&[], &Method::POST).is_none());
    }
}
