//! The time-resolved bucket detector: one histogram of photon arrival times per pattern.

use crate::describe::DeviceInfo;
use crate::error::ErrorKind;
use async_trait::async_trait;
use serde::{Deserialize, Serialize};

/// The time axis of the histograms.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BinSettings {
    /// Width of one time bin, in seconds.
    pub bin_width_s: f64,
    /// Number of bins.
    pub bins: u32,
    /// Time of the start of bin 0 after the laser pulse, in seconds.
    pub offset_s: f64,
}

impl BinSettings {
    /// The largest histogram any backend is asked for; a bound keeps a typo from allocating
    /// gigabytes per pattern.
    pub const MAX_BINS: u32 = 1 << 20;

    /// Checks the settings any detector needs.
    pub fn validate(&self) -> Result<(), DetectorError> {
        let bad = |setting: &str, message: String| DetectorError::InvalidSetting {
            setting: setting.to_owned(),
            message,
        };
        if !(self.bin_width_s.is_finite() && self.bin_width_s > 0.0 && self.bin_width_s <= 1e-3) {
            return Err(bad(
                "bin_width_s",
                format!("must be in (0, 1e-3] s, got {}", self.bin_width_s),
            ));
        }
        if self.bins == 0 || self.bins > Self::MAX_BINS {
            return Err(bad(
                "bins",
                format!("must be in 1..={}, got {}", Self::MAX_BINS, self.bins),
            ));
        }
        if !(self.offset_s.is_finite() && self.offset_s >= 0.0) {
            return Err(bad(
                "offset_s",
                format!("must be zero or positive, got {}", self.offset_s),
            ));
        }
        Ok(())
    }

    /// Centre time of bin `i`, in seconds after the pulse.
    pub fn bin_center_s(&self, i: usize) -> f64 {
        self.offset_s + (i as f64 + 0.5) * self.bin_width_s
    }

    /// End of the last bin, in seconds after the pulse.
    pub fn window_end_s(&self) -> f64 {
        self.offset_s + f64::from(self.bins) * self.bin_width_s
    }
}

/// One pattern's histogram.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Histogram {
    /// Index of the pattern it belongs to.
    pub pattern: u64,
    /// Counts per bin.
    pub counts: Vec<u32>,
    /// Whether any bin hit the detector's saturation limit (its count is then a lower bound).
    pub saturated: bool,
}

/// Errors of a detector backend.
#[derive(Debug, Clone, thiserror::Error)]
pub enum DetectorError {
    /// The detector is not reachable.
    #[error("detector disconnected: {0}")]
    Disconnected(String),
    /// No histogram arrived in time.
    #[error("detector timed out during {operation}")]
    Timeout {
        /// What was under way.
        operation: String,
    },
    /// A setting was refused.
    #[error("detector setting {setting} refused: {message}")]
    InvalidSetting {
        /// Which setting.
        setting: String,
        /// Why.
        message: String,
    },
    /// The detector reported a fault of its own.
    #[error("detector device error: {0}")]
    Device(String),
    /// The data could not be decoded (bad checksum, truncated, wrong pattern index).
    #[error("detector protocol error: {0}")]
    Protocol(String),
    /// A histogram was asked for a pattern that was never begun.
    #[error("detector was not acquiring pattern {pattern}")]
    NotAcquiring {
        /// The pattern asked for.
        pattern: u64,
    },
}

impl DetectorError {
    /// The class of the failure.
    pub fn kind(&self) -> ErrorKind {
        match self {
            DetectorError::Disconnected(_) => ErrorKind::Disconnected,
            DetectorError::Timeout { .. } => ErrorKind::Timeout,
            DetectorError::InvalidSetting { .. } => ErrorKind::InvalidSetting,
            DetectorError::Device(_) => ErrorKind::Device,
            DetectorError::Protocol(_) => ErrorKind::Protocol,
            DetectorError::NotAcquiring { .. } => ErrorKind::State,
        }
    }
}

/// A time-resolved bucket detector.
///
/// The engine brackets each pattern's pulses with [`BucketDetector::begin_pattern`] and
/// [`BucketDetector::end_pattern`]; hardware that streams (TTTR with markers) maps the brackets
/// onto its own pattern boundaries.
#[async_trait]
pub trait BucketDetector: Send {
    /// Model, identity and settings.
    fn describe(&self) -> DeviceInfo;
    /// Sets the time axis.
    async fn configure(&mut self, bins: &BinSettings) -> Result<(), DetectorError>;
    /// Starts accumulating the histogram of pattern `pattern`.
    async fn begin_pattern(&mut self, pattern: u64) -> Result<(), DetectorError>;
    /// Ends pattern `pattern` and returns its histogram.
    async fn end_pattern(&mut self, pattern: u64) -> Result<Histogram, DetectorError>;
    /// Integrates the open pattern `pattern` as a dark frame: the laser does not emit, and the
    /// frame lasts as long as a bright one of `sync_periods` pulse periods of `period_s` would,
    /// so the counts are the floor (dark counts + ambient light) of that exposure.
    ///
    /// The default waits that long, which is what a free-running detector needs. A TCSPC unit
    /// histograms against its sync input: it needs the sync running during the frame (the pulse
    /// generator's sync channel on, the laser's trigger channel or emission off) or its own
    /// internal sync at the pulse period; without either it counts nothing.
    async fn integrate_dark(
        &mut self,
        pattern: u64,
        sync_periods: u32,
        period_s: f64,
    ) -> Result<(), DetectorError> {
        let _ = pattern;
        let seconds = period_s * f64::from(sync_periods);
        if seconds.is_finite() && seconds > 0.0 {
            tokio::time::sleep(std::time::Duration::from_secs_f64(seconds.min(3600.0))).await;
        }
        Ok(())
    }
}
