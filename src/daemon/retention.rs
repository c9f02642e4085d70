//! Deleting runs: on request (`DELETE /v1/runs/{id}`), and by the retention policy of the
//! config (`[retention]`), which removes the longest-ended runs once they are older than
//! `max_age_days` or while the data directory is larger than `max_total_bytes`. Neither ever
//! touches a run that is queued or running; the policy also spares runs marked kept
//! (`PATCH /v1/runs/{id}` with `{"kept": true}`).
//!
//! A deletion removes the run's folder first and its catalogue row second: if the folder cannot
//! be removed the row stays, so the run is still listed and the deletion can be tried again,
//! rather than leaving a folder no API call can reach.

use super::limits::dir_bytes;
use super::metrics::Metrics;
use super::problem::{json_object_body, ApiError, FieldError, Problem};
use super::runs::{RunManager, RunView};
use super::AppState;
use crate::storage::{self, StorageError};
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::Json;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::Duration;

/// Default `retention.interval_s`: one pass an hour.
pub const DEFAULT_INTERVAL_S: u64 = 3600;

/// Seconds in a day, for `max_age_days`.
const DAY_S: f64 = 86_400.0;

/// `[retention]` of the config. With neither `max_age_days` nor `max_total_bytes` set (the
/// default) nothing is ever deleted by the daemon itself.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RetentionConfig {
    /// Runs that ended longer ago than this are deleted, days (fractions allowed).
    pub max_age_days: Option<f64>,
    /// While the data directory holds more than this, the longest-ended runs are deleted, bytes.
    pub max_total_bytes: Option<u64>,
    /// Time between two passes, s; the first pass runs when the daemon starts.
    pub interval_s: u64,
}

impl Default for RetentionConfig {
    fn default() -> Self {
        Self {
            max_age_days: None,
            max_total_bytes: None,
            interval_s: DEFAULT_INTERVAL_S,
        }
    }
}

impl RetentionConfig {
    /// Whether the policy deletes anything at all.
    pub fn enabled(&self) -> bool {
        self.max_age_days.is_some() || self.max_total_bytes.is_some()
    }

    /// Checks the values; the error names the key (`retention.max_age_days`) and says why.
    pub fn validate(&self) -> Result<(), (String, String)> {
        if let Some(d) = self.max_age_days {
            // A normal positive number: a subnormal age would round to "delete everything".
            if !(d.is_normal() && d > 0.0 && d * DAY_S <= u32::MAX as f64) {
                return Err((
                    "retention.max_age_days".into(),
                    format!("must be a positive number of days (at most ~136 years), got {d}"),
                ));
            }
        }
        if self.max_total_bytes == Some(0) {
            return Err((
                "retention.max_total_bytes".into(),
                "must be at least 1 byte (leave it out for no size limit)".into(),
            ));
        }
        if !(1..=u64::from(u32::MAX)).contains(&self.interval_s) {
            return Err((
                "retention.interval_s".into(),
                format!(
                    "must be 1 ..= {} seconds, got {}",
                    u32::MAX,
                    self.interval_s
                ),
            ));
        }
        Ok(())
    }
}

/// Why a run was deleted: the label of `r3dcgi_runs_deleted_total`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeleteReason {
    /// `DELETE /v1/runs/{id}`.
    Request,
    /// The retention policy.
    Retention,
}

impl DeleteReason {
    /// The label value.
    pub fn as_str(self) -> &'static str {
        match self {
            DeleteReason::Request => "request",
            DeleteReason::Retention => "retention",
        }
    }
}

/// Removes run `id`'s folder, then its catalogue row; counts and logs it. The caller has made
/// sure the run has ended. A folder that is already gone is not an error.
pub fn delete_run_data(
    manager: &RunManager,
    metrics: &Metrics,
    id: &str,
    reason: DeleteReason,
) -> Result<u64, StorageError> {
    let dir = manager.run_dir(id);
    let bytes = dir_bytes(&dir);
    match std::fs::remove_dir_all(&dir) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => {
            return Err(StorageError::Io {
                path: dir.display().to_string(),
                message: e.to_string(),
            })
        }
    }
    manager.catalogue().delete(id)?;
    metrics.run_deleted(reason.as_str());
    tracing::info!(run = %id, reason = reason.as_str(), bytes, "run deleted");
    Ok(bytes)
}

/// What one retention pass did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RetentionReport {
    /// The runs deleted, in the order they were.
    pub deleted: Vec<String>,
    /// Bytes the data directory holds after the pass.
    pub data_dir_bytes: u64,
    /// Deletions that failed (the run stays; the next pass tries again).
    pub errors: Vec<String>,
}

/// One retention pass at `now_unix_s`: deletes the longest-ended, not-kept runs while one of
/// them ended more than `max_age_days` ago or the data directory holds more than
/// `max_total_bytes`. Never a queued or running run, never the active one, never a kept one.
/// Blocking file-system work: call it off the async threads.
pub fn retention_pass(
    manager: &RunManager,
    metrics: &Metrics,
    config: &RetentionConfig,
    data_dir: &std::path::Path,
    now_unix_s: f64,
) -> RetentionReport {
    let mut report = RetentionReport::default();
    let mut total = dir_bytes(data_dir);
    if !config.enabled() {
        report.data_dir_bytes = total;
        return report;
    }
    let candidates = match manager.catalogue().retention_candidates() {
        Ok(c) => c,
        Err(e) => {
            report.errors.push(format!("catalogue: {e}"));
            report.data_dir_bytes = total;
            return report;
        }
    };
    let active = manager.active_id();
    for run in candidates {
        // A run whose row says ended but whose task is still finishing stays.
        if active.as_deref() == Some(run.id.as_str()) || !run.state.is_terminal() || run.kept {
            continue;
        }
        let ended = run.finished_unix_s.unwrap_or(run.created_unix_s);
        let too_old = config
            .max_age_days
            .is_some_and(|days| now_unix_s - ended > days * DAY_S);
        let too_big = config.max_total_bytes.is_some_and(|max| total > max);
        if !(too_old || too_big) {
            // Candidates come longest-ended first: the later ones are younger still, and the
            // size already holds.
            break;
        }
        match delete_run_data(manager, metrics, &run.id, DeleteReason::Retention) {
            Ok(bytes) => {
                total = total.saturating_sub(bytes);
                report.deleted.push(run.id);
            }
            Err(e) => {
                tracing::warn!(run = %run.id, "retention could not delete the run: {e}");
                report.errors.push(format!("{}: {e}", run.id));
            }
        }
    }
    if let Some(max) = config.max_total_bytes {
        if total > max {
            tracing::warn!(
                data_dir_bytes = total,
                max_total_bytes = max,
                "retention: the data directory is still above retention.max_total_bytes; the rest is kept, active or not a run"
            );
        }
    }
    report.data_dir_bytes = dir_bytes(data_dir);
    report
}

/// Starts the retention task of `state` when `[retention]` deletes anything: a pass at once,
/// then one every `interval_s`, until the daemon shuts down. Needs a tokio runtime; without one
/// (a state opened outside the daemon) nothing starts.
pub fn spawn(
    manager: RunManager,
    metrics: Arc<Metrics>,
    config: &super::Config,
) -> Option<tokio::task::JoinHandle<()>> {
    let retention = config.retention.clone();
    if !retention.enabled() {
        return None;
    }
    let runtime = tokio::runtime::Handle::try_current().ok()?;
    let data_dir = config.data_dir.clone();
    Some(runtime.spawn(async move {
        let mut shutdown = manager.shutdown_signal();
        let mut tick = tokio::time::interval(Duration::from_secs(retention.interval_s));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = tick.tick() => {}
                _ = shutdown.wait_for(|s| *s) => return,
            }
            let (m, mt, r, d) = (
                manager.clone(),
                metrics.clone(),
                retention.clone(),
                data_dir.clone(),
            );
            let pass = tokio::task::spawn_blocking(move || {
                retention_pass(&m, &mt, &r, &d, storage::now_unix_s())
            })
            .await;
            if let Err(e) = pass {
                tracing::error!("the retention pass panicked (a bug): {e}");
            }
        }
    }))
}

/// `PATCH /v1/runs/{id}`: what may be changed on a run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RunPatch {
    /// Keep the run: the retention policy never deletes a kept run (`DELETE` still does).
    pub kept: bool,
}

fn checked_id(id: &str) -> Result<(), ApiError> {
    if storage::is_valid_run_id(id) {
        Ok(())
    } else {
        Err(ApiError::InvalidRunId { id: id.to_owned() })
    }
}

fn storage_error(e: StorageError) -> ApiError {
    ApiError::Storage {
        message: e.to_string(),
    }
}

/// Deletes an ended run: its folder and its catalogue row.
#[utoipa::path(
    delete,
    path = "/v1/runs/{id}",
    tag = "runs",
    params(("id" = String, Path, description = "Run id", pattern = "^r-[A-Za-z0-9-]{1,62}$")),
    responses(
        (status = 204, description = "Deleted: the folder and the catalogue row are gone"),
        (status = 400, description = "Not a run id", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "`run-active`: the run is queued or running (cancel it first)", body = Problem, content_type = "application/problem+json"),
        (status = 500, description = "The folder could not be removed; the run is still listed", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn delete_run(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    checked_id(&id)?;
    let view = state
        .runs()
        .view(&id)
        .map_err(storage_error)?
        .ok_or_else(|| ApiError::RunNotFound { id: id.clone() })?;
    // The active run is refused even when its row already reads ended: its task may still be
    // writing the results.
    if !view.state.is_terminal() || state.runs().active_id().as_deref() == Some(id.as_str()) {
        return Err(ApiError::RunActive {
            id,
            state: view.state.as_str().to_owned(),
        });
    }
    let (manager, metrics) = (state.runs().clone(), state.metrics().clone());
    let deleted = tokio::task::spawn_blocking(move || {
        delete_run_data(&manager, &metrics, &id, DeleteReason::Request).map_err(|e| match e {
            // Deleted meanwhile by another request or by retention: the same answer as if
            // this request had been second.
            StorageError::NotFound { id } => ApiError::RunNotFound { id },
            other => storage_error(other),
        })
    })
    .await
    .map_err(|e| ApiError::Internal {
        message: format!("deleting the run panicked: {e}"),
    })?;
    deleted.map(|_| StatusCode::NO_CONTENT)
}

/// Reads a `PATCH /v1/runs/{id}` body, naming every wrong field.
fn parse_patch(value: &serde_json::Value) -> Result<RunPatch, Vec<FieldError>> {
    let mut errors = Vec::new();
    if let Some(obj) = value.as_object() {
        for (key, v) in obj {
            if key != "kept" {
                errors.push(FieldError {
                    field: key.clone(),
                    message: "unknown field; the only field is `kept`".into(),
                });
            } else if !v.is_boolean() {
                errors.push(FieldError {
                    field: "kept".into(),
                    message: format!("must be true or false, got {v}"),
                });
            }
        }
        if !obj.contains_key("kept") {
            errors.push(FieldError {
                field: "kept".into(),
                message: "required: true keeps the run from retention, false lets it go".into(),
            });
        }
    }
    if !errors.is_empty() {
        return Err(errors);
    }
    serde_json::from_value(value.clone()).map_err(|e| {
        vec![FieldError {
            field: String::new(),
            message: e.to_string(),
        }]
    })
}

/// Marks a run kept (retention never deletes it) or not.
#[utoipa::path(
    patch,
    path = "/v1/runs/{id}",
    tag = "runs",
    params(("id" = String, Path, description = "Run id", pattern = "^r-[A-Za-z0-9-]{1,62}$")),
    request_body = RunPatch,
    responses(
        (status = 200, description = "The run, with `kept` as set", body = RunView),
        (status = 400, description = "Not a run id, or a malformed body", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "`payload-too-large`: the body is larger than `max_body_bytes`", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "The body is not application/json", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid fields (unknown, duplicated, or `kept` not a boolean), one entry each in `errors`", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn patch_run(
    State(state): State<AppState>,
    Path(id): Path<String>,
    request: axum::extract::Request,
) -> Result<Json<RunView>, ApiError> {
    checked_id(&id)?;
    let value = json_object_body(request, &state).await?;
    let patch = parse_patch(&value).map_err(|errors| ApiError::InvalidRequest { errors })?;
    match state.runs().catalogue().set_kept(&id, patch.kept) {
        Ok(()) => {}
        Err(StorageError::NotFound { .. }) => return Err(ApiError::RunNotFound { id }),
        Err(e) => return Err(storage_error(e)),
    }
    tracing::info!(run = %id, kept = patch.kept, "run kept flag set");
    state
        .runs()
        .view(&id)
        .map_err(storage_error)?
        .map(Json)
        .ok_or(ApiError::RunNotFound { id })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patch_bodies_name_every_wrong_field() {
        let fields = |v: serde_json::Value| -> Vec<String> {
            parse_patch(&v)
                .expect_err("invalid")
                .into_iter()
                .map(|e| e.field)
                .collect()
        };
        assert_eq!(
            parse_patch(&serde_json::json!({"kept": true})).expect("valid"),
            RunPatch { kept: true }
        );
        assert_eq!(fields(serde_json::json!({"kept": 1})), ["kept"]);
        assert_eq!(fields(serde_json::json!({"keep": true})), ["keep", "kept"]);
        assert_eq!(fields(serde_json::json!({})), ["kept"]);
    }

    #[test]
    fn retention_values_are_checked_by_key() {
        RetentionConfig::default().validate().expect("defaults");
        assert!(!RetentionConfig::default().enabled());
        for (c, key) in [
            (
                RetentionConfig {
                    max_age_days: Some(5e-324),
                    ..Default::default()
                },
                "retention.max_age_days",
            ),
            (
                RetentionConfig {
                    max_age_days: Some(f64::NAN),
                    ..Default::default()
                },
                "retention.max_age_days",
            ),
            (
                RetentionConfig {
                    max_total_bytes: Some(0),
                    ..Default::default()
                },
                "retention.max_total_bytes",
            ),
            (
                RetentionConfig {
                    interval_s: 0,
                    ..Default::default()
                },
                "retention.interval_s",
            ),
        ] {
            assert_eq!(c.validate().expect_err(key).0, key);
        }
    }
}
