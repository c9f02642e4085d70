//! Rotation and scale invariance of the retina layout's log-polar image.
//!
//! Rotating a target about the optical axis by `a` degrees must shift its log-polar image by
//! `a Q / 360` sectors (circularly, counter-clockwise = towards higher sector index), and scaling
//! it about the axis by `s` must shift it by `ln s / ln eps` rings (outwards for `s > 1`). Both
//! are checked on the noiseless per-cell truth, which isolates the layout geometry, and on full
//! simulated runs, which adds the physics, the detector noise and the reconstruction.
//!
//! Every solid shape the scene format offers is rotationally symmetric about its own centre (a
//! rectangle by 180 degrees, a triangle by 120), so a centred one would make the rotation shift
//! ambiguous. The target here is a rectangle sticking out of the fovea on one side only; rotating
//! or scaling it "about the axis" means rotating or scaling its centre as well as its shape.

use ndarray::Array2;
use r3dcgi::acquire::RunStatus;
use r3dcgi::imaging::layout::{Layout, LayoutSpec};
use r3dcgi::imaging::recon::Method;
use r3dcgi::run::RunRequest;
use r3dcgi::run::{simulate, SimulateRequest};
use r3dcgi_sim::truth::truth_cells;
use r3dcgi_sim::{Scene, SimTiming};
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, OnceLock};

const RINGS: u32 = 8;
const SECTORS: u32 = 40;
const MAX_RADIUS_MM: f64 = 25.0;
const DISTANCE_M: f64 = 6.0;
/// The unrotated rectangle spans x in [-1, 17] mm and y in [-6, 6] mm: its far edge sits in the
/// middle of the periphery, its sides reach the periphery over about +-55 degrees, and at scale
/// 1.25 its far corners (21.25, +-7.5) mm still lie inside the 25 mm field.
const CENTER_X_MM: f64 = 8.0;
const WIDTH_MM: f64 = 18.0;
const HEIGHT_MM: f64 = 12.0;
/// How far the ring search looks: the largest shift asked for is about 1.4 rings, and a wider
/// search would compare so few overlapping rings that a chance match could win.
const MAX_RING_SHIFT: i32 = 3;
/// Patterns per cell: enough for the correlation images to show the rectangle's edges clearly.
const SAMPLING_RATIO: f64 = 3.5;
const PULSES_PER_PATTERN: u32 = 100;

fn layout_spec() -> LayoutSpec {
    LayoutSpec::retina(RINGS, SECTORS, MAX_RADIUS_MM)
}

fn layout() -> Layout {
    layout_spec()
        .build()
        .expect("the 8 x 40 retina layout is valid")
}

fn ln_eps() -> f64 {
    layout()
        .eps()
        .expect("a retina layout has a growth factor")
        .ln()
}

/// Scene JSON of the rectangle rotated by `rotation_deg` and scaled by `scale` about the axis.
fn scene_json(rotation_deg: f64, scale: f64) -> String {
    let (s, c) = rotation_deg.to_radians().sin_cos();
    let (cx, cy) = (scale * CENTER_X_MM * c, scale * CENTER_X_MM * s);
    serde_json::json!({
        "targets": [{
            "shape": "rectangle",
            "width_mm": WIDTH_MM,
            "height_mm": HEIGHT_MM,
            "center_mm": [cx, cy],
            "distance_m": DISTANCE_M,
            "reflectivity": 1.0,
            "rotation_deg": rotation_deg,
            "scale": scale,
        }],
    })
    .to_string()
}

/// The periphery part of per-cell values as a rings x sectors array (ring-major, as the layout
/// orders its cells).
fn periphery(layout: &Layout, cells: &[f64]) -> Array2<f64> {
    let (p, q) = layout.rings_sectors().expect("retina layout");
    let lp = cells[layout.fovea_cells()..].to_vec();
    Array2::from_shape_vec((p as usize, q as usize), lp).expect("P x Q periphery cells")
}

fn truth_log_polar(rotation_deg: f64, scale: f64) -> Array2<f64> {
    let layout = layout();
    let scene = Scene::from_json_str(&scene_json(rotation_deg, scale), Path::new("."), "rect")
        .expect("the generated scene is valid");
    let target = &scene.targets[0];
    assert!(
        target.max_radius_from_axis_mm() < MAX_RADIUS_MM,
        "rotation {rotation_deg}, scale {scale}: the target leaves the field"
    );
    periphery(
        &layout,
        &truth_cells(
            layout.mirror_sets(),
            layout.projection(),
            &scene,
            Some(DISTANCE_M),
        ),
    )
}

/// Simulates a whole run of the placed rectangle and returns its reconstructed log-polar image.
fn simulated_log_polar(rotation_deg: f64, scale: f64, seed: u64) -> Array2<f64> {
    let dir = tempfile::tempdir().expect("tempdir");
    let scene_path = dir.path().join("rect.json");
    std::fs::write(&scene_path, scene_json(rotation_deg, scale)).expect("write scene file");
    let out = dir.path().join("run");
    let req = SimulateRequest {
        run: RunRequest {
            layout: layout_spec(),
            sampling_ratio: SAMPLING_RATIO,
            seed,
            patterns: r3dcgi::imaging::patterns::PatternFamily::Bernoulli,
            method: Method::Gi,
            pulses_per_pattern: PULSES_PER_PATTERN,
            repetition_rate_hz: r3dcgi::run::DEFAULT_REPETITION_RATE_HZ,
            image_size: 64,
            bins: 1024,
            bin_width_ps: 100e-12 * 1e12,
            offset_ns: 0.0,
            pulse_energy_j: None,
            inject: Vec::new(),
            true_instrument: None,
            calibration: None,
        },
        scene: scene_path.display().to_string(),
        timing: SimTiming::Fast,
        backend: r3dcgi::run::Backend::Sim,
        out: out.clone(),
    };
    // A private runtime per run, so the shared reference can be built from inside any test.
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("tokio runtime");
    let summary = rt
        .block_on(simulate(&req, Arc::new(AtomicBool::new(false)), |_, _| {}))
        .expect("the simulated run completes");
    assert_eq!(summary.status, RunStatus::Succeeded);
    assert_eq!(
        summary.slices.len(),
        1,
        "one target, one slice: {:?}",
        summary.slices
    );
    let slice = &summary.slices[0];
    assert!(!slice.empty, "{:?}", slice.empty_reason);
    assert!(
        (slice.depth_m - DISTANCE_M).abs() < 0.05,
        "slice at {} m",
        slice.depth_m
    );
    let lp: Array2<f32> =
        ndarray_npy::read_npy(out.join("slice_0_logpolar.npy")).expect("slice_0_logpolar.npy");
    assert_eq!(lp.dim(), (RINGS as usize, SECTORS as usize));
    lp.mapv(f64::from)
}

/// The unrotated, unscaled run, shared by the simulated cases so it is only computed once.
fn simulated_reference() -> &'static Array2<f64> {
    static REFERENCE: OnceLock<Array2<f64>> = OnceLock::new();
    REFERENCE.get_or_init(|| simulated_log_polar(0.0, 1.0, 1))
}

/// Shift `(rings, sectors)` that best maps `reference` onto `moved`, i.e. `moved[p + dp][q + dq]`
/// ~ `reference[p][q]`, refined to sub-cell by a parabola through the neighbouring costs.
///
/// The cost is the mean squared difference over the rings both images hold after the shift:
/// sectors wrap around, rings do not, and the mean (not the sum) keeps shifts with fewer
/// overlapping rings from looking better just for comparing less.
fn measure_shift(reference: &Array2<f64>, moved: &Array2<f64>) -> (f64, f64) {
    let (p, q) = reference.dim();
    let cost = |dp: i32, dq: usize| -> f64 {
        let mut sum = 0.0;
        let mut n = 0usize;
        for ring in 0..p {
            let Some(target) = ring.checked_add_signed(dp as isize).filter(|&r| r < p) else {
                continue;
            };
            for sector in 0..q {
                let d = reference[[ring, sector]] - moved[[target, (sector + dq) % q]];
                sum += d * d;
                n += 1;
            }
        }
        sum / n.max(1) as f64
    };
    let mut best = (0i32, 0usize, f64::INFINITY);
    for dp in -MAX_RING_SHIFT..=MAX_RING_SHIFT {
        for dq in 0..q {
            let c = cost(dp, dq);
            if c < best.2 {
                best = (dp, dq, c);
            }
        }
    }
    let (dp, dq, c0) = best;
    let ring_offset = if dp.abs() < MAX_RING_SHIFT {
        parabola_offset(cost(dp - 1, dq), c0, cost(dp + 1, dq))
    } else {
        0.0
    };
    let sector_offset = parabola_offset(cost(dp, (dq + q - 1) % q), c0, cost(dp, (dq + 1) % q));
    (f64::from(dp) + ring_offset, dq as f64 + sector_offset)
}

/// Position of the minimum of the parabola through `(-1, a)`, `(0, b)`, `(1, c)`, where `b` is
/// the smallest of the three; 0 when the three are flat.
fn parabola_offset(a: f64, b: f64, c: f64) -> f64 {
    let curvature = a - 2.0 * b + c;
    if curvature > 0.0 {
        (0.5 * (a - c) / curvature).clamp(-0.5, 0.5)
    } else {
        0.0
    }
}

/// Asserts that `moved` is `reference` shifted by what `rotation_deg` and `scale` predict, within
/// one cell along each axis; prints the measured shifts so a near miss shows how near it was.
fn check_shift(
    what: &str,
    reference: &Array2<f64>,
    moved: &Array2<f64>,
    rotation_deg: f64,
    scale: f64,
) {
    let expected_sectors = rotation_deg * f64::from(SECTORS) / 360.0;
    let expected_rings = scale.ln() / ln_eps();
    let (rings, sectors) = measure_shift(reference, moved);
    // Sectors wrap, so the measured shift is reported as the turn nearest the expected one:
    // 33.3 sectors and -6.7 sectors are the same rotation.
    let q = f64::from(SECTORS);
    let off = (sectors - expected_sectors).rem_euclid(q);
    let sectors = expected_sectors + if off > q / 2.0 { off - q } else { off };
    eprintln!(
        "{what}: rotation {rotation_deg} deg, scale {scale}: sectors {sectors:.2} (expected \
         {expected_sectors:.2}), rings {rings:.2} (expected {expected_rings:.2})"
    );
    assert!(
        (sectors - expected_sectors).abs() <= 1.0,
        "{what}: rotation {rotation_deg} deg moved the image by {sectors:.2} sectors, expected {expected_sectors:.2}"
    );
    assert!(
        (rings - expected_rings).abs() <= 1.0,
        "{what}: scale {scale} moved the image by {rings:.2} rings, expected {expected_rings:.2}"
    );
}

#[test]
fn truth_shifts_by_sectors_under_rotation_and_by_rings_under_scaling() {
    let reference = truth_log_polar(0.0, 1.0);
    // The target must reach well into the periphery, or there would be nothing to shift.
    let lit_cells = reference.iter().filter(|&&v| v > 0.5).count();
    assert!(
        lit_cells >= 40,
        "only {lit_cells} periphery cells are mostly covered"
    );
    let cases = [
        (45.0, 1.0),
        (90.0, 1.0),
        (135.0, 1.0),
        (200.0, 1.0),
        (-60.0, 1.0),
        (31.5, 1.0),
        (0.0, 0.8),
        (0.0, 0.9),
        (0.0, 1.1),
        (0.0, 1.25),
        (90.0, 1.25),
        (250.0, 0.85),
    ];
    for (rotation_deg, scale) in cases {
        check_shift(
            "truth",
            &reference,
            &truth_log_polar(rotation_deg, scale),
            rotation_deg,
            scale,
        );
    }
}

#[test]
fn simulated_image_shifts_by_sectors_under_rotation() {
    let reference = simulated_reference();
    for (rotation_deg, seed) in [(45.0, 11), (90.0, 12), (135.0, 13)] {
        let moved = simulated_log_polar(rotation_deg, 1.0, seed);
        check_shift("simulated", reference, &moved, rotation_deg, 1.0);
    }
}

#[test]
fn simulated_image_shifts_by_rings_under_scaling() {
    let reference = simulated_reference();
    for (scale, seed) in [(0.8, 21), (1.25, 22)] {
        let moved = simulated_log_polar(0.0, scale, seed);
        check_shift("simulated", reference, &moved, 0.0, scale);
    }
}

#[test]
fn simulated_image_shifts_along_both_axes_under_rotation_and_scaling() {
    let moved = simulated_log_polar(90.0, 1.25, 31);
    check_shift("simulated", simulated_reference(), &moved, 90.0, 1.25);
}
