//! Opening a rig for a run, for every backend: the one place the command line (`simulate`,
//! `acquire`) and the daemon get their devices from.
//!
//! * `sim`: the simulated world of the prepared run, measured by simulated devices that call
//!   the physics directly.
//! * `emulated`: the same world behind byte-level emulators, driven by the real drivers.
//! * `hardware`: proxies over the supervised real devices ([`HardwareDevices`]), which open
//!   each device from its selector with [`crate::rig_open`].

use super::request::{Backend, PreparedRun};
use crate::daemon::hardware::HardwareDevices;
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
        Backend::Hardware => Err(Error::invalid(
            "backend",
            "a hardware run has no simulated world: open it with open_rig",
        )),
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

/// A run's rig, and what must live as long as it does (the emulators of the `emulated`
/// backend run until this is dropped).
pub struct OpenedRig {
    /// The devices.
    pub rig: Rig,
    /// The emulators behind the rig, on the emulated backend.
    emulators: Option<EmulatedRig>,
}

impl OpenedRig {
    /// Splits the rig from what keeps it alive (the daemon keeps the rig in a shared slot and
    /// the emulators beside it).
    pub fn into_parts(self) -> (Rig, Option<EmulatedRig>) {
        (self.rig, self.emulators)
    }
}

/// Opens the rig of `prepared` for its backend: a simulated world built for the run on `sim`
/// and `emulated`, proxies over `hardware`'s supervised devices on `hardware` (refused, naming
/// every missing device, unless all are connected).
pub async fn open_rig(
    prepared: &PreparedRun,
    hardware: Option<&HardwareDevices>,
) -> Result<OpenedRig> {
    match prepared.backend {
        Backend::Sim | Backend::Emulated => {
            let (rig, emulators) =
                open_sim_rig(prepared, prepared.backend, &prepared.faults).await?;
            Ok(OpenedRig { rig, emulators })
        }
        Backend::Hardware => {
            let devices = hardware.ok_or_else(|| Error::Rig {
                message: "the hardware backend has no configured devices".into(),
            })?;
            let rig = devices.rig().map_err(|message| Error::Rig { message })?;
            Ok(OpenedRig {
                rig,
                emulators: None,
            })
        }
    }
}
