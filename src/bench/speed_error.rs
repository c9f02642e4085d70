//! `r3dcgi bench speed-error`: reconstruction wall time against image error, per layout,
//! sampling ratio and method, on one simulated scene.
//!
//! Each (layout, sampling ratio) is acquired once through the simulated rig; every method then
//! reconstructs the same data, so differences between methods are the methods' own. Times are
//! medians over repeats of [`reconstruct`] (slice detection, flat field and the estimate of every
//! slice, no file I/O); errors compare the slice matched to the scene's target with the truth
//! on the cells.

use super::throughput::acquire_in_memory;
use crate::error::{Error, Result};
use crate::imaging::layout::LayoutSpec;
use crate::imaging::metrics::image_metrics;
use crate::imaging::patterns::PatternFamily;
use crate::imaging::recon::{reconstruct, Method};
use r3dcgi_sim::truth::{matching_distance, truth_cells};
use r3dcgi_sim::Scene;
use serde::Serialize;
use std::path::Path;
use std::time::Instant;

/// The layouts of the comparison: the paper's four retina layouts and its Cartesian grid, all
/// over a 25 mm field.
pub fn default_layouts() -> Vec<(String, LayoutSpec)> {
    vec![
        ("retina_8x40".into(), LayoutSpec::retina(8, 40, 25.0)),
        ("retina_12x60".into(), LayoutSpec::retina(12, 60, 25.0)),
        ("retina_16x80".into(), LayoutSpec::retina(16, 80, 25.0)),
        ("retina_20x100".into(), LayoutSpec::retina(20, 100, 25.0)),
        (
            "cartesian_64x64".into(),
            LayoutSpec::cartesian(64, 64, 25.0),
        ),
    ]
}

/// The sampling ratios of the comparison.
pub const DEFAULT_RATIOS: [f64; 5] = [0.1, 0.25, 0.5, 1.0, 2.0];

/// What to compare.
#[derive(Debug, Clone)]
pub struct SpeedErrorOptions {
    /// Scene name or file.
    pub scene: String,
    /// Layouts, each with the name used in the outputs.
    pub layouts: Vec<(String, LayoutSpec)>,
    /// Sampling ratios.
    pub ratios: Vec<f64>,
    /// Methods.
    pub methods: Vec<Method>,
    /// Timed repeats per reconstruction (the median is reported).
    pub repeats: usize,
    /// Pattern seed.
    pub seed: u64,
    /// Pattern family.
    pub patterns: PatternFamily,
}

impl Default for SpeedErrorOptions {
    fn default() -> Self {
        Self {
            scene: "pentagram".into(),
            layouts: default_layouts(),
            ratios: DEFAULT_RATIOS.to_vec(),
            methods: Method::ALL.to_vec(),
            repeats: 5,
            seed: 1,
            patterns: PatternFamily::Bernoulli,
        }
    }
}

/// One line of the comparison.
#[derive(Debug, Clone, Serialize)]
pub struct SpeedErrorRow {
    /// `retina_8x40`, `cartesian_64x64`, ...
    pub layout: String,
    /// Patterns per cell.
    pub sampling_ratio: f64,
    /// The method.
    pub method: Method,
    /// Median reconstruction wall time, s.
    pub seconds: f64,
    /// Affine-fitted energy SNR of the target's slice, dB.
    pub snr_db: Option<f64>,
    /// PSNR, dB.
    pub psnr_db: Option<f64>,
    /// RMSE, reflectivity units.
    pub rmse: Option<f64>,
}

/// Runs the comparison; `progress(done, total)` is called after each reconstruction timed.
pub async fn speed_error(
    options: &SpeedErrorOptions,
    mut progress: impl FnMut(usize, usize) + Send,
) -> Result<Vec<SpeedErrorRow>> {
    if options.repeats == 0 {
        return Err(Error::invalid("repeats", "must be at least 1"));
    }
    let scene = Scene::load(&options.scene)?;
    let total = options.layouts.len() * options.ratios.len() * options.methods.len();
    let mut done = 0;
    let mut rows = Vec::with_capacity(total);
    for (name, spec) in &options.layouts {
        for &ratio in &options.ratios {
            let data = acquire_in_memory(
                &scene,
                &options.scene,
                spec.clone(),
                ratio,
                options.seed,
                options.patterns,
                Method::Gi,
            )
            .await?;
            let (prepared, patterns, histograms) =
                (&data.prepared, &data.patterns, &data.histograms);
            for &method in &options.methods {
                let settings = crate::run::recon_settings(
                    &prepared.layout,
                    prepared.response(),
                    &prepared.spec,
                    method,
                );
                let mut times = Vec::with_capacity(options.repeats);
                let mut results = Vec::new();
                for _ in 0..options.repeats {
                    let t = Instant::now();
                    results = reconstruct(&settings, patterns, histograms);
                    times.push(t.elapsed().as_secs_f64());
                }
                times.sort_by(f64::total_cmp);
                // The slice of the scene's target (the pentagram has one).
                let best = results
                    .iter()
                    .filter(|r| r.empty_reason.is_none())
                    .filter_map(|r| {
                        matching_distance(&prepared.scene, r.window.depth_m).map(|d| (r, d))
                    })
                    .map(|(r, d)| {
                        let truth = truth_cells(
                            prepared.layout.mirror_sets(),
                            prepared.layout.projection(),
                            &prepared.scene,
                            Some(d),
                        );
                        image_metrics(&r.cells, &truth)
                    })
                    .max_by(|a, b| {
                        a.snr_db
                            .unwrap_or(f64::NEG_INFINITY)
                            .total_cmp(&b.snr_db.unwrap_or(f64::NEG_INFINITY))
                    });
                rows.push(SpeedErrorRow {
                    layout: name.clone(),
                    sampling_ratio: ratio,
                    method,
                    seconds: times[times.len() / 2],
                    snr_db: best.and_then(|m| m.snr_db),
                    psnr_db: best.and_then(|m| m.psnr_db),
                    rmse: best.map(|m| m.rmse),
                });
                done += 1;
                progress(done, total);
            }
        }
    }
    Ok(rows)
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "-".to_owned(), |x| format!("{x:.digits$}"))
}

/// `speed_error.csv`.
pub fn to_csv(rows: &[SpeedErrorRow]) -> String {
    let mut s = String::from("layout,sampling_ratio,method,seconds,snr_db,psnr_db,rmse\n");
    for r in rows {
        s.push_str(&format!(
            "{},{},{},{:.9},{},{},{}\n",
            r.layout,
            r.sampling_ratio,
            r.method.as_str(),
            r.seconds,
            r.snr_db.map_or(String::new(), |v| format!("{v:.6}")),
            r.psnr_db.map_or(String::new(), |v| format!("{v:.6}")),
            r.rmse.map_or(String::new(), |v| format!("{v:.9}")),
        ));
    }
    s
}

/// `speed_error.md`: one table, times in milliseconds.
pub fn to_markdown(rows: &[SpeedErrorRow], machine: &str) -> String {
    let mut s = format!(
        "# Speed against error\n\nMachine: {machine}\n\n| layout | SR | method | median time (ms) | snr_db | psnr_db | rmse |\n|---|---|---|---|---|---|---|\n"
    );
    for r in rows {
        s.push_str(&format!(
            "| {} | {} | {} | {:.3} | {} | {} | {} |\n",
            r.layout,
            r.sampling_ratio,
            r.method.as_str(),
            r.seconds * 1e3,
            opt(r.snr_db, 2),
            opt(r.psnr_db, 2),
            opt(r.rmse, 4),
        ));
    }
    s
}

/// One line describing this machine (CPU model, logical CPUs, OS).
pub fn machine_description() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    format!(
        "{cpu}, {threads} logical CPUs, {} {}",
        std::env::consts::OS,
        std::env::consts::ARCH
    )
}

/// Draws `speed_error.png`: time (log scale) against `snr_db`, one curve per method and layout
/// through its sampling ratios.
pub fn plot(rows: &[SpeedErrorRow], path: &Path) -> Result<()> {
    crate::render::plot_speed_error(rows, path)
}
