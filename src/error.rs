//! The library's error type: every failure names what is wrong and carries a stable kind.

use crate::imaging::layout::LayoutError;
use r3dcgi_instrument::InstrumentError;
use r3dcgi_sim::physics::PhysicsError;
use r3dcgi_sim::scene::SceneError;
use std::path::Path;

/// Errors of the r3dcgi library.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A layout parameter is wrong.
    #[error(transparent)]
    Layout(#[from] LayoutError),
    /// The scene could not be loaded.
    #[error(transparent)]
    Scene(#[from] SceneError),
    /// An instrument (file or request section) could not be read.
    #[error(transparent)]
    Instrument(#[from] InstrumentError),
    /// The scene does not fit the acquisition (e.g. a return outside the histogram window).
    #[error(transparent)]
    Physics(#[from] PhysicsError),
    /// A user-supplied value is out of range.
    #[error("invalid `{field}`: {message}")]
    Invalid {
        /// The parameter, as spelled on the command line or in JSON.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// Reading or writing a file failed.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// A calibration is missing, corrupt, or does not fit the run.
    #[error(transparent)]
    Calibration(#[from] crate::calibration::CalibrationError),
    /// The rig of a run could not be opened (a device missing, an emulator that would not
    /// start).
    #[error("the rig could not be opened: {message}")]
    Rig {
        /// Which device, and why.
        message: String,
    },
    /// Storing a file failed (a full disk among others), as the storage layer reported it.
    #[error(transparent)]
    Storage(#[from] crate::storage::StorageError),
    /// A run folder's content is inconsistent or unreadable.
    #[error("run folder {path}: {message}")]
    RunFolder {
        /// The file inside the folder.
        path: String,
        /// What is wrong.
        message: String,
    },
}

impl Error {
    /// A stable, machine-readable class of the error.
    pub fn kind(&self) -> &'static str {
        match self {
            Error::Layout(_) => "invalid-layout",
            Error::Scene(e) => e.kind(),
            Error::Instrument(e) => e.kind(),
            Error::Physics(e) => e.kind(),
            Error::Invalid { .. } => "invalid-input",
            Error::Io { .. } => "io",
            Error::Calibration(e) => e.kind(),
            Error::Rig { .. } => "rig-unavailable",
            Error::RunFolder { .. } => "run-folder",
            Error::Storage(e) => e.kind(),
        }
    }

    /// An [`Error::Invalid`] for `field`.
    pub fn invalid(field: &str, message: impl Into<String>) -> Self {
        Error::Invalid {
            field: field.to_owned(),
            message: message.into(),
        }
    }

    /// An [`Error::Io`] for `path`.
    pub fn io(path: &Path, e: impl std::fmt::Display) -> Self {
        Error::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        }
    }
}

/// The library's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;
