//! The imaging core: layouts, patterns, the instrument response, reconstruction and metrics.
//!
//! Nothing here depends on the simulator: what the reconstruction knows about the instrument
//! comes in as an [`response::InstrumentResponse`] (nominal or measured), and the evaluation
//! against a simulated scene's truth lives on the simulator's side (its `truth` module).
pub mod kernels;
pub mod layout;
pub mod metrics;
pub mod patterns;
pub mod recon;
pub mod response;
pub mod solvers;
