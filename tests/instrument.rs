//! True and nominal instruments on the simulator: data generated through one instrument and
//! reconstructed with another shows the mismatch (the inverse crime is not committed), and each
//! instrument field shifts what it should.

mod common;

use common::{request, run};
use r3dcgi::imaging::layout::LayoutSpec;
use r3dcgi::run::{reconstruct_folder, SimulateRequest, Summary};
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

/// A run of the wall on a 16 x 16 grid, with `true_instrument` as the rig and the scene's (the
/// default) instrument as the nominal one.
fn wall_run(dir: &Path, true_instrument: Option<Instrument>) -> (SimulateRequest, Summary) {
    let scene = wall_scene(dir);
    let out = dir.join("run");
    let mut req = request(&scene, LayoutSpec::cartesian(16, 16, 25.0), 2.0, 3, &out);
    req.run.pulses_per_pattern = 20;
    req.run.true_instrument = true_instrument;
    let summary = run(&req);
    (req, summary)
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
    assert!((ra - 1.0).abs() < 0.1, "matched: {ra}");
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
        assert!((x - y).abs() <= 1e-9 * x, "{x} vs {y}");
    }
    // `reconstruct DIR` takes the recorded nominal instrument: the same estimate again.
    let again = tempfile::tempdir().expect("tempdir");
    reconstruct_folder(&weak.path().join("run"), None, Some(again.path())).expect("reconstruct");
    let before = read_f64(&weak.path().join("run/cells_0.npy"));
    let after = read_f64(&again.path().join("cells_0.npy"));
    assert_eq!(before, after);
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
    // A 25 mm beam 3 mm to the right lights the right half about a third more than the left.
    assert!(tilt > 1.2 * flat, "off axis: {tilt} vs {flat}");
    // Nominal and true both off axis: the flat field follows the beam and the tilt is gone.
    let both = tempfile::tempdir().expect("tempdir");
    let scene = both.path().join("wall.json");
    let mut doc: serde_json::Value = serde_json::from_str(WALL).expect("json");
    doc["laser"] = serde_json::json!({"center_mm": [3.0, 0.0]});
    std::fs::write(&scene, doc.to_string()).expect("write scene");
    let out = both.path().join("run");
    let mut req = request(
        &scene.display().to_string(),
        LayoutSpec::cartesian(16, 16, 25.0),
        2.0,
        3,
        &out,
    );
    req.run.pulses_per_pattern = 20;
    run(&req);
    let corrected = right_over_left(&out);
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
    let scene = known.path().join("wall.json");
    let mut doc: serde_json::Value = serde_json::from_str(WALL).expect("json");
    doc["time_offset_ns"] = serde_json::json!(0.4);
    std::fs::write(&scene, doc.to_string()).expect("write scene");
    let out = known.path().join("run");
    let mut req = request(
        &scene.display().to_string(),
        LayoutSpec::cartesian(16, 16, 25.0),
        2.0,
        3,
        &out,
    );
    req.run.pulses_per_pattern = 20;
    let c = run(&req);
    assert!(
        (c.slices[0].depth_m - a.slices[0].depth_m).abs() < 2e-3,
        "{} vs {}",
        c.slices[0].depth_m,
        a.slices[0].depth_m
    );
}
