//! The binary frame of the DLP7000 (1024 x 768 mirrors) as the D4100 takes it over USB, and the
//! compact mirror sets (row runs) that layouts and the simulator use to address it.
//!
//! Wire order: rows of 128 bytes, row 0 first; inside a row byte `n` holds columns `8n..8n+7`
//! with bit 7 (the MSB) for column `8n`. The bit order is the documented default of the stock
//! TI firmware and still unconfirmed on hardware, which is why it lives in exactly one place.

use serde::{Deserialize, Serialize};

/// Mirror columns of the DLP7000.
pub const DMD_COLS: usize = 1024;
/// Mirror rows of the DLP7000.
pub const DMD_ROWS: usize = 768;
/// Bytes of one packed row (one bit per mirror).
pub const ROW_BYTES: usize = DMD_COLS / 8;

/// Errors of frame construction and mirror addressing.
#[derive(Debug, thiserror::Error, Clone, PartialEq, Eq)]
pub enum FrameError {
    /// A buffer of the wrong length was offered as a frame.
    #[error("a DMD frame is {expected} bytes (768 rows x 128 bytes), got {actual}")]
    WrongLength {
        /// Bytes a frame needs.
        expected: usize,
        /// Bytes offered.
        actual: usize,
    },
    /// A mirror run leaves the mirror array.
    #[error("mirror run row {row} columns {col_start}..{} leaves the 1024 x 768 array", *col_start as usize + *len as usize)]
    RunOutOfRange {
        /// Row of the run.
        row: u16,
        /// First column of the run.
        col_start: u16,
        /// Mirrors in the run.
        len: u16,
    },
}

impl FrameError {
    /// A stable, machine-readable name of the error class.
    pub fn kind(&self) -> &'static str {
        match self {
            FrameError::WrongLength { .. } => "wrong-length",
            FrameError::RunOutOfRange { .. } => "out-of-range",
        }
    }
}

/// One full binary DMD frame in wire order.
#[derive(Clone, PartialEq, Eq)]
pub struct DmdFrame {
    bytes: Box<[u8]>,
}

impl std::fmt::Debug for DmdFrame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "DmdFrame({} mirrors on)", self.count_on())
    }
}

impl Default for DmdFrame {
    fn default() -> Self {
        Self::dark()
    }
}

impl DmdFrame {
    /// A frame with every mirror off.
    pub fn dark() -> Self {
        Self {
            bytes: vec![0u8; ROW_BYTES * DMD_ROWS].into_boxed_slice(),
        }
    }

    /// Wraps wire bytes (768 rows x 128 bytes).
    pub fn from_bytes(bytes: Vec<u8>) -> Result<Self, FrameError> {
        if bytes.len() != ROW_BYTES * DMD_ROWS {
            return Err(FrameError::WrongLength {
                expected: ROW_BYTES * DMD_ROWS,
                actual: bytes.len(),
            });
        }
        Ok(Self {
            bytes: bytes.into_boxed_slice(),
        })
    }

    /// The frame in wire order.
    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes
    }

    /// The 128 bytes of one row; `None` past the last row.
    pub fn row(&self, row: usize) -> Option<&[u8]> {
        self.bytes.get(row * ROW_BYTES..(row + 1) * ROW_BYTES)
    }

    /// Turns every mirror off, keeping the allocation.
    pub fn clear(&mut self) {
        self.bytes.fill(0);
    }

    /// Whether mirror (row, col) is on; mirrors outside the array read as off.
    pub fn get(&self, row: usize, col: usize) -> bool {
        if row >= DMD_ROWS || col >= DMD_COLS {
            return false;
        }
        self.bytes[row * ROW_BYTES + col / 8] & (0x80 >> (col % 8)) != 0
    }

    /// Sets mirror (row, col); mirrors outside the array are ignored.
    pub fn set(&mut self, row: usize, col: usize, on: bool) {
        if row >= DMD_ROWS || col >= DMD_COLS {
            return;
        }
        let byte = &mut self.bytes[row * ROW_BYTES + col / 8];
        let mask = 0x80u8 >> (col % 8);
        if on {
            *byte |= mask;
        } else {
            *byte &= !mask;
        }
    }

    /// Turns on every mirror of a run (runs are validated when built, so this cannot fail).
    pub fn light_run(&mut self, run: MirrorRun) {
        let base = run.row as usize * ROW_BYTES;
        for (word, mask) in run_word_masks(run) {
            let at = base + word * 8;
            let mut w = [0u8; 8];
            w.copy_from_slice(&self.bytes[at..at + 8]);
            let merged = u64::from_be_bytes(w) | mask;
            self.bytes[at..at + 8].copy_from_slice(&merged.to_be_bytes());
        }
    }

    /// Turns on every mirror of a set.
    pub fn light_set(&mut self, set: &MirrorSet) {
        for &run in set.runs() {
            self.light_run(run);
        }
    }

    /// How many mirrors of a run are on.
    pub fn count_on_in_run(&self, run: MirrorRun) -> u32 {
        let base = run.row as usize * ROW_BYTES;
        run_word_masks(run)
            .map(|(word, mask)| {
                let at = base + word * 8;
                let mut w = [0u8; 8];
                w.copy_from_slice(&self.bytes[at..at + 8]);
                (u64::from_be_bytes(w) & mask).count_ones()
            })
            .sum()
    }

    /// How many mirrors of a set are on.
    pub fn count_on_in_set(&self, set: &MirrorSet) -> u32 {
        set.runs().iter().map(|&r| self.count_on_in_run(r)).sum()
    }

    /// How many mirrors are on in the whole frame.
    pub fn count_on(&self) -> u64 {
        self.bytes.iter().map(|b| u64::from(b.count_ones())).sum()
    }

    /// Rows that hold at least one mirror that is on, ascending.
    pub fn rows_in_use(&self) -> Vec<usize> {
        (0..DMD_ROWS)
            .filter(|&r| {
                self.bytes[r * ROW_BYTES..(r + 1) * ROW_BYTES]
                    .iter()
                    .any(|&b| b != 0)
            })
            .collect()
    }
}

/// The 64-mirror words a run touches, as (word index in the row, mask). Words are read
/// big-endian so that the most significant bit is the leftmost mirror, matching the wire order.
fn run_word_masks(run: MirrorRun) -> impl Iterator<Item = (usize, u64)> {
    let lo = run.col_start as usize;
    let hi = lo + run.len as usize;
    (lo / 64..hi.div_ceil(64)).map(move |w| {
        let a = lo.max(w * 64) - w * 64;
        let b = hi.min(w * 64 + 64) - w * 64;
        // Bits a..b counted from the MSB.
        let left = if a == 0 { u64::MAX } else { u64::MAX >> a };
        let right = if b == 64 { u64::MAX } else { !(u64::MAX >> b) };
        (w, left & right)
    })
}

/// A horizontal run of mirrors on one row.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct MirrorRun {
    /// Mirror row, 0 at the top.
    pub row: u16,
    /// First mirror column of the run.
    pub col_start: u16,
    /// Mirrors in the run (at least one).
    pub len: u16,
}

impl MirrorRun {
    /// A run checked against the mirror array.
    pub fn new(row: u16, col_start: u16, len: u16) -> Result<Self, FrameError> {
        if len == 0 || row as usize >= DMD_ROWS || col_start as usize + len as usize > DMD_COLS {
            return Err(FrameError::RunOutOfRange {
                row,
                col_start,
                len,
            });
        }
        Ok(Self {
            row,
            col_start,
            len,
        })
    }

    /// Iterates the (row, col) of every mirror of the run.
    pub fn mirrors(self) -> impl Iterator<Item = (usize, usize)> {
        let row = self.row as usize;
        (self.col_start as usize..self.col_start as usize + self.len as usize)
            .map(move |c| (row, c))
    }
}

/// A set of mirrors stored as row runs, sorted by row then column, never overlapping.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct MirrorSet {
    runs: Vec<MirrorRun>,
    count: u32,
}

impl MirrorSet {
    /// An empty set.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one mirror; mirrors must arrive in row-major order (row, then column), which is how
    /// a raster scan produces them, so runs merge as they grow.
    pub fn push_mirror(&mut self, row: u16, col: u16) {
        if let Some(last) = self.runs.last_mut() {
            if last.row == row && last.col_start + last.len == col {
                last.len += 1;
                self.count += 1;
                return;
            }
        }
        self.runs.push(MirrorRun {
            row,
            col_start: col,
            len: 1,
        });
        self.count += 1;
    }

    /// The runs, in row-major order.
    pub fn runs(&self) -> &[MirrorRun] {
        &self.runs
    }

    /// Number of mirrors in the set.
    pub fn count(&self) -> u32 {
        self.count
    }

    /// Whether the set holds no mirror.
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// Iterates the (row, col) of every mirror.
    pub fn mirrors(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        self.runs.iter().flat_map(|r| r.mirrors())
    }

    /// The first mirror of the set, if any.
    pub fn first_mirror(&self) -> Option<(usize, usize)> {
        self.runs
            .first()
            .map(|r| (r.row as usize, r.col_start as usize))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn column_zero_is_msb_of_byte_zero() {
        let mut f = DmdFrame::dark();
        f.set(0, 0, true);
        assert_eq!(f.as_bytes()[0], 0x80);
        f.set(1, 9, true);
        assert_eq!(f.as_bytes()[ROW_BYTES + 1], 0x40);
        assert!(f.get(1, 9));
        assert!(!f.get(1, 8));
        assert_eq!(f.count_on(), 2);
        assert_eq!(f.rows_in_use(), vec![0, 1]);
    }

    #[test]
    fn runs_light_and_count_exactly() {
        let mut f = DmdFrame::dark();
        let run = MirrorRun::new(5, 3, 30).expect("valid run");
        f.light_run(run);
        assert_eq!(f.count_on_in_run(run), 30);
        assert_eq!(f.count_on(), 30);
        assert!(!f.get(5, 2) && f.get(5, 3) && f.get(5, 32) && !f.get(5, 33));
    }

    #[test]
    fn invalid_runs_and_buffers_are_rejected() {
        assert!(MirrorRun::new(768, 0, 1).is_err());
        assert!(MirrorRun::new(0, 1000, 30).is_err());
        assert!(MirrorRun::new(0, 0, 0).is_err());
        let e = DmdFrame::from_bytes(vec![0; 10]).expect_err("too short");
        assert_eq!(e.kind(), "wrong-length");
    }

    #[test]
    fn mirror_sets_merge_adjacent_mirrors() {
        let mut s = MirrorSet::new();
        for c in 10..20 {
            s.push_mirror(3, c);
        }
        s.push_mirror(4, 10);
        assert_eq!(s.runs().len(), 2);
        assert_eq!(s.count(), 11);
        assert_eq!(s.mirrors().count(), 11);
    }

    proptest::proptest! {
        #[test]
        fn light_then_count_round_trips(row in 0u16..768, start in 0u16..1024, len in 1u16..200) {
            let len = len.min(1024 - start);
            let run = MirrorRun::new(row, start, len).expect("in range");
            let mut f = DmdFrame::dark();
            f.light_run(run);
            proptest::prop_assert_eq!(f.count_on_in_run(run), u32::from(len));
            proptest::prop_assert_eq!(f.count_on(), u64::from(len));
            let bytes = f.as_bytes().to_vec();
            proptest::prop_assert_eq!(DmdFrame::from_bytes(bytes).expect("length"), f);
        }
    }
}
