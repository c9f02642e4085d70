//! A run folder's files: the raw data (`patterns.npy`, `histograms.npy`, `saturated.npy`, or
//! the daemon's chunk file), `spec.json`, the depth map, the point cloud and the preview.

use super::request::PreparedRun;
use super::results::recon_settings;
use super::spec::RunSpec;
use crate::error::{Error, Result};
use crate::imaging::layout::Layout;
use crate::imaging::patterns::PatternSet;
use crate::imaging::recon::{reconstruct, HistogramSet};
use crate::imaging::response::{InstrumentResponse, NominalResponse};
use crate::render;
use crate::storage::{AtomicFile, StorageError};
use ndarray::Array2;
use ndarray_npy::WriteNpyExt;
use r3dcgi_instrument::Instrument;
use r3dcgi_sim::scene::SceneError;
use r3dcgi_sim::Scene;
use serde::Serialize;
use std::path::Path;

/// The detector's histograms as one pattern-major block, with their saturation flags.
pub fn histogram_set(histograms: &[r3dcgi_drivers::Histogram], bins: usize) -> HistogramSet {
    HistogramSet {
        bins,
        counts: histograms
            .iter()
            .flat_map(|h| h.counts.iter().copied())
            .collect(),
        saturated: histograms.iter().map(|h| h.saturated).collect(),
    }
}

/// Writes the depth map as an ASCII PLY point cloud: one vertex per pixel that has a depth, at
/// its position in the target plane (x right, y up, metres) and its depth as z.
pub fn write_point_cloud(
    path: &Path,
    depth: &[Option<f64>],
    n: usize,
    field_radius_mm: f64,
) -> Result<()> {
    use std::fmt::Write as _;
    let points: Vec<(f64, f64, f64)> = depth
        .iter()
        .enumerate()
        .filter_map(|(px, d)| {
            let d = (*d)?;
            let (row, col) = (px / n, px % n);
            let half = field_radius_mm * 1e-3;
            let x = ((col as f64 + 0.5) / n as f64 * 2.0 - 1.0) * half;
            let y = (1.0 - (row as f64 + 0.5) / n as f64 * 2.0) * half;
            Some((x, y, d))
        })
        .collect();
    let mut text = String::with_capacity(64 + points.len() * 40);
    let _ = write!(
        text,
        "ply\nformat ascii 1.0\ncomment r3dcgi depth map: x, y in the target plane, z the depth, metres\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
        points.len()
    );
    for (x, y, z) in points {
        let _ = writeln!(text, "{x:.6} {y:.6} {z:.6}");
    }
    crate::storage::write_atomic(path, text.as_bytes())?;
    Ok(())
}

/// Writes an `.npy` array to `path` whole or not at all (a temporary file renamed into place),
/// so a reader never finds a header that promises rows the file does not hold.
pub fn write_npy_atomic(path: &Path, array: &impl WriteNpyExt) -> Result<()> {
    let mut f = AtomicFile::create(path)?;
    array.write_npy(&mut f).map_err(|e| match e {
        ndarray_npy::WriteNpyError::Io(io) => Error::from(StorageError::from_io(path, io)),
        other => Error::io(path, other),
    })?;
    f.commit()?;
    Ok(())
}

/// Writes a PNG with `render` to a temporary file, then puts it in place atomically.
pub fn write_png_atomic(path: &Path, render: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let tmp = crate::storage::files::temp_path(path);
    if let Err(e) = render(&tmp) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    crate::storage::files::commit_written(&tmp, path)?;
    Ok(())
}

/// Writes a preview of a run in progress to `path` (atomically): the depth map of what has been
/// measured so far.
pub fn write_preview(
    path: &Path,
    prepared: &PreparedRun,
    patterns: &PatternSet,
    histograms: &HistogramSet,
) -> Result<()> {
    let png = preview_png(prepared, patterns, histograms)?;
    crate::storage::files::write_atomic(path, &png)?;
    Ok(())
}

/// The preview of [`write_preview`] as PNG bytes in memory (what the daemon serves while a run
/// is going, so no request ever reads a file another request is replacing).
pub fn preview_png(
    prepared: &PreparedRun,
    patterns: &PatternSet,
    histograms: &HistogramSet,
) -> Result<Vec<u8>> {
    let spec = &prepared.spec;
    let settings = recon_settings(&prepared.layout, prepared.response(), spec, spec.method);
    let results = reconstruct(&settings, patterns, histograms);
    let n = spec.image_size;
    let cover = prepared.layout.pixel_cover(n, 4);
    let images: Vec<(bool, f64, Vec<f64>)> = results
        .iter()
        .map(|r| {
            (
                r.empty_reason.is_none(),
                r.window.depth_m,
                cover.resample(&r.cells),
            )
        })
        .collect();
    let depth = depth_map(&images, n);
    render::encode_depth_png(&depth, n)
}

/// Writes `patterns.npy`, `histograms.npy` and `saturated.npy` from the run's chunk file (what a
/// daemon stores while acquiring), for a folder whose run never finished. No-op without one.
pub fn materialize_chunks(dir: &Path) -> Result<usize> {
    if !dir.join(crate::storage::CHUNK_FILE).is_file() {
        return Ok(0);
    }
    let (patterns, histograms) = read_chunk_file(dir)?;
    write_raw(dir, &patterns, &histograms)?;
    Ok(patterns.len())
}

/// The rows of the run folder's chunk file that are fully stored (complete, checksum-valid
/// chunks), without writing anything; `None` without a chunk file.
pub fn stored_rows(dir: &Path) -> Result<Option<usize>> {
    if !dir.join(crate::storage::CHUNK_FILE).is_file() {
        return Ok(None);
    }
    let (patterns, _) = read_chunk_file(dir)?;
    Ok(Some(patterns.len()))
}

fn read_chunk_file(dir: &Path) -> Result<(PatternSet, HistogramSet)> {
    let path = dir.join(crate::storage::CHUNK_FILE);
    let read = crate::storage::read_chunks(dir).map_err(|e| Error::RunFolder {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    if let Some(damage) = &read.damage {
        tracing::warn!(
            "{}: {damage}; the {} patterns before it are used",
            path.display(),
            read.patterns
        );
    }
    let words = read.cells.div_ceil(64);
    let mut patterns = PatternSet::new(read.cells);
    for m in 0..read.patterns {
        patterns.push_words(&read.pattern_words[m * words..(m + 1) * words]);
    }
    Ok((
        patterns,
        HistogramSet {
            bins: read.bins,
            counts: read.counts,
            saturated: read.saturated,
        },
    ))
}

/// Per pixel, the depth of the slice that returns most strongly there (each slice's image scaled
/// to its own bright level), or `None` where no slice rises above a third of its bright level.
pub fn depth_map(images: &[(bool, f64, Vec<f64>)], n: usize) -> Vec<Option<f64>> {
    let scales: Vec<f64> = images
        .iter()
        .map(|(_, _, img)| {
            let mut pos: Vec<f64> = img.iter().copied().filter(|v| *v > 0.0).collect();
            pos.sort_by(f64::total_cmp);
            pos.get((pos.len() as f64 * 0.98) as usize)
                .copied()
                .unwrap_or(0.0)
        })
        .collect();
    (0..n * n)
        .map(|px| {
            let mut best: Option<(f64, f64)> = None;
            for ((ok, depth, img), &scale) in images.iter().zip(&scales) {
                if !ok || scale <= 0.0 {
                    continue;
                }
                let v = img[px] / scale;
                if v > 1.0 / 3.0 && best.is_none_or(|(bv, _)| v > bv) {
                    best = Some((v, *depth));
                }
            }
            best.map(|(_, d)| d)
        })
        .collect()
}

pub(super) fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| Error::io(path, e))?;
    // Write then rename, so a crash never leaves half a JSON file behind.
    crate::storage::write_atomic(path, (text + "\n").as_bytes())?;
    Ok(())
}

pub(super) fn write_f32(path: &Path, values: &[f64], rows: usize, cols: usize) -> Result<()> {
    let data: Vec<f32> = values.iter().map(|&v| v as f32).collect();
    let arr = Array2::from_shape_vec((rows, cols), data).map_err(|e| Error::io(path, e))?;
    write_npy_atomic(path, &arr)
}

pub(super) fn write_f64(path: &Path, values: &[f64]) -> Result<()> {
    let arr = ndarray::Array1::from_vec(values.to_vec());
    write_npy_atomic(path, &arr)
}

/// Writes `patterns.npy` (M x cells, u8), `histograms.npy` (M x bins, u32) and
/// `saturated.npy` (M, u8), each whole or not at all, with the same M rows in all three: a
/// histogram without all of its bins is not written, and neither is its pattern.
pub fn write_raw(dir: &Path, patterns: &PatternSet, histograms: &HistogramSet) -> Result<()> {
    let rows = patterns
        .len()
        .min(histograms.counts.len() / histograms.bins.max(1));
    let p = dir.join("patterns.npy");
    let mut bytes = patterns.to_bytes();
    bytes.truncate(rows * patterns.cells());
    let arr =
        Array2::from_shape_vec((rows, patterns.cells()), bytes).map_err(|e| Error::io(&p, e))?;
    write_npy_atomic(&p, &arr)?;
    let h = dir.join("histograms.npy");
    let arr = Array2::from_shape_vec(
        (rows, histograms.bins),
        histograms.counts[..rows * histograms.bins].to_vec(),
    )
    .map_err(|e| Error::io(&h, e))?;
    write_npy_atomic(&h, &arr)?;
    let s = dir.join("saturated.npy");
    let mut flags: Vec<u8> = histograms.saturated.iter().map(|&f| u8::from(f)).collect();
    flags.resize(rows, 0);
    write_npy_atomic(&s, &ndarray::Array1::from_vec(flags))
}

/// Reads and checks `patterns.npy` and `histograms.npy` of a run folder.
pub fn read_raw(dir: &Path, cells: usize, bins: usize) -> Result<(PatternSet, HistogramSet)> {
    let folder_err = |p: &Path, message: String| Error::RunFolder {
        path: p.display().to_string(),
        message,
    };
    let p = dir.join("patterns.npy");
    // A daemon run that never finished (crash, kill -9) has only its chunk file.
    if !p.is_file()
        && !dir.join("histograms.npy").is_file()
        && dir.join(crate::storage::CHUNK_FILE).is_file()
    {
        let (patterns, histograms) = read_chunk_file(dir)?;
        if patterns.cells() != cells || histograms.bins != bins {
            return Err(folder_err(
                &dir.join(crate::storage::CHUNK_FILE),
                format!(
                    "holds {} cells x {} bins; spec.json says {cells} x {bins}",
                    patterns.cells(),
                    histograms.bins
                ),
            ));
        }
        return Ok((patterns, histograms));
    }
    let pat: Array2<u8> = ndarray_npy::read_npy(&p)
        .map_err(|e| folder_err(&p, format!("not an M x cells u8 array: {e}")))?;
    if pat.ncols() != cells {
        return Err(folder_err(
            &p,
            format!(
                "has {} columns; the layout in spec.json has {cells} cells",
                pat.ncols()
            ),
        ));
    }
    let bytes: Vec<u8> = pat.iter().copied().collect();
    let patterns = PatternSet::from_bytes(cells, &bytes).map_err(|e| folder_err(&p, e))?;
    let h = dir.join("histograms.npy");
    let hist: Array2<u32> = ndarray_npy::read_npy(&h)
        .map_err(|e| folder_err(&h, format!("not an M x bins u32 array: {e}")))?;
    if hist.ncols() != bins {
        return Err(folder_err(
            &h,
            format!("has {} bins per row; spec.json says {bins}", hist.ncols()),
        ));
    }
    if hist.nrows() != patterns.len() {
        return Err(folder_err(
            &h,
            format!(
                "has {} rows but patterns.npy has {}",
                hist.nrows(),
                patterns.len()
            ),
        ));
    }
    // The detector's saturation flags, one per pattern; older folders and external data may
    // have none.
    let s = dir.join("saturated.npy");
    let saturated = if s.is_file() {
        let flags: ndarray::Array1<u8> = ndarray_npy::read_npy(&s)
            .map_err(|e| folder_err(&s, format!("not an M-long u8 array: {e}")))?;
        if flags.len() != hist.nrows() {
            return Err(folder_err(
                &s,
                format!("has {} flags for {} histograms", flags.len(), hist.nrows()),
            ));
        }
        flags.iter().map(|&f| f != 0).collect()
    } else {
        Vec::new()
    };
    let histograms = HistogramSet {
        bins,
        counts: hist.iter().copied().collect(),
        saturated,
    };
    Ok((patterns, histograms))
}

/// A run folder read and checked: its spec, the layout, scene and nominal instrument it names,
/// and the raw data.
#[derive(Debug)]
pub struct RunFolder {
    /// `spec.json`.
    pub spec: RunSpec,
    /// The layout built from the spec.
    pub layout: Layout,
    /// The spec's scene (no targets when it has none, so no truth).
    pub scene: Scene,
    /// The nominal instrument's response: the spec's `instrument`, else (older specs) the
    /// scene's instrument sections, else the default instrument.
    pub nominal: NominalResponse,
    /// `patterns.npy`.
    pub patterns: PatternSet,
    /// `histograms.npy` with the flags of `saturated.npy`.
    pub histograms: HistogramSet,
}

impl RunFolder {
    /// What a reconstruction of this folder knows about the instrument.
    pub fn response(&self) -> &dyn InstrumentResponse {
        &self.nominal
    }
}

/// Reads `spec.json`, `patterns.npy`, `histograms.npy` and `saturated.npy` of run folder `dir`.
pub fn read_folder(dir: &Path) -> Result<RunFolder> {
    let spec_path = dir.join("spec.json");
    let text = std::fs::read_to_string(&spec_path).map_err(|e| match e.kind() {
        // A wrong path is the user's to fix, not a failing disk.
        std::io::ErrorKind::NotFound => Error::RunFolder {
            path: spec_path.display().to_string(),
            message: "not found: a run folder holds spec.json, patterns.npy and histograms.npy"
                .into(),
        },
        _ => Error::io(&spec_path, e),
    })?;
    let mut spec: RunSpec = serde_json::from_str(&text).map_err(|e| Error::RunFolder {
        path: spec_path.display().to_string(),
        message: e.to_string(),
    })?;
    spec.layout = Layout::as_stored(spec.layout);
    let no_targets = |instrument| Scene {
        name: spec.scene_name.clone(),
        targets: Vec::new(),
        instrument,
    };
    let scene = match &spec.scene {
        // A hardware run records a scene without targets, which a scene file may not be.
        Some(serde_json::Value::Object(map))
            if map
                .get("targets")
                .and_then(|t| t.as_array())
                .is_some_and(|t| t.is_empty()) =>
        {
            let sections = Instrument::from_sections(map).map_err(SceneError::from)?;
            no_targets(map.keys().any(|k| k != "targets").then_some(sections))
        }
        Some(value) => Scene::from_json_str(&value.to_string(), dir, &spec.scene_name)?,
        None => no_targets(None),
    };
    let nominal = NominalResponse::new(spec.instrument.or(scene.instrument).unwrap_or_default());
    if spec.image_size < 8 || spec.image_size > 1024 {
        return Err(Error::RunFolder {
            path: spec_path.display().to_string(),
            message: format!("image_size must be in 8..=1024, got {}", spec.image_size),
        });
    }
    spec.bins.validate().map_err(|e| Error::RunFolder {
        path: spec_path.display().to_string(),
        message: e.to_string(),
    })?;
    let layout = spec.layout.build()?;
    let (patterns, histograms) = read_raw(dir, layout.len(), spec.bins.bins as usize)?;
    Ok(RunFolder {
        spec,
        layout,
        scene,
        nominal,
        patterns,
        histograms,
    })
}
