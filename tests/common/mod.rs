//! Helpers shared by the integration tests.
#![allow(dead_code)]

use r3dcgi::imaging::layout::LayoutSpec;
use r3dcgi::run::{simulate, RunRequest, SimulateRequest, Summary};
use r3dcgi_drivers::BinSettings;
use r3dcgi_sim::SimTiming;
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

/// The CLI's default time axis.
pub fn default_bins() -> BinSettings {
    BinSettings {
        bin_width_s: 100e-12,
        bins: 1024,
        offset_s: 0.0,
    }
}

/// A simulate request with the CLI's defaults.
pub fn request(
    scene: &str,
    layout: LayoutSpec,
    sampling_ratio: f64,
    seed: u64,
    out: &Path,
) -> SimulateRequest {
    SimulateRequest {
        run: RunRequest {
            sampling_ratio,
            seed,
            image_size: 64,
            ..RunRequest::new(layout)
        },
        scene: scene.to_owned(),
        timing: SimTiming::Fast,
        backend: r3dcgi::run::Backend::Sim,
        out: out.to_path_buf(),
    }
}

/// Runs a simulation to completion on a private runtime.
pub fn run(req: &SimulateRequest) -> Summary {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(simulate(req, Arc::new(AtomicBool::new(false)), |_, _| {}))
        .expect("simulation runs")
}

/// Reads an f32 2-D array from a run folder.
pub fn read_f32(path: &Path) -> ndarray::Array2<f32> {
    ndarray_npy::read_npy(path).expect("readable npy")
}

/// Pearson correlation of two equally long slices.
pub fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let ma = a.iter().sum::<f64>() / n;
    let mb = b.iter().sum::<f64>() / n;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma) * (x - ma);
        sbb += (y - mb) * (y - mb);
    }
    if saa == 0.0 || sbb == 0.0 {
        0.0
    } else {
        sab / (saa * sbb).sqrt()
    }
}

/// The first slice of a run whose detector saturates: saturated patterns are counted and
/// dropped, every pattern is either used or saturated, and a slice left with fewer than two
/// patterns says that saturation emptied it.
pub fn assert_saturation_accounted(summary: &Summary) {
    assert!(!summary.slices.is_empty());
    let s = &summary.slices[0];
    assert!(s.patterns_saturated > 0, "{s:?}");
    assert_eq!(s.patterns_saturated + s.patterns_used, summary.patterns);
    if s.patterns_used < 2 {
        assert!(
            s.empty
                && s.empty_reason
                    .as_deref()
                    .is_some_and(|r| r.contains("saturated"))
        );
    }
}
