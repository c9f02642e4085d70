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
    let (side, data) = depth_pixels(depth_m, n);
    write_png(path, side, side, png::ColorType::Rgb, &data)
}

/// [`write_depth`]'s picture as PNG bytes in memory, for a live preview that is served without
/// touching the disk (concurrent requests then never see a half-replaced file).
pub fn encode_depth_png(depth_m: &[Option<f64>], n: usize) -> Result<Vec<u8>> {
    let (side, data) = depth_pixels(depth_m, n);
    let mut out = Vec::new();
    let in_memory = Path::new("(in-memory preview.png)");
    {
        let mut enc = png::Encoder::new(&mut out, side as u32, side as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().map_err(|e| Error::io(in_memory, e))?;
        w.write_image_data(&data)
            .map_err(|e| Error::io(in_memory, e))?;
        w.finish().map_err(|e| Error::io(in_memory, e))?;
    }
    Ok(out)
}

/// The RGB pixels of a depth map, upscaled: the side in pixels and the row-major bytes.
fn depth_pixels(depth_m: &[Option<f64>], n: usize) -> (usize, Vec<u8>) {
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
    (side, data)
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

/// The font every chart uses, shipped with the crate so a chart looks the same on every machine
/// (DejaVu Sans; licence in `assets/fonts/LICENSE-DejaVu.txt`).
const CHART_FONT: &[u8] = include_bytes!("../assets/fonts/DejaVuSans.ttf");

fn register_chart_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if plotters::style::register_font(
            "sans-serif",
            plotters::style::FontStyle::Normal,
            CHART_FONT,
        )
        .is_err()
        {
            tracing::warn!("the chart font could not be loaded; charts will have no text");
        }
    });
}

/// Draws reconstruction time (log axis) against `snr_db`, one curve per (method, layout)
/// through its sampling ratios, into a PNG.
pub fn plot_speed_error(
    rows: &[crate::bench::speed_error::SpeedErrorRow],
    path: &Path,
) -> Result<()> {
    use plotters::prelude::*;
    register_chart_font();
    let io = |e: String| Error::Io {
        path: path.display().to_string(),
        message: e,
    };
    let points: Vec<(f64, f64)> = rows
        .iter()
        .filter_map(|r| r.snr_db.map(|s| (r.seconds.max(1e-7), s)))
        .collect();
    let (x_min, x_max) = points
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(a, b), (x, _)| {
            (a.min(*x), b.max(*x))
        });
    let (y_min, y_max) = points
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), (_, y)| {
            (a.min(*y), b.max(*y))
        });
    let (x_min, x_max) = if points.is_empty() {
        (1e-4, 1.0)
    } else {
        (x_min / 1.5, x_max * 1.5)
    };
    let (y_min, y_max) = if points.is_empty() {
        (0.0, 1.0)
    } else {
        (y_min - 1.0, y_max + 1.0)
    };
    let root = BitMapBackend::new(path, (1200, 800)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| io(e.to_string()))?;
    let mut chart = ChartBuilder::on(&root)
        .caption("Reconstruction time against snr_db", ("sans-serif", 24))
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(64)
        .build_cartesian_2d((x_min..x_max).log_scale(), y_min..y_max)
        .map_err(|e| io(e.to_string()))?;
    chart
        .configure_mesh()
        .x_desc("median reconstruction time (s, log)")
        .y_desc("snr_db (dB)")
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| io(e.to_string()))?;
    let mut series: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    for r in rows {
        let Some(snr) = r.snr_db else { continue };
        let key = format!("{} {}", r.method.as_str(), r.layout);
        let point = (r.seconds.max(1e-7), snr);
        match series.iter_mut().find(|(k, _)| *k == key) {
            Some((_, v)) => v.push(point),
            None => series.push((key, vec![point])),
        }
    }
    for (i, (key, pts)) in series.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        chart
            .draw_series(LineSeries::new(pts.iter().copied(), color.stroke_width(2)))
            .map_err(|e| io(e.to_string()))?
            .label(key.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 16, y)], color.stroke_width(2))
            });
        chart
            .draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))
            .map_err(|e| io(e.to_string()))?;
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 12))
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(|e| io(e.to_string()))?;
    root.present().map_err(|e| io(e.to_string()))?;
    Ok(())
}
