//! The acquisition engine: drives one [`Rig`] through a pattern sequence.
//!
//! Per pattern: switch the mirrors to the frame uploaded before (or, for a DMD whose mirror
//! reset is wired to the pulser's trigger, stage that switch so the burst start performs it,
//! and confirm afterwards that it did), open the detector, fire the burst and read the
//! histogram — while the next frame is already uploading, since the DMD's
//! memory can be rewritten while its mirrors hold the current pattern. Patterns are generated one
//! at a time, as needed. Every step has a deadline and a timeout names the device and the
//! operation; a [`RunControl`] aborts a step in flight (cancel, safety stop, shutdown). On any
//! failure, stop or the end of the run the rig is made safe (laser disarmed, DMD parked), and
//! everything measured up to then is kept.
//!
//! A DMD with the pattern-sequence capability ([`Dmd::pattern_sequence`], e.g. the simulated
//! one holding [`r3dcgi_sim::devices::PatternSequence`]) that holds exactly the plan's sequence
//! gets no frames: it is parked once to rewind, then shows pattern m at its m-th mirror reset,
//! and drawing 1024 x 768 frames nobody reads is skipped.

use crate::imaging::layout::Layout;
use crate::imaging::patterns::{pattern_bits, render_frame, PatternFamily, PatternSet};
use r3dcgi_drivers::{
    BinSettings, DeviceRole, Dmd, DmdFrame, ErrorKind, Histogram, PulserSettings, Rig,
    SafetyReport, SequenceKey,
};
use serde::{Deserialize, Serialize};
use std::future::Future;
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::Notify;

/// Why a run is being stopped from outside.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum StopReason {
    /// A client cancelled the run.
    Cancel,
    /// Someone asked to make the rig safe now; the run fails.
    SafetyStop,
    /// The process is shutting down (signal); the run is interrupted.
    Shutdown,
    /// The interlock withdrew permission to emit; the run fails.
    Interlock,
}

impl StopReason {
    fn code(self) -> u8 {
        match self {
            StopReason::Cancel => 1,
            StopReason::SafetyStop => 2,
            StopReason::Shutdown => 3,
            StopReason::Interlock => 4,
        }
    }

    fn from_code(c: u8) -> Option<Self> {
        match c {
            1 => Some(StopReason::Cancel),
            2 => Some(StopReason::SafetyStop),
            3 => Some(StopReason::Shutdown),
            4 => Some(StopReason::Interlock),
            _ => None,
        }
    }
}

/// Shared between a run and whoever may stop it. The first reason given wins, so a shutdown
/// during a safety stop still reports the safety stop.
#[derive(Debug, Default)]
pub struct RunControl {
    reason: AtomicU8,
    wake: Notify,
    /// A plain flag (the CLI's Ctrl-C) that counts as a shutdown; seen between patterns.
    flag: Option<Arc<AtomicBool>>,
}

impl RunControl {
    /// A control with no stop requested.
    pub fn new() -> Arc<Self> {
        Arc::new(Self::default())
    }

    /// A control that also stops (as a shutdown) once `flag` is set.
    pub fn with_flag(flag: Arc<AtomicBool>) -> Arc<Self> {
        Arc::new(Self {
            flag: Some(flag),
            ..Self::default()
        })
    }

    /// Asks the run to stop, aborting the device step in flight.
    pub fn stop(&self, reason: StopReason) {
        let _ = self
            .reason
            .compare_exchange(0, reason.code(), Ordering::SeqCst, Ordering::SeqCst);
        self.wake.notify_waiters();
    }

    /// The stop asked for, if any.
    pub fn reason(&self) -> Option<StopReason> {
        StopReason::from_code(self.reason.load(Ordering::SeqCst)).or_else(|| {
            self.flag
                .as_ref()
                .filter(|f| f.load(Ordering::Relaxed))
                .map(|_| StopReason::Shutdown)
        })
    }

    /// Completes once a stop has been asked for.
    async fn stopped(&self) {
        loop {
            let notified = self.wake.notified();
            if self.reason().is_some() {
                return;
            }
            notified.await;
        }
    }
}

/// Receives every pattern as soon as its histogram is read (the daemon stores it there). An
/// error fails the run: a histogram that cannot be stored must not be counted as measured.
pub trait PatternSink: Send {
    /// Pattern `m` with its bits (bit-packed cells) and histogram.
    fn pattern(&mut self, m: usize, bits: &[u64], histogram: &Histogram) -> Result<(), RunError>;
}

impl<F: FnMut(usize, &Histogram) + Send> PatternSink for F {
    fn pattern(&mut self, m: usize, _bits: &[u64], histogram: &Histogram) -> Result<(), RunError> {
        self(m, histogram);
        Ok(())
    }
}

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RunStatus {
    /// Every pattern was acquired.
    Succeeded,
    /// A device failed; the patterns before the failure are kept.
    Failed,
    /// Stopped from outside by a signal or a shutdown; the patterns before the stop are kept.
    Interrupted,
    /// Cancelled by a client; the patterns before the cancel are kept.
    Cancelled,
}

/// Where storing a run's data failed (the storage layer's classes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum StorageFailure {
    /// The catalogue database (`storage-sqlite`).
    Sqlite,
    /// Reading or writing a file (`storage-io`).
    Io,
    /// Stored data that does not read back (`storage-corrupt`).
    Corrupt,
    /// A value storage refused (`storage-invalid`).
    Invalid,
    /// The file system is full (`storage-no-space`).
    NoSpace,
    /// Free space fell below the configured reserve (`storage-reserve`).
    Reserve,
}

/// The class of a run's failure: a device's own [`ErrorKind`], carried unchanged from the
/// driver, or one of the few failures that are not a device's. Written as the kebab-case names
/// run folders and the API have always used (`timeout`, `safety-stop`, `storage-io`, ...).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RunErrorKind {
    /// A device failed; the kind its driver gave.
    Device(ErrorKind),
    /// Someone asked for a safety stop (`safety-stop`).
    SafetyStop,
    /// The interlock withdrew (or never gave) permission to emit (`interlock`).
    Interlock,
    /// No rig could be opened for the run (`unavailable`).
    Unavailable,
    /// The engine panicked, a bug (`panic`).
    Panic,
    /// Storing the measured data failed.
    Storage(StorageFailure),
    /// Writing the results failed on a file (`io`).
    Io,
    /// The run folder's content is inconsistent (`run-folder`).
    RunFolder,
    /// The results could not be computed from the run's input (`invalid-input`).
    InvalidInput,
    /// The daemon ended (a shutdown, a restart) while the run was under way (`interrupted`).
    Interrupted,
}

impl RunErrorKind {
    /// Every kind that is not a device's, with [`ErrorKind::ALL`] making up the rest.
    const ENGINE: [RunErrorKind; 14] = [
        RunErrorKind::SafetyStop,
        RunErrorKind::Interlock,
        RunErrorKind::Unavailable,
        RunErrorKind::Panic,
        RunErrorKind::Storage(StorageFailure::Sqlite),
        RunErrorKind::Storage(StorageFailure::Io),
        RunErrorKind::Storage(StorageFailure::Corrupt),
        RunErrorKind::Storage(StorageFailure::Invalid),
        RunErrorKind::Storage(StorageFailure::NoSpace),
        RunErrorKind::Storage(StorageFailure::Reserve),
        RunErrorKind::Io,
        RunErrorKind::RunFolder,
        RunErrorKind::InvalidInput,
        RunErrorKind::Interrupted,
    ];

    /// The name in run folders, the API and metrics labels.
    pub fn as_str(self) -> &'static str {
        match self {
            RunErrorKind::Device(k) => k.as_str(),
            RunErrorKind::SafetyStop => "safety-stop",
            RunErrorKind::Interlock => "interlock",
            RunErrorKind::Unavailable => "unavailable",
            RunErrorKind::Panic => "panic",
            RunErrorKind::Storage(StorageFailure::Sqlite) => "storage-sqlite",
            RunErrorKind::Storage(StorageFailure::Io) => "storage-io",
            RunErrorKind::Storage(StorageFailure::Corrupt) => "storage-corrupt",
            RunErrorKind::Storage(StorageFailure::Invalid) => "storage-invalid",
            RunErrorKind::Storage(StorageFailure::NoSpace) => "storage-no-space",
            RunErrorKind::Storage(StorageFailure::Reserve) => "storage-reserve",
            RunErrorKind::Io => "io",
            RunErrorKind::RunFolder => "run-folder",
            RunErrorKind::InvalidInput => "invalid-input",
            RunErrorKind::Interrupted => "interrupted",
        }
    }

    /// The kind written as `name`, if it is one.
    pub fn from_name(name: &str) -> Option<Self> {
        ErrorKind::from_name(name)
            .map(RunErrorKind::Device)
            .or_else(|| Self::ENGINE.into_iter().find(|k| k.as_str() == name))
    }

    /// Whether this is a device's timeout (the one failure an idempotent step is retried on).
    pub fn is_timeout(self) -> bool {
        self == RunErrorKind::Device(ErrorKind::Timeout)
    }
}

impl From<ErrorKind> for RunErrorKind {
    fn from(k: ErrorKind) -> Self {
        RunErrorKind::Device(k)
    }
}

impl From<&crate::storage::StorageError> for RunErrorKind {
    fn from(e: &crate::storage::StorageError) -> Self {
        use crate::storage::StorageError as S;
        RunErrorKind::Storage(match e {
            S::Sqlite { .. } => StorageFailure::Sqlite,
            S::Io { .. } => StorageFailure::Io,
            S::Corrupt { .. } => StorageFailure::Corrupt,
            S::NoSpace { .. } => StorageFailure::NoSpace,
            S::Reserve { .. } => StorageFailure::Reserve,
            // A run's chunks are not where keys and ids are looked up; should they ever fail
            // that way, the request the storage refused is the closest class.
            S::Invalid { .. } | S::DuplicateIdempotencyKey { .. } | S::NotFound { .. } => {
                StorageFailure::Invalid
            }
        })
    }
}

impl From<&crate::error::Error> for RunErrorKind {
    fn from(e: &crate::error::Error) -> Self {
        use crate::error::Error as E;
        match e {
            E::Io { .. } => RunErrorKind::Io,
            E::RunFolder { .. } => RunErrorKind::RunFolder,
            E::Rig { .. } => RunErrorKind::Unavailable,
            E::Storage(e) => RunErrorKind::from(e),
            E::Layout(_)
            | E::Scene(_)
            | E::Physics(_)
            | E::Invalid { .. }
            | E::Instrument(_)
            | E::Calibration(_) => RunErrorKind::InvalidInput,
        }
    }
}

impl std::fmt::Display for RunErrorKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl Serialize for RunErrorKind {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.as_str())
    }
}

impl<'de> Deserialize<'de> for RunErrorKind {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let name = String::deserialize(d)?;
        RunErrorKind::from_name(&name)
            .ok_or_else(|| serde::de::Error::custom(format!("unknown run error kind `{name}`")))
    }
}

/// An idempotent step that timed out and was tried once more: the run's record of it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Retry {
    /// `dmd`, `pulser` or `detector`.
    pub device: String,
    /// The operation, e.g. `disarm`.
    pub operation: String,
    /// Index of the pattern under way, if any.
    pub pattern: Option<u64>,
    /// The timeout of the first attempt.
    pub message: String,
    /// Whether the second attempt succeeded (if not, its failure is the run's error).
    pub succeeded: bool,
}

/// The device and operation a run failed in.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunError {
    /// `dmd`, `pulser` or `detector` (or `engine`).
    pub device: String,
    /// The operation, e.g. `load_frame`.
    pub operation: String,
    /// The class of the failure.
    pub kind: RunErrorKind,
    /// The device's message.
    pub message: String,
    /// Index of the pattern under way.
    pub pattern: Option<u64>,
}

/// What to acquire.
#[derive(Debug, Clone)]
pub struct AcquisitionPlan {
    /// Number of patterns.
    pub patterns: usize,
    /// Pattern seed.
    pub seed: u64,
    /// Which patterns to project; pattern `m` is `pattern_bits(family, seed, m, ..)`, so a run
    /// folder's `patterns.npy` can be regenerated from the spec.
    pub family: PatternFamily,
    /// Pulser settings (software trigger, one burst per pattern).
    pub pulser: PulserSettings,
    /// Histogram time axis.
    pub bins: BinSettings,
    /// Whether the laser emits ([`LaserUse::Emit`]) or the run measures dark frames.
    pub laser: LaserUse,
}

/// What the laser does during a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LaserUse {
    /// A burst per pattern: the normal run.
    #[default]
    Emit,
    /// Dark frames for a calibration's floor: the pulser is configured but never armed, the
    /// DMD stays parked, and the detector integrates each frame for as long as a burst of the
    /// plan would last ([`r3dcgi_drivers::BucketDetector::integrate_dark`]). The patterns
    /// recorded are all dark.
    Dark,
}

/// What an acquisition produced.
#[derive(Debug)]
pub struct AcquisitionOutcome {
    /// How it ended.
    pub status: RunStatus,
    /// The patterns that were completed (histogram received).
    pub patterns: PatternSet,
    /// Their histograms, in order.
    pub histograms: Vec<Histogram>,
    /// The failure, if any.
    pub error: Option<RunError>,
    /// Idempotent steps that timed out and were tried again.
    pub retries: Vec<Retry>,
    /// The final make-safe.
    pub safety: SafetyReport,
}

/// Deadlines of each step, derived from the plan so a slow but healthy device is not cut off.
#[derive(Debug, Clone, Copy)]
pub struct Deadlines {
    /// Frame upload.
    pub load_frame: Duration,
    /// Mirror reset.
    pub show: Duration,
    /// One burst.
    pub fire: Duration,
    /// Detector begin and end.
    pub detector: Duration,
    /// Configure and arm.
    pub setup: Duration,
}

impl Deadlines {
    /// Generous margins over the hardware's nominal times: a frame is ~98 kB over USB 2.0 (about
    /// 5 ms, seconds when the host is loaded), a burst lasts `pulses x period`, and a histogram
    /// read-out needs the burst plus a serial round trip.
    pub fn for_plan(plan: &AcquisitionPlan) -> Self {
        let burst = plan.pulser.period_s * f64::from(plan.pulser.pulses_per_trigger);
        Self {
            load_frame: Duration::from_secs(5),
            show: Duration::from_secs(1),
            fire: Duration::from_secs_f64((burst * 4.0 + 1.0).min(3600.0)),
            detector: Duration::from_secs_f64((burst * 2.0 + 2.0).min(3600.0)),
            setup: Duration::from_secs(5),
        }
    }
}

/// The key of the sequence `plan` projects over `cells` cells: what a DMD with the
/// pattern-sequence capability must hold for the engine to skip the frames (see
/// [`r3dcgi_sim::devices::PatternSequence`]).
pub fn pattern_sequence_key(plan: &AcquisitionPlan, cells: usize) -> SequenceKey {
    SequenceKey {
        family: plan.family.as_str().to_owned(),
        seed: plan.seed,
        cells,
    }
}

/// Whether `dmd` holds this run's patterns itself, so that no frame need be drawn or uploaded:
/// only when the sequence its capability names is exactly the one the plan would generate.
fn holds_sequence(dmd: &dyn Dmd, key: &SequenceKey) -> bool {
    dmd.pattern_sequence().is_some_and(|c| &c.key == key)
}

/// Why a step did not complete.
enum StepError {
    /// The device failed or missed its deadline.
    Device(RunError),
    /// A stop was asked for while the step was in flight.
    Stopped,
}

impl From<RunError> for StepError {
    fn from(e: RunError) -> Self {
        StepError::Device(e)
    }
}

#[allow(clippy::too_many_arguments)]
async fn step<T, E: std::fmt::Display>(
    control: &RunControl,
    device: DeviceRole,
    operation: &str,
    deadline: Duration,
    pattern: Option<u64>,
    kind_of: impl Fn(&E) -> ErrorKind,
    fut: impl Future<Output = Result<T, E>>,
) -> Result<T, StepError> {
    let outcome = tokio::select! {
        biased;
        () = control.stopped() => return Err(StepError::Stopped),
        r = tokio::time::timeout(deadline, fut) => r,
    };
    let result = match outcome {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(e)) => Err(RunError {
            device: device.as_str().into(),
            operation: operation.into(),
            kind: kind_of(&e).into(),
            message: e.to_string(),
            pattern,
        }),
        Err(_) => Err(RunError {
            device: device.as_str().into(),
            operation: operation.into(),
            kind: ErrorKind::Timeout.into(),
            message: format!(
                "{device} did not complete {operation} within {:.3} s",
                deadline.as_secs_f64()
            ),
            pattern,
        }),
    };
    result.map_err(StepError::Device)
}

/// Runs `plan` on `rig` over `layout`. `stop` is checked between patterns (a step in flight
/// finishes first); `on_pattern` sees each histogram as soon as it is received.
pub async fn acquire(
    rig: &mut Rig,
    layout: &Layout,
    plan: &AcquisitionPlan,
    stop: Arc<AtomicBool>,
    on_pattern: impl FnMut(usize, &Histogram) + Send,
) -> AcquisitionOutcome {
    let control = RunControl::with_flag(stop);
    let mut sink = on_pattern;
    acquire_with(rig, layout, plan, &control, &mut sink, &|| Ok(())).await
}

/// Runs `plan` on `rig` over `layout` under `control`. Every histogram goes to `sink`, and a
/// pattern counts as completed only once the sink took it. `permit` is asked before the laser is
/// armed and before each pattern (the interlock); a refusal fails the run.
pub async fn acquire_with(
    rig: &mut Rig,
    layout: &Layout,
    plan: &AcquisitionPlan,
    control: &RunControl,
    sink: &mut dyn PatternSink,
    permit: &(dyn Fn() -> Result<(), String> + Sync),
) -> AcquisitionOutcome {
    let mut patterns = PatternSet::new(layout.len());
    let mut histograms = Vec::with_capacity(plan.patterns.min(1 << 20));
    let mut retries = Vec::new();
    let result = run_patterns(
        rig,
        layout,
        plan,
        control,
        Measured {
            patterns: &mut patterns,
            histograms: &mut histograms,
            retries: &mut retries,
        },
        sink,
        permit,
    )
    .await;
    let safety = rig.make_safe().await;
    let (status, error) = match result {
        Ok(()) => (RunStatus::Succeeded, None),
        Err(StepError::Device(e)) => (RunStatus::Failed, Some(e)),
        Err(StepError::Stopped) => match control.reason() {
            Some(StopReason::Cancel) => (RunStatus::Cancelled, None),
            Some(StopReason::SafetyStop) => (
                RunStatus::Failed,
                Some(RunError {
                    device: "engine".into(),
                    operation: "safety-stop".into(),
                    kind: RunErrorKind::SafetyStop,
                    // Says what the make-safe just confirmed, never more.
                    message: format!(
                        "stopped by a safety stop request: {}, {}",
                        if safety.laser_disarmed {
                            "laser disarmed"
                        } else {
                            "the laser could NOT be confirmed disarmed"
                        },
                        if safety.dmd_parked {
                            "DMD parked"
                        } else {
                            "the DMD could not be confirmed parked"
                        }
                    ),
                    pattern: Some(histograms.len() as u64),
                }),
            ),
            Some(StopReason::Interlock) => (
                RunStatus::Failed,
                Some(RunError {
                    device: "interlock".into(),
                    operation: "permit".into(),
                    kind: RunErrorKind::Interlock,
                    message: "the interlock withdrew permission to emit".into(),
                    pattern: Some(histograms.len() as u64),
                }),
            ),
            Some(StopReason::Shutdown) | None => (RunStatus::Interrupted, None),
        },
    };
    AcquisitionOutcome {
        status,
        patterns,
        histograms,
        error,
        retries,
        safety,
    }
}

fn interlock_error(message: String, pattern: Option<u64>) -> RunError {
    RunError {
        device: "interlock".into(),
        operation: "permit".into(),
        kind: RunErrorKind::Interlock,
        message,
        pattern,
    }
}

/// Runs `$step` (a [`step`] call on an idempotent operation: park, disarm, configure) and, if
/// the device timed out, once more, recording the retry in `$retries` with a warning. Only a
/// timeout is retried: it may be a lost reply on a busy link, while any other failure says
/// something about the device that a second attempt would not change. The step expression is
/// evaluated afresh for the second attempt.
macro_rules! idempotent {
    ($retries:expr, $step:expr) => {{
        match $step.await {
            Err(StepError::Device(first)) if first.kind.is_timeout() => {
                tracing::warn!(
                    device = %first.device,
                    operation = %first.operation,
                    "{}; retrying once, the operation being idempotent",
                    first.message
                );
                let again = $step.await;
                $retries.push(Retry {
                    device: first.device,
                    operation: first.operation,
                    pattern: first.pattern,
                    message: first.message,
                    succeeded: again.is_ok(),
                });
                again
            }
            other => other,
        }
    }};
}

/// What a run collects as it goes, kept by the caller whatever ends the run.
struct Measured<'a> {
    patterns: &'a mut PatternSet,
    histograms: &'a mut Vec<Histogram>,
    retries: &'a mut Vec<Retry>,
}

async fn run_patterns(
    rig: &mut Rig,
    layout: &Layout,
    plan: &AcquisitionPlan,
    control: &RunControl,
    measured: Measured<'_>,
    sink: &mut dyn PatternSink,
    permit: &(dyn Fn() -> Result<(), String> + Sync),
) -> Result<(), StepError> {
    let Measured {
        patterns,
        histograms,
        retries,
    } = measured;
    let d = Deadlines::for_plan(plan);
    let Rig {
        dmd,
        pulser,
        detector,
    } = rig;
    let pe = |e: &r3dcgi_drivers::PulserError| e.kind();
    let de = |e: &r3dcgi_drivers::DetectorError| e.kind();
    let me = |e: &r3dcgi_drivers::DmdError| e.kind();
    // Start from a known safe state: no emission before the run is set up.
    idempotent!(
        retries,
        step(
            control,
            DeviceRole::Pulser,
            "disarm",
            d.setup,
            None,
            pe,
            pulser.disarm(),
        )
    )?;
    idempotent!(
        retries,
        step(
            control,
            DeviceRole::Detector,
            "configure",
            d.setup,
            None,
            de,
            detector.configure(&plan.bins),
        )
    )?;
    idempotent!(
        retries,
        step(
            control,
            DeviceRole::Pulser,
            "configure",
            d.setup,
            None,
            pe,
            pulser.configure(&plan.pulser),
        )
    )?;
    if plan.patterns == 0 {
        return Ok(());
    }
    if plan.laser == LaserUse::Dark {
        return run_dark_frames(
            control, dmd, detector, layout, plan, &d, patterns, histograms, sink,
        )
        .await;
    }
    let words = layout.len().div_ceil(64);
    let mut bits = vec![0u64; words];
    let mut next_bits = vec![0u64; words];
    let mut frame = DmdFrame::dark();
    pattern_bits(plan.family, plan.seed, 0, layout.len(), &mut bits);
    // A DMD that holds the sequence shows pattern m at its m-th reset after a park; parking
    // before the laser is armed emits nothing.
    let sequenced = holds_sequence(dmd.as_ref(), &pattern_sequence_key(plan, layout.len()));
    let on_trigger = dmd.switches_on_trigger();
    if sequenced {
        idempotent!(
            retries,
            step(
                control,
                DeviceRole::Dmd,
                "park",
                d.setup,
                None,
                me,
                dmd.park(),
            )
        )?;
    } else {
        render_frame(layout, &bits, &mut frame);
        step(
            control,
            DeviceRole::Dmd,
            "load_frame",
            d.load_frame,
            Some(0),
            me,
            dmd.load_frame(&frame),
        )
        .await?;
    }
    permit().map_err(|m| interlock_error(m, Some(0)))?;
    step(
        control,
        DeviceRole::Pulser,
        "arm",
        d.setup,
        None,
        pe,
        pulser.arm(),
    )
    .await?;
    for m in 0..plan.patterns {
        if control.reason().is_some() {
            return Err(StepError::Stopped);
        }
        let idx = Some(m as u64);
        permit().map_err(|msg| interlock_error(msg, idx))?;
        if on_trigger {
            // The pulser's burst start switches the mirrors: stage the switch before firing.
            step(
                control,
                DeviceRole::Dmd,
                "stage_show",
                d.show,
                idx,
                me,
                dmd.stage_show(),
            )
            .await?;
        } else {
            step(
                control,
                DeviceRole::Dmd,
                "show_loaded",
                d.show,
                idx,
                me,
                dmd.show_loaded(),
            )
            .await?;
        }
        step(
            control,
            DeviceRole::Detector,
            "begin_pattern",
            d.detector,
            idx,
            de,
            detector.begin_pattern(m as u64),
        )
        .await?;
        let has_next = m + 1 < plan.patterns;
        if has_next {
            pattern_bits(
                plan.family,
                plan.seed,
                m as u64 + 1,
                layout.len(),
                &mut next_bits,
            );
            if !sequenced {
                render_frame(layout, &next_bits, &mut frame);
            }
        }
        // The burst and read-out of pattern m overlap the upload of pattern m + 1.
        let measure = async {
            step(
                control,
                DeviceRole::Pulser,
                "fire",
                d.fire,
                idx,
                pe,
                pulser.fire(),
            )
            .await?;
            step(
                control,
                DeviceRole::Detector,
                "end_pattern",
                d.detector,
                idx,
                de,
                detector.end_pattern(m as u64),
            )
            .await
        };
        let upload = async {
            // A trigger-switched DMD first confirms that pattern m's burst switched it: until
            // then the next upload would take the staged switch away.
            let confirmed = if on_trigger {
                step(
                    control,
                    DeviceRole::Dmd,
                    "confirm_shown",
                    d.show,
                    idx,
                    me,
                    dmd.confirm_shown(),
                )
                .await
            } else {
                Ok(())
            };
            if confirmed.is_err() {
                return (confirmed, Ok(()));
            }
            let uploaded = if has_next && !sequenced {
                step(
                    control,
                    DeviceRole::Dmd,
                    "load_frame",
                    d.load_frame,
                    Some(m as u64 + 1),
                    me,
                    dmd.load_frame(&frame),
                )
                .await
            } else {
                Ok(())
            };
            (confirmed, uploaded)
        };
        let (measured, (confirmed, uploaded)) = tokio::join!(measure, upload);
        let h = measured?;
        // Without the confirmation the burst may have met the previous pattern's mirrors.
        confirmed?;
        if h.counts.len() != plan.bins.bins as usize {
            return Err(RunError {
                device: "detector".into(),
                operation: "end_pattern".into(),
                kind: ErrorKind::Protocol.into(),
                message: format!(
                    "histogram of pattern {m} has {} bins, expected {}",
                    h.counts.len(),
                    plan.bins.bins
                ),
                pattern: idx,
            }
            .into());
        }
        // What was measured is kept even when the next upload failed.
        sink.pattern(m, &bits, &h)?;
        patterns.push_words(&bits);
        histograms.push(h);
        uploaded?;
        std::mem::swap(&mut bits, &mut next_bits);
    }
    Ok(())
}

/// The dark frames of a [`LaserUse::Dark`] plan. No interlock permit is asked: nothing here
/// can emit, since the pulser was disarmed at the start and is never armed (a dark run must be
/// possible exactly when emission is forbidden).
#[allow(clippy::too_many_arguments)]
async fn run_dark_frames(
    control: &RunControl,
    dmd: &mut Box<dyn Dmd>,
    detector: &mut Box<dyn r3dcgi_drivers::BucketDetector>,
    layout: &Layout,
    plan: &AcquisitionPlan,
    d: &Deadlines,
    patterns: &mut PatternSet,
    histograms: &mut Vec<Histogram>,
    sink: &mut dyn PatternSink,
) -> Result<(), StepError> {
    let me = |e: &r3dcgi_drivers::DmdError| e.kind();
    let de = |e: &r3dcgi_drivers::DetectorError| e.kind();
    // Parked mirrors: whatever light leaks in reaches the detector as it would in a bright
    // frame's background, but no pattern does.
    step(
        control,
        DeviceRole::Dmd,
        "park",
        d.setup,
        None,
        me,
        dmd.park(),
    )
    .await?;
    let dark = vec![0u64; layout.len().div_ceil(64)];
    let (periods, period_s) = (plan.pulser.pulses_per_trigger, plan.pulser.period_s);
    for m in 0..plan.patterns {
        if control.reason().is_some() {
            return Err(StepError::Stopped);
        }
        let idx = Some(m as u64);
        step(
            control,
            DeviceRole::Detector,
            "begin_pattern",
            d.detector,
            idx,
            de,
            detector.begin_pattern(m as u64),
        )
        .await?;
        step(
            control,
            DeviceRole::Detector,
            "integrate_dark",
            d.fire,
            idx,
            de,
            detector.integrate_dark(m as u64, periods, period_s),
        )
        .await?;
        let h = step(
            control,
            DeviceRole::Detector,
            "end_pattern",
            d.detector,
            idx,
            de,
            detector.end_pattern(m as u64),
        )
        .await?;
        if h.counts.len() != plan.bins.bins as usize {
            return Err(RunError {
                device: "detector".into(),
                operation: "end_pattern".into(),
                kind: ErrorKind::Protocol.into(),
                message: format!(
                    "dark frame {m} has {} bins, expected {}",
                    h.counts.len(),
                    plan.bins.bins
                ),
                pattern: idx,
            }
            .into());
        }
        sink.pattern(m, &dark, &h)?;
        patterns.push_words(&dark);
        histograms.push(h);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::layout::LayoutSpec;
    use crate::imaging::recon::Method;
    use crate::run::RunRequest;
    use crate::run::{self, Backend, SimulateRequest};
    use r3dcgi_sim::{Scene, SimTiming, SimWorld};

    fn request(family: PatternFamily) -> SimulateRequest {
        SimulateRequest {
            run: RunRequest {
                layout: LayoutSpec::cartesian(16, 16, 25.0),
                sampling_ratio: 0.25,
                seed: 11,
                patterns: family,
                method: Method::Gi,
                pulses_per_pattern: 3,
                repetition_rate_hz: run::DEFAULT_REPETITION_RATE_HZ,
                image_size: 32,
                bins: run::DEFAULT_BINS,
                bin_width_ps: run::DEFAULT_BIN_WIDTH_S * 1e12,
                offset_ns: 0.0,
                pulse_energy_j: None,
                inject: Vec::new(),
                true_instrument: None,
                calibration: None,
            },
            scene: "pentagram".into(),
            timing: SimTiming::Fast,
            backend: Backend::Sim,
            out: std::path::PathBuf::new(),
        }
    }

    /// The same world without the stored sequence: every pattern goes through a drawn frame.
    fn frame_rig(prepared: &run::PreparedRun) -> Rig {
        let model = run::forward_model(prepared).expect("model");
        SimWorld::new(model, prepared.spec.noise_seed, SimTiming::Fast).rig()
    }

    #[tokio::test]
    async fn a_dmd_holding_the_sequence_records_what_uploaded_frames_would() {
        for family in [
            PatternFamily::Bernoulli,
            PatternFamily::Complementary,
            PatternFamily::Hadamard,
        ] {
            let scene = Scene::builtin("pentagram").expect("scene");
            let prepared = run::prepare(&request(family), scene).expect("prepare");
            let (mut stored, _) = run::open_sim_rig(&prepared, Backend::Sim, &[])
                .await
                .expect("rig");
            let key = pattern_sequence_key(&prepared.plan, prepared.layout.len());
            assert!(holds_sequence(stored.dmd.as_ref(), &key), "{family:?}");
            let mut framed = frame_rig(&prepared);
            assert!(!holds_sequence(framed.dmd.as_ref(), &key));
            let stop = || Arc::new(AtomicBool::new(false));
            let layout = &prepared.layout;
            // Twice on the stored rig: the second run starts from the first pattern again.
            for _ in 0..2 {
                let a = acquire(&mut stored, layout, &prepared.plan, stop(), |_, _| {}).await;
                let b = acquire(&mut framed, layout, &prepared.plan, stop(), |_, _| {}).await;
                assert_eq!(a.status, RunStatus::Succeeded, "{:?}", a.error);
                assert_eq!(a.histograms.len(), prepared.plan.patterns);
                assert_eq!(a.patterns, b.patterns, "{family:?}");
                assert_eq!(a.histograms, b.histograms, "{family:?}");
                assert!(a.safety.dmd_parked && a.safety.laser_disarmed);
            }
            // A plan the stored sequence is not (another seed) uploads its frames instead.
            let mut other = prepared.plan.clone();
            other.seed += 1;
            let a = acquire(&mut stored, layout, &other, stop(), |_, _| {}).await;
            let b = acquire(&mut framed, layout, &other, stop(), |_, _| {}).await;
            assert_eq!(a.status, RunStatus::Succeeded, "{:?}", a.error);
            assert_eq!(a.histograms, b.histograms, "{family:?}");
        }
    }

    /// The emulated rig with the pulser's trigger wired to the D4100's external-reset input:
    /// the engine stages each switch, the burst start performs it, and the histograms are the
    /// ones the software-reset rig records for the same seed.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn external_reset_on_the_pulser_edge_records_what_software_reset_does() {
        let scene = Scene::builtin("pentagram").expect("scene");
        let mut req = request(PatternFamily::Bernoulli);
        req.backend = Backend::Emulated;
        req.run.sampling_ratio = 0.05;
        let prepared = run::prepare(&req, scene).expect("prepare");
        let layout = &prepared.layout;
        let mut results = Vec::new();
        for wired in [false, true] {
            let model = run::forward_model(&prepared).expect("model");
            let world = SimWorld::new(model, prepared.spec.noise_seed, SimTiming::Fast);
            let mut emu = r3dcgi_sim::emulated::EmulatedRig::start_wired(
                &world,
                r3dcgi_sim::faults::FaultPlan::none(),
                wired,
            )
            .await
            .expect("emulated rig");
            let mut rig = emu.take_rig().expect("rig");
            assert_eq!(rig.dmd.switches_on_trigger(), wired);
            let stop = Arc::new(AtomicBool::new(false));
            let r = acquire(&mut rig, layout, &prepared.plan, stop, |_, _| {}).await;
            assert_eq!(
                r.status,
                RunStatus::Succeeded,
                "wired {wired}: {:?}",
                r.error
            );
            assert_eq!(r.histograms.len(), prepared.plan.patterns);
            assert!(r.safety.dmd_parked && r.safety.laser_disarmed);
            // Every pattern was one mirror reset, by USB command or by the trigger edge.
            assert_eq!(
                emu.dmd_board.mirror_resets(),
                prepared.plan.patterns as u64,
                "wired {wired}"
            );
            results.push(r.histograms);
        }
        assert!(results[0].iter().any(|h| h.counts.iter().any(|&c| c > 0)));
        assert_eq!(results[0], results[1]);
    }

    #[tokio::test]
    async fn a_dark_run_never_arms_the_laser_and_records_the_floor_only() {
        let scene = Scene::builtin("pentagram").expect("scene");
        let prepared = run::prepare(&request(PatternFamily::Bernoulli), scene).expect("prepare");
        let model = run::forward_model(&prepared).expect("model");
        let world = SimWorld::new(model, prepared.spec.noise_seed, SimTiming::Fast);
        let mut rig = world.rig();
        let mut plan = prepared.plan.clone();
        plan.laser = LaserUse::Dark;
        plan.patterns = 20;
        // Enough pulse periods per frame that the floor is about one count per bin.
        plan.pulser.pulses_per_trigger = 100_000;
        let stop = Arc::new(AtomicBool::new(false));
        let out = acquire(&mut rig, &prepared.layout, &plan, stop, |_, _| {}).await;
        assert_eq!(out.status, RunStatus::Succeeded, "{:?}", out.error);
        assert_eq!(world.pulses_emitted(), 0);
        assert_eq!(out.histograms.len(), 20);
        assert!(out.safety.dmd_parked && out.safety.laser_disarmed);
        for m in 0..20 {
            assert!(out.patterns.pattern(m).iter().all(|&w| w == 0));
        }
        let detector = r3dcgi_sim::scene::Detector::default();
        let per_bin = (detector.dark_count_rate_hz + detector.ambient_rate_hz)
            * plan.bins.bin_width_s
            * f64::from(plan.pulser.pulses_per_trigger);
        let total: u64 = out
            .histograms
            .iter()
            .flat_map(|h| h.counts.iter().map(|&c| u64::from(c)))
            .sum();
        let mean = total as f64 / (20.0 * f64::from(plan.bins.bins));
        assert!((mean / per_bin - 1.0).abs() < 0.05, "{mean} vs {per_bin}");
    }

    /// Runs `family`'s plan on the simulated (or emulated) rig of `backend` with `faults`.
    async fn run_with_faults(
        backend: Backend,
        faults: &[&str],
    ) -> (AcquisitionOutcome, run::PreparedRun) {
        let scene = Scene::builtin("pentagram").expect("scene");
        let mut req = request(PatternFamily::Bernoulli);
        req.backend = backend;
        req.run.sampling_ratio = 0.05;
        req.run.inject = faults.iter().map(|f| f.to_string()).collect();
        let prepared = run::prepare(&req, scene).expect("prepare");
        let (mut rig, _emulators) = run::open_sim_rig(&prepared, backend, &prepared.faults)
            .await
            .expect("rig");
        let stop = Arc::new(AtomicBool::new(false));
        let outcome = acquire(&mut rig, &prepared.layout, &prepared.plan, stop, |_, _| {}).await;
        (outcome, prepared)
    }

    #[test]
    fn run_error_kinds_are_written_as_before_and_read_back() {
        let mut names = Vec::new();
        for k in ErrorKind::ALL
            .into_iter()
            .map(RunErrorKind::Device)
            .chain(RunErrorKind::ENGINE)
        {
            let json = serde_json::to_value(k).expect("serialises");
            assert_eq!(json, serde_json::Value::from(k.as_str()));
            let back: RunErrorKind = serde_json::from_value(json).expect("reads back");
            assert_eq!(back, k);
            names.push(k.as_str());
        }
        // The strings run folders written before the kinds were typed hold.
        for old in [
            "timeout",
            "disconnected",
            "protocol",
            "device",
            "safety-stop",
            "interlock",
            "unavailable",
            "panic",
            "storage-io",
        ] {
            assert!(names.contains(&old), "{old}");
        }
        let unique: std::collections::HashSet<_> = names.iter().collect();
        assert_eq!(unique.len(), names.len(), "one name per kind");
        assert!(serde_json::from_str::<RunErrorKind>("\"oops\"").is_err());
        let e = RunError {
            device: "pulser".into(),
            operation: "fire".into(),
            kind: ErrorKind::Timeout.into(),
            message: "m".into(),
            pattern: Some(3),
        };
        let json = serde_json::to_value(&e).expect("serialises");
        assert_eq!(json["kind"], "timeout");
        assert_eq!(serde_json::from_value::<RunError>(json).expect("reads"), e);
    }

    /// A single timeout of an idempotent step (the initial disarm, the detector's or the
    /// pulser's configure, the park that rewinds a stored sequence) is retried once: the run
    /// succeeds, measures what a clean run measures, and records the retry.
    #[tokio::test]
    async fn a_timed_out_idempotent_step_is_retried_once_and_recorded() {
        let (clean, _) = run_with_faults(Backend::Sim, &[]).await;
        assert_eq!(clean.status, RunStatus::Succeeded, "{:?}", clean.error);
        assert!(clean.retries.is_empty());
        for (fault, device, operation) in [
            ("disarm-timeout@0", "pulser", "disarm"),
            ("configure-timeout@0", "detector", "configure"),
            ("park-timeout@0", "dmd", "park"),
        ] {
            let (r, _) = run_with_faults(Backend::Sim, &[fault]).await;
            assert_eq!(r.status, RunStatus::Succeeded, "{fault}: {:?}", r.error);
            assert_eq!(r.retries.len(), 1, "{fault}: {:?}", r.retries);
            let retry = &r.retries[0];
            assert_eq!(
                (retry.device.as_str(), retry.operation.as_str()),
                (device, operation),
                "{fault}"
            );
            assert!(
                retry.succeeded && retry.message.contains(operation),
                "{retry:?}"
            );
            assert_eq!(r.histograms, clean.histograms, "{fault}");
            assert!(r.safety.laser_disarmed && r.safety.dmd_parked);
        }
    }

    /// A timeout that repeats on the retry fails the run with the typed timeout kind, before
    /// anything is emitted, and the retry is recorded as failed.
    #[tokio::test]
    async fn a_timeout_on_the_retry_too_fails_the_run() {
        let (r, _) = run_with_faults(Backend::Sim, &["disarm-timeout@0", "disarm-timeout@0"]).await;
        assert_eq!(r.status, RunStatus::Failed);
        let e = r.error.expect("error");
        assert_eq!(e.kind, RunErrorKind::Device(ErrorKind::Timeout));
        assert_eq!(
            (e.device.as_str(), e.operation.as_str()),
            ("pulser", "disarm")
        );
        assert_eq!(r.retries.len(), 1);
        assert!(!r.retries[0].succeeded);
        assert!(r.histograms.is_empty());
    }

    /// The final make-safe retries a timed-out disarm too, and says so in its report.
    #[tokio::test]
    async fn the_make_safe_retries_a_timed_out_disarm() {
        let (probe, prepared) = run_with_faults(Backend::Sim, &[]).await;
        let bursts = probe.histograms.len();
        assert_eq!(bursts, prepared.plan.patterns);
        // The engine's own disarm is at burst 0; the make-safe's comes after the last burst.
        let fault = format!("disarm-timeout@{bursts}");
        let (r, _) = run_with_faults(Backend::Sim, &[fault.as_str()]).await;
        assert_eq!(r.status, RunStatus::Succeeded, "{:?}", r.error);
        assert!(r.safety.laser_disarmed, "{:?}", r.safety);
        assert_eq!(r.safety.errors.len(), 1, "{:?}", r.safety);
        assert!(
            r.safety.errors[0].contains("pulser disarm"),
            "{:?}",
            r.safety
        );
    }

    /// Showing, firing and reading are not idempotent (a second fire is a second burst, a
    /// second read another pattern): a timeout there fails the run at once with the driver's
    /// typed kind, and nothing is retried.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_timeout_on_fire_or_read_fails_the_run_without_a_retry() {
        for (fault, device, operation, at) in [
            ("serial-timeout@3", "pulser", "fire", 3),
            ("frame-timeout@2", "detector", "end_pattern", 2),
        ] {
            let (r, _) = run_with_faults(Backend::Emulated, &[fault]).await;
            assert_eq!(r.status, RunStatus::Failed, "{fault}");
            let e = r.error.expect("error");
            assert_eq!(
                e.kind,
                RunErrorKind::Device(ErrorKind::Timeout),
                "{fault}: {e:?}"
            );
            assert_eq!(
                (e.device.as_str(), e.operation.as_str(), e.pattern),
                (device, operation, Some(at)),
                "{fault}"
            );
            assert!(r.retries.is_empty(), "{fault}: {:?}", r.retries);
            assert_eq!(r.histograms.len(), at as usize, "{fault}");
            assert!(
                r.safety.laser_disarmed && r.safety.dmd_parked,
                "{:?}",
                r.safety
            );
        }
    }
}
