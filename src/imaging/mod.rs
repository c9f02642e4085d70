//! The imaging core: layouts, patterns, reconstruction, ground truth and metrics.
pub mod kernels;
pub mod layout;
pub mod metrics;
pub mod patterns;
pub mod recon;
pub mod solvers;
pub mod truth;
