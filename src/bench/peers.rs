//! `r3dcgi bench peers`: r3dcgi's `gi`, `dgi` and least squares against an independent numpy
//! implementation (`bench/peers/reference.py`) on the same run folders, for speed and agreement.
//!
//! Each folder is reconstructed by every method into a sub-folder (least squares as `cgls` run
//! to convergence, [`CglsStop::Converged`]), the reference checks each sub-folder's
//! `cells_<k>.npy` and reports its own time, and r3dcgi's time is measured here in-process.
//! r3dcgi's time is the whole [`reconstruct_with_stop`]: slice detection, flat fields and every
//! slice. The reference is handed the windows, flat fields and scales, so it does less; its time
//! excludes reading the files.

use crate::error::{Error, Result};
use crate::imaging::layout::LayoutSpec;
use crate::imaging::patterns::PatternFamily;
use crate::imaging::recon::Method;
use crate::run::{
    read_folder, recon_settings, reconstruct_folder_with, reconstruct_with_stop, simulate, Backend,
    CglsStop, RunRequest, SimulateRequest, DEFAULT_BINS, DEFAULT_BIN_WIDTH_S, DEFAULT_IMAGE_SIZE,
    DEFAULT_REPETITION_RATE_HZ,
};
use r3dcgi_sim::SimTiming;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;

/// The reference, built into the binary so the benchmark runs from any directory.
pub const REFERENCE_SCRIPT: &str = include_str!("../../bench/peers/reference.py");

/// Largest relative difference (max over cells of |difference| / max |r3dcgi|, per slice) the
/// check accepts.
pub const TOLERANCE: f64 = 1e-9;

/// Environment variable naming the Python interpreter (default `python3`).
pub const PYTHON_ENV: &str = "R3DCGI_PYTHON";

/// The estimates compared.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PeerMethod {
    /// Correlation GI.
    Gi,
    /// Differential GI.
    Dgi,
    /// Least squares: r3dcgi's `cgls` to convergence against `numpy.linalg.lstsq`.
    Lsq,
}

impl PeerMethod {
    /// Every method, in table order.
    pub const ALL: [PeerMethod; 3] = [PeerMethod::Gi, PeerMethod::Dgi, PeerMethod::Lsq];

    /// Name in tables, JSON and the reference's `--method`.
    pub fn as_str(self) -> &'static str {
        match self {
            PeerMethod::Gi => "gi",
            PeerMethod::Dgi => "dgi",
            PeerMethod::Lsq => "lsq",
        }
    }

    /// The r3dcgi method and how its iteration stops.
    pub fn recon(self) -> (Method, CglsStop) {
        match self {
            PeerMethod::Gi => (Method::Gi, CglsStop::Discrepancy),
            PeerMethod::Dgi => (Method::Dgi, CglsStop::Discrepancy),
            PeerMethod::Lsq => (Method::Cgls, CglsStop::Converged),
        }
    }
}

/// A folder to simulate for the comparison.
#[derive(Debug, Clone)]
pub struct PeerCase {
    /// Name of the folder and in the table, e.g. `retina_8x40_sr2`.
    pub name: String,
    /// Layout.
    pub layout: LayoutSpec,
    /// Patterns per cell.
    pub sampling_ratio: f64,
}

/// The default folders: the paper's smallest retina layout and two Cartesian grids, with
/// sampling ratio 2 where least squares is compared (it needs a full-rank slice).
pub fn default_cases() -> Vec<PeerCase> {
    let case = |name: &str, layout, sampling_ratio| PeerCase {
        name: name.into(),
        layout,
        sampling_ratio,
    };
    vec![
        case("retina_8x40_sr1", LayoutSpec::retina(8, 40, 25.0), 1.0),
        case("retina_8x40_sr2", LayoutSpec::retina(8, 40, 25.0), 2.0),
        case(
            "cartesian_32x32_sr2",
            LayoutSpec::cartesian(32, 32, 25.0),
            2.0,
        ),
        case(
            "cartesian_64x64_sr1",
            LayoutSpec::cartesian(64, 64, 25.0),
            1.0,
        ),
    ]
}

/// Least squares is compared only on folders with at least this many patterns per cell: below
/// about 1 the slice is rank-deficient, and near 1 badly conditioned, so neither solver's
/// answer is one well-defined number.
pub const LSQ_MIN_RATIO: f64 = 1.5;

/// What to compare.
#[derive(Debug, Clone)]
pub struct PeersOptions {
    /// Scene of the simulated folders.
    pub scene: String,
    /// Folders to simulate (ignored when `folders` is not empty).
    pub cases: Vec<PeerCase>,
    /// Existing run folders to compare on instead of simulating.
    pub folders: Vec<PathBuf>,
    /// Where the simulated folders, the per-method reconstructions and the script go.
    pub out: PathBuf,
    /// Timed repeats of each reconstruction, on both sides (the median is reported).
    pub repeats: usize,
    /// Pattern seed of the simulated folders.
    pub seed: u64,
    /// Python interpreter.
    pub python: String,
}

impl Default for PeersOptions {
    fn default() -> Self {
        Self {
            scene: "pentagram".into(),
            cases: default_cases(),
            folders: Vec::new(),
            out: PathBuf::from("out/peers"),
            repeats: 5,
            seed: 1,
            python: std::env::var(PYTHON_ENV).unwrap_or_else(|_| "python3".into()),
        }
    }
}

/// One line of the comparison: one folder, one method.
#[derive(Debug, Clone, Serialize)]
pub struct PeerRow {
    /// Folder name.
    pub folder: String,
    /// Cells of the layout.
    pub cells: usize,
    /// Patterns in the folder.
    pub patterns: usize,
    /// Method.
    pub method: PeerMethod,
    /// Slices reconstructed.
    pub slices: usize,
    /// r3dcgi's median time, s.
    pub r3dcgi_s: f64,
    /// The numpy reference's median time, s.
    pub numpy_s: f64,
    /// `numpy_s / r3dcgi_s`: how many times faster r3dcgi is.
    pub ratio: f64,
    /// Largest relative difference over the slices (`null`: r3dcgi's slice is all zeros and the
    /// reference's is not).
    pub max_relative_difference: Option<f64>,
    /// Whether the reference's check passed (every slice within [`TOLERANCE`], same patterns
    /// used, same empty slices).
    pub ok: bool,
    /// The numpy version the reference ran with.
    pub numpy: String,
}

/// Runs the comparison. `progress` hears what is being done.
pub async fn peers(options: &PeersOptions, mut progress: impl FnMut(&str)) -> Result<Vec<PeerRow>> {
    if options.repeats == 0 {
        return Err(Error::invalid("repeats", "must be at least 1"));
    }
    std::fs::create_dir_all(&options.out).map_err(|e| Error::io(&options.out, e))?;
    let script = options.out.join("reference.py");
    std::fs::write(&script, REFERENCE_SCRIPT).map_err(|e| Error::io(&script, e))?;
    let mut sources: Vec<(String, PathBuf)> = Vec::new();
    if options.folders.is_empty() {
        for case in &options.cases {
            progress(&format!("simulating {}", case.name));
            let dir = options.out.join(&case.name).join("run");
            simulate(
                &simulate_request(options, case, &dir),
                Arc::new(AtomicBool::new(false)),
                |_, _| {},
            )
            .await?;
            sources.push((case.name.clone(), dir));
        }
    } else {
        for (i, dir) in options.folders.iter().enumerate() {
            let base = dir
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| format!("folder_{i}"));
            // Two folders of the same name must not share their reconstructions.
            let name = if sources.iter().any(|(n, _)| *n == base) {
                format!("{base}_{i}")
            } else {
                base
            };
            sources.push((name, dir.clone()));
        }
    }
    let mut rows = Vec::new();
    for (name, dir) in &sources {
        let folder = read_folder(dir)?;
        let cells = folder.layout.len();
        let patterns = folder.patterns.len();
        for method in PeerMethod::ALL {
            if method == PeerMethod::Lsq && (patterns as f64) < LSQ_MIN_RATIO * cells as f64 {
                continue;
            }
            let (recon_method, stop) = method.recon();
            progress(&format!("{name}: {} with r3dcgi", method.as_str()));
            let target = options.out.join(name).join(method.as_str());
            reconstruct_folder_with(dir, Some(recon_method), stop, Some(&target))?;
            let settings = recon_settings(
                &folder.layout,
                folder.response(),
                &folder.spec,
                recon_method,
            );
            let mut times = Vec::with_capacity(options.repeats);
            let mut slices = 0;
            for _ in 0..options.repeats {
                let t = Instant::now();
                let results =
                    reconstruct_with_stop(&settings, stop, &folder.patterns, &folder.histograms);
                times.push(t.elapsed().as_secs_f64());
                slices = results.len();
            }
            progress(&format!("{name}: {} with numpy", method.as_str()));
            let peer = run_reference(&options.python, &script, &target, options.repeats)?;
            let r3dcgi_s = median(&mut times);
            rows.push(PeerRow {
                folder: name.clone(),
                cells,
                patterns,
                method,
                slices,
                r3dcgi_s,
                numpy_s: peer.seconds,
                ratio: if r3dcgi_s > 0.0 {
                    peer.seconds / r3dcgi_s
                } else {
                    f64::INFINITY
                },
                max_relative_difference: peer.max_relative_error,
                ok: peer.ok,
                numpy: peer.numpy,
            });
        }
    }
    Ok(rows)
}

fn simulate_request(options: &PeersOptions, case: &PeerCase, out: &Path) -> SimulateRequest {
    SimulateRequest {
        run: RunRequest {
            layout: case.layout.clone(),
            sampling_ratio: case.sampling_ratio,
            seed: options.seed,
            patterns: PatternFamily::Bernoulli,
            method: Method::Gi,
            pulses_per_pattern: 1,
            repetition_rate_hz: DEFAULT_REPETITION_RATE_HZ,
            image_size: DEFAULT_IMAGE_SIZE,
            bins: DEFAULT_BINS,
            bin_width_ps: DEFAULT_BIN_WIDTH_S * 1e12,
            offset_ns: 0.0,
            pulse_energy_j: None,
            inject: Vec::new(),
            true_instrument: None,
            calibration: None,
        },
        scene: options.scene.clone(),
        timing: SimTiming::Fast,
        backend: Backend::Sim,
        out: out.to_path_buf(),
    }
}

fn median(times: &mut [f64]) -> f64 {
    times.sort_by(f64::total_cmp);
    times.get(times.len() / 2).copied().unwrap_or(0.0)
}

/// What the reference said about one folder.
#[derive(Debug, Clone)]
struct PeerResult {
    seconds: f64,
    max_relative_error: Option<f64>,
    ok: bool,
    numpy: String,
}

/// Runs `reference.py DIR --check --json`; a failed check is a result, anything else an error.
fn run_reference(python: &str, script: &Path, dir: &Path, repeats: usize) -> Result<PeerResult> {
    let output = Command::new(python)
        .arg(script)
        .arg(dir)
        .args(["--check", "--json", "--repeats", &repeats.to_string()])
        .output()
        .map_err(|e| {
            Error::invalid(
                "python",
                format!(
                    "cannot run `{python}`: {e}; install Python 3 with numpy or name the interpreter in {PYTHON_ENV}"
                ),
            )
        })?;
    let stderr = String::from_utf8_lossy(&output.stderr);
    match output.status.code() {
        Some(0 | 1) => {}
        Some(3) => {
            return Err(Error::invalid(
                "python",
                format!("`{python}` has no numpy: {}", stderr.trim()),
            ))
        }
        _ => {
            return Err(Error::io(
                script,
                format!(
                    "the reference failed on {} ({}): {}",
                    dir.display(),
                    output.status,
                    stderr.trim()
                ),
            ))
        }
    }
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).map_err(|e| {
        Error::io(
            script,
            format!("printed no JSON report for {}: {e}", dir.display()),
        )
    })?;
    let entry = report.pointer("/methods/0").ok_or_else(|| {
        Error::io(
            script,
            format!("its report for {} names no method", dir.display()),
        )
    })?;
    Ok(PeerResult {
        seconds: entry
            .get("seconds")
            .and_then(|v| v.as_f64())
            .unwrap_or(f64::NAN),
        max_relative_error: entry.get("max_relative_error").and_then(|v| v.as_f64()),
        ok: entry.get("ok").and_then(|v| v.as_bool()).unwrap_or(false),
        numpy: report
            .get("numpy")
            .and_then(|v| v.as_str())
            .unwrap_or("unknown")
            .to_owned(),
    })
}

/// The rows as a Markdown table.
pub fn to_markdown(rows: &[PeerRow]) -> String {
    let mut s = String::from(
        "| folder | cells | patterns | method | slices | r3dcgi (ms) | numpy (ms) | numpy / r3dcgi | max rel. diff | check |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {:.3} | {:.3} | {:.1} | {} | {} |\n",
            r.folder,
            r.cells,
            r.patterns,
            r.method.as_str(),
            r.slices,
            r.r3dcgi_s * 1e3,
            r.numpy_s * 1e3,
            r.ratio,
            match r.max_relative_difference {
                None => "inf".to_owned(),
                Some(0.0) => "0".to_owned(),
                Some(d) => format!("{d:.2e}"),
            },
            if r.ok { "ok" } else { "FAILED" }
        ));
    }
    s
}
