//! Benchmarks behind `r3dcgi bench ...`. Their figures go into notes and the README, never into
//! test assertions: wall-clock speed depends on the machine.

pub mod daemon;
pub mod peers;
pub mod speed_error;
pub mod throughput;

pub use daemon::{daemon_latency, BenchError, DaemonBenchOptions, DaemonBenchReport, Latency};
