//! The daemon's configuration: a TOML file (see `deploy/r3dcgi.toml`), then command-line
//! overrides, then the `R3DCGI_TOKEN` environment variable, validated once before anything binds.
//!
//! Every section and key is optional; an empty file (or no file) runs on the simulator on
//! `127.0.0.1:7878`. Unknown keys are errors, so a typo cannot silently fall back to a default
//! (for a laser limit, a silent default would be a safety problem).

use r3dcgi_drivers::serial::SerialSelector;
use r3dcgi_instrument::Instrument;
use r3dcgi_sim::SimTiming;
use serde::Deserialize;
use std::fmt;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

/// Address the daemon listens on without a `bind` key: loopback only, so a fresh install is not
/// reachable from the network.
pub const DEFAULT_BIND: &str = "127.0.0.1:7878";

/// Largest request body accepted without a `max_body_bytes` key (1 MiB: run specs are small).
pub const DEFAULT_MAX_BODY_BYTES: usize = 1 << 20;

/// Largest `max_body_bytes` the config may set: larger bodies would only serve a mistake.
pub const MAX_MAX_BODY_BYTES: usize = 64 << 20;

/// Shortest accepted access token: shorter ones can be guessed over the network.
pub const MIN_TOKEN_LEN: usize = 16;

/// Name of the environment variable that adds one access token.
pub const TOKEN_ENV_VAR: &str = "R3DCGI_TOKEN";

/// Errors of loading or validating the configuration; each names the file or the field.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: {message}")]
    Read {
        /// The config file.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// The file is not valid TOML for this schema (unknown key, wrong type, bad address).
    #[error("{source_name}: {message}")]
    Parse {
        /// The config file (or `<string>`).
        source_name: String,
        /// The parser's message, which quotes the offending line and key.
        message: String,
    },
    /// A value parsed but is not acceptable.
    #[error("invalid `{field}`: {message}")]
    Invalid {
        /// The key, dotted as in the file (`laser.max_pulse_energy_j`).
        field: String,
        /// What is wrong.
        message: String,
    },
}

impl ConfigError {
    /// A stable, machine-readable class of the error.
    pub fn kind(&self) -> &'static str {
        match self {
            ConfigError::Read { .. } => "config-read",
            ConfigError::Parse { .. } => "config-parse",
            ConfigError::Invalid { .. } => "config-invalid",
        }
    }

    fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        ConfigError::Invalid {
            field: field.into(),
            message: message.into(),
        }
    }
}

/// Which device implementations the daemon drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BackendChoice {
    /// Simulated devices calling the physics directly (no hardware, no emission).
    #[default]
    Sim,
    /// The real drivers against byte-level emulators of the D4100, the BNC 575 and the
    /// histogram-frame detector.
    Emulated,
    /// The real drivers on the real devices named in `[devices]`.
    Hardware,
}

impl BackendChoice {
    /// The name used in the config, the API and run specs.
    pub fn as_str(self) -> &'static str {
        match self {
            BackendChoice::Sim => "sim",
            BackendChoice::Emulated => "emulated",
            BackendChoice::Hardware => "hardware",
        }
    }
}

/// An access token; its `Debug` form is redacted so that logging a config never leaks it.
#[derive(Clone, PartialEq, Eq, Deserialize)]
#[serde(transparent)]
pub struct Token(String);

impl Token {
    /// A token from its text (for the environment variable and tests).
    pub fn new(text: impl Into<String>) -> Self {
        Token(text.into())
    }

    /// The token's bytes, for the constant-time comparison.
    pub fn as_bytes(&self) -> &[u8] {
        self.0.as_bytes()
    }
}

impl fmt::Debug for Token {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Token(<redacted>)")
    }
}

/// Upper bounds on what a run may ask of the laser; runs beyond them are refused before anything
/// moves.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LaserLimits {
    /// Highest pulse repetition rate, Hz.
    pub max_repetition_rate_hz: f64,
    /// Most laser pulses per DMD pattern.
    pub max_pulses_per_pattern: u32,
    /// Highest energy per pulse, J.
    pub max_pulse_energy_j: f64,
}

impl Default for LaserLimits {
    fn default() -> Self {
        Self {
            max_repetition_rate_hz: 20_000.0,
            max_pulses_per_pattern: 10_000,
            max_pulse_energy_j: 1e-6,
        }
    }
}

/// Which layout sizes a run may use (bigger layouts mean longer runs and more laser exposure).
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LayoutLimits {
    /// Most cells (fovea plus periphery, or cols x rows) of a layout.
    pub max_cells: u32,
}

impl Default for LayoutLimits {
    fn default() -> Self {
        Self { max_cells: 16_384 }
    }
}

/// Access control.
#[derive(Debug, Clone, Default, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AuthConfig {
    /// Accepted bearer tokens (`R3DCGI_TOKEN` adds one more).
    pub tokens: Vec<Token>,
    /// Let read endpoints answer without a token; only allowed on a loopback bind, where every
    /// client is already a local user.
    pub open_reads: bool,
}

/// The interlock: emission happens only while a run is active and both of these permit it.
#[derive(Debug, Clone, Default, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyConfig {
    /// Whether the laser may emit at all. Unset, it is `true` on the `sim` and `emulated`
    /// backends (they have no laser) and `false` on `hardware`, so a real rig emits only after
    /// someone wrote `emission_permitted = true`.
    pub emission_permitted: Option<bool>,
    /// A file that stands for an interlock input, e.g. a GPIO's sysfs `value`: emission is
    /// permitted only while it reads `1`. Read before a run starts and between patterns; a
    /// missing or unreadable file forbids emission.
    pub interlock_input: Option<PathBuf>,
}

impl SafetyConfig {
    /// The config flag, with the backend's default when it is not set.
    pub fn emission_permitted_for(&self, backend: BackendChoice) -> bool {
        self.emission_permitted
            .unwrap_or(!matches!(backend, BackendChoice::Hardware))
    }
}

/// Where a real device is found: `usb:VID:PID[:SERIAL]` (hex ids) or a device path, the syntax
/// of [`SerialSelector`]; the DMD must be a `usb:` selector.
///
/// Parsed and validated now so configs written for the rig stay valid; the daemon does not open
/// real devices yet.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeviceSelector {
    /// `usb:0451:af33`, `usb:0403:6001:A1B2C3` or `/dev/ttyUSB0`.
    pub selector: String,
    /// Serial line speed (serial devices; default: the model's factory setting).
    #[serde(default)]
    pub baud: Option<u32>,
    /// The pulse generator's command set: `bnc575` (default) or `dg645`. Pulser only.
    #[serde(default)]
    pub model: Option<String>,
}

/// Real-device selectors per role.
#[derive(Debug, Clone, Default, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DevicesConfig {
    /// The DMD (a D4100 on USB).
    pub dmd: Option<DeviceSelector>,
    /// The pulse generator.
    pub pulser: Option<DeviceSelector>,
    /// The bucket detector.
    pub detector: Option<DeviceSelector>,
}

/// The whole configuration, as the daemon runs with it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Listen address.
    pub bind: SocketAddr,
    /// Where runs and the catalogue are stored.
    pub data_dir: PathBuf,
    /// Device implementations.
    pub backend: BackendChoice,
    /// Largest accepted request body, bytes.
    pub max_body_bytes: usize,
    /// Laser limits.
    pub laser: LaserLimits,
    /// Layout limits.
    pub layouts: LayoutLimits,
    /// Access control.
    pub auth: AuthConfig,
    /// Interlock.
    pub safety: SafetyConfig,
    /// Real-device selectors (the `hardware` backend).
    pub devices: DevicesConfig,
    /// Whether simulated devices run as fast as the CPU allows or take the real devices' time.
    pub sim_timing: SimTiming,
    /// Which calibration runs use by default, and how old one may be.
    pub calibration: crate::calibration::store::CalibrationConfig,
    /// The rig's nominal instrument (`[instrument]`): what every daemon run's reconstruction
    /// assumes without a calibration, and what the laser limits are checked on. On the `sim`
    /// backend it is also the simulated rig's true instrument unless a run asks for another.
    pub instrument: Instrument,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            bind: SocketAddr::from(([127, 0, 0, 1], 7878)),
            data_dir: PathBuf::from("r3dcgi-data"),
            backend: BackendChoice::Sim,
            max_body_bytes: DEFAULT_MAX_BODY_BYTES,
            laser: LaserLimits::default(),
            layouts: LayoutLimits::default(),
            auth: AuthConfig::default(),
            safety: SafetyConfig::default(),
            devices: DevicesConfig::default(),
            sim_timing: SimTiming::Fast,
            calibration: Default::default(),
            instrument: Instrument::default(),
        }
    }
}

/// Command-line values that take precedence over the file.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Overrides {
    /// `--bind`.
    pub bind: Option<SocketAddr>,
    /// `--data-dir`.
    pub data_dir: Option<PathBuf>,
    /// `--backend`.
    pub backend: Option<BackendChoice>,
    /// `--sim-timing`.
    pub sim_timing: Option<SimTiming>,
}

impl Config {
    /// Parses a config from TOML text; `source_name` names it in errors. Not yet validated.
    pub fn from_toml_str(text: &str, source_name: &str) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::Parse {
            source_name: source_name.to_owned(),
            message: e.to_string(),
        })
    }

    /// Reads and parses a config file. Not yet validated.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Read {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// The config the daemon runs with: the file (or the defaults), then `overrides`, then
    /// `env_token` (the value of [`TOKEN_ENV_VAR`], if set), validated.
    pub fn resolve(
        path: Option<&Path>,
        overrides: Overrides,
        env_token: Option<String>,
    ) -> Result<Self, ConfigError> {
        let mut config = match path {
            Some(p) => Self::from_file(p)?,
            None => Self::default(),
        };
        config.apply(overrides);
        if let Some(t) = env_token {
            // An exported but empty variable means "no token", not an empty token.
            if !t.is_empty() {
                config.auth.tokens.push(Token::new(t));
            }
        }
        config.validate()?;
        Ok(config)
    }

    /// Applies command-line overrides.
    pub fn apply(&mut self, overrides: Overrides) {
        if let Some(b) = overrides.bind {
            self.bind = b;
        }
        if let Some(d) = overrides.data_dir {
            self.data_dir = d;
        }
        if let Some(b) = overrides.backend {
            self.backend = b;
        }
        if let Some(t) = overrides.sim_timing {
            self.sim_timing = t;
        }
    }

    /// Checks every value; the first problem found is returned, naming its field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.auth.open_reads && !self.bind.ip().is_loopback() {
            return Err(ConfigError::invalid(
                "auth.open_reads",
                format!(
                    "reads may be opened only on a loopback bind, not on {}",
                    self.bind
                ),
            ));
        }
        if self.data_dir.as_os_str().is_empty() {
            return Err(ConfigError::invalid("data_dir", "must not be empty"));
        }
        if !(1..=MAX_MAX_BODY_BYTES).contains(&self.max_body_bytes) {
            return Err(ConfigError::invalid(
                "max_body_bytes",
                format!("must be 1 ..= {MAX_MAX_BODY_BYTES}"),
            ));
        }
        positive(
            "laser.max_repetition_rate_hz",
            self.laser.max_repetition_rate_hz,
        )?;
        positive("laser.max_pulse_energy_j", self.laser.max_pulse_energy_j)?;
        if self.laser.max_pulses_per_pattern == 0 {
            return Err(ConfigError::invalid(
                "laser.max_pulses_per_pattern",
                "must be at least 1",
            ));
        }
        self.calibration
            .validate()
            .map_err(|(field, message)| ConfigError::invalid(field, message))?;
        self.instrument.validate().map_err(|e| {
            let field = e
                .field()
                .map_or("instrument".into(), |f| format!("instrument.{f}"));
            ConfigError::invalid(field, e.to_string())
        })?;
        // The configured laser is the one that fires: its pulse energy must be within the limit
        // it is checked against, or every run would be refused one by one.
        let energy = self.instrument.laser.pulse_energy_j;
        if energy > self.laser.max_pulse_energy_j {
            return Err(ConfigError::invalid(
                "instrument.laser.pulse_energy_j",
                format!(
                    "{energy} J exceeds the limit laser.max_pulse_energy_j = {} J",
                    self.laser.max_pulse_energy_j
                ),
            ));
        }
        if self.layouts.max_cells == 0 {
            return Err(ConfigError::invalid(
                "layouts.max_cells",
                "must be at least 1",
            ));
        }
        for (i, t) in self.auth.tokens.iter().enumerate() {
            if t.as_bytes().len() < MIN_TOKEN_LEN {
                return Err(ConfigError::invalid(
                    format!("auth.tokens[{i}]"),
                    format!("tokens must be at least {MIN_TOKEN_LEN} characters"),
                ));
            }
            if t.as_bytes().iter().any(|b| !b.is_ascii_graphic()) {
                return Err(ConfigError::invalid(
                    format!("auth.tokens[{i}]"),
                    "tokens must be printable ASCII without spaces",
                ));
            }
        }
        if self.backend == BackendChoice::Hardware {
            for (role, sel) in [
                ("dmd", &self.devices.dmd),
                ("pulser", &self.devices.pulser),
                ("detector", &self.devices.detector),
            ] {
                if sel.is_none() {
                    return Err(ConfigError::invalid(
                        format!("devices.{role}"),
                        "the hardware backend needs a selector for every device",
                    ));
                }
            }
        }
        if let Some(p) = &self.safety.interlock_input {
            if p.as_os_str().is_empty() {
                return Err(ConfigError::invalid(
                    "safety.interlock_input",
                    "must not be empty",
                ));
            }
        }
        for (role, sel) in [
            ("dmd", &self.devices.dmd),
            ("pulser", &self.devices.pulser),
            ("detector", &self.devices.detector),
        ] {
            if let Some(sel) = sel {
                validate_selector(&format!("devices.{role}"), sel)?;
            }
        }
        Ok(())
    }
}

fn positive(field: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::invalid(
            field,
            format!("must be a positive finite number, not {v}"),
        ))
    }
}

fn validate_selector(field: &str, sel: &DeviceSelector) -> Result<(), ConfigError> {
    // The drivers' own syntax, so a selector that validates here is one they can open.
    let parsed = sel
        .selector
        .parse::<SerialSelector>()
        .map_err(|m| ConfigError::invalid(format!("{field}.selector"), m))?;
    if field == "devices.dmd" && matches!(parsed, SerialSelector::Path(_)) {
        return Err(ConfigError::invalid(
            format!("{field}.selector"),
            "the D4100 is on USB: expected usb:VID:PID or usb:VID:PID:SERIAL",
        ));
    }
    if let Some(model) = &sel.model {
        if field != "devices.pulser" {
            return Err(ConfigError::invalid(
                format!("{field}.model"),
                "only the pulser has a model (bnc575 or dg645)",
            ));
        }
        if !matches!(model.as_str(), "bnc575" | "dg645") {
            return Err(ConfigError::invalid(
                format!("{field}.model"),
                format!("expected bnc575 or dg645, not `{model}`"),
            ));
        }
    }
    if sel.baud == Some(0) {
        return Err(ConfigError::invalid(
            format!("{field}.baud"),
            "must be positive",
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_bind_constant_matches_default() {
        assert_eq!(Config::default().bind.to_string(), DEFAULT_BIND);
    }

    #[test]
    fn the_instrument_section_is_read_with_units_and_checked() {
        let c = Config::default();
        assert_eq!(c.instrument, Instrument::default());
        let text = r#"
[instrument]
time_offset_ns = 0.4
[instrument.laser]
pulse_energy_j = 2e-9
waist_mm = 18.75
center_mm = [3.0, 0.0]
[instrument.detector]
efficiency = 0.14
saturation_counts_per_bin = 65535
"#;
        let c = Config::from_toml_str(text, "t.toml").expect("parses");
        c.validate().expect("valid");
        assert_eq!(c.instrument.laser.pulse_energy_j, 2e-9);
        assert_eq!(c.instrument.laser.center_mm, [3.0, 0.0]);
        assert_eq!(c.instrument.detector.saturation_counts_per_bin, 65535);
        assert!((c.instrument.time_offset_s - 0.4e-9).abs() < 1e-21);
        assert_eq!(c.instrument.receiver, Default::default());
        // A typo and a bad value are named by their dotted path.
        let e = Config::from_toml_str("[instrument.detector]\ngain = 2\n", "t.toml")
            .expect_err("unknown key");
        assert!(e.to_string().contains("detector.gain"), "{e}");
        let e = Config::from_toml_str("[instrument.laser]\nwaist_mm = -1\n", "t.toml")
            .expect_err("negative waist");
        assert!(e.to_string().contains("laser.waist_mm"), "{e}");
        // The configured laser must be within the configured limit.
        let hot = "[laser]\nmax_pulse_energy_j = 1e-9\n[instrument.laser]\npulse_energy_j = 5e-9\n";
        let e = Config::from_toml_str(hot, "t.toml")
            .expect("parses")
            .validate()
            .expect_err("over the limit");
        assert!(
            matches!(&e, ConfigError::Invalid { field, .. } if field == "instrument.laser.pulse_energy_j"),
            "{e}"
        );
    }

    #[test]
    fn token_debug_is_redacted() {
        let t = Token::new("supersecret-token-123");
        assert!(!format!("{t:?}").contains("supersecret"));
    }
}
