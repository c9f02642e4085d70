//! Temporary exploration harness (to be deleted).
mod common;

use common::{request, run};
use r3dcgi::imaging::layout::{Layout, LayoutSpec};
use r3dcgi::imaging::metrics::image_metrics;
use r3dcgi::imaging::recon::{detect_slices, flat_field, HistogramSet};
use r3dcgi::imaging::solvers::*;
use r3dcgi::imaging::patterns::PatternSet;
use r3dcgi::imaging::truth::{matching_distance, truth_cells};
use r3dcgi_sim::physics::{gaussian_fraction, return_sigma_s};
use r3dcgi_sim::Scene;
use std::time::Instant;

struct Data {
    layout: Layout,
    patterns: PatternSet,
    used: Vec<usize>,
    bucket: Vec<f64>,
    flat: Vec<f64>,
    k: f64,
    truth: Vec<f64>,
    gi: f64,
}

fn load(scene: &str, spec: LayoutSpec, sr: f64, seed: u64, pulses: u32) -> Data {
    let dir = tempfile::tempdir().expect("tmp");
    let mut req = request(scene, spec.clone(), sr, seed, dir.path());
    req.pulses_per_pattern = pulses;
    let s = run(&req);
    let gi = s.slices[0].snr_db.unwrap_or(f64::NAN);
    let layout = spec.build().expect("layout");
    let (patterns, h): (PatternSet, HistogramSet) =
        r3dcgi::run::read_raw(dir.path(), layout.len(), 1024).expect("raw");
    let sc = Scene::load(scene).expect("scene");
    let bins = common::default_bins();
    let sigma = return_sigma_s(&sc);
    let w = detect_slices(&h, bins, sigma, 16)[0].clone();
    let flat = flat_field(&layout, &sc, w.depth_m);
    let a = bins.offset_s + w.first_bin as f64 * bins.bin_width_s;
    let b = bins.offset_s + w.end_bin as f64 * bins.bin_width_s;
    let fraction = gaussian_fraction(w.centroid_s, sigma, a, b).max(1e-12);
    let k = f64::from(pulses) * fraction;
    let mut used = vec![];
    let mut bucket = vec![];
    for i in 0..h.len() {
        let row = &h.row(i)[w.first_bin..w.end_bin];
        if row.iter().any(|&c| c >= sc.detector.saturation_counts_per_bin) {
            continue;
        }
        used.push(i);
        bucket.push(row.iter().map(|&c| f64::from(c)).sum::<f64>());
    }
    let truth = truth_cells(&layout, &sc, matching_distance(&sc, w.depth_m));
    Data { layout, patterns, used, bucket, flat, k, truth, gi }
}

#[test]
#[ignore]
fn explore() {
    let cases: Vec<(&str, LayoutSpec, f64, u32)> = vec![
        ("pentagram", LayoutSpec::retina(8, 40, 25.0), 0.5, 1),
        ("pentagram", LayoutSpec::cartesian(64, 64, 25.0), 0.5, 1),
        ("pentagram", LayoutSpec::retina(8, 40, 25.0), 0.5, 100),
        ("pentagram", LayoutSpec::cartesian(64, 64, 25.0), 0.5, 100),
        ("paper", LayoutSpec::retina(8, 40, 40.0), 0.5, 1),
        ("cameraman", LayoutSpec::retina(8, 40, 25.0), 0.5, 1),
    ];
    let factors: Vec<f64> = std::env::var("FACTORS")
        .ok()
        .map(|s| s.split(',').map(|x| x.parse().expect("f")).collect())
        .unwrap_or(vec![1.0]);
    let pick: Vec<usize> = std::env::var("CASES")
        .ok()
        .map(|s| s.split(',').map(|x| x.parse().expect("i")).collect())
        .unwrap_or((0..cases.len()).collect());
    let skip_cgls = std::env::var("NOCGLS").is_ok();
    for (ci, (scene, spec, sr, pulses)) in cases.into_iter().enumerate() {
        if !pick.contains(&ci) {
            continue;
        }
        let d = load(scene, spec.clone(), sr, 1, pulses);
        let prob = CellProblem::new(&d.patterns, &d.used, &d.bucket, &d.flat, d.k);
        let mb: f64 = d.bucket.iter().sum::<f64>() / d.bucket.len() as f64;
        println!(
            "== {scene} {spec:?} sr {sr} pulses {pulses}: M {} N {} mean bucket {mb:.1} gi {:.2}",
            prob.rows(),
            prob.cols(),
            d.gi
        );
        for scaling in [ColumnScaling::Reflectivity, ColumnScaling::Area, ColumnScaling::Unit] {
            if skip_cgls { break; }
            for tau in [Some(1.0), Some(1.05), None] {
                let t = Instant::now();
                let o = CglsOptions {
                    scaling,
                    discrepancy: tau,
                    max_iterations: if tau.is_none() { 30 } else { 200 },
                    ..Default::default()
                };
                let s = cgls(&prob, &o);
                let snr = image_metrics(&s.cells, &d.truth).snr_db.unwrap_or(f64::NAN);
                println!(
                    "  cgls {scaling:?} tau {tau:?}: snr {snr:.2} it {} stop {:?} res/noise {:.3} {:.1} ms",
                    s.diagnostics.iterations,
                    s.diagnostics.stop,
                    s.diagnostics.residual / s.diagnostics.noise_level,
                    t.elapsed().as_secs_f64() * 1e3
                );
            }
        }
        let sides = match spec {
            LayoutSpec::Retina { .. } => std::env::var("SIDES").ok().map(|s| s.split(',').map(|x| x.parse().expect("i")).collect()).unwrap_or(vec![64]),
            _ => vec![64],
        };
        for side in sides {
            let grid = CellGrid::new(&d.layout, side);
            for &f in &factors {
                for nonneg in [true] {
                    let t = Instant::now();
                    let o = TvOptions {
                        weight_factor: f,
                        nonnegative: nonneg,
                        max_iterations: std::env::var("TVIT").ok().and_then(|s| s.parse().ok()).unwrap_or(80),
                        inner_iterations: std::env::var("TVIN").ok().and_then(|s| s.parse().ok()).unwrap_or(6),
                        ..Default::default()
                    };
                    let s = tv(&prob, &grid, &o);
                    let snr = image_metrics(&s.cells, &d.truth).snr_db.unwrap_or(f64::NAN);
                    println!(
                        "  tv n {side} c {f} nonneg {nonneg}: snr {snr:.2} it {} stop {:?} res/noise {:.3} lambda {:.3e} {:.1} ms",
                        s.diagnostics.iterations,
                        s.diagnostics.stop,
                        s.diagnostics.residual / s.diagnostics.noise_level,
                        s.diagnostics.weight.unwrap_or(0.0),
                        t.elapsed().as_secs_f64() * 1e3
                    );
                }
            }
        }
    }
}
