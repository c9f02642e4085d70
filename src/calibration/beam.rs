//! The fitted beam: a Gaussian spot of radius `W(L)` centred at `(x0, y0)` on the target plane,
//! seen through a Lambertian return. It is what carries a flat field measured at the panel's
//! distance to every other depth, and what a lab reads to see whether its optics drifted.
//!
//! Per cell `c` at distance `L` the model is
//! `F_c(L) = S / L^2 * sum_{mirrors of c} a * 2/(pi W(L)^2) exp(-2 |r - r0|^2 / W(L)^2)`,
//! with `a` the mirror's target-plane area and `S = photons per pulse x detector efficiency x
//! (receiver aperture radius)^2`, in photon m^2: the Lambertian return `A_rx / (pi L^2)` with
//! `A_rx = pi r_rx^2` leaves exactly that product over `L^2`. `W(L)` is the Gaussian-beam radius
//! `W0 sqrt(1 + (lambda L / (pi W0^2))^2)` (the corrected form of the paper's Eq. 4).

use crate::imaging::layout::Layout;
use r3dcgi_drivers::{DMD_COLS, DMD_ROWS};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// The beam parameters a panel run determines.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BeamFit {
    /// Radius (1/e^2 of intensity) of the beam on the panel, mm.
    pub radius_at_panel_mm: f64,
    /// Waist `W0` that gives that radius at the panel's distance (the collimated branch), mm.
    pub waist_mm: f64,
    /// Beam centre on the target plane, mm (x right, y up).
    pub center_mm: [f64; 2],
    /// `S`: photons per pulse x efficiency x aperture radius^2, photon m^2.
    pub scale_photon_m2: f64,
    /// Wavelength used for the beam's growth with distance, m (the rig's nominal; a panel run
    /// does not measure it).
    pub wavelength_m: f64,
    /// How well the model reproduces the measured flat field.
    pub residuals: FitResiduals,
}

/// How far the measured flat field is from the fitted model, relative to the mean response.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FitResiduals {
    /// Root mean square of `(measured - model) / mean(measured)` over the cells.
    pub rms_relative: f64,
    /// Largest `|measured - model| / mean(measured)` of any cell.
    pub max_relative: f64,
    /// Cells used.
    pub cells: usize,
    /// Function evaluations of the simplex search.
    pub evaluations: usize,
}

/// Beam radius at a distance for a waist (corrected paper Eq. 4): the nominal optics' formula,
/// shared so that the measured and the nominal response grow the beam the same way.
pub use r3dcgi_instrument::beam_radius_mm;

/// The waist whose beam has radius `radius_mm` at `distance_m`: of the two solutions the larger
/// (a collimated beam, as every rig this project drives uses); when no waist reaches that small a
/// radius, the one that comes closest (`W0 = sqrt(lambda L / pi)`).
pub fn waist_for_radius_mm(radius_mm: f64, wavelength_m: f64, distance_m: f64) -> f64 {
    // With u = W0^2 and k = lambda L / pi (in mm^2): W^2 = u + k^2 / u, so
    // u = (W^2 + sqrt(W^4 - 4 k^2)) / 2.
    let k = wavelength_m * distance_m / PI * 1e6;
    let w2 = radius_mm * radius_mm;
    let disc = w2 * w2 - 4.0 * k * k;
    if disc <= 0.0 {
        return k.sqrt();
    }
    ((w2 + disc.sqrt()) / 2.0).sqrt()
}

/// Per cell, `sum_{mirrors} a * 2/(pi W^2) exp(-2 |r - r0|^2 / W^2)`: the fraction of the beam's
/// power that falls on the cell. Separable in x and y, so one exponential per mirror column and
/// row, then one multiply-add per row run of each cell.
pub fn beam_fraction_per_cell(layout: &Layout, center_mm: [f64; 2], radius_mm: f64) -> Vec<f64> {
    let proj = layout.projection();
    let area = proj.mirror_area_mm2();
    let k = -2.0 / (radius_mm * radius_mm);
    let norm = 2.0 / (PI * radius_mm * radius_mm) * area;
    let col_factor: Vec<f64> = (0..DMD_COLS)
        .map(|c| {
            let (x, _) = proj.mirror_center_mm(0, c);
            let dx = x - center_mm[0];
            (k * dx * dx).exp()
        })
        .collect();
    let row_factor: Vec<f64> = (0..DMD_ROWS)
        .map(|r| {
            let (_, y) = proj.mirror_center_mm(r, 0);
            let dy = y - center_mm[1];
            (k * dy * dy).exp()
        })
        .collect();
    layout
        .cells()
        .iter()
        .map(|cell| {
            let mut sum = 0.0;
            for run in cell.mirrors.runs() {
                let start = run.col_start as usize;
                let span: f64 = col_factor
                    .get(start..start + run.len as usize)
                    .map_or(0.0, |f| f.iter().sum());
                sum += row_factor.get(run.row as usize).copied().unwrap_or(0.0) * span;
            }
            sum * norm
        })
        .collect()
}

impl BeamFit {
    /// The model's flat field at `distance_m`: detected photons per pulse per unit reflectivity
    /// of each cell of `layout`.
    pub fn flat_field(&self, layout: &Layout, distance_m: f64) -> Vec<f64> {
        let w = beam_radius_mm(self.waist_mm, self.wavelength_m, distance_m);
        let per_l2 = self.scale_photon_m2 / (distance_m * distance_m);
        beam_fraction_per_cell(layout, self.center_mm, w)
            .into_iter()
            .map(|f| f * per_l2)
            .collect()
    }

    /// Per cell, the model's `F_c(to) / F_c(from)`: the Lambertian `1/L^2` and the beam's growth.
    /// A cell the model gives no light at `from` keeps ratio `(from/to)^2`.
    pub fn ratio(&self, layout: &Layout, from_m: f64, to_m: f64) -> Vec<f64> {
        let a = self.flat_field(layout, from_m);
        let b = self.flat_field(layout, to_m);
        let plain = (from_m / to_m).powi(2);
        a.iter()
            .zip(&b)
            .map(|(&a, &b)| if a > 0.0 { b / a } else { plain })
            .collect()
    }
}

/// Fits the beam to a flat field measured at `distance_m` (photons per pulse per unit
/// reflectivity per cell). `start_radius_mm` seeds the search (the rig's nominal waist); the
/// centre starts on the axis. The scale is solved exactly for every trial shape, so the simplex
/// searches only centre and radius.
pub fn fit_beam(
    layout: &Layout,
    measured: &[f64],
    distance_m: f64,
    wavelength_m: f64,
    start_radius_mm: f64,
) -> BeamFit {
    let n = measured.len().min(layout.len());
    let measured = &measured[..n];
    let mean = measured.iter().sum::<f64>() / n.max(1) as f64;
    let field = layout.field_radius_mm().max(1e-6);
    // The best scale for a shape, and the residual sum of squares it leaves.
    let solve = |p: &[f64; 3]| -> (f64, f64, Vec<f64>) {
        let radius = p[2].exp();
        let g = beam_fraction_per_cell(layout, [p[0], p[1]], radius);
        let (gg, fg) = g
            .iter()
            .zip(measured)
            .fold((0.0, 0.0), |(gg, fg), (&g, &f)| (gg + g * g, fg + f * g));
        let scale = if gg > 0.0 { fg / gg } else { 0.0 };
        let rss = g
            .iter()
            .zip(measured)
            .map(|(&g, &f)| (f - scale * g).powi(2))
            .sum::<f64>();
        (scale, rss, g)
    };
    let cost = |p: &[f64; 3]| {
        // Keep the centre within a few fields of the axis: beyond, the field sees only a tail and
        // the search would wander.
        if !p.iter().all(|v| v.is_finite()) || p[0].abs() > 4.0 * field || p[1].abs() > 4.0 * field
        {
            return f64::INFINITY;
        }
        solve(p).1
    };
    let start = [0.0, 0.0, start_radius_mm.max(1e-3).ln()];
    let steps = [0.1 * field, 0.1 * field, 0.2];
    let (best, evaluations) = nelder_mead(cost, start, steps, 600);
    let (scale_per_mm0, _, g) = solve(&best);
    let radius = best[2].exp();
    let residual: Vec<f64> = g
        .iter()
        .zip(measured)
        .map(|(&g, &f)| (f - scale_per_mm0 * g) / mean.max(f64::MIN_POSITIVE))
        .collect();
    let rms = (residual.iter().map(|r| r * r).sum::<f64>() / n.max(1) as f64).sqrt();
    let max = residual.iter().fold(0f64, |a, r| a.max(r.abs()));
    BeamFit {
        radius_at_panel_mm: radius,
        waist_mm: waist_for_radius_mm(radius, wavelength_m, distance_m),
        center_mm: [best[0], best[1]],
        // measured = S / D^2 * g, so S = scale * D^2.
        scale_photon_m2: scale_per_mm0 * distance_m * distance_m,
        wavelength_m,
        residuals: FitResiduals {
            rms_relative: rms,
            max_relative: max,
            cells: n,
            evaluations,
        },
    }
}

/// Downhill simplex minimisation of `f` in three dimensions from `start` with initial `steps`;
/// at most `max_evaluations` evaluations. Deterministic, derivative-free (the model is cheap and
/// smooth, and four parameters do not justify a Jacobian).
fn nelder_mead(
    f: impl Fn(&[f64; 3]) -> f64,
    start: [f64; 3],
    steps: [f64; 3],
    max_evaluations: usize,
) -> ([f64; 3], usize) {
    let mut simplex: Vec<([f64; 3], f64)> = Vec::with_capacity(4);
    simplex.push((start, f(&start)));
    for i in 0..3 {
        let mut p = start;
        p[i] += steps[i];
        simplex.push((p, f(&p)));
    }
    let mut evaluations = 4;
    let lerp = |a: &[f64; 3], b: &[f64; 3], t: f64| -> [f64; 3] {
        [
            a[0] + t * (b[0] - a[0]),
            a[1] + t * (b[1] - a[1]),
            a[2] + t * (b[2] - a[2]),
        ]
    };
    while evaluations < max_evaluations {
        simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
        let (best, worst) = (simplex[0].1, simplex[3].1);
        if (worst - best).abs() <= 1e-14 * best.abs().max(f64::MIN_POSITIVE) {
            break;
        }
        let mut centroid = [0.0; 3];
        for (p, _) in &simplex[..3] {
            for k in 0..3 {
                centroid[k] += p[k] / 3.0;
            }
        }
        let worst_p = simplex[3].0;
        let reflected = lerp(&centroid, &worst_p, -1.0);
        let fr = f(&reflected);
        evaluations += 1;
        if fr < simplex[0].1 {
            let expanded = lerp(&centroid, &worst_p, -2.0);
            let fe = f(&expanded);
            evaluations += 1;
            simplex[3] = if fe < fr {
                (expanded, fe)
            } else {
                (reflected, fr)
            };
        } else if fr < simplex[2].1 {
            simplex[3] = (reflected, fr);
        } else {
            let contracted = if fr < simplex[3].1 {
                lerp(&centroid, &reflected, 0.5)
            } else {
                lerp(&centroid, &worst_p, 0.5)
            };
            let fc = f(&contracted);
            evaluations += 1;
            if fc < simplex[3].1.min(fr) {
                simplex[3] = (contracted, fc);
            } else {
                let anchor = simplex[0].0;
                for entry in simplex.iter_mut().skip(1) {
                    let p = lerp(&anchor, &entry.0, 0.5);
                    *entry = (p, f(&p));
                    evaluations += 1;
                }
            }
        }
    }
    simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
    (simplex[0].0, evaluations)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::layout::LayoutSpec;

    #[test]
    fn the_fit_recovers_an_offset_narrow_beam_from_its_own_flat_field() {
        let layout = LayoutSpec::retina(8, 40, 25.0).build().expect("layout");
        let truth = BeamFit {
            radius_at_panel_mm: 0.0,
            waist_mm: 18.75,
            center_mm: [3.0, -1.5],
            scale_photon_m2: 2.5e5,
            wavelength_m: 1550e-9,
            residuals: FitResiduals {
                rms_relative: 0.0,
                max_relative: 0.0,
                cells: 0,
                evaluations: 0,
            },
        };
        let flat = truth.flat_field(&layout, 6.0);
        let fit = fit_beam(&layout, &flat, 6.0, 1550e-9, 25.0);
        assert!((fit.waist_mm - 18.75).abs() < 0.01, "{fit:?}");
        assert!((fit.center_mm[0] - 3.0).abs() < 0.01, "{fit:?}");
        assert!((fit.center_mm[1] + 1.5).abs() < 0.01, "{fit:?}");
        assert!((fit.scale_photon_m2 / 2.5e5 - 1.0).abs() < 1e-3, "{fit:?}");
        assert!(fit.residuals.rms_relative < 1e-3, "{fit:?}");
        // Far inside the Rayleigh range the ratio to another depth is the inverse square.
        let ratio = fit.ratio(&layout, 6.0, 9.0);
        for r in ratio {
            assert!((r - 4.0 / 9.0).abs() < 1e-3, "{r}");
        }
    }

    #[test]
    fn the_waist_inverts_the_beam_growth() {
        // Collimated beams only (W0^2 > lambda L / pi): the branch the inversion picks.
        for (w0, l) in [(25.0, 6.0), (5.0, 10.0), (10.0, 100.0)] {
            let w = beam_radius_mm(w0, 1550e-9, l);
            let back = waist_for_radius_mm(w, 1550e-9, l);
            assert!((back - w0).abs() < 1e-6 * w0, "{w0} {l}: {back}");
        }
    }
}
