//! The acquisition daemon behind `r3dcgi serve`: a REST service (axum on tokio) over the rig.
//!
//! [`api::router`] builds the whole HTTP surface from an [`AppState`], so tests drive it
//! in-process; [`serve`] binds, serves and shuts down gracefully. Configuration is in [`config`],
//! access control in [`auth`], the error bodies in [`problem`], runs in [`runs`] and their
//! endpoints in [`runs_api`], real devices in [`hardware`], metrics in [`metrics`].

pub mod api;
pub mod auth;
pub mod calibrations_api;
pub mod config;
pub mod events;
pub mod hardware;
pub mod metrics;
pub mod problem;
pub mod query;
pub mod runs;
pub mod runs_api;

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
        Ok(Self {
            inner: Arc::new(Inner {
                _rig_lock: rig_lock,
                config,
                started: Instant::now(),
                runs,
                metrics,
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

    /// The config the daemon runs with.
    pub fn config(&self) -> &Config {
        &self.inner.config
    }

    /// Seconds since the state was created (the daemon's uptime).
    pub fn uptime_s(&self) -> f64 {
        self.inner.started.elapsed().as_secs_f64()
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
    // On the shutdown signal: stop the active run and make the rig safe first, then let the
    // server finish the requests in flight (event streams end when the manager shuts down).
    let manager = state.runs().clone();
    let stopping = async move {
        shutdown.await;
        manager.shutdown().await;
    };
    let result = axum::serve(listener, router(state.clone()))
        .with_graceful_shutdown(stopping)
        .await
        .map_err(|e| DaemonError::Serve {
            message: e.to_string(),
        });
    // Whatever ended the server (an error included), the rig ends safe; make-safe is idempotent.
    state.runs().shutdown().await;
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
