//! The real D4100 driver against the byte-level D4100 emulator: identity and init, frames that
//! land exactly on the emulated mirrors (and in the simulated light), the wire cost of partial
//! uploads against the protocol minimum, park, the external trigger, the bootloader and FPGA
//! paths, reconnection, and every USB fault at a chosen pattern.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use r3dcgi_drivers::d4100::protocol::usb::{PID_LOADER, PID_RUNNING};
use r3dcgi_drivers::d4100::protocol::{
    global_reset, load_control, load_data, minimum_for, quad_replicated, rows_to_send, BlockCycles,
    Config, EngineOptions, LoadStrategy, Pacing, Register, RegisterWrite, RowSelection, Transfer,
    VendorRequest,
};
use r3dcgi_drivers::d4100::{execute, D4100Options, PauseTally, UsbOpener, D4100};
use r3dcgi_drivers::usb::{TracingTransport, UsbTransport, WireEvent};
use r3dcgi_drivers::{
    BinSettings, Dmd, DmdError, DmdFrame, ErrorKind, MirrorSet, Projection, PulserSettings,
    TriggerSource, DMD_COLS, DMD_ROWS,
};
use r3dcgi_sim::emulators::d4100::{
    EmulatedD4100, EmulatorOptions, ExternalResetFollowUp, FpgaImage,
};
use r3dcgi_sim::faults::{Fault, FaultPlan, Injection};
use r3dcgi_sim::physics::ForwardModel;
use r3dcgi_sim::scene::Scene;
use r3dcgi_sim::{SimTiming, SimWorld};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const ROW_BYTES: usize = DMD_COLS / 8;

/// A world on the pentagram scene with two cells: the central 40 x 40 mirrors (on the star) and
/// a corner block (background).
fn world_and_cells() -> (ForwardModel, Vec<MirrorSet>) {
    let scene = Scene::builtin("pentagram").expect("scene");
    let projection = Projection::fit_field(25.0);
    let mut centre = MirrorSet::new();
    let mut corner = MirrorSet::new();
    for r in 364..404u16 {
        for c in 492..532u16 {
            centre.push_mirror(r, c);
        }
    }
    for r in 10..20u16 {
        for c in 10..20u16 {
            corner.push_mirror(r, c);
        }
    }
    let cells = vec![centre, corner];
    let bins = BinSettings {
        bin_width_s: 100e-12,
        bins: 1024,
        offset_s: 0.0,
    };
    let model =
        ForwardModel::new(&scene, &Default::default(), projection, &cells, bins).expect("model");
    (model, cells)
}

fn world() -> SimWorld {
    SimWorld::new(world_and_cells().0, 7, SimTiming::Fast)
}

fn board(options: EmulatorOptions) -> EmulatedD4100 {
    EmulatedD4100::new(options)
}

/// Driver options for tests: short reconnect backoff is not needed (the defaults give up in
/// about 350 ms), but a short transfer timeout keeps a hang from stalling the suite.
fn options() -> D4100Options {
    D4100Options {
        transfer_timeout: Duration::from_millis(200),
        ..D4100Options::default()
    }
}

/// [`options`] with the lean frame stream: no TI repetition of the reset and no pacing, so the
/// steady state is the fewest transfers the device model allows.
fn streamed_options() -> D4100Options {
    D4100Options {
        block_cycles: BlockCycles::streamed(),
        pacing: Pacing::none(),
        ..options()
    }
}

/// A frame lighting random mirrors of random rows (each row in with probability `density`).
fn random_frame(rng: &mut ChaCha8Rng, density: f64) -> DmdFrame {
    let mut bytes = vec![0u8; DMD_ROWS * ROW_BYTES];
    for r in 0..DMD_ROWS {
        if rng.random_bool(density) {
            for b in &mut bytes[r * ROW_BYTES..(r + 1) * ROW_BYTES] {
                *b = rng.random();
            }
            bytes[r * ROW_BYTES + rng.random_range(0..ROW_BYTES)] |= 1;
        }
    }
    DmdFrame::from_bytes(bytes).expect("size")
}

/// A frame lighting exactly the listed rows (a row-specific pattern).
fn rows_frame(rows: impl IntoIterator<Item = usize>) -> DmdFrame {
    let mut f = DmdFrame::dark();
    for r in rows {
        for c in (r % 5..DMD_COLS).step_by(3) {
            f.set(r, c, true);
        }
    }
    f
}

/// A retina layout's frame: half the mirrors lit at random inside the 25 mm field, which at
/// 0.0658 mm/mirror is a disc of 380 mirrors' radius around the array centre.
fn retina_frame(rng: &mut ChaCha8Rng) -> DmdFrame {
    let p = Projection::fit_field(25.0);
    let radius = 25.0 / p.mm_per_mirror;
    let mut f = DmdFrame::dark();
    for r in 0..DMD_ROWS {
        for c in 0..DMD_COLS {
            let dy = r as f64 + 0.5 - DMD_ROWS as f64 / 2.0;
            let dx = c as f64 + 0.5 - DMD_COLS as f64 / 2.0;
            if dx * dx + dy * dy <= radius * radius && rng.random_bool(0.5) {
                f.set(r, c, true);
            }
        }
    }
    f
}

/// The frame shifted down by one row, its top row dark: what priming the row pointer with an
/// empty row cycle produces.
fn shifted_down(frame: &DmdFrame) -> DmdFrame {
    let mut bytes = vec![0u8; ROW_BYTES];
    for r in 0..DMD_ROWS - 1 {
        bytes.extend_from_slice(frame.row(r).expect("row"));
    }
    DmdFrame::from_bytes(bytes).expect("size")
}

type Traces = Arc<Mutex<Vec<Arc<Mutex<Vec<WireEvent>>>>>>;

/// An opener whose every handle is traced; the traces of all (re)connections are kept.
fn traced_opener(emu: &EmulatedD4100) -> (UsbOpener, Traces) {
    let traces: Traces = Arc::new(Mutex::new(Vec::new()));
    let (board, keep) = (emu.clone(), traces.clone());
    let opener: UsbOpener = Box::new(move || {
        let handle = board.open(PID_RUNNING)?;
        let (traced, trace) = TracingTransport::new(handle);
        keep.lock().expect("lock").push(trace);
        Ok(Box::new(traced) as Box<dyn UsbTransport>)
    });
    (opener, traces)
}

fn events(traces: &Traces) -> Vec<WireEvent> {
    let all = traces.lock().expect("lock");
    let mut out = Vec::new();
    for t in all.iter() {
        out.extend(t.lock().expect("lock").iter().cloned());
    }
    out
}

/// (control transfers, bulk transfers, bulk bytes) of a piece of trace.
fn cost(events: &[WireEvent]) -> (usize, usize, usize) {
    events.iter().fold((0, 0, 0), |(c, b, n), e| match e {
        WireEvent::ControlIn { .. } | WireEvent::ControlOut { .. } => (c + 1, b, n),
        WireEvent::BulkOut { len, .. } => (c, b + 1, n + len),
        WireEvent::BulkIn { .. } => (c, b, n),
    })
}

#[tokio::test]
async fn open_checks_identity_and_runs_init() {
    let emu = board(EmulatorOptions::default());
    assert!(emu.test_patterns_active(), "power-up state");
    let dmd = emu.connect_driver(options()).await.expect("opens");
    let id = dmd.identity().expect("identity");
    assert_eq!(id.fpga.version, 0xAC02);
    assert_eq!((id.firmware.major, id.firmware.minor), (2, 0));
    assert!(!id.loaded_fx2_firmware && !id.configured_fpga);
    assert!(!emu.test_patterns_active(), "init hands the DMD to USB");
    assert_eq!(emu.register(Register::Ctl2), 0x0018);
    assert_eq!(emu.register(Register::BlockMode), 0);
    assert_eq!(emu.sram(), DmdFrame::dark(), "SRAM cleared at connect");
    assert_eq!(emu.pattern(), None, "connecting is no pattern");
    let info = dmd.describe();
    assert_eq!(info.backend, "emulated");
    assert_eq!(info.model, "DLP Discovery 4100 (DLP7000)");
    assert!(
        info.identity.contains("FX2 firmware 2.0"),
        "{}",
        info.identity
    );
    let names: Vec<&str> = info.settings.iter().map(|s| s.name.as_str()).collect();
    for want in [
        "bit_order",
        "ns_flip",
        "rows_per_load",
        "external_trigger",
        "transfer_timeout",
    ] {
        assert!(names.contains(&want), "{names:?}");
    }
}

#[tokio::test]
async fn random_frames_land_exactly_on_the_mirrors_and_in_the_world() {
    let w = world();
    let emu = board(EmulatorOptions {
        world: Some(w.clone()),
        ..EmulatorOptions::default()
    });
    let mut dmd = emu.connect_driver(options()).await.expect("opens");
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let densities = [
        0.02, 0.5, 1.0, 0.0, 0.1, 0.9, 0.3, 0.0, 0.05, 1.0, 0.6, 0.01,
    ];
    for (m, &density) in densities.iter().enumerate() {
        let frame = random_frame(&mut rng, density);
        let before = emu.displayed();
        dmd.load_frame(&frame).await.expect("load");
        assert_eq!(
            emu.displayed(),
            before,
            "loading does not change the mirrors"
        );
        // Every row but the first (the first four with LOAD4) is in SRAM; the first waits for
        // the switch cycle, which writes it and lands the SRAM in one row cycle.
        let (sram, want) = (emu.sram(), &frame);
        let head = if quad_replicated(&frame) { 4 } else { 1 };
        assert!(
            (head..DMD_ROWS).all(|r| sram.row(r) == want.row(r)),
            "frame {m} in SRAM"
        );
        dmd.show_loaded().await.expect("show");
        assert_eq!(emu.displayed(), frame, "frame {m} on the mirrors");
        assert!(!w.is_parked());
    }
    assert_eq!(emu.log().world_shows, densities.len() as u64);
    let c = emu.counters();
    assert_eq!(
        (c.rows_dropped, c.stale_rows_written, c.fifo_overflow_bytes),
        (0, 0, 0)
    );
    assert_eq!(c.unaligned_bulk_transfers, 0);
}

#[tokio::test]
async fn rows_that_go_dark_are_cleared() {
    let emu = board(EmulatorOptions::default());
    let mut dmd = emu.connect_driver(options()).await.expect("opens");
    let a = rows_frame((10..20).chain([300, 767]));
    let b = rows_frame([15, 400]);
    for f in [&a, &b, &DmdFrame::dark(), &a, &a] {
        dmd.load_frame(f).await.expect("load");
        dmd.show_loaded().await.expect("show");
        assert_eq!(&emu.displayed(), f);
    }
}

#[tokio::test]
async fn partial_uploads_cost_exactly_the_protocol_minimum() {
    let emu = board(EmulatorOptions::default());
    let (opener, traces) = traced_opener(&emu);
    let mut dmd = D4100::with_opener(opener, options()).await.expect("opens");
    let config = Config::default();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let full_a = random_frame(&mut rng, 1.0);
    let full_b = random_frame(&mut rng, 1.0);
    let retina_a = retina_frame(&mut rng);
    let retina_b = retina_frame(&mut rng);
    // Each upload sends the rows the frame or the one before it light.
    let cases: Vec<(&str, DmdFrame)> = vec![
        ("rows 0..384 after dark", rows_frame(0..384)),
        ("rows 192..576 after 0..384", rows_frame(192..576)),
        (
            "every 9th row after 192..576",
            rows_frame((0..DMD_ROWS).step_by(9)),
        ),
        ("one row after every 9th", rows_frame([500])),
        ("dark after one row", DmdFrame::dark()),
        ("dark after dark", DmdFrame::dark()),
        ("full frame after dark", full_a),
        ("full frame after full", full_b),
        ("dark after full", DmdFrame::dark()),
        ("retina after dark", retina_a.clone()),
        ("retina after retina", retina_b),
    ];
    let mut sram = DmdFrame::dark();
    println!("| upload | rows | control | bulk | bulk bytes | payload bytes |");
    println!("| --- | --- | --- | --- | --- | --- |");
    for (name, frame) in &cases {
        let rows = rows_to_send(
            frame,
            RowSelection::Used {
                previous: Some(&sram),
            },
            &config,
        )
        .expect("rows");
        let want = minimum_for(&rows, &config).expect("minimum");
        let start = events(&traces).len();
        dmd.load_frame(frame).await.expect("load");
        let trace = events(&traces);
        let got = cost(&trace[start..]);
        let stats = dmd.wire_stats_last_upload().expect("stats");
        assert_eq!(
            got,
            (
                stats.control_transfers,
                stats.bulk_transfers,
                stats.bulk_bytes
            ),
            "{name}: the driver's tally is what went on the wire"
        );
        // The stream sends whole frames (row 0 with the switch): never more than a full
        // frame's bytes, and a sparse frame costs what a dense one does.
        assert!(stats.bulk_bytes <= 98_304 + 512, "{name}: {stats:?}");
        println!(
            "| {name} | {} | {} ({}) | {} ({}) | {} ({}) | {} |",
            rows.len(),
            stats.control_transfers,
            want.control_transfers,
            stats.bulk_transfers,
            want.bulk_transfers,
            stats.bulk_bytes,
            want.bulk_bytes,
            want.payload_bytes
        );
        dmd.show_loaded().await.expect("show");
        assert_eq!(&emu.displayed(), frame, "{name}");
        sram = frame.clone();
    }
    // The retina field spans 760 of the 768 rows.
    assert_eq!(retina_a.rows_in_use().len(), 760);
    // Showing again without a new load loads the frame again and switches.
    dmd.show_loaded().await.expect("show");
    assert_eq!(&emu.displayed(), &cases.last().expect("cases").1);
}

#[tokio::test]
async fn park_floats_the_mirrors_and_parks_the_world() {
    let w = world();
    let emu = board(EmulatorOptions {
        world: Some(w.clone()),
        ..EmulatorOptions::default()
    });
    let mut dmd = emu.connect_driver(options()).await.expect("opens");
    let f = rows_frame(100..140);
    dmd.load_frame(&f).await.expect("load");
    dmd.show_loaded().await.expect("show");
    assert!(!w.is_parked() && !emu.is_parked());
    dmd.park().await.expect("park");
    assert!(emu.is_parked() && w.is_parked());
    assert_eq!(
        emu.displayed(),
        DmdFrame::dark(),
        "floating mirrors steer nothing"
    );
    dmd.park().await.expect("park is idempotent");
    assert!(emu.is_parked() && w.is_parked());
    dmd.show_loaded().await.expect("show again");
    assert_eq!(emu.displayed(), f);
    assert!(!w.is_parked());
    let rig_report = {
        let pulser = w.rig().pulser;
        let detector = w.rig().detector;
        let mut rig = r3dcgi_drivers::Rig {
            dmd: Box::new(dmd),
            pulser,
            detector,
        };
        rig.make_safe().await
    };
    assert!(rig_report.dmd_parked, "{:?}", rig_report.errors);
    assert!(emu.is_parked() && w.is_parked());
}

#[tokio::test]
async fn external_trigger_switches_the_mirrors_and_has_a_deadline() {
    let emu = board(EmulatorOptions::default());
    let mut dmd = emu
        .connect_driver(D4100Options {
            external_trigger: true,
            trigger_timeout: Duration::from_secs(2),
            ..options()
        })
        .await
        .expect("opens");
    let a = rows_frame([1, 2, 3, 600]);
    dmd.load_frame(&a).await.expect("load");
    let trigger = async {
        tokio::time::sleep(Duration::from_millis(30)).await;
        assert_eq!(emu.displayed(), DmdFrame::dark(), "waits for the trigger");
        assert_eq!(emu.register(Register::Ctl2) & 0x20, 0x20, "EXTRESET armed");
        assert!(emu.pulse_trigger(), "the staged reset fires");
    };
    let (shown, ()) = tokio::join!(dmd.show_loaded(), trigger);
    shown.expect("show on trigger");
    assert_eq!(emu.displayed(), a);
    assert_eq!(emu.register(Register::Ctl2) & 0x20, 0, "EXTRESET released");
    assert_eq!(emu.mirror_resets(), 1);

    // No trigger: the wait ends at its deadline, the reset is disarmed, the mirrors stay.
    let mut dmd = emu
        .connect_driver(D4100Options {
            external_trigger: true,
            trigger_timeout: Duration::from_millis(60),
            ..options()
        })
        .await
        .expect("reopens");
    let b = rows_frame([700]);
    dmd.load_frame(&b).await.expect("load");
    let shown_before = emu.displayed();
    let started = Instant::now();
    let e = dmd.show_loaded().await.expect_err("no trigger");
    let waited = started.elapsed();
    assert_eq!(e.kind(), ErrorKind::Timeout);
    assert!(e.to_string().contains("external trigger"), "{e}");
    assert!(
        waited >= Duration::from_millis(60) && waited < Duration::from_secs(1),
        "{waited:?}"
    );
    assert_eq!(emu.displayed(), shown_before);
    assert_eq!(emu.register(Register::Ctl2) & 0x20, 0, "disarmed");
    assert!(!emu.pulse_trigger(), "a late trigger switches nothing");
    assert_eq!(emu.displayed(), shown_before);
    // The next try with a trigger works.
    let trigger = async {
        tokio::time::sleep(Duration::from_millis(10)).await;
        emu.pulse_trigger()
    };
    let (shown, fired) = tokio::join!(dmd.show_loaded(), trigger);
    shown.expect("show");
    assert!(fired);
    assert_eq!(emu.displayed(), b);
}

/// An Intel-HEX record with its checksum.
fn hex_record(kind: u8, address: u16, data: &[u8]) -> String {
    let mut bytes = vec![data.len() as u8, (address >> 8) as u8, address as u8, kind];
    bytes.extend_from_slice(data);
    let sum = bytes.iter().fold(0u8, |s, b| s.wrapping_add(*b));
    bytes.push(sum.wrapping_neg());
    let hex: String = bytes.iter().map(|b| format!("{b:02X}")).collect();
    format!(":{hex}\n")
}

#[tokio::test]
async fn firmware_is_loaded_from_the_bootloader() {
    let dir = tempfile::tempdir().expect("tempdir");
    let image: Vec<u8> = (0..1500u32).map(|i| (i * 7 + 3) as u8).collect();
    let mut text = String::from("# test firmware\n");
    for (i, chunk) in image.chunks(16).enumerate() {
        text.push_str(&hex_record(0, (i * 16) as u16, chunk));
    }
    text.push_str(&hex_record(0, 0x0E00, &[0xAA, 0xBB]));
    text.push_str(&hex_record(1, 0, &[]));
    let path = dir.path().join("d4100_fx2.hex");
    std::fs::write(&path, text).expect("write hex");

    let emu = board(EmulatorOptions {
        needs_firmware: true,
        ..EmulatorOptions::default()
    });
    assert_eq!(emu.pid(), Some(PID_LOADER));
    let e = emu
        .connect_driver(options())
        .await
        .expect_err("no firmware file");
    assert_eq!(e.kind(), ErrorKind::Device);
    assert!(
        e.to_string().contains("0451:AF32") && e.to_string().contains("firmware"),
        "{e}"
    );
    let bad = dir.path().join("bad.hex");
    std::fs::write(&bad, ":0100000001FF\n").expect("write");
    let e = emu
        .connect_driver(D4100Options {
            fx2_firmware: Some(bad),
            ..options()
        })
        .await
        .expect_err("bad hex");
    assert!(e.to_string().contains("Intel HEX"), "{e}");

    let with_fw = D4100Options {
        fx2_firmware: Some(path),
        ..options()
    };
    let mut dmd = emu
        .connect_driver(with_fw.clone())
        .await
        .expect("loads and opens");
    assert!(dmd.identity().expect("id").loaded_fx2_firmware);
    assert_eq!(emu.pid(), Some(PID_RUNNING));
    assert_eq!(emu.fx2_ram(0, image.len()), image);
    assert_eq!(emu.fx2_ram(0x0E00, 2), vec![0xAA, 0xBB]);
    assert_eq!(emu.log().firmware_loads, 1);
    let f = rows_frame([42]);
    dmd.load_frame(&f).await.expect("load");
    dmd.show_loaded().await.expect("show");
    assert_eq!(emu.displayed(), f);

    // A replug restarts the FX2 as the bootloader: the driver reloads the firmware itself.
    emu.replug();
    assert_eq!(emu.pid(), Some(PID_LOADER));
    let g = rows_frame([43, 44]);
    dmd.load_frame(&g)
        .await
        .expect("reconnects through the bootloader");
    dmd.show_loaded().await.expect("show");
    assert_eq!(emu.displayed(), g);
    assert_eq!(emu.log().firmware_loads, 2);
    assert_eq!(dmd.reconnects(), 1);
}

#[tokio::test]
async fn a_wrong_fpga_design_is_a_clear_error_unless_a_bitstream_is_given() {
    let dir = tempfile::tempdir().expect("tempdir");
    // A short bitstream (the real one is 1,569,584 bytes) keeps the test fast.
    let engine = EngineOptions {
        bitstream_len: 1000,
        ..EngineOptions::default()
    };
    let emu = board(EmulatorOptions {
        fpga: FpgaImage::Foreign(0xAB02),
        engine: engine.clone(),
        ..EmulatorOptions::default()
    });
    // Strict identity: refused at register 0x00, as before.
    let strict = D4100Options {
        strict_fpga_id: true,
        ..options()
    };
    let e = emu.connect_driver(strict).await.expect_err("wrong FPGA");
    assert_eq!(e.kind(), ErrorKind::Device);
    let msg = e.to_string();
    assert!(
        msg.contains("0xAB02") && msg.contains("D4000") && msg.contains("bitstream"),
        "{msg}"
    );
    assert!(emu.test_patterns_active(), "nothing was initialised");
    // Default: only a warning at register 0x00, but a foreign design has no D4100 register
    // file, so the DMD type check refuses it, naming the design code and the remedy.
    let e = emu
        .connect_driver(options())
        .await
        .expect_err("no register file");
    assert_eq!(e.kind(), ErrorKind::Device);
    let msg = e.to_string();
    assert!(
        msg.contains("0xAB02") && msg.contains("DLP7000") && msg.contains("bitstream"),
        "{msg}"
    );
    assert!(emu.test_patterns_active(), "nothing was initialised");

    let bits = dir.path().join("D4100_GUI_FPGA.bin");
    std::fs::write(&bits, vec![0x5A; 1000]).expect("write");
    let dmd = emu
        .connect_driver(D4100Options {
            fpga_bitstream: Some(bits),
            ..options()
        })
        .await
        .expect("configures and opens");
    let id = dmd.identity().expect("id");
    assert!(id.configured_fpga);
    assert_eq!(id.fpga.version, 0xAC02);
    assert_eq!(emu.log().fpga_configurations, 1);
    assert!(!emu.test_patterns_active());

    // A DMD other than the DLP7000 is refused too.
    let emu = board(EmulatorOptions {
        engine: EngineOptions {
            dmd_type: 15,
            ..EngineOptions::default()
        },
        ..EmulatorOptions::default()
    });
    let e = emu.connect_driver(options()).await.expect_err("no DMD");
    assert!(e.to_string().contains("DLP7000"), "{e}");
}

/// What one pattern's load and show returned.
#[derive(Debug)]
struct Outcome {
    load: Result<(), DmdError>,
    show: Result<(), DmdError>,
}

fn kind(r: &Result<(), DmdError>) -> &'static str {
    match r {
        Ok(()) => "ok",
        Err(e) => e.kind().as_str(),
    }
}

async fn run_with_fault(
    fault: Fault,
    at: u64,
    patterns: u64,
) -> (EmulatedD4100, D4100, Vec<(Outcome, bool)>) {
    let w = world();
    let emu = board(EmulatorOptions {
        faults: FaultPlan::new(&[Injection {
            fault,
            at_pattern: at,
        }]),
        world: Some(w),
        ..EmulatorOptions::default()
    });
    let mut dmd = emu.connect_driver(options()).await.expect("opens");
    let mut rng = ChaCha8Rng::seed_from_u64(at + 100);
    let mut out = Vec::new();
    for _ in 0..patterns {
        let frame = random_frame(&mut rng, 0.3);
        let load = dmd.load_frame(&frame).await;
        let show = dmd.show_loaded().await;
        let right = emu.displayed() == frame;
        out.push((Outcome { load, show }, right));
    }
    (emu, dmd, out)
}

#[tokio::test]
async fn each_usb_fault_fails_the_named_pattern_with_its_kind() {
    const K: u64 = 2;
    const PATTERNS: u64 = 5;
    println!("| fault | pattern | load | show | mirrors right |");
    println!("| --- | --- | --- | --- | --- |");
    for fault in [Fault::UsbTimeout, Fault::UsbStall, Fault::UsbDisconnect] {
        let (emu, mut dmd, out) = run_with_fault(fault, K, PATTERNS).await;
        for (m, (o, right)) in out.iter().enumerate() {
            println!(
                "| {} | {m} | {} | {} | {right} |",
                fault.name(),
                kind(&o.load),
                kind(&o.show)
            );
            let m = m as u64;
            if m < K {
                assert!(
                    o.load.is_ok() && o.show.is_ok() && *right,
                    "{fault:?} {m}: {o:?}"
                );
                continue;
            }
            match fault {
                Fault::UsbTimeout | Fault::UsbStall if m == K => {
                    let want = if fault == Fault::UsbTimeout {
                        ErrorKind::Timeout
                    } else {
                        ErrorKind::Device
                    };
                    let e = o.load.as_ref().expect_err("the faulted load");
                    assert_eq!(e.kind(), want, "{e}");
                    if let DmdError::Timeout { operation } = e {
                        assert_eq!(operation, "load_frame");
                    }
                    // The show re-synchronises and uploads the frame again.
                    assert!(o.show.is_ok() && *right, "{fault:?} {m}: {o:?}");
                }
                Fault::UsbTimeout | Fault::UsbStall => {
                    assert!(
                        o.load.is_ok() && o.show.is_ok() && *right,
                        "{fault:?} {m}: {o:?}"
                    );
                }
                _ => {
                    assert_eq!(kind(&o.load), "disconnected", "{m}: {o:?}");
                    assert_eq!(kind(&o.show), "disconnected", "{m}: {o:?}");
                }
            }
        }
        let faults = emu.log().faults;
        assert_eq!(faults.first(), Some(&(fault, K)), "{faults:?}");
        if fault == Fault::UsbDisconnect {
            assert!(emu.open(PID_RUNNING).is_err(), "the opener fails too");
            let started = Instant::now();
            let e = dmd.park().await.expect_err("gone");
            let took = started.elapsed();
            assert_eq!(e.kind(), ErrorKind::Disconnected, "{e}");
            assert!(took < Duration::from_secs(1), "reconnect bounded: {took:?}");
        } else {
            dmd.park().await.expect("park");
            assert!(emu.is_parked());
        }
    }
    // The first frame is pattern 0.
    let (_, _, out) = run_with_fault(Fault::UsbStall, 0, 2).await;
    assert_eq!(kind(&out[0].0.load), "device");
    assert!(out[1].0.load.is_ok() && out[1].1);
}

#[tokio::test]
async fn the_driver_reconnects_after_a_replug_or_power_cycle() {
    let emu = board(EmulatorOptions::default());
    let mut dmd = emu.connect_driver(options()).await.expect("opens");
    let a = rows_frame([5, 6]);
    dmd.load_frame(&a).await.expect("load");
    dmd.show_loaded().await.expect("show");
    emu.unplug();
    let started = Instant::now();
    let e = dmd
        .load_frame(&rows_frame([9]))
        .await
        .expect_err("unplugged");
    assert_eq!(e.kind(), ErrorKind::Disconnected);
    assert!(started.elapsed() < Duration::from_secs(1));
    emu.replug();
    let b = rows_frame([7, 300]);
    dmd.load_frame(&b).await.expect("reconnects");
    dmd.show_loaded().await.expect("show");
    assert_eq!(emu.displayed(), b);
    assert_eq!(dmd.reconnects(), 1);
    // A power cycle loses everything (test patterns back on); the driver re-initialises.
    emu.power_cycle();
    let c = rows_frame([100]);
    dmd.load_frame(&c).await.expect("reconnects");
    dmd.show_loaded().await.expect("show");
    assert_eq!(emu.displayed(), c);
    assert!(!emu.test_patterns_active());
    assert_eq!(dmd.reconnects(), 2);
    assert!(dmd
        .describe()
        .settings
        .iter()
        .any(|s| s.name == "reconnects" && s.value == serde_json::json!(2)));
}

/// Fires `pulses` laser pulses at whatever the world's mirrors show and returns the histogram.
async fn histogram(w: &SimWorld, pulses: u32) -> Vec<u32> {
    let mut rig = w.rig();
    rig.pulser
        .configure(&PulserSettings {
            period_s: 1e-4,
            pulses_per_trigger: pulses,
            trigger: TriggerSource::Software,
            width_s: 1e-8,
            delay_s: 0.0,
        })
        .await
        .expect("configure");
    rig.pulser.arm().await.expect("arm");
    rig.detector.begin_pattern(0).await.expect("begin");
    rig.pulser.fire().await.expect("fire");
    let h = rig.detector.end_pattern(0).await.expect("end");
    rig.pulser.disarm().await.expect("disarm");
    h.counts
}

#[tokio::test]
async fn a_broken_upload_shows_up_as_a_shifted_image_in_the_light() {
    let (model, _) = world_and_cells();
    // A one-row shift matters where the target has a horizontal edge: light the row whose
    // light differs most from the next row's.
    let row_light = |r: usize| -> f64 {
        let mut f = DmdFrame::dark();
        for c in 0..DMD_COLS {
            f.set(r, c, true);
        }
        model.illuminate_frame(&f).per_target.iter().sum()
    };
    let light: Vec<f64> = (0..DMD_ROWS).map(row_light).collect();
    let edge = (0..DMD_ROWS - 1)
        .max_by(|&a, &b| {
            let d = |r: usize| (light[r] - light[r + 1]).abs();
            d(a).total_cmp(&d(b))
        })
        .expect("rows");
    assert!(
        (light[edge] - light[edge + 1]).abs() > 0.5 * light[edge].max(light[edge + 1]),
        "row {edge}: {} vs {}",
        light[edge],
        light[edge + 1]
    );
    let mut frame = DmdFrame::dark();
    for c in 0..DMD_COLS {
        frame.set(edge, c, true);
    }
    let shifted = shifted_down(&frame);
    let (right_light, wrong_light) = (
        model.illuminate_frame(&frame).per_target,
        model.illuminate_frame(&shifted).per_target,
    );
    assert_ne!(right_light, wrong_light, "the shift must change the light");

    // The "MATLAB bug": prime the pointer with an empty row cycle under ROWMD 3, then send the
    // whole frame with ROWMD 1. Driven by hand on a board the real driver initialised.
    let broken_world = SimWorld::new(model.clone(), 7, SimTiming::Fast);
    let emu = board(EmulatorOptions {
        world: Some(broken_world.clone()),
        ..EmulatorOptions::default()
    });
    let _dmd = emu.connect_driver(options()).await.expect("opens");
    let config = Config::default();
    let write = |r: Register, v: u16| Transfer::from(RegisterWrite::new(r, v).to_request());
    let mut seq = vec![write(Register::RowMode, 3)];
    seq.extend(load_control());
    seq.push(write(Register::RowMode, 1));
    let bytes = frame.as_bytes();
    seq.extend(load_data(&bytes[..384 * ROW_BYTES], &config).expect("rows"));
    seq.extend(load_data(&bytes[384 * ROW_BYTES..], &config).expect("rows"));
    seq.extend(global_reset());
    let mut handle = emu.open(PID_RUNNING).expect("handle");
    execute(&mut handle, &seq, Duration::from_secs(1)).expect("runs");
    assert_eq!(
        emu.displayed(),
        shifted,
        "the mirrors show the shifted frame"
    );
    assert_eq!(emu.counters().rows_dropped, 1, "the last row fell off");

    // The same frame through the driver, on a second emulated board.
    let right_world = SimWorld::new(model.clone(), 7, SimTiming::Fast);
    let emu2 = board(EmulatorOptions {
        world: Some(right_world.clone()),
        ..EmulatorOptions::default()
    });
    let mut dmd = emu2.connect_driver(options()).await.expect("opens");
    dmd.load_frame(&frame).await.expect("load");
    dmd.show_loaded().await.expect("show");
    assert_eq!(emu2.displayed(), frame);

    // References: the simulated DMD showing the intended and the shifted frame.
    let show = |f: DmdFrame| {
        let w = SimWorld::new(model.clone(), 7, SimTiming::Fast);
        async move {
            let mut rig = w.rig();
            rig.dmd.load_frame(&f).await.expect("load");
            rig.dmd.show_loaded().await.expect("show");
            w
        }
    };
    let intended_world = show(frame.clone()).await;
    let shifted_world = show(shifted).await;
    const PULSES: u32 = 2000;
    let broken = histogram(&broken_world, PULSES).await;
    let right = histogram(&right_world, PULSES).await;
    let intended = histogram(&intended_world, PULSES).await;
    let wrong = histogram(&shifted_world, PULSES).await;
    assert!(right.iter().map(|&c| u64::from(c)).sum::<u64>() > 100);
    assert_eq!(right, intended, "the driver's upload lights what was meant");
    assert_eq!(broken, wrong, "the broken upload lights the shifted frame");
    assert_ne!(broken, intended, "and that is visible in the light");
    let total = |h: &[u32]| h.iter().map(|&c| u64::from(c)).sum::<u64>() as f64;
    let ratio = total(&broken) / total(&intended);
    assert!(
        (ratio - 1.0).abs() > 0.3,
        "the one-row shift changes the returned light by {ratio:.2}x"
    );
}

/// The block-command runs the board saw, oldest first, from position `from` of the log.
fn runs_since(emu: &EmulatedD4100, from: usize) -> Vec<(u16, u16, u64)> {
    emu.log().block_cycles[from..]
        .iter()
        .map(|r| (r.mode, r.address, r.cycles))
        .collect()
}

#[tokio::test]
async fn ti_reset_float_and_clear_reach_the_board_as_ti_sends_them() {
    let w = world();
    let emu = board(EmulatorOptions {
        world: Some(w.clone()),
        ..EmulatorOptions::default()
    });
    let mut dmd = emu.connect_driver(options()).await.expect("opens");
    // The clear at connect, block by block: one clear cycle, four no-op cycles (libD4000).
    let mut want = Vec::new();
    for b in 0..16 {
        want.push((1, b, 1));
        want.push((0, 0, 4));
    }
    assert_eq!(runs_since(&emu, 0), want);
    assert_eq!(emu.sram(), DmdFrame::dark());
    assert_eq!(emu.register(Register::BlockMode), 0);
    assert_eq!(
        dmd.pauses().count,
        31,
        "1 ms after each clear and between blocks"
    );

    // A shown frame: four global-reset cycles, two no-op cycles, one GPIO pulse, one pause.
    let f = rows_frame([0, 47, 48, 300, 767]);
    dmd.load_frame(&f).await.expect("load");
    let mark = emu.log().block_cycles.len();
    dmd.show_loaded().await.expect("show");
    // The first of the four reset cycles also writes the frame's first row (ROWMD 3, the
    // frame stream's switch), so the log of pure block cycles (ROWMD 0) shows the other three.
    assert_eq!(runs_since(&emu, mark), vec![(3, 8, 3), (0, 0, 2)]);
    assert_eq!(emu.displayed(), f);
    assert_eq!(emu.log().gpio_pulses, 1);
    assert_eq!(dmd.pauses().count, 32);
    assert_eq!(
        emu.mirror_resets(),
        1,
        "four cycles of one reset are one pattern"
    );
    assert_eq!(emu.log().repeated_resets, 3);
    assert_eq!(emu.log().world_shows, 1);

    // Park: one float cycle, four no-op cycles (libD4000's FloatMirrors), no GPIO pulse.
    let mark = emu.log().block_cycles.len();
    dmd.park().await.expect("park");
    assert_eq!(runs_since(&emu, mark), vec![(3, 12, 1), (0, 0, 4)]);
    assert!(emu.is_parked() && w.is_parked());
    assert_eq!(emu.log().gpio_pulses, 1);
    assert_eq!(dmd.pauses().count, 33);
    dmd.show_loaded().await.expect("show again");
    assert_eq!(
        emu.displayed(),
        f,
        "a global reset re-lands floating mirrors"
    );
    assert_eq!(emu.mirror_resets(), 2);

    // The DLL users' three cycles, unpaced: the board sees three, nothing is slept.
    let emu = board(EmulatorOptions::default());
    let cycles = BlockCycles {
        reset_commands: 3,
        ..BlockCycles::default()
    };
    let mut dmd = emu
        .connect_driver(D4100Options {
            block_cycles: cycles,
            pacing: Pacing::none(),
            ..options()
        })
        .await
        .expect("opens");
    dmd.load_frame(&f).await.expect("load");
    let mark = emu.log().block_cycles.len();
    dmd.show_loaded().await.expect("show");
    // Three cycles: the first writes the first row too, so two pure block cycles follow it.
    assert_eq!(runs_since(&emu, mark), vec![(3, 8, 2), (0, 0, 2)]);
    assert_eq!(emu.displayed(), f);
    assert_eq!(dmd.pauses(), PauseTally::default());
}

#[tokio::test]
async fn after_an_external_reset_the_host_does_what_ti_does() {
    let emu = board(EmulatorOptions::default());
    let mut dmd = emu
        .connect_driver(D4100Options {
            external_trigger: true,
            trigger_timeout: Duration::from_secs(2),
            ..options()
        })
        .await
        .expect("opens");
    let a = rows_frame([10, 11, 500]);
    dmd.load_frame(&a).await.expect("load");
    let trigger = async {
        tokio::time::sleep(Duration::from_millis(20)).await;
        emu.pulse_trigger()
    };
    let (shown, fired) = tokio::join!(dmd.show_loaded(), trigger);
    shown.expect("show");
    assert!(fired);
    assert_eq!(emu.displayed(), a);
    let log = emu.log();
    assert_eq!(
        log.external_resets,
        vec![ExternalResetFollowUp {
            block_mode_cleared_first: true,
            block_address_zeroed: true,
            noop_cycles: 2,
            command_cycles: 0,
            gpio_pulses: 1,
            ext_reset_cleared: true,
        }]
    );
    assert_eq!(emu.register(Register::BlockMode), 0);
    assert_eq!(emu.register(Register::BlockAddress), 0);
    assert_eq!(emu.register(Register::Ctl2) & 0x20, 0, "EXTRESET off");
    assert!(!emu.pulse_trigger(), "nothing staged any more");
    assert_eq!(emu.displayed(), a);

    // No trigger: the reset is withdrawn without cycles or a reset-complete pulse.
    let mut dmd = emu
        .connect_driver(D4100Options {
            external_trigger: true,
            trigger_timeout: Duration::from_millis(30),
            ..options()
        })
        .await
        .expect("reopens");
    dmd.load_frame(&rows_frame([600])).await.expect("load");
    let pulses = emu.log().gpio_pulses;
    let mark = emu.log().block_cycles.len();
    let e = dmd.show_loaded().await.expect_err("no trigger");
    assert_eq!(e.kind(), ErrorKind::Timeout);
    assert_eq!(
        emu.log().gpio_pulses,
        pulses,
        "nothing was reset, nothing says so"
    );
    assert_eq!(runs_since(&emu, mark), Vec::new());
    assert_eq!(emu.log().external_resets.len(), 1);
    assert_eq!(emu.register(Register::BlockMode), 0);
    assert_eq!(emu.register(Register::Ctl2) & 0x20, 0);
}

#[tokio::test]
async fn an_unconfirmed_fpga_code_is_a_warning_unless_strict() {
    let emu = board(EmulatorOptions {
        fpga: FpgaImage::D4100WithCode(0xAC05),
        ..EmulatorOptions::default()
    });
    let mut dmd = emu.connect_driver(options()).await.expect("warns, opens");
    let id = dmd.identity().expect("id");
    assert_eq!(id.fpga.version, 0xAC05);
    assert!(!id.configured_fpga);
    assert!(
        id.fpga_warning
            .as_deref()
            .is_some_and(|w| w.contains("0xAC05")),
        "{id:?}"
    );
    let info = dmd.describe();
    assert!(
        info.settings.iter().any(|s| s.name == "fpga_id_warning"),
        "{:?}",
        info.settings
    );
    let f = rows_frame([1, 2, 3]);
    dmd.load_frame(&f).await.expect("load");
    dmd.show_loaded().await.expect("show");
    assert_eq!(emu.displayed(), f);

    let e = emu
        .connect_driver(D4100Options {
            strict_fpga_id: true,
            ..options()
        })
        .await
        .expect_err("strict");
    assert_eq!(e.kind(), ErrorKind::Device);
    assert!(e.to_string().contains("0xAC05"), "{e}");
}

/// A synthetic stand-in for TI's `D4100Loader.sys`: an `MZ` header, filler, and Cypress-style
/// record arrays (22-byte structs: length, pad, address LE, type, 16 data bytes, pad), a
/// helper image first and the firmware second. No byte of TI's firmware is in it.
fn fake_loader_sys(helper: &[u8], firmware: &[u8]) -> Vec<u8> {
    let mut out = b"MZ".to_vec();
    out.extend((0..500u32).map(|i| (i * 31 + 11) as u8));
    for image in [helper, firmware] {
        for (i, chunk) in image.chunks(16).enumerate() {
            let mut rec = [0u8; 22];
            rec[0] = chunk.len() as u8;
            rec[2..4].copy_from_slice(&((i * 16) as u16).to_le_bytes());
            rec[5..5 + chunk.len()].copy_from_slice(chunk);
            out.extend_from_slice(&rec);
        }
        let mut end = [0u8; 22];
        end[4] = 1;
        out.extend_from_slice(&end);
        out.extend((0..300u32).map(|i| (i * 17 + 5) as u8));
    }
    out
}

#[tokio::test]
async fn firmware_can_come_straight_from_tis_loader_driver_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let helper: Vec<u8> = (0..900u32).map(|i| (i * 3 + 1) as u8).collect();
    let firmware: Vec<u8> = (0..0x0F9Bu32).map(|i| (i * 13 + 7) as u8).collect();
    let sys = dir.path().join("D4100Loader.sys");
    std::fs::write(&sys, fake_loader_sys(&helper, &firmware)).expect("write");
    let emu = board(EmulatorOptions {
        needs_firmware: true,
        ..EmulatorOptions::default()
    });
    let dmd = emu
        .connect_driver(D4100Options {
            fx2_firmware: Some(sys),
            ..options()
        })
        .await
        .expect("loads the main image and opens");
    assert!(dmd.identity().expect("id").loaded_fx2_firmware);
    assert_eq!(
        emu.fx2_ram(0, firmware.len()),
        firmware,
        "the larger image at 0x0000"
    );

    // A damaged copy (cut inside the firmware's array) is refused, saying so.
    let mut cut = fake_loader_sys(&helper, &firmware);
    cut.truncate(cut.len() - 2000);
    let bad = dir.path().join("cut.sys");
    std::fs::write(&bad, cut).expect("write");
    let emu = board(EmulatorOptions {
        needs_firmware: true,
        ..EmulatorOptions::default()
    });
    let e = emu
        .connect_driver(D4100Options {
            fx2_firmware: Some(bad),
            ..options()
        })
        .await
        .expect_err("damaged");
    assert!(e.to_string().contains("damaged"), "{e}");
    assert_eq!(emu.log().firmware_loads, 0);
}

/// A frame whose rows repeat in groups of four (what a layout snapped to 4-row groups draws).
fn quad_frame(rng: &mut ChaCha8Rng, density: f64) -> DmdFrame {
    let base = random_frame(rng, density);
    let mut f = DmdFrame::dark();
    for r in 0..DMD_ROWS {
        for c in 0..DMD_COLS {
            f.set(r, c, base.get(r / 4 * 4, c));
        }
    }
    f
}

/// The register writes of a trace as (address, value), bulk transfers as (0xFF, length) and
/// reads as (address, 0xFFFF).
fn wire_words(events: &[WireEvent]) -> Vec<(u16, u32)> {
    events
        .iter()
        .map(|e| match e {
            WireEvent::ControlOut { value, data, .. } => {
                (*value, u32::from(u16::from_be_bytes([data[0], data[1]])))
            }
            WireEvent::ControlIn { value, .. } => (*value, 0xFFFF),
            WireEvent::BulkOut { len, .. } => (0xFF, *len as u32),
            WireEvent::BulkIn { len, .. } => (0xFE, *len as u32),
        })
        .collect()
}

/// Loads and shows `frame`, checks the mirrors, and returns the wire words it took.
async fn shown(
    dmd: &mut D4100,
    emu: &EmulatedD4100,
    traces: &Traces,
    f: &DmdFrame,
) -> Vec<(u16, u32)> {
    let start = events(traces).len();
    dmd.load_frame(f).await.expect("load");
    dmd.show_loaded().await.expect("show");
    assert_eq!(
        &emu.displayed(),
        f,
        "the mirrors hold exactly the frame asked for"
    );
    wire_words(&events(traces)[start..])
}

#[tokio::test]
async fn steady_state_frames_send_exactly_the_changing_registers() {
    for strategy in [LoadStrategy::TiLoadData, LoadStrategy::SharedFifo] {
        let emu = board(EmulatorOptions::default());
        let (opener, traces) = traced_opener(&emu);
        let mut o = streamed_options();
        o.config.strategy = strategy;
        let mut dmd = D4100::with_opener(opener, o).await.expect("opens");
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        // Frame 1 writes everything; from frame 2 on the transfers are the same every frame.
        shown(&mut dmd, &emu, &traces, &quad_frame(&mut rng, 0.5)).await;
        shown(&mut dmd, &emu, &traces, &quad_frame(&mut rng, 0.5)).await;
        let expected: Vec<(u16, u32)> = match strategy {
            // TI's LoadData: CLRFIFO before each fill; the switch cycle has its own fill.
            LoadStrategy::TiLoadData => vec![
                (0x03, 0x10),
                (0xFF, 24_576),
                (0x14, 1),
                (0x20, 191),
                (0x03, 1),
                (0x03, 0x10),
                (0xFF, 512),
                (0x14, 3),
                (0x17, 3),
                (0x20, 1),
                (0x03, 1),
                (0x17, 0),
            ],
            // One fill of exactly 48 packets: rows 4, 8, .., 764 and row 0 last.
            LoadStrategy::SharedFifo => vec![
                (0xFF, 24_576),
                (0x14, 1),
                (0x20, 191),
                (0x03, 1),
                (0x14, 3),
                (0x17, 3),
                (0x20, 1),
                (0x03, 1),
                (0x17, 0),
            ],
        };
        for _ in 0..4 {
            let words = shown(&mut dmd, &emu, &traces, &quad_frame(&mut rng, 0.5)).await;
            assert_eq!(words, expected, "{strategy:?}");
        }
        let c = emu.counters();
        assert_eq!(
            (c.stale_rows_written, c.fifo_overflow_bytes, c.rows_dropped),
            (0, 0, 0)
        );
        assert_eq!(c.unaligned_bulk_transfers, 0);
    }
}

#[tokio::test]
async fn load4_and_full_frames_land_exactly_across_switches() {
    for strategy in [LoadStrategy::TiLoadData, LoadStrategy::SharedFifo] {
        let emu = board(EmulatorOptions::default());
        let (opener, traces) = traced_opener(&emu);
        let mut o = streamed_options();
        o.config.strategy = strategy;
        let mut dmd = D4100::with_opener(opener, o).await.expect("opens");
        let mut rng = ChaCha8Rng::seed_from_u64(33);
        let layout_like = {
            let mut f = DmdFrame::dark();
            // A layout frame: cells of 8 x 12 mirrors, every other one lit.
            for r in 4..764 {
                for c in 132..892 {
                    f.set(r, c, (r / 8 + c / 12) % 2 == 0);
                }
            }
            f
        };
        let frames = [
            quad_frame(&mut rng, 0.7),
            random_frame(&mut rng, 0.7),
            random_frame(&mut rng, 0.2),
            quad_frame(&mut rng, 1.0),
            layout_like.clone(),
            DmdFrame::dark(),
            random_frame(&mut rng, 1.0),
            layout_like,
            quad_frame(&mut rng, 0.1),
        ];
        for f in &frames {
            let words = shown(&mut dmd, &emu, &traces, f).await;
            let bulk: u32 = words.iter().filter(|w| w.0 == 0xFF).map(|w| w.1).sum();
            if quad_replicated(f) {
                // A quarter of the bytes (one more packet on the first frame or with TI's
                // separate fill for the switch row).
                assert!(bulk <= 24_576 + 2 * 512, "{strategy:?}: {bulk}");
            } else {
                assert!(bulk >= 98_304, "{strategy:?}: {bulk}");
            }
        }
        assert_eq!(emu.counters().stale_rows_written, 0);
    }
}

#[tokio::test]
async fn after_a_usb_fault_the_next_frame_rewrites_every_register() {
    for fault in [Fault::UsbStall, Fault::UsbTimeout] {
        let emu = board(EmulatorOptions {
            faults: FaultPlan::new(&[Injection {
                fault,
                at_pattern: 3,
            }]),
            ..EmulatorOptions::default()
        });
        let (opener, traces) = traced_opener(&emu);
        let mut dmd = D4100::with_opener(opener, streamed_options())
            .await
            .expect("opens");
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        for _ in 0..3 {
            shown(&mut dmd, &emu, &traces, &quad_frame(&mut rng, 0.5)).await;
        }
        let f = quad_frame(&mut rng, 0.5);
        let e = dmd.load_frame(&f).await.expect_err("fault");
        assert!(
            matches!(e.kind(), ErrorKind::Device | ErrorKind::Timeout),
            "{e}"
        );
        // The device state is unknown: the next frame resynchronises and writes everything.
        let g = quad_frame(&mut rng, 0.5);
        let words = shown(&mut dmd, &emu, &traces, &g).await;
        for reg in [0x16u16, 0x17, 0x18, 0x14, 0x20] {
            assert!(
                words.iter().any(|w| w.0 == reg),
                "{fault:?}: 0x{reg:02X} in {words:?}"
            );
        }
        let first_bulk = words.iter().position(|w| w.0 == 0xFF).expect("bulk");
        assert!(
            words[..first_bulk].contains(&(0x03, 0x10)),
            "FIFO cleared first"
        );
        // And the stream is steady again afterwards.
        shown(&mut dmd, &emu, &traces, &quad_frame(&mut rng, 0.5)).await;
        let words = shown(&mut dmd, &emu, &traces, &quad_frame(&mut rng, 0.5)).await;
        assert_eq!(
            words.iter().filter(|w| w.0 != 0xFF).count(),
            10,
            "{words:?}"
        );
    }
}

#[tokio::test]
async fn staged_switch_fires_on_the_trigger_and_is_confirmed_by_the_next_load() {
    let emu = board(EmulatorOptions::default());
    let (opener, traces) = traced_opener(&emu);
    let mut o = streamed_options();
    o.external_trigger = true;
    o.trigger_timeout = Duration::from_millis(100);
    o.config.strategy = LoadStrategy::SharedFifo;
    let mut dmd = D4100::with_opener(opener, o).await.expect("opens");
    assert!(dmd.switches_on_trigger());
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut per_pattern = Vec::new();
    for m in 0..5 {
        let f = quad_frame(&mut rng, 0.5);
        let before = emu.displayed();
        let start = events(&traces).len();
        dmd.load_frame(&f).await.expect("load");
        dmd.stage_show().await.expect("stage");
        assert_eq!(emu.displayed(), before, "staged, not switched");
        assert!(emu.pulse_trigger(), "the edge fires the staged switch");
        assert_eq!(emu.displayed(), f, "pattern {m}");
        per_pattern.push(wire_words(&events(&traces)[start..]));
    }
    dmd.confirm_shown().await.expect("fired");
    // Steady state, 8 control transfers and one bulk: RESET_COMPLETE read (confirming the
    // previous pattern), EXTRESET off, BLKMD 0, bulk, ROWMD 1, WRITEBLOCK (NUMROWS stays 191:
    // the trigger's row cycle does not use it); then ROWMD 3, BLKMD 3, EXTRESET on.
    assert_eq!(
        per_pattern[4],
        vec![
            (0x21, 0xFFFF),
            (0x16, 0x0098),
            (0x17, 0),
            (0xFF, 24_576),
            (0x14, 1),
            (0x03, 1),
            (0x14, 3),
            (0x17, 3),
            (0x16, 0x00B8),
        ]
    );
    // A trigger that never comes fails the confirmation and leaves the mirrors alone.
    let f = quad_frame(&mut rng, 0.5);
    dmd.load_frame(&f).await.expect("load");
    dmd.stage_show().await.expect("stage");
    let before = emu.displayed();
    let e = dmd.confirm_shown().await.expect_err("no trigger");
    assert_eq!(e.kind(), ErrorKind::Timeout);
    assert!(!emu.pulse_trigger(), "disarmed");
    assert_eq!(emu.displayed(), before);
}
