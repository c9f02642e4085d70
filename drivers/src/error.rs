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
    /// Every kind, for parsing names back and for listing them.
    pub const ALL: [ErrorKind; 8] = [
        ErrorKind::Disconnected,
        ErrorKind::Timeout,
        ErrorKind::InvalidSetting,
        ErrorKind::Device,
        ErrorKind::Protocol,
        ErrorKind::State,
        ErrorKind::Saturated,
        ErrorKind::Unsupported,
    ];

    /// The kind named `name` (its [`as_str`](ErrorKind::as_str) form), e.g. as read back from
    /// a stored run.
    pub fn from_name(name: &str) -> Option<ErrorKind> {
        Self::ALL.into_iter().find(|k| k.as_str() == name)
    }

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_read_back_and_match_the_serde_form() {
        for k in ErrorKind::ALL {
            assert_eq!(ErrorKind::from_name(k.as_str()), Some(k));
            let json = serde_json::to_value(k).expect("serialises");
            assert_eq!(json, serde_json::Value::from(k.as_str()));
        }
        assert_eq!(ErrorKind::from_name("Timeout"), None);
    }
}
