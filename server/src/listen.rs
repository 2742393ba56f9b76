//! The accept loop of the HTTP(S) listener, with every connection bounded, so that no client, and
//! no number of half-open sockets, can keep a technician's E-STOP from being served:
//!
//! - a request's headers must arrive within [`ConnLimits::header_read_timeout`] (also between the
//!   requests of a kept-alive connection: hyper's header-read timer restarts for each), and a TLS
//!   handshake within [`ConnLimits::handshake_timeout`];
//! - one client address holds at most [`ConnLimits::per_address`] connections at once;
//! - all together at most [`ConnLimits::max_connections`], set below the process's file-descriptor
//!   limit with a reserve for the archive, the cores' sockets and files, so `accept` never fails
//!   for want of descriptors; at that bound a new client takes the place of the oldest connection
//!   that has not yet sent a whole request.
//!
//! Connections are served by hyper-util's HTTP/1 + HTTP/2 builder (with upgrades, for WebSockets),
//! TLS by tokio-rustls with the `--tls-cert` configuration.

use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::Router;
use axum::extract::ConnectInfo;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use tokio::net::TcpListener;
use tower::ServiceExt;

/// What a connection may take.
#[derive(Debug, Clone, Copy)]
pub struct ConnLimits {
    pub header_read_timeout: Duration,
    pub handshake_timeout: Duration,
    pub per_address: usize,
    pub max_connections: usize,
}

/// Descriptors kept free of connections, for the archive, the cores' sockets, logs and files.
pub const FD_RESERVE: u64 = 256;
/// Connections one client address may hold at once by default (a browser opens about six, a
/// load test many more: `--max-connections-per-address`).
pub const DEFAULT_PER_ADDRESS: usize = 256;
/// Time a request's headers (or the next request's, on a kept-alive connection) may take.
pub const HEADER_READ_TIMEOUT: Duration = Duration::from_secs(10);

impl ConnLimits {
    /// The defaults, with the connection bound under this process's descriptor limit (raised to
    /// its hard limit first).
    pub fn for_this_process(per_address: usize) -> ConnLimits {
        ConnLimits {
            header_read_timeout: HEADER_READ_TIMEOUT,
            handshake_timeout: HEADER_READ_TIMEOUT,
            per_address,
            max_connections: max_connections_for(raise_fd_limit()),
        }
    }
}

/// The connection bound for a descriptor limit: the limit less [`FD_RESERVE`], at least 64.
pub fn max_connections_for(fd_limit: u64) -> usize {
    fd_limit.saturating_sub(FD_RESERVE).clamp(64, 1 << 20) as usize
}

/// Raises the soft `RLIMIT_NOFILE` to the hard one and returns the soft limit in force.
fn raise_fd_limit() -> u64 {
    let mut limit = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit/setrlimit with a valid pointer to a local.
    unsafe {
        if libc::getrlimit(libc::RLIMIT_NOFILE, &mut limit) != 0 {
            return 1024;
        }
        if limit.rlim_cur < limit.rlim_max {
            let raised = libc::rlimit { rlim_cur: limit.rlim_max, rlim_max: limit.rlim_max };
            if libc::setrlimit(libc::RLIMIT_NOFILE, &raised) == 0 {
                limit = raised;
            }
        }
    }
    limit.rlim_cur
}

/// One open connection, as the registry knows it.
#[derive(Clone)]
struct Open {
    address: IpAddr,
    accepted: Instant,
    /// Set once a whole request has arrived (the connection is no longer half-open).
    served: Arc<AtomicBool>,
    close: Arc<tokio::sync::Notify>,
}

/// The open connections, by id, and how many each address holds.
#[derive(Default)]
struct Registry {
    open: HashMap<u64, Open>,
    per_address: HashMap<IpAddr, usize>,
}

/// Why a connection was not taken.
#[derive(Debug, PartialEq, Eq)]
enum Refused {
    PerAddress,
    Full,
}

impl Registry {
    /// Takes a connection from `address` (evicting the oldest half-open one at the bound), or
    /// says why not.
    fn admit(&mut self, id: u64, address: IpAddr, limits: &ConnLimits, now: Instant) -> Result<Open, Refused> {
        if self.per_address.get(&address).copied().unwrap_or(0) >= limits.per_address {
            return Err(Refused::PerAddress);
        }
        if self.open.len() >= limits.max_connections {
            let oldest_half_open = self
                .open
                .iter()
                .filter(|(_, o)| !o.served.load(Ordering::Acquire))
                .min_by_key(|(_, o)| o.accepted)
                .map(|(id, _)| *id);
            let Some(evicted) = oldest_half_open else { return Err(Refused::Full) };
            if let Some(open) = self.remove(evicted) {
                open.close.notify_one();
            }
        }
        let open = Open {
            address,
            accepted: now,
            served: Arc::new(AtomicBool::new(false)),
            close: Arc::new(tokio::sync::Notify::new()),
        };
        *self.per_address.entry(address).or_default() += 1;
        self.open.insert(id, open.clone());
        Ok(open)
    }

    fn remove(&mut self, id: u64) -> Option<Open> {
        let open = self.open.remove(&id)?;
        if let Some(count) = self.per_address.get_mut(&open.address) {
            *count -= 1;
            if *count == 0 {
                self.per_address.remove(&open.address);
            }
        }
        Some(open)
    }
}

/// Removes its connection from the registry when the connection's task ends, however it ends.
struct Registered {
    id: u64,
    registry: Arc<Mutex<Registry>>,
}

impl Drop for Registered {
    fn drop(&mut self) {
        self.registry.lock().unwrap_or_else(|e| e.into_inner()).remove(self.id);
    }
}

/// Serves `router` on `listener` for ever (TLS with `tls`), each connection within `limits`.
pub async fn serve(
    listener: TcpListener,
    router: Router,
    tls: Option<axum_server::tls_rustls::RustlsConfig>,
    limits: ConnLimits,
) -> anyhow::Result<()> {
    let registry: Arc<Mutex<Registry>> = Arc::default();
    let next_id = AtomicU64::new(1);
    let tls = tls.map(|config| tokio_rustls::TlsAcceptor::from(config.get_inner()));
    loop {
        let (stream, remote) = match listener.accept().await {
            Ok(accepted) => accepted,
            Err(e) => {
                // Out of descriptors or a connection reset before it was taken: wait, go on.
                crate::coalesce::error("accepting a connection failed", || e.to_string());
                tokio::time::sleep(Duration::from_millis(50)).await;
                continue;
            }
        };
        let id = next_id.fetch_add(1, Ordering::Relaxed);
        let admitted =
            registry.lock().unwrap_or_else(|e| e.into_inner()).admit(id, remote.ip(), &limits, Instant::now());
        let open = match admitted {
            Ok(open) => open,
            Err(why) => {
                crate::coalesce::error("refusing a connection", || match why {
                    Refused::PerAddress => format!("{} holds {} connections already", remote.ip(), limits.per_address),
                    Refused::Full => format!("{} connections are open and none is half-open", limits.max_connections),
                });
                drop(stream);
                continue;
            }
        };
        let registered = Registered { id, registry: registry.clone() };
        let (router, tls) = (router.clone(), tls.clone());
        tokio::spawn(async move {
            let _registered = registered;
            let _ = stream.set_nodelay(true);
            let served = serve_connection(stream, remote, router, tls, limits, open.served.clone());
            tokio::select! {
                () = served => {}
                () = open.close.notified() => {}
            }
        });
    }
}

/// One connection: the TLS handshake (if any) within its timeout, then HTTP/1 or HTTP/2.
async fn serve_connection(
    stream: tokio::net::TcpStream,
    remote: SocketAddr,
    router: Router,
    tls: Option<tokio_rustls::TlsAcceptor>,
    limits: ConnLimits,
    served: Arc<AtomicBool>,
) {
    let service = router.map_request(move |mut request: hyper::Request<hyper::body::Incoming>| {
        served.store(true, Ordering::Release);
        request.extensions_mut().insert(ConnectInfo(remote));
        request.map(axum::body::Body::new)
    });
    let service = hyper_util::service::TowerToHyperService::new(service);
    let mut builder = hyper_util::server::conn::auto::Builder::new(TokioExecutor::new());
    builder.http1().timer(TokioTimer::new()).header_read_timeout(limits.header_read_timeout);
    builder.http2().timer(TokioTimer::new()).keep_alive_interval(Some(Duration::from_secs(20)));
    match tls {
        Some(acceptor) => {
            let Ok(Ok(stream)) = tokio::time::timeout(limits.handshake_timeout, acceptor.accept(stream)).await else {
                return;
            };
            let _ = builder.serve_connection_with_upgrades(TokioIo::new(stream), service).await;
        }
        None => {
            let _ = builder.serve_connection_with_upgrades(TokioIo::new(stream), service).await;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits(per_address: usize, max_connections: usize) -> ConnLimits {
        ConnLimits {
            header_read_timeout: HEADER_READ_TIMEOUT,
            handshake_timeout: HEADER_READ_TIMEOUT,
            per_address,
            max_connections,
        }
    }

    #[test]
    fn an_address_is_capped_and_at_the_bound_a_newcomer_takes_the_oldest_half_open_place() {
        let mut registry = Registry::default();
        let (a, b, c): (IpAddr, IpAddr, IpAddr) =
            ("10.0.0.1".parse().unwrap(), "10.0.0.2".parse().unwrap(), "10.0.0.3".parse().unwrap());
        let t0 = Instant::now();
        let limits = limits(2, 4);
        let first = registry.admit(1, a, &limits, t0).unwrap();
        registry.admit(2, a, &limits, t0 + Duration::from_millis(1)).unwrap();
        assert_eq!(registry.admit(3, a, &limits, t0).err(), Some(Refused::PerAddress));
        let served = registry.admit(4, b, &limits, t0 + Duration::from_millis(2)).unwrap();
        served.served.store(true, Ordering::Release);
        registry.admit(5, b, &limits, t0 + Duration::from_millis(3)).unwrap();
        // Full: c takes the place of the oldest half-open connection (1), which is told to close.
        let _ = registry.admit(6, c, &limits, t0 + Duration::from_millis(4)).unwrap();
        assert!(!registry.open.contains_key(&1) && registry.open.len() == 4);
        assert_eq!(registry.per_address[&a], 1);
        drop(first);
        // When every connection has been served, a newcomer is refused.
        for open in registry.open.values() {
            open.served.store(true, Ordering::Release);
        }
        assert_eq!(registry.admit(7, c, &limits, t0).err(), Some(Refused::Full));
        registry.remove(4);
        assert!(registry.admit(8, c, &limits, t0).is_ok(), "a place freed is taken");
    }

    #[test]
    fn the_bound_leaves_the_reserve_free() {
        assert_eq!(max_connections_for(1024), 768);
        assert_eq!(max_connections_for(100), 64);
    }
}
