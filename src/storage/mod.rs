//! Durable state of the daemon: the run catalogue and the raw histogram chunks of each run.
//!
//! The daemon must survive a crash, a `kill -9` or a power cut without losing what it already
//! reported to clients. Two stores cover that:
//!
//! * [`catalogue`] keeps one row per run in SQLite (WAL, `synchronous=FULL`), so the list of
//!   runs, their states and their idempotency keys outlive the process;
//! * [`chunks`] appends each run's patterns and histograms to a checksummed, append-only file,
//!   so that every histogram counted as stored can be read back after a crash and a torn final
//!   write is recognised instead of being mistaken for data.
//!
//! Both report failures as a [`StorageError`], which names the file and carries a stable
//! [`kind`](StorageError::kind) for problem responses and logs.

pub mod catalogue;
pub mod chunks;
pub mod faults;
pub mod files;
pub mod npy;

pub use catalogue::{
    is_valid_run_id, new_run_id, now_unix_s, Catalogue, FinalState, RunRecord, RunState,
};
pub use chunks::{read_chunks, ChunkRead, ChunkWriter, CHUNK_FILE};
pub use faults::{free_bytes, FaultPlan};
pub use files::{write_atomic, AtomicFile};

use std::path::Path;

/// Failures of the storage layer; each names the file or the run it concerns.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum StorageError {
    /// SQLite refused an operation on the catalogue database.
    #[error("run catalogue {path}: {message}")]
    Sqlite {
        /// The database file.
        path: String,
        /// What SQLite reported.
        message: String,
    },
    /// Reading, writing or syncing a file failed.
    #[error("{path}: {message}")]
    Io {
        /// The file or directory.
        path: String,
        /// What the operating system reported.
        message: String,
    },
    /// The file system is full (`ENOSPC`): the write to this file could not be made.
    #[error("{path}: {message}")]
    NoSpace {
        /// The file that could not be written.
        path: String,
        /// What the operating system reported ("No space left on device").
        message: String,
    },
    /// Free space fell below the configured reserve; the daemon stops writing before the disk
    /// is full, so the catalogue and the results still fit.
    #[error(
        "{path}: {free_bytes} bytes free, below the reserve of {reserve_bytes} bytes \
         (storage.reserve_bytes)"
    )]
    Reserve {
        /// The data directory.
        path: String,
        /// Free bytes measured.
        free_bytes: u64,
        /// The configured reserve.
        reserve_bytes: u64,
    },
    /// A stored file does not have the expected structure (bad header, unknown version,
    /// wrong cells or bins, undecodable catalogue row).
    #[error("{path} is corrupt: {message}")]
    Corrupt {
        /// The damaged file.
        path: String,
        /// What is wrong with it.
        message: String,
    },
    /// A caller handed over data that cannot be stored as given (wrong lengths, non-finite
    /// times, out-of-range counters).
    #[error("invalid data for storage: {what}")]
    Invalid {
        /// What is wrong, with the expected and the received value.
        what: String,
    },
    /// A run with this idempotency key exists already; the client should be pointed at it
    /// rather than a second run being started.
    #[error("idempotency key `{key}` is already used by run {existing_id}")]
    DuplicateIdempotencyKey {
        /// The key the client sent.
        key: String,
        /// The run that holds the key.
        existing_id: String,
    },
    /// No run has this id.
    #[error("no run with id `{id}`")]
    NotFound {
        /// The id that was asked for.
        id: String,
    },
}

impl StorageError {
    /// A stable, machine-readable class of the error, for problem responses and metrics
    /// labels; it does not change when the wording of the message does.
    pub fn kind(&self) -> &'static str {
        match self {
            StorageError::Sqlite { .. } => "storage-sqlite",
            StorageError::Io { .. } => "storage-io",
            StorageError::NoSpace { .. } => "storage-no-space",
            StorageError::Reserve { .. } => "storage-reserve",
            StorageError::Corrupt { .. } => "storage-corrupt",
            StorageError::Invalid { .. } => "storage-invalid",
            StorageError::DuplicateIdempotencyKey { .. } => "duplicate-idempotency-key",
            StorageError::NotFound { .. } => "run-not-found",
        }
    }

    pub(crate) fn io(path: &Path, e: impl std::fmt::Display) -> Self {
        StorageError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        }
    }

    /// An I/O failure on `path`, with a full file system recognised as [`StorageError::NoSpace`].
    pub fn from_io(path: &Path, e: std::io::Error) -> Self {
        let path = path.display().to_string();
        if e.kind() == std::io::ErrorKind::StorageFull {
            StorageError::NoSpace {
                path,
                message: e.to_string(),
            }
        } else {
            StorageError::Io {
                path,
                message: e.to_string(),
            }
        }
    }

    /// The file or directory the error concerns, when it names one.
    pub fn path(&self) -> Option<&str> {
        match self {
            StorageError::Sqlite { path, .. }
            | StorageError::Io { path, .. }
            | StorageError::NoSpace { path, .. }
            | StorageError::Reserve { path, .. }
            | StorageError::Corrupt { path, .. } => Some(path),
            _ => None,
        }
    }

    pub(crate) fn corrupt(path: &Path, message: impl Into<String>) -> Self {
        StorageError::Corrupt {
            path: path.display().to_string(),
            message: message.into(),
        }
    }

    pub(crate) fn invalid(what: impl Into<String>) -> Self {
        StorageError::Invalid { what: what.into() }
    }
}

/// The storage layer's result type.
pub type Result<T> = std::result::Result<T, StorageError>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_are_stable_and_messages_name_the_file() {
        let cases = [
            (
                StorageError::Sqlite {
                    path: "/d/runs.db".into(),
                    message: "disk I/O error".into(),
                },
                "storage-sqlite",
                "/d/runs.db",
            ),
            (
                StorageError::io(Path::new("/d/x"), "denied"),
                "storage-io",
                "/d/x",
            ),
            (
                StorageError::from_io(Path::new("/d/h.npy"), faults::no_space_error()),
                "storage-no-space",
                "/d/h.npy: No space left on device",
            ),
            (
                StorageError::Reserve {
                    path: "/d".into(),
                    free_bytes: 10,
                    reserve_bytes: 20,
                },
                "storage-reserve",
                "storage.reserve_bytes",
            ),
            (
                StorageError::corrupt(Path::new("/d/h.chunks"), "bad magic"),
                "storage-corrupt",
                "/d/h.chunks",
            ),
            (
                StorageError::invalid("3 words, expected 2"),
                "storage-invalid",
                "3 words",
            ),
            (
                StorageError::DuplicateIdempotencyKey {
                    key: "k1".into(),
                    existing_id: "r-1".into(),
                },
                "duplicate-idempotency-key",
                "r-1",
            ),
            (
                StorageError::NotFound { id: "r-2".into() },
                "run-not-found",
                "r-2",
            ),
        ];
        for (e, kind, needle) in cases {
            assert_eq!(e.kind(), kind);
            assert!(e.to_string().contains(needle), "{e}");
        }
    }
}
