//! The physics of one measurement: pulse, beam, Lambertian return and the time-resolved bucket
//! detector (the corrected forms of the paper's Eqs. 2-7 and 9-14).
//!
//! "Model only what a scene needs": everything that depends on the scene and the layout alone is
//! computed once in [`ForwardModel::new`] — per target, the detected photons per pulse of every
//! cell that sees it, and the fraction of the pulse that falls into each time bin it can reach.
//! One pattern then costs a sparse sum over the lit cells that see a target plus the bins a return
//! can land in; empty bins receive only background, drawn as a total and scattered.

use crate::scene::{Scene, Target};
use r3dcgi_drivers::{BinSettings, DmdFrame, MirrorSet, Projection, DMD_COLS, DMD_ROWS};
use rand::Rng;
use rand_distr::{Distribution, Poisson};
use std::f64::consts::PI;

/// Planck constant, J s.
pub const PLANCK_J_S: f64 = 6.626_070_15e-34;
/// Speed of light in vacuum, m/s.
pub const SPEED_OF_LIGHT_M_S: f64 = 299_792_458.0;
/// Half-width of the part of a Gaussian return that is modelled, in standard deviations; the
/// tails beyond hold under 1e-9 of the pulse.
pub const PROFILE_HALF_WIDTH_SIGMAS: f64 = 6.0;

/// Photons in one pulse of energy `energy_j` at `wavelength_m`: `E lambda / (h c)`.
pub fn photons_per_pulse(energy_j: f64, wavelength_m: f64) -> f64 {
    energy_j * wavelength_m / (PLANCK_J_S * SPEED_OF_LIGHT_M_S)
}

/// Gaussian beam radius at distance `distance_m`, in mm.
///
/// The paper's `W(L_n)` in Eq. 4 is dimensionally wrong (it puts `c t_n / 2pi W0` in the square
/// root); this is the corrected Gaussian-beam form `W0 sqrt(1 + (lambda L / (pi W0^2))^2)`.
pub fn beam_radius_mm(waist_mm: f64, wavelength_m: f64, distance_m: f64) -> f64 {
    let w0_m = waist_mm * 1e-3;
    let z = wavelength_m * distance_m / (PI * w0_m * w0_m);
    waist_mm * (1.0 + z * z).sqrt()
}

/// Fraction of the beam's power per mm^2 at radius `r_mm`: `2/(pi W^2) exp(-2 r^2/W^2)`.
pub fn beam_density_per_mm2(r_mm: f64, w_mm: f64) -> f64 {
    2.0 / (PI * w_mm * w_mm) * (-2.0 * r_mm * r_mm / (w_mm * w_mm)).exp()
}

/// Fraction of light on a Lambertian target of unit reflectivity at `distance_m` that reaches a
/// receiver of diameter `aperture_mm`: `A_rx / (pi L^2)`.
pub fn lambertian_return(aperture_mm: f64, distance_m: f64) -> f64 {
    let r_m = aperture_mm * 0.5e-3;
    PI * r_m * r_m / (PI * distance_m * distance_m)
}

/// Round-trip time to `distance_m`, s.
pub fn round_trip_s(distance_m: f64) -> f64 {
    2.0 * distance_m / SPEED_OF_LIGHT_M_S
}

/// Fraction of a Gaussian (mean `t0_s`, std `sigma_s`) inside `[a_s, b_s)`.
pub fn gaussian_fraction(t0_s: f64, sigma_s: f64, a_s: f64, b_s: f64) -> f64 {
    if sigma_s <= 0.0 {
        return if t0_s >= a_s && t0_s < b_s { 1.0 } else { 0.0 };
    }
    let k = 1.0 / (sigma_s * std::f64::consts::SQRT_2);
    0.5 * (libm::erf((b_s - t0_s) * k) - libm::erf((a_s - t0_s) * k))
}

/// Standard deviation of a return in time: the pulse and the detector's timing jitter, both
/// Gaussian, add in quadrature.
pub fn return_sigma_s(scene: &Scene) -> f64 {
    let jitter_s = scene.detector.jitter_sigma_ps * 1e-12;
    (scene.laser.pulse_sigma_s.powi(2) + jitter_s * jitter_s).sqrt()
}

/// Detected photons per pulse, per unit reflectivity and per mm^2 of lit target, at radius
/// `r_mm` from the axis and distance `distance_m`: the flat-field factor a reconstruction divides
/// by to estimate reflectivity.
pub fn detected_per_mm2(scene: &Scene, r_mm: f64, distance_m: f64) -> f64 {
    let w = beam_radius_mm(scene.laser.waist_mm, scene.laser.wavelength_m, distance_m);
    photons_per_pulse(scene.laser.pulse_energy_j, scene.laser.wavelength_m)
        * beam_density_per_mm2(r_mm, w)
        * lambertian_return(scene.receiver.aperture_diameter_mm, distance_m)
        * scene.detector.efficiency
}

/// The target seen at a target-plane point: the nearest one that reflects there (targets are
/// opaque where they reflect), with its reflectivity.
pub fn visible_target_at(targets: &[Target], x_mm: f64, y_mm: f64) -> Option<(usize, f64)> {
    let mut best: Option<(usize, f64)> = None;
    for (i, t) in targets.iter().enumerate() {
        let bb = t.bounding_box_mm();
        if x_mm < bb[0] || x_mm > bb[2] || y_mm < bb[1] || y_mm > bb[3] {
            continue;
        }
        let rho = t.reflectivity_at(x_mm, y_mm);
        if rho > 0.0 && best.is_none_or(|(j, _)| t.distance_m < targets[j].distance_m) {
            best = Some((i, rho));
        }
    }
    best
}

/// Errors of building a forward model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PhysicsError {
    /// A target's return falls outside the histogram window.
    #[error("target {target} at {distance_m} m returns at {return_ns:.3} ns, outside the histogram window {start_ns:.3}..{end_ns:.3} ns; change bins, bin_width or offset")]
    OutsideWindow {
        /// Index of the target.
        target: usize,
        /// Its distance.
        distance_m: f64,
        /// Its return time.
        return_ns: f64,
        /// Window start.
        start_ns: f64,
        /// Window end.
        end_ns: f64,
    },
    /// The bin settings are unusable.
    #[error("invalid bin settings: {0}")]
    Bins(String),
}

impl PhysicsError {
    /// Machine-readable class.
    pub fn kind(&self) -> &'static str {
        match self {
            PhysicsError::OutsideWindow { .. } => "outside-window",
            PhysicsError::Bins(_) => "invalid-bins",
        }
    }
}

#[derive(Debug, Clone)]
struct TargetResponse {
    /// Cells that see this target and their detected photons per pulse when fully lit.
    cells: Vec<(u32, f64)>,
    /// First bin the return reaches and the fraction of the pulse in each bin from there.
    first_bin: usize,
    profile: Vec<f64>,
    /// Detected photons per pulse per lit mirror, for mirrors outside the hinted cells.
    loose_mirrors: Vec<(u16, u16, f64)>,
}

/// What the scene returns for one DMD state: detected photons per pulse from each target.
#[derive(Debug, Clone, PartialEq)]
pub struct Illumination {
    /// Per target, detected photons per pulse.
    pub per_target: Vec<f64>,
}

/// The precomputed response of one scene to one layout on one time axis.
#[derive(Debug, Clone)]
pub struct ForwardModel {
    bins: BinSettings,
    targets: Vec<TargetResponse>,
    /// Which mirrors belong to a hinted cell, as a frame-shaped mask.
    hinted: DmdFrame,
    /// Per hinted cell: the targets it sees with photons per pulse per mirror, for the exact
    /// path when a frame lights a cell only partly.
    cells: Vec<MirrorSet>,
    projection: Projection,
    scene: Scene,
    background_per_bin: f64,
    saturation: u32,
    /// Bins any return can reach, ascending.
    occupied: Vec<usize>,
    /// Hinted cells that see some target: the only ones a frame needs to be checked at.
    seeing_cells: Vec<u32>,
}

impl ForwardModel {
    /// Precomputes the response of `scene` for cells `cells` (the mirror sets of the layout the
    /// DMD will show; a hint that makes the per-pattern cost proportional to cells, not mirrors)
    /// under `projection`, on the time axis `bins`.
    pub fn new(
        scene: &Scene,
        projection: Projection,
        cells: &[MirrorSet],
        bins: BinSettings,
    ) -> Result<Self, PhysicsError> {
        bins.validate()
            .map_err(|e| PhysicsError::Bins(e.to_string()))?;
        let sigma = return_sigma_s(scene);
        let mirror_area = projection.mirror_area_mm2();
        let mut targets: Vec<TargetResponse> = Vec::with_capacity(scene.targets.len());
        for (i, t) in scene.targets.iter().enumerate() {
            let t0 = round_trip_s(t.distance_m);
            if t0 < bins.offset_s || t0 >= bins.window_end_s() {
                return Err(PhysicsError::OutsideWindow {
                    target: i,
                    distance_m: t.distance_m,
                    return_ns: t0 * 1e9,
                    start_ns: bins.offset_s * 1e9,
                    end_ns: bins.window_end_s() * 1e9,
                });
            }
            let lo = t0 - PROFILE_HALF_WIDTH_SIGMAS * sigma;
            let hi = t0 + PROFILE_HALF_WIDTH_SIGMAS * sigma;
            let first = ((lo - bins.offset_s) / bins.bin_width_s).floor().max(0.0) as usize;
            let last = (((hi - bins.offset_s) / bins.bin_width_s).ceil().max(0.0) as usize)
                .min(bins.bins as usize);
            let profile = (first..last.max(first + 1).min(bins.bins as usize))
                .map(|b| {
                    let a = bins.offset_s + b as f64 * bins.bin_width_s;
                    gaussian_fraction(t0, sigma, a, a + bins.bin_width_s)
                })
                .collect();
            targets.push(TargetResponse {
                cells: Vec::new(),
                first_bin: first,
                profile,
                loose_mirrors: Vec::new(),
            });
        }
        // One pass over the mirrors that can see any target: accumulate per cell and target.
        let mut hinted = DmdFrame::dark();
        let mut owner = vec![u32::MAX; DMD_ROWS * DMD_COLS];
        for (c, set) in cells.iter().enumerate() {
            hinted.light_set(set);
            for (r, col) in set.mirrors() {
                owner[r * DMD_COLS + col] = c as u32;
            }
        }
        let mut per_cell: Vec<std::collections::BTreeMap<u32, f64>> =
            vec![Default::default(); scene.targets.len()];
        for (row, col, target, w) in mirror_weights(scene, projection, mirror_area) {
            let c = owner[row * DMD_COLS + col];
            if c == u32::MAX {
                targets[target]
                    .loose_mirrors
                    .push((row as u16, col as u16, w));
            } else {
                *per_cell[target].entry(c).or_insert(0.0) += w;
            }
        }
        for (t, map) in targets.iter_mut().zip(per_cell) {
            t.cells = map.into_iter().filter(|&(_, w)| w > 0.0).collect();
        }
        let mut occupied: Vec<usize> = targets
            .iter()
            .flat_map(|t| t.first_bin..t.first_bin + t.profile.len())
            .collect();
        occupied.sort_unstable();
        occupied.dedup();
        let mut seeing_cells: Vec<u32> = targets
            .iter()
            .flat_map(|t| t.cells.iter().map(|&(c, _)| c))
            .collect();
        seeing_cells.sort_unstable();
        seeing_cells.dedup();
        Ok(Self {
            seeing_cells,
            bins,
            targets,
            hinted,
            cells: cells.to_vec(),
            projection,
            scene: scene.clone(),
            background_per_bin: (scene.detector.dark_count_rate_hz
                + scene.detector.ambient_rate_hz)
                * bins.bin_width_s,
            saturation: scene.detector.saturation_counts_per_bin,
            occupied,
        })
    }

    /// The time axis.
    pub fn bins(&self) -> BinSettings {
        self.bins
    }

    /// The scene the model was built for.
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// Cells that see target `t` and their detected photons per pulse when lit.
    pub fn target_cells(&self, t: usize) -> &[(u32, f64)] {
        self.targets.get(t).map_or(&[], |r| &r.cells)
    }

    /// Detected photons per pulse from each target when the cells set in `lit` (bit-packed, bit
    /// `c % 64` of word `c / 64`) are on and every other mirror is off.
    pub fn illuminate_cells(&self, lit: &[u64]) -> Illumination {
        let per_target = self
            .targets
            .iter()
            .map(|t| {
                t.cells
                    .iter()
                    .filter(|&&(c, _)| {
                        lit.get(c as usize / 64)
                            .is_some_and(|w| w >> (c % 64) & 1 == 1)
                    })
                    .map(|&(_, w)| w)
                    .sum()
            })
            .collect();
        Illumination { per_target }
    }

    /// Detected photons per pulse from each target for an arbitrary DMD frame: exact for any
    /// frame, fast when the frame lights whole hinted cells (the normal case).
    pub fn illuminate_frame(&self, frame: &DmdFrame) -> Illumination {
        let mut lit = vec![0u64; self.cells.len().div_ceil(64)];
        let mut partial = Vec::new();
        // Cells that see no target return nothing whatever their mirrors do.
        for &c in &self.seeing_cells {
            let c = c as usize;
            let set = &self.cells[c];
            let on = frame.count_on_in_set(set);
            if on == set.count() {
                lit[c / 64] |= 1 << (c % 64);
            } else if on > 0 {
                partial.push(c);
            }
        }
        let mut ill = self.illuminate_cells(&lit);
        if !partial.is_empty() {
            // A cell lit in part (an upload bug, or a frame not drawn from this layout): sum its
            // lit mirrors one by one, so the simulated light follows the mirrors exactly.
            let area = self.projection.mirror_area_mm2();
            for c in partial {
                for (r, col) in self.cells[c].mirrors() {
                    if frame.get(r, col) {
                        if let Some((t, w)) =
                            mirror_weight(&self.scene, self.projection, area, r, col)
                        {
                            ill.per_target[t] += w;
                        }
                    }
                }
            }
        }
        for (t, resp) in self.targets.iter().enumerate() {
            for &(r, col, w) in &resp.loose_mirrors {
                if frame.get(r as usize, col as usize) {
                    ill.per_target[t] += w;
                }
            }
        }
        ill
    }

    /// Whether mirror (row, col) belongs to one of the hinted cells.
    pub fn is_hinted(&self, row: usize, col: usize) -> bool {
        self.hinted.get(row, col)
    }

    /// Mean counts per bin for `pulses` pulses (signal plus background).
    pub fn mean_histogram(&self, ill: &Illumination, pulses: u32) -> Vec<f64> {
        let k = f64::from(pulses);
        let mut mean = vec![self.background_per_bin * k; self.bins.bins as usize];
        for (t, s) in self.targets.iter().zip(&ill.per_target) {
            for (i, p) in t.profile.iter().enumerate() {
                mean[t.first_bin + i] += k * s * p;
            }
        }
        mean
    }

    /// Draws one pattern's histogram for `pulses` pulses: Poisson counts in the bins a return can
    /// reach, background scattered over the rest, then the saturation limit. Returns the counts
    /// and whether any bin saturated.
    pub fn sample_histogram<R: Rng + ?Sized>(
        &self,
        ill: &Illumination,
        pulses: u32,
        rng: &mut R,
    ) -> (Vec<u32>, bool) {
        let k = f64::from(pulses);
        let nbins = self.bins.bins as usize;
        let mut counts = vec![0u64; nbins];
        let bg = self.background_per_bin * k;
        // Signal bins: the sum of independent Poisson processes is Poisson with the summed mean.
        let mut mean_occ = vec![bg; self.occupied.len()];
        for (t, s) in self.targets.iter().zip(&ill.per_target) {
            if *s <= 0.0 {
                continue;
            }
            for (i, p) in t.profile.iter().enumerate() {
                let b = t.first_bin + i;
                if let Ok(j) = self.occupied.binary_search(&b) {
                    mean_occ[j] += k * s * p;
                }
            }
        }
        for (&b, &m) in self.occupied.iter().zip(&mean_occ) {
            counts[b] = poisson(m, rng);
        }
        // Background in the empty bins: drawn as one total, then scattered, so its cost follows
        // the counts, not the bins; with heavy background drawing per bin is cheaper.
        let empty = nbins - self.occupied.len();
        if bg > 0.0 && empty > 0 {
            let total_mean = bg * empty as f64;
            if total_mean < empty as f64 {
                let total = poisson(total_mean, rng);
                for _ in 0..total {
                    let mut idx = rng.random_range(0..empty);
                    // Map the idx-th empty bin to its bin number by skipping occupied bins.
                    for &b in &self.occupied {
                        if b <= idx {
                            idx += 1;
                        } else {
                            break;
                        }
                    }
                    counts[idx] += 1;
                }
            } else {
                let mut occ = self.occupied.iter().peekable();
                for (b, c) in counts.iter_mut().enumerate() {
                    if occ.peek() == Some(&&b) {
                        occ.next();
                        continue;
                    }
                    *c = poisson(bg, rng);
                }
            }
        }
        let cap = u64::from(self.saturation);
        let mut saturated = false;
        let out = counts
            .into_iter()
            .map(|c| {
                if c >= cap {
                    saturated = true;
                    self.saturation
                } else {
                    c as u32
                }
            })
            .collect();
        (out, saturated)
    }

    /// Bins a return can reach (ascending).
    pub fn occupied_bins(&self) -> &[usize] {
        &self.occupied
    }
}

fn poisson<R: Rng + ?Sized>(mean: f64, rng: &mut R) -> u64 {
    if mean.is_nan() || mean <= 0.0 || !mean.is_finite() {
        return 0;
    }
    match Poisson::new(mean) {
        Ok(d) => {
            let v: f64 = d.sample(rng);
            v as u64
        }
        // Beyond the sampler's range the normal approximation is exact to many digits.
        Err(_) => {
            let z: f64 = rand_distr::StandardNormal.sample(rng);
            (mean + z * mean.sqrt()).max(0.0) as u64
        }
    }
}

/// Detected photons per pulse of one mirror, and which target returns them.
fn mirror_weight(
    scene: &Scene,
    projection: Projection,
    area: f64,
    row: usize,
    col: usize,
) -> Option<(usize, f64)> {
    let (x, y) = projection.mirror_center_mm(row, col);
    let (t, rho) = visible_target_at(&scene.targets, x, y)?;
    let w = detected_per_mm2(scene, x.hypot(y), scene.targets[t].distance_m) * area * rho;
    Some((t, w))
}

/// Every mirror that sees a target: (row, col, target, detected photons per pulse). Only the
/// mirrors inside some target's bounding box are visited.
fn mirror_weights(
    scene: &Scene,
    projection: Projection,
    area: f64,
) -> Vec<(usize, usize, usize, f64)> {
    let mut out = Vec::new();
    let mut visited = std::collections::HashSet::new();
    for t in &scene.targets {
        let bb = t.bounding_box_mm();
        let m = projection.mm_per_mirror;
        let col_lo = ((bb[0] / m + DMD_COLS as f64 / 2.0 - 0.5).floor().max(0.0)) as usize;
        let col_hi =
            ((bb[2] / m + DMD_COLS as f64 / 2.0 + 0.5).ceil().max(0.0) as usize).min(DMD_COLS);
        let row_lo = ((DMD_ROWS as f64 / 2.0 - bb[3] / m - 0.5).floor().max(0.0)) as usize;
        let row_hi =
            ((DMD_ROWS as f64 / 2.0 - bb[1] / m + 0.5).ceil().max(0.0) as usize).min(DMD_ROWS);
        for r in row_lo..row_hi {
            for c in col_lo..col_hi {
                if !visited.insert((r, c)) {
                    continue;
                }
                if let Some((ti, w)) = mirror_weight(scene, projection, area, r, c) {
                    out.push((r, c, ti, w));
                }
            }
        }
    }
    out.sort_unstable_by_key(|&(r, c, _, _)| (r, c));
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn paper_distances_make_diffraction_negligible() {
        let w = beam_radius_mm(25.0, 1550e-9, 9.0);
        assert!((w - 25.0).abs() / 25.0 < 1e-4);
        // At the Rayleigh range the radius grows by sqrt(2).
        let zr = PI * 0.025f64.powi(2) / 1550e-9;
        assert!((beam_radius_mm(25.0, 1550e-9, zr) / 25.0 - 2f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn beam_density_integrates_to_one() {
        let w = 25.0;
        let dr = 0.01;
        let total: f64 = (0..20_000)
            .map(|i| (i as f64 + 0.5) * dr)
            .map(|r| beam_density_per_mm2(r, w) * 2.0 * PI * r * dr)
            .sum();
        assert!((total - 1.0).abs() < 1e-6, "{total}");
    }

    #[test]
    fn photon_count_of_the_paper_pulse() {
        let n = photons_per_pulse(1e-9, 1550e-9);
        assert!((n - 7.803e9).abs() / n < 1e-3, "{n}");
    }

    #[test]
    fn gaussian_fractions_sum_to_one() {
        let s: f64 = (-100..100)
            .map(|i| gaussian_fraction(0.0, 1.0, i as f64 * 0.1, (i + 1) as f64 * 0.1))
            .sum();
        assert!((s - 1.0).abs() < 1e-12);
    }

    #[test]
    fn poisson_handles_edge_means() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        assert_eq!(poisson(0.0, &mut rng), 0);
        assert_eq!(poisson(f64::NAN, &mut rng), 0);
        let big = poisson(1e9, &mut rng) as f64;
        assert!((big - 1e9).abs() < 1e6);
    }
}

#[cfg(test)]
mod cost_tests {
    use super::*;

    fn block(r0: u16, c0: u16, n: u16) -> MirrorSet {
        let mut s = MirrorSet::new();
        for r in r0..r0 + n {
            for c in c0..c0 + n {
                s.push_mirror(r, c);
            }
        }
        s
    }

    #[test]
    fn the_model_keeps_only_what_the_scene_needs() {
        let scene = Scene::builtin("pentagram").expect("scene");
        let p = Projection::fit_field(25.0);
        let cells = vec![block(374, 502, 20), block(0, 0, 20), block(700, 1000, 20)];
        let small = BinSettings {
            bin_width_s: 100e-12,
            bins: 1024,
            offset_s: 0.0,
        };
        let large = BinSettings {
            bin_width_s: 100e-12,
            bins: 65536,
            offset_s: 0.0,
        };
        let a = ForwardModel::new(&scene, p, &cells, small).expect("model");
        let b = ForwardModel::new(&scene, p, &cells, large).expect("model");
        // More empty bins add no modelled bin; cells that see nothing are not in the sums.
        assert_eq!(a.occupied_bins(), b.occupied_bins());
        assert!(a.occupied_bins().len() < 200);
        assert_eq!(a.target_cells(0).len(), 1);
        assert_eq!(a.target_cells(0)[0].0, 0);
        let lit = [0b111u64];
        let mean = a.mean_histogram(&a.illuminate_cells(&lit), 1);
        let signal: f64 = mean.iter().sum::<f64>() - a.background_per_bin * 1024.0;
        assert!((signal - a.target_cells(0)[0].1).abs() < 1e-6 * signal);
    }

    #[test]
    fn a_return_outside_the_window_is_refused() {
        let scene = Scene::builtin("paper").expect("scene");
        let p = Projection::fit_field(40.0);
        let short = BinSettings {
            bin_width_s: 100e-12,
            bins: 500,
            offset_s: 0.0,
        };
        let err = ForwardModel::new(&scene, p, &[], short).expect_err("9 m is beyond 50 ns");
        assert_eq!(err.kind(), "outside-window");
    }
}
