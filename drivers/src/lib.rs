//! The device layer of the r3dcgi rig: the traits every backend implements (real hardware, the
//! physics simulator, the byte-level emulators) and the rig that bundles one of each.
//!
//! The traits are small on purpose: the acquisition engine is their only consumer, and every
//! method it needs is here. Each method is fallible and each error carries an [`ErrorKind`] so the
//! engine can react to the class of failure (retry a timeout, give up on a disconnect) while the
//! message keeps the device's own detail.

pub mod conformance;
pub mod d4100;
pub mod describe;
pub mod detector;
pub mod discovery;
pub mod dmd;
pub mod error;
pub mod histogram_frame;
pub mod pulser;
pub mod pulser_serial;
pub mod rig;
pub mod serial;
pub mod tttr;
pub mod usb;

pub use describe::{DeviceInfo, DeviceRole, Setting};
pub use detector::{BinSettings, BucketDetector, DetectorError, Histogram};
pub use dmd::{Dmd, DmdError, PatternSequenceCapability, Projection, SequenceKey};
pub use error::ErrorKind;
pub use pulser::{EmissionStatus, Pulser, PulserError, PulserSettings, TriggerSource};
pub use r3dcgi_firmware_protocols::{DmdFrame, MirrorRun, MirrorSet, DMD_COLS, DMD_ROWS};
pub use rig::{Rig, SafetyReport};
