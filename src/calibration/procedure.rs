//! The calibration sequence on an open rig: the dark run, then a white-panel run, through the
//! same acquisition engine as every other run (so the same deadlines, make-safe and interlock).

use super::{CalibrationError, PanelRun};
use crate::acquire::{acquire_with, AcquisitionPlan, LaserUse, RunControl, RunStatus};
use crate::imaging::layout::Layout;
use crate::imaging::patterns::{hadamard_size, PatternFamily, PatternSet};
use crate::imaging::recon::HistogramSet;
use r3dcgi_drivers::{BinSettings, Histogram, PulserSettings, Rig};
use r3dcgi_instrument::Instrument;
use std::sync::Arc;

/// Default pulses per pattern of a calibration: a panel returns thousands of photons per pulse,
/// and each cell's response is a difference of patterns that light half the field, so the
/// shot noise per cell falls only as `1 / sqrt(pulses)`; 1000 brings it under 1 % on layouts of
/// a thousand cells.
pub const DEFAULT_PULSES_PER_PATTERN: u32 = 1000;
/// Default dark frames.
pub const DEFAULT_DARK_FRAMES: usize = 64;
/// Default panel reflectivity (a diffuse reflectance standard).
pub const DEFAULT_REFLECTIVITY: f64 = 0.99;
/// Default panel distance, m.
pub const DEFAULT_DISTANCE_M: f64 = 6.0;

/// What one calibration measures, apart from the panel's distance.
#[derive(Debug, Clone)]
pub struct CalibrationPlan {
    /// Time axis of both runs (use the one the runs to be calibrated use).
    pub bins: BinSettings,
    /// Pulser settings of a bright pattern (the dark frames last as long).
    pub pulser: PulserSettings,
    /// Dark frames.
    pub dark_frames: usize,
    /// Panel patterns: whole Hadamard passes, plain and complemented, so that every cell is
    /// modulated and the least-squares solve is well conditioned.
    pub panel_patterns: usize,
}

impl CalibrationPlan {
    /// The number of panel patterns for `cells` cells at sampling ratio `sampling_ratio`
    /// (patterns per cell): rounded up to whole pairs of Hadamard passes, at least one pair.
    pub fn panel_patterns_for(cells: usize, sampling_ratio: Option<f64>) -> usize {
        let pair = 2 * hadamard_size(cells) as usize;
        let wanted = sampling_ratio.map_or(pair as f64, |s| s * cells as f64);
        let pairs = (wanted / pair as f64).ceil().max(1.0) as usize;
        // Saturating: an absurd ratio (1e285) is then refused as too many patterns, not an
        // overflow.
        pairs.saturating_mul(pair)
    }
}

/// The engine's plan for the panel run.
pub fn panel_plan(plan: &CalibrationPlan) -> AcquisitionPlan {
    AcquisitionPlan {
        patterns: plan.panel_patterns,
        seed: 0,
        family: PatternFamily::Hadamard,
        pulser: plan.pulser,
        bins: plan.bins,
        laser: LaserUse::Emit,
    }
}

/// The engine's plan for the dark run.
pub fn dark_plan(plan: &CalibrationPlan) -> AcquisitionPlan {
    AcquisitionPlan {
        patterns: plan.dark_frames,
        laser: LaserUse::Dark,
        ..panel_plan(plan)
    }
}

/// Runs `plan` (dark or panel) on `rig` and returns its patterns and histograms; a run that did
/// not succeed is an error naming the device and operation that failed.
pub async fn measure(
    rig: &mut Rig,
    layout: &Layout,
    plan: &AcquisitionPlan,
    control: &Arc<RunControl>,
    permit: &(dyn Fn() -> Result<(), String> + Sync),
    progress: &mut (dyn FnMut(usize) + Send),
) -> Result<(PatternSet, HistogramSet), CalibrationError> {
    let mut sink = |m: usize, _h: &Histogram| progress(m + 1);
    let outcome = acquire_with(rig, layout, plan, control, &mut sink, permit).await;
    let what = if plan.laser == LaserUse::Dark {
        "dark run"
    } else {
        "white-panel run"
    };
    if outcome.status != RunStatus::Succeeded {
        let reason = outcome.error.map_or_else(
            || format!("{:?}", outcome.status).to_lowercase(),
            |e| {
                format!(
                    "{} {} failed ({}): {}",
                    e.device, e.operation, e.kind, e.message
                )
            },
        );
        return Err(CalibrationError::Estimate {
            message: format!("the {what} did not complete: {reason}"),
        });
    }
    let histograms = HistogramSet {
        bins: plan.bins.bins as usize,
        counts: outcome
            .histograms
            .iter()
            .flat_map(|h| h.counts.iter().copied())
            .collect(),
        saturated: outcome.histograms.iter().map(|h| h.saturated).collect(),
    };
    Ok((outcome.patterns, histograms))
}

/// A measured panel: its data for [`super::Calibration::estimate`].
#[derive(Debug, Clone)]
pub struct MeasuredPanel {
    /// Distance, m.
    pub distance_m: f64,
    /// Reflectivity.
    pub reflectivity: f64,
    /// The patterns.
    pub patterns: PatternSet,
    /// The histograms.
    pub histograms: HistogramSet,
}

impl MeasuredPanel {
    /// The view [`super::Calibration::estimate`] takes.
    pub fn as_run(&self, plan: &CalibrationPlan) -> PanelRun<'_> {
        PanelRun {
            distance_m: self.distance_m,
            reflectivity: self.reflectivity,
            patterns: &self.patterns,
            family: PatternFamily::Hadamard,
            seed: 0,
            histograms: &self.histograms,
            pulses_per_pattern: plan.pulser.pulses_per_trigger,
        }
    }
}

/// A calibration on an open rig whose panel the operator has put in place (the hardware
/// path; the simulated one builds its own world per panel, see [`super::simulated`]).
#[derive(Debug, Clone)]
pub struct RigCalibration {
    /// The layout to calibrate.
    pub layout: Layout,
    /// The panel's distance, m (one panel: moving it is the operator's job).
    pub distance_m: f64,
    /// The panel's reflectivity.
    pub reflectivity: f64,
    /// The rig's nominal instrument (wavelength and the waist the beam fit starts from; the
    /// detector's saturation count).
    pub nominal: Instrument,
    /// The runs' plan.
    pub plan: CalibrationPlan,
    /// `hardware` or `emulated`: recorded in `calibration.json`.
    pub backend: String,
    /// Creation time, Unix seconds.
    pub created_unix_s: f64,
}

/// Runs the dark run, then the panel run, on `rig` and estimates the calibration. `permit` is
/// the interlock, asked before arming and between patterns as in every run; `progress(stage,
/// done, total)` follows the two runs.
pub async fn calibrate_rig(
    rig: &mut Rig,
    opts: &RigCalibration,
    control: &Arc<RunControl>,
    permit: &(dyn Fn() -> Result<(), String> + Sync),
    progress: &mut (dyn FnMut(&str, usize, usize) + Send),
) -> crate::error::Result<super::Calibration> {
    let devices = serde_json::to_value(rig.describe()).unwrap_or_default();
    let dark = dark_plan(&opts.plan);
    let total = dark.patterns;
    let mut tick = |m: usize| progress("dark", m, total);
    let (_, dark_histograms) =
        measure(rig, &opts.layout, &dark, control, permit, &mut tick).await?;
    let panel = panel_plan(&opts.plan);
    let total = panel.patterns;
    let stage = format!("panel {} m", opts.distance_m);
    let mut tick = |m: usize| progress(&stage, m, total);
    let (patterns, histograms) =
        measure(rig, &opts.layout, &panel, control, permit, &mut tick).await?;
    let measured = MeasuredPanel {
        distance_m: opts.distance_m,
        reflectivity: opts.reflectivity,
        patterns,
        histograms,
    };
    let inputs = super::CalibrationInputs {
        layout: &opts.layout,
        bins: opts.plan.bins,
        dark: &dark_histograms,
        dark_pulses_per_pattern: opts.plan.pulser.pulses_per_trigger,
        panels: vec![measured.as_run(&opts.plan)],
        rig: super::RigRecord {
            backend: opts.backend.clone(),
            devices,
            // A real rig is its own truth: nothing is known of it but what was measured.
            true_instrument: serde_json::Value::Null,
        },
        wavelength_m: opts.nominal.laser.wavelength_m,
        nominal_waist_mm: opts.nominal.laser.waist_mm,
        saturation_counts: Some(opts.nominal.detector.saturation_counts_per_bin),
        created_unix_s: opts.created_unix_s,
    };
    Ok(super::Calibration::estimate(&inputs)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn panel_patterns_are_whole_hadamard_pass_pairs() {
        assert_eq!(CalibrationPlan::panel_patterns_for(256, None), 512);
        assert_eq!(CalibrationPlan::panel_patterns_for(257, None), 1024);
        assert_eq!(CalibrationPlan::panel_patterns_for(256, Some(0.1)), 512);
        assert_eq!(CalibrationPlan::panel_patterns_for(256, Some(2.5)), 1024);
    }
}
