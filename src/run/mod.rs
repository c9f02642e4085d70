//! A whole run: acquisition on a rig, reconstruction, and the run folder that holds both.
//!
//! Folder contents: `spec.json` (everything needed to repeat or re-reconstruct the run),
//! `patterns.npy` (M x cells, u8 0/1), `histograms.npy` (M x bins, u32), per slice `k`
//! `slice_<k>.npy`, `slice_<k>_logpolar.npy` (retina layouts), `slice_<k>.png`, `cells_<k>.npy`,
//! `truth_cells_<k>.npy` (the truth on the cells, what the metrics compare with), `flat_<k>.npy`
//! (the flat field the slice's estimate was divided by), `truth_<k>.npy`, then `depth.npy`,
//! `depth.png` and `summary.json`.
//!
//! One concern per file: [`request`] (what a run is asked to do, and its validation),
//! [`spec`] (what `spec.json` and `summary.json` hold), [`rig`] (opening a rig for a backend),
//! [`simulate`](mod@simulate) (a whole run on a simulated rig), [`size`] (a run folder's
//! estimated bytes), [`results`] (reconstruction and the results written into a folder) and
//! [`folder`] (reading and writing a run folder's files). Everything
//! is re-exported here, so `crate::run::X` names every item.

pub mod folder;
pub mod request;
pub mod results;
pub mod rig;
pub mod schema;
pub mod simulate;
pub mod size;
pub mod spec;

pub use folder::*;
pub use request::*;
pub use results::*;
pub use rig::*;
pub use simulate::*;
pub use size::*;
pub use spec::*;

/// Default histogram bin width: 100 ps (15 mm of depth).
pub const DEFAULT_BIN_WIDTH_S: f64 = 100e-12;
/// Default number of bins: 1024 x 100 ps covers returns out to 15.3 m.
pub const DEFAULT_BINS: u32 = 1024;
/// Default laser repetition period inside a burst (10 kHz).
pub const DEFAULT_PERIOD_S: f64 = 1e-4;
/// Default side of the Cartesian slice images.
pub const DEFAULT_IMAGE_SIZE: usize = 64;
/// Default pulse repetition rate inside a burst (10 kHz).
pub const DEFAULT_REPETITION_RATE_HZ: f64 = 1.0 / DEFAULT_PERIOD_S;
/// Fastest repetition rate any pulser here can be asked for (the BNC 575's 10 ns period is far
/// beyond any laser it fires in this rig; 10 MHz keeps bursts longer than a histogram window).
pub const MAX_REPETITION_RATE_HZ: f64 = 1e7;
/// Most slices a run reports.
pub const MAX_SLICES: usize = 16;
/// Most patterns a run may ask for: the histograms alone would fill memory beyond this.
pub const MAX_PATTERNS: usize = 2_000_000;
