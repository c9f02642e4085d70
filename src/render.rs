//! PNG pictures of layouts, slices and depth maps, for people to look at (the numbers are in the
//! `.npy` files).

use crate::error::{Error, Result};
use crate::imaging::layout::Layout;
use std::io::BufWriter;
use std::path::Path;

/// Each image pixel becomes a block of this many screen pixels, so a 64 x 64 slice is legible.
pub const UPSCALE: usize = 4;

fn write_png(
    path: &Path,
    width: usize,
    height: usize,
    color: png::ColorType,
    data: &[u8],
) -> Result<()> {
    let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let mut enc = png::Encoder::new(BufWriter::new(file), width as u32, height as u32);
    enc.set_color(color);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().map_err(|e| Error::io(path, e))?;
    w.write_image_data(data).map_err(|e| Error::io(path, e))?;
    w.finish().map_err(|e| Error::io(path, e))?;
    Ok(())
}

/// Writes an `n x n` row-major image as grey levels: 0 maps to black and the 99.5th percentile
/// of the positive values to white (a few hot cells must not darken the whole picture).
pub fn write_grey(path: &Path, values: &[f64], n: usize) -> Result<()> {
    let mut pos: Vec<f64> = values
        .iter()
        .copied()
        .filter(|v| v.is_finite() && *v > 0.0)
        .collect();
    pos.sort_by(f64::total_cmp);
    let white = pos
        .get(((pos.len() as f64 * 0.995) as usize).min(pos.len().saturating_sub(1)))
        .copied()
        .unwrap_or(1.0);
    let white = if white > 0.0 { white } else { 1.0 };
    let side = n * UPSCALE;
    let mut data = vec![0u8; side * side];
    for y in 0..side {
        for x in 0..side {
            let v = values
                .get((y / UPSCALE) * n + x / UPSCALE)
                .copied()
                .unwrap_or(0.0);
            let g = if v.is_finite() {
                (v / white).clamp(0.0, 1.0)
            } else {
                0.0
            };
            data[y * side + x] = (g * 255.0).round() as u8;
        }
    }
    write_png(path, side, side, png::ColorType::Grayscale, &data)
}

/// A perceptually ordered blue-to-yellow ramp (piecewise linear through five anchors).
fn ramp(t: f64) -> [u8; 3] {
    const ANCHORS: [[f64; 3]; 5] = [
        [68.0, 1.0, 84.0],
        [59.0, 82.0, 139.0],
        [33.0, 145.0, 140.0],
        [94.0, 201.0, 98.0],
        [253.0, 231.0, 37.0],
    ];
    let t = t.clamp(0.0, 1.0) * 4.0;
    let i = (t.floor() as usize).min(3);
    let f = t - i as f64;
    let mut out = [0u8; 3];
    for k in 0..3 {
        out[k] = (ANCHORS[i][k] * (1.0 - f) + ANCHORS[i + 1][k] * f).round() as u8;
    }
    out
}

/// Writes an `n x n` depth map in colour (near = blue, far = yellow); `None` pixels are black.
pub fn write_depth(path: &Path, depth_m: &[Option<f64>], n: usize) -> Result<()> {
    let known: Vec<f64> = depth_m.iter().flatten().copied().collect();
    let lo = known.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = known.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let span = if hi > lo { hi - lo } else { 1.0 };
    let side = n * UPSCALE;
    let mut data = vec![0u8; side * side * 3];
    for y in 0..side {
        for x in 0..side {
            if let Some(Some(d)) = depth_m.get((y / UPSCALE) * n + x / UPSCALE) {
                let c = ramp((d - lo) / span);
                data[(y * side + x) * 3..(y * side + x) * 3 + 3].copy_from_slice(&c);
            }
        }
    }
    write_png(path, side, side, png::ColorType::Rgb, &data)
}

/// Draws the cell map of a layout over its field square, `side` pixels wide: each cell in its
/// own colour (neighbours differ), outside the field black.
pub fn write_layout(path: &Path, layout: &Layout, side: usize) -> Result<()> {
    let r = layout.field_radius_mm();
    let step = 2.0 * r / side as f64;
    let mut data = vec![0u8; side * side * 3];
    for py in 0..side {
        for px in 0..side {
            let x = -r + (px as f64 + 0.5) * step;
            let y = r - (py as f64 + 0.5) * step;
            if let Some(c) = layout.cell_at_mm(x, y) {
                // A multiplicative hash scatters consecutive indices across the colour ramp.
                let h = (c as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40;
                let mut rgb = ramp((h % 1000) as f64 / 999.0);
                if c < layout.fovea_cells() {
                    rgb = [rgb[0] / 2 + 100, rgb[1] / 2 + 60, rgb[2] / 2];
                }
                data[(py * side + px) * 3..(py * side + px) * 3 + 3].copy_from_slice(&rgb);
            }
        }
    }
    write_png(path, side, side, png::ColorType::Rgb, &data)
}
