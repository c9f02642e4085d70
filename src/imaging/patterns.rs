//! Binary illumination patterns on the cell basis, bit-packed, and their DMD frames.
//!
//! Every family makes pattern `m` of seed `s` alone, from `(family, s, m)` only, so any pattern
//! can be made in any order, on any platform, with the same bits: the engine generates them
//! lazily, and a run folder can be re-checked without replaying the run. [`pattern_bits`] is the
//! one entry point; the engine and everything else call it.
//!
//! - `bernoulli`: pattern `m` comes from its own ChaCha8 stream (`s`, stream `m`).
//! - `complementary`: pattern `2j` is Bernoulli pattern `j`, pattern `2j + 1` its complement, so
//!   every pair is one ±1 measurement and the bucket's pedestal cancels within a pair.
//! - `hadamard`: rows of the Walsh–Hadamard matrix of size `H` (the next power of two ≥ cells)
//!   on the cell basis; see [`hadamard_row`] for the row order and what happens past `H`
//!   patterns.

use super::layout::Layout;
use r3dcgi_drivers::DmdFrame;
use rand::RngCore;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Which family of patterns to project.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum PatternFamily {
    /// Independent Bernoulli(1/2) bits per cell (the paper's choice).
    #[default]
    Bernoulli,
    /// Bernoulli patterns, each followed by its complement: the pairs act as ±1 patterns, which
    /// a DMD cannot show directly.
    Complementary,
    /// Walsh–Hadamard rows on the cell basis, in sequency order: up to `H` mutually orthogonal
    /// patterns, so a correlation over a full set inverts exactly instead of leaving
    /// Bernoulli's cross-talk.
    Hadamard,
}

impl PatternFamily {
    /// Every family, in the order the CLI and the API list them.
    pub const ALL: [PatternFamily; 3] = [
        PatternFamily::Bernoulli,
        PatternFamily::Complementary,
        PatternFamily::Hadamard,
    ];

    /// Name as used on the command line, in JSON and in `spec.json`.
    pub fn as_str(self) -> &'static str {
        match self {
            PatternFamily::Bernoulli => "bernoulli",
            PatternFamily::Complementary => "complementary",
            PatternFamily::Hadamard => "hadamard",
        }
    }
}

impl std::fmt::Display for PatternFamily {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for PatternFamily {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        PatternFamily::ALL
            .into_iter()
            .find(|f| f.as_str() == s)
            .ok_or_else(|| {
                format!("unknown pattern family `{s}`; use bernoulli, complementary or hadamard")
            })
    }
}

/// M patterns over N cells, one bit per cell, 64 cells per word.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PatternSet {
    cells: usize,
    words_per_pattern: usize,
    words: Vec<u64>,
}

impl PatternSet {
    /// An empty set for `cells` cells.
    pub fn new(cells: usize) -> Self {
        Self {
            cells,
            words_per_pattern: cells.div_ceil(64),
            words: Vec::new(),
        }
    }

    /// `count` seeded Bernoulli(1/2) patterns.
    pub fn bernoulli(seed: u64, count: usize, cells: usize) -> Self {
        Self::generate(PatternFamily::Bernoulli, seed, count, cells)
    }

    /// The first `count` patterns of `family` for `seed`, as the engine would project them.
    pub fn generate(family: PatternFamily, seed: u64, count: usize, cells: usize) -> Self {
        let mut set = Self::new(cells);
        // Capped: an absurd count should run out of memory as the set grows, not overflow the
        // capacity up front.
        set.words
            .reserve(count.min(1 << 16).saturating_mul(set.words_per_pattern));
        let mut buf = vec![0u64; set.words_per_pattern];
        for m in 0..count {
            pattern_bits(family, seed, m as u64, cells, &mut buf);
            set.words.extend_from_slice(&buf);
        }
        set
    }

    /// Builds a set from 0/1 bytes, `cells` per pattern (the `patterns.npy` layout).
    pub fn from_bytes(cells: usize, bytes: &[u8]) -> Result<Self, String> {
        if cells == 0 {
            return Err("patterns have no cell".into());
        }
        if !bytes.len().is_multiple_of(cells) {
            return Err(format!(
                "{} values do not make whole patterns of {cells} cells",
                bytes.len()
            ));
        }
        let mut set = Self::new(cells);
        let mut word_row = vec![0u64; set.words_per_pattern];
        for (m, row) in bytes.chunks(cells).enumerate() {
            word_row.fill(0);
            for (c, &b) in row.iter().enumerate() {
                match b {
                    0 => {}
                    1 => word_row[c / 64] |= 1 << (c % 64),
                    v => {
                        return Err(format!(
                            "pattern {m} cell {c} is {v}; patterns hold only 0 and 1"
                        ))
                    }
                }
            }
            set.words.extend_from_slice(&word_row);
        }
        Ok(set)
    }

    /// Appends one pattern given as packed words.
    pub fn push_words(&mut self, words: &[u64]) {
        debug_assert_eq!(words.len(), self.words_per_pattern);
        self.words
            .extend_from_slice(&words[..self.words_per_pattern]);
    }

    /// Number of patterns.
    pub fn len(&self) -> usize {
        self.words
            .len()
            .checked_div(self.words_per_pattern)
            .unwrap_or(0)
    }

    /// Whether the set holds no pattern.
    pub fn is_empty(&self) -> bool {
        self.words.is_empty()
    }

    /// Cells per pattern.
    pub fn cells(&self) -> usize {
        self.cells
    }

    /// 64-bit words per pattern.
    pub fn words_per_pattern(&self) -> usize {
        self.words_per_pattern
    }

    /// The packed words of pattern `m` (bit `c % 64` of word `c / 64` is cell `c`).
    pub fn pattern(&self, m: usize) -> &[u64] {
        &self.words[m * self.words_per_pattern..(m + 1) * self.words_per_pattern]
    }

    /// Whether cell `c` is lit in pattern `m`.
    pub fn bit(&self, m: usize, c: usize) -> bool {
        self.pattern(m)[c / 64] >> (c % 64) & 1 == 1
    }

    /// Keeps only the first `m` patterns (a run that stopped early).
    pub fn truncate(&mut self, m: usize) {
        self.words.truncate(m * self.words_per_pattern);
    }

    /// All patterns as 0/1 bytes, pattern-major (the `patterns.npy` layout).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.len() * self.cells);
        for m in 0..self.len() {
            let p = self.pattern(m);
            out.extend((0..self.cells).map(|c| (p[c / 64] >> (c % 64) & 1) as u8));
        }
        out
    }
}

/// Fills `out` with pattern `m` of `family` for `seed` over `cells` cells (packed as in
/// [`PatternSet`], `out` holding `cells.div_ceil(64)` words), the unused high bits of the last
/// word cleared.
pub fn pattern_bits(family: PatternFamily, seed: u64, m: u64, cells: usize, out: &mut [u64]) {
    match family {
        PatternFamily::Bernoulli => bernoulli_pattern(seed, m, cells, out),
        PatternFamily::Complementary => {
            bernoulli_pattern(seed, m / 2, cells, out);
            if m % 2 == 1 {
                complement(cells, out);
            }
        }
        PatternFamily::Hadamard => hadamard_pattern(seed, m, cells, out),
    }
}

/// Fills `out` with pattern `m` of `seed`: Bernoulli(1/2) bits for `cells` cells, the unused high
/// bits of the last word cleared.
pub fn bernoulli_pattern(seed: u64, m: u64, cells: usize, out: &mut [u64]) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(m);
    for w in out.iter_mut() {
        *w = rng.next_u64();
    }
    clear_tail(cells, out);
}

/// Clears the bits past the last cell, which must stay 0 whatever a generator wrote there
/// (patterns are compared and stored word by word).
fn clear_tail(cells: usize, out: &mut [u64]) {
    let tail = cells % 64;
    if tail != 0 {
        if let Some(last) = out.last_mut() {
            *last &= (1u64 << tail) - 1;
        }
    }
}

/// Flips every cell of a pattern.
fn complement(cells: usize, out: &mut [u64]) {
    for w in out.iter_mut() {
        *w = !*w;
    }
    clear_tail(cells, out);
}

/// Size `H` of the Walsh–Hadamard matrix used for `cells` cells: the next power of two, and at
/// least 2 so that even a single cell has a row besides the all-lit row 0.
pub fn hadamard_size(cells: usize) -> u64 {
    (cells as u64)
        .max(2)
        .checked_next_power_of_two()
        .unwrap_or(1 << 63)
}

/// The Hadamard row pattern `m` shows and whether it is shown complemented.
///
/// One pass shows every row `0..H` once, in sequency order (Walsh order: pattern `s` of a pass
/// changes sign `s` times along the cell index), so the all-lit row 0 comes first.
///
/// - Row 0 stays in: it carries no spatial detail, but it is the only row whose lit power
///   differs from the others, i.e. the image's mean. Without it every column of rows `1..H` has
///   mean `-1/(H - 1)` in ±1 form, the centred correlation loses the image's mean, and the flat
///   field turns the missing offset into a bowl. On pentagram, Cartesian 16 x 16, SR 1, 100
///   pulses per pattern, GI gave 16.5 dB with row 0 and 0.7 dB without.
/// - Sequency order puts the coarse rows first, so an undersampled or stopped run holds the
///   complete coarse information (runs of neighbouring cells), and the rows left out when
///   `cells < H` are the finest. A seeded permutation of the rows measured worse on pentagram
///   (retina 8 x 40, SR 0.5, 100 pulses, GI: 6.6 dB against 15.0 dB), so the seed does not
///   change these patterns (it still seeds the simulated noise).
///
/// Past `H` patterns the sequence repeats with every row complemented (patterns `H..2H`, all
/// dark first), which completes the split ±1 measurement a DMD uses for Hadamard imaging and
/// is the only way cell 0 gets modulated: column 0 is lit in every row, so within a plain pass
/// cell 0 cannot be told from the background. After that, plain and complemented passes
/// alternate, averaging noise. So any number of patterns is valid and nothing is refused.
pub fn hadamard_row(m: u64, cells: usize) -> (u64, bool) {
    let h = hadamard_size(cells);
    let pass = m / h;
    (sequency_to_row(m % h, h.trailing_zeros()), pass % 2 == 1)
}

/// Natural (Sylvester) row index of the Walsh function of sequency `s` in a matrix of `2^k`
/// rows: the bit-reversed Gray code of `s`.
fn sequency_to_row(s: u64, k: u32) -> u64 {
    let gray = s ^ (s >> 1);
    if k == 0 {
        0
    } else {
        gray.reverse_bits() >> (64 - k)
    }
}

/// Bit `i` of `RADEMACHER[b]` is bit `b` of `i`: the parity of `r & i` over a word's 64 cells
/// is the XOR of the masks of `r`'s set bits.
const RADEMACHER: [u64; 6] = [
    0xAAAA_AAAA_AAAA_AAAA,
    0xCCCC_CCCC_CCCC_CCCC,
    0xF0F0_F0F0_F0F0_F0F0,
    0xFF00_FF00_FF00_FF00,
    0xFFFF_0000_FFFF_0000,
    0xFFFF_FFFF_0000_0000,
];

/// Fills `out` with row `r` of the Walsh–Hadamard matrix on the cell basis: cell `c` lit when
/// `popcount(r & c)` is even. Word `w` holds cells `64w..64w + 64`, whose parity is the parity
/// of the low six bits (one mask per row) flipped by the parity of `(r >> 6) & w`, so a row
/// costs one operation per word and no matrix is ever stored.
pub fn walsh_row(r: u64, cells: usize, out: &mut [u64]) {
    let odd_low = RADEMACHER
        .iter()
        .enumerate()
        .filter(|(b, _)| r >> b & 1 == 1)
        .fold(0u64, |acc, (_, mask)| acc ^ mask);
    let even_low = !odd_low;
    let high = r >> 6;
    for (w, word) in out.iter_mut().enumerate() {
        *word = if (high & w as u64).count_ones() % 2 == 1 {
            odd_low
        } else {
            even_low
        };
    }
    clear_tail(cells, out);
}

/// Pattern `m` of the Hadamard family (see [`hadamard_row`]); the seed is not used.
fn hadamard_pattern(_seed: u64, m: u64, cells: usize, out: &mut [u64]) {
    let (row, flipped) = hadamard_row(m, cells);
    walsh_row(row, cells, out);
    if flipped {
        complement(cells, out);
    }
}

/// Draws pattern `bits` (packed as in [`PatternSet`]) onto `frame`: a lit cell turns on all its
/// mirrors, every other mirror is off.
pub fn render_frame(layout: &Layout, bits: &[u64], frame: &mut DmdFrame) {
    frame.clear();
    for (c, cell) in layout.cells().iter().enumerate() {
        if bits[c / 64] >> (c % 64) & 1 == 1 {
            frame.light_set(&cell.mirrors);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::layout::LayoutSpec;

    const PINNED_SEED1_PATTERN0: [u64; 2] = [7_424_550_030_962_593_201, 38_588_550_763];

    #[test]
    fn patterns_are_reproducible_and_random_access() {
        let a = PatternSet::bernoulli(7, 20, 130);
        let b = PatternSet::bernoulli(7, 20, 130);
        assert_eq!(a, b);
        let mut one = vec![0u64; a.words_per_pattern()];
        bernoulli_pattern(7, 13, 130, &mut one);
        assert_eq!(a.pattern(13), &one[..]);
        assert_ne!(a.pattern(0), a.pattern(1));
        assert_ne!(
            PatternSet::bernoulli(8, 1, 130),
            PatternSet::bernoulli(7, 1, 130)
        );
    }

    #[test]
    fn the_bits_of_a_known_seed_do_not_change() {
        // Pinned: runs recorded today must reconstruct with the same patterns after any
        // dependency upgrade or on any platform.
        let mut w = [0u64; 2];
        bernoulli_pattern(1, 0, 100, &mut w);
        assert_eq!(w, PINNED_SEED1_PATTERN0);
        let set = PatternSet::bernoulli(1, 2000, 100);
        let ones: usize = set.to_bytes().iter().map(|&b| b as usize).sum();
        let frac = ones as f64 / 200_000.0;
        assert!((frac - 0.5).abs() < 0.01, "fraction of ones {frac}");
    }

    #[test]
    fn bytes_round_trip_and_bad_bytes_are_refused() {
        let a = PatternSet::bernoulli(3, 5, 70);
        let b = PatternSet::from_bytes(70, &a.to_bytes()).expect("round trip");
        assert_eq!(a, b);
        assert!(PatternSet::from_bytes(70, &[2; 70]).is_err());
        assert!(PatternSet::from_bytes(70, &[0; 71]).is_err());
    }

    /// Pattern `m` of `family` as ±1 values (lit +1, dark -1).
    fn signs(family: PatternFamily, seed: u64, m: u64, cells: usize) -> Vec<i64> {
        let mut w = vec![0u64; cells.div_ceil(64)];
        pattern_bits(family, seed, m, cells, &mut w);
        (0..cells)
            .map(|c| {
                if w[c / 64] >> (c % 64) & 1 == 1 {
                    1
                } else {
                    -1
                }
            })
            .collect()
    }

    #[test]
    fn family_names_round_trip_in_serde_and_from_str() {
        for f in PatternFamily::ALL {
            let json = serde_json::to_string(&f).expect("serialises");
            assert_eq!(json, format!("\"{}\"", f.as_str()));
            assert_eq!(
                serde_json::from_str::<PatternFamily>(&json).expect("parses"),
                f
            );
            assert_eq!(f.as_str().parse::<PatternFamily>(), Ok(f));
        }
        assert_eq!(PatternFamily::default(), PatternFamily::Bernoulli);
        let e = "walsh".parse::<PatternFamily>().expect_err("unknown");
        assert!(e.contains("walsh") && e.contains("hadamard"), "{e}");
    }

    #[test]
    fn bernoulli_through_pattern_bits_is_bernoulli_pattern() {
        let mut a = [0u64; 2];
        pattern_bits(PatternFamily::Bernoulli, 1, 0, 100, &mut a);
        assert_eq!(a, PINNED_SEED1_PATTERN0);
        assert_eq!(
            PatternSet::generate(PatternFamily::Bernoulli, 9, 30, 130),
            PatternSet::bernoulli(9, 30, 130)
        );
    }

    #[test]
    fn hadamard_rows_are_orthogonal_and_balanced_on_a_power_of_two() {
        for cells in [2usize, 8, 64, 128, 256] {
            let h = hadamard_size(cells);
            assert_eq!(h as usize, cells);
            let rows: Vec<Vec<i64>> = (0..h)
                .map(|m| signs(PatternFamily::Hadamard, 0, m, cells))
                .collect();
            // The pass opens with the all-lit row 0, the image's mean.
            assert!(rows[0].iter().all(|&v| v == 1), "cells {cells}: row 0");
            for (i, a) in rows.iter().enumerate() {
                if i > 0 {
                    assert_eq!(
                        a.iter().sum::<i64>(),
                        0,
                        "cells {cells}: pattern {i} unbalanced"
                    );
                }
                for (j, b) in rows.iter().enumerate().skip(i + 1) {
                    let dot: i64 = a.iter().zip(b).map(|(x, y)| x * y).sum();
                    assert_eq!(dot, 0, "cells {cells}: patterns {i} and {j}");
                }
            }
        }
    }

    #[test]
    fn hadamard_entries_follow_the_popcount_rule_on_any_cell_count() {
        for cells in [1usize, 3, 63, 64, 65, 100, 130, 300] {
            let h = hadamard_size(cells);
            assert!(h >= cells as u64 && h.is_power_of_two() && h / 2 < cells.max(2) as u64);
            let mut seen = std::collections::HashSet::new();
            let mut w = vec![0u64; cells.div_ceil(64)];
            for m in 0..h {
                let (r, flipped) = hadamard_row(m, cells);
                assert!(!flipped && r < h, "cells {cells}: m {m} -> {r}");
                assert!(seen.insert(r), "cells {cells}: row {r} twice in a pass");
                pattern_bits(PatternFamily::Hadamard, 0, m, cells, &mut w);
                for c in 0..cells {
                    let lit = w[c / 64] >> (c % 64) & 1 == 1;
                    assert_eq!(
                        lit,
                        (r & c as u64).count_ones().is_multiple_of(2),
                        "row {r} cell {c}"
                    );
                }
                if cells % 64 != 0 {
                    assert_eq!(w[cells / 64] >> (cells % 64), 0, "tail bits stay clear");
                }
            }
        }
    }

    #[test]
    fn hadamard_rows_come_in_sequency_order() {
        // Pattern s of a pass changes sign s times along the cell index.
        let cells = 128;
        for m in 0..cells as u64 {
            let v = signs(PatternFamily::Hadamard, 0, m, cells);
            let changes = v.windows(2).filter(|p| p[0] != p[1]).count() as u64;
            assert_eq!(changes, m, "pattern {m}");
        }
    }

    #[test]
    fn hadamard_past_one_pass_complements_then_repeats() {
        let cells = 100;
        let h = hadamard_size(cells);
        for m in [0, 1, 17, h - 1] {
            let plain = signs(PatternFamily::Hadamard, 3, m, cells);
            let flipped = signs(PatternFamily::Hadamard, 3, m + h, cells);
            let again = signs(PatternFamily::Hadamard, 3, m + 2 * h, cells);
            assert!(plain.iter().zip(&flipped).all(|(a, b)| a == &-b), "m {m}");
            assert_eq!(plain, again, "m {m}");
            assert_eq!(
                plain,
                signs(PatternFamily::Hadamard, 4, m, cells),
                "seed-free"
            );
        }
        // Huge indices are valid, never a panic.
        let mut w = vec![0u64; 2];
        for family in PatternFamily::ALL {
            pattern_bits(family, 0, u64::MAX, cells, &mut w);
        }
        pattern_bits(PatternFamily::Hadamard, 0, 5, 0, &mut []);
    }

    #[test]
    fn complementary_pairs_are_exact_complements_of_bernoulli_draws() {
        let cells: usize = 130;
        let words = cells.div_ceil(64);
        let (mut a, mut b, mut draw) = (vec![0u64; words], vec![0u64; words], vec![0u64; words]);
        for j in 0..20u64 {
            pattern_bits(PatternFamily::Complementary, 5, 2 * j, cells, &mut a);
            pattern_bits(PatternFamily::Complementary, 5, 2 * j + 1, cells, &mut b);
            bernoulli_pattern(5, j, cells, &mut draw);
            assert_eq!(a, draw, "pattern {} is draw {j}", 2 * j);
            for (w, (x, y)) in a.iter().zip(&b).enumerate() {
                let valid = if w + 1 == words {
                    (1u64 << (cells % 64)) - 1
                } else {
                    !0
                };
                assert_eq!(x ^ y, valid, "pair {j} word {w}");
            }
        }
    }

    #[test]
    fn every_family_is_random_access_and_seeded() {
        for family in PatternFamily::ALL {
            let set = PatternSet::generate(family, 7, 40, 130);
            let mut one = vec![0u64; set.words_per_pattern()];
            // Backwards, so no pattern is made after the one before it.
            for m in (0..40).rev() {
                pattern_bits(family, 7, m as u64, 130, &mut one);
                assert_eq!(set.pattern(m), &one[..], "{family} pattern {m}");
            }
            assert_eq!(set, PatternSet::generate(family, 7, 40, 130), "{family}");
            assert_ne!(set.pattern(0), set.pattern(1), "{family}");
        }
        assert_ne!(
            PatternSet::generate(PatternFamily::Complementary, 8, 2, 130),
            PatternSet::generate(PatternFamily::Complementary, 7, 2, 130)
        );
    }

    #[test]
    fn a_frame_lights_exactly_the_lit_cells() {
        let layout = LayoutSpec::retina(8, 40, 25.0).build().expect("layout");
        let set = PatternSet::bernoulli(5, 1, layout.len());
        let mut frame = DmdFrame::dark();
        render_frame(&layout, set.pattern(0), &mut frame);
        let mut expected = 0u64;
        for (c, cell) in layout.cells().iter().enumerate() {
            let on = frame.count_on_in_set(&cell.mirrors);
            if set.bit(0, c) {
                assert_eq!(on, cell.mirrors.count());
                expected += u64::from(on);
            } else {
                assert_eq!(on, 0);
            }
        }
        assert_eq!(frame.count_on(), expected);
    }
}
