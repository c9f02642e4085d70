//! True and nominal instruments on the simulator: data generated through one instrument and
//! reconstructed with another shows the mismatch (the inverse crime is not committed), and each
//! instrument field shifts what it should.

mod common;

use common::{request, run};
use r3dcgi::imaging::layout::LayoutSpec;
use r3dcgi::imaging::recon::Method;
use r3dcgi::run::{
    reconstruct_folder, reconstruct_folder_with, CglsStop, SimulateRequest, Summary,
};
use r3dcgi_instrument::{Instrument, SPEED_OF_LIGHT_M_S};
use std::path::Path;

/// A uniform wall (reflectivity 0.5) that fills the whole field, at 6 m.
const WALL: &str = r#"{"targets": [{"shape": "rectangle", "width_mm": 80, "height_mm": 80,
    "distance_m": 6, "reflectivity": 0.5}]}"#;

fn wall_scene(dir: &Path) -> String {
    let path = dir.join("wall.json");
    std::fs::write(&path, WALL).expect("write scene");
    path.display().to_string()
}

/// A run of the wall described by `scene` (a scene file) on a 16 x 16 grid with twice as many
/// patterns as cells, with `true_instrument` as the rig, reconstructed (into `dir/run`) by least
/// squares solved to convergence: with this many photons that estimate has no bias of its own,
/// so what is left is the instrument's.
fn run_scene(
    dir: &Path,
    scene: &str,
    true_instrument: Option<Instrument>,
) -> (SimulateRequest, Summary) {
    let out = dir.join("run");
    let mut req = request(scene, LayoutSpec::cartesian(16, 16, 25.0), 2.0, 3, &out);
    req.run.pulses_per_pattern = 20;
    req.run.method = Method::Cgls;
    req.run.true_instrument = true_instrument;
    run(&req);
    let summary = reconstruct_folder_with(&out, None, CglsStop::Converged, None).expect("exact");
    (req, summary)
}

/// [`run_scene`] of the wall with the default (nominal) instrument.
fn wall_run(dir: &Path, true_instrument: Option<Instrument>) -> (SimulateRequest, Summary) {
    let scene = wall_scene(dir);
    run_scene(dir, &scene, true_instrument)
}

/// A wall scene file whose instrument sections are `sections`.
fn wall_with(dir: &Path, sections: serde_json::Value) -> String {
    let path = dir.join("wall.json");
    let mut doc: serde_json::Value = serde_json::from_str(WALL).expect("json");
    if let (Some(d), Some(extra)) = (doc.as_object_mut(), sections.as_object()) {
        d.extend(extra.clone());
    }
    std::fs::write(&path, doc.to_string()).expect("write scene");
    path.display().to_string()
}

fn read_f64(path: &Path) -> Vec<f64> {
    let a: ndarray::Array1<f64> = ndarray_npy::read_npy(path).expect("readable npy");
    a.to_vec()
}

/// Mean estimate over the cells the wall covers, divided by the truth there.
fn relative_reflectivity(dir: &Path) -> f64 {
    let cells = read_f64(&dir.join("cells_0.npy"));
    let truth = read_f64(&dir.join("truth_cells_0.npy"));
    let (mut got, mut want) = (0.0, 0.0);
    for (c, t) in cells.iter().zip(&truth) {
        if *t > 0.0 {
            got += c;
            want += t;
        }
    }
    got / want
}

/// Mean estimate over the right half of the grid over the left half's.
fn right_over_left(dir: &Path) -> f64 {
    let cells = read_f64(&dir.join("cells_0.npy"));
    let (mut right, mut left) = (0.0, 0.0);
    for (i, c) in cells.iter().enumerate() {
        if i % 16 >= 8 {
            right += c;
        } else {
            left += c;
        }
    }
    right / left
}

fn spec(dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("run/spec.json")).expect("spec.json");
    serde_json::from_str(&text).expect("json")
}

#[test]
fn a_weaker_true_detector_reads_proportionally_low_with_the_nominal_flat_field() {
    let matched = tempfile::tempdir().expect("tempdir");
    let weak = tempfile::tempdir().expect("tempdir");
    let (_, a) = wall_run(matched.path(), None);
    let mut detector_30_low = Instrument::default();
    detector_30_low.detector.efficiency *= 0.7;
    let (_, b) = wall_run(weak.path(), Some(detector_30_low));
    assert_eq!(a.slices.len(), 1);
    assert_eq!(b.slices.len(), 1);
    let ra = relative_reflectivity(&matched.path().join("run"));
    let rb = relative_reflectivity(&weak.path().join("run"));
    // Matched, the scale is right; mismatched it is off by what the nominal model got wrong.
    assert!((ra - 1.0).abs() < 0.05, "matched: {ra}");
    assert!((rb / ra - 0.7).abs() < 0.03, "30 % weaker: {rb} vs {ra}");
    // spec.json holds both instruments; the reconstruction used the nominal one's flat field.
    let s = spec(weak.path());
    assert_eq!(s["instrument"]["detector"]["efficiency"], 0.2);
    let true_eff = s["true_instrument"]["detector"]["efficiency"]
        .as_f64()
        .expect("a number");
    assert!((true_eff - 0.14).abs() < 1e-12);
    let flat_a = read_f64(&matched.path().join("run/flat_0.npy"));
    let flat_b = read_f64(&weak.path().join("run/flat_0.npy"));
    for (x, y) in flat_a.iter().zip(&flat_b) {
        // Equal up to the slices' depths, which differ by the noise of their centroids.
        assert!((x - y).abs() <= 1e-3 * x, "{x} vs {y}");
    }
    // `reconstruct DIR` takes the recorded nominal instrument: the same flat field again.
    let again = tempfile::tempdir().expect("tempdir");
    reconstruct_folder(&weak.path().join("run"), None, Some(again.path())).expect("reconstruct");
    assert_eq!(read_f64(&again.path().join("flat_0.npy")), flat_b);
}

#[test]
fn an_off_axis_true_beam_tilts_the_estimate_unless_the_nominal_beam_is_off_axis_too() {
    let matched = tempfile::tempdir().expect("tempdir");
    let tilted = tempfile::tempdir().expect("tempdir");
    let mut off_axis = Instrument::default();
    off_axis.laser.center_mm = [3.0, 0.0];
    wall_run(matched.path(), None);
    wall_run(tilted.path(), Some(off_axis));
    let flat = right_over_left(&matched.path().join("run"));
    let tilt = right_over_left(&tilted.path().join("run"));
    assert!((flat - 1.0).abs() < 0.1, "matched: {flat}");
    // A 25 mm beam 3 mm to the right lights the right half of a 50 mm field about 60 % more
    // than the left; the nominal flat field assumes it centred, so the estimate keeps the tilt.
    assert!(tilt > 1.4 * flat, "off axis: {tilt} vs {flat}");
    // Nominal and true both off axis: the flat field follows the beam and the tilt is gone.
    let both = tempfile::tempdir().expect("tempdir");
    let scene = wall_with(
        both.path(),
        serde_json::json!({"laser": {"center_mm": [3.0, 0.0]}}),
    );
    run_scene(both.path(), &scene, None);
    let corrected = right_over_left(&both.path().join("run"));
    assert!((corrected - 1.0).abs() < 0.1, "both off axis: {corrected}");
}

#[test]
fn a_true_time_offset_moves_the_depth_by_c_times_the_offset_over_two() {
    let on_time = tempfile::tempdir().expect("tempdir");
    let late = tempfile::tempdir().expect("tempdir");
    let (_, a) = wall_run(on_time.path(), None);
    let delayed = Instrument {
        time_offset_s: 0.4e-9,
        ..Instrument::default()
    };
    let (_, b) = wall_run(late.path(), Some(delayed));
    let shift = b.slices[0].depth_m - a.slices[0].depth_m;
    let want = SPEED_OF_LIGHT_M_S * 0.4e-9 / 2.0;
    assert!((shift - want).abs() < 2e-3, "{shift} m vs {want} m");
    // The return moved, the reflectivity did not.
    let (ra, rb) = (
        relative_reflectivity(&on_time.path().join("run")),
        relative_reflectivity(&late.path().join("run")),
    );
    assert!((rb / ra - 1.0).abs() < 0.03, "{rb} vs {ra}");
    // A nominal instrument that knows the offset measures the depth from the right time zero.
    let known = tempfile::tempdir().expect("tempdir");
    let scene = wall_with(known.path(), serde_json::json!({"time_offset_ns": 0.4}));
    let (_, c) = run_scene(known.path(), &scene, None);
    assert!(
        (c.slices[0].depth_m - a.slices[0].depth_m).abs() < 2e-3,
        "{} vs {}",
        c.slices[0].depth_m,
        a.slices[0].depth_m
    );
}

#[test]
fn which_instrument_is_nominal_and_which_is_true() {
    use r3dcgi::run::{prepare_run, Backend, RunLimits, RunRequest, RunSetup};
    use r3dcgi_sim::Scene;
    let layout = LayoutSpec::cartesian(8, 8, 25.0);
    let built = layout.build().expect("layout");
    let mut scene = Scene::builtin("pentagram").expect("scene");
    let setup = |backend, scene: Scene, instrument| RunSetup {
        backend,
        scene,
        instrument,
        timing: r3dcgi_sim::SimTiming::Fast,
        limits: RunLimits::default(),
    };
    let mut configured = Instrument::default();
    configured.detector.efficiency = 0.3;
    // No instrument anywhere: both are the default.
    let p = prepare_run(
        &RunRequest::new(layout.clone()),
        setup(Backend::Sim, scene.clone(), None),
        built.clone(),
    )
    .expect("prepared");
    assert_eq!(p.nominal.instrument, Instrument::default());
    assert_eq!(p.true_instrument, Some(Instrument::default()));
    // The daemon's [instrument] is nominal, and the simulated rig too unless told otherwise.
    let p = prepare_run(
        &RunRequest::new(layout.clone()),
        setup(Backend::Sim, scene.clone(), Some(configured)),
        built.clone(),
    )
    .expect("prepared");
    assert_eq!(p.nominal.instrument, configured);
    assert_eq!(p.true_instrument, Some(configured));
    assert_eq!(p.spec.instrument, Some(configured));
    assert_eq!(p.spec.true_instrument, Some(configured));
    // A scene with instrument sections describes the simulated rig when the nominal one is
    // configured, and is the nominal one (and the true one) when nothing else is.
    let mut sections = Instrument::default();
    sections.laser.center_mm = [2.0, 0.0];
    scene.instrument = Some(sections);
    let p = prepare_run(
        &RunRequest::new(layout.clone()),
        setup(Backend::Sim, scene.clone(), Some(configured)),
        built.clone(),
    )
    .expect("prepared");
    assert_eq!(
        (p.nominal.instrument, p.true_instrument),
        (configured, Some(sections))
    );
    let p = prepare_run(
        &RunRequest::new(layout.clone()),
        setup(Backend::Emulated, scene.clone(), None),
        built.clone(),
    )
    .expect("prepared");
    assert_eq!(
        (p.nominal.instrument, p.true_instrument),
        (sections, Some(sections))
    );
    // The request's true instrument wins; a declared pulse energy is the nominal laser's.
    let mut req = RunRequest::new(layout.clone());
    let mut weak = Instrument::default();
    weak.detector.efficiency = 0.1;
    req.true_instrument = Some(weak);
    req.pulse_energy_j = Some(2e-9);
    let p = prepare_run(
        &req,
        setup(Backend::Sim, scene.clone(), Some(configured)),
        built.clone(),
    )
    .expect("prepared");
    assert_eq!(p.true_instrument, Some(weak));
    assert_eq!(p.nominal.instrument.laser.pulse_energy_j, 2e-9);
    assert_eq!(p.nominal.instrument.detector.efficiency, 0.3);
    // Hardware has no true instrument to set, and records none.
    let hardware_scene = Scene {
        name: String::new(),
        targets: Vec::new(),
        instrument: None,
    };
    let errors = prepare_run(
        &req,
        setup(Backend::Hardware, hardware_scene.clone(), Some(configured)),
        built.clone(),
    )
    .expect_err("refused");
    assert!(
        errors
            .iter()
            .any(|e| e.field == "true_instrument" && e.message.contains("hardware")),
        "{errors:?}"
    );
    let p = prepare_run(
        &RunRequest::new(layout),
        setup(Backend::Hardware, hardware_scene, Some(configured)),
        built,
    )
    .expect("prepared");
    assert_eq!(p.true_instrument, None);
    assert_eq!(p.spec.true_instrument, None);
    let spec = serde_json::to_value(&p.spec).expect("json");
    assert!(spec["true_instrument"].is_null());
    assert_eq!(spec["instrument"]["detector"]["efficiency"], 0.3);
}

#[test]
fn a_request_body_carries_a_true_instrument_checked_like_a_file() {
    use r3dcgi::run::RunRequest;
    let body = serde_json::json!({
        "layout": {"kind": "cartesian", "cols": 8, "rows": 8},
        "true_instrument": {"laser": {"waist_mm": 18.75, "center_mm": [3, 0]}, "time_offset_ns": 0.4}
    });
    let parsed = RunRequest::from_json(&body);
    assert!(parsed.errors.is_empty(), "{:?}", parsed.errors);
    let t = parsed.request.true_instrument.expect("true instrument");
    assert_eq!(t.laser.waist_mm, 18.75);
    assert_eq!(t.laser.center_mm, [3.0, 0.0]);
    let bad = serde_json::json!({
        "layout": {"kind": "cartesian", "cols": 8, "rows": 8},
        "true_instrument": {"detector": {"efficiency": 1.5}}
    });
    let parsed = RunRequest::from_json(&bad);
    assert_eq!(parsed.errors.len(), 1, "{:?}", parsed.errors);
    assert_eq!(parsed.errors[0].field, "true_instrument");
    assert!(
        parsed.errors[0].message.contains("detector.efficiency"),
        "{:?}",
        parsed.errors
    );
}

#[test]
fn an_old_spec_without_instruments_still_reads_with_its_scene_sections() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (_, _) = wall_run(dir.path(), None);
    let run_dir = dir.path().join("run");
    let mut spec = spec(dir.path());
    let obj = spec.as_object_mut().expect("object");
    obj.remove("instrument");
    obj.remove("true_instrument");
    // As older versions wrote it: the scene carries the instrument sections.
    obj["scene"]["detector"] = serde_json::json!({"efficiency": 0.1});
    std::fs::write(run_dir.join("spec.json"), spec.to_string()).expect("write");
    let folder = r3dcgi::run::read_folder(&run_dir).expect("old spec reads");
    assert_eq!(folder.nominal.instrument.detector.efficiency, 0.1);
    assert_eq!(folder.spec.instrument, None);
    let out = tempfile::tempdir().expect("tempdir");
    reconstruct_folder(&run_dir, None, Some(out.path())).expect("reconstructs");
}

#[test]
fn simulate_takes_a_true_instrument_file_and_names_a_bad_field() {
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("rig.json");
    std::fs::write(
        &file,
        r#"{"detector": {"efficiency": 0.14}, "laser": {"center_mm": [3, 0]}}"#,
    )
    .expect("write");
    let out = dir.path().join("run");
    let sim = |file: &Path, out: &Path| {
        std::process::Command::new(env!("CARGO_BIN_EXE_r3dcgi"))
            .args(["simulate", "--scene", "pentagram", "--layout", "cartesian"])
            .args(["--cols", "8", "--rows", "8", "--sampling-ratio", "0.5"])
            .arg("--true-instrument")
            .arg(file)
            .arg("--out")
            .arg(out)
            .output()
            .expect("runs")
    };
    let ok = sim(&file, &out);
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("spec.json")).expect("spec"))
            .expect("json");
    assert_eq!(s["instrument"]["detector"]["efficiency"], 0.2);
    assert_eq!(s["true_instrument"]["detector"]["efficiency"], 0.14);
    assert_eq!(
        s["true_instrument"]["laser"]["center_mm"],
        serde_json::json!([3.0, 0.0])
    );
    std::fs::write(&file, r#"{"detector": {"eficiency": 0.14}}"#).expect("write");
    let bad = sim(&file, &dir.path().join("bad"));
    assert_eq!(bad.status.code(), Some(2));
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        err.contains("--true-instrument") && err.contains("detector.eficiency"),
        "{err}"
    );
}

#[test]
fn the_daemon_runs_with_its_configured_instrument() {
    use r3dcgi::daemon::{runs_api::run_setup, AppState, Config};
    let dir = tempfile::tempdir().expect("tempdir");
    let mut config = Config {
        data_dir: dir.path().to_path_buf(),
        ..Config::default()
    };
    config.instrument.laser.waist_mm = 18.75;
    config.instrument.time_offset_s = 0.4e-9;
    let state = AppState::open(config.clone()).expect("state");
    let setup = run_setup(&state);
    assert_eq!(setup.instrument, Some(config.instrument));
    assert_eq!(setup.nominal_instrument(), config.instrument);
}
