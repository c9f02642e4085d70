//! The acquisition daemon behind `r3dcgi serve`: a REST service (axum on tokio) over the rig.
//!
//! [`api::router`] builds the whole HTTP surface from an [`AppState`], so tests drive it
//! in-process; [`serve`] binds, serves and shuts down gracefully. Configuration is in [`config`],
//! access control in [`auth`], the error bodies in [`problem`], runs in [`runs`] and their
//! endpoints in [`runs_api`], real devices in [`hardware`], metrics in [`metrics`], the latched unsafe state in
//! [`safety`].

pub mod api;
pub mod auth;
pub mod calibrations_api;
pub mod config;
pub mod conn;
pub mod events;
pub mod hardware;
pub mod limits;
pub mod metrics;
pub mod problem;
pub mod query;
pub mod retention;
pub mod runs;
pub mod runs_api;
pub mod safety;

pub use api::{router, ApiDoc};
pub use config::{BackendChoice, Config, ConfigError, Overrides};
pub use problem::{ApiError, Problem};

use std::future::Future;
use std::sync::Arc;
use std::time::Instant;
use tokio::net::TcpListener;

/// What every handler shares: the validated config, the run manager, the metrics and the
/// process's start time. Cheap to clone (one `Arc`), as axum clones state per request.
#[derive(Debug, Clone)]
pub struct AppState {
    inner: Arc<Inner>,
}

#[derive(Debug)]
struct Inner {
    /// The rig's lock, held for the daemon's life on the hardware backend.
    _rig_lock: Option<crate::rig_open::RigLock>,
    config: Config,
    started: Instant,
    runs: runs::RunManager,
    metrics: Arc<metrics::Metrics>,
    auth_log: auth::FailureLog,
}

impl AppState {
    /// State for a config that has already passed [`Config::validate`]: creates the data
    /// directory, opens the catalogue (recovering runs a crashed process left) and, on the
    /// hardware backend, starts connecting the devices. Needs a tokio runtime.
    pub fn open(config: Config) -> Result<Self, DaemonError> {
        Self::open_with_devices(config, None)
    }

    /// [`AppState::open`] with the hardware backend's devices already started, e.g. with the
    /// D4100 reached through the emulator's USB transport in tests
    /// ([`hardware::HardwareDevices::start_with_dmd_opener`]); `None` starts them from the
    /// config's selectors as `open` does.
    pub fn open_with_devices(
        config: Config,
        devices: Option<hardware::HardwareDevices>,
    ) -> Result<Self, DaemonError> {
        std::fs::create_dir_all(&config.data_dir).map_err(|e| DaemonError::DataDir {
            path: config.data_dir.display().to_string(),
            message: e.to_string(),
        })?;
        check_writable(&config.data_dir)?;
        // The real devices have one owner: a second daemon, or `r3dcgi acquire`, is refused.
        let rig_lock = if config.backend == BackendChoice::Hardware {
            Some(
                crate::rig_open::lock_rig(&config.data_dir, "r3dcgi serve").map_err(|e| {
                    DaemonError::RigBusy {
                        message: e.to_string(),
                    }
                })?,
            )
        } else {
            None
        };
        let metrics = Arc::new(metrics::Metrics::default());
        let runs = runs::RunManager::open_with_devices(&config, metrics.clone(), devices).map_err(
            |e| DaemonError::DataDir {
                path: config.data_dir.display().to_string(),
                message: e.to_string(),
            },
        )?;
        // Ended with the manager's shutdown signal; runs only when `[retention]` deletes anything.
        let _retention = retention::spawn(runs.clone(), metrics.clone(), &config);
        Ok(Self {
            inner: Arc::new(Inner {
                _rig_lock: rig_lock,
                config,
                started: Instant::now(),
                runs,
                metrics,
                auth_log: auth::FailureLog::default(),
            }),
        })
    }

    /// The run manager.
    pub fn runs(&self) -> &runs::RunManager {
        &self.inner.runs
    }

    /// The metrics.
    pub fn metrics(&self) -> &Arc<metrics::Metrics> {
        &self.inner.metrics
    }

    /// The rate limit of the refused-request log.
    pub fn auth_log(&self) -> &auth::FailureLog {
        &self.inner.auth_log
    }

    /// The config the daemon runs with.
    pub fn config(&self) -> &Config {
        &self.inner.config
    }

    /// Seconds since the state was created (the daemon's uptime).
    pub fn uptime_s(&self) -> f64 {
        self.inner.started.elapsed().as_secs_f64()
    }
}

/// Refuses a data directory this process cannot create files in, naming it, before the
/// catalogue would fail with SQLite's bare "unable to open database file".
fn check_writable(dir: &std::path::Path) -> Result<(), DaemonError> {
    let probe = dir.join(format!(".write-probe-{}", std::process::id()));
    let created = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .open(&probe);
    match created {
        Ok(_) => {
            let _ = std::fs::remove_file(&probe);
            Ok(())
        }
        Err(e) => Err(DaemonError::DataDir {
            path: dir.display().to_string(),
            message: format!(
                "is not writable ({e}); runs and the catalogue are stored there: give the daemon's user write access or choose another data_dir"
            ),
        }),
    }
}

/// Why the daemon could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// The configuration is unusable.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The data directory could not be created.
    #[error("data directory {path}: {message}")]
    DataDir {
        /// The directory.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// Another process drives the real rig (its lock file is held).
    #[error("{message}")]
    RigBusy {
        /// Who holds it, and where the lock is.
        message: String,
    },
    /// The listen address could not be bound.
    #[error("cannot listen on {addr}: {message}")]
    Bind {
        /// The address.
        addr: String,
        /// What went wrong.
        message: String,
    },
    /// The soft file limit leaves too little room for `server.max_connections`.
    #[error("the file limit (RLIMIT_NOFILE) is {soft} descriptors (hard limit {}), below the {needed} that server.max_connections = {max_connections} needs with its reserve and headroom: raise LimitNOFILE= (systemd) or `ulimit -n`, or lower server.max_connections", hard.map_or("unlimited".to_owned(), |h| h.to_string()))]
    FileLimit {
        /// The soft limit.
        soft: u64,
        /// The hard limit (`None`: unlimited).
        hard: Option<u64>,
        /// Descriptors needed.
        needed: u64,
        /// The configured cap.
        max_connections: usize,
    },
    /// The server failed while running.
    #[error("server error: {message}")]
    Serve {
        /// What went wrong.
        message: String,
    },
}

impl DaemonError {
    /// A stable, machine-readable class of the error.
    pub fn kind(&self) -> &'static str {
        match self {
            DaemonError::Config(e) => e.kind(),
            DaemonError::DataDir { .. } => "data-dir",
            DaemonError::RigBusy { .. } => "rig-busy",
            DaemonError::Bind { .. } => "bind",
            DaemonError::FileLimit { .. } => "file-limit",
            DaemonError::Serve { .. } => "serve",
        }
    }
}

/// Creates the data directory, binds `config.bind` and serves until `shutdown` completes.
pub async fn serve(
    config: Config,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), DaemonError> {
    config.validate()?;
    std::fs::create_dir_all(&config.data_dir).map_err(|e| DaemonError::DataDir {
        path: config.data_dir.display().to_string(),
        message: e.to_string(),
    })?;
    let listener = TcpListener::bind(config.bind)
        .await
        .map_err(|e| DaemonError::Bind {
            addr: config.bind.to_string(),
            message: e.to_string(),
        })?;
    let state = AppState::open(config)?;
    serve_listener(listener, state, shutdown).await
}

/// Whether a listen address keeps traffic on this machine.
fn is_local(addr: &std::net::SocketAddr) -> bool {
    addr.ip().is_loopback()
}

/// Serves on an already bound listener (tests bind port 0) until `shutdown` completes; requests
/// in flight are finished first.
pub async fn serve_listener(
    listener: TcpListener,
    state: AppState,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), DaemonError> {
    let addr = listener
        .local_addr()
        .map(|a| a.to_string())
        .unwrap_or_else(|_| "?".to_owned());
    let config = state.config();
    tracing::info!(
        %addr,
        backend = config.backend.as_str(),
        data_dir = %config.data_dir.display(),
        tokens = config.auth.tokens.len(),
        open_reads = config.auth.open_reads,
        "r3dcgi daemon listening"
    );
    if config.auth.tokens.is_empty() && !config.auth.open_reads {
        tracing::warn!("no access token configured: every request except /v1/health and /v1/openapi.json will be refused (set auth.tokens or R3DCGI_TOKEN)");
    }
    if let Ok(local) = listener.local_addr() {
        if !is_local(&local) {
            tracing::warn!(
                %addr,
                tokens = config.auth.tokens.len(),
                "serving plain HTTP on a non-loopback address: bearer tokens and run data cross the network unencrypted; bind to loopback and put a TLS reverse proxy in front"
            );
        }
    }
    #[cfg(unix)]
    let unix = match &config.server.unix_socket {
        Some(path) => {
            let socket = conn::UnixSocket::bind(path)?;
            tracing::info!(path = %path.display(), "also serving on a Unix socket");
            Some(socket)
        }
        None => None,
    };
    // On the shutdown signal: stop the active run and make the rig safe first, then let the
    // connections finish (event streams end with their run's final state).
    let manager = state.runs().clone();
    let made_safe = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let stopping = {
        let made_safe = made_safe.clone();
        async move {
            shutdown.await;
            manager.shutdown().await;
            made_safe.store(true, std::sync::atomic::Ordering::Release);
        }
    };
    let result = conn::serve(
        listener,
        #[cfg(unix)]
        unix,
        &state,
        router(state.clone()),
        stopping,
    )
    .await;
    // Whatever ended the server (an error included), the rig ends safe; if the shutdown path
    // already made it safe, that is not done (and logged) twice.
    if !made_safe.load(std::sync::atomic::Ordering::Acquire) {
        state.runs().shutdown().await;
    }
    result?;
    tracing::info!("r3dcgi daemon stopped");
    Ok(())
}

/// Completes on SIGINT (Ctrl-C) or, on Unix, SIGTERM (what systemd sends on `stop`). If a
/// handler cannot be installed that signal is not awaited, rather than stopping at once.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::warn!("cannot listen for SIGINT: {e}");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::warn!("cannot listen for SIGTERM: {e}");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => tracing::info!("SIGINT: shutting down"),
        () = term => tracing::info!("SIGTERM: shutting down"),
    }
}
