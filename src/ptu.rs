//! `r3dcgi ptu`: PicoQuant TTTR files, summarised and turned into per-pattern histograms.

use crate::error::{Error, Result};
use r3dcgi_firmware_protocols::ptu::{self, HistogramConfig, Summary};
use std::path::Path;

/// Files larger than this are refused rather than read whole into memory.
pub const MAX_FILE_BYTES: u64 = 4 << 30;

fn read(path: &Path) -> Result<Vec<u8>> {
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if meta.len() > MAX_FILE_BYTES {
        return Err(Error::invalid(
            "FILE",
            format!(
                "{} is {} bytes; at most {MAX_FILE_BYTES}",
                path.display(),
                meta.len()
            ),
        ));
    }
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

fn ptu_error(path: &Path, e: ptu::PtuError) -> Error {
    Error::RunFolder {
        path: path.display().to_string(),
        message: format!("not a readable PTU file ({}): {e}", e.kind()),
    }
}

/// Record type, resolutions and the counts of photons, overflows and markers of a PTU file.
pub fn info(path: &Path) -> Result<Summary> {
    let bytes = read(path)?;
    ptu::summarize(&bytes).map_err(|e| ptu_error(path, e))
}

/// What `ptu histograms` did, beside the histograms it wrote.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct HistogramReport {
    /// Patterns (marker segments) found.
    pub patterns: usize,
    /// Bins per pattern.
    pub bins: usize,
    /// Photons counted into some bin.
    pub photons_binned: u64,
    /// Photons before the first pattern marker.
    pub dropped_before_first_marker: u64,
    /// Photons outside the bin window.
    pub dropped_outside_window: u64,
}

/// Splits the T3 stream of `path` at every marker with a bit of `marker_mask`, histograms each
/// segment's micro times (`bins` bins of `bin_width_ps` from `offset_ps`) and writes
/// `histograms.npy` (M x bins, u32) into `out`.
pub fn histograms(
    path: &Path,
    marker_mask: u8,
    bin_width_ps: u64,
    bins: usize,
    offset_ps: i64,
    out: &Path,
) -> Result<HistogramReport> {
    if marker_mask == 0 {
        return Err(Error::invalid(
            "marker",
            "must be a non-zero marker bitmask (e.g. 4 for marker input 3)",
        ));
    }
    if bin_width_ps == 0 {
        return Err(Error::invalid("bin_width_ps", "must be at least 1 ps"));
    }
    if bins == 0 || bins > ptu::MAX_BINS {
        return Err(Error::invalid(
            "bins",
            format!("must be in 1..={}, got {bins}", ptu::MAX_BINS),
        ));
    }
    let bytes = read(path)?;
    let header = ptu::Header::parse(&bytes).map_err(|e| ptu_error(path, e))?;
    let resolution_s = header.resolution().map_err(|e| ptu_error(path, e))?;
    let mut config = HistogramConfig::new(marker_mask, bin_width_ps, bins, resolution_s);
    config.offset_ps = offset_ps;
    let h = ptu::histogram_file(&bytes, &config).map_err(|e| ptu_error(path, e))?;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let file = out.join("histograms.npy");
    let arr = ndarray::Array2::from_shape_vec((h.patterns(), h.bins), h.counts.clone())
        .map_err(|e| Error::io(&file, e))?;
    ndarray_npy::write_npy(&file, &arr).map_err(|e| Error::io(&file, e))?;
    Ok(HistogramReport {
        patterns: h.patterns(),
        bins: h.bins,
        photons_binned: h.photons_binned,
        dropped_before_first_marker: h.dropped_before_first_marker,
        dropped_outside_window: h.dropped_outside_window,
    })
}
