//! `r3dcgi acquire`: one acquisition on the configured rig (the config's `hardware` or
//! `emulated` backend) without the daemon, into the same run folder `simulate` writes, so
//! `r3dcgi reconstruct` works on it.
//!
//! On hardware it first takes the rig's lock (`rig.lock` in the config's `data_dir`, the one a
//! daemon on the hardware backend holds for its whole life), so it refuses at once, naming the
//! holder, while a daemon drives the devices. It opens the devices from their selectors with
//! the daemon's own device manager, checks the request against the config's laser limits and
//! `[instrument]`, and asks the interlock before arming and between patterns as the daemon
//! does. Ctrl-C stops the engine, which makes the rig safe; what was measured is written.

use super::args::default_radius;
use super::exit::usage_error;
use super::simulate::{execute, RunArgs};
use clap::Args;
use r3dcgi::daemon::config::{Config, Overrides, TOKEN_ENV_VAR};
use r3dcgi::daemon::hardware::HardwareDevices;
use r3dcgi::daemon::runs::interlock_check;
use r3dcgi::daemon::runs_api::run_limits;
use r3dcgi::run::{self, Backend, RunSetup};
use r3dcgi_sim::Scene;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// How long `acquire` waits for the devices to connect before it gives up and names the
/// missing ones: one connect attempt per device takes at most the manager's 10 s deadline.
pub const CONNECT_WAIT: Duration = Duration::from_secs(15);

/// `r3dcgi acquire`.
#[derive(Args)]
pub struct AcquireArgs {
    /// The daemon's TOML config (see deploy/r3dcgi.toml): backend (`hardware` or `emulated`),
    /// `[devices]`, `[instrument]`, the laser limits, the interlock and `data_dir` (for the
    /// rig's lock).
    #[arg(long, value_name = "FILE")]
    config: PathBuf,
    /// On the emulated backend, the scene the emulated rig sees: a built-in name or a scene
    /// file (default `paper`). A hardware run has no scene.
    #[arg(long)]
    scene: Option<String>,
    #[command(flatten)]
    run: RunArgs,
}

/// Runs the acquisition behind a progress bar and writes the run folder.
pub fn run(args: AcquireArgs) -> ExitCode {
    let env_token = std::env::var(TOKEN_ENV_VAR).ok();
    let config = match Config::resolve(Some(&args.config), Overrides::default(), env_token) {
        Ok(c) => c,
        Err(e) => return usage_error(e),
    };
    let (scene, scene_name) =
        match (config.backend, &args.scene) {
            (Backend::Sim, _) => {
                return usage_error(format!(
                    "{}: backend is `sim`; acquire runs a configured rig (`hardware` or \
                 `emulated`); for the simulator use `r3dcgi simulate`",
                    args.config.display()
                ))
            }
            (Backend::Hardware, Some(_)) => return usage_error(
                "--scene is for the emulated backend: a hardware run measures what is in front of \
                 the rig",
            ),
            (Backend::Hardware, None) => (run::no_scene(), None),
            (Backend::Emulated, name) => {
                let name = name.clone().unwrap_or_else(|| "paper".to_owned());
                match Scene::load(&name) {
                    Ok(s) => (s, Some(name)),
                    Err(e) => return usage_error(e),
                }
            }
        };
    let radius = default_radius(scene_name.as_deref().unwrap_or(""));
    let layout = match args.run.layout.spec(radius) {
        Ok(s) => s,
        Err(e) => return usage_error(e),
    };
    let request = args.run.request(layout);
    let limits = run_limits(&config);
    let built = match request.build_layout(&limits) {
        Ok(l) => l,
        Err(e) => return usage_error(format!("invalid `{}`: {}", e.field, e.message)),
    };
    // As the daemon: the configured `[instrument]` is the nominal one (an emulated scene's own
    // instrument sections make the emulated rig's true instrument).
    let setup = RunSetup {
        backend: config.backend,
        scene,
        instrument: Some(config.instrument),
        timing: config.sim_timing,
        limits,
    };
    let store = r3dcgi::calibration::store::store_dir(&config.data_dir);
    let prepared = match run::prepare_run(&request, setup, built).and_then(|mut p| {
        p.apply_calibration(
            request.calibration.as_deref(),
            &config.calibration,
            Some(&store),
            r3dcgi::storage::now_unix_s(),
        )
        .map_err(|e| vec![e])?;
        Ok(p)
    }) {
        Ok(p) => p,
        Err(errors) => {
            for e in &errors {
                eprintln!("error: invalid `{}`: {}", e.field, e.message);
            }
            return ExitCode::from(2);
        }
    };
    if let Err(e) = interlock_check(&config) {
        eprintln!("error: {e}");
        return ExitCode::from(1);
    }
    let out = args.run.out.clone();
    let folder = out.clone();
    execute(
        &out,
        args.run.json,
        "acquire",
        |stop, progress| async move {
            // The lock first: nothing is opened while someone else owns the rig.
            let _lock = match config.backend {
                Backend::Hardware => Some(r3dcgi::rig_open::lock_rig(
                    &config.data_dir,
                    "r3dcgi acquire",
                )?),
                _ => None,
            };
            let devices = (config.backend == Backend::Hardware)
                .then(|| HardwareDevices::start(&config.devices));
            if let Some(d) = &devices {
                d.wait_connected(CONNECT_WAIT)
                    .await
                    .map_err(|message| r3dcgi::Error::Rig { message })?;
            }
            let permit = || interlock_check(&config);
            let summary =
                run::run_prepared(prepared, devices.as_ref(), &folder, stop, progress, &permit)
                    .await;
            if let Some(d) = &devices {
                d.shutdown();
            }
            summary
        },
    )
}
