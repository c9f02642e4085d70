//! Connections: accepting TCP (and, if configured, Unix socket) clients, bounding how long each
//! may take and how many may be open at once, and draining them at shutdown.
//!
//! Each accepted connection is served by hyper's HTTP/1 connection with its header-read timeout
//! (`server.header_read_timeout_s`); requests run under tower-http's timeout
//! (`server.request_timeout_s`, answered 408) except those with their own bound
//! ([`is_exempt_from_request_timeout`]); a watchdog closes a connection that has
//! neither a request in progress nor a byte received for `server.idle_timeout_s`.
//!
//! The cap (`server.max_connections`) is kept well below the file limit, so the daemon never
//! runs out of descriptors and the kernel keeps handing it new connections. When a connection
//! arrives at the cap, the oldest connection with no request in progress (a silent client, a
//! slow-loris header, a kept-alive idle one) is closed to make room: a client that merely holds
//! connections can never keep SAFETY STOP or a probe out. Only when every open connection is
//! busy answering a request (event streams, mostly) are up to [`RESERVED_CONNECTIONS`] more
//! admitted, and those serve only SAFETY STOP, health and readiness (others get 503); beyond that
//! a new connection is closed at once.

use super::problem::{PROBLEM_CONTENT_TYPE, PROBLEM_TYPE_PREFIX};
use super::{AppState, DaemonError};
use axum::body::Body;
use axum::http::{header, HeaderValue, Method, Request, Response, StatusCode};
use std::collections::BTreeMap;
use std::convert::Infallible;
use std::future::Future;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tower::ServiceExt as _;

/// Connections admitted beyond the cap when every open one is busy; they serve only
/// [`is_priority`] requests.
pub const RESERVED_CONNECTIONS: usize = 16;

/// File descriptors kept free for everything but client connections: the listeners, the
/// catalogue, run files being written, device handles, the tracing output.
pub const FD_HEADROOM: u64 = 128;

/// How long shutdown waits for connections to finish their last response once the rig is safe.
pub const DRAIN_WAIT: Duration = Duration::from_secs(10);

/// Pause after `accept` failed for want of descriptors, so the loop does not spin.
const ACCEPT_BACKOFF: Duration = Duration::from_millis(50);

/// Who is on the other end of a request's connection (`IP:port`, or `unix`), as a request
/// extension for the log lines of refused requests.
#[derive(Debug, Clone)]
pub struct Peer(pub String);

/// Whether a request is one that must get through even when the daemon is full: SAFETY STOP,
/// liveness and readiness.
pub fn is_priority(method: &Method, path: &str) -> bool {
    match path {
        "/v1/safety/stop" => method == Method::POST,
        "/v1/health" | "/v1/ready" => method == Method::GET || method == Method::HEAD,
        _ => false,
    }
}

/// Whether a request is exempt from `server.request_timeout_s` because it has its own bound and
/// cutting it short would do harm: an event stream lasts as long as its run; SAFETY STOP waits
/// (at most 10 s) for the rig to be safe, and dropping it could cut its direct make-safe short;
/// a calibration runs its whole sequence within its own deadline (up to an hour).
pub fn is_exempt_from_request_timeout(method: &Method, path: &str) -> bool {
    is_event_stream(path)
        || (method == Method::POST && matches!(path, "/v1/safety/stop" | "/v1/calibrations"))
}

/// Whether a request opens an event stream (`GET /v1/runs/{id}/events`).
pub fn is_event_stream(path: &str) -> bool {
    path.strip_prefix("/v1/runs/")
        .and_then(|rest| rest.strip_suffix("/events"))
        .is_some_and(|id| !id.is_empty() && !id.contains('/'))
}

/// The file limit as checked at start.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FileLimit {
    /// Soft limit now (after raising it if that was needed and allowed); `None`: unlimited.
    pub soft: Option<u64>,
    /// Descriptors the connection cap needs, headroom included.
    pub needed: u64,
}

/// Checks that the soft file limit (RLIMIT_NOFILE) leaves room for `max_connections` plus the
/// reserve and [`FD_HEADROOM`]; raises the soft limit towards the hard one if that is enough.
/// Below it, a burst of clients would exhaust descriptors before the cap is reached, which is
/// the failure the cap exists to prevent, so this is an error rather than a warning.
#[cfg(unix)]
pub fn check_file_limit(max_connections: usize) -> Result<FileLimit, DaemonError> {
    use rustix::process::{getrlimit, setrlimit, Resource, Rlimit};
    let needed = u64::try_from(max_connections + RESERVED_CONNECTIONS)
        .unwrap_or(u64::MAX)
        .saturating_add(FD_HEADROOM);
    let now = getrlimit(Resource::Nofile);
    let Some(soft) = now.current else {
        return Ok(FileLimit { soft: None, needed });
    };
    if soft >= needed {
        return Ok(FileLimit {
            soft: Some(soft),
            needed,
        });
    }
    let hard_allows = now.maximum.is_none_or(|h| h >= needed);
    if hard_allows
        && setrlimit(
            Resource::Nofile,
            Rlimit {
                current: Some(needed),
                maximum: now.maximum,
            },
        )
        .is_ok()
    {
        tracing::info!(
            from = soft,
            to = needed,
            "raised the soft file limit for server.max_connections"
        );
        return Ok(FileLimit {
            soft: Some(needed),
            needed,
        });
    }
    Err(DaemonError::FileLimit {
        soft,
        hard: now.maximum,
        needed,
        max_connections,
    })
}

/// Elsewhere there is no RLIMIT_NOFILE to check.
#[cfg(not(unix))]
pub fn check_file_limit(max_connections: usize) -> Result<FileLimit, DaemonError> {
    let needed = u64::try_from(max_connections + RESERVED_CONNECTIONS)
        .unwrap_or(u64::MAX)
        .saturating_add(FD_HEADROOM);
    Ok(FileLimit { soft: None, needed })
}

/// One open connection as the admission and the watchdog see it.
#[derive(Debug)]
struct Conn {
    /// Requests being answered (until their response body is finished).
    in_flight: AtomicUsize,
    /// A byte arrived since the connection last went idle.
    read_since_idle: AtomicBool,
    /// When it last went idle, ms after [`Registry::epoch`].
    idle_since_ms: AtomicU64,
    /// Cancelled to close the connection now (eviction).
    close: CancellationToken,
    /// Admitted into the reserve: serves only priority requests.
    priority_only: bool,
}

impl Conn {
    fn is_idle(&self) -> bool {
        self.in_flight.load(Ordering::Acquire) == 0
    }
}

/// Every open connection, oldest first (ids increase with accept order).
struct Registry {
    epoch: Instant,
    cap: usize,
    next_id: AtomicU64,
    conns: Mutex<BTreeMap<u64, Arc<Conn>>>,
    metrics: Arc<super::metrics::Metrics>,
}

impl Registry {
    fn lock(&self) -> std::sync::MutexGuard<'_, BTreeMap<u64, Arc<Conn>>> {
        match self.conns.lock() {
            Ok(m) => m,
            Err(p) => p.into_inner(),
        }
    }

    fn now_ms(&self) -> u64 {
        u64::try_from(self.epoch.elapsed().as_millis()).unwrap_or(u64::MAX)
    }

    /// Admits a new connection, making room at the cap as the module describes; `None`: closed
    /// at once.
    fn admit(&self) -> Option<(u64, Arc<Conn>)> {
        let mut conns = self.lock();
        let mut priority_only = false;
        if conns.len() >= self.cap {
            let victim = conns
                .iter()
                .find(|(_, c)| c.is_idle() && !c.close.is_cancelled())
                .map(|(id, _)| *id);
            match victim {
                Some(id) => {
                    if let Some(c) = conns.remove(&id) {
                        c.close.cancel();
                    }
                    self.metrics.connection_closed("evicted");
                }
                None if conns.len() >= self.cap + RESERVED_CONNECTIONS => {
                    self.metrics.connection_closed("over-capacity");
                    return None;
                }
                None => priority_only = true,
            }
        }
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let conn = Arc::new(Conn {
            in_flight: AtomicUsize::new(0),
            read_since_idle: AtomicBool::new(false),
            idle_since_ms: AtomicU64::new(self.now_ms()),
            close: CancellationToken::new(),
            priority_only,
        });
        conns.insert(id, conn.clone());
        self.metrics
            .connections_open
            .set(i64::try_from(conns.len()).unwrap_or(i64::MAX));
        Some((id, conn))
    }

    fn remove(&self, id: u64) {
        let mut conns = self.lock();
        conns.remove(&id);
        self.metrics
            .connections_open
            .set(i64::try_from(conns.len()).unwrap_or(i64::MAX));
    }
}

/// Marks a request in progress on its connection until dropped with the response body, when the
/// connection goes idle again.
struct InFlight {
    conn: Arc<Conn>,
    registry: Arc<Registry>,
}

impl InFlight {
    fn enter(conn: Arc<Conn>, registry: Arc<Registry>) -> Self {
        conn.in_flight.fetch_add(1, Ordering::AcqRel);
        Self { conn, registry }
    }
}

impl Drop for InFlight {
    fn drop(&mut self) {
        if self.conn.in_flight.fetch_sub(1, Ordering::AcqRel) == 1 {
            self.conn
                .idle_since_ms
                .store(self.registry.now_ms(), Ordering::Release);
            self.conn.read_since_idle.store(false, Ordering::Release);
        }
    }
}

/// A response body that keeps its request counted as in progress until it is finished or
/// dropped; size and end are passed through, so `Content-Length` stays as it was.
struct TrackedBody {
    inner: Body,
    _in_flight: InFlight,
}

impl http_body::Body for TrackedBody {
    type Data = axum::body::Bytes;
    type Error = axum::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        Pin::new(&mut self.get_mut().inner).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// A connection's byte stream that notes when bytes arrive, so the watchdog can tell a silent
/// connection from one sending a request slowly (the header timeout's business).
struct TrackedIo<S> {
    inner: S,
    conn: Arc<Conn>,
}

impl<S: AsyncRead + Unpin> AsyncRead for TrackedIo<S> {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let this = self.get_mut();
        let before = buf.filled().len();
        let polled = Pin::new(&mut this.inner).poll_read(cx, buf);
        if matches!(polled, Poll::Ready(Ok(()))) && buf.filled().len() > before {
            this.conn.read_since_idle.store(true, Ordering::Release);
        }
        polled
    }
}

impl<S: AsyncWrite + Unpin> AsyncWrite for TrackedIo<S> {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.get_mut().inner).poll_write(cx, buf)
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.get_mut().inner).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.get_mut().inner).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.get_mut().inner).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
}

/// What every connection task shares.
struct Shared {
    router: axum::Router,
    timed: tower_http::timeout::Timeout<axum::Router>,
    registry: Arc<Registry>,
    header_read_timeout: Duration,
    idle_timeout: Duration,
}

/// A problem+json answer made here, below the router (the same shape as [`super::Problem`]).
fn problem_response(status: StatusCode, kind: &str, title: &str, detail: String) -> Response<Body> {
    let problem = serde_json::json!({
        "type": format!("{PROBLEM_TYPE_PREFIX}{kind}"),
        "title": title,
        "status": status.as_u16(),
        "detail": detail,
    });
    let mut r = Response::new(Body::from(problem.to_string()));
    *r.status_mut() = status;
    r.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static(PROBLEM_CONTENT_TYPE),
    );
    r
}

async fn handle(
    shared: Arc<Shared>,
    conn: Arc<Conn>,
    peer: Arc<str>,
    req: Request<hyper::body::Incoming>,
) -> Result<Response<Body>, Infallible> {
    let in_flight = InFlight::enter(conn.clone(), shared.registry.clone());
    let mut req = req.map(Body::new);
    req.extensions_mut().insert(Peer(peer.to_string()));
    let path = req.uri().path().to_owned();
    let response = if conn.priority_only && !is_priority(req.method(), &path) {
        let mut r = problem_response(
            StatusCode::SERVICE_UNAVAILABLE,
            "connections-exhausted",
            "Too many connections",
            "every connection slot is busy; only SAFETY STOP, health and readiness are served on this connection".into(),
        );
        r.headers_mut()
            .insert(header::CONNECTION, HeaderValue::from_static("close"));
        r
    } else if is_exempt_from_request_timeout(req.method(), &path) {
        match shared.router.clone().oneshot(req).await {
            Ok(r) => r,
            Err(never) => match never {},
        }
    } else {
        let r = match shared.timed.clone().oneshot(req).await {
            Ok(r) => r,
            Err(never) => match never {},
        };
        // tower-http answers a timeout with an empty 408; every error here is problem+json.
        if r.status() == StatusCode::REQUEST_TIMEOUT
            && !r.headers().contains_key(header::CONTENT_TYPE)
        {
            problem_response(
                StatusCode::REQUEST_TIMEOUT,
                "request-timeout",
                "Request timeout",
                "the request was not answered within server.request_timeout_s".into(),
            )
        } else {
            r
        }
    };
    Ok(response.map(|inner| {
        Body::new(TrackedBody {
            inner,
            _in_flight: in_flight,
        })
    }))
}

/// Completes once `conn` has had no request in progress and no byte received for `idle`.
async fn idle_expired(conn: &Conn, registry: &Registry, idle: Duration) {
    loop {
        let since =
            registry.epoch + Duration::from_millis(conn.idle_since_ms.load(Ordering::Acquire));
        let deadline = since + idle;
        let quiet = conn.is_idle() && !conn.read_since_idle.load(Ordering::Acquire);
        let now = Instant::now();
        if quiet && now >= deadline {
            return;
        }
        let wake = if quiet { deadline } else { now + idle };
        tokio::time::sleep_until(wake.into()).await;
    }
}

async fn serve_connection<S>(
    stream: S,
    peer: Arc<str>,
    id: u64,
    conn: Arc<Conn>,
    shared: Arc<Shared>,
    draining: CancellationToken,
) where
    S: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    let io = hyper_util::rt::TokioIo::new(TrackedIo {
        inner: stream,
        conn: conn.clone(),
    });
    let service = {
        let shared = shared.clone();
        let conn = conn.clone();
        hyper::service::service_fn(move |req| {
            handle(shared.clone(), conn.clone(), peer.clone(), req)
        })
    };
    let mut builder = hyper::server::conn::http1::Builder::new();
    builder
        .timer(hyper_util::rt::TokioTimer::new())
        .header_read_timeout(shared.header_read_timeout);
    let served = builder.serve_connection(io, service);
    tokio::pin!(served);
    let mut shutting_down = false;
    loop {
        tokio::select! {
            result = served.as_mut() => {
                if let Err(e) = result {
                    tracing::debug!("connection ended: {e}");
                }
                break;
            }
            () = conn.close.cancelled() => break,
            () = idle_expired(&conn, &shared.registry, shared.idle_timeout) => {
                shared.registry.metrics.connection_closed("idle-timeout");
                break;
            }
            () = draining.cancelled(), if !shutting_down => {
                served.as_mut().graceful_shutdown();
                shutting_down = true;
            }
        }
    }
    shared.registry.remove(id);
}

/// Whether an `accept` error means this process (or the system) is out of descriptors.
fn out_of_descriptors(e: &std::io::Error) -> bool {
    let raw = e.raw_os_error();
    raw == Some(rustix::io::Errno::MFILE.raw_os_error())
        || raw == Some(rustix::io::Errno::NFILE.raw_os_error())
}

/// A Unix socket listener and its path (removed at shutdown).
#[cfg(unix)]
pub struct UnixSocket {
    listener: tokio::net::UnixListener,
    path: PathBuf,
}

#[cfg(unix)]
impl UnixSocket {
    /// Binds `path`, replacing a stale socket a previous process left (never another kind of
    /// file).
    pub fn bind(path: &Path) -> Result<Self, DaemonError> {
        use std::os::unix::fs::FileTypeExt as _;
        let bind_error = |message: String| DaemonError::Bind {
            addr: path.display().to_string(),
            message,
        };
        match std::fs::symlink_metadata(path) {
            Ok(m) if m.file_type().is_socket() => {
                std::fs::remove_file(path).map_err(|e| bind_error(e.to_string()))?;
            }
            Ok(_) => {
                return Err(bind_error(
                    "exists and is not a socket; refusing to replace it".into(),
                ))
            }
            Err(_) => {}
        }
        let listener =
            tokio::net::UnixListener::bind(path).map_err(|e| bind_error(e.to_string()))?;
        Ok(Self {
            listener,
            path: path.to_path_buf(),
        })
    }
}

#[cfg(unix)]
impl Drop for UnixSocket {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

enum Accepted {
    Tcp(std::io::Result<(tokio::net::TcpStream, std::net::SocketAddr)>),
    #[cfg(unix)]
    Unix(std::io::Result<tokio::net::UnixStream>),
    Stop,
}

/// Serves `router` on `tcp` (and `unix`) under `state`'s `[server]` limits until `stopping`
/// completes, then lets connections finish (bounded by [`DRAIN_WAIT`]).
pub(crate) async fn serve(
    tcp: TcpListener,
    #[cfg(unix)] unix: Option<UnixSocket>,
    state: &AppState,
    router: axum::Router,
    stopping: impl Future<Output = ()> + Send,
) -> Result<(), DaemonError> {
    let server = &state.config().server;
    let limit = check_file_limit(server.max_connections)?;
    tracing::info!(
        max_connections = server.max_connections,
        reserved = RESERVED_CONNECTIONS,
        file_limit = ?limit.soft,
        header_read_timeout_s = server.header_read_timeout_s,
        request_timeout_s = server.request_timeout_s,
        idle_timeout_s = server.idle_timeout_s,
        "connection limits"
    );
    let timed = tower_http::timeout::Timeout::with_status_code(
        router.clone(),
        StatusCode::REQUEST_TIMEOUT,
        server.request_timeout(),
    );
    let shared = Arc::new(Shared {
        router,
        timed,
        registry: Arc::new(Registry {
            epoch: Instant::now(),
            cap: server.max_connections,
            next_id: AtomicU64::new(0),
            conns: Mutex::new(BTreeMap::new()),
            metrics: state.metrics().clone(),
        }),
        header_read_timeout: server.header_read_timeout(),
        idle_timeout: server.idle_timeout(),
    });
    let draining = CancellationToken::new();
    let mut tasks = tokio::task::JoinSet::new();
    let mut last_exhaustion_log: Option<Instant> = None;
    tokio::pin!(stopping);
    loop {
        while tasks.try_join_next().is_some() {}
        #[cfg(unix)]
        let accepted = tokio::select! {
            r = tcp.accept() => Accepted::Tcp(r),
            r = async {
                match &unix {
                    Some(u) => u.listener.accept().await.map(|(s, _)| s),
                    None => std::future::pending().await,
                }
            } => Accepted::Unix(r),
            () = &mut stopping => Accepted::Stop,
        };
        #[cfg(not(unix))]
        let accepted = tokio::select! {
            r = tcp.accept() => Accepted::Tcp(r),
            () = &mut stopping => Accepted::Stop,
        };
        let error = match accepted {
            Accepted::Stop => break,
            Accepted::Tcp(Ok((stream, addr))) => {
                let _ = stream.set_nodelay(true);
                if let Some((id, conn)) = shared.registry.admit() {
                    tasks.spawn(serve_connection(
                        stream,
                        Arc::from(addr.to_string()),
                        id,
                        conn,
                        shared.clone(),
                        draining.clone(),
                    ));
                }
                continue;
            }
            #[cfg(unix)]
            Accepted::Unix(Ok(stream)) => {
                if let Some((id, conn)) = shared.registry.admit() {
                    tasks.spawn(serve_connection(
                        stream,
                        Arc::from("unix"),
                        id,
                        conn,
                        shared.clone(),
                        draining.clone(),
                    ));
                }
                continue;
            }
            Accepted::Tcp(Err(e)) => e,
            #[cfg(unix)]
            Accepted::Unix(Err(e)) => e,
        };
        if out_of_descriptors(&error) {
            if last_exhaustion_log.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
                tracing::warn!("cannot accept connections: {error} (raise LimitNOFILE or lower server.max_connections)");
                last_exhaustion_log = Some(Instant::now());
            }
            tokio::time::sleep(ACCEPT_BACKOFF).await;
        } else {
            // A client that gave up before its connection was accepted, and the like.
            tracing::debug!("accept failed: {error}");
        }
    }
    drop(tcp);
    #[cfg(unix)]
    drop(unix);
    draining.cancel();
    let drained = tokio::time::timeout(DRAIN_WAIT, async {
        while tasks.join_next().await.is_some() {}
    })
    .await;
    if drained.is_err() {
        tracing::warn!(
            left = tasks.len(),
            "connections still open {} s after shutdown: closing them",
            DRAIN_WAIT.as_secs()
        );
        tasks.shutdown().await;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn priority_requests_are_safety_stop_health_and_ready() {
        assert!(is_priority(&Method::POST, "/v1/safety/stop"));
        assert!(is_priority(&Method::GET, "/v1/health"));
        assert!(is_priority(&Method::HEAD, "/v1/ready"));
        assert!(!is_priority(&Method::GET, "/v1/safety/stop"));
        assert!(!is_priority(&Method::POST, "/v1/runs"));
        assert!(!is_priority(&Method::GET, "/v1/health/x"));
    }

    #[test]
    fn event_streams_are_recognised_by_their_route() {
        assert!(is_event_stream("/v1/runs/run-1/events"));
        assert!(!is_event_stream("/v1/runs//events"));
        assert!(!is_event_stream("/v1/runs/a/b/events"));
        assert!(!is_event_stream("/v1/runs/run-1/summary.json"));
        assert!(is_exempt_from_request_timeout(
            &Method::POST,
            "/v1/safety/stop"
        ));
        assert!(is_exempt_from_request_timeout(
            &Method::POST,
            "/v1/calibrations"
        ));
        assert!(!is_exempt_from_request_timeout(
            &Method::GET,
            "/v1/calibrations"
        ));
        assert!(!is_exempt_from_request_timeout(&Method::POST, "/v1/runs"));
    }

    fn registry(cap: usize) -> Registry {
        Registry {
            epoch: Instant::now(),
            cap,
            next_id: AtomicU64::new(0),
            conns: Mutex::new(BTreeMap::new()),
            metrics: Arc::new(super::super::metrics::Metrics::default()),
        }
    }

    #[test]
    fn at_the_cap_the_oldest_idle_connection_is_closed() {
        let r = registry(2);
        let (_, first) = r.admit().expect("room");
        let (_, second) = r.admit().expect("room");
        // The first is busy answering a request; the second is idle, so it makes room.
        first.in_flight.store(1, Ordering::Release);
        let (_, third) = r.admit().expect("evicts");
        assert!(!first.close.is_cancelled());
        assert!(second.close.is_cancelled());
        assert!(!third.priority_only);
        // All busy: the reserve admits priority-only connections, then nothing.
        third.in_flight.store(1, Ordering::Release);
        for _ in 0..RESERVED_CONNECTIONS {
            let (_, c) = r.admit().expect("reserve");
            assert!(c.priority_only);
            c.in_flight.store(1, Ordering::Release);
        }
        assert!(r.admit().is_none());
    }
}
