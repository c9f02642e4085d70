//! The run manager: one acquisition at a time, its lifecycle in the catalogue, its raw data in
//! checksummed chunks, its events for followers, and the one make-safe every exit path goes
//! through.
//!
//! A run's task opens the rig (simulated worlds are built per run; the hardware rig persists),
//! hands it to an engine task and waits for it. The rig sits in a shared slot while the engine
//! uses it, so when the engine panics the slot is unlocked by the unwinding and the run task can
//! still make the rig safe. Histograms go to storage as they arrive; a run counts a pattern done
//! only once its chunk is on disk.

mod durability;

pub use durability::{run_shape, Ending};

use super::config::Config;
use super::events::RunEvents;
use super::hardware::HardwareDevices;
use super::metrics::Metrics;
use super::safety::{self, Latched, MakeSafeSource, SafetyLatch};
use crate::acquire::{
    acquire_with, AcquisitionOutcome, PatternSink, RunControl, RunError, RunErrorKind, RunStatus,
    StopReason,
};
use crate::imaging::patterns::PatternSet;
use crate::imaging::recon::HistogramSet;
use crate::run::{self, Backend, PreparedRun};
use crate::storage::{self, Catalogue, ChunkWriter, RunRecord, RunState};
use r3dcgi_drivers::{Histogram, Rig, SafetyReport};
use r3dcgi_sim::Scene;
use serde::Serialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};
use tokio::sync::watch;

/// Patterns buffered before a chunk is written regardless of time.
pub const CHUNK_MAX_PATTERNS: usize = 1024;
/// Longest a histogram waits in memory before its chunk is written: what a crash may lose and
/// how stale the reported progress may be.
pub const CHUNK_MAX_AGE: Duration = Duration::from_millis(250);
/// How long a safety stop waits for the engine to abort and make the rig safe before it answers
/// anyway (make-safe itself has a 2 s deadline per device).
pub const SAFETY_STOP_WAIT: Duration = Duration::from_secs(10);
/// How long a cancel waits for the run to end before answering 202 with the run still stopping.
pub const CANCEL_WAIT: Duration = Duration::from_secs(5);
/// How long shutdown waits for the active run to stop and its results to be written.
pub const SHUTDOWN_WAIT: Duration = Duration::from_secs(30);

/// Why a run could not be created.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    /// Another run is queued or running.
    #[error("the instrument is busy with run {active}")]
    Busy {
        /// The active run.
        active: String,
    },
    /// The interlock does not permit emission.
    #[error("{0}")]
    Interlock(String),
    /// A device of the hardware backend is not connected.
    #[error("{0}")]
    Unavailable(String),
    /// A calibration holds the rig.
    #[error("the instrument is busy with a calibration; wait for it to end")]
    Calibrating,
    /// The daemon is shutting down.
    #[error("the daemon is shutting down")]
    ShuttingDown,
    /// A make-safe could not confirm the laser disarmed; an operator must acknowledge it first.
    #[error("{}", .0.describe())]
    UnsafeLatched(Latched),
    /// The catalogue or the run folder failed.
    #[error(transparent)]
    Storage(#[from] storage::StorageError),
    /// Writing the run folder failed.
    #[error("{0}")]
    Folder(String),
    /// The run's estimated size does not fit in the free space minus the reserve.
    #[error("{0}")]
    InsufficientStorage(String),
}

/// A validated run, ready to start.
pub struct RunPlan {
    /// The normalised request, as recorded.
    pub request: serde_json::Value,
    /// The resolved run (its faults and backend included).
    pub prepared: PreparedRun,
    /// The client's idempotency key.
    pub idempotency_key: Option<String>,
}

/// Progress of a run.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Progress {
    /// Patterns whose histograms are stored.
    pub done: u64,
    /// Patterns planned.
    pub total: u64,
    /// Estimated seconds to completion, from the rate so far (null before the first pattern or
    /// once finished).
    pub eta_s: Option<f64>,
}

/// A run as the API shows it.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct RunView {
    /// The run id.
    pub id: String,
    /// `queued`, `running`, `succeeded`, `failed`, `cancelled` or `interrupted`.
    #[schema(value_type = String)]
    pub state: RunState,
    /// When the run was created, Unix seconds.
    pub created_unix_s: f64,
    /// When it started, Unix seconds.
    pub started_unix_s: Option<f64>,
    /// When it ended, Unix seconds.
    pub finished_unix_s: Option<f64>,
    /// When its first histogram was stored, Unix seconds.
    pub first_pattern_unix_s: Option<f64>,
    /// Progress.
    pub progress: Progress,
    /// The backend that measures (or measured) the run: `sim`, `emulated` or `hardware`.
    pub backend: String,
    /// The request as posted (normalised).
    #[schema(value_type = Object)]
    pub request: serde_json::Value,
    /// The failure, if any (device, operation, kind, message, pattern).
    #[schema(value_type = Option<Object>)]
    pub error: Option<serde_json::Value>,
    /// When finished: the same summary `r3dcgi simulate` writes.
    #[schema(value_type = Option<Object>)]
    pub summary: Option<serde_json::Value>,
    /// Marked kept (`PATCH /v1/runs/{id}` with `{"kept": true}`): retention never deletes it.
    pub kept: bool,
}

impl RunView {
    /// The view of a catalogue record, now.
    pub fn from_record(rec: &RunRecord) -> Self {
        let eta_s = match (rec.state, rec.started_unix_s) {
            (RunState::Running, Some(started)) if rec.patterns_done > 0 => {
                let elapsed = (storage::now_unix_s() - started).max(0.0);
                let rate = rec.patterns_done as f64 / elapsed.max(1e-9);
                Some(rec.patterns_total.saturating_sub(rec.patterns_done) as f64 / rate)
            }
            _ => None,
        };
        Self {
            id: rec.id.clone(),
            state: rec.state,
            created_unix_s: rec.created_unix_s,
            started_unix_s: rec.started_unix_s,
            finished_unix_s: rec.finished_unix_s,
            first_pattern_unix_s: rec.first_pattern_unix_s,
            progress: Progress {
                done: rec.patterns_done,
                total: rec.patterns_total,
                eta_s,
            },
            backend: rec
                .summary
                .as_ref()
                .and_then(|s| s.get("backend"))
                .and_then(|b| b.as_str())
                .unwrap_or_default()
                .to_owned(),
            request: rec.request.clone(),
            error: rec.error.clone(),
            summary: rec.summary.clone(),
            kept: rec.kept,
        }
    }

    /// The view of a record of this daemon: a run without a summary yet (queued, running) is
    /// measured by the configured backend.
    pub fn of_daemon(rec: &RunRecord, backend: Backend) -> Self {
        let mut view = Self::from_record(rec);
        if view.backend.is_empty() {
            view.backend = backend.as_str().to_owned();
        }
        view
    }
}

/// The rig reserved for a calibration; runs are refused until it is dropped.
pub struct CalibrationReservation {
    manager: RunManager,
    control: Arc<RunControl>,
}

impl CalibrationReservation {
    /// The calibration's control: stopped by a safety stop or a shutdown.
    pub fn control(&self) -> &Arc<RunControl> {
        &self.control
    }
}

impl Drop for CalibrationReservation {
    fn drop(&mut self) {
        self.manager.set_calibration_control(None);
    }
}

/// What a safety stop did.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct SafetyStopReport {
    /// The run that was stopped (and failed), if one was active.
    pub stopped_run: Option<String>,
    /// Whether the pulser confirmed it is disarmed (true when no device can emit: no rig open).
    pub laser_disarmed: bool,
    /// Whether the DMD confirmed it is parked (true when no DMD is open).
    pub dmd_parked: bool,
    /// Failures met on the way.
    pub errors: Vec<String>,
    /// Time from the request to the rig being safe, s.
    pub latency_s: f64,
    /// The stopped run's state when this answer was given: normally ended (`failed`), since the
    /// answer waits (bounded) for the run to be recorded ended; `running` only if that took
    /// longer than the bound.
    pub run_state: Option<String>,
    /// The latched unsafe state after the stop, if latched (this stop or an earlier make-safe
    /// could not confirm the laser disarmed); runs are refused until it is acknowledged.
    pub unsafe_latched: Option<Latched>,
    /// What was made safe: `run` (the active run's rig), `idle-rig` (the hardware rig with no
    /// run), `calibration` (the rig of the calibration it stopped) or `nothing-open` (simulated
    /// backends keep no rig between runs).
    pub scope: String,
}

/// What `POST /v1/safety/acknowledge` did: a make-safe confirmed the laser disarmed.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct AcknowledgeReport {
    /// The latch this cleared (null: the daemon was not latched; the make-safe still ran).
    pub cleared: Option<Latched>,
    /// Always true here: the latch is cleared only when the pulser confirms it.
    pub laser_disarmed: bool,
    /// Whether the DMD confirmed it is parked (true when no DMD is open).
    pub dmd_parked: bool,
    /// Failures met on the way (none of them about the laser).
    pub errors: Vec<String>,
    /// What was made safe: `idle-rig` (the hardware rig) or `nothing-open` (the simulated and
    /// emulated backends open their instruments per run, and those of the run that latched
    /// ended with it).
    pub scope: String,
}

/// Why `POST /v1/safety/acknowledge` kept the latch.
#[derive(Debug, Clone, thiserror::Error)]
pub enum AcknowledgeError {
    /// The make-safe could not confirm the laser disarmed.
    #[error("the make-safe could not confirm the laser disarmed ({reason}); the daemon stays latched unsafe")]
    NotConfirmed {
        /// What the make-safe met.
        reason: String,
        /// The latch, still in place.
        latched: Option<Box<Latched>>,
    },
    /// A run holds the rig.
    #[error("run {active} holds the rig; stop it (POST /v1/safety/stop) first")]
    Busy {
        /// The run.
        active: String,
    },
    /// A calibration holds the rig.
    #[error("a calibration holds the rig; stop it (POST /v1/safety/stop) first")]
    Calibrating,
    /// The confirmed state could not be recorded (the latch file could not be removed).
    #[error("the latch could not be cleared: {message}")]
    LatchFile {
        /// What went wrong.
        message: String,
    },
}

impl AcknowledgeError {
    /// A stable, machine-readable class of the error.
    pub fn kind(&self) -> &'static str {
        match self {
            AcknowledgeError::NotConfirmed { .. } => "not-confirmed",
            AcknowledgeError::Busy { .. } => "busy",
            AcknowledgeError::Calibrating => "calibrating",
            AcknowledgeError::LatchFile { .. } => "latch-file",
        }
    }
}

/// The live part of the active run: what the preview reconstructs from.
struct LiveRun {
    prepared: Arc<PreparedRun>,
    data: Mutex<LiveData>,
    /// The latest preview and how many patterns it shows. Held while a new one is rendered, so
    /// concurrent requests wait for that one rendering and share its bytes.
    preview: Mutex<Option<(usize, axum::body::Bytes)>>,
}

/// The live preview of a run, as [`RunManager::preview`] finds it.
#[derive(Debug, Clone)]
pub enum LivePreview {
    /// The run is not the active one (it ended, or never ran in this process).
    NotActive,
    /// The run is active but no histogram has been stored yet: nothing to show.
    NoDataYet,
    /// The depth map of the histograms stored so far, as PNG bytes.
    Png(axum::body::Bytes),
    /// The reconstruction or the encoding failed.
    Failed(String),
}

struct LiveData {
    patterns: PatternSet,
    counts: Vec<u32>,
    saturated: Vec<bool>,
}

#[derive(Clone)]
struct ActiveRun {
    id: String,
    control: Arc<RunControl>,
    live: Arc<LiveRun>,
    finished: watch::Receiver<Option<SafetyReport>>,
    /// Set as soon as the engine has made the rig safe, before the results are written.
    safe: watch::Receiver<Option<SafetyReport>>,
}

struct Inner {
    config: Config,
    runs_dir: PathBuf,
    catalogue: Catalogue,
    metrics: Arc<Metrics>,
    hardware: Option<HardwareDevices>,
    rig_slot: Arc<tokio::sync::Mutex<Option<Rig>>>,
    active: Mutex<Option<ActiveRun>>,
    /// The control of the calibration holding the rig, if one does (see
    /// [`RunManager::begin_calibration`]).
    calibrating: Mutex<Option<Arc<RunControl>>>,
    events: Mutex<HashMap<String, Arc<RunEvents>>>,
    scene: RwLock<Arc<Scene>>,
    shutting_down: watch::Sender<bool>,
    create_lock: tokio::sync::Mutex<()>,
    /// Held by `POST /v1/runs` with an idempotency key from its key lookup until its run is
    /// created, so concurrent retries of one request cannot both miss the lookup.
    idempotency_lock: tokio::sync::Mutex<()>,
    latch: SafetyLatch,
    /// Runs left unfinished by a previous process whose recovery failed on a write; retried.
    recovering: Mutex<Vec<String>>,
}

/// The run manager; cheap to clone.
#[derive(Clone)]
pub struct RunManager {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for RunManager {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunManager")
            .field("runs_dir", &self.inner.runs_dir)
            .finish_non_exhaustive()
    }
}

/// The file the simulator's scene is kept in, so a `PUT /v1/sim/scene` survives a restart.
const SCENE_FILE: &str = "sim-scene.json";

impl RunManager {
    /// Opens the catalogue in `config.data_dir`, recovers runs a previous process left
    /// unfinished (they become `interrupted`, their stored histograms turned into the usual run
    /// files), and starts the hardware supervisors when the backend is `hardware`. Needs a tokio
    /// runtime.
    pub fn open(config: &Config, metrics: Arc<Metrics>) -> Result<Self, storage::StorageError> {
        Self::open_with_devices(config, metrics, None)
    }

    /// [`RunManager::open`] with the hardware devices given (`None`: started from the config's
    /// selectors). Given devices are used on the hardware backend only.
    pub fn open_with_devices(
        config: &Config,
        metrics: Arc<Metrics>,
        devices: Option<HardwareDevices>,
    ) -> Result<Self, storage::StorageError> {
        let runs_dir = config.data_dir.join("runs");
        std::fs::create_dir_all(&runs_dir).map_err(|e| storage::StorageError::Io {
            path: runs_dir.display().to_string(),
            message: e.to_string(),
        })?;
        let catalogue = Catalogue::open(&config.data_dir.join("catalogue.sqlite"))?;
        let scene = load_scene_file(&config.data_dir).unwrap_or_else(|| {
            Scene::builtin("paper").unwrap_or_else(|_| Scene {
                name: "empty".into(),
                targets: Vec::new(),
                instrument: None,
            })
        });
        let hardware = (config.backend == Backend::Hardware)
            .then(|| devices.unwrap_or_else(|| HardwareDevices::start(&config.devices)));
        let (shutting_down, _) = watch::channel(false);
        let manager = Self {
            inner: Arc::new(Inner {
                config: config.clone(),
                runs_dir,
                catalogue,
                metrics: metrics.clone(),
                hardware,
                rig_slot: Arc::new(tokio::sync::Mutex::new(None)),
                active: Mutex::new(None),
                calibrating: Mutex::new(None),
                events: Mutex::new(HashMap::new()),
                scene: RwLock::new(Arc::new(scene)),
                shutting_down,
                create_lock: tokio::sync::Mutex::new(()),
                idempotency_lock: tokio::sync::Mutex::new(()),
                latch: SafetyLatch::open(&config.data_dir, metrics.safety_unsafe.clone()),
                recovering: Mutex::new(Vec::new()),
            }),
        };
        manager.recover_unfinished();
        manager.spawn_storage_retries();
        Ok(manager)
    }

    /// The latched unsafe state, if latched.
    pub fn unsafe_latched(&self) -> Option<Latched> {
        self.inner.latch.latched()
    }

    /// Serialises idempotent creations: hold the guard from the key's lookup until the run is
    /// created (or refused), and a concurrent retry with the same key finds that run.
    pub async fn idempotency_guard(&self) -> tokio::sync::MutexGuard<'_, ()> {
        self.inner.idempotency_lock.lock().await
    }

    /// The catalogue.
    pub fn catalogue(&self) -> &Catalogue {
        &self.inner.catalogue
    }

    /// The hardware devices, on the hardware backend.
    pub fn hardware(&self) -> Option<&HardwareDevices> {
        self.inner.hardware.as_ref()
    }

    /// The folder of run `id`.
    pub fn run_dir(&self, id: &str) -> PathBuf {
        self.inner.runs_dir.join(id)
    }

    /// The scene the simulator measures.
    pub fn scene(&self) -> Arc<Scene> {
        match self.inner.scene.read() {
            Ok(s) => s.clone(),
            Err(p) => p.into_inner().clone(),
        }
    }

    /// Replaces the simulator's scene (kept in the data directory for the next start). Runs
    /// already started keep the scene they started with.
    pub fn set_scene(&self, scene: Scene) -> Result<(), String> {
        let path = self.inner.config.data_dir.join(SCENE_FILE);
        let tmp = path.with_extension("json.tmp");
        let stored = serde_json::json!({"name": scene.name, "scene": scene.to_json()});
        let text = serde_json::to_string_pretty(&stored).map_err(|e| e.to_string())?;
        std::fs::write(&tmp, text)
            .and_then(|()| std::fs::rename(&tmp, &path))
            .map_err(|e| format!("{}: {e}", path.display()))?;
        match self.inner.scene.write() {
            Ok(mut s) => *s = Arc::new(scene),
            Err(p) => *p.into_inner() = Arc::new(scene),
        }
        Ok(())
    }

    /// The id of the queued or running run, if any.
    pub fn active_id(&self) -> Option<String> {
        self.active().map(|a| a.id)
    }

    fn active(&self) -> Option<ActiveRun> {
        match self.inner.active.lock() {
            Ok(a) => a.clone(),
            Err(p) => p.into_inner().clone(),
        }
    }

    /// Clears the active run if it is `id`.
    fn clear_active(&self, id: &str) {
        let mut active = match self.inner.active.lock() {
            Ok(a) => a,
            Err(p) => p.into_inner(),
        };
        if active.as_ref().is_some_and(|a| a.id == id) {
            *active = None;
        }
    }

    fn set_active(&self, run: Option<ActiveRun>) {
        match self.inner.active.lock() {
            Ok(mut a) => *a = run,
            Err(p) => *p.into_inner() = run,
        }
    }

    /// Whether the interlock permits emission now; `Err` says why not.
    pub fn interlock_permits(&self) -> Result<(), String> {
        interlock_check(&self.inner.config)
    }

    /// The event log of run `id`, created on first use.
    pub fn events(&self, id: &str) -> Arc<RunEvents> {
        let mut map = match self.inner.events.lock() {
            Ok(m) => m,
            Err(p) => p.into_inner(),
        };
        // Finished runs' logs are dropped once many accumulate; followers of those get a
        // snapshot from the catalogue instead.
        if map.len() > 64 {
            let active = self.active_id();
            map.retain(|k, v| Some(k) == active.as_ref() || !v.is_finished());
        }
        map.entry(id.to_owned())
            .or_insert_with(|| Arc::new(RunEvents::new()))
            .clone()
    }

    /// The run's current view, from the catalogue.
    pub fn view(&self, id: &str) -> Result<Option<RunView>, storage::StorageError> {
        Ok(self
            .inner
            .catalogue
            .get(id)?
            .map(|r| RunView::of_daemon(&r, self.inner.config.backend)))
    }

    /// A receiver that turns `true` when the daemon starts shutting down (event streams end).
    pub fn shutdown_signal(&self) -> watch::Receiver<bool> {
        self.inner.shutting_down.subscribe()
    }

    /// Creates and starts a run. Refused while another is active, while the interlock forbids
    /// emission, and on the hardware backend while a device is disconnected.
    pub async fn start(&self, plan: RunPlan) -> Result<RunView, StartError> {
        let _guard = self.inner.create_lock.lock().await;
        if *self.inner.shutting_down.borrow() {
            return Err(StartError::ShuttingDown);
        }
        self.check_rig_free()?;
        self.check_free_space(&plan.prepared)?;
        let id = storage::new_run_id();
        let dir = self.run_dir(&id);
        let mut prepared = plan.prepared;
        prepared.spec.daemon = Some(serde_json::json!({
            "run_id": id,
            "request": plan.request,
            "config": config_snapshot(&self.inner.config),
        }));
        std::fs::create_dir_all(&dir)
            .map_err(|e| StartError::Folder(format!("{}: {e}", dir.display())))?;
        // A run that could not be created leaves no folder behind.
        let discard = |e: storage::StorageError| {
            let _ = std::fs::remove_dir_all(&dir);
            StartError::Storage(e)
        };
        let writer = ChunkWriter::create(
            &dir,
            prepared.layout.len(),
            prepared.plan.bins.bins as usize,
        )
        .map_err(discard)?;
        let now = storage::now_unix_s();
        let record = RunRecord {
            id: id.clone(),
            state: RunState::Queued,
            created_unix_s: now,
            started_unix_s: None,
            finished_unix_s: None,
            request: plan.request.clone(),
            idempotency_key: plan.idempotency_key.clone(),
            request_digest: Some(request_digest(&plan.request)),
            patterns_done: 0,
            patterns_total: prepared.plan.patterns as u64,
            error: None,
            summary: None,
            first_pattern_unix_s: None,
            kept: false,
        };
        self.inner.catalogue.insert(&record).map_err(discard)?;
        let prepared = Arc::new(prepared);
        let control = RunControl::new();
        let (done_tx, done_rx) = watch::channel(None);
        let (safe_tx, safe_rx) = watch::channel(None);
        let live = Arc::new(LiveRun {
            prepared: prepared.clone(),
            data: Mutex::new(LiveData {
                patterns: PatternSet::new(prepared.layout.len()),
                counts: Vec::new(),
                saturated: Vec::new(),
            }),
            preview: Mutex::new(None),
        });
        self.set_active(Some(ActiveRun {
            id: id.clone(),
            control: control.clone(),
            live: live.clone(),
            finished: done_rx,
            safe: safe_rx,
        }));
        let view = RunView::of_daemon(&record, self.inner.config.backend);
        self.events(&id)
            .publish("state", state_payload(&view), false);
        let manager = self.clone();
        let task_id = id.clone();
        let task = tokio::spawn(async move {
            manager
                .run_task(task_id, prepared, control, live, writer, (safe_tx, done_tx))
                .await;
        });
        // Whatever ends the run's task, a panic included, the run must not stay active.
        let watcher = self.clone();
        tokio::spawn(async move {
            if task.await.is_err() {
                watcher.run_task_died(&id).await;
            }
        });
        Ok(view)
    }

    /// Whether the rig may be given to a new run or calibration now: no run active, no
    /// calibration, the interlock permitting, every hardware device connected. Called under
    /// `create_lock`, so a run and a calibration cannot both pass it.
    fn check_rig_free(&self) -> Result<(), StartError> {
        if let Some(active) = self.active_id() {
            return Err(StartError::Busy { active });
        }
        if let Some(latched) = self.inner.latch.latched() {
            return Err(StartError::UnsafeLatched(latched));
        }
        if self.calibration_control().is_some() {
            return Err(StartError::Calibrating);
        }
        self.interlock_permits().map_err(StartError::Interlock)?;
        if let Some(hw) = &self.inner.hardware {
            if !hw.all_connected() {
                let down: Vec<String> = hw
                    .status()
                    .into_iter()
                    .filter(|d| d.state != "connected")
                    .map(|d| {
                        format!(
                            "{} ({}): {}",
                            d.role,
                            d.selector,
                            d.last_error.unwrap_or_else(|| d.state.clone())
                        )
                    })
                    .collect();
                return Err(StartError::Unavailable(format!(
                    "devices not connected: {}",
                    down.join("; ")
                )));
            }
        }
        Ok(())
    }

    fn calibration_control(&self) -> Option<Arc<RunControl>> {
        match self.inner.calibrating.lock() {
            Ok(c) => c.clone(),
            Err(p) => p.into_inner().clone(),
        }
    }

    fn set_calibration_control(&self, control: Option<Arc<RunControl>>) {
        match self.inner.calibrating.lock() {
            Ok(mut c) => *c = control,
            Err(p) => *p.into_inner() = control,
        }
    }

    /// Reserves the rig for a calibration under the same rules as a run ([`RunManager::start`]):
    /// refused while a run or another calibration holds it, while the interlock forbids
    /// emission, on hardware while a device is disconnected, and once shutting down. Runs are
    /// refused ([`StartError::Calibrating`]) until the returned reservation is dropped; a safety
    /// stop or a shutdown stops the calibration through its control.
    pub async fn begin_calibration(&self) -> Result<CalibrationReservation, StartError> {
        let _guard = self.inner.create_lock.lock().await;
        if *self.inner.shutting_down.borrow() {
            return Err(StartError::ShuttingDown);
        }
        self.check_rig_free()?;
        let control = RunControl::new();
        self.set_calibration_control(Some(control.clone()));
        Ok(CalibrationReservation {
            manager: self.clone(),
            control,
        })
    }

    /// The hardware rig for a calibration (the one runs use, or a new one over the supervised
    /// devices); `None` on the simulated backends, whose calibrations build their own worlds.
    /// Give it back with [`RunManager::return_hardware_rig`].
    pub async fn take_hardware_rig(&self) -> Result<Option<Rig>, String> {
        let Some(hw) = &self.inner.hardware else {
            return Ok(None);
        };
        let mut slot = self.inner.rig_slot.lock().await;
        match slot.take() {
            Some(rig) => Ok(Some(rig)),
            None => hw.rig().map(Some),
        }
    }

    /// Puts the hardware rig back for the next run.
    pub async fn return_hardware_rig(&self, rig: Rig) {
        *self.inner.rig_slot.lock().await = Some(rig);
    }

    #[allow(clippy::too_many_arguments)]
    async fn run_task(
        self,
        id: String,
        prepared: Arc<PreparedRun>,
        control: Arc<RunControl>,
        live: Arc<LiveRun>,
        writer: ChunkWriter,
        (safe, done): (
            watch::Sender<Option<SafetyReport>>,
            watch::Sender<Option<SafetyReport>>,
        ),
    ) {
        let started = Instant::now();
        let dir = self.run_dir(&id);
        let events = self.events(&id);
        let now = storage::now_unix_s();
        if let Err(e) = self.inner.catalogue.set_state(&id, RunState::Running, now) {
            // Nothing has moved yet: the run ends here rather than measure what it could not
            // record.
            self.storage_failed(&id, &e);
            let error = durability::storage_run_error("set_state", &e, None);
            self.finish_run(&id, &events, Ending::Failed(error), None);
            let safety = SafetyReport {
                laser_disarmed: true,
                dmd_parked: true,
                at_unix_s: storage::now_unix_s(),
                errors: vec!["no rig was opened".into()],
            };
            let _ = safe.send(Some(safety.clone()));
            let _ = done.send(Some(safety));
            self.clear_active(&id);
            return;
        }
        self.publish_state(&id, &events, false);
        tracing::info!(run = %id, patterns = prepared.plan.patterns, "run started");

        // The rig: built for this run on the simulated backends, proxies over the supervised
        // devices on hardware (the one rig-opening place the command line uses too).
        let backend = self.inner.config.backend;
        let mut emulated = None;
        let rig = match run::open_rig(&prepared, self.inner.hardware.as_ref()).await {
            Ok(opened) => {
                let (rig, e) = opened.into_parts();
                emulated = e;
                Ok(Some(rig))
            }
            Err(e) => Err(match e {
                crate::Error::Rig { message } => message,
                other => other.to_string(),
            }),
        };
        let rig = match rig {
            Ok(r) => r,
            Err(message) => {
                let error = RunError {
                    device: "rig".into(),
                    operation: "open".into(),
                    kind: RunErrorKind::Unavailable,
                    message,
                    pattern: None,
                };
                self.inner.metrics.device_error("rig", "unavailable");
                let safety = SafetyReport {
                    laser_disarmed: true,
                    dmd_parked: true,
                    at_unix_s: storage::now_unix_s(),
                    errors: vec!["no rig was opened".into()],
                };
                self.finish_run(&id, &events, Ending::Failed(error), None);
                let _ = safe.send(Some(safety.clone()));
                // The slot is free before anyone waiting for the end hears of it, so what they
                // do next (a new POST) is judged on the ended state.
                self.clear_active(&id);
                let _ = done.send(Some(safety));
                return;
            }
        };
        let spec_written = {
            let mut slot = self.inner.rig_slot.lock().await;
            if let Some(r) = rig {
                *slot = Some(r);
            }
            match slot.as_ref() {
                // The spec records every device's self-description at the start of the run.
                Some(r) => {
                    let mut spec = prepared.spec.clone();
                    spec.devices = serde_json::to_value(r.describe()).unwrap_or_default();
                    write_json_atomic(&dir.join("spec.json"), &spec)
                }
                None => Ok(()),
            }
        };
        if let Err(e) = spec_written {
            // Without its spec the run's data could never be reconstructed: stop before the
            // laser is armed.
            self.storage_failed(&id, &e);
            let safety = self.make_safe_slot().await;
            if backend != Backend::Hardware {
                let taken = self.inner.rig_slot.lock().await.take();
                drop(taken);
                drop(emulated);
            }
            let error = durability::storage_run_error("write_spec", &e, None);
            self.finish_run(&id, &events, Ending::Failed(error), None);
            let _ = safe.send(Some(safety.clone()));
            let _ = done.send(Some(safety));
            self.clear_active(&id);
            return;
        }

        let sink = DaemonSink {
            manager: self.clone(),
            id: id.clone(),
            events: events.clone(),
            live: live.clone(),
            writer,
            total: prepared.plan.patterns as u64,
            last_flush: Instant::now(),
        };
        let slot = self.inner.rig_slot.clone();
        let config = self.inner.config.clone();
        let engine_prepared = prepared.clone();
        let engine_control = control.clone();
        let t_acq = Instant::now();
        let engine = tokio::spawn(async move {
            let mut sink = sink;
            let mut guard = slot.lock_owned().await;
            let Some(rig) = guard.as_mut() else {
                return Err("the rig slot is empty".to_owned());
            };
            let permit = move || interlock_check(&config);
            let outcome = acquire_with(
                rig,
                &engine_prepared.layout,
                &engine_prepared.plan,
                &engine_control,
                &mut sink,
                &permit,
            )
            .await;
            let flushed = sink.flush();
            Ok((outcome, flushed))
        });
        let joined = engine.await;
        let simulate_s = t_acq.elapsed().as_secs_f64();
        self.inner.metrics.make_safe_total.inc();
        let (outcome, storage_error) = match joined {
            Ok(Ok((outcome, flushed))) => (outcome, flushed.err()),
            Ok(Err(message)) => (self.engine_failed(&dir, &prepared, message).await, None),
            Err(join) => {
                let message = if join.is_panic() {
                    "the acquisition engine panicked (a bug): the rig was made safe and the stored histograms kept".to_owned()
                } else {
                    "the acquisition engine was aborted".to_owned()
                };
                tracing::error!(run = %id, "{message}");
                (self.engine_failed(&dir, &prepared, message).await, None)
            }
        };
        // Simulated rigs (and their emulators) live for one run; the hardware rig stays.
        if backend != Backend::Hardware {
            let taken = self.inner.rig_slot.lock().await.take();
            drop(taken);
            drop(emulated);
        }
        let mut outcome = outcome;
        if let Some(e) = storage_error {
            if outcome.error.is_none() {
                outcome.status = RunStatus::Failed;
                outcome.error = Some(e);
            }
        }
        // The summary carries the same reason as the catalogue.
        let ending = Ending::of_outcome(
            outcome.status,
            outcome.error.clone(),
            outcome.histograms.len() as u64,
        );
        outcome.error = ending.error().cloned();
        if let Some(e) = &outcome.error {
            self.inner.metrics.device_error(&e.device, e.kind.as_str());
        }
        let safety = outcome.safety.clone();
        // Latched before anything can see the run ended, so the next POST is refused.
        let source = match outcome.status {
            RunStatus::Failed => MakeSafeSource::RunFailed,
            _ => MakeSafeSource::RunEnd,
        };
        if self
            .inner
            .latch
            .observe(&safety, source, Some(&id))
            .is_some()
        {
            if let Some(reason) = safety::unconfirmed_reason(&safety) {
                note_unconfirmed_disarm(&mut outcome, &reason);
            }
        }
        // The catalogue's reason carries the latch note too, word for word as the summary's.
        let ending = Ending::of_outcome(
            outcome.status,
            outcome.error.clone(),
            outcome.histograms.len() as u64,
        );
        let _ = safe.send(Some(safety.clone()));
        // Results are CPU work and file I/O: off the async threads.
        let results_dir = dir.clone();
        let results_prepared = prepared.clone();
        let written = tokio::task::spawn_blocking(move || {
            let summary = run::write_results(
                &results_dir,
                &results_prepared,
                &outcome,
                simulate_s,
                started,
            );
            (outcome, summary)
        })
        .await;
        let (ending, summary) = match written {
            Ok((_, Ok(summary))) => (ending, serde_json::to_value(&summary).ok()),
            Ok((outcome, Err(e))) => {
                self.results_failed(&id, &e);
                let reason = outcome.error.clone().unwrap_or(RunError {
                    device: "storage".into(),
                    operation: "write_results".into(),
                    kind: RunErrorKind::from(&e),
                    message: e.to_string(),
                    pattern: None,
                });
                (Ending::Failed(reason), None)
            }
            Err(_) => (
                Ending::Failed(RunError {
                    device: "engine".into(),
                    operation: "write_results".into(),
                    kind: RunErrorKind::Panic,
                    message: "writing the results panicked (a bug); the stored histograms are kept"
                        .into(),
                    pattern: None,
                }),
                None,
            ),
        };
        drop(live);
        let state = ending.state();
        self.finish_run(&id, &events, ending, summary.as_ref());
        tracing::info!(run = %id, state = state.as_str(), "run ended");
        // The slot is free before anyone waiting for the end (a safety stop, a cancel) hears of
        // it, so what they do next is judged on the ended state.
        self.clear_active(&id);
        let _ = done.send(Some(safety));
    }

    /// After an engine failure that left no outcome: make the rig safe and recover what storage
    /// holds.
    async fn engine_failed(
        &self,
        dir: &Path,
        prepared: &PreparedRun,
        message: String,
    ) -> AcquisitionOutcome {
        let safety = self.make_safe_slot().await;
        let mut patterns = PatternSet::new(prepared.layout.len());
        let mut histograms = Vec::new();
        if let Ok(read) = storage::read_chunks(dir) {
            let words = read.cells.div_ceil(64);
            for m in 0..read.patterns {
                patterns.push_words(&read.pattern_words[m * words..(m + 1) * words]);
                histograms.push(Histogram {
                    pattern: m as u64,
                    counts: read.counts[m * read.bins..(m + 1) * read.bins].to_vec(),
                    saturated: read.saturated.get(m).copied().unwrap_or(false),
                });
            }
        }
        AcquisitionOutcome {
            status: RunStatus::Failed,
            patterns,
            histograms,
            error: Some(RunError {
                device: "engine".into(),
                operation: "acquire".into(),
                kind: RunErrorKind::Panic,
                message,
                pattern: None,
            }),
            retries: Vec::new(),
            safety,
        }
    }

    async fn make_safe_slot(&self) -> SafetyReport {
        match tokio::time::timeout(SAFETY_STOP_WAIT, self.inner.rig_slot.lock()).await {
            Ok(mut slot) => match (slot.as_mut(), &self.inner.hardware) {
                (Some(rig), _) => rig.make_safe().await,
                // The hardware rig before its first run: make safe through the supervised
                // devices; a disconnected one cannot confirm anything.
                (None, Some(hw)) => match hw.rig() {
                    Ok(mut rig) => {
                        let report = rig.make_safe().await;
                        *slot = Some(rig);
                        report
                    }
                    Err(message) => SafetyReport {
                        laser_disarmed: false,
                        dmd_parked: false,
                        at_unix_s: storage::now_unix_s(),
                        errors: vec![message],
                    },
                },
                (None, None) => SafetyReport {
                    laser_disarmed: true,
                    dmd_parked: true,
                    at_unix_s: storage::now_unix_s(),
                    errors: Vec::new(),
                },
            },
            Err(_) => SafetyReport {
                laser_disarmed: false,
                dmd_parked: false,
                at_unix_s: storage::now_unix_s(),
                errors: vec!["the rig stayed locked: make-safe could not run".into()],
            },
        }
    }

    /// The one place a run ends: its final state (with the reason, for a failure or an
    /// interruption) goes to the catalogue, or is held in memory when the catalogue cannot be
    /// written, and the final `state` event ends its followers' streams either way.
    fn finish_run(
        &self,
        id: &str,
        events: &RunEvents,
        ending: Ending,
        summary: Option<&serde_json::Value>,
    ) {
        let state = ending.state();
        let error = ending.error().and_then(|e| serde_json::to_value(e).ok());
        // With results written, the run's progress is the rows its arrays hold.
        let patterns_done = summary
            .and_then(|s| s.get("patterns_completed"))
            .and_then(|n| n.as_u64());
        self.record_final(
            id,
            &storage::FinalState {
                state,
                error: error.clone(),
                summary: summary.cloned(),
                finished_unix_s: storage::now_unix_s(),
                patterns_done,
            },
        );
        // Ended in the catalogue (or in memory) means no longer active: a request that reads
        // the end must find the instrument free.
        self.clear_active(id);
        self.inner
            .metrics
            .runs_finished
            .get_or_create(&super::metrics::StateLabel {
                state: state.as_str().to_owned(),
            })
            .inc();
        match self.view(id) {
            Ok(Some(view)) => events.publish("state", state_payload(&view), true),
            // The catalogue cannot even be read: the followers still learn how the run ended.
            _ => events.publish(
                "state",
                serde_json::json!({"id": id, "state": state, "progress": null, "error": error}),
                true,
            ),
        }
    }

    /// The run's task ended without finishing the run (a panic outside the engine): the rig is
    /// made safe and the run failed, so it does not stay active.
    async fn run_task_died(&self, id: &str) {
        tracing::error!(run = %id, "the run's task ended unexpectedly (a bug): making the rig safe");
        let _ = self.make_safe_slot().await;
        let events = self.events(id);
        let error = RunError {
            device: "engine".into(),
            operation: "run".into(),
            kind: RunErrorKind::Panic,
            message: "the run's task ended unexpectedly (a bug); the rig was made safe and the \
                      stored histograms kept"
                .into(),
            pattern: None,
        };
        if self
            .view(id)
            .ok()
            .flatten()
            .is_none_or(|v| !v.state.is_terminal())
        {
            self.finish_run(id, &events, Ending::Failed(error), None);
        }
        self.clear_active(id);
    }

    fn publish_state(&self, id: &str, events: &RunEvents, terminal: bool) {
        if let Ok(Some(view)) = self.view(id) {
            events.publish("state", state_payload(&view), terminal);
        }
    }

    /// Asks the active run `id` to stop as cancelled and waits (bounded) for it to end.
    /// `Ok(None)`: no such active run.
    pub async fn cancel(&self, id: &str) -> Option<RunView> {
        let active = self.active().filter(|a| a.id == id)?;
        active.control.stop(StopReason::Cancel);
        let mut finished = active.finished.clone();
        let _ = tokio::time::timeout(CANCEL_WAIT, finished.wait_for(|s| s.is_some())).await;
        self.view(id).ok().flatten()
    }

    /// Makes the rig safe now: the active run is aborted and fails; with no run, the idle
    /// hardware rig is disarmed and parked. Never refused. Answers once the run is recorded
    /// ended (bounded by [`SAFETY_STOP_WAIT`] more), so what the caller reads or posts next sees
    /// the ended run; a make-safe that cannot confirm the laser disarmed latches the daemon
    /// unsafe.
    pub async fn safety_stop(&self) -> SafetyStopReport {
        let t = Instant::now();
        self.inner.metrics.make_safe_total.inc();
        if let Some(active) = self.active() {
            active.control.stop(StopReason::SafetyStop);
            let mut safe = active.safe.clone();
            let report: Option<SafetyReport> = {
                let waited =
                    tokio::time::timeout(SAFETY_STOP_WAIT, safe.wait_for(|s| s.is_some())).await;
                match waited {
                    Ok(Ok(r)) => r.clone(),
                    _ => None,
                }
            };
            // The engine made the rig safe as it stopped; on timeout, try directly.
            let report = match report {
                Some(r) => r,
                None => self.make_safe_slot().await,
            };
            let latency_s = t.elapsed().as_secs_f64();
            let latched =
                self.inner
                    .latch
                    .observe(&report, MakeSafeSource::SafetyStop, Some(&active.id));
            // The rig is safe; the answer waits for the run to be recorded ended (its results
            // written), so the run never reads `running` after this answer.
            let mut finished = active.finished.clone();
            let _ =
                tokio::time::timeout(SAFETY_STOP_WAIT, finished.wait_for(|s| s.is_some())).await;
            let run_state = self
                .view(&active.id)
                .ok()
                .flatten()
                .map(|v| v.state.as_str().to_owned());
            return SafetyStopReport {
                stopped_run: Some(active.id),
                laser_disarmed: report.laser_disarmed,
                dmd_parked: report.dmd_parked,
                errors: report.errors,
                latency_s,
                scope: "run".into(),
                run_state,
                unsafe_latched: latched,
            };
        }
        if let Some(control) = self.calibration_control() {
            // The calibration's engine makes its rig safe as it stops; wait (bounded) for it to
            // give the rig back, then make safe what is open.
            control.stop(StopReason::SafetyStop);
            let deadline = Instant::now() + SAFETY_STOP_WAIT;
            while self.calibration_control().is_some() && Instant::now() < deadline {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            let report = self.make_safe_slot().await;
            let latched = self
                .inner
                .latch
                .observe(&report, MakeSafeSource::SafetyStop, None);
            return SafetyStopReport {
                stopped_run: None,
                laser_disarmed: report.laser_disarmed,
                dmd_parked: report.dmd_parked,
                errors: report.errors,
                latency_s: t.elapsed().as_secs_f64(),
                scope: "calibration".into(),
                run_state: None,
                unsafe_latched: latched,
            };
        }
        let has_rig = self.inner.rig_slot.lock().await.is_some() || self.inner.hardware.is_some();
        let report = self.make_safe_slot().await;
        let latched = self
            .inner
            .latch
            .observe(&report, MakeSafeSource::SafetyStop, None);
        SafetyStopReport {
            stopped_run: None,
            laser_disarmed: report.laser_disarmed,
            dmd_parked: report.dmd_parked,
            errors: report.errors,
            latency_s: t.elapsed().as_secs_f64(),
            scope: if has_rig { "idle-rig" } else { "nothing-open" }.into(),
            run_state: None,
            unsafe_latched: latched,
        }
    }

    /// `POST /v1/safety/acknowledge`: an operator says the rig has been seen to. A fresh
    /// make-safe must confirm the laser disarmed before the latch is cleared; `Err` (the latch
    /// kept) says why it was not. Refused while a run or a calibration holds the rig (the latch
    /// refuses new ones, so only one started before it could).
    pub async fn acknowledge_unsafe(&self) -> Result<AcknowledgeReport, AcknowledgeError> {
        let _guard = self.inner.create_lock.lock().await;
        if let Some(active) = self.active_id() {
            return Err(AcknowledgeError::Busy { active });
        }
        if self.calibration_control().is_some() {
            return Err(AcknowledgeError::Calibrating);
        }
        self.inner.metrics.make_safe_total.inc();
        let has_rig = self.inner.rig_slot.lock().await.is_some() || self.inner.hardware.is_some();
        let report = self.make_safe_slot().await;
        let scope = if has_rig { "idle-rig" } else { "nothing-open" }.to_owned();
        if let Some(reason) = safety::unconfirmed_reason(&report) {
            let latched = self
                .inner
                .latch
                .observe(&report, MakeSafeSource::Acknowledge, None);
            return Err(AcknowledgeError::NotConfirmed {
                reason,
                latched: latched.map(Box::new),
            });
        }
        let cleared = self
            .inner
            .latch
            .clear()
            .map_err(|message| AcknowledgeError::LatchFile { message })?;
        Ok(AcknowledgeReport {
            cleared,
            laser_disarmed: report.laser_disarmed,
            dmd_parked: report.dmd_parked,
            errors: report.errors,
            scope,
        })
    }

    /// Shutdown: no new runs, the active run is interrupted and made safe, its results written,
    /// then the idle rig is made safe and the supervisors stopped. Bounded by [`SHUTDOWN_WAIT`].
    pub async fn shutdown(&self) {
        let _ = self.inner.shutting_down.send(true);
        if let Some(control) = self.calibration_control() {
            control.stop(StopReason::Shutdown);
        }
        if let Some(active) = self.active() {
            tracing::info!(run = %active.id, "shutting down: interrupting the active run");
            active.control.stop(StopReason::Shutdown);
            let mut finished = active.finished.clone();
            if tokio::time::timeout(SHUTDOWN_WAIT, finished.wait_for(|s| s.is_some()))
                .await
                .is_err()
            {
                tracing::error!(run = %active.id, "the run did not stop within {} s", SHUTDOWN_WAIT.as_secs());
            }
        }
        let report = self.make_safe_slot().await;
        self.inner
            .latch
            .observe(&report, MakeSafeSource::Shutdown, None);
        tracing::info!(
            laser_disarmed = report.laser_disarmed,
            dmd_parked = report.dmd_parked,
            "shutdown make-safe"
        );
        if let Some(hw) = &self.inner.hardware {
            hw.shutdown();
        }
    }

    /// The live preview of the active run `id`: the depth map reconstructed from the histograms
    /// stored so far, kept in memory and recomputed only when new patterns arrived.
    pub async fn preview(&self, id: &str) -> LivePreview {
        let Some(active) = self.active().filter(|a| a.id == id) else {
            return LivePreview::NotActive;
        };
        let live = active.live.clone();
        tokio::task::spawn_blocking(move || live_preview(&live))
            .await
            .unwrap_or_else(|_| LivePreview::Failed("the preview computation panicked".into()))
    }

    /// Counts in the catalogue by state, for `/metrics`.
    pub fn refresh_metrics(&self) {
        if let Ok(counts) = self.inner.catalogue.count_by_state() {
            let counts: Vec<(String, u64)> = counts
                .into_iter()
                .map(|(s, n)| (s.as_str().to_owned(), n))
                .collect();
            self.inner.metrics.set_run_counts(&counts);
        }
    }
}

/// The preview of `live`, rendered at most once per new data: the cache's lock is held while
/// rendering, so concurrent requests wait for that rendering and share its bytes (before, each
/// wrote `preview.png` through one temporary file, and a request whose temporary file another
/// had just renamed away got "No such file or directory").
fn live_preview(live: &LiveRun) -> LivePreview {
    let mut cached = match live.preview.lock() {
        Ok(c) => c,
        Err(p) => p.into_inner(),
    };
    let (patterns, histograms) = {
        let data = match live.data.lock() {
            Ok(d) => d,
            Err(p) => p.into_inner(),
        };
        let n = data.patterns.len();
        if n == 0 {
            return LivePreview::NoDataYet;
        }
        if let Some((shown, png)) = cached.as_ref() {
            if *shown == n {
                return LivePreview::Png(png.clone());
            }
        }
        let bins = live.prepared.plan.bins.bins as usize;
        (
            data.patterns.clone(),
            HistogramSet {
                bins,
                counts: data.counts.clone(),
                saturated: data.saturated.clone(),
            },
        )
    };
    match run::preview_png(&live.prepared, &patterns, &histograms) {
        Ok(png) => {
            let png = axum::body::Bytes::from(png);
            *cached = Some((patterns.len(), png.clone()));
            LivePreview::Png(png)
        }
        Err(e) => LivePreview::Failed(e.to_string()),
    }
}

/// Where the sink keeps the run's chunk file and live data up to date.
struct DaemonSink {
    manager: RunManager,
    id: String,
    events: Arc<RunEvents>,
    live: Arc<LiveRun>,
    writer: ChunkWriter,
    total: u64,
    last_flush: Instant,
}

impl DaemonSink {
    fn flush(&mut self) -> Result<(), RunError> {
        if self.writer.pending() == 0 {
            return Ok(());
        }
        let before = self.writer.durable();
        let durable = self.writer.flush().map_err(|e| {
            self.manager.storage_failed(&self.id, &e);
            durability::storage_run_error("write_chunk", &e, Some(before))
        })?;
        self.last_flush = Instant::now();
        self.manager
            .inner
            .metrics
            .patterns_acquired
            .inc_by(durable.saturating_sub(before));
        // Progress that cannot be recorded fails the run like a chunk that cannot be written:
        // otherwise the catalogue would keep showing a stale figure for a run still going.
        self.manager
            .inner
            .catalogue
            .set_progress(&self.id, durable, self.total, storage::now_unix_s())
            .map_err(|e| {
                self.manager.storage_failed(&self.id, &e);
                durability::storage_run_error("update_catalogue", &e, Some(durable))
            })?;
        if let Ok(Some(view)) = self.manager.view(&self.id) {
            self.events.publish(
                "progress",
                serde_json::to_value(&view.progress).unwrap_or_default(),
                false,
            );
        }
        Ok(())
    }
}

impl Drop for DaemonSink {
    /// Whatever ends the engine, a panic included, the histograms it measured reach the disk.
    fn drop(&mut self) {
        if let Err(e) = self.flush() {
            tracing::error!(run = %self.id, "final chunk: {}", e.message);
        }
    }
}

impl PatternSink for DaemonSink {
    fn pattern(&mut self, _m: usize, bits: &[u64], h: &Histogram) -> Result<(), RunError> {
        // The first histogram is stored at once, so followers see the run start measuring.
        let chunk_due = self.writer.durable() == 0
            || self.writer.pending() + 1 >= CHUNK_MAX_PATTERNS
            || self.last_flush.elapsed() >= CHUNK_MAX_AGE;
        if chunk_due {
            // Checked at every chunk, before this pattern is taken: the run stops while the
            // reserve still holds the last chunk, the catalogue's and the results' writes.
            self.manager.check_reserve().map_err(|e| {
                durability::storage_run_error("check_free_space", &e, Some(h.pattern))
            })?;
        }
        self.writer
            .append(bits, &h.counts, h.saturated)
            .map_err(|e| RunError {
                device: "storage".into(),
                operation: "append".into(),
                kind: RunErrorKind::from(&e),
                message: e.to_string(),
                pattern: Some(h.pattern),
            })?;
        {
            let mut data = match self.live.data.lock() {
                Ok(d) => d,
                Err(p) => p.into_inner(),
            };
            data.patterns.push_words(bits);
            data.counts.extend_from_slice(&h.counts);
            data.saturated.push(h.saturated);
        }
        if chunk_due {
            // A synchronous fsync inside the engine: a few milliseconds every quarter second,
            // and the pattern must not count as done before it is on disk.
            self.flush()?;
        }
        Ok(())
    }
}

/// Says in the run's error that its make-safe could not confirm the laser disarmed and the daemon
/// latched: appended to the error that ended the run, or, for a run that ended without one (not
/// a success), as its error.
fn note_unconfirmed_disarm(outcome: &mut AcquisitionOutcome, reason: &str) {
    let note = format!(
        "the make-safe could not confirm the laser disarmed ({reason}); the daemon is latched unsafe until POST /v1/safety/acknowledge"
    );
    match &mut outcome.error {
        Some(e) => e.message = format!("{}; {note}", e.message),
        None if outcome.status != RunStatus::Succeeded => {
            outcome.error = Some(RunError {
                device: "pulser".into(),
                operation: "make_safe".into(),
                kind: RunErrorKind::Device(r3dcgi_drivers::ErrorKind::State),
                message: note,
                pattern: None,
            });
        }
        None => {}
    }
}

/// The data of a `state` event.
pub(crate) fn state_payload(view: &RunView) -> serde_json::Value {
    serde_json::json!({
        "id": view.id,
        "state": view.state,
        "progress": view.progress,
        "error": view.error,
    })
}

/// The interlock: the config flag, then the input file if one is configured (the daemon asks it
/// before a run and between patterns; so does `r3dcgi acquire`).
pub fn interlock_check(config: &Config) -> Result<(), String> {
    if !config.safety.emission_permitted_for(config.backend) {
        return Err("emission is not permitted: safety.emission_permitted is false".into());
    }
    if let Some(input) = &config.safety.interlock_input {
        match std::fs::read_to_string(input) {
            Ok(text) if text.trim() == "1" => {}
            Ok(text) => {
                return Err(format!(
                    "the interlock input {} reads `{}`, not 1: emission is not permitted",
                    input.display(),
                    text.trim()
                ))
            }
            Err(e) => {
                return Err(format!(
                    "the interlock input {} cannot be read ({e}): emission is not permitted",
                    input.display()
                ))
            }
        }
    }
    Ok(())
}

/// The config as recorded in `spec.json`: everything but the tokens.
fn config_snapshot(config: &Config) -> serde_json::Value {
    serde_json::json!({
        "bind": config.bind.to_string(),
        "data_dir": config.data_dir.display().to_string(),
        "backend": config.backend.as_str(),
        "sim_timing": config.sim_timing,
        "max_body_bytes": config.max_body_bytes,
        "laser": {
            "max_repetition_rate_hz": config.laser.max_repetition_rate_hz,
            "max_pulses_per_pattern": config.laser.max_pulses_per_pattern,
            "max_pulse_energy_j": config.laser.max_pulse_energy_j,
        },
        "layouts": {"max_cells": config.layouts.max_cells},
        "storage": {
            "reserve_bytes": config.storage.reserve_bytes,
            "recovery_retry_s": config.storage.recovery_retry_s,
        },
        "auth": {"tokens": config.auth.tokens.len(), "open_reads": config.auth.open_reads},
        "safety": {
            "emission_permitted": config.safety.emission_permitted_for(config.backend),
            "interlock_input": config.safety.interlock_input.as_ref().map(|p| p.display().to_string()),
        },
        "devices": {
            "dmd": config.devices.dmd.as_ref().map(|d| &d.selector),
            "pulser": config.devices.pulser.as_ref().map(|d| &d.selector),
            "detector": config.devices.detector.as_ref().map(|d| &d.selector),
        },
    })
}

/// A stable digest of a normalised request, so a reused idempotency key with another body is
/// recognised.
pub fn request_digest(request: &serde_json::Value) -> String {
    format!("{:08x}", crc32fast::hash(request.to_string().as_bytes()))
}

fn write_json_atomic(path: &Path, value: &impl Serialize) -> Result<(), storage::StorageError> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| storage::StorageError::invalid(format!("{}: {e}", path.display())))?;
    storage::write_atomic(path, (text + "\n").as_bytes())
}

fn load_scene_file(data_dir: &Path) -> Option<Scene> {
    let path = data_dir.join(SCENE_FILE);
    let text = std::fs::read_to_string(&path).ok()?;
    let stored: serde_json::Value = serde_json::from_str(&text).ok()?;
    let name = stored["name"].as_str().unwrap_or("stored").to_owned();
    match Scene::from_json_str(&stored["scene"].to_string(), data_dir, &name) {
        Ok(s) => Some(s),
        Err(e) => {
            tracing::warn!("{}: {e}; using the paper scene", path.display());
            None
        }
    }
}

/// Turns a folder a crashed process left behind into a readable run folder: the histograms of
/// every complete chunk become `patterns.npy`/`histograms.npy`, then the results are computed.
/// Only complete chunks become rows, and every array is written whole or not at all.
pub fn recover_folder(dir: &Path) -> Result<run::Summary, crate::Error> {
    run::materialize_chunks(dir)?;
    run::reconstruct_folder(dir, None, None)
}
