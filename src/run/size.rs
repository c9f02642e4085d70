//! How many bytes a run folder will need, estimated before the run starts.
//!
//! The daemon checks this figure against its configured limits and the free space of the data
//! directory before it creates a run, so a request that cannot fit is refused up front instead of
//! failing hours later with a full disk. The estimate errs high: it counts the raw data twice
//! (the append-only chunk file while the run acquires, then `patterns.npy` and
//! `histograms.npy` written from it at the end, while both exist) plus the result images.

/// Bytes of one `.npy` header: numpy pads the header so the data start 64-byte aligned, and our
/// shapes never need more than one 128-byte block.
const NPY_HEADER_BYTES: u64 = 128;

/// Allowance for everything that does not scale with the data: `spec.json`, `summary.json`,
/// `depth.png`, the point cloud and the catalogue row.
const FIXED_BYTES: u64 = 1 << 20;

/// What a run's size depends on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunShape {
    /// Patterns the run will project (including the complementary ones of a pass pair).
    pub patterns: u64,
    /// Cells (layout pixels) per pattern.
    pub cells: u64,
    /// Histogram bins per pattern.
    pub bins: u64,
    /// Most depth slices the run may write.
    pub slices: u64,
    /// Pixels of one Cartesian slice image (side x side).
    pub image_pixels: u64,
}

/// The estimated size of a run folder in bytes, or `None` when the figure does not fit in a
/// `u64` (a request that large is refused whatever the limits say).
pub fn estimated_run_bytes(shape: RunShape) -> Option<u64> {
    // One stored pattern in the chunk file: bit-packed cells, a saturation flag, u32 counts.
    let chunk_record = shape
        .cells
        .div_ceil(64)
        .checked_mul(8)?
        .checked_add(1)?
        .checked_add(shape.bins.checked_mul(4)?)?;
    let chunks = shape.patterns.checked_mul(chunk_record)?;
    // patterns.npy holds one u8 per cell, histograms.npy one u32 per bin, saturated.npy one byte.
    let npy_row = shape
        .cells
        .checked_add(shape.bins.checked_mul(4)?)?
        .checked_add(1)?;
    let npy = shape
        .patterns
        .checked_mul(npy_row)?
        .checked_add(3 * NPY_HEADER_BYTES)?;
    // Per slice: f64 slice image, f64 cells, truth and flat field on the cells, truth image,
    // a log-polar image of at most the cells, and a PNG no larger than the raw pixels.
    let per_slice = shape
        .image_pixels
        .checked_mul(8 + 8 + 1)?
        .checked_add(shape.cells.checked_mul(8 * 4)?)?
        .checked_add(6 * NPY_HEADER_BYTES)?;
    let slices = shape.slices.checked_mul(per_slice)?;
    chunks
        .checked_add(npy)?
        .checked_add(slices)?
        .checked_add(FIXED_BYTES)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shape(patterns: u64, cells: u64, bins: u64) -> RunShape {
        RunShape {
            patterns,
            cells,
            bins,
            slices: 16,
            image_pixels: 64 * 64,
        }
    }

    #[test]
    fn a_small_run_is_its_fixed_allowance_and_slice_images() {
        let bytes = estimated_run_bytes(shape(10, 16, 8)).expect("fits in u64");
        // 16 slices of 64 x 64 f64/f64/u8 images are 1.1 MB of it, the raw data under 1 kB.
        assert!(
            bytes > 2 * FIXED_BYTES && bytes < 2 * FIXED_BYTES + 200_000,
            "{bytes}"
        );
    }

    #[test]
    fn the_raw_data_count_twice_and_grow_with_patterns_and_bins() {
        let small = estimated_run_bytes(shape(1000, 4096, 1024)).expect("fits in u64");
        let double = estimated_run_bytes(shape(2000, 4096, 1024)).expect("fits in u64");
        // 1000 more patterns of 4096 cells and 1024 u32 bins: 4,096 B of counts, 512 B of packed
        // bits and 1 flag byte in the chunks, 4,096 + 4,096 + 1 B in the npy files.
        assert_eq!(double - small, 1000 * (512 + 1 + 4096 + 4096 + 4096 + 1));
    }

    #[test]
    fn the_issue_example_is_terabytes_and_absurd_sizes_overflow_to_none() {
        // 128 x 128 at sampling ratio 122 is about 2 M patterns; 1,048,576 bins of u32.
        let bytes = estimated_run_bytes(shape(2_000_000, 16_384, 1_048_576)).expect("fits in u64");
        assert!(bytes > 16_000_000_000_000, "{bytes}");
        assert_eq!(estimated_run_bytes(shape(u64::MAX, 1, 1)), None);
    }
}
