//! r3dcgi: retina-like 3-D computational ghost imaging.
//!
//! The library holds the imaging core ([`imaging`]: layouts, patterns, reconstruction, truth,
//! metrics), the acquisition engine ([`acquire`]) that drives a [`r3dcgi_drivers::Rig`], the
//! run folder ([`run`]) and the acquisition daemon ([`daemon`]); the binary `r3dcgi` is a thin
//! CLI over it.
pub mod acquire;
pub mod bench;
pub mod calibration;
pub mod daemon;
pub mod error;
pub mod imaging;
pub mod ptu;
pub mod render;
pub mod rig_open;
pub mod run;
pub mod storage;

pub use error::{Error, Result};
