//! RFC 9457 problem details: every error the daemon answers is one `application/problem+json`
//! object, so clients branch on a stable `type` instead of parsing prose.
//!
//! Problem types are URNs of the form `urn:r3dcgi:problem:<name>` (for example
//! `urn:r3dcgi:problem:unauthorized`). A URN, rather than an `https://` address, because there is
//! no documentation site to dereference and RFC 9457 §3.1.1 allows non-resolvable type URIs; the
//! `<name>` part is [`ApiError::kind`] and never changes once released. `title` is the same for
//! every occurrence of a type; `detail` explains this occurrence.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// The media type of every error body (RFC 9457 §3).
pub const PROBLEM_CONTENT_TYPE: &str = "application/problem+json";

/// Prefix of every problem `type`; the suffix is the error's [`ApiError::kind`].
pub const PROBLEM_TYPE_PREFIX: &str = "urn:r3dcgi:problem:";

/// The body of an error response, as RFC 9457 defines it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct Problem {
    /// Stable identifier of the problem class, `urn:r3dcgi:problem:<name>`.
    #[serde(rename = "type")]
    pub problem_type: String,
    /// Short summary, the same for every occurrence of the type.
    pub title: String,
    /// HTTP status code, repeated so the body stands on its own in logs.
    pub status: u16,
    /// What went wrong this time, in words an operator can act on.
    pub detail: String,
    /// The request path the problem is about, when it helps.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub instance: Option<String>,
    /// `invalid-request`: one entry per invalid field; `invalid-query`: the parameter.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub errors: Option<Vec<FieldError>>,
    /// `instrument-busy`: the run that holds the instrument.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub active_run: Option<String>,
    /// `run-not-finished`, `run-finished`, `run-active`: the run's state now.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state: Option<String>,
    /// `limit-exceeded`: the config key of the limit (`limits.max_patterns_per_run`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub limit: Option<String>,
    /// `limit-exceeded`: what the request would need, in the limit's unit.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub requested: Option<u64>,
    /// `limit-exceeded`: what the limit allows, in the same unit.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub allowed: Option<u64>,
}

/// One invalid field of a request.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct FieldError {
    /// The field, as a JSON path into the body (`layout.rings`, `pulses_per_pattern`).
    pub field: String,
    /// What is wrong with it.
    pub message: String,
}

/// Everything a request can fail with; each variant maps to one status and one problem type.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ApiError {
    /// No `Authorization: Bearer` header where one is required.
    #[error("this request needs `Authorization: Bearer <token>`")]
    MissingToken,
    /// A bearer token was given but matches none of the configured ones.
    #[error("the bearer token is not valid")]
    InvalidToken,
    /// No route has this path.
    #[error("no resource at `{path}`")]
    NotFound {
        /// The request path.
        path: String,
    },
    /// The path exists but not with this method.
    #[error("`{method}` is not allowed on `{path}`")]
    MethodNotAllowed {
        /// The request method.
        method: String,
        /// The request path.
        path: String,
    },
    /// The request body is larger than the configured limit.
    #[error("the request body is larger than {limit} bytes")]
    PayloadTooLarge {
        /// The limit, bytes.
        limit: usize,
    },
    /// The body is not `application/json`.
    #[error("the body must be `application/json`, not `{content_type}`")]
    UnsupportedMediaType {
        /// The content type given.
        content_type: String,
    },
    /// The body is not well-formed JSON (or not an object).
    #[error("the body is not a JSON object: {message}")]
    MalformedBody {
        /// The parser's message.
        message: String,
    },
    /// A query parameter is unknown, repeated, or has a value it does not take.
    #[error("query parameter `{parameter}`: {message}")]
    InvalidQuery {
        /// The parameter.
        parameter: String,
        /// What is wrong with it, with the values it takes.
        message: String,
    },
    /// One or more fields are invalid.
    #[error("the request has {} invalid field(s): {}", errors.len(), errors.iter().map(|e| format!("{}: {}", e.field, e.message)).collect::<Vec<_>>().join("; "))]
    InvalidRequest {
        /// One entry per field.
        errors: Vec<FieldError>,
    },
    /// Another run holds the instrument.
    #[error("the instrument is busy with run {active_run}; cancel it or wait for it to end")]
    InstrumentBusy {
        /// That run.
        active_run: String,
    },
    /// A calibration holds the instrument.
    #[error("the instrument is busy with a calibration; wait for it to end")]
    CalibrationInProgress,
    /// The calibration id is not a valid id.
    #[error(
        "`{id}` is not a calibration id (letters, digits, `-`, `_`, `.`; not starting with `.`)"
    )]
    InvalidCalibrationId {
        /// What was given.
        id: String,
    },
    /// No calibration has this id.
    #[error("no calibration `{id}`")]
    CalibrationNotFound {
        /// The id.
        id: String,
    },
    /// The calibration sequence ran but failed (a device, the interlock, or data that allow no
    /// estimate); nothing was stored.
    #[error("{message}")]
    CalibrationFailed {
        /// Why.
        message: String,
    },
    /// The calibration did not end within its deadline; it was stopped and the rig made safe.
    #[error(
        "the calibration did not end within {seconds} s; it was stopped and nothing was stored"
    )]
    CalibrationTimeout {
        /// The deadline, s.
        seconds: u64,
    },
    /// The interlock does not permit emission.
    #[error("{message}")]
    InterlockOpen {
        /// Why.
        message: String,
    },
    /// A device is not connected.
    #[error("{message}")]
    DeviceUnavailable {
        /// Which and why.
        message: String,
    },
    /// The daemon is shutting down.
    #[error("the daemon is shutting down and takes no new runs")]
    ShuttingDown,
    /// A make-safe could not confirm the laser disarmed: runs and calibrations are refused until
    /// an operator acknowledges it and a make-safe confirms (`POST /v1/safety/acknowledge`).
    #[error("{message}")]
    UnsafeLatched {
        /// What latched and what to do.
        message: String,
    },
    /// The run id is not a valid id (it could never name a run).
    #[error("`{id}` is not a run id (expected r-<time>-<hex>)")]
    InvalidRunId {
        /// What was given.
        id: String,
    },
    /// No run has this id.
    #[error("no run `{id}`")]
    RunNotFound {
        /// The id.
        id: String,
    },
    /// The run has no such result (yet).
    #[error("run `{id}` has no result `{name}`")]
    ResultNotFound {
        /// The run.
        id: String,
        /// The result asked for.
        name: String,
    },
    /// The run's results are written once it has ended.
    #[error(
        "run `{id}` is {state}: its results are written when it ends (use /preview.png meanwhile)"
    )]
    RunNotFinished {
        /// The run.
        id: String,
        /// Its state.
        state: String,
    },
    /// The run has ended already.
    #[error("run `{id}` has already ended ({state})")]
    RunFinished {
        /// The run.
        id: String,
        /// Its state.
        state: String,
    },
    /// The `Idempotency-Key` header is unusable.
    #[error("invalid Idempotency-Key: {message}")]
    InvalidIdempotencyKey {
        /// What is wrong.
        message: String,
    },
    /// The key was used before with another request.
    #[error("Idempotency-Key `{key}` was used for run {run} with a different request")]
    IdempotencyKeyReused {
        /// The key.
        key: String,
        /// The run created with it.
        run: String,
    },
    /// The endpoint exists only with the simulated backends.
    #[error("the daemon runs on the {backend} backend: there is no simulated scene")]
    NotSimulated {
        /// The backend.
        backend: String,
    },
    /// What the request would create exceeds a configured limit (`[limits]`); nothing was
    /// created.
    #[error("{detail}")]
    LimitExceeded {
        /// The config key of the limit, dotted (`limits.max_run_bytes`).
        limit: String,
        /// What the request would need, in the limit's unit.
        requested: u64,
        /// What the limit allows.
        allowed: u64,
        /// The sentence shown to the client; it names the limit key.
        detail: String,
    },
    /// The run is queued or running: it cannot be deleted until it has ended.
    #[error("run `{id}` is {state}: cancel it or wait for it to end before deleting it")]
    RunActive {
        /// The run.
        id: String,
        /// Its state.
        state: String,
    },
    /// The run would not fit in the data directory's free space minus the reserve.
    #[error("insufficient storage: {message}")]
    InsufficientStorage {
        /// What the run needs and what is free.
        message: String,
    },
    /// Storage failed.
    #[error("storage failed: {message}")]
    Storage {
        /// What went wrong.
        message: String,
    },
    /// A bug or an unexpected failure; the detail shown to clients is generic.
    #[error("internal error")]
    Internal {
        /// What happened, for the log only.
        message: String,
    },
}

impl ApiError {
    /// Stable, machine-readable name; also the suffix of the problem `type`.
    pub fn kind(&self) -> &'static str {
        match self {
            ApiError::MissingToken | ApiError::InvalidToken => "unauthorized",
            ApiError::NotFound { .. } => "not-found",
            ApiError::MethodNotAllowed { .. } => "method-not-allowed",
            ApiError::PayloadTooLarge { .. } => "payload-too-large",
            ApiError::UnsupportedMediaType { .. } => "unsupported-media-type",
            ApiError::MalformedBody { .. } => "malformed-body",
            ApiError::InvalidQuery { .. } => "invalid-query",
            ApiError::InvalidRequest { .. } => "invalid-request",
            ApiError::InstrumentBusy { .. } | ApiError::CalibrationInProgress => "instrument-busy",
            ApiError::InvalidCalibrationId { .. } => "invalid-calibration-id",
            ApiError::CalibrationNotFound { .. } => "calibration-not-found",
            ApiError::CalibrationFailed { .. } => "calibration-failed",
            ApiError::CalibrationTimeout { .. } => "calibration-timeout",
            ApiError::InterlockOpen { .. } => "interlock",
            ApiError::DeviceUnavailable { .. } => "device-unavailable",
            ApiError::ShuttingDown => "shutting-down",
            ApiError::UnsafeLatched { .. } => "unsafe-latched",
            ApiError::InvalidRunId { .. } => "invalid-run-id",
            ApiError::RunNotFound { .. } => "run-not-found",
            ApiError::ResultNotFound { .. } => "result-not-found",
            ApiError::RunNotFinished { .. } => "run-not-finished",
            ApiError::RunFinished { .. } => "run-finished",
            ApiError::InvalidIdempotencyKey { .. } => "invalid-idempotency-key",
            ApiError::IdempotencyKeyReused { .. } => "idempotency-key-reused",
            ApiError::NotSimulated { .. } => "not-simulated",
            ApiError::LimitExceeded { .. } => "limit-exceeded",
            ApiError::RunActive { .. } => "run-active",
            ApiError::Storage { .. } => "storage",
            ApiError::InsufficientStorage { .. } => "insufficient-storage",
            ApiError::Internal { .. } => "internal",
        }
    }

    /// The HTTP status this error is answered with.
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::MissingToken | ApiError::InvalidToken => StatusCode::UNAUTHORIZED,
            ApiError::NotFound { .. } => StatusCode::NOT_FOUND,
            ApiError::MethodNotAllowed { .. } => StatusCode::METHOD_NOT_ALLOWED,
            ApiError::PayloadTooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::UnsupportedMediaType { .. } => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::MalformedBody { .. }
            | ApiError::InvalidQuery { .. }
            | ApiError::InvalidRunId { .. }
            | ApiError::InvalidIdempotencyKey { .. }
            | ApiError::InvalidCalibrationId { .. } => StatusCode::BAD_REQUEST,
            // A limit: the body is small and well-formed (so not 413); what it asks for is
            // more than this daemon is configured to store.
            ApiError::InvalidRequest { .. }
            | ApiError::IdempotencyKeyReused { .. }
            | ApiError::LimitExceeded { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::InstrumentBusy { .. }
            | ApiError::CalibrationInProgress
            | ApiError::InterlockOpen { .. }
            | ApiError::RunNotFinished { .. }
            | ApiError::RunFinished { .. }
            | ApiError::RunActive { .. }
            | ApiError::UnsafeLatched { .. }
            | ApiError::NotSimulated { .. } => StatusCode::CONFLICT,
            ApiError::DeviceUnavailable { .. } | ApiError::ShuttingDown => {
                StatusCode::SERVICE_UNAVAILABLE
            }
            ApiError::RunNotFound { .. }
            | ApiError::ResultNotFound { .. }
            | ApiError::CalibrationNotFound { .. } => StatusCode::NOT_FOUND,
            // The rig could not complete the sequence: the server's failure, but not a bug, so
            // the detail is shown (it names the device and operation).
            ApiError::CalibrationFailed { .. } => StatusCode::BAD_GATEWAY,
            ApiError::CalibrationTimeout { .. } => StatusCode::GATEWAY_TIMEOUT,
            ApiError::Storage { .. } | ApiError::Internal { .. } => {
                StatusCode::INTERNAL_SERVER_ERROR
            }
            ApiError::InsufficientStorage { .. } => StatusCode::INSUFFICIENT_STORAGE,
        }
    }

    /// The fixed title of the problem type.
    pub fn title(&self) -> &'static str {
        match self {
            ApiError::MissingToken | ApiError::InvalidToken => "Unauthorized",
            ApiError::NotFound { .. } => "Not found",
            ApiError::MethodNotAllowed { .. } => "Method not allowed",
            ApiError::PayloadTooLarge { .. } => "Payload too large",
            ApiError::UnsupportedMediaType { .. } => "Unsupported media type",
            ApiError::MalformedBody { .. } => "Malformed body",
            ApiError::InvalidQuery { .. } => "Invalid query",
            ApiError::InvalidRequest { .. } => "Invalid request",
            ApiError::InstrumentBusy { .. } | ApiError::CalibrationInProgress => "Instrument busy",
            ApiError::InvalidCalibrationId { .. } => "Invalid calibration id",
            ApiError::CalibrationNotFound { .. } => "Calibration not found",
            ApiError::CalibrationFailed { .. } => "Calibration failed",
            ApiError::CalibrationTimeout { .. } => "Calibration timed out",
            ApiError::InterlockOpen { .. } => "Emission not permitted",
            ApiError::DeviceUnavailable { .. } => "Device unavailable",
            ApiError::ShuttingDown => "Shutting down",
            ApiError::UnsafeLatched { .. } => "Latched unsafe",
            ApiError::InvalidRunId { .. } => "Invalid run id",
            ApiError::RunNotFound { .. } => "Run not found",
            ApiError::ResultNotFound { .. } => "Result not found",
            ApiError::RunNotFinished { .. } => "Run not finished",
            ApiError::RunFinished { .. } => "Run already ended",
            ApiError::InvalidIdempotencyKey { .. } => "Invalid idempotency key",
            ApiError::IdempotencyKeyReused { .. } => "Idempotency key reused",
            ApiError::NotSimulated { .. } => "Not simulated",
            ApiError::LimitExceeded { .. } => "Limit exceeded",
            ApiError::RunActive { .. } => "Run active",
            ApiError::Storage { .. } => "Storage failure",
            ApiError::InsufficientStorage { .. } => "Insufficient storage",
            ApiError::Internal { .. } => "Internal error",
        }
    }

    /// The problem body; internal details stay out of it (they go to the log).
    pub fn problem(&self) -> Problem {
        let instance = match self {
            ApiError::NotFound { path } | ApiError::MethodNotAllowed { path, .. } => {
                Some(path.clone())
            }
            ApiError::RunNotFound { id }
            | ApiError::ResultNotFound { id, .. }
            | ApiError::RunNotFinished { id, .. }
            | ApiError::RunFinished { id, .. }
            | ApiError::RunActive { id, .. } => Some(format!("/v1/runs/{id}")),
            ApiError::CalibrationNotFound { id } => Some(format!("/v1/calibrations/{id}")),
            _ => None,
        };
        Problem {
            problem_type: format!("{PROBLEM_TYPE_PREFIX}{}", self.kind()),
            title: self.title().to_owned(),
            status: self.status().as_u16(),
            detail: self.to_string(),
            instance,
            errors: match self {
                ApiError::InvalidRequest { errors } => Some(errors.clone()),
                ApiError::InvalidQuery { parameter, message } => Some(vec![FieldError {
                    field: parameter.clone(),
                    message: message.clone(),
                }]),
                _ => None,
            },
            active_run: match self {
                ApiError::InstrumentBusy { active_run } => Some(active_run.clone()),
                _ => None,
            },
            state: match self {
                ApiError::RunNotFinished { state, .. }
                | ApiError::RunFinished { state, .. }
                | ApiError::RunActive { state, .. } => Some(state.clone()),
                _ => None,
            },
            limit: match self {
                ApiError::LimitExceeded { limit, .. } => Some(limit.clone()),
                _ => None,
            },
            requested: match self {
                ApiError::LimitExceeded { requested, .. } => Some(*requested),
                _ => None,
            },
            allowed: match self {
                ApiError::LimitExceeded { allowed, .. } => Some(*allowed),
                _ => None,
            },
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        match &self {
            ApiError::Internal { message } | ApiError::Storage { message } => {
                tracing::error!(kind = self.kind(), "{message}");
            }
            _ => {}
        }
        let body = serde_json::to_vec(&self.problem()).unwrap_or_default();
        let mut response = (self.status(), body).into_response();
        let headers = response.headers_mut();
        headers.insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static(PROBLEM_CONTENT_TYPE),
        );
        // RFC 6750 §3: a challenge on every 401; `invalid_token` tells a client its token (not
        // its request) is what to fix.
        match self {
            ApiError::MissingToken => {
                headers.insert(
                    header::WWW_AUTHENTICATE,
                    HeaderValue::from_static("Bearer realm=\"r3dcgi\""),
                );
            }
            ApiError::InvalidToken => {
                headers.insert(
                    header::WWW_AUTHENTICATE,
                    HeaderValue::from_static("Bearer realm=\"r3dcgi\", error=\"invalid_token\""),
                );
            }
            _ => {}
        }
        response
    }
}

/// Reads a request body that must be one JSON object: `application/json` (any parameters) or
/// 415, readable JSON or 400, an object or 400. The typed extractors of `POST /v1/runs` and
/// `POST /v1/calibrations` share it, so both answer a wrong body the same way before their own
/// field checks.
pub async fn json_object_body<S: Send + Sync>(
    req: axum::extract::Request,
    state: &S,
) -> Result<serde_json::Value, ApiError> {
    use axum::extract::FromRequest as _;
    let content_type = req
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_owned();
    let essence = content_type
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    if essence != "application/json" {
        return Err(ApiError::UnsupportedMediaType {
            content_type: if content_type.is_empty() {
                "(none)".into()
            } else {
                content_type
            },
        });
    }
    let body = axum::body::Bytes::from_request(req, state)
        .await
        .map_err(|e| ApiError::MalformedBody {
            message: e.body_text(),
        })?;
    let value = parse_json_unique(&body)?;
    if !value.is_object() {
        return Err(ApiError::MalformedBody {
            message: "expected an object".into(),
        });
    }
    Ok(value)
}

/// Parses a JSON document the way [`serde_json::from_slice`] does, but refuses an object that
/// names one key twice: RFC 8259 §4 leaves the meaning of duplicate names undefined (parsers
/// differ on which one wins), so a body like `{"sampling_ratio": 0.5, "sampling_ratio": 99999}`
/// could mean one run to a proxy that checked it and another to this daemon. The duplicate is an
/// `invalid-request` naming the key's path (`layout.cols`, `targets[2].path`); anything else
/// unreadable is `malformed-body`.
pub fn parse_json_unique(bytes: &[u8]) -> Result<serde_json::Value, ApiError> {
    use serde::de::DeserializeSeed as _;
    let duplicate = std::cell::RefCell::new(None);
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let parsed = UniqueKeys {
        path: String::new(),
        duplicate: &duplicate,
    }
    .deserialize(&mut de)
    .and_then(|value| de.end().map(|()| value));
    match (parsed, duplicate.into_inner()) {
        (Ok(value), _) => Ok(value),
        (Err(_), Some(path)) => Err(ApiError::InvalidRequest {
            errors: vec![FieldError {
                message: format!(
                    "`{path}` is given more than once in its object; give each key once"
                ),
                field: path,
            }],
        }),
        (Err(e), None) => Err(ApiError::MalformedBody {
            message: e.to_string(),
        }),
    }
}

/// Builds a [`serde_json::Value`] while it is parsed, remembering where it is (`path`) so a
/// duplicate key can be named; the first duplicate found is left in `duplicate`.
struct UniqueKeys<'a> {
    path: String,
    duplicate: &'a std::cell::RefCell<Option<String>>,
}

impl UniqueKeys<'_> {
    fn child(&self, path: String) -> Self {
        UniqueKeys {
            path,
            duplicate: self.duplicate,
        }
    }
}

impl<'de> serde::de::DeserializeSeed<'de> for UniqueKeys<'_> {
    type Value = serde_json::Value;

    fn deserialize<D: serde::Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_any(self)
    }
}

impl<'de> serde::de::Visitor<'de> for UniqueKeys<'_> {
    type Value = serde_json::Value;

    fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("a JSON value")
    }

    fn visit_bool<E>(self, v: bool) -> Result<Self::Value, E> {
        Ok(serde_json::Value::Bool(v))
    }

    fn visit_i64<E>(self, v: i64) -> Result<Self::Value, E> {
        Ok(serde_json::Value::from(v))
    }

    fn visit_u64<E>(self, v: u64) -> Result<Self::Value, E> {
        Ok(serde_json::Value::from(v))
    }

    fn visit_f64<E>(self, v: f64) -> Result<Self::Value, E> {
        // JSON text has no NaN or infinity, so this is always a number.
        Ok(serde_json::Number::from_f64(v)
            .map_or(serde_json::Value::Null, serde_json::Value::Number))
    }

    fn visit_str<E>(self, v: &str) -> Result<Self::Value, E> {
        Ok(serde_json::Value::String(v.to_owned()))
    }

    fn visit_string<E>(self, v: String) -> Result<Self::Value, E> {
        Ok(serde_json::Value::String(v))
    }

    fn visit_unit<E>(self) -> Result<Self::Value, E> {
        Ok(serde_json::Value::Null)
    }

    fn visit_none<E>(self) -> Result<Self::Value, E> {
        Ok(serde_json::Value::Null)
    }

    fn visit_some<D: serde::Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_any(self)
    }

    fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
        let mut items = Vec::new();
        while let Some(v) =
            seq.next_element_seed(self.child(format!("{}[{}]", self.path, items.len())))?
        {
            items.push(v);
        }
        Ok(serde_json::Value::Array(items))
    }

    fn visit_map<A: serde::de::MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        use serde::de::Error as _;
        let mut object = serde_json::Map::new();
        while let Some(key) = map.next_key::<String>()? {
            let path = if self.path.is_empty() {
                key.clone()
            } else {
                format!("{}.{key}", self.path)
            };
            if object.contains_key(&key) {
                let message = format!("duplicate key `{path}`");
                *self.duplicate.borrow_mut() = Some(path);
                return Err(A::Error::custom(message));
            }
            let value = map.next_value_seed(self.child(path))?;
            object.insert(key, value);
        }
        Ok(serde_json::Value::Object(object))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn problem_type_is_the_kind_under_the_urn_prefix() {
        let p = ApiError::NotFound { path: "/x".into() }.problem();
        assert_eq!(p.problem_type, "urn:r3dcgi:problem:not-found");
        assert_eq!(p.status, 404);
        assert_eq!(p.instance.as_deref(), Some("/x"));
    }

    #[test]
    fn duplicate_keys_are_named_by_their_path_and_other_json_reads_as_serde_json_does() {
        let dup = |text: &str| match parse_json_unique(text.as_bytes()) {
            Err(ApiError::InvalidRequest { errors }) => errors[0].field.clone(),
            other => panic!("{text}: expected a duplicate, got {other:?}"),
        };
        assert_eq!(
            dup(r#"{"sampling_ratio": 0.5, "sampling_ratio": 99999}"#),
            "sampling_ratio"
        );
        assert_eq!(
            dup(r#"{"layout": {"cols": 8, "rows": 8, "cols": 9}}"#),
            "layout.cols"
        );
        assert_eq!(dup(r#"{"t": [{}, {"p": 1, "p": 1}]}"#), "t[1].p");
        let text =
            r#"{"a": [1, -2, 3.5e-3, "x", null, true, {"b": {}}], "c": 18446744073709551615}"#;
        let ours = parse_json_unique(text.as_bytes()).expect("valid");
        let theirs: serde_json::Value = serde_json::from_str(text).expect("valid");
        assert_eq!(ours, theirs);
        for bad in ["{", "{\"a\": 1} x", "", "[1,]"] {
            assert!(
                matches!(
                    parse_json_unique(bad.as_bytes()),
                    Err(ApiError::MalformedBody { .. })
                ),
                "{bad}"
            );
        }
    }

    proptest::proptest! {
        /// Any JSON serde_json reads is read the same (its maps have unique keys by
        /// construction, so nothing is refused).
        #[test]
        fn unique_key_parsing_agrees_with_serde_json(v in json_value()) {
            let text = v.to_string();
            let ours = parse_json_unique(text.as_bytes());
            proptest::prop_assert_eq!(ours.ok(), Some(v));
        }
    }

    fn json_value() -> impl proptest::strategy::Strategy<Value = serde_json::Value> {
        use proptest::prelude::*;
        let leaf = prop_oneof![
            Just(serde_json::Value::Null),
            any::<bool>().prop_map(serde_json::Value::Bool),
            any::<i64>().prop_map(serde_json::Value::from),
            any::<u64>().prop_map(serde_json::Value::from),
            (-1e300f64..1e300).prop_map(serde_json::Value::from),
            "[a-z\\\"]{0,6}".prop_map(serde_json::Value::String),
        ];
        leaf.prop_recursive(4, 32, 6, |inner| {
            prop_oneof![
                proptest::collection::vec(inner.clone(), 0..6).prop_map(serde_json::Value::Array),
                proptest::collection::btree_map("[a-z]{1,3}", inner, 0..6)
                    .prop_map(|m| serde_json::Value::Object(m.into_iter().collect())),
            ]
        })
    }

    #[test]
    fn internal_detail_is_masked() {
        let p = ApiError::Internal {
            message: "secret path /etc/x".into(),
        }
        .problem();
        assert!(!p.detail.contains("secret"));
    }
}
