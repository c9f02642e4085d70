//! Self-description of devices: what a run records about the hardware it used.

use serde::Serialize;

/// Which part of the rig a device plays.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum DeviceRole {
    /// The digital micromirror device.
    Dmd,
    /// The pulse/delay generator that fires the laser.
    Pulser,
    /// The time-resolved bucket detector.
    Detector,
}

impl DeviceRole {
    /// The name used in errors and summaries.
    pub fn as_str(self) -> &'static str {
        match self {
            DeviceRole::Dmd => "dmd",
            DeviceRole::Pulser => "pulser",
            DeviceRole::Detector => "detector",
        }
    }
}

impl std::fmt::Display for DeviceRole {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One current setting of a device, with its unit so a snapshot is self-explanatory.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Setting {
    /// Setting name, snake_case.
    pub name: String,
    /// Current value.
    pub value: serde_json::Value,
    /// Unit of `value` (SI symbol), or `None` for counts, flags and names.
    pub unit: Option<String>,
}

impl Setting {
    /// A setting with a unit.
    pub fn with_unit(name: &str, value: impl Into<serde_json::Value>, unit: &str) -> Self {
        Self {
            name: name.to_owned(),
            value: value.into(),
            unit: Some(unit.to_owned()),
        }
    }

    /// A unitless setting (count, flag, name).
    pub fn plain(name: &str, value: impl Into<serde_json::Value>) -> Self {
        Self {
            name: name.to_owned(),
            value: value.into(),
            unit: None,
        }
    }
}

/// What a device says about itself.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DeviceInfo {
    /// The role it plays in the rig.
    pub role: DeviceRole,
    /// Backend name: `sim`, `emulated`, or the real driver's name.
    pub backend: String,
    /// Model, e.g. `DLP Discovery 4100 (DLP7000)`.
    pub model: String,
    /// Identity string (serial number, `*IDN?` answer, firmware revision).
    pub identity: String,
    /// Current settings with units.
    pub settings: Vec<Setting>,
}
