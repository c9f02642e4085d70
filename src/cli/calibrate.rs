//! `r3dcgi calibrate`: the dark run and the white-panel run(s), estimated into a calibration
//! folder that `reconstruct --calibration`, `simulate --calibration` and runs use.
//!
//! Without `--config` it calibrates a simulated rig (`sim` or `emulated`). With `--config FILE`
//! it calibrates the configured rig (the config's backend, `hardware` or `emulated`) the way
//! `r3dcgi acquire` runs it: the config's `[instrument]` is the nominal instrument and its laser
//! the one checked against the limits, the interlock is asked before arming and between
//! patterns, and on hardware the rig's lock is taken first (so a running daemon refuses it)
//! and the devices are opened from their selectors. The folder then goes into the config's
//! store (`<data_dir>/calibrations/<id>`) unless `--out` says otherwise, where the daemon and
//! `acquire` find it as the latest calibration of its layout.

use super::acquire::CONNECT_WAIT;
use super::args::{default_radius, LayoutArgs, TimingArg};
use super::exit::{start_runtime, usage_error, Threads};
use clap::{Args, ValueEnum};
use r3dcgi::calibration::procedure::{calibrate_rig, RigCalibration};
use r3dcgi::calibration::procedure::{
    CalibrationPlan, DEFAULT_DARK_FRAMES, DEFAULT_DISTANCE_M, DEFAULT_PULSES_PER_PATTERN,
    DEFAULT_REFLECTIVITY,
};
use r3dcgi::calibration::simulated::{
    calibrate_simulated_with, SimulatedBackend, SimulatedCalibration,
};
use r3dcgi::calibration::store;
use r3dcgi::daemon::config::{Config, Overrides, TOKEN_ENV_VAR};
use r3dcgi::daemon::hardware::HardwareDevices;
use r3dcgi::daemon::runs::interlock_check;
use r3dcgi::daemon::runs_api::run_limits;
use r3dcgi::run::{checked_pulse_energy, Backend, RunRequest};
use r3dcgi::run::{DEFAULT_BINS, DEFAULT_BIN_WIDTH_S, DEFAULT_REPETITION_RATE_HZ};
use r3dcgi_drivers::{BinSettings, PulserSettings, TriggerSource};
use r3dcgi_instrument::Instrument;
use r3dcgi_sim::SimTiming;
use std::path::PathBuf;
use std::process::ExitCode;

/// `--backend` of `calibrate`: a simulated rig or the configured real one.
#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum CalibrateBackend {
    /// The simulated devices.
    Sim,
    /// The real drivers on the byte-level emulators.
    Emulated,
    /// The real devices of `--config`'s `[devices]`.
    Hardware,
}

impl From<Backend> for CalibrateBackend {
    fn from(b: Backend) -> Self {
        match b {
            Backend::Sim => CalibrateBackend::Sim,
            Backend::Emulated => CalibrateBackend::Emulated,
            Backend::Hardware => CalibrateBackend::Hardware,
        }
    }
}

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
    /// `white-panel` scene seen through the true instrument), or `hardware` (needs `--config`:
    /// the panel is the one the operator put at `--distance-m`). Default: the config's backend,
    /// else `sim`.
    #[arg(long, value_enum)]
    backend: Option<CalibrateBackend>,
    /// The daemon's TOML config: calibrate its rig (backend, `[devices]`, `[instrument]`, the
    /// laser limits, the interlock, `data_dir` for the rig's lock and the store).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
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
    /// Calibration folder to write (default with `--config`: `<data_dir>/calibrations/<id>`).
    #[arg(long)]
    out: Option<PathBuf>,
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
    let config = match &args.config {
        Some(path) => {
            let env_token = std::env::var(TOKEN_ENV_VAR).ok();
            match Config::resolve(Some(path), Overrides::default(), env_token) {
                Ok(c) => Some(c),
                Err(e) => return usage_error(e),
            }
        }
        None => None,
    };
    let configured = config.as_ref().map(|c| CalibrateBackend::from(c.backend));
    let backend = match (args.backend, configured) {
        (Some(b), Some(c)) if b != c => {
            return usage_error(format!(
                "--backend {} contradicts the config's backend = \"{}\"",
                name(b),
                name(c)
            ))
        }
        (Some(b), _) => b,
        (None, Some(c)) => c,
        (None, None) => CalibrateBackend::Sim,
    };
    if backend == CalibrateBackend::Hardware && config.is_none() {
        return usage_error(
            "--backend hardware calibrates the configured rig: give --config FILE (its [devices], [instrument], laser limits and interlock)",
        );
    }
    let Some(out_given) = args
        .out
        .clone()
        .map(Some)
        .or_else(|| config.as_ref().map(|_| None))
    else {
        return usage_error("--out DIR is required without --config (whose store is the default)");
    };
    let nominal = match load(&args.instrument, "instrument") {
        Ok(i) => i
            .or(config.as_ref().map(|c| c.instrument))
            .unwrap_or_default(),
        Err(e) => return usage_error(e),
    };
    if backend == CalibrateBackend::Hardware {
        if args.true_instrument.is_some() {
            return usage_error(
                "--true-instrument is for a simulated rig (sim or emulated); on hardware the rig is the truth",
            );
        }
        if args.distances_m.len() != 1 {
            return usage_error(
                "on hardware, calibrate one panel distance per call (`--distance-m D` once): the panel is moved by hand between calls",
            );
        }
    }
    let true_instrument = match load(&args.true_instrument, "true-instrument") {
        Ok(i) => i.unwrap_or(nominal),
        Err(e) => return usage_error(e),
    };
    if let Some(c) = &config {
        // The same limits as a run on this rig: cells, pulses, rate, the laser's energy.
        let limits = run_limits(c);
        let mut probe = RunRequest::new(spec.clone());
        probe.pulses_per_pattern = args.pulses_per_pattern;
        probe.repetition_rate_hz = args.repetition_rate_hz;
        let mut errors: Vec<String> = probe
            .check_values(&limits, &["sampling_ratio"])
            .into_iter()
            .map(|e| format!("invalid `{}`: {}", e.field, e.message))
            .collect();
        if let Err(e) = probe.build_layout(&limits) {
            errors.push(format!("invalid `{}`: {}", e.field, e.message));
        }
        if let Err(e) = checked_pulse_energy(&nominal, None, &limits) {
            errors.push(format!("invalid `{}`: {}", e.field, e.message));
        }
        if !errors.is_empty() {
            for e in &errors {
                eprintln!("error: {e}");
            }
            return ExitCode::from(2);
        }
        if let Err(e) = interlock_check(c) {
            eprintln!("error: {e}");
            return ExitCode::from(1);
        }
    }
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
        backend: match backend {
            CalibrateBackend::Emulated => SimulatedBackend::Emulated,
            _ => SimulatedBackend::Sim,
        },
        timing: match args.sim_timing {
            TimingArg::Fast => SimTiming::Fast,
            TimingArg::Realistic => SimTiming::Realistic,
        },
        created_unix_s: r3dcgi::storage::now_unix_s(),
    };
    let runtime = match start_runtime(Threads::Two) {
        Ok(r) => r,
        Err(code) => return code,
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
        let mut progress = |stage: &str, done: usize, total: usize| {
            bar.set_message(stage.to_owned());
            bar.set_length(total as u64);
            bar.set_position(done as u64);
        };
        let permit = || match &config {
            Some(c) => interlock_check(c),
            None => Ok(()),
        };
        let r = match (backend, &config) {
            (CalibrateBackend::Hardware, Some(c)) => {
                calibrate_hardware(c, &opts, &control, &permit, &mut progress).await
            }
            _ => calibrate_simulated_with(&opts, &control, &permit, &mut progress).await,
        };
        bar.finish_and_clear();
        r
    });
    let mut cal = match result {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e}");
            // The machine's failures (files, the rig) exit 1 as in `acquire`; bad inputs and
            // data that allow no estimate exit 2.
            return ExitCode::from(
                if matches!(e, r3dcgi::Error::Io { .. } | r3dcgi::Error::Rig { .. }) {
                    1
                } else {
                    2
                },
            );
        }
    };
    let out = match (out_given, &config) {
        (Some(dir), _) => dir,
        (None, Some(c)) => {
            let (id, dir) = store::new_folder(&store::store_dir(&c.data_dir), &cal.record.id);
            cal.record.id = id;
            dir
        }
        // Refused above: without --config, --out is required.
        (None, None) => return usage_error("--out DIR is required without --config"),
    };
    if let Err(e) = cal.save(&out) {
        eprintln!("error: {e}");
        return ExitCode::from(1);
    }
    let r = &cal.record;
    if args.json {
        outln!("{}", serde_json::to_string_pretty(r).unwrap_or_default());
    } else {
        outln!("calibration {} written to {}", r.id, out.display());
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

fn name(b: CalibrateBackend) -> &'static str {
    match b {
        CalibrateBackend::Sim => "sim",
        CalibrateBackend::Emulated => "emulated",
        CalibrateBackend::Hardware => "hardware",
    }
}

/// The calibration on the configured real rig: the rig's lock first (nothing is opened while a
/// daemon owns the devices), the devices from their selectors, then the dark and panel runs.
async fn calibrate_hardware(
    config: &Config,
    opts: &SimulatedCalibration,
    control: &std::sync::Arc<r3dcgi::acquire::RunControl>,
    permit: &(dyn Fn() -> Result<(), String> + Sync),
    progress: &mut (dyn FnMut(&str, usize, usize) + Send),
) -> r3dcgi::Result<r3dcgi::calibration::Calibration> {
    let _lock = r3dcgi::rig_open::lock_rig(&config.data_dir, "r3dcgi calibrate")?;
    let devices = HardwareDevices::start(&config.devices);
    let result = async {
        devices
            .wait_connected(CONNECT_WAIT)
            .await
            .map_err(|message| r3dcgi::Error::Rig { message })?;
        let mut rig = devices
            .rig()
            .map_err(|message| r3dcgi::Error::Rig { message })?;
        let rig_opts = RigCalibration {
            layout: opts.layout.clone(),
            distance_m: opts
                .distances_m
                .first()
                .copied()
                .unwrap_or(DEFAULT_DISTANCE_M),
            reflectivity: opts.reflectivity,
            nominal: opts.nominal,
            plan: opts.plan.clone(),
            backend: Backend::Hardware.as_str().into(),
            created_unix_s: opts.created_unix_s,
        };
        calibrate_rig(&mut rig, &rig_opts, control, permit, progress).await
    }
    .await;
    devices.shutdown();
    result
}
