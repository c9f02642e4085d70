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
//!   vectors side by side (one table row is four `f64`, two 16-byte-aligned SSE2 additions
//!   straight from memory);
//! * every cell then adds `table[byte]`: one lookup replaces eight conditional additions, and the
//!   lit count is the popcount of the same byte (SWAR, eight cells per word, two words per SSE2
//!   register).
//!
//! Four groups (a *set*, 32 patterns) are added per pass over the per-cell accumulators, which
//! for large layouts live in L2: a cell's four lookups are summed in registers and the
//! accumulator is loaded and stored once per 32 patterns. The 8 x 8 bit transpose leaves the
//! cells of a column in transposed order (cell `8k + r` sits at `8r + k`); the accumulators
//! simply live in that order and are put back in cell order once, when results are read out.
//!
//! Only safe, portable Rust: the inner loops are written so that LLVM vectorises them for the
//! baseline x86-64 target (SSE2); a build for a wider target gets wider vectors for free.
//!
//! Everything accumulates in `f64`. A table entry is a sum of at most 8 weights, so the error of a
//! result is bounded like the plain loop's: a few ulps of `sum_m A_mc |w_m|`.
//!
//! [`StreamingCorrelator`] folds patterns one at a time into the same accumulators (flushing
//! every 32 patterns through the grouped kernel) and keeps the buckets shifted, so its centred
//! numerators stay accurate on buckets with a huge pedestal and a tiny modulation.

use super::patterns::PatternSet;

/// Patterns per group: one byte of bits per cell.
const GROUP: usize = 8;
/// Groups handled per pass over the accumulators. Measured on cartesian 64x64 with 4 weight
/// vectors (8 KiB of tables per group): 1 group 1.04 ms, 2: 0.88, 3: 0.80, 4: 0.77, 6: 0.84,
/// 8: 0.89. More groups save accumulator loads and stores until their tables crowd L1 out.
const GROUPS: usize = 4;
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
/// the patterns, once per slice. `T` is `f64`, or `u64` for the exact integer kernel.
#[derive(Debug, Clone, PartialEq)]
pub struct LitSums<T = f64> {
    /// `lit[c]`: how many of the used patterns light cell `c`.
    pub lit: Vec<u32>,
    /// `sums[j][c] = sum_k A[used[k]][c] * weights[j][k]`, one vector per weight vector.
    pub sums: Vec<Vec<T>>,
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
    let mut acc = Accumulator::new(words, weights.len());
    let mut block = vec![Tile::default(); words.div_ceil(2)];
    let mut set_weights = vec![0f64; weights.len() * SET];
    for s in 0..used.len().div_ceil(SET) {
        let first = s * SET;
        transpose_used_set(patterns, used, first, &zero, &mut block);
        for (j, w) in weights.iter().enumerate() {
            for (q, out) in set_weights[j * SET..(j + 1) * SET].iter_mut().enumerate() {
                *out = w.get(first + q).copied().unwrap_or(0.0);
            }
        }
        acc.add_set(&block, &set_weights);
    }
    Ok(acc.read_out(patterns.cells()))
}

/// Patterns per independent piece of [`lit_sums_parallel`]: a multiple of the 32-pattern set, and
/// large enough that a piece outweighs its read-out and merge (about 5 % of a 64 x 64 piece).
pub const PARALLEL_CHUNK: usize = 1024;

/// [`lit_sums`] split into pieces of [`PARALLEL_CHUNK`] patterns that rayon may run on different
/// threads. The split depends only on the number of patterns, never on the thread count, so the
/// result is the same bit for bit with one thread or many; on one thread it costs one extra
/// read-out and merge per piece.
pub fn lit_sums_parallel(
    patterns: &PatternSet,
    used: &[usize],
    weights: &[&[f64]],
) -> Result<LitSums, KernelError> {
    validate(patterns, used, weights)?;
    if used.len() <= PARALLEL_CHUNK {
        return lit_sums(patterns, used, weights);
    }
    let mid = (used.len() / PARALLEL_CHUNK / 2).max(1) * PARALLEL_CHUNK;
    let low: Vec<&[f64]> = weights.iter().map(|w| &w[..mid]).collect();
    let high: Vec<&[f64]> = weights.iter().map(|w| &w[mid..]).collect();
    let (a, b) = rayon::join(
        || lit_sums_parallel(patterns, &used[..mid], &low),
        || lit_sums_parallel(patterns, &used[mid..], &high),
    );
    let (mut a, b) = (a?, b?);
    a.merge(&b);
    Ok(a)
}

/// [`pattern_sums`] with the patterns split into pieces for rayon; every output belongs to one
/// pattern, so the result does not depend on the split at all.
pub fn pattern_sums_parallel(
    patterns: &PatternSet,
    used: &[usize],
    values: &[&[f64]],
) -> Result<Vec<Vec<f64>>, KernelError> {
    validate::<f64>(patterns, used, &[])?;
    if used.len() <= PARALLEL_CHUNK {
        return pattern_sums(patterns, used, values);
    }
    let mid = (used.len() / PARALLEL_CHUNK / 2).max(1) * PARALLEL_CHUNK;
    let (a, b) = rayon::join(
        || pattern_sums_parallel(patterns, &used[..mid], values),
        || pattern_sums_parallel(patterns, &used[mid..], values),
    );
    let (mut a, b) = (a?, b?);
    for (x, y) in a.iter_mut().zip(b) {
        x.extend(y);
    }
    Ok(a)
}

/// Largest weight [`lit_sums_counts`] takes: 32 of them (one set) must fit a 16-bit lane.
pub const MAX_COUNT_WEIGHT: u64 = 2047;

impl<T: Copy + std::ops::AddAssign> LitSums<T> {
    /// Adds the counts and sums of `other` (the same cells and vectors, other patterns).
    fn merge(&mut self, other: &Self) {
        for (x, y) in self.lit.iter_mut().zip(&other.lit) {
            *x += y;
        }
        for (sa, sb) in self.sums.iter_mut().zip(&other.sums) {
            for (x, y) in sa.iter_mut().zip(sb) {
                *x += *y;
            }
        }
    }
}

/// Per-cell lit counts and exact per-cell sums of small non-negative integer weights, such as
/// raw (uncentred) buckets of photon counts.
pub type CountSums = LitSums<u64>;

/// [`lit_sums`] for integer weights of at most [`MAX_COUNT_WEIGHT`], exact. Returns `Ok(None)`
/// when a weight is larger (the caller then uses the `f64` kernel).
///
/// Four 16-bit lanes (one weight vector each) share one `u64`, so a table entry is 8 bytes
/// instead of 32 and the four tables of a set fit in 8 KiB of L1; one lookup is one scalar load
/// and one add for all four vectors. A lane holds at most `32 * 2047 < 2^16` per set, and the
/// packed accumulators are spilled into per-lane `u64` totals before any lane can overflow.
/// Centring afterwards in integers (`M S_c - n_c sum_m b_m`) is exact, unlike subtracting a
/// mean in `f64`.
pub fn lit_sums_counts(
    patterns: &PatternSet,
    used: &[usize],
    weights: &[&[u64]],
) -> Result<Option<CountSums>, KernelError> {
    validate(patterns, used, weights)?;
    let largest = weights
        .iter()
        .flat_map(|w| w.iter())
        .copied()
        .max()
        .unwrap_or(0);
    if largest > MAX_COUNT_WEIGHT {
        return Ok(None);
    }
    // Sets a packed accumulator can take before a lane could pass 2^16 - 1.
    let per_spill = (u64::from(u16::MAX) / (SET as u64 * largest.max(1))).max(1) as usize;
    let words = patterns.words_per_pattern();
    let positions = words * 64;
    let cells = patterns.cells();
    let zero = vec![0u64; words];
    let sets = used.len().div_ceil(SET);
    let mut lit = Accumulator::new(words, 0);
    let mut block = vec![Tile::default(); words.div_ceil(2)];
    let mut sums = vec![vec![0u64; cells]; weights.len()];
    let mut packed = vec![0u64; positions];
    let mut tables = [[0u64; 256]; GROUPS];
    for (chunk_index, chunk) in weights.chunks(4).enumerate() {
        let first_vector = chunk_index * 4;
        let mut totals = vec![[0u64; 4]; positions];
        packed.fill(0);
        let mut pending = 0;
        for s in 0..sets {
            let first = s * SET;
            transpose_used_set(patterns, used, first, &zero, &mut block);
            if chunk_index == 0 {
                lit.add_set(&block, &[]);
            }
            for (g, table) in tables.iter_mut().enumerate() {
                let w: [u64; GROUP] = std::array::from_fn(|i| {
                    chunk.iter().enumerate().fold(0u64, |acc, (lane, v)| {
                        acc | (v.get(first + g * GROUP + i).copied().unwrap_or(0) << (16 * lane))
                    })
                });
                build_table_packed(table, &w);
            }
            accumulate(&tables, &block, &mut packed);
            pending += 1;
            if pending == per_spill || s + 1 == sets {
                for (t, p) in totals.iter_mut().zip(packed.iter_mut()) {
                    for (lane, t) in t.iter_mut().enumerate() {
                        *t += (*p >> (16 * lane)) & 0xffff;
                    }
                    *p = 0;
                }
                pending = 0;
            }
        }
        for (lane, out) in sums
            .iter_mut()
            .skip(first_vector)
            .take(chunk.len())
            .enumerate()
        {
            for (c, o) in out.iter_mut().enumerate() {
                *o = totals.get(position(c)).map_or(0, |t| t[lane]);
            }
        }
    }
    if weights.is_empty() {
        for s in 0..sets {
            transpose_used_set(patterns, used, s * SET, &zero, &mut block);
            lit.add_set(&block, &[]);
        }
    }
    Ok(Some(CountSums {
        lit: lit.read_out(cells).lit,
        sums,
    }))
}

/// [`lit_sums_counts`] split into pieces of [`PARALLEL_CHUNK`] patterns for rayon. Integer sums
/// do not depend on the order of addition, so the result is exact whatever the split.
pub fn lit_sums_counts_parallel(
    patterns: &PatternSet,
    used: &[usize],
    weights: &[&[u64]],
) -> Result<Option<CountSums>, KernelError> {
    if used.len() <= PARALLEL_CHUNK || weights.iter().any(|w| w.len() != used.len()) {
        return lit_sums_counts(patterns, used, weights);
    }
    let mid = (used.len() / PARALLEL_CHUNK / 2).max(1) * PARALLEL_CHUNK;
    let low: Vec<&[u64]> = weights.iter().map(|w| &w[..mid]).collect();
    let high: Vec<&[u64]> = weights.iter().map(|w| &w[mid..]).collect();
    let (a, b) = rayon::join(
        || lit_sums_counts_parallel(patterns, &used[..mid], &low),
        || lit_sums_counts_parallel(patterns, &used[mid..], &high),
    );
    let (Some(mut a), Some(b)) = (a?, b?) else {
        return Ok(None);
    };
    a.merge(&b);
    Ok(Some(a))
}

/// Subset sums of eight packed weights by doubling: `table[b] = sum_{i in b} w[i]`, lane-wise
/// (no lane overflows: the caller bounds every lane's total).
#[inline(always)]
fn build_table_packed(table: &mut [u64; 256], w: &[u64; GROUP]) {
    table[0] = 0;
    for (i, &wi) in w.iter().enumerate() {
        let half = 1usize << i;
        let (lo, hi) = table.split_at_mut(half);
        for (h, &l) in hi[..half].iter_mut().zip(lo.iter()) {
            *h = l + wi;
        }
    }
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
    validate::<f64>(patterns, used, &[])?;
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
    validate::<f64>(patterns, used, &[])?;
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

fn validate<T>(patterns: &PatternSet, used: &[usize], weights: &[&[T]]) -> Result<(), KernelError> {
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

/// Swaps the bits of `a` at `p + s` with those of `b` at `p`, for every `p` in `mask`; two
/// independent columns at once (one SSE2 register).
#[inline(always)]
fn delta_swap(a: &mut [u64; 2], b: &mut [u64; 2], s: u32, mask: u64) {
    for (a, b) in a.iter_mut().zip(b.iter_mut()) {
        let t = ((*a >> s) ^ *b) & mask;
        *b ^= t;
        *a ^= t << s;
    }
}

/// Transposes the 8 x 8 bit blocks of eight words, for two columns at once: afterwards bit
/// `8k + i` of word `r` is what bit `8k + r` of word `i` was. With word `i` = pattern `i` of a
/// group, byte `k` of word `r` holds the group's 8 bits of cell `8k + r`.
#[inline(always)]
fn transpose8(x: &mut [[u64; 2]; 8]) {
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

/// One column pair of a transposed set: `tile[g][r][h]` is word `r` (as left by
/// [`transpose8`]) of group `g` in column `2 jp + h`.
type Tile = [[[u64; 2]; GROUP]; GROUPS];

/// Transposes the patterns of one set (`rows[q]` = words of pattern `q` of the set; a short or
/// empty row reads as dark) into `tiles[jp]`, one [`Tile`] per column pair. Each operand is one
/// 16-byte load and each result one 16-byte store.
fn transpose_set(rows: &[&[u64]; SET], tiles: &mut [Tile]) {
    let pairs: [&[[u64; 2]]; SET] = std::array::from_fn(|q| rows[q].as_chunks::<2>().0);
    let full = pairs
        .iter()
        .map(|p| p.len())
        .min()
        .unwrap_or(0)
        .min(tiles.len());
    let (body, tail) = tiles.split_at_mut(full);
    for (jp, tile) in body.iter_mut().enumerate() {
        for (out, group) in tile.iter_mut().zip(pairs.chunks_exact(GROUP)) {
            // Transposed in registers, then stored: in place it would go word by word.
            let mut x: [[u64; 2]; GROUP] = std::array::from_fn(|i| group[i][jp]);
            transpose8(&mut x);
            *out = x;
        }
    }
    // The last, odd column, or short rows: word by word.
    for (jt, tile) in tail.iter_mut().enumerate() {
        let j = 2 * (full + jt);
        for (out, group) in tile.iter_mut().zip(rows.chunks_exact(GROUP)) {
            let mut x: [[u64; 2]; GROUP] = std::array::from_fn(|i| {
                [
                    group[i].get(j).copied().unwrap_or(0),
                    group[i].get(j + 1).copied().unwrap_or(0),
                ]
            });
            transpose8(&mut x);
            *out = x;
        }
    }
}

/// Transposes the set of `used` patterns starting at `first` (missing ones read as `dark`).
fn transpose_used_set(
    patterns: &PatternSet,
    used: &[usize],
    first: usize,
    dark: &[u64],
    tiles: &mut [Tile],
) {
    let rows: [&[u64]; SET] = std::array::from_fn(|q| match used.get(first + q) {
        Some(&m) => patterns.pattern(m),
        None => dark,
    });
    transpose_set(&rows, tiles);
}

/// Per byte of `x`, the number of set bits (each result byte is 0..=8).
#[inline(always)]
fn byte_popcounts(x: u64) -> u64 {
    let a = x - ((x >> 1) & 0x5555_5555_5555_5555);
    let b = (a & 0x3333_3333_3333_3333) + ((a >> 2) & 0x3333_3333_3333_3333);
    (b + (b >> 4)) & 0x0f0f_0f0f_0f0f_0f0f
}

/// Two `f64` lanes, aligned so SSE2 can add them straight from memory (`addpd m128`); one
/// table entry or one accumulator is `P` of these.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
#[repr(C, align(16))]
struct Pair([f64; 2]);

impl Pair {
    #[inline(always)]
    fn add(&mut self, o: &Pair) {
        self.0[0] += o.0[0];
        self.0[1] += o.0[1];
    }
}

/// Fills `table` with every subset sum of the 8 weight rows: `table[b] = sum_{i in b} w[i]`,
/// built by doubling (each step is a contiguous, vectorisable loop).
#[inline(always)]
fn build_table<const P: usize>(table: &mut [[Pair; P]; 256], w: &[[Pair; P]; 8]) {
    table[0] = [Pair::default(); P];
    for (i, wi) in w.iter().enumerate() {
        let half = 1usize << i;
        let (lo, hi) = table.split_at_mut(half);
        for (h, l) in hi[..half].iter_mut().zip(lo.iter()) {
            for p in 0..P {
                h[p] = l[p];
                h[p].add(&wi[p]);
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
/// group `g`, `tiles` the set's transposed bits (see [`transpose_set`]), `acc` the chunk's
/// accumulators in position order.
#[inline(always)]
fn accumulate<E: TableEntry>(tables: &[[E; 256]; GROUPS], tiles: &[Tile], acc: &mut [E]) {
    let (rows, _) = acc.as_chunks_mut::<8>();
    let (columns, _) = rows.as_chunks_mut::<8>();
    for (j, column) in columns.iter_mut().enumerate() {
        let Some(tile) = tiles.get(j / 2) else {
            break;
        };
        let h = j % 2;
        for (r, row) in column.iter_mut().enumerate() {
            let tw: [u64; GROUPS] = std::array::from_fn(|g| tile[g][r][h]);
            for (k, a) in row.iter_mut().enumerate() {
                let mut s = *a;
                for (table, &t) in tables.iter().zip(&tw) {
                    s.add_entry(&table[((t >> (8 * k)) & 0xff) as usize]);
                }
                *a = s;
            }
        }
    }
}

/// A table entry and accumulator of [`accumulate`]: `P` pairs of `f64` lanes, or four packed
/// 16-bit integer lanes in a `u64` (their sums never carry across lanes: the caller bounds
/// them).
trait TableEntry: Copy {
    fn add_entry(&mut self, other: &Self);
}

impl<const P: usize> TableEntry for [Pair; P] {
    #[inline(always)]
    fn add_entry(&mut self, other: &Self) {
        for (a, b) in self.iter_mut().zip(other) {
            a.add(b);
        }
    }
}

impl TableEntry for u64 {
    #[inline(always)]
    fn add_entry(&mut self, other: &Self) {
        *self += *other;
    }
}

/// Up to [`MAX_LANES`] weight vectors accumulated together, `pairs` [`Pair`]s wide in memory.
#[derive(Debug, Clone)]
struct LaneChunk {
    /// Index of the first weight vector in the chunk.
    first: usize,
    /// Weight vectors actually in the chunk (1..=4; odd counts leave one lane idle).
    count: usize,
    /// Width in memory: 1 or 2 pairs.
    pairs: usize,
    /// `positions * pairs` sums, position-major.
    acc: Vec<Pair>,
    /// The set's tables, `GROUPS x 256 x pairs`, kept to avoid clearing 16 KiB per set.
    tables: Vec<Pair>,
}

impl LaneChunk {
    fn new(first: usize, count: usize, positions: usize) -> Self {
        let pairs = count.div_ceil(2);
        Self {
            first,
            count,
            pairs,
            acc: vec![Pair::default(); positions * pairs],
            tables: vec![Pair::default(); GROUPS * 256 * pairs],
        }
    }

    /// Adds one set; `weights[j * SET + q]` is the weight of pattern `q` of the set for vector
    /// `j` (all vectors, not just this chunk's).
    fn add_set(&mut self, block: &[Tile], weights: &[f64]) {
        match self.pairs {
            1 => self.add_set_pairs::<1>(block, weights),
            _ => self.add_set_pairs::<2>(block, weights),
        }
    }

    fn add_set_pairs<const P: usize>(&mut self, block: &[Tile], weights: &[f64]) {
        let (tables, _) = self.tables.as_chunks_mut::<P>();
        let (tables, _) = tables.as_chunks_mut::<256>();
        let Ok(tables) = <&mut [[[Pair; P]; 256]; GROUPS]>::try_from(tables) else {
            return;
        };
        for (g, table) in tables.iter_mut().enumerate() {
            let mut w = [[Pair::default(); P]; 8];
            for (i, row) in w.iter_mut().enumerate() {
                for lane in 0..self.count {
                    let x = weights
                        .get((self.first + lane) * SET + g * GROUP + i)
                        .copied()
                        .unwrap_or(0.0);
                    if let Some(pair) = row.get_mut(lane / 2) {
                        pair.0[lane % 2] = x;
                    }
                }
            }
            build_table(table, &w);
        }
        let (acc, _) = self.acc.as_chunks_mut::<P>();
        accumulate(tables, block, acc);
    }

    /// The sum of lane `lane` at position `p`.
    #[inline]
    fn get(&self, p: usize, lane: usize) -> f64 {
        self.acc
            .get(p * self.pairs + lane / 2)
            .map_or(0.0, |pair| pair.0[lane % 2])
    }

    /// Mutable access to the sum of lane `lane` at position `p`.
    #[inline]
    fn get_mut(&mut self, p: usize, lane: usize) -> Option<&mut f64> {
        self.acc
            .get_mut(p * self.pairs + lane / 2)
            .map(|pair| &mut pair.0[lane % 2])
    }
}

/// Running per-position lit counts and per-chunk weighted sums over the sets added so far.
#[derive(Debug, Clone)]
struct Accumulator {
    /// Lit counts flushed out of `lit8`, by position.
    lit: Vec<u32>,
    /// 8-bit lit counters, one per position, filled for up to 31 groups: byte `k` of
    /// `lit8[jp][r][h]` counts position `8r + k` of column `2 jp + h` (the [`Tile`] layout, so
    /// the counting runs two columns per SSE2 register).
    lit8: Vec<[[u64; 2]; GROUP]>,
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
            chunks.push(LaneChunk::new(first, count, positions));
            first += count;
        }
        Self {
            lit: vec![0; positions],
            lit8: vec![[[0; 2]; GROUP]; words.div_ceil(2)],
            lit8_groups: 0,
            chunks,
        }
    }

    /// Adds one transposed set with its weights (`weights[j * SET + q]`).
    fn add_set(&mut self, block: &[Tile], weights: &[f64]) {
        if self.lit8_groups + GROUPS > LIT8_GROUPS {
            self.flush_lit8();
        }
        for (counters, tile) in self.lit8.iter_mut().zip(block) {
            // Copied in and out so the counting runs in registers, two columns per SSE2 register.
            let mut c = *counters;
            for group in tile {
                for (c, t) in c.iter_mut().zip(group) {
                    for (c, &t) in c.iter_mut().zip(t) {
                        *c += byte_popcounts(t);
                    }
                }
            }
            *counters = c;
        }
        self.lit8_groups += GROUPS;
        for chunk in &mut self.chunks {
            chunk.add_set(block, weights);
        }
    }

    fn flush_lit8(&mut self) {
        let (rows, _) = self.lit.as_chunks_mut::<8>();
        let (columns, _) = rows.as_chunks_mut::<GROUP>();
        for (j, column) in columns.iter_mut().enumerate() {
            let Some(counters) = self.lit8.get(j / 2) else {
                break;
            };
            for (row, c) in column.iter_mut().zip(counters) {
                let c = c[j % 2];
                for (k, l) in row.iter_mut().enumerate() {
                    *l += ((c >> (8 * k)) & 0xff) as u32;
                }
            }
        }
        self.lit8.fill([[0; 2]; GROUP]);
        self.lit8_groups = 0;
    }

    /// The lit count at position `p`.
    #[inline]
    fn lit_at(&self, p: usize) -> u32 {
        let (j, r, k) = (p / 64, p % 64 / 8, p % 8);
        let pending = self
            .lit8
            .get(j / 2)
            .map_or(0, |c| ((c[r][j % 2] >> (8 * k)) & 0xff) as u32);
        self.lit.get(p).copied().unwrap_or(0) + pending
    }

    /// Which chunk and lane hold weight vector `j`.
    fn lane_of(&self, j: usize) -> Option<(usize, usize)> {
        self.chunks
            .iter()
            .position(|ch| j >= ch.first && j < ch.first + ch.count)
            .map(|ci| (ci, j - self.chunks[ci].first))
    }

    /// Results in cell order for the first `cells` cells.
    fn read_out(&self, cells: usize) -> LitSums {
        let mut lit = vec![0u32; cells];
        for (c, l) in lit.iter_mut().enumerate() {
            *l = self.lit_at(position(c));
        }
        let vectors = self.chunks.iter().map(|ch| ch.first + ch.count).max();
        let mut sums = vec![vec![0f64; cells]; vectors.unwrap_or(0)];
        for ch in &self.chunks {
            // Positions in order (sequential reads), cells scattered within each column.
            for (p, pairs) in ch.acc.chunks_exact(ch.pairs).enumerate() {
                let c = position(p);
                if c >= cells {
                    continue;
                }
                for (lane, out) in sums.iter_mut().skip(ch.first).take(ch.count).enumerate() {
                    if let (Some(pair), Some(o)) = (pairs.get(lane / 2), out.get_mut(c)) {
                        *o = pair.0[lane % 2];
                    }
                }
            }
        }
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
/// buffered and folded 32 at a time through the grouped table kernel of [`lit_sums`].
///
/// For DGI, push each pattern's power (under the slice's flat field, see [`pattern_sums`]) as one
/// more bucket value: its numerator is the `sum_m A_mc (s_m - mean s)` DGI needs.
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
    block: Vec<Tile>,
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
            block: vec![Tile::default(); words.div_ceil(2)],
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
            self.words,
            &mut self.block,
        );
        self.pending = 0;
        // Empty slots must read as dark patterns of weight 0 in a snapshot's partial set.
        self.pending_bits.fill(0);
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
        let Some((ci, lane)) = self.acc.lane_of(j) else {
            return;
        };
        let positions = self.words * 64;
        let lit: Vec<u32> = (0..positions).map(|p| self.acc.lit_at(p)).collect();
        let excluded = self.excluded.get(j).map_or(&[][..], |e| &e[..]);
        let Some(chunk) = self.acc.chunks.get_mut(ci) else {
            return;
        };
        for (p, &l) in lit.iter().enumerate() {
            let n = l.saturating_sub(excluded.get(p).copied().unwrap_or(0));
            if let Some(s) = chunk.get_mut(p, lane) {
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
        // Buffered patterns are folded into a copy; with none buffered the state is read as is.
        let folded;
        let acc = if self.pending > 0 {
            let mut copy = self.acc.clone();
            fold_pending(
                &mut copy,
                &self.pending_bits,
                &self.pending_weights,
                self.words,
                &mut vec![Tile::default(); self.words.div_ceil(2)],
            );
            folded = copy;
            &folded
        } else {
            &self.acc
        };
        let cells = self.cells;
        let mut lit = vec![0u32; cells];
        for (c, l) in lit.iter_mut().enumerate() {
            *l = acc.lit_at(position(c));
        }
        let mut slices: Vec<SliceStatistics> = self
            .stats
            .iter()
            .zip(&self.excluded)
            .map(|(st, excluded)| SliceStatistics {
                patterns: st.n as usize,
                lit: if excluded.is_empty() {
                    lit.clone()
                } else {
                    lit.iter()
                        .enumerate()
                        .map(|(c, &l)| {
                            l.saturating_sub(excluded.get(position(c)).copied().unwrap_or(0))
                        })
                        .collect()
                },
                numerator: vec![0.0; cells],
                bucket_mean: if st.n == 0 { 0.0 } else { st.shift + st.mean },
                bucket_m2: st.m2,
            })
            .collect();
        for ch in &acc.chunks {
            let stats = self.stats.iter().skip(ch.first).take(ch.count);
            for (lane, (slice, st)) in slices.iter_mut().skip(ch.first).zip(stats).enumerate() {
                if st.n == 0 {
                    continue;
                }
                for (c, (out, &n)) in slice.numerator.iter_mut().zip(&slice.lit).enumerate() {
                    *out = ch.get(position(c), lane) - f64::from(n) * st.mean;
                }
            }
        }
        CorrelationSnapshot {
            patterns: self.patterns,
            lit,
            slices,
        }
    }
}

/// Transposes the buffered set (slots not filled yet are zero: dark, weight 0) and adds it.
fn fold_pending(
    acc: &mut Accumulator,
    bits: &[u64],
    weights: &[f64],
    words: usize,
    block: &mut [Tile],
) {
    let rows: [&[u64]; SET] =
        std::array::from_fn(|q| bits.get(q * words..(q + 1) * words).unwrap_or(&[]));
    transpose_set(&rows, block);
    acc.add_set(block, weights);
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A small deterministic generator (xorshift64*), so the test data need no extra crate.
    struct Rng(u64);

    impl Rng {
        fn new(seed: u64) -> Self {
            Self(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1)
        }
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
        }
        /// Uniform in [-1, 1).
        fn unit(&mut self) -> f64 {
            (self.next() >> 11) as f64 / (1u64 << 52) as f64 - 1.0
        }
        fn below(&mut self, n: u64) -> u64 {
            self.next() % n
        }
    }

    /// `m` patterns of `cells` cells: mostly Bernoulli(1/2), some all lit, all dark or sparse,
    /// and with garbage in the unused high bits of the last word (which must be ignored).
    fn patterns(seed: u64, m: usize, cells: usize) -> PatternSet {
        let mut rng = Rng::new(seed);
        let mut set = PatternSet::new(cells);
        let words = cells.div_ceil(64);
        for _ in 0..m {
            let mode = rng.below(8);
            let row: Vec<u64> = (0..words)
                .map(|_| match mode {
                    0 => u64::MAX,
                    1 => 0,
                    2 => rng.next() & rng.next() & rng.next(),
                    _ => rng.next(),
                })
                .collect();
            set.push_words(&row);
        }
        set
    }

    /// Per cell, `sum_k A[used[k]][c] |w_k|`: the scale a rounding error is measured against.
    fn scales(set: &PatternSet, used: &[usize], w: &[f64]) -> Vec<f64> {
        let abs: Vec<f64> = w.iter().map(|x| x.abs()).collect();
        match lit_sums_reference(set, used, &[&abs]) {
            Ok(mut r) => r.sums.pop().unwrap_or_default(),
            Err(e) => panic!("{e}"),
        }
    }

    fn assert_close(found: &[f64], want: &[f64], scale: &[f64], tol: f64, what: &str) {
        assert_eq!(found.len(), want.len(), "{what}: lengths");
        for (c, ((f, w), s)) in found.iter().zip(want).zip(scale).enumerate() {
            let err = (f - w).abs();
            assert!(
                err <= tol * s || err == 0.0,
                "{what}: cell {c}: {f} vs {w} (error {err:e}, scale {s:e})"
            );
        }
    }

    fn check_lit_sums(set: &PatternSet, used: &[usize], weights: &[Vec<f64>]) {
        let refs: Vec<&[f64]> = weights.iter().map(|w| &w[..]).collect();
        let fast = lit_sums(set, used, &refs).expect("fast kernel");
        let slow = lit_sums_reference(set, used, &refs).expect("reference");
        assert_eq!(fast.lit, slow.lit, "lit counts");
        assert_eq!(fast.sums.len(), weights.len());
        for (j, w) in weights.iter().enumerate() {
            let scale = scales(set, used, w);
            assert_close(&fast.sums[j], &slow.sums[j], &scale, 1e-12, "sums");
        }
    }

    #[test]
    fn the_bit_transpose_moves_every_bit_where_documented() {
        let mut rng = Rng::new(3);
        for _ in 0..50 {
            let x: [[u64; 2]; 8] = std::array::from_fn(|_| [rng.next(), rng.next()]);
            let mut t = x;
            transpose8(&mut t);
            for h in 0..2 {
                for (r, tr) in t.iter().enumerate() {
                    for k in 0..8 {
                        for (i, xi) in x.iter().enumerate() {
                            let after = tr[h] >> (8 * k + i) & 1;
                            let before = xi[h] >> (8 * k + r) & 1;
                            assert_eq!(after, before, "r {r} k {k} i {i}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn positions_are_a_self_inverse_permutation() {
        let mut seen = vec![false; 256];
        for c in 0..256 {
            let p = position(c);
            assert_eq!(position(p), c);
            assert_eq!(p / 64, c / 64, "stays in its column");
            assert!(!seen[p]);
            seen[p] = true;
        }
    }

    #[test]
    fn byte_popcounts_count_each_byte() {
        let mut rng = Rng::new(9);
        for _ in 0..100 {
            let x = rng.next();
            let c = byte_popcounts(x);
            for k in 0..8 {
                assert_eq!(
                    (c >> (8 * k)) & 0xff,
                    u64::from((x >> (8 * k) & 0xff).count_ones())
                );
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(96))]

        #[test]
        fn fast_lit_sums_match_the_reference(
            cells in prop_oneof![1usize..=200, 1usize..=5000, Just(64usize), Just(4096usize)],
            m in prop_oneof![0usize..=300, 0usize..=20],
            vectors in 1usize..=4,
            keep in 0.3f64..=1.0,
            offset in prop_oneof![Just(0.0), Just(1e6), Just(-3e9), -1e4f64..1e4],
            seed in any::<u64>(),
        ) {
            let set = patterns(seed, m, cells);
            let mut rng = Rng::new(seed ^ 0x5eed);
            let used: Vec<usize> = (0..m)
                .filter(|_| rng.unit() * 0.5 + 0.5 < keep)
                .collect();
            let weights: Vec<Vec<f64>> = (0..vectors)
                .map(|j| used.iter().map(|_| offset * (j as f64 + 1.0) + 100.0 * rng.unit()).collect())
                .collect();
            check_lit_sums(&set, &used, &weights);
        }

        #[test]
        fn fast_pattern_sums_match_the_reference(
            cells in 1usize..=700,
            m in 0usize..=60,
            vectors in 0usize..=3,
            seed in any::<u64>(),
        ) {
            let set = patterns(seed, m, cells);
            let mut rng = Rng::new(seed ^ 0xf1a7);
            let used: Vec<usize> = (0..m).rev().filter(|_| rng.below(4) != 0).collect();
            // One short vector: the missing cells count as 0.
            let values: Vec<Vec<f64>> = (0..vectors)
                .map(|j| (0..cells.saturating_sub(j * 7)).map(|_| 1e3 + rng.unit()).collect())
                .collect();
            let refs: Vec<&[f64]> = values.iter().map(|v| &v[..]).collect();
            let fast = pattern_sums(&set, &used, &refs).expect("fast");
            let slow = pattern_sums_reference(&set, &used, &refs).expect("reference");
            prop_assert_eq!(fast.len(), slow.len());
            for (f, s) in fast.iter().zip(&slow) {
                let scale: Vec<f64> = s.iter().map(|x| x.abs()).collect();
                assert_close(f, s, &scale, 1e-12, "pattern sums");
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(96))]

        #[test]
        fn count_sums_are_exact(
            cells in prop_oneof![1usize..=200, 1usize..=3000, Just(4096usize)],
            m in prop_oneof![0usize..=400, 0usize..=20],
            vectors in 0usize..=6,
            largest in prop_oneof![Just(0u64), 1u64..=40, Just(MAX_COUNT_WEIGHT)],
            seed in any::<u64>(),
        ) {
            let set = patterns(seed, m, cells);
            let mut rng = Rng::new(seed ^ 0xc0de);
            let used: Vec<usize> = (0..m).filter(|_| rng.below(5) != 0).collect();
            let weights: Vec<Vec<u64>> = (0..vectors)
                .map(|_| used.iter().map(|_| rng.below(largest + 1)).collect())
                .collect();
            let refs: Vec<&[u64]> = weights.iter().map(|w| &w[..]).collect();
            let fast = lit_sums_counts(&set, &used, &refs).expect("valid").expect("small weights");
            // The definition, in integers.
            let mut lit = vec![0u32; cells];
            let mut sums = vec![vec![0u64; cells]; vectors];
            for (k, &i) in used.iter().enumerate() {
                for_each_lit(set.pattern(i), cells, |c| {
                    lit[c] += 1;
                    for (s, w) in sums.iter_mut().zip(&weights) {
                        s[c] += w[k];
                    }
                });
            }
            prop_assert_eq!(fast.lit, lit);
            prop_assert_eq!(fast.sums, sums);
        }
    }

    #[test]
    fn count_sums_hand_large_weights_back_and_refuse_bad_input() {
        let set = patterns(3, 40, 100);
        let used: Vec<usize> = (0..40).collect();
        let mut w = vec![1u64; 40];
        w[7] = MAX_COUNT_WEIGHT + 1;
        assert_eq!(lit_sums_counts(&set, &used, &[&w]).expect("valid"), None);
        let short = vec![1u64; 39];
        let e = lit_sums_counts(&set, &used, &[&short]).expect_err("length");
        assert_eq!(e.kind(), "weight-length");
        let e = lit_sums_counts(&set, &[40], &[]).expect_err("range");
        assert_eq!(e.kind(), "pattern-out-of-range");
        // A long run of all-lit patterns at the largest weight spills before any lane overflows.
        let mut all = PatternSet::new(70);
        for _ in 0..3000 {
            all.push_words(&[u64::MAX, u64::MAX]);
        }
        let used: Vec<usize> = (0..3000).collect();
        let w = vec![MAX_COUNT_WEIGHT; 3000];
        let r = lit_sums_counts(&all, &used, &[&w, &w, &w, &w, &w])
            .expect("valid")
            .expect("small");
        assert!(r.lit.iter().all(|&l| l == 3000));
        for s in &r.sums {
            assert!(s.iter().all(|&x| x == 3000 * MAX_COUNT_WEIGHT));
        }
    }

    #[test]
    fn many_weight_vectors_span_several_lane_chunks() {
        let set = patterns(21, 77, 333);
        let used: Vec<usize> = (0..77).collect();
        for vectors in 1..=10 {
            let mut rng = Rng::new(vectors as u64);
            let weights: Vec<Vec<f64>> = (0..vectors)
                .map(|_| used.iter().map(|_| rng.unit()).collect())
                .collect();
            check_lit_sums(&set, &used, &weights);
        }
    }

    #[test]
    fn empty_single_and_degenerate_inputs() {
        // No pattern used: zero counts and sums, of the right shape.
        let set = patterns(1, 5, 70);
        let r = lit_sums(&set, &[], &[&[], &[]]).expect("no pattern");
        assert_eq!(r.lit, vec![0; 70]);
        assert_eq!(r.sums, vec![vec![0.0; 70]; 2]);
        let empty = PatternSet::new(70);
        let r = lit_sums(&empty, &[], &[&[]]).expect("empty set");
        assert_eq!(r.lit, vec![0; 70]);
        // No weight vector: only the counts.
        let r = lit_sums(&set, &[0, 1, 2], &[]).expect("counts only");
        assert!(r.sums.is_empty());
        assert_eq!(
            r.lit,
            lit_sums_reference(&set, &[0, 1, 2], &[]).expect("ref").lit
        );
        // No cell at all.
        let none = PatternSet::new(0);
        let r = lit_sums(&none, &[], &[&[]]).expect("no cells");
        assert!(r.lit.is_empty() && r.sums[0].is_empty());
        // One pattern, one cell, lit and dark.
        let mut one = PatternSet::new(1);
        one.push_words(&[u64::MAX]);
        one.push_words(&[0]);
        let r = lit_sums(&one, &[0], &[&[2.5]]).expect("one lit");
        assert_eq!((r.lit, r.sums), (vec![1], vec![vec![2.5]]));
        let r = lit_sums(&one, &[1], &[&[2.5]]).expect("one dark");
        assert_eq!((r.lit, r.sums), (vec![0], vec![vec![0.0]]));
        // The same pattern used twice counts twice.
        let r = lit_sums(&one, &[0, 1, 0], &[&[1.0, 10.0, 100.0]]).expect("repeat");
        assert_eq!((r.lit, r.sums), (vec![2], vec![vec![101.0]]));
    }

    #[test]
    fn all_lit_and_all_dark_patterns_count_exactly() {
        for cells in [1usize, 7, 63, 64, 65, 130, 1000] {
            let words = cells.div_ceil(64);
            let mut set = PatternSet::new(cells);
            for m in 0..37 {
                set.push_words(&vec![if m % 3 == 0 { 0 } else { u64::MAX }; words]);
            }
            let used: Vec<usize> = (0..37).collect();
            let w: Vec<f64> = (0..37).map(|m| m as f64).collect();
            let r = lit_sums(&set, &used, &[&w]).expect("sums");
            let lit_m: Vec<usize> = (0..37).filter(|m| m % 3 != 0).collect();
            let want: f64 = lit_m.iter().map(|&m| m as f64).sum();
            assert_eq!(r.lit, vec![lit_m.len() as u32; cells]);
            assert_eq!(r.sums[0], vec![want; cells]);
        }
    }

    #[test]
    fn long_all_lit_runs_do_not_overflow_the_8_bit_counters() {
        // 8-bit counters are flushed every 31 groups; 1000 all-lit patterns would overflow them
        // many times over otherwise.
        let cells = 70;
        let mut set = PatternSet::new(cells);
        let mut s = StreamingCorrelator::new(cells, 1);
        for m in 0..1000 {
            set.push_words(&[u64::MAX; 2]);
            s.push(&[u64::MAX; 2], &[m as f64]).expect("push");
        }
        let used: Vec<usize> = (0..1000).collect();
        let w: Vec<f64> = (0..1000).map(|m| m as f64).collect();
        let r = lit_sums(&set, &used, &[&w]).expect("sums");
        assert_eq!(r.lit, vec![1000; cells]);
        assert_eq!(r.sums[0], vec![499_500.0; cells]);
        let snap = s.snapshot();
        assert_eq!(snap.lit, vec![1000; cells]);
        assert_eq!(snap.slices[0].lit, vec![1000; cells]);
        assert!(snap.slices[0].numerator.iter().all(|x| x.abs() < 1e-9));
    }

    #[test]
    fn inconsistent_inputs_are_refused_with_a_kind() {
        let set = patterns(2, 4, 100);
        let e = lit_sums(&set, &[0, 4], &[&[1.0, 2.0]]).expect_err("index 4");
        assert_eq!(e.kind(), "pattern-out-of-range");
        assert!(e.to_string().contains("4"));
        let e = lit_sums(&set, &[0, 1], &[&[1.0, 2.0], &[1.0]]).expect_err("short weights");
        assert_eq!(e.kind(), "weight-length");
        assert_eq!(
            lit_sums_reference(&set, &[0, 1], &[&[1.0]]).map_err(|e| e.kind()),
            Err("weight-length")
        );
        assert_eq!(
            pattern_sums(&set, &[9], &[]).map_err(|e| e.kind()),
            Err("pattern-out-of-range")
        );
        let mut s = StreamingCorrelator::new(100, 2);
        assert_eq!(
            s.push(&[0; 1], &[1.0, 2.0]).map_err(|e| e.kind()),
            Err("pattern-words")
        );
        assert_eq!(
            s.push(&[0; 2], &[1.0]).map_err(|e| e.kind()),
            Err("bucket-count")
        );
        assert_eq!(
            s.push(&[0; 2], &[1.0, f64::NAN]).map_err(|e| e.kind()),
            Err("non-finite-bucket")
        );
        assert_eq!(
            s.push_partial(&[0; 2], &[None, Some(f64::INFINITY)])
                .map_err(|e| e.kind()),
            Err("non-finite-bucket")
        );
        // A refused pattern leaves no trace.
        assert!(s.is_empty());
        assert_eq!(s.snapshot().slices[0].patterns, 0);
    }

    /// The two-pass centred computation, in f64, over the patterns a slice used.
    struct TwoPass {
        lit: Vec<u32>,
        numerator: Vec<f64>,
        /// Per cell, the scale the tolerance applies to: `sum_m A_mc |b_m - mean|` (the size of
        /// the numerator's terms) plus the reference's own unavoidable error, `n_c` roundings of
        /// the mean when it is subtracted (expressed in units of the 1e-12 tolerance).
        scale: Vec<f64>,
        mean: f64,
        m2: f64,
    }

    fn two_pass(set: &PatternSet, used: &[usize], b: &[f64]) -> TwoPass {
        let n = b.len().max(1) as f64;
        let mean = b.iter().sum::<f64>() / n;
        let centred: Vec<f64> = b.iter().map(|x| x - mean).collect();
        let r = lit_sums_reference(set, used, &[&centred]).expect("reference");
        TwoPass {
            numerator: r.sums.first().cloned().unwrap_or_default(),
            scale: scales(set, used, &centred)
                .iter()
                .zip(&r.lit)
                .map(|(s, &l)| s + f64::from(l) * mean.abs() * 4.0 * f64::EPSILON / 1e-12)
                .collect(),
            mean,
            m2: centred.iter().map(|x| x * x).sum(),
            lit: r.lit,
        }
    }

    fn check_slice(s: &SliceStatistics, want: &TwoPass, pedestal: f64, what: &str) {
        assert_eq!(s.lit, want.lit, "{what}: lit");
        assert_close(&s.numerator, &want.numerator, &want.scale, 1e-12, what);
        let mean_err = (s.bucket_mean - (pedestal + want.mean)).abs();
        assert!(
            mean_err <= 1e-12 * want.mean.abs() + 2.0 * f64::EPSILON * pedestal.abs() + 1e-300,
            "{what}: mean {} vs {}",
            s.bucket_mean,
            pedestal + want.mean
        );
        assert!(
            (s.bucket_m2 - want.m2).abs() <= 1e-10 * want.m2 + 1e-300,
            "{what}: m2 {} vs {}",
            s.bucket_m2,
            want.m2
        );
    }

    #[test]
    fn streaming_matches_the_two_pass_computation_at_every_prefix() {
        for (cells, m, slices) in [(1, 40, 1), (130, 70, 3), (952, 50, 4), (200, 35, 6)] {
            let set = patterns(cells as u64, m, cells);
            let mut rng = Rng::new(m as u64);
            let buckets: Vec<Vec<f64>> = (0..m)
                .map(|_| {
                    (0..slices)
                        .map(|j| 1e4 * j as f64 + 50.0 * rng.unit())
                        .collect()
                })
                .collect();
            let mut s = StreamingCorrelator::new(cells, slices);
            assert_eq!(s.snapshot().slices.len(), slices);
            for k in 0..m {
                s.push(set.pattern(k), &buckets[k]).expect("push");
                let snap = s.snapshot();
                assert_eq!(snap.patterns, k + 1);
                let used: Vec<usize> = (0..=k).collect();
                for j in 0..slices {
                    let b: Vec<f64> = buckets[..=k].iter().map(|v| v[j]).collect();
                    let want = two_pass(&set, &used, &b);
                    assert_eq!(snap.lit, want.lit);
                    assert_eq!(snap.slices[j].patterns, k + 1);
                    check_slice(&snap.slices[j], &want, 0.0, &format!("{cells}/{k}/{j}"));
                }
            }
        }
    }

    /// Buckets of `1e12 + d` with `d` exact multiples of 1/1024: the data are exact in f64, so
    /// the reference can be the two-pass computation on `d` alone.
    fn pedestal_case(d: &[f64], cells: usize, seed: u64) -> (PatternSet, TwoPass, SliceStatistics) {
        const PEDESTAL: f64 = 1e12;
        let set = patterns(seed, d.len(), cells);
        let used: Vec<usize> = (0..d.len()).collect();
        let want = two_pass(&set, &used, d);
        let mut s = StreamingCorrelator::new(cells, 1);
        for (k, x) in d.iter().enumerate() {
            s.push(set.pattern(k), &[PEDESTAL + x]).expect("push");
        }
        let snap = s.snapshot();
        let got = snap.slices.into_iter().next().expect("one slice");
        check_slice(&got, &want, PEDESTAL, "pedestal");
        (set, want, got)
    }

    #[test]
    fn streaming_keeps_its_digits_on_a_huge_pedestal() {
        let mut rng = Rng::new(77);
        let d: Vec<f64> = (0..203)
            .map(|_| (rng.below(1025) as f64 - 512.0) / 1024.0)
            .collect();
        let (set, want, _) = pedestal_case(&d, 300, 5);
        // The textbook single pass, sum x b - sum x sum b / n, loses every digit here.
        let b: Vec<f64> = d.iter().map(|x| 1e12 + x).collect();
        let used: Vec<usize> = (0..d.len()).collect();
        let raw = lit_sums_reference(&set, &used, &[&b]).expect("raw");
        let total: f64 = b.iter().sum();
        let n = b.len() as f64;
        let worst = raw.sums[0]
            .iter()
            .zip(&raw.lit)
            .zip(want.numerator.iter().zip(&want.scale))
            .map(|((sxb, &l), (w, s))| (sxb - f64::from(l) * total / n - w).abs() / s)
            .fold(0.0, f64::max);
        assert!(
            worst > 1e-6,
            "the naive formula should fail here, error {worst:e}"
        );
    }

    #[test]
    fn streaming_follows_drift_and_an_outlying_first_pattern() {
        let mut rng = Rng::new(78);
        // A pedestal drifting by 1e5 over the run: the first bucket soon is far from the mean.
        let drift: Vec<f64> = (0..300)
            .map(|m| 333.0 * m as f64 + (rng.below(1025) as f64 - 512.0) / 1024.0)
            .collect();
        pedestal_case(&drift, 200, 6);
        // A first pattern 1e7 above all the others.
        let mut outlier: Vec<f64> = (0..250)
            .map(|_| (rng.below(1025) as f64 - 512.0) / 256.0)
            .collect();
        outlier[0] = 1e7;
        pedestal_case(&outlier, 130, 7);
        // A constant bucket: the numerator is exactly zero everywhere.
        let (_, _, got) = pedestal_case(&[0.0; 40], 65, 8);
        assert!(got.numerator.iter().all(|&x| x == 0.0));
        assert_eq!(got.bucket_m2, 0.0);
    }

    #[test]
    fn streaming_drops_a_pattern_only_from_the_slices_without_its_bucket() {
        let cells = 150;
        let m = 60;
        let set = patterns(40, m, cells);
        let mut rng = Rng::new(41);
        let buckets: Vec<[Option<f64>; 3]> = (0..m)
            .map(|k| {
                std::array::from_fn(|j| {
                    // Slice 0 also starts on an outlier, so it is re-centred with patterns
                    // already dropped.
                    let dropped =
                        (j == 0 && k % 4 == 1) || (j == 1 && k % 5 == 2) || (j == 2 && k < 20);
                    let outlier = if j == 0 && k == 0 { 1e5 } else { 0.0 };
                    (!dropped).then(|| 1e6 + outlier + 10.0 * rng.unit())
                })
            })
            .collect();
        let mut s = StreamingCorrelator::new(cells, 3);
        for (k, b) in buckets.iter().enumerate() {
            s.push_partial(set.pattern(k), b).expect("push");
            if k % 7 != 3 && k + 1 != m {
                continue;
            }
            let snap = s.snapshot();
            assert_eq!(snap.slices.len(), 3);
            for (j, slice) in snap.slices.iter().enumerate() {
                let used: Vec<usize> = (0..=k).filter(|&i| buckets[i][j].is_some()).collect();
                let b: Vec<f64> = used.iter().filter_map(|&i| buckets[i][j]).collect();
                assert_eq!(slice.patterns, used.len());
                if used.is_empty() {
                    assert!(slice.numerator.iter().all(|&x| x == 0.0));
                    assert!(slice.lit.iter().all(|&x| x == 0));
                    continue;
                }
                check_slice(slice, &two_pass(&set, &used, &b), 0.0, "partial");
            }
        }
    }

    #[test]
    fn streaming_edge_cases() {
        // Nothing pushed.
        let s = StreamingCorrelator::new(10, 2);
        let snap = s.snapshot();
        assert_eq!(snap.patterns, 0);
        assert_eq!(snap.lit, vec![0; 10]);
        assert_eq!(snap.slices[1].numerator, vec![0.0; 10]);
        assert_eq!(snap.slices[1].bucket_mean, 0.0);
        // One pattern: centred on itself, the numerator is zero.
        let mut s = StreamingCorrelator::new(1, 1);
        s.push(&[1], &[5.0]).expect("push");
        let snap = s.snapshot();
        assert_eq!(snap.lit, vec![1]);
        assert_eq!(snap.slices[0].numerator, vec![0.0]);
        assert_eq!(snap.slices[0].bucket_mean, 5.0);
        // No slice: only counts; no cell: empty vectors.
        let mut s = StreamingCorrelator::new(3, 0);
        for _ in 0..40 {
            s.push(&[0b101], &[]).expect("push");
        }
        assert_eq!(s.snapshot().lit, vec![40, 0, 40]);
        assert_eq!(s.len(), 40);
        let mut s = StreamingCorrelator::new(0, 1);
        s.push(&[], &[1.0]).expect("push");
        assert!(s.snapshot().slices[0].numerator.is_empty());
        // Garbage above the last cell is ignored.
        let mut s = StreamingCorrelator::new(3, 1);
        for k in 0..20 {
            s.push(&[u64::MAX], &[k as f64]).expect("push");
        }
        let snap = s.snapshot();
        assert_eq!(snap.lit, vec![20; 3]);
        assert!(snap.slices[0].numerator.iter().all(|&x| x.abs() < 1e-12));
    }
}
