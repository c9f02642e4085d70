//! `r3dcgi serve`: the acquisition daemon.

use super::args::{BackendArg, TimingArg};
use super::exit::{start_runtime, usage_error, Threads};
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;

/// `r3dcgi serve`.
#[derive(Args)]
pub struct ServeArgs {
    /// TOML config file (see deploy/r3dcgi.toml); without one the daemon runs on the simulator.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Listen address (overrides `bind`; default 127.0.0.1:7878).
    #[arg(long, value_name = "ADDR")]
    bind: Option<std::net::SocketAddr>,
    /// Data directory (overrides `data_dir`).
    #[arg(long, value_name = "DIR")]
    data_dir: Option<PathBuf>,
    /// Device backend for every device (overrides `backend`).
    #[arg(long, value_enum)]
    backend: Option<BackendArg>,
    /// Simulated devices as fast as the CPU allows, or taking the real devices' time (overrides
    /// `sim_timing`).
    #[arg(long, value_enum)]
    sim_timing: Option<TimingArg>,
    /// Print the OpenAPI document to stdout and exit (this is how openapi.json is made).
    #[arg(long)]
    print_openapi: bool,
}

/// Resolves the config and serves until SIGINT or SIGTERM.
pub fn run(args: ServeArgs) -> ExitCode {
    use r3dcgi::daemon::{self, BackendChoice, Config, Overrides};
    if args.print_openapi {
        use std::io::Write as _;
        let _ = std::io::stdout()
            .lock()
            .write_all(daemon::api::openapi_json_string().as_bytes());
        return ExitCode::SUCCESS;
    }
    let overrides = Overrides {
        bind: args.bind,
        data_dir: args.data_dir,
        backend: args.backend.map(|b| match b {
            BackendArg::Sim => BackendChoice::Sim,
            BackendArg::Emulated => BackendChoice::Emulated,
        }),
        sim_timing: args.sim_timing.map(|t| match t {
            TimingArg::Fast => r3dcgi_sim::SimTiming::Fast,
            TimingArg::Realistic => r3dcgi_sim::SimTiming::Realistic,
        }),
    };
    let env_token = std::env::var(daemon::config::TOKEN_ENV_VAR).ok();
    let config = match Config::resolve(args.config.as_deref(), overrides, env_token) {
        Ok(c) => c,
        Err(e) => return usage_error(e),
    };
    let runtime = match start_runtime(Threads::Cores) {
        Ok(r) => r,
        Err(code) => return code,
    };
    match runtime.block_on(daemon::serve(config, daemon::shutdown_signal())) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(1)
        }
    }
}
