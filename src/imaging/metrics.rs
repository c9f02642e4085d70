//! Image-quality metrics against ground truth.
//!
//! The paper's `SNR = 10 lg(G_n / (G_n - G_t))` is ill-posed per pixel (its denominator can be
//! zero or negative and it depends on the arbitrary scale of a correlation image). r3dcgi reports
//! instead the *affine-fitted energy SNR*: `10 log10(sum G_t^2 / sum (a G_n + b - G_t)^2)`, with
//! `a, b` the least-squares gain and offset.

use serde::Serialize;

/// Highest value a dB metric reports; a perfect match would otherwise be infinite, which JSON
/// cannot carry.
pub const DB_CAP: f64 = 300.0;

/// The metrics of one image against its truth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ImageMetrics {
    /// Affine-fitted energy SNR, dB (see module docs); `None` when the truth is all zero.
    pub snr_db: Option<f64>,
    /// PSNR of the estimate as it is (reflectivity units), peak = largest truth value, dB.
    pub psnr_db: Option<f64>,
    /// Root-mean-square error of the estimate as it is, reflectivity units.
    pub rmse: f64,
}

/// Computes [`ImageMetrics`] of `estimate` against `truth` (same length, per cell), every cell
/// counting once.
pub fn image_metrics(estimate: &[f64], truth: &[f64]) -> ImageMetrics {
    image_metrics_weighted(estimate, truth, &vec![1.0; estimate.len().min(truth.len())])
}

/// Computes [`ImageMetrics`] with per-cell weights (r3dcgi passes cell areas, so that a metric
/// measures the error over the target plane rather than letting many tiny cells outvote a few
/// large ones). Non-positive or non-finite weights count as zero.
pub fn image_metrics_weighted(estimate: &[f64], truth: &[f64], weights: &[f64]) -> ImageMetrics {
    let n = estimate.len().min(truth.len()).min(weights.len());
    let w: Vec<f64> = weights[..n]
        .iter()
        .map(|&w| if w.is_finite() && w > 0.0 { w } else { 0.0 })
        .collect();
    let wsum: f64 = w.iter().sum();
    if n == 0 || wsum <= 0.0 {
        return ImageMetrics {
            snr_db: None,
            psnr_db: None,
            rmse: 0.0,
        };
    }
    let mean_e = (0..n).map(|i| w[i] * estimate[i]).sum::<f64>() / wsum;
    let mean_t = (0..n).map(|i| w[i] * truth[i]).sum::<f64>() / wsum;
    let (mut see, mut set) = (0.0, 0.0);
    for i in 0..n {
        let (e, t) = (estimate[i], truth[i]);
        see += w[i] * (e - mean_e) * (e - mean_e);
        set += w[i] * (e - mean_e) * (t - mean_t);
    }
    // A constant estimate explains nothing: the best affine fit is the truth's mean.
    let a = if see > 0.0 { set / see } else { 0.0 };
    let b = mean_t - a * mean_e;
    let mut fit_err = 0.0;
    let mut energy = 0.0;
    let mut sq = 0.0;
    for i in 0..n {
        let (e, t) = (estimate[i], truth[i]);
        fit_err += w[i] * (a * e + b - t).powi(2);
        energy += w[i] * t * t;
        sq += w[i] * (e - t).powi(2);
    }
    let mse = sq / wsum;
    let peak = truth[..n].iter().cloned().fold(0.0f64, f64::max);
    ImageMetrics {
        snr_db: (energy > 0.0).then(|| to_db(energy, fit_err)),
        psnr_db: (peak > 0.0).then(|| to_db(peak * peak, mse)),
        rmse: mse.sqrt(),
    }
}

fn to_db(signal: f64, noise: f64) -> f64 {
    if noise <= 0.0 {
        return DB_CAP;
    }
    (10.0 * (signal / noise).log10()).min(DB_CAP)
}

/// Redundant and effective cell ratios (paper §3.3): effective cells see the target (truth > 0),
/// redundant cells see only background. Returns `(rrr, rer)`.
pub fn redundancy(truth: &[f64]) -> (f64, f64) {
    if truth.is_empty() {
        return (0.0, 0.0);
    }
    let effective = truth.iter().filter(|&&t| t > 0.0).count() as f64;
    let total = truth.len() as f64;
    ((total - effective) / total, effective / total)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn snr_ignores_gain_and_offset() {
        let t = [0.0, 1.0, 0.5, 0.0, 0.7];
        let e: Vec<f64> = t.iter().map(|v| 3.0 * v - 2.0).collect();
        let m = image_metrics(&e, &t);
        assert_eq!(m.snr_db, Some(DB_CAP));
        let noisy: Vec<f64> = t
            .iter()
            .enumerate()
            .map(|(i, v)| v + if i % 2 == 0 { 0.1 } else { -0.1 })
            .collect();
        let m = image_metrics(&noisy, &t);
        assert!(m.snr_db.expect("truth") > 10.0 && m.snr_db.expect("truth") < 30.0);
        assert!((m.rmse - 0.1).abs() < 1e-12);
    }

    #[test]
    fn degenerate_inputs_give_defined_values() {
        let m = image_metrics(&[0.0; 4], &[0.0; 4]);
        assert_eq!(m.snr_db, None);
        assert_eq!(m.psnr_db, None);
        let m = image_metrics(&[1.0; 4], &[0.0, 1.0, 0.0, 1.0]);
        assert!(m.snr_db.expect("defined").is_finite());
        assert_eq!(image_metrics(&[], &[]).rmse, 0.0);
    }

    #[test]
    fn redundancy_counts_background_cells() {
        let (rrr, rer) = redundancy(&[0.0, 0.0, 0.5, 1.0]);
        assert_eq!((rrr, rer), (0.5, 0.5));
    }
}
