//! The r3dcgi simulator: scene physics and simulated devices behind the driver traits.
//!
//! [`scene`] describes what is in front of the rig, [`physics`] turns a scene, a layout and a DMD
//! state into expected and sampled histograms, and [`devices`] wraps that in a DMD, a pulser and a
//! detector that implement the same traits as the real drivers. [`truth`] samples a scene's
//! ground truth the way a reconstruction samples the target plane, for evaluations.
//!
//! The instrument (laser, receiver, detector) is [`Instrument`], from the `r3dcgi-instrument`
//! crate; a [`ForwardModel`] is built from a scene's targets and the *true* instrument.

pub mod devices;
pub mod emulated;
pub mod emulators;
pub mod faults;
pub mod physics;
pub mod scene;
pub mod truth;

#[cfg(test)]
mod test_support;

pub use devices::{SimTiming, SimWorld};
pub use physics::ForwardModel;
pub use r3dcgi_instrument::Instrument;
pub use scene::Scene;
