//! Ground truth from a scene, sampled the way the reconstruction is: per cell and on the image grid.

use super::layout::Layout;
use r3dcgi_sim::physics::visible_target_at;
use r3dcgi_sim::Scene;

/// Targets within this distance of a slice's depth count as that slice's truth (a slice's depth
/// carries the pulse's width, ~0.15 m per ns).
pub const SLICE_MATCH_TOLERANCE_M: f64 = 0.5;

/// The target distance a slice at `depth_m` belongs to, if any is close enough.
pub fn matching_distance(scene: &Scene, depth_m: f64) -> Option<f64> {
    scene
        .distances_m()
        .into_iter()
        .filter(|d| (d - depth_m).abs() <= SLICE_MATCH_TOLERANCE_M)
        .min_by(|a, b| (a - depth_m).abs().total_cmp(&(b - depth_m).abs()))
}

fn visible_at_distance(scene: &Scene, distance: Option<f64>, x: f64, y: f64) -> f64 {
    let Some(d) = distance else { return 0.0 };
    match visible_target_at(&scene.targets, x, y) {
        Some((t, rho)) if (scene.targets[t].distance_m - d).abs() < 1e-9 => rho,
        _ => 0.0,
    }
}

/// Mean visible reflectivity over each cell's mirrors of the targets at `distance` (all zero
/// when `None`).
pub fn truth_cells(layout: &Layout, scene: &Scene, distance: Option<f64>) -> Vec<f64> {
    let proj = layout.projection();
    layout
        .cells()
        .iter()
        .map(|cell| {
            if distance.is_none() {
                return 0.0;
            }
            let sum: f64 = cell
                .mirrors
                .mirrors()
                .map(|(r, c)| {
                    let (x, y) = proj.mirror_center_mm(r, c);
                    visible_at_distance(scene, distance, x, y)
                })
                .sum();
            sum / f64::from(cell.mirrors.count().max(1))
        })
        .collect()
}

/// The visible reflectivity of the targets at `distance` on an `n x n` grid over the square of
/// side `2 field_radius_mm` (row 0 at the top), 4 x 4 samples per pixel.
pub fn truth_image(
    scene: &Scene,
    field_radius_mm: f64,
    n: usize,
    distance: Option<f64>,
) -> Vec<f64> {
    const SUB: usize = 4;
    let step = 2.0 * field_radius_mm / n as f64;
    let mut out = vec![0.0; n * n];
    if distance.is_none() {
        return out;
    }
    for py in 0..n {
        for px in 0..n {
            let mut s = 0.0;
            for sy in 0..SUB {
                for sx in 0..SUB {
                    let x = -field_radius_mm + (px as f64 + (sx as f64 + 0.5) / SUB as f64) * step;
                    let y = field_radius_mm - (py as f64 + (sy as f64 + 0.5) / SUB as f64) * step;
                    s += visible_at_distance(scene, distance, x, y);
                }
            }
            out[py * n + px] = s / (SUB * SUB) as f64;
        }
    }
    out
}
