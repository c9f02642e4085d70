//! `r3dcgi bench`: benchmarks (figures for notes; tests never depend on speed).

use super::args::TimingArg;
use super::exit::{library_error, runtime_error, start_runtime, usage_error, Threads};
use clap::Subcommand;
use std::path::PathBuf;
use std::process::ExitCode;

/// `r3dcgi bench` subcommands.
#[derive(Subcommand)]
pub enum BenchCommand {
    /// The instrument-mismatch table: per perturbation of the true instrument, the targets'
    /// reflectivity and depth errors with the nominal flat field and with a calibration
    /// measured on that instrument (writes calibration_mismatch.md and .png).
    Calibration {
        /// Folder for the runs, calibration_mismatch.md and calibration_mismatch.png.
        #[arg(long, default_value = "out/calibration")]
        out: PathBuf,
        /// Print the rows as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Reconstruction time against image error for every layout, sampling ratio and method
    /// (writes speed_error.csv, .md and .png).
    SpeedError {
        /// Scene: a built-in name or a scene JSON file.
        #[arg(long, default_value = "pentagram")]
        scene: String,
        /// Folder for speed_error.csv, speed_error.md and speed_error.png.
        #[arg(long, default_value = "out/speed-error")]
        out: PathBuf,
        /// Timed repeats per reconstruction (the median is reported; at least 5 for the README).
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        /// Pattern seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Print the rows as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Stage speeds: full-frame reconstruction (the paper's Table 4 cases), streaming, the
    /// simulator, the solvers and the D4100 upload; single thread, and with rayon's threads.
    Throughput {
        /// Timed repeats per figure (the median is reported).
        #[arg(long, default_value_t = 21)]
        repeats: usize,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// gi, dgi and least squares against the numpy reference (bench/peers/reference.py) on
    /// the same run folders: both times, their ratio and the largest relative difference.
    Peers {
        /// Run folders to compare on (default: simulate retina 8x40 at SR 1 and 2, cartesian
        /// 32x32 at SR 2 and 64x64 at SR 1).
        folders: Vec<PathBuf>,
        /// Folder for the simulated runs, the per-method reconstructions and the script.
        #[arg(long, default_value = "out/peers")]
        out: PathBuf,
        /// Timed repeats per reconstruction on both sides (the median is reported).
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        /// Python interpreter with numpy (default: $R3DCGI_PYTHON, else python3).
        #[arg(long)]
        python: Option<String>,
        /// Print the rows as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Request latency while clients poll and follow a run, POST-to-first-pattern time and
    /// make-safe latency, against an in-process daemon on the simulator.
    Daemon {
        /// Clients during the run (half poll GET /v1/runs/{id}, half follow its events).
        #[arg(long, default_value_t = 8)]
        clients: usize,
        /// Pause between one poller's requests, ms.
        #[arg(long, default_value_t = 10)]
        poll_ms: u64,
        /// Simulated device timing.
        #[arg(long, value_enum, default_value = "realistic")]
        sim_timing: TimingArg,
        /// Patterns per cell of the measured run (8 x 40 retina layout, 952 cells).
        #[arg(long, default_value_t = 1.0)]
        sampling_ratio: f64,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

/// Runs one benchmark.
pub fn run(command: BenchCommand) -> ExitCode {
    match command {
        BenchCommand::Calibration { out, json } => bench_calibration(out, json),
        BenchCommand::SpeedError {
            scene,
            out,
            repeats,
            seed,
            json,
        } => bench_speed_error(scene, out, repeats, seed, json),
        BenchCommand::Throughput { repeats, json } => bench_throughput(repeats, json),
        BenchCommand::Peers {
            folders,
            out,
            repeats,
            python,
            json,
        } => bench_peers(folders, out, repeats, python, json),
        BenchCommand::Daemon {
            clients,
            poll_ms,
            sim_timing,
            sampling_ratio,
            json,
        } => {
            if clients == 0 || clients > 256 {
                return usage_error(anyhow::anyhow!("--clients must be in 1..=256"));
            }
            if !(sampling_ratio.is_finite() && sampling_ratio > 0.0 && sampling_ratio <= 20.0) {
                return usage_error(anyhow::anyhow!("--sampling-ratio must be in (0, 20]"));
            }
            let options = r3dcgi::bench::DaemonBenchOptions {
                clients,
                poll_interval: std::time::Duration::from_millis(poll_ms),
                timing: match sim_timing {
                    TimingArg::Fast => r3dcgi_sim::SimTiming::Fast,
                    TimingArg::Realistic => r3dcgi_sim::SimTiming::Realistic,
                },
                sampling_ratio,
            };
            let scratch = match tempfile_dir() {
                Ok(d) => d,
                Err(e) => return runtime_error(e),
            };
            let runtime = match start_runtime(Threads::Cores) {
                Ok(r) => r,
                Err(code) => return code,
            };
            let result = runtime.block_on(r3dcgi::bench::daemon_latency(&options, &scratch));
            let _ = std::fs::remove_dir_all(&scratch);
            match result {
                Ok(report) => {
                    if json {
                        outln!(
                            "{}",
                            serde_json::to_string_pretty(&report).unwrap_or_default()
                        );
                    } else {
                        let l = |x: &r3dcgi::bench::Latency| {
                            format!(
                                "p50 {:.2} ms, p95 {:.2} ms, p99 {:.2} ms, max {:.2} ms ({} requests)",
                                x.p50_ms, x.p95_ms, x.p99_ms, x.max_ms, x.n
                            )
                        };
                        outln!(
                            "run: {} patterns in {:.2} s ({:?} timing), {} clients",
                            report.patterns,
                            report.run_s,
                            report.timing,
                            report.clients
                        );
                        outln!("GET /v1/runs/{{id}} idle:       {}", l(&report.idle_get));
                        outln!(
                            "GET /v1/runs/{{id}} during run: {}",
                            l(&report.get_during_run)
                        );
                        outln!("events received by followers: {}", report.events_received);
                        outln!("POST /v1/runs answered in {:.2} ms; first pattern stored {:.2} ms after POST; first progress event {:.2} ms after POST", report.post_ms, report.post_to_first_pattern_ms, report.post_to_first_progress_event_ms);
                        outln!(
                            "safety stop: round trip {:.2} ms, make-safe {:.2} ms, confirmed {}",
                            report.safety_stop_round_trip_ms,
                            report.safety_stop_latency_ms,
                            report.safety_stop_confirmed
                        );
                    }
                    ExitCode::SUCCESS
                }
                Err(e) => runtime_error(anyhow::anyhow!("{e}")),
            }
        }
    }
}

fn bench_speed_error(
    scene: String,
    out: PathBuf,
    repeats: usize,
    seed: u64,
    json: bool,
) -> ExitCode {
    use r3dcgi::bench::speed_error as se;
    if repeats == 0 {
        return usage_error("--repeats must be at least 1");
    }
    let options = se::SpeedErrorOptions {
        scene,
        repeats,
        seed,
        ..se::SpeedErrorOptions::default()
    };
    let machine = se::machine_description();
    eprintln!("machine: {machine}");
    let total = options.layouts.len() * options.ratios.len() * options.methods.len();
    let bar = indicatif::ProgressBar::new(total as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} reconstructions {elapsed}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let runtime = match start_runtime(Threads::One) {
        Ok(r) => r,
        Err(code) => return code,
    };
    let progress_bar = bar.clone();
    let rows = match runtime.block_on(se::speed_error(&options, move |done, _| {
        progress_bar.set_position(done as u64)
    })) {
        Ok(r) => r,
        Err(e) => {
            bar.abandon();
            return library_error(&e);
        }
    };
    bar.finish_and_clear();
    if let Err(e) = std::fs::create_dir_all(&out) {
        return runtime_error(format!("{}: {e}", out.display()));
    }
    let writes = [
        (out.join("speed_error.csv"), se::to_csv(&rows)),
        (out.join("speed_error.md"), se::to_markdown(&rows, &machine)),
    ];
    for (path, text) in &writes {
        if let Err(e) = std::fs::write(path, text) {
            return runtime_error(format!("{}: {e}", path.display()));
        }
    }
    if let Err(e) = se::plot(&rows, &out.join("speed_error.png")) {
        return library_error(&e);
    }
    if json {
        outln!(
            "{}",
            serde_json::to_string_pretty(&rows).unwrap_or_default()
        );
    } else {
        outln!("{}", se::to_markdown(&rows, &machine));
        outln!("wrote {}", out.display());
    }
    ExitCode::SUCCESS
}

/// Runs a benchmark on a current-thread runtime behind a spinner that shows the stage it names;
/// a failure is reported and turned into the exit code.
fn with_spinner<T, F, Fut>(start: F) -> Result<T, ExitCode>
where
    F: FnOnce(Box<dyn FnMut(&str) + Send>) -> Fut,
    Fut: std::future::Future<Output = r3dcgi::Result<T>>,
{
    let runtime = start_runtime(Threads::One)?;
    let spinner = indicatif::ProgressBar::new_spinner();
    spinner.enable_steady_tick(std::time::Duration::from_millis(120));
    let progress = spinner.clone();
    let result = runtime.block_on(start(Box::new(move |stage: &str| {
        progress.set_message(stage.to_owned())
    })));
    match result {
        Ok(r) => {
            spinner.finish_and_clear();
            Ok(r)
        }
        Err(e) => {
            spinner.abandon();
            Err(library_error(&e))
        }
    }
}

fn bench_throughput(repeats: usize, json: bool) -> ExitCode {
    use r3dcgi::bench::throughput as tp;
    if repeats == 0 || repeats > 10_000 {
        return usage_error("--repeats must be in 1..=10000");
    }
    let options = tp::ThroughputOptions {
        repeats,
        ..tp::ThroughputOptions::default()
    };
    let report = match with_spinner(|progress| tp::throughput(&options, progress)) {
        Ok(r) => r,
        Err(code) => return code,
    };
    if json {
        outln!(
            "{}",
            serde_json::to_string_pretty(&report).unwrap_or_default()
        );
        return ExitCode::SUCCESS;
    }
    outln!("machine: {}", report.machine);
    outln!(
        "frame (GI, 4 slices of the paper scene, SR {}; single thread | {} threads):",
        options.sampling_ratio,
        report.thread_count
    );
    for (name, f) in &report.frame {
        let threaded = report
            .threads
            .frame
            .get(name)
            .map_or(f64::NAN, |t| t.seconds);
        let paper = match (f.paper_seconds, f.speedup_over_paper) {
            (Some(p), Some(x)) => format!("  paper {p:.4} s, {x:.0}x faster"),
            _ => String::new(),
        };
        outln!(
            "  {name:<16} {:>5} patterns {:>5} cells {} slices: {:>8.1} us | {:>8.1} us (of which buckets {:.1} us, kernel {:.1} us; setup {:.1} us){paper}",
            f.patterns,
            f.cells,
            f.slices,
            f.seconds * 1e6,
            threaded * 1e6,
            f.bucket_seconds * 1e6,
            f.kernel_seconds * 1e6,
            f.setup_seconds * 1e6
        );
    }
    outln!("streaming (one pattern folded in, 4 slices):");
    for (name, s) in &report.streaming {
        outln!(
            "  {name:<16} {:.3} us per pattern, snapshot {:.1} us, max rel. difference to batch {:.1e}",
            s.seconds_per_pattern * 1e6,
            s.snapshot_seconds * 1e6,
            s.max_relative_difference
        );
    }
    outln!("solver (pentagram, cartesian 64x64 over 25 mm, one slice):");
    for (name, s) in &report.solver {
        let snr = s.snr_db.map_or("-".to_owned(), |v| format!("{v:.2} dB"));
        outln!("  {name:<16} {:>9.2} ms  snr {snr}", s.seconds * 1e3);
    }
    outln!(
        "simulator: {:.0} patterns/s ({} patterns, paper scene, retina 8x40)",
        report.simulator.patterns_per_s,
        report.simulator.patterns
    );
    outln!(
        "upload: {:.0} frames/s against the emulator, {:.0} bytes and {:.1} transfers per frame; USB 2.0 bulk limit {:.0} frames/s",
        report.upload.frames_per_s,
        report.upload.bytes_per_frame,
        report.upload.transfers_per_frame,
        report.upload.usb2_limit_frames_per_s
    );
    for (name, c) in [
        ("retina_8x40", &report.upload.retina_8x40),
        ("cartesian_64x64", &report.upload.cartesian_64x64),
        ("retina_8x40_streamed", &report.upload.retina_8x40_streamed),
        (
            "cartesian_64x64_streamed",
            &report.upload.cartesian_64x64_streamed,
        ),
    ] {
        outln!(
            "  {name:<25} {:>7.0} B {:>5.1} control {:>4.1} bulk per pattern; modelled {:>6.1} patterns/s ({:.3} of the bulk limit {:.0}); host {:.0}/s",
            c.bytes_per_pattern,
            c.control_transfers_per_pattern,
            c.bulk_transfers_per_pattern,
            c.modelled_patterns_per_s,
            c.bus_limit_fraction,
            c.bus_limit_patterns_per_s,
            c.host_patterns_per_s
        );
    }
    ExitCode::SUCCESS
}

fn bench_peers(
    folders: Vec<PathBuf>,
    out: PathBuf,
    repeats: usize,
    python: Option<String>,
    json: bool,
) -> ExitCode {
    use r3dcgi::bench::peers as pe;
    if repeats == 0 || repeats > 1000 {
        return usage_error("--repeats must be in 1..=1000");
    }
    let defaults = pe::PeersOptions::default();
    let options = pe::PeersOptions {
        folders,
        out,
        repeats,
        python: python.unwrap_or(defaults.python.clone()),
        ..defaults
    };
    let rows = match with_spinner(|progress| pe::peers(&options, progress)) {
        Ok(r) => r,
        Err(code) => return code,
    };
    if json {
        outln!(
            "{}",
            serde_json::to_string_pretty(&rows).unwrap_or_default()
        );
    } else {
        if let Some(r) = rows.first() {
            // numpy's BLAS threads change its times more than anything else on a small machine.
            let blas = std::env::var("OPENBLAS_NUM_THREADS").unwrap_or_else(|_| "unset".into());
            outln!(
                "numpy {}, {repeats} repeats (medians), OPENBLAS_NUM_THREADS {blas}",
                r.numpy
            );
        }
        outln!("{}", pe::to_markdown(&rows));
    }
    if rows.iter().all(|r| r.ok) {
        ExitCode::SUCCESS
    } else {
        eprintln!(
            "error: r3dcgi and the numpy reference differ by more than {:e} (relative) somewhere",
            pe::TOLERANCE
        );
        ExitCode::from(1)
    }
}

/// A fresh scratch directory for a benchmark's daemon data.
fn tempfile_dir() -> anyhow::Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!(
        "r3dcgi-bench-{}-{}",
        std::process::id(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0)
    ));
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}

/// Runs the mismatch experiment for every perturbation and writes the table and the images
/// (nominal | calibrated | truth per row).
fn bench_calibration(out: PathBuf, json: bool) -> ExitCode {
    use r3dcgi::calibration::mismatch::{
        composite, run_mismatch, table_markdown, write_comparison_png, MismatchSetup, Perturbation,
    };
    let nominal = r3dcgi_instrument::Instrument::default();
    let setup = MismatchSetup::default();
    let perturbations = [
        Perturbation::typical(&nominal),
        Perturbation::wide_and_noisy(&nominal),
        Perturbation::weak_laser(&nominal),
    ];
    let runtime = match start_runtime(Threads::Two) {
        Ok(r) => r,
        Err(code) => return code,
    };
    let mut rows = Vec::new();
    let mut images = Vec::new();
    for (i, p) in perturbations.iter().enumerate() {
        let dir = out.join(format!("case_{i}"));
        let row = match runtime.block_on(run_mismatch(&setup, p, &dir)) {
            Ok(r) => r,
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::from(1);
            }
        };
        let [nominal_dir, calibrated_dir, _] = &row.folders;
        match (
            composite(nominal_dir, 64, false),
            composite(calibrated_dir, 64, false),
            composite(nominal_dir, 64, true),
        ) {
            (Ok(a), Ok(b), Ok(c)) => images.push(vec![a, b, c]),
            (Err(e), _, _) | (_, Err(e), _) | (_, _, Err(e)) => {
                eprintln!("error: {e}");
                return ExitCode::from(1);
            }
        }
        rows.push(row);
    }
    let table = table_markdown(&rows);
    if let Err(e) = std::fs::write(out.join("calibration_mismatch.md"), &table) {
        eprintln!("error: {e}");
        return ExitCode::from(1);
    }
    if let Err(e) = write_comparison_png(&out.join("calibration_mismatch.png"), &images, 64) {
        eprintln!("error: {e}");
        return ExitCode::from(1);
    }
    if json {
        outln!(
            "{}",
            serde_json::to_string_pretty(&rows).unwrap_or_default()
        );
    } else {
        outln!("{table}");
        outln!(
            "images (nominal | calibrated | truth): {}",
            out.join("calibration_mismatch.png").display()
        );
    }
    ExitCode::SUCCESS
}
