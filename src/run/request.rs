//! What a run is asked to do ([`SimulateRequest`], [`Backend`]), its validation, and the
//! [`PreparedRun`] it resolves into.

use super::spec::{default_pulser, RunSpec};
use super::{MAX_PATTERNS, MAX_REPETITION_RATE_HZ};
use crate::acquire::AcquisitionPlan;
use crate::error::{Error, Result};
use crate::imaging::layout::{Layout, LayoutSpec};
use crate::imaging::patterns::PatternFamily;
use crate::imaging::recon::Method;
use crate::imaging::response::{InstrumentResponse, NominalResponse};
use r3dcgi_drivers::{BinSettings, PulserSettings};
use r3dcgi_instrument::Instrument;
use r3dcgi_sim::faults::Injection;
use r3dcgi_sim::{Scene, SimTiming};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// A request to simulate a run.
#[derive(Debug, Clone)]
pub struct SimulateRequest {
    /// Built-in scene name or scene file.
    pub scene: String,
    /// Layout.
    pub layout: LayoutSpec,
    /// Patterns per cell.
    pub sampling_ratio: f64,
    /// Pattern seed (noise seed derives from it).
    pub seed: u64,
    /// Which patterns the DMD projects.
    pub patterns: PatternFamily,
    /// Reconstruction method.
    pub method: Method,
    /// Laser pulses per pattern.
    pub pulses_per_pattern: u32,
    /// Pulse repetition rate inside a pattern's burst, Hz.
    pub repetition_rate_hz: f64,
    /// Histogram time axis.
    pub bins: BinSettings,
    /// Side of the slice images.
    pub image_size: usize,
    /// Timing of the simulated devices.
    pub timing: SimTiming,
    /// Which device backend the simulated scene is measured through.
    pub backend: Backend,
    /// Faults to inject (emulated backend only).
    pub faults: Vec<Injection>,
    /// Output folder.
    pub out: PathBuf,
}

/// How the simulated scene is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// The simulated devices call the physics directly.
    #[default]
    Sim,
    /// The real drivers talk, byte for byte, to emulators of the D4100 (USB), the BNC 575
    /// (serial, on a pseudo-terminal) and the histogram-frame detector (serial, on a
    /// pseudo-terminal).
    Emulated,
}

impl Backend {
    /// The name used in specs and summaries.
    pub fn as_str(self) -> &'static str {
        match self {
            Backend::Sim => "sim",
            Backend::Emulated => "emulated",
        }
    }
}

fn validate_request(req: &SimulateRequest, cells: usize) -> Result<usize> {
    if !(req.sampling_ratio.is_finite() && req.sampling_ratio > 0.0) {
        return Err(Error::invalid(
            "sampling_ratio",
            format!("must be a positive number, got {}", req.sampling_ratio),
        ));
    }
    let m = (req.sampling_ratio * cells as f64).round().max(1.0);
    if m > MAX_PATTERNS as f64 {
        return Err(Error::invalid(
            "sampling_ratio",
            format!(
                "{} x {cells} cells asks for {m} patterns; at most {MAX_PATTERNS}",
                req.sampling_ratio
            ),
        ));
    }
    if req.pulses_per_pattern == 0 {
        return Err(Error::invalid("pulses_per_pattern", "must be at least 1"));
    }
    if !(req.repetition_rate_hz.is_finite()
        && req.repetition_rate_hz > 0.0
        && req.repetition_rate_hz <= MAX_REPETITION_RATE_HZ)
    {
        return Err(Error::invalid(
            "repetition_rate_hz",
            format!(
                "must be a positive number up to {MAX_REPETITION_RATE_HZ} Hz, got {}",
                req.repetition_rate_hz
            ),
        ));
    }
    if !(8..=1024).contains(&req.image_size) {
        return Err(Error::invalid(
            "image_size",
            format!("must be in 8..=1024, got {}", req.image_size),
        ));
    }
    req.bins
        .validate()
        .map_err(|e| Error::invalid("bins", e.to_string()))?;
    Ok(m as usize)
}

/// Derives the detector-noise seed from the pattern seed, so one `--seed` repeats a whole run
/// while patterns and noise stay independent streams.
pub fn noise_seed(seed: u64) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xD1B5_4A32_D192_ED03
}

/// A run made ready to acquire: validated, resolved, with the spec it will be recorded under.
#[derive(Debug)]
pub struct PreparedRun {
    /// What `spec.json` will hold (the device descriptions are added once the rig is open).
    pub spec: RunSpec,
    /// The built layout.
    pub layout: Layout,
    /// The scene: its targets (simulated backends; none on hardware).
    pub scene: Scene,
    /// The nominal instrument's response: what the reconstruction assumes.
    pub nominal: NominalResponse,
    /// The true instrument of a simulated rig (what the forward model is built with); `None` on
    /// hardware.
    pub true_instrument: Option<Instrument>,
    /// What the engine acquires.
    pub plan: AcquisitionPlan,
    /// A measured calibration, when the run uses one (see [`PreparedRun::use_calibration`]).
    pub calibration: Option<std::sync::Arc<crate::calibration::Calibration>>,
}

impl PreparedRun {
    /// What this run's reconstruction knows about the instrument: the calibration when there is
    /// one, else the nominal instrument.
    pub fn response(&self) -> &dyn InstrumentResponse {
        match &self.calibration {
            Some(c) => c.as_ref(),
            None => &self.nominal,
        }
    }

    /// Makes the run use `calibration` (checked for the layout and age by the caller, which
    /// passes the warnings to record), expressed on the run's time axis and exposure, and names
    /// it in the spec.
    pub fn use_calibration(
        &mut self,
        calibration: &crate::calibration::Calibration,
        warnings: Vec<String>,
    ) {
        let matched = calibration.for_run(self.plan.bins, self.plan.pulser.pulses_per_trigger);
        self.spec.calibration = Some(matched.usage(warnings));
        self.calibration = Some(std::sync::Arc::new(matched));
    }
}

/// Validates `req` against `scene` and resolves everything a run needs.
pub fn prepare(req: &SimulateRequest, scene: Scene) -> Result<PreparedRun> {
    let layout = req.layout.build()?;
    prepare_built(req, scene, layout)
}

/// [`prepare`] with the layout already built from `req.layout` (building one takes tens of
/// milliseconds; callers that built it to check it need not build it twice).
pub fn prepare_built(req: &SimulateRequest, scene: Scene, layout: Layout) -> Result<PreparedRun> {
    let m = validate_request(req, layout.len())?;
    if req.backend == Backend::Sim
        && req
            .faults
            .iter()
            .any(|f| f.fault != r3dcgi_sim::faults::Fault::EnginePanic)
    {
        return Err(Error::invalid(
            "inject",
            "faults other than engine-panic are injected into the emulators: use --backend emulated",
        ));
    }
    if req.backend == Backend::Emulated
        && req
            .faults
            .iter()
            .any(|f| f.fault == r3dcgi_sim::faults::Fault::EnginePanic)
    {
        return Err(Error::invalid(
            "inject",
            "engine-panic acts on the simulated devices: use --backend sim",
        ));
    }
    let pulser = PulserSettings {
        pulses_per_trigger: req.pulses_per_pattern,
        period_s: 1.0 / req.repetition_rate_hz,
        ..default_pulser()
    };
    // The nominal instrument: the scene file's sections, else the default; the simulated rig's
    // true instrument: the nominal one.
    let nominal = scene.instrument_or_default();
    let true_instrument = nominal;
    let spec = RunSpec {
        r3dcgi_version: env!("CARGO_PKG_VERSION").into(),
        backend: req.backend.as_str().into(),
        scene_name: scene.name.clone(),
        scene: Some(scene.to_json()),
        instrument: Some(nominal),
        true_instrument: Some(true_instrument),
        layout: layout.resolved_spec(),
        sampling_ratio: req.sampling_ratio,
        patterns: m,
        pattern_family: req.patterns,
        seed: req.seed,
        noise_seed: noise_seed(req.seed),
        method: req.method,
        pulses_per_pattern: req.pulses_per_pattern,
        pulser,
        bins: req.bins,
        image_size: req.image_size,
        timing: req.timing,
        devices: serde_json::Value::Null,
        injected_faults: req.faults.iter().map(ToString::to_string).collect(),
        daemon: None,
        calibration: None,
    };
    let plan = AcquisitionPlan {
        patterns: m,
        seed: req.seed,
        family: req.patterns,
        pulser,
        bins: req.bins,
        laser: crate::acquire::LaserUse::Emit,
    };
    Ok(PreparedRun {
        spec,
        layout,
        scene,
        nominal: NominalResponse::new(nominal),
        true_instrument: Some(true_instrument),
        plan,
        calibration: None,
    })
}
