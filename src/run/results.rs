//! Reconstruction of a run's data and the results written into its folder: per-slice files,
//! the depth map and `summary.json`, after an acquisition or again from a folder.

use super::folder::{
    depth_map, histogram_set, read_folder, write_f32, write_f64, write_json, write_png_atomic,
    write_point_cloud, write_raw, RunFolder,
};
use super::request::PreparedRun;
use super::spec::{RunSpec, SliceSummary, Summary, Timings};
use super::MAX_SLICES;
use crate::acquire::{AcquisitionOutcome, Retry, RunError, RunStatus};
use crate::error::{Error, Result};
use crate::imaging::layout::Layout;
use crate::imaging::metrics::{image_metrics, redundancy};
use crate::imaging::patterns::PatternSet;
use crate::imaging::recon::{
    plan_frame, reconstruct_planned_cgls, FramePlan, HistogramSet, Method, ReconSettings,
    SliceResult,
};
use crate::imaging::response::InstrumentResponse;
use crate::imaging::solvers::{CglsOptions, ColumnScaling};
use crate::render;
use r3dcgi_drivers::{BinSettings, SafetyReport};
use r3dcgi_sim::truth::{matching_distance, truth_cells, truth_image};
use r3dcgi_sim::Scene;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

/// How `cgls` ends its iteration (`r3dcgi reconstruct --cgls-stop`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CglsStop {
    /// At the Poisson noise level (discrepancy principle): the method's regularisation, and what
    /// every run uses.
    #[default]
    Discrepancy,
    /// At convergence: no early stop, no damping, the tightest tolerance. On a full-rank slice
    /// (more used patterns than modulated cells) this is the exact least-squares solution, which
    /// an independent solver can be compared with (`bench/peers/reference.py`). It amplifies the
    /// noise, so it is for checks, not for images.
    Converged,
}

impl CglsStop {
    /// Name as used on the command line and in JSON.
    pub fn as_str(self) -> &'static str {
        match self {
            CglsStop::Discrepancy => "discrepancy",
            CglsStop::Converged => "converged",
        }
    }
}

/// Relative normal-equation residual a converged solve iterates to. With the unit column scaling
/// the centred Bernoulli matrices at two patterns per cell have condition numbers around 6, so
/// this bounds the relative error of the solution near 1e-11, well inside the peer check's 1e-9,
/// while staying above the rounding level the recurrences can reach.
pub const CONVERGED_TOLERANCE: f64 = 1e-13;

/// [`CglsOptions`] that run CGLS on a slice with `cells` cells to convergence.
pub fn converged_cgls_options(cells: usize) -> CglsOptions {
    CglsOptions {
        // In exact arithmetic CGLS ends within `cells` steps; rounding can ask for a few times
        // more, and the cap keeps a solve that never reaches the tolerance bounded.
        max_iterations: cells.saturating_mul(4).max(100),
        damping: 0.0,
        discrepancy: None,
        tolerance: CONVERGED_TOLERANCE,
        // On a full-rank problem the solution does not depend on the scaling, and unit columns
        // give the best-conditioned iteration (and, rank-deficient, the minimum-norm solution
        // in unit-column coordinates, as an SVD-based solver on the same columns finds).
        scaling: ColumnScaling::Unit,
    }
}

/// [`reconstruct`](crate::imaging::recon::reconstruct), except that with method `cgls` and [`CglsStop::Converged`] every slice that
/// carries an image is solved to convergence ([`converged_cgls_options`]).
pub fn reconstruct_with_stop(
    settings: &ReconSettings<'_>,
    cgls_stop: CglsStop,
    patterns: &PatternSet,
    histograms: &HistogramSet,
) -> Vec<SliceResult> {
    let plan = plan_frame(settings, histograms);
    reconstruct_planned_with_stop(settings, cgls_stop, &plan, patterns, histograms)
}

/// [`reconstruct_with_stop`] on the slices, flat fields and scales of `plan`.
pub fn reconstruct_planned_with_stop(
    settings: &ReconSettings<'_>,
    cgls_stop: CglsStop,
    plan: &FramePlan,
    patterns: &PatternSet,
    histograms: &HistogramSet,
) -> Vec<SliceResult> {
    let options = match cgls_stop {
        CglsStop::Discrepancy => CglsOptions::default(),
        CglsStop::Converged => converged_cgls_options(patterns.cells()),
    };
    reconstruct_planned_cgls(settings, plan, patterns, histograms, &options)
}

/// How a run's data is reconstructed with `method`: its layout and instrument response, the
/// spec's time axis and pulses, the detector's saturation limit and the report's slice limit.
pub fn recon_settings<'a>(
    layout: &'a Layout,
    response: &'a dyn InstrumentResponse,
    spec: &RunSpec,
    method: Method,
) -> ReconSettings<'a> {
    ReconSettings {
        layout,
        response,
        bins: spec.bins,
        pulses_per_pattern: spec.pulses_per_pattern,
        saturation_counts: response.saturation_counts(),
        method,
        max_slices: MAX_SLICES,
    }
}

/// Writes the raw data, the reconstruction and `summary.json` of an acquisition into `dir`.
pub fn write_results(
    dir: &Path,
    prepared: &PreparedRun,
    outcome: &AcquisitionOutcome,
    simulate_s: f64,
    started: Instant,
) -> Result<Summary> {
    let histograms = histogram_set(&outcome.histograms, prepared.plan.bins.bins as usize);
    write_raw(dir, &outcome.patterns, &histograms)?;
    let spec = &prepared.spec;
    let (slices, reconstruct_s) = reconstruct_and_write(
        dir,
        spec,
        &prepared.layout,
        &prepared.scene,
        prepared.response(),
        &outcome.patterns,
        &histograms,
        spec.method,
        CglsStop::Discrepancy,
    )?;
    let summary = Summary {
        status: outcome.status,
        backend: spec.backend.clone(),
        layout: prepared.layout.summary(),
        field_radius_mm: prepared.layout.field_radius_mm(),
        patterns: prepared.plan.patterns,
        patterns_completed: outcome.patterns.len(),
        sampling_ratio: spec.sampling_ratio,
        seed: spec.seed,
        method: spec.method,
        cgls_stop: (spec.method == Method::Cgls).then_some(CglsStop::Discrepancy),
        bin_width_s: spec.bins.bin_width_s,
        slices,
        timings: Timings {
            simulate_s,
            reconstruct_s,
            total_s: started.elapsed().as_secs_f64(),
        },
        error: outcome.error.clone(),
        retries: outcome.retries.clone(),
        safety: Some(outcome.safety.clone()),
        flat_field: prepared.response().kind(),
    };
    write_json(&dir.join("summary.json"), &summary)?;
    Ok(summary)
}

/// Recomputes every result of the run folder `dir` from `spec.json`, `patterns.npy` and
/// `histograms.npy` alone, writing into `out` (default: `dir`).
pub fn reconstruct_folder(
    dir: &Path,
    method: Option<Method>,
    out: Option<&Path>,
) -> Result<Summary> {
    reconstruct_folder_with(dir, method, CglsStop::Discrepancy, out)
}

/// [`reconstruct_folder`] with the way `cgls` stops chosen; [`CglsStop::Converged`] is refused
/// for any other method.
pub fn reconstruct_folder_with(
    dir: &Path,
    method: Option<Method>,
    cgls_stop: CglsStop,
    out: Option<&Path>,
) -> Result<Summary> {
    reconstruct_folder_calibrated(dir, method, cgls_stop, out, CalibrationChoice::AsRecorded)
}

/// Which instrument response a folder's reconstruction uses.
#[derive(Debug, Clone, Copy)]
pub enum CalibrationChoice<'a> {
    /// The calibration the spec names, if any (loaded from its folder; an error when that
    /// folder is gone or no longer holds the same calibration), else the nominal instrument.
    AsRecorded,
    /// The nominal instrument, whatever the spec names.
    Nominal,
    /// This calibration (checked for the folder's layout).
    Measured(&'a crate::calibration::Calibration),
}

/// [`reconstruct_folder_with`] with the instrument response chosen: `spec.json` in `out` then
/// names the calibration used (or none), and `summary.json` says `flat_field`.
pub fn reconstruct_folder_calibrated(
    dir: &Path,
    method: Option<Method>,
    cgls_stop: CglsStop,
    out: Option<&Path>,
    choice: CalibrationChoice<'_>,
) -> Result<Summary> {
    let t_start = Instant::now();
    let mut folder = read_folder(dir)?;
    let loaded;
    let cal: Option<&crate::calibration::Calibration> = match choice {
        CalibrationChoice::Nominal => None,
        CalibrationChoice::Measured(c) => Some(c),
        CalibrationChoice::AsRecorded => match &folder.spec.calibration {
            None => None,
            Some(used) => {
                let path = used.path.as_deref().ok_or_else(|| {
                    Error::invalid(
                        "calibration",
                        format!(
                            "the run used calibration {} but spec.json records no folder for it; pass --calibration",
                            used.id
                        ),
                    )
                })?;
                loaded = crate::calibration::Calibration::load(Path::new(path))?;
                if loaded.digest() != used.digest {
                    return Err(Error::invalid(
                        "calibration",
                        format!(
                            "{path} no longer holds the calibration the run used ({} {}, found {}); pass --calibration",
                            used.id,
                            used.digest,
                            loaded.digest()
                        ),
                    ));
                }
                Some(&loaded)
            }
        },
    };
    let matched = match cal {
        Some(c) => {
            c.check_layout(&folder.layout)?;
            let m = c.for_run(folder.spec.bins, folder.spec.pulses_per_pattern);
            let warnings = folder
                .spec
                .calibration
                .as_ref()
                .filter(|u| u.digest == m.digest())
                .map(|u| u.warnings.clone())
                .unwrap_or_default();
            folder.spec.calibration = Some(m.usage(warnings));
            Some(m)
        }
        None => {
            folder.spec.calibration = None;
            None
        }
    };
    let response: &dyn InstrumentResponse = match &matched {
        Some(m) => m,
        None => folder.response(),
    };
    let spec_changed = matches!(
        choice,
        CalibrationChoice::Measured(_) | CalibrationChoice::Nominal
    );
    let RunFolder {
        spec,
        layout,
        scene,
        patterns,
        histograms,
        ..
    } = &folder;
    let method = method.unwrap_or(spec.method);
    if cgls_stop == CglsStop::Converged && method != Method::Cgls {
        return Err(Error::invalid(
            "cgls-stop",
            format!(
                "`converged` applies to method cgls only; this reconstruction uses `{}`",
                method.as_str()
            ),
        ));
    }
    let out = out.unwrap_or(dir);
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    if out != dir {
        write_json(&out.join("spec.json"), &spec)?;
        write_raw(out, patterns, histograms)?;
    } else if spec_changed {
        // The folder's spec names what its results were reconstructed with.
        write_json(&out.join("spec.json"), &spec)?;
    }
    let (slices, reconstruct_s) = reconstruct_and_write(
        out, spec, layout, scene, response, patterns, histograms, method, cgls_stop,
    )?;
    // Status, error and safety belong to the acquisition; keep what the original summary said.
    let old: serde_json::Value = std::fs::read_to_string(dir.join("summary.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(serde_json::Value::Null);
    let status = match old.get("status").and_then(|s| s.as_str()) {
        Some("failed") => RunStatus::Failed,
        Some("interrupted") => RunStatus::Interrupted,
        _ if spec.patterns > 0 && patterns.len() < spec.patterns => RunStatus::Interrupted,
        _ => RunStatus::Succeeded,
    };
    let error = old
        .get("error")
        .and_then(|e| serde_json::from_value::<RunError>(e.clone()).ok());
    let summary = Summary {
        status,
        backend: spec.backend.clone(),
        layout: layout.summary(),
        field_radius_mm: layout.field_radius_mm(),
        patterns: if spec.patterns > 0 {
            spec.patterns
        } else {
            patterns.len()
        },
        patterns_completed: patterns.len(),
        sampling_ratio: spec.sampling_ratio,
        seed: spec.seed,
        method,
        cgls_stop: (method == Method::Cgls).then_some(cgls_stop),
        bin_width_s: spec.bins.bin_width_s,
        slices,
        timings: Timings {
            simulate_s: old
                .pointer("/timings/simulate_s")
                .and_then(|v| v.as_f64())
                .unwrap_or(0.0),
            reconstruct_s,
            total_s: t_start.elapsed().as_secs_f64(),
        },
        error,
        retries: old
            .get("retries")
            .and_then(|r| serde_json::from_value::<Vec<Retry>>(r.clone()).ok())
            .unwrap_or_default(),
        safety: old
            .get("safety")
            .and_then(|s| serde_json::from_value::<SafetyRecord>(s.clone()).ok())
            .map(Into::into),
        flat_field: response.kind(),
    };
    write_json(&out.join("summary.json"), &summary)?;
    Ok(summary)
}

#[derive(Deserialize)]
struct SafetyRecord {
    laser_disarmed: bool,
    dmd_parked: bool,
    at_unix_s: f64,
    errors: Vec<String>,
}

impl From<SafetyRecord> for SafetyReport {
    fn from(r: SafetyRecord) -> Self {
        SafetyReport {
            laser_disarmed: r.laser_disarmed,
            dmd_parked: r.dmd_parked,
            at_unix_s: r.at_unix_s,
            errors: r.errors,
        }
    }
}

/// Reconstructs and writes every per-slice file and the depth map; returns the slice summaries
/// and the reconstruction time.
#[allow(clippy::too_many_arguments)]
fn reconstruct_and_write(
    out: &Path,
    spec: &RunSpec,
    layout: &Layout,
    scene: &Scene,
    response: &dyn InstrumentResponse,
    patterns: &PatternSet,
    histograms: &HistogramSet,
    method: Method,
    cgls_stop: CglsStop,
) -> Result<(Vec<SliceSummary>, f64)> {
    let settings = recon_settings(layout, response, spec, method);
    let t = Instant::now();
    let plan = plan_frame(&settings, histograms);
    let results = reconstruct_planned_with_stop(&settings, cgls_stop, &plan, patterns, histograms);
    let reconstruct_s = t.elapsed().as_secs_f64();
    let n = spec.image_size;
    let cover = layout.pixel_cover(n, 4);
    let mut summaries = Vec::with_capacity(results.len());
    let mut images = Vec::with_capacity(results.len());
    for (k, (r, planned)) in results.iter().zip(&plan.slices).enumerate() {
        let distance = matching_distance(scene, r.window.depth_m);
        let truth = truth_cells(layout.mirror_sets(), layout.projection(), scene, distance);
        let image = cover.resample(&r.cells);
        write_f32(&out.join(format!("slice_{k}.npy")), &image, n, n)?;
        write_f64(&out.join(format!("cells_{k}.npy")), &r.cells)?;
        // What the slice's estimate was divided by, so an independent implementation can check
        // the estimate without re-deriving the instrument's physics.
        write_f64(&out.join(format!("flat_{k}.npy")), &planned.flat)?;
        // A run without targets (hardware: nothing in front of a real rig is known) has no
        // truth, so no truth files that would pretend to be one.
        let has_truth = !scene.targets.is_empty();
        if has_truth {
            write_f64(&out.join(format!("truth_cells_{k}.npy")), &truth)?;
        }
        if let Some((p, q)) = layout.rings_sectors() {
            let lp = &r.cells[layout.fovea_cells()..];
            write_f32(
                &out.join(format!("slice_{k}_logpolar.npy")),
                lp,
                p as usize,
                q as usize,
            )?;
        }
        write_png_atomic(&out.join(format!("slice_{k}.png")), |tmp| {
            render::write_grey(tmp, &image, n)
        })?;
        if has_truth {
            let truth_img = truth_image(scene, layout.field_radius_mm(), n, distance);
            write_f32(&out.join(format!("truth_{k}.npy")), &truth_img, n, n)?;
        }
        let facts = SliceFacts {
            scale: planned.scale,
            saturation_counts: settings.saturation_counts.unwrap_or(u32::MAX),
        };
        summaries.push(slice_summary(k, r, &truth, distance, spec.bins, facts));
        images.push((r.empty_reason.is_none(), r.window.depth_m, image));
    }
    let depth = depth_map(&images, n);
    let depth_f32: Vec<f64> = depth.iter().map(|d| d.unwrap_or(0.0)).collect();
    write_f32(&out.join("depth.npy"), &depth_f32, n, n)?;
    write_png_atomic(&out.join("depth.png"), |tmp| {
        render::write_depth(tmp, &depth, n)
    })?;
    write_point_cloud(
        &out.join("pointcloud.ply"),
        &depth,
        n,
        layout.field_radius_mm(),
    )?;
    Ok((summaries, reconstruct_s))
}

/// What a slice summary records beyond the [`SliceResult`].
#[derive(Debug, Clone, Copy)]
struct SliceFacts {
    scale: f64,
    saturation_counts: u32,
}

fn slice_summary(
    k: usize,
    r: &SliceResult,
    truth: &[f64],
    distance: Option<f64>,
    bins: BinSettings,
    facts: SliceFacts,
) -> SliceSummary {
    let empty = r.empty_reason.is_some();
    // Without a matching target there is no truth to compare with: metrics stay null.
    let metrics = (!empty && distance.is_some()).then(|| image_metrics(&r.cells, truth));
    let (rrr, rer) = match distance {
        Some(_) => {
            let (a, b) = redundancy(truth);
            (Some(a), Some(b))
        }
        None => (None, None),
    };
    let a = bins.offset_s + r.window.first_bin as f64 * bins.bin_width_s;
    let b = bins.offset_s + r.window.end_bin as f64 * bins.bin_width_s;
    SliceSummary {
        index: k,
        depth_m: r.window.depth_m,
        empty,
        empty_reason: r.empty_reason.clone(),
        target_distance_m: distance,
        snr_db: metrics.and_then(|m| m.snr_db),
        psnr_db: metrics.and_then(|m| m.psnr_db),
        rmse: metrics.map(|m| m.rmse),
        rrr,
        rer,
        window_ns: [a * 1e9, b * 1e9],
        patterns_used: r.patterns_used,
        patterns_saturated: r.patterns_saturated,
        first_bin: r.window.first_bin,
        end_bin: r.window.end_bin,
        floor_per_bin: r.window.floor_per_bin,
        scale: facts.scale,
        saturation_counts: facts.saturation_counts,
        solver: r.solver.clone(),
    }
}
