//! The estimates a calibration is made of, as pure functions on measured data: the dark floor,
//! the return's position and shape, and each cell's response to a panel that fills the field.

use super::CalibrationError;
use crate::imaging::patterns::PatternSet;
use crate::imaging::recon::{for_each_lit, HistogramSet};
use r3dcgi_drivers::BinSettings;

/// The floor (dark counts + ambient light) per bin, in counts per pulse, from a run with the
/// laser disarmed: the mean over its patterns divided by the pulses (exposure) per pattern, so a
/// run with another exposure scales it.
pub fn dark_floor_per_pulse(
    histograms: &HistogramSet,
    pulses_per_pattern: u32,
) -> Result<Vec<f64>, CalibrationError> {
    let m = histograms.len();
    if m == 0 || histograms.bins == 0 {
        return Err(CalibrationError::invalid(
            "dark run",
            "holds no histogram: the floor cannot be measured",
        ));
    }
    if pulses_per_pattern == 0 {
        return Err(CalibrationError::invalid(
            "pulses_per_pattern",
            "must be at least 1",
        ));
    }
    let mut sum = vec![0u64; histograms.bins];
    for i in 0..m {
        for (s, &c) in sum.iter_mut().zip(histograms.row(i)) {
            *s += u64::from(c);
        }
    }
    let per = m as f64 * f64::from(pulses_per_pattern);
    Ok(sum.into_iter().map(|s| s as f64 / per).collect())
}

/// The return of a panel in the pattern-summed histogram, floor removed.
#[derive(Debug, Clone, PartialEq)]
pub struct ReturnShape {
    /// First bin of the return (where it stands clear of the noise).
    pub first_bin: usize,
    /// One past its last bin.
    pub end_bin: usize,
    /// Centroid, detector time (s after the pulse).
    pub centroid_s: f64,
    /// Standard deviation in time (pulse and jitter), with the bins' own width removed, s.
    pub sigma_s: f64,
    /// Fraction of the return in each bin of `first_bin..end_bin`; sums to 1.
    pub shape: Vec<f64>,
    /// Counts of the return summed over patterns (floor removed).
    pub counts: f64,
}

/// Finds the return in `histograms` (a panel's run) with the floor `floor_per_pattern` (counts
/// per bin per pattern; empty for none) removed: the run of bins around the highest one where the
/// excess stands above five Poisson sigmas of the data.
pub fn return_shape(
    histograms: &HistogramSet,
    bins: BinSettings,
    floor_per_pattern: &[f64],
) -> Result<ReturnShape, CalibrationError> {
    let m = histograms.len();
    let nb = histograms.bins;
    if m == 0 || nb == 0 {
        return Err(CalibrationError::invalid("panel run", "holds no histogram"));
    }
    let mut raw = vec![0u64; nb];
    for i in 0..m {
        for (s, &c) in raw.iter_mut().zip(histograms.row(i)) {
            *s += u64::from(c);
        }
    }
    let floor = |b: usize| floor_per_pattern.get(b).copied().unwrap_or(0.0) * m as f64;
    let excess: Vec<f64> = raw
        .iter()
        .enumerate()
        .map(|(b, &c)| c as f64 - floor(b))
        .collect();
    let peak = (0..nb)
        .max_by(|&a, &b| excess[a].total_cmp(&excess[b]))
        .unwrap_or(0);
    let noise = |b: usize| 5.0 * (raw[b] as f64 + 1.0).sqrt();
    if excess[peak] <= noise(peak) {
        return Err(CalibrationError::Estimate {
            message: format!(
                "no return stands above the floor in the panel run (highest excess {:.1} counts in bin {peak}); is the laser armed and the panel inside the histogram window?",
                excess[peak]
            ),
        });
    }
    let mut first = peak;
    while first > 0 && excess[first - 1] > noise(first - 1) {
        first -= 1;
    }
    let mut end = peak + 1;
    while end < nb && excess[end] > noise(end) {
        end += 1;
    }
    if first == 0 || end == nb {
        return Err(CalibrationError::Estimate {
            message: format!(
                "the panel's return runs into the edge of the histogram window (bins {first}..{end} of {nb}); move the window (offset, bins) so the whole return fits"
            ),
        });
    }
    let part: Vec<f64> = excess[first..end].iter().map(|v| v.max(0.0)).collect();
    let counts: f64 = part.iter().sum();
    let shape: Vec<f64> = part.iter().map(|v| v / counts).collect();
    let centroid_s = shape
        .iter()
        .enumerate()
        .map(|(k, w)| w * bins.bin_center_s(first + k))
        .sum::<f64>();
    let second = shape
        .iter()
        .enumerate()
        .map(|(k, w)| w * (bins.bin_center_s(first + k) - centroid_s).powi(2))
        .sum::<f64>();
    // Sheppard's correction: binning adds width^2 / 12 to the variance.
    let sigma_s = (second - bins.bin_width_s * bins.bin_width_s / 12.0)
        .max(0.0)
        .sqrt();
    Ok(ReturnShape {
        first_bin: first,
        end_bin: end,
        centroid_s,
        sigma_s,
        shape,
        counts,
    })
}

/// The solve of a panel run for each cell's response.
#[derive(Debug, Clone, PartialEq)]
pub struct PanelSolve {
    /// Per cell, the response divided by `scale` (for the scale the caller gives: photons per
    /// pulse per unit reflectivity).
    pub flat: Vec<f64>,
    /// Patterns used (those not flagged saturated).
    pub patterns_used: usize,
    /// Conjugate-gradient iterations.
    pub iterations: usize,
    /// Root mean square of the buckets' residual, counts.
    pub residual_rms_counts: f64,
    /// What Poisson noise alone would leave, counts (the residual should be about this).
    pub expected_rms_counts: f64,
}

/// Each cell's response from a panel run: the buckets (window `first..end`, floor removed) are
/// modelled as `b_m = sum_c A_mc y_c` and solved for `y` by least squares (conjugate gradients on
/// the normal equations, to convergence), then `F_c = y_c / scale`. A panel lights every cell, so
/// a correlation (GI) would leave each cell the cross-talk of all others; least squares does
/// not, and with Hadamard or complementary patterns the system is well conditioned.
pub fn panel_flat_field(
    patterns: &PatternSet,
    histograms: &HistogramSet,
    window: (usize, usize),
    floor_per_pattern: &[f64],
    scale: f64,
) -> Result<PanelSolve, CalibrationError> {
    let n = patterns.cells();
    let m_all = patterns.len().min(histograms.len());
    let (first, end) = window;
    if first >= end || end > histograms.bins {
        return Err(CalibrationError::invalid(
            "window",
            format!(
                "bins {first}..{end} are not inside the {} bins",
                histograms.bins
            ),
        ));
    }
    if !(scale.is_finite() && scale > 0.0) {
        return Err(CalibrationError::invalid(
            "scale",
            format!("must be positive, got {scale}"),
        ));
    }
    let floor: f64 = (first..end)
        .map(|b| floor_per_pattern.get(b).copied().unwrap_or(0.0))
        .sum();
    let mut used = Vec::with_capacity(m_all);
    let mut bucket = Vec::with_capacity(m_all);
    let mut raw_sum = 0.0;
    for i in 0..m_all {
        if histograms.saturated.get(i).copied().unwrap_or(false) {
            continue;
        }
        let s: u64 = histograms.row(i)[first..end]
            .iter()
            .map(|&c| u64::from(c))
            .sum();
        raw_sum += s as f64;
        used.push(i);
        bucket.push(s as f64 - floor);
    }
    if used.len() < n {
        return Err(CalibrationError::invalid(
            "patterns",
            format!(
                "{} usable patterns for {n} cells: a panel solve needs at least one per cell (raise the sampling ratio)",
                used.len()
            ),
        ));
    }
    let apply = |y: &[f64], out: &mut Vec<f64>| {
        out.clear();
        for &i in &used {
            let mut s = 0.0;
            for_each_lit(patterns.pattern(i), n, |c| s += y[c]);
            out.push(s);
        }
    };
    let apply_t = |r: &[f64], out: &mut [f64]| {
        out.iter_mut().for_each(|v| *v = 0.0);
        for (k, &i) in used.iter().enumerate() {
            let rk = r[k];
            for_each_lit(patterns.pattern(i), n, |c| out[c] += rk);
        }
    };
    let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
    let mut y = vec![0.0; n];
    let mut r = bucket.clone();
    let mut s = vec![0.0; n];
    apply_t(&r, &mut s);
    let mut p = s.clone();
    let mut gamma = dot(&s, &s);
    let gamma0 = gamma;
    let mut q = Vec::with_capacity(used.len());
    let mut iterations = 0;
    // A well-conditioned design converges in a few iterations; the bound is for a poor one.
    let max_iterations = (4 * n).clamp(50, 2000);
    while iterations < max_iterations && gamma > 1e-26 * gamma0 && gamma > 0.0 {
        apply(&p, &mut q);
        let qq = dot(&q, &q);
        if qq <= 0.0 {
            break;
        }
        let alpha = gamma / qq;
        for (yc, pc) in y.iter_mut().zip(&p) {
            *yc += alpha * pc;
        }
        for (rk, qk) in r.iter_mut().zip(&q) {
            *rk -= alpha * qk;
        }
        apply_t(&r, &mut s);
        let next = dot(&s, &s);
        let beta = next / gamma;
        gamma = next;
        for (pc, sc) in p.iter_mut().zip(&s) {
            *pc = sc + beta * *pc;
        }
        iterations += 1;
    }
    let mu = used.len() as f64;
    let residual_rms_counts = (dot(&r, &r) / mu).sqrt();
    let expected_rms_counts = (raw_sum / mu).max(0.0).sqrt();
    if y.iter().any(|v| !v.is_finite()) {
        return Err(CalibrationError::Estimate {
            message: "the panel solve did not converge to finite responses".into(),
        });
    }
    Ok(PanelSolve {
        flat: y.into_iter().map(|v| v / scale).collect(),
        patterns_used: used.len(),
        iterations,
        residual_rms_counts,
        expected_rms_counts,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::patterns::PatternFamily;

    #[test]
    fn the_panel_solve_inverts_noise_free_buckets_exactly() {
        let n = 50;
        let truth: Vec<f64> = (0..n).map(|c| 1.0 + (c % 7) as f64 * 0.3).collect();
        for family in [PatternFamily::Hadamard, PatternFamily::Bernoulli] {
            let m = if family == PatternFamily::Hadamard {
                128
            } else {
                150
            };
            let p = PatternSet::generate(family, 3, m, n);
            let nb = 10;
            let mut counts = vec![0u32; m * nb];
            for i in 0..m {
                let mut s = 0.0;
                for_each_lit(p.pattern(i), n, |c| s += truth[c]);
                // Floor of 2 counts in every bin; the signal (x 1000) in bins 4 and 5.
                for b in 0..nb {
                    counts[i * nb + b] = 2;
                }
                counts[i * nb + 4] += (s * 500.0).round() as u32;
                counts[i * nb + 5] += (s * 500.0).round() as u32;
            }
            let h = HistogramSet {
                bins: nb,
                counts,
                saturated: Vec::new(),
            };
            let solve = panel_flat_field(&p, &h, (3, 7), &[2.0; 10], 1000.0).expect("solve");
            for (got, want) in solve.flat.iter().zip(&truth) {
                assert!(
                    (got - want).abs() < 2e-3 * want,
                    "{family:?}: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn too_few_patterns_and_no_return_are_refused() {
        let p = PatternSet::bernoulli(1, 10, 20);
        let h = HistogramSet {
            bins: 8,
            counts: vec![3; 80],
            saturated: Vec::new(),
        };
        let e = panel_flat_field(&p, &h, (2, 4), &[], 1.0).expect_err("underdetermined");
        assert!(e.to_string().contains("sampling ratio"), "{e}");
        let bins = BinSettings {
            bin_width_s: 1e-10,
            bins: 8,
            offset_s: 0.0,
        };
        let e = return_shape(&h, bins, &[3.0; 8]).expect_err("flat");
        assert!(e.to_string().contains("no return"), "{e}");
        let floor = dark_floor_per_pulse(&h, 100).expect("floor");
        assert_eq!(floor, vec![0.03; 8]);
    }

    #[test]
    fn the_return_shape_finds_centroid_and_width() {
        let bins = BinSettings {
            bin_width_s: 1e-10,
            bins: 200,
            offset_s: 0.0,
        };
        let (t0, sigma) = (10.03e-9, 0.8e-9);
        let row: Vec<u32> = (0..200)
            .map(|b| {
                let a = b as f64 * 1e-10;
                let f = r3dcgi_instrument::gaussian_fraction(t0, sigma, a, a + 1e-10);
                (1e7 * f).round() as u32 + 5
            })
            .collect();
        let h = HistogramSet {
            bins: 200,
            counts: row,
            saturated: Vec::new(),
        };
        let s = return_shape(&h, bins, &[5.0; 200]).expect("shape");
        assert!((s.centroid_s - t0).abs() < 1e-12, "{}", s.centroid_s);
        assert!((s.sigma_s - sigma).abs() < 0.01 * sigma, "{}", s.sigma_s);
        assert!((s.shape.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    }
}
