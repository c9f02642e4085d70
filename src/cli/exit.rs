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
