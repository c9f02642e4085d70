//! The classes of device failure that the engine reacts to.

use serde::Serialize;

/// What kind of failure a device error is, independent of the device.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "kebab-case")]
#[non_exhaustive]
pub enum ErrorKind {
    /// The device is gone (unplugged, port closed, handle lost).
    Disconnected,
    /// The device did not answer within the deadline.
    Timeout,
    /// A setting was refused or out of the device's range.
    InvalidSetting,
    /// The device reported a fault of its own.
    Device,
    /// The bytes on the wire did not make sense (garbled, truncated, bad checksum).
    Protocol,
    /// An operation was asked in a state that does not allow it (e.g. fire while disarmed).
    State,
    /// The measurement is unusable because the detector saturated.
    Saturated,
    /// The backend does not support the operation.
    Unsupported,
}

impl ErrorKind {
    /// The kebab-case name used in logs, summaries and API problem types.
    pub fn as_str(self) -> &'static str {
        match self {
            ErrorKind::Disconnected => "disconnected",
            ErrorKind::Timeout => "timeout",
            ErrorKind::InvalidSetting => "invalid-setting",
            ErrorKind::Device => "device",
            ErrorKind::Protocol => "protocol",
            ErrorKind::State => "state",
            ErrorKind::Saturated => "saturated",
            ErrorKind::Unsupported => "unsupported",
        }
    }
}

impl std::fmt::Display for ErrorKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}
