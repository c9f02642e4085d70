//! Reconstruction: depth slices from the pattern-summed histogram, then per slice the paper's
//! correlation (Eqs. 15/16), differential GI, or a least-squares solve (CGLS on the cells, or
//! TV-regularised on a grid; see [`super::solvers`]), flat-fielded into reflectivity estimates.
//!
//! The paper writes `G = <B R> - <B><R>`; computed that way from running sums, a bucket with a
//! large pedestal loses every digit of its small modulation. Here the bucket is centred first
//! (two passes, f64), and `G(c) = (1/M) sum_m (B_m - <B>) x_mc`, which is the same quantity
//! without the cancellation. A bucket that does not vary gives an empty slice, flagged, never NaN.

use super::kernels::{
    lit_sums_counts_parallel, lit_sums_parallel, pattern_sums_parallel, LitSums, MAX_COUNT_WEIGHT,
};
use super::layout::Layout;
use super::patterns::PatternSet;
use super::response::InstrumentResponse;
use super::solvers::{cgls, tv, CellGrid, CellProblem, CglsOptions, SolveDiagnostics, TvOptions};
use r3dcgi_drivers::BinSettings;
use r3dcgi_instrument::SPEED_OF_LIGHT_M_S;
use serde::{Deserialize, Serialize};

/// The nominal flat field, kept here for callers that knew it here.
pub use super::response::flat_field;

/// Reconstruction methods.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, utoipa::ToSchema)]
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
    /// Sub-bin centroid of the return on the detector's time axis, seconds after the pulse.
    pub centroid_s: f64,
    /// Depth `c (t - t0) / 2` at the centroid, metres (`t0` the instrument's time zero).
    pub depth_m: f64,
    /// Background per bin per pattern (the noise floor) over the window, counts.
    pub floor_per_bin: f64,
}

/// What slice detection needs to know about the instrument.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SliceSearch<'a> {
    /// Standard deviation of a return in time, s (smoothing and reach).
    pub sigma_s: f64,
    /// Detector time of a return from distance zero, s.
    pub time_zero_s: f64,
    /// A measured floor per bin (counts per pattern): when given, and as long as the
    /// histograms, the threshold and the subtracted floor come from it rather than from the
    /// data's median.
    pub floor_per_bin: Option<&'a [f64]>,
}

impl<'a> SliceSearch<'a> {
    /// Returns of width `sigma_s` with time zero at 0 and the floor estimated from the data.
    pub fn new(sigma_s: f64) -> Self {
        Self {
            sigma_s,
            time_zero_s: 0.0,
            floor_per_bin: None,
        }
    }

    /// What `response` says about returns, time zero and the floor.
    pub fn from_response(response: &'a dyn InstrumentResponse) -> Self {
        Self {
            sigma_s: response.return_sigma_s(),
            time_zero_s: response.time_zero_s(),
            floor_per_bin: response.floor_per_bin(),
        }
    }
}

/// Finds depth slices in the pattern-summed histogram. A slice is a peak that stands clearly
/// above the noise floor (floor + 6 Poisson sigmas; the floor is the measured one when
/// `search` has it, else the median bin) and is separated from any higher peak by a valley
/// below half its height; its window runs to the valleys between neighbouring peaks (or to
/// where the signal sinks into the floor), at most `4 sigma_s` either side of the peak.
pub fn detect_slices(
    histograms: &HistogramSet,
    bins: BinSettings,
    search: &SliceSearch<'_>,
    max_slices: usize,
) -> Vec<SliceWindow> {
    let m = histograms.len();
    let nb = histograms.bins;
    if m == 0 || nb == 0 {
        return Vec::new();
    }
    let sigma_s = search.sigma_s;
    // Exact integer sums (they vectorise); f64 only once the pattern sum is formed.
    let mut counts = vec![0u64; nb];
    for i in 0..m {
        for (t, &c) in counts.iter_mut().zip(histograms.row(i)) {
            *t += u64::from(c);
        }
    }
    let total: Vec<f64> = counts.iter().map(|&c| c as f64).collect();
    // The floor of the pattern sum in each bin: a measured floor (per pattern) times the
    // patterns, or, without one (or with one for another time axis), the median bin.
    let floor: Vec<f64> = match search.floor_per_bin {
        Some(f) if f.len() == nb => f.iter().map(|&v| v.max(0.0) * m as f64).collect(),
        _ => {
            let mut sorted = total.clone();
            sorted.sort_by(f64::total_cmp);
            vec![sorted[nb / 2]; nb]
        }
    };
    let threshold: Vec<f64> = floor.iter().map(|&f| f + 6.0 * (f + 1.0).sqrt()).collect();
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
            smooth[b] > threshold[b]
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
            while first < p && smooth[first] <= threshold[first] {
                first += 1;
            }
            while end > p + 1 && smooth[end - 1] <= threshold[end - 1] {
                end -= 1;
            }
            let (mut w, mut wt) = (0.0, 0.0);
            for (b, &t) in total.iter().enumerate().take(end).skip(first) {
                let excess = (t - floor[b]).max(0.0);
                w += excess;
                wt += excess * bins.bin_center_s(b);
            }
            let window_floor = floor[first..end].iter().sum::<f64>() / (end - first) as f64;
            let centroid_s = if w > 0.0 {
                wt / w
            } else {
                bins.bin_center_s(p)
            };
            SliceWindow {
                first_bin: first,
                end_bin: end,
                centroid_s,
                depth_m: SPEED_OF_LIGHT_M_S * (centroid_s - search.time_zero_s) / 2.0,
                floor_per_bin: window_floor / m as f64,
            }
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
    /// What the reconstruction knows about the instrument: the flat field, the floor, the time
    /// zero and the return's shape (nominal or measured).
    pub response: &'a dyn InstrumentResponse,
    /// The time axis of the histograms.
    pub bins: BinSettings,
    /// Laser pulses per pattern.
    pub pulses_per_pattern: u32,
    /// A count at or above which a bin is saturated, if known (callers fill it from the
    /// response or the detector).
    pub saturation_counts: Option<u32>,
    /// The method.
    pub method: Method,
    /// Most slices to report.
    pub max_slices: usize,
}

/// What a frame's reconstruction needs that depends on the summed histogram, the layout and the
/// instrument but not on how the patterns correlate with the buckets: the slice windows, each
/// slice's flat field and its photon scale. An acquisition that knows its depths computes this
/// once and reuses it for every refresh.
#[derive(Debug, Clone)]
pub struct FramePlan {
    /// The slices, nearest first.
    pub slices: Vec<PlannedSlice>,
}

/// One slice of a [`FramePlan`].
#[derive(Debug, Clone)]
pub struct PlannedSlice {
    /// Where the slice is.
    pub window: SliceWindow,
    /// Detected photons per pulse per unit reflectivity of each cell at the slice's depth.
    pub flat: Vec<f64>,
    /// Pulses per pattern times the fraction of the return pulse inside the window: what turns
    /// photons per pulse into expected counts in the window.
    pub scale: f64,
}

/// Finds the slices of `histograms` and computes their flat fields and scales.
pub fn plan_frame(settings: &ReconSettings<'_>, histograms: &HistogramSet) -> FramePlan {
    let response = settings.response;
    let search = SliceSearch::from_response(response);
    let windows = detect_slices(histograms, settings.bins, &search, settings.max_slices);
    let slices = windows
        .into_iter()
        .map(|window| {
            let flat = response.flat_field(settings.layout, window.depth_m);
            let a = settings.bins.offset_s + window.first_bin as f64 * settings.bins.bin_width_s;
            let b = settings.bins.offset_s + window.end_bin as f64 * settings.bins.bin_width_s;
            let fraction = response.window_fraction(window.centroid_s, a, b).max(1e-12);
            PlannedSlice {
                window,
                flat,
                scale: f64::from(settings.pulses_per_pattern) * fraction,
            }
        })
        .collect();
    FramePlan { slices }
}

/// Reconstructs every slice found in `histograms`.
pub fn reconstruct(
    settings: &ReconSettings<'_>,
    patterns: &PatternSet,
    histograms: &HistogramSet,
) -> Vec<SliceResult> {
    let plan = plan_frame(settings, histograms);
    reconstruct_planned(settings, &plan, patterns, histograms)
}

/// One slice's data: which patterns count and their buckets.
struct SliceData {
    used: Vec<usize>,
    bucket: Vec<f64>,
    saturated: usize,
}

/// Reconstructs the slices of `plan`. The correlation methods share one pass of the grouped
/// table kernel among all slices that use the same patterns (every slice, unless the detector
/// saturated in some), with one weight vector per slice.
pub fn reconstruct_planned(
    settings: &ReconSettings<'_>,
    plan: &FramePlan,
    patterns: &PatternSet,
    histograms: &HistogramSet,
) -> Vec<SliceResult> {
    reconstruct_planned_cgls(
        settings,
        plan,
        patterns,
        histograms,
        &CglsOptions::default(),
    )
}

/// [`reconstruct_planned`] with the given options for method `cgls` (e.g. a solve to
/// convergence for a comparison with an exact least-squares solver); other methods ignore them.
pub fn reconstruct_planned_cgls(
    settings: &ReconSettings<'_>,
    plan: &FramePlan,
    patterns: &PatternSet,
    histograms: &HistogramSet,
    cgls_options: &CglsOptions,
) -> Vec<SliceResult> {
    let m = patterns.len().min(histograms.len());
    let n = patterns.cells();
    let windows: Vec<SliceWindow> = plan.slices.iter().map(|s| s.window.clone()).collect();
    let data = frame_data(settings, histograms, m, &windows);
    let mut results: Vec<Option<SliceResult>> = vec![None; plan.slices.len()];
    // Slices whose data allow an image, grouped by identical pattern lists for the kernel.
    let mut groups: Vec<Vec<usize>> = Vec::new();
    for (i, (slice, d)) in plan.slices.iter().zip(&data).enumerate() {
        if let Some(reason) = unusable(d, m) {
            results[i] = Some(empty_slice(&slice.window, n, d, reason, n));
            continue;
        }
        match groups.iter_mut().find(|g| data[g[0]].used == d.used) {
            Some(g) => g.push(i),
            None => groups.push(vec![i]),
        }
    }
    let grid = (settings.method == Method::Tv && !groups.is_empty())
        .then(|| CellGrid::new(settings.layout, CellGrid::default_side(settings.layout)));
    for group in groups {
        let solver = Solver {
            grid: grid.as_ref(),
            cgls: cgls_options,
        };
        for (i, r) in reconstruct_group(settings, plan, patterns, &data, &group, &solver) {
            results[i] = Some(r);
        }
    }
    results.into_iter().flatten().collect()
}

/// The patterns a slice uses (those not saturated inside its window, among the first `m`) and
/// their buckets: the data every method starts from.
pub fn slice_buckets(
    settings: &ReconSettings<'_>,
    histograms: &HistogramSet,
    m: usize,
    window: &SliceWindow,
) -> (Vec<usize>, Vec<f64>) {
    let m = m.min(histograms.len());
    let d = slice_data(settings, histograms, m, window);
    (d.used, d.bucket)
}

/// [`slice_buckets`] for every slice of `plan` in the single pass the reconstruction uses (for
/// benchmarks that time the stages apart).
pub fn frame_buckets(
    settings: &ReconSettings<'_>,
    plan: &FramePlan,
    histograms: &HistogramSet,
    m: usize,
) -> Vec<(Vec<usize>, Vec<f64>)> {
    let windows: Vec<SliceWindow> = plan.slices.iter().map(|s| s.window.clone()).collect();
    frame_data(settings, histograms, m.min(histograms.len()), &windows)
        .into_iter()
        .map(|d| (d.used, d.bucket))
        .collect()
}

fn slice_data(
    settings: &ReconSettings<'_>,
    histograms: &HistogramSet,
    m: usize,
    window: &SliceWindow,
) -> SliceData {
    frame_data(settings, histograms, m, std::slice::from_ref(window))
        .pop()
        .unwrap_or(SliceData {
            used: Vec::new(),
            bucket: Vec::new(),
            saturated: 0,
        })
}

/// Every slice's data in one pass over the histograms, each row read once for all windows (the
/// histograms are the largest array here, and each 1024-bin row is a page of its own, so this
/// pass waits on memory rather than arithmetic). Counts are summed exactly.
fn frame_data(
    settings: &ReconSettings<'_>,
    histograms: &HistogramSet,
    m: usize,
    windows: &[SliceWindow],
) -> Vec<SliceData> {
    let mut data: Vec<SliceData> = windows
        .iter()
        .map(|_| SliceData {
            used: Vec::with_capacity(m),
            bucket: Vec::with_capacity(m),
            saturated: 0,
        })
        .collect();
    let cap = settings.saturation_counts.unwrap_or(u32::MAX);
    let check = settings.saturation_counts.is_some();
    // With the saturation check on, a window whose every bin is below `cap` sums below
    // `cap * len`; when that fits in u32 the sum runs in 32-bit lanes (twice as many per SSE2
    // register), and a window with a bin at `cap` is dropped whatever its sum.
    let narrow = |len: usize| check && u64::from(cap) * len as u64 <= u64::from(u32::MAX);
    for i in 0..m {
        let row = histograms.row(i);
        let flagged = histograms.saturated.get(i).copied().unwrap_or(false);
        for (d, w) in data.iter_mut().zip(windows) {
            let bins = row.get(w.first_bin..w.end_bin).unwrap_or(&[]);
            // No early exit, so these vectorise; the window is in L1 after the first.
            let over = check && bins.iter().fold(false, |a, &c| a | (c >= cap));
            if flagged || over {
                d.saturated += 1;
                continue;
            }
            let sum = if narrow(bins.len()) {
                u64::from(bins.iter().fold(0u32, |a, &c| a.wrapping_add(c)))
            } else {
                bins.iter().map(|&c| u64::from(c)).sum()
            };
            d.used.push(i);
            d.bucket.push(sum as f64);
        }
    }
    data
}

/// Why a slice cannot carry an image before any correlation is computed.
fn unusable(d: &SliceData, m: usize) -> Option<String> {
    if d.used.len() < 2 {
        return Some(if d.saturated > 0 {
            format!(
                "the detector saturated in {} of {m} patterns inside this slice; fewer than 2 usable patterns remain",
                d.saturated
            )
        } else {
            format!(
                "{} pattern(s): a correlation needs at least 2",
                d.used.len()
            )
        });
    }
    let (mean, var) = mean_and_variance(&d.bucket);
    if var.is_nan() || var <= 0.0 || var.sqrt() <= 1e-13 * mean.abs() {
        return Some("the bucket does not vary across patterns: no image in this slice".into());
    }
    None
}

fn empty_slice(
    window: &SliceWindow,
    n: usize,
    d: &SliceData,
    reason: String,
    unmodulated: usize,
) -> SliceResult {
    SliceResult {
        window: window.clone(),
        cells: vec![0.0; n],
        empty_reason: Some(reason),
        patterns_used: d.used.len(),
        patterns_saturated: d.saturated,
        unmodulated_cells: unmodulated,
        solver: None,
    }
}

/// Mean and population variance, two passes (the second centred).
fn mean_and_variance(values: &[f64]) -> (f64, f64) {
    let count = values.len() as f64;
    let mean = values.iter().sum::<f64>() / count;
    let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / count;
    (mean, var)
}

fn centred(values: &[f64]) -> Vec<f64> {
    let (mean, _) = mean_and_variance(values);
    values.iter().map(|v| v - mean).collect()
}

/// `M` times the centred correlation sums `sum_m A_mc (b_m - <b>)` of integer buckets, exact:
/// the integer kernel gives `S_c = sum_m A_mc b_m` and `n_c`, and `M S_c - n_c sum_m b_m` is
/// formed in `i64` (exact, and exact again as f64 below 2^53). `None` when a bucket is not a small non-negative
/// integer (the caller then centres in f64).
fn centred_count_sums<'a>(
    patterns: &PatternSet,
    used: &[usize],
    buckets: impl Iterator<Item = &'a [f64]>,
) -> Option<LitSums> {
    let as_counts = |b: &[f64]| -> Option<Vec<u64>> {
        b.iter()
            .map(|&x| {
                (x >= 0.0 && x <= MAX_COUNT_WEIGHT as f64 && x.fract() == 0.0).then_some(x as u64)
            })
            .collect()
    };
    let counts: Vec<Vec<u64>> = buckets.map(as_counts).collect::<Option<_>>()?;
    let refs: Vec<&[u64]> = counts.iter().map(Vec::as_slice).collect();
    // With M <= 2^20 patterns every product below is under 2^52, so i64 holds it exactly and
    // converts to f64 in one instruction (i128 would need a library call per cell).
    if used.len() > 1 << 20 {
        return None;
    }
    let raw = lit_sums_counts_parallel(patterns, used, &refs).ok()??;
    let m = used.len() as i64;
    let sums = raw
        .sums
        .iter()
        .zip(&counts)
        .map(|(s, b)| {
            let total = b.iter().sum::<u64>() as i64;
            s.iter()
                .zip(&raw.lit)
                .map(|(&sc, &nc)| (m * sc as i64 - i64::from(nc) * total) as f64)
                .collect()
        })
        .collect();
    Some(LitSums { lit: raw.lit, sums })
}

/// Reconstructs the slices `group` (indices into `plan`), which all use the same patterns.
/// What the iterative methods of one frame share: the TV grid map (built once per frame) and the
/// CGLS options.
struct Solver<'a> {
    grid: Option<&'a CellGrid>,
    cgls: &'a CglsOptions,
}

fn reconstruct_group(
    settings: &ReconSettings<'_>,
    plan: &FramePlan,
    patterns: &PatternSet,
    data: &[SliceData],
    group: &[usize],
    solver_setup: &Solver<'_>,
) -> Vec<(usize, SliceResult)> {
    let n = patterns.cells();
    let used = &data[group[0]].used;
    let mf = used.len() as f64;
    let mut mean_power = Vec::new();
    let dgi = settings.method == Method::Dgi;
    // Photon-count buckets small enough for the exact integer kernel (the common case at a few
    // photons per pattern) go through it; everything else through the f64 kernel. The exact
    // path's sums are the centred numerators times M (see `centred_count_sums`).
    let exact = if settings.method == Method::Gi {
        centred_count_sums(patterns, used, group.iter().map(|&i| &data[i].bucket[..]))
    } else {
        None
    };
    let scaled_by_m = exact.is_some();
    let computed = match exact {
        Some(s) => Ok(s),
        None => {
            // Weight vectors for the f64 kernel: every slice's centred bucket, then (DGI) every
            // slice's centred pattern power under its flat field. The solvers need only the lit
            // counts from here.
            let mut weights: Vec<Vec<f64>> = if matches!(settings.method, Method::Gi | Method::Dgi)
            {
                group.iter().map(|&i| centred(&data[i].bucket)).collect()
            } else {
                Vec::new()
            };
            if dgi {
                let flats: Vec<&[f64]> = group.iter().map(|&i| &plan.slices[i].flat[..]).collect();
                let powers = pattern_sums_parallel(patterns, used, &flats).unwrap_or_default();
                for p in powers {
                    mean_power.push(p.iter().sum::<f64>() / mf);
                    weights.push(centred(&p));
                }
            }
            let refs: Vec<&[f64]> = weights.iter().map(Vec::as_slice).collect();
            lit_sums_parallel(patterns, used, &refs)
        }
    };
    let sums = match computed {
        Ok(s) => s,
        Err(e) => {
            return group
                .iter()
                .map(|&i| {
                    let reason = format!("the correlation kernel refused the data: {e}");
                    (
                        i,
                        empty_slice(&plan.slices[i].window, n, &data[i], reason, 0),
                    )
                })
                .collect();
        }
    };
    let unmodulated = sums
        .lit
        .iter()
        .filter(|&&l| l == 0 || l as usize == used.len())
        .count();
    let mean_x: Vec<f64> = sums.lit.iter().map(|&l| f64::from(l) / mf).collect();
    group
        .iter()
        .enumerate()
        .map(|(j, &i)| {
            let slice = &plan.slices[i];
            let d = &data[i];
            if unmodulated == n {
                let reason =
                    "the patterns do not vary: every cell is lit in all or in none of them";
                return (
                    i,
                    empty_slice(&slice.window, n, d, reason.into(), unmodulated),
                );
            }
            let flat = &slice.flat;
            let k = slice.scale;
            let no_sums = Vec::new();
            let g = sums.sums.get(j).unwrap_or(&no_sums);
            let mut out = vec![0f64; n];
            let mut solver = None;
            match settings.method {
                Method::Gi if g.len() == n && scaled_by_m => {
                    // g = M * centred numerator and M^2 var(x_c) = n_c (M - n_c), exactly: one
                    // division per cell.
                    for c in 0..n {
                        let lit = f64::from(sums.lit[c]);
                        let spread = lit * (mf - lit);
                        if spread > 0.0 && flat[c] > 0.0 {
                            out[c] = g[c] / (spread * flat[c] * k);
                        }
                    }
                }
                Method::Gi if g.len() == n => {
                    for c in 0..n {
                        let var_c = mean_x[c] * (1.0 - mean_x[c]);
                        if var_c > 0.0 && flat[c] > 0.0 {
                            out[c] = g[c] / mf / (var_c * flat[c] * k);
                        }
                    }
                }
                Method::Dgi if g.len() == n => {
                    let cov_s = sums.sums.get(group.len() + j).unwrap_or(&no_sums);
                    let mean_b = d.bucket.iter().sum::<f64>() / mf;
                    let mean_s = mean_power.get(j).copied().unwrap_or(0.0);
                    let window = &slice.window;
                    let signal = (mean_b
                        - window.floor_per_bin * (window.end_bin - window.first_bin) as f64)
                        .max(0.0);
                    let ratio = if mean_s > 0.0 { signal / mean_s } else { 0.0 };
                    let mean_rho = ratio / k;
                    for c in 0..n.min(cov_s.len()) {
                        let var_c = mean_x[c] * (1.0 - mean_x[c]);
                        if var_c > 0.0 && flat[c] > 0.0 {
                            let gd = (g[c] - ratio * cov_s[c]) / mf;
                            out[c] = gd / (var_c * flat[c] * k) + mean_rho;
                        }
                    }
                }
                Method::Gi | Method::Dgi => {}
                Method::Cgls | Method::Tv => {
                    let problem = CellProblem::new(patterns, used, &d.bucket, flat, k);
                    let solution = if settings.method == Method::Cgls {
                        cgls(&problem, solver_setup.cgls)
                    } else {
                        let own;
                        let grid = match solver_setup.grid {
                            Some(g) => g,
                            None => {
                                own = CellGrid::new(
                                    settings.layout,
                                    CellGrid::default_side(settings.layout),
                                );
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
            (
                i,
                SliceResult {
                    window: slice.window.clone(),
                    cells: out,
                    empty_reason: None,
                    patterns_used: used.len(),
                    patterns_saturated: d.saturated,
                    unmodulated_cells: unmodulated,
                    solver,
                },
            )
        })
        .collect()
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
    use crate::imaging::response::NominalResponse;

    /// The default instrument's nominal response: these tests give their own flat fields.
    const NOMINAL: NominalResponse = NominalResponse {
        instrument: r3dcgi_instrument::Instrument {
            laser: r3dcgi_instrument::Laser {
                pulse_energy_j: 1e-9,
                wavelength_m: 1550e-9,
                pulse_sigma_s: 1e-9,
                waist_mm: 25.0,
                center_mm: [0.0, 0.0],
            },
            receiver: r3dcgi_instrument::Receiver {
                aperture_diameter_mm: 25.4,
            },
            detector: r3dcgi_instrument::Detector {
                efficiency: 0.2,
                dark_count_rate_hz: 1000.0,
                ambient_rate_hz: 1e5,
                jitter_sigma_ps: 50.0,
                saturation_counts_per_bin: 1_000_000,
            },
            time_offset_s: 0.0,
        },
    };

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

    /// One slice reconstructed with a given window and flat field and a unit scale.
    fn planned_one(
        settings: &ReconSettings<'_>,
        patterns: &PatternSet,
        histograms: &HistogramSet,
        window: SliceWindow,
        flat: Vec<f64>,
    ) -> SliceResult {
        let plan = FramePlan {
            slices: vec![PlannedSlice {
                window,
                flat,
                scale: 1.0,
            }],
        };
        let mut results = reconstruct_planned(settings, &plan, patterns, histograms);
        assert_eq!(results.len(), 1);
        results.remove(0)
    }

    /// GI and DGI as the plain per-slice loops over lit bits: the definition the grouped,
    /// kernel-based frame path must reproduce.
    fn reference_slice(
        method: Method,
        patterns: &PatternSet,
        histograms: &HistogramSet,
        slice: &PlannedSlice,
        cap: u32,
    ) -> Vec<f64> {
        let n = patterns.cells();
        let w = &slice.window;
        let (mut used, mut bucket) = (Vec::new(), Vec::new());
        for i in 0..patterns.len() {
            let row = &histograms.row(i)[w.first_bin..w.end_bin];
            if row.iter().all(|&c| c < cap) {
                used.push(i);
                bucket.push(row.iter().map(|&c| f64::from(c)).sum::<f64>());
            }
        }
        let mf = used.len() as f64;
        let mean_b = bucket.iter().sum::<f64>() / mf;
        let (mut lit, mut g, mut power) = (vec![0f64; n], vec![0f64; n], Vec::new());
        for (k, &i) in used.iter().enumerate() {
            let mut s = 0.0;
            for_each_lit(patterns.pattern(i), n, |c| {
                lit[c] += 1.0;
                g[c] += bucket[k] - mean_b;
                s += slice.flat[c];
            });
            power.push(s);
        }
        let mean_s = power.iter().sum::<f64>() / mf;
        let mut cov = vec![0f64; n];
        for (k, &i) in used.iter().enumerate() {
            for_each_lit(patterns.pattern(i), n, |c| cov[c] += power[k] - mean_s);
        }
        let signal = (mean_b - w.floor_per_bin * (w.end_bin - w.first_bin) as f64).max(0.0);
        let ratio = signal / mean_s;
        (0..n)
            .map(|c| {
                let x = lit[c] / mf;
                let var = x * (1.0 - x);
                let denominator = var * slice.flat[c] * slice.scale;
                match method {
                    Method::Gi => g[c] / mf / denominator,
                    _ => (g[c] - ratio * cov[c]) / mf / denominator + ratio / slice.scale,
                }
            })
            .collect()
    }

    #[test]
    fn the_grouped_frame_path_matches_the_per_slice_loops() {
        let layout = LayoutSpec::cartesian(16, 16, 25.0).build().expect("layout");
        let n = layout.len();
        // More patterns than one parallel piece, and not a multiple of the 32-pattern set.
        let m = super::super::kernels::PARALLEL_CHUNK + 77;
        let p = PatternSet::bernoulli(5, m, n);
        let nb = 100;
        let mut counts = vec![0u32; m * nb];
        let cap = 1000;
        for i in 0..m {
            let (mut near, mut far) = (0u32, 0u32);
            for_each_lit(p.pattern(i), n, |c| {
                near += (c % 7) as u32;
                far += (c % 5 == 0) as u32;
            });
            for b in 20..24 {
                counts[i * nb + b] = 100 + near / 4 + b as u32;
            }
            for b in 60..64 {
                counts[i * nb + b] = 3 + far / 4;
            }
            // Every 9th pattern saturates the near slice only: the slices use different patterns.
            if i % 9 == 0 {
                counts[i * nb + 21] = cap;
            }
        }
        let h = HistogramSet {
            bins: nb,
            counts,
            saturated: Vec::new(),
        };
        let window = |first_bin, end_bin| SliceWindow {
            first_bin,
            end_bin,
            centroid_s: 0.0,
            depth_m: 6.0,
            floor_per_bin: 0.5,
        };
        let flat = |k: usize| -> Vec<f64> { (0..n).map(|c| 1.0 + ((c + k) % 3) as f64).collect() };
        let plan = FramePlan {
            slices: vec![
                PlannedSlice {
                    window: window(20, 24),
                    flat: flat(0),
                    scale: 0.7,
                },
                PlannedSlice {
                    window: window(60, 64),
                    flat: flat(1),
                    scale: 1.3,
                },
                PlannedSlice {
                    window: window(60, 64),
                    flat: flat(2),
                    scale: 0.9,
                },
            ],
        };
        for method in [Method::Gi, Method::Dgi] {
            let settings = ReconSettings {
                layout: &layout,
                response: &NOMINAL,
                bins: bins(nb as u32),
                pulses_per_pattern: 1,
                saturation_counts: Some(cap),
                method,
                max_slices: 4,
            };
            let results = reconstruct_planned(&settings, &plan, &p, &h);
            assert_eq!(results.len(), 3);
            assert_eq!(results[0].patterns_saturated, m.div_ceil(9));
            assert_eq!(results[1].patterns_saturated, 0);
            for (r, slice) in results.iter().zip(&plan.slices) {
                assert!(r.empty_reason.is_none(), "{:?}", r.empty_reason);
                let want = reference_slice(method, &p, &h, slice, cap);
                let scale = want.iter().fold(0f64, |a, v| a.max(v.abs()));
                for (got, want) in r.cells.iter().zip(&want) {
                    assert!(
                        (got - want).abs() <= 1e-12 * scale,
                        "{method:?}: {got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn centred_correlation_survives_a_huge_pedestal() {
        let layout = LayoutSpec::cartesian(8, 8, 25.0).build().expect("layout");
        let rho: Vec<f64> = (0..64)
            .map(|c| if (c % 8) < 4 { 1.0 } else { 0.0 })
            .collect();
        // 1e9 counts of pedestal, modulation of 4e3 counts per lit cell: 1e-6 relative per cell.
        let (p, h) = synthetic(&layout, &rho, 4000, 1e9, 4000.0);
        let windows = detect_slices(&h, bins(100), &SliceSearch::new(1e-10), 4);
        assert_eq!(windows.len(), 1);
        let w = windows[0].clone();
        let flat = vec![1.0; 64];
        let settings = ReconSettings {
            layout: &layout,
            response: &NOMINAL,
            bins: bins(100),
            pulses_per_pattern: 1,
            saturation_counts: None,
            method: Method::Gi,
            max_slices: 4,
        };
        let r = planned_one(&settings, &p, &h, w, flat);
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
        let w = detect_slices(&h, bins(100), &SliceSearch::new(1e-10), 4)[0].clone();
        for method in [Method::Cgls, Method::Tv] {
            let settings = ReconSettings {
                layout: &layout,
                response: &NOMINAL,
                bins: bins(100),
                pulses_per_pattern: 1,
                saturation_counts: None,
                method,
                max_slices: 4,
            };
            let r = planned_one(&settings, &p, &h, w.clone(), vec![1.0; 64]);
            assert!(r.empty_reason.is_none());
            assert!(r.cells.iter().all(|v| v.is_finite()));
            let m = super::super::metrics::image_metrics(&r.cells, &rho);
            assert!(m.snr_db.expect("truth") > 10.0, "{method:?}: {m:?}");
        }
    }

    #[test]
    fn identical_patterns_and_constant_buckets_give_flagged_empty_slices() {
        let layout = LayoutSpec::cartesian(4, 4, 25.0).build().expect("layout");
        let settings = ReconSettings {
            layout: &layout,
            response: &NOMINAL,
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
    fn depth_is_measured_from_the_time_zero() {
        assert_eq!(NOMINAL.instrument, r3dcgi_instrument::Instrument::default());
        let layout = LayoutSpec::cartesian(8, 8, 25.0).build().expect("layout");
        let rho = vec![0.5; 64];
        let (_, h) = synthetic(&layout, &rho, 200, 400.0, 40.0);
        let zero = detect_slices(&h, bins(100), &SliceSearch::new(1e-10), 4);
        let late = SliceSearch {
            time_zero_s: 0.4e-9,
            ..SliceSearch::new(1e-10)
        };
        let shifted = detect_slices(&h, bins(100), &late, 4);
        assert_eq!(zero.len(), 1);
        assert_eq!(shifted.len(), 1);
        // Same window and centroid on the detector's axis; the depth is c * 0.4 ns / 2 nearer.
        assert_eq!(zero[0].first_bin, shifted[0].first_bin);
        assert_eq!(zero[0].centroid_s, shifted[0].centroid_s);
        let dz = zero[0].depth_m - shifted[0].depth_m;
        assert!((dz - SPEED_OF_LIGHT_M_S * 0.2e-9).abs() < 1e-12, "{dz}");
        // plan_frame takes the time zero from the response.
        let mut instrument = NOMINAL.instrument;
        instrument.time_offset_s = 0.4e-9;
        let response = NominalResponse::new(instrument);
        let settings = ReconSettings {
            layout: &layout,
            response: &response,
            bins: bins(100),
            pulses_per_pattern: 1,
            saturation_counts: None,
            method: Method::Gi,
            max_slices: 4,
        };
        let plan = plan_frame(&settings, &h);
        assert_eq!(plan.slices[0].window.depth_m, shifted[0].depth_m);
    }

    #[test]
    fn a_measured_floor_sets_the_threshold_and_the_subtracted_floor() {
        // A floor of 20 counts per pattern in the first 30 bins (a stray light pulse, say) and 1
        // elsewhere, and one return at bins 70..74.
        let (m, nb) = (100usize, 100usize);
        let floor: Vec<f64> = (0..nb).map(|b| if b < 30 { 20.0 } else { 1.0 }).collect();
        let mut counts = vec![0u32; m * nb];
        for i in 0..m {
            for b in 0..nb {
                counts[i * nb + b] = floor[b] as u32 + if (70..74).contains(&b) { 30 } else { 0 };
            }
        }
        let h = HistogramSet {
            bins: nb,
            counts,
            saturated: Vec::new(),
        };
        // From the data alone the step looks like a return.
        let guessed = detect_slices(&h, bins(100), &SliceSearch::new(1e-10), 4);
        assert_eq!(guessed.len(), 2, "{guessed:?}");
        let measured = SliceSearch {
            floor_per_bin: Some(&floor),
            ..SliceSearch::new(1e-10)
        };
        let found = detect_slices(&h, bins(100), &measured, 4);
        assert_eq!(found.len(), 1, "{found:?}");
        assert!(
            found[0].first_bin >= 66 && found[0].end_bin <= 78,
            "{found:?}"
        );
        assert_eq!(found[0].floor_per_bin, 1.0);
        let centre = SPEED_OF_LIGHT_M_S * bins(100).bin_center_s(71) / 2.0;
        let half_bin = SPEED_OF_LIGHT_M_S * 0.5e-10 / 2.0;
        assert!(
            (found[0].depth_m - centre - half_bin).abs() < 1e-9,
            "{found:?}"
        );
        // A floor for another time axis is not used.
        let short = &floor[..50];
        let other = SliceSearch {
            floor_per_bin: Some(short),
            ..SliceSearch::new(1e-10)
        };
        assert_eq!(detect_slices(&h, bins(100), &other, 4), guessed);
    }

    #[test]
    fn no_return_means_no_slice() {
        let h = HistogramSet {
            bins: 50,
            counts: vec![0; 500],
            saturated: Vec::new(),
        };
        assert!(detect_slices(&h, bins(50), &SliceSearch::new(1e-10), 4).is_empty());
        let h = HistogramSet {
            bins: 50,
            counts: vec![],
            saturated: Vec::new(),
        };
        assert!(detect_slices(&h, bins(50), &SliceSearch::new(1e-10), 4).is_empty());
    }
}
