//! The r3dcgi instrument: the laser, the receiver, the detector and the detector's time offset,
//! separate from any scene, plus the nominal optics that turn them into expected photons.
//!
//! On the simulator there are two of these: the *true* instrument that generates the data and
//! the *nominal* one the reconstruction assumes. On a real rig only the nominal one exists (the
//! daemon's `[instrument]`), and a measured calibration corrects what it gets wrong.
//!
//! The JSON form is the scene format's `laser`, `receiver` and `detector` sections plus
//! `laser.center_mm` and a top-level `time_offset_ns`; every field is optional (the defaults are
//! [`Instrument::default`]), and unknown keys or bad values are errors that name the field by
//! its dotted path.

pub mod json;
pub mod optics;

use std::path::Path;

use json::{check_keys, join, short, type_name, wrong_type, FieldError};
use serde_json::{json, Map, Value};

pub use optics::{
    beam_density_per_mm2, beam_radius_mm, gaussian_fraction, lambertian_return, photons_per_pulse,
    round_trip_s, PLANCK_J_S, SPEED_OF_LIGHT_M_S,
};

/// Largest instrument file read, so a wrong path (a data file, a device) is refused quickly.
const MAX_FILE_BYTES: u64 = 1 << 20;

/// Everything that can go wrong while reading an instrument.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum InstrumentError {
    /// The text is not JSON, or not a JSON object.
    #[error("{source_name}: not a valid instrument (JSON): {message}")]
    Parse {
        /// Where the text came from (a file path, `request`, ...).
        source_name: String,
        /// What the parser complained about, with line and column when it knows them.
        message: String,
    },
    /// A key the format does not define: most often a typo that would otherwise be ignored.
    #[error(
        "unknown field `{field}` (an instrument has laser.{{pulse_energy_j, wavelength_m, pulse_sigma_s, waist_mm, center_mm}}, receiver.aperture_diameter_mm, detector.{{efficiency, dark_count_rate_hz, ambient_rate_hz, jitter_sigma_ps, saturation_counts_per_bin}} and time_offset_ns)"
    )]
    UnknownField {
        /// Dotted path of the key, e.g. `detector.gain`.
        field: String,
    },
    /// A value of the wrong type or outside its physically sensible range.
    #[error("invalid value for `{field}`: {message}")]
    InvalidValue {
        /// Dotted path of the value, e.g. `laser.waist_mm`.
        field: String,
        /// What was wrong and what would be accepted (with the unit).
        message: String,
    },
    /// The file could not be read.
    #[error("cannot read instrument file `{path}`: {message}")]
    Io {
        /// The file.
        path: String,
        /// The operating system's reason.
        message: String,
    },
}

impl FieldError for InstrumentError {
    fn unknown_field(field: String) -> Self {
        InstrumentError::UnknownField { field }
    }
    fn invalid_value(field: String, message: String) -> Self {
        InstrumentError::InvalidValue { field, message }
    }
}

impl InstrumentError {
    /// Short stable tag for scripts and logs, independent of the message wording.
    pub fn kind(&self) -> &'static str {
        match self {
            InstrumentError::Parse { .. } => "parse",
            InstrumentError::UnknownField { .. } => "unknown-field",
            InstrumentError::InvalidValue { .. } => "invalid-value",
            InstrumentError::Io { .. } => "io",
        }
    }

    /// The dotted path of the field at fault, when one is.
    pub fn field(&self) -> Option<&str> {
        match self {
            InstrumentError::UnknownField { field }
            | InstrumentError::InvalidValue { field, .. } => Some(field),
            InstrumentError::Parse { .. } | InstrumentError::Io { .. } => None,
        }
    }
}

/// Pulsed source.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Laser {
    /// Energy per pulse, J.
    pub pulse_energy_j: f64,
    /// Wavelength, m (sets the photon energy and the beam's divergence).
    pub wavelength_m: f64,
    /// Gaussian standard deviation of the pulse in time, s.
    pub pulse_sigma_s: f64,
    /// Beam waist (1/e^2 radius) at the target plane, mm.
    pub waist_mm: f64,
    /// Where the beam's centre falls in the target plane, mm (x right, y up; [0, 0] on axis).
    pub center_mm: [f64; 2],
}

impl Default for Laser {
    /// The paper's source: 1 nJ, 1550 nm, 1 ns, 25 mm waist, on axis.
    fn default() -> Self {
        Laser {
            pulse_energy_j: 1e-9,
            wavelength_m: 1550e-9,
            pulse_sigma_s: 1e-9,
            waist_mm: 25.0,
            center_mm: [0.0, 0.0],
        }
    }
}

/// Collection optics; the aperture sets the solid angle of the returned light.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Receiver {
    /// Diameter of the collecting lens, mm.
    pub aperture_diameter_mm: f64,
}

impl Default for Receiver {
    /// A one-inch lens, as in the paper.
    fn default() -> Self {
        Receiver {
            aperture_diameter_mm: 25.4,
        }
    }
}

/// Single-photon detector and timing electronics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detector {
    /// Probability that an arriving photon is counted, in (0, 1].
    pub efficiency: f64,
    /// Counts without any light, Hz.
    pub dark_count_rate_hz: f64,
    /// Counts from background light reaching the detector, Hz.
    pub ambient_rate_hz: f64,
    /// Standard deviation of the timing jitter, ps.
    pub jitter_sigma_ps: f64,
    /// Histogram bins clip at this many counts.
    pub saturation_counts_per_bin: u32,
}

impl Default for Detector {
    /// The paper's single-photon detector figures.
    fn default() -> Self {
        Detector {
            efficiency: 0.2,
            dark_count_rate_hz: 1000.0,
            ambient_rate_hz: 1.0e5,
            jitter_sigma_ps: 50.0,
            saturation_counts_per_bin: 1_000_000,
        }
    }
}

/// The whole instrument: what turns a reflectivity at a distance into detected photons and a
/// detector time.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Instrument {
    /// The source.
    pub laser: Laser,
    /// The collection optics.
    pub receiver: Receiver,
    /// The photon counter.
    pub detector: Detector,
    /// Delay of the detector's time zero, s: a return from distance `L` is time-stamped at
    /// `2 L / c + time_offset_s` (cables, trigger latency).
    pub time_offset_s: f64,
}

/// Keys of the `laser` section.
const LASER_KEYS: [&str; 5] = [
    "pulse_energy_j",
    "wavelength_m",
    "pulse_sigma_s",
    "waist_mm",
    "center_mm",
];
/// Keys of the `detector` section.
const DETECTOR_KEYS: [&str; 5] = [
    "efficiency",
    "dark_count_rate_hz",
    "ambient_rate_hz",
    "jitter_sigma_ps",
    "saturation_counts_per_bin",
];
/// Keys of the `receiver` section.
const RECEIVER_KEYS: [&str; 1] = ["aperture_diameter_mm"];
/// Keys of an instrument document's top level.
pub const TOP_LEVEL_KEYS: [&str; 4] = ["laser", "receiver", "detector", "time_offset_ns"];

impl Instrument {
    /// Parses the JSON form; `source` names where the text came from, for the error message.
    pub fn from_json_str(text: &str, source: &str) -> Result<Instrument, InstrumentError> {
        let value: Value = serde_json::from_str(text).map_err(|e| InstrumentError::Parse {
            source_name: source.to_string(),
            message: e.to_string(),
        })?;
        let Value::Object(map) = &value else {
            return Err(InstrumentError::Parse {
                source_name: source.to_string(),
                message: format!("expected a JSON object, found {}", type_name(&value)),
            });
        };
        check_keys(map, "", &TOP_LEVEL_KEYS)?;
        Instrument::from_sections(map)
    }

    /// Parses an already decoded JSON value (a request's `true_instrument`, a config section).
    pub fn from_json_value(value: &Value) -> Result<Instrument, InstrumentError> {
        let Value::Object(map) = value else {
            return Err(wrong_type("instrument", "an object", value));
        };
        check_keys(map, "", &TOP_LEVEL_KEYS)?;
        Instrument::from_sections(map)
    }

    /// Reads the instrument sections of a larger object (a scene file's top level): `laser`,
    /// `receiver`, `detector` and `time_offset_ns`, ignoring every other key (the caller checks
    /// those).
    pub fn from_sections(map: &Map<String, Value>) -> Result<Instrument, InstrumentError> {
        let time_offset_ns = match map.get("time_offset_ns") {
            None => 0.0,
            Some(v) => number_in(v, "time_offset_ns", TIME_OFFSET_NS)?,
        };
        Ok(Instrument {
            laser: parse_laser(map.get("laser"))?,
            receiver: parse_receiver(map.get("receiver"))?,
            detector: parse_detector(map.get("detector"))?,
            time_offset_s: time_offset_ns * 1e-9,
        })
    }

    /// Reads an instrument file (JSON).
    pub fn from_file(path: &Path) -> Result<Instrument, InstrumentError> {
        let io = |message: String| InstrumentError::Io {
            path: path.display().to_string(),
            message,
        };
        let meta = std::fs::metadata(path).map_err(|e| io(e.to_string()))?;
        if meta.len() > MAX_FILE_BYTES {
            return Err(io(format!(
                "{} bytes; an instrument file is at most {MAX_FILE_BYTES} bytes",
                meta.len()
            )));
        }
        let text = std::fs::read_to_string(path).map_err(|e| io(e.to_string()))?;
        Instrument::from_json_str(&text, &path.display().to_string())
    }

    /// The JSON form with every field explicit (what spec.json records).
    pub fn to_json(&self) -> Value {
        let mut v = self.sections_json();
        if let Value::Object(m) = &mut v {
            m.insert("time_offset_ns".into(), json!(self.time_offset_s * 1e9));
        }
        v
    }

    /// The `laser`, `receiver` and `detector` sections alone, as a scene file writes them.
    pub fn sections_json(&self) -> Value {
        let l = &self.laser;
        let d = &self.detector;
        json!({
            "laser": {
                "pulse_energy_j": l.pulse_energy_j,
                "wavelength_m": l.wavelength_m,
                "pulse_sigma_s": l.pulse_sigma_s,
                "waist_mm": l.waist_mm,
                "center_mm": l.center_mm,
            },
            "receiver": {"aperture_diameter_mm": self.receiver.aperture_diameter_mm},
            "detector": {
                "efficiency": d.efficiency,
                "dark_count_rate_hz": d.dark_count_rate_hz,
                "ambient_rate_hz": d.ambient_rate_hz,
                "jitter_sigma_ps": d.jitter_sigma_ps,
                "saturation_counts_per_bin": d.saturation_counts_per_bin,
            },
        })
    }

    /// Checks an instrument built in code against the same ranges the parser applies.
    pub fn validate(&self) -> Result<(), InstrumentError> {
        Instrument::from_json_value(&self.to_json()).map(|_| ())
    }

    /// Standard deviation of a return in time, s: the pulse and the detector's timing jitter,
    /// both Gaussian, add in quadrature.
    pub fn return_sigma_s(&self) -> f64 {
        let jitter_s = self.detector.jitter_sigma_ps * 1e-12;
        (self.laser.pulse_sigma_s.powi(2) + jitter_s * jitter_s).sqrt()
    }

    /// Beam radius at `distance_m`, mm.
    pub fn beam_radius_mm(&self, distance_m: f64) -> f64 {
        beam_radius_mm(self.laser.waist_mm, self.laser.wavelength_m, distance_m)
    }

    /// Detected photons per pulse per unit reflectivity and per mm^2 of lit target at the
    /// target-plane point (`x_mm`, `y_mm`) at `distance_m`, with the beam centred at
    /// `laser.center_mm`: the flat-field factor a reconstruction divides by.
    pub fn detected_per_mm2(&self, x_mm: f64, y_mm: f64, distance_m: f64) -> f64 {
        let [cx, cy] = self.laser.center_mm;
        self.peak_detected_per_mm2(distance_m)
            * (-2.0 * ((x_mm - cx).powi(2) + (y_mm - cy).powi(2))
                / self.beam_radius_mm(distance_m).powi(2))
            .exp()
    }

    /// [`Instrument::detected_per_mm2`] at the beam's centre, where it peaks.
    pub fn peak_detected_per_mm2(&self, distance_m: f64) -> f64 {
        let w = self.beam_radius_mm(distance_m);
        photons_per_pulse(self.laser.pulse_energy_j, self.laser.wavelength_m)
            * beam_density_per_mm2(0.0, w)
            * lambertian_return(self.receiver.aperture_diameter_mm, distance_m)
            * self.detector.efficiency
    }

    /// Detector time of a return from `distance_m`, s.
    pub fn return_time_s(&self, distance_m: f64) -> f64 {
        round_trip_s(distance_m) + self.time_offset_s
    }

    /// Dark plus ambient counts, Hz: the floor every bin sees whatever the DMD shows.
    pub fn background_rate_hz(&self) -> f64 {
        self.detector.dark_count_rate_hz + self.detector.ambient_rate_hz
    }
}

impl serde::Serialize for Instrument {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        self.to_json().serialize(serializer)
    }
}

impl<'de> serde::Deserialize<'de> for Instrument {
    /// Through the JSON form's own checks, so a request body or a TOML section is held to the
    /// same ranges and the same field names as a file.
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let value = Value::deserialize(deserializer)?;
        Instrument::from_json_value(&value).map_err(serde::de::Error::custom)
    }
}

/// Accepted range of a number, rendered into the error message with its unit.
#[derive(Clone, Copy)]
struct Range {
    lo: f64,
    hi: f64,
    /// Whether `lo` itself is excluded (a positive quantity).
    open_low: bool,
    unit: &'static str,
}

impl Range {
    const fn positive(hi: f64, unit: &'static str) -> Range {
        Range {
            lo: 0.0,
            hi,
            open_low: true,
            unit,
        }
    }

    const fn closed(lo: f64, hi: f64, unit: &'static str) -> Range {
        Range {
            lo,
            hi,
            open_low: false,
            unit,
        }
    }

    fn contains(self, v: f64) -> bool {
        v.is_finite()
            && v <= self.hi
            && if self.open_low {
                v > self.lo
            } else {
                v >= self.lo
            }
    }

    fn describe(self) -> String {
        let open = if self.open_low { "(" } else { "[" };
        let unit = if self.unit.is_empty() {
            String::new()
        } else {
            format!(" {}", self.unit)
        };
        format!(
            "must be in {open}{}, {}]{unit}",
            short(self.lo),
            short(self.hi)
        )
    }
}

const PULSE_ENERGY_J: Range = Range::positive(1.0, "J");
const WAVELENGTH_M: Range = Range::closed(1e-7, 1e-4, "m");
const PULSE_SIGMA_S: Range = Range::positive(1e-6, "s");
const LENGTH_MM: Range = Range::positive(1e4, "mm");
const CENTER_MM: Range = Range::closed(-1e4, 1e4, "mm");
const EFFICIENCY: Range = Range::positive(1.0, "");
const RATE_HZ: Range = Range::closed(0.0, 1e12, "Hz");
const JITTER_PS: Range = Range::closed(0.0, 1e6, "ps");
/// One millisecond either way: far beyond any cable or trigger delay, short of nonsense.
const TIME_OFFSET_NS: Range = Range::closed(-1e6, 1e6, "ns");

impl Range {
    /// This range as JSON Schema keywords of a number.
    fn schema(self, description: &str) -> Value {
        let low = if self.open_low {
            "exclusiveMinimum"
        } else {
            "minimum"
        };
        json!({"type": "number", low: self.lo, "maximum": self.hi, "description": description})
    }
}

/// The JSON Schema (2020-12, as OpenAPI 3.1 uses it) of the JSON form
/// [`Instrument::from_json_value`] reads, built from the same key lists and ranges the parser
/// checks, so the two cannot disagree: every section and key optional, no other key, and each
/// number within its range.
pub fn json_schema() -> Value {
    let section = |properties: Value, description: &str| {
        json!({
            "type": "object",
            "additionalProperties": false,
            "properties": properties,
            "description": description,
        })
    };
    let laser = section(
        json!({
            LASER_KEYS[0]: PULSE_ENERGY_J.schema("Energy per pulse, J"),
            LASER_KEYS[1]: WAVELENGTH_M.schema("Wavelength, m"),
            LASER_KEYS[2]: PULSE_SIGMA_S.schema("Gaussian standard deviation of the pulse, s"),
            LASER_KEYS[3]: LENGTH_MM.schema("Beam waist (1/e^2 radius) at the target, mm"),
            LASER_KEYS[4]: {
                "type": "array",
                "items": CENTER_MM.schema("mm"),
                "minItems": 2,
                "maxItems": 2,
                "description": "Beam centre [x, y] in the target plane, mm",
            },
        }),
        "The pulsed source",
    );
    let receiver = section(
        json!({RECEIVER_KEYS[0]: LENGTH_MM.schema("Diameter of the collecting lens, mm")}),
        "The collection optics",
    );
    let detector = section(
        json!({
            DETECTOR_KEYS[0]: EFFICIENCY.schema("Probability that an arriving photon is counted"),
            DETECTOR_KEYS[1]: RATE_HZ.schema("Counts without light, Hz"),
            DETECTOR_KEYS[2]: RATE_HZ.schema("Counts from background light, Hz"),
            DETECTOR_KEYS[3]: JITTER_PS.schema("Standard deviation of the timing jitter, ps"),
            DETECTOR_KEYS[4]: {
                "type": "integer",
                "minimum": 1,
                "maximum": u32::MAX,
                "description": "Histogram bins clip at this many counts",
            },
        }),
        "The photon counter",
    );
    json!({
        "type": "object",
        "additionalProperties": false,
        "properties": {
            TOP_LEVEL_KEYS[0]: laser,
            TOP_LEVEL_KEYS[1]: receiver,
            TOP_LEVEL_KEYS[2]: detector,
            TOP_LEVEL_KEYS[3]: TIME_OFFSET_NS.schema("Delay of the detector's time zero, ns"),
        },
        "description": "An instrument (instrument-file JSON); every section and key is optional, the defaults are the paper's instrument",
    })
}

fn number_in(v: &Value, field: &str, range: Range) -> Result<f64, InstrumentError> {
    let Some(x) = v.as_f64() else {
        return Err(wrong_type(field, "a number", v));
    };
    if range.contains(x) {
        Ok(x)
    } else {
        Err(InstrumentError::InvalidValue {
            field: field.to_string(),
            message: format!("{}, got {}", range.describe(), short(x)),
        })
    }
}

/// One section (`laser`, ...) being read: an object of known keys.
struct Section<'a> {
    map: Option<&'a Map<String, Value>>,
    path: &'static str,
}

impl<'a> Section<'a> {
    fn new(
        value: Option<&'a Value>,
        path: &'static str,
        allowed: &[&str],
    ) -> Result<Self, InstrumentError> {
        let map = match value {
            None => None,
            Some(Value::Object(map)) => {
                check_keys(map, path, allowed)?;
                Some(map)
            }
            Some(other) => return Err(wrong_type(path, "an object", other)),
        };
        Ok(Section { map, path })
    }

    fn number(&self, key: &str, default: f64, range: Range) -> Result<f64, InstrumentError> {
        match self.map.and_then(|m| m.get(key)) {
            None => Ok(default),
            Some(v) => number_in(v, &join(self.path, key), range),
        }
    }

    /// A positive count; integral floats such as 1e6 are accepted, and the bound keeps the
    /// conversion to `u32` exact.
    fn count(&self, key: &str, default: u32) -> Result<u32, InstrumentError> {
        let range = Range::closed(1.0, f64::from(u32::MAX), "");
        let x = self.number(key, f64::from(default), range)?;
        if x.fract() == 0.0 {
            return Ok(x as u32);
        }
        Err(InstrumentError::InvalidValue {
            field: join(self.path, key),
            message: format!("must be an integer in [1, {}], got {x}", u32::MAX),
        })
    }

    fn point(
        &self,
        key: &str,
        default: [f64; 2],
        range: Range,
    ) -> Result<[f64; 2], InstrumentError> {
        let field = join(self.path, key);
        let items = match self.map.and_then(|m| m.get(key)) {
            None => return Ok(default),
            Some(Value::Array(items)) if items.len() == 2 => items,
            Some(other) => return Err(wrong_type(&field, "an array of 2 numbers [x, y]", other)),
        };
        let mut out = [0.0; 2];
        for (i, (slot, v)) in out.iter_mut().zip(items).enumerate() {
            *slot = number_in(v, &format!("{field}[{i}]"), range)?;
        }
        Ok(out)
    }
}

fn parse_laser(value: Option<&Value>) -> Result<Laser, InstrumentError> {
    let d = Laser::default();
    let s = Section::new(value, "laser", &LASER_KEYS)?;
    Ok(Laser {
        pulse_energy_j: s.number("pulse_energy_j", d.pulse_energy_j, PULSE_ENERGY_J)?,
        wavelength_m: s.number("wavelength_m", d.wavelength_m, WAVELENGTH_M)?,
        pulse_sigma_s: s.number("pulse_sigma_s", d.pulse_sigma_s, PULSE_SIGMA_S)?,
        waist_mm: s.number("waist_mm", d.waist_mm, LENGTH_MM)?,
        center_mm: s.point("center_mm", d.center_mm, CENTER_MM)?,
    })
}

fn parse_receiver(value: Option<&Value>) -> Result<Receiver, InstrumentError> {
    let d = Receiver::default();
    let s = Section::new(value, "receiver", &RECEIVER_KEYS)?;
    Ok(Receiver {
        aperture_diameter_mm: s.number(
            "aperture_diameter_mm",
            d.aperture_diameter_mm,
            LENGTH_MM,
        )?,
    })
}

fn parse_detector(value: Option<&Value>) -> Result<Detector, InstrumentError> {
    let d = Detector::default();
    let s = Section::new(value, "detector", &DETECTOR_KEYS)?;
    Ok(Detector {
        efficiency: s.number("efficiency", d.efficiency, EFFICIENCY)?,
        dark_count_rate_hz: s.number("dark_count_rate_hz", d.dark_count_rate_hz, RATE_HZ)?,
        ambient_rate_hz: s.number("ambient_rate_hz", d.ambient_rate_hz, RATE_HZ)?,
        jitter_sigma_ps: s.number("jitter_sigma_ps", d.jitter_sigma_ps, JITTER_PS)?,
        saturation_counts_per_bin: s
            .count("saturation_counts_per_bin", d.saturation_counts_per_bin)?,
    })
}

#[cfg(test)]
mod tests;
