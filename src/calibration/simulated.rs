//! A calibration on the simulator: the `white-panel` scene seen through the *true* instrument,
//! measured by the same engine and estimated by the same code as on a real rig. Only the world
//! is simulated; what the calibration learns about the instrument it learns from the counts.

use super::procedure::{dark_plan, measure, panel_plan, CalibrationPlan, MeasuredPanel};
use super::{Calibration, CalibrationInputs, RigRecord};
use crate::acquire::RunControl;
use crate::error::{Error, Result};
use crate::imaging::layout::Layout;
use r3dcgi_drivers::{MirrorSet, Rig};
use r3dcgi_instrument::Instrument;
use r3dcgi_sim::emulated::EmulatedRig;
use r3dcgi_sim::faults::FaultPlan;
use r3dcgi_sim::{ForwardModel, Scene, SimTiming, SimWorld};
use std::sync::Arc;

/// Half side of the simulated panel, mm: far beyond any field.
pub const PANEL_HALF_SIZE_MM: f64 = r3dcgi_sim::scene::WHITE_PANEL_HALF_SIZE_MM;

/// How a simulated rig is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SimulatedBackend {
    /// The simulated devices.
    Sim,
    /// The real drivers on the byte-level emulators.
    Emulated,
}

/// What a simulated calibration needs.
#[derive(Debug, Clone)]
pub struct SimulatedCalibration {
    /// The layout to calibrate.
    pub layout: Layout,
    /// Panel distances, m (one panel run each).
    pub distances_m: Vec<f64>,
    /// Panel reflectivity.
    pub reflectivity: f64,
    /// The instrument that makes the data.
    pub true_instrument: Instrument,
    /// The rig's nominal instrument (wavelength and the waist the fit starts from).
    pub nominal: Instrument,
    /// The runs' plan.
    pub plan: CalibrationPlan,
    /// Seed of the simulated noise (each run gets its own stream from it).
    pub noise_seed: u64,
    /// Devices.
    pub backend: SimulatedBackend,
    /// Device timing.
    pub timing: SimTiming,
    /// Creation time, Unix seconds.
    pub created_unix_s: f64,
}

/// A rig on a simulated world showing `scene` through `instrument`, and the emulators behind it
/// (they run as long as that value lives).
async fn open_world(
    opts: &SimulatedCalibration,
    scene: &Scene,
    noise_seed: u64,
) -> Result<(Rig, Option<EmulatedRig>)> {
    let hints: Vec<MirrorSet> = opts.layout.mirror_sets().cloned().collect();
    let model = ForwardModel::new(
        scene,
        &opts.true_instrument,
        opts.layout.projection(),
        &hints,
        opts.plan.bins,
    )?;
    let world = SimWorld::new(model, noise_seed, opts.timing);
    match opts.backend {
        SimulatedBackend::Sim => {
            // The simulated DMD holds the panel's Hadamard sequence, so no frame is drawn.
            let plan = panel_plan(&opts.plan);
            let cells = opts.layout.len();
            let (family, seed) = (plan.family, plan.seed);
            let sequence = r3dcgi_sim::devices::PatternSequence::new(
                crate::acquire::pattern_sequence_key(&plan, cells),
                cells,
                Arc::new(move |m, out: &mut [u64]| {
                    crate::imaging::patterns::pattern_bits(family, seed, m, cells, out)
                }),
            );
            let world = world
                .with_pattern_sequence(sequence)
                .map_err(|e| Error::invalid("backend", e.to_string()))?;
            Ok((world.rig(), None))
        }
        SimulatedBackend::Emulated => {
            let mut e = EmulatedRig::start(&world, FaultPlan::new(&[]))
                .await
                .map_err(|e| {
                    Error::invalid("backend", format!("cannot start the emulated rig: {e}"))
                })?;
            let rig = e
                .take_rig()
                .ok_or_else(|| Error::invalid("backend", "the emulated rig was already taken"))?;
            Ok((rig, Some(e)))
        }
    }
}

/// Runs the dark run and one panel run per distance on simulated rigs and estimates the
/// calibration. `progress(stage, done, total)` follows the runs (`stage` names them).
pub async fn calibrate_simulated(
    opts: &SimulatedCalibration,
    control: &Arc<RunControl>,
    progress: &mut (dyn FnMut(&str, usize, usize) + Send),
) -> Result<Calibration> {
    calibrate_simulated_with(opts, control, &|| Ok(()), progress).await
}

/// [`calibrate_simulated`] asking `permit` (an interlock) before arming and between patterns,
/// as the daemon does for every run on every backend.
pub async fn calibrate_simulated_with(
    opts: &SimulatedCalibration,
    control: &Arc<RunControl>,
    permit: &(dyn Fn() -> std::result::Result<(), String> + Sync),
    progress: &mut (dyn FnMut(&str, usize, usize) + Send),
) -> Result<Calibration> {
    if opts.distances_m.is_empty() {
        return Err(Error::invalid(
            "distance-m",
            "give at least one panel distance",
        ));
    }
    let mut panels = Vec::with_capacity(opts.distances_m.len());
    let mut dark = None;
    let mut devices = serde_json::Value::Null;
    for (i, &distance) in opts.distances_m.iter().enumerate() {
        let scene = Scene::white_panel(distance, opts.reflectivity, PANEL_HALF_SIZE_MM)?;
        let seed = opts.noise_seed.wrapping_add(i as u64 + 1);
        let (mut rig, emulators) = open_world(opts, &scene, seed).await?;
        if dark.is_none() {
            devices = serde_json::to_value(rig.describe()).unwrap_or_default();
            let plan = dark_plan(&opts.plan);
            let total = plan.patterns;
            let mut tick = |m: usize| progress("dark", m, total);
            let (_, histograms) =
                measure(&mut rig, &opts.layout, &plan, control, permit, &mut tick).await?;
            dark = Some(histograms);
        }
        let plan = panel_plan(&opts.plan);
        let total = plan.patterns;
        let stage = format!("panel {distance} m");
        let mut tick = |m: usize| progress(&stage, m, total);
        let (patterns, histograms) =
            measure(&mut rig, &opts.layout, &plan, control, permit, &mut tick).await?;
        drop(rig);
        drop(emulators);
        panels.push(MeasuredPanel {
            distance_m: distance,
            reflectivity: opts.reflectivity,
            patterns,
            histograms,
        });
    }
    let dark = dark.ok_or_else(|| Error::invalid("distance-m", "no panel was measured"))?;
    let inputs = CalibrationInputs {
        layout: &opts.layout,
        bins: opts.plan.bins,
        dark: &dark,
        dark_pulses_per_pattern: opts.plan.pulser.pulses_per_trigger,
        panels: panels.iter().map(|p| p.as_run(&opts.plan)).collect(),
        rig: RigRecord {
            backend: match opts.backend {
                SimulatedBackend::Sim => "sim".into(),
                SimulatedBackend::Emulated => "emulated".into(),
            },
            devices,
            true_instrument: opts.true_instrument.to_json(),
        },
        wavelength_m: opts.nominal.laser.wavelength_m,
        nominal_waist_mm: opts.nominal.laser.waist_mm,
        saturation_counts: Some(opts.true_instrument.detector.saturation_counts_per_bin),
        created_unix_s: opts.created_unix_s,
    };
    Ok(Calibration::estimate(&inputs)?)
}
