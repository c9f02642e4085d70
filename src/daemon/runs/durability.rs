//! How a run's storage can fail and what the daemon does then: the one way a run ends (with a
//! reason whenever it did not succeed), free-space checks before and during a run, and the
//! recovery of runs a previous process left unfinished, retried until it succeeds.

use super::{RunManager, StartError};
use crate::acquire::{RunError, RunErrorKind, RunStatus};
use crate::run::{self, PreparedRun, RunShape, MAX_SLICES};
use crate::storage::{self, FinalState, RunState, StorageError};
use std::path::Path;
use std::sync::Arc;

/// How a run ends. A failed or interrupted run cannot end without saying why: the reason is
/// part of the value, so the one place that ends runs ([`RunManager::finish_run`]) always has
/// one to record.
#[derive(Debug, Clone)]
pub enum Ending {
    /// Every pattern was acquired.
    Succeeded,
    /// A client cancelled the run.
    Cancelled,
    /// The run failed for this reason.
    Failed(RunError),
    /// The daemon ended while the run was under way, for this reason.
    Interrupted(RunError),
}

impl Ending {
    /// The catalogue state.
    pub fn state(&self) -> RunState {
        match self {
            Ending::Succeeded => RunState::Succeeded,
            Ending::Cancelled => RunState::Cancelled,
            Ending::Failed(_) => RunState::Failed,
            Ending::Interrupted(_) => RunState::Interrupted,
        }
    }

    /// The reason, for the states that have one.
    pub fn error(&self) -> Option<&RunError> {
        match self {
            Ending::Succeeded | Ending::Cancelled => None,
            Ending::Failed(e) | Ending::Interrupted(e) => Some(e),
        }
    }

    /// The ending of an acquisition that stopped with `status` and `error`; a failure or an
    /// interruption the engine gave no reason for gets one that says what is known.
    pub fn of_outcome(status: RunStatus, error: Option<RunError>, done: u64) -> Self {
        match (status, error) {
            (RunStatus::Succeeded, _) => Ending::Succeeded,
            (RunStatus::Cancelled, _) => Ending::Cancelled,
            (RunStatus::Failed, Some(e)) => Ending::Failed(e),
            (RunStatus::Failed, None) => Ending::Failed(RunError {
                device: "engine".into(),
                operation: "acquire".into(),
                kind: RunErrorKind::Panic,
                message: "the run failed without a recorded reason (a bug)".into(),
                pattern: Some(done),
            }),
            (RunStatus::Interrupted, Some(e)) => Ending::Interrupted(e),
            (RunStatus::Interrupted, None) => Ending::Interrupted(shutdown_error(done)),
        }
    }
}

/// Why a run that a shutdown stopped was interrupted.
pub fn shutdown_error(done: u64) -> RunError {
    RunError {
        device: "daemon".into(),
        operation: "shutdown".into(),
        kind: RunErrorKind::Interrupted,
        message: format!(
            "the daemon shut down during the run (SIGTERM or a service stop); the {done} \
             patterns measured before it are kept"
        ),
        pattern: Some(done),
    }
}

/// The run error of a storage failure in `operation`.
pub fn storage_run_error(operation: &str, e: &StorageError, pattern: Option<u64>) -> RunError {
    RunError {
        device: "storage".into(),
        operation: operation.into(),
        kind: RunErrorKind::from(e),
        message: e.to_string(),
        pattern,
    }
}

/// The size a prepared run's folder is estimated to reach.
pub fn run_shape(prepared: &PreparedRun) -> RunShape {
    let side = prepared.spec.image_size as u64;
    RunShape {
        patterns: prepared.plan.patterns as u64,
        cells: prepared.layout.len() as u64,
        bins: u64::from(prepared.plan.bins.bins),
        slices: MAX_SLICES as u64,
        image_pixels: side.saturating_mul(side),
    }
}

impl RunManager {
    /// Refuses a run whose estimated folder does not fit in the data directory's free space
    /// minus the configured reserve.
    pub(super) fn check_free_space(&self, prepared: &PreparedRun) -> Result<(), StartError> {
        let dir = &self.inner.config.data_dir;
        let reserve = self.inner.config.storage.reserve_bytes;
        let needed = run::estimated_run_bytes(run_shape(prepared));
        let free = storage::free_bytes(dir).map_err(|e| {
            StartError::InsufficientStorage(format!(
                "the free space of the data directory {} cannot be read: {e}",
                dir.display()
            ))
        })?;
        let usable = free.saturating_sub(reserve);
        match needed {
            Some(n) if n <= usable => Ok(()),
            Some(n) => Err(StartError::InsufficientStorage(format!(
                "the run needs about {n} bytes; the data directory {} has {free} bytes free, \
                 of which {reserve} are kept in reserve (storage.reserve_bytes), leaving {usable}",
                dir.display()
            ))),
            None => Err(StartError::InsufficientStorage(
                "the run's estimated size does not fit in 64 bits".into(),
            )),
        }
    }

    /// While a run writes: an error once free space is below the reserve, so the run stops
    /// while the catalogue and its results still fit. A free space that cannot be read is
    /// not a reason to stop (the writes themselves will report a real problem).
    pub(super) fn check_reserve(&self) -> Result<(), StorageError> {
        let dir = &self.inner.config.data_dir;
        let reserve = self.inner.config.storage.reserve_bytes;
        match storage::free_bytes(dir) {
            Ok(free) if free < reserve => Err(StorageError::Reserve {
                path: dir.display().to_string(),
                free_bytes: free,
                reserve_bytes: reserve,
            }),
            _ => Ok(()),
        }
    }

    /// Counts and logs a failed write.
    pub(super) fn storage_failed(&self, run: &str, e: &StorageError) {
        if let Some(path) = e.path() {
            if !matches!(e, StorageError::Reserve { .. }) {
                self.inner.metrics.storage_failure(path);
            }
        }
        tracing::error!(run = %run, kind = e.kind(), "{e}");
    }

    /// Counts a failed results write (the library's error), when it names a file.
    pub(super) fn results_failed(&self, run: &str, e: &crate::Error) {
        match e {
            crate::Error::Storage(se) => self.storage_failed(run, se),
            crate::Error::Io { path, message } => {
                self.inner.metrics.storage_failure(path);
                tracing::error!(run = %run, "{path}: {message}");
            }
            other => tracing::error!(run = %run, "{other}"),
        }
    }

    /// Records a final state; when the catalogue cannot be written it still serves the
    /// state from memory, and the retry task writes it later.
    pub(super) fn record_final(&self, id: &str, fin: &FinalState) {
        if let Err(e) = self.inner.catalogue.finish_with(id, fin) {
            self.storage_failed(id, &e);
            if !self.inner.catalogue.unpersisted_ids().is_empty() {
                tracing::warn!(run = %id, "the final state is kept in memory and written again every {} s", self.inner.config.storage.recovery_retry_s);
            }
        }
    }

    /// At start-up: every run a previous process left queued or running becomes interrupted,
    /// its stored histograms turned into the usual run files. A recovery that fails on a
    /// write is retried by [`RunManager::spawn_storage_retries`].
    pub(super) fn recover_unfinished(&self) {
        let catalogue = &self.inner.catalogue;
        let ids = match catalogue.mark_unfinished_interrupted(storage::now_unix_s()) {
            Ok(ids) => ids,
            Err(e) => {
                // The catalogue cannot be written (a full disk): find the runs anyway, and
                // hold their final states in memory until it can.
                self.storage_failed("-", &e);
                let mut ids: Vec<String> = Vec::new();
                for state in [RunState::Queued, RunState::Running] {
                    if let Ok(recs) = catalogue.list(usize::MAX, Some(state)) {
                        ids.extend(recs.into_iter().map(|r| r.id));
                    }
                }
                ids
            }
        };
        for id in ids {
            if self.recover_one(&id).is_err() {
                self.recovering().push(id);
            }
        }
    }

    pub(super) fn recovering(&self) -> std::sync::MutexGuard<'_, Vec<String>> {
        match self.inner.recovering.lock() {
            Ok(r) => r,
            Err(p) => p.into_inner(),
        }
    }

    /// Recovers run `id`'s folder and records the outcome; `Err` when the attempt failed on a
    /// write and should be retried.
    fn recover_one(&self, id: &str) -> Result<(), ()> {
        let dir = self.run_dir(id);
        let total = self
            .inner
            .catalogue
            .get(id)
            .ok()
            .flatten()
            .map_or(0, |r| r.patterns_total);
        let restart = |message: String, done: u64| RunError {
            device: "daemon".into(),
            operation: "restart".into(),
            kind: RunErrorKind::Interrupted,
            message,
            pattern: Some(done),
        };
        let finish = |error: RunError, summary: Option<serde_json::Value>, done: Option<u64>| {
            self.record_final(
                id,
                &FinalState {
                    state: RunState::Interrupted,
                    error: serde_json::to_value(&error).ok(),
                    summary,
                    finished_unix_s: storage::now_unix_s(),
                    patterns_done: done,
                },
            );
        };
        let stored = match run::stored_rows(&dir) {
            Ok(Some(n)) => n as u64,
            Ok(None) => {
                finish(
                    restart(
                        format!(
                            "daemon restarted during the run, before it stored any pattern; 0 \
                             of {total} patterns recovered"
                        ),
                        0,
                    ),
                    None,
                    Some(0),
                );
                return Ok(());
            }
            Err(e) => {
                // The chunk file is unreadable (damaged header): retrying reads the same.
                finish(
                    restart(
                        format!(
                            "daemon restarted during the run; its stored histograms cannot be \
                             read ({e}); 0 of {total} patterns recovered"
                        ),
                        0,
                    ),
                    None,
                    Some(0),
                );
                return Ok(());
            }
        };
        if stored == 0 || !dir.join("spec.json").is_file() {
            finish(
                restart(
                    format!(
                        "daemon restarted during the run, before it stored any pattern; 0 of \
                         {total} patterns recovered"
                    ),
                    0,
                ),
                None,
                Some(0),
            );
            return Ok(());
        }
        match recover_folder_with_reason(&dir, |n| {
            restart(
                format!("daemon restarted during the run; {n} of {total} patterns recovered"),
                n,
            )
        }) {
            Ok((summary, error)) => {
                let done = summary.patterns_completed as u64;
                finish(error, serde_json::to_value(&summary).ok(), Some(done));
                tracing::warn!(run = %id, recovered = done, total, "run was left unfinished by the previous process: marked interrupted, its stored histograms kept");
                Ok(())
            }
            Err(e) => {
                self.results_failed(id, &e);
                let retry = matches!(e, crate::Error::Storage(_) | crate::Error::Io { .. });
                let message = if retry {
                    format!(
                        "daemon restarted during the run; recovering its {stored} stored of \
                         {total} patterns failed ({e}); retried every {} s",
                        self.inner.config.storage.recovery_retry_s
                    )
                } else {
                    format!(
                        "daemon restarted during the run; its {stored} stored of {total} \
                         patterns could not be turned into results ({e})"
                    )
                };
                finish(restart(message, stored), None, Some(stored));
                if retry {
                    Err(())
                } else {
                    Ok(())
                }
            }
        }
    }

    /// Starts the task that retries, every `storage.recovery_retry_s`, the recoveries and the
    /// final-state writes that failed; it ends with the manager. Without a tokio runtime
    /// nothing is retried.
    pub(super) fn spawn_storage_retries(&self) {
        let Ok(rt) = tokio::runtime::Handle::try_current() else {
            return;
        };
        let weak = Arc::downgrade(&self.inner);
        let period = self.inner.config.storage.recovery_retry();
        rt.spawn(async move {
            loop {
                tokio::time::sleep(period).await;
                let Some(inner) = weak.upgrade() else {
                    return;
                };
                let manager = RunManager { inner };
                let _ = tokio::task::spawn_blocking(move || manager.retry_storage()).await;
            }
        });
    }

    /// One round of retries (blocking: recoveries reconstruct).
    fn retry_storage(&self) {
        let pending: Vec<String> = self.recovering().clone();
        for id in pending {
            if self.recover_one(&id).is_ok() {
                self.recovering().retain(|r| r != &id);
                tracing::info!(run = %id, "recovery succeeded on a retry");
            }
        }
        if !self.inner.catalogue.unpersisted_ids().is_empty() {
            match self.inner.catalogue.retry_unpersisted() {
                Ok(0) => tracing::info!("every final state held in memory is now stored"),
                Ok(_) => {}
                Err(e) => self.storage_failed("-", &e),
            }
        }
    }
}

/// Turns a folder a crashed process left behind into a readable run folder (see
/// [`super::recover_folder`]) and records in its summary why the run was interrupted; `reason`
/// gets the number of patterns recovered.
fn recover_folder_with_reason(
    dir: &Path,
    reason: impl FnOnce(u64) -> RunError,
) -> Result<(run::Summary, RunError), crate::Error> {
    let mut summary = super::recover_folder(dir)?;
    let error = reason(summary.patterns_completed as u64);
    summary.status = RunStatus::Interrupted;
    summary.error = Some(error.clone());
    let text = serde_json::to_string_pretty(&summary).map_err(|e| crate::Error::io(dir, e))?;
    storage::write_atomic(&dir.join("summary.json"), (text + "\n").as_bytes())?;
    Ok((summary, error))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_and_interrupted_endings_always_carry_a_reason() {
        let shutdown = Ending::of_outcome(RunStatus::Interrupted, None, 12);
        assert_eq!(shutdown.state(), RunState::Interrupted);
        let e = shutdown.error().expect("a reason");
        assert_eq!(e.kind, RunErrorKind::Interrupted);
        assert!(
            e.message.contains("shut down") && e.message.contains("12"),
            "{e:?}"
        );
        let failed = Ending::of_outcome(RunStatus::Failed, None, 3);
        assert_eq!(failed.state(), RunState::Failed);
        assert!(failed.error().is_some());
        let given = storage_run_error(
            "write_chunk",
            &StorageError::from_io(Path::new("/d/h.chunks"), storage::faults::no_space_error()),
            Some(4),
        );
        let kept = Ending::of_outcome(RunStatus::Failed, Some(given.clone()), 4);
        assert_eq!(kept.error(), Some(&given));
        assert_eq!(given.kind.as_str(), "storage-no-space");
        assert!(given
            .message
            .contains("/d/h.chunks: No space left on device"));
        assert!(Ending::of_outcome(RunStatus::Succeeded, None, 9)
            .error()
            .is_none());
        assert_eq!(
            Ending::of_outcome(RunStatus::Cancelled, None, 9).state(),
            RunState::Cancelled
        );
    }
}
