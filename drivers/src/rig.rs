//! One DMD, one pulser and one detector: the unit every acquisition drives.

use crate::describe::DeviceInfo;
use crate::detector::BucketDetector;
use crate::dmd::Dmd;
use crate::error::ErrorKind;
use crate::pulser::Pulser;
use serde::Serialize;
use std::time::{Duration, SystemTime};

/// The devices of one rig, behind their traits so that real, emulated and simulated backends mix.
pub struct Rig {
    /// The micromirror device.
    pub dmd: Box<dyn Dmd>,
    /// The pulse generator that fires the laser.
    pub pulser: Box<dyn Pulser>,
    /// The time-resolved bucket detector.
    pub detector: Box<dyn BucketDetector>,
}

/// What a make-safe achieved, for the run's record.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SafetyReport {
    /// The pulser confirmed it is disarmed (no emission possible).
    pub laser_disarmed: bool,
    /// The DMD confirmed it is parked.
    pub dmd_parked: bool,
    /// When the make-safe finished, seconds since the Unix epoch.
    pub at_unix_s: f64,
    /// Failures met on the way (the make-safe goes on past each one).
    pub errors: Vec<String>,
}

impl Rig {
    /// Deadline for each step of a make-safe: long enough for a slow serial round trip, short
    /// enough that a hung device cannot hold the laser on.
    pub const MAKE_SAFE_STEP_TIMEOUT: Duration = Duration::from_secs(2);

    /// Self-descriptions of the three devices.
    pub fn describe(&self) -> Vec<DeviceInfo> {
        vec![
            self.dmd.describe(),
            self.pulser.describe(),
            self.detector.describe(),
        ]
    }

    /// Disarms the pulser, then parks the DMD. Idempotent, and never stops half-way: each step
    /// has its own deadline and a failing step does not skip the next. A step that timed out is
    /// tried once more (both are idempotent, and a lost reply is the likeliest cause); the
    /// timeout stays in [`SafetyReport::errors`] even when the second attempt succeeds.
    pub async fn make_safe(&mut self) -> SafetyReport {
        let mut errors = Vec::new();
        /// One safety step, retried once on a timeout; whether it succeeded.
        macro_rules! safe_step {
            ($what:literal, $call:expr) => {{
                let mut done = false;
                for attempt in 1..=2 {
                    let timed_out =
                        match tokio::time::timeout(Self::MAKE_SAFE_STEP_TIMEOUT, $call).await {
                            Ok(Ok(())) => {
                                done = true;
                                break;
                            }
                            Ok(Err(e)) => {
                                errors.push(format!(concat!($what, ": {}"), e));
                                e.kind() == ErrorKind::Timeout
                            }
                            Err(_) => {
                                errors.push(concat!($what, ": timed out").to_owned());
                                true
                            }
                        };
                    if !timed_out {
                        break;
                    }
                    if attempt == 1 {
                        tracing::warn!(concat!($what, " timed out; retrying once"));
                    }
                }
                done
            }};
        }
        let laser_disarmed = safe_step!("pulser disarm", self.pulser.disarm());
        let dmd_parked = safe_step!("dmd park", self.dmd.park());
        let at_unix_s = SystemTime::now()
            .duration_since(SystemTime::UNIX_EPOCH)
            .map(|d| d.as_secs_f64())
            .unwrap_or(0.0);
        SafetyReport {
            laser_disarmed,
            dmd_parked,
            at_unix_s,
            errors,
        }
    }
}
