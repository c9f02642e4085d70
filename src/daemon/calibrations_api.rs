//! REST v1 of calibrations: `POST /v1/calibrations` runs the dark and white-panel sequence on
//! the daemon's rig and stores the folder under `<data_dir>/calibrations/<id>/`;
//! `GET /v1/calibrations` lists them, `GET /v1/calibrations/{id}` gives one's
//! `calibration.json`.
//!
//! The POST is synchronous: it answers `201` once the calibration is stored (or a problem once
//! it failed), within a deadline derived from the plan's exposure. A calibration takes seconds
//! to a minute, a client can do nothing with the rig meanwhile (runs are refused while it
//! holds the rig), and the answer it waits for is the id its runs will name; a background job
//! would add a second lifecycle (queued, running, failed, recovered after a crash) for no
//! gain. The work runs in its own task, so a client that hangs up does not stop it halfway:
//! it ends, makes the rig safe and stores its folder as if the client had waited.

use super::config::Config;
use super::problem::{json_object_body, ApiError, FieldError, Problem};
use super::runs::{interlock_check, StartError};
use super::runs_api::run_limits;
use super::AppState;
use crate::acquire::{RunControl, StopReason};
use crate::calibration::procedure::{
    calibrate_rig, CalibrationPlan, RigCalibration, DEFAULT_DARK_FRAMES, DEFAULT_DISTANCE_M,
    DEFAULT_PULSES_PER_PATTERN, DEFAULT_REFLECTIVITY,
};
use crate::calibration::simulated::{
    calibrate_simulated_with, SimulatedBackend, SimulatedCalibration,
};
use crate::calibration::store::{self, CalibrationListing};
use crate::calibration::{Calibration, CalibrationError};
use crate::imaging::layout::{Layout, LayoutSpec};
use crate::run::{
    check_pulse_train, check_time_axis, checked_pulse_energy, Backend, RunRequest, MAX_PATTERNS,
};
use axum::extract::{Path, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use r3dcgi_drivers::{BinSettings, PulserSettings, TriggerSource};
use r3dcgi_instrument::Instrument;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::Duration;
use utoipa::ToSchema;

/// The least time a calibration is given before it is stopped, whatever its exposure: opening
/// the rig (emulators, device handshakes) and the estimate take a few seconds on their own.
pub const CALIBRATION_MIN_DEADLINE: Duration = Duration::from_secs(120);
/// How many times its planned exposure a calibration may take (frame uploads, device
/// round trips per pattern) before it is stopped.
pub const CALIBRATION_EXPOSURE_FACTOR: f64 = 20.0;
/// The longest a calibration is ever given.
pub const CALIBRATION_MAX_DEADLINE: Duration = Duration::from_secs(3600);
/// Most dark frames one calibration takes.
pub const MAX_DARK_FRAMES: usize = 100_000;

/// `POST /v1/calibrations`: one dark run and one white-panel run on the daemon's rig. Every
/// field but `layout` has a default; unknown fields are refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CalibrationRequest {
    /// The layout to calibrate, as in a run request (a flat field is per cell: runs of this
    /// layout only can use the calibration).
    pub layout: LayoutSpec,
    /// Distance of the white panel, m (default 6). On the simulated backends the panel is the
    /// `white-panel` scene at this distance; on hardware the operator has put it there.
    #[serde(default = "default_distance")]
    #[schema(exclusive_minimum = 0)]
    pub distance_m: f64,
    /// Reflectivity of the panel, 0..1 (default 0.99, a diffuse reflectance standard).
    #[serde(default = "default_reflectivity")]
    #[schema(exclusive_minimum = 0, maximum = 1)]
    pub reflectivity: f64,
    /// Laser pulses per pattern, and dark-frame exposure in pulse periods (default 1000).
    #[serde(default = "default_pulses")]
    #[schema(minimum = 1, maximum = 4_294_967_295_u64, format = "uint32")]
    pub pulses_per_pattern: u32,
    /// Panel patterns per cell, rounded up to whole pairs of Hadamard passes (default: one
    /// pair).
    #[serde(default)]
    #[schema(exclusive_minimum = 0)]
    pub sampling_ratio: Option<f64>,
    /// Dark frames (default 64).
    #[serde(default = "default_dark_frames")]
    #[schema(minimum = 1, maximum = 100_000)]
    pub dark_frames: usize,
    /// Pulse repetition rate, Hz (default 10000).
    #[serde(default = "default_rate")]
    #[schema(exclusive_minimum = 0, maximum = 1e7)]
    pub repetition_rate_hz: f64,
    /// Histogram bins (default 1024): use the runs' own time axis.
    #[serde(default = "default_bins")]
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
    /// The simulated rig's true instrument (instrument-file JSON); default: the simulated
    /// scene's instrument sections, else the nominal `[instrument]`. Refused on hardware.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(schema_with = crate::run::schema::true_instrument)]
    pub true_instrument: Option<Instrument>,
    /// Seed of the simulated noise (default 1).
    #[serde(default = "default_seed")]
    pub seed: u64,
}

fn default_distance() -> f64 {
    DEFAULT_DISTANCE_M
}
fn default_reflectivity() -> f64 {
    DEFAULT_REFLECTIVITY
}
fn default_pulses() -> u32 {
    DEFAULT_PULSES_PER_PATTERN
}
fn default_dark_frames() -> usize {
    DEFAULT_DARK_FRAMES
}
fn default_rate() -> f64 {
    crate::run::DEFAULT_REPETITION_RATE_HZ
}
fn default_bins() -> u32 {
    crate::run::DEFAULT_BINS
}
fn default_bin_width_ps() -> f64 {
    crate::run::DEFAULT_BIN_WIDTH_S * 1e12
}
fn default_seed() -> u64 {
    1
}

/// `GET /v1/calibrations`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct CalibrationList {
    /// Newest first.
    pub calibrations: Vec<CalibrationListing>,
}

fn field(name: &str, message: impl Into<String>) -> FieldError {
    FieldError {
        field: name.to_owned(),
        message: message.into(),
    }
}

/// Reads a calibration request, naming every field that does not deserialise: the object whole,
/// and if that fails each field alone (beside a stand-in layout) to find the wrong ones.
pub fn parse_request(value: &serde_json::Value) -> Result<CalibrationRequest, Vec<FieldError>> {
    let Some(obj) = value.as_object() else {
        return Err(vec![field("", "the body must be a JSON object")]);
    };
    let whole = serde_json::from_value::<CalibrationRequest>(value.clone());
    let Err(whole_error) = whole else {
        return whole.map_err(|_| Vec::new());
    };
    let stand_in = serde_json::json!({"kind": "cartesian", "cols": 8, "rows": 8});
    let mut errors = Vec::new();
    for (key, v) in obj {
        let mut probe = serde_json::Map::new();
        if key != "layout" {
            probe.insert("layout".into(), stand_in.clone());
        }
        probe.insert(key.clone(), v.clone());
        if let Err(e) = serde_json::from_value::<CalibrationRequest>(probe.into()) {
            errors.push(field(key, e.to_string()));
        }
    }
    if !obj.contains_key("layout") {
        errors.push(field(
            "layout",
            "required, e.g. {\"kind\": \"cartesian\", \"cols\": 16, \"rows\": 16}",
        ));
    }
    if errors.is_empty() {
        errors.push(field("", whole_error.to_string()));
    }
    Err(errors)
}

/// The body of `POST /v1/calibrations`: `application/json` or 415, JSON or 400, then the typed
/// [`CalibrationRequest`] or 422 naming every wrong field.
#[derive(Debug)]
pub struct CalibrationBody(pub CalibrationRequest);

impl<S: Send + Sync> axum::extract::FromRequest<S> for CalibrationBody {
    type Rejection = ApiError;

    async fn from_request(req: axum::extract::Request, state: &S) -> Result<Self, ApiError> {
        let value = json_object_body(req, state).await?;
        parse_request(&value)
            .map(Self)
            .map_err(|errors| ApiError::InvalidRequest { errors })
    }
}

/// A checked calibration request: the layout built and the plan made.
#[derive(Debug, Clone)]
pub struct CheckedCalibration {
    /// The request.
    pub request: CalibrationRequest,
    /// Its layout.
    pub layout: Layout,
    /// Its plan.
    pub plan: CalibrationPlan,
}

impl CheckedCalibration {
    /// How long the calibration may take before it is stopped: its planned exposure times
    /// [`CALIBRATION_EXPOSURE_FACTOR`], within [`CALIBRATION_MIN_DEADLINE`] ..
    /// [`CALIBRATION_MAX_DEADLINE`].
    pub fn deadline(&self) -> Duration {
        let frames = (self.plan.dark_frames + self.plan.panel_patterns) as f64;
        let exposure_s =
            frames * f64::from(self.plan.pulser.pulses_per_trigger) * self.plan.pulser.period_s;
        // An exposure too long for a `Duration` (a rate of 5e-324 Hz is an infinite period) gets
        // the longest deadline rather than a panic.
        Duration::try_from_secs_f64(exposure_s * CALIBRATION_EXPOSURE_FACTOR)
            .unwrap_or(CALIBRATION_MAX_DEADLINE)
            .clamp(CALIBRATION_MIN_DEADLINE, CALIBRATION_MAX_DEADLINE)
    }
}

/// Checks a calibration request against the daemon's rig and limits, the same ones a run is
/// checked against (cells, pulses per pattern, repetition rate, the configured laser's pulse
/// energy), naming every wrong field.
pub fn check_request(
    config: &Config,
    request: CalibrationRequest,
) -> Result<CheckedCalibration, Vec<FieldError>> {
    let limits = run_limits(config);
    let mut errors = Vec::new();
    let layout = match RunRequest::new(request.layout.clone()).build_layout(&limits) {
        Ok(l) => Some(l),
        Err(e) => {
            errors.push(field(&e.field, e.message));
            None
        }
    };
    if !(request.distance_m.is_normal() && request.distance_m > 0.0) {
        errors.push(field(
            "distance_m",
            format!("must be a positive distance, got {}", request.distance_m),
        ));
    }
    if !(request.reflectivity.is_normal()
        && request.reflectivity > 0.0
        && request.reflectivity <= 1.0)
    {
        errors.push(field(
            "reflectivity",
            format!("must be in (0, 1], got {}", request.reflectivity),
        ));
    }
    if request.pulses_per_pattern == 0 {
        errors.push(field("pulses_per_pattern", "must be at least 1"));
    } else if let Some(max) = limits.max_pulses_per_pattern {
        if request.pulses_per_pattern > max {
            errors.push(field(
                "pulses_per_pattern",
                format!(
                    "{} exceeds the limit laser.max_pulses_per_pattern = {max}",
                    request.pulses_per_pattern
                ),
            ));
        }
    }
    let rate = request.repetition_rate_hz;
    // The same pulse-train ranges as a run: a period the pulsers hold, a burst the driver
    // waits for.
    for e in check_pulse_train(rate, request.pulses_per_pattern, &limits) {
        errors.push(field(&e.field, e.message));
    }
    if !(1..=MAX_DARK_FRAMES).contains(&request.dark_frames) {
        errors.push(field(
            "dark_frames",
            format!(
                "must be in 1..={MAX_DARK_FRAMES}, got {}",
                request.dark_frames
            ),
        ));
    }
    if let Some(s) = request.sampling_ratio {
        if !(s.is_normal() && s > 0.0) {
            errors.push(field(
                "sampling_ratio",
                format!("must be a positive number, got {s}"),
            ));
        }
    }
    let bins = BinSettings {
        bin_width_s: request.bin_width_ps * 1e-12,
        bins: request.bins,
        offset_s: request.offset_ns * 1e-9,
    };
    let axis_errors = check_time_axis(request.bin_width_ps, request.bins, request.offset_ns);
    let axis_ok = axis_errors.is_empty();
    for e in axis_errors {
        errors.push(field(&e.field, e.message));
    }
    if axis_ok && request.distance_m.is_finite() && request.distance_m > 0.0 {
        // The panel's return must arrive inside the histogram window, or the panel run sees
        // only the floor and no estimate can come of it.
        let round_trip_s = r3dcgi_instrument::round_trip_s(request.distance_m);
        let window_end_s = bins.offset_s + f64::from(bins.bins) * bins.bin_width_s;
        if !(bins.offset_s..window_end_s).contains(&round_trip_s) {
            errors.push(field(
                "distance_m",
                format!(
                    "a panel at {} m returns after {:.3} ns, outside the histogram window {:.3}..{:.3} ns (offset_ns, bins x bin_width_ps)",
                    request.distance_m,
                    round_trip_s * 1e9,
                    bins.offset_s * 1e9,
                    window_end_s * 1e9
                ),
            ));
        }
    }
    // The panel is lit by the configured laser: its energy must be within the limit.
    if let Err(e) = checked_pulse_energy(&config.instrument, None, &limits) {
        errors.push(field(&e.field, e.message));
    }
    if config.backend == Backend::Hardware && request.true_instrument.is_some() {
        errors.push(field(
            "true_instrument",
            "only a simulated rig (backend sim or emulated) has a true instrument to set; on hardware the rig is the truth",
        ));
    }
    let panel_patterns = layout.as_ref().map_or(0, |l| {
        CalibrationPlan::panel_patterns_for(l.len(), request.sampling_ratio)
    });
    if panel_patterns > MAX_PATTERNS {
        errors.push(field(
            "sampling_ratio",
            format!("asks for {panel_patterns} panel patterns; at most {MAX_PATTERNS}"),
        ));
    }
    match layout {
        Some(layout) if errors.is_empty() => {
            let plan = CalibrationPlan {
                bins,
                pulser: PulserSettings {
                    period_s: 1.0 / rate,
                    pulses_per_trigger: request.pulses_per_pattern,
                    trigger: TriggerSource::Software,
                    // As `r3dcgi calibrate`: a 10 ns gate at the pattern's start.
                    width_s: 1e-8,
                    delay_s: 0.0,
                },
                dark_frames: request.dark_frames,
                panel_patterns,
            };
            Ok(CheckedCalibration {
                request,
                layout,
                plan,
            })
        }
        _ => Err(errors),
    }
}

fn calibration_error(backend: Backend, e: crate::Error) -> ApiError {
    match e {
        // On a simulated rig nothing can be unplugged or left unarmed: data that allow no
        // estimate come from the request (a panel too dim or too far for the exposure).
        crate::Error::Calibration(CalibrationError::Estimate { message })
            if backend != Backend::Hardware =>
        {
            ApiError::InvalidRequest {
                errors: vec![FieldError {
                    field: String::new(),
                    message: format!(
                        "{message} (the simulated panel run with these settings gives no estimate)"
                    ),
                }],
            }
        }
        crate::Error::Invalid { field, message } => ApiError::InvalidRequest {
            errors: vec![FieldError { field, message }],
        },
        crate::Error::Calibration(CalibrationError::Invalid { field, message }) => {
            ApiError::InvalidRequest {
                errors: vec![FieldError { field, message }],
            }
        }
        crate::Error::Rig { message } => ApiError::DeviceUnavailable { message },
        other => ApiError::CalibrationFailed {
            message: other.to_string(),
        },
    }
}

/// Runs the calibration on the daemon's rig and stores it; the rig reservation is held by the
/// caller until this returns.
async fn run_calibration(
    state: AppState,
    checked: CheckedCalibration,
    control: Arc<RunControl>,
) -> Result<Calibration, ApiError> {
    let config = state.config().clone();
    let permit = {
        let config = config.clone();
        move || interlock_check(&config)
    };
    let created_unix_s = crate::storage::now_unix_s();
    let CheckedCalibration {
        request,
        layout,
        plan,
    } = checked;
    let mut cal = match config.backend {
        Backend::Sim | Backend::Emulated => {
            let scene = state.runs().scene();
            let opts = SimulatedCalibration {
                layout,
                distances_m: vec![request.distance_m],
                reflectivity: request.reflectivity,
                // As in a run: the request's true instrument, else the simulated scene's
                // sections (the simulated rig), else the nominal one.
                true_instrument: request
                    .true_instrument
                    .or(scene.instrument)
                    .unwrap_or(config.instrument),
                nominal: config.instrument,
                plan,
                noise_seed: request.seed,
                backend: if config.backend == Backend::Sim {
                    SimulatedBackend::Sim
                } else {
                    SimulatedBackend::Emulated
                },
                timing: config.sim_timing,
                created_unix_s,
            };
            calibrate_simulated_with(&opts, &control, &permit, &mut |_, _, _| {})
                .await
                .map_err(|e| calibration_error(config.backend, e))?
        }
        Backend::Hardware => {
            let mut rig = state
                .runs()
                .take_hardware_rig()
                .await
                .map_err(|message| ApiError::DeviceUnavailable { message })?
                .ok_or_else(|| ApiError::DeviceUnavailable {
                    message: "the hardware backend has no device manager".into(),
                })?;
            let opts = RigCalibration {
                layout,
                distance_m: request.distance_m,
                reflectivity: request.reflectivity,
                nominal: config.instrument,
                plan,
                backend: Backend::Hardware.as_str().into(),
                created_unix_s,
            };
            let result = calibrate_rig(&mut rig, &opts, &control, &permit, &mut |_, _, _| {}).await;
            state.runs().return_hardware_rig(rig).await;
            result.map_err(|e| calibration_error(config.backend, e))?
        }
    };
    let root = store::store_dir(&config.data_dir);
    let saved = tokio::task::spawn_blocking(move || {
        let (id, dir) = store::new_folder(&root, &cal.record.id);
        cal.record.id = id;
        cal.save(&dir).map(|()| cal)
    })
    .await
    .map_err(|e| ApiError::Internal {
        message: format!("saving the calibration panicked: {e}"),
    })?;
    saved.map_err(|e| ApiError::Storage {
        message: e.to_string(),
    })
}

/// Runs a calibration (dark run, then the white panel) on the daemon's rig and stores it.
#[utoipa::path(
    post,
    path = "/v1/calibrations",
    tag = "calibrations",
    request_body = CalibrationRequest,
    responses(
        (status = 201, description = "Measured and stored; `Location` names it", body = CalibrationListing),
        (status = 400, description = "`malformed-body`: not a JSON object", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "`instrument-busy` (a run or another calibration holds the rig), `interlock`, or `unsafe-latched` (a make-safe could not confirm the laser disarmed; see `POST /v1/safety/acknowledge`)", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "`payload-too-large`: the body is larger than `max_body_bytes`", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "The body is not application/json", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "`invalid-request`: invalid fields, one entry each in `errors`, including what the schema cannot say (a retina layout needs three of its four sizes; the field must fit the DMD); or `limit-exceeded` (a `[limits]` key, named in `limit`)", body = Problem, content_type = "application/problem+json"),
        (status = 502, description = "`calibration-failed`: a device or the interlock stopped the sequence, or its data allow no estimate; nothing stored", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "A device is not connected, or shutting down", body = Problem, content_type = "application/problem+json"),
        (status = 504, description = "`calibration-timeout`: stopped at its deadline, the rig made safe, nothing stored", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn post_calibration(
    State(state): State<AppState>,
    CalibrationBody(request): CalibrationBody,
) -> Result<Response, ApiError> {
    let config = state.config().clone();
    // Building a layout is tens of milliseconds of CPU: off the async threads.
    let checked = tokio::task::spawn_blocking(move || check_request(&config, request))
        .await
        .map_err(|e| ApiError::Internal {
            message: format!("request validation panicked: {e}"),
        })?
        .map_err(|errors| ApiError::InvalidRequest { errors })?;
    // A calibration stores its frames' histograms too: the same bounds as a run.
    let demand = super::limits::Demand::calibration(
        (checked.plan.dark_frames + checked.plan.panel_patterns) as u64,
        checked.layout.len() as u64,
        checked.plan.bins.bins,
    );
    super::limits::check_for(&state, demand).await?;
    let deadline = checked.deadline();
    let reservation = state
        .runs()
        .begin_calibration()
        .await
        .map_err(|e| match e {
            StartError::Busy { active } => ApiError::InstrumentBusy { active_run: active },
            StartError::Calibrating => ApiError::CalibrationInProgress,
            StartError::Interlock(message) => ApiError::InterlockOpen { message },
            StartError::Unavailable(message) => ApiError::DeviceUnavailable { message },
            StartError::ShuttingDown => ApiError::ShuttingDown,
            StartError::UnsafeLatched(latched) => ApiError::UnsafeLatched {
                message: latched.describe(),
            },
            StartError::Storage(e) => ApiError::Storage {
                message: e.to_string(),
            },
            StartError::Folder(message) => ApiError::Storage { message },
            StartError::InsufficientStorage(message) => ApiError::InsufficientStorage { message },
        })?;
    let control = reservation.control().clone();
    let task_state = state.clone();
    let mut task = tokio::spawn(async move {
        let result = run_calibration(task_state, checked, reservation.control().clone()).await;
        drop(reservation);
        result
    });
    let cal = match tokio::time::timeout(deadline, &mut task).await {
        Ok(Ok(result)) => result?,
        Ok(Err(join)) => {
            return Err(ApiError::Internal {
                message: format!("the calibration task failed: {join}"),
            })
        }
        Err(_) => {
            control.stop(StopReason::Cancel);
            // The engine stops between patterns and makes the rig safe; bounded as a safety
            // stop is.
            let _ = tokio::time::timeout(super::runs::SAFETY_STOP_WAIT, task).await;
            return Err(ApiError::CalibrationTimeout {
                seconds: deadline.as_secs(),
            });
        }
    };
    let listing = CalibrationListing::of(&cal);
    let mut response = (StatusCode::CREATED, Json(listing)).into_response();
    if let Ok(v) = HeaderValue::from_str(&format!("/v1/calibrations/{}", cal.record.id)) {
        response.headers_mut().insert(header::LOCATION, v);
    }
    Ok(response)
}

/// Lists the stored calibrations, newest first.
#[utoipa::path(
    get,
    path = "/v1/calibrations",
    tag = "calibrations",
    responses(
        (status = 200, description = "Calibrations", body = CalibrationList),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn list_calibrations(
    State(state): State<AppState>,
) -> Result<Json<CalibrationList>, ApiError> {
    let root = store::store_dir(&state.config().data_dir);
    let calibrations = tokio::task::spawn_blocking(move || {
        store::list(&root)
            .iter()
            .map(CalibrationListing::of)
            .collect::<Vec<_>>()
    })
    .await
    .map_err(|e| ApiError::Internal {
        message: format!("listing calibrations panicked: {e}"),
    })?;
    Ok(Json(CalibrationList { calibrations }))
}

/// One calibration's `calibration.json`.
#[utoipa::path(
    get,
    path = "/v1/calibrations/{id}",
    tag = "calibrations",
    params(("id" = String, Path, description = "Calibration id", pattern = "^[A-Za-z0-9_-][A-Za-z0-9._-]{0,127}$")),
    responses(
        (status = 200, description = "Its calibration.json", content_type = "application/json"),
        (status = 400, description = "Not a calibration id", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such calibration", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn get_calibration(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    if !store::is_plain_id(&id) {
        return Err(ApiError::InvalidCalibrationId { id });
    }
    let dir = store::store_dir(&state.config().data_dir).join(&id);
    let loaded = tokio::task::spawn_blocking(move || Calibration::load(&dir))
        .await
        .map_err(|e| ApiError::Internal {
            message: format!("loading the calibration panicked: {e}"),
        })?;
    match loaded {
        Ok(cal) => Ok(Json(cal.record).into_response()),
        Err(CalibrationError::Missing { .. }) => Err(ApiError::CalibrationNotFound { id }),
        Err(e) => Err(ApiError::Storage {
            message: e.to_string(),
        }),
    }
}
