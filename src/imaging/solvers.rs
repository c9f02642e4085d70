//! Iterative least-squares reconstructions of one depth slice: CGLS on the cells, and
//! total-variation-regularised least squares on a Cartesian grid behind the cells.
//!
//! The slice model, per used pattern `m`: `b_m = sum_c A_mc z_c + beta + noise`, with `A` the
//! 0/1 pattern bits, `z_c = k flat_c rho_c` (`k` = pulses x the fraction of the return inside the
//! window, `flat_c` the flat field) and `beta` an unknown background in the window. The noise is
//! Poisson, so its total power is about `sum_m b_m`.
//!
//! Why the problem is centred: a 0/1 matrix has a mean component that dwarfs the rest of its
//! spectrum (singular value about `sqrt(M N) / 2`), and it is nearly parallel to the offset
//! column. Minimising over the unpenalised `beta` exactly replaces `A` by its column-centred form
//! `A - 1 abar^T` and `b` by `b - bbar`; the centred matrix behaves like a random +-1/2 matrix.
//! `beta` is recovered afterwards as `bbar - abar . z`. Nothing ever forms `A^T A`: both products
//! run straight from bit-packed copies of the patterns through 8-bit lookup tables, which is
//! what keeps a 2048 x 4096 slice under a millisecond per product.

use super::layout::{Layout, LayoutSpec};
use super::patterns::PatternSet;
use serde::Serialize;

/// Grid side `tv` solves on for layouts that have no Cartesian grid of their own (the retina):
/// the default slice image size.
pub const DEFAULT_TV_GRID: usize = 64;
/// Largest grid `tv` picks by itself: beyond this the TV prox costs more than the data term.
pub const MAX_TV_GRID: usize = 256;
/// Quantile of the pointwise dual-field norm taken as the noise's TV-dual norm: the maximum
/// would follow a single pixel.
const NOISE_QUANTILE: f64 = 0.99;

/// Why an iteration ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// The residual reached the Poisson noise level (discrepancy principle).
    Discrepancy,
    /// The normal-equation residual (CGLS) or the step (TV) fell below the tolerance.
    Converged,
    /// The iteration cap was reached.
    MaxIterations,
    /// A step was zero or not finite; the last finite iterate is kept.
    Breakdown,
}

/// What an iterative solve did, for reports and tests.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SolveDiagnostics {
    /// Iterations run (CGLS steps or FISTA steps).
    pub iterations: usize,
    /// Norm of the final data residual `||b - A z - beta||`, counts.
    pub residual: f64,
    /// The Poisson noise level the residual is compared with, `sqrt(sum_m b_m)`, counts.
    pub noise_level: f64,
    /// Why the iteration stopped.
    pub stop: StopReason,
    /// TV only: the regularisation weight used (whitened data units).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub weight: Option<f64>,
    /// TV only: side of the grid solved on.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub grid: Option<usize>,
}

/// A solver's estimate of one slice.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    /// Reflectivity per cell, the units of the GI estimate.
    pub cells: Vec<f64>,
    /// The estimated background offset `beta`, counts per pattern in the window.
    pub offset: f64,
    /// What the solve did.
    pub diagnostics: SolveDiagnostics,
}

/// Used patterns as a 0/1 matrix (rows: patterns, columns: cells), packed twice so that both
/// `A x` and `A^T y` read 64 bits at a time and turn each byte into one table lookup.
#[derive(Debug, Clone)]
pub struct PatternMatrix {
    rows: usize,
    cols: usize,
    col_blocks: usize,
    row_blocks: usize,
    /// Word `cb` of row `r` at `cb * rows + r`: a block of 64 columns is contiguous over rows.
    by_row: Vec<u64>,
    /// Word `rb` of column `c` (rows `64 rb ..`) at `rb * cols + c`.
    by_col: Vec<u64>,
    lit: Vec<u32>,
}

impl PatternMatrix {
    /// Packs patterns `used` of `patterns` (indices past the end are skipped).
    pub fn new(patterns: &PatternSet, used: &[usize]) -> Self {
        let cols = patterns.cells();
        let used: Vec<usize> = used
            .iter()
            .copied()
            .filter(|&m| m < patterns.len())
            .collect();
        let rows = used.len();
        let col_blocks = cols.div_ceil(64);
        let row_blocks = rows.div_ceil(64);
        let wpp = patterns.words_per_pattern();
        let mut by_row = vec![0u64; col_blocks * rows];
        for (r, &m) in used.iter().enumerate() {
            let words = patterns.pattern(m);
            for cb in 0..col_blocks.min(wpp) {
                let mut w = words[cb];
                // Bits past the last cell carry no cell; a hand-built set might have them set.
                let tail = cols - cb * 64;
                if tail < 64 {
                    w &= (1u64 << tail) - 1;
                }
                by_row[cb * rows + r] = w;
            }
        }
        let mut by_col = vec![0u64; row_blocks * cols];
        let mut block = [0u64; 64];
        for rb in 0..row_blocks {
            for cb in 0..col_blocks {
                for (i, slot) in block.iter_mut().enumerate() {
                    let r = rb * 64 + i;
                    *slot = if r < rows { by_row[cb * rows + r] } else { 0 };
                }
                transpose64(&mut block);
                for (j, &w) in block.iter().enumerate() {
                    let c = cb * 64 + j;
                    if c < cols {
                        by_col[rb * cols + c] = w;
                    }
                }
            }
        }
        let lit = (0..cols)
            .map(|c| {
                (0..row_blocks)
                    .map(|rb| by_col[rb * cols + c].count_ones())
                    .sum()
            })
            .collect();
        Self {
            rows,
            cols,
            col_blocks,
            row_blocks,
            by_row,
            by_col,
            lit,
        }
    }

    /// Number of patterns (rows).
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Number of cells (columns).
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// How many rows light column `c`.
    pub fn lit(&self, c: usize) -> u32 {
        self.lit.get(c).copied().unwrap_or(0)
    }

    /// `out = A x` (`x` shorter than the columns counts as zero-padded).
    pub fn apply(&self, x: &[f64], out: &mut [f64]) {
        lut_product(&self.by_row, self.rows, self.col_blocks, x, out);
    }

    /// `out = A^T y`.
    pub fn apply_transpose(&self, y: &[f64], out: &mut [f64]) {
        lut_product(&self.by_col, self.cols, self.row_blocks, y, out);
    }
}

/// `out[r] = sum_j bit(r, j) x[j]` over word-major packed bits: per block of 64 columns, eight
/// 256-entry tables hold every partial sum of eight `x` values, so each row costs eight lookups
/// per block. The tables (16 KiB) and the output stay in L1 while the bits stream past.
fn lut_product(words: &[u64], rows: usize, blocks: usize, x: &[f64], out: &mut [f64]) {
    out.fill(0.0);
    let len = rows.min(out.len());
    let out = &mut out[..len];
    let mut tables = [[0f64; 256]; 8];
    for b in 0..blocks {
        for (j, table) in tables.iter_mut().enumerate() {
            let base = 64 * b + 8 * j;
            let mut xs = [0f64; 8];
            for (i, v) in xs.iter_mut().enumerate() {
                *v = x.get(base + i).copied().unwrap_or(0.0);
            }
            table[0] = 0.0;
            for idx in 1..256usize {
                table[idx] = table[idx & (idx - 1)] + xs[idx.trailing_zeros() as usize];
            }
        }
        let column = &words[b * rows..b * rows + out.len()];
        let [t0, t1, t2, t3, t4, t5, t6, t7] = &tables;
        for (o, &w) in out.iter_mut().zip(column) {
            if w == 0 {
                continue;
            }
            let s = (t0[(w & 0xff) as usize] + t1[((w >> 8) & 0xff) as usize])
                + (t2[((w >> 16) & 0xff) as usize] + t3[((w >> 24) & 0xff) as usize])
                + ((t4[((w >> 32) & 0xff) as usize] + t5[((w >> 40) & 0xff) as usize])
                    + (t6[((w >> 48) & 0xff) as usize] + t7[(w >> 56) as usize]));
            *o += s;
        }
    }
}

/// Transposes a 64 x 64 bit matrix in place (row `i` is word `i`, column `j` is bit `j`) by
/// swapping ever smaller off-diagonal blocks.
fn transpose64(a: &mut [u64; 64]) {
    const MASKS: [(usize, u64); 6] = [
        (32, 0x0000_0000_FFFF_FFFF),
        (16, 0x0000_FFFF_0000_FFFF),
        (8, 0x00FF_00FF_00FF_00FF),
        (4, 0x0F0F_0F0F_0F0F_0F0F),
        (2, 0x3333_3333_3333_3333),
        (1, 0x5555_5555_5555_5555),
    ];
    for (s, mask) in MASKS {
        for i in 0..64 {
            if i & s == 0 {
                let t = ((a[i] >> s) ^ a[i + s]) & mask;
                a[i] ^= t << s;
                a[i + s] ^= t;
            }
        }
    }
}

/// One slice's linear problem with the offset eliminated (see the module docs).
#[derive(Debug, Clone)]
pub struct CellProblem {
    matrix: PatternMatrix,
    /// Column means `abar_c`: the fraction of used patterns lighting cell `c`.
    mean: Vec<f64>,
    /// `k flat_c`, zero where the flat field is zero or not finite.
    gain: Vec<f64>,
    /// `b - bbar`.
    centred: Vec<f64>,
    bucket_mean: f64,
    /// Expected squared norm of the centred noise, `(M - 1)/M sum_m b_m`.
    noise2: f64,
}

impl CellProblem {
    /// The problem of patterns `used` (row `i` measured `bucket[i]`), flat field `flat` and
    /// factor `k`. Mismatched lengths are cut to the shorter; non-finite or negative gains make
    /// a cell unobservable (estimate 0) rather than poisoning the solve.
    pub fn new(
        patterns: &PatternSet,
        used: &[usize],
        bucket: &[f64],
        flat: &[f64],
        k: f64,
    ) -> Self {
        let pairs: Vec<(usize, f64)> = used
            .iter()
            .zip(bucket)
            .filter(|(&m, _)| m < patterns.len())
            .map(|(&m, &b)| (m, if b.is_finite() { b } else { 0.0 }))
            .collect();
        let rows: Vec<usize> = pairs.iter().map(|p| p.0).collect();
        let matrix = PatternMatrix::new(patterns, &rows);
        let m = matrix.rows();
        let mf = m.max(1) as f64;
        let mean: Vec<f64> = (0..matrix.cols())
            .map(|c| f64::from(matrix.lit(c)) / mf)
            .collect();
        let k = if k.is_finite() && k > 0.0 { k } else { 0.0 };
        let gain: Vec<f64> = (0..matrix.cols())
            .map(|c| {
                let f = flat.get(c).copied().unwrap_or(0.0);
                let g = k * f;
                if g.is_finite() && g > 0.0 {
                    g
                } else {
                    0.0
                }
            })
            .collect();
        let bucket_mean = pairs.iter().map(|p| p.1).sum::<f64>() / mf;
        let centred: Vec<f64> = pairs.iter().map(|p| p.1 - bucket_mean).collect();
        let total: f64 = pairs.iter().map(|p| p.1.max(0.0)).sum();
        let noise2 = if m > 1 { total * (mf - 1.0) / mf } else { 0.0 };
        Self {
            matrix,
            mean,
            gain,
            centred,
            bucket_mean,
            noise2,
        }
    }

    /// Number of used patterns.
    pub fn rows(&self) -> usize {
        self.matrix.rows()
    }

    /// Number of cells.
    pub fn cols(&self) -> usize {
        self.matrix.cols()
    }

    /// The packed patterns.
    pub fn matrix(&self) -> &PatternMatrix {
        &self.matrix
    }

    /// The Poisson noise level `sqrt(sum_m b_m)` (centred), counts.
    pub fn noise_level(&self) -> f64 {
        self.noise2.sqrt()
    }

    /// `out = (A - 1 abar^T) z`.
    fn centred_apply(&self, z: &[f64], out: &mut [f64]) {
        self.matrix.apply(z, out);
        let shift: f64 = self.mean.iter().zip(z).map(|(a, z)| a * z).sum();
        for o in out.iter_mut() {
            *o -= shift;
        }
    }

    /// `out = (A - 1 abar^T)^T y`.
    fn centred_apply_t(&self, y: &[f64], out: &mut [f64]) {
        self.matrix.apply_transpose(y, out);
        let total: f64 = y.iter().sum();
        for (o, a) in out.iter_mut().zip(&self.mean) {
            *o -= a * total;
        }
    }

    /// Squared norm of centred column `c`: `M abar (1 - abar)` for 0/1 entries.
    fn column_norm2(&self, c: usize) -> f64 {
        let a = self.mean[c];
        (self.rows() as f64 * a * (1.0 - a)).max(0.0)
    }

    /// `bbar - abar . z`, the offset that goes with cell contributions `z`.
    fn offset_for(&self, z: &[f64]) -> f64 {
        self.bucket_mean - self.mean.iter().zip(z).map(|(a, z)| a * z).sum::<f64>()
    }

    fn residual_norm(&self, z: &[f64]) -> f64 {
        let mut az = vec![0.0; self.rows()];
        self.centred_apply(z, &mut az);
        az.iter()
            .zip(&self.centred)
            .map(|(a, b)| (b - a) * (b - a))
            .sum::<f64>()
            .sqrt()
    }
}

/// How CGLS scales its unknowns; it matters because early stopping and damping act on the scaled
/// unknowns, and because CGLS converges fastest on columns of equal norm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ColumnScaling {
    /// Unknowns are the reflectivities: every cell is a priori equally uncertain, so cells with
    /// a strong flat field (large, bright cells) are resolved first and dim ones stay near zero
    /// instead of amplifying noise. The best of the three on the paper's scenes.
    #[default]
    Reflectivity,
    /// Unknowns are `z_c` scaled to unit centred columns (Jacobi): every cell is resolved at the
    /// same pace whatever its size; noisier for small cells.
    Unit,
    /// Between the two: unknowns `rho_c sqrt(k flat_c)`, the scaling of an image whose pixels
    /// are independent, seen through cells of different areas.
    Area,
}

/// Smallest relative normal-equation residual CGLS iterates towards.
pub const CGLS_TOLERANCE_FLOOR: f64 = 1e-14;

/// Settings of [`cgls`].
#[derive(Debug, Clone, PartialEq)]
pub struct CglsOptions {
    /// Iteration cap (the solve is always bounded by it).
    pub max_iterations: usize,
    /// Tikhonov damping, relative to the RMS column norm of the scaled operator (0: none).
    pub damping: f64,
    /// Discrepancy principle: stop once `||r||^2 <= tau^2 sum_m b_m`; `None` iterates to
    /// convergence or the cap.
    pub discrepancy: Option<f64>,
    /// Stop when the normal-equation residual falls below this fraction of its start (never
    /// below [`CGLS_TOLERANCE_FLOOR`]).
    pub tolerance: f64,
    /// Scaling of the unknowns.
    pub scaling: ColumnScaling,
}

impl Default for CglsOptions {
    fn default() -> Self {
        Self {
            max_iterations: 100,
            damping: 0.0,
            discrepancy: Some(1.0),
            tolerance: 1e-10,
            scaling: ColumnScaling::default(),
        }
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn all_finite(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// Least squares on the cells by CGLS (conjugate gradients on the normal equations, applied as
/// two products per step), from zero, regularised by early stopping and optional damping.
///
/// At least one step is taken even if the data already sit at the noise level: the first CGLS
/// iterate is a back-projection of the centred buckets (a correlation image) at the step that
/// best fits them, a safer answer than all zeros.
///
/// The noise level is the Poisson one, `sum_m b_m` (times `(M-1)/M` for the offset fitted), so
/// the stop needs no noise estimate from the user and no wall clock.
pub fn cgls(problem: &CellProblem, options: &CglsOptions) -> Solution {
    let n = problem.cols();
    let m = problem.rows();
    let scale: Vec<f64> = (0..n)
        .map(|c| {
            let g = problem.gain[c];
            let norm = problem.column_norm2(c).sqrt();
            if g <= 0.0 || norm <= 0.0 {
                return 0.0;
            }
            match options.scaling {
                ColumnScaling::Reflectivity => g,
                ColumnScaling::Unit => 1.0 / norm,
                ColumnScaling::Area => g.sqrt(),
            }
        })
        .collect();
    let active = scale.iter().filter(|s| **s > 0.0).count().max(1);
    let col_rms = ((0..n)
        .map(|c| scale[c] * scale[c] * problem.column_norm2(c))
        .sum::<f64>()
        / active as f64)
        .sqrt();
    let damping = if options.damping.is_finite() && options.damping > 0.0 {
        options.damping * col_rms
    } else {
        0.0
    };
    let lambda2 = damping * damping;
    let target = options
        .discrepancy
        .filter(|t| t.is_finite() && *t > 0.0)
        .map(|t| t * t * problem.noise2);

    let mut scaled = vec![0.0; n];
    let apply = |u: &[f64], out: &mut [f64], tmp: &mut Vec<f64>| {
        for ((t, u), s) in tmp.iter_mut().zip(u).zip(&scale) {
            *t = u * s;
        }
        problem.centred_apply(tmp, out);
    };
    let apply_t = |y: &[f64], out: &mut [f64]| {
        problem.centred_apply_t(y, out);
        for (o, s) in out.iter_mut().zip(&scale) {
            *o *= s;
        }
    };

    let mut u = vec![0.0; n];
    let mut r = problem.centred.clone();
    let mut s = vec![0.0; n];
    apply_t(&r, &mut s);
    let mut p = s.clone();
    let mut gamma = dot(&s, &s);
    let gamma0 = gamma;
    let mut q = vec![0.0; m];
    let mut iterations = 0;
    let mut stop = StopReason::MaxIterations;
    // Below about 1e-14 the recurrences only carry rounding: iterating on would let
    // `alpha = gamma / delta` divide one rounding error by another.
    let tol2 = if options.tolerance.is_finite() {
        options.tolerance.max(CGLS_TOLERANCE_FLOOR).powi(2)
    } else {
        CGLS_TOLERANCE_FLOOR.powi(2)
    };
    if !(gamma0.is_finite() && gamma0 > 0.0) {
        // Nothing in the data is explained by any cell: zero is the least-squares answer.
        stop = if gamma0.is_finite() {
            StopReason::Converged
        } else {
            StopReason::Breakdown
        };
    } else {
        while iterations < options.max_iterations {
            apply(&p, &mut q, &mut scaled);
            let delta = dot(&q, &q) + lambda2 * dot(&p, &p);
            let alpha = gamma / delta;
            if !(delta > 0.0 && alpha.is_finite()) {
                stop = StopReason::Breakdown;
                break;
            }
            for (ui, pi) in u.iter_mut().zip(&p) {
                *ui += alpha * pi;
            }
            for (ri, qi) in r.iter_mut().zip(&q) {
                *ri -= alpha * qi;
            }
            iterations += 1;
            if target.is_some_and(|t| dot(&r, &r) <= t) {
                stop = StopReason::Discrepancy;
                break;
            }
            apply_t(&r, &mut s);
            if lambda2 > 0.0 {
                for (si, ui) in s.iter_mut().zip(&u) {
                    *si -= lambda2 * ui;
                }
            }
            let gamma_new = dot(&s, &s);
            if !gamma_new.is_finite() {
                stop = StopReason::Breakdown;
                break;
            }
            if gamma_new <= tol2 * gamma0 {
                stop = StopReason::Converged;
                break;
            }
            let beta = gamma_new / gamma;
            for (pi, si) in p.iter_mut().zip(&s) {
                *pi = si + beta * *pi;
            }
            gamma = gamma_new;
        }
    }
    if !all_finite(&u) {
        u.fill(0.0);
        stop = StopReason::Breakdown;
    }
    let z: Vec<f64> = u.iter().zip(&scale).map(|(u, s)| u * s).collect();
    finish(problem, z, iterations, stop, None, None)
}

/// Turns cell contributions `z` into a [`Solution`] (reflectivities, offset, diagnostics).
fn finish(
    problem: &CellProblem,
    z: Vec<f64>,
    iterations: usize,
    mut stop: StopReason,
    weight: Option<f64>,
    grid: Option<usize>,
) -> Solution {
    let mut cells: Vec<f64> = z
        .iter()
        .zip(&problem.gain)
        .map(|(z, g)| if *g > 0.0 { z / g } else { 0.0 })
        .collect();
    let mut offset = problem.offset_for(&z);
    let mut residual = problem.residual_norm(&z);
    if !(all_finite(&cells) && offset.is_finite() && residual.is_finite()) {
        cells.fill(0.0);
        offset = if problem.bucket_mean.is_finite() {
            problem.bucket_mean
        } else {
            0.0
        };
        residual = dot(&problem.centred, &problem.centred).sqrt();
        if !residual.is_finite() {
            residual = 0.0;
        }
        stop = StopReason::Breakdown;
    }
    Solution {
        cells,
        offset,
        diagnostics: SolveDiagnostics {
            iterations,
            residual,
            noise_level: problem.noise_level(),
            stop,
            weight,
            grid,
        },
    }
}

/// The square grid `tv` solves on and the map from its pixels to the cells: the value of cell
/// `c` is the coverage-weighted mean of the pixels it overlaps, `sum_p W_cp x_p` with
/// `sum_p W_cp = 1`.
#[derive(Debug, Clone)]
pub struct CellGrid {
    n: usize,
    cells: usize,
    cell_start: Vec<usize>,
    cell_pixel: Vec<u32>,
    cell_weight: Vec<f64>,
    pixel_start: Vec<usize>,
    pixel_cell: Vec<u32>,
    pixel_weight: Vec<f64>,
}

impl CellGrid {
    /// The grid `tv` uses by default: a Cartesian layout's own grid (its larger side), else
    /// [`DEFAULT_TV_GRID`]. Grids as fine as the retina's fovea pitch were tried and were not
    /// better on the paper's scenes at the default iteration budget, only slower.
    pub fn default_side(layout: &Layout) -> usize {
        match layout.resolved_spec() {
            LayoutSpec::Cartesian { cols, rows, .. } => {
                (cols.max(rows) as usize).clamp(2, MAX_TV_GRID)
            }
            LayoutSpec::Retina { .. } => DEFAULT_TV_GRID,
        }
    }

    /// The map for an `n x n` grid over the layout's square (the geometry of
    /// [`Layout::pixel_cover`]); coverage is sampled at `sub x sub` points per pixel, `sub` 1
    /// when the grid is the layout's own Cartesian grid (exact) and 4 otherwise. A cell too
    /// small to catch any sample takes the pixel under its centroid.
    pub fn new(layout: &Layout, n: usize) -> Self {
        let n = n.clamp(1, 4 * MAX_TV_GRID);
        let own_grid = matches!(layout.resolved_spec(),
            LayoutSpec::Cartesian { cols, rows, .. } if cols as usize == n && rows as usize == n);
        let sub = if own_grid { 1 } else { 4 };
        let fine = n * sub;
        let cells = layout.len();
        let owners = layout.pixel_cover(fine, 1).center_cells();
        // (cell, pixel) sample counts, gathered per cell.
        let mut pairs: Vec<(u32, u32)> = Vec::with_capacity(owners.len());
        for (i, owner) in owners.iter().enumerate() {
            if let Some(c) = owner {
                if *c < cells {
                    let (fy, fx) = (i / fine, i % fine);
                    let pixel = (fy / sub) * n + fx / sub;
                    pairs.push((*c as u32, pixel as u32));
                }
            }
        }
        pairs.sort_unstable();
        let mut triples: Vec<(u32, u32, f64)> = Vec::with_capacity(pairs.len());
        for (c, p) in pairs {
            match triples.last_mut() {
                Some(last) if last.0 == c && last.1 == p => last.2 += 1.0,
                _ => triples.push((c, p, 1.0)),
            }
        }
        let r = layout.field_radius_mm();
        let step = 2.0 * r / n as f64;
        let mut covered = vec![false; cells];
        for t in &triples {
            covered[t.0 as usize] = true;
        }
        for (c, cell) in layout.cells().iter().enumerate() {
            if !covered[c] {
                let [x, y] = cell.centroid_mm;
                let px = ((x + r) / step).floor().clamp(0.0, (n - 1) as f64) as usize;
                let py = ((r - y) / step).floor().clamp(0.0, (n - 1) as f64) as usize;
                triples.push((c as u32, (py * n + px) as u32, 1.0));
            }
        }
        triples.sort_unstable_by_key(|t| (t.0, t.1));
        let mut cell_start = vec![0usize; cells + 1];
        for t in &triples {
            cell_start[t.0 as usize + 1] += 1;
        }
        for c in 0..cells {
            cell_start[c + 1] += cell_start[c];
        }
        let cell_pixel: Vec<u32> = triples.iter().map(|t| t.1).collect();
        let mut cell_weight: Vec<f64> = triples.iter().map(|t| t.2).collect();
        for c in 0..cells {
            let span = cell_start[c]..cell_start[c + 1];
            let total: f64 = cell_weight[span.clone()].iter().sum();
            if total > 0.0 {
                for w in &mut cell_weight[span] {
                    *w /= total;
                }
            }
        }
        let pixels = n * n;
        let mut pixel_start = vec![0usize; pixels + 1];
        for &p in &cell_pixel {
            pixel_start[p as usize + 1] += 1;
        }
        for p in 0..pixels {
            pixel_start[p + 1] += pixel_start[p];
        }
        let mut fill = pixel_start.clone();
        let mut pixel_cell = vec![0u32; cell_pixel.len()];
        let mut pixel_weight = vec![0f64; cell_pixel.len()];
        for c in 0..cells {
            for i in cell_start[c]..cell_start[c + 1] {
                let p = cell_pixel[i] as usize;
                pixel_cell[fill[p]] = c as u32;
                pixel_weight[fill[p]] = cell_weight[i];
                fill[p] += 1;
            }
        }
        Self {
            n,
            cells,
            cell_start,
            cell_pixel,
            cell_weight,
            pixel_start,
            pixel_cell,
            pixel_weight,
        }
    }

    /// Grid side in pixels.
    pub fn side(&self) -> usize {
        self.n
    }

    /// Number of cells mapped.
    pub fn cells(&self) -> usize {
        self.cells
    }

    /// `out[c] = sum_p W_cp image[p]`: cell values of a grid image.
    pub fn cell_means(&self, image: &[f64], out: &mut [f64]) {
        for (c, o) in out.iter_mut().enumerate().take(self.cells) {
            let span = self.cell_start[c]..self.cell_start[c + 1];
            *o = self.cell_pixel[span.clone()]
                .iter()
                .zip(&self.cell_weight[span])
                .map(|(&p, w)| w * image.get(p as usize).copied().unwrap_or(0.0))
                .sum();
        }
    }

    /// `out[p] = sum_c W_cp values[c]`, the adjoint of [`CellGrid::cell_means`].
    pub fn spread(&self, values: &[f64], out: &mut [f64]) {
        for (p, o) in out.iter_mut().enumerate().take(self.n * self.n) {
            let span = self.pixel_start[p]..self.pixel_start[p + 1];
            *o = self.pixel_cell[span.clone()]
                .iter()
                .zip(&self.pixel_weight[span])
                .map(|(&c, w)| w * values.get(c as usize).copied().unwrap_or(0.0))
                .sum();
        }
    }
}

/// Smallest-energy field `q` with `grad^T q = g` (Neumann Poisson solve by CG), and the
/// `quantile` of its pointwise norm: the TV weight at which pure noise data give a flat image.
fn noise_dual_norm(n: usize, g: &[f64], quantile: f64) -> f64 {
    let len = n * n;
    let mean = g.iter().sum::<f64>() / len.max(1) as f64;
    let rhs: Vec<f64> = g.iter().map(|v| v - mean).collect();
    let lap = |x: &[f64], out: &mut [f64]| {
        // grad^T grad x: the Neumann graph Laplacian.
        for i in 0..n {
            for j in 0..n {
                let k = i * n + j;
                let mut d = 0.0;
                if i + 1 < n {
                    d += x[k] - x[k + n];
                }
                if i > 0 {
                    d += x[k] - x[k - n];
                }
                if j + 1 < n {
                    d += x[k] - x[k + 1];
                }
                if j > 0 {
                    d += x[k] - x[k - 1];
                }
                out[k] = d;
            }
        }
    };
    let mut phi = vec![0.0; len];
    let mut r = rhs.clone();
    let mut p = r.clone();
    let mut ap = vec![0.0; len];
    let mut rr = dot(&r, &r);
    let rr0 = rr;
    // A percent on the quantile is plenty; the Neumann Laplacian's condition number grows like
    // n^2, so about 4n CG steps reach that from any start.
    for _ in 0..4 * n + 16 {
        if rr.is_nan() || rr <= 1e-10 * rr0 {
            break;
        }
        lap(&p, &mut ap);
        let pap = dot(&p, &ap);
        if pap.is_nan() || pap <= 0.0 {
            break;
        }
        let a = rr / pap;
        for k in 0..len {
            phi[k] += a * p[k];
            r[k] -= a * ap[k];
        }
        let rn = dot(&r, &r);
        let b = rn / rr;
        for k in 0..len {
            p[k] = r[k] + b * p[k];
        }
        rr = rn;
    }
    let mut norms: Vec<f64> = (0..len)
        .map(|k| {
            let (i, j) = (k / n, k % n);
            let g1 = if i + 1 < n { phi[k + n] - phi[k] } else { 0.0 };
            let g2 = if j + 1 < n { phi[k + 1] - phi[k] } else { 0.0 };
            (g1 * g1 + g2 * g2).sqrt()
        })
        .collect();
    norms.sort_by(f64::total_cmp);
    let idx = ((len as f64 - 1.0) * quantile.clamp(0.0, 1.0)).round() as usize;
    norms.get(idx).copied().unwrap_or(0.0)
}

/// Settings of [`tv`].
#[derive(Debug, Clone, PartialEq)]
pub struct TvOptions {
    /// Multiplier `c` of the automatic weight `lambda = c * lambda_noise` (see [`tv`]).
    pub weight_factor: f64,
    /// A fixed weight instead of the automatic one (whitened units).
    pub weight: Option<f64>,
    /// FISTA iteration cap. The default 40 is part of the method: on the paper's scenes the
    /// SNR is within about 0.5 dB of its 80- and 400-step values by then (often a little above:
    /// the last steps mostly fit noise), at half the cost.
    pub max_iterations: usize,
    /// Dual (FGP) iterations of the TV prox per FISTA step; the dual is warm-started.
    pub inner_iterations: usize,
    /// Stop when a step changes the image by less than this fraction of its norm.
    pub tolerance: f64,
    /// Constrain the image to non-negative reflectivity.
    pub nonnegative: bool,
}

impl Default for TvOptions {
    fn default() -> Self {
        Self {
            weight_factor: 0.45,
            weight: None,
            max_iterations: 40,
            inner_iterations: 6,
            tolerance: 1e-4,
            nonnegative: true,
        }
    }
}

/// The TV prox `argmin_x 1/2 ||x - v||^2 + mu TV(x)` (isotropic, optionally `x >= 0`) by the
/// fast gradient projection on the dual (Beck & Teboulle 2009), keeping its dual field between
/// calls.
struct TvProx {
    n: usize,
    p1: Vec<f64>,
    p2: Vec<f64>,
    r1: Vec<f64>,
    r2: Vec<f64>,
    old1: Vec<f64>,
    old2: Vec<f64>,
    div: Vec<f64>,
    x: Vec<f64>,
}

impl TvProx {
    fn new(n: usize) -> Self {
        let z = vec![0.0; n * n];
        Self {
            n,
            p1: z.clone(),
            p2: z.clone(),
            r1: z.clone(),
            r2: z.clone(),
            old1: z.clone(),
            old2: z.clone(),
            div: z.clone(),
            x: z,
        }
    }

    /// `div = -grad^T (a, b)` with forward differences (down for `a`, right for `b`).
    fn divergence(n: usize, a: &[f64], b: &[f64], div: &mut [f64]) {
        for i in 0..n {
            for j in 0..n {
                let k = i * n + j;
                let mut d = 0.0;
                if i + 1 < n {
                    d += a[k];
                }
                if i > 0 {
                    d -= a[k - n];
                }
                if j + 1 < n {
                    d += b[k];
                }
                if j > 0 {
                    d -= b[k - 1];
                }
                div[k] = d;
            }
        }
    }

    fn primal(&mut self, v: &[f64], mu: f64, nonneg: bool, use_r: bool) {
        let n = self.n;
        if use_r {
            Self::divergence(n, &self.r1, &self.r2, &mut self.div);
        } else {
            Self::divergence(n, &self.p1, &self.p2, &mut self.div);
        }
        for ((x, v), d) in self.x.iter_mut().zip(v).zip(&self.div) {
            let y = v + mu * d;
            *x = if nonneg { y.max(0.0) } else { y };
        }
    }

    fn run(&mut self, v: &[f64], mu: f64, iterations: usize, nonneg: bool, out: &mut [f64]) {
        let n = self.n;
        if !(mu.is_finite() && mu > 0.0) {
            for (o, v) in out.iter_mut().zip(v) {
                *o = if nonneg { v.max(0.0) } else { *v };
            }
            return;
        }
        let step = 1.0 / (8.0 * mu);
        self.r1.copy_from_slice(&self.p1);
        self.r2.copy_from_slice(&self.p2);
        let mut t = 1.0f64;
        for _ in 0..iterations {
            self.primal(v, mu, nonneg, true);
            std::mem::swap(&mut self.old1, &mut self.p1);
            std::mem::swap(&mut self.old2, &mut self.p2);
            let x = &self.x;
            for i in 0..n {
                for j in 0..n {
                    let k = i * n + j;
                    let g1 = if i + 1 < n { x[k + n] - x[k] } else { 0.0 };
                    let g2 = if j + 1 < n { x[k + 1] - x[k] } else { 0.0 };
                    let a = self.r1[k] + step * g1;
                    let b = self.r2[k] + step * g2;
                    let norm = (a * a + b * b).sqrt().max(1.0);
                    self.p1[k] = a / norm;
                    self.p2[k] = b / norm;
                }
            }
            let t_new = 0.5 * (1.0 + (1.0 + 4.0 * t * t).sqrt());
            let w = (t - 1.0) / t_new;
            for k in 0..n * n {
                self.r1[k] = self.p1[k] + w * (self.p1[k] - self.old1[k]);
                self.r2[k] = self.p2[k] + w * (self.p2[k] - self.old2[k]);
            }
            t = t_new;
        }
        self.primal(v, mu, nonneg, false);
        out.copy_from_slice(&self.x);
    }
}

/// Isotropic total variation of an `n x n` image.
#[cfg(test)]
fn total_variation(n: usize, x: &[f64]) -> f64 {
    let mut tv = 0.0;
    for i in 0..n {
        for j in 0..n {
            let k = i * n + j;
            let g1 = if i + 1 < n { x[k + n] - x[k] } else { 0.0 };
            let g2 = if j + 1 < n { x[k + 1] - x[k] } else { 0.0 };
            tv += (g1 * g1 + g2 * g2).sqrt();
        }
    }
    tv
}

/// Cheap deterministic start vector for the power iteration (no RNG state to thread through).
fn hash_vector(len: usize) -> Vec<f64> {
    (0..len)
        .map(|i| {
            let mut h = (i as u64).wrapping_add(0x9E37_79B9_7F4A_7C15);
            h = (h ^ (h >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            h = (h ^ (h >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            h ^= h >> 31;
            (h >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        })
        .collect()
}

/// TV-regularised least squares on `grid`:
/// `min_x 1/2 ||(A G W x - b~) / sigma||^2 + lambda TV(x)` (`x >= 0` by default), `G = diag(k
/// flat)`, `W` the pixel-to-cell map, `sigma^2` the mean Poisson variance per pattern. Cells are
/// then `W x`.
///
/// Solver: FISTA with backtracking and adaptive restart; the TV prox is solved inexactly by a
/// few warm-started dual iterations. FISTA spends one `A` and one `A^T` per step, which are the
/// costly products here, and converges as `1/k^2`; the prox on the grid is cheap next to them.
/// (ADMM would need a linear solve with `A^T A` inside every step; Chambolle-Pock needs the same
/// products per step but converges as `1/k` without strong convexity.)
///
/// Weight rule: with the data whitened by the Poisson level, pure noise `n` (unit variance)
/// gives the flat image exactly when `lambda >= lambda_noise = min { ||q||_inf : grad^T q = K^T
/// n }` (the TV dual norm of the back-projected noise, as the universal threshold is for an l1
/// penalty). `lambda_noise` is estimated once per solve from a fixed pseudo-random `n`: `q` is
/// taken as the least-energy field (`q = grad phi`, `-lap phi = K^T n`, by CG) and its norm as
/// the 99th percentile of `|q|`. Then `lambda = c * lambda_noise`, `c = weight_factor` (0.45).
/// Because `lambda_noise` sees the operator, the grid and the cell sizes, one `c` fits layouts
/// whose pixels are cells (Cartesian) or fractions of cells (retina periphery): over the
/// pentagram, paper and cameraman scenes, at 1 and 100 pulses per pattern, the SNR at `c = 0.45`
/// stays within 1 dB of the best `c` for each case, where a column-norm rule needed anything
/// from 1 to 4.
pub fn tv(problem: &CellProblem, grid: &CellGrid, options: &TvOptions) -> Solution {
    let n = grid.side();
    let pixels = n * n;
    let m = problem.rows();
    let cols = problem.cols();
    let sigma = if m > 0 && problem.noise2 > 0.0 {
        (problem.noise2 / m as f64).sqrt()
    } else {
        1.0
    };
    let inv_sigma = 1.0 / sigma;
    let b: Vec<f64> = problem.centred.iter().map(|v| v * inv_sigma).collect();
    let mut cell_buf = vec![0.0; cols];
    let mut cell_buf2 = vec![0.0; cols];
    // K x = A~ G W x / sigma and K^T y = W^T G A~^T y / sigma.
    let mut apply = |x: &[f64], out: &mut [f64]| {
        grid.cell_means(x, &mut cell_buf);
        for (v, g) in cell_buf.iter_mut().zip(&problem.gain) {
            *v *= g * inv_sigma;
        }
        problem.centred_apply(&cell_buf, out);
    };
    let mut apply_t = |y: &[f64], out: &mut [f64]| {
        problem.centred_apply_t(y, &mut cell_buf2);
        for (v, g) in cell_buf2.iter_mut().zip(&problem.gain) {
            *v *= g * inv_sigma;
        }
        grid.spread(&cell_buf2, out);
    };

    let lambda = match options.weight {
        Some(w) if w.is_finite() && w >= 0.0 => w,
        _ => {
            // Unit-variance white noise (uniform, so no RNG), seen through the operator.
            let noise: Vec<f64> = hash_vector(m).iter().map(|v| v * 12f64.sqrt()).collect();
            let mut g = vec![0.0; pixels];
            apply_t(&noise, &mut g);
            options.weight_factor.max(0.0) * noise_dual_norm(n, &g, NOISE_QUANTILE)
        }
    };
    let lambda = if lambda.is_finite() { lambda } else { 0.0 };

    // Lipschitz constant of the data gradient, ||K||^2, by a short power iteration; an
    // underestimate is caught by the backtracking below.
    let mut v = hash_vector(pixels);
    let mut kv = vec![0.0; m];
    let mut w = vec![0.0; pixels];
    let mut lip = 0.0;
    for _ in 0..8 {
        let nv = dot(&v, &v).sqrt();
        if !(nv > 0.0 && nv.is_finite()) {
            break;
        }
        for x in v.iter_mut() {
            *x /= nv;
        }
        apply(&v, &mut kv);
        apply_t(&kv, &mut w);
        lip = dot(&w, &w).sqrt();
        std::mem::swap(&mut v, &mut w);
    }
    if !(lip.is_finite() && lip > 0.0) {
        // No pixel reaches the data: the image is flat; return zeros like an empty fit.
        let z = vec![0.0; cols];
        return finish(problem, z, 0, StopReason::Converged, Some(lambda), Some(n));
    }
    let mut lip = lip * 1.05;

    let mut prox = TvProx::new(n);
    let mut x = vec![0.0; pixels];
    let mut kx = vec![0.0; m];
    let mut y = x.clone();
    let mut ky = kx.clone();
    let mut x_new = vec![0.0; pixels];
    let mut kx_new = vec![0.0; m];
    let mut grad = vec![0.0; pixels];
    let mut vstep = vec![0.0; pixels];
    let mut resid = vec![0.0; m];
    let mut t = 1.0f64;
    let mut iterations = 0;
    let mut stop = StopReason::MaxIterations;
    while iterations < options.max_iterations {
        for ((r, k), b) in resid.iter_mut().zip(&ky).zip(&b) {
            *r = k - b;
        }
        let fy = 0.5 * dot(&resid, &resid);
        apply_t(&resid, &mut grad);
        let mut accepted = false;
        for _ in 0..30 {
            for ((s, y), g) in vstep.iter_mut().zip(&y).zip(&grad) {
                *s = y - g / lip;
            }
            prox.run(
                &vstep,
                lambda / lip,
                options.inner_iterations,
                options.nonnegative,
                &mut x_new,
            );
            apply(&x_new, &mut kx_new);
            let fx: f64 = 0.5
                * kx_new
                    .iter()
                    .zip(&b)
                    .map(|(k, b)| (k - b) * (k - b))
                    .sum::<f64>();
            let mut lin = 0.0;
            let mut quad = 0.0;
            for ((xn, yv), g) in x_new.iter().zip(&y).zip(&grad) {
                let d = xn - yv;
                lin += g * d;
                quad += d * d;
            }
            if !(fx.is_finite() && lin.is_finite()) {
                break;
            }
            if fx <= fy + lin + 0.5 * lip * quad + 1e-12 * fy.abs() {
                accepted = true;
                break;
            }
            lip *= 2.0;
        }
        if !accepted || !all_finite(&x_new) {
            stop = StopReason::Breakdown;
            break;
        }
        iterations += 1;
        // Adaptive restart (O'Donoghue & Candes): momentum that points uphill is dropped.
        let mut uphill = 0.0;
        let mut change = 0.0;
        let mut size = 0.0;
        for ((xn, xo), yv) in x_new.iter().zip(&x).zip(&y) {
            uphill += (yv - xn) * (xn - xo);
            change += (xn - xo) * (xn - xo);
            size += xn * xn;
        }
        if uphill > 0.0 {
            t = 1.0;
        }
        let t_new = 0.5 * (1.0 + (1.0 + 4.0 * t * t).sqrt());
        let mom = (t - 1.0) / t_new;
        for i in 0..pixels {
            y[i] = x_new[i] + mom * (x_new[i] - x[i]);
        }
        for i in 0..m {
            ky[i] = kx_new[i] + mom * (kx_new[i] - kx[i]);
        }
        std::mem::swap(&mut x, &mut x_new);
        std::mem::swap(&mut kx, &mut kx_new);
        t = t_new;
        if change <= options.tolerance.max(0.0).powi(2) * size {
            stop = StopReason::Converged;
            break;
        }
    }
    let mut cells = vec![0.0; cols];
    grid.cell_means(&x, &mut cells);
    let z: Vec<f64> = cells
        .iter()
        .zip(&problem.gain)
        .map(|(r, g)| r * g)
        .collect();
    let mut sol = finish(problem, z, iterations, stop, Some(lambda), Some(n));
    // Cells the data cannot see (zero flat field) still have the grid's value.
    for (c, v) in sol.cells.iter_mut().enumerate() {
        if problem.gain[c] <= 0.0 && cells[c].is_finite() {
            *v = cells[c];
        }
    }
    sol
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::layout::LayoutSpec;

    #[test]
    fn the_bit_transpose_matches_the_naive_one() {
        let mut a = [0u64; 64];
        for (i, w) in a.iter_mut().enumerate() {
            *w = (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (i as u64) << 7;
        }
        let orig = a;
        transpose64(&mut a);
        for (i, row) in orig.iter().enumerate() {
            for (j, col) in a.iter().enumerate() {
                assert_eq!(row >> j & 1, col >> i & 1, "({i},{j})");
            }
        }
    }

    #[test]
    fn products_match_the_bit_by_bit_definition() {
        for (m, n) in [(1, 1), (7, 70), (130, 129), (64, 64)] {
            let set = PatternSet::bernoulli(3, m + 5, n);
            let used: Vec<usize> = (0..m + 5).filter(|i| i % 3 != 1).take(m).collect();
            let a = PatternMatrix::new(&set, &used);
            let x: Vec<f64> = (0..n).map(|c| (c as f64 * 0.37).sin()).collect();
            let y: Vec<f64> = (0..a.rows()).map(|r| (r as f64 * 0.11).cos()).collect();
            let mut ax = vec![0.0; a.rows()];
            let mut aty = vec![0.0; n];
            a.apply(&x, &mut ax);
            a.apply_transpose(&y, &mut aty);
            for (r, &pm) in used.iter().enumerate() {
                let want: f64 = (0..n).filter(|&c| set.bit(pm, c)).map(|c| x[c]).sum();
                assert!((ax[r] - want).abs() < 1e-12, "row {r}");
            }
            for (c, got) in aty.iter().enumerate() {
                let want: f64 = used
                    .iter()
                    .enumerate()
                    .filter(|(_, &pm)| set.bit(pm, c))
                    .map(|(r, _)| y[r])
                    .sum();
                assert!((got - want).abs() < 1e-12, "col {c}");
                let lit = used.iter().filter(|&&pm| set.bit(pm, c)).count();
                assert_eq!(a.lit(c) as usize, lit);
            }
        }
    }

    #[test]
    fn the_grid_map_is_a_weighted_mean_and_its_adjoint() {
        let layout = LayoutSpec::retina(8, 40, 25.0).build().expect("layout");
        let grid = CellGrid::new(&layout, 48);
        let ones = vec![1.0; 48 * 48];
        let mut cells = vec![0.0; layout.len()];
        grid.cell_means(&ones, &mut cells);
        assert!(cells.iter().all(|v| (v - 1.0).abs() < 1e-12));
        let x: Vec<f64> = (0..48 * 48).map(|i| (i as f64 * 0.01).sin()).collect();
        let y: Vec<f64> = (0..layout.len()).map(|i| (i as f64 * 0.3).cos()).collect();
        let mut wx = vec![0.0; layout.len()];
        let mut wty = vec![0.0; 48 * 48];
        grid.cell_means(&x, &mut wx);
        grid.spread(&y, &mut wty);
        assert!((dot(&wx, &y) - dot(&x, &wty)).abs() < 1e-9);
        let cart = LayoutSpec::cartesian(16, 16, 25.0).build().expect("layout");
        let g = CellGrid::new(&cart, 16);
        let mut out = vec![0.0; 256];
        g.cell_means(&x[..256], &mut out);
        assert_eq!(&out[..], &x[..256]);
    }

    #[test]
    fn the_tv_prox_flattens_noise_and_keeps_a_step() {
        let n = 16;
        let v: Vec<f64> = (0..n * n)
            .map(
                |k| if k % n < 8 { 1.0 } else { 0.0 } + 0.05 * ((k * 7919 % 13) as f64 - 6.0) / 6.0,
            )
            .collect();
        let mut prox = TvProx::new(n);
        let mut out = vec![0.0; n * n];
        prox.run(&v, 0.05, 200, false, &mut out);
        // The step alone has a TV of 16 (one unit jump per row); the noise doubles that.
        let tv_out = total_variation(n, &out);
        assert!(tv_out < 16.5, "{tv_out}");
        assert!(out[0] > 0.8 && out[n - 1] < 0.2);
        // It is the minimiser: no worse than the clean step, or than the input itself.
        let objective = |x: &[f64]| {
            0.5 * x
                .iter()
                .zip(&v)
                .map(|(a, b)| (a - b) * (a - b))
                .sum::<f64>()
                + 0.05 * total_variation(n, x)
        };
        let step: Vec<f64> = (0..n * n)
            .map(|k| if k % n < 8 { 1.0 } else { 0.0 })
            .collect();
        assert!(objective(&out) <= objective(&step) + 1e-9);
        assert!(objective(&out) <= objective(&v));
    }
}
