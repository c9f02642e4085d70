//! Exit codes and the one error line each failure prints.

use std::process::ExitCode;

/// Bad input, the user's to fix: one line, exit code 2.
pub fn usage_error(message: impl std::fmt::Display) -> ExitCode {
    eprintln!("error: {message}");
    ExitCode::from(2)
}

/// A failure that is not the input's fault: one line, exit code 1.
pub fn runtime_error(message: impl std::fmt::Display) -> ExitCode {
    eprintln!("error: {message}");
    ExitCode::from(1)
}

/// Exit code of a library error: 1 for I/O (the input was fine), 2 for bad input.
pub fn library_error(e: &r3dcgi::Error) -> ExitCode {
    eprintln!("error: {e}");
    ExitCode::from(if matches!(e, r3dcgi::Error::Io { .. }) {
        1
    } else {
        2
    })
}

/// How many worker threads a command's tokio runtime gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Threads {
    /// The calling thread only: benchmarks that time one thing, so no other task competes.
    One,
    /// Two workers: an acquisition's engine and the devices' tasks, without taking every core
    /// from the reconstruction that follows.
    Two,
    /// One per core: the daemon and load generators.
    Cores,
}

/// Starts the tokio runtime a command runs on; a failure (the OS refusing threads or a timer)
/// is not the input's fault, so it prints its one line and gives exit code 1.
pub fn start_runtime(threads: Threads) -> Result<tokio::runtime::Runtime, ExitCode> {
    let mut builder = match threads {
        Threads::One => tokio::runtime::Builder::new_current_thread(),
        Threads::Two => {
            let mut b = tokio::runtime::Builder::new_multi_thread();
            b.worker_threads(2);
            b
        }
        Threads::Cores => tokio::runtime::Builder::new_multi_thread(),
    };
    builder
        .enable_all()
        .build()
        .map_err(|e| runtime_error(format!("cannot start the runtime: {e}")))
}
