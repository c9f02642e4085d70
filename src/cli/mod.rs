//! The commands of the `r3dcgi` binary, one file each; [`args`] holds the flags several of them
//! share and [`exit`] the exit codes. (This module is part of the binary, not of the library: the
//! library returns typed errors, and only the binary turns them into `anyhow` chains and exit
//! codes.)
//!
//! Bring-up commands: `r3dcgi dmd`, `r3dcgi pulser` and `r3dcgi detector` drive one device at a
//! time, so a lab can bring a rig up device by device before the first run.
//!
//! Each command opens its device with the same code the daemon uses ([`r3dcgi::rig_open`]), or,
//! with `--emulated`, starts the byte-level emulator of that device in this process and runs the
//! same real driver against it. It prints what it did and what the device answered (`--json`:
//! one object for scripts), and a device failure ends it with exit code 1 and the device's own
//! error kind and message; bad input ends it with exit code 2 and the name of what is wrong.

pub mod acquire;
pub mod args;
pub mod bench;
pub mod calibrate;
pub mod detector;
pub mod devices;
pub mod dmd;
pub mod exit;
pub mod layout;
pub mod ptu;
pub mod pulser;
pub mod reconstruct;
pub mod serve;
pub mod simulate;

use std::fmt;
use std::process::ExitCode;

use clap::Args;
use r3dcgi_drivers::{DetectorError, DeviceInfo, DeviceRole, DmdError, ErrorKind, PulserError};
use r3dcgi_sim::faults::{Fault, FaultPlan, Injection};
use serde::Serialize;

/// Why a bring-up command failed; decides the exit code and the error line.
#[derive(Debug)]
pub enum Failure {
    /// Bad input (a flag, a file, a selector): exit code 2.
    Usage(String),
    /// The device or its driver failed: exit code 1, with the device's error kind and message.
    Device {
        /// Which device.
        role: DeviceRole,
        /// What was under way (`connect`, `load_frame`, `fire 2 of 3`, ...).
        operation: String,
        /// The class of the failure, as the driver reports it.
        kind: ErrorKind,
        /// The driver's message, which carries the device's own words.
        message: String,
    },
    /// Ctrl-C: exit code 130, as a shell reports an interrupted command.
    Interrupted,
    /// Anything else (the runtime, an emulator that would not start): exit code 1.
    Other(anyhow::Error),
}

impl fmt::Display for Failure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Failure::Usage(m) => f.write_str(m),
            Failure::Device {
                role,
                operation,
                kind,
                message,
            } => write!(f, "{role} {operation} failed ({kind}): {message}"),
            Failure::Interrupted => f.write_str("interrupted (Ctrl-C)"),
            Failure::Other(e) => write!(f, "{e:#}"),
        }
    }
}

impl Failure {
    fn exit_code(&self) -> ExitCode {
        ExitCode::from(match self {
            Failure::Usage(_) => 2,
            Failure::Interrupted => 130,
            Failure::Device { .. } | Failure::Other(_) => 1,
        })
    }

    fn to_json(&self) -> serde_json::Value {
        match self {
            Failure::Device {
                role,
                operation,
                kind,
                message,
            } => serde_json::json!({
                "role": role.as_str(),
                "operation": operation,
                "kind": kind.as_str(),
                "message": message,
            }),
            Failure::Usage(m) => serde_json::json!({ "kind": "usage", "message": m }),
            Failure::Interrupted => {
                serde_json::json!({ "kind": "interrupted", "message": self.to_string() })
            }
            Failure::Other(e) => {
                serde_json::json!({ "kind": "other", "message": format!("{e:#}") })
            }
        }
    }
}

/// A driver error that knows its class, so every device's errors map to [`Failure::Device`]
/// the same way.
pub trait KindedError: fmt::Display {
    /// The class of the failure.
    fn error_kind(&self) -> ErrorKind;
}

impl KindedError for DmdError {
    fn error_kind(&self) -> ErrorKind {
        self.kind()
    }
}

impl KindedError for PulserError {
    fn error_kind(&self) -> ErrorKind {
        self.kind()
    }
}

impl KindedError for DetectorError {
    fn error_kind(&self) -> ErrorKind {
        self.kind()
    }
}

/// Turns a driver result into a [`Failure::Device`] naming the role and the operation.
pub trait OnDevice<T> {
    /// The result, with a failure naming `role` and `operation`.
    fn on(self, role: DeviceRole, operation: &str) -> Result<T, Failure>;
}

impl<T, E: KindedError> OnDevice<T> for Result<T, E> {
    fn on(self, role: DeviceRole, operation: &str) -> Result<T, Failure> {
        self.map_err(|e| Failure::Device {
            role,
            operation: operation.to_owned(),
            kind: e.error_kind(),
            message: e.to_string(),
        })
    }
}

/// The flags every bring-up command shares: emulation, fault injection and output format.
#[derive(Args, Debug, Clone, Default)]
pub struct CommonArgs {
    /// Start the device's byte-level emulator in this process and run the real driver against
    /// it (D4100: the emulated USB transport; pulser and detector: a real pseudo-terminal).
    #[arg(long, global = true)]
    pub emulated: bool,
    /// Inject a fault into the emulator, FAULT@K as in `simulate --inject` (K counts the
    /// device's own operations: D4100 frame uploads, pulser triggers, detector patterns);
    /// repeatable, needs --emulated.
    #[arg(long = "inject", value_name = "FAULT@K", global = true)]
    pub inject: Vec<String>,
    /// Print one JSON object (steps, device description, result or error) instead of text.
    #[arg(long, global = true)]
    pub json: bool,
}

impl CommonArgs {
    /// The fault plan for the emulator; faults of another device's emulator are refused, so
    /// an injection cannot silently do nothing.
    pub fn fault_plan(&self, role: DeviceRole, accepted: &[Fault]) -> Result<FaultPlan, Failure> {
        if !self.inject.is_empty() && !self.emulated {
            return Err(Failure::Usage(
                "--inject acts on an emulator: add --emulated".into(),
            ));
        }
        let mut injections = Vec::with_capacity(self.inject.len());
        for spec in &self.inject {
            let i: Injection = spec
                .parse()
                .map_err(|e| Failure::Usage(format!("invalid `--inject`: {e}")))?;
            if !accepted.contains(&i.fault) {
                let names: Vec<&str> = accepted.iter().map(|f| f.name()).collect();
                return Err(Failure::Usage(format!(
                    "invalid `--inject`: `{}` does not act on the {role} emulator; one of {}",
                    i.fault.name(),
                    names.join(", ")
                )));
            }
            injections.push(i);
        }
        Ok(FaultPlan::new(&injections))
    }
}

/// What one command did, printed as it happens (text) or at the end as one object (`--json`).
pub struct Report {
    role: DeviceRole,
    json: bool,
    steps: Vec<serde_json::Value>,
    fields: serde_json::Map<String, serde_json::Value>,
}

impl Report {
    /// An empty report for `role`.
    pub fn new(role: DeviceRole, json: bool) -> Self {
        Self {
            role,
            json,
            steps: Vec::new(),
            fields: serde_json::Map::new(),
        }
    }

    /// One thing done and what the device answered: `action: answer` in text.
    pub fn step(&mut self, action: &str, answer: impl Into<String>) {
        let answer = answer.into();
        if !self.json {
            outln!("{action}: {answer}");
        }
        self.steps
            .push(serde_json::json!({ "action": action, "answer": answer }));
    }

    /// A named value for the JSON object (text output prints nothing for it).
    pub fn field(&mut self, key: &str, value: impl Serialize) {
        self.fields.insert(
            key.to_owned(),
            serde_json::to_value(value).unwrap_or(serde_json::Value::Null),
        );
    }

    /// The device's self-description: identity and model as steps, every setting in text, and
    /// the whole description under `device` in JSON.
    pub fn device(&mut self, info: &DeviceInfo) {
        if !self.json {
            outln!("model: {}", info.model);
            outln!("identity: {}", info.identity);
            outln!("backend: {}", info.backend);
            for s in &info.settings {
                match &s.unit {
                    Some(u) => outln!("  {} = {} {u}", s.name, s.value),
                    None => outln!("  {} = {}", s.name, s.value),
                }
            }
        }
        self.field("device", info);
    }

    /// Prints the JSON object (with the error, if any) and turns the outcome into the exit code;
    /// the error line always goes to stderr.
    pub fn finish(mut self, outcome: Result<(), Failure>) -> ExitCode {
        if self.json {
            let mut object = serde_json::Map::new();
            object.insert("role".into(), self.role.as_str().into());
            object.insert("ok".into(), outcome.is_ok().into());
            object.insert("steps".into(), std::mem::take(&mut self.steps).into());
            object.append(&mut self.fields);
            if let Err(e) = &outcome {
                object.insert("error".into(), e.to_json());
            }
            outln!(
                "{}",
                serde_json::to_string_pretty(&object).unwrap_or_default()
            );
        }
        match outcome {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("error: {e}");
                e.exit_code()
            }
        }
    }
}

/// The runtime a bring-up command runs on: one thread is plenty for one device and its
/// emulator, and it keeps a command's output in the order things happened.
pub fn runtime() -> Result<tokio::runtime::Runtime, Failure> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| Failure::Other(anyhow::anyhow!("cannot start the runtime: {e}")))
}

/// Runs `work` until it ends or Ctrl-C arrives, whichever is first; an interrupt drops `work`
/// (the drivers are cancel safe) and the caller then makes the device safe.
pub async fn until_interrupted<T>(
    work: impl std::future::Future<Output = Result<T, Failure>>,
) -> Result<T, Failure> {
    let interrupt = async {
        // Without a signal handler there is nothing to wait for: never interrupt.
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    tokio::select! {
        r = work => r,
        () = interrupt => Err(Failure::Interrupted),
    }
}

/// A yes/no for human output.
pub fn yes_no(b: bool) -> &'static str {
    if b {
        "yes"
    } else {
        "no"
    }
}
