//! The `hardware` backend's device manager: one supervisor task per configured device keeps a
//! connection to it, and the rig a run gets is made of proxies over those connections.
//!
//! A manager rather than a rig opened once at start-up, because a lab rig is often half-plugged
//! (the pulser switched off, the DMD cable on another computer): the daemon must still start, show
//! what is missing, and pick each device up as soon as it appears, without a restart.
//!
//! * **Supervisors.** Each device's task connects with a deadline ([`CONNECT_TIMEOUT`]); while
//!   the device is away it retries with exponential backoff ([`BACKOFF_START`] doubling up to
//!   [`BACKOFF_MAX`], back to the start after a successful connect). A selector that can never
//!   work (a USB id that is not the D4100's, an unknown pulser model) is reported once and not
//!   retried: retrying would only hide the typo behind a stream of identical failures.
//! * **Proxies.** [`HardwareDevices::rig`] hands out a [`Rig`] whose devices lock the device's
//!   slot for each call. An empty slot answers with the trait's `Disconnected` error, naming the
//!   role, the selector and the last error; a call that fails as `Disconnected` empties the slot
//!   and wakes the supervisor. A device that vanishes while idle is noticed at the next call: the
//!   traits have no harmless probe, and polling would interleave with a run's traffic.
//! * **Settings.** The proxies remember the last successful `configure` of the pulser and of the
//!   detector, and a reconnect re-applies it before the device is handed out again. The pulser is
//!   disarmed first and never armed by the manager, so a reconnect cannot emit light; arming
//!   stays the acquisition engine's decision.

use std::fmt;
use std::future::Future;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use async_trait::async_trait;
use r3dcgi_drivers::d4100::{UsbOpener, D4100};
use r3dcgi_drivers::{
    BinSettings, BucketDetector, DetectorError, DeviceInfo, DeviceRole, Dmd, DmdError, DmdFrame,
    EmissionStatus, ErrorKind, Histogram, Pulser, PulserError, PulserSettings, Rig, Setting,
};
use serde::Serialize;
use tokio::sync::Notify;
use tokio::task::JoinHandle;

use super::config::DevicesConfig;
use crate::rig_open::{
    configured_detector, detector_model, dmd_options, dmd_serial, open_configured_detector,
    open_dmd, open_pulser, pulser_model, pulser_plan, BNC575_MODEL, DMD_MODEL,
    HISTOGRAM_FRAME_MODEL,
};
pub use crate::rig_open::{DETECTOR_REPLY_TIMEOUT, PULSER_REPLY_TIMEOUT};

/// Pause after the first failed connect (and after a device is lost): long enough for a USB
/// device to finish re-enumerating, short enough that a re-plugged cable is picked up at once.
pub const BACKOFF_START: Duration = Duration::from_millis(500);

/// Longest pause between connect attempts: a device that stays away costs one attempt every
/// half minute, and one that comes back waits at most that long.
pub const BACKOFF_MAX: Duration = Duration::from_secs(30);

/// Deadline of one connect attempt, re-applying the settings included, so that a device that
/// answers half-way (or an open that hangs in the kernel) cannot stall its supervisor.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);

/// One supervised device's state, as `/v1/devices` shows it.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct DeviceStatus {
    /// `dmd`, `pulser` or `detector`.
    pub role: String,
    /// The selector from the config, so the operator sees which port or USB id is meant.
    pub selector: String,
    /// `D4100`, `BNC 575`, `DG645` or `histogram-frame detector`.
    pub model: String,
    /// `connected`, `connecting` or `disconnected`.
    pub state: String,
    /// What the device said about itself at the last connect (kept while it is away, so the
    /// operator can tell which unit went missing).
    pub identity: Option<String>,
    /// The most recent failure (connect, call or re-applying settings); it stays after a
    /// reconnect as the record of why the device was lost.
    pub last_error: Option<String>,
    /// Successful connects after the first: how often the device came back.
    pub reconnects: u64,
    /// Seconds until the supervisor tries again; `None` while connected, connecting, or when
    /// it will not try (selector unusable, manager stopped).
    pub next_attempt_in_s: Option<f64>,
}

/// The connection state machine of one device.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Connecting,
    Connected,
    Disconnected,
}

impl State {
    fn as_str(self) -> &'static str {
        match self {
            State::Connecting => "connecting",
            State::Connected => "connected",
            State::Disconnected => "disconnected",
        }
    }
}

/// What the status and the synchronous trait methods read without waiting for a call in
/// progress.
#[derive(Debug)]
struct Health {
    state: State,
    identity: Option<String>,
    last_error: Option<String>,
    connects: u64,
    next_attempt: Option<Instant>,
    /// The device's description after its last call, for `describe()` while a call holds it.
    description: Option<DeviceInfo>,
    /// Whether the pulser may be armed, as last known (kept after a loss: the unit may still be).
    armed: bool,
}

/// What differs between the three roles, so one supervisor and one slot serve them all.
#[async_trait]
trait Kind: Send + Sync + 'static {
    /// The trait object the slot holds.
    type Dev: ?Sized + Send + 'static;
    /// What a reconnect re-applies.
    type Settings: Copy + Send + Sync + 'static;
    fn describe(dev: &Self::Dev) -> DeviceInfo;
    fn is_armed(_dev: &Self::Dev) -> bool {
        false
    }
    /// Puts the remembered settings on a freshly connected device.
    async fn reapply(
        dev: &mut Self::Dev,
        settings: Self::Settings,
    ) -> Result<(), (ErrorKind, String)>;
}

struct DmdKind;
struct PulserKind;
struct DetectorKind;

#[async_trait]
impl Kind for DmdKind {
    type Dev = dyn Dmd;
    type Settings = ();
    fn describe(dev: &Self::Dev) -> DeviceInfo {
        dev.describe()
    }
    async fn reapply(_dev: &mut Self::Dev, _settings: ()) -> Result<(), (ErrorKind, String)> {
        // The D4100 driver initialises the board at connect; there is nothing to carry over.
        Ok(())
    }
}

#[async_trait]
impl Kind for PulserKind {
    type Dev = dyn Pulser;
    type Settings = PulserSettings;
    fn describe(dev: &Self::Dev) -> DeviceInfo {
        dev.describe()
    }
    fn is_armed(dev: &Self::Dev) -> bool {
        dev.is_armed()
    }
    async fn reapply(
        dev: &mut Self::Dev,
        settings: PulserSettings,
    ) -> Result<(), (ErrorKind, String)> {
        // Connecting already disarms; doing it again costs a few lines and makes the order
        // (dark first, then settings) independent of the driver's start-up sequence.
        dev.disarm()
            .await
            .map_err(|e| (e.kind(), format!("disarm: {e}")))?;
        dev.configure(&settings)
            .await
            .map_err(|e| (e.kind(), format!("configure: {e}")))
    }
}

#[async_trait]
impl Kind for DetectorKind {
    type Dev = dyn BucketDetector;
    type Settings = BinSettings;
    fn describe(dev: &Self::Dev) -> DeviceInfo {
        dev.describe()
    }
    async fn reapply(
        dev: &mut Self::Dev,
        settings: BinSettings,
    ) -> Result<(), (ErrorKind, String)> {
        dev.configure(&settings)
            .await
            .map_err(|e| (e.kind(), format!("configure: {e}")))
    }
}

/// The driver (when connected) and the settings to carry over a reconnect, behind one lock so
/// that a configure and a reconnect cannot interleave.
struct Slot<K: Kind> {
    device: Option<Box<K::Dev>>,
    settings: Option<K::Settings>,
}

/// One role's supervised connection, shared by its supervisor and its proxies.
struct Device<K: Kind> {
    role: DeviceRole,
    selector: String,
    model: String,
    slot: tokio::sync::Mutex<Slot<K>>,
    health: Mutex<Health>,
    wake: Notify,
    stopped: AtomicBool,
}

impl<K: Kind> Device<K> {
    fn new(role: DeviceRole, selector: String, model: &str) -> Self {
        Self {
            role,
            selector,
            model: model.to_owned(),
            slot: tokio::sync::Mutex::new(Slot {
                device: None,
                settings: None,
            }),
            health: Mutex::new(Health {
                state: State::Connecting,
                identity: None,
                last_error: None,
                connects: 0,
                next_attempt: None,
                description: None,
                armed: false,
            }),
            wake: Notify::new(),
            stopped: AtomicBool::new(false),
        }
    }

    /// A device that will never be attempted, with the reason in its status.
    fn unusable(role: DeviceRole, selector: String, model: &str, why: String) -> Self {
        let d = Self::new(role, selector, model);
        {
            let mut h = d.health();
            h.state = State::Disconnected;
            h.last_error = Some(why);
        }
        d.stopped.store(true, Ordering::Relaxed);
        d
    }

    fn health(&self) -> MutexGuard<'_, Health> {
        // Plain data: a panic elsewhere while holding the lock leaves nothing half-updated.
        self.health.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn is_connected(&self) -> bool {
        self.health().state == State::Connected
    }

    fn status(&self) -> DeviceStatus {
        let h = self.health();
        let next_attempt_in_s = match (h.state, h.next_attempt) {
            (State::Disconnected, Some(at)) => {
                Some(at.saturating_duration_since(Instant::now()).as_secs_f64())
            }
            _ => None,
        };
        DeviceStatus {
            role: self.role.as_str().to_owned(),
            selector: self.selector.clone(),
            model: self.model.clone(),
            state: h.state.as_str().to_owned(),
            identity: h.identity.clone(),
            last_error: h.last_error.clone(),
            reconnects: h.connects.saturating_sub(1),
            next_attempt_in_s,
        }
    }

    /// One line for errors: which device, and why it cannot be used.
    fn unavailable(&self) -> String {
        let h = self.health();
        let why = h
            .last_error
            .as_deref()
            .unwrap_or("no connection attempt has finished yet");
        let device = if self.selector.is_empty() {
            self.role.to_string()
        } else {
            format!("{} `{}`", self.role, self.selector)
        };
        let now = if h.state == State::Connecting {
            "not connected yet (connecting now; "
        } else {
            "not connected ("
        };
        format!("{device} is {now}last error: {why})")
    }

    fn retry_at(&self, pause: Duration) -> Option<Instant> {
        if self.stopped.load(Ordering::Relaxed) {
            None
        } else {
            Instant::now().checked_add(pause)
        }
    }

    /// Books the outcome of a call on the device in `slot`. A `Disconnected` failure drops the
    /// driver (its handle is dead; the supervisor opens a new one) and wakes the supervisor.
    fn settle(&self, slot: &mut Slot<K>, operation: &str, failure: Option<(ErrorKind, String)>) {
        let Some(dev) = slot.device.as_deref() else {
            return;
        };
        let description = K::describe(dev);
        let armed = K::is_armed(dev);
        let mut h = self.health();
        h.description = Some(description);
        h.armed = armed;
        let Some((kind, message)) = failure else {
            return;
        };
        h.last_error = Some(format!("{operation}: {message}"));
        if kind != ErrorKind::Disconnected {
            return;
        }
        h.state = State::Disconnected;
        h.next_attempt = self.retry_at(BACKOFF_START);
        drop(h);
        slot.device = None;
        tracing::warn!(
            role = self.role.as_str(),
            selector = %self.selector,
            "device lost during {operation}: {message}"
        );
        self.wake.notify_one();
    }

    /// A description for when no driver can give one.
    fn placeholder(&self) -> DeviceInfo {
        let h = self.health();
        let mut settings = vec![
            Setting::plain("selector", self.selector.clone()),
            Setting::plain("state", h.state.as_str()),
        ];
        if let Some(e) = &h.last_error {
            settings.push(Setting::plain("last_error", e.clone()));
        }
        DeviceInfo {
            role: self.role,
            backend: "hardware".into(),
            model: self.model.clone(),
            identity: format!("{} (disconnected)", self.model),
            settings,
        }
    }

    /// The driver's description if it is free, the one from its last call if a call holds it
    /// now, a placeholder if the device is away.
    fn describe_now(&self) -> DeviceInfo {
        if let Ok(slot) = self.slot.try_lock() {
            return match slot.device.as_deref() {
                Some(dev) => {
                    let info = K::describe(dev);
                    self.health().description = Some(info.clone());
                    info
                }
                None => self.placeholder(),
            };
        }
        let cached = {
            let h = self.health();
            match (h.state, &h.description) {
                (State::Connected, Some(d)) => Some(d.clone()),
                _ => None,
            }
        };
        cached.unwrap_or_else(|| self.placeholder())
    }
}

/// Connects, re-applies the remembered settings and puts the driver in the slot.
async fn attach<K, F, Fut>(dev: &Device<K>, connect: &F) -> Result<(), String>
where
    K: Kind,
    F: Fn() -> Fut,
    Fut: Future<Output = Result<Box<K::Dev>, String>>,
{
    let mut fresh = connect().await?;
    let mut slot = dev.slot.lock().await;
    let mut note = None;
    if let Some(settings) = slot.settings {
        match K::reapply(&mut *fresh, settings).await {
            Ok(()) => {}
            Err((ErrorKind::Disconnected, m)) => {
                return Err(format!("lost again while re-applying the settings: {m}"));
            }
            Err((_, m)) => {
                // The device is there and usable, but without what was configured: forget the
                // settings so nothing claims they are in effect, and say so.
                slot.settings = None;
                note = Some(format!(
                    "connected, but the last settings could not be re-applied (configure \
                     again): {m}"
                ));
            }
        }
    }
    let description = K::describe(&*fresh);
    let armed = K::is_armed(&*fresh);
    slot.device = Some(fresh);
    let mut h = dev.health();
    h.state = State::Connected;
    h.identity = Some(description.identity.clone());
    h.description = Some(description);
    h.armed = armed;
    h.connects = h.connects.saturating_add(1);
    h.next_attempt = None;
    if let Some(n) = note {
        h.last_error = Some(n);
    }
    Ok(())
}

/// Keeps one device connected until the task is aborted.
async fn supervise<K, F, Fut>(dev: Arc<Device<K>>, connect: F)
where
    K: Kind,
    F: Fn() -> Fut + Send + Sync + 'static,
    Fut: Future<Output = Result<Box<K::Dev>, String>> + Send,
{
    let mut backoff = BACKOFF_START;
    let mut failures_in_row = 0u64;
    loop {
        {
            let mut h = dev.health();
            h.state = State::Connecting;
            h.next_attempt = None;
        }
        let outcome = match tokio::time::timeout(CONNECT_TIMEOUT, attach(&dev, &connect)).await {
            Ok(r) => r,
            Err(_) => Err(format!(
                "no connection within {:.1} s",
                CONNECT_TIMEOUT.as_secs_f64()
            )),
        };
        let pause = match outcome {
            Ok(()) => {
                failures_in_row = 0;
                backoff = BACKOFF_START;
                tracing::info!(
                    role = dev.role.as_str(),
                    selector = %dev.selector,
                    identity = dev.health().identity.as_deref().unwrap_or(""),
                    "device connected"
                );
                // A stale wake-up only costs one more look at the state.
                while dev.is_connected() {
                    dev.wake.notified().await;
                }
                BACKOFF_START
            }
            Err(e) => {
                failures_in_row = failures_in_row.saturating_add(1);
                if failures_in_row == 1 {
                    tracing::warn!(
                        role = dev.role.as_str(),
                        selector = %dev.selector,
                        "device not connected: {e}"
                    );
                } else {
                    tracing::debug!(
                        role = dev.role.as_str(),
                        selector = %dev.selector,
                        attempt = failures_in_row,
                        "device still not connected: {e}"
                    );
                }
                dev.health().last_error = Some(e);
                let pause = backoff;
                backoff = backoff.saturating_mul(2).min(BACKOFF_MAX);
                pause
            }
        };
        {
            let mut h = dev.health();
            h.state = State::Disconnected;
            h.next_attempt = dev.retry_at(pause);
        }
        tokio::time::sleep(pause).await;
    }
}

/// What the config asks for one role, checked before anything is opened.
enum Plan<F> {
    /// Connect with this function.
    Connect(F),
    /// The selector can never work; the reason is shown in the status.
    Unusable(String),
}

/// The supervised devices of the `hardware` backend. Cheap to clone (one `Arc`), so the API
/// state and the run executor can share it.
#[derive(Clone)]
pub struct HardwareDevices {
    inner: Arc<Inner>,
}

struct Inner {
    dmd: Arc<Device<DmdKind>>,
    pulser: Arc<Device<PulserKind>>,
    detector: Arc<Device<DetectorKind>>,
    tasks: Mutex<Vec<JoinHandle<()>>>,
}

impl Inner {
    fn stop(&self) {
        let tasks = std::mem::take(&mut *self.tasks.lock().unwrap_or_else(|p| p.into_inner()));
        for t in tasks {
            t.abort();
        }
        self.dmd.stop();
        self.pulser.stop();
        self.detector.stop();
    }
}

impl<K: Kind> Device<K> {
    /// After the supervisor is gone: nothing is attempted any more, so nothing is announced.
    fn stop(&self) {
        self.stopped.store(true, Ordering::Relaxed);
        let mut h = self.health();
        h.next_attempt = None;
        if h.state == State::Connecting {
            h.state = State::Disconnected;
        }
    }
}

impl Drop for Inner {
    fn drop(&mut self) {
        // Supervisors only hold their device, not the manager: without this they would retry
        // forever after the last handle is gone.
        self.stop();
    }
}

impl fmt::Debug for HardwareDevices {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("HardwareDevices")
            .field("devices", &self.status())
            .finish()
    }
}

/// Starts the supervisor of one role, or records why it cannot run.
fn launch<K, F, Fut>(
    runtime: Option<&tokio::runtime::Handle>,
    role: DeviceRole,
    selector: String,
    model: &str,
    plan: Plan<F>,
    tasks: &mut Vec<JoinHandle<()>>,
) -> Arc<Device<K>>
where
    K: Kind,
    F: Fn() -> Fut + Send + Sync + 'static,
    Fut: Future<Output = Result<Box<K::Dev>, String>> + Send + 'static,
{
    match (plan, runtime) {
        (Plan::Unusable(why), _) => {
            tracing::error!(role = role.as_str(), %selector, "device cannot be used: {why}");
            Arc::new(Device::unusable(role, selector, model, why))
        }
        (Plan::Connect(_), None) => Arc::new(Device::unusable(
            role,
            selector,
            model,
            "the device manager was started outside a tokio runtime, so nothing connects".into(),
        )),
        (Plan::Connect(connect), Some(rt)) => {
            let dev = Arc::new(Device::new(role, selector, model));
            tasks.push(rt.spawn(supervise(dev.clone(), connect)));
            dev
        }
    }
}

/// The status text of a role without a selector, pointing at the key to set.
fn not_configured(role: DeviceRole) -> String {
    format!("not configured: set devices.{role}.selector")
}

/// One connect attempt, boxed so that the libusb and the custom-opener DMD fit one type.
type Connecting<D> =
    std::pin::Pin<Box<dyn Future<Output = Result<Box<D>, String>> + Send + 'static>>;

impl HardwareDevices {
    /// Spawns one supervisor task per configured device on the current tokio runtime; the DMD
    /// is opened through libusb. Never fails: a missing device, a bad selector or a missing
    /// runtime shows up in [`HardwareDevices::status`] instead, so the daemon starts anyway.
    pub fn start(devices: &DevicesConfig) -> Self {
        Self::start_inner(devices, None)
    }

    /// As [`HardwareDevices::start`], but the D4100 is reached through `opener` (the D4100
    /// emulator's, in tests); the DMD selector is then only a label, and may be absent.
    pub fn start_with_dmd_opener(devices: &DevicesConfig, opener: UsbOpener) -> Self {
        Self::start_inner(devices, Some(opener))
    }

    fn start_inner(devices: &DevicesConfig, opener: Option<UsbOpener>) -> Self {
        let runtime = tokio::runtime::Handle::try_current().ok();
        let rt = runtime.as_ref();
        let mut tasks = Vec::new();

        let dmd_label = devices.dmd.as_ref().map(|s| s.selector.clone());
        let dmd_plan: Plan<Box<dyn Fn() -> Connecting<dyn Dmd> + Send + Sync>> =
            match (opener, &devices.dmd) {
                (Some(opener), _) => {
                    // The opener is only `Send`; one lock lets every attempt borrow it.
                    let shared = Arc::new(Mutex::new(opener));
                    Plan::Connect(Box::new(move || {
                        let shared = shared.clone();
                        Box::pin(async move {
                            let opener: UsbOpener = Box::new(move || {
                                let open = shared.lock().unwrap_or_else(|p| p.into_inner());
                                (*open)()
                            });
                            D4100::with_opener(opener, dmd_options())
                                .await
                                .map(|d| Box::new(d) as Box<dyn Dmd>)
                                .map_err(|e| e.to_string())
                        })
                    }))
                }
                (None, Some(sel)) => match dmd_serial(&sel.selector) {
                    Ok(serial) => Plan::Connect(Box::new(move || {
                        let serial = serial.clone();
                        Box::pin(async move {
                            open_dmd(serial)
                                .await
                                .map(|d| Box::new(d) as Box<dyn Dmd>)
                                .map_err(|e| e.to_string())
                        })
                    })),
                    Err(e) => Plan::Unusable(format!("devices.dmd.selector: {e}")),
                },
                (None, None) => Plan::Unusable(not_configured(DeviceRole::Dmd)),
            };
        let dmd_label = dmd_label.unwrap_or_else(|| match &dmd_plan {
            Plan::Connect(_) => "custom USB opener".into(),
            Plan::Unusable(_) => String::new(),
        });
        let dmd = launch::<DmdKind, _, _>(
            rt,
            DeviceRole::Dmd,
            dmd_label,
            DMD_MODEL,
            dmd_plan,
            &mut tasks,
        );

        let (pulser_label, pulser_model, pulser_plan) = match &devices.pulser {
            Some(sel) => (
                sel.selector.clone(),
                pulser_model(sel),
                match pulser_plan(sel) {
                    Ok((port, dialect, baud)) => Plan::Connect(move || {
                        let port = port.clone();
                        async move {
                            open_pulser(&port, dialect, baud)
                                .await
                                .map(|p| Box::new(p) as Box<dyn Pulser>)
                                .map_err(|e| e.to_string())
                        }
                    }),
                    Err(e) => Plan::Unusable(format!("devices.pulser: {e}")),
                },
            ),
            None => (
                String::new(),
                BNC575_MODEL,
                Plan::Unusable(not_configured(DeviceRole::Pulser)),
            ),
        };
        let pulser = launch::<PulserKind, _, _>(
            rt,
            DeviceRole::Pulser,
            pulser_label,
            pulser_model,
            pulser_plan,
            &mut tasks,
        );

        let (detector_label, detector_model, detector_plan) = match &devices.detector {
            Some(sel) => match configured_detector(sel) {
                Ok(source) => (
                    sel.selector.clone(),
                    detector_model(&source),
                    Plan::Connect(move || {
                        let source = source.clone();
                        async move {
                            open_configured_detector(&source)
                                .await
                                .map_err(|e| e.to_string())
                        }
                    }),
                ),
                Err(e) => (
                    sel.selector.clone(),
                    HISTOGRAM_FRAME_MODEL,
                    Plan::Unusable(format!("devices.detector: {e}")),
                ),
            },
            None => (
                String::new(),
                HISTOGRAM_FRAME_MODEL,
                Plan::Unusable(not_configured(DeviceRole::Detector)),
            ),
        };
        let detector = launch::<DetectorKind, _, _>(
            rt,
            DeviceRole::Detector,
            detector_label,
            detector_model,
            detector_plan,
            &mut tasks,
        );

        Self {
            inner: Arc::new(Inner {
                dmd,
                pulser,
                detector,
                tasks: Mutex::new(tasks),
            }),
        }
    }

    /// One entry per role (DMD, pulser, detector), unconfigured ones included, so that
    /// `/v1/devices` shows what is missing and not only what works.
    pub fn status(&self) -> Vec<DeviceStatus> {
        vec![
            self.inner.dmd.status(),
            self.inner.pulser.status(),
            self.inner.detector.status(),
        ]
    }

    /// Whether all three are connected now, i.e. whether a run could start.
    pub fn all_connected(&self) -> bool {
        self.inner.dmd.is_connected()
            && self.inner.pulser.is_connected()
            && self.inner.detector.is_connected()
    }

    /// A rig whose devices are proxies over the supervised connections. Refused unless all
    /// three are connected now, with a message naming each missing device and its last error,
    /// so a run does not start only to fail at its first step. A device lost later fails its
    /// calls with `Disconnected` and is reconnected by its supervisor.
    pub fn rig(&self) -> Result<Rig, String> {
        let missing: Vec<String> = [
            (self.inner.dmd.is_connected(), self.inner.dmd.unavailable()),
            (
                self.inner.pulser.is_connected(),
                self.inner.pulser.unavailable(),
            ),
            (
                self.inner.detector.is_connected(),
                self.inner.detector.unavailable(),
            ),
        ]
        .into_iter()
        .filter(|(connected, _)| !connected)
        .map(|(_, why)| why)
        .collect();
        if !missing.is_empty() {
            return Err(format!("the rig is not complete: {}", missing.join("; ")));
        }
        Ok(Rig {
            dmd: Box::new(DmdProxy(self.inner.dmd.clone())),
            pulser: Box::new(PulserProxy(self.inner.pulser.clone())),
            detector: Box::new(DetectorProxy(self.inner.detector.clone())),
        })
    }

    /// Waits until all three devices are connected, for at most `within` (a one-shot command
    /// that opens the rig and runs at once); past it, the [`HardwareDevices::rig`] refusal that
    /// names every missing device and its last error.
    pub async fn wait_connected(&self, within: Duration) -> Result<(), String> {
        let deadline = Instant::now().checked_add(within);
        loop {
            if self.all_connected() {
                return Ok(());
            }
            // Unusable selectors never connect: no point waiting the whole deadline for them.
            let hopeless = [
                self.inner.dmd.stopped.load(Ordering::Relaxed) && !self.inner.dmd.is_connected(),
                self.inner.pulser.stopped.load(Ordering::Relaxed)
                    && !self.inner.pulser.is_connected(),
                self.inner.detector.stopped.load(Ordering::Relaxed)
                    && !self.inner.detector.is_connected(),
            ]
            .contains(&true);
            if hopeless || deadline.is_none_or(|d| Instant::now() >= d) {
                return self.rig().map(|_| ());
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// Stops the supervisors, for shutdown: nothing is reconnected afterwards. Connected
    /// drivers stay in place, so the caller's final make-safe still reaches them.
    pub fn shutdown(&self) {
        self.inner.stop();
    }
}

/// `Some((kind, message))` for a failed call, for [`Device::settle`].
fn failure<T, E: fmt::Display>(
    result: &Result<T, E>,
    kind: fn(&E) -> ErrorKind,
) -> Option<(ErrorKind, String)> {
    result.as_ref().err().map(|e| (kind(e), e.to_string()))
}

/// The DMD as a run sees it.
struct DmdProxy(Arc<Device<DmdKind>>);

#[async_trait]
impl Dmd for DmdProxy {
    fn describe(&self) -> DeviceInfo {
        self.0.describe_now()
    }

    async fn load_frame(&mut self, frame: &DmdFrame) -> Result<(), DmdError> {
        let mut slot = self.0.slot.lock().await;
        let Some(dev) = slot.device.as_deref_mut() else {
            return Err(DmdError::Disconnected(self.0.unavailable()));
        };
        let r = dev.load_frame(frame).await;
        self.0
            .settle(&mut slot, "load_frame", failure(&r, DmdError::kind));
        r
    }

    async fn show_loaded(&mut self) -> Result<(), DmdError> {
        let mut slot = self.0.slot.lock().await;
        let Some(dev) = slot.device.as_deref_mut() else {
            return Err(DmdError::Disconnected(self.0.unavailable()));
        };
        let r = dev.show_loaded().await;
        self.0
            .settle(&mut slot, "show_loaded", failure(&r, DmdError::kind));
        r
    }

    async fn park(&mut self) -> Result<(), DmdError> {
        let mut slot = self.0.slot.lock().await;
        let Some(dev) = slot.device.as_deref_mut() else {
            return Err(DmdError::Disconnected(self.0.unavailable()));
        };
        let r = dev.park().await;
        self.0
            .settle(&mut slot, "park", failure(&r, DmdError::kind));
        r
    }
}

/// The pulser as a run sees it; remembers the last successful configure for reconnects.
struct PulserProxy(Arc<Device<PulserKind>>);

#[async_trait]
impl Pulser for PulserProxy {
    fn describe(&self) -> DeviceInfo {
        self.0.describe_now()
    }

    async fn configure(&mut self, settings: &PulserSettings) -> Result<(), PulserError> {
        let mut slot = self.0.slot.lock().await;
        // Until this succeeds, the settings a reconnect could restore are not what was last
        // asked for, so none are restored.
        slot.settings = None;
        let Some(dev) = slot.device.as_deref_mut() else {
            return Err(PulserError::Disconnected(self.0.unavailable()));
        };
        let r = dev.configure(settings).await;
        if r.is_ok() {
            slot.settings = Some(*settings);
        }
        self.0
            .settle(&mut slot, "configure", failure(&r, PulserError::kind));
        r
    }

    async fn arm(&mut self) -> Result<(), PulserError> {
        let mut slot = self.0.slot.lock().await;
        let Some(dev) = slot.device.as_deref_mut() else {
            return Err(PulserError::Disconnected(self.0.unavailable()));
        };
        // From the first line on the outputs may be live, also for `is_armed` while this runs.
        self.0.health().armed = true;
        let r = dev.arm().await;
        self.0
            .settle(&mut slot, "arm", failure(&r, PulserError::kind));
        r
    }

    async fn disarm(&mut self) -> Result<(), PulserError> {
        let mut slot = self.0.slot.lock().await;
        let Some(dev) = slot.device.as_deref_mut() else {
            return Err(PulserError::Disconnected(self.0.unavailable()));
        };
        let r = dev.disarm().await;
        self.0
            .settle(&mut slot, "disarm", failure(&r, PulserError::kind));
        r
    }

    async fn fire(&mut self) -> Result<(), PulserError> {
        let mut slot = self.0.slot.lock().await;
        let Some(dev) = slot.device.as_deref_mut() else {
            return Err(PulserError::Disconnected(self.0.unavailable()));
        };
        let r = dev.fire().await;
        self.0
            .settle(&mut slot, "fire", failure(&r, PulserError::kind));
        r
    }

    fn is_armed(&self) -> bool {
        if let Ok(slot) = self.0.slot.try_lock() {
            if let Some(dev) = slot.device.as_deref() {
                return dev.is_armed();
            }
        }
        // Busy or gone: the last known state (a unit lost while armed may still be).
        self.0.health().armed
    }

    async fn emission_status(&mut self) -> Result<EmissionStatus, PulserError> {
        let mut slot = self.0.slot.lock().await;
        let Some(dev) = slot.device.as_deref_mut() else {
            return Err(PulserError::Disconnected(self.0.unavailable()));
        };
        let r = dev.emission_status().await;
        self.0
            .settle(&mut slot, "emission_status", failure(&r, PulserError::kind));
        r
    }
}

/// The detector as a run sees it; remembers the last successful configure for reconnects.
struct DetectorProxy(Arc<Device<DetectorKind>>);

#[async_trait]
impl BucketDetector for DetectorProxy {
    fn describe(&self) -> DeviceInfo {
        self.0.describe_now()
    }

    async fn configure(&mut self, bins: &BinSettings) -> Result<(), DetectorError> {
        let mut slot = self.0.slot.lock().await;
        slot.settings = None;
        let Some(dev) = slot.device.as_deref_mut() else {
            return Err(DetectorError::Disconnected(self.0.unavailable()));
        };
        let r = dev.configure(bins).await;
        if r.is_ok() {
            slot.settings = Some(*bins);
        }
        self.0
            .settle(&mut slot, "configure", failure(&r, DetectorError::kind));
        r
    }

    async fn begin_pattern(&mut self, pattern: u64) -> Result<(), DetectorError> {
        let mut slot = self.0.slot.lock().await;
        let Some(dev) = slot.device.as_deref_mut() else {
            return Err(DetectorError::Disconnected(self.0.unavailable()));
        };
        let r = dev.begin_pattern(pattern).await;
        self.0
            .settle(&mut slot, "begin_pattern", failure(&r, DetectorError::kind));
        r
    }

    async fn end_pattern(&mut self, pattern: u64) -> Result<Histogram, DetectorError> {
        let mut slot = self.0.slot.lock().await;
        let Some(dev) = slot.device.as_deref_mut() else {
            return Err(DetectorError::Disconnected(self.0.unavailable()));
        };
        let r = dev.end_pattern(pattern).await;
        self.0
            .settle(&mut slot, "end_pattern", failure(&r, DetectorError::kind));
        r
    }

    async fn integrate_dark(
        &mut self,
        pattern: u64,
        sync_periods: u32,
        period_s: f64,
    ) -> Result<(), DetectorError> {
        let mut slot = self.0.slot.lock().await;
        let Some(dev) = slot.device.as_deref_mut() else {
            return Err(DetectorError::Disconnected(self.0.unavailable()));
        };
        let r = dev.integrate_dark(pattern, sync_periods, period_s).await;
        self.0.settle(
            &mut slot,
            "integrate_dark",
            failure(&r, DetectorError::kind),
        );
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::daemon::config::DeviceSelector;

    #[test]
    fn without_a_runtime_nothing_panics_and_the_status_says_why() {
        let devices = DevicesConfig {
            pulser: Some(DeviceSelector {
                selector: "/dev/nonexistent-r3dcgi".into(),
                ..DeviceSelector::default()
            }),
            ..DevicesConfig::default()
        };
        let hw = HardwareDevices::start(&devices);
        let status = hw.status();
        assert_eq!(status.len(), 3);
        assert!(status.iter().all(|s| s.state == "disconnected"));
        let pulser = &status[1];
        assert!(
            pulser
                .last_error
                .as_deref()
                .is_some_and(|e| e.contains("runtime")),
            "{pulser:?}"
        );
        let err = hw.rig().err().expect("incomplete rig");
        assert!(err.contains("dmd") && err.contains("pulser") && err.contains("detector"));
        hw.shutdown();
    }
}
