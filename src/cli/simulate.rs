//! `r3dcgi simulate`: a whole simulated acquisition and its reconstruction into a run folder.
//!
//! The run flags ([`RunArgs`]) and the progress-bar runner ([`execute`]) are shared with
//! `r3dcgi acquire`, so a run asked for on the command line is the same [`RunRequest`] whichever
//! rig measures it.

use super::args::{default_radius, BackendArg, LayoutArgs, MethodArg, PatternsArg, TimingArg};
use super::exit::{start_runtime, usage_error, Threads};
use super::reconstruct::print_slices;
use anyhow::Context;
use clap::Args;
use r3dcgi::imaging::layout::LayoutSpec;
use r3dcgi::run::{
    self, RunRequest, SimulateRequest, Summary, DEFAULT_BINS, DEFAULT_BIN_WIDTH_S,
    DEFAULT_IMAGE_SIZE,
};
use r3dcgi_instrument::Instrument;
use r3dcgi_sim::SimTiming;
use std::future::Future;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// The flags of one run, the same for `simulate` and `acquire`: they make a [`RunRequest`].
#[derive(Args)]
pub struct RunArgs {
    #[command(flatten)]
    pub layout: LayoutArgs,
    /// Patterns per cell.
    #[arg(long, default_value_t = 0.5)]
    pub sampling_ratio: f64,
    /// Seed of the patterns (and, derived, of the detector noise).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Pattern family: `bernoulli` (independent random bits), `complementary` (each random
    /// pattern followed by its complement) or `hadamard` (Walsh-Hadamard rows in sequency order).
    #[arg(long, value_enum, default_value = "bernoulli")]
    pub patterns: PatternsArg,
    /// Reconstruction method.
    #[arg(long, value_enum, default_value = "gi")]
    pub method: MethodArg,
    /// Laser pulses per pattern.
    #[arg(long, default_value_t = 1)]
    pub pulses_per_pattern: u32,
    /// Pulse repetition rate inside a pattern's burst, Hz.
    #[arg(long, default_value_t = r3dcgi::run::DEFAULT_REPETITION_RATE_HZ)]
    pub repetition_rate_hz: f64,
    /// Energy per laser pulse, J (default: the instrument's laser).
    #[arg(long)]
    pub pulse_energy_j: Option<f64>,
    /// Histogram bin width, ps.
    #[arg(long, default_value_t = DEFAULT_BIN_WIDTH_S * 1e12)]
    pub bin_width_ps: f64,
    /// Histogram bins.
    #[arg(long, default_value_t = DEFAULT_BINS)]
    pub bins: u32,
    /// Start of bin 0 after the pulse, ns.
    #[arg(long, default_value_t = 0.0)]
    pub offset_ns: f64,
    /// Side of the Cartesian slice images.
    #[arg(long, default_value_t = DEFAULT_IMAGE_SIZE)]
    pub image_size: usize,
    /// Inject a fault: `engine-panic@N` on the sim backend, device faults such as
    /// `usb-disconnect@50` on the emulated one (repeatable).
    #[arg(long = "inject", value_name = "FAULT@PATTERN")]
    pub inject: Vec<String>,
    /// Reconstruct with this measured calibration: a folder written by `r3dcgi calibrate` (with
    /// `acquire`, also an id of the config's store, `<data_dir>/calibrations`); `none` forces
    /// the nominal instrument. Default: nominal (`acquire`: the config's `[calibration]
    /// default`, else the store's latest for the layout, else nominal).
    #[arg(long, value_name = "CAL")]
    pub calibration: Option<String>,
    /// Run folder to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Print summary.json to stdout.
    #[arg(long)]
    pub json: bool,
}

impl RunArgs {
    /// The run request these flags ask for, on `layout`.
    pub fn request(&self, layout: LayoutSpec) -> RunRequest {
        RunRequest {
            layout,
            sampling_ratio: self.sampling_ratio,
            seed: self.seed,
            patterns: self.patterns.into(),
            method: self.method.into(),
            pulses_per_pattern: self.pulses_per_pattern,
            repetition_rate_hz: self.repetition_rate_hz,
            pulse_energy_j: self.pulse_energy_j,
            bins: self.bins,
            bin_width_ps: self.bin_width_ps,
            offset_ns: self.offset_ns,
            image_size: self.image_size,
            inject: self.inject.clone(),
            true_instrument: None,
            calibration: self.calibration.clone(),
        }
    }
}

/// `r3dcgi simulate`.
#[derive(Args)]
pub struct SimulateArgs {
    /// Scene: `paper`, `pentagram`, `cameraman`, or a scene JSON file.
    #[arg(long, default_value = "paper")]
    scene: String,
    #[command(flatten)]
    run: RunArgs,
    /// Simulated device timing.
    #[arg(long, value_enum, default_value = "fast")]
    sim_timing: TimingArg,
    /// Device backend: `sim` (physics only) or `emulated` (real drivers against byte-level
    /// emulators of the D4100, the BNC 575 and the histogram-frame detector).
    #[arg(long, value_enum, default_value = "sim")]
    backend: BackendArg,
    /// The simulated rig's true instrument: an instrument JSON file (`laser`, `receiver`,
    /// `detector`, `time_offset_ns`). The reconstruction still assumes the nominal one (the
    /// scene file's instrument sections, else the default), so the two can differ on purpose.
    #[arg(long, value_name = "FILE")]
    true_instrument: Option<PathBuf>,
}

/// Simulates the run behind a progress bar; Ctrl-C ends it early, keeping what was measured.
pub fn run(args: SimulateArgs) -> ExitCode {
    let layout = match args.run.layout.spec(default_radius(&args.scene)) {
        Ok(s) => s,
        Err(e) => return usage_error(e),
    };
    let true_instrument = match args.true_instrument.as_deref().map(Instrument::from_file) {
        None => None,
        Some(Ok(i)) => Some(i),
        Some(Err(e)) => return usage_error(format!("--true-instrument: {e}")),
    };
    let req = SimulateRequest {
        run: RunRequest {
            true_instrument,
            ..args.run.request(layout)
        },
        scene: args.scene.clone(),
        timing: match args.sim_timing {
            TimingArg::Fast => SimTiming::Fast,
            TimingArg::Realistic => SimTiming::Realistic,
        },
        backend: match args.backend {
            BackendArg::Sim => run::Backend::Sim,
            BackendArg::Emulated => run::Backend::Emulated,
        },
        out: args.run.out.clone(),
    };
    let out = req.out.clone();
    execute(
        &out,
        args.run.json,
        "simulate",
        |stop, progress| async move { run::simulate(&req, stop, progress).await },
    )
}

/// Runs one acquisition on a multi-threaded runtime behind a progress bar, prints the summary
/// (or its JSON) and turns the outcome into the exit code: 0 succeeded, 1 failed or
/// interrupted (or an I/O or rig failure), 2 bad input. Ctrl-C sets the stop flag the engine
/// watches: the rig is made safe and what was measured is written, as at any other end.
pub fn execute<F, Fut>(out: &Path, json: bool, verb: &str, start: F) -> ExitCode
where
    F: FnOnce(Arc<AtomicBool>, Box<dyn FnMut(usize, usize) + Send>) -> Fut,
    Fut: Future<Output = r3dcgi::Result<Summary>>,
{
    let runtime = match start_runtime(Threads::Two) {
        Ok(r) => r,
        Err(code) => return code,
    };
    let result: anyhow::Result<Summary> = runtime.block_on(async {
        let stop = Arc::new(AtomicBool::new(false));
        let on_signal = stop.clone();
        tokio::spawn(async move {
            if tokio::signal::ctrl_c().await.is_ok() {
                on_signal.store(true, Ordering::Relaxed);
            }
        });
        let bar = indicatif::ProgressBar::new(0);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{spinner} patterns {pos}/{len} [{bar:40}] {per_sec} eta {eta}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        let progress_bar = bar.clone();
        let summary = start(
            stop,
            Box::new(move |done, total| {
                progress_bar.set_length(total as u64);
                progress_bar.set_position(done as u64);
            }),
        )
        .await
        .with_context(|| format!("{verb} into {}", out.display()));
        bar.finish_and_clear();
        summary
    });
    match result {
        Ok(summary) => {
            if json {
                outln!(
                    "{}",
                    serde_json::to_string_pretty(&summary).unwrap_or_default()
                );
            } else {
                outln!(
                    "{}: {} of {} patterns, written to {}",
                    serde_json::to_value(summary.status)
                        .ok()
                        .and_then(|v| v.as_str().map(str::to_owned))
                        .unwrap_or_default(),
                    summary.patterns_completed,
                    summary.patterns,
                    out.display()
                );
                print_slices(&summary);
            }
            if summary.status == r3dcgi::acquire::RunStatus::Succeeded {
                ExitCode::SUCCESS
            } else {
                ExitCode::from(1)
            }
        }
        Err(e) => {
            // Bad input (layout, scene, ranges) is the user's to fix: exit 2 with one line. A
            // disk or a device that fails is not.
            let input = e.downcast_ref::<r3dcgi::Error>().is_some_and(|e| {
                !matches!(e, r3dcgi::Error::Io { .. } | r3dcgi::Error::Rig { .. })
            });
            eprintln!("error: {:#}", e);
            ExitCode::from(if input { 2 } else { 1 })
        }
    }
}
