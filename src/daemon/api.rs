//! REST v1: the router, its handlers and the OpenAPI description generated from them.
//!
//! Every handler carries a `#[utoipa::path]` so the served `/v1/openapi.json` (and the committed
//! `openapi.json`, checked by a test) cannot drift from the code.

use super::auth;
use super::calibrations_api;
use super::config::BackendChoice;
use super::problem::{ApiError, FieldError, Problem};
use super::runs::{Progress, RunView, SafetyStopReport};
use super::runs_api;
use super::AppState;
use axum::extract::{DefaultBodyLimit, Request, State};
use axum::http::{header, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Duration;
use tower_http::trace::TraceLayer;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi, ToSchema};

/// Longest a device discovery may take before `/v1/devices` answers without it (a wedged USB
/// stack must not hang the API).
pub const DISCOVERY_TIMEOUT: Duration = Duration::from_secs(5);

/// `GET /v1/health`: the process is up and serving.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Health {
    /// Always `ok` (a dead process answers nothing).
    pub status: String,
    /// The daemon's version.
    pub version: String,
    /// Seconds since the daemon started.
    pub uptime_s: f64,
}

/// One readiness check.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Check {
    /// Whether the check passed.
    pub ok: bool,
    /// What was checked and, on failure, why it failed.
    pub detail: String,
}

/// The interlock as the daemon sees it.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Interlock {
    /// Whether the laser may emit during a run.
    pub emission_permitted: bool,
    /// Where that comes from (`config`: `safety.emission_permitted`; an input file if set).
    pub source: String,
    /// Why emission is not permitted, if it is not.
    pub detail: Option<String>,
}

/// `GET /v1/ready`: whether the daemon can take runs now.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Ready {
    /// `storage`, `backend` and `safety` all passed. The interlock is reported but does not make the
    /// daemon unready: reads, and runs on a permitting interlock later, still work.
    pub ready: bool,
    /// The data directory is writable.
    pub storage: Check,
    /// The device backend is available.
    pub backend: Check,
    /// Not latched unsafe: every make-safe so far confirmed the laser disarmed, or an operator
    /// acknowledged the one that did not (`POST /v1/safety/acknowledge`).
    pub safety: Check,
    /// The interlock.
    pub interlock: Interlock,
}

/// One device of the configured backend.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Device {
    /// `dmd`, `pulser` or `detector`.
    pub role: String,
    /// `sim` or `emulated`.
    pub backend: String,
    /// What the device is.
    pub model: String,
    /// Its identity string.
    pub identity: String,
    /// `connected` or `disconnected`.
    pub state: String,
}

/// A USB or serial device found on this machine (what `r3dcgi devices` lists).
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct DiscoveredDevice {
    /// `usb` or `serial`.
    pub bus: String,
    /// What r3dcgi would use it as (`dmd`, `serial-port`).
    pub candidate: String,
    /// USB bus/address or serial port path.
    pub location: String,
    /// USB vendor id, if known.
    pub vid: Option<u16>,
    /// USB product id, if known.
    pub pid: Option<u16>,
    /// USB serial number, if known.
    pub serial_number: Option<String>,
    /// Product or manufacturer strings, if known.
    pub description: Option<String>,
    /// Whether it could be opened now.
    pub usable: bool,
    /// Why it cannot be opened, if it cannot.
    pub reason: Option<String>,
}

impl From<r3dcgi_drivers::discovery::FoundDevice> for DiscoveredDevice {
    fn from(d: r3dcgi_drivers::discovery::FoundDevice) -> Self {
        Self {
            bus: d.bus.to_owned(),
            candidate: d.candidate.to_owned(),
            location: d.location,
            vid: d.vid,
            pid: d.pid,
            serial_number: d.serial_number,
            description: d.description,
            usable: d.usable,
            reason: d.reason,
        }
    }
}

/// `GET /v1/devices`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Devices {
    /// The configured backend, `sim` or `emulated`.
    pub backend: String,
    /// The devices runs use.
    pub devices: Vec<Device>,
    /// Real hardware found on this machine, for setting up a rig (not used by runs yet).
    pub discovered: Vec<DiscoveredDevice>,
    /// Why discovery gave no answer, if it did not.
    pub discovery_error: Option<String>,
}

/// The OpenAPI 3.1 description of REST v1.
#[derive(OpenApi)]
#[openapi(
    info(
        title = "r3dcgi acquisition daemon",
        description = "REST v1 of `r3dcgi serve`. Errors are RFC 9457 `application/problem+json` with `type` = `urn:r3dcgi:problem:<name>`."
    ),
    paths(
        health,
        ready,
        devices,
        openapi_json,
        runs_api::post_run,
        runs_api::list_runs,
        runs_api::get_run,
        super::retention::delete_run,
        super::retention::patch_run,
        runs_api::cancel_run,
        runs_api::run_events,
        runs_api::run_result,
        runs_api::run_slice,
        runs_api::run_slice_logpolar,
        runs_api::run_preview,
        runs_api::safety_stop,
        super::safety::acknowledge,
        runs_api::get_scene,
        runs_api::put_scene,
        runs_api::metrics,
        calibrations_api::post_calibration,
        calibrations_api::list_calibrations,
        calibrations_api::get_calibration
    ),
    components(schemas(
        Health,
        Ready,
        Check,
        Interlock,
        Devices,
        Device,
        DiscoveredDevice,
        Problem,
        FieldError,
        runs_api::RunRequest,
        crate::imaging::layout::LayoutSpec,
        crate::imaging::patterns::PatternFamily,
        crate::imaging::recon::Method,
        runs_api::ResultFile,
        crate::storage::RunState,
        runs_api::RunCreated,
        super::retention::RunPatch,
        runs_api::RunList,
        runs_api::SceneView,
        RunView,
        Progress,
        SafetyStopReport,
        super::runs::AcknowledgeReport,
        super::safety::Latched,
        calibrations_api::CalibrationRequest,
        calibrations_api::CalibrationList,
        crate::calibration::store::CalibrationListing
    )),
    modifiers(&BearerSecurity, &ClosedLayoutKinds),
    security(("bearer" = [])),
    tags((name = "service", description = "Liveness, readiness, metrics and the API description"),
         (name = "devices", description = "The rig's devices"),
         (name = "runs", description = "Acquisitions: one at a time"),
         (name = "results", description = "What a run produced"),
         (name = "safety", description = "Make the rig safe"),
         (name = "calibrations", description = "Measured calibrations of the rig (dark floor, flat field, time zero, response)"),
         (name = "simulator", description = "The simulated scene"))
)]
pub struct ApiDoc;

/// Adds the `bearer` security scheme the operations refer to.
struct BearerSecurity;

impl Modify for BearerSecurity {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
    }
}

/// Closes each kind of `LayoutSpec` to unknown fields, as its `#[serde(deny_unknown_fields)]`
/// does: utoipa marks a struct so, but not the variants of an internally tagged enum.
struct ClosedLayoutKinds;

impl Modify for ClosedLayoutKinds {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::schema::{AdditionalProperties, Schema};
        use utoipa::openapi::RefOr;
        let Some(components) = openapi.components.as_mut() else {
            return;
        };
        if let Some(RefOr::T(Schema::OneOf(kinds))) = components.schemas.get_mut("LayoutSpec") {
            for kind in &mut kinds.items {
                if let RefOr::T(Schema::Object(object)) = kind {
                    object.additional_properties =
                        Some(Box::new(AdditionalProperties::FreeForm(false)));
                }
            }
        }
    }
}

/// The links from an answer that names a resource to the operations on it (OpenAPI 3.1 §4.8.20):
/// generated clients and stateful fuzzers follow a new run's `id` into its reads and its cancel.
/// Each entry: the path and method answering, its status, the linked operation id, and the
/// linked operation's parameter with the answer's value it takes.
pub const RESOURCE_LINKS: &[(&str, &str, &str, &str, &str, &str)] = &[
    (
        "/v1/runs",
        "post",
        "202",
        "get_run",
        "id",
        "$response.body#/id",
    ),
    (
        "/v1/runs",
        "post",
        "202",
        "cancel_run",
        "id",
        "$response.body#/id",
    ),
    (
        "/v1/runs",
        "post",
        "202",
        "run_events",
        "id",
        "$response.body#/id",
    ),
    (
        "/v1/runs",
        "post",
        "202",
        "run_preview",
        "id",
        "$response.body#/id",
    ),
    (
        "/v1/runs",
        "post",
        "202",
        "run_result",
        "id",
        "$response.body#/id",
    ),
    (
        "/v1/runs",
        "post",
        "202",
        "run_slice",
        "id",
        "$response.body#/id",
    ),
    (
        "/v1/runs/{id}",
        "get",
        "200",
        "run_result",
        "id",
        "$response.body#/id",
    ),
    (
        "/v1/runs/{id}",
        "get",
        "200",
        "run_slice_logpolar",
        "id",
        "$response.body#/id",
    ),
    (
        "/v1/runs/{id}/cancel",
        "post",
        "200",
        "get_run",
        "id",
        "$response.body#/id",
    ),
    (
        "/v1/calibrations",
        "post",
        "201",
        "get_calibration",
        "id",
        "$response.body#/id",
    ),
];

/// The OpenAPI document as pretty JSON with a final newline: what `r3dcgi serve
/// --print-openapi` prints and the committed `openapi.json` holds.
pub fn openapi_json_string() -> String {
    let mut s =
        serde_json::to_string_pretty(&openapi_document()).unwrap_or_else(|_| "{}".to_owned());
    s.push('\n');
    s
}

/// The OpenAPI document served and committed: [`ApiDoc`] with [`RESOURCE_LINKS`]. The links are
/// added to the JSON because utoipa 5 writes a link's `operationId` as `operation_id`, which no
/// tool reads.
pub fn openapi_document() -> serde_json::Value {
    let mut doc = serde_json::to_value(ApiDoc::openapi()).unwrap_or_default();
    for &(path, method, status, target, parameter, value) in RESOURCE_LINKS {
        let Some(response) = doc
            .pointer_mut(&format!(
                "/paths/{}/{method}/responses/{status}",
                path.replace('~', "~0").replace('/', "~1")
            ))
            .and_then(serde_json::Value::as_object_mut)
        else {
            continue;
        };
        let links = response
            .entry("links")
            .or_insert_with(|| serde_json::json!({}));
        if let Some(links) = links.as_object_mut() {
            links.insert(
                target.to_owned(),
                serde_json::json!({"operationId": target, "parameters": {parameter: value}}),
            );
        }
    }
    doc
}

/// The whole HTTP surface. Layers, outermost first: tracing, the body-size limit (413 before
/// anything reads a body), access control (before routing, so unknown paths are not revealed to
/// clients without a token), then the routes with problem+json fallbacks for 404 and 405.
pub fn router(state: AppState) -> Router {
    let limit = state.config().max_body_bytes;
    let metrics = state.metrics().clone();
    Router::new()
        .route("/v1/health", get(health))
        .route("/v1/ready", get(ready))
        .route("/v1/devices", get(devices))
        .route("/v1/openapi.json", get(openapi_json))
        .route(
            "/v1/runs",
            post(runs_api::post_run).get(runs_api::list_runs),
        )
        .route(
            "/v1/runs/{id}",
            get(runs_api::get_run)
                .delete(super::retention::delete_run)
                .patch(super::retention::patch_run),
        )
        .route("/v1/runs/{id}/cancel", post(runs_api::cancel_run))
        .route("/v1/runs/{id}/events", get(runs_api::run_events))
        .route("/v1/runs/{id}/preview.png", get(runs_api::run_preview))
        .route("/v1/runs/{id}/slices/{slice}", get(runs_api::run_slice))
        .route(
            "/v1/runs/{id}/slices/{slice}/logpolar.npy",
            get(runs_api::run_slice_logpolar),
        )
        .route("/v1/runs/{id}/{file}", get(runs_api::run_result))
        .route("/v1/safety/stop", post(runs_api::safety_stop))
        .route("/v1/safety/acknowledge", post(super::safety::acknowledge))
        .route(
            "/v1/calibrations",
            post(calibrations_api::post_calibration).get(calibrations_api::list_calibrations),
        )
        .route(
            "/v1/calibrations/{id}",
            get(calibrations_api::get_calibration),
        )
        .route(
            "/v1/sim/scene",
            get(runs_api::get_scene).put(runs_api::put_scene),
        )
        .route("/metrics", get(runs_api::metrics))
        .route_layer(middleware::from_fn_with_state(
            metrics,
            super::metrics::track,
        ))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn_with_state(
            state.clone(),
            auth::require_auth,
        ))
        .layer(middleware::from_fn_with_state(state.clone(), body_limit))
        .layer(DefaultBodyLimit::max(limit))
        .layer(TraceLayer::new_for_http())
        .with_state(state)
}

/// Refuses a declared body larger than the limit with a problem. Bodies without a length
/// (chunked) are bounded by [`DefaultBodyLimit`] when an extractor reads them.
async fn body_limit(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let limit = state.config().max_body_bytes;
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok());
    if declared.is_some_and(|n| n > limit as u64) {
        return ApiError::PayloadTooLarge { limit }.into_response();
    }
    next.run(req).await
}

async fn not_found(req: Request) -> ApiError {
    ApiError::NotFound {
        path: req.uri().path().to_owned(),
    }
}

async fn method_not_allowed(req: Request) -> ApiError {
    ApiError::MethodNotAllowed {
        method: req.method().to_string(),
        path: req.uri().path().to_owned(),
    }
}

/// Liveness: answers while the process runs.
#[utoipa::path(
    get,
    path = "/v1/health",
    tag = "service",
    security(()),
    responses((status = 200, description = "The process is alive", body = Health))
)]
pub async fn health(State(state): State<AppState>) -> Json<Health> {
    Json(Health {
        status: "ok".to_owned(),
        version: env!("CARGO_PKG_VERSION").to_owned(),
        uptime_s: state.uptime_s(),
    })
}

/// Readiness: storage writable, backend available, not latched unsafe; reports the interlock.
#[utoipa::path(
    get,
    path = "/v1/ready",
    tag = "service",
    responses(
        (status = 200, description = "Ready to take runs", body = Ready),
        (status = 503, description = "Not ready; the failing check says why", body = Ready),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn ready(State(state): State<AppState>) -> Response {
    let config = state.config();
    let dir = config.data_dir.clone();
    let storage = match tokio::task::spawn_blocking(move || storage_check(&dir)).await {
        Ok(c) => c,
        Err(e) => Check {
            ok: false,
            detail: format!("storage check failed: {e}"),
        },
    };
    let backend = match config.backend {
        BackendChoice::Sim => Check {
            ok: true,
            detail: "simulated devices (always available)".to_owned(),
        },
        BackendChoice::Emulated => Check {
            ok: true,
            detail: "real drivers against emulators (started per run)".to_owned(),
        },
        BackendChoice::Hardware => match state.runs().hardware() {
            Some(hw) if hw.all_connected() => Check {
                ok: true,
                detail: "every device is connected".to_owned(),
            },
            Some(hw) => Check {
                ok: false,
                detail: hw
                    .status()
                    .into_iter()
                    .filter(|d| d.state != "connected")
                    .map(|d| format!("{} ({}) is {}", d.role, d.selector, d.state))
                    .collect::<Vec<_>>()
                    .join("; "),
            },
            None => Check {
                ok: false,
                detail: "no device manager".to_owned(),
            },
        },
    };
    let safety = match state.runs().unsafe_latched() {
        None => Check {
            ok: true,
            detail: "not latched: every make-safe confirmed the laser disarmed".to_owned(),
        },
        Some(latched) => Check {
            ok: false,
            detail: latched.describe(),
        },
    };
    let interlock_ok = state.runs().interlock_permits();
    let body = Ready {
        ready: storage.ok && backend.ok && safety.ok,
        storage,
        backend,
        safety,
        interlock: Interlock {
            emission_permitted: interlock_ok.is_ok(),
            source: match &config.safety.interlock_input {
                Some(p) => format!("config and input {}", p.display()),
                None => "config".to_owned(),
            },
            detail: interlock_ok.err(),
        },
    };
    let status = if body.ready {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (status, Json(body)).into_response()
}

/// Creates the data directory if needed and writes and removes a probe file in it.
fn storage_check(dir: &Path) -> Check {
    let probe = dir.join(".r3dcgi-ready-probe");
    let result = std::fs::create_dir_all(dir)
        .and_then(|()| std::fs::write(&probe, b"ok"))
        .and_then(|()| std::fs::remove_file(&probe));
    match result {
        Ok(()) => Check {
            ok: true,
            detail: format!("{} is writable", dir.display()),
        },
        Err(e) => Check {
            ok: false,
            detail: format!("{} is not writable: {e}", dir.display()),
        },
    }
}

fn backend_devices(backend: BackendChoice) -> Vec<Device> {
    let (kind, items): (&str, [(&str, &str, &str); 3]) = match backend {
        BackendChoice::Sim => (
            "sim",
            [
                (
                    "dmd",
                    "simulated DLP7000 (1024 x 768, 13.68 um)",
                    "sim-dmd-0",
                ),
                (
                    "pulser",
                    "simulated pulse generator and 1550 nm pulsed laser",
                    "sim-pulser-0",
                ),
                (
                    "detector",
                    "simulated time-resolved bucket detector",
                    "sim-detector-0",
                ),
            ],
        ),
        BackendChoice::Emulated | BackendChoice::Hardware => (
            "emulated",
            [
                (
                    "dmd",
                    "DLP Discovery 4100 driver on a USB emulator",
                    "emulated-d4100",
                ),
                (
                    "pulser",
                    "BNC 575 driver on a pseudo-terminal emulator",
                    "emulated-bnc575",
                ),
                (
                    "detector",
                    "histogram-frame detector driver on a pseudo-terminal emulator",
                    "emulated-histogram-frame",
                ),
            ],
        ),
    };
    items
        .into_iter()
        .map(|(role, model, identity)| Device {
            role: role.to_owned(),
            backend: kind.to_owned(),
            model: model.to_owned(),
            identity: identity.to_owned(),
            state: "connected".to_owned(),
        })
        .collect()
}

/// The backend's devices, and the real hardware found on this machine.
#[utoipa::path(
    get,
    path = "/v1/devices",
    tag = "devices",
    responses(
        (status = 200, description = "Devices", body = Devices),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn devices(State(state): State<AppState>) -> Json<Devices> {
    let backend = state.config().backend;
    let found = tokio::time::timeout(
        DISCOVERY_TIMEOUT,
        tokio::task::spawn_blocking(r3dcgi_drivers::discovery::list_devices),
    )
    .await;
    let (discovered, discovery_error) = match found {
        Ok(Ok(list)) => (list.into_iter().map(Into::into).collect(), None),
        Ok(Err(e)) => (Vec::new(), Some(format!("discovery failed: {e}"))),
        Err(_) => (
            Vec::new(),
            Some(format!(
                "discovery took longer than {} s",
                DISCOVERY_TIMEOUT.as_secs()
            )),
        ),
    };
    let devices = match state.runs().hardware() {
        Some(hw) => hw
            .status()
            .into_iter()
            .map(|d| Device {
                role: d.role,
                backend: "hardware".to_owned(),
                model: d.model,
                identity: d
                    .identity
                    .unwrap_or_else(|| format!("{} (not connected)", d.selector)),
                state: d.state,
            })
            .collect(),
        None => backend_devices(backend),
    };
    Json(Devices {
        backend: backend.as_str().to_owned(),
        devices,
        discovered,
        discovery_error,
    })
}

/// This document.
#[utoipa::path(
    get,
    path = "/v1/openapi.json",
    tag = "service",
    security(()),
    responses(
        (status = 200, description = "The OpenAPI 3.1 description of this API", content_type = "application/json"),
        (status = 401, description = "A bearer token was given and is not valid (none is needed)", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn openapi_json() -> Response {
    (
        [(header::CONTENT_TYPE, "application/json")],
        openapi_json_string(),
    )
        .into_response()
}
