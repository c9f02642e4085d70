//! `r3dcgi dmd`: bring up the DLP Discovery 4100 on its own.
//!
//! * `info`: what the board reports (FX2 firmware revision, APPSFPGA id and build, DMD type)
//!   and the driver's options.
//! * `show FILE.png`: a grey PNG of at most 1024 x 768 pixels, thresholded at 50 % (a pixel of
//!   grey level 128 of 255 or brighter turns its mirror on), uploaded and shown with a global
//!   mirror reset. A smaller image is centred on the array (an odd margin puts the extra column
//!   or row on the right or bottom); mirrors outside it are off. The image's top row is DMD row
//!   0, as the projection maps it (row 0 is the top of the target plane). Colour images count
//!   by their luma (ITU-R BT.601 weights) times their alpha.
//! * `pattern N --layout ...`: pattern N of a run's pattern family drawn on a layout, the same
//!   frame a run with those flags uploads for its pattern N.
//! * `clear`: an all-off frame, uploaded and shown.
//! * `float`: the mirrors parked (flat).
//! * `reset`: a global mirror reset of what the board's memory holds. Connecting initialises
//!   the board and clears its memory (as TI's own host code does), so in a fresh invocation
//!   that is the cleared memory: the command shows that the reset path works and leaves every
//!   mirror off.
//! * `extract-firmware --loader D4100Loader.sys --out fx2.hex`: TI ships the FX2 firmware only
//!   inside its Windows loader driver; this writes the firmware image found there as an
//!   Intel-HEX file for `--fx2-firmware` (see [`extract_firmware`]). Nothing of TI's is shipped.
//!
//! With `--emulated --fx2-firmware FILE` the emulated board powers up as the FX2 bootloader
//! (0451:af32), so the driver loads FILE into it exactly as on a fresh board.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Args, Subcommand};
use r3dcgi::imaging::patterns::{pattern_bits, render_frame, PatternFamily};
use r3dcgi::rig_open;
use r3dcgi_drivers::d4100::{D4100Options, D4100};
use r3dcgi_drivers::{DeviceRole, Dmd, DmdFrame, DMD_COLS, DMD_ROWS};
use r3dcgi_sim::emulators::d4100::{EmulatedD4100, EmulatorOptions, USB_FAULTS};

use super::args::{LayoutArgs, PatternsArg};
use super::{runtime, until_interrupted, yes_no, CommonArgs, Failure, OnDevice, Report};

const ROLE: DeviceRole = DeviceRole::Dmd;

/// Mirrors on the DLP7000 array.
const MIRRORS: usize = DMD_ROWS * DMD_COLS;

/// `r3dcgi dmd`.
#[derive(Args)]
pub struct DmdArgs {
    /// The D4100 on USB: usb:0451:af33[:SERIAL] (usb:0451:af32 before its FX2 firmware is
    /// loaded). Not with --emulated.
    #[arg(long, value_name = "SEL")]
    pub selector: Option<String>,
    /// TI's FX2 firmware as Intel HEX, for a board that enumerates as 0451:af32 (see
    /// `dmd extract-firmware`).
    #[arg(long, value_name = "FILE")]
    pub fx2_firmware: Option<PathBuf>,
    #[command(flatten)]
    pub common: CommonArgs,
    #[command(subcommand)]
    pub command: DmdCommand,
}

/// What to do with the DMD.
#[derive(Subcommand)]
pub enum DmdCommand {
    /// Identity, FX2 firmware revision, APPSFPGA id, DMD type and the driver's options.
    Info,
    /// Show a grey PNG (at most 1024 x 768, centred if smaller) thresholded at 50 %.
    Show {
        /// The PNG file.
        file: PathBuf,
    },
    /// Show pattern N of a run's pattern family on a layout (the flags of `simulate`).
    Pattern {
        /// Pattern index (0-based).
        #[arg(allow_negative_numbers = true)]
        n: u64,
        #[command(flatten)]
        layout: LayoutArgs,
        /// Pattern family, as in `simulate --patterns`.
        #[arg(long, value_enum, default_value = "bernoulli")]
        patterns: PatternsArg,
        /// Pattern seed, as in `simulate --seed`.
        #[arg(long, default_value_t = 1, allow_negative_numbers = true)]
        seed: u64,
    },
    /// All mirrors off, shown.
    Clear,
    /// Park the mirrors (flat, no light steered onto the target).
    Float,
    /// A global mirror reset of what the board's memory holds (cleared at connect).
    Reset,
    /// Extract the FX2 firmware from TI's Windows loader driver into an Intel-HEX file (no
    /// board needed).
    ExtractFirmware {
        /// TI's loader driver file, D4100Loader.sys.
        #[arg(long, value_name = "PATH")]
        loader: PathBuf,
        /// The Intel-HEX file to write (for --fx2-firmware).
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
    },
}

/// Runs `r3dcgi dmd`.
pub fn run(args: DmdArgs) -> ExitCode {
    let mut report = Report::new(ROLE, args.common.json);
    let outcome = match &args.command {
        DmdCommand::ExtractFirmware { loader, out } => {
            extract_firmware(loader, out, &args.common, &mut report)
        }
        _ => runtime().and_then(|rt| rt.block_on(run_on(&args, &mut report))),
    };
    report.finish(outcome)
}

/// Finds the FX2 images in TI's loader driver file, picks the firmware (the largest image that
/// starts at 0x0000), writes it as Intel HEX and reads the written text back: every record's
/// checksum and every byte must match the image, or nothing is left at `out`.
pub fn extract_firmware(
    loader: &Path,
    out: &Path,
    common: &CommonArgs,
    report: &mut Report,
) -> Result<(), Failure> {
    use r3dcgi_drivers::d4100::protocol::loader_image::MAX_SYS_FILE;
    use r3dcgi_drivers::d4100::protocol::{
        extract_fx2_images, main_image, to_intel_hex, verify_intel_hex,
    };
    if common.emulated || !common.inject.is_empty() {
        return Err(Failure::Usage(
            "extract-firmware reads a file and talks to no board: --emulated and --inject do \
             not apply"
                .into(),
        ));
    }
    let named = |e: &dyn std::fmt::Display| Failure::Usage(format!("{}: {e}", loader.display()));
    let len = std::fs::metadata(loader).map_err(|e| named(&e))?.len();
    if len > MAX_SYS_FILE as u64 {
        return Err(named(&format!(
            "{len} bytes, more than the {MAX_SYS_FILE} any loader driver has"
        )));
    }
    let bytes = std::fs::read(loader).map_err(|e| named(&e))?;
    let kinded = |e: r3dcgi_drivers::d4100::protocol::LoaderImageError| {
        Failure::Usage(format!("{}: {} ({})", loader.display(), e, e.kind()))
    };
    let images = extract_fx2_images(&bytes).map_err(kinded)?;
    for (i, image) in images.iter().enumerate() {
        report.step(&format!("image {}", i + 1), image.to_string());
    }
    let firmware = main_image(&images).map_err(kinded)?;
    report.step("firmware", format!("the image at {firmware}"));
    // A match with the figures of TI's released loader says the scan found exactly what TI's
    // own loader writes; another build may be fine, but the operator should know.
    let known = firmware.known_as();
    report.step(
        "recognised",
        match known {
            Some(k) => format!("yes: {}", k.name),
            None => "no: not the image of TI's released D4100Loader.sys builds (check the                      source of the file)"
                .to_owned(),
        },
    );
    let hex = to_intel_hex(firmware);
    verify_intel_hex(firmware, &hex).map_err(kinded)?;
    // Written beside the target and renamed, so a failed write leaves no half file behind;
    // then read back from disk, so what the driver will load is what was checked.
    let partial = out.with_extension("hex.partial");
    std::fs::write(&partial, &hex)
        .and_then(|()| std::fs::rename(&partial, out))
        .map_err(|e| {
            let _ = std::fs::remove_file(&partial);
            Failure::Usage(format!("{}: {e}", out.display()))
        })?;
    let written = std::fs::read_to_string(out)
        .map_err(|e| Failure::Usage(format!("{}: reading it back: {e}", out.display())))?;
    verify_intel_hex(firmware, &written).map_err(kinded)?;
    report.step(
        "wrote",
        format!(
            "{} ({} records, checksums and bytes verified, CRC-32 0x{:08X}); use it with \
             `r3dcgi dmd --fx2-firmware {}`",
            out.display(),
            hex.lines().count(),
            firmware.crc32,
            out.display()
        ),
    );
    report.field(
        "firmware",
        serde_json::json!({
            "start": firmware.start,
            "end": firmware.end,
            "bytes": firmware.bytes,
            "records": firmware.records,
            "sum": firmware.sum,
            "crc32": firmware.crc32,
            "known_as": known.map(|k| k.name),
            "out": out.display().to_string(),
        }),
    );
    Ok(())
}

/// The frame a command shows, prepared before anything is opened so bad input costs no
/// connect.
enum Plan {
    Info,
    Show { frame: DmdFrame, what: String },
    Float,
    Reset,
}

fn plan(command: &DmdCommand) -> Result<Plan, Failure> {
    Ok(match command {
        DmdCommand::Info => Plan::Info,
        DmdCommand::Show { file } => {
            let (frame, what) = png_frame(file)?;
            Plan::Show { frame, what }
        }
        DmdCommand::Pattern {
            n,
            layout,
            patterns,
            seed,
        } => {
            let (frame, what) = pattern_frame(*n, layout, (*patterns).into(), *seed)?;
            Plan::Show { frame, what }
        }
        DmdCommand::Clear => Plan::Show {
            frame: DmdFrame::dark(),
            what: "all mirrors off".into(),
        },
        DmdCommand::Float => Plan::Float,
        DmdCommand::Reset => Plan::Reset,
        DmdCommand::ExtractFirmware { .. } => {
            return Err(Failure::Usage(
                "extract-firmware is not a board command".into(),
            ))
        }
    })
}

async fn run_on(args: &DmdArgs, report: &mut Report) -> Result<(), Failure> {
    let plan = plan(&args.command)?;
    let faults = args.common.fault_plan(ROLE, &USB_FAULTS)?;
    let options = D4100Options {
        fx2_firmware: args.fx2_firmware.clone(),
        ..rig_open::dmd_options()
    };
    let (mut dmd, board) = if args.common.emulated {
        if args.selector.is_some() {
            return Err(Failure::Usage(
                "--selector names a real D4100; leave it out with --emulated".into(),
            ));
        }
        // Given a firmware file, the board comes up as the bootloader, so the driver's load of
        // that file runs as it would on a freshly powered board.
        let needs_firmware = args.fx2_firmware.is_some();
        let board = EmulatedD4100::new(EmulatorOptions {
            faults,
            needs_firmware,
            ..EmulatorOptions::default()
        });
        report.step(
            "emulator",
            format!(
                "D4100 emulator started behind the emulated USB transport, as {}",
                if needs_firmware {
                    "0451:af32 (FX2 bootloader, firmware to load)"
                } else {
                    "0451:af33 (firmware running)"
                }
            ),
        );
        let dmd =
            until_interrupted(async { board.connect_driver(options).await.on(ROLE, "connect") })
                .await?;
        (dmd, Some(board))
    } else {
        let selector = args.selector.as_deref().ok_or_else(|| {
            Failure::Usage(
                "--selector is required (usb:0451:af33[:SERIAL]), or use --emulated".into(),
            )
        })?;
        let serial = rig_open::dmd_serial(selector)
            .map_err(|e| Failure::Usage(format!("--selector: {e}")))?;
        let dmd =
            until_interrupted(async { D4100::open_usb(serial, options).await.on(ROLE, "connect") })
                .await?;
        (dmd, None)
    };
    report.step("connect", dmd.describe().identity);
    let result = until_interrupted(execute(&mut dmd, plan, report)).await;
    if let Some(board) = &board {
        emulator_state(board, report);
    }
    result
}

async fn execute(dmd: &mut D4100, plan: Plan, report: &mut Report) -> Result<(), Failure> {
    match plan {
        Plan::Info => {
            if let Some(id) = dmd.identity() {
                report.step(
                    "FX2 firmware revision",
                    format!("{}.{}", id.firmware.major, id.firmware.minor),
                );
                report.step(
                    "APPSFPGA id",
                    format!(
                        "0x{:04X} build {} (PLL {}, DVALID spacing {})",
                        id.fpga.version, id.fpga.build, id.fpga.pll, id.fpga.dvalid_spacing
                    ),
                );
                report.step("DMD type", format!("{:?}", id.dmd));
                report.step(
                    "USB serial",
                    id.serial.as_deref().unwrap_or("none").to_owned(),
                );
                report.step(
                    "loaded FX2 firmware / configured FPGA",
                    format!(
                        "{} / {}",
                        yes_no(id.loaded_fx2_firmware),
                        yes_no(id.configured_fpga)
                    ),
                );
            }
            report.device(&dmd.describe());
        }
        Plan::Show { frame, what } => {
            report.step(
                "frame",
                format!("{what}: {} of {MIRRORS} mirrors on", lit(&frame)),
            );
            dmd.load_frame(&frame).await.on(ROLE, "load_frame")?;
            report.step("load_frame", "uploaded");
            dmd.show_loaded().await.on(ROLE, "show_loaded")?;
            report.step(
                "show_loaded",
                "global mirror reset done: the mirrors show the frame",
            );
        }
        Plan::Float => {
            dmd.park().await.on(ROLE, "park")?;
            report.step("park", "mirrors parked (float)");
        }
        Plan::Reset => {
            // The driver knows the memory holds the cleared frame it wrote at connect; staging
            // it again transfers no row and lets the reset run through the driver's own path.
            dmd.load_frame(&DmdFrame::dark())
                .await
                .on(ROLE, "load_frame")?;
            dmd.show_loaded().await.on(ROLE, "show_loaded")?;
            report.step(
                "show_loaded",
                "global mirror reset done on the memory as connect left it (cleared)",
            );
        }
    }
    Ok(())
}

/// What the emulated board's mirrors do now, as the board (not the driver) sees it.
fn emulator_state(board: &EmulatedD4100, report: &mut Report) {
    let shown = board.displayed();
    let on = lit(&shown);
    let parked = board.is_parked();
    let resets = board.mirror_resets();
    report.step(
        "emulator",
        format!(
            "mirrors show {on} of {MIRRORS} on, parked: {}, mirror resets: {resets}",
            yes_no(parked)
        ),
    );
    report.field(
        "emulator",
        serde_json::json!({ "mirrors_on": on, "parked": parked, "mirror_resets": resets }),
    );
}

/// Mirrors on in a frame.
fn lit(frame: &DmdFrame) -> u64 {
    frame
        .as_bytes()
        .iter()
        .map(|b| u64::from(b.count_ones()))
        .sum()
}

/// Pattern `n` of `family` drawn on the layout of `args`, as a run would upload it.
fn pattern_frame(
    n: u64,
    args: &LayoutArgs,
    family: PatternFamily,
    seed: u64,
) -> Result<(DmdFrame, String), Failure> {
    let spec = args
        .spec(r3dcgi::imaging::layout::DEFAULT_CARTESIAN_RADIUS_MM)
        .map_err(|e| Failure::Usage(e.to_string()))?;
    let layout = spec
        .build()
        .map_err(|e| Failure::Usage(format!("layout: {e}")))?;
    let cells = layout.len();
    let mut bits = vec![0u64; cells.div_ceil(64)];
    pattern_bits(family, seed, n, cells, &mut bits);
    let lit_cells: u32 = bits.iter().map(|w| w.count_ones()).sum();
    let mut frame = DmdFrame::dark();
    render_frame(&layout, &bits, &mut frame);
    Ok((
        frame,
        format!("pattern {n} of {family} seed {seed}: {lit_cells} of {cells} cells lit"),
    ))
}

/// Reads a PNG into 8-bit grey levels (colour by luma, times alpha): `(width, height, levels)`.
pub fn read_grey_png(path: &Path) -> Result<(usize, usize, Vec<u8>), Failure> {
    let file = std::fs::File::open(path)
        .map_err(|e| Failure::Usage(format!("{}: {e}", path.display())))?;
    decode_grey_png(std::io::BufReader::new(file))
        .map_err(|e| Failure::Usage(format!("{}: {e}", path.display())))
}

/// Decodes PNG bytes into 8-bit grey levels, whatever the colour type and depth.
pub fn decode_grey_png(
    reader: impl std::io::BufRead + std::io::Seek,
) -> Result<(usize, usize, Vec<u8>), String> {
    let mut decoder = png::Decoder::new(reader);
    // Palettes and bit depths other than 8 come out as plain 8-bit samples.
    decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = decoder
        .read_info()
        .map_err(|e| format!("not a readable PNG: {e}"))?;
    let (width, height) = {
        let info = reader.info();
        (info.width as usize, info.height as usize)
    };
    if width > DMD_COLS || height > DMD_ROWS {
        return Err(format!(
            "{width} x {height} pixels is larger than the DMD's {DMD_COLS} x {DMD_ROWS} mirrors"
        ));
    }
    let mut buf = vec![0; reader.output_buffer_size()];
    let frame = reader
        .next_frame(&mut buf)
        .map_err(|e| format!("cannot decode the PNG: {e}"))?;
    let channels = frame.color_type.samples();
    let line = frame.line_size;
    let mut grey = Vec::with_capacity(width * height);
    for y in 0..height {
        let row = buf
            .get(y * line..y * line + width * channels)
            .ok_or_else(|| "the PNG's pixel data is shorter than its size says".to_owned())?;
        for px in row.chunks_exact(channels) {
            grey.push(grey_level(frame.color_type, px));
        }
    }
    Ok((width, height, grey))
}

/// One pixel's grey level: luma (BT.601: 299, 587, 114 per mille) for colour, scaled by alpha.
fn grey_level(color: png::ColorType, px: &[u8]) -> u8 {
    let luma = |r: u8, g: u8, b: u8| {
        ((299 * u32::from(r) + 587 * u32::from(g) + 114 * u32::from(b) + 500) / 1000) as u8
    };
    let with_alpha = |v: u8, a: u8| ((u32::from(v) * u32::from(a) + 127) / 255) as u8;
    match (color, px) {
        (png::ColorType::GrayscaleAlpha, [v, a]) => with_alpha(*v, *a),
        (png::ColorType::Rgb, [r, g, b]) => luma(*r, *g, *b),
        (png::ColorType::Rgba, [r, g, b, a]) => with_alpha(luma(*r, *g, *b), *a),
        (_, [v, ..]) => *v,
        (_, []) => 0,
    }
}

/// Grey levels of a `width x height` image thresholded at 50 % (level >= 128 is on) into a
/// frame, centred on the mirror array.
pub fn threshold_to_frame(width: usize, height: usize, grey: &[u8]) -> Result<DmdFrame, String> {
    if width > DMD_COLS || height > DMD_ROWS {
        return Err(format!(
            "{width} x {height} pixels is larger than the DMD's {DMD_COLS} x {DMD_ROWS} mirrors"
        ));
    }
    if grey.len() != width * height {
        return Err(format!(
            "{} grey levels for a {width} x {height} image",
            grey.len()
        ));
    }
    let col0 = (DMD_COLS - width) / 2;
    let row0 = (DMD_ROWS - height) / 2;
    let mut frame = DmdFrame::dark();
    if width == 0 {
        return Ok(frame);
    }
    for (y, row) in grey.chunks_exact(width).enumerate() {
        for (x, &v) in row.iter().enumerate() {
            if v >= 128 {
                frame.set(row0 + y, col0 + x, true);
            }
        }
    }
    Ok(frame)
}

fn png_frame(path: &Path) -> Result<(DmdFrame, String), Failure> {
    let (width, height, grey) = read_grey_png(path)?;
    let frame = threshold_to_frame(width, height, &grey)
        .map_err(|e| Failure::Usage(format!("{}: {e}", path.display())))?;
    Ok((
        frame,
        format!(
            "{} ({width} x {height}, thresholded at 50 %, centred)",
            path.display()
        ),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    fn encode(width: u32, height: u32, color: png::ColorType, data: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, width, height);
            enc.set_color(color);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc.write_header().expect("header");
            w.write_image_data(data).expect("data");
        }
        out
    }

    #[test]
    fn fifty_percent_is_the_threshold_and_small_images_are_centred() {
        // 2 x 2: 127 stays off, 128 turns on.
        let frame = threshold_to_frame(2, 2, &[127, 128, 255, 0]).expect("frame");
        let (r0, c0) = ((DMD_ROWS - 2) / 2, (DMD_COLS - 2) / 2);
        assert_eq!((r0, c0), (383, 511));
        assert!(!frame.get(r0, c0));
        assert!(frame.get(r0, c0 + 1));
        assert!(frame.get(r0 + 1, c0));
        assert!(!frame.get(r0 + 1, c0 + 1));
        assert_eq!(lit(&frame), 2);
        // An odd margin: 3 columns leave 510 on the left, 511 on the right.
        let frame = threshold_to_frame(3, 1, &[255, 255, 255]).expect("frame");
        assert!(frame.get(383, 510) && frame.get(383, 512) && !frame.get(383, 513));
        assert!(!frame.get(383, 509));
    }

    #[test]
    fn a_full_size_image_maps_pixel_for_mirror() {
        let mut grey = vec![0u8; DMD_COLS * DMD_ROWS];
        grey[0] = 200;
        grey[DMD_COLS * DMD_ROWS - 1] = 200;
        let frame = threshold_to_frame(DMD_COLS, DMD_ROWS, &grey).expect("frame");
        assert!(frame.get(0, 0) && frame.get(DMD_ROWS - 1, DMD_COLS - 1));
        assert_eq!(lit(&frame), 2);
    }

    #[test]
    fn too_large_or_inconsistent_images_are_refused_with_their_size() {
        let e = threshold_to_frame(1025, 1, &[0; 1025]).expect_err("too wide");
        assert!(e.contains("1025 x 1") && e.contains("1024 x 768"), "{e}");
        assert!(threshold_to_frame(2, 2, &[0; 3]).is_err());
        let big = encode(1, 769, png::ColorType::Grayscale, &[0; 769]);
        let e = decode_grey_png(std::io::Cursor::new(big)).expect_err("too tall");
        assert!(e.contains("1 x 769"), "{e}");
        let e = decode_grey_png(std::io::Cursor::new(b"not a png".to_vec())).expect_err("bad");
        assert!(e.contains("PNG"), "{e}");
    }

    #[test]
    fn png_colour_types_decode_to_grey_levels() {
        let grey = encode(2, 1, png::ColorType::Grayscale, &[10, 200]);
        assert_eq!(
            decode_grey_png(std::io::Cursor::new(grey)).expect("grey"),
            (2, 1, vec![10, 200])
        );
        // Pure green has luma 150 (on), pure blue 29 (off); half alpha halves the level.
        let rgb = encode(2, 1, png::ColorType::Rgb, &[0, 255, 0, 0, 0, 255]);
        assert_eq!(
            decode_grey_png(std::io::Cursor::new(rgb)).expect("rgb").2,
            vec![150, 29]
        );
        let ga = encode(1, 1, png::ColorType::GrayscaleAlpha, &[255, 128]);
        assert_eq!(
            decode_grey_png(std::io::Cursor::new(ga)).expect("ga").2,
            vec![128]
        );
    }

    #[derive(Parser)]
    struct Wrapper {
        #[command(subcommand)]
        dmd: Top,
    }

    #[derive(clap::Subcommand)]
    enum Top {
        Dmd(DmdArgs),
    }

    fn parse(args: &[&str]) -> Result<DmdArgs, clap::Error> {
        let mut v = vec!["r3dcgi", "dmd"];
        v.extend_from_slice(args);
        Wrapper::try_parse_from(v).map(|w| match w.dmd {
            Top::Dmd(a) => a,
        })
    }

    #[test]
    fn arguments_parse_and_negative_numbers_name_their_field() {
        let a = parse(&[
            "--emulated",
            "pattern",
            "3",
            "--layout",
            "cartesian",
            "--cols",
            "8",
        ])
        .unwrap_or_else(|e| panic!("{e}"));
        assert!(a.common.emulated);
        match a.command {
            DmdCommand::Pattern { n, seed, .. } => assert_eq!((n, seed), (3, 1)),
            _ => panic!("not the pattern command"),
        }
        // Global flags work after the subcommand too.
        let a = parse(&["--selector", "usb:0451:af33", "show", "x.png", "--json"])
            .unwrap_or_else(|e| panic!("{e}"));
        assert!(a.common.json && a.selector.is_some());
        let e = parse(&["--emulated", "pattern", "-2"])
            .err()
            .expect("negative")
            .to_string();
        assert!(e.contains("-2") && e.contains("<N>"), "{e}");
        let e = parse(&["--emulated", "pattern", "1", "--seed", "-5"])
            .err()
            .expect("negative seed")
            .to_string();
        assert!(e.contains("--seed"), "{e}");
    }

    #[test]
    fn a_pattern_frame_is_the_run_frame() {
        let layout = LayoutArgs {
            layout: crate::cli::args::LayoutKind::Cartesian,
            rings: None,
            sectors: None,
            fovea_radius_mm: None,
            max_radius_mm: Some(25.0),
            fovea_pitch_mm: None,
            mm_per_mirror: None,
            cols: Some(8),
            rows: Some(8),
            snap_rows_to_4: None,
        };
        let (frame, what) = pattern_frame(2, &layout, PatternFamily::Bernoulli, 1).expect("frame");
        let built = layout.spec(25.0).expect("spec").build().expect("layout");
        let mut bits = vec![0u64; 1];
        pattern_bits(PatternFamily::Bernoulli, 1, 2, 64, &mut bits);
        let expected: u64 = built
            .cells()
            .iter()
            .enumerate()
            .filter(|(c, _)| bits[0] >> c & 1 == 1)
            .map(|(_, cell)| u64::from(cell.mirrors.count()))
            .sum();
        assert_eq!(lit(&frame), expected);
        assert!(
            what.contains(&format!("{} of 64 cells", bits[0].count_ones())),
            "{what}"
        );
    }
}
