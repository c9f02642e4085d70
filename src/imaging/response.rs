//! What a reconstruction knows about the instrument: the flat field it divides by, the floor it
//! subtracts, the time zero depths are measured from, and the shape of a return in time.
//!
//! The reconstruction never asks the simulator: it takes an [`InstrumentResponse`], either the
//! nominal model computed from an [`Instrument`] ([`NominalResponse`]) or a measured
//! calibration (which implements the same trait elsewhere). On the simulator the nominal
//! instrument may differ from the one that made the data, and that mismatch then shows in the
//! reconstruction, as it does on every real rig.

use super::layout::Layout;
use r3dcgi_drivers::{DMD_COLS, DMD_ROWS};
use r3dcgi_instrument::{gaussian_fraction, Instrument};
use serde::{Deserialize, Serialize};

/// Where a flat field came from (summary.json `flat_field`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FlatFieldKind {
    /// Computed from a nominal instrument.
    Nominal,
    /// Measured on the rig (a calibration).
    Measured,
}

impl FlatFieldKind {
    /// Name as written in JSON.
    pub fn as_str(self) -> &'static str {
        match self {
            FlatFieldKind::Nominal => "nominal",
            FlatFieldKind::Measured => "measured",
        }
    }
}

/// What a reconstruction knows about the instrument: everything it divides by or subtracts.
pub trait InstrumentResponse: std::fmt::Debug + Send + Sync {
    /// Whether this response is modelled or measured.
    fn kind(&self) -> FlatFieldKind;
    /// Detected photons per pulse per unit reflectivity of each cell of `layout` when fully
    /// lit, for a flat target at `depth_m`.
    fn flat_field(&self, layout: &Layout, depth_m: f64) -> Vec<f64>;
    /// Standard deviation of a return in time (slice detection's smoothing and reach), s.
    fn return_sigma_s(&self) -> f64;
    /// Fraction of a return whose centroid is at detector time `centroid_s` that falls in
    /// [a_s, b_s) (detector time axis).
    fn window_fraction(&self, centroid_s: f64, a_s: f64, b_s: f64) -> f64;
    /// Detector time of a return from distance zero: depth = c (t - time_zero_s) / 2.
    fn time_zero_s(&self) -> f64;
    /// Measured floor (dark + ambient) per bin, counts per pattern, if measured.
    fn floor_per_bin(&self) -> Option<&[f64]>;
    /// Count at or above which a bin is saturated, if known.
    fn saturation_counts(&self) -> Option<u32>;
}

/// The nominal model: the response computed from an `Instrument` (the beam, the Lambertian
/// return, the efficiency), not measured.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct NominalResponse {
    /// The instrument the reconstruction assumes.
    pub instrument: Instrument,
}

impl NominalResponse {
    /// The nominal response of `instrument`.
    pub fn new(instrument: Instrument) -> Self {
        Self { instrument }
    }
}

impl InstrumentResponse for NominalResponse {
    fn kind(&self) -> FlatFieldKind {
        FlatFieldKind::Nominal
    }

    fn flat_field(&self, layout: &Layout, depth_m: f64) -> Vec<f64> {
        flat_field(layout, &self.instrument, depth_m)
    }

    fn return_sigma_s(&self) -> f64 {
        self.instrument.return_sigma_s()
    }

    fn window_fraction(&self, centroid_s: f64, a_s: f64, b_s: f64) -> f64 {
        // The nominal return is the Gaussian pulse widened by the jitter.
        gaussian_fraction(centroid_s, self.instrument.return_sigma_s(), a_s, b_s)
    }

    fn time_zero_s(&self) -> f64 {
        self.instrument.time_offset_s
    }

    fn floor_per_bin(&self) -> Option<&[f64]> {
        // Nothing was measured: slice detection estimates the floor from the data.
        None
    }

    fn saturation_counts(&self) -> Option<u32> {
        Some(self.instrument.detector.saturation_counts_per_bin)
    }
}

/// Detected photons per pulse per unit reflectivity of each cell when fully lit, at `depth_m`:
/// the nominal flat field (beam profile, cell area, return and efficiency) of `instrument`.
///
/// The beam is a Gaussian centred at `laser.center_mm`, so a mirror's weight
/// `exp(k ((x - cx)^2 + (y - cy)^2))` is the product of a column factor and a row factor: 1024 +
/// 768 exponentials per depth instead of one per mirror. A cell is stored as row runs, and the
/// rows of most cells repeat the same column span, so the span's sum is reused while it
/// repeats: the cost is about one multiply-add per run.
pub fn flat_field(layout: &Layout, instrument: &Instrument, depth_m: f64) -> Vec<f64> {
    let proj = layout.projection();
    let area = proj.mirror_area_mm2();
    let w = instrument.beam_radius_mm(depth_m);
    let peak = instrument.peak_detected_per_mm2(depth_m) * area;
    let [cx, cy] = instrument.laser.center_mm;
    let k = -2.0 / (w * w);
    let col_factor: Vec<f64> = (0..DMD_COLS)
        .map(|c| {
            let (x, _) = proj.mirror_center_mm(0, c);
            (k * (x - cx) * (x - cx)).exp()
        })
        .collect();
    let row_factor: Vec<f64> = (0..DMD_ROWS)
        .map(|r| {
            let (_, y) = proj.mirror_center_mm(r, 0);
            (k * (y - cy) * (y - cy)).exp()
        })
        .collect();
    layout
        .cells()
        .iter()
        .map(|cell| {
            let mut sum = 0.0;
            let mut span = None;
            let mut span_sum = 0.0;
            for run in cell.mirrors.runs() {
                let here = (run.col_start as usize, run.len as usize);
                if span != Some(here) {
                    span = Some(here);
                    span_sum = col_factor
                        .get(here.0..here.0 + here.1)
                        .map_or(0.0, |f| f.iter().sum());
                }
                sum += row_factor.get(run.row as usize).copied().unwrap_or(0.0) * span_sum;
            }
            sum * peak
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::layout::LayoutSpec;

    #[test]
    fn the_separable_flat_field_is_the_per_mirror_sum() {
        let centred = Instrument::default();
        let mut off = centred;
        off.laser.center_mm = [3.0, -1.5];
        off.laser.waist_mm = 18.75;
        for instrument in [centred, off] {
            for spec in [
                LayoutSpec::retina(8, 40, 25.0),
                LayoutSpec::cartesian(24, 24, 40.0),
            ] {
                let layout = spec.build().expect("layout");
                let proj = layout.projection();
                for depth in [6.0, 9.0, 2500.0] {
                    let fast = flat_field(&layout, &instrument, depth);
                    for (cell, got) in layout.cells().iter().zip(&fast) {
                        // One mirror at a time, through the instrument's own point function.
                        let want: f64 = cell
                            .mirrors
                            .mirrors()
                            .map(|(r, c)| {
                                let (x, y) = proj.mirror_center_mm(r, c);
                                instrument.detected_per_mm2(x, y, depth)
                            })
                            .sum::<f64>()
                            * proj.mirror_area_mm2();
                        assert!((got - want).abs() <= 1e-12 * want, "{got} vs {want}");
                    }
                }
            }
        }
    }

    #[test]
    fn the_nominal_response_reports_the_instrument() {
        let mut i = Instrument {
            time_offset_s: 0.4e-9,
            ..Default::default()
        };
        i.detector.saturation_counts_per_bin = 77;
        let r = NominalResponse::new(i);
        assert_eq!(r.kind(), FlatFieldKind::Nominal);
        assert_eq!(r.kind().as_str(), "nominal");
        assert_eq!(r.time_zero_s(), 0.4e-9);
        assert_eq!(r.saturation_counts(), Some(77));
        assert!(r.floor_per_bin().is_none());
        assert_eq!(r.return_sigma_s(), i.return_sigma_s());
        // The whole return, and half of it either side of its centre.
        let s = r.return_sigma_s();
        assert!((r.window_fraction(1e-8, 0.0, 1.0) - 1.0).abs() < 1e-12);
        assert!((r.window_fraction(1e-8, 1e-8 - 10.0 * s, 1e-8) - 0.5).abs() < 1e-12);
        let layout = LayoutSpec::cartesian(8, 8, 25.0).build().expect("layout");
        assert_eq!(r.flat_field(&layout, 6.0), flat_field(&layout, &i, 6.0));
        // A weaker detector: a proportionally smaller flat field.
        let mut weak = i;
        weak.detector.efficiency *= 0.7;
        let (a, b) = (
            flat_field(&layout, &i, 6.0),
            flat_field(&layout, &weak, 6.0),
        );
        for (a, b) in a.iter().zip(&b) {
            assert!((b / a - 0.7).abs() < 1e-12);
        }
        assert_eq!(
            serde_json::to_string(&FlatFieldKind::Measured).expect("json"),
            "\"measured\""
        );
    }
}
