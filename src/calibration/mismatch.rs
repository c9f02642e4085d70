//! The experiment that breaks the inverse crime: a scene simulated through a *true* instrument
//! that differs from the nominal one the way real rigs do, reconstructed (a) with the nominal
//! flat field and (b) with a calibration measured on the true instrument. Shared by the test
//! (tests/calibration.rs) and `r3dcgi bench calibration`, which prints the table and the images.

use super::procedure::{CalibrationPlan, DEFAULT_DARK_FRAMES, DEFAULT_PULSES_PER_PATTERN};
use super::simulated::{calibrate_simulated, SimulatedBackend, SimulatedCalibration};
use super::Calibration;
use crate::acquire::RunControl;
use crate::error::{Error, Result};
use crate::imaging::layout::{Layout, LayoutSpec};
use crate::imaging::patterns::PatternFamily;
use crate::imaging::recon::Method;
use crate::run::{
    self, Backend, CalibrationChoice, CglsStop, RunRequest, SimulateRequest, Summary,
};
use r3dcgi_drivers::BinSettings;
use r3dcgi_instrument::Instrument;
use r3dcgi_sim::{Scene, SimTiming};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

/// A way the true instrument differs from the nominal one.
#[derive(Debug, Clone, PartialEq)]
pub struct Perturbation {
    /// Short name for tables.
    pub name: String,
    /// The true instrument.
    pub true_instrument: Instrument,
}

impl Perturbation {
    /// The rig: beam waist 25 % smaller, beam centre 3 mm off axis, efficiency 30 %
    /// lower, a 0.4 ns time offset.
    pub fn typical(nominal: &Instrument) -> Self {
        let mut t = *nominal;
        t.laser.waist_mm *= 0.75;
        t.laser.center_mm = [3.0, 0.0];
        t.detector.efficiency *= 0.7;
        t.time_offset_s = 0.4e-9;
        Perturbation {
            name: "waist -25%, centre +3 mm x, efficiency -30%, offset +0.4 ns".into(),
            true_instrument: t,
        }
    }

    /// A rig with other faults: a wider beam off axis diagonally, a smaller receiver, more
    /// timing jitter, five times the ambient light, and a negative offset.
    pub fn wide_and_noisy(nominal: &Instrument) -> Self {
        let mut t = *nominal;
        t.laser.waist_mm *= 1.3;
        t.laser.center_mm = [-2.0, 2.5];
        t.receiver.aperture_diameter_mm *= 0.9;
        t.detector.efficiency *= 0.85;
        t.detector.jitter_sigma_ps = 250.0;
        t.detector.ambient_rate_hz *= 5.0;
        t.time_offset_s = -0.3e-9;
        Perturbation {
            name: "waist +30%, centre (-2, +2.5) mm, aperture -10%, efficiency -15%, jitter 250 ps, ambient x5, offset -0.3 ns".into(),
            true_instrument: t,
        }
    }

    /// A weaker laser and a long cable: pulse energy 40 % lower, pulse 30 % longer, 1.5 ns
    /// offset.
    pub fn weak_laser(nominal: &Instrument) -> Self {
        let mut t = *nominal;
        t.laser.pulse_energy_j *= 0.6;
        t.laser.pulse_sigma_s *= 1.3;
        t.time_offset_s = 1.5e-9;
        Perturbation {
            name: "pulse energy -40%, pulse +30% longer, offset +1.5 ns".into(),
            true_instrument: t,
        }
    }
}

/// The sizes of the experiment.
#[derive(Debug, Clone)]
pub struct MismatchSetup {
    /// The scene (its targets; its instrument sections are ignored).
    pub scene: Scene,
    /// The layout.
    pub layout: LayoutSpec,
    /// Pulses per pattern of the scene run.
    pub pulses_per_pattern: u32,
    /// Pulses per pattern of the calibration runs.
    pub calibration_pulses: u32,
    /// Panel distance, m.
    pub panel_distance_m: f64,
    /// Seed.
    pub seed: u64,
}

impl Default for MismatchSetup {
    /// [`four_squares`] on a 16 x 16 Cartesian grid with a full Hadamard pass pair: small
    /// enough to run in seconds in a debug build.
    fn default() -> Self {
        MismatchSetup {
            scene: four_squares(),
            layout: LayoutSpec::cartesian(16, 16, 40.0),
            pulses_per_pattern: 200,
            calibration_pulses: DEFAULT_PULSES_PER_PATTERN,
            panel_distance_m: 6.0,
            seed: 7,
        }
    }
}

/// The paper's four targets (6, 7, 8, 9 m; reflectivity 0.7 to 0.4; at (+-17, +-17) mm) made
/// 20 mm squares: a reflectivity error is only the flat field's when some cells lie wholly on a
/// target (on a cell a shape covers in part, any beam gradient across the cell weighs the part
/// differently from its area, whatever the flat field).
pub fn four_squares() -> Scene {
    let mut scene = Scene::builtin("paper").unwrap_or_else(|_| Scene {
        name: String::new(),
        targets: Vec::new(),
        instrument: None,
    });
    for t in &mut scene.targets {
        t.shape = r3dcgi_sim::scene::Shape::Rectangle {
            width_mm: 20.0,
            height_mm: 20.0,
        };
    }
    scene.name = "four-squares".into();
    scene
}

/// The errors of one reconstruction against the truth.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Errors {
    /// Mean over targets of `|mean estimate / mean truth - 1|` on each target's fully covered
    /// cells.
    pub reflectivity_rel: f64,
    /// Largest such error of any target.
    pub reflectivity_rel_max: f64,
    /// Signed mean over targets of the same ratio minus 1 (negative: too dark).
    pub reflectivity_bias: f64,
    /// Largest `|slice depth - target distance|`, m.
    pub depth_abs_max_m: f64,
    /// Targets matched by a slice.
    pub targets_found: usize,
    /// Per target: distance (m), reflectivity ratio - 1, depth error (m), cells used.
    pub per_target: Vec<[f64; 4]>,
}

/// One row of the mismatch table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MismatchRow {
    /// The perturbation.
    pub perturbation: String,
    /// Nominal flat field.
    pub nominal: Errors,
    /// Measured calibration.
    pub calibrated: Errors,
    /// The run folders (nominal, calibrated) and the calibration folder.
    pub folders: [PathBuf; 3],
}

/// Runs the experiment for `perturbation` under `dir`: simulate, calibrate on the same true
/// instrument, reconstruct both ways.
pub async fn run_mismatch(
    setup: &MismatchSetup,
    perturbation: &Perturbation,
    dir: &Path,
) -> Result<MismatchRow> {
    let nominal = Instrument::default();
    let layout = setup.layout.build()?;
    let n = layout.len();
    let nominal_dir = dir.join("nominal");
    let calibrated_dir = dir.join("calibrated");
    let cal_dir = dir.join("calibration");
    let bins = BinSettings {
        bin_width_s: run::DEFAULT_BIN_WIDTH_S,
        bins: run::DEFAULT_BINS,
        offset_s: 0.0,
    };
    // The scene run: Hadamard pass pair, so GI inverts exactly and the errors left are the
    // instrument's, not the sampling's.
    let req = SimulateRequest {
        run: RunRequest {
            sampling_ratio: CalibrationPlan::panel_patterns_for(n, None) as f64 / n as f64,
            seed: setup.seed,
            patterns: PatternFamily::Hadamard,
            method: Method::Gi,
            pulses_per_pattern: setup.pulses_per_pattern,
            bins: bins.bins,
            bin_width_ps: bins.bin_width_s * 1e12,
            offset_ns: bins.offset_s * 1e9,
            image_size: 64,
            true_instrument: Some(perturbation.true_instrument),
            ..RunRequest::new(setup.layout.clone())
        },
        scene: setup.scene.name.clone(),
        timing: SimTiming::Fast,
        backend: Backend::Sim,
        out: nominal_dir.clone(),
    };
    let nominal_summary = simulate_through(&req, setup.scene.clone()).await?;
    // The calibration: dark run and white panel through the same true instrument.
    let mut plan = CalibrationPlan {
        bins,
        pulser: r3dcgi_drivers::PulserSettings {
            pulses_per_trigger: setup.calibration_pulses,
            period_s: 1.0 / run::DEFAULT_REPETITION_RATE_HZ,
            trigger: r3dcgi_drivers::TriggerSource::Software,
            width_s: 1e-8,
            delay_s: 0.0,
        },
        dark_frames: DEFAULT_DARK_FRAMES,
        panel_patterns: 0,
    };
    plan.panel_patterns = CalibrationPlan::panel_patterns_for(n, None);
    let opts = SimulatedCalibration {
        layout: layout.clone(),
        distances_m: vec![setup.panel_distance_m],
        reflectivity: super::procedure::DEFAULT_REFLECTIVITY,
        true_instrument: perturbation.true_instrument,
        nominal,
        plan,
        noise_seed: setup.seed.wrapping_mul(31).wrapping_add(5),
        backend: SimulatedBackend::Sim,
        timing: SimTiming::Fast,
        created_unix_s: crate::storage::now_unix_s(),
    };
    let control = RunControl::new();
    let mut cal = calibrate_simulated(&opts, &control, &mut |_, _, _| {}).await?;
    cal.save(&cal_dir)?;
    let calibrated_summary = run::reconstruct_folder_calibrated(
        &nominal_dir,
        None,
        CglsStop::Discrepancy,
        Some(&calibrated_dir),
        CalibrationChoice::Measured(&cal),
    )?;
    Ok(MismatchRow {
        perturbation: perturbation.name.clone(),
        nominal: errors(&nominal_dir, &nominal_summary, &layout)?,
        calibrated: errors(&calibrated_dir, &calibrated_summary, &layout)?,
        folders: [nominal_dir, calibrated_dir, cal_dir],
    })
}

/// Simulates `req` (whose run names the true instrument) on `scene` with the default nominal
/// instrument assumed, through the same run path as `r3dcgi simulate`.
async fn simulate_through(req: &SimulateRequest, mut scene: Scene) -> Result<Summary> {
    scene.instrument = None;
    let prepared = run::prepare(req, scene)?;
    let stop = Arc::new(AtomicBool::new(false));
    run::run_prepared(prepared, None, &req.out, stop, |_, _| {}, &|| Ok(())).await
}

/// The errors of the reconstruction in run folder `dir` against its truth cells.
pub fn errors(dir: &Path, summary: &Summary, layout: &Layout) -> Result<Errors> {
    let read = |name: String| -> Result<Vec<f64>> {
        let path = dir.join(name);
        let arr: ndarray::Array1<f64> =
            ndarray_npy::read_npy(&path).map_err(|e| Error::io(&path, e))?;
        Ok(arr.to_vec())
    };
    let (mut rel, mut bias, mut worst, mut depth, mut found) = (0.0, 0.0, 0f64, 0f64, 0);
    let mut per_target = Vec::new();
    for s in &summary.slices {
        let Some(target) = s.target_distance_m else {
            continue;
        };
        if s.empty {
            continue;
        }
        let cells = read(format!("cells_{}.npy", s.index))?;
        let truth = read(format!("truth_cells_{}.npy", s.index))?;
        let peak = truth.iter().fold(0f64, |a, &v| a.max(v));
        // Cells the target covers fully: partly covered edge cells mix target and background.
        let inside: Vec<usize> = (0..layout.len().min(truth.len()))
            .filter(|&c| peak > 0.0 && truth[c] >= 0.999 * peak)
            .collect();
        if inside.is_empty() {
            continue;
        }
        let est = inside.iter().map(|&c| cells[c]).sum::<f64>() / inside.len() as f64;
        let tru = inside.iter().map(|&c| truth[c]).sum::<f64>() / inside.len() as f64;
        let ratio = est / tru - 1.0;
        rel += ratio.abs();
        bias += ratio;
        worst = worst.max(ratio.abs());
        depth = depth.max((s.depth_m - target).abs());
        found += 1;
        per_target.push([target, ratio, s.depth_m - target, inside.len() as f64]);
    }
    let k = found.max(1) as f64;
    Ok(Errors {
        reflectivity_rel: rel / k,
        reflectivity_rel_max: worst,
        reflectivity_bias: bias / k,
        depth_abs_max_m: depth,
        targets_found: found,
        per_target,
    })
}

/// Loads the calibration written by [`run_mismatch`] (for callers that want its fit).
pub fn load_calibration(row: &MismatchRow) -> Result<Calibration> {
    Ok(Calibration::load(&row.folders[2])?)
}

/// The sum of a run folder's slice images (`slice_<k>.npy`, or `truth_<k>.npy` with `truth`,
/// for every slice its `summary.json` lists): every target in one reflectivity image of side
/// `n`.
pub fn composite(dir: &Path, n: usize, truth: bool) -> Result<Vec<f64>> {
    let summary_path = dir.join("summary.json");
    let text = std::fs::read_to_string(&summary_path).map_err(|e| Error::io(&summary_path, e))?;
    let summary: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| Error::io(&summary_path, e))?;
    let mut sum = vec![0.0; n * n];
    for s in summary["slices"].as_array().into_iter().flatten() {
        let k = s["index"].as_u64().unwrap_or(0);
        let name = if truth { "truth" } else { "slice" };
        let path = dir.join(format!("{name}_{k}.npy"));
        let arr: ndarray::Array2<f32> =
            ndarray_npy::read_npy(&path).map_err(|e| Error::io(&path, e))?;
        for (acc, v) in sum.iter_mut().zip(arr.iter()) {
            *acc += f64::from(*v);
        }
    }
    Ok(sum)
}

/// Writes rows of images side by side (each `n x n`, reflectivity 0 black to 1 white, the same
/// scale for all so that a dark reconstruction looks dark), 2 px per value, 4 px gaps.
pub fn write_comparison_png(path: &Path, rows: &[Vec<Vec<f64>>], n: usize) -> Result<()> {
    const UP: usize = 2;
    const GAP: usize = 4;
    let cols = rows.iter().map(Vec::len).max().unwrap_or(0);
    let width = cols * n * UP + (cols + 1) * GAP;
    let height = rows.len() * n * UP + (rows.len() + 1) * GAP;
    let mut data = vec![96u8; width * height];
    for (r, row) in rows.iter().enumerate() {
        for (c, image) in row.iter().enumerate() {
            let (x0, y0) = (GAP + c * (n * UP + GAP), GAP + r * (n * UP + GAP));
            for y in 0..n * UP {
                for x in 0..n * UP {
                    let v = image.get((y / UP) * n + x / UP).copied().unwrap_or(0.0);
                    let g = if v.is_finite() {
                        v.clamp(0.0, 1.0)
                    } else {
                        0.0
                    };
                    data[(y0 + y) * width + x0 + x] = (g * 255.0).round() as u8;
                }
            }
        }
    }
    let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), width as u32, height as u32);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().map_err(|e| Error::io(path, e))?;
    w.write_image_data(&data).map_err(|e| Error::io(path, e))?;
    w.finish().map_err(|e| Error::io(path, e))?;
    Ok(())
}

/// The mismatch table as Markdown.
pub fn table_markdown(rows: &[MismatchRow]) -> String {
    let mut s = String::from(
        "| true instrument vs nominal | reflectivity error, nominal (mean / worst target) | reflectivity error, calibrated (mean / worst) | depth error, nominal (worst) | depth error, calibrated (worst) |\n|---|---|---|---|---|\n",
    );
    for r in rows {
        s.push_str(&format!(
            "| {} | {:+.1} % / {:.1} % | {:+.1} % / {:.1} % | {:.1} mm | {:.2} mm |\n",
            r.perturbation,
            100.0 * r.nominal.reflectivity_bias,
            100.0 * r.nominal.reflectivity_rel_max,
            100.0 * r.calibrated.reflectivity_bias,
            100.0 * r.calibrated.reflectivity_rel_max,
            1e3 * r.nominal.depth_abs_max_m,
            1e3 * r.calibrated.depth_abs_max_m,
        ));
    }
    s
}
