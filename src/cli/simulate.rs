//! `r3dcgi simulate`: a whole simulated acquisition and its reconstruction into a run folder.

use super::args::{default_radius, BackendArg, LayoutArgs, MethodArg, PatternsArg, TimingArg};
use super::exit::usage_error;
use super::reconstruct::print_slices;
use anyhow::Context;
use clap::Args;
use r3dcgi::run::{self, SimulateRequest, DEFAULT_BINS, DEFAULT_BIN_WIDTH_S, DEFAULT_IMAGE_SIZE};
use r3dcgi_drivers::BinSettings;
use r3dcgi_sim::SimTiming;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// `r3dcgi simulate`.
#[derive(Args)]
pub struct SimulateArgs {
    /// Scene: `paper`, `pentagram`, `cameraman`, or a scene JSON file.
    #[arg(long, default_value = "paper")]
    scene: String,
    #[command(flatten)]
    layout: LayoutArgs,
    /// Patterns per cell.
    #[arg(long, default_value_t = 0.5)]
    sampling_ratio: f64,
    /// Seed of the patterns (and, derived, of the detector noise).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Pattern family: `bernoulli` (independent random bits), `complementary` (each random
    /// pattern followed by its complement) or `hadamard` (Walsh-Hadamard rows in sequency order).
    #[arg(long, value_enum, default_value = "bernoulli")]
    patterns: PatternsArg,
    /// Reconstruction method.
    #[arg(long, value_enum, default_value = "gi")]
    method: MethodArg,
    /// Laser pulses per pattern.
    #[arg(long, default_value_t = 1)]
    pulses_per_pattern: u32,
    /// Pulse repetition rate inside a pattern's burst, Hz.
    #[arg(long, default_value_t = r3dcgi::run::DEFAULT_REPETITION_RATE_HZ)]
    repetition_rate_hz: f64,
    /// Histogram bin width, ps.
    #[arg(long, default_value_t = DEFAULT_BIN_WIDTH_S * 1e12)]
    bin_width_ps: f64,
    /// Histogram bins.
    #[arg(long, default_value_t = DEFAULT_BINS)]
    bins: u32,
    /// Start of bin 0 after the pulse, ns.
    #[arg(long, default_value_t = 0.0)]
    offset_ns: f64,
    /// Side of the Cartesian slice images.
    #[arg(long, default_value_t = DEFAULT_IMAGE_SIZE)]
    image_size: usize,
    /// Simulated device timing.
    #[arg(long, value_enum, default_value = "fast")]
    sim_timing: TimingArg,
    /// Device backend: `sim` (physics only) or `emulated` (real drivers against byte-level
    /// emulators of the D4100, the BNC 575 and the histogram-frame detector).
    #[arg(long, value_enum, default_value = "sim")]
    backend: BackendArg,
    /// Inject a fault into the emulated backend, e.g. `usb-disconnect@50` (repeatable).
    #[arg(long = "inject", value_name = "FAULT@PATTERN")]
    inject: Vec<String>,
    /// Run folder to write.
    #[arg(long)]
    out: PathBuf,
    /// Print summary.json to stdout.
    #[arg(long)]
    json: bool,
}

/// Simulates the run behind a progress bar; Ctrl-C ends it early, keeping what was measured.
pub fn run(args: SimulateArgs) -> ExitCode {
    let layout = match args.layout.spec(default_radius(&args.scene)) {
        Ok(s) => s,
        Err(e) => return usage_error(e),
    };
    let mut faults = Vec::new();
    for spec in &args.inject {
        match spec.parse::<r3dcgi_sim::faults::Injection>() {
            Ok(f) => faults.push(f),
            Err(e) => return usage_error(format!("invalid `--inject`: {e}")),
        }
    }
    let req = SimulateRequest {
        backend: match args.backend {
            BackendArg::Sim => run::Backend::Sim,
            BackendArg::Emulated => run::Backend::Emulated,
        },
        faults,
        scene: args.scene.clone(),
        layout,
        sampling_ratio: args.sampling_ratio,
        seed: args.seed,
        patterns: args.patterns.into(),
        method: args.method.into(),
        pulses_per_pattern: args.pulses_per_pattern,
        repetition_rate_hz: args.repetition_rate_hz,
        bins: BinSettings {
            bin_width_s: args.bin_width_ps * 1e-12,
            bins: args.bins,
            offset_s: args.offset_ns * 1e-9,
        },
        image_size: args.image_size,
        timing: match args.sim_timing {
            TimingArg::Fast => SimTiming::Fast,
            TimingArg::Realistic => SimTiming::Realistic,
        },
        out: args.out.clone(),
    };
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: cannot start the runtime: {e}");
            return ExitCode::from(1);
        }
    };
    let result: anyhow::Result<run::Summary> = runtime.block_on(async {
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
        let summary = run::simulate(&req, stop, |done, total| {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
        })
        .await
        .with_context(|| format!("simulate into {}", req.out.display()));
        bar.finish_and_clear();
        summary
    });
    match result {
        Ok(summary) => {
            if args.json {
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
                    req.out.display()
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
            // Bad input (layout, scene, ranges) is the user's to fix: exit 2 with one line.
            let input = e
                .downcast_ref::<r3dcgi::Error>()
                .is_some_and(|e| !matches!(e, r3dcgi::Error::Io { .. }));
            eprintln!("error: {:#}", e);
            ExitCode::from(if input { 2 } else { 1 })
        }
    }
}
