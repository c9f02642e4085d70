//! The physics of one measurement: pulse, beam, Lambertian return and the time-resolved bucket
//! detector (the corrected forms of the paper's Eqs. 2-7 and 9-14).
//!
//! "Model only what a scene needs": everything that depends on the scene and the layout alone is
//! computed once in [`ForwardModel::new`] — per target, the detected photons per pulse of every
//! cell that sees it, and the fraction of the pulse that falls into each time bin it can reach.
//! One pattern then costs a sparse sum over the lit cells that see a target plus one draw per
//! detected count: each target's counts and the background are drawn as Poisson totals and
//! scattered over their bins, so bins no return reaches cost nothing unless background lands there.

use crate::scene::{Scene, Target};
use r3dcgi_drivers::{BinSettings, DmdFrame, MirrorSet, Projection, DMD_COLS, DMD_ROWS};
use r3dcgi_instrument::Instrument;
use rand::Rng;
use rand_distr::{Distribution, Poisson};

/// The nominal optics live in the instrument crate (the reconstruction's nominal flat field
/// uses them too, and the imaging core must not depend on the simulator); re-exported so
/// simulator code reads them where it always did.
pub use r3dcgi_instrument::optics::{
    beam_density_per_mm2, beam_radius_mm, gaussian_fraction, lambertian_return, photons_per_pulse,
    round_trip_s, PLANCK_J_S, SPEED_OF_LIGHT_M_S,
};

/// Half-width of the part of a Gaussian return that is modelled, in standard deviations; the
/// tails beyond hold under 1e-9 of the pulse.
pub const PROFILE_HALF_WIDTH_SIGMAS: f64 = 6.0;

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
    /// Sum of `profile`: the fraction of the pulse modelled.
    profile_sum: f64,
    /// Draws a bin of the profile (an index into `profile`) with probability proportional to
    /// its fraction.
    split: AliasTable,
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
    /// The true instrument: what generates the data (the reconstruction may assume another).
    instrument: Instrument,
    background_per_bin: f64,
    saturation: u32,
    /// Bins any return can reach, ascending.
    occupied: Vec<usize>,
    /// Hinted cells that see some target: the only ones a frame needs to be checked at.
    seeing_cells: Vec<u32>,
}

impl ForwardModel {
    /// Precomputes the response of `scene`'s targets seen through the *true* `instrument` for
    /// cells `cells` (the mirror sets of the layout the DMD will show; a hint that makes the
    /// per-pattern cost proportional to cells, not mirrors) under `projection`, on the time
    /// axis `bins`. The scene's own instrument section is not used here: callers choose which
    /// instrument is true.
    pub fn new(
        scene: &Scene,
        instrument: &Instrument,
        projection: Projection,
        cells: &[MirrorSet],
        bins: BinSettings,
    ) -> Result<Self, PhysicsError> {
        bins.validate()
            .map_err(|e| PhysicsError::Bins(e.to_string()))?;
        let sigma = instrument.return_sigma_s();
        let mirror_area = projection.mirror_area_mm2();
        let mut targets: Vec<TargetResponse> = Vec::with_capacity(scene.targets.len());
        for (i, t) in scene.targets.iter().enumerate() {
            // Detector time: the round trip plus the detector's time-zero delay, which shifts
            // every return (and nothing else: the background is flat in time).
            let t0 = instrument.return_time_s(t.distance_m);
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
            let profile: Vec<f64> = (first..last.max(first + 1).min(bins.bins as usize))
                .map(|b| {
                    let a = bins.offset_s + b as f64 * bins.bin_width_s;
                    gaussian_fraction(t0, sigma, a, a + bins.bin_width_s)
                })
                .collect();
            let profile_sum = profile.iter().sum();
            targets.push(TargetResponse {
                cells: Vec::new(),
                first_bin: first,
                split: AliasTable::new(&profile),
                profile,
                profile_sum,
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
        for (row, col, target, w) in mirror_weights(scene, instrument, projection, mirror_area) {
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
            instrument: *instrument,
            background_per_bin: instrument.background_rate_hz() * bins.bin_width_s,
            saturation: instrument.detector.saturation_counts_per_bin,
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

    /// The true instrument the model was built with.
    pub fn instrument(&self) -> &Instrument {
        &self.instrument
    }

    /// Cells of the layout the model was built for.
    pub fn cell_count(&self) -> usize {
        self.cells.len()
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
                        if let Some((t, w)) = mirror_weight(
                            &self.scene,
                            &self.instrument,
                            self.projection,
                            area,
                            r,
                            col,
                        ) {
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

    /// Draws one pattern's histogram for `pulses` pulses: Poisson counts in every bin with the
    /// mean of [`ForwardModel::mean_histogram`], then the saturation limit. Returns the counts
    /// and whether any bin saturated.
    pub fn sample_histogram<R: Rng + ?Sized>(
        &self,
        ill: &Illumination,
        pulses: u32,
        rng: &mut R,
    ) -> (Vec<u32>, bool) {
        let mut acc = vec![0u64; self.bins.bins as usize];
        self.sample_histogram_into(ill, pulses, rng, &mut acc);
        clip_at_saturation(&acc, self.saturation)
    }

    /// Draws the counts of one burst of `pulses` pulses and adds them, unclipped, to `acc` (one
    /// entry per bin; a shorter `acc` drops the rest). Clipping the sum of a pattern's bursts at
    /// the saturation limit gives the same histogram as clipping each burst first.
    ///
    /// Every bin's count is Poisson with the mean of [`ForwardModel::mean_histogram`]; it is the
    /// sum of independent Poisson counts, one per target and one of background. Each of those
    /// is drawn as a total that is then scattered over its bins with fixed probabilities (the
    /// return profile, or uniform for background): a Poisson total split multinomially is
    /// exactly independent Poisson counts per bin, and its cost follows the counts, not the
    /// bins, so empty bins and the profiles' far tails cost nothing. A target whose return
    /// holds many counts per bin is drawn bin by bin instead, which is then cheaper.
    pub fn sample_histogram_into<R: Rng + ?Sized>(
        &self,
        ill: &Illumination,
        pulses: u32,
        rng: &mut R,
        acc: &mut [u64],
    ) {
        let k = f64::from(pulses);
        let nbins = (self.bins.bins as usize).min(acc.len());
        for (t, s) in self.targets.iter().zip(&ill.per_target) {
            let ks = k * s;
            if ks.is_nan() || ks <= 0.0 || t.profile_sum <= 0.0 {
                continue;
            }
            let total_mean = ks * t.profile_sum;
            let bins = acc.get_mut(t.first_bin..).unwrap_or_default();
            if total_mean > BIN_BY_BIN_COUNTS_PER_BIN * t.profile.len() as f64 {
                for (dst, p) in bins.iter_mut().zip(&t.profile) {
                    *dst += poisson(ks * p, rng);
                }
            } else {
                for _ in 0..poisson(total_mean, rng) {
                    if let Some(dst) = bins.get_mut(t.split.draw(rng)) {
                        *dst += 1;
                    }
                }
            }
        }
        let bg = self.background_per_bin * k;
        if bg > 0.0 && nbins > 0 {
            if bg >= BIN_BY_BIN_COUNTS_PER_BIN {
                for dst in &mut acc[..nbins] {
                    *dst += poisson(bg, rng);
                }
            } else {
                for _ in 0..poisson(bg * nbins as f64, rng) {
                    acc[rng.random_range(0..nbins)] += 1;
                }
            }
        }
    }

    /// Bins a return can reach (ascending).
    pub fn occupied_bins(&self) -> &[usize] {
        &self.occupied
    }
}

/// Mean counts per bin above which a return is drawn bin by bin rather than as a scattered
/// total: one Poisson draw per bin then costs less than one categorical draw per count.
const BIN_BY_BIN_COUNTS_PER_BIN: f64 = 4.0;

/// Walker's alias table: draws index `i` with probability `w[i] / sum(w)` in constant time (one
/// index and one coin per draw), for the fixed shapes a scene's returns have.
#[derive(Debug, Clone)]
struct AliasTable {
    /// Probability of keeping the index drawn.
    keep: Vec<f64>,
    /// The index taken otherwise.
    alias: Vec<u32>,
}

impl AliasTable {
    /// The table of non-negative weights `w` (negative and non-finite ones count as 0); an
    /// all-zero `w` draws uniformly, which callers avoid by not drawing from it.
    fn new(w: &[f64]) -> Self {
        let n = w.len();
        let clean = |x: f64| if x.is_finite() && x > 0.0 { x } else { 0.0 };
        let sum: f64 = w.iter().map(|&x| clean(x)).sum();
        let mut keep: Vec<f64> = if sum > 0.0 {
            w.iter().map(|&x| clean(x) * n as f64 / sum).collect()
        } else {
            vec![1.0; n]
        };
        let mut alias: Vec<u32> = (0..n as u32).collect();
        let (mut small, mut large): (Vec<usize>, Vec<usize>) = (0..n).partition(|&i| keep[i] < 1.0);
        while let (Some(&s), Some(&l)) = (small.last(), large.last()) {
            small.pop();
            alias[s] = l as u32;
            // The large entry gives away what fills the small one up to 1.
            keep[l] -= 1.0 - keep[s];
            if keep[l] < 1.0 {
                large.pop();
                small.push(l);
            }
        }
        // What is left is 1 up to rounding: always keep it.
        for i in small.into_iter().chain(large) {
            keep[i] = 1.0;
        }
        Self { keep, alias }
    }

    /// One index; `usize::MAX` for an empty table.
    fn draw<R: Rng + ?Sized>(&self, rng: &mut R) -> usize {
        if self.keep.is_empty() {
            return usize::MAX;
        }
        let i = rng.random_range(0..self.keep.len());
        if rng.random::<f64>() < self.keep[i] {
            i
        } else {
            self.alias[i] as usize
        }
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
    instrument: &Instrument,
    projection: Projection,
    area: f64,
    row: usize,
    col: usize,
) -> Option<(usize, f64)> {
    let (x, y) = projection.mirror_center_mm(row, col);
    let (t, rho) = visible_target_at(&scene.targets, x, y)?;
    let w = instrument.detected_per_mm2(x, y, scene.targets[t].distance_m) * area * rho;
    Some((t, w))
}

/// Every mirror that sees a target: (row, col, target, detected photons per pulse). Only the
/// mirrors inside some target's bounding box are visited.
fn mirror_weights(
    scene: &Scene,
    instrument: &Instrument,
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
                if let Some((ti, w)) = mirror_weight(scene, instrument, projection, area, r, c) {
                    out.push((r, c, ti, w));
                }
            }
        }
    }
    out.sort_unstable_by_key(|&(r, c, _, _)| (r, c));
    out
}

/// Counts as the detector reports them: every bin at or above `cap` reads `cap` (the detector's
/// counter saturates), with whether any did.
pub fn clip_at_saturation(counts: &[u64], cap: u32) -> (Vec<u32>, bool) {
    let mut saturated = false;
    let out = counts
        .iter()
        .map(|&c| {
            if c >= u64::from(cap) {
                saturated = true;
                cap
            } else {
                c as u32
            }
        })
        .collect();
    (out, saturated)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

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
    use crate::test_support::block;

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
        let a = ForwardModel::new(&scene, &Instrument::default(), p, &cells, small).expect("model");
        let b = ForwardModel::new(&scene, &Instrument::default(), p, &cells, large).expect("model");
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

    fn paper_model(bins: u32) -> ForwardModel {
        let scene = Scene::builtin("paper").expect("scene");
        let p = Projection::fit_field(40.0);
        // Four cells, one on each target of the paper scene.
        let cells = vec![
            block(207, 335, 30),
            block(207, 658, 30),
            block(530, 335, 30),
            block(530, 658, 30),
        ];
        let settings = BinSettings {
            bin_width_s: 100e-12,
            bins,
            offset_s: 0.0,
        };
        ForwardModel::new(&scene, &Instrument::default(), p, &cells, settings).expect("model")
    }

    #[test]
    fn sampled_counts_are_poisson_with_the_modelled_means() {
        use rand::SeedableRng;
        let model = paper_model(1024);
        let ill = model.illuminate_cells(&[0b1111]);
        assert!(ill.per_target.iter().all(|&s| s > 0.0), "{ill:?}");
        // Both ways of drawing a return: scattered totals (1 pulse) and bin by bin (many).
        for pulses in [1u32, 400] {
            let mean = model.mean_histogram(&ill, pulses);
            let draws = 4000usize;
            let mut sum = vec![0f64; mean.len()];
            let mut sum_sq = vec![0f64; mean.len()];
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
            let mut acc = vec![0u64; mean.len()];
            for _ in 0..draws {
                acc.fill(0);
                model.sample_histogram_into(&ill, pulses, &mut rng, &mut acc);
                for ((s, q), &c) in sum.iter_mut().zip(&mut sum_sq).zip(&acc) {
                    *s += c as f64;
                    *q += (c as f64).powi(2);
                }
            }
            // Per bin in groups of 8 bins (so each group holds enough counts): the sample mean
            // within 5 standard errors, and the variance equal to the mean (Poisson) within 10%
            // where counts are plentiful.
            for g in (0..mean.len()).step_by(8) {
                let m: f64 = mean[g..g + 8].iter().sum();
                let got: f64 = sum[g..g + 8].iter().sum::<f64>() / draws as f64;
                let se = (m / draws as f64).sqrt();
                assert!(
                    (got - m).abs() <= 5.0 * se + 1e-9,
                    "pulses {pulses}, bins {g}..: mean {got} vs {m}"
                );
            }
            for (b, &m) in mean.iter().enumerate() {
                if m * draws as f64 > 20_000.0 {
                    let got = sum[b] / draws as f64;
                    let var = sum_sq[b] / draws as f64 - got * got;
                    assert!(
                        (var / m - 1.0).abs() < 0.1,
                        "bin {b}: var {var} vs mean {m}"
                    );
                }
            }
            // The totals are Poisson too.
            let total_mean: f64 = mean.iter().sum();
            let got: f64 = sum.iter().sum::<f64>() / draws as f64;
            assert!((got - total_mean).abs() < 5.0 * (total_mean / draws as f64).sqrt());
        }
    }

    #[test]
    fn background_alone_lands_uniformly() {
        use rand::SeedableRng;
        let model = paper_model(1024);
        let dark = model.illuminate_cells(&[0]);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        // 2e4 pulses: about 0.2 counts per bin per draw, so the total is scattered.
        let pulses = 20_000;
        let per_bin = model.background_per_bin * f64::from(pulses);
        assert!(per_bin > 0.1 && per_bin < BIN_BY_BIN_COUNTS_PER_BIN);
        let mut acc = vec![0u64; 1024];
        let draws = 2000;
        for _ in 0..draws {
            model.sample_histogram_into(&dark, pulses, &mut rng, &mut acc);
        }
        let expect = per_bin * draws as f64;
        for &c in &acc {
            assert!(
                (c as f64 - expect).abs() < 5.0 * expect.sqrt(),
                "{c} vs {expect}"
            );
        }
        // A short accumulator takes what fits and nothing panics.
        let mut short = vec![0u64; 3];
        model.sample_histogram_into(&dark, pulses, &mut rng, &mut short);
    }

    #[test]
    fn the_alias_table_draws_in_proportion() {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let w = [0.5, 0.0, 3.0, 1.5, f64::NAN, 1e-3, -2.0];
        let table = AliasTable::new(&w);
        let n = 200_000;
        let mut hits = [0usize; 7];
        for _ in 0..n {
            hits[table.draw(&mut rng)] += 1;
        }
        let total = 0.5 + 3.0 + 1.5 + 1e-3;
        for (i, &x) in w.iter().enumerate() {
            let p = if x.is_finite() && x > 0.0 {
                x / total
            } else {
                0.0
            };
            let se = (p * (1.0 - p) / n as f64).sqrt();
            let got = hits[i] as f64 / n as f64;
            assert!((got - p).abs() <= 5.0 * se + 1e-12, "{i}: {got} vs {p}");
        }
        assert_eq!(AliasTable::new(&[]).draw(&mut rng), usize::MAX);
        assert!(AliasTable::new(&[0.0, 0.0]).draw(&mut rng) < 2);
    }

    #[test]
    fn saturation_clips_and_flags() {
        use rand::SeedableRng;
        let scene = Scene::builtin("pentagram").expect("scene");
        let mut instrument = Instrument::default();
        instrument.detector.saturation_counts_per_bin = 3;
        let p = Projection::fit_field(25.0);
        let cells = vec![block(374, 502, 20)];
        let bins = BinSettings {
            bin_width_s: 100e-12,
            bins: 1024,
            offset_s: 0.0,
        };
        let model = ForwardModel::new(&scene, &instrument, p, &cells, bins).expect("model");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let (counts, saturated) =
            model.sample_histogram(&model.illuminate_cells(&[1]), 100, &mut rng);
        assert!(saturated);
        assert_eq!(counts.iter().copied().max(), Some(3));
    }

    #[test]
    fn a_time_offset_shifts_every_return_and_nothing_else() {
        let scene = Scene::builtin("paper").expect("scene");
        let p = Projection::fit_field(40.0);
        let cells = vec![block(207, 335, 30), block(530, 658, 30)];
        let bins = BinSettings {
            bin_width_s: 100e-12,
            bins: 1024,
            offset_s: 0.0,
        };
        let on_time = Instrument::default();
        let late = Instrument {
            time_offset_s: 0.4e-9,
            ..on_time
        };
        let a = ForwardModel::new(&scene, &on_time, p, &cells, bins).expect("model");
        let b = ForwardModel::new(&scene, &late, p, &cells, bins).expect("model");
        let (ia, ib) = (a.illuminate_cells(&[0b11]), b.illuminate_cells(&[0b11]));
        // The same light comes back, 0.4 ns (4 bins) later; the flat background stays.
        assert_eq!(ia, ib);
        assert_eq!(a.background_per_bin, b.background_per_bin);
        let (ma, mb) = (a.mean_histogram(&ia, 50), b.mean_histogram(&ib, 50));
        let peak = ma.iter().copied().fold(0.0, f64::max);
        let bg = a.background_per_bin * 50.0;
        assert!(peak > 10.0 * bg);
        for bin in 0..1020 {
            assert!(
                (mb[bin + 4] - ma[bin]).abs() <= 1e-9 * peak,
                "bin {bin}: {} vs {}",
                mb[bin + 4],
                ma[bin]
            );
        }
        assert_eq!(mb[0], bg);
        let first = |m: &ForwardModel| m.occupied_bins()[0];
        assert_eq!(first(&b), first(&a) + 4);
    }

    #[test]
    fn an_off_axis_beam_lights_cells_around_its_own_centre() {
        let scene = Scene::from_json_str(
            r#"{"targets": [{"shape": "rectangle", "width_mm": 120, "height_mm": 120,
                "distance_m": 5, "reflectivity": 0.5}]}"#,
            std::path::Path::new("."),
            "wall",
        )
        .expect("scene");
        let p = Projection::fit_field(25.0);
        // A shift of exactly 45 mirror pitches (about 3 mm), so shifted cells sit on mirrors.
        let k = 45u16;
        let shift_mm = f64::from(k) * p.mm_per_mirror;
        let near_axis = block(374, 502, 20);
        let shifted = block(374, 502 + k, 20);
        let cells = vec![near_axis, shifted];
        let bins = BinSettings {
            bin_width_s: 100e-12,
            bins: 1024,
            offset_s: 0.0,
        };
        let centred = Instrument::default();
        let mut off = centred;
        off.laser.center_mm = [shift_mm, 0.0];
        let a = ForwardModel::new(&scene, &centred, p, &cells, bins).expect("model");
        let b = ForwardModel::new(&scene, &off, p, &cells, bins).expect("model");
        let weight = |m: &ForwardModel, c: u32| {
            m.target_cells(0)
                .iter()
                .find(|&&(i, _)| i == c)
                .map(|&(_, w)| w)
                .expect("cell sees the wall")
        };
        // The off-axis beam gives the shifted cell what the centred beam gives the central one.
        let (want, got) = (weight(&a, 0), weight(&b, 1));
        assert!((got - want).abs() <= 1e-9 * want, "{got} vs {want}");
        // And the central cell sees less of it than on axis: the shift is not lost.
        assert!(weight(&b, 0) < 0.99 * weight(&a, 0));
        assert!(weight(&a, 1) < 0.99 * weight(&b, 1));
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
        let err = ForwardModel::new(&scene, &Instrument::default(), p, &[], short)
            .expect_err("9 m is beyond 50 ns");
        assert_eq!(err.kind(), "outside-window");
    }
}
