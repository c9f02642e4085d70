//! The r3dcgi simulator: scene physics and simulated devices behind the driver traits.
//!
//! [`scene`] describes what is in front of the rig, [`physics`] turns a scene, a layout and a DMD
//! state into expected and sampled histograms, and [`devices`] wraps that in a DMD, a pulser and a
//! detector that implement the same traits as the real drivers.

pub mod devices;
pub mod emulated;
pub mod emulators;
pub mod faults;
pub mod physics;
pub mod scene;

pub use devices::{SimTiming, SimWorld};
pub use physics::ForwardModel;
pub use scene::Scene;
