//! The acquisition engine: drives one [`Rig`] through a pattern sequence.
//!
//! Per pattern: upload the frame, switch the mirrors, open the detector, fire the burst, read the
//! histogram. Every step has a deadline and a timeout names the device and the operation; on any
//! failure, cancel or the end of the run the rig is made safe (laser disarmed, DMD parked), and
//! everything measured up to then is kept.

use crate::imaging::layout::Layout;
use crate::imaging::patterns::{bernoulli_pattern, render_frame, PatternSet};
use r3dcgi_drivers::{
    BinSettings, DeviceRole, DmdFrame, ErrorKind, Histogram, PulserSettings, Rig, SafetyReport,
};
use serde::Serialize;
use std::future::Future;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RunStatus {
    /// Every pattern was acquired.
    Succeeded,
    /// A device failed; the patterns before the failure are kept.
    Failed,
    /// Stopped from outside (signal, cancel); the patterns before the stop are kept.
    Interrupted,
}

/// The device and operation a run failed in.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunError {
    /// `dmd`, `pulser` or `detector` (or `engine`).
    pub device: String,
    /// The operation, e.g. `load_frame`.
    pub operation: String,
    /// The class of the failure.
    pub kind: String,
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
    /// Pulser settings (software trigger, one burst per pattern).
    pub pulser: PulserSettings,
    /// Histogram time axis.
    pub bins: BinSettings,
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
    /// Generous margins over the hardware's nominal times.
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

async fn step<T, E: std::fmt::Display>(
    device: DeviceRole,
    operation: &str,
    deadline: Duration,
    pattern: Option<u64>,
    kind_of: impl Fn(&E) -> ErrorKind,
    fut: impl Future<Output = Result<T, E>>,
) -> Result<T, RunError> {
    match tokio::time::timeout(deadline, fut).await {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(e)) => Err(RunError {
            device: device.as_str().into(),
            operation: operation.into(),
            kind: kind_of(&e).as_str().into(),
            message: e.to_string(),
            pattern,
        }),
        Err(_) => Err(RunError {
            device: device.as_str().into(),
            operation: operation.into(),
            kind: ErrorKind::Timeout.as_str().into(),
            message: format!(
                "{device} did not complete {operation} within {:.3} s",
                deadline.as_secs_f64()
            ),
            pattern,
        }),
    }
}

/// Runs `plan` on `rig` over `layout`. `stop` is polled between patterns; `on_pattern` sees each
/// histogram as soon as it is received (the caller may persist it there).
pub async fn acquire(
    rig: &mut Rig,
    layout: &Layout,
    plan: &AcquisitionPlan,
    stop: Arc<AtomicBool>,
    mut on_pattern: impl FnMut(usize, &Histogram),
) -> AcquisitionOutcome {
    let mut patterns = PatternSet::new(layout.len());
    let mut histograms = Vec::with_capacity(plan.patterns);
    let result = run_patterns(
        rig,
        layout,
        plan,
        &stop,
        &mut patterns,
        &mut histograms,
        &mut on_pattern,
    )
    .await;
    let safety = rig.make_safe().await;
    let (status, error) = match result {
        Ok(()) if histograms.len() == plan.patterns => (RunStatus::Succeeded, None),
        Ok(()) => (RunStatus::Interrupted, None),
        Err(e) => (RunStatus::Failed, Some(e)),
    };
    AcquisitionOutcome {
        status,
        patterns,
        histograms,
        error,
        safety,
    }
}

async fn run_patterns(
    rig: &mut Rig,
    layout: &Layout,
    plan: &AcquisitionPlan,
    stop: &AtomicBool,
    patterns: &mut PatternSet,
    histograms: &mut Vec<Histogram>,
    on_pattern: &mut impl FnMut(usize, &Histogram),
) -> Result<(), RunError> {
    let d = Deadlines::for_plan(plan);
    // Start from a known safe state: no emission before the run is set up.
    step(
        DeviceRole::Pulser,
        "disarm",
        d.setup,
        None,
        |e: &r3dcgi_drivers::PulserError| e.kind(),
        rig.pulser.disarm(),
    )
    .await?;
    step(
        DeviceRole::Detector,
        "configure",
        d.setup,
        None,
        |e: &r3dcgi_drivers::DetectorError| e.kind(),
        rig.detector.configure(&plan.bins),
    )
    .await?;
    step(
        DeviceRole::Pulser,
        "configure",
        d.setup,
        None,
        |e: &r3dcgi_drivers::PulserError| e.kind(),
        rig.pulser.configure(&plan.pulser),
    )
    .await?;
    step(
        DeviceRole::Pulser,
        "arm",
        d.setup,
        None,
        |e: &r3dcgi_drivers::PulserError| e.kind(),
        rig.pulser.arm(),
    )
    .await?;
    let mut frame = DmdFrame::dark();
    let mut bits = vec![0u64; layout.len().div_ceil(64)];
    for m in 0..plan.patterns {
        if stop.load(Ordering::Relaxed) {
            return Ok(());
        }
        let idx = Some(m as u64);
        bernoulli_pattern(plan.seed, m as u64, layout.len(), &mut bits);
        render_frame(layout, &bits, &mut frame);
        step(
            DeviceRole::Dmd,
            "load_frame",
            d.load_frame,
            idx,
            |e: &r3dcgi_drivers::DmdError| e.kind(),
            rig.dmd.load_frame(&frame),
        )
        .await?;
        step(
            DeviceRole::Dmd,
            "show_loaded",
            d.show,
            idx,
            |e: &r3dcgi_drivers::DmdError| e.kind(),
            rig.dmd.show_loaded(),
        )
        .await?;
        step(
            DeviceRole::Detector,
            "begin_pattern",
            d.detector,
            idx,
            |e: &r3dcgi_drivers::DetectorError| e.kind(),
            rig.detector.begin_pattern(m as u64),
        )
        .await?;
        step(
            DeviceRole::Pulser,
            "fire",
            d.fire,
            idx,
            |e: &r3dcgi_drivers::PulserError| e.kind(),
            rig.pulser.fire(),
        )
        .await?;
        let h = step(
            DeviceRole::Detector,
            "end_pattern",
            d.detector,
            idx,
            |e: &r3dcgi_drivers::DetectorError| e.kind(),
            rig.detector.end_pattern(m as u64),
        )
        .await?;
        if h.counts.len() != plan.bins.bins as usize {
            return Err(RunError {
                device: "detector".into(),
                operation: "end_pattern".into(),
                kind: ErrorKind::Protocol.as_str().into(),
                message: format!(
                    "histogram of pattern {m} has {} bins, expected {}",
                    h.counts.len(),
                    plan.bins.bins
                ),
                pattern: idx,
            });
        }
        on_pattern(m, &h);
        patterns.push_words(&bits);
        histograms.push(h);
    }
    Ok(())
}
