//! Measured calibration of a rig: what a reconstruction divides by and subtracts, measured
//! instead of computed from nominal numbers.
//!
//! A calibration is two kinds of run on the rig itself:
//! - a **dark** run (laser disarmed, DMD parked, the detector integrating as for a bright
//!   pattern): the floor per bin, dark counts plus ambient light;
//! - a **white panel** run per distance: a flat Lambertian panel of known reflectivity filling
//!   the field. Solving its buckets for each cell gives the flat field `F_c(D)` at the panel's
//!   distance; the return's centroid against `2 D / c` gives the time zero; its shape is the
//!   instrument response; a Gaussian beam fitted to `F_c(D)` (waist, centre, scale) carries the
//!   flat field to other depths.
//!
//! On disk a calibration is a folder: `calibration.json` ([`CalibrationRecord`]) and the arrays
//! as `.npy` (see docs/calibration.md for every field and unit).

pub mod beam;
pub mod estimate;
pub mod mismatch;
pub mod procedure;
pub mod simulated;
pub mod store;

use crate::imaging::layout::{Layout, LayoutSpec};
use crate::imaging::patterns::{PatternFamily, PatternSet};
use crate::imaging::recon::HistogramSet;
use crate::imaging::response::{FlatFieldKind, InstrumentResponse};
use beam::BeamFit;
use r3dcgi_drivers::BinSettings;
use r3dcgi_instrument::SPEED_OF_LIGHT_M_S;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The version of `calibration.json` this build writes and reads.
pub const SCHEMA_VERSION: u32 = 1;
/// The record's file name inside a calibration folder.
pub const RECORD_FILE: &str = "calibration.json";
/// Dark floor per bin, counts per pulse (f64, one per bin of the calibration's time axis).
pub const FLOOR_FILE: &str = "dark_floor.npy";
/// Instrument response: the return's fraction per bin around its centroid (f64, sums to 1).
pub const RESPONSE_FILE: &str = "response.npy";

/// Errors of loading, checking or estimating a calibration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    /// The folder has no `calibration.json`.
    #[error("{path}: no calibration here (calibration.json is missing); run `r3dcgi calibrate --out DIR` first")]
    Missing {
        /// The file looked for.
        path: String,
    },
    /// A file of the folder cannot be read or parsed, or its content is inconsistent.
    #[error("{path}: corrupt calibration: {message}")]
    Corrupt {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// `calibration.json` has a schema this build does not read.
    #[error("{path}: calibration schema version {found}, but this r3dcgi reads version {SCHEMA_VERSION}; recalibrate or use a matching r3dcgi")]
    Schema {
        /// The file.
        path: String,
        /// The version found (or a description of what was found).
        found: String,
    },
    /// Writing the folder failed.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: String,
        /// The operating system's reason.
        message: String,
    },
    /// An input of the estimation is unusable.
    #[error("invalid `{field}`: {message}")]
    Invalid {
        /// The input.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// The measured data do not allow an estimate.
    #[error("calibration failed: {message}")]
    Estimate {
        /// Why.
        message: String,
    },
    /// The calibration was measured on another layout.
    #[error("calibration {id} was measured on layout {calibrated}, but the run uses {run}: a flat field is per cell, so calibrate this layout")]
    LayoutMismatch {
        /// The calibration.
        id: String,
        /// Its layout.
        calibrated: String,
        /// The run's layout.
        run: String,
    },
    /// The calibration is older than the configured limit.
    #[error("calibration {id} is {age_hours:.1} h old, older than the configured {max_age_hours} h: recalibrate (or raise [calibration] max_age_hours)")]
    Stale {
        /// The calibration.
        id: String,
        /// Its age.
        age_hours: f64,
        /// The limit.
        max_age_hours: f64,
    },
}

impl CalibrationError {
    /// A stable, machine-readable class of the error.
    pub fn kind(&self) -> &'static str {
        match self {
            CalibrationError::Missing { .. } => "calibration-missing",
            CalibrationError::Corrupt { .. } => "calibration-corrupt",
            CalibrationError::Schema { .. } => "calibration-schema",
            CalibrationError::Io { .. } => "io",
            CalibrationError::Invalid { .. } => "invalid-input",
            CalibrationError::Estimate { .. } => "calibration-failed",
            CalibrationError::LayoutMismatch { .. } => "calibration-layout-mismatch",
            CalibrationError::Stale { .. } => "calibration-stale",
        }
    }

    /// An [`CalibrationError::Invalid`] for `field`.
    pub fn invalid(field: &str, message: impl Into<String>) -> Self {
        CalibrationError::Invalid {
            field: field.to_owned(),
            message: message.into(),
        }
    }

    fn corrupt(path: &Path, message: impl Into<String>) -> Self {
        CalibrationError::Corrupt {
            path: path.display().to_string(),
            message: message.into(),
        }
    }

    fn io(path: &Path, e: impl std::fmt::Display) -> Self {
        CalibrationError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        }
    }
}

/// What to do with a calibration older than the configured age.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StalePolicy {
    /// Refuse the run.
    #[default]
    Refuse,
    /// Use it and say so in the run's warnings.
    Warn,
}

/// The rig a calibration was measured on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigRecord {
    /// `sim`, `emulated` or `hardware`.
    pub backend: String,
    /// The devices' self-descriptions (model, serial, firmware) as the rig reported them.
    pub devices: serde_json::Value,
    /// On the simulator, the true instrument that generated the data (JSON form); null on a
    /// real rig.
    #[serde(default)]
    pub true_instrument: serde_json::Value,
}

/// The dark run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DarkRecord {
    /// Frames integrated.
    pub patterns: usize,
    /// Pulse periods (exposure) per frame.
    pub pulses_per_pattern: u32,
    /// Mean of the floor over the bins, counts per bin per pulse.
    pub floor_mean_per_bin_per_pulse: f64,
    /// The per-bin floor (see [`FLOOR_FILE`]).
    pub floor_file: String,
}

/// How a panel's buckets were solved for the cells.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SolveRecord {
    /// Patterns used.
    pub patterns_used: usize,
    /// Conjugate-gradient iterations.
    pub iterations: usize,
    /// RMS of the buckets' residual, counts.
    pub residual_rms_counts: f64,
    /// RMS Poisson noise alone would leave, counts.
    pub expected_rms_counts: f64,
}

/// One white-panel run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PanelRecord {
    /// Panel distance, m.
    pub distance_m: f64,
    /// Panel reflectivity (Lambertian), 0..1.
    pub reflectivity: f64,
    /// Patterns projected.
    pub patterns: usize,
    /// Their family.
    pub pattern_family: PatternFamily,
    /// Their seed.
    pub seed: u64,
    /// Laser pulses per pattern.
    pub pulses_per_pattern: u32,
    /// Bins `[first, end)` of the return.
    pub window_bins: [usize; 2],
    /// Fraction of the return inside that window (by the measured shape).
    pub window_fraction: f64,
    /// Centroid of the return, detector time, s.
    pub return_centroid_s: f64,
    /// `return_centroid_s - 2 distance / c`, s.
    pub time_zero_s: f64,
    /// Standard deviation of the return in time, s.
    pub return_sigma_s: f64,
    /// The measured flat field at `distance_m`: photons per pulse per unit reflectivity per
    /// cell (f64 `.npy`, one per cell).
    pub flat_file: String,
    /// The fitted beam's flat field at `distance_m`, for comparison (same units).
    pub model_file: String,
    /// The least-squares solve per cell before it was combined with the model (same units).
    pub measured_file: String,
    /// Standard deviation of one cell's measured response from shot noise (the same for every
    /// cell of a multiplexed solve: each carries the noise of the whole panel), same units.
    pub noise_per_cell: f64,
    /// Relative accuracy granted to the fitted beam per cell: the misfit the bright cells show
    /// beyond their noise, at least [`MIN_MODEL_TOLERANCE`].
    pub model_tolerance: f64,
    /// The least-squares solve.
    pub solve: SolveRecord,
    /// The beam fitted to the flat field.
    pub beam: BeamFit,
}

/// The instrument response (the return's shape).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResponseRecord {
    /// Width of its samples, s.
    pub bin_width_s: f64,
    /// Start of the first sample relative to the return's centroid, s (negative).
    pub start_relative_s: f64,
    /// Standard deviation, s.
    pub sigma_s: f64,
    /// The samples (see [`RESPONSE_FILE`]).
    pub file: String,
}

/// `calibration.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationRecord {
    /// [`SCHEMA_VERSION`].
    pub schema_version: u32,
    /// Identifier (also the folder name under the daemon's data dir).
    pub id: String,
    /// What was measured: `dark`, `white-panel`.
    pub measured: Vec<String>,
    /// When, UTC (RFC 3339).
    pub created_utc: String,
    /// When, seconds since the Unix epoch.
    pub created_unix_s: f64,
    /// The r3dcgi that measured it.
    pub r3dcgi_version: String,
    /// The rig.
    pub rig: RigRecord,
    /// The resolved layout (a flat field is per cell: only this layout may use it).
    pub layout: LayoutSpec,
    /// Its cells.
    pub cells: usize,
    /// The time axis of the dark and panel runs.
    pub bins: BinSettings,
    /// The dark run.
    pub dark: DarkRecord,
    /// The panel runs, nearest first.
    pub panels: Vec<PanelRecord>,
    /// Detector time of a return from distance zero (mean over the panels), s.
    pub time_zero_s: f64,
    /// The return's shape.
    pub response: ResponseRecord,
    /// Count at or above which a bin is saturated, if the detector says.
    pub saturation_counts: Option<u32>,
}

/// How a run names the calibration it used (`spec.json` `calibration`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CalibrationUse {
    /// The calibration's id.
    pub id: String,
    /// Its folder, when it was loaded from one.
    #[serde(default)]
    pub path: Option<String>,
    /// Its digest ([`Calibration::digest`]).
    pub digest: String,
    /// When it was measured, UTC.
    #[serde(default)]
    pub created_utc: String,
    /// Warnings about it (a stale calibration used under `on_stale = "warn"`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
}

/// A loaded or freshly estimated calibration.
#[derive(Debug, Clone)]
pub struct Calibration {
    /// The record.
    pub record: CalibrationRecord,
    /// Dark floor per bin of [`CalibrationRecord::bins`], counts per pulse.
    pub floor_per_pulse: Vec<f64>,
    /// Flat field per panel at its distance (same order as the record's panels): the measured
    /// one combined with the fitted beam (see [`combine_with_model`]).
    pub flats: Vec<Vec<f64>>,
    /// The least-squares solves before the combination (empty when loaded from a folder
    /// without them).
    pub raw_flats: Vec<Vec<f64>>,
    /// The instrument response samples.
    pub response: Vec<f64>,
    /// Where it was loaded from or saved to.
    pub dir: Option<PathBuf>,
    /// Floor per bin in counts per pattern on the axis of the run that uses it (see
    /// [`Calibration::for_run`]); by default the calibration's axis and the panel's exposure.
    run_floor: Vec<f64>,
    /// The floor per pulse smoothed until each bin's estimate rests on enough dark counts
    /// (see [`smoothed_floor`]).
    smooth_floor: Vec<f64>,
    /// Cumulative response at the sample edges, for window fractions.
    cdf: Vec<f64>,
}

/// The least relative accuracy granted to the fitted beam per cell.
pub const MIN_MODEL_TOLERANCE: f64 = 0.005;

/// A measured flat field combined with the fitted beam's.
#[derive(Debug, Clone, PartialEq)]
pub struct Blend {
    /// The combined flat field.
    pub flat: Vec<f64>,
    /// Shot-noise standard deviation of one measured cell.
    pub noise: f64,
    /// Relative accuracy granted to the model.
    pub tolerance: f64,
}

/// Combines a measured flat field with the fitted model, cell by cell, weighting each by the
/// inverse of its variance: the measurement's `noise^2` (the same for every cell, since a
/// multiplexed solve gives each cell the shot noise of the whole panel) and the model's
/// `(tolerance F_model)^2`. Bright cells keep their measured value (and so every departure of
/// the real beam from a Gaussian); cells in the beam's tail, where the shot noise of the panel
/// would swamp their own small response, lean on the fit.
///
/// `noise` is estimated robustly from the residual (median of the squares over the median of a
/// chi-square with one degree of freedom, 0.455), `tolerance` from the bright cells' misfit
/// beyond that noise.
pub fn combine_with_model(measured: &[f64], model: &[f64]) -> Blend {
    let residual_sq: Vec<f64> = measured
        .iter()
        .zip(model)
        .map(|(m, f)| (m - f).powi(2))
        .collect();
    let mut sorted = residual_sq.clone();
    sorted.sort_by(f64::total_cmp);
    let noise_var = sorted.get(sorted.len() / 2).copied().unwrap_or(0.0) / 0.455;
    let noise = noise_var.sqrt();
    let bright: Vec<usize> = (0..model.len())
        .filter(|&c| model[c] > 10.0 * noise)
        .collect();
    let excess = if bright.is_empty() {
        0.0
    } else {
        bright
            .iter()
            .map(|&c| (residual_sq[c] - noise_var).max(0.0) / (model[c] * model[c]))
            .sum::<f64>()
            / bright.len() as f64
    };
    let tolerance = excess.sqrt().max(MIN_MODEL_TOLERANCE);
    let flat = measured
        .iter()
        .zip(model)
        .map(|(&m, &f)| {
            let model_var = (tolerance * f).powi(2);
            if noise_var <= 0.0 || model_var <= 0.0 {
                return if noise_var <= 0.0 { m } else { f };
            }
            (m / noise_var + f / model_var) / (1.0 / noise_var + 1.0 / model_var)
        })
        .collect();
    Blend {
        flat,
        noise,
        tolerance,
    }
}

/// Dark counts a smoothed floor value should rest on: 400 counts give a 5 % Poisson error.
const FLOOR_COUNTS_PER_ESTIMATE: f64 = 400.0;

/// The floor per pulse averaged over a centred window of bins wide enough that each value rests
/// on about [`FLOOR_COUNTS_PER_ESTIMATE`] dark counts (`exposure` = frames x pulses of the dark
/// run). A raw per-bin floor from a short dark run is mostly zeros and ones; used as it is, the
/// slice search would take every bin whose floor came out low for a return.
pub fn smoothed_floor(floor_per_pulse: &[f64], exposure: f64) -> Vec<f64> {
    let n = floor_per_pulse.len();
    if n == 0 {
        return Vec::new();
    }
    let mean = floor_per_pulse.iter().sum::<f64>() / n as f64;
    let counts_per_bin = mean * exposure;
    if counts_per_bin.is_nan() || counts_per_bin <= 0.0 {
        return floor_per_pulse.to_vec();
    }
    let width = (FLOOR_COUNTS_PER_ESTIMATE / counts_per_bin).ceil() as usize;
    if width <= 1 {
        return floor_per_pulse.to_vec();
    }
    if width >= n {
        return vec![mean; n];
    }
    let half = width / 2;
    let mut prefix = Vec::with_capacity(n + 1);
    prefix.push(0.0);
    for v in floor_per_pulse {
        let last = prefix.last().copied().unwrap_or(0.0);
        prefix.push(last + v);
    }
    (0..n)
        .map(|b| {
            // A window that keeps its width at the edges (shifted inwards), so every value rests
            // on the same number of bins.
            let lo = b.saturating_sub(half).min(n - width);
            let hi = lo + width;
            (prefix[hi] - prefix[lo]) / width as f64
        })
        .collect()
}

/// One panel run's data for [`Calibration::estimate`].
#[derive(Debug, Clone, Copy)]
pub struct PanelRun<'a> {
    /// Panel distance, m.
    pub distance_m: f64,
    /// Panel reflectivity.
    pub reflectivity: f64,
    /// The patterns projected.
    pub patterns: &'a PatternSet,
    /// Their family and seed, for the record.
    pub family: PatternFamily,
    /// The seed.
    pub seed: u64,
    /// One histogram per pattern.
    pub histograms: &'a HistogramSet,
    /// Laser pulses per pattern.
    pub pulses_per_pattern: u32,
}

/// Everything [`Calibration::estimate`] needs.
#[derive(Debug, Clone)]
pub struct CalibrationInputs<'a> {
    /// The layout the panel runs used.
    pub layout: &'a Layout,
    /// The histograms' time axis (dark and panel runs alike).
    pub bins: BinSettings,
    /// The dark run's histograms.
    pub dark: &'a HistogramSet,
    /// Pulse periods per dark frame.
    pub dark_pulses_per_pattern: u32,
    /// The panel runs (one or more distances).
    pub panels: Vec<PanelRun<'a>>,
    /// The rig.
    pub rig: RigRecord,
    /// Nominal wavelength (the beam's growth with distance), m.
    pub wavelength_m: f64,
    /// Nominal waist, mm: where the beam fit starts.
    pub nominal_waist_mm: f64,
    /// Count at or above which a bin is saturated, if known.
    pub saturation_counts: Option<u32>,
    /// Creation time, seconds since the Unix epoch.
    pub created_unix_s: f64,
}

impl Calibration {
    /// Estimates a calibration from a dark run and one or more panel runs.
    pub fn estimate(inputs: &CalibrationInputs<'_>) -> Result<Calibration, CalibrationError> {
        let layout = inputs.layout;
        let bins = inputs.bins;
        bins.validate()
            .map_err(|e| CalibrationError::invalid("bins", e.to_string()))?;
        if inputs.panels.is_empty() {
            return Err(CalibrationError::invalid(
                "panels",
                "a calibration needs at least one white-panel run",
            ));
        }
        if inputs.dark.bins != bins.bins as usize {
            return Err(CalibrationError::invalid(
                "dark run",
                format!(
                    "has {} bins per histogram, the time axis {}",
                    inputs.dark.bins, bins.bins
                ),
            ));
        }
        let floor_per_pulse =
            estimate::dark_floor_per_pulse(inputs.dark, inputs.dark_pulses_per_pattern)?;
        let mut panels: Vec<&PanelRun<'_>> = inputs.panels.iter().collect();
        panels.sort_by(|a, b| a.distance_m.total_cmp(&b.distance_m));
        let mut records = Vec::new();
        let mut flats = Vec::new();
        let mut raw_flats = Vec::new();
        let mut first_shape = None;
        for (i, panel) in panels.iter().enumerate() {
            if !(panel.distance_m.is_finite() && panel.distance_m > 0.0) {
                return Err(CalibrationError::invalid(
                    "distance_m",
                    format!("must be positive, got {}", panel.distance_m),
                ));
            }
            if !(panel.reflectivity > 0.0 && panel.reflectivity <= 1.0) {
                return Err(CalibrationError::invalid(
                    "reflectivity",
                    format!("must be in (0, 1], got {}", panel.reflectivity),
                ));
            }
            if panel.patterns.cells() != layout.len() {
                return Err(CalibrationError::invalid(
                    "patterns",
                    format!(
                        "are over {} cells, the layout has {}",
                        panel.patterns.cells(),
                        layout.len()
                    ),
                ));
            }
            if panel.histograms.bins != bins.bins as usize {
                return Err(CalibrationError::invalid(
                    "panel run",
                    format!(
                        "has {} bins per histogram, the time axis {}",
                        panel.histograms.bins, bins.bins
                    ),
                ));
            }
            let k = f64::from(panel.pulses_per_pattern.max(1));
            let floor: Vec<f64> = floor_per_pulse.iter().map(|f| f * k).collect();
            let shape = estimate::return_shape(panel.histograms, bins, &floor)?;
            // The window holds the whole significant return, so its fraction is 1 by the
            // measured shape; recorded for runs that compare.
            let fraction = 1.0;
            let scale = k * fraction * panel.reflectivity;
            let solve = estimate::panel_flat_field(
                panel.patterns,
                panel.histograms,
                (shape.first_bin, shape.end_bin),
                &floor,
                scale,
            )?;
            let fit = beam::fit_beam(
                layout,
                &solve.flat,
                panel.distance_m,
                inputs.wavelength_m,
                beam::beam_radius_mm(
                    inputs.nominal_waist_mm,
                    inputs.wavelength_m,
                    panel.distance_m,
                ),
            );
            let model = fit.flat_field(layout, panel.distance_m);
            let blend = combine_with_model(&solve.flat, &model);
            let time_zero_s = shape.centroid_s - 2.0 * panel.distance_m / SPEED_OF_LIGHT_M_S;
            records.push(PanelRecord {
                distance_m: panel.distance_m,
                reflectivity: panel.reflectivity,
                patterns: panel.patterns.len(),
                pattern_family: panel.family,
                seed: panel.seed,
                pulses_per_pattern: panel.pulses_per_pattern,
                window_bins: [shape.first_bin, shape.end_bin],
                window_fraction: fraction,
                return_centroid_s: shape.centroid_s,
                time_zero_s,
                return_sigma_s: shape.sigma_s,
                flat_file: format!("flat_{i}.npy"),
                model_file: format!("flat_model_{i}.npy"),
                measured_file: format!("flat_measured_{i}.npy"),
                noise_per_cell: blend.noise,
                model_tolerance: blend.tolerance,
                solve: SolveRecord {
                    patterns_used: solve.patterns_used,
                    iterations: solve.iterations,
                    residual_rms_counts: solve.residual_rms_counts,
                    expected_rms_counts: solve.expected_rms_counts,
                },
                beam: fit,
            });
            flats.push(blend.flat);
            raw_flats.push(solve.flat);
            if first_shape.is_none() {
                first_shape = Some(shape);
            }
        }
        let shape = first_shape.ok_or_else(|| CalibrationError::Estimate {
            message: "no panel run".into(),
        })?;
        let time_zero_s = records.iter().map(|p| p.time_zero_s).sum::<f64>() / records.len() as f64;
        let created_utc = utc_rfc3339(inputs.created_unix_s);
        let id = format!(
            "cal-{}-{}",
            created_utc
                .chars()
                .filter(|c| c.is_ascii_digit())
                .take(14)
                .collect::<String>(),
            layout.label()
        );
        let start_relative_s =
            bins.offset_s + shape.first_bin as f64 * bins.bin_width_s - shape.centroid_s;
        let record = CalibrationRecord {
            schema_version: SCHEMA_VERSION,
            id,
            measured: vec!["dark".into(), "white-panel".into()],
            created_utc,
            created_unix_s: inputs.created_unix_s,
            r3dcgi_version: env!("CARGO_PKG_VERSION").into(),
            rig: inputs.rig.clone(),
            layout: layout.resolved_spec(),
            cells: layout.len(),
            bins,
            dark: DarkRecord {
                patterns: inputs.dark.len(),
                pulses_per_pattern: inputs.dark_pulses_per_pattern,
                floor_mean_per_bin_per_pulse: floor_per_pulse.iter().sum::<f64>()
                    / floor_per_pulse.len().max(1) as f64,
                floor_file: FLOOR_FILE.into(),
            },
            panels: records,
            time_zero_s,
            response: ResponseRecord {
                bin_width_s: bins.bin_width_s,
                start_relative_s,
                sigma_s: shape.sigma_s,
                file: RESPONSE_FILE.into(),
            },
            saturation_counts: inputs.saturation_counts,
        };
        let mut cal = Calibration::assemble(record, floor_per_pulse, flats, shape.shape, None)?;
        cal.raw_flats = raw_flats;
        Ok(cal)
    }

    /// Checks the parts against each other and derives the caches.
    fn assemble(
        record: CalibrationRecord,
        floor_per_pulse: Vec<f64>,
        flats: Vec<Vec<f64>>,
        response: Vec<f64>,
        dir: Option<PathBuf>,
    ) -> Result<Calibration, CalibrationError> {
        let here = dir.clone().unwrap_or_default();
        let bad =
            |file: &str, message: String| CalibrationError::corrupt(&here.join(file), message);
        if record.schema_version != SCHEMA_VERSION {
            return Err(CalibrationError::Schema {
                path: here.join(RECORD_FILE).display().to_string(),
                found: record.schema_version.to_string(),
            });
        }
        if floor_per_pulse.len() != record.bins.bins as usize {
            return Err(bad(
                &record.dark.floor_file,
                format!(
                    "{} values for {} bins",
                    floor_per_pulse.len(),
                    record.bins.bins
                ),
            ));
        }
        if floor_per_pulse.iter().any(|v| !v.is_finite() || *v < 0.0) {
            return Err(bad(
                &record.dark.floor_file,
                "holds a negative or non-finite floor".into(),
            ));
        }
        if record.panels.is_empty() || flats.len() != record.panels.len() {
            return Err(bad(
                RECORD_FILE,
                format!(
                    "{} panel records and {} flat fields",
                    record.panels.len(),
                    flats.len()
                ),
            ));
        }
        for (p, flat) in record.panels.iter().zip(&flats) {
            if flat.len() != record.cells {
                return Err(bad(
                    &p.flat_file,
                    format!("{} values for {} cells", flat.len(), record.cells),
                ));
            }
            if flat.iter().any(|v| !v.is_finite()) {
                return Err(bad(&p.flat_file, "holds a non-finite response".into()));
            }
            if !(p.distance_m.is_finite() && p.distance_m > 0.0) {
                return Err(bad(RECORD_FILE, format!("panel distance {}", p.distance_m)));
            }
        }
        let total: f64 = response.iter().sum();
        if response.is_empty()
            || response.iter().any(|v| !v.is_finite() || *v < 0.0)
            || (total - 1.0).abs() > 1e-6
        {
            return Err(bad(
                &record.response.file,
                format!(
                    "the response must be non-negative samples summing to 1 (found {} samples summing to {total})",
                    response.len()
                ),
            ));
        }
        let mut cdf = Vec::with_capacity(response.len() + 1);
        cdf.push(0.0);
        let mut acc = 0.0;
        for v in &response {
            acc += v;
            cdf.push(acc);
        }
        let smooth_floor = smoothed_floor(
            &floor_per_pulse,
            record.dark.patterns as f64 * f64::from(record.dark.pulses_per_pattern),
        );
        let k = f64::from(record.panels[0].pulses_per_pattern);
        let run_floor = smooth_floor.iter().map(|f| f * k).collect();
        Ok(Calibration {
            record,
            floor_per_pulse,
            raw_flats: Vec::new(),
            flats,
            response,
            dir,
            run_floor,
            smooth_floor,
            cdf,
        })
    }

    /// The same calibration with its floor expressed on a run's time axis and exposure: counts
    /// per bin per pattern for `pulses_per_pattern` pulses, each run bin taking the measured
    /// floor at its centre (scaled by the width ratio), the mean floor where the calibration's
    /// axis does not reach.
    pub fn for_run(&self, bins: BinSettings, pulses_per_pattern: u32) -> Calibration {
        let cal = self.record.bins;
        let mean = self.record.dark.floor_mean_per_bin_per_pulse;
        let width_ratio = bins.bin_width_s / cal.bin_width_s;
        let k = f64::from(pulses_per_pattern);
        let run_floor = (0..bins.bins as usize)
            .map(|b| {
                let t = bins.bin_center_s(b);
                let i = ((t - cal.offset_s) / cal.bin_width_s).floor();
                let per_pulse = if i >= 0.0 && (i as usize) < self.smooth_floor.len() {
                    self.smooth_floor[i as usize]
                } else {
                    mean
                };
                per_pulse * width_ratio * k
            })
            .collect();
        Calibration {
            run_floor,
            ..self.clone()
        }
    }

    /// Refuses a layout other than the calibrated one: a flat field is one number per cell.
    pub fn check_layout(&self, layout: &Layout) -> Result<(), CalibrationError> {
        let run = layout.resolved_spec();
        if run != self.record.layout || layout.len() != self.record.cells {
            let show = |s: &LayoutSpec| serde_json::to_string(s).unwrap_or_default();
            return Err(CalibrationError::LayoutMismatch {
                id: self.record.id.clone(),
                calibrated: format!(
                    "{} ({} cells)",
                    show(&self.record.layout),
                    self.record.cells
                ),
                run: format!("{} ({} cells)", show(&run), layout.len()),
            });
        }
        Ok(())
    }

    /// Age at `now_unix_s`, hours.
    pub fn age_hours(&self, now_unix_s: f64) -> f64 {
        (now_unix_s - self.record.created_unix_s) / 3600.0
    }

    /// Checks the layout and the age before a run uses this calibration. A stale one is refused
    /// or, with [`StalePolicy::Warn`], returned as a warning to record.
    pub fn check_use(
        &self,
        layout: &Layout,
        max_age_hours: Option<f64>,
        on_stale: StalePolicy,
        now_unix_s: f64,
    ) -> Result<Vec<String>, CalibrationError> {
        self.check_layout(layout)?;
        let mut warnings = Vec::new();
        if let Some(max) = max_age_hours {
            let age = self.age_hours(now_unix_s);
            if age > max {
                let e = CalibrationError::Stale {
                    id: self.record.id.clone(),
                    age_hours: age,
                    max_age_hours: max,
                };
                match on_stale {
                    StalePolicy::Refuse => return Err(e),
                    StalePolicy::Warn => warnings.push(e.to_string()),
                }
            }
        }
        Ok(warnings)
    }

    /// Detected photons per pulse per unit reflectivity of each cell at `depth_m`: the measured
    /// flat field, carried from the nearest panel by the fitted beam's ratio (Lambertian `1/L^2`
    /// and the beam's growth), or between two panels interpolated per cell, linearly in
    /// `ln F` against `ln L` (exact for a pure inverse square). A layout of another cell count
    /// (which [`Calibration::check_layout`] refuses) gets the fitted beam's model instead.
    pub fn flat_field_at(&self, layout: &Layout, depth_m: f64) -> Vec<f64> {
        let panels = &self.record.panels;
        let nearest = (0..panels.len())
            .min_by(|&a, &b| {
                let da = (panels[a].distance_m - depth_m).abs();
                let db = (panels[b].distance_m - depth_m).abs();
                da.total_cmp(&db)
            })
            .unwrap_or(0);
        if layout.len() != self.record.cells {
            return panels
                .get(nearest)
                .map(|p| p.beam.flat_field(layout, depth_m))
                .unwrap_or_else(|| vec![0.0; layout.len()]);
        }
        // Panels are stored nearest first; find a pair that brackets the depth.
        let bracket = panels
            .windows(2)
            .position(|w| w[0].distance_m <= depth_m && depth_m <= w[1].distance_m);
        if let Some(i) = bracket {
            let (a, b) = (&panels[i], &panels[i + 1]);
            let span = (b.distance_m / a.distance_m).ln();
            let t = if span > 0.0 {
                (depth_m / a.distance_m).ln() / span
            } else {
                0.0
            };
            return self.flats[i]
                .iter()
                .zip(&self.flats[i + 1])
                .map(|(&fa, &fb)| {
                    if fa > 0.0 && fb > 0.0 {
                        (fa.ln() * (1.0 - t) + fb.ln() * t).exp()
                    } else {
                        fa * (1.0 - t) + fb * t
                    }
                })
                .collect();
        }
        let p = &panels[nearest];
        let ratio = p.beam.ratio(layout, p.distance_m, depth_m);
        self.flats[nearest]
            .iter()
            .zip(&ratio)
            .map(|(f, r)| f * r)
            .collect()
    }

    /// Fraction of a return with centroid `centroid_s` inside `[a_s, b_s)`, by the measured
    /// shape (linear within its samples).
    pub fn measured_window_fraction(&self, centroid_s: f64, a_s: f64, b_s: f64) -> f64 {
        (self.cdf_at(b_s - centroid_s) - self.cdf_at(a_s - centroid_s)).max(0.0)
    }

    fn cdf_at(&self, t_relative_s: f64) -> f64 {
        let w = self.record.response.bin_width_s;
        let x = (t_relative_s - self.record.response.start_relative_s) / w;
        if !x.is_finite() || x <= 0.0 {
            return 0.0;
        }
        let n = self.response.len();
        if x >= n as f64 {
            return 1.0;
        }
        let k = x.floor() as usize;
        let f = x - k as f64;
        self.cdf[k] * (1.0 - f) + self.cdf[k + 1] * f
    }

    /// How a run names this calibration.
    pub fn usage(&self, warnings: Vec<String>) -> CalibrationUse {
        CalibrationUse {
            id: self.record.id.clone(),
            path: self.dir.as_ref().map(|d| d.display().to_string()),
            digest: self.digest(),
            created_utc: self.record.created_utc.clone(),
            warnings,
        }
    }

    /// The run floor (counts per bin per pattern) this calibration gives.
    pub fn run_floor(&self) -> &[f64] {
        &self.run_floor
    }

    /// A digest of the record and arrays, so a run names exactly what it used.
    pub fn digest(&self) -> String {
        let mut h = crc32fast::Hasher::new();
        h.update(
            serde_json::to_string(&self.record)
                .unwrap_or_default()
                .as_bytes(),
        );
        for v in self
            .floor_per_pulse
            .iter()
            .chain(self.flats.iter().flatten())
            .chain(&self.response)
        {
            h.update(&v.to_le_bytes());
        }
        format!("crc32:{:08x}", h.finalize())
    }

    /// Writes the folder: the arrays first, `calibration.json` last and by rename, so a folder
    /// interrupted while being written reads as missing, never as half a calibration.
    pub fn save(&mut self, dir: &Path) -> Result<(), CalibrationError> {
        std::fs::create_dir_all(dir).map_err(|e| CalibrationError::io(dir, e))?;
        let write = |name: &str, values: &[f64]| -> Result<(), CalibrationError> {
            let path = dir.join(name);
            let arr = ndarray::Array1::from_vec(values.to_vec());
            ndarray_npy::write_npy(&path, &arr).map_err(|e| CalibrationError::io(&path, e))
        };
        write(&self.record.dark.floor_file, &self.floor_per_pulse)?;
        write(&self.record.response.file, &self.response)?;
        let layout = self
            .record
            .layout
            .build()
            .map_err(|e| CalibrationError::invalid("layout", e.to_string()))?;
        for (p, flat) in self.record.panels.iter().zip(&self.flats) {
            write(&p.flat_file, flat)?;
            write(&p.model_file, &p.beam.flat_field(&layout, p.distance_m))?;
        }
        for (p, raw) in self.record.panels.iter().zip(&self.raw_flats) {
            write(&p.measured_file, raw)?;
        }
        let text = serde_json::to_string_pretty(&self.record)
            .map_err(|e| CalibrationError::io(&dir.join(RECORD_FILE), e))?;
        let tmp = dir.join(".calibration.json.tmp");
        std::fs::write(&tmp, text).map_err(|e| CalibrationError::io(&tmp, e))?;
        let path = dir.join(RECORD_FILE);
        std::fs::rename(&tmp, &path).map_err(|e| CalibrationError::io(&path, e))?;
        self.dir = Some(dir.to_path_buf());
        Ok(())
    }

    /// Reads a calibration folder; a missing record, a wrong schema, a corrupt file or arrays
    /// that do not match the record each get their own error naming the file.
    pub fn load(dir: &Path) -> Result<Calibration, CalibrationError> {
        let path = dir.join(RECORD_FILE);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(CalibrationError::Missing {
                    path: path.display().to_string(),
                })
            }
            Err(e) => return Err(CalibrationError::corrupt(&path, e.to_string())),
        };
        let value: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| CalibrationError::corrupt(&path, format!("not JSON: {e}")))?;
        match value.get("schema_version") {
            Some(v) if v.as_u64() == Some(u64::from(SCHEMA_VERSION)) => {}
            Some(v) => {
                return Err(CalibrationError::Schema {
                    path: path.display().to_string(),
                    found: v.to_string(),
                })
            }
            None => {
                return Err(CalibrationError::Schema {
                    path: path.display().to_string(),
                    found: "none (no `schema_version` field)".into(),
                })
            }
        }
        let record: CalibrationRecord = serde_json::from_value(value)
            .map_err(|e| CalibrationError::corrupt(&path, e.to_string()))?;
        let read = |name: &str| -> Result<Vec<f64>, CalibrationError> {
            // A record naming a file outside the folder is corrupt, not a path to follow.
            if name.contains('/') || name.contains('\\') || name.starts_with('.') {
                return Err(CalibrationError::corrupt(
                    &path,
                    format!("array file name `{name}` is not a plain file name"),
                ));
            }
            let p = dir.join(name);
            let arr: ndarray::Array1<f64> = ndarray_npy::read_npy(&p).map_err(|e| {
                CalibrationError::corrupt(&p, format!("not a 1-D f64 .npy array: {e}"))
            })?;
            Ok(arr.to_vec())
        };
        let floor = read(&record.dark.floor_file)?;
        let response = read(&record.response.file)?;
        let flats = record
            .panels
            .iter()
            .map(|p| read(&p.flat_file))
            .collect::<Result<Vec<_>, _>>()?;
        // The raw solves are for inspection; a folder without them still calibrates.
        let raw_flats = record
            .panels
            .iter()
            .map(|p| read(&p.measured_file))
            .collect::<Result<Vec<_>, _>>()
            .unwrap_or_default();
        let mut cal =
            Calibration::assemble(record, floor, flats, response, Some(dir.to_path_buf()))?;
        cal.raw_flats = raw_flats;
        Ok(cal)
    }
}

impl InstrumentResponse for Calibration {
    fn kind(&self) -> FlatFieldKind {
        FlatFieldKind::Measured
    }

    fn flat_field(&self, layout: &Layout, depth_m: f64) -> Vec<f64> {
        self.flat_field_at(layout, depth_m)
    }

    fn return_sigma_s(&self) -> f64 {
        self.record.response.sigma_s
    }

    fn window_fraction(&self, centroid_s: f64, a_s: f64, b_s: f64) -> f64 {
        self.measured_window_fraction(centroid_s, a_s, b_s)
    }

    fn time_zero_s(&self) -> f64 {
        self.record.time_zero_s
    }

    fn floor_per_bin(&self) -> Option<&[f64]> {
        Some(&self.run_floor)
    }

    fn saturation_counts(&self) -> Option<u32> {
        self.record.saturation_counts
    }
}

/// `unix_s` as an RFC 3339 UTC time, to the second (the civil calendar from the day count, so
/// no time library is needed for one timestamp).
pub fn utc_rfc3339(unix_s: f64) -> String {
    let secs = unix_s.floor() as i64;
    let days = secs.div_euclid(86_400);
    let rem = secs.rem_euclid(86_400);
    // Days since 1970-01-01 to a proleptic Gregorian date, in 400-year eras of 146097 days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests;
