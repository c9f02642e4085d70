//! `r3dcgi reconstruct`: every result of a run folder, recomputed from its raw data.

use super::args::{CglsStopArg, MethodArg};
use super::exit::library_error;
use clap::Args;
use r3dcgi::run;
use std::path::PathBuf;
use std::process::ExitCode;

/// `r3dcgi reconstruct`.
#[derive(Args)]
pub struct ReconstructArgs {
    /// The run folder.
    dir: PathBuf,
    /// Reconstruction method (default: the one in spec.json).
    #[arg(long, value_enum)]
    method: Option<MethodArg>,
    /// Write results here instead of into DIR.
    #[arg(long)]
    out: Option<PathBuf>,
    /// How `cgls` stops: `discrepancy` at the Poisson noise level (regularised), `converged`
    /// at convergence without damping, the exact least squares the peer check compares
    /// (method cgls only).
    #[arg(long, value_enum, default_value = "discrepancy")]
    cgls_stop: CglsStopArg,
    /// Reconstruct with this measured calibration (a folder written by `r3dcgi calibrate`):
    /// its flat field, floor, time zero and response instead of the nominal instrument's.
    #[arg(long, value_name = "CAL", conflicts_with = "nominal")]
    calibration: Option<PathBuf>,
    /// Reconstruct with the nominal instrument even if spec.json names a calibration.
    #[arg(long)]
    nominal: bool,
    /// Print summary.json to stdout.
    #[arg(long)]
    json: bool,
}

/// Reconstructs the folder and prints the slices (or summary.json).
pub fn run(args: ReconstructArgs) -> ExitCode {
    let ReconstructArgs {
        dir,
        method,
        out,
        cgls_stop,
        calibration,
        nominal,
        json,
    } = args;
    let loaded = match calibration
        .as_deref()
        .map(r3dcgi::calibration::Calibration::load)
    {
        Some(Ok(c)) => Some(c),
        Some(Err(e)) => return library_error(&e.into()),
        None => None,
    };
    let choice = match (&loaded, nominal) {
        (Some(c), _) => run::CalibrationChoice::Measured(c),
        (None, true) => run::CalibrationChoice::Nominal,
        (None, false) => run::CalibrationChoice::AsRecorded,
    };
    match run::reconstruct_folder_calibrated(
        &dir,
        method.map(Into::into),
        cgls_stop.into(),
        out.as_deref(),
        choice,
    ) {
        Ok(summary) => {
            if json {
                outln!(
                    "{}",
                    serde_json::to_string_pretty(&summary).unwrap_or_default()
                );
            } else {
                print_slices(&summary);
            }
            ExitCode::SUCCESS
        }
        Err(e) => library_error(&e),
    }
}

/// One line per slice: depth and the metrics against the truth (`-` where there is none).
pub fn print_slices(summary: &run::Summary) {
    for s in &summary.slices {
        let f = |v: Option<f64>| v.map_or("-".to_owned(), |v| format!("{v:.2}"));
        outln!(
            "slice {}: depth {:.3} m{}  snr {} dB  psnr {} dB  rmse {}",
            s.index,
            s.depth_m,
            if s.empty { " (empty)" } else { "" },
            f(s.snr_db),
            f(s.psnr_db),
            s.rmse.map_or("-".to_owned(), |v| format!("{v:.4}"))
        );
    }
}
