//! The run catalogue: one SQLite row per run, so runs, their states and their idempotency keys
//! outlive the daemon process.
//!
//! The database runs in WAL mode with `synchronous=FULL`: a state change that returned `Ok` is
//! on disk, and readers never block the writer. JSON values (the request, an error, a summary)
//! are stored as TEXT so the file stays inspectable with the `sqlite3` shell. The schema version
//! lives in `PRAGMA user_version`; a database written by a newer program is refused rather than
//! misread.

use super::{Result, StorageError};
use rusqlite::{params, Connection, OptionalExtension};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// The schema version this program writes and understands. Version 2 added the `kept` column;
/// a version-1 database is migrated in place when it is opened (its runs are not kept).
const SCHEMA_VERSION: i64 = 2;

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS runs (
    id                   TEXT PRIMARY KEY NOT NULL,
    state                TEXT NOT NULL,
    created_unix_s       REAL NOT NULL,
    started_unix_s       REAL,
    finished_unix_s      REAL,
    request              TEXT NOT NULL,
    idempotency_key      TEXT UNIQUE,
    request_digest       TEXT,
    patterns_done        INTEGER NOT NULL DEFAULT 0,
    patterns_total       INTEGER NOT NULL DEFAULT 0,
    error                TEXT,
    summary              TEXT,
    first_pattern_unix_s REAL,
    kept                 INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS runs_by_created ON runs (created_unix_s DESC, id DESC);
CREATE INDEX IF NOT EXISTS runs_by_state ON runs (state, created_unix_s DESC, id DESC);
";

const COLUMNS: &str = "id, state, created_unix_s, started_unix_s, finished_unix_s, request, \
     idempotency_key, request_digest, patterns_done, patterns_total, error, summary, \
     first_pattern_unix_s, kept";

/// Where a run is in its life; the last three and `Succeeded` are final.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum RunState {
    /// Accepted, waiting for the rig.
    Queued,
    /// Acquiring.
    Running,
    /// Finished with all patterns acquired.
    Succeeded,
    /// Stopped by an error.
    Failed,
    /// Stopped on a client's request.
    Cancelled,
    /// Left unfinished by a daemon process that ended (crash, kill, power loss).
    Interrupted,
}

impl RunState {
    /// Every state, in life-cycle order, so counts and filters can cover all of them.
    pub const ALL: [RunState; 6] = [
        RunState::Queued,
        RunState::Running,
        RunState::Succeeded,
        RunState::Failed,
        RunState::Cancelled,
        RunState::Interrupted,
    ];

    /// The spelling used in JSON, in query strings and in the database.
    pub fn as_str(self) -> &'static str {
        match self {
            RunState::Queued => "queued",
            RunState::Running => "running",
            RunState::Succeeded => "succeeded",
            RunState::Failed => "failed",
            RunState::Cancelled => "cancelled",
            RunState::Interrupted => "interrupted",
        }
    }

    /// Whether the run can no longer change (it has a finish time and no worker).
    pub fn is_terminal(self) -> bool {
        !matches!(self, RunState::Queued | RunState::Running)
    }
}

impl std::fmt::Display for RunState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for RunState {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        RunState::ALL
            .into_iter()
            .find(|state| state.as_str() == s)
            .ok_or_else(|| {
                let accepted: Vec<&str> = RunState::ALL.iter().map(|st| st.as_str()).collect();
                format!(
                    "unknown run state `{s}`; expected one of: {}",
                    accepted.join(", ")
                )
            })
    }
}

/// One run as the catalogue keeps it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    /// The run id (see [`new_run_id`]); also the name of the run's folder.
    pub id: String,
    /// Where the run is in its life.
    pub state: RunState,
    /// When the run was accepted (Unix seconds).
    pub created_unix_s: f64,
    /// When acquisition began; `None` while queued.
    pub started_unix_s: Option<f64>,
    /// When the run reached a terminal state.
    pub finished_unix_s: Option<f64>,
    /// The request as the client posted it (normalised JSON).
    pub request: serde_json::Value,
    /// The client's `Idempotency-Key`, so a retried POST finds the run it already created.
    pub idempotency_key: Option<String>,
    /// Hex digest of the request body, so a reused key with another body is detected.
    pub request_digest: Option<String>,
    /// Patterns whose histograms are durably stored.
    pub patterns_done: u64,
    /// Patterns the run will acquire in all.
    pub patterns_total: u64,
    /// The problem that ended a failed run.
    pub error: Option<serde_json::Value>,
    /// Results of a finished run (figures of merit, file names).
    pub summary: Option<serde_json::Value>,
    /// Time the first histogram was stored (for "POST to first pattern" latency).
    pub first_pattern_unix_s: Option<f64>,
    /// Marked to be kept: the retention policy never deletes it.
    #[serde(default)]
    pub kept: bool,
}

/// How a run ended, as [`Catalogue::finish_with`] records it.
#[derive(Debug, Clone, PartialEq)]
pub struct FinalState {
    /// The terminal state.
    pub state: RunState,
    /// Why it failed or was interrupted (JSON of the run error).
    pub error: Option<serde_json::Value>,
    /// The run's summary, if results were written.
    pub summary: Option<serde_json::Value>,
    /// When it ended, Unix seconds.
    pub finished_unix_s: f64,
    /// Patterns stored, when the end changes the figure (after a recovery: the rows
    /// recovered); `None` keeps the recorded progress.
    pub patterns_done: Option<u64>,
}

impl FinalState {
    fn apply(&self, rec: &mut RunRecord) {
        rec.state = self.state;
        rec.error = self.error.clone();
        rec.summary = self.summary.clone();
        rec.finished_unix_s = Some(self.finished_unix_s);
        if let Some(done) = self.patterns_done {
            rec.patterns_done = done;
        }
    }
}

/// The run catalogue; one per data directory, shared between the HTTP handlers and the workers.
///
/// A single connection behind a mutex is enough: every operation is a short statement, and
/// serialising them keeps SQLite's locking out of the picture within the process.
///
/// A final state that could not be written (a full disk) is kept in memory and served by
/// every read as if it were stored, until [`Catalogue::retry_unpersisted`] writes it: a run
/// whose worker has ended must never read as running.
#[derive(Debug)]
pub struct Catalogue {
    conn: Mutex<Connection>,
    path: PathBuf,
    unpersisted: Mutex<HashMap<String, FinalState>>,
}

/// The row as SQLite hands it over, before it is checked and decoded.
struct RawRow {
    id: String,
    state: String,
    created_unix_s: f64,
    started_unix_s: Option<f64>,
    finished_unix_s: Option<f64>,
    request: String,
    idempotency_key: Option<String>,
    request_digest: Option<String>,
    patterns_done: i64,
    patterns_total: i64,
    error: Option<String>,
    summary: Option<String>,
    first_pattern_unix_s: Option<f64>,
    kept: bool,
}

impl RawRow {
    fn from_row(row: &rusqlite::Row<'_>) -> rusqlite::Result<Self> {
        Ok(RawRow {
            id: row.get(0)?,
            state: row.get(1)?,
            created_unix_s: row.get(2)?,
            started_unix_s: row.get(3)?,
            finished_unix_s: row.get(4)?,
            request: row.get(5)?,
            idempotency_key: row.get(6)?,
            request_digest: row.get(7)?,
            patterns_done: row.get(8)?,
            patterns_total: row.get(9)?,
            error: row.get(10)?,
            summary: row.get(11)?,
            first_pattern_unix_s: row.get(12)?,
            kept: row.get(13)?,
        })
    }

    fn decode(self, path: &Path) -> Result<RunRecord> {
        let id = self.id;
        let bad = |what: String| StorageError::corrupt(path, format!("run {id}: {what}"));
        let state = self.state.parse::<RunState>().map_err(&bad)?;
        let json = |column: &str, text: &str| {
            serde_json::from_str::<serde_json::Value>(text)
                .map_err(|e| bad(format!("column {column} is not JSON: {e}")))
        };
        let request = json("request", &self.request)?;
        let error = self
            .error
            .as_deref()
            .map(|t| json("error", t))
            .transpose()?;
        let summary = self
            .summary
            .as_deref()
            .map(|t| json("summary", t))
            .transpose()?;
        let count = |column: &str, v: i64| {
            u64::try_from(v).map_err(|_| bad(format!("column {column} is negative ({v})")))
        };
        let patterns_done = count("patterns_done", self.patterns_done)?;
        let patterns_total = count("patterns_total", self.patterns_total)?;
        Ok(RunRecord {
            id: id.clone(),
            state,
            created_unix_s: self.created_unix_s,
            started_unix_s: self.started_unix_s,
            finished_unix_s: self.finished_unix_s,
            request,
            idempotency_key: self.idempotency_key,
            request_digest: self.request_digest,
            patterns_done,
            patterns_total,
            error,
            summary,
            first_pattern_unix_s: self.first_pattern_unix_s,
            kept: self.kept,
        })
    }
}

/// Maps a SQLite error to a [`StorageError`] for the database at `path`; a file that is not a
/// database at all is reported as corrupt rather than as an SQL failure.
fn sql_error(path: &Path, e: rusqlite::Error) -> StorageError {
    if let rusqlite::Error::SqliteFailure(code, _) = &e {
        if code.code == rusqlite::ErrorCode::NotADatabase {
            return StorageError::corrupt(path, e.to_string());
        }
        if code.code == rusqlite::ErrorCode::DiskFull {
            return StorageError::NoSpace {
                path: path.display().to_string(),
                message: e.to_string(),
            };
        }
    }
    StorageError::Sqlite {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// SQLite turns NaN into NULL and has no infinities worth keeping, so times are checked first.
fn check_time(what: &str, t: f64) -> Result<f64> {
    if t.is_finite() {
        Ok(t)
    } else {
        Err(StorageError::invalid(format!(
            "{what} must be a finite number of Unix seconds, got {t}"
        )))
    }
}

fn check_opt_time(what: &str, t: Option<f64>) -> Result<Option<f64>> {
    t.map(|t| check_time(what, t)).transpose()
}

/// SQLite integers are signed 64-bit; larger counters cannot be stored faithfully.
fn check_count(what: &str, v: u64) -> Result<i64> {
    i64::try_from(v).map_err(|_| {
        StorageError::invalid(format!(
            "{what} = {v} exceeds the storable maximum {}",
            i64::MAX
        ))
    })
}

fn json_text(v: &serde_json::Value) -> String {
    // Serialising a `Value` cannot fail: its map keys are strings and it holds no foreign types.
    v.to_string()
}

impl Catalogue {
    /// Opens or creates `path` (WAL journal, synchronous=FULL, busy_timeout 5 s, foreign keys); creates the schema; keeps a schema version in `PRAGMA user_version` and refuses (Corrupt) a newer version than it knows.
    pub fn open(path: &Path) -> Result<Self> {
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(|e| StorageError::io(parent, e))?;
        }
        let err = |e| sql_error(path, e);
        let mut conn = Connection::open(path).map_err(err)?;
        conn.busy_timeout(Duration::from_secs(5)).map_err(err)?;
        // The first statement that reads the file; a non-database file fails here.
        let version: i64 = conn
            .pragma_query_value(None, "user_version", |row| row.get(0))
            .map_err(err)?;
        if version > SCHEMA_VERSION {
            return Err(StorageError::corrupt(
                path,
                format!(
                    "schema version {version} is newer than the {SCHEMA_VERSION} this program \
                     understands; use a newer r3dcgi or another data directory"
                ),
            ));
        }
        if version < 0 {
            return Err(StorageError::corrupt(
                path,
                format!("schema version {version} is not a valid version"),
            ));
        }
        // journal_mode answers with the mode in force; some file systems cannot do WAL and
        // SQLite then keeps the rollback journal, which is still durable with synchronous=FULL.
        let _mode: String = conn
            .pragma_update_and_check(None, "journal_mode", "WAL", |row| row.get(0))
            .map_err(err)?;
        conn.pragma_update(None, "synchronous", "FULL")
            .map_err(err)?;
        conn.pragma_update(None, "foreign_keys", true)
            .map_err(err)?;
        let tx = conn.transaction().map_err(err)?;
        tx.execute_batch(SCHEMA).map_err(err)?;
        if version < 2 {
            add_kept_column(&tx).map_err(err)?;
        }
        if version < SCHEMA_VERSION {
            tx.pragma_update(None, "user_version", SCHEMA_VERSION)
                .map_err(err)?;
        }
        tx.commit().map_err(err)?;
        Ok(Catalogue {
            conn: Mutex::new(conn),
            path: path.to_path_buf(),
            unpersisted: Mutex::new(HashMap::new()),
        })
    }

    /// Asks the fault plans (tests) whether the database may be written now; SQLite's own
    /// writes cannot be intercepted, so every writing method asks first.
    fn check_writable(&self) -> Result<()> {
        super::faults::check_write(&self.path, 0).map_err(|e| StorageError::from_io(&self.path, e))
    }

    fn unpersisted(&self) -> MutexGuard<'_, HashMap<String, FinalState>> {
        self.unpersisted
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Runs whose final state is held in memory because writing it failed.
    pub fn unpersisted_ids(&self) -> Vec<String> {
        self.unpersisted().keys().cloned().collect()
    }

    /// Tries again to write every final state held in memory; returns how many are still
    /// unwritten, or the first failure (the others are still tried).
    pub fn retry_unpersisted(&self) -> Result<usize> {
        let pending: Vec<(String, FinalState)> = self
            .unpersisted()
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        let mut first_error = None;
        for (id, fin) in pending {
            match self.write_final(&id, &fin) {
                Ok(()) => {
                    let mut held = self.unpersisted();
                    // A newer final state may have replaced the one just written.
                    if held.get(&id) == Some(&fin) {
                        held.remove(&id);
                    }
                }
                Err(StorageError::NotFound { .. }) => {
                    self.unpersisted().remove(&id);
                }
                Err(e) => {
                    first_error.get_or_insert(e);
                }
            }
        }
        match first_error {
            Some(e) => Err(e),
            None => Ok(self.unpersisted().len()),
        }
    }

    /// The database file, for messages and for placing run folders next to it.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The connection; a panic elsewhere while holding the lock leaves SQLite consistent (every
    /// change is a transaction), so a poisoned lock is taken over instead of propagated.
    fn conn(&self) -> MutexGuard<'_, Connection> {
        self.conn
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    fn err(&self, e: rusqlite::Error) -> StorageError {
        sql_error(&self.path, e)
    }

    /// Adds a new run. Fails with [`StorageError::DuplicateIdempotencyKey`] if another run holds
    /// the same idempotency key, naming that run, so the caller can answer with it.
    pub fn insert(&self, rec: &RunRecord) -> Result<()> {
        let created = check_time("created_unix_s", rec.created_unix_s)?;
        let started = check_opt_time("started_unix_s", rec.started_unix_s)?;
        let finished = check_opt_time("finished_unix_s", rec.finished_unix_s)?;
        let first = check_opt_time("first_pattern_unix_s", rec.first_pattern_unix_s)?;
        let done = check_count("patterns_done", rec.patterns_done)?;
        let total = check_count("patterns_total", rec.patterns_total)?;
        self.check_writable()?;
        let conn = self.conn();
        let inserted = conn.execute(
            &format!(
                "INSERT INTO runs ({COLUMNS}) \
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14)"
            ),
            params![
                rec.id,
                rec.state.as_str(),
                created,
                started,
                finished,
                json_text(&rec.request),
                rec.idempotency_key,
                rec.request_digest,
                done,
                total,
                rec.error.as_ref().map(json_text),
                rec.summary.as_ref().map(json_text),
                first,
                rec.kept,
            ],
        );
        match inserted {
            Ok(_) => Ok(()),
            Err(e) => {
                let constraint =
                    e.sqlite_error_code() == Some(rusqlite::ErrorCode::ConstraintViolation);
                if let (true, Some(key)) = (constraint, rec.idempotency_key.as_deref()) {
                    let holder: Option<String> = conn
                        .query_row(
                            "SELECT id FROM runs WHERE idempotency_key = ?1",
                            params![key],
                            |row| row.get(0),
                        )
                        .optional()
                        .map_err(|e| self.err(e))?;
                    if let Some(existing_id) = holder {
                        return Err(StorageError::DuplicateIdempotencyKey {
                            key: key.to_owned(),
                            existing_id,
                        });
                    }
                }
                Err(self.err(e))
            }
        }
    }

    fn query_one(&self, condition: &str, value: &str) -> Result<Option<RunRecord>> {
        let raw = self
            .conn()
            .query_row(
                &format!("SELECT {COLUMNS} FROM runs WHERE {condition} = ?1"),
                params![value],
                RawRow::from_row,
            )
            .optional()
            .map_err(|e| self.err(e))?;
        raw.map(|r| r.decode(&self.path)).transpose()
    }

    /// The run with this id, if there is one.
    pub fn get(&self, id: &str) -> Result<Option<RunRecord>> {
        let mut rec = self.query_one("id", id)?;
        if let Some(r) = rec.as_mut() {
            if let Some(fin) = self.unpersisted().get(id) {
                fin.apply(r);
            }
        }
        Ok(rec)
    }

    /// Newest first (by created time, then id), at most `limit`, optionally one state only.
    pub fn list(&self, limit: usize, state: Option<RunState>) -> Result<Vec<RunRecord>> {
        let held: HashMap<String, FinalState> = self.unpersisted().clone();
        if held.is_empty() {
            return self.list_stored(limit, state);
        }
        // Rows whose final state is held in memory may be listed under their stored state
        // (fetch enough to make up for them) or missing from the stored ones (fetch them).
        let mut rows = self.list_stored(limit.saturating_add(held.len()), state)?;
        for r in rows.iter_mut() {
            if let Some(fin) = held.get(&r.id) {
                fin.apply(r);
            }
        }
        rows.retain(|r| state.is_none_or(|s| r.state == s));
        for (id, fin) in &held {
            if state.is_none_or(|s| fin.state == s) && !rows.iter().any(|r| &r.id == id) {
                if let Some(mut r) = self.query_one("id", id)? {
                    fin.apply(&mut r);
                    rows.push(r);
                }
            }
        }
        rows.sort_by(|a, b| {
            b.created_unix_s
                .total_cmp(&a.created_unix_s)
                .then_with(|| b.id.cmp(&a.id))
        });
        rows.truncate(limit);
        Ok(rows)
    }

    fn list_stored(&self, limit: usize, state: Option<RunState>) -> Result<Vec<RunRecord>> {
        let limit = i64::try_from(limit).unwrap_or(i64::MAX);
        let raws = {
            let conn = self.conn();
            let mut stmt = conn
                .prepare_cached(&format!(
                    "SELECT {COLUMNS} FROM runs WHERE (?1 IS NULL OR state = ?1) \
                     ORDER BY created_unix_s DESC, id DESC LIMIT ?2"
                ))
                .map_err(|e| self.err(e))?;
            let rows = stmt
                .query_map(
                    params![state.map(RunState::as_str), limit],
                    RawRow::from_row,
                )
                .map_err(|e| self.err(e))?;
            rows.collect::<rusqlite::Result<Vec<RawRow>>>()
                .map_err(|e| self.err(e))?
        };
        raws.into_iter().map(|r| r.decode(&self.path)).collect()
    }

    /// The run a client created earlier with this idempotency key, so a retried POST gets the
    /// same run instead of a second one.
    pub fn find_by_idempotency_key(&self, key: &str) -> Result<Option<RunRecord>> {
        self.query_one("idempotency_key", key)
    }

    /// Sets the state; Running also sets started_unix_s (if unset); a terminal state sets finished_unix_s. NotFound for unknown id.
    pub fn set_state(&self, id: &str, state: RunState, at_unix_s: f64) -> Result<()> {
        let at = check_time("at_unix_s", at_unix_s)?;
        self.check_writable()?;
        let changed = self
            .conn()
            .execute(
                "UPDATE runs SET state = ?1, \
                 started_unix_s = CASE WHEN ?2 AND started_unix_s IS NULL THEN ?4 \
                                  ELSE started_unix_s END, \
                 finished_unix_s = CASE WHEN ?3 THEN ?4 ELSE finished_unix_s END \
                 WHERE id = ?5",
                params![
                    state.as_str(),
                    state == RunState::Running,
                    state.is_terminal(),
                    at,
                    id
                ],
            )
            .map_err(|e| self.err(e))?;
        self.found(id, changed)
    }

    fn found(&self, id: &str, changed: usize) -> Result<()> {
        if changed == 0 {
            Err(StorageError::NotFound { id: id.to_owned() })
        } else {
            Ok(())
        }
    }

    /// Records how many patterns are durably stored; the first time the count leaves zero,
    /// `at_unix_s` is kept as the time of the first stored pattern (the latency clients feel).
    pub fn set_progress(&self, id: &str, done: u64, total: u64, at_unix_s: f64) -> Result<()> {
        let at = check_time("at_unix_s", at_unix_s)?;
        self.check_writable()?;
        let done = check_count("patterns_done", done)?;
        let total = check_count("patterns_total", total)?;
        let changed = self
            .conn()
            .execute(
                "UPDATE runs SET \
                 first_pattern_unix_s = CASE \
                     WHEN patterns_done = 0 AND ?1 > 0 AND first_pattern_unix_s IS NULL THEN ?3 \
                     ELSE first_pattern_unix_s END, \
                 patterns_done = ?1, patterns_total = ?2 \
                 WHERE id = ?4",
                params![done, total, at, id],
            )
            .map_err(|e| self.err(e))?;
        self.found(id, changed)
    }

    /// Terminal state with its error and summary in one transaction (see
    /// [`Catalogue::finish_with`]).
    pub fn finish(
        &self,
        id: &str,
        state: RunState,
        error: Option<&serde_json::Value>,
        summary: Option<&serde_json::Value>,
        at_unix_s: f64,
    ) -> Result<()> {
        self.finish_with(
            id,
            &FinalState {
                state,
                error: error.cloned(),
                summary: summary.cloned(),
                finished_unix_s: at_unix_s,
                patterns_done: None,
            },
        )
    }

    /// Records how run `id` ended, in one transaction. When the write fails for a reason of
    /// the disk (full, I/O, SQLite), the final state is still held in memory, served by
    /// [`get`](Self::get), [`list`](Self::list) and [`count_by_state`](Self::count_by_state),
    /// and written by [`retry_unpersisted`](Self::retry_unpersisted); the error is returned so
    /// the caller can report it.
    pub fn finish_with(&self, id: &str, fin: &FinalState) -> Result<()> {
        if !fin.state.is_terminal() {
            return Err(StorageError::invalid(format!(
                "run {id} cannot finish in state `{}`, which is not terminal",
                fin.state
            )));
        }
        check_time("finished_unix_s", fin.finished_unix_s)?;
        if let Some(done) = fin.patterns_done {
            check_count("patterns_done", done)?;
        }
        match self.write_final(id, fin) {
            Ok(()) => {
                self.unpersisted().remove(id);
                Ok(())
            }
            Err(e @ (StorageError::NotFound { .. } | StorageError::Invalid { .. })) => Err(e),
            Err(e) => {
                self.unpersisted().insert(id.to_owned(), fin.clone());
                Err(e)
            }
        }
    }

    fn write_final(&self, id: &str, fin: &FinalState) -> Result<()> {
        self.check_writable()?;
        let done = fin
            .patterns_done
            .map(|d| check_count("patterns_done", d))
            .transpose()?;
        let mut conn = self.conn();
        let tx = conn.transaction().map_err(|e| self.err(e))?;
        let changed = tx
            .execute(
                "UPDATE runs SET state = ?1, error = ?2, summary = ?3, finished_unix_s = ?4, \
                 patterns_done = COALESCE(?6, patterns_done) \
                 WHERE id = ?5",
                params![
                    fin.state.as_str(),
                    fin.error.as_ref().map(json_text),
                    fin.summary.as_ref().map(json_text),
                    fin.finished_unix_s,
                    id,
                    done,
                ],
            )
            .map_err(|e| self.err(e))?;
        self.found(id, changed)?;
        tx.commit().map_err(|e| self.err(e))
    }

    /// At start-up: every run left queued or running by a previous process (crash, kill -9) becomes interrupted (finished now); returns their ids.
    pub fn mark_unfinished_interrupted(&self, at_unix_s: f64) -> Result<Vec<String>> {
        let at = check_time("at_unix_s", at_unix_s)?;
        self.check_writable()?;
        let mut conn = self.conn();
        let tx = conn.transaction().map_err(|e| self.err(e))?;
        let ids = {
            let mut stmt = tx
                .prepare(
                    "SELECT id FROM runs WHERE state IN ('queued', 'running') \
                     ORDER BY created_unix_s, id",
                )
                .map_err(|e| self.err(e))?;
            let rows = stmt
                .query_map([], |row| row.get::<_, String>(0))
                .map_err(|e| self.err(e))?;
            rows.collect::<rusqlite::Result<Vec<String>>>()
                .map_err(|e| self.err(e))?
        };
        tx.execute(
            "UPDATE runs SET state = 'interrupted', finished_unix_s = ?1 \
             WHERE state IN ('queued', 'running')",
            params![at],
        )
        .map_err(|e| self.err(e))?;
        tx.commit().map_err(|e| self.err(e))?;
        Ok(ids)
    }

    /// Removes run `id`'s row (its folder is the caller's business). NotFound for an unknown
    /// id. The idempotency key it held is free again.
    pub fn delete(&self, id: &str) -> Result<()> {
        // A final state still waiting to be written would otherwise bring the row's view back.
        self.unpersisted().remove(id);
        let changed = self
            .conn()
            .execute("DELETE FROM runs WHERE id = ?1", params![id])
            .map_err(|e| self.err(e))?;
        self.found(id, changed)
    }

    /// Marks run `id` kept (the retention policy never deletes it) or not. NotFound for an
    /// unknown id.
    pub fn set_kept(&self, id: &str, kept: bool) -> Result<()> {
        let changed = self
            .conn()
            .execute("UPDATE runs SET kept = ?1 WHERE id = ?2", params![kept, id])
            .map_err(|e| self.err(e))?;
        self.found(id, changed)
    }

    /// The runs the retention policy may delete: ended and not kept, the longest-ended first
    /// (by finish time, else creation time, then id).
    pub fn retention_candidates(&self) -> Result<Vec<RunRecord>> {
        let raws = {
            let conn = self.conn();
            let mut stmt = conn
                .prepare_cached(&format!(
                    "SELECT {COLUMNS} FROM runs \
                     WHERE state NOT IN ('queued', 'running') AND kept = 0 \
                     ORDER BY COALESCE(finished_unix_s, created_unix_s), id"
                ))
                .map_err(|e| self.err(e))?;
            let rows = stmt
                .query_map([], RawRow::from_row)
                .map_err(|e| self.err(e))?;
            rows.collect::<rusqlite::Result<Vec<RawRow>>>()
                .map_err(|e| self.err(e))?
        };
        raws.into_iter().map(|r| r.decode(&self.path)).collect()
    }

    /// How many runs are in each state, every state listed (zero included) so gauges exported
    /// from it never go missing.
    pub fn count_by_state(&self) -> Result<Vec<(RunState, u64)>> {
        let counted = {
            let conn = self.conn();
            let mut stmt = conn
                .prepare_cached("SELECT state, COUNT(*) FROM runs GROUP BY state")
                .map_err(|e| self.err(e))?;
            let rows = stmt
                .query_map([], |row| {
                    Ok((row.get::<_, String>(0)?, row.get::<_, i64>(1)?))
                })
                .map_err(|e| self.err(e))?;
            rows.collect::<rusqlite::Result<Vec<(String, i64)>>>()
                .map_err(|e| self.err(e))?
        };
        let mut counts: Vec<(RunState, u64)> = RunState::ALL.iter().map(|&s| (s, 0)).collect();
        for (name, n) in counted {
            let state = name
                .parse::<RunState>()
                .map_err(|e| StorageError::corrupt(&self.path, e))?;
            if let Some(slot) = counts.iter_mut().find(|(s, _)| *s == state) {
                slot.1 = u64::try_from(n).unwrap_or(0);
            }
        }
        // A final state held in memory moves its run from the stored state to the true one.
        let held: Vec<(String, RunState)> = self
            .unpersisted()
            .iter()
            .map(|(k, v)| (k.clone(), v.state))
            .collect();
        for (id, state) in held {
            if let Some(stored) = self.query_one("id", &id)? {
                if let Some(slot) = counts.iter_mut().find(|(s, _)| *s == stored.state) {
                    slot.1 = slot.1.saturating_sub(1);
                }
                if let Some(slot) = counts.iter_mut().find(|(s, _)| *s == state) {
                    slot.1 += 1;
                }
            }
        }
        Ok(counts)
    }
}

/// Schema 1 -> 2: the `kept` column. `CREATE TABLE IF NOT EXISTS` leaves an old table as it
/// was, so the column is added only where it is missing (a new database has it already).
fn add_kept_column(conn: &Connection) -> rusqlite::Result<()> {
    let present: i64 = conn.query_row(
        "SELECT COUNT(*) FROM pragma_table_info('runs') WHERE name = 'kept'",
        [],
        |row| row.get(0),
    )?;
    if present == 0 {
        conn.execute_batch("ALTER TABLE runs ADD COLUMN kept INTEGER NOT NULL DEFAULT 0")?;
    }
    Ok(())
}

/// A new run id: `r-` + UTC time `YYYYMMDDTHHMMSSZ` + `-` + 6 hex digits from a random source,
/// e.g. `r-20261213T032245Z-3f9a1c`; ids sort by creation time and are unlikely to collide
/// even when two runs start in the same second.
pub fn new_run_id() -> String {
    let secs = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let suffix = rand::random::<u32>() & 0x00ff_ffff;
    format!("r-{}-{suffix:06x}", utc_compact(secs))
}

/// `YYYYMMDDTHHMMSSZ` for Unix seconds `secs`.
fn utc_compact(secs: u64) -> String {
    let days = i64::try_from(secs / 86_400).unwrap_or(i64::MAX / 2);
    let rem = secs % 86_400;
    let (y, m, d) = civil_from_days(days);
    format!(
        "{y:04}{m:02}{d:02}T{:02}{:02}{:02}Z",
        rem / 3600,
        (rem % 3600) / 60,
        rem % 60
    )
}

/// The proleptic Gregorian date of `days` after 1970-01-01 (H. Hinnant's civil-from-days):
/// shifting the year to start on 1 March puts the leap day at the end, so every month but
/// February has a fixed place in a 400-year era.
fn civil_from_days(days: i64) -> (i64, u32, u32) {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097); // [0, 146096]
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365; // [0, 399]
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100); // [0, 365]
    let mp = (5 * doy + 2) / 153; // [0, 11], March = 0
    let d = doy - (153 * mp + 2) / 5 + 1; // [1, 31]
    let m = if mp < 10 { mp + 3 } else { mp - 9 }; // [1, 12]
    let y = yoe + era * 400 + i64::from(m <= 2);
    // Both are within their small ranges by construction.
    (
        y,
        u32::try_from(m).unwrap_or(1),
        u32::try_from(d).unwrap_or(1),
    )
}

/// Whether `id` can be a run id: starts with `r-`, 3..=64 chars, only [a-z0-9A-Z-], so ids taken from URLs can never reach outside the data directory.
pub fn is_valid_run_id(id: &str) -> bool {
    (3..=64).contains(&id.len())
        && id.starts_with("r-")
        && id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-')
}

/// The current time in Unix seconds, the clock every catalogue timestamp is taken from.
pub fn now_unix_s() -> f64 {
    match SystemTime::now().duration_since(UNIX_EPOCH) {
        Ok(d) => d.as_secs_f64(),
        Err(before) => -before.duration().as_secs_f64(),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use serde_json::json;

    fn record(id: &str, created: f64) -> RunRecord {
        RunRecord {
            id: id.to_owned(),
            state: RunState::Queued,
            created_unix_s: created,
            started_unix_s: None,
            finished_unix_s: None,
            request: json!({"layout": {"rings": 8}, "patterns": 128, "scene": "s.toml"}),
            idempotency_key: None,
            request_digest: None,
            patterns_done: 0,
            patterns_total: 128,
            error: None,
            summary: None,
            first_pattern_unix_s: None,
            kept: false,
        }
    }

    fn open_temp() -> (tempfile::TempDir, Catalogue) {
        let dir = tempfile::tempdir().unwrap();
        let cat = Catalogue::open(&dir.path().join("runs.db")).unwrap();
        (dir, cat)
    }

    #[test]
    fn a_final_state_that_cannot_be_written_is_served_from_memory_until_a_retry_stores_it() {
        use crate::storage::faults::{clear, inject, FaultPlan};
        let (dir, cat) = open_temp();
        for (i, id) in ["r-a", "r-b", "r-c"].iter().enumerate() {
            cat.insert(&record(id, 10.0 + i as f64)).unwrap();
        }
        cat.set_state("r-b", RunState::Running, 11.5).unwrap();
        cat.set_progress("r-b", 40, 128, 11.6).unwrap();
        inject(dir.path(), FaultPlan::no_space_on_file("runs.db"));
        assert_eq!(
            cat.set_progress("r-b", 50, 128, 11.7).unwrap_err().kind(),
            "storage-no-space"
        );
        let fin = FinalState {
            state: RunState::Failed,
            error: Some(json!({"message": "runs.db: No space left on device"})),
            summary: None,
            finished_unix_s: 12.0,
            patterns_done: Some(40),
        };
        let e = cat.finish_with("r-b", &fin).unwrap_err();
        assert_eq!(e.kind(), "storage-no-space");
        assert!(e.to_string().contains("runs.db"), "{e}");
        // Every read tells the truth although the database still says running.
        let got = cat.get("r-b").unwrap().unwrap();
        assert_eq!(
            (got.state, got.finished_unix_s),
            (RunState::Failed, Some(12.0))
        );
        assert_eq!(got.error, fin.error);
        let running = cat.list(10, Some(RunState::Running)).unwrap();
        assert!(running.is_empty(), "{running:?}");
        let failed = cat.list(10, Some(RunState::Failed)).unwrap();
        assert_eq!(failed.len(), 1);
        let all: Vec<String> = cat
            .list(2, None)
            .unwrap()
            .into_iter()
            .map(|r| r.id)
            .collect();
        assert_eq!(all, ["r-c", "r-b"]);
        let counts = cat.count_by_state().unwrap();
        let n = |st: RunState| counts.iter().find(|(s, _)| *s == st).unwrap().1;
        assert_eq!((n(RunState::Running), n(RunState::Failed)), (0, 1));
        assert_eq!(cat.unpersisted_ids(), ["r-b"]);
        // Still full: the retry fails and keeps it.
        assert!(cat.retry_unpersisted().is_err());
        assert_eq!(cat.unpersisted_ids().len(), 1);
        clear(dir.path());
        assert_eq!(cat.retry_unpersisted().unwrap(), 0);
        drop(cat);
        let reopened = Catalogue::open(&dir.path().join("runs.db")).unwrap();
        let got = reopened.get("r-b").unwrap().unwrap();
        assert_eq!((got.state, got.patterns_done), (RunState::Failed, 40));
        assert_eq!(got.error, fin.error);
    }

    #[test]
    fn catalogue_is_send_and_sync() {
        fn assert_send_sync<T: Send + Sync>() {}
        assert_send_sync::<Catalogue>();
    }

    #[test]
    fn states_round_trip_through_text_and_json() {
        for s in RunState::ALL {
            assert_eq!(s.as_str().parse::<RunState>().unwrap(), s);
            assert_eq!(serde_json::to_value(s).unwrap(), json!(s.as_str()));
            assert_eq!(s.to_string(), s.as_str());
        }
        let e = "done".parse::<RunState>().unwrap_err();
        assert!(e.contains("`done`") && e.contains("interrupted"), "{e}");
        let terminal: Vec<RunState> = RunState::ALL
            .into_iter()
            .filter(|s| s.is_terminal())
            .collect();
        assert_eq!(
            terminal,
            [
                RunState::Succeeded,
                RunState::Failed,
                RunState::Cancelled,
                RunState::Interrupted
            ]
        );
    }

    #[test]
    fn insert_get_round_trip() {
        let (_dir, cat) = open_temp();
        let mut rec = record("r-20260101T000000Z-000001", 1_767_225_600.25);
        rec.idempotency_key = Some("key-1".into());
        rec.request_digest = Some("ab12".into());
        rec.error = Some(json!({"kind": "x", "detail": [1, 2.5, null]}));
        rec.summary = Some(json!({"psnr_db": 31.4159}));
        rec.started_unix_s = Some(1_767_225_601.5);
        rec.patterns_done = 7;
        rec.first_pattern_unix_s = Some(1_767_225_602.0);
        cat.insert(&rec).unwrap();
        assert_eq!(cat.get(&rec.id).unwrap(), Some(rec.clone()));
        assert_eq!(cat.get("r-nope").unwrap(), None);
        assert_eq!(cat.find_by_idempotency_key("key-1").unwrap(), Some(rec));
        assert_eq!(cat.find_by_idempotency_key("key-2").unwrap(), None);
    }

    #[test]
    fn insert_rejects_values_sqlite_cannot_keep() {
        let (_dir, cat) = open_temp();
        let mut rec = record("r-a", f64::NAN);
        assert_eq!(cat.insert(&rec).unwrap_err().kind(), "storage-invalid");
        rec.created_unix_s = 1.0;
        rec.patterns_total = u64::MAX;
        assert_eq!(cat.insert(&rec).unwrap_err().kind(), "storage-invalid");
        rec.patterns_total = 1;
        cat.insert(&rec).unwrap();
        // The same id twice is an SQL constraint failure, not an idempotency conflict.
        assert_eq!(cat.insert(&rec).unwrap_err().kind(), "storage-sqlite");
    }

    #[test]
    fn list_orders_filters_and_limits() {
        let (_dir, cat) = open_temp();
        cat.insert(&record("r-b", 10.0)).unwrap();
        cat.insert(&record("r-a", 10.0)).unwrap();
        cat.insert(&record("r-c", 5.0)).unwrap();
        cat.insert(&record("r-d", 20.0)).unwrap();
        cat.set_state("r-a", RunState::Running, 11.0).unwrap();
        cat.set_state("r-d", RunState::Running, 21.0).unwrap();
        let ids = |v: Vec<RunRecord>| v.into_iter().map(|r| r.id).collect::<Vec<_>>();
        assert_eq!(
            ids(cat.list(100, None).unwrap()),
            ["r-d", "r-b", "r-a", "r-c"]
        );
        assert_eq!(ids(cat.list(2, None).unwrap()), ["r-d", "r-b"]);
        assert!(cat.list(0, None).unwrap().is_empty());
        assert_eq!(
            ids(cat.list(usize::MAX, Some(RunState::Running)).unwrap()),
            ["r-d", "r-a"]
        );
        assert_eq!(ids(cat.list(1, Some(RunState::Queued)).unwrap()), ["r-b"]);
        assert!(cat.list(10, Some(RunState::Failed)).unwrap().is_empty());
    }

    #[test]
    fn duplicate_idempotency_key_names_the_existing_run() {
        let (_dir, cat) = open_temp();
        let mut first = record("r-first", 1.0);
        first.idempotency_key = Some("same".into());
        cat.insert(&first).unwrap();
        let mut second = record("r-second", 2.0);
        second.idempotency_key = Some("same".into());
        let err = cat.insert(&second).unwrap_err();
        assert_eq!(
            err,
            StorageError::DuplicateIdempotencyKey {
                key: "same".into(),
                existing_id: "r-first".into()
            }
        );
        assert_eq!(err.kind(), "duplicate-idempotency-key");
        assert_eq!(cat.get("r-second").unwrap(), None);
        // Runs without a key never conflict with each other.
        cat.insert(&record("r-x", 3.0)).unwrap();
        cat.insert(&record("r-y", 4.0)).unwrap();
    }

    #[test]
    fn set_state_sets_start_and_finish_times() {
        let (_dir, cat) = open_temp();
        cat.insert(&record("r-s", 1.0)).unwrap();
        cat.set_state("r-s", RunState::Running, 2.0).unwrap();
        cat.set_state("r-s", RunState::Running, 3.0).unwrap();
        let r = cat.get("r-s").unwrap().unwrap();
        assert_eq!(
            (r.state, r.started_unix_s, r.finished_unix_s),
            (RunState::Running, Some(2.0), None)
        );
        cat.set_state("r-s", RunState::Cancelled, 4.0).unwrap();
        let r = cat.get("r-s").unwrap().unwrap();
        assert_eq!(
            (r.state, r.started_unix_s, r.finished_unix_s),
            (RunState::Cancelled, Some(2.0), Some(4.0))
        );
        let err = cat
            .set_state("r-missing", RunState::Running, 1.0)
            .unwrap_err();
        assert_eq!(
            err,
            StorageError::NotFound {
                id: "r-missing".into()
            }
        );
        assert_eq!(err.kind(), "run-not-found");
    }

    #[test]
    fn progress_records_time_of_first_pattern_once() {
        let (_dir, cat) = open_temp();
        cat.insert(&record("r-p", 1.0)).unwrap();
        cat.set_progress("r-p", 0, 128, 2.0).unwrap();
        assert_eq!(cat.get("r-p").unwrap().unwrap().first_pattern_unix_s, None);
        cat.set_progress("r-p", 16, 128, 3.0).unwrap();
        cat.set_progress("r-p", 32, 128, 4.0).unwrap();
        let r = cat.get("r-p").unwrap().unwrap();
        assert_eq!(
            (r.patterns_done, r.patterns_total, r.first_pattern_unix_s),
            (32, 128, Some(3.0))
        );
        assert_eq!(
            cat.set_progress("r-q", 1, 1, 1.0).unwrap_err().kind(),
            "run-not-found"
        );
    }

    #[test]
    fn finish_stores_error_and_summary_and_needs_a_terminal_state() {
        let (_dir, cat) = open_temp();
        cat.insert(&record("r-f", 1.0)).unwrap();
        let err = json!({"type": "about:blank", "title": "rig fault"});
        assert_eq!(
            cat.finish("r-f", RunState::Running, Some(&err), None, 2.0)
                .unwrap_err()
                .kind(),
            "storage-invalid"
        );
        cat.finish(
            "r-f",
            RunState::Failed,
            Some(&err),
            Some(&json!({"n": 3})),
            5.0,
        )
        .unwrap();
        let r = cat.get("r-f").unwrap().unwrap();
        assert_eq!(r.state, RunState::Failed);
        assert_eq!(r.error, Some(err.clone()));
        assert_eq!(r.summary, Some(json!({"n": 3})));
        assert_eq!(r.finished_unix_s, Some(5.0));
        assert_eq!(
            cat.finish("r-g", RunState::Failed, None, None, 1.0)
                .unwrap_err()
                .kind(),
            "run-not-found"
        );
    }

    #[test]
    fn unfinished_runs_become_interrupted_and_counts_cover_every_state() {
        let (_dir, cat) = open_temp();
        for (i, id) in ["r-1", "r-2", "r-3", "r-4"].iter().enumerate() {
            cat.insert(&record(id, i as f64)).unwrap();
        }
        cat.set_state("r-2", RunState::Running, 10.0).unwrap();
        cat.finish("r-3", RunState::Succeeded, None, None, 11.0)
            .unwrap();
        let ids = cat.mark_unfinished_interrupted(20.0).unwrap();
        assert_eq!(ids, ["r-1", "r-2", "r-4"]);
        for id in &ids {
            let r = cat.get(id).unwrap().unwrap();
            assert_eq!(
                (r.state, r.finished_unix_s),
                (RunState::Interrupted, Some(20.0))
            );
        }
        assert_eq!(cat.get("r-3").unwrap().unwrap().finished_unix_s, Some(11.0));
        assert!(cat.mark_unfinished_interrupted(30.0).unwrap().is_empty());
        let counts = cat.count_by_state().unwrap();
        assert_eq!(
            counts,
            [
                (RunState::Queued, 0),
                (RunState::Running, 0),
                (RunState::Succeeded, 1),
                (RunState::Failed, 0),
                (RunState::Cancelled, 0),
                (RunState::Interrupted, 3),
            ]
        );
    }

    #[test]
    fn reopening_keeps_the_runs() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("nested").join("runs.db");
        let mut rec = record("r-keep", 42.0);
        rec.idempotency_key = Some("k".into());
        {
            let cat = Catalogue::open(&path).unwrap();
            assert_eq!(cat.path(), path);
            cat.insert(&rec).unwrap();
            cat.set_progress("r-keep", 3, 128, 43.0).unwrap();
        }
        let cat = Catalogue::open(&path).unwrap();
        let got = cat.get("r-keep").unwrap().unwrap();
        assert_eq!(got.patterns_done, 3);
        assert_eq!(got.first_pattern_unix_s, Some(43.0));
        assert_eq!(
            cat.insert(&RunRecord {
                id: "r-other".into(),
                ..rec
            })
            .unwrap_err()
            .kind(),
            "duplicate-idempotency-key"
        );
        let mode: String = cat
            .conn()
            .pragma_query_value(None, "journal_mode", |row| row.get(0))
            .unwrap();
        assert_eq!(mode, "wal");
    }

    #[test]
    fn delete_and_kept_act_on_one_row_and_retention_skips_active_and_kept_runs() {
        let (_dir, cat) = open_temp();
        for (id, t) in [("r-a", 1.0), ("r-b", 2.0), ("r-c", 3.0), ("r-d", 4.0)] {
            cat.insert(&record(id, t)).unwrap();
        }
        cat.finish("r-b", RunState::Succeeded, None, None, 20.0)
            .unwrap();
        cat.finish("r-a", RunState::Failed, None, None, 30.0)
            .unwrap();
        cat.finish("r-c", RunState::Cancelled, None, None, 10.0)
            .unwrap();
        cat.set_state("r-d", RunState::Running, 5.0).unwrap();
        cat.set_kept("r-c", true).unwrap();
        assert!(cat.get("r-c").unwrap().unwrap().kept);
        // Ended first first; the kept and the running ones never.
        let ids: Vec<String> = cat
            .retention_candidates()
            .unwrap()
            .into_iter()
            .map(|r| r.id)
            .collect();
        assert_eq!(ids, ["r-b", "r-a"]);
        cat.set_kept("r-c", false).unwrap();
        assert!(!cat.get("r-c").unwrap().unwrap().kept);
        cat.delete("r-b").unwrap();
        assert_eq!(cat.get("r-b").unwrap(), None);
        assert_eq!(cat.delete("r-b").unwrap_err().kind(), "run-not-found");
        assert_eq!(
            cat.set_kept("r-zz", true).unwrap_err().kind(),
            "run-not-found"
        );
    }

    #[test]
    fn a_version_1_database_is_migrated_and_its_runs_stay_readable() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("runs.db");
        {
            // The version-1 table, as the previous release created it.
            let conn = Connection::open(&path).unwrap();
            conn.execute_batch(
                "CREATE TABLE runs (id TEXT PRIMARY KEY NOT NULL, state TEXT NOT NULL, \
                 created_unix_s REAL NOT NULL, started_unix_s REAL, finished_unix_s REAL, \
                 request TEXT NOT NULL, idempotency_key TEXT UNIQUE, request_digest TEXT, \
                 patterns_done INTEGER NOT NULL DEFAULT 0, \
                 patterns_total INTEGER NOT NULL DEFAULT 0, error TEXT, summary TEXT, \
                 first_pattern_unix_s REAL); \
                 INSERT INTO runs (id, state, created_unix_s, finished_unix_s, request) \
                 VALUES ('r-old', 'succeeded', 1.0, 2.0, '{}'); \
                 PRAGMA user_version = 1;",
            )
            .unwrap();
        }
        let cat = Catalogue::open(&path).unwrap();
        let old = cat.get("r-old").unwrap().unwrap();
        assert_eq!(old.state, RunState::Succeeded);
        assert!(!old.kept);
        cat.set_kept("r-old", true).unwrap();
        let version: i64 = cat
            .conn()
            .pragma_query_value(None, "user_version", |row| row.get(0))
            .unwrap();
        assert_eq!(version, SCHEMA_VERSION);
        drop(cat);
        // Opening again changes nothing.
        let cat = Catalogue::open(&path).unwrap();
        assert!(cat.get("r-old").unwrap().unwrap().kept);
    }

    #[test]
    fn newer_schema_version_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("runs.db");
        drop(Catalogue::open(&path).unwrap());
        {
            let conn = Connection::open(&path).unwrap();
            conn.pragma_update(None, "user_version", SCHEMA_VERSION + 1)
                .unwrap();
        }
        let err = Catalogue::open(&path).unwrap_err();
        assert_eq!(err.kind(), "storage-corrupt");
        assert!(err.to_string().contains("newer"), "{err}");
    }

    #[test]
    fn a_file_that_is_not_a_database_is_corrupt() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("runs.db");
        std::fs::write(&path, vec![0x5a; 4096]).unwrap();
        let err = Catalogue::open(&path).unwrap_err();
        assert_eq!(err.kind(), "storage-corrupt", "{err}");
    }

    #[test]
    fn run_ids_are_well_formed() {
        for _ in 0..32 {
            let id = new_run_id();
            assert!(is_valid_run_id(&id), "{id}");
            let b = id.as_bytes();
            assert_eq!(id.len(), 25, "{id}");
            assert_eq!((b[10], b[17], b[18]), (b'T', b'Z', b'-'), "{id}");
            assert!(id[19..].bytes().all(|c| c.is_ascii_hexdigit()), "{id}");
        }
        assert!(is_valid_run_id("r-1"));
        assert!(is_valid_run_id("r-20261213T032245Z-3f9a1c"));
        let too_long = format!("r-{}", "a".repeat(63));
        assert_eq!(too_long.len(), 65);
        for bad in [
            "", "r-", "../x", "r-a/b", "r-..", "x-123", "r-a b", "r-\u{e9}", &too_long,
        ] {
            assert!(!is_valid_run_id(bad), "{bad:?}");
        }
        assert!(is_valid_run_id(&too_long[..64]));
    }

    #[test]
    fn utc_dates_are_computed_without_a_calendar_library() {
        assert_eq!(utc_compact(0), "19700101T000000Z");
        assert_eq!(utc_compact(951_782_400), "20000229T000000Z");
        assert_eq!(utc_compact(1_700_000_000), "20231114T221320Z");
        assert_eq!(utc_compact(1_709_164_800), "20240229T000000Z");
        assert_eq!(utc_compact(1_709_251_199), "20240229T235959Z");
        assert_eq!(civil_from_days(-1), (1969, 12, 31));
        let now = now_unix_s();
        assert!(now > 1_700_000_000.0, "{now}");
    }
}
