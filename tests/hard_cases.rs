//! Hard cases: each gives a correct result or a clear error, never NaN or a panic.

mod common;

use common::{assert_saturation_accounted, request, run};
use r3dcgi::imaging::layout::LayoutSpec;
use r3dcgi::run::{simulate, Summary};
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

fn assert_all_finite(dir: &Path, summary: &Summary) {
    for s in &summary.slices {
        for v in [s.snr_db, s.psnr_db, s.rmse].into_iter().flatten() {
            assert!(v.is_finite(), "slice {} has a non-finite metric", s.index);
        }
        let cells: ndarray::Array1<f64> =
            ndarray_npy::read_npy(dir.join(format!("cells_{}.npy", s.index))).expect("cells");
        assert!(
            cells.iter().all(|v| v.is_finite()),
            "slice {} has non-finite cells",
            s.index
        );
        let img = common::read_f32(&dir.join(format!("slice_{}.npy", s.index)));
        assert!(img.iter().all(|v| v.is_finite()));
    }
    let text = std::fs::read_to_string(dir.join("summary.json")).expect("summary");
    assert!(!text.contains("NaN") && !text.contains("inf"));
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

#[test]
fn a_single_pattern_gives_a_flagged_empty_slice() {
    let dir = tempfile::tempdir().expect("tempdir");
    let summary = run(&request(
        "pentagram",
        LayoutSpec::retina(8, 40, 25.0),
        1e-6,
        1,
        dir.path(),
    ));
    assert_eq!(summary.patterns, 1);
    assert_eq!(summary.patterns_completed, 1);
    for s in &summary.slices {
        assert!(s.empty, "one pattern cannot make an image");
        assert!(s
            .empty_reason
            .as_deref()
            .is_some_and(|r| r.contains("at least 2")));
        assert!(s.snr_db.is_none());
    }
    assert_all_finite(dir.path(), &summary);
}

#[test]
fn a_saturated_detector_drops_the_saturated_patterns() {
    let dir = tempfile::tempdir().expect("tempdir");
    let scene = scene_file(dir.path(), r#""saturation_counts_per_bin": 3"#, "");
    let out = dir.path().join("run");
    let mut req = request(&scene, LayoutSpec::retina(8, 40, 25.0), 0.5, 1, &out);
    req.run.pulses_per_pattern = 100;
    let summary = run(&req);
    assert_saturation_accounted(&summary);
    assert_all_finite(&out, &summary);
}

#[test]
fn a_few_photons_per_pattern_still_give_finite_results() {
    let dir = tempfile::tempdir().expect("tempdir");
    // About a thousandth of the paper's pulse energy: a handful of detected photons per pattern.
    let scene = scene_file(
        dir.path(),
        r#""dark_count_rate_hz": 0, "ambient_rate_hz": 0"#,
        r#""pulse_energy_j": 2e-12"#,
    );
    let out = dir.path().join("run");
    let summary = run(&request(
        &scene,
        LayoutSpec::retina(8, 40, 25.0),
        1.0,
        2,
        &out,
    ));
    let counts: ndarray::Array2<u32> =
        ndarray_npy::read_npy(out.join("histograms.npy")).expect("histograms");
    let per_pattern = counts.iter().map(|&c| f64::from(c)).sum::<f64>() / counts.nrows() as f64;
    assert!(
        per_pattern > 0.5 && per_pattern < 50.0,
        "{per_pattern} counts per pattern"
    );
    assert_all_finite(&out, &summary);
    if let Some(s) = summary.slices.first() {
        assert!((s.depth_m - 6.0).abs() < 0.05);
    }
}

#[test]
fn a_scene_with_no_return_has_no_slice() {
    let dir = tempfile::tempdir().expect("tempdir");
    let scene = scene_file(dir.path(), "", "");
    let text = std::fs::read_to_string(&scene)
        .expect("scene")
        .replace("\"reflectivity\": 0.7", "\"reflectivity\": 0");
    std::fs::write(&scene, text).expect("write");
    let out = dir.path().join("run");
    let summary = run(&request(
        &scene,
        LayoutSpec::retina(8, 40, 25.0),
        0.5,
        1,
        &out,
    ));
    assert!(summary.slices.is_empty(), "{:?}", summary.slices);
    assert!(out.join("depth.png").is_file());
}

#[test]
fn bad_scenes_and_windows_are_clear_errors() {
    let dir = tempfile::tempdir().expect("tempdir");
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    let path = dir.path().join("bad.json");
    std::fs::write(&path, r#"{"targets": [{"shape": "circle", "radius_mm": 5, "distance_m": 6, "reflectivty": 0.5}]}"#).expect("write");
    let req = request(
        &path.display().to_string(),
        LayoutSpec::retina(8, 40, 25.0),
        0.5,
        1,
        &dir.path().join("a"),
    );
    let err = rt
        .block_on(simulate(&req, Arc::new(AtomicBool::new(false)), |_, _| {}))
        .expect_err("unknown field");
    assert!(err.to_string().contains("targets[0].reflectivty"), "{err}");
    // A target beyond the histogram window (1024 x 100 ps reaches 15.3 m) is refused up front.
    std::fs::write(
        &path,
        r#"{"targets": [{"shape": "circle", "radius_mm": 5, "distance_m": 20}]}"#,
    )
    .expect("write");
    let err = rt
        .block_on(simulate(&req, Arc::new(AtomicBool::new(false)), |_, _| {}))
        .expect_err("outside window");
    assert_eq!(err.kind(), "outside-window");
    assert!(err.to_string().contains("20 m"), "{err}");
    let mut bad_ratio = request(
        "paper",
        LayoutSpec::retina(8, 40, 40.0),
        -1.0,
        1,
        &dir.path().join("b"),
    );
    let err = rt
        .block_on(simulate(
            &bad_ratio,
            Arc::new(AtomicBool::new(false)),
            |_, _| {},
        ))
        .expect_err("ratio");
    assert!(err.to_string().contains("sampling_ratio"));
    bad_ratio.run.sampling_ratio = f64::NAN;
    assert!(rt
        .block_on(simulate(
            &bad_ratio,
            Arc::new(AtomicBool::new(false)),
            |_, _| {}
        ))
        .is_err());
}

#[test]
fn a_stop_request_interrupts_and_keeps_what_was_measured() {
    let dir = tempfile::tempdir().expect("tempdir");
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let req = request(
        "pentagram",
        LayoutSpec::retina(8, 40, 25.0),
        1.0,
        1,
        dir.path(),
    );
    let summary = rt
        .block_on(simulate(&req, stop, move |done, _| {
            if done == 100 {
                flag.store(true, std::sync::atomic::Ordering::Relaxed);
            }
        }))
        .expect("runs");
    assert_eq!(summary.status, r3dcgi::acquire::RunStatus::Interrupted);
    assert_eq!(summary.patterns_completed, 100);
    let h: ndarray::Array2<u32> =
        ndarray_npy::read_npy(dir.path().join("histograms.npy")).expect("histograms");
    assert_eq!(h.nrows(), 100);
    let safety = summary.safety.expect("make-safe");
    assert!(safety.laser_disarmed);
    // The interrupted folder still reconstructs.
    let re = r3dcgi::run::reconstruct_folder(dir.path(), None, None).expect("reconstruct");
    assert_eq!(re.status, r3dcgi::acquire::RunStatus::Interrupted);
}
