//! `r3dcgi detector`: bring up the time-resolved bucket detector on its own.
//!
//! Two kinds of source, told apart by the selector:
//!
//! * the histogram-frame detector (our own framed, CRC-checked histogram protocol between r3dcgi
//!   and an FPGA/MCU histogrammer) on a serial port: a path or `usb:VID:PID[:SERIAL]`;
//! * a PicoQuant TTTR stream (PTU): `tttr:FILE`, `tttr:/dev/stdin` for a pipe, or
//!   `tttr:tcp://HOST:PORT`, cut into patterns at the `--marker` bits.
//!
//! `info` prints what the source says about itself; `read --count N` takes N patterns'
//! histograms and prints each one's total, peak and saturation flag.
//!
//! With `--emulated` the histogram-frame detector's emulator runs on a real pseudo-terminal and
//! the real driver reads it. The emulator's photons come from a simulated world (the paper scene
//! seen through the retina 8 x 40 layout, the run's default time axis); as a stand-in for the
//! rest of the rig, this command lights pattern `m` of the default Bernoulli sequence on the
//! world's mirrors and fires [`EMULATED_PULSES_PER_PATTERN`] laser pulses into it between the
//! driver's begin and end of pattern `m`, so the histograms hold the scene's returns.

use std::process::ExitCode;

use clap::{Args, Subcommand};
use r3dcgi::imaging::layout::LayoutSpec;
use r3dcgi::imaging::patterns::{pattern_bits, PatternFamily};
use r3dcgi::rig_open;
use r3dcgi::run::{DEFAULT_BINS, DEFAULT_BIN_WIDTH_S};
use r3dcgi_drivers::histogram_frame::DEFAULT_BAUD;
use r3dcgi_drivers::{BinSettings, BucketDetector, DeviceRole, DmdFrame, MirrorSet};
use r3dcgi_sim::emulators::histogram_frame::{
    HistogramFrameEmulator, HistogramFrameEmulatorHandle, HISTOGRAM_FRAME_FAULTS,
};
use r3dcgi_sim::{ForwardModel, Scene, SimTiming, SimWorld};

use super::{runtime, until_interrupted, yes_no, CommonArgs, Failure, OnDevice, Report};

const ROLE: DeviceRole = DeviceRole::Detector;

/// Laser pulses the emulated world fires into each pattern of `read --emulated`: enough that
/// the paper scene's returns stand well above zero in most bins that hold them.
pub const EMULATED_PULSES_PER_PATTERN: u32 = 200;

/// Most patterns one `read` takes; more is a run, not a bring-up check.
pub const MAX_READ_COUNT: u64 = 100_000;

/// `r3dcgi detector`.
#[derive(Args)]
pub struct DetectorArgs {
    /// The histogram-frame detector's serial port (a path or usb:VID:PID[:SERIAL]), or a TTTR
    /// source: tttr:FILE.ptu, tttr:/dev/stdin (a pipe) or tttr:tcp://HOST:PORT. Not with
    /// --emulated.
    #[arg(long, value_name = "SEL")]
    pub selector: Option<String>,
    /// Serial line speed of the histogram-frame detector (default 3000000).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..), allow_negative_numbers = true)]
    pub baud: Option<u32>,
    /// TTTR only: marker bits (1..=15) that start a pattern, as stored in the stream.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=15), allow_negative_numbers = true)]
    pub marker: u8,
    #[command(flatten)]
    pub common: CommonArgs,
    #[command(subcommand)]
    pub command: DetectorCommand,
}

/// What to do with the detector.
#[derive(Subcommand)]
pub enum DetectorCommand {
    /// What the detector reports about itself (identity, limits, time axis).
    Info,
    /// Take histograms of N patterns and print their totals, peaks and saturation flags.
    Read {
        /// Patterns to read.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=MAX_READ_COUNT), allow_negative_numbers = true)]
        count: u64,
        /// Bin width, ps (default: 100 ps on the histogram-frame detector, the stream's own
        /// resolution on TTTR).
        #[arg(long, allow_negative_numbers = true)]
        bin_width_ps: Option<f64>,
        /// Bins per histogram (default: 1024 on the histogram-frame detector, the stream's own
        /// on TTTR).
        #[arg(long, allow_negative_numbers = true)]
        bins: Option<i64>,
        /// Start of bin 0 after the pulse, ps.
        #[arg(long, allow_negative_numbers = true)]
        offset_ps: Option<f64>,
    },
}

/// Runs `r3dcgi detector`.
pub fn run(args: DetectorArgs) -> ExitCode {
    let mut report = Report::new(ROLE, args.common.json);
    let outcome = runtime().and_then(|rt| rt.block_on(run_on(&args, &mut report)));
    report.finish(outcome)
}

/// The time axis asked for on the command line, checked before anything is opened; `None`
/// when no flag was given and `default` is `None` (a TTTR stream keeps its own axis).
fn bin_settings(
    bin_width_ps: Option<f64>,
    bins: Option<i64>,
    offset_ps: Option<f64>,
    default: Option<BinSettings>,
) -> Result<Option<BinSettings>, Failure> {
    if bin_width_ps.is_none() && bins.is_none() && offset_ps.is_none() && default.is_none() {
        return Ok(None);
    }
    let base = default.unwrap_or(BinSettings {
        bin_width_s: DEFAULT_BIN_WIDTH_S,
        bins: DEFAULT_BINS,
        offset_s: 0.0,
    });
    let bins = match bins {
        None => base.bins,
        Some(b) => u32::try_from(b)
            .ok()
            .filter(|&b| (1..=BinSettings::MAX_BINS).contains(&b))
            .ok_or_else(|| {
                Failure::Usage(format!(
                    "--bins must be in 1..={}, got {b}",
                    BinSettings::MAX_BINS
                ))
            })?,
    };
    let settings = BinSettings {
        bin_width_s: bin_width_ps.map_or(base.bin_width_s, |w| w * 1e-12),
        bins,
        offset_s: offset_ps.map_or(base.offset_s, |o| o * 1e-12),
    };
    settings.validate().map_err(|e| {
        let flag = match &e {
            r3dcgi_drivers::DetectorError::InvalidSetting { setting, .. } => match setting.as_str()
            {
                "bin_width_s" => "--bin-width-ps",
                "offset_s" => "--offset-ps",
                _ => "--bins",
            },
            _ => "the time axis",
        };
        Failure::Usage(format!("{flag}: {e}"))
    })?;
    Ok(Some(settings))
}

/// The emulated world behind `--emulated`: the layout and the world its photons come from.
struct EmulatedWorld {
    world: SimWorld,
    cells: Vec<MirrorSet>,
}

impl EmulatedWorld {
    fn new() -> Result<Self, Failure> {
        let other = |what: &str, e: String| Failure::Other(anyhow::anyhow!("{what}: {e}"));
        let scene = Scene::load("paper").map_err(|e| other("scene", e.to_string()))?;
        let layout = LayoutSpec::retina(8, 40, 40.0)
            .build()
            .map_err(|e| other("layout", e.to_string()))?;
        let cells: Vec<MirrorSet> = layout.cells().iter().map(|c| c.mirrors.clone()).collect();
        let bins = BinSettings {
            bin_width_s: DEFAULT_BIN_WIDTH_S,
            bins: DEFAULT_BINS,
            offset_s: 0.0,
        };
        let instrument = scene.instrument_or_default();
        let model = ForwardModel::new(&scene, &instrument, layout.projection(), &cells, bins)
            .map_err(|e| other("physics", e.to_string()))?;
        let world = SimWorld::new(model, r3dcgi::run::noise_seed(1), SimTiming::Fast);
        Ok(Self { world, cells })
    }

    /// Lights pattern `m` of the default sequence and fires the pulses of one pattern.
    fn shine(&self, m: u64) {
        let n = self.cells.len();
        let mut bits = vec![0u64; n.div_ceil(64)];
        pattern_bits(PatternFamily::Bernoulli, 1, m, n, &mut bits);
        let mut frame = DmdFrame::dark();
        for (c, cell) in self.cells.iter().enumerate() {
            if bits[c / 64] >> (c % 64) & 1 == 1 {
                frame.light_set(cell);
            }
        }
        self.world.mirrors_show(&frame);
        self.world.laser_emit(EMULATED_PULSES_PER_PATTERN);
    }
}

async fn run_on(args: &DetectorArgs, report: &mut Report) -> Result<(), Failure> {
    let faults = args.common.fault_plan(ROLE, &HISTOGRAM_FRAME_FAULTS)?;
    if args.common.emulated && args.selector.is_some() {
        return Err(Failure::Usage(
            "--selector names a real detector or a TTTR source; leave it out with --emulated \
             (which starts the histogram-frame detector's emulator)"
                .into(),
        ));
    }
    let tttr = match (&args.selector, args.common.emulated) {
        (Some(sel), false) => rig_open::tttr_spec(sel)
            .map_err(|e| Failure::Usage(format!("--selector: {e}")))?
            .map(str::to_owned),
        _ => None,
    };
    // Checked before anything is opened, so a bad flag costs no connect.
    let read = match &args.command {
        DetectorCommand::Info => None,
        DetectorCommand::Read {
            count,
            bin_width_ps,
            bins,
            offset_ps,
        } => {
            let default = tttr.is_none().then_some(BinSettings {
                bin_width_s: DEFAULT_BIN_WIDTH_S,
                bins: DEFAULT_BINS,
                offset_s: 0.0,
            });
            Some((
                *count,
                bin_settings(*bin_width_ps, *bins, *offset_ps, default)?,
            ))
        }
    };
    let mut emulator: Option<(HistogramFrameEmulatorHandle, EmulatedWorld)> = None;
    let mut detector: Box<dyn BucketDetector> = if args.common.emulated {
        let world = EmulatedWorld::new()?;
        let handle = HistogramFrameEmulator::spawn(world.world.clone(), faults)
            .map_err(|e| Failure::Other(anyhow::anyhow!("detector emulator: {e}")))?;
        report.step(
            "emulator",
            format!("histogram-frame detector emulator on {}", handle.path()),
        );
        let baud = args.baud.unwrap_or(DEFAULT_BAUD);
        let selector = handle.selector();
        emulator = Some((handle, world));
        let d = until_interrupted(async {
            rig_open::open_detector(&selector, baud)
                .await
                .on(ROLE, "connect")
        })
        .await?;
        Box::new(d)
    } else if let Some(spec) = &tttr {
        let marker = args.marker;
        let d =
            until_interrupted(async { rig_open::open_tttr(spec, marker).await.on(ROLE, "open") })
                .await?;
        Box::new(d)
    } else {
        let selector = args.selector.as_deref().ok_or_else(|| {
            Failure::Usage(
                "--selector is required (a serial port, or tttr:FILE / tttr:/dev/stdin / \
                 tttr:tcp://HOST:PORT), or use --emulated"
                    .into(),
            )
        })?;
        let sel = r3dcgi::daemon::config::DeviceSelector {
            selector: selector.to_owned(),
            baud: args.baud,
            ..Default::default()
        };
        let (port, baud) = rig_open::detector_plan(&sel)
            .map_err(|e| Failure::Usage(format!("--selector: {e}")))?;
        let d = until_interrupted(async {
            rig_open::open_detector(&port, baud)
                .await
                .on(ROLE, "connect")
        })
        .await?;
        Box::new(d)
    };
    let info = detector.describe();
    report.step("connect", format!("{} ({})", info.identity, info.model));
    let result = match read {
        None => {
            report.device(&info);
            Ok(())
        }
        Some((count, settings)) => {
            let world = emulator.as_ref().map(|(_, w)| w);
            until_interrupted(read_patterns(
                detector.as_mut(),
                count,
                settings,
                world,
                report,
            ))
            .await
        }
    };
    if let Some((handle, _)) = &emulator {
        report.step(
            "emulator",
            format!(
                "{} commands, {} histograms sent, {} refused",
                handle.commands(),
                handle.histograms_sent(),
                handle.nacks()
            ),
        );
    }
    result
}

/// One pattern's figures, for the report.
#[derive(serde::Serialize)]
struct PatternFigures {
    pattern: u64,
    total: u64,
    peak_bin: usize,
    peak: u32,
    saturated: bool,
    counts: Vec<u32>,
}

async fn read_patterns(
    detector: &mut dyn BucketDetector,
    count: u64,
    settings: Option<BinSettings>,
    world: Option<&EmulatedWorld>,
    report: &mut Report,
) -> Result<(), Failure> {
    if let Some(s) = settings {
        detector.configure(&s).await.on(ROLE, "configure")?;
        report.step(
            "configure",
            format!(
                "{} bins of {} ps from {} ps: accepted",
                s.bins,
                s.bin_width_s * 1e12,
                s.offset_s * 1e12
            ),
        );
    }
    let mut figures = Vec::new();
    for m in 0..count {
        detector
            .begin_pattern(m)
            .await
            .on(ROLE, &format!("begin_pattern {m}"))?;
        if let Some(w) = world {
            w.shine(m);
        }
        let h = detector
            .end_pattern(m)
            .await
            .on(ROLE, &format!("end_pattern {m}"))?;
        let total: u64 = h.counts.iter().map(|&c| u64::from(c)).sum();
        let (peak_bin, peak) = h
            .counts
            .iter()
            .enumerate()
            .max_by_key(|(i, &c)| (c, std::cmp::Reverse(*i)))
            .map_or((0, 0), |(i, &c)| (i, c));
        report.step(
            &format!("pattern {m}"),
            format!(
                "{total} counts in {} bins, peak {peak} at bin {peak_bin}, saturated: {}",
                h.counts.len(),
                yes_no(h.saturated)
            ),
        );
        figures.push(PatternFigures {
            pattern: h.pattern,
            total,
            peak_bin,
            peak,
            saturated: h.saturated,
            counts: h.counts,
        });
    }
    report.field("histograms", &figures);
    report.field("device", detector.describe());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_time_axis_flags_are_checked_by_name() {
        assert!(bin_settings(None, None, None, None)
            .expect("none")
            .is_none());
        let s = bin_settings(Some(50.0), Some(10), None, None)
            .expect("ok")
            .expect("some");
        assert_eq!(s.bins, 10);
        assert!((s.bin_width_s - 50e-12).abs() < 1e-24);
        for (w, b, o, flag) in [
            (Some(-1.0), None, None, "--bin-width-ps"),
            (None, Some(-3), None, "--bins"),
            (None, Some(0), None, "--bins"),
            (None, None, Some(-5.0), "--offset-ps"),
        ] {
            match bin_settings(w, b, o, None) {
                Err(Failure::Usage(m)) => assert!(m.contains(flag), "{m}"),
                _ => panic!("{flag} accepted"),
            }
        }
    }
}
