//! The least-squares reconstructions (`cgls`, `tv`) against the correlation ones on the same
//! simulated data, on the hard cases, and CGLS against a direct least-squares solve.
//!
//! Nothing here depends on wall-clock speed; the timing harness at the end is `#[ignore]`d and
//! only prints (`cargo test --release --test solvers -- --ignored --nocapture`).

mod common;

use common::{assert_saturation_accounted, request, run};
use r3dcgi::imaging::layout::{Layout, LayoutSpec};
use r3dcgi::imaging::metrics::image_metrics;
use r3dcgi::imaging::patterns::PatternSet;
use r3dcgi::imaging::recon::{reconstruct, Method, ReconSettings, SliceResult};
use r3dcgi::imaging::response::NominalResponse;
use r3dcgi::imaging::solvers::{cgls, CellProblem, CglsOptions, ColumnScaling, StopReason};
use r3dcgi::run::{read_raw, reconstruct_folder, Summary};
use r3dcgi_sim::truth::{matching_distance, truth_cells};
use r3dcgi_sim::Scene;
use std::path::Path;

/// Reconstructs the run folder `dir` with `method`, through the library (so the solver
/// diagnostics are visible), returning each slice with its SNR against the truth on the cells.
fn reconstruct_run(
    dir: &Path,
    layout: &Layout,
    scene: &Scene,
    pulses: u32,
    method: Method,
) -> Vec<(SliceResult, Option<f64>)> {
    let (patterns, histograms) = read_raw(dir, layout.len(), 1024).expect("run folder");
    let nominal = NominalResponse::new(scene.instrument_or_default());
    let settings = ReconSettings {
        layout,
        response: &nominal,
        bins: common::default_bins(),
        pulses_per_pattern: pulses,
        saturation_counts: Some(nominal.instrument.detector.saturation_counts_per_bin),
        method,
        max_slices: r3dcgi::run::MAX_SLICES,
    };
    reconstruct(&settings, &patterns, &histograms)
        .into_iter()
        .map(|r| {
            let distance = matching_distance(scene, r.window.depth_m);
            let truth = truth_cells(layout.mirror_sets(), layout.projection(), scene, distance);
            let snr = (r.empty_reason.is_none() && distance.is_some())
                .then(|| image_metrics(&r.cells, &truth).snr_db)
                .flatten();
            (r, snr)
        })
        .collect()
}

/// SNR of the first slice for gi, dgi, cgls and tv on one simulated acquisition.
fn snr_table(scene: &str, spec: LayoutSpec, ratio: f64, seed: u64, pulses: u32) -> [f64; 4] {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut req = request(scene, spec.clone(), ratio, seed, dir.path());
    req.run.pulses_per_pattern = pulses;
    let summary = run(&req);
    assert_eq!(summary.slices.len(), 1, "{:?}", summary.slices);
    let layout = spec.build().expect("layout");
    let sc = Scene::load(scene).expect("scene");
    let mut out = [0.0; 4];
    for (i, method) in Method::ALL.into_iter().enumerate() {
        let slices = reconstruct_run(dir.path(), &layout, &sc, pulses, method);
        assert_eq!(slices.len(), 1);
        let (r, snr) = &slices[0];
        assert!(r.cells.iter().all(|v| v.is_finite()), "{method:?}");
        out[i] = snr.expect("the pentagram slice has a truth");
        if method == Method::Gi {
            // The library path is the one the run used.
            assert_eq!(Some(out[i]), summary.slices[0].snr_db);
        }
    }
    println!(
        "{scene} {} SR {ratio} seed {seed} pulses {pulses}: gi {:.2} dgi {:.2} cgls {:.2} tv {:.2} dB",
        layout.label(),
        out[0],
        out[1],
        out[2],
        out[3]
    );
    out
}

#[test]
fn least_squares_beats_correlation_by_10_db_on_the_pentagram() {
    for spec in [
        LayoutSpec::retina(8, 40, 25.0),
        LayoutSpec::cartesian(64, 64, 25.0),
    ] {
        // 100 pulses per pattern, as the paper comparisons in `trends.rs`: the correlation
        // methods are limited by their cross-talk there, not by photon noise.
        let [gi, dgi, cg, tv] = snr_table("pentagram", spec.clone(), 0.5, 1, 100);
        let best = cg.max(tv);
        assert!(best >= gi + 10.0, "{spec:?}: gi {gi:.2}, best {best:.2} dB");
        assert!(
            best >= dgi + 10.0,
            "{spec:?}: dgi {dgi:.2}, best {best:.2} dB"
        );
        // CGLS alone is never worse than the correlation it starts from.
        assert!(cg >= gi - 0.5, "{spec:?}: cgls {cg:.2} vs gi {gi:.2} dB");
    }
}

#[test]
fn at_one_pulse_per_pattern_tv_still_gains_most_of_10_db() {
    // Photon-noise limited: about 500 detected photons per pattern. Measured (seed 1): retina
    // +9.95 dB (seeds 2-6: 7.5 to 9.7), Cartesian +10.6 dB; asserted with a margin.
    for spec in [
        LayoutSpec::retina(8, 40, 25.0),
        LayoutSpec::cartesian(64, 64, 25.0),
    ] {
        let [gi, _, _, tv] = snr_table("pentagram", spec.clone(), 0.5, 1, 1);
        assert!(tv >= gi + 8.5, "{spec:?}: gi {gi:.2}, tv {tv:.2} dB");
    }
}

fn scene_file(dir: &Path, detector: &str, laser: &str) -> String {
    let path = dir.join("scene.json");
    let json = format!(
        r#"{{"targets": [{{"shape": "pentagram", "radius_mm": 7.3, "scale": 2, "distance_m": 6, "reflectivity": 0.7}}],
            "detector": {{{detector}}}, "laser": {{{laser}}}}}"#
    );
    std::fs::write(&path, json).expect("write scene");
    path.display().to_string()
}

/// Every value the run wrote is finite, and the solver stopped for a good reason.
fn assert_sane(dir: &Path, summary: &Summary) {
    for s in &summary.slices {
        for v in [s.snr_db, s.psnr_db, s.rmse].into_iter().flatten() {
            assert!(v.is_finite(), "slice {} has a non-finite metric", s.index);
        }
        let cells: ndarray::Array1<f64> =
            ndarray_npy::read_npy(dir.join(format!("cells_{}.npy", s.index))).expect("cells");
        assert!(cells.iter().all(|v| v.is_finite()));
        let img = common::read_f32(&dir.join(format!("slice_{}.npy", s.index)));
        assert!(img.iter().all(|v| v.is_finite()));
    }
    let text = std::fs::read_to_string(dir.join("summary.json")).expect("summary");
    assert!(!text.contains("NaN") && !text.contains("inf"));
}

/// Checks the library results of `dir` for `method`: finite, bounded, stopped for a reason.
fn assert_solver_sane(dir: &Path, spec: &LayoutSpec, scene: &str, pulses: u32, method: Method) {
    let layout = spec.build().expect("layout");
    let sc = Scene::load(scene).expect("scene");
    for (r, _) in reconstruct_run(dir, &layout, &sc, pulses, method) {
        assert!(r.cells.iter().all(|v| v.is_finite()), "{method:?}");
        if r.empty_reason.is_some() {
            assert!(r.cells.iter().all(|v| *v == 0.0));
            continue;
        }
        let d = r.solver.expect("an iterative method reports its solve");
        assert!(d.residual.is_finite() && d.noise_level.is_finite());
        assert_ne!(d.stop, StopReason::Breakdown, "{method:?}: {d:?}");
        // Reflectivities are O(1); a diverged solve would be far off that.
        let peak = r.cells.iter().fold(0.0f64, |a, v| a.max(v.abs()));
        assert!(peak < 1e3, "{method:?}: peak {peak}");
    }
}

#[test]
fn a_single_pattern_is_an_empty_slice_for_every_method() {
    for method in [Method::Cgls, Method::Tv] {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut req = request(
            "pentagram",
            LayoutSpec::retina(8, 40, 25.0),
            1e-6,
            1,
            dir.path(),
        );
        req.run.method = method;
        let summary = run(&req);
        assert_eq!(summary.patterns, 1);
        for s in &summary.slices {
            assert!(s.empty);
            assert!(s
                .empty_reason
                .as_deref()
                .is_some_and(|r| r.contains("at least 2")));
        }
        assert_sane(dir.path(), &summary);
    }
}

#[test]
fn a_scene_with_no_return_has_no_slice_for_every_method() {
    for method in [Method::Cgls, Method::Tv] {
        let dir = tempfile::tempdir().expect("tempdir");
        let scene = scene_file(dir.path(), "", "");
        let text = std::fs::read_to_string(&scene)
            .expect("scene")
            .replace("\"reflectivity\": 0.7", "\"reflectivity\": 0");
        std::fs::write(&scene, text).expect("write");
        let out = dir.path().join("run");
        let mut req = request(&scene, LayoutSpec::retina(8, 40, 25.0), 0.5, 1, &out);
        req.run.method = method;
        let summary = run(&req);
        assert!(summary.slices.is_empty(), "{:?}", summary.slices);
        assert!(out.join("depth.png").is_file());
    }
}

#[test]
fn a_saturated_detector_drops_the_same_patterns_for_every_method() {
    for method in [Method::Cgls, Method::Tv] {
        let dir = tempfile::tempdir().expect("tempdir");
        let scene = scene_file(dir.path(), r#""saturation_counts_per_bin": 3"#, "");
        let out = dir.path().join("run");
        let spec = LayoutSpec::retina(8, 40, 25.0);
        let mut req = request(&scene, spec.clone(), 0.5, 1, &out);
        req.run.pulses_per_pattern = 100;
        req.run.method = method;
        let summary = run(&req);
        assert_saturation_accounted(&summary);
        assert_sane(&out, &summary);
        assert_solver_sane(&out, &spec, &scene, 100, method);
    }
}

#[test]
fn a_few_photons_per_pattern_give_finite_sensible_images() {
    // From a handful of photons per pattern (the hard case) down to well under one.
    for (energy, pulses) in [("2e-12", 1), ("2e-13", 3)] {
        let dir = tempfile::tempdir().expect("tempdir");
        let scene = scene_file(
            dir.path(),
            r#""dark_count_rate_hz": 0, "ambient_rate_hz": 0"#,
            &format!(r#""pulse_energy_j": {energy}"#),
        );
        let out = dir.path().join("run");
        let spec = LayoutSpec::retina(8, 40, 25.0);
        let mut req = request(&scene, spec.clone(), 1.0, 2, &out);
        req.run.pulses_per_pattern = pulses;
        run(&req);
        let counts: ndarray::Array2<u32> =
            ndarray_npy::read_npy(out.join("histograms.npy")).expect("histograms");
        let per_pattern = counts.iter().map(|&c| f64::from(c)).sum::<f64>() / counts.nrows() as f64;
        assert!(per_pattern < 50.0, "{per_pattern} counts per pattern");
        for method in [Method::Cgls, Method::Tv] {
            assert_solver_sane(&out, &spec, &scene, pulses, method);
            let re =
                reconstruct_folder(&out, Some(method), Some(&dir.path().join(method.as_str())))
                    .expect("reconstructs");
            assert_sane(&dir.path().join(method.as_str()), &re);
            let layout = spec.build().expect("layout");
            let sc = Scene::load(&scene).expect("scene");
            let gi = reconstruct_run(&out, &layout, &sc, pulses, Method::Gi);
            let ls = reconstruct_run(&out, &layout, &sc, pulses, method);
            for ((_, g), (_, l)) in gi.iter().zip(&ls) {
                if let (Some(g), Some(l)) = (g, l) {
                    println!(
                        "{energy} J x {pulses}: gi {g:.2} dB, {} {l:.2} dB",
                        method.as_str()
                    );
                    // Starved of photons, a least-squares image is still no worse than GI's.
                    assert!(
                        *l >= g - 1.0,
                        "{method:?} at {energy} J: {l:.2} vs gi {g:.2} dB"
                    );
                }
            }
        }
    }
}

#[test]
fn fewer_patterns_than_cells_do_not_diverge() {
    for spec in [
        LayoutSpec::retina(8, 40, 25.0),
        LayoutSpec::cartesian(64, 64, 25.0),
    ] {
        let dir = tempfile::tempdir().expect("tempdir");
        let summary = run(&request("pentagram", spec.clone(), 0.1, 1, dir.path()));
        assert_eq!(summary.slices.len(), 1);
        let layout = spec.build().expect("layout");
        let sc = Scene::load("pentagram").expect("scene");
        let gi = reconstruct_run(dir.path(), &layout, &sc, 1, Method::Gi)[0].1;
        for method in [Method::Cgls, Method::Tv] {
            assert_solver_sane(dir.path(), &spec, "pentagram", 1, method);
            let (r, snr) = &reconstruct_run(dir.path(), &layout, &sc, 1, method)[0];
            let d = r.solver.as_ref().expect("diagnostics");
            // Far fewer equations than unknowns: the noise-level stop must hold the fit back
            // from interpolating the noise.
            assert!(d.residual >= 0.5 * d.noise_level, "{method:?}: {d:?}");
            let (snr, gi) = (snr.expect("truth"), gi.expect("truth"));
            println!(
                "{} SR 0.1: gi {gi:.2} dB, {} {snr:.2} dB, {d:?}",
                layout.label(),
                method.as_str()
            );
            assert!(
                snr >= gi - 0.5,
                "{method:?} {spec:?}: {snr:.2} vs gi {gi:.2} dB"
            );
        }
    }
}

#[test]
fn methods_parse_and_print_by_their_names() {
    for m in Method::ALL {
        assert_eq!(m.as_str().parse::<Method>(), Ok(m));
        assert_eq!(
            serde_json::to_value(m).expect("serialises"),
            serde_json::json!(m.as_str())
        );
    }
    assert_eq!("cgls".parse::<Method>(), Ok(Method::Cgls));
    assert_eq!("tv".parse::<Method>(), Ok(Method::Tv));
    let err = "magic".parse::<Method>().expect_err("unknown");
    assert!(err.contains("cgls") && err.contains("tv"), "{err}");
}

/// Least squares by Householder QR of the dense `rows x cols` matrix `a` (row-major).
fn qr_least_squares(mut a: Vec<f64>, mut b: Vec<f64>, rows: usize, cols: usize) -> Vec<f64> {
    for j in 0..cols {
        let norm = (j..rows)
            .map(|i| a[i * cols + j].powi(2))
            .sum::<f64>()
            .sqrt();
        let alpha = if a[j * cols + j] > 0.0 { -norm } else { norm };
        let mut v: Vec<f64> = (j..rows).map(|i| a[i * cols + j]).collect();
        v[0] -= alpha;
        let vv: f64 = v.iter().map(|x| x * x).sum();
        if vv == 0.0 {
            continue;
        }
        for k in j..cols {
            let s: f64 = (j..rows).map(|i| v[i - j] * a[i * cols + k]).sum::<f64>() * 2.0 / vv;
            for i in j..rows {
                a[i * cols + k] -= s * v[i - j];
            }
        }
        let s: f64 = (j..rows).map(|i| v[i - j] * b[i]).sum::<f64>() * 2.0 / vv;
        for i in j..rows {
            b[i] -= s * v[i - j];
        }
    }
    let mut x = vec![0.0; cols];
    for j in (0..cols).rev() {
        let s: f64 = (j + 1..cols).map(|k| a[j * cols + k] * x[k]).sum();
        x[j] = (b[j] - s) / a[j * cols + j];
    }
    x
}

/// A small over-determined problem: `rows` Bernoulli patterns over `cells` cells, flat field,
/// gain `k`, reflectivities and offset; buckets exact or with a fixed perturbation.
struct Small {
    patterns: PatternSet,
    flat: Vec<f64>,
    k: f64,
    bucket: Vec<f64>,
}

fn small_problem(rows: usize, cells: usize, noisy: bool) -> Small {
    let patterns = PatternSet::bernoulli(17, rows, cells);
    let flat: Vec<f64> = (0..cells)
        .map(|c| 0.5 + 1.5 * ((c as f64 * 0.73).sin() * 0.5 + 0.5))
        .collect();
    let k = 2.5;
    let rho: Vec<f64> = (0..cells).map(|c| ((c * 37 % 11) as f64) / 10.0).collect();
    let beta = 37.0;
    let bucket = (0..rows)
        .map(|m| {
            let s: f64 = (0..cells)
                .filter(|&c| patterns.bit(m, c))
                .map(|c| k * flat[c] * rho[c])
                .sum();
            let noise = if noisy {
                3.0 * ((m as f64 * 1.618).sin())
            } else {
                0.0
            };
            s + beta + noise
        })
        .collect();
    Small {
        patterns,
        flat,
        k,
        bucket,
    }
}

/// The direct solve of `min ||[A G, 1] [rho; beta] - b||^2 + lambda^2 ||rho||^2`.
fn direct(s: &Small, rows: usize, cells: usize, lambda: f64) -> Vec<f64> {
    let cols = cells + 1;
    let extra = if lambda > 0.0 { cells } else { 0 };
    let mut a = vec![0.0; (rows + extra) * cols];
    let mut b = s.bucket.clone();
    for m in 0..rows {
        for c in 0..cells {
            if s.patterns.bit(m, c) {
                a[m * cols + c] = s.k * s.flat[c];
            }
        }
        a[m * cols + cells] = 1.0;
    }
    for c in 0..extra {
        a[(rows + c) * cols + c] = lambda;
        b.push(0.0);
    }
    qr_least_squares(a, b, rows + extra, cols)
}

fn rel_err(a: &[f64], b: &[f64]) -> f64 {
    let d: f64 = a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum();
    let n: f64 = b.iter().map(|y| y * y).sum();
    (d / n).sqrt()
}

#[test]
fn cgls_matches_a_direct_least_squares_solve() {
    let (rows, cells) = (300, 40);
    let used: Vec<usize> = (0..rows).collect();
    let options = CglsOptions {
        max_iterations: 500,
        damping: 0.0,
        discrepancy: None,
        tolerance: 0.0,
        scaling: ColumnScaling::Reflectivity,
    };
    for noisy in [false, true] {
        let s = small_problem(rows, cells, noisy);
        let problem = CellProblem::new(&s.patterns, &used, &s.bucket, &s.flat, s.k);
        let want = direct(&s, rows, cells, 0.0);
        for scaling in [
            ColumnScaling::Reflectivity,
            ColumnScaling::Area,
            ColumnScaling::Unit,
        ] {
            let got = cgls(
                &problem,
                &CglsOptions {
                    scaling,
                    ..options.clone()
                },
            );
            let err = rel_err(&got.cells, &want[..cells]);
            assert!(
                err < 1e-9,
                "noisy {noisy} {scaling:?}: relative error {err:e}"
            );
            assert!(
                (got.offset - want[cells]).abs() < 1e-9 * want[cells].abs(),
                "offset {} vs {}",
                got.offset,
                want[cells]
            );
            assert!(got.diagnostics.iterations <= 500);
        }
    }
    // Damping is Tikhonov on the reflectivities (the offset is never damped), with the
    // weight relative to the RMS column norm of the centred, scaled operator.
    let s = small_problem(rows, cells, true);
    let problem = CellProblem::new(&s.patterns, &used, &s.bucket, &s.flat, s.k);
    let damping = 0.3;
    let col_rms = {
        let total: f64 = (0..cells)
            .map(|c| {
                let lit = (0..rows).filter(|&m| s.patterns.bit(m, c)).count() as f64;
                let a = lit / rows as f64;
                (s.k * s.flat[c]).powi(2) * rows as f64 * a * (1.0 - a)
            })
            .sum();
        (total / cells as f64).sqrt()
    };
    let want = direct(&s, rows, cells, damping * col_rms);
    let got = cgls(&problem, &CglsOptions { damping, ..options });
    let err = rel_err(&got.cells, &want[..cells]);
    assert!(err < 1e-9, "damped: relative error {err:e}");
}

#[test]
fn degenerate_problems_give_zeros_not_nan() {
    // No pattern, one pattern, zero flat field, all-dark buckets, a non-finite gain.
    let set = PatternSet::bernoulli(1, 10, 70);
    let flat = vec![1.0; 70];
    /// Used patterns, buckets, flat field, k.
    type Case = (Vec<usize>, Vec<f64>, Vec<f64>, f64);
    let cases: Vec<Case> = vec![
        (vec![], vec![], flat.clone(), 1.0),
        (vec![0], vec![5.0], flat.clone(), 1.0),
        ((0..10).collect(), vec![3.0; 10], flat.clone(), 1.0),
        (
            (0..10).collect(),
            (0..10).map(f64::from).collect(),
            vec![0.0; 70],
            1.0,
        ),
        (
            (0..10).collect(),
            (0..10).map(f64::from).collect(),
            flat.clone(),
            f64::NAN,
        ),
        ((0..10).collect(), vec![0.0; 10], flat.clone(), 1.0),
        // Indices past the end and mismatched lengths are cut, not indexed.
        (vec![0, 1, 99], vec![1.0, 2.0], flat[..3].to_vec(), 1.0),
    ];
    let layout = LayoutSpec::cartesian(7, 10, 25.0).build().expect("layout");
    let grid = r3dcgi::imaging::solvers::CellGrid::new(&layout, 10);
    for (used, bucket, flat, k) in cases {
        let problem = CellProblem::new(&set, &used, &bucket, &flat, k);
        let a = cgls(&problem, &CglsOptions::default());
        let b = r3dcgi::imaging::solvers::tv(&problem, &grid, &Default::default());
        for s in [a, b] {
            assert_eq!(s.cells.len(), 70);
            assert!(s.cells.iter().all(|v| v.is_finite()), "{used:?} {bucket:?}");
            assert!(s.offset.is_finite());
            assert!(s.diagnostics.residual.is_finite());
        }
    }
}

#[test]
#[ignore = "timing harness: run in release with --ignored --nocapture"]
fn timing_cartesian_64_at_half_sampling() {
    use r3dcgi::imaging::solvers::{tv, CellGrid, TvOptions};
    use std::time::Instant;
    let dir = tempfile::tempdir().expect("tempdir");
    let spec = LayoutSpec::cartesian(64, 64, 25.0);
    let summary = run(&request("pentagram", spec.clone(), 0.5, 1, dir.path()));
    assert_eq!(summary.patterns, 2048);
    let layout = spec.build().expect("layout");
    let sc = Scene::load("pentagram").expect("scene");
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (patterns, h) = read_raw(dir.path(), layout.len(), 1024).expect("raw");
    let nominal = NominalResponse::new(sc.instrument_or_default());
    for method in Method::ALL {
        let settings = ReconSettings {
            layout: &layout,
            response: &nominal,
            bins: common::default_bins(),
            pulses_per_pattern: 1,
            saturation_counts: Some(nominal.instrument.detector.saturation_counts_per_bin),
            method,
            max_slices: r3dcgi::run::MAX_SLICES,
        };
        let times: Vec<f64> = (0..7)
            .map(|_| {
                let t = Instant::now();
                let r = reconstruct(&settings, &patterns, &h);
                assert_eq!(r.len(), 1);
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        println!(
            "reconstruct() with {} (slice detection, flat field, buckets, estimate): median {:.1} ms",
            method.as_str(),
            median(times)
        );
    }
    // The solvers alone on the slice's buckets.
    let w = r3dcgi::imaging::recon::detect_slices(
        &h,
        common::default_bins(),
        &r3dcgi::imaging::recon::SliceSearch::new(nominal.instrument.return_sigma_s()),
        16,
    )[0]
    .clone();
    let flat = r3dcgi::imaging::recon::flat_field(&layout, &nominal.instrument, w.depth_m);
    let used: Vec<usize> = (0..h.len()).collect();
    let bucket: Vec<f64> = (0..h.len())
        .map(|i| {
            h.row(i)[w.first_bin..w.end_bin]
                .iter()
                .map(|&c| f64::from(c))
                .sum()
        })
        .collect();
    let t = Instant::now();
    let problem = CellProblem::new(&patterns, &used, &bucket, &flat, 0.9);
    println!("pack patterns: {:.2} ms", t.elapsed().as_secs_f64() * 1e3);
    let t = Instant::now();
    let grid = CellGrid::new(&layout, 64);
    println!("grid map: {:.2} ms", t.elapsed().as_secs_f64() * 1e3);
    let mut x = vec![0.0; layout.len()];
    let mut y = vec![0.0; problem.rows()];
    let t = Instant::now();
    for _ in 0..20 {
        problem.matrix().apply(&x, &mut y);
        problem.matrix().apply_transpose(&y, &mut x);
    }
    println!(
        "A x + A^T y: {:.3} ms",
        t.elapsed().as_secs_f64() * 1e3 / 20.0
    );
    let times: Vec<f64> = (0..7)
        .map(|_| {
            let t = Instant::now();
            let s = cgls(&problem, &CglsOptions::default());
            assert!(s.diagnostics.iterations > 0);
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    println!("cgls solve (default stop): median {:.1} ms", median(times));
    let fixed = CglsOptions {
        discrepancy: None,
        max_iterations: 30,
        ..Default::default()
    };
    let times: Vec<f64> = (0..7)
        .map(|_| {
            let t = Instant::now();
            let s = cgls(&problem, &fixed);
            assert_eq!(s.diagnostics.iterations, 30);
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    println!(
        "cgls solve (30 steps, no early stop): median {:.1} ms",
        median(times)
    );
    let t = Instant::now();
    let setup = tv(
        &problem,
        &grid,
        &TvOptions {
            max_iterations: 0,
            ..Default::default()
        },
    );
    assert_eq!(setup.diagnostics.iterations, 0);
    println!(
        "tv setup (weight rule + step size): {:.1} ms",
        t.elapsed().as_secs_f64() * 1e3
    );
    let times: Vec<f64> = (0..7)
        .map(|_| {
            let t = Instant::now();
            let s = tv(&problem, &grid, &TvOptions::default());
            assert!(s.diagnostics.iterations > 0);
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    println!("tv solve: median {:.1} ms", median(times));
}
