//! Fast correlation kernels over bit-packed binary patterns.
//!
//! The correlation reconstruction needs, per cell `c`, the lit count `n_c = sum_m A_mc` and, for
//! several weight vectors `w` (centred buckets of each slice, centred pattern powers for DGI), the
//! sums `sum_m A_mc w_m`. Looping over every lit bit costs about `M N / 2` scattered additions per
//! weight vector. Here the binary structure is used instead (the "four Russians" idea):
//!
//! * patterns are taken eight at a time (a *group*); for every 64-cell word column the 8 x 64 bit
//!   block is transposed so that each cell owns one byte holding its 8 pattern bits;
//! * per group a 256-entry table holds every subset sum of the 8 weights, for up to four weight
//!   vectors side by side (one table row is `[f64; 4]`, two SSE2 additions);
//! * every cell then adds `table[byte]`: one lookup replaces eight conditional additions, and the
//!   lit count is the popcount of the same byte (SWAR on whole words, eight cells at a time).
//!
//! Groups are handled [`GROUPS`] at a time so that each pass over the per-cell accumulators
//! (which live in L2 for large layouts) carries the work of 16 patterns, while the tables of
//! those groups still fit in L1. The 8 x 8 bit transpose leaves the cells of a column in
//! transposed order (cell `8k + r` sits at `8r + k`); the accumulators simply live in that
//! order and are put back in cell order once, when results are read out.
//!
//! Everything accumulates in `f64`. A table entry is a sum of at most 8 weights, so the error of a
//! result is bounded like the plain loop's: a few ulps of `sum_m A_mc |w_m|`.
//!
//! [`StreamingCorrelator`] folds patterns one at a time into the same accumulators (flushing
//! every 16 patterns through the grouped kernel) and keeps the buckets shifted, so its centred
//! numerators stay accurate on buckets with a huge pedestal and a tiny modulation.

use super::patterns::PatternSet;

/// Patterns per group: one byte of bits per cell.
const GROUP: usize = 8;
/// Groups handled per pass over the accumulators. Two groups (16 patterns) halve the accumulator
/// traffic of one group while their two 8 KiB tables still sit in L1 next to everything else;
/// four groups measured no faster (their 32 KiB of tables no longer fit).
pub const GROUPS: usize = 2;
/// Patterns per pass (a *set*).
const SET: usize = GROUP * GROUPS;
/// Weight vectors handled side by side in one table.
const MAX_LANES: usize = 4;
/// Groups whose byte counts fit in the 8-bit SWAR lit counters (31 x 8 = 248 <= 255).
const LIT8_GROUPS: usize = 31;

/// Why a kernel refused its inputs. Each names what does not match so the caller can tell a
/// programming error (lengths) from bad data (non-finite buckets).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum KernelError {
    /// A pattern index in `used` is past the end of the pattern set.
    #[error("pattern index {index} is out of range: the set holds {patterns} patterns")]
    PatternOutOfRange {
        /// The offending index.
        index: usize,
        /// Patterns in the set.
        patterns: usize,
    },
    /// A weight vector does not have one value per used pattern.
    #[error("weight vector {vector} has {found} values for {expected} used patterns")]
    WeightLength {
        /// Which weight vector.
        vector: usize,
        /// Used patterns.
        expected: usize,
        /// Values given.
        found: usize,
    },
    /// A pattern given to the streaming correlator has the wrong number of words.
    #[error("a pattern of {cells} cells needs {expected} words, got {found}")]
    PatternWords {
        /// Cells per pattern.
        cells: usize,
        /// Words needed.
        expected: usize,
        /// Words given.
        found: usize,
    },
    /// The streaming correlator got a bucket count that does not match its slices.
    #[error("{found} bucket values for {expected} slices")]
    BucketCount {
        /// Slices the correlator was made for.
        expected: usize,
        /// Values given.
        found: usize,
    },
    /// A bucket value is NaN or infinite; it would poison every later result.
    #[error("bucket of slice {slice} is not finite ({value})")]
    NonFiniteBucket {
        /// The slice.
        slice: usize,
        /// The value.
        value: f64,
    },
    /// More patterns than the 32-bit lit counters can count.
    #[error("{count} patterns exceed the 32-bit lit counters")]
    TooManyPatterns {
        /// Patterns asked for.
        count: usize,
    },
}

impl KernelError {
    /// A stable, machine-readable class of the error.
    pub fn kind(&self) -> &'static str {
        match self {
            KernelError::PatternOutOfRange { .. } => "pattern-out-of-range",
            KernelError::WeightLength { .. } => "weight-length",
            KernelError::PatternWords { .. } => "pattern-words",
            KernelError::BucketCount { .. } => "bucket-count",
            KernelError::NonFiniteBucket { .. } => "non-finite-bucket",
            KernelError::TooManyPatterns { .. } => "too-many-patterns",
        }
    }
}

/// Per-cell lit counts and weighted sums over a list of patterns: what the correlation needs from
/// the patterns, once per slice.
#[derive(Debug, Clone, PartialEq)]
pub struct LitSums {
    /// `lit[c]`: how many of the used patterns light cell `c`.
    pub lit: Vec<u32>,
    /// `sums[j][c] = sum_k A[used[k]][c] * weights[j][k]`, one vector per weight vector.
    pub sums: Vec<Vec<f64>>,
}

/// Per-cell lit counts and, for each weight vector, the per-cell weighted sums over the patterns
/// `used` (in that order; `weights[j][k]` belongs to pattern `used[k]`).
///
/// This is the grouped table kernel described in the module documentation; it agrees with
/// [`lit_sums_reference`] exactly in the counts and to a few ulps of `sum_m A_mc |w_m|` in the
/// sums. Bits past the last cell of a pattern are ignored. Non-finite weights propagate to the
/// cells their patterns light, as in the reference.
pub fn lit_sums(
    patterns: &PatternSet,
    used: &[usize],
    weights: &[&[f64]],
) -> Result<LitSums, KernelError> {
    validate(patterns, used, weights)?;
    let words = patterns.words_per_pattern();
    let zero = vec![0u64; words];
    let sets = used.len().div_ceil(SET);
    let mut acc = Accumulator::new(words, weights.len());
    let mut block = vec![[0u64; GROUPS]; words * GROUP];
    let mut set_weights = vec![0f64; weights.len() * SET];
    for s in 0..sets {
        let first = s * SET;
        let rows: [&[u64]; SET] = std::array::from_fn(|q| match used.get(first + q) {
            Some(&m) => patterns.pattern(m),
            None => &zero,
        });
        transpose_set(&rows, &mut block);
        for (j, w) in weights.iter().enumerate() {
            for (q, out) in set_weights[j * SET..(j + 1) * SET].iter_mut().enumerate() {
                *out = w.get(first + q).copied().unwrap_or(0.0);
            }
        }
        acc.add_set(&block, &set_weights);
    }
    Ok(acc.read_out(patterns.cells()))
}

/// The plain loop over lit bits, kept as the definition [`lit_sums`] is tested and benchmarked
/// against.
pub fn lit_sums_reference(
    patterns: &PatternSet,
    used: &[usize],
    weights: &[&[f64]],
) -> Result<LitSums, KernelError> {
    validate(patterns, used, weights)?;
    let n = patterns.cells();
    let mut lit = vec![0u32; n];
    let mut sums = vec![vec![0f64; n]; weights.len()];
    for (k, &m) in used.iter().enumerate() {
        for_each_lit(patterns.pattern(m), n, |c| {
            lit[c] += 1;
            for (s, w) in sums.iter_mut().zip(weights) {
                s[c] += w[k];
            }
        });
    }
    Ok(LitSums { lit, sums })
}

/// Per pattern and for each value vector, the sum of the values of the lit cells:
/// `out[j][k] = sum_c A[used[k]][c] * values[j][c]` (e.g. the power of each pattern under a flat
/// field, which DGI needs before it can centre it).
///
/// The same table idea runs the other way: per 64-cell word column, eight tables of the subset
/// sums of 8 cells' values, then one lookup per byte of every pattern. A value vector shorter
/// than the cells counts the missing cells as 0; extra values are ignored.
pub fn pattern_sums(
    patterns: &PatternSet,
    used: &[usize],
    values: &[&[f64]],
) -> Result<Vec<Vec<f64>>, KernelError> {
    validate(patterns, used, &[])?;
    let words = patterns.words_per_pattern();
    let cells = patterns.cells();
    let mut out = vec![vec![0f64; used.len()]; values.len()];
    let mut tables = vec![[0f64; 256]; 8];
    for (v, o) in values.iter().zip(out.iter_mut()) {
        for j in 0..words {
            for (b, table) in tables.iter_mut().enumerate() {
                let mut w = [0f64; 8];
                for (i, x) in w.iter_mut().enumerate() {
                    let c = j * 64 + b * 8 + i;
                    if c < cells {
                        *x = v.get(c).copied().unwrap_or(0.0);
                    }
                }
                build_table_1(table, &w);
            }
            for (s, &m) in o.iter_mut().zip(used) {
                let word = patterns.pattern(m).get(j).copied().unwrap_or(0);
                let mut t = 0.0;
                for (b, table) in tables.iter().enumerate() {
                    t += table[((word >> (8 * b)) & 0xff) as usize];
                }
                *s += t;
            }
        }
    }
    Ok(out)
}

/// The plain loop for [`pattern_sums`], kept for tests and benchmarks.
pub fn pattern_sums_reference(
    patterns: &PatternSet,
    used: &[usize],
    values: &[&[f64]],
) -> Result<Vec<Vec<f64>>, KernelError> {
    validate(patterns, used, &[])?;
    let n = patterns.cells();
    Ok(values
        .iter()
        .map(|v| {
            used.iter()
                .map(|&m| {
                    let mut s = 0.0;
                    for_each_lit(patterns.pattern(m), n, |c| {
                        s += v.get(c).copied().unwrap_or(0.0);
                    });
                    s
                })
                .collect()
        })
        .collect())
}

fn validate(patterns: &PatternSet, used: &[usize], weights: &[&[f64]]) -> Result<(), KernelError> {
    if u32::try_from(used.len()).is_err() {
        return Err(KernelError::TooManyPatterns { count: used.len() });
    }
    let len = patterns.len();
    if let Some(&index) = used.iter().find(|&&m| m >= len) {
        return Err(KernelError::PatternOutOfRange {
            index,
            patterns: len,
        });
    }
    if let Some((vector, w)) = weights
        .iter()
        .enumerate()
        .find(|(_, w)| w.len() != used.len())
    {
        return Err(KernelError::WeightLength {
            vector,
            expected: used.len(),
            found: w.len(),
        });
    }
    Ok(())
}

/// Calls `f` with the index of every set bit among the first `n` bits of `words`.
fn for_each_lit(words: &[u64], n: usize, mut f: impl FnMut(usize)) {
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

/// Where cell `c` lives in the accumulators: within its 64-cell column, cell `8k + r` sits at
/// `8r + k` (the order the 8 x 8 transpose leaves it in). The map is its own inverse.
#[inline]
fn position(c: usize) -> usize {
    let q = c % 64;
    c - q + (q % 8) * 8 + q / 8
}

/// Swaps the bits of `a` at `p + s` with those of `b` at `p`, for every `p` in `mask`.
#[inline(always)]
fn delta_swap(a: &mut u64, b: &mut u64, s: u32, mask: u64) {
    let t = ((*a >> s) ^ *b) & mask;
    *b ^= t;
    *a ^= t << s;
}

/// Transposes the eight 8 x 8 bit blocks of eight words at once: afterwards bit `8k + i` of word
/// `r` is what bit `8k + r` of word `i` was. With word `i` = pattern `i` of a group, byte `k` of
/// word `r` holds the group's 8 bits of cell `8k + r`.
#[inline(always)]
fn transpose8(x: &mut [u64; 8]) {
    const M1: u64 = 0x5555_5555_5555_5555;
    const M2: u64 = 0x3333_3333_3333_3333;
    const M4: u64 = 0x0f0f_0f0f_0f0f_0f0f;
    let [x0, x1, x2, x3, x4, x5, x6, x7] = x;
    delta_swap(x0, x1, 1, M1);
    delta_swap(x2, x3, 1, M1);
    delta_swap(x4, x5, 1, M1);
    delta_swap(x6, x7, 1, M1);
    delta_swap(x0, x2, 2, M2);
    delta_swap(x1, x3, 2, M2);
    delta_swap(x4, x6, 2, M2);
    delta_swap(x5, x7, 2, M2);
    delta_swap(x0, x4, 4, M4);
    delta_swap(x1, x5, 4, M4);
    delta_swap(x2, x6, 4, M4);
    delta_swap(x3, x7, 4, M4);
}

/// Transposes the 16 patterns of one set (`rows[q]` = words of pattern `q` of the set) into
/// `block[j * 8 + r][g]`: word `r` of column `j` of group `g`, as left by [`transpose8`].
fn transpose_set(rows: &[&[u64]; SET], block: &mut [[u64; GROUPS]]) {
    for (j, out) in block.chunks_exact_mut(GROUP).enumerate() {
        for g in 0..GROUPS {
            let mut x: [u64; 8] =
                std::array::from_fn(|i| rows[g * GROUP + i].get(j).copied().unwrap_or(0));
            transpose8(&mut x);
            for (o, &t) in out.iter_mut().zip(&x) {
                o[g] = t;
            }
        }
    }
}

/// Per byte of `x`, the number of set bits (each result byte is 0..=8).
#[inline(always)]
fn byte_popcounts(x: u64) -> u64 {
    let a = x - ((x >> 1) & 0x5555_5555_5555_5555);
    let b = (a & 0x3333_3333_3333_3333) + ((a >> 2) & 0x3333_3333_3333_3333);
    (b + (b >> 4)) & 0x0f0f_0f0f_0f0f_0f0f
}

/// Fills `table` with every subset sum of the 8 weight rows: `table[b] = sum_{i in b} w[i]`,
/// built by doubling (each step is a contiguous, vectorisable loop).
#[inline(always)]
fn build_table<const L: usize>(table: &mut [[f64; L]; 256], w: &[[f64; L]; 8]) {
    table[0] = [0.0; L];
    for (i, wi) in w.iter().enumerate() {
        let half = 1usize << i;
        let (lo, hi) = table.split_at_mut(half);
        for (h, l) in hi[..half].iter_mut().zip(lo.iter()) {
            for lane in 0..L {
                h[lane] = l[lane] + wi[lane];
            }
        }
    }
}

fn build_table_1(table: &mut [f64; 256], w: &[f64; 8]) {
    table[0] = 0.0;
    for (i, &wi) in w.iter().enumerate() {
        let half = 1usize << i;
        let (lo, hi) = table.split_at_mut(half);
        for (h, l) in hi[..half].iter_mut().zip(lo.iter()) {
            *h = l + wi;
        }
    }
}

/// Adds one set to the accumulators of one lane chunk: `tables[g]` are the subset-sum tables of
/// group `g`, `block` the set's transposed bits (see [`transpose_set`]), `acc` the chunk's
/// accumulators in position order.
#[inline(always)]
fn accumulate<const L: usize>(
    tables: &[[[f64; L]; 256]; GROUPS],
    block: &[[u64; GROUPS]],
    acc: &mut [[f64; L]],
) {
    for (tw, acc8) in block.iter().zip(acc.chunks_exact_mut(8)) {
        for (k, a) in acc8.iter_mut().enumerate() {
            let mut s = *a;
            for (table, &t) in tables.iter().zip(tw) {
                let e = &table[((t >> (8 * k)) & 0xff) as usize];
                for lane in 0..L {
                    s[lane] += e[lane];
                }
            }
            *a = s;
        }
    }
}

/// Up to [`MAX_LANES`] weight vectors accumulated together, `lanes` wide in memory.
#[derive(Debug, Clone)]
struct LaneChunk {
    /// Index of the first weight vector in the chunk.
    first: usize,
    /// Weight vectors actually in the chunk (a 3-vector chunk runs 4 wide, one lane idle).
    count: usize,
    /// Width in memory: 1, 2 or 4.
    lanes: usize,
    /// `positions * lanes` sums, position-major.
    acc: Vec<f64>,
}

impl LaneChunk {
    /// Adds one set; `weights[j * SET + q]` is the weight of pattern `q` of the set for vector
    /// `j` (all vectors, not just this chunk's).
    fn add_set(&mut self, block: &[[u64; GROUPS]], weights: &[f64]) {
        match self.lanes {
            1 => self.add_set_lanes::<1>(block, weights),
            2 => self.add_set_lanes::<2>(block, weights),
            _ => self.add_set_lanes::<MAX_LANES>(block, weights),
        }
    }

    fn add_set_lanes<const L: usize>(&mut self, block: &[[u64; GROUPS]], weights: &[f64]) {
        let mut tables = [[[0f64; L]; 256]; GROUPS];
        for (g, table) in tables.iter_mut().enumerate() {
            let mut w = [[0f64; L]; 8];
            for (i, row) in w.iter_mut().enumerate() {
                for (lane, x) in row.iter_mut().enumerate().take(self.count) {
                    *x = weights
                        .get((self.first + lane) * SET + g * GROUP + i)
                        .copied()
                        .unwrap_or(0.0);
                }
            }
            build_table(table, &w);
        }
        let (acc, _) = self.acc.as_chunks_mut::<L>();
        accumulate(&tables, block, acc);
    }

    /// The sum of lane `lane` at position `p`.
    #[inline]
    fn get(&self, p: usize, lane: usize) -> f64 {
        self.acc.get(p * self.lanes + lane).copied().unwrap_or(0.0)
    }
}

/// Running per-position lit counts and per-chunk weighted sums over the sets added so far.
#[derive(Debug, Clone)]
struct Accumulator {
    /// Lit counts flushed out of `lit8`, by position.
    lit: Vec<u32>,
    /// Eight 8-bit lit counters per word (one per position), filled for up to 31 groups.
    lit8: Vec<u64>,
    /// Groups counted in `lit8` since its last flush.
    lit8_groups: usize,
    chunks: Vec<LaneChunk>,
}

impl Accumulator {
    fn new(words: usize, vectors: usize) -> Self {
        let positions = words * 64;
        let mut chunks = Vec::new();
        let mut first = 0;
        while first < vectors {
            let count = (vectors - first).min(MAX_LANES);
            let lanes = match count {
                1 => 1,
                2 => 2,
                _ => MAX_LANES,
            };
            chunks.push(LaneChunk {
                first,
                count,
                lanes,
                acc: vec![0.0; positions * lanes],
            });
            first += count;
        }
        Self {
            lit: vec![0; positions],
            lit8: vec![0; words * GROUP],
            lit8_groups: 0,
            chunks,
        }
    }

    /// Adds one transposed set with its weights (`weights[j * SET + q]`).
    fn add_set(&mut self, block: &[[u64; GROUPS]], weights: &[f64]) {
        if self.lit8_groups + GROUPS > LIT8_GROUPS {
            self.flush_lit8();
        }
        for (c, tw) in self.lit8.iter_mut().zip(block) {
            for &t in tw {
                *c += byte_popcounts(t);
            }
        }
        self.lit8_groups += GROUPS;
        for chunk in &mut self.chunks {
            chunk.add_set(block, weights);
        }
    }

    fn flush_lit8(&mut self) {
        for (l8, lit) in self.lit8.iter_mut().zip(self.lit.chunks_exact_mut(8)) {
            for (k, l) in lit.iter_mut().enumerate() {
                *l += ((*l8 >> (8 * k)) & 0xff) as u32;
            }
            *l8 = 0;
        }
        self.lit8_groups = 0;
    }

    /// The lit count at position `p`.
    #[inline]
    fn lit_at(&self, p: usize) -> u32 {
        let pending = self
            .lit8
            .get(p / 8)
            .map_or(0, |w| ((w >> (8 * (p % 8))) & 0xff) as u32);
        self.lit.get(p).copied().unwrap_or(0) + pending
    }

    /// Which chunk and lane hold weight vector `j`.
    fn lane_of(&self, j: usize) -> Option<(&LaneChunk, usize)> {
        self.chunks
            .iter()
            .find(|ch| j >= ch.first && j < ch.first + ch.count)
            .map(|ch| (ch, j - ch.first))
    }

    /// Results in cell order for the first `cells` cells.
    fn read_out(&self, cells: usize) -> LitSums {
        let lit = (0..cells).map(|c| self.lit_at(position(c))).collect();
        let vectors = self.chunks.iter().map(|ch| ch.first + ch.count).max();
        let sums = (0..vectors.unwrap_or(0))
            .map(|j| match self.lane_of(j) {
                Some((ch, lane)) => (0..cells).map(|c| ch.get(position(c), lane)).collect(),
                None => vec![0.0; cells],
            })
            .collect();
        LitSums { lit, sums }
    }
}

/// Running bucket statistics of one slice, on buckets shifted by `shift`.
#[derive(Debug, Clone, Copy, Default)]
struct BucketStats {
    /// Patterns used in this slice.
    n: u64,
    /// The shift: the slice's first bucket, moved to the running mean when they drift apart.
    shift: f64,
    /// Running mean of `b - shift` (Welford).
    mean: f64,
    /// Running sum of squared deviations from the mean (Welford).
    m2: f64,
}

/// The state of a [`StreamingCorrelator`] read at one moment: per slice, what the two-pass
/// centred computation over the patterns pushed so far would give.
#[derive(Debug, Clone, PartialEq)]
pub struct CorrelationSnapshot {
    /// Patterns pushed so far (used or not in each slice).
    pub patterns: usize,
    /// Per cell, how many of all pushed patterns light it.
    pub lit: Vec<u32>,
    /// One entry per slice, in the order of the bucket values.
    pub slices: Vec<SliceStatistics>,
}

/// Centred correlation statistics of one slice.
#[derive(Debug, Clone, PartialEq)]
pub struct SliceStatistics {
    /// Patterns used in this slice (pushed with a bucket for it).
    pub patterns: usize,
    /// Per cell, how many of those patterns light it.
    pub lit: Vec<u32>,
    /// Per cell, the centred GI numerator `sum_m A_mc (b_m - mean b)` over the used patterns
    /// (divide by `patterns` for the paper's `G`). All zero when no pattern was used.
    pub numerator: Vec<f64>,
    /// Mean bucket over the used patterns (0 when none).
    pub bucket_mean: f64,
    /// Sum of squared bucket deviations from that mean (0 when none).
    pub bucket_m2: f64,
}

/// Folds patterns one at a time, each with one bucket value per slice, into running per-cell
/// statistics that can be read at any moment (live previews, stopping rules) without keeping the
/// patterns or repeating a two-pass computation.
///
/// Buckets are shifted by the slice's first bucket before anything is summed, so the sums hold
/// small numbers and the centred numerator `S_c - n_c mean(b - shift)` never subtracts two
/// large, nearly equal totals: a 1e12 pedestal with unit modulation keeps its digits. Should the
/// running mean wander from the shift by more than two standard deviations (drift, or an outlying
/// first pattern), the shift is moved to the mean and the sums are corrected once. Patterns are
/// buffered and folded 16 at a time through the grouped table kernel of [`lit_sums`].
///
/// For DGI, push the centred-ready pattern powers as extra "slices": their numerators are the
/// `sum_m A_mc (s_m - mean s)` DGI needs.
#[derive(Debug, Clone)]
pub struct StreamingCorrelator {
    cells: usize,
    words: usize,
    slices: usize,
    patterns: usize,
    acc: Accumulator,
    /// Words of the buffered patterns, `SET x words`.
    pending_bits: Vec<u64>,
    /// Shifted buckets of the buffered patterns, `weights[j * SET + q]` (0 where not used).
    pending_weights: Vec<f64>,
    pending: usize,
    stats: Vec<BucketStats>,
    /// Per slice, lit counts (by position) of the patterns not used in it; empty until one is.
    excluded: Vec<Vec<u32>>,
    /// Scratch for the transposed set.
    block: Vec<[u64; GROUPS]>,
}

/// Move the shift to the running mean when they are further apart than this many standard
/// deviations of the buckets.
const RECENTRE_SIGMAS: f64 = 2.0;

impl StreamingCorrelator {
    /// A correlator for patterns of `cells` cells and `slices` bucket values per pattern.
    pub fn new(cells: usize, slices: usize) -> Self {
        let words = cells.div_ceil(64);
        Self {
            cells,
            words,
            slices,
            patterns: 0,
            acc: Accumulator::new(words, slices),
            pending_bits: vec![0; SET * words],
            pending_weights: vec![0.0; slices * SET],
            pending: 0,
            stats: vec![BucketStats::default(); slices],
            excluded: vec![Vec::new(); slices],
            block: vec![[0; GROUPS]; words * GROUP],
        }
    }

    /// Cells per pattern.
    pub fn cells(&self) -> usize {
        self.cells
    }

    /// Bucket values expected per pattern.
    pub fn slices(&self) -> usize {
        self.slices
    }

    /// Patterns pushed so far.
    pub fn len(&self) -> usize {
        self.patterns
    }

    /// Whether no pattern was pushed yet.
    pub fn is_empty(&self) -> bool {
        self.patterns == 0
    }

    /// Folds in one pattern (`bits` packed as in [`PatternSet`]) with its bucket in every slice.
    pub fn push(&mut self, bits: &[u64], buckets: &[f64]) -> Result<(), KernelError> {
        self.check(bits, buckets.len())?;
        if let Some((slice, &value)) = buckets.iter().enumerate().find(|(_, b)| !b.is_finite()) {
            return Err(KernelError::NonFiniteBucket { slice, value });
        }
        self.fold(bits, |j| buckets.get(j).copied());
        Ok(())
    }

    /// Like [`push`](Self::push), but a slice whose bucket is `None` (e.g. the detector saturated
    /// inside it) does not use this pattern at all: neither its bucket nor its lit cells.
    pub fn push_partial(
        &mut self,
        bits: &[u64],
        buckets: &[Option<f64>],
    ) -> Result<(), KernelError> {
        self.check(bits, buckets.len())?;
        if let Some((slice, value)) = buckets
            .iter()
            .enumerate()
            .find_map(|(j, b)| b.filter(|v| !v.is_finite()).map(|v| (j, v)))
        {
            return Err(KernelError::NonFiniteBucket { slice, value });
        }
        self.fold(bits, |j| buckets.get(j).copied().flatten());
        Ok(())
    }

    fn check(&self, bits: &[u64], buckets: usize) -> Result<(), KernelError> {
        if bits.len() != self.words {
            return Err(KernelError::PatternWords {
                cells: self.cells,
                expected: self.words,
                found: bits.len(),
            });
        }
        if buckets != self.slices {
            return Err(KernelError::BucketCount {
                expected: self.slices,
                found: buckets,
            });
        }
        if self.patterns >= u32::MAX as usize {
            return Err(KernelError::TooManyPatterns {
                count: self.patterns + 1,
            });
        }
        Ok(())
    }

    fn fold(&mut self, bits: &[u64], bucket: impl Fn(usize) -> Option<f64>) {
        let q = self.pending;
        let words = self.words;
        let cells = self.cells;
        if let Some(slot) = self.pending_bits.get_mut(q * words..(q + 1) * words) {
            slot.copy_from_slice(bits);
        }
        for (j, st) in self.stats.iter_mut().enumerate() {
            let w = match bucket(j) {
                Some(b) => {
                    if st.n == 0 {
                        st.shift = b;
                    }
                    let d = b - st.shift;
                    st.n += 1;
                    let delta = d - st.mean;
                    st.mean += delta / st.n as f64;
                    st.m2 += delta * (d - st.mean);
                    d
                }
                None => {
                    let ex = &mut self.excluded[j];
                    if ex.is_empty() {
                        *ex = vec![0; words * 64];
                    }
                    for_each_lit(bits, cells, |c| {
                        if let Some(e) = ex.get_mut(position(c)) {
                            *e += 1;
                        }
                    });
                    0.0
                }
            };
            self.pending_weights[j * SET + q] = w;
        }
        self.pending += 1;
        self.patterns += 1;
        if self.pending == SET {
            self.flush();
        }
    }

    /// Folds the buffered patterns into the accumulators, then re-centres drifting slices.
    fn flush(&mut self) {
        fold_pending(
            &mut self.acc,
            &self.pending_bits,
            &self.pending_weights,
            self.pending,
            self.words,
            &mut self.block,
        );
        self.pending = 0;
        self.pending_weights.fill(0.0);
        for j in 0..self.slices {
            self.recentre_if_drifted(j);
        }
    }

    fn recentre_if_drifted(&mut self, j: usize) {
        let Some(st) = self.stats.get(j).copied() else {
            return;
        };
        if st.n == 0 {
            return;
        }
        let sigma = (st.m2 / st.n as f64).sqrt();
        if st.mean.abs() <= RECENTRE_SIGMAS * sigma {
            return;
        }
        // The new shift is a representable number near the mean; the step is taken as the exact
        // difference of the two shifts so that `b - shift` stays what the sums were built from.
        let new_shift = st.shift + st.mean;
        let step = new_shift - st.shift;
        if step == 0.0 {
            return;
        }
        let Some((ci, lane)) = self
            .acc
            .chunks
            .iter()
            .position(|ch| j >= ch.first && j < ch.first + ch.count)
            .map(|ci| (ci, j - self.acc.chunks[ci].first))
        else {
            return;
        };
        let positions = self.words * 64;
        let lit: Vec<u32> = (0..positions).map(|p| self.acc.lit_at(p)).collect();
        let excluded = &self.excluded[j];
        let chunk = &mut self.acc.chunks[ci];
        let lanes = chunk.lanes;
        for (p, &l) in lit.iter().enumerate() {
            let n = l - excluded.get(p).copied().unwrap_or(0);
            if let Some(s) = chunk.acc.get_mut(p * lanes + lane) {
                *s -= f64::from(n) * step;
            }
        }
        if let Some(st) = self.stats.get_mut(j) {
            st.shift = new_shift;
            st.mean -= step;
        }
    }

    /// The centred statistics over every pattern pushed so far.
    pub fn snapshot(&self) -> CorrelationSnapshot {
        let mut acc = self.acc.clone();
        let mut block = vec![[0; GROUPS]; self.words * GROUP];
        if self.pending > 0 {
            fold_pending(
                &mut acc,
                &self.pending_bits,
                &self.pending_weights,
                self.pending,
                self.words,
                &mut block,
            );
        }
        let lit_pos: Vec<u32> = (0..self.words * 64).map(|p| acc.lit_at(p)).collect();
        let lit: Vec<u32> = (0..self.cells)
            .map(|c| lit_pos.get(position(c)).copied().unwrap_or(0))
            .collect();
        let slices = (0..self.slices)
            .map(|j| {
                let st = self.stats.get(j).copied().unwrap_or_default();
                let excluded = self.excluded.get(j).map_or(&[][..], |e| &e[..]);
                let lane = acc.lane_of(j);
                let mut slice_lit = Vec::with_capacity(self.cells);
                let mut numerator = Vec::with_capacity(self.cells);
                for c in 0..self.cells {
                    let p = position(c);
                    let n = lit_pos.get(p).copied().unwrap_or(0)
                        - excluded.get(p).copied().unwrap_or(0);
                    slice_lit.push(n);
                    let s = lane.map_or(0.0, |(ch, l)| ch.get(p, l));
                    numerator.push(if st.n == 0 {
                        0.0
                    } else {
                        s - f64::from(n) * st.mean
                    });
                }
                SliceStatistics {
                    patterns: st.n as usize,
                    lit: slice_lit,
                    numerator,
                    bucket_mean: if st.n == 0 { 0.0 } else { st.shift + st.mean },
                    bucket_m2: st.m2,
                }
            })
            .collect();
        CorrelationSnapshot {
            patterns: self.patterns,
            lit,
            slices,
        }
    }
}

/// Transposes the first `pending` buffered patterns (the rest read as dark) and adds them.
fn fold_pending(
    acc: &mut Accumulator,
    bits: &[u64],
    weights: &[f64],
    pending: usize,
    words: usize,
    block: &mut [[u64; GROUPS]],
) {
    let rows: [&[u64]; SET] = std::array::from_fn(|q| {
        if q < pending {
            bits.get(q * words..(q + 1) * words).unwrap_or(&[])
        } else {
            &[]
        }
    });
    transpose_set(&rows, block);
    acc.add_set(block, weights);
}
