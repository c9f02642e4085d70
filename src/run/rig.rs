//! Opening a rig for a run: the simulated world of a prepared run, measured through the
//! simulated devices or through the real drivers on the emulators.

use super::request::{Backend, PreparedRun};
use crate::error::{Error, Result};
use r3dcgi_drivers::{MirrorSet, Rig};
use r3dcgi_sim::emulated::EmulatedRig;
use r3dcgi_sim::faults::{FaultPlan, Injection};
use r3dcgi_sim::{ForwardModel, SimTiming, SimWorld};
use std::sync::Arc;

/// The simulated world's physics for a prepared run: the scene seen through the true instrument
/// and the layout's cells (their mirror sets tell the model which mirrors ever switch
/// together).
pub fn forward_model(prepared: &PreparedRun) -> Result<ForwardModel> {
    let hints: Vec<MirrorSet> = prepared
        .layout
        .cells()
        .iter()
        .map(|c| c.mirrors.clone())
        .collect();
    let true_instrument = prepared
        .true_instrument
        .unwrap_or(prepared.nominal.instrument);
    Ok(ForwardModel::new(
        &prepared.scene,
        &true_instrument,
        prepared.layout.projection(),
        &hints,
        prepared.plan.bins,
    )?)
}

/// A rig on the simulated world of `prepared`: the simulated devices, or the real drivers on the
/// emulators (returned too: they run as long as that value lives).
pub async fn open_sim_rig(
    prepared: &PreparedRun,
    backend: Backend,
    faults: &[Injection],
) -> Result<(Rig, Option<EmulatedRig>)> {
    let model = forward_model(prepared)?;
    let world = SimWorld::new(model, prepared.spec.noise_seed, prepared.spec.timing)
        .with_faults(FaultPlan::new(faults));
    match backend {
        Backend::Sim if prepared.spec.timing == SimTiming::Fast => {
            // The simulated DMD holds the run's patterns, so the engine draws no frames for it
            // (the emulated D4100 gets real frames over its real protocol, as hardware would).
            // Realistic timing keeps the uploads: their duration is part of what it imitates.
            let (family, seed, cells) = (
                prepared.plan.family,
                prepared.plan.seed,
                prepared.layout.len(),
            );
            let sequence = r3dcgi_sim::devices::PatternSequence::new(
                crate::acquire::pattern_sequence_key(&prepared.plan, cells),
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
        Backend::Sim => Ok((world.rig(), None)),
        Backend::Emulated => {
            let mut e = EmulatedRig::start(&world, FaultPlan::new(faults))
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
