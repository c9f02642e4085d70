//! The emulated rig: the real drivers, talking byte for byte to the device emulators.
//!
//! Placeholder until the drivers and emulators land.

use crate::faults::FaultPlan;
use crate::SimWorld;
use r3dcgi_drivers::Rig;

/// A rig of real drivers on emulated devices, and the emulators behind it.
pub struct EmulatedRig {
    rig: Option<Rig>,
}

impl EmulatedRig {
    /// Starts the emulators on `world` with `faults`, and connects the real drivers to them.
    pub async fn start(world: &SimWorld, faults: FaultPlan) -> Result<Self, String> {
        let _ = (world, faults);
        Err("the emulated backend is not available in this build".into())
    }

    /// The rig of drivers (once; the emulators stay with `self`).
    pub fn take_rig(&mut self) -> Rig {
        match self.rig.take() {
            Some(r) => r,
            None => unreachable_rig(),
        }
    }
}

fn unreachable_rig() -> Rig {
    unimplemented!()
}
