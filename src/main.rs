//! `r3dcgi`: the command-line front end. One file per command under `cli/`; this file only
//! parses the command line and hands it to the command.

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// Like `println!`, but a closed pipe (`r3dcgi layout | head`) is not a panic.
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout().lock(), $($arg)*);
    }};
}

mod cli;

#[derive(Parser)]
#[command(
    name = "r3dcgi",
    version,
    about = "Retina-like 3-D computational ghost imaging: simulator, rig control and reconstruction"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print a sampling layout's facts (and optionally draw its cell map).
    Layout(cli::layout::LayoutCommand),
    /// Run a whole simulated acquisition and reconstruction into a run folder.
    Simulate(cli::simulate::SimulateArgs),
    /// Run one acquisition on the configured rig (hardware or emulated) without the daemon,
    /// into the same run folder as `simulate`.
    Acquire(cli::acquire::AcquireArgs),
    /// PicoQuant PTU (TTTR) files: summary and per-pattern histograms.
    Ptu {
        #[command(subcommand)]
        command: cli::ptu::PtuCommand,
    },
    /// List the USB and serial devices the drivers can use, and why one cannot be opened.
    Devices(cli::devices::DevicesArgs),
    /// Calibrate the rig: a dark run and a white-panel run into a calibration folder.
    Calibrate(cli::calibrate::CalibrateArgs),
    /// Recompute every result of a run folder from spec.json, patterns.npy and histograms.npy.
    Reconstruct(cli::reconstruct::ReconstructArgs),
    /// Run the acquisition daemon (REST API) until SIGINT or SIGTERM.
    Serve(cli::serve::ServeArgs),
    /// Bring up the DMD on its own: info, show a PNG or a run's pattern, clear, float, reset.
    Dmd(cli::dmd::DmdArgs),
    /// Bring up the pulser on its own: info, configure, arm, disarm, fire, status.
    Pulser(cli::pulser::PulserArgs),
    /// Bring up the detector on its own (histogram-frame detector or TTTR source): info, read.
    Detector(cli::detector::DetectorArgs),
    /// Benchmarks (figures for notes; tests never depend on speed).
    Bench {
        #[command(subcommand)]
        command: cli::bench::BenchCommand,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // A daemon's log is its record, so `serve` logs at info without RUST_LOG; the one-shot
    // commands stay quiet.
    let default_level = if matches!(cli.command, Command::Serve(_)) {
        tracing_subscriber::filter::LevelFilter::INFO
    } else {
        tracing_subscriber::filter::LevelFilter::ERROR
    };
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::builder()
                .with_default_directive(default_level.into())
                .from_env_lossy(),
        )
        .with_writer(std::io::stderr)
        // Colour codes only for a person at a terminal; journald, files and pipes get plain text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match cli.command {
        Command::Layout(args) => cli::layout::run(args),
        Command::Simulate(args) => cli::simulate::run(args),
        Command::Acquire(args) => cli::acquire::run(args),
        Command::Dmd(args) => cli::dmd::run(args),
        Command::Pulser(args) => cli::pulser::run(args),
        Command::Detector(args) => cli::detector::run(args),
        Command::Ptu { command } => cli::ptu::run(command),
        Command::Devices(args) => cli::devices::run(args),
        Command::Reconstruct(args) => cli::reconstruct::run(args),
        Command::Calibrate(args) => cli::calibrate::run(args),
        Command::Serve(args) => cli::serve::run(args),
        Command::Bench { command } => cli::bench::run(command),
    }
}
