//! Binary illumination patterns on the cell basis, bit-packed, and their DMD frames.
//!
//! Pattern `m` of seed `s` comes from its own ChaCha8 stream (`s`, stream `m`), so any pattern can
//! be made alone, in any order, on any platform, with the same bits: the daemon generates them
//! lazily and a run folder can be re-checked without replaying the run.

use super::layout::Layout;
use r3dcgi_drivers::DmdFrame;
use rand::RngCore;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Which family of patterns to project.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum PatternFamily {
    /// Independent Bernoulli(1/2) bits per cell (the paper's choice).
    #[default]
    Bernoulli,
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
        let mut set = Self::new(cells);
        set.words.reserve(count * set.words_per_pattern);
        let mut buf = vec![0u64; set.words_per_pattern];
        for m in 0..count {
            bernoulli_pattern(seed, m as u64, cells, &mut buf);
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

/// Fills `out` with pattern `m` of `seed`: Bernoulli(1/2) bits for `cells` cells, the unused high
/// bits of the last word cleared.
pub fn bernoulli_pattern(seed: u64, m: u64, cells: usize, out: &mut [u64]) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(m);
    for w in out.iter_mut() {
        *w = rng.next_u64();
    }
    let tail = cells % 64;
    if tail != 0 {
        if let Some(last) = out.last_mut() {
            *last &= (1u64 << tail) - 1;
        }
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
