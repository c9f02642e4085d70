//! REST v1 of runs, results, safety, the simulated scene and metrics.

use super::config::Config;
use super::events::{RunEvent, Subscription};
use super::problem::{json_object_body, ApiError, FieldError, Problem};
use super::runs::{request_digest, LivePreview, RunPlan, RunView, SafetyStopReport, StartError};
use super::AppState;
use crate::run::{
    checked_pulse_energy, prepare_run, Backend, InvalidField, ParsedRunRequest, PreparedRun,
    RunLimits, RunSetup,
};
use crate::storage;
use axum::body::{Body, Bytes};
use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::Json;
use r3dcgi_sim::Scene;
use serde::{Deserialize, Serialize};
use std::convert::Infallible;
use std::time::Duration;
use utoipa::ToSchema;

/// Interval of SSE keep-alive comments: below the idle timeouts of common proxies.
pub const SSE_KEEP_ALIVE: Duration = Duration::from_secs(15);
/// Longest accepted `Idempotency-Key`.
pub const MAX_IDEMPOTENCY_KEY_LEN: usize = 255;
pub use super::query::{ListQuery, MAX_LIST_LIMIT};

pub use crate::run::RunRequest;

/// `202` answer to a new run.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct RunCreated {
    /// The run id.
    pub id: String,
    /// Its state (`queued` or, for a repeated idempotent request, whatever it is now).
    pub state: String,
}

/// `GET /v1/runs`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct RunList {
    /// Newest first.
    pub runs: Vec<RunView>,
}

/// `GET /v1/sim/scene`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct SceneView {
    /// The scene's name.
    pub name: String,
    /// The scene in the scene-file format.
    #[schema(value_type = Object)]
    pub scene: serde_json::Value,
}

fn field(field: &str, message: impl Into<String>) -> FieldError {
    FieldError {
        field: field.to_owned(),
        message: message.into(),
    }
}

fn field_errors(errors: Vec<InvalidField>) -> Vec<FieldError> {
    errors
        .into_iter()
        .map(|e| FieldError {
            field: e.field,
            message: e.message,
        })
        .collect()
}

/// The body of `POST /v1/runs`, extracted as a typed [`RunRequest`]: `application/json` or 415,
/// JSON or 400, then serde with the request's defaults and its refusal of unknown fields. A
/// field that does not deserialise is not answered at once: it is kept with the others, so the
/// 422 names every wrong field of the body in one answer, the value checks included.
#[derive(Debug)]
pub struct RunRequestBody(pub ParsedRunRequest);

impl<S: Send + Sync> axum::extract::FromRequest<S> for RunRequestBody {
    type Rejection = ApiError;

    async fn from_request(req: axum::extract::Request, state: &S) -> Result<Self, ApiError> {
        let value = json_object_body(req, state).await?;
        Ok(Self(RunRequest::from_json(&value)))
    }
}

/// The limits of the config, as a run request is checked against them.
pub fn run_limits(config: &Config) -> RunLimits {
    RunLimits {
        max_repetition_rate_hz: config
            .laser
            .max_repetition_rate_hz
            .min(crate::run::MAX_REPETITION_RATE_HZ),
        max_pulses_per_pattern: Some(config.laser.max_pulses_per_pattern),
        max_pulse_energy_j: Some(config.laser.max_pulse_energy_j),
        max_cells: Some(config.layouts.max_cells),
    }
}

/// What a run is measured with on this daemon: its backend, the simulator's scene (none on
/// hardware: nothing in front of a real rig is known, so there is no truth to compare with) and
/// the nominal instrument of every run: the configured `[instrument]` (on the simulated
/// backends a scene's own instrument sections describe the simulated rig, the true instrument).
pub fn run_setup(state: &AppState) -> RunSetup {
    let config = state.config();
    let scene = match config.backend {
        Backend::Sim | Backend::Emulated => (*state.runs().scene()).clone(),
        Backend::Hardware => crate::run::no_scene(),
    };
    RunSetup {
        backend: config.backend,
        scene,
        instrument: Some(config.instrument),
        timing: config.sim_timing,
        limits: run_limits(config),
    }
}

/// A run request checked and resolved: the prepared run and the request as recorded (with the
/// pulse energy the run uses filled in).
struct ParsedRequest {
    prepared: PreparedRun,
    normalised: serde_json::Value,
}

fn parse_request(
    state: &AppState,
    parsed: ParsedRunRequest,
) -> Result<ParsedRequest, Vec<FieldError>> {
    let ParsedRunRequest {
        request,
        errors,
        layout_given,
    } = parsed;
    let setup = run_setup(state);
    let failed: Vec<String> = errors.iter().map(|e| e.field.clone()).collect();
    let mut errors = errors;
    let layout = if layout_given {
        match request.build_layout(&setup.limits) {
            Ok(l) => Some(l),
            Err(e) => {
                errors.push(e);
                None
            }
        }
    } else {
        None
    };
    match layout {
        Some(layout) if errors.is_empty() => {
            let mut prepared = prepare_run(&request, setup, layout).map_err(field_errors)?;
            // The run's calibration: the one it names, else the daemon's default (configured,
            // else the latest of this layout), checked for the layout and the age.
            let config = state.config();
            prepared
                .apply_calibration(
                    request.calibration.as_deref(),
                    &config.calibration,
                    Some(&crate::calibration::store::store_dir(&config.data_dir)),
                    storage::now_unix_s(),
                )
                .map_err(|e| field_errors(vec![e]))?;
            let mut recorded = request;
            recorded.pulse_energy_j = Some(prepared.nominal.instrument.laser.pulse_energy_j);
            let normalised = serde_json::to_value(&recorded)
                .map_err(|e| vec![field("", format!("the request cannot be recorded: {e}"))])?;
            Ok(ParsedRequest {
                prepared,
                normalised,
            })
        }
        _ => {
            // Something is wrong already: check what can still be checked, so one answer names
            // every wrong field.
            let skip: Vec<&str> = failed.iter().map(String::as_str).collect();
            errors.extend(request.check_values(&setup.limits, &skip));
            if !skip.contains(&"inject") {
                if let Err(e) = request.faults(setup.backend) {
                    errors.extend(e);
                }
            }
            if !skip.contains(&"pulse_energy_j") {
                if let Err(e) = checked_pulse_energy(
                    &setup.nominal_instrument(),
                    request.pulse_energy_j,
                    &setup.limits,
                ) {
                    errors.push(e);
                }
            }
            Err(field_errors(errors))
        }
    }
}

fn idempotency_key(headers: &HeaderMap) -> Result<Option<String>, ApiError> {
    let Some(v) = headers.get("idempotency-key") else {
        return Ok(None);
    };
    // The rule is the header's documented pattern, `^[!-~]{1,255}$`, exactly: what the document
    // accepts, the server accepts, and nothing else.
    let bytes = v.as_bytes();
    if bytes.is_empty()
        || bytes.len() > MAX_IDEMPOTENCY_KEY_LEN
        || !bytes.iter().all(|b| (b'!'..=b'~').contains(b))
    {
        return Err(ApiError::InvalidIdempotencyKey {
            message: format!(
                "must be 1..={MAX_IDEMPOTENCY_KEY_LEN} visible ASCII characters (no spaces)"
            ),
        });
    }
    let s = String::from_utf8_lossy(bytes);
    // `"abc"` (a structured-field string, as the IETF Idempotency-Key draft writes it) is the
    // key `abc`.
    let key = match s.strip_prefix('"').and_then(|t| t.strip_suffix('"')) {
        Some(inner) if !inner.is_empty() => inner,
        _ => &s,
    };
    Ok(Some(key.to_owned()))
}

fn storage_error(e: storage::StorageError) -> ApiError {
    ApiError::Storage {
        message: e.to_string(),
    }
}

fn created(view_id: &str, state: &str) -> Response {
    let location = format!("/v1/runs/{view_id}");
    let mut r = (
        StatusCode::ACCEPTED,
        Json(RunCreated {
            id: view_id.to_owned(),
            state: state.to_owned(),
        }),
    )
        .into_response();
    if let Ok(v) = HeaderValue::from_str(&location) {
        r.headers_mut().insert(header::LOCATION, v);
    }
    r
}

/// Starts a run.
#[utoipa::path(
    post,
    path = "/v1/runs",
    tag = "runs",
    request_body = RunRequest,
    params(("Idempotency-Key" = Option<String>, Header, description = "Repeating a request with the same key returns the run it created instead of starting another. 1 to 255 visible ASCII characters; one pair of surrounding double quotes (a structured-field string) is not part of the key", pattern = "^[!-~]{1,255}$")),
    responses(
        (status = 202, description = "Run accepted; `Location` names it", body = RunCreated),
        (status = 400, description = "`malformed-body` (not a JSON object) or `invalid-idempotency-key`", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "`instrument-busy` (names the active run), `interlock`, or `unsafe-latched` (a make-safe could not confirm the laser disarmed; see `POST /v1/safety/acknowledge`)", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "`payload-too-large`: the body is larger than `max_body_bytes`", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "The body is not application/json", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "`invalid-request`: invalid fields, one entry each in `errors` (a duplicated key included, and what the schema cannot say: a retina layout needs three of its four sizes, the field must fit the DMD); a reused idempotency key; or `limit-exceeded`: the run would exceed a `[limits]` key (named in `limit`, with `requested` and `allowed`)", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "A device is not connected, or shutting down", body = Problem, content_type = "application/problem+json"),
        (status = 507, description = "`insufficient-storage`: the run's estimated size does not fit in the free space minus `storage.reserve_bytes`", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn post_run(
    State(state): State<AppState>,
    headers: HeaderMap,
    RunRequestBody(body): RunRequestBody,
) -> Result<Response, ApiError> {
    let key = idempotency_key(&headers)?;
    // Building a layout is tens of milliseconds of CPU: off the async threads.
    let parse_state = state.clone();
    let parsed = tokio::task::spawn_blocking(move || parse_request(&parse_state, body))
        .await
        .map_err(|e| ApiError::Internal {
            message: format!("request validation panicked: {e}"),
        })?
        .map_err(|errors| ApiError::InvalidRequest { errors })?;
    let ParsedRequest {
        prepared,
        normalised,
    } = parsed;
    // Atomic on the key: concurrent retries of one request wait here, and the second finds the
    // run the first created instead of both missing the lookup (the second then got 409 busy).
    let _idempotent = match &key {
        Some(_) => Some(state.runs().idempotency_guard().await),
        None => None,
    };
    if let Some(k) = &key {
        if let Some(existing) = state
            .runs()
            .catalogue()
            .find_by_idempotency_key(k)
            .map_err(storage_error)?
        {
            if existing.request_digest.as_deref() == Some(request_digest(&normalised).as_str())
                && existing.request == normalised
            {
                return Ok(created(&existing.id, existing.state.as_str()));
            }
            return Err(ApiError::IdempotencyKeyReused {
                key: k.clone(),
                run: existing.id,
            });
        }
    }
    // After the idempotency lookup: a retry of a run that exists is answered with it, even if
    // the data directory has grown (by that very run) past a limit since.
    super::limits::check_for(&state, super::limits::run_demand(&prepared)).await?;
    let plan = RunPlan {
        request: normalised,
        prepared,
        idempotency_key: key,
    };
    match state.runs().start(plan).await {
        Ok(view) => Ok(created(&view.id, view.state.as_str())),
        Err(StartError::Busy { active }) => Err(ApiError::InstrumentBusy { active_run: active }),
        Err(StartError::Interlock(message)) => Err(ApiError::InterlockOpen { message }),
        Err(StartError::Unavailable(message)) => Err(ApiError::DeviceUnavailable { message }),
        Err(StartError::Calibrating) => Err(ApiError::CalibrationInProgress),
        Err(StartError::ShuttingDown) => Err(ApiError::ShuttingDown),
        Err(StartError::UnsafeLatched(latched)) => Err(ApiError::UnsafeLatched {
            message: latched.describe(),
        }),
        Err(StartError::Storage(storage::StorageError::DuplicateIdempotencyKey {
            key,
            existing_id,
        })) => Err(ApiError::IdempotencyKeyReused {
            key,
            run: existing_id,
        }),
        Err(StartError::Storage(e)) => Err(storage_error(e)),
        Err(StartError::Folder(message)) => Err(ApiError::Storage { message }),
        Err(StartError::InsufficientStorage(message)) => {
            Err(ApiError::InsufficientStorage { message })
        }
    }
}

/// Lists runs, newest first.
#[utoipa::path(
    get,
    path = "/v1/runs",
    tag = "runs",
    params(ListQuery),
    responses(
        (status = 200, description = "Runs", body = RunList),
        (status = 400, description = "`invalid-query`: an unknown or repeated parameter, or a value it does not take (named in `errors`)", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn list_runs(
    State(state): State<AppState>,
    q: ListQuery,
) -> Result<Json<RunList>, ApiError> {
    let filter = q.state;
    let limit = q.limit_or_default();
    let runs = state
        .runs()
        .catalogue()
        .list(limit, filter)
        .map_err(storage_error)?;
    Ok(Json(RunList {
        runs: runs
            .iter()
            .map(|r| RunView::of_daemon(r, state.config().backend))
            .collect(),
    }))
}

fn checked_id(id: &str) -> Result<(), ApiError> {
    if storage::is_valid_run_id(id) {
        Ok(())
    } else {
        Err(ApiError::InvalidRunId { id: id.to_owned() })
    }
}

fn load_view(state: &AppState, id: &str) -> Result<RunView, ApiError> {
    checked_id(id)?;
    state
        .runs()
        .view(id)
        .map_err(storage_error)?
        .ok_or_else(|| ApiError::RunNotFound { id: id.to_owned() })
}

/// One run: state, progress with ETA, error, and the summary once finished.
#[utoipa::path(
    get,
    path = "/v1/runs/{id}",
    tag = "runs",
    params(("id" = String, Path, description = "Run id", pattern = "^r-[A-Za-z0-9-]{1,62}$")),
    responses(
        (status = 200, description = "The run", body = RunView),
        (status = 400, description = "`invalid-run-id`: not a run id", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn get_run(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<RunView>, ApiError> {
    load_view(&state, &id).map(Json)
}

/// Cancels a queued or running run; what was measured is kept.
#[utoipa::path(
    post,
    path = "/v1/runs/{id}/cancel",
    tag = "runs",
    params(("id" = String, Path, description = "Run id", pattern = "^r-[A-Za-z0-9-]{1,62}$")),
    responses(
        (status = 200, description = "The run has stopped (state `cancelled`)", body = RunView),
        (status = 202, description = "Cancel requested; the run is still stopping", body = RunView),
        (status = 400, description = "`invalid-run-id`: not a run id", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The run has already ended", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn cancel_run(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let view = load_view(&state, &id)?;
    if view.state.is_terminal() {
        return Err(ApiError::RunFinished {
            id,
            state: view.state.as_str().into(),
        });
    }
    let Some(after) = state.runs().cancel(&id).await else {
        // Not active in this process although the catalogue says so: it ended meanwhile.
        let view = load_view(&state, &id)?;
        return Err(ApiError::RunFinished {
            id,
            state: view.state.as_str().into(),
        });
    };
    let status = if after.state.is_terminal() {
        StatusCode::OK
    } else {
        StatusCode::ACCEPTED
    };
    Ok((status, Json(after)).into_response())
}

fn sse_event(e: &RunEvent) -> Event {
    Event::default()
        .id(e.id.to_string())
        .event(e.name)
        .data(e.data.to_string())
}

/// Server-Sent Events of a run: a `snapshot` first (the whole run), then `state` and `progress`
/// events with ids; `Last-Event-ID` resumes after the given event; keep-alive comments every
/// 15 s; the stream ends after the run's final `state` event.
#[utoipa::path(
    get,
    path = "/v1/runs/{id}/events",
    tag = "runs",
    params(
        ("id" = String, Path, description = "Run id", pattern = "^r-[A-Za-z0-9-]{1,62}$"),
        ("Last-Event-ID" = Option<String>, Header, description = "Resume after this event")
    ),
    responses(
        (status = 200, description = "text/event-stream of `snapshot`, `state` and `progress` events", content_type = "text/event-stream"),
        (status = 400, description = "`invalid-run-id`: not a run id", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn run_events(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    load_view(&state, &id)?;
    let last_id = headers
        .get("last-event-id")
        .and_then(|v| v.to_str().ok())
        .and_then(|s| s.trim().parse::<u64>().ok());
    let events = state.runs().events(&id);
    let sub = events.subscribe(last_id);
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<Event, Infallible>>(64);
    let manager = state.runs().clone();
    let mut shutdown = manager.shutdown_signal();
    tokio::spawn(async move {
        let Subscription {
            backlog,
            needs_snapshot,
            last_id,
            finished,
            mut live,
        } = sub;
        let snapshot = |manager: &super::runs::RunManager, last: u64| {
            let view = manager.view(&id).ok().flatten();
            let terminal = view.as_ref().is_none_or(|v| v.state.is_terminal());
            let data = serde_json::to_value(&view).unwrap_or_default();
            (
                Event::default()
                    .id(last.to_string())
                    .event("snapshot")
                    .data(data.to_string()),
                terminal,
            )
        };
        if needs_snapshot {
            let (event, terminal) = snapshot(&manager, last_id);
            if tx.send(Ok(event)).await.is_err() {
                return;
            }
            // A finished run (or one that ended with no log in this process) has nothing more.
            if terminal && (finished || !events.is_finished()) {
                return;
            }
        }
        for e in &backlog {
            if tx.send(Ok(sse_event(e))).await.is_err() || e.terminal {
                return;
            }
        }
        if finished && backlog.is_empty() && !needs_snapshot {
            return;
        }
        loop {
            tokio::select! {
                received = live.recv() => match received {
                    Ok(e) => {
                        if e.id <= last_id {
                            continue;
                        }
                        if tx.send(Ok(sse_event(&e))).await.is_err() || e.terminal {
                            return;
                        }
                    }
                    Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {
                        // Too slow for the live channel: start again from a snapshot.
                        let (event, terminal) = snapshot(&manager, 0);
                        if tx.send(Ok(event)).await.is_err() || terminal {
                            return;
                        }
                    }
                    Err(tokio::sync::broadcast::error::RecvError::Closed) => return,
                },
                () = async {
                    let _ = shutdown.wait_for(|s| *s).await;
                } => {
                    finish_stream_at_shutdown(&mut live, &tx, &manager, &id, last_id).await;
                    return;
                }
                () = tx.closed() => return,
            }
        }
    });
    let stream = tokio_stream::wrappers::ReceiverStream::new(rx);
    Ok(Sse::new(stream)
        .keep_alive(KeepAlive::new().interval(SSE_KEEP_ALIVE))
        .into_response())
}

/// How long a follower waits at shutdown for its run's final `state` event before sending the
/// catalogue's view instead: longer than shutdown waits for the run to stop.
const SSE_SHUTDOWN_WAIT: std::time::Duration =
    super::runs::SHUTDOWN_WAIT.saturating_add(std::time::Duration::from_secs(5));

/// At shutdown a follower still learns how its run ended: the live events up to the terminal
/// `state` one (shutdown is interrupting the run), or, if none comes in time, one `state` event
/// with the run as the catalogue has it. Then the stream closes.
async fn finish_stream_at_shutdown(
    live: &mut tokio::sync::broadcast::Receiver<RunEvent>,
    tx: &tokio::sync::mpsc::Sender<Result<Event, Infallible>>,
    manager: &super::runs::RunManager,
    id: &str,
    last_id: u64,
) {
    let deadline = tokio::time::Instant::now() + SSE_SHUTDOWN_WAIT;
    loop {
        match tokio::time::timeout_at(deadline, live.recv()).await {
            Ok(Ok(e)) => {
                if e.id <= last_id {
                    continue;
                }
                if tx.send(Ok(sse_event(&e))).await.is_err() || e.terminal {
                    return;
                }
            }
            Ok(Err(tokio::sync::broadcast::error::RecvError::Lagged(_))) => continue,
            Ok(Err(tokio::sync::broadcast::error::RecvError::Closed)) | Err(_) => break,
        }
    }
    if let Ok(Some(view)) = manager.view(id) {
        let data = super::runs::state_payload(&view);
        let _ = tx
            .send(Ok(Event::default().event("state").data(data.to_string())))
            .await;
    }
}

/// The media type of a NumPy `.npy` file: it has no registered one, and it is binary.
pub const NPY_CONTENT_TYPE: &str = "application/octet-stream";
/// The media type of the ASCII PLY point cloud (`format ascii 1.0`): it has no registered one,
/// and it is text.
pub const PLY_CONTENT_TYPE: &str = "text/plain; charset=utf-8";

/// A result file of a finished run, as `GET /v1/runs/{id}/{file}` names it. One list serves
/// the router, the document's `file` enum and the `Content-Type` of the answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub enum ResultFile {
    /// What the run did and measured.
    #[serde(rename = "summary.json")]
    Summary,
    /// What the run was asked to do, resolved.
    #[serde(rename = "spec.json")]
    Spec,
    /// The histograms, one row per pattern.
    #[serde(rename = "histograms.npy")]
    Histograms,
    /// The patterns, one row per pattern.
    #[serde(rename = "patterns.npy")]
    Patterns,
    /// Which histogram bins saturated.
    #[serde(rename = "saturated.npy")]
    Saturated,
    /// The depth map as an image.
    #[serde(rename = "depth.png")]
    DepthPng,
    /// The depth map, metres.
    #[serde(rename = "depth.npy")]
    DepthNpy,
    /// The depth map as an ASCII PLY point cloud.
    #[serde(rename = "pointcloud.ply")]
    PointCloud,
}

impl ResultFile {
    /// Every result file.
    pub const ALL: [ResultFile; 8] = [
        ResultFile::Summary,
        ResultFile::Spec,
        ResultFile::Histograms,
        ResultFile::Patterns,
        ResultFile::Saturated,
        ResultFile::DepthPng,
        ResultFile::DepthNpy,
        ResultFile::PointCloud,
    ];

    /// The file's name in the run folder and in the URL.
    pub fn name(self) -> &'static str {
        match self {
            ResultFile::Summary => "summary.json",
            ResultFile::Spec => "spec.json",
            ResultFile::Histograms => "histograms.npy",
            ResultFile::Patterns => "patterns.npy",
            ResultFile::Saturated => "saturated.npy",
            ResultFile::DepthPng => "depth.png",
            ResultFile::DepthNpy => "depth.npy",
            ResultFile::PointCloud => "pointcloud.ply",
        }
    }

    /// The `Content-Type` it is served with.
    pub fn content_type(self) -> &'static str {
        match self {
            ResultFile::Summary | ResultFile::Spec => "application/json",
            ResultFile::DepthPng => "image/png",
            ResultFile::Histograms
            | ResultFile::Patterns
            | ResultFile::Saturated
            | ResultFile::DepthNpy => NPY_CONTENT_TYPE,
            ResultFile::PointCloud => PLY_CONTENT_TYPE,
        }
    }

    /// The result file of this name, if there is one.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|f| f.name() == name)
    }
}

async fn serve_file(
    state: &AppState,
    id: &str,
    file: &str,
    content_type: &'static str,
    asked: &str,
) -> Result<Response, ApiError> {
    let view = load_view(state, id)?;
    if !view.state.is_terminal() {
        return Err(ApiError::RunNotFinished {
            id: id.to_owned(),
            state: view.state.as_str().into(),
        });
    }
    let path = state.runs().run_dir(id).join(file);
    if file.ends_with(".npy") {
        // A short array (written by an older version, or damaged since) is not served: every
        // reader would trust a header that promises rows the file does not hold.
        let check = path.clone();
        let checked = tokio::task::spawn_blocking(move || storage::npy::check_npy_file(&check))
            .await
            .unwrap_or(Ok(()));
        if let Err(e) = checked {
            if path.exists() {
                tracing::warn!(run = %id, "not serving {}: {e}", path.display());
            }
            return Err(ApiError::ResultNotFound {
                id: id.to_owned(),
                name: asked.to_owned(),
            });
        }
    }
    let f = match tokio::fs::File::open(&path).await {
        Ok(f) => f,
        Err(_) => {
            return Err(ApiError::ResultNotFound {
                id: id.to_owned(),
                name: asked.to_owned(),
            })
        }
    };
    let len = f.metadata().await.map(|m| m.len()).ok();
    // Streamed: a long run's histograms can be larger than memory should hold per request.
    let body = Body::from_stream(tokio_util::io::ReaderStream::new(f));
    let mut r = Response::new(body);
    r.headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    if let Some(len) = len {
        if let Ok(v) = HeaderValue::from_str(&len.to_string()) {
            r.headers_mut().insert(header::CONTENT_LENGTH, v);
        }
    }
    Ok(r)
}

/// A result file of a finished run: `summary.json`, `spec.json`, `histograms.npy`,
/// `patterns.npy`, `saturated.npy`, `depth.png`, `depth.npy`, `pointcloud.ply`.
#[utoipa::path(
    get,
    path = "/v1/runs/{id}/{file}",
    tag = "results",
    params(("id" = String, Path, description = "Run id", pattern = "^r-[A-Za-z0-9-]{1,62}$"), ("file" = ResultFile, Path, description = "Result file name")),
    responses(
        (status = 200, description = "The file: `.json` as application/json, `.png` as image/png, `.npy` (NumPy arrays) as application/octet-stream, `.ply` (ASCII point cloud) as text/plain", content(("application/json"), ("image/png"), ("application/octet-stream"), ("text/plain; charset=utf-8"))),
        (status = 400, description = "`invalid-run-id`: not a run id", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such run or result", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The run has not ended yet", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn run_result(
    State(state): State<AppState>,
    Path((id, file)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    checked_id(&id)?;
    let Some(result) = ResultFile::from_name(&file) else {
        return Err(ApiError::ResultNotFound { id, name: file });
    };
    serve_file(&state, &id, result.name(), result.content_type(), &file).await
}

/// Slice `k` of a finished run: `{k}.npy` (the Cartesian image, f32) or `{k}.png`.
#[utoipa::path(
    get,
    path = "/v1/runs/{id}/slices/{slice}",
    tag = "results",
    params(("id" = String, Path, description = "Run id", pattern = "^r-[A-Za-z0-9-]{1,62}$"), ("slice" = String, Path, description = "`3.npy` or `3.png`", pattern = "^[0-9]{1,9}\\.(npy|png)$")),
    responses(
        (status = 200, description = "The slice: `.npy` (f32 NumPy array) as application/octet-stream, `.png` as image/png", content(("application/octet-stream"), ("image/png"))),
        (status = 400, description = "`invalid-run-id`: not a run id", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such run or slice", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The run has not ended yet", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn run_slice(
    State(state): State<AppState>,
    Path((id, slice)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    checked_id(&id)?;
    let not_found = || ApiError::ResultNotFound {
        id: id.clone(),
        name: format!("slices/{slice}"),
    };
    let (k, ext) = slice.split_once('.').ok_or_else(not_found)?;
    let k: usize = k.parse().map_err(|_| not_found())?;
    let (file, ct) = match ext {
        "npy" => (format!("slice_{k}.npy"), NPY_CONTENT_TYPE),
        "png" => (format!("slice_{k}.png"), "image/png"),
        _ => return Err(not_found()),
    };
    serve_file(&state, &id, &file, ct, &format!("slices/{slice}")).await
}

/// The log-polar image (rings x sectors, f32) of slice `k` of a finished retina run.
#[utoipa::path(
    get,
    path = "/v1/runs/{id}/slices/{slice}/logpolar.npy",
    tag = "results",
    params(("id" = String, Path, description = "Run id", pattern = "^r-[A-Za-z0-9-]{1,62}$"), ("slice" = u32, Path, description = "Slice index")),
    responses(
        (status = 200, description = "The log-polar image (f32 NumPy array)", content_type = "application/octet-stream"),
        (status = 400, description = "`invalid-run-id`: not a run id", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such run or slice (or a Cartesian layout)", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The run has not ended yet", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn run_slice_logpolar(
    State(state): State<AppState>,
    Path((id, k)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    checked_id(&id)?;
    let asked = format!("slices/{k}/logpolar.npy");
    let k: usize = k.parse().map_err(|_| ApiError::ResultNotFound {
        id: id.clone(),
        name: asked.clone(),
    })?;
    serve_file(
        &state,
        &id,
        &format!("slice_{k}_logpolar.npy"),
        NPY_CONTENT_TYPE,
        &asked,
    )
    .await
}

/// A live depth map of the histograms stored so far (while running); the final depth map once
/// the run has ended.
#[utoipa::path(
    get,
    path = "/v1/runs/{id}/preview.png",
    tag = "results",
    params(("id" = String, Path, description = "Run id", pattern = "^r-[A-Za-z0-9-]{1,62}$")),
    responses(
        (status = 200, description = "PNG", content_type = "image/png"),
        (status = 400, description = "`invalid-run-id`: not a run id", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "`run-not-found`: no such run", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn run_preview(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let view = load_view(&state, &id)?;
    let png = |bytes: Bytes| ([(header::CONTENT_TYPE, "image/png")], bytes).into_response();
    // Before any pattern is stored the preview is the empty depth map at the run's image size:
    // a page's <img> and a polling script get an image from the moment the run exists, and the
    // resource a POST created is never "not found".
    let side = view
        .request
        .get("image_size")
        .and_then(serde_json::Value::as_u64)
        .and_then(|n| usize::try_from(n).ok())
        .filter(|n| (1..=4096).contains(n))
        .unwrap_or(crate::run::DEFAULT_IMAGE_SIZE);
    let blank = || {
        crate::render::encode_depth_png(&vec![None; side * side], side)
            .map(|b| png(Bytes::from(b)))
            .map_err(|e| ApiError::Internal {
                message: e.to_string(),
            })
    };
    match state.runs().preview(&id).await {
        LivePreview::Png(bytes) => return Ok(png(bytes)),
        LivePreview::NoDataYet => return blank(),
        LivePreview::Failed(message) => return Err(ApiError::Internal { message }),
        LivePreview::NotActive => {}
    }
    // Not active: read the state now (it may have ended since the lookup above). A run leaves
    // the active slot only after it is recorded ended with its results written.
    let view = load_view(&state, &id)?;
    if !view.state.is_terminal() {
        return blank();
    }
    match tokio::fs::read(state.runs().run_dir(&id).join("depth.png")).await {
        Ok(bytes) => Ok(png(Bytes::from(bytes))),
        // A run that ended before anything could be reconstructed has no depth map.
        Err(_) => blank(),
    }
}

/// Makes the rig safe now: laser disarmed, DMD parked, the active run failed. Never refused for
/// being busy.
#[utoipa::path(
    post,
    path = "/v1/safety/stop",
    tag = "safety",
    responses(
        (status = 200, description = "What the make-safe achieved", body = SafetyStopReport),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn safety_stop(State(state): State<AppState>) -> Json<SafetyStopReport> {
    let report = state.runs().safety_stop().await;
    tracing::warn!(
        run = report.stopped_run.as_deref().unwrap_or("-"),
        laser_disarmed = report.laser_disarmed,
        dmd_parked = report.dmd_parked,
        latency_ms = report.latency_s * 1e3,
        "safety stop"
    );
    Json(report)
}

fn require_sim(state: &AppState) -> Result<(), ApiError> {
    match state.config().backend {
        Backend::Sim | Backend::Emulated => Ok(()),
        b => Err(ApiError::NotSimulated {
            backend: b.as_str().into(),
        }),
    }
}

/// The scene the simulator measures (`paper` until one is put).
#[utoipa::path(
    get,
    path = "/v1/sim/scene",
    tag = "simulator",
    responses(
        (status = 200, description = "The scene", body = SceneView),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "Not a simulated backend", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn get_scene(State(state): State<AppState>) -> Result<Json<SceneView>, ApiError> {
    require_sim(&state)?;
    let scene = state.runs().scene();
    Ok(Json(SceneView {
        name: scene.name.clone(),
        scene: scene.to_json(),
    }))
}

/// Sets the scene: a built-in name as a JSON string (`"pentagram"`) or a scene object in the
/// scene-file format. Image targets may use only the built-in image (`builtin:cameraman`): the
/// API does not read files on the server.
#[utoipa::path(
    put,
    path = "/v1/sim/scene",
    tag = "simulator",
    request_body(content = Object, description = "A built-in scene name (JSON string) or a scene object"),
    responses(
        (status = 200, description = "The new scene", body = SceneView),
        (status = 400, description = "`malformed-body`: not JSON", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "Not a simulated backend", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "`payload-too-large`: the body is larger than `max_body_bytes`", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "The body is not application/json", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Not a valid scene", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn put_scene(
    State(state): State<AppState>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<Json<SceneView>, ApiError> {
    require_sim(&state)?;
    let ct = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    if ct.split(';').next().unwrap_or("").trim() != "application/json" {
        return Err(ApiError::UnsupportedMediaType {
            content_type: if ct.is_empty() {
                "(none)".into()
            } else {
                ct.into()
            },
        });
    }
    // A scene object naming a key twice is refused, as every request body is.
    let value = super::problem::parse_json_unique(&body)?;
    let invalid = |message: String| ApiError::InvalidRequest {
        errors: vec![field("scene", message)],
    };
    let scene = match &value {
        serde_json::Value::String(name) => {
            if !Scene::BUILTIN_NAMES.contains(&name.as_str()) {
                return Err(invalid(format!(
                    "unknown built-in scene `{name}` (built-ins: {})",
                    Scene::BUILTIN_NAMES.join(", ")
                )));
            }
            Scene::builtin(name).map_err(|e| invalid(e.to_string()))?
        }
        serde_json::Value::Object(obj) => {
            if let Some(targets) = obj.get("targets").and_then(|t| t.as_array()) {
                for (i, t) in targets.iter().enumerate() {
                    if let Some(p) = t.get("path").and_then(|p| p.as_str()) {
                        if !p.starts_with("builtin:") {
                            return Err(ApiError::InvalidRequest {
                                errors: vec![field(
                                    &format!("targets[{i}].path"),
                                    "image files are not read over the API; use builtin:cameraman or a scene file with r3dcgi simulate",
                                )],
                            });
                        }
                    }
                }
            }
            let name = obj
                .get("name")
                .and_then(|n| n.as_str())
                .unwrap_or("api")
                .to_owned();
            Scene::from_json_str(&value.to_string(), std::path::Path::new(""), &name)
                .map_err(|e| invalid(e.to_string()))?
        }
        _ => {
            return Err(invalid(
                "expected a built-in scene name (string) or a scene object".into(),
            ))
        }
    };
    let view = SceneView {
        name: scene.name.clone(),
        scene: scene.to_json(),
    };
    state
        .runs()
        .set_scene(scene)
        .map_err(|message| ApiError::Storage { message })?;
    Ok(Json(view))
}

/// Prometheus metrics.
#[utoipa::path(
    get,
    path = "/metrics",
    tag = "service",
    responses(
        (status = 200, description = "The Prometheus text format (0.0.4) unless `Accept` prefers OpenMetrics text (1.0.0)", content(("text/plain; version=0.0.4; charset=utf-8"), ("application/openmetrics-text; version=1.0.0; charset=utf-8"))),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn metrics(State(state): State<AppState>, headers: HeaderMap) -> Response {
    state.runs().refresh_metrics();
    let format = super::metrics::Exposition::for_accept(
        headers.get(header::ACCEPT).and_then(|v| v.to_str().ok()),
    );
    (
        [
            (header::CONTENT_TYPE, format.content_type()),
            (header::VARY, "accept"),
        ],
        state.metrics().encode_as(format),
    )
        .into_response()
}
