//! The latched `unsafe` state: what the daemon does when a make-safe could not confirm that the
//! laser is disarmed.
//!
//! Every way a run or the rig is left (the end of a run, a failed run, a safety stop, a shutdown)
//! ends in a make-safe whose [`SafetyReport`] says whether the pulser confirmed it is disarmed.
//! When it did not (its serial adapter gone mid-run, a disarm that timed out twice), the laser
//! may still be pulsing and nobody in the process can tell. Carrying on as if nothing happened
//! would hand the rig to the next run; so the daemon *latches*: `/v1/ready` answers 503 naming
//! the latch, the gauge `r3dcgi_safety_unsafe` reads 1, and new runs and calibrations are
//! refused (`unsafe-latched`) until an operator posts `POST /v1/safety/acknowledge` and a fresh
//! make-safe then confirms the laser disarmed.
//!
//! The latch is kept in the data directory too (`safety-latch.json`), so restarting the daemon
//! does not clear it: only an acknowledged, confirmed make-safe does. A latch file that cannot
//! be read counts as latched, since failing open would defeat the point.

use super::problem::{ApiError, Problem};
use super::runs::{AcknowledgeError, AcknowledgeReport};
use super::AppState;
use crate::storage;
use axum::extract::State;
use axum::Json;
use prometheus_client::metrics::gauge::Gauge;
use r3dcgi_drivers::SafetyReport;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// The file in the data directory that keeps the latch across restarts.
pub const LATCH_FILE: &str = "safety-latch.json";

/// Which make-safe could not confirm the laser disarmed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MakeSafeSource {
    /// The make-safe at the end of a run that succeeded, was cancelled or interrupted.
    RunEnd,
    /// The make-safe after a run failed (a device error, an engine failure).
    RunFailed,
    /// `POST /v1/safety/stop`.
    SafetyStop,
    /// The make-safe of a daemon shutting down.
    Shutdown,
    /// The make-safe of `POST /v1/safety/acknowledge` (it keeps an existing latch).
    Acknowledge,
}

impl MakeSafeSource {
    /// The name recorded in the latch and shown to operators.
    pub fn as_str(self) -> &'static str {
        match self {
            MakeSafeSource::RunEnd => "run-end",
            MakeSafeSource::RunFailed => "run-failed",
            MakeSafeSource::SafetyStop => "safety-stop",
            MakeSafeSource::Shutdown => "shutdown",
            MakeSafeSource::Acknowledge => "acknowledge",
        }
    }
}

/// What latched the daemon unsafe, as `/v1/ready`, the safety-stop report and the refusals show
/// it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Latched {
    /// When it latched, Unix seconds.
    pub since_unix_s: f64,
    /// The make-safe that could not confirm: `run-end`, `run-failed`, `safety-stop`,
    /// `shutdown`, or `unreadable-latch-file`.
    pub source: String,
    /// The run whose make-safe it was, if any.
    pub run: Option<String>,
    /// Why: what the make-safe met on the way.
    pub reason: String,
}

impl Latched {
    /// One sentence for problem details, log lines and readiness checks.
    pub fn describe(&self) -> String {
        let run = self
            .run
            .as_deref()
            .map(|r| format!(" of run {r}"))
            .unwrap_or_default();
        format!(
            "latched unsafe: the {} make-safe{run} could not confirm the laser disarmed ({}); make the rig safe, then POST /v1/safety/acknowledge",
            self.source, self.reason
        )
    }
}

/// The latch: at most one [`Latched`], mirrored to a file and to the `r3dcgi_safety_unsafe`
/// gauge.
#[derive(Debug)]
pub struct SafetyLatch {
    path: PathBuf,
    state: Mutex<Option<Latched>>,
    gauge: Gauge,
}

/// Why a make-safe's report does not confirm the laser disarmed, or `None` when it does.
pub fn unconfirmed_reason(report: &SafetyReport) -> Option<String> {
    if report.laser_disarmed {
        return None;
    }
    Some(if report.errors.is_empty() {
        "the pulser did not confirm it is disarmed".to_owned()
    } else {
        report.errors.join("; ")
    })
}

impl SafetyLatch {
    /// The latch of the daemon whose data directory is `data_dir`: latched if the file says so
    /// (or cannot be read), and the gauge set to match.
    pub fn open(data_dir: &Path, gauge: Gauge) -> Self {
        let path = data_dir.join(LATCH_FILE);
        let state = match std::fs::read(&path) {
            Ok(bytes) => match serde_json::from_slice::<Latched>(&bytes) {
                Ok(l) => Some(l),
                Err(e) => Some(Latched {
                    since_unix_s: storage::now_unix_s(),
                    source: "unreadable-latch-file".into(),
                    run: None,
                    reason: format!("{} cannot be read ({e})", path.display()),
                }),
            },
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => Some(Latched {
                since_unix_s: storage::now_unix_s(),
                source: "unreadable-latch-file".into(),
                run: None,
                reason: format!("{} cannot be read ({e})", path.display()),
            }),
        };
        if let Some(l) = &state {
            tracing::error!(
                source = %l.source,
                run = l.run.as_deref().unwrap_or("-"),
                "the daemon starts {}",
                l.describe()
            );
        }
        gauge.set(i64::from(state.is_some()));
        Self {
            path,
            state: Mutex::new(state),
            gauge,
        }
    }

    /// The latch, if latched.
    pub fn latched(&self) -> Option<Latched> {
        match self.state.lock() {
            Ok(s) => s.clone(),
            Err(p) => p.into_inner().clone(),
        }
    }

    /// Latches if `report` does not confirm the laser disarmed (an existing latch is kept as it
    /// is: the first cause is the one to investigate). Returns the latch after the call.
    pub fn observe(
        &self,
        report: &SafetyReport,
        source: MakeSafeSource,
        run: Option<&str>,
    ) -> Option<Latched> {
        let Some(reason) = unconfirmed_reason(report) else {
            return self.latched();
        };
        let mut state = match self.state.lock() {
            Ok(s) => s,
            Err(p) => p.into_inner(),
        };
        if let Some(existing) = state.as_ref() {
            tracing::error!(
                source = source.as_str(),
                run = run.unwrap_or("-"),
                "another make-safe could not confirm the laser disarmed ({reason}); still {}",
                existing.describe()
            );
            return Some(existing.clone());
        }
        let latched = Latched {
            since_unix_s: storage::now_unix_s(),
            source: source.as_str().to_owned(),
            run: run.map(str::to_owned),
            reason,
        };
        tracing::error!(
            source = source.as_str(),
            run = run.unwrap_or("-"),
            "{}",
            latched.describe()
        );
        if let Err(e) = write_atomic(&self.path, &latched) {
            // The latch holds in memory; only a restart would lose it.
            tracing::error!("the safety latch could not be kept on disk: {e}");
        }
        self.gauge.set(1);
        *state = Some(latched.clone());
        Some(latched)
    }

    /// Clears the latch after a confirmed make-safe; the latch it cleared, if any. The file is
    /// removed first: if that fails the latch stays, so a restart could not bring back a latch
    /// the API already showed cleared (nor clear one the API still shows).
    pub fn clear(&self) -> Result<Option<Latched>, String> {
        let mut state = match self.state.lock() {
            Ok(s) => s,
            Err(p) => p.into_inner(),
        };
        match std::fs::remove_file(&self.path) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(format!("{}: {e}", self.path.display())),
        }
        let cleared = state.take();
        self.gauge.set(0);
        if let Some(l) = &cleared {
            tracing::warn!(
                source = %l.source,
                run = l.run.as_deref().unwrap_or("-"),
                "safety latch acknowledged: a make-safe confirmed the laser disarmed"
            );
        }
        Ok(cleared)
    }
}

/// Acknowledges the latched unsafe state: the rig is made safe again and, only if the pulser
/// confirms the laser disarmed, the latch is cleared and runs are accepted again. Posting it when
/// not latched is harmless (a make-safe, `cleared` null).
#[utoipa::path(
    post,
    path = "/v1/safety/acknowledge",
    tag = "safety",
    responses(
        (status = 200, description = "A make-safe confirmed the laser disarmed; the latch (if any) is cleared", body = AcknowledgeReport),
        (status = 401, description = "Missing or invalid bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "`unsafe-latched`: the make-safe could not confirm the laser disarmed and the latch stays (the detail says why); or `instrument-busy`: a run or calibration holds the rig", body = Problem, content_type = "application/problem+json"),
        (status = 500, description = "`storage`: the confirmed state could not be recorded; the latch stays", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn acknowledge(
    State(state): State<AppState>,
) -> Result<Json<AcknowledgeReport>, ApiError> {
    match state.runs().acknowledge_unsafe().await {
        Ok(report) => Ok(Json(report)),
        Err(e) => {
            tracing::error!(kind = e.kind(), "safety acknowledge refused: {e}");
            Err(match e {
                AcknowledgeError::NotConfirmed { reason, latched } => ApiError::UnsafeLatched {
                    message: match latched {
                        Some(l) => format!(
                            "the make-safe could not confirm the laser disarmed ({reason}); still {}",
                            l.describe()
                        ),
                        None => format!(
                            "the make-safe could not confirm the laser disarmed ({reason}); the daemon stays latched unsafe"
                        ),
                    },
                },
                AcknowledgeError::Busy { active } => ApiError::InstrumentBusy { active_run: active },
                AcknowledgeError::Calibrating => ApiError::CalibrationInProgress,
                AcknowledgeError::LatchFile { message } => ApiError::Storage { message },
            })
        }
    }
}

fn write_atomic(path: &Path, latched: &Latched) -> Result<(), String> {
    let text = serde_json::to_string_pretty(latched).map_err(|e| e.to_string())?;
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, text + "\n")
        .and_then(|()| std::fs::rename(&tmp, path))
        .map_err(|e| format!("{}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(disarmed: bool, errors: &[&str]) -> SafetyReport {
        SafetyReport {
            laser_disarmed: disarmed,
            dmd_parked: true,
            at_unix_s: 0.0,
            errors: errors.iter().map(|e| (*e).to_owned()).collect(),
        }
    }

    #[test]
    fn an_unconfirmed_disarm_latches_survives_a_reopen_and_clears_only_when_asked() {
        let dir = tempfile::tempdir().expect("tempdir");
        let gauge = Gauge::default();
        let latch = SafetyLatch::open(dir.path(), gauge.clone());
        assert_eq!(latch.latched(), None);
        assert_eq!(gauge.get(), 0);
        // A confirmed disarm (the DMD's trouble is not a laser hazard) does not latch.
        let mut parked_failed = report(true, &["dmd: timeout"]);
        parked_failed.dmd_parked = false;
        assert_eq!(
            latch.observe(&parked_failed, MakeSafeSource::RunEnd, Some("r-1")),
            None
        );
        let l = latch
            .observe(
                &report(false, &["pulser: disconnected"]),
                MakeSafeSource::RunFailed,
                Some("r-2"),
            )
            .expect("latched");
        assert_eq!(l.source, "run-failed");
        assert_eq!(l.run.as_deref(), Some("r-2"));
        assert!(l.reason.contains("pulser: disconnected"), "{l:?}");
        assert!(l.describe().contains("/v1/safety/acknowledge"));
        assert_eq!(gauge.get(), 1);
        // The first cause is kept.
        let again = latch
            .observe(&report(false, &[]), MakeSafeSource::Shutdown, None)
            .expect("latched");
        assert_eq!(again, l);

        let gauge2 = Gauge::default();
        let reopened = SafetyLatch::open(dir.path(), gauge2.clone());
        assert_eq!(reopened.latched(), Some(l.clone()));
        assert_eq!(gauge2.get(), 1);
        assert_eq!(reopened.clear().expect("clear"), Some(l));
        assert_eq!(gauge2.get(), 0);
        assert_eq!(
            SafetyLatch::open(dir.path(), Gauge::default()).latched(),
            None
        );
    }

    #[test]
    fn an_unreadable_latch_file_counts_as_latched() {
        let dir = tempfile::tempdir().expect("tempdir");
        std::fs::write(dir.path().join(LATCH_FILE), b"{not json").expect("write");
        let latch = SafetyLatch::open(dir.path(), Gauge::default());
        let l = latch.latched().expect("latched");
        assert_eq!(l.source, "unreadable-latch-file");
        assert!(l.reason.contains(LATCH_FILE), "{l:?}");
    }

    #[test]
    fn an_unconfirmed_report_without_errors_still_says_why() {
        assert_eq!(unconfirmed_reason(&report(true, &["x"])), None);
        assert!(
            unconfirmed_reason(&report(false, &[])).is_some_and(|r| r.contains("did not confirm"))
        );
    }
}
