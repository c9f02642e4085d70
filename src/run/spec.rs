//! What a run folder records about its run: `spec.json` ([`RunSpec`]) and `summary.json`
//! ([`Summary`], [`SliceSummary`], [`Timings`]).

use super::results::CglsStop;
use super::{DEFAULT_IMAGE_SIZE, DEFAULT_PERIOD_S};
use crate::acquire::{Retry, RunError, RunStatus};
use crate::imaging::layout::{LayoutSpec, LayoutSummary};
use crate::imaging::patterns::PatternFamily;
use crate::imaging::recon::Method;
use crate::imaging::solvers::SolveDiagnostics;
use r3dcgi_drivers::{BinSettings, PulserSettings, SafetyReport, TriggerSource};
use r3dcgi_instrument::Instrument;
use r3dcgi_sim::SimTiming;
use serde::{Deserialize, Serialize};

/// Everything needed to repeat a run or reconstruct it again (`spec.json`).
///
/// Only `layout` and `bins` are required, so a spec can be written by hand for data recorded
/// elsewhere; every other field has a default (without an `instrument`, the old scene's
/// instrument sections or else the default instrument give the nominal flat field; without a
/// `scene` no truth or metrics are computed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSpec {
    /// Version of r3dcgi that wrote the spec.
    #[serde(default)]
    pub r3dcgi_version: String,
    /// `sim` or `emulated` or `hardware` (`external` for data recorded elsewhere).
    #[serde(default = "external_backend")]
    pub backend: String,
    /// Scene name (built-in name or file stem).
    #[serde(default)]
    pub scene_name: String,
    /// The scene, in the scene-file format: its targets give the truth (and the instrument
    /// sections it had, if any, are kept as they were).
    #[serde(default)]
    pub scene: Option<serde_json::Value>,
    /// The nominal instrument: what the reconstruction assumes (`None` in specs written before
    /// instruments were recorded).
    #[serde(default)]
    pub instrument: Option<Instrument>,
    /// The true instrument of a simulated rig, which generated the data (`None` on hardware,
    /// where only the rig knows it).
    #[serde(default)]
    pub true_instrument: Option<Instrument>,
    /// The layout, fully resolved.
    pub layout: LayoutSpec,
    /// Patterns per cell.
    #[serde(default)]
    pub sampling_ratio: f64,
    /// Number of patterns planned (0: as many as `patterns.npy` holds).
    #[serde(default)]
    pub patterns: usize,
    /// Pattern family.
    #[serde(default)]
    pub pattern_family: PatternFamily,
    /// Pattern seed.
    #[serde(default)]
    pub seed: u64,
    /// Seed of the simulated detector noise.
    #[serde(default)]
    pub noise_seed: u64,
    /// Reconstruction method.
    #[serde(default)]
    pub method: Method,
    /// Laser pulses per pattern.
    #[serde(default = "one")]
    pub pulses_per_pattern: u32,
    /// Pulser settings.
    #[serde(default = "default_pulser")]
    pub pulser: PulserSettings,
    /// Histogram time axis.
    pub bins: BinSettings,
    /// Side of the Cartesian slice images.
    #[serde(default = "default_image_size")]
    pub image_size: usize,
    /// Timing of the simulated devices.
    #[serde(default)]
    pub timing: SimTiming,
    /// Self-description of every device at the start of the run.
    #[serde(default)]
    pub devices: serde_json::Value,
    /// Faults injected into the emulators (`FAULT@PATTERN`).
    #[serde(default)]
    pub injected_faults: Vec<String>,
    /// For runs made by `r3dcgi serve`: the run id, the request as posted and a snapshot of the
    /// daemon's config (tokens left out).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub daemon: Option<serde_json::Value>,
    /// The measured calibration the reconstruction used (none: the nominal instrument's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<crate::calibration::CalibrationUse>,
}

fn external_backend() -> String {
    "external".into()
}

fn one() -> u32 {
    1
}

fn default_image_size() -> usize {
    DEFAULT_IMAGE_SIZE
}

pub(super) fn default_pulser() -> PulserSettings {
    PulserSettings {
        period_s: DEFAULT_PERIOD_S,
        pulses_per_trigger: 1,
        trigger: TriggerSource::Software,
        width_s: 1e-8,
        delay_s: 0.0,
    }
}

/// Per-slice lines of `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SliceSummary {
    /// Slice index `k` (file names use it).
    pub index: usize,
    /// Depth of the slice, m.
    pub depth_m: f64,
    /// Whether the slice holds no image.
    pub empty: bool,
    /// Why it is empty.
    pub empty_reason: Option<String>,
    /// Distance of the scene target the slice was matched with, if any.
    pub target_distance_m: Option<f64>,
    /// Affine-fitted energy SNR against the truth on the cells, dB.
    pub snr_db: Option<f64>,
    /// PSNR of the reflectivity estimate, dB.
    pub psnr_db: Option<f64>,
    /// RMSE of the reflectivity estimate.
    pub rmse: Option<f64>,
    /// Relative redundant ratio of the layout for this slice's target (null without a truth).
    pub rrr: Option<f64>,
    /// Relative effective ratio (null without a truth).
    pub rer: Option<f64>,
    /// Time window of the slice, ns after the pulse.
    pub window_ns: [f64; 2],
    /// Patterns used in the correlation.
    pub patterns_used: usize,
    /// Patterns dropped because the detector saturated in the slice.
    pub patterns_saturated: usize,
    /// First histogram bin of the slice window.
    pub first_bin: usize,
    /// One past the last bin of the slice window.
    pub end_bin: usize,
    /// Background per bin per pattern (the noise floor `dgi` subtracts), counts.
    pub floor_per_bin: f64,
    /// Pulses per pattern times the fraction of the return inside the window: with the flat
    /// field in `flat_<k>.npy` it turns a reflectivity into expected counts in the window.
    pub scale: f64,
    /// The count at or above which a bin counted as saturated (patterns with such a bin in the
    /// window, or flagged in `saturated.npy`, are not used).
    pub saturation_counts: u32,
    /// For `cgls` and `tv`: iterations, final residual and why the solver stopped.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub solver: Option<SolveDiagnostics>,
}

/// Wall times of a run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Timings {
    /// Acquisition (simulation through the device traits), s.
    pub simulate_s: f64,
    /// Reconstruction of every slice (correlations and flat field, no file I/O), s.
    pub reconstruct_s: f64,
    /// The whole command, s.
    pub total_s: f64,
}

/// `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// `succeeded`, `failed` or `interrupted`.
    pub status: RunStatus,
    /// Backend of the rig.
    pub backend: String,
    /// The layout facts.
    pub layout: LayoutSummary,
    /// Radius of the field, mm.
    pub field_radius_mm: f64,
    /// Patterns planned.
    pub patterns: usize,
    /// Patterns whose histograms were received.
    pub patterns_completed: usize,
    /// Patterns per cell.
    pub sampling_ratio: f64,
    /// Pattern seed.
    pub seed: u64,
    /// Reconstruction method.
    pub method: Method,
    /// For `cgls`: how the iteration was stopped.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cgls_stop: Option<CglsStop>,
    /// Histogram bin width, s.
    pub bin_width_s: f64,
    /// Depth slices.
    pub slices: Vec<SliceSummary>,
    /// Wall times.
    pub timings: Timings,
    /// The failure, if the run failed.
    pub error: Option<RunError>,
    /// Idempotent device steps that timed out and were tried once more (left out when none
    /// was).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub retries: Vec<Retry>,
    /// The make-safe at the end of the acquisition.
    pub safety: Option<SafetyReport>,
    /// Whether the flat field was `measured` (a calibration) or `nominal` (the instrument model).
    pub flat_field: crate::imaging::response::FlatFieldKind,
}
