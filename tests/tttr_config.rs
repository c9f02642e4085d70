//! A TTTR detector selected in the daemon's config: `[devices.detector]` with `kind = "tttr"`
//! (or a `tttr:` selector) and the stream options as keys, opened by the hardware backend's
//! device manager and measured through its proxies, here from a real PTU file (a HydraHarp
//! image scan: marker 4 starts a line, marker 8 ends it).

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

mod common;

use common::{bernoulli_plan, emulated_d4100, pentagram_world, wait_for_devices};
use r3dcgi::acquire::{acquire, RunStatus};
use r3dcgi::daemon::config::{Config, DetectorSource};
use r3dcgi::daemon::hardware::{DeviceStatus, HardwareDevices};
use r3dcgi::rig_open::TTTR_MODEL;
use r3dcgi_drivers::pulser_serial::protocol::Dialect;
use r3dcgi_drivers::tttr::{TttrOptions, TttrSource};
use r3dcgi_drivers::{BinSettings, BucketDetector};
use r3dcgi_sim::emulators::pulser::PulserEmulator;
use r3dcgi_sim::faults::FaultPlan;

const WAIT: Duration = Duration::from_secs(10);

fn fixture() -> String {
    format!(
        "{}/firmware-protocols/tests/fixtures/ptu/hydraharp_v2_t3_markers.ptu",
        env!("CARGO_MANIFEST_DIR")
    )
}

/// 64 ps bins (a whole number of picoseconds, as TTTR binning needs) over 65.5 ns.
fn bins() -> BinSettings {
    BinSettings {
        bin_width_s: 64e-12,
        bins: 1024,
        offset_s: 0.0,
    }
}

fn config(pulser: &str, detector_section: &str) -> Config {
    let text = format!(
        r#"
backend = "hardware"
[devices.dmd]
selector = "usb:0451:af33"
[devices.pulser]
selector = "{pulser}"
[devices.detector]
{detector_section}
"#
    );
    let c = Config::from_toml_str(&text, "test.toml").expect("parses");
    c.validate().expect("valid");
    c
}

/// What the config's `[devices.detector]` section selects.
fn detector_source(c: Config) -> DetectorSource {
    c.devices
        .detector
        .expect("detector")
        .detector_source("devices.detector")
        .expect("source")
}

#[test]
fn the_tttr_keys_reach_the_driver_options() {
    let file = fixture();
    let c = config(
        "/dev/ttyUSB0",
        &format!(
            "kind = \"tttr\"\nselector = \"{file}\"\nmarker_mask = 4\nend_marker_mask = 8\n\
             channel_mask = 0x3\nread_deadline_ms = 2500\nbuffered_patterns = 64"
        ),
    );
    let source = detector_source(c);
    let want = TttrOptions {
        end_marker_mask: 8,
        channels: 3,
        read_deadline: Duration::from_millis(2500),
        buffered_patterns: 64,
        ..TttrOptions::new(4)
    };
    assert_eq!(
        source,
        DetectorSource::Tttr {
            source: file.clone(),
            options: want
        }
    );
    // The selector form of bring-up means the same, and TCP streams are sources too.
    let c = config(
        "/dev/ttyUSB0",
        "selector = \"tttr:tcp://10.0.0.2:6000\"\nmarker_mask = 4",
    );
    let source = detector_source(c);
    assert_eq!(
        source,
        DetectorSource::Tttr {
            source: "tcp://10.0.0.2:6000".into(),
            options: TttrOptions::new(4)
        }
    );
}

#[test]
fn bad_tttr_keys_are_refused_naming_the_key() {
    let refused = |detector: &str| {
        let text = format!("[devices.detector]\n{detector}\n");
        match Config::from_toml_str(&text, "test.toml") {
            Err(e) => e.to_string(),
            Ok(c) => c.validate().expect_err(detector).to_string(),
        }
    };
    let cases = [
        (
            "kind = \"tttr\"\nselector = \"run.ptu\"\nmarker_mask = 0",
            "devices.detector.marker_mask",
        ),
        (
            "kind = \"tttr\"\nselector = \"run.ptu\"\nmarker_mask = 4\nend_marker_mask = 12",
            "devices.detector.end_marker_mask",
        ),
        (
            "kind = \"tttr\"\nselector = \"run.ptu\"\nchannel_mask = 0",
            "devices.detector.channel_mask",
        ),
        (
            "kind = \"tttr\"\nselector = \"run.ptu\"\nread_deadline_ms = 0",
            "devices.detector.read_deadline_ms",
        ),
        (
            "kind = \"tttr\"\nselector = \"run.ptu\"\nbaud = 9600",
            "devices.detector.baud",
        ),
        (
            "kind = \"tttr\"\nselector = \"tcp://acq-pc\"",
            "devices.detector.selector",
        ),
        ("selector = \"tttr:\"", "devices.detector.selector"),
        (
            "kind = \"histogram-frame\"\nselector = \"tttr:run.ptu\"",
            "devices.detector.kind",
        ),
        (
            "selector = \"/dev/ttyACM0\"\nmarker_mask = 4",
            "devices.detector.marker_mask",
        ),
        (
            "kind = \"tdc\"\nselector = \"/dev/ttyACM0\"",
            "unknown variant",
        ),
        ("selector = \"run.ptu\"\nmarker = 4", "unknown field"),
    ];
    for (section, names) in cases {
        let message = refused(section);
        assert!(message.contains(names), "{section}: {message}");
    }
    // TTTR keys and a kind belong to the detector only.
    let text = "[devices.pulser]\nselector = \"/dev/ttyUSB0\"\nmarker_mask = 4\n";
    let message = Config::from_toml_str(text, "t")
        .expect("parses")
        .validate()
        .expect_err("pulser with a marker")
        .to_string();
    assert!(message.contains("devices.pulser.marker_mask"), "{message}");
}

async fn wait_connected(hw: &HardwareDevices) -> Vec<DeviceStatus> {
    wait_for_devices(hw, "the rig to connect", WAIT, |status| {
        status.iter().all(|d| d.state == "connected")
    })
    .await
}

/// The hardware backend opens the configured TTTR file as its detector, and a run through the
/// proxies records the file's lines as its patterns, cut with the configured markers: the same
/// histograms the TTTR driver gives when opened directly with the same options.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_hardware_backend_measures_through_a_configured_tttr_file() {
    const PATTERNS: usize = 20;
    let (world, layout) = pentagram_world(bins(), 3);
    let board = emulated_d4100(&world);
    let pulser = PulserEmulator::spawn(
        Dialect::Bnc575 { echo: false },
        Some(world.clone()),
        FaultPlan::none(),
    )
    .expect("pulser");
    let c = config(
        pulser.path(),
        &format!(
            "kind = \"tttr\"\nselector = \"{}\"\nmarker_mask = 4\nend_marker_mask = 8",
            fixture()
        ),
    );
    let hw = HardwareDevices::start_with_dmd_opener(&c.devices, board.opener());
    let status = wait_connected(&hw).await;
    let detector = status
        .iter()
        .find(|d| d.role == "detector")
        .expect("detector status");
    assert_eq!(detector.model, TTTR_MODEL, "{detector:?}");
    let mut rig = hw.rig().expect("a complete rig");
    let described = rig.detector.describe();
    assert_eq!(described.backend, "tttr", "{described:?}");

    let plan = bernoulli_plan(PATTERNS, 2, bins());
    let stop = Arc::new(AtomicBool::new(false));
    let outcome = acquire(&mut rig, &layout, &plan, stop, |_, _| {}).await;
    assert_eq!(outcome.status, RunStatus::Succeeded, "{:?}", outcome.error);
    assert_eq!(outcome.histograms.len(), PATTERNS);
    assert!(outcome.safety.laser_disarmed && outcome.safety.dmd_parked);

    let mut direct = TttrSource::open_file(
        fixture(),
        TttrOptions {
            end_marker_mask: 8,
            ..TttrOptions::new(4)
        },
    )
    .await
    .expect("opens");
    direct.configure(&bins()).await.expect("configures");
    for (m, h) in outcome.histograms.iter().enumerate() {
        direct.begin_pattern(m as u64).await.expect("begin");
        let want = direct.end_pattern(m as u64).await.expect("line");
        assert_eq!(h, &want, "line {m}");
    }
    assert!(
        outcome
            .histograms
            .iter()
            .any(|h| h.counts.iter().any(|&c| c > 0)),
        "the file's photons were binned"
    );
    hw.shutdown();
}

/// The TTTR example in deploy/r3dcgi.toml, uncommented, is a valid detector section: the
/// documentation cannot drift from the keys the daemon takes.
#[test]
fn the_documented_tttr_example_is_valid() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/r3dcgi.toml");
    let text = std::fs::read_to_string(path).expect("deploy/r3dcgi.toml");
    let start = text
        .find("#   [devices.detector]\n#   kind = \"tttr\"")
        .expect("the TTTR example");
    let section: String = text[start..]
        .lines()
        .map_while(|l| l.strip_prefix("#   "))
        // A key's continuation comment is a comment on its own line.
        .filter(|l| !l.trim_start().starts_with('#'))
        .map(|l| format!("{}\n", l.trim()))
        .collect();
    assert!(section.contains("read_deadline_ms"), "{section}");
    let c = Config::from_toml_str(&section, "deploy/r3dcgi.toml").expect("parses");
    c.validate().expect("valid");
    let source = detector_source(c);
    assert!(
        matches!(&source, DetectorSource::Tttr { source, options }
            if source == "tcp://10.0.0.2:6000" && options.end_marker_mask == 2),
        "{source:?}"
    );
}
