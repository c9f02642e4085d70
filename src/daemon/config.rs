//! The daemon's configuration: a TOML file (see `deploy/r3dcgi.toml`), then command-line
//! overrides, then the `R3DCGI_TOKEN` environment variable, validated once before anything binds.
//!
//! Every section and key is optional; an empty file (or no file) runs on the simulator on
//! `127.0.0.1:7878`. Unknown keys are errors, so a typo cannot silently fall back to a default
//! (for a laser limit, a silent default would be a safety problem).

use r3dcgi_drivers::serial::SerialSelector;
use r3dcgi_drivers::tttr::TttrOptions;
use r3dcgi_drivers::DetectorError;
use r3dcgi_instrument::Instrument;
use r3dcgi_sim::SimTiming;
use serde::Deserialize;
use std::fmt;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Address the daemon listens on without a `bind` key: loopback only, so a fresh install is not
/// reachable from the network.
pub const DEFAULT_BIND: &str = "127.0.0.1:7878";

/// Largest request body accepted without a `max_body_bytes` key (1 MiB: run specs are small).
pub const DEFAULT_MAX_BODY_BYTES: usize = 1 << 20;

/// Largest `max_body_bytes` the config may set: larger bodies would only serve a mistake.
pub const MAX_MAX_BODY_BYTES: usize = 64 << 20;

/// Shortest accepted access token: shorter ones can be guessed over the network.
pub const MIN_TOKEN_LEN: usize = 20;

/// Kinds of character (lowercase, uppercase, digits, symbols) a token needs at least.
pub const MIN_TOKEN_CLASSES: usize = 3;

/// From this length a token of two kinds of character is accepted, so the `openssl rand -hex
/// 32` tokens the example config recommends (64 hex digits, 256 bits) qualify.
pub const LONG_TOKEN_LEN: usize = 32;

/// Different characters a token needs at least: rules out `aaaa…` and short repeated cycles.
pub const MIN_TOKEN_DISTINCT: usize = 8;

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

/// Which device implementations the daemon drives: the run model's [`crate::run::Backend`]
/// (`sim`, `emulated` or `hardware`), under the name the config has always used.
pub use crate::run::Backend as BackendChoice;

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

/// How the daemon guards its data directory against a full disk (`[storage]`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StorageConfig {
    /// Free space, bytes, kept for the catalogue and for the results a run writes when it
    /// ends: a run is refused when its estimated size does not fit in the free space minus
    /// this reserve, and a running run stops (failed, data kept) once free space falls below
    /// it. 0 turns both checks into "does it fit at all".
    pub reserve_bytes: u64,
    /// Seconds between attempts to recover a run folder, or to write a final state, that failed
    /// (a full disk); attempts go on until they succeed.
    pub recovery_retry_s: f64,
}

/// Default [`StorageConfig::reserve_bytes`]: 256 MiB, several times what the largest run's
/// results and the catalogue need at the end of a run.
pub const DEFAULT_RESERVE_BYTES: u64 = 256 * 1024 * 1024;
/// Default [`StorageConfig::recovery_retry_s`].
pub const DEFAULT_RECOVERY_RETRY_S: f64 = 30.0;
/// Longest accepted [`StorageConfig::recovery_retry_s`]: one day.
pub const MAX_RECOVERY_RETRY_S: f64 = 86_400.0;

impl Default for StorageConfig {
    fn default() -> Self {
        Self {
            reserve_bytes: DEFAULT_RESERVE_BYTES,
            recovery_retry_s: DEFAULT_RECOVERY_RETRY_S,
        }
    }
}

impl StorageConfig {
    /// Checks the section; the error names the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let r = self.recovery_retry_s;
        if !(r.is_finite() && (0.01..=MAX_RECOVERY_RETRY_S).contains(&r)) {
            return Err(ConfigError::invalid(
                "storage.recovery_retry_s",
                format!("must be 0.01 ..= {MAX_RECOVERY_RETRY_S} seconds, not {r}"),
            ));
        }
        Ok(())
    }

    /// [`StorageConfig::recovery_retry_s`] as a duration.
    pub fn recovery_retry(&self) -> std::time::Duration {
        std::time::Duration::from_secs_f64(self.recovery_retry_s.clamp(0.01, MAX_RECOVERY_RETRY_S))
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

/// Connections: how long a client may take and how many may be open at once (`[server]`).
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServerConfig {
    /// Seconds from when the daemon starts waiting for a request on a connection (it was just
    /// opened, or the previous response was sent) until the request's whole header has arrived;
    /// then the connection is closed (slow-loris clients).
    pub header_read_timeout_s: u64,
    /// Seconds a request may take from its header to its response head (reading the body
    /// included); then it is answered 408. Event streams are exempt.
    pub request_timeout_s: u64,
    /// Seconds a connection may stay open with no request in progress and no byte received;
    /// then it is closed.
    pub idle_timeout_s: u64,
    /// Most connections open at once (TCP and Unix socket together). At the cap the oldest idle
    /// connection is closed to make room, so SAFETY STOP and probes still get in.
    pub max_connections: usize,
    /// A Unix socket to serve the same API on as well, e.g. for local safety tools; removed and
    /// re-created at start, removed at shutdown.
    pub unix_socket: Option<PathBuf>,
}

/// Longest timeout the `[server]` keys accept, seconds (a day): beyond it a "timeout" protects
/// nothing.
pub const MAX_TIMEOUT_S: u64 = 86_400;

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            header_read_timeout_s: 10,
            request_timeout_s: 60,
            idle_timeout_s: 5,
            max_connections: 512,
            unix_socket: None,
        }
    }
}

impl ServerConfig {
    /// The header-read timeout.
    pub fn header_read_timeout(&self) -> Duration {
        Duration::from_secs(self.header_read_timeout_s)
    }

    /// The request timeout.
    pub fn request_timeout(&self) -> Duration {
        Duration::from_secs(self.request_timeout_s)
    }

    /// The idle timeout.
    pub fn idle_timeout(&self) -> Duration {
        Duration::from_secs(self.idle_timeout_s)
    }

    fn validate(&self) -> Result<(), ConfigError> {
        for (key, v) in [
            ("server.header_read_timeout_s", self.header_read_timeout_s),
            ("server.request_timeout_s", self.request_timeout_s),
            ("server.idle_timeout_s", self.idle_timeout_s),
        ] {
            if !(1..=MAX_TIMEOUT_S).contains(&v) {
                return Err(ConfigError::invalid(
                    key,
                    format!("must be 1 ..= {MAX_TIMEOUT_S} seconds, not {v}"),
                ));
            }
        }
        // hyper's header timer starts when the daemon begins waiting for a request, so it also
        // bounds how long a kept-alive connection may sit idle: an idle timeout above it would
        // never be reached and would only mislead.
        if self.idle_timeout_s > self.header_read_timeout_s {
            return Err(ConfigError::invalid(
                "server.idle_timeout_s",
                format!(
                    "must not exceed server.header_read_timeout_s ({} s): the header-read timer also runs while a connection waits idle",
                    self.header_read_timeout_s
                ),
            ));
        }
        if !(1..=MAX_CONNECTIONS).contains(&self.max_connections) {
            return Err(ConfigError::invalid(
                "server.max_connections",
                format!("must be 1 ..= {MAX_CONNECTIONS}"),
            ));
        }
        if let Some(p) = &self.unix_socket {
            if p.as_os_str().is_empty() {
                return Err(ConfigError::invalid(
                    "server.unix_socket",
                    "must not be empty",
                ));
            }
        }
        Ok(())
    }
}

/// Largest `server.max_connections`: far beyond what a rig's clients need, and below any
/// sensible file limit.
pub const MAX_CONNECTIONS: usize = 65_536;

/// Why a token is too weak, as a rule an operator can act on; never quotes the token.
pub fn token_weakness(token: &str) -> Option<String> {
    let len = token.chars().count();
    if len < MIN_TOKEN_LEN {
        return Some(format!(
            "too weak: a token must be at least {MIN_TOKEN_LEN} characters (this one has {len}); generate one with `openssl rand -hex 32`"
        ));
    }
    let mut distinct: Vec<char> = token.chars().collect();
    distinct.sort_unstable();
    distinct.dedup();
    if distinct.len() < MIN_TOKEN_DISTINCT {
        return Some(format!(
            "too weak: a token must use at least {MIN_TOKEN_DISTINCT} different characters (this one uses {})",
            distinct.len()
        ));
    }
    let classes = [
        token.chars().any(|c| c.is_ascii_lowercase()),
        token.chars().any(|c| c.is_ascii_uppercase()),
        token.chars().any(|c| c.is_ascii_digit()),
        token.chars().any(|c| c.is_ascii_punctuation()),
    ]
    .iter()
    .filter(|b| **b)
    .count();
    let needed = if len >= LONG_TOKEN_LEN {
        2
    } else {
        MIN_TOKEN_CLASSES
    };
    if classes < needed {
        return Some(format!(
            "too weak: a token must mix at least {MIN_TOKEN_CLASSES} kinds of character (lowercase, uppercase, digits, symbols), or 2 kinds from {LONG_TOKEN_LEN} characters on; this one has {classes}"
        ));
    }
    None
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
/// of [`SerialSelector`]; the DMD must be a `usb:` selector. A detector may instead be a TTTR
/// source (see [`DetectorKind::Tttr`]), with the TTTR keys below.
#[derive(Debug, Clone, Default, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeviceSelector {
    /// `usb:0451:af33`, `usb:0403:6001:A1B2C3`, `/dev/ttyUSB0`; for a TTTR detector a PTU file,
    /// `/dev/stdin` or `tcp://HOST:PORT`, optionally written `tttr:...`.
    pub selector: String,
    /// Serial line speed (serial devices; default: the model's factory setting).
    #[serde(default)]
    pub baud: Option<u32>,
    /// The pulse generator's command set: `bnc575` (default) or `dg645`. Pulser only.
    #[serde(default)]
    pub model: Option<String>,
    /// Which detector this is: `histogram-frame` (default) or `tttr`. Detector only; a
    /// `tttr:` selector implies `tttr`.
    #[serde(default)]
    pub kind: Option<DetectorKind>,
    /// TTTR: marker inputs that start a pattern, as a mask in 1..=15 (bit `i` is marker input
    /// `i + 1`; the DMD's pattern trigger is wired to one of them). Default 1.
    #[serde(default)]
    pub marker_mask: Option<u8>,
    /// TTTR: marker inputs that end a pattern before the next starts, a mask in 0..=15 sharing
    /// no bit with `marker_mask`. Default 0 (none).
    #[serde(default)]
    pub end_marker_mask: Option<u8>,
    /// TTTR: detector channels to bin, bit `c` for stored channel `c`. Default: all.
    #[serde(default)]
    pub channel_mask: Option<u64>,
    /// TTTR: how long opening, reading the header or one pattern may wait for data, in
    /// milliseconds. Default 5000.
    #[serde(default)]
    pub read_deadline_ms: Option<u64>,
    /// TTTR: header bytes read before giving up on finding its end, bytes. Default 4 MiB.
    #[serde(default)]
    pub max_header_bytes: Option<usize>,
    /// TTTR: completed histograms kept for the engine, patterns. Default 1024.
    #[serde(default)]
    pub buffered_patterns: Option<usize>,
}

/// The kinds of bucket detector the daemon can drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DetectorKind {
    /// The histogram-frame detector on a serial port (`usb:VID:PID[:SERIAL]` or a path).
    HistogramFrame,
    /// A PicoQuant T3 TTTR stream (PTU): a file, a pipe (`/dev/stdin`) or `tcp://HOST:PORT`
    /// from the acquisition PC, cut into patterns at the DMD's trigger markers.
    Tttr,
}

/// Where the configured detector's data comes from, resolved and checked.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DetectorSource {
    /// A histogram-frame detector on a serial port.
    HistogramFrame {
        /// The port.
        port: SerialSelector,
        /// Configured line speed (`None`: the detector's factory one).
        baud: Option<u32>,
    },
    /// A TTTR stream.
    Tttr {
        /// A path or `tcp://HOST:PORT`, without the `tttr:` prefix.
        source: String,
        /// How the stream is cut into patterns and how long reads wait.
        options: TttrOptions,
    },
}

/// The keys only a TTTR detector takes, as spelled in the file.
const TTTR_KEYS: [&str; 6] = [
    "marker_mask",
    "end_marker_mask",
    "channel_mask",
    "read_deadline_ms",
    "max_header_bytes",
    "buffered_patterns",
];

impl DeviceSelector {
    fn tttr_keys_set(&self) -> Vec<&'static str> {
        let set = [
            self.marker_mask.is_some(),
            self.end_marker_mask.is_some(),
            self.channel_mask.is_some(),
            self.read_deadline_ms.is_some(),
            self.max_header_bytes.is_some(),
            self.buffered_patterns.is_some(),
        ];
        TTTR_KEYS
            .iter()
            .zip(set)
            .filter_map(|(k, s)| s.then_some(*k))
            .collect()
    }

    /// This selector read as the `[devices.detector]` section: which kind of detector, where
    /// its data comes from, and (TTTR) the stream options. Errors name the key, dotted under
    /// `field` (e.g. `devices.detector`).
    pub fn detector_source(&self, field: &str) -> Result<DetectorSource, ConfigError> {
        let prefixed = crate::rig_open::tttr_spec(&self.selector)
            .map_err(|m| ConfigError::invalid(format!("{field}.selector"), m))?;
        let kind = match (self.kind, prefixed) {
            (Some(DetectorKind::HistogramFrame), Some(_)) => {
                return Err(ConfigError::invalid(
                    format!("{field}.kind"),
                    format!(
                        "`histogram-frame` does not read a TTTR source, but the selector is `{}`",
                        self.selector
                    ),
                ))
            }
            (Some(k), _) => k,
            (None, Some(_)) => DetectorKind::Tttr,
            (None, None) => DetectorKind::HistogramFrame,
        };
        match kind {
            DetectorKind::HistogramFrame => {
                if let Some(key) = self.tttr_keys_set().first() {
                    return Err(ConfigError::invalid(
                        format!("{field}.{key}"),
                        "only a TTTR detector (kind = \"tttr\") takes this key",
                    ));
                }
                let port = self
                    .selector
                    .parse::<SerialSelector>()
                    .map_err(|m| ConfigError::invalid(format!("{field}.selector"), m))?;
                Ok(DetectorSource::HistogramFrame {
                    port,
                    baud: self.baud,
                })
            }
            DetectorKind::Tttr => {
                if self.baud.is_some() {
                    return Err(ConfigError::invalid(
                        format!("{field}.baud"),
                        "a TTTR source is a file, a pipe or a TCP stream: it has no baud rate",
                    ));
                }
                let source = prefixed.unwrap_or(self.selector.as_str()).to_owned();
                if source.is_empty() {
                    return Err(ConfigError::invalid(
                        format!("{field}.selector"),
                        "names no TTTR source: expected a PTU file, /dev/stdin or tcp://HOST:PORT",
                    ));
                }
                if let Some(addr) = source.strip_prefix("tcp://") {
                    if addr
                        .rsplit_once(':')
                        .is_none_or(|(host, port)| host.is_empty() || port.parse::<u16>().is_err())
                    {
                        return Err(ConfigError::invalid(
                            format!("{field}.selector"),
                            format!("`{source}`: expected tcp://HOST:PORT with a port number"),
                        ));
                    }
                }
                let defaults = TttrOptions::new(1);
                let options = TttrOptions {
                    marker_mask: self.marker_mask.unwrap_or(defaults.marker_mask),
                    end_marker_mask: self.end_marker_mask.unwrap_or(defaults.end_marker_mask),
                    channels: self.channel_mask.unwrap_or(defaults.channels),
                    read_deadline: self
                        .read_deadline_ms
                        .map_or(defaults.read_deadline, Duration::from_millis),
                    max_header_bytes: self.max_header_bytes.unwrap_or(defaults.max_header_bytes),
                    buffered_patterns: self.buffered_patterns.unwrap_or(defaults.buffered_patterns),
                };
                options.validate().map_err(|e| match e {
                    DetectorError::InvalidSetting { setting, message } => {
                        // The driver names its settings; the file spells two of them otherwise.
                        let key = match setting.as_str() {
                            "read_deadline" => "read_deadline_ms",
                            other => other,
                        };
                        ConfigError::invalid(format!("{field}.{key}"), message)
                    }
                    other => ConfigError::invalid(field.to_owned(), other.to_string()),
                })?;
                Ok(DetectorSource::Tttr { source, options })
            }
        }
    }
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
    /// Connection timeouts and limits.
    pub server: ServerConfig,
    /// Whether simulated devices run as fast as the CPU allows or take the real devices' time.
    pub sim_timing: SimTiming,
    /// Which calibration runs use by default, and how old one may be.
    pub calibration: crate::calibration::store::CalibrationConfig,
    /// Free-space reserve and recovery retries (`[storage]`).
    pub storage: StorageConfig,
    /// The rig's nominal instrument (`[instrument]`): what every daemon run's reconstruction
    /// assumes without a calibration, and what the laser limits are checked on. On the `sim`
    /// backend it is also the simulated rig's true instrument unless a run asks for another.
    pub instrument: Instrument,
    /// Bounds on what one run may store (`[limits]`), checked before it is created.
    pub limits: super::limits::LimitsConfig,
    /// Which ended runs the daemon deletes by itself (`[retention]`); none by default.
    pub retention: super::retention::RetentionConfig,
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
            server: ServerConfig::default(),
            sim_timing: SimTiming::Fast,
            calibration: Default::default(),
            storage: StorageConfig::default(),
            instrument: Instrument::default(),
            limits: Default::default(),
            retention: Default::default(),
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
                if t.bytes().any(|b| !b.is_ascii_graphic()) {
                    return Err(ConfigError::invalid(
                        TOKEN_ENV_VAR,
                        "tokens must be printable ASCII without spaces",
                    ));
                }
                if let Some(why) = token_weakness(&t) {
                    return Err(ConfigError::invalid(TOKEN_ENV_VAR, why));
                }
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
        self.limits
            .validate()
            .map_err(|(field, message)| ConfigError::invalid(field, message))?;
        self.retention
            .validate()
            .map_err(|(field, message)| ConfigError::invalid(field, message))?;
        self.storage.validate()?;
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
            if t.as_bytes().iter().any(|b| !b.is_ascii_graphic()) {
                return Err(ConfigError::invalid(
                    format!("auth.tokens[{i}]"),
                    "tokens must be printable ASCII without spaces",
                ));
            }
            if let Some(why) = token_weakness(&t.0) {
                return Err(ConfigError::invalid(format!("auth.tokens[{i}]"), why));
            }
        }
        self.server.validate()?;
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
    if field != "devices.detector" {
        if sel.kind.is_some() {
            return Err(ConfigError::invalid(
                format!("{field}.kind"),
                "only the detector has a kind (histogram-frame or tttr)",
            ));
        }
        if let Some(key) = sel.tttr_keys_set().first() {
            return Err(ConfigError::invalid(
                format!("{field}.{key}"),
                "only a TTTR detector takes this key",
            ));
        }
    } else {
        sel.detector_source(field)?;
        if sel.baud == Some(0) {
            return Err(ConfigError::invalid(
                format!("{field}.baud"),
                "must be positive",
            ));
        }
        if sel.model.is_some() {
            return Err(ConfigError::invalid(
                format!("{field}.model"),
                "only the pulser has a model (bnc575 or dg645)",
            ));
        }
        return Ok(());
    }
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
    fn the_storage_section_has_defaults_and_checked_units() {
        let c = Config::default();
        assert_eq!(c.storage.reserve_bytes, DEFAULT_RESERVE_BYTES);
        let c = Config::from_toml_str(
            "[storage]\nreserve_bytes = 0\nrecovery_retry_s = 0.5\n",
            "t.toml",
        )
        .expect("parses");
        c.validate().expect("valid");
        assert_eq!(c.storage.reserve_bytes, 0);
        assert_eq!(
            c.storage.recovery_retry(),
            std::time::Duration::from_millis(500)
        );
        for bad in ["0", "-1", "1e9", "nan"] {
            let c = Config::from_toml_str(&format!("[storage]\nrecovery_retry_s = {bad}\n"), "t")
                .expect("parses");
            let e = c.validate().expect_err("out of range");
            assert!(e.to_string().contains("storage.recovery_retry_s"), "{e}");
        }
        let e = Config::from_toml_str("[storage]\nreserve = 1\n", "t").expect_err("unknown");
        assert!(e.to_string().contains("reserve"), "{e}");
    }

    #[test]
    fn the_deploy_example_documents_the_storage_defaults() {
        let c = Config::from_toml_str(include_str!("../../deploy/r3dcgi.toml"), "deploy")
            .expect("parses");
        assert_eq!(c.storage, StorageConfig::default());
    }

    #[test]
    fn token_debug_is_redacted() {
        let t = Token::new("supersecret-token-123");
        assert!(!format!("{t:?}").contains("supersecret"));
    }
}
