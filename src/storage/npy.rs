//! A check that a `.npy` file holds exactly the data its header declares, before it is served.
//!
//! Results are written atomically ([`files`](super::files)), so a daemon of this version never
//! leaves a short array behind; a folder written by an older version, or damaged later, may
//! still hold one. A reader trusts the header, so a file whose header promises more rows than
//! follow is refused rather than served.
//!
//! Format facts (NumPy's "NEP 1, a simple file format for NumPy arrays"): the magic
//! `\x93NUMPY`, a major and a minor version byte, the header length (u16 little-endian in
//! version 1, u32 in versions 2 and 3), then the header itself, a Python dict literal with the
//! keys `descr`, `fortran_order` and `shape`; the raw data follow and are exactly
//! `product(shape) x itemsize` bytes.

use super::{Result, StorageError};
use std::io::Read;
use std::path::Path;

const MAGIC: &[u8; 6] = b"\x93NUMPY";
/// Longest header accepted: NumPy itself never writes more than a few hundred bytes for the
/// shapes here, and a bounded read keeps a damaged length field harmless.
const MAX_HEADER: usize = 65_536;

/// The file length the `.npy` header at the start of `prefix` declares: preamble, header and
/// data. `prefix` must hold the whole header.
pub fn declared_len(prefix: &[u8]) -> std::result::Result<u64, String> {
    if prefix.len() < 10 || &prefix[..6] != MAGIC {
        return Err("not a .npy file (bad magic)".into());
    }
    let (major, start, header_len) = match prefix[6] {
        1 => (1, 10, u16::from_le_bytes([prefix[8], prefix[9]]) as usize),
        2 | 3 => {
            let b = prefix
                .get(8..12)
                .ok_or_else(|| "header length cut short".to_owned())?;
            (
                prefix[6],
                12,
                u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize,
            )
        }
        v => return Err(format!("unknown .npy format version {v}")),
    };
    if header_len > MAX_HEADER {
        return Err(format!("header of {header_len} bytes is implausibly long"));
    }
    let header = prefix
        .get(start..start + header_len)
        .ok_or_else(|| format!("header of {header_len} bytes is cut short (version {major})"))?;
    let header = std::str::from_utf8(header).map_err(|_| "header is not text".to_owned())?;
    let itemsize = descr_itemsize(header)?;
    let elements = shape_elements(header)?;
    elements
        .checked_mul(itemsize)
        .and_then(|data| data.checked_add((start + header_len) as u64))
        .ok_or_else(|| "declared size overflows".to_owned())
}

/// The size in bytes of one element of the header's `descr` (`'<u4'`, `'|u1'`, `'<f8'`, ...).
fn descr_itemsize(header: &str) -> std::result::Result<u64, String> {
    let rest = value_after(header, "descr")?;
    let quote = rest
        .chars()
        .next()
        .filter(|c| *c == '\'' || *c == '"')
        .ok_or_else(|| "descr is not a simple type string".to_owned())?;
    let body = &rest[1..];
    let end = body
        .find(quote)
        .ok_or_else(|| "descr is not terminated".to_owned())?;
    let descr = &body[..end];
    let digits: String = descr.chars().skip_while(|c| !c.is_ascii_digit()).collect();
    digits
        .parse::<u64>()
        .ok()
        .filter(|n| *n > 0)
        .ok_or_else(|| format!("descr `{descr}` has no element size"))
}

/// The product of the header's `shape` tuple (1 for a scalar `()`).
fn shape_elements(header: &str) -> std::result::Result<u64, String> {
    let rest = value_after(header, "shape")?;
    let inner = rest
        .strip_prefix('(')
        .and_then(|r| r.split_once(')'))
        .map(|(inner, _)| inner)
        .ok_or_else(|| "shape is not a tuple".to_owned())?;
    let mut n: u64 = 1;
    for part in inner.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let d = part
            .parse::<u64>()
            .map_err(|_| format!("shape entry `{part}` is not a number"))?;
        n = n
            .checked_mul(d)
            .ok_or_else(|| "shape overflows".to_owned())?;
    }
    Ok(n)
}

/// The text after `'key':` in the header dict, leading spaces removed.
fn value_after<'a>(header: &'a str, key: &str) -> std::result::Result<&'a str, String> {
    for quote in ['\'', '"'] {
        let pattern = format!("{quote}{key}{quote}");
        if let Some(at) = header.find(&pattern) {
            let rest = header[at + pattern.len()..].trim_start();
            if let Some(rest) = rest.strip_prefix(':') {
                return Ok(rest.trim_start());
            }
        }
    }
    Err(format!("header has no `{key}`"))
}

/// Checks that the `.npy` file at `path` is exactly as long as its header declares.
pub fn check_npy_file(path: &Path) -> Result<()> {
    let mut f = std::fs::File::open(path).map_err(|e| StorageError::from_io(path, e))?;
    let len = f
        .metadata()
        .map_err(|e| StorageError::from_io(path, e))?
        .len();
    let mut prefix = Vec::with_capacity(1024);
    f.by_ref()
        .take((MAX_HEADER + 12) as u64)
        .read_to_end(&mut prefix)
        .map_err(|e| StorageError::from_io(path, e))?;
    let declared = declared_len(&prefix).map_err(|m| StorageError::corrupt(path, m))?;
    if declared != len {
        return Err(StorageError::corrupt(
            path,
            format!("its header declares {declared} bytes but the file holds {len}"),
        ));
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn npy_u32(rows: usize, cols: usize) -> Vec<u8> {
        let arr = ndarray::Array2::<u32>::zeros((rows, cols));
        let mut out = Vec::new();
        ndarray_npy::WriteNpyExt::write_npy(&arr, &mut out).unwrap();
        out
    }

    #[test]
    fn files_written_by_ndarray_npy_check_out_and_truncated_ones_do_not() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("histograms.npy");
        let bytes = npy_u32(7, 5);
        std::fs::write(&p, &bytes).unwrap();
        check_npy_file(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() - 4]).unwrap();
        let e = check_npy_file(&p).unwrap_err();
        assert_eq!(e.kind(), "storage-corrupt");
        assert!(e.to_string().contains("declares"), "{e}");
        let flags = ndarray::Array1::<u8>::zeros(3);
        let mut out = Vec::new();
        ndarray_npy::WriteNpyExt::write_npy(&flags, &mut out).unwrap();
        assert_eq!(declared_len(&out).unwrap(), out.len() as u64);
        let f = ndarray::Array2::<f64>::zeros((2, 2));
        let mut out = Vec::new();
        ndarray_npy::WriteNpyExt::write_npy(&f, &mut out).unwrap();
        assert_eq!(declared_len(&out).unwrap(), out.len() as u64);
    }

    proptest! {
        #[test]
        fn the_declared_length_is_the_written_length(rows in 0usize..50, cols in 1usize..40) {
            let bytes = npy_u32(rows, cols);
            prop_assert_eq!(declared_len(&bytes).unwrap(), bytes.len() as u64);
        }

        #[test]
        fn garbage_headers_are_errors_not_panics(bytes in prop::collection::vec(any::<u8>(), 0..300)) {
            let mut with_magic = MAGIC.to_vec();
            with_magic.extend_from_slice(&bytes);
            let _ = declared_len(&bytes);
            let _ = declared_len(&with_magic);
        }
    }
}
