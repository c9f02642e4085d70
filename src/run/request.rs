//! What a run is asked to do ([`RunRequest`], the same for every [`Backend`]), its validation,
//! and the [`PreparedRun`] it resolves into; [`SimulateRequest`] wraps a request with the scene
//! and the folder of a simulated run.

use super::spec::{default_pulser, RunSpec};
use super::{MAX_PATTERNS, MAX_REPETITION_RATE_HZ};
use crate::acquire::AcquisitionPlan;
use crate::calibration::store::{choose_for_run, CalibrationConfig};
use crate::error::{Error, Result};
use crate::imaging::layout::{Layout, LayoutSpec};
use crate::imaging::patterns::PatternFamily;
use crate::imaging::recon::Method;
use crate::imaging::response::{InstrumentResponse, NominalResponse};
use r3dcgi_drivers::{BinSettings, PulserSettings};
use r3dcgi_instrument::Instrument;
use r3dcgi_sim::faults::Injection;
use r3dcgi_sim::{Scene, SimTiming};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// One run, the same for every backend: what `POST /v1/runs` takes as its body, and what
/// `r3dcgi simulate` and `r3dcgi acquire` build from their flags. Every field but `layout` has a
/// default; unknown fields are refused, so a typo cannot silently fall back to a default.
///
/// Which devices measure the run (and, on the simulator, which scene they see) is not part of
/// the request: that is the rig's business (the backend's), so the same request means the same
/// run on the simulator, the emulators and the real rig.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RunRequest {
    /// `{"kind": "retina", "rings": 8, "sectors": 40, "max_radius_mm": 25}` or `{"kind":
    /// "cartesian", "cols": 64, "rows": 64}` (as in `r3dcgi simulate`).
    pub layout: LayoutSpec,
    /// Patterns per cell (default 0.5).
    #[serde(default = "default_sampling_ratio")]
    #[schema(exclusive_minimum = 0, maximum = 2_000_000)]
    pub sampling_ratio: f64,
    /// Pattern seed; the simulator's noise seed derives from it (default 1).
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// Pattern family: `bernoulli`, `complementary` (each Bernoulli pattern followed by its
    /// complement) or `hadamard` (Walsh-Hadamard rows in sequency order); default `bernoulli`.
    #[serde(default)]
    pub patterns: PatternFamily,
    /// `gi`, `dgi`, `cgls` or `tv` (default `gi`).
    #[serde(default)]
    pub method: Method,
    /// Laser pulses per pattern (default 1).
    #[serde(default = "default_pulses")]
    #[schema(minimum = 1, maximum = 4_294_967_295_u64, format = "uint32")]
    pub pulses_per_pattern: u32,
    /// Pulse repetition rate in a burst, Hz (default 10000).
    #[serde(default = "default_rate")]
    #[schema(exclusive_minimum = 0, maximum = 1e7)]
    pub repetition_rate_hz: f64,
    /// Energy per pulse, J (default: the instrument's laser; on hardware, the operator's
    /// declaration, checked against the limit).
    #[serde(default)]
    #[schema(exclusive_minimum = 0)]
    pub pulse_energy_j: Option<f64>,
    /// Histogram bins (default 1024).
    #[serde(default = "default_bin_count")]
    #[schema(minimum = 1, maximum = 1_048_576)]
    pub bins: u32,
    /// Bin width, ps (default 100).
    #[serde(default = "default_bin_width_ps")]
    #[schema(exclusive_minimum = 0, maximum = 1e9)]
    pub bin_width_ps: f64,
    /// Start of bin 0 after the pulse, ns (default 0).
    #[serde(default)]
    #[schema(minimum = 0)]
    pub offset_ns: f64,
    /// Side of the slice images (default 64).
    #[serde(default = "default_image_size")]
    #[schema(minimum = 8, maximum = 1024)]
    pub image_size: usize,
    /// Faults injected into the simulated (`engine-panic`) or emulated devices,
    /// `FAULT@PATTERN`.
    #[serde(default)]
    pub inject: Vec<String>,
    /// The instrument that generates the data on the simulated backends, when it differs from
    /// the nominal one the reconstruction assumes (instrument-file JSON: `laser`, `receiver`,
    /// `detector`, `time_offset_ns`); default: the nominal one. Refused on hardware, whose
    /// true instrument is the rig itself.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(schema_with = super::schema::true_instrument)]
    pub true_instrument: Option<Instrument>,
    /// The measured calibration the reconstruction uses: a calibration id of the daemon's
    /// store (`GET /v1/calibrations`) or a calibration folder written by `r3dcgi calibrate`;
    /// `"none"` forces the nominal instrument. Absent or null: the daemon's `[calibration]
    /// default`, else its latest calibration of the run's layout, else nominal (the command
    /// line has no store: nominal). A calibration of another layout, or older than `[calibration]
    /// max_age_hours`, is refused (or, with `on_stale = "warn"`, used and warned about).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<String>,
}

/// The `calibration` of a request that forces the nominal instrument, even where a default
/// calibration exists.
pub const NO_CALIBRATION: &str = "none";

/// Slowest repetition rate a run may ask for, Hz: a period of 1000 s. The pulser is given the
/// period `1 / rate`, and both units must hold it: the BNC 575's T0 period tops out at 1000 s in
/// the most conservative of its drivers' published ranges (others quote 5000 s), the SRS
/// DG645's burst period (`BURP`) at 2000 s and its internal rate (`TRAT`) starts at 1 mHz. A
/// rate like `5e-324` Hz would make the period infinite, which no pulser holds.
pub const MIN_REPETITION_RATE_HZ: f64 = 1e-3;

/// Finest histogram bin a run may ask for, ps: the TTTR detector counts time in whole
/// picoseconds, and no TCSPC board we know resolves finer.
pub const MIN_BIN_WIDTH_PS: f64 = 1.0;
/// Widest histogram bin, ps: 1 ms, the detector drivers' own bound.
pub const MAX_BIN_WIDTH_PS: f64 = 1e9;
/// Latest start of bin 0 after the pulse, ns: 1 s, the TTTR detector's bound on the offset.
pub const MAX_OFFSET_NS: f64 = 1e9;
/// Least energy a pulse may be declared with, J: about one photon at 1550 nm (1.28e-19 J);
/// a smaller figure is not a pulse but a typo (or a subnormal number).
pub const MIN_PULSE_ENERGY_J: f64 = 1e-19;
/// Longest burst (pulses per pattern over the repetition rate), s: the serial pulser driver
/// waits for a software-triggered burst to end and refuses longer ones.
pub const MAX_BURST_S: f64 = r3dcgi_drivers::pulser_serial::MAX_BURST_S;

/// Whether `v` is a number a physical quantity can be: finite and either zero or a normal
/// float (a subnormal is below every physical resolution here and loses precision when
/// inverted or scaled), within `min ..= max`.
fn in_range(v: f64, min: f64, max: f64) -> bool {
    v.is_finite() && (v == 0.0 || v.is_normal()) && v >= min && v <= max
}

/// The checks of the pulse train every run and calibration is given: the repetition rate within
/// what the pulsers can hold and the config allows, and a burst (`pulses_per_pattern` pulses)
/// short enough for the driver to wait for. `pulses_per_pattern` is checked against its own
/// limits elsewhere; a zero is left to that check.
pub fn check_pulse_train(
    repetition_rate_hz: f64,
    pulses_per_pattern: u32,
    limits: &RunLimits,
) -> Vec<InvalidField> {
    let mut errors = Vec::new();
    let rate = repetition_rate_hz;
    if !in_range(rate, f64::MIN_POSITIVE, f64::MAX) {
        errors.push(InvalidField::new(
            "repetition_rate_hz",
            format!("must be a positive number, got {rate}"),
        ));
    } else if rate < MIN_REPETITION_RATE_HZ {
        errors.push(InvalidField::new(
            "repetition_rate_hz",
            format!(
                "{rate} Hz is a period of {} s, longer than the pulsers hold; at least \
                 {MIN_REPETITION_RATE_HZ} Hz (a 1000 s period)",
                1.0 / rate
            ),
        ));
    } else if rate > limits.max_repetition_rate_hz {
        errors.push(InvalidField::new(
            "repetition_rate_hz",
            format!(
                "{rate} Hz exceeds the limit laser.max_repetition_rate_hz = {} Hz",
                limits.max_repetition_rate_hz
            ),
        ));
    } else if pulses_per_pattern > 0 {
        let burst_s = f64::from(pulses_per_pattern) / rate;
        if burst_s > MAX_BURST_S {
            errors.push(InvalidField::new(
                "pulses_per_pattern",
                format!(
                    "{pulses_per_pattern} pulses at {rate} Hz make a {burst_s} s burst per \
                     pattern; at most {MAX_BURST_S} s"
                ),
            ));
        }
    }
    errors
}

/// The checks of a histogram time axis, each naming its request field: `bin_width_ps`,
/// `bins`, `offset_ns`.
pub fn check_time_axis(bin_width_ps: f64, bins: u32, offset_ns: f64) -> Vec<InvalidField> {
    let mut errors = Vec::new();
    if !in_range(bin_width_ps, MIN_BIN_WIDTH_PS, MAX_BIN_WIDTH_PS) {
        errors.push(InvalidField::new(
            "bin_width_ps",
            format!("must be in {MIN_BIN_WIDTH_PS} ..= {MAX_BIN_WIDTH_PS} ps, got {bin_width_ps}"),
        ));
    }
    if !(1..=BinSettings::MAX_BINS).contains(&bins) {
        errors.push(InvalidField::new(
            "bins",
            format!("must be in 1 ..= {}, got {bins}", BinSettings::MAX_BINS),
        ));
    }
    if !in_range(offset_ns, 0.0, MAX_OFFSET_NS) {
        errors.push(InvalidField::new(
            "offset_ns",
            format!("must be in 0 ..= {MAX_OFFSET_NS} ns, got {offset_ns}"),
        ));
    }
    if errors.is_empty() {
        // What the detectors check themselves, so nothing passes here that they refuse.
        let settings = BinSettings {
            bin_width_s: bin_width_ps * 1e-12,
            bins,
            offset_s: offset_ns * 1e-9,
        };
        if let Err(e) = settings.validate() {
            errors.push(InvalidField::new("bins", e.to_string()));
        }
    }
    errors
}

fn default_sampling_ratio() -> f64 {
    0.5
}
fn default_seed() -> u64 {
    1
}
fn default_pulses() -> u32 {
    1
}
fn default_rate() -> f64 {
    super::DEFAULT_REPETITION_RATE_HZ
}
fn default_bin_count() -> u32 {
    super::DEFAULT_BINS
}
fn default_bin_width_ps() -> f64 {
    super::DEFAULT_BIN_WIDTH_S * 1e12
}
fn default_image_size() -> usize {
    super::DEFAULT_IMAGE_SIZE
}

/// A field of a request that is wrong, and why (the daemon answers these as problem+json
/// `errors`; the command line prints the first).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InvalidField {
    /// The field, dotted for nested ones (`layout.rings`, `inject[2]`).
    pub field: String,
    /// What is wrong with it.
    pub message: String,
}

impl InvalidField {
    /// An invalid `field`.
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            message: message.into(),
        }
    }
}

impl From<InvalidField> for Error {
    fn from(f: InvalidField) -> Self {
        Error::Invalid {
            field: f.field,
            message: f.message,
        }
    }
}

/// The upper bounds a run is checked against before anything moves. The command line's
/// `simulate` has no laser limits; the daemon and `acquire` take theirs from the config.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunLimits {
    /// Highest pulse repetition rate, Hz.
    pub max_repetition_rate_hz: f64,
    /// Most laser pulses per DMD pattern, if limited (config `laser.max_pulses_per_pattern`).
    pub max_pulses_per_pattern: Option<u32>,
    /// Highest energy per pulse, J, if limited (config `laser.max_pulse_energy_j`).
    pub max_pulse_energy_j: Option<f64>,
    /// Most cells of a layout, if limited (config `layouts.max_cells`).
    pub max_cells: Option<u32>,
}

impl Default for RunLimits {
    fn default() -> Self {
        Self {
            max_repetition_rate_hz: MAX_REPETITION_RATE_HZ,
            max_pulses_per_pattern: None,
            max_pulse_energy_j: None,
            max_cells: None,
        }
    }
}

/// A layout the request parser can stand in for a missing or unreadable one, so that the other
/// fields are still checked and every error is reported in one answer.
fn placeholder_layout() -> serde_json::Value {
    serde_json::json!({"kind": "cartesian", "cols": 8, "rows": 8})
}

/// A request read from JSON as far as it could be: the fields that did not deserialise are
/// reported in `errors` and hold their defaults in `request`.
#[derive(Debug, Clone)]
pub struct ParsedRunRequest {
    /// The request, with defaults where a field was missing or invalid.
    pub request: RunRequest,
    /// Fields that did not deserialise (unknown fields, wrong types, unknown names).
    pub errors: Vec<InvalidField>,
    /// Whether `layout` is the caller's (false: missing or invalid, a placeholder stands in
    /// and the layout checks are skipped).
    pub layout_given: bool,
}

impl RunRequest {
    /// A request for `layout` with every other field at its default.
    pub fn new(layout: LayoutSpec) -> Self {
        Self {
            layout,
            sampling_ratio: default_sampling_ratio(),
            seed: default_seed(),
            patterns: PatternFamily::default(),
            method: Method::default(),
            pulses_per_pattern: default_pulses(),
            repetition_rate_hz: default_rate(),
            pulse_energy_j: None,
            bins: default_bin_count(),
            bin_width_ps: default_bin_width_ps(),
            offset_ns: 0.0,
            image_size: default_image_size(),
            inject: Vec::new(),
            true_instrument: None,
            calibration: None,
        }
    }

    /// Deserialises a request body, reporting every field that does not deserialise (not just
    /// the first, as serde alone would): the object is read whole, and if that fails each field
    /// is read on its own against the defaults to find which ones are wrong.
    pub fn from_json(value: &serde_json::Value) -> ParsedRunRequest {
        let Some(obj) = value.as_object() else {
            return ParsedRunRequest {
                request: RunRequest::new(LayoutSpec::cartesian(8, 8, 25.0)),
                errors: vec![InvalidField::new("", "the body must be a JSON object")],
                layout_given: false,
            };
        };
        if let Ok(request) = serde_json::from_value::<RunRequest>(value.clone()) {
            return ParsedRunRequest {
                request,
                errors: Vec::new(),
                layout_given: true,
            };
        }
        let mut errors = Vec::new();
        let mut good = serde_json::Map::new();
        for (key, v) in obj {
            let mut probe = serde_json::Map::new();
            if key != "layout" {
                probe.insert("layout".into(), placeholder_layout());
            }
            probe.insert(key.clone(), v.clone());
            match serde_json::from_value::<RunRequest>(serde_json::Value::Object(probe)) {
                Ok(_) => {
                    good.insert(key.clone(), v.clone());
                }
                Err(e) => errors.push(InvalidField::new(key.as_str(), e.to_string())),
            }
        }
        let layout_given = good.contains_key("layout");
        if !obj.contains_key("layout") {
            errors.push(InvalidField::new(
                "layout",
                "required, e.g. {\"kind\": \"retina\", \"rings\": 8, \"sectors\": 40, \"max_radius_mm\": 25}",
            ));
        }
        if !layout_given {
            good.insert("layout".into(), placeholder_layout());
        }
        let request = serde_json::from_value(serde_json::Value::Object(good))
            .unwrap_or_else(|_| RunRequest::new(LayoutSpec::cartesian(8, 8, 25.0)));
        ParsedRunRequest {
            request,
            errors,
            layout_given,
        }
    }

    /// The histogram time axis the request asks for.
    pub fn bin_settings(&self) -> BinSettings {
        BinSettings {
            bin_width_s: self.bin_width_ps * 1e-12,
            bins: self.bins,
            offset_s: self.offset_ns * 1e-9,
        }
    }

    /// The injected faults, parsed, and checked against the backend they act on.
    pub fn faults(
        &self,
        backend: Backend,
    ) -> std::result::Result<Vec<Injection>, Vec<InvalidField>> {
        let mut errors = Vec::new();
        let mut faults = Vec::new();
        for (i, f) in self.inject.iter().enumerate() {
            match f.parse::<Injection>() {
                Ok(inj) => faults.push(inj),
                Err(e) => errors.push(InvalidField::new(format!("inject[{i}]"), e.to_string())),
            }
        }
        for f in &faults {
            let needs = if f.fault.acts_on_simulated_devices() {
                Backend::Sim
            } else {
                Backend::Emulated
            };
            if needs != backend {
                errors.push(InvalidField::new(
                    "inject",
                    format!(
                        "{f} needs the {0} backend (`--backend {0}`, config `backend = \"{0}\"`); \
                         this run is on the {1} backend",
                        needs.as_str(),
                        backend.as_str()
                    ),
                ));
                break;
            }
        }
        if errors.is_empty() {
            Ok(faults)
        } else {
            Err(errors)
        }
    }

    /// Every check of the request's values that needs no layout: ranges, the limits, the time
    /// axis. `skip` names fields that already failed to deserialise (not reported twice).
    pub fn check_values(&self, limits: &RunLimits, skip: &[&str]) -> Vec<InvalidField> {
        let mut errors = Vec::new();
        if !in_range(self.sampling_ratio, f64::MIN_POSITIVE, MAX_PATTERNS as f64) {
            errors.push(InvalidField::new(
                "sampling_ratio",
                format!(
                    "must be a positive number of patterns per cell (at most {MAX_PATTERNS}), got {}",
                    self.sampling_ratio
                ),
            ));
        }
        if self.pulses_per_pattern == 0 {
            errors.push(InvalidField::new(
                "pulses_per_pattern",
                "must be at least 1",
            ));
        } else if let Some(max) = limits.max_pulses_per_pattern {
            if self.pulses_per_pattern > max {
                errors.push(InvalidField::new(
                    "pulses_per_pattern",
                    format!(
                        "{} exceeds the limit laser.max_pulses_per_pattern = {max}",
                        self.pulses_per_pattern
                    ),
                ));
            }
        }
        errors.extend(check_pulse_train(
            self.repetition_rate_hz,
            self.pulses_per_pattern,
            limits,
        ));
        if let Some(e) = self.pulse_energy_j {
            if !in_range(e, MIN_PULSE_ENERGY_J, f64::MAX) {
                errors.push(InvalidField::new(
                    "pulse_energy_j",
                    format!(
                        "must be a positive energy of at least {MIN_PULSE_ENERGY_J} J, got {e}"
                    ),
                ));
            }
        }
        if !(8..=1024).contains(&self.image_size) {
            errors.push(InvalidField::new(
                "image_size",
                format!("must be in 8..=1024, got {}", self.image_size),
            ));
        }
        errors.extend(check_time_axis(
            self.bin_width_ps,
            self.bins,
            self.offset_ns,
        ));
        errors.retain(|e| !skip.contains(&e.field.as_str()));
        errors
    }

    /// The number of patterns the request asks of a layout with `cells` cells.
    pub fn pattern_count(&self, cells: usize) -> std::result::Result<usize, InvalidField> {
        let m = (self.sampling_ratio * cells as f64).round().max(1.0);
        if m.is_nan() || m > MAX_PATTERNS as f64 {
            return Err(InvalidField::new(
                "sampling_ratio",
                format!(
                    "{} x {cells} cells asks for {m} patterns; at most {MAX_PATTERNS}",
                    self.sampling_ratio
                ),
            ));
        }
        Ok(m as usize)
    }

    /// Builds the layout and checks it against the cell limit.
    pub fn build_layout(&self, limits: &RunLimits) -> std::result::Result<Layout, InvalidField> {
        let built = self
            .layout
            .build()
            .map_err(|e| InvalidField::new(format!("layout.{}", e.parameter), e.message))?;
        if let Some(max) = limits.max_cells {
            if built.len() as u64 > u64::from(max) {
                return Err(InvalidField::new(
                    "layout",
                    format!(
                        "{} cells exceed the limit layouts.max_cells = {max}",
                        built.len()
                    ),
                ));
            }
        }
        Ok(built)
    }
}

/// The pulse energy a run will use, checked against the laser limit: the request's declaration
/// if it has one, else the energy of the instrument's laser. On hardware the instrument is the
/// configured one, so a request that declares nothing is still checked against what the rig's
/// laser is said to deliver.
pub fn checked_pulse_energy(
    instrument: &Instrument,
    requested: Option<f64>,
    limits: &RunLimits,
) -> std::result::Result<f64, InvalidField> {
    let e = requested.unwrap_or(instrument.laser.pulse_energy_j);
    let field = if requested.is_some() {
        "pulse_energy_j"
    } else {
        "instrument.laser.pulse_energy_j"
    };
    if !in_range(e, MIN_PULSE_ENERGY_J, f64::MAX) {
        return Err(InvalidField::new(
            field,
            format!("must be a positive energy of at least {MIN_PULSE_ENERGY_J} J, got {e}"),
        ));
    }
    if let Some(max) = limits.max_pulse_energy_j {
        if e > max {
            return Err(InvalidField::new(
                field,
                format!("{e} J exceeds the limit laser.max_pulse_energy_j = {max} J"),
            ));
        }
    }
    Ok(e)
}

/// A whole run on a simulated rig, as `r3dcgi simulate` asks for it: the run itself, the scene
/// the simulated devices see, how they are reached, and the folder to write.
#[derive(Debug, Clone)]
pub struct SimulateRequest {
    /// The run.
    pub run: RunRequest,
    /// Built-in scene name or scene file.
    pub scene: String,
    /// Timing of the simulated devices.
    pub timing: SimTiming,
    /// Which device backend the simulated scene is measured through (`sim` or `emulated`).
    pub backend: Backend,
    /// Output folder.
    pub out: PathBuf,
}

/// Which devices measure a run (the config's `backend`, `simulate --backend`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// The simulated devices call the physics directly.
    #[default]
    Sim,
    /// The real drivers talk, byte for byte, to emulators of the D4100 (USB), the BNC 575
    /// (serial, on a pseudo-terminal) and the histogram-frame detector (serial, on a
    /// pseudo-terminal).
    Emulated,
    /// The real drivers on the real devices named in the config's `[devices]`; no scene, no
    /// truth.
    Hardware,
}

impl Backend {
    /// The name used in specs and summaries.
    pub fn as_str(self) -> &'static str {
        match self {
            Backend::Sim => "sim",
            Backend::Emulated => "emulated",
            Backend::Hardware => "hardware",
        }
    }
}

/// Derives the detector-noise seed from the pattern seed, so one `--seed` repeats a whole run
/// while patterns and noise stay independent streams.
pub fn noise_seed(seed: u64) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xD1B5_4A32_D192_ED03
}

/// What a run is measured with, beyond its request.
#[derive(Debug, Clone)]
pub struct RunSetup {
    /// Which devices measure it.
    pub backend: Backend,
    /// The simulated backends: the scene the devices see. Hardware: [`no_scene`].
    pub scene: Scene,
    /// The nominal instrument, if the rig has one configured (the daemon's `[instrument]`);
    /// `None`: the scene's instrument sections, else the default instrument.
    pub instrument: Option<Instrument>,
    /// Timing of the simulated devices (recorded, unused on hardware).
    pub timing: SimTiming,
    /// The limits the request is checked against.
    pub limits: RunLimits,
}

impl RunSetup {
    /// The instrument the run's reconstruction assumes (before the request's pulse energy).
    pub fn nominal_instrument(&self) -> Instrument {
        self.instrument
            .or(self.scene.instrument)
            .unwrap_or_default()
    }
}

/// The scene of a hardware run: no targets (nothing in front of a real rig is known, so there
/// is no truth to compare with) and no instrument sections.
pub fn no_scene() -> Scene {
    Scene {
        name: String::new(),
        targets: Vec::new(),
        instrument: None,
    }
}

/// A run made ready to acquire: validated, resolved, with the spec it will be recorded under.
#[derive(Debug)]
pub struct PreparedRun {
    /// What `spec.json` will hold (the device descriptions are added once the rig is open).
    pub spec: RunSpec,
    /// Which devices measure it.
    pub backend: Backend,
    /// The built layout.
    pub layout: Layout,
    /// The scene: its targets (simulated backends; none on hardware).
    pub scene: Scene,
    /// Faults injected into the simulated or emulated devices.
    pub faults: Vec<Injection>,
    /// The nominal instrument's response: what the reconstruction assumes.
    pub nominal: NominalResponse,
    /// The true instrument of a simulated rig (what the forward model is built with); `None` on
    /// hardware.
    pub true_instrument: Option<Instrument>,
    /// What the engine acquires.
    pub plan: AcquisitionPlan,
    /// A measured calibration, when the run uses one (see [`PreparedRun::use_calibration`]).
    pub calibration: Option<std::sync::Arc<crate::calibration::Calibration>>,
}

impl PreparedRun {
    /// What this run's reconstruction knows about the instrument: the calibration when there is
    /// one, else the nominal instrument.
    pub fn response(&self) -> &dyn InstrumentResponse {
        match &self.calibration {
            Some(c) => c.as_ref(),
            None => &self.nominal,
        }
    }

    /// Makes the run use `calibration` (checked for the layout and age by the caller, which
    /// passes the warnings to record), expressed on the run's time axis and exposure, and names
    /// it in the spec.
    pub fn use_calibration(
        &mut self,
        calibration: &crate::calibration::Calibration,
        warnings: Vec<String>,
    ) {
        let matched = calibration.for_run(self.plan.bins, self.plan.pulser.pulses_per_trigger);
        self.spec.calibration = Some(matched.usage(warnings));
        self.calibration = Some(std::sync::Arc::new(matched));
    }

    /// Resolves which calibration this run uses and makes it use it: `requested` (the
    /// request's `calibration`: an id in `store` or a folder; [`NO_CALIBRATION`] for none), else
    /// the configured default, else the newest calibration of the run's layout in `store`, else
    /// none (nominal). One of another layout, or stale under [`StalePolicy::Refuse`], is an
    /// invalid `calibration` naming why.
    ///
    /// [`StalePolicy::Refuse`]: crate::calibration::StalePolicy::Refuse
    pub fn apply_calibration(
        &mut self,
        requested: Option<&str>,
        config: &CalibrationConfig,
        store: Option<&std::path::Path>,
        now_unix_s: f64,
    ) -> std::result::Result<(), InvalidField> {
        if requested == Some(NO_CALIBRATION) {
            return Ok(());
        }
        let chosen =
            choose_for_run(requested, config, store, &self.layout, now_unix_s).map_err(|e| {
                let origin = match (requested, &config.default) {
                    (None, Some(d)) => format!("the configured [calibration] default `{d}`: "),
                    (None, None) => "the latest calibration of this layout: ".to_owned(),
                    _ => String::new(),
                };
                InvalidField::new(
                    "calibration",
                    format!(
                        "{origin}{e} (`\"calibration\": \"{NO_CALIBRATION}\"` runs without one)"
                    ),
                )
            })?;
        if let Some((cal, warnings)) = chosen {
            self.use_calibration(&cal, warnings);
        }
        Ok(())
    }
}

/// Validates `req` against `scene` and resolves everything a simulated run needs.
pub fn prepare(req: &SimulateRequest, scene: Scene) -> Result<PreparedRun> {
    let layout = req.run.build_layout(&RunLimits::default())?;
    prepare_built(req, scene, layout)
}

/// [`prepare`] with the layout already built from `req.run.layout` (building one takes tens of
/// milliseconds; callers that built it to check it need not build it twice).
pub fn prepare_built(req: &SimulateRequest, scene: Scene, layout: Layout) -> Result<PreparedRun> {
    let setup = RunSetup {
        backend: req.backend,
        scene,
        instrument: None,
        timing: req.timing,
        limits: RunLimits::default(),
    };
    let mut prepared =
        prepare_run(&req.run, setup, layout).map_err(|mut errors| Error::from(errors.remove(0)))?;
    // The command line has no store and no configured default: a calibration is used only
    // when the request names one (a folder).
    prepared.apply_calibration(
        req.run.calibration.as_deref(),
        &CalibrationConfig::default(),
        None,
        crate::storage::now_unix_s(),
    )?;
    Ok(prepared)
}

/// Checks `req` for the rig of `setup` and resolves everything the run needs; every invalid
/// field is reported (the first of them is never empty).
pub fn prepare_run(
    req: &RunRequest,
    setup: RunSetup,
    layout: Layout,
) -> std::result::Result<PreparedRun, Vec<InvalidField>> {
    let mut errors = req.check_values(&setup.limits, &[]);
    let faults = req.faults(setup.backend).unwrap_or_else(|mut e| {
        errors.append(&mut e);
        Vec::new()
    });
    let m = req.pattern_count(layout.len()).unwrap_or_else(|e| {
        errors.push(e);
        0
    });
    let hardware = setup.backend == Backend::Hardware;
    // The nominal instrument is what the reconstruction assumes and the laser the limits are
    // checked on; the true one is what a simulated rig really is: the request's, else (when the
    // nominal one comes from the setup, i.e. the daemon's config) the scene file's sections,
    // else the nominal one.
    let mut nominal = setup.nominal_instrument();
    let scene = setup.scene;
    let mut true_instrument = req
        .true_instrument
        .or(setup.instrument.and(scene.instrument))
        .unwrap_or(nominal);
    match checked_pulse_energy(&nominal, req.pulse_energy_j, &setup.limits) {
        Ok(e) => {
            nominal.laser.pulse_energy_j = e;
            // The declared energy is what the laser fires, unless the request says what the
            // simulated rig really is.
            if req.true_instrument.is_none() {
                true_instrument.laser.pulse_energy_j = e;
            }
        }
        Err(e) => errors.push(e),
    }
    if hardware && req.true_instrument.is_some() {
        errors.push(InvalidField::new(
            "true_instrument",
            "only a simulated rig (backend sim or emulated) has a true instrument to set; on hardware the rig is the truth",
        ));
    }
    let true_instrument = (!hardware).then_some(true_instrument);
    if !errors.is_empty() {
        return Err(errors);
    }
    let bins = req.bin_settings();
    let pulser = PulserSettings {
        pulses_per_trigger: req.pulses_per_pattern,
        period_s: 1.0 / req.repetition_rate_hz,
        ..default_pulser()
    };
    let spec = RunSpec {
        r3dcgi_version: env!("CARGO_PKG_VERSION").into(),
        backend: setup.backend.as_str().into(),
        // A hardware run measures whatever is in front of the rig: there is no scene to name.
        scene_name: if hardware {
            String::new()
        } else {
            scene.name.clone()
        },
        scene: (!hardware).then(|| scene.to_json()),
        instrument: Some(nominal),
        true_instrument,
        layout: layout.resolved_spec(),
        sampling_ratio: req.sampling_ratio,
        patterns: m,
        pattern_family: req.patterns,
        seed: req.seed,
        noise_seed: noise_seed(req.seed),
        method: req.method,
        pulses_per_pattern: req.pulses_per_pattern,
        pulser,
        bins,
        image_size: req.image_size,
        timing: setup.timing,
        devices: serde_json::Value::Null,
        injected_faults: faults.iter().map(ToString::to_string).collect(),
        daemon: None,
        calibration: None,
    };
    let plan = AcquisitionPlan {
        patterns: m,
        seed: req.seed,
        family: req.patterns,
        pulser,
        bins,
        laser: crate::acquire::LaserUse::Emit,
    };
    Ok(PreparedRun {
        spec,
        backend: setup.backend,
        layout,
        scene,
        faults,
        nominal: NominalResponse::new(nominal),
        true_instrument,
        plan,
        calibration: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use r3dcgi_drivers::pulser_serial::protocol::{
        Dialect, Edge, PulserSetup, TriggerSource as WireTrigger,
    };
    use serde_json::{json, Value};
    use std::sync::OnceLock;

    /// Every numeric field of a run request.
    const NUMERIC_FIELDS: [&str; 9] = [
        "sampling_ratio",
        "seed",
        "pulses_per_pattern",
        "repetition_rate_hz",
        "pulse_energy_j",
        "bins",
        "bin_width_ps",
        "offset_ns",
        "image_size",
    ];

    /// The daemon's default limits (`[laser]`, `[layouts]`), with the fastest rate any pulser
    /// here is asked for.
    fn limits() -> RunLimits {
        RunLimits {
            max_repetition_rate_hz: crate::run::MAX_REPETITION_RATE_HZ,
            max_pulses_per_pattern: Some(10_000),
            max_pulse_energy_j: Some(1e-6),
            max_cells: Some(16_384),
        }
    }

    fn layout() -> Layout {
        static BUILT: OnceLock<Layout> = OnceLock::new();
        BUILT
            .get_or_init(|| {
                LayoutSpec::cartesian(8, 8, 25.0)
                    .build()
                    .expect("an 8 x 8 layout")
            })
            .clone()
    }

    fn setup() -> RunSetup {
        RunSetup {
            backend: Backend::Emulated,
            scene: no_scene(),
            instrument: Some(Instrument::default()),
            timing: SimTiming::Fast,
            limits: limits(),
        }
    }

    /// Validation as the daemon does it: parse, then prepare (which checks every value).
    fn validate(body: &Value) -> std::result::Result<PreparedRun, Vec<InvalidField>> {
        let parsed = RunRequest::from_json(body);
        if !parsed.errors.is_empty() {
            return Err(parsed.errors);
        }
        prepare_run(&parsed.request, setup(), layout())
    }

    /// What both serial pulsers' drivers would do with the settings before the first byte is
    /// sent: the settings' own check, the driver's bound on a burst, and each dialect's encoding
    /// (which refuses times beyond what it writes), plus the period range both units hold
    /// (100 ns ..= 1000 s, see [`MIN_REPETITION_RATE_HZ`]).
    fn pulser_accepts(s: &PulserSettings) -> std::result::Result<(), String> {
        s.validate().map_err(|e| e.to_string())?;
        let burst = s.period_s * f64::from(s.pulses_per_trigger);
        if !(burst.is_finite() && burst <= MAX_BURST_S) {
            return Err(format!("a {burst} s burst"));
        }
        if !(100e-9..=1000.0).contains(&s.period_s) {
            return Err(format!("a period of {} s", s.period_s));
        }
        let setup = PulserSetup {
            period_s: s.period_s,
            width_s: s.width_s,
            delay_s: s.delay_s,
            pulses_per_trigger: s.pulses_per_trigger,
            trigger: WireTrigger::Software,
            external_edge: Edge::Rising,
            trigger_level_v: None,
        };
        for dialect in [Dialect::Bnc575 { echo: false }, Dialect::Dg645] {
            dialect
                .configure_commands(&setup)
                .map_err(|e| format!("{dialect:?}: {e}"))?;
        }
        Ok(())
    }

    /// JSON numbers of every kind: any finite double (subnormals included), integers of
    /// either sign, and the edges of the ranges.
    fn json_number() -> impl Strategy<Value = Value> {
        let edges = [
            5e-324,
            -5e-324,
            f64::MIN_POSITIVE,
            -0.0,
            0.0,
            1e-3,
            9.999e-4,
            1e7,
            1.0000001e7,
            1e-19,
            0.99,
            1e9,
            1.0000001e9,
            3600.0,
            f64::MAX,
        ];
        prop_oneof![
            any::<f64>().prop_filter_map("JSON has no NaN or infinity", |v| {
                serde_json::Number::from_f64(v).map(Value::Number)
            }),
            (-1e12f64..1e12).prop_map(Value::from),
            any::<i64>().prop_map(Value::from),
            any::<u64>().prop_map(Value::from),
            (0u64..100_000).prop_map(Value::from),
            proptest::sample::select(edges.to_vec()).prop_map(Value::from),
        ]
    }

    #[test]
    fn a_repetition_rate_whose_period_no_pulser_holds_is_refused_by_name() {
        let layout = json!({"kind": "cartesian", "cols": 8, "rows": 8});
        for rate in [5e-324, 1e-300, 9e-4, 0.0, -1.0] {
            let errors =
                validate(&json!({"layout": layout, "repetition_rate_hz": rate})).expect_err("slow");
            assert_eq!(errors[0].field, "repetition_rate_hz", "{rate}: {errors:?}");
        }
        let slow = validate(&json!({"layout": layout, "repetition_rate_hz": 1e-3}))
            .expect("the slowest rate");
        pulser_accepts(&slow.plan.pulser).expect("a 1000 s period");
        // 10,000 pulses at 1 Hz is a 10,000 s burst, beyond what the driver waits for.
        let errors = validate(
            &json!({"layout": layout, "repetition_rate_hz": 1.0, "pulses_per_pattern": 10_000}),
        )
        .expect_err("long burst");
        assert_eq!(errors[0].field, "pulses_per_pattern", "{errors:?}");
    }

    #[test]
    fn subnormal_negative_and_out_of_range_values_name_their_field() {
        let base = RunRequest::new(LayoutSpec::cartesian(8, 8, 25.0));
        let cases: [(&str, RunRequest); 8] = [
            (
                "sampling_ratio",
                RunRequest {
                    sampling_ratio: 5e-324,
                    ..base.clone()
                },
            ),
            (
                "pulse_energy_j",
                RunRequest {
                    pulse_energy_j: Some(5e-324),
                    ..base.clone()
                },
            ),
            (
                "pulse_energy_j",
                RunRequest {
                    pulse_energy_j: Some(f64::NAN),
                    ..base.clone()
                },
            ),
            (
                "bin_width_ps",
                RunRequest {
                    bin_width_ps: 0.5,
                    ..base.clone()
                },
            ),
            (
                "bin_width_ps",
                RunRequest {
                    bin_width_ps: f64::INFINITY,
                    ..base.clone()
                },
            ),
            (
                "offset_ns",
                RunRequest {
                    offset_ns: -1.0,
                    ..base.clone()
                },
            ),
            (
                "offset_ns",
                RunRequest {
                    offset_ns: 5e-324,
                    ..base.clone()
                },
            ),
            (
                "bins",
                RunRequest {
                    bins: 0,
                    ..base.clone()
                },
            ),
        ];
        for (field, req) in cases {
            let errors = req.check_values(&limits(), &[]);
            assert!(
                errors.iter().any(|e| e.field == field),
                "{field}: {errors:?}"
            );
        }
        assert!(base.check_values(&limits(), &[]).is_empty());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(600))]

        /// Whatever JSON number a numeric field holds, validation either refuses it with an
        /// error naming that field, or the run it prepares is one the pulsers and the detector
        /// accept.
        #[test]
        fn any_number_is_refused_by_name_or_makes_a_run_the_devices_accept(
            field in proptest::sample::select(NUMERIC_FIELDS.to_vec()),
            number in json_number(),
        ) {
            let mut body = json!({"layout": {"kind": "cartesian", "cols": 8, "rows": 8}});
            body[field] = number.clone();
            match validate(&body) {
                Err(errors) => prop_assert!(
                    errors.iter().any(|e| e.field == field),
                    "{field} = {number}: the errors do not name it: {errors:?}"
                ),
                Ok(prepared) => {
                    let pulser = pulser_accepts(&prepared.plan.pulser);
                    prop_assert!(pulser.is_ok(), "{field} = {number}: the pulser refuses {pulser:?}");
                    prop_assert!(prepared.plan.bins.validate().is_ok(), "{field} = {number}");
                    prop_assert!(prepared.plan.bins.bin_width_s >= MIN_BIN_WIDTH_PS * 1e-12);
                    prop_assert!(prepared.plan.bins.offset_s <= MAX_OFFSET_NS * 1e-9);
                    let energy = prepared.nominal.instrument.laser.pulse_energy_j;
                    prop_assert!((MIN_PULSE_ENERGY_J..=1e-6).contains(&energy), "{energy}");
                }
            }
        }

        /// The same with every double, NaN and the infinities included (what a caller building
        /// a request in code, not from JSON, can put in).
        #[test]
        fn any_double_in_a_float_field_is_refused_by_name_or_in_range(
            which in 0usize..5,
            v in prop_oneof![any::<f64>(), Just(f64::NAN), Just(f64::INFINITY), Just(f64::NEG_INFINITY), Just(5e-324)],
        ) {
            let mut req = RunRequest::new(LayoutSpec::cartesian(8, 8, 25.0));
            let field = match which {
                0 => { req.sampling_ratio = v; "sampling_ratio" }
                1 => { req.repetition_rate_hz = v; "repetition_rate_hz" }
                2 => { req.pulse_energy_j = Some(v); "pulse_energy_j" }
                3 => { req.bin_width_ps = v; "bin_width_ps" }
                _ => { req.offset_ns = v; "offset_ns" }
            };
            let errors = req.check_values(&limits(), &[]);
            if errors.is_empty() {
                prop_assert!(v.is_finite() && (v == 0.0 || v.is_normal()), "{field} = {v} passed");
                match prepare_run(&req, setup(), layout()) {
                    Ok(prepared) => prop_assert!(pulser_accepts(&prepared.plan.pulser).is_ok()),
                    Err(errors) => prop_assert!(errors.iter().any(|e| e.field == field), "{errors:?}"),
                }
            } else {
                prop_assert!(errors.iter().any(|e| e.field == field), "{field} = {v}: {errors:?}");
            }
        }
    }
}
