//! Reconstruction: depth slices from the pattern-summed histogram, then per slice the paper's
//! correlation (Eqs. 15/16), differential GI, or a least-squares solve (CGLS on the cells, or
//! TV-regularised on a grid; see [`super::solvers`]), flat-fielded into reflectivity estimates.
//!
//! The paper writes `G = <B R> - <B><R>`; computed that way from running sums, a bucket with a
//! large pedestal loses every digit of its small modulation. Here the bucket is centred first
//! (two passes, f64), and `G(c) = (1/M) sum_m (B_m - <B>) x_mc`, which is the same quantity
//! without the cancellation. A bucket that does not vary gives an empty slice, flagged, never NaN.

use super::layout::Layout;
use super::patterns::PatternSet;
use super::solvers::{cgls, tv, CellGrid, CellProblem, CglsOptions, SolveDiagnostics, TvOptions};
use r3dcgi_drivers::BinSettings;
use r3dcgi_sim::physics::{
    beam_radius_mm, detected_per_mm2, gaussian_fraction, return_sigma_s, SPEED_OF_LIGHT_M_S,
};
use r3dcgi_sim::Scene;
use serde::{Deserialize, Serialize};

/// Reconstruction methods.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// The paper's correlation GI (Eqs. 15/16), centred.
    #[default]
    Gi,
    /// Differential GI: removes the part of the bucket explained by each pattern's total power.
    Dgi,
    /// Least squares on the cells with a free background offset, by CGLS stopped at the Poisson
    /// noise level.
    Cgls,
    /// Total-variation-regularised least squares on a Cartesian grid behind the cells (FISTA),
    /// weight set from the noise level.
    Tv,
}

impl Method {
    /// Every method, in the order help texts list them.
    pub const ALL: [Method; 4] = [Method::Gi, Method::Dgi, Method::Cgls, Method::Tv];

    /// Name as used on the command line and in JSON.
    pub fn as_str(self) -> &'static str {
        match self {
            Method::Gi => "gi",
            Method::Dgi => "dgi",
            Method::Cgls => "cgls",
            Method::Tv => "tv",
        }
    }
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Method::ALL
            .into_iter()
            .find(|m| m.as_str() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Method::ALL.iter().map(|m| m.as_str()).collect();
                format!("unknown method `{s}`; use one of {}", names.join(", "))
            })
    }
}

/// M histograms of `bins` counts each, pattern-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HistogramSet {
    /// Bins per histogram.
    pub bins: usize,
    /// Counts, `M x bins`.
    pub counts: Vec<u32>,
    /// Patterns the detector flagged as saturated (empty: none flagged). A flagged pattern's
    /// counts are a lower bound somewhere, so every slice drops it.
    pub saturated: Vec<bool>,
}

impl HistogramSet {
    /// Number of histograms.
    pub fn len(&self) -> usize {
        self.counts.len().checked_div(self.bins).unwrap_or(0)
    }

    /// Whether there is no histogram.
    pub fn is_empty(&self) -> bool {
        self.counts.is_empty()
    }

    /// Histogram of pattern `m`.
    pub fn row(&self, m: usize) -> &[u32] {
        &self.counts[m * self.bins..(m + 1) * self.bins]
    }
}

/// A depth slice found in the summed histogram.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SliceWindow {
    /// First bin of the slice.
    pub first_bin: usize,
    /// One past the last bin.
    pub end_bin: usize,
    /// Sub-bin centroid of the return, seconds after the pulse.
    pub centroid_s: f64,
    /// Depth `c t / 2` at the centroid, metres.
    pub depth_m: f64,
    /// Background per bin per pattern (the noise floor), counts.
    pub floor_per_bin: f64,
}

/// Finds depth slices in the pattern-summed histogram. A slice is a peak that stands clearly
/// above the noise floor (median + 6 Poisson sigmas) and is separated from any higher peak by a
/// valley below half its height; its window runs to the valleys between neighbouring peaks (or to
/// where the signal sinks into the floor), at most `4 sigma_s` either side of the peak.
pub fn detect_slices(
    histograms: &HistogramSet,
    bins: BinSettings,
    sigma_s: f64,
    max_slices: usize,
) -> Vec<SliceWindow> {
    let m = histograms.len();
    let nb = histograms.bins;
    if m == 0 || nb == 0 {
        return Vec::new();
    }
    let mut total = vec![0f64; nb];
    for i in 0..m {
        for (t, &c) in total.iter_mut().zip(histograms.row(i)) {
            *t += f64::from(c);
        }
    }
    let mut sorted = total.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[nb / 2];
    let threshold = median + 6.0 * (median + 1.0).sqrt();
    // Smooth over about one sigma so Poisson wiggles on a peak's flank are not taken for peaks.
    let half = ((sigma_s / bins.bin_width_s) / 2.0)
        .round()
        .clamp(0.0, 64.0) as usize;
    let smooth: Vec<f64> = (0..nb)
        .map(|b| {
            let lo = b.saturating_sub(half);
            let hi = (b + half + 1).min(nb);
            total[lo..hi].iter().sum::<f64>() / (hi - lo) as f64
        })
        .collect();
    let mut peaks: Vec<usize> = (0..nb)
        .filter(|&b| {
            smooth[b] > threshold
                && (b == 0 || smooth[b] > smooth[b - 1])
                && (b + 1 == nb || smooth[b] >= smooth[b + 1])
        })
        .collect();
    peaks.sort_by(|&a, &b| smooth[b].total_cmp(&smooth[a]));
    let mut accepted: Vec<usize> = Vec::new();
    for p in peaks {
        let distinct = accepted.iter().all(|&q| {
            let (lo, hi) = if p < q { (p, q) } else { (q, p) };
            let valley = smooth[lo..=hi]
                .iter()
                .copied()
                .fold(f64::INFINITY, f64::min);
            valley < 0.5 * smooth[p].min(smooth[q])
        });
        if distinct {
            accepted.push(p);
            if accepted.len() == max_slices {
                break;
            }
        }
    }
    accepted.sort_unstable();
    let reach = ((4.0 * sigma_s / bins.bin_width_s).ceil() as usize).max(1);
    let valley_between = |a: usize, b: usize| {
        (a..=b)
            .min_by(|&x, &y| smooth[x].total_cmp(&smooth[y]))
            .unwrap_or(a)
    };
    accepted
        .iter()
        .enumerate()
        .map(|(i, &p)| {
            let mut first = if i > 0 {
                valley_between(accepted[i - 1], p) + 1
            } else {
                0
            };
            let mut end = if i + 1 < accepted.len() {
                valley_between(p, accepted[i + 1])
            } else {
                nb
            };
            first = first.max(p.saturating_sub(reach));
            end = end.min(p + reach + 1);
            // Trim bins where the signal has sunk into the floor.
            while first < p && smooth[first] <= threshold {
                first += 1;
            }
            while end > p + 1 && smooth[end - 1] <= threshold {
                end -= 1;
            }
            let (mut w, mut wt) = (0.0, 0.0);
            for (b, &t) in total.iter().enumerate().take(end).skip(first) {
                let excess = (t - median).max(0.0);
                w += excess;
                wt += excess * bins.bin_center_s(b);
            }
            let centroid_s = if w > 0.0 {
                wt / w
            } else {
                bins.bin_center_s(p)
            };
            SliceWindow {
                first_bin: first,
                end_bin: end,
                centroid_s,
                depth_m: SPEED_OF_LIGHT_M_S * centroid_s / 2.0,
                floor_per_bin: median / m as f64,
            }
        })
        .collect()
}

/// Detected photons per pulse per unit reflectivity of each cell when fully lit, at `depth_m`:
/// the flat field (beam profile, cell area, return and efficiency) that turns a correlation into
/// a reflectivity estimate.
pub fn flat_field(layout: &Layout, scene: &Scene, depth_m: f64) -> Vec<f64> {
    let proj = layout.projection();
    let area = proj.mirror_area_mm2();
    // Everything but the beam's Gaussian is the same for every mirror at this depth; hoisting it
    // leaves one exponential per mirror.
    let w = beam_radius_mm(scene.laser.waist_mm, scene.laser.wavelength_m, depth_m);
    let on_axis = detected_per_mm2(scene, 0.0, depth_m) * area;
    let k = -2.0 / (w * w);
    layout
        .cells()
        .iter()
        .map(|cell| {
            let sum: f64 = cell
                .mirrors
                .mirrors()
                .map(|(r, c)| {
                    let (x, y) = proj.mirror_center_mm(r, c);
                    (k * (x * x + y * y)).exp()
                })
                .sum();
            sum * on_axis
        })
        .collect()
}

/// The reconstruction of one slice.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SliceResult {
    /// Where the slice is in time and depth.
    pub window: SliceWindow,
    /// Reflectivity estimate per cell (zeros when empty).
    pub cells: Vec<f64>,
    /// Whether the slice carries no image, and why.
    pub empty_reason: Option<String>,
    /// Patterns used (those not saturated inside the slice).
    pub patterns_used: usize,
    /// Patterns dropped because the detector saturated inside the slice.
    pub patterns_saturated: usize,
    /// Cells never modulated by the used patterns (lit in all or none); their estimate is 0,
    /// except for `tv`, which fills them from their neighbours on the grid.
    pub unmodulated_cells: usize,
    /// For the iterative methods: iterations, final residual and why they stopped.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub solver: Option<SolveDiagnostics>,
}

/// What a reconstruction needs beyond the data.
#[derive(Debug, Clone)]
pub struct ReconSettings<'a> {
    /// The layout the patterns are on.
    pub layout: &'a Layout,
    /// The instrument (laser, receiver, detector) for the flat field; targets are not used.
    pub scene: &'a Scene,
    /// The time axis of the histograms.
    pub bins: BinSettings,
    /// Laser pulses per pattern.
    pub pulses_per_pattern: u32,
    /// A count at or above which a bin is saturated, if known.
    pub saturation_counts: Option<u32>,
    /// The method.
    pub method: Method,
    /// Most slices to report.
    pub max_slices: usize,
}

/// Reconstructs every slice found in `histograms`.
pub fn reconstruct(
    settings: &ReconSettings<'_>,
    patterns: &PatternSet,
    histograms: &HistogramSet,
) -> Vec<SliceResult> {
    let m = patterns.len().min(histograms.len());
    let sigma = return_sigma_s(settings.scene);
    let windows = detect_slices(histograms, settings.bins, sigma, settings.max_slices);
    // The grid map depends on the layout only: one for all slices.
    let grid = (settings.method == Method::Tv && !windows.is_empty())
        .then(|| CellGrid::new(settings.layout, CellGrid::default_side(settings.layout)));
    windows
        .into_iter()
        .map(|w| {
            let ff = flat_field(settings.layout, settings.scene, w.depth_m);
            let a = settings.bins.offset_s + w.first_bin as f64 * settings.bins.bin_width_s;
            let b = settings.bins.offset_s + w.end_bin as f64 * settings.bins.bin_width_s;
            let fraction = gaussian_fraction(w.centroid_s, sigma, a, b).max(1e-12);
            reconstruct_slice(
                settings,
                patterns,
                histograms,
                m,
                w,
                &ff,
                fraction,
                grid.as_ref(),
            )
        })
        .collect()
}

#[allow(clippy::too_many_arguments)]
fn reconstruct_slice(
    settings: &ReconSettings<'_>,
    patterns: &PatternSet,
    histograms: &HistogramSet,
    m: usize,
    window: SliceWindow,
    flat: &[f64],
    fraction: f64,
    grid: Option<&CellGrid>,
) -> SliceResult {
    let n = patterns.cells();
    let mut used = Vec::with_capacity(m);
    let mut bucket = Vec::with_capacity(m);
    let mut saturated = 0;
    for i in 0..m {
        let row = &histograms.row(i)[window.first_bin..window.end_bin];
        let flagged = histograms.saturated.get(i).copied().unwrap_or(false);
        if flagged
            || settings
                .saturation_counts
                .is_some_and(|cap| row.iter().any(|&c| c >= cap))
        {
            saturated += 1;
            continue;
        }
        used.push(i);
        bucket.push(row.iter().map(|&c| f64::from(c)).sum::<f64>());
    }
    let empty = |reason: String, unmod: usize| SliceResult {
        window: window.clone(),
        cells: vec![0.0; n],
        empty_reason: Some(reason),
        patterns_used: used.len(),
        patterns_saturated: saturated,
        unmodulated_cells: unmod,
        solver: None,
    };
    if used.len() < 2 {
        let why = if saturated > 0 {
            format!("the detector saturated in {saturated} of {m} patterns inside this slice; fewer than 2 usable patterns remain")
        } else {
            format!("{} pattern(s): a correlation needs at least 2", used.len())
        };
        return empty(why, n);
    }
    let mf = used.len() as f64;
    let mean_b = bucket.iter().sum::<f64>() / mf;
    let centred: Vec<f64> = bucket.iter().map(|b| b - mean_b).collect();
    let var_b = centred.iter().map(|b| b * b).sum::<f64>() / mf;
    if var_b.is_nan() || var_b <= 0.0 || var_b.sqrt() <= 1e-13 * mean_b.abs() {
        return empty(
            "the bucket does not vary across patterns: no image in this slice".into(),
            0,
        );
    }
    // One pass over the lit bits: per cell, how often it is lit and the centred-bucket sum.
    let mut lit = vec![0u32; n];
    let mut g = vec![0f64; n];
    let mut power = vec![0f64; used.len()];
    for (k, &i) in used.iter().enumerate() {
        let b = centred[k];
        let mut s = 0.0;
        for_each_lit(patterns.pattern(i), n, |c| {
            lit[c] += 1;
            g[c] += b;
            s += flat[c];
        });
        power[k] = s;
    }
    let mean_x: Vec<f64> = lit.iter().map(|&l| f64::from(l) / mf).collect();
    let unmodulated = lit
        .iter()
        .filter(|&&l| l == 0 || l as usize == used.len())
        .count();
    if unmodulated == n {
        return empty(
            "the patterns do not vary: every cell is lit in all or in none of them".into(),
            unmodulated,
        );
    }
    let k = f64::from(settings.pulses_per_pattern) * fraction;
    let mut out = vec![0f64; n];
    let mut solver = None;
    match settings.method {
        Method::Gi => {
            for c in 0..n {
                let var_c = mean_x[c] * (1.0 - mean_x[c]);
                if var_c > 0.0 && flat[c] > 0.0 {
                    out[c] = g[c] / mf / (var_c * flat[c] * k);
                }
            }
        }
        Method::Dgi => {
            let mean_s = power.iter().sum::<f64>() / mf;
            let mut cov_s = vec![0f64; n];
            for (kk, &i) in used.iter().enumerate() {
                let s = power[kk] - mean_s;
                for_each_lit(patterns.pattern(i), n, |c| cov_s[c] += s);
            }
            let signal = (mean_b
                - window.floor_per_bin * (window.end_bin - window.first_bin) as f64)
                .max(0.0);
            let ratio = if mean_s > 0.0 { signal / mean_s } else { 0.0 };
            let mean_rho = ratio / k;
            for c in 0..n {
                let var_c = mean_x[c] * (1.0 - mean_x[c]);
                if var_c > 0.0 && flat[c] > 0.0 {
                    let gd = (g[c] - ratio * cov_s[c]) / mf;
                    out[c] = gd / (var_c * flat[c] * k) + mean_rho;
                }
            }
        }
        Method::Cgls | Method::Tv => {
            let problem = CellProblem::new(patterns, &used, &bucket, flat, k);
            let solution = if settings.method == Method::Cgls {
                cgls(&problem, &CglsOptions::default())
            } else {
                let own;
                let grid = match grid {
                    Some(g) => g,
                    None => {
                        own =
                            CellGrid::new(settings.layout, CellGrid::default_side(settings.layout));
                        &own
                    }
                };
                tv(&problem, grid, &TvOptions::default())
            };
            if solution.cells.len() == n {
                out = solution.cells;
            }
            solver = Some(solution.diagnostics);
        }
    }
    SliceResult {
        window,
        cells: out,
        empty_reason: None,
        patterns_used: used.len(),
        patterns_saturated: saturated,
        unmodulated_cells: unmodulated,
        solver,
    }
}

/// Calls `f` with the index of every set bit among the first `n` bits of `words`.
#[inline]
pub fn for_each_lit(words: &[u64], n: usize, mut f: impl FnMut(usize)) {
    for (wi, &w) in words.iter().enumerate() {
        let mut w = w;
        while w != 0 {
            let c = wi * 64 + w.trailing_zeros() as usize;
            if c < n {
                f(c);
            }
            w &= w - 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::layout::LayoutSpec;

    fn bins(n: u32) -> BinSettings {
        BinSettings {
            bin_width_s: 1e-10,
            bins: n,
            offset_s: 0.0,
        }
    }

    /// Synthetic data: one slice at bins 40..44, bucket = pedestal + gain * sum_c x_c rho_c.
    fn synthetic(
        layout: &Layout,
        rho: &[f64],
        m: usize,
        pedestal: f64,
        gain: f64,
    ) -> (PatternSet, HistogramSet) {
        let p = PatternSet::bernoulli(11, m, layout.len());
        let nb = 100;
        let mut counts = vec![0u32; m * nb];
        for i in 0..m {
            let mut s = 0.0;
            for_each_lit(p.pattern(i), layout.len(), |c| s += rho[c]);
            let b = pedestal + gain * s;
            // Spread over 4 bins, exactly (b is chosen integral by the callers' scales).
            let per = (b / 4.0).round() as u32;
            for k in 40..44 {
                counts[i * nb + k] = per;
            }
        }
        (
            p,
            HistogramSet {
                bins: nb,
                counts,
                saturated: Vec::new(),
            },
        )
    }

    #[test]
    fn centred_correlation_survives_a_huge_pedestal() {
        let layout = LayoutSpec::cartesian(8, 8, 25.0).build().expect("layout");
        let rho: Vec<f64> = (0..64)
            .map(|c| if (c % 8) < 4 { 1.0 } else { 0.0 })
            .collect();
        // 1e9 counts of pedestal, modulation of 4e3 counts per lit cell: 1e-6 relative per cell.
        let (p, h) = synthetic(&layout, &rho, 4000, 1e9, 4000.0);
        let windows = detect_slices(&h, bins(100), 1e-10, 4);
        assert_eq!(windows.len(), 1);
        let w = windows[0].clone();
        let flat = vec![1.0; 64];
        let scene = Scene::builtin("pentagram").expect("scene");
        let settings = ReconSettings {
            layout: &layout,
            scene: &scene,
            bins: bins(100),
            pulses_per_pattern: 1,
            saturation_counts: None,
            method: Method::Gi,
            max_slices: 4,
        };
        let r = reconstruct_slice(&settings, &p, &h, 4000, w, &flat, 1.0, None);
        assert!(r.empty_reason.is_none());
        let m = super::super::metrics::image_metrics(&r.cells, &rho);
        assert!(m.snr_db.expect("truth") > 10.0, "{m:?}");
        assert!(r.cells.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn the_iterative_methods_survive_a_huge_pedestal_too() {
        let layout = LayoutSpec::cartesian(8, 8, 25.0).build().expect("layout");
        let rho: Vec<f64> = (0..64)
            .map(|c| if (c % 8) < 4 { 1.0 } else { 0.0 })
            .collect();
        let (p, h) = synthetic(&layout, &rho, 4000, 1e9, 4000.0);
        let w = detect_slices(&h, bins(100), 1e-10, 4)[0].clone();
        let scene = Scene::builtin("pentagram").expect("scene");
        for method in [Method::Cgls, Method::Tv] {
            let settings = ReconSettings {
                layout: &layout,
                scene: &scene,
                bins: bins(100),
                pulses_per_pattern: 1,
                saturation_counts: None,
                method,
                max_slices: 4,
            };
            let r = reconstruct_slice(&settings, &p, &h, 4000, w.clone(), &[1.0; 64], 1.0, None);
            assert!(r.empty_reason.is_none());
            assert!(r.cells.iter().all(|v| v.is_finite()));
            let m = super::super::metrics::image_metrics(&r.cells, &rho);
            assert!(m.snr_db.expect("truth") > 10.0, "{method:?}: {m:?}");
        }
    }

    #[test]
    fn identical_patterns_and_constant_buckets_give_flagged_empty_slices() {
        let layout = LayoutSpec::cartesian(4, 4, 25.0).build().expect("layout");
        let scene = Scene::builtin("pentagram").expect("scene");
        let settings = ReconSettings {
            layout: &layout,
            scene: &scene,
            bins: bins(100),
            pulses_per_pattern: 1,
            saturation_counts: None,
            method: Method::Dgi,
            max_slices: 4,
        };
        let mut p = PatternSet::new(16);
        for _ in 0..10 {
            p.push_words(&[0b1010_1010]);
        }
        let mut counts = vec![0u32; 10 * 100];
        for i in 0..10 {
            counts[i * 100 + 50] = 1000 + i as u32;
        }
        let h = HistogramSet {
            bins: 100,
            counts,
            saturated: Vec::new(),
        };
        for method in Method::ALL {
            let settings = ReconSettings {
                method,
                ..settings.clone()
            };
            let r = reconstruct(&settings, &p, &h);
            assert_eq!(r.len(), 1);
            assert!(r[0]
                .empty_reason
                .as_deref()
                .is_some_and(|s| s.contains("patterns do not vary")));
            assert!(r[0].cells.iter().all(|v| *v == 0.0));
            assert!(r[0].solver.is_none());
        }
        let h = HistogramSet {
            bins: 100,
            counts: (0..1000)
                .map(|i| if i % 100 == 50 { 500 } else { 0 })
                .collect(),
            saturated: Vec::new(),
        };
        for method in Method::ALL {
            let settings = ReconSettings {
                method,
                ..settings.clone()
            };
            let r = reconstruct(&settings, &PatternSet::bernoulli(1, 10, 16), &h);
            assert!(r[0]
                .empty_reason
                .as_deref()
                .is_some_and(|s| s.contains("does not vary")));
        }
    }

    #[test]
    fn no_return_means_no_slice() {
        let h = HistogramSet {
            bins: 50,
            counts: vec![0; 500],
            saturated: Vec::new(),
        };
        assert!(detect_slices(&h, bins(50), 1e-10, 4).is_empty());
        let h = HistogramSet {
            bins: 50,
            counts: vec![],
            saturated: Vec::new(),
        };
        assert!(detect_slices(&h, bins(50), 1e-10, 4).is_empty());
    }
}
