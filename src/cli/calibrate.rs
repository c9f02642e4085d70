//! `r3dcgi calibrate`: the dark run and the white-panel run(s), estimated into a calibration
//! folder that `reconstruct --calibration` uses.

use super::args::{default_radius, BackendArg, LayoutArgs, TimingArg};
use super::exit::usage_error;
use clap::Args;
use r3dcgi::calibration::procedure::{
    CalibrationPlan, DEFAULT_DARK_FRAMES, DEFAULT_DISTANCE_M, DEFAULT_PULSES_PER_PATTERN,
    DEFAULT_REFLECTIVITY,
};
use r3dcgi::calibration::simulated::{calibrate_simulated, SimulatedBackend, SimulatedCalibration};
use r3dcgi::run::{DEFAULT_BINS, DEFAULT_BIN_WIDTH_S, DEFAULT_REPETITION_RATE_HZ};
use r3dcgi_drivers::{BinSettings, PulserSettings, TriggerSource};
use r3dcgi_instrument::Instrument;
use r3dcgi_sim::SimTiming;
use std::path::PathBuf;
use std::process::ExitCode;

/// `r3dcgi calibrate`.
#[derive(Args)]
pub struct CalibrateArgs {
    #[command(flatten)]
    layout: LayoutArgs,
    /// Panel distance, m (repeat for panels at several distances: the flat field is then
    /// interpolated between them).
    #[arg(long = "distance-m", default_values_t = [DEFAULT_DISTANCE_M])]
    distances_m: Vec<f64>,
    /// Panel reflectivity (a diffuse reflectance standard: about 0.99).
    #[arg(long, default_value_t = DEFAULT_REFLECTIVITY)]
    reflectivity: f64,
    /// Device backend: `sim` or `emulated` (the white panel is then the simulator's
    /// `white-panel` scene seen through the true instrument).
    #[arg(long, value_enum, default_value = "sim")]
    backend: BackendArg,
    /// The simulated rig's true instrument (JSON); default: the nominal one.
    #[arg(long, value_name = "FILE")]
    true_instrument: Option<PathBuf>,
    /// The rig's nominal instrument (JSON): its wavelength and waist seed the beam fit.
    #[arg(long, value_name = "FILE")]
    instrument: Option<PathBuf>,
    /// Laser pulses per pattern (and dark-frame exposure in pulse periods).
    #[arg(long, default_value_t = DEFAULT_PULSES_PER_PATTERN)]
    pulses_per_pattern: u32,
    /// Panel patterns per cell, rounded up to whole pairs of Hadamard passes (default: one pair).
    #[arg(long)]
    sampling_ratio: Option<f64>,
    /// Dark frames.
    #[arg(long, default_value_t = DEFAULT_DARK_FRAMES)]
    dark_frames: usize,
    /// Pulse repetition rate, Hz.
    #[arg(long, default_value_t = DEFAULT_REPETITION_RATE_HZ)]
    repetition_rate_hz: f64,
    /// Histogram bin width, ps (use the runs' own).
    #[arg(long, default_value_t = DEFAULT_BIN_WIDTH_S * 1e12)]
    bin_width_ps: f64,
    /// Histogram bins.
    #[arg(long, default_value_t = DEFAULT_BINS)]
    bins: u32,
    /// Start of bin 0 after the pulse, ns.
    #[arg(long, default_value_t = 0.0)]
    offset_ns: f64,
    /// Seed of the simulated noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Simulated device timing.
    #[arg(long, value_enum, default_value = "fast")]
    sim_timing: TimingArg,
    /// Calibration folder to write.
    #[arg(long)]
    out: PathBuf,
    /// Print calibration.json to stdout.
    #[arg(long)]
    json: bool,
}

/// Runs the calibration and writes the folder.
pub fn run(args: CalibrateArgs) -> ExitCode {
    let spec = match args.layout.spec(default_radius("")) {
        Ok(s) => s,
        Err(e) => return usage_error(e),
    };
    let layout = match spec.build() {
        Ok(l) => l,
        Err(e) => return usage_error(e),
    };
    let load = |path: &Option<PathBuf>, flag: &str| -> Result<Option<Instrument>, String> {
        path.as_deref()
            .map(|p| Instrument::from_file(p).map_err(|e| format!("invalid `--{flag}`: {e}")))
            .transpose()
    };
    let nominal = match load(&args.instrument, "instrument") {
        Ok(i) => i.unwrap_or_default(),
        Err(e) => return usage_error(e),
    };
    let true_instrument = match load(&args.true_instrument, "true-instrument") {
        Ok(i) => i.unwrap_or(nominal),
        Err(e) => return usage_error(e),
    };
    if args.pulses_per_pattern == 0 || args.dark_frames == 0 {
        return usage_error("`--pulses-per-pattern` and `--dark-frames` must be at least 1");
    }
    if !(args.repetition_rate_hz.is_finite() && args.repetition_rate_hz > 0.0) {
        return usage_error("`--repetition-rate-hz` must be a positive number");
    }
    if let Some(s) = args.sampling_ratio {
        if !(s.is_finite() && s > 0.0) {
            return usage_error(format!(
                "invalid `--sampling-ratio`: must be positive, got {s}"
            ));
        }
    }
    let bins = BinSettings {
        bin_width_s: args.bin_width_ps * 1e-12,
        bins: args.bins,
        offset_s: args.offset_ns * 1e-9,
    };
    if let Err(e) = bins.validate() {
        return usage_error(format!("invalid bins: {e}"));
    }
    let plan = CalibrationPlan {
        bins,
        pulser: PulserSettings {
            period_s: 1.0 / args.repetition_rate_hz,
            pulses_per_trigger: args.pulses_per_pattern,
            trigger: TriggerSource::Software,
            width_s: 1e-8,
            delay_s: 0.0,
        },
        dark_frames: args.dark_frames,
        panel_patterns: CalibrationPlan::panel_patterns_for(layout.len(), args.sampling_ratio),
    };
    let opts = SimulatedCalibration {
        layout,
        distances_m: args.distances_m.clone(),
        reflectivity: args.reflectivity,
        true_instrument,
        nominal,
        plan,
        noise_seed: args.seed,
        backend: match args.backend {
            BackendArg::Sim => SimulatedBackend::Sim,
            BackendArg::Emulated => SimulatedBackend::Emulated,
        },
        timing: match args.sim_timing {
            TimingArg::Fast => SimTiming::Fast,
            TimingArg::Realistic => SimTiming::Realistic,
        },
        created_unix_s: r3dcgi::storage::now_unix_s(),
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
    let result = runtime.block_on(async {
        let control = r3dcgi::acquire::RunControl::new();
        let on_signal = control.clone();
        tokio::spawn(async move {
            if tokio::signal::ctrl_c().await.is_ok() {
                on_signal.stop(r3dcgi::acquire::StopReason::Shutdown);
            }
        });
        let bar = indicatif::ProgressBar::new(0);
        bar.set_style(
            indicatif::ProgressStyle::with_template("{spinner} {msg} {pos}/{len} [{bar:40}]")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        let r = calibrate_simulated(&opts, &control, &mut |stage, done, total| {
            bar.set_message(stage.to_owned());
            bar.set_length(total as u64);
            bar.set_position(done as u64);
        })
        .await;
        bar.finish_and_clear();
        r
    });
    let mut cal = match result {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(if matches!(e, r3dcgi::Error::Io { .. }) {
                1
            } else {
                2
            });
        }
    };
    if let Err(e) = cal.save(&args.out) {
        eprintln!("error: {e}");
        return ExitCode::from(1);
    }
    let r = &cal.record;
    if args.json {
        outln!("{}", serde_json::to_string_pretty(r).unwrap_or_default());
    } else {
        outln!("calibration {} written to {}", r.id, args.out.display());
        outln!(
            "  dark floor {:.3e} counts/bin/pulse; time zero {:.3} ns; return sigma {:.3} ns",
            r.dark.floor_mean_per_bin_per_pulse,
            r.time_zero_s * 1e9,
            r.response.sigma_s * 1e9
        );
        for p in &r.panels {
            let b = &p.beam;
            outln!(
                "  panel {} m: beam waist {:.2} mm, centre ({:.2}, {:.2}) mm, scale {:.4e} photon m^2; fit residual rms {:.2} % (max {:.2} %)",
                p.distance_m,
                b.waist_mm,
                b.center_mm[0],
                b.center_mm[1],
                b.scale_photon_m2,
                100.0 * b.residuals.rms_relative,
                100.0 * b.residuals.max_relative
            );
        }
    }
    ExitCode::SUCCESS
}
