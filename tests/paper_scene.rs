//! End-to-end behaviour of `simulate` and `reconstruct` on the paper's scenes.

mod common;

use common::{correlation, read_f32, request, run};
use r3dcgi::acquire::RunStatus;
use r3dcgi::imaging::layout::LayoutSpec;
use r3dcgi::imaging::recon::Method;
use r3dcgi::run::reconstruct_folder;

#[test]
fn paper_scene_gives_four_slices_each_holding_its_own_target() {
    let dir = tempfile::tempdir().expect("tempdir");
    let summary = run(&request(
        "paper",
        LayoutSpec::retina(8, 40, 40.0),
        0.5,
        1,
        dir.path(),
    ));
    assert_eq!(summary.status, RunStatus::Succeeded);
    assert_eq!(summary.patterns_completed, summary.patterns);
    assert_eq!(summary.slices.len(), 4, "{:?}", summary.slices);
    for (slice, expected) in summary.slices.iter().zip([6.0, 7.0, 8.0, 9.0]) {
        assert!(
            (slice.depth_m - expected).abs() < 0.02,
            "slice at {} m, expected {expected}",
            slice.depth_m
        );
        assert!(!slice.empty);
        assert!(slice.snr_db.is_some_and(f64::is_finite));
    }
    // Each slice's image must look like its own target far more than like the other three.
    let truths: Vec<Vec<f64>> = (0..4)
        .map(|k| {
            read_f32(&dir.path().join(format!("truth_{k}.npy")))
                .iter()
                .map(|&v| f64::from(v))
                .collect()
        })
        .collect();
    for k in 0..4 {
        let img: Vec<f64> = read_f32(&dir.path().join(format!("slice_{k}.npy")))
            .iter()
            .map(|&v| f64::from(v))
            .collect();
        let own = correlation(&img, &truths[k]);
        for (j, t) in truths.iter().enumerate().filter(|(j, _)| *j != k) {
            let other = correlation(&img, t);
            assert!(
                own > other + 0.15,
                "slice {k}: own {own:.3} vs target {j} {other:.3}"
            );
        }
    }
    for f in [
        "spec.json",
        "summary.json",
        "patterns.npy",
        "histograms.npy",
        "depth.png",
        "depth.npy",
        "slice_0.png",
        "slice_0_logpolar.npy",
        "cells_3.npy",
    ] {
        assert!(dir.path().join(f).is_file(), "{f} missing");
    }
    let safety = summary.safety.expect("make-safe ran");
    assert!(safety.laser_disarmed && safety.dmd_parked);
}

#[test]
fn reconstruct_recomputes_the_results_from_the_folder_alone() {
    let dir = tempfile::tempdir().expect("tempdir");
    let summary = run(&request(
        "pentagram",
        LayoutSpec::retina(8, 40, 25.0),
        0.5,
        3,
        dir.path(),
    ));
    let first = std::fs::read(dir.path().join("cells_0.npy")).expect("cells");
    let again = tempfile::tempdir().expect("tempdir");
    let re = reconstruct_folder(dir.path(), None, Some(again.path())).expect("reconstruct");
    assert_eq!(re.slices.len(), summary.slices.len());
    assert_eq!(re.slices[0].snr_db, summary.slices[0].snr_db);
    assert_eq!(
        std::fs::read(again.path().join("cells_0.npy")).expect("cells"),
        first
    );
    // The other method on the same data is a different, equally finite, estimate.
    let dgi = reconstruct_folder(dir.path(), Some(Method::Dgi), Some(again.path()))
        .expect("reconstruct dgi");
    assert_eq!(dgi.method, Method::Dgi);
    assert!(dgi.slices[0].snr_db.is_some_and(f64::is_finite));
}

#[test]
fn the_same_seed_repeats_the_run_bit_for_bit() {
    let a = tempfile::tempdir().expect("tempdir");
    let b = tempfile::tempdir().expect("tempdir");
    run(&request(
        "pentagram",
        LayoutSpec::cartesian(16, 16, 25.0),
        1.0,
        9,
        a.path(),
    ));
    run(&request(
        "pentagram",
        LayoutSpec::cartesian(16, 16, 25.0),
        1.0,
        9,
        b.path(),
    ));
    for f in ["patterns.npy", "histograms.npy", "cells_0.npy"] {
        assert_eq!(
            std::fs::read(a.path().join(f)).expect("a"),
            std::fs::read(b.path().join(f)).expect("b"),
            "{f} differs between identical runs"
        );
    }
}

#[test]
fn a_hand_written_minimal_spec_reconstructs_data_recorded_elsewhere() {
    let dir = tempfile::tempdir().expect("tempdir");
    run(&request(
        "pentagram",
        LayoutSpec::retina(8, 40, 25.0),
        0.5,
        5,
        dir.path(),
    ));
    let elsewhere = tempfile::tempdir().expect("tempdir");
    for f in ["patterns.npy", "histograms.npy"] {
        std::fs::copy(dir.path().join(f), elsewhere.path().join(f)).expect("copy");
    }
    let spec = r#"{"layout": {"kind": "retina", "rings": 8, "sectors": 40, "max_radius_mm": 25},
                   "bins": {"bin_width_s": 1e-10, "bins": 1024, "offset_s": 0}}"#;
    std::fs::write(elsewhere.path().join("spec.json"), spec).expect("spec");
    let s = reconstruct_folder(elsewhere.path(), None, None).expect("reconstructs");
    assert_eq!(s.backend, "external");
    assert_eq!(s.slices.len(), 1);
    assert!((s.slices[0].depth_m - 6.0).abs() < 0.02);
    // No scene, no truth: the metrics are null rather than made up.
    assert!(s.slices[0].snr_db.is_none() && s.slices[0].rrr.is_none());
    assert!(elsewhere.path().join("slice_0.png").is_file());
    // A spec with an unknown field is refused, naming it.
    std::fs::write(
        elsewhere.path().join("spec.json"),
        spec.replace("\"layout\"", "\"layuot\""),
    )
    .expect("spec");
    let err = reconstruct_folder(elsewhere.path(), None, None).expect_err("typo");
    assert!(err.to_string().contains("layuot"), "{err}");
}
