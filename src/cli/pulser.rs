//! `r3dcgi pulser`: bring up the BNC 575 or the DG645 on its own.
//!
//! Laser safety comes first: every command except `arm` leaves the unit disarmed. Connecting
//! already disarms it (the driver's connect sequence), and after the command, whether it
//! succeeded, failed or was interrupted with Ctrl-C, the command disarms it again and reads back
//! what the unit says about emitting. Only a successful `arm` leaves the outputs live, and says
//! so loudly.
//!
//! * `info`: the unit's identity and the driver's view of it, and what the unit reports about
//!   emitting.
//! * `configure [settings]`: the settings a run uses (period, pulses per trigger, trigger
//!   source, width, delay), checked by the unit.
//! * `arm [settings]`: configure, then enable the outputs, and leave them enabled.
//! * `disarm`: disable the outputs.
//! * `fire --count N [settings]`: configure, arm, send N software triggers (one burst each) and
//!   disarm.
//! * `status`: whether the unit can emit now, from what the unit itself reports.

use std::process::ExitCode;
use std::time::Duration;

use clap::{Args, Subcommand, ValueEnum};
use r3dcgi::rig_open;
use r3dcgi::run::DEFAULT_PERIOD_S;
use r3dcgi_drivers::pulser_serial::protocol::Dialect;
use r3dcgi_drivers::pulser_serial::{default_baud, SerialPulser};
use r3dcgi_drivers::{
    DeviceRole, EmissionStatus, Pulser, PulserError, PulserSettings, TriggerSource,
};
use r3dcgi_sim::emulators::pulser::{EmulatorHandle, PulserEmulator, SERIAL_FAULTS};

use super::{runtime, until_interrupted, yes_no, CommonArgs, Failure, OnDevice, Report};

const ROLE: DeviceRole = DeviceRole::Pulser;

/// Longest the closing disarm may take, retries included; past it the command reports that the
/// unit could not be confirmed disarmed.
pub const MAKE_SAFE_DEADLINE: Duration = Duration::from_secs(5);

/// Most bursts one `fire` sends; more is a run, not a bring-up check.
pub const MAX_FIRE_COUNT: u64 = 100_000;

/// `r3dcgi pulser`.
#[derive(Args)]
pub struct PulserArgs {
    /// The serial port: a path (/dev/ttyUSB0) or usb:VID:PID[:SERIAL]. Not with --emulated.
    #[arg(long, value_name = "PATH")]
    pub port: Option<String>,
    /// Which instrument.
    #[arg(long, value_enum)]
    pub model: PulserModel,
    /// Serial line speed (default: the instrument's factory setting, BNC 575 38400, DG645 9600).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..), allow_negative_numbers = true)]
    pub baud: Option<u32>,
    #[command(flatten)]
    pub common: CommonArgs,
    #[command(subcommand)]
    pub command: PulserCommand,
}

/// The pulse/delay generators the driver speaks to.
#[derive(Clone, Copy, ValueEnum, PartialEq, Eq)]
pub enum PulserModel {
    /// Berkeley Nucleonics BNC 575.
    Bnc575,
    /// Stanford Research Systems DG645.
    Dg645,
}

impl PulserModel {
    fn config_name(self) -> &'static str {
        match self {
            PulserModel::Bnc575 => "bnc575",
            PulserModel::Dg645 => "dg645",
        }
    }

    fn dialect(self) -> Dialect {
        match self {
            PulserModel::Bnc575 => Dialect::Bnc575 { echo: false },
            PulserModel::Dg645 => Dialect::Dg645,
        }
    }
}

/// What to do with the pulser.
#[derive(Subcommand)]
pub enum PulserCommand {
    /// Identity, the driver's view of the unit, and what the unit reports about emitting.
    Info,
    /// Apply the settings a run uses; the unit stays disarmed.
    Configure(SettingsArgs),
    /// Configure, then enable the outputs and LEAVE THEM ENABLED: triggers will emit light.
    Arm(SettingsArgs),
    /// Disable the outputs.
    Disarm,
    /// Configure, arm, send N software triggers (one burst each), disarm.
    Fire {
        /// Bursts to fire.
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..=MAX_FIRE_COUNT), allow_negative_numbers = true)]
        count: u64,
        #[command(flatten)]
        settings: SettingsArgs,
    },
    /// Whether the unit can emit now, from what the unit itself reports.
    Status,
}

/// Where the trigger comes from.
#[derive(Clone, Copy, ValueEnum, PartialEq, Eq)]
pub enum TriggerArg {
    /// Only a software trigger (`fire`) starts a burst.
    Software,
    /// The internal rate generator: free-running while armed.
    Internal,
    /// The external trigger input.
    External,
}

impl From<TriggerArg> for TriggerSource {
    fn from(t: TriggerArg) -> Self {
        match t {
            TriggerArg::Software => TriggerSource::Software,
            TriggerArg::Internal => TriggerSource::Internal,
            TriggerArg::External => TriggerSource::External,
        }
    }
}

/// The settings of `configure`, `arm` and `fire` (a run's defaults).
#[derive(Args, Clone)]
pub struct SettingsArgs {
    /// Time between laser pulses inside a burst, s.
    #[arg(long, default_value_t = DEFAULT_PERIOD_S, allow_negative_numbers = true)]
    pub period_s: f64,
    /// Pulses per trigger (one burst per trigger).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..), allow_negative_numbers = true)]
    pub pulses: u32,
    /// Trigger source.
    #[arg(long, value_enum, default_value = "software")]
    pub trigger: TriggerArg,
    /// Width of the pulse that drives the laser's trigger input, s.
    #[arg(long, default_value_t = 1e-8, allow_negative_numbers = true)]
    pub width_s: f64,
    /// Delay from trigger to the first pulse, s.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub delay_s: f64,
}

impl SettingsArgs {
    /// The settings, checked before anything is opened; a refusal names the flag.
    fn settings(&self) -> Result<PulserSettings, Failure> {
        let s = PulserSettings {
            period_s: self.period_s,
            pulses_per_trigger: self.pulses,
            trigger: self.trigger.into(),
            width_s: self.width_s,
            delay_s: self.delay_s,
        };
        s.validate().map_err(|e| {
            let flag = match &e {
                PulserError::InvalidSetting { setting, .. } => match setting.as_str() {
                    "period_s" => "--period-s",
                    "pulses_per_trigger" => "--pulses",
                    "width_s" => "--width-s",
                    "delay_s" => "--delay-s",
                    _ => "the settings",
                },
                _ => "the settings",
            };
            Failure::Usage(format!("{flag}: {e}"))
        })?;
        Ok(s)
    }
}

/// A command with its inputs checked.
enum Plan {
    Info,
    Configure(PulserSettings),
    Arm(PulserSettings),
    Disarm,
    Fire(u64, PulserSettings),
    Status,
}

impl Plan {
    fn new(command: &PulserCommand) -> Result<Self, Failure> {
        Ok(match command {
            PulserCommand::Info => Plan::Info,
            PulserCommand::Configure(s) => Plan::Configure(s.settings()?),
            PulserCommand::Arm(s) => Plan::Arm(s.settings()?),
            PulserCommand::Disarm => Plan::Disarm,
            PulserCommand::Fire { count, settings } => {
                let s = settings.settings()?;
                if s.trigger != TriggerSource::Software {
                    return Err(Failure::Usage(
                        "--trigger: fire sends software triggers, so it needs --trigger software"
                            .into(),
                    ));
                }
                Plan::Fire(*count, s)
            }
            PulserCommand::Status => Plan::Status,
        })
    }
}

/// Runs `r3dcgi pulser`.
pub fn run(args: PulserArgs) -> ExitCode {
    let mut report = Report::new(ROLE, args.common.json);
    let outcome = runtime().and_then(|rt| rt.block_on(run_on(&args, &mut report)));
    report.finish(outcome)
}

async fn run_on(args: &PulserArgs, report: &mut Report) -> Result<(), Failure> {
    let plan = Plan::new(&args.command)?;
    let faults = args.common.fault_plan(ROLE, &SERIAL_FAULTS)?;
    let dialect = args.model.dialect();
    let mut emulator: Option<EmulatorHandle> = None;
    let (port, baud) = if args.common.emulated {
        if args.port.is_some() {
            return Err(Failure::Usage(
                "--port names a real serial port; leave it out with --emulated".into(),
            ));
        }
        let handle = PulserEmulator::spawn(dialect, None, faults)
            .map_err(|e| Failure::Other(anyhow::anyhow!("pulser emulator: {e}")))?;
        report.step(
            "emulator",
            format!("{} emulator on {}", dialect.name(), handle.path()),
        );
        let port = handle.selector();
        emulator = Some(handle);
        (port, args.baud.unwrap_or(default_baud(dialect)))
    } else {
        let port = args.port.as_deref().ok_or_else(|| {
            Failure::Usage(
                "--port is required (/dev/ttyUSB0 or usb:VID:PID[:SERIAL]), or use --emulated"
                    .into(),
            )
        })?;
        let sel = r3dcgi::daemon::config::DeviceSelector {
            selector: port.to_owned(),
            baud: args.baud,
            model: Some(args.model.config_name().to_owned()),
            ..Default::default()
        };
        let (port, _, baud) =
            rig_open::pulser_plan(&sel).map_err(|e| Failure::Usage(format!("--port: {e}")))?;
        (port, baud)
    };
    let mut pulser = until_interrupted(async {
        rig_open::open_pulser(&port, dialect, baud)
            .await
            .on(ROLE, "connect")
    })
    .await?;
    report.step(
        "connect",
        format!(
            "{} (the driver disarmed it at connect)",
            pulser.describe().identity
        ),
    );
    let leave_armed = matches!(plan, Plan::Arm(_));
    let was_disarm = matches!(plan, Plan::Disarm);
    let result = until_interrupted(execute(&mut pulser, plan, report)).await;
    // Make safe whatever happened above, unless the command was a successful `arm` (or a
    // successful `disarm`, which just did exactly that).
    let safe = match (&result, leave_armed, was_disarm) {
        (Ok(()), true, _) => {
            report.step(
                "WARNING",
                "the unit is ARMED and will emit on its triggers; `disarm` ends that",
            );
            Ok(())
        }
        (Ok(()), _, true) => Ok(()),
        _ => make_safe(&mut pulser, report).await,
    };
    let last = final_status(&mut pulser, report).await;
    if let Some(handle) = &emulator {
        emulator_state(handle, report);
    }
    // The command's own failure first, then a failed make-safe, then a unit that would not
    // report its state.
    result.and(safe).and(last)
}

async fn execute(
    pulser: &mut SerialPulser,
    plan: Plan,
    report: &mut Report,
) -> Result<(), Failure> {
    match plan {
        Plan::Info => {
            report.device(&pulser.describe());
        }
        Plan::Configure(s) => configure(pulser, &s, report).await?,
        Plan::Arm(s) => {
            configure(pulser, &s, report).await?;
            pulser.arm().await.on(ROLE, "arm")?;
            report.step("arm", "outputs enabled");
        }
        Plan::Disarm => {
            pulser.disarm().await.on(ROLE, "disarm")?;
            report.step("disarm", "outputs disabled");
        }
        Plan::Fire(count, s) => {
            configure(pulser, &s, report).await?;
            pulser.arm().await.on(ROLE, "arm")?;
            report.step("arm", "outputs enabled");
            for i in 1..=count {
                pulser
                    .fire()
                    .await
                    .on(ROLE, &format!("fire {i} of {count}"))?;
                report.step(
                    &format!("fire {i} of {count}"),
                    format!(
                        "software trigger sent, burst of {} pulses",
                        s.pulses_per_trigger
                    ),
                );
            }
        }
        Plan::Status => {
            // The closing report is the unit's answer; asking twice would only repeat it.
        }
    }
    Ok(())
}

async fn configure(
    pulser: &mut SerialPulser,
    s: &PulserSettings,
    report: &mut Report,
) -> Result<(), Failure> {
    pulser.configure(s).await.on(ROLE, "configure")?;
    report.step(
        "configure",
        format!(
            "period {} s, {} pulses per trigger, {} trigger, width {} s, delay {} s: accepted",
            s.period_s,
            s.pulses_per_trigger,
            format!("{:?}", s.trigger).to_lowercase(),
            s.width_s,
            s.delay_s
        ),
    );
    Ok(())
}

/// Disarms within [`MAKE_SAFE_DEADLINE`]; a failure here is reported as the device's error.
async fn make_safe(pulser: &mut SerialPulser, report: &mut Report) -> Result<(), Failure> {
    match tokio::time::timeout(MAKE_SAFE_DEADLINE, pulser.disarm()).await {
        Ok(Ok(())) => {
            report.step("disarm (make safe)", "outputs disabled");
            Ok(())
        }
        Ok(Err(e)) => {
            report.step("disarm (make safe)", format!("FAILED: {e}"));
            Err(e).on(ROLE, "disarm (make safe)")
        }
        Err(_) => {
            report.step(
                "disarm (make safe)",
                format!(
                    "FAILED: no confirmation within {} s",
                    MAKE_SAFE_DEADLINE.as_secs()
                ),
            );
            Err(PulserError::Timeout {
                operation: "disarm (make safe)".into(),
            })
            .on(ROLE, "disarm (make safe)")
        }
    }
}

/// Asks the unit whether it can emit now and reports its answer (`can emit: yes|no (reason)`
/// and every setting it read back).
async fn emission(
    pulser: &mut SerialPulser,
    action: &str,
    report: &mut Report,
) -> Result<EmissionStatus, Failure> {
    let status = pulser.emission_status().await.on(ROLE, action)?;
    report.step(
        action,
        format!("can emit: {} ({})", yes_no(status.can_emit), status.reason),
    );
    for (query, answer) in &status.report {
        report.step(&format!("  {query}"), answer.clone());
    }
    Ok(status)
}

/// What the unit reports about emitting after everything else, so the output ends with the
/// unit's own word on whether it is safe. A unit that cannot answer is reported, and the
/// command fails with that error unless it already failed.
async fn final_status(pulser: &mut SerialPulser, report: &mut Report) -> Result<(), Failure> {
    match emission(pulser, "final status", report).await {
        Ok(status) => {
            report.field("final_status", &status);
            Ok(())
        }
        Err(e) => {
            report.step("final status", format!("the unit did not say: {e}"));
            Err(e)
        }
    }
}

/// What the emulated instrument's state says, independent of the driver: whether it would put
/// a pulse on the laser output without a further host action, and why.
fn emulator_state(handle: &EmulatorHandle, report: &mut Report) {
    let would_emit = handle.would_emit();
    let reason = handle.emission_reason();
    report.step(
        "emulator",
        format!(
            "would emit: {} ({reason}); outputs armed: {}, triggers {}, bursts {}, pulses {}",
            yes_no(would_emit),
            yes_no(handle.is_armed()),
            handle.triggers(),
            handle.bursts(),
            handle.pulses()
        ),
    );
    report.field(
        "emulator",
        serde_json::json!({
            "would_emit": would_emit,
            "reason": reason,
            "armed": handle.is_armed(),
            "triggers": handle.triggers(),
            "bursts": handle.bursts(),
            "pulses": handle.pulses(),
            "faults_seen": handle
                .faults_seen()
                .iter()
                .map(|(k, f)| format!("{}@{k}", f.name()))
                .collect::<Vec<_>>(),
        }),
    );
}
