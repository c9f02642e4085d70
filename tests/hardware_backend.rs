//! The `hardware` backend's device manager against the byte-level emulators: the pulser and the
//! histogram-frame detector on real pseudo-terminals, the D4100 behind its USB transport.
//! Devices that are missing at start-up are picked up when they appear, a lost pulser is reconnected and gets its settings
//! back, and a whole acquisition runs through the proxies.

use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

mod common;

use common::{
    bernoulli_plan, default_bins as bins, emulated_d4100, pentagram_world, selector,
    software_pulses, wait_for_devices,
};
use r3dcgi::acquire::{acquire, RunStatus};
use r3dcgi::daemon::config::DevicesConfig;
use r3dcgi::daemon::hardware::{DeviceStatus, HardwareDevices};
use r3dcgi_drivers::pulser_serial::protocol::Dialect;
use r3dcgi_drivers::ErrorKind;
use r3dcgi_sim::emulators::histogram_frame::HistogramFrameEmulator;
use r3dcgi_sim::emulators::pulser::PulserEmulator;
use r3dcgi_sim::faults::FaultPlan;

/// How long any state change may take: backoff starts at 0.5 s, so a device that appears is
/// picked up well within this, while a broken supervisor fails the test instead of hanging it.
const WAIT: Duration = Duration::from_secs(10);

const BNC: Dialect = Dialect::Bnc575 { echo: false };

fn path_str(p: &Path) -> &str {
    p.to_str().expect("utf-8 temp path")
}

/// Points `link` at `target` in one step (a new link renamed over the old one), as udev does
/// with its `/dev/serial/by-id` names, so the supervisor never sees a half-made link.
fn point(link: &Path, target: &str) {
    let tmp = link.with_extension("new");
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(target, &tmp).expect("symlink");
    std::fs::rename(&tmp, link).expect("rename the symlink into place");
}

fn role<'a>(status: &'a [DeviceStatus], name: &str) -> &'a DeviceStatus {
    status
        .iter()
        .find(|s| s.role == name)
        .expect("every role has a status")
}

/// Polls the status until `done` holds; panics with the last status after [`WAIT`].
async fn wait_for(
    hw: &HardwareDevices,
    what: &str,
    done: impl Fn(&[DeviceStatus]) -> bool,
) -> Vec<DeviceStatus> {
    wait_for_devices(hw, what, WAIT, done).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pulser_that_appears_after_start_is_picked_up() {
    let dir = tempfile::tempdir().expect("tempdir");
    let link = dir.path().join("ttyPULSER");
    let devices = DevicesConfig {
        pulser: selector(path_str(&link)),
        ..DevicesConfig::default()
    };
    let hw = HardwareDevices::start(&devices);

    let status = wait_for(&hw, "the missing pulser to be reported", |s| {
        let p = role(s, "pulser");
        p.state == "disconnected" && p.last_error.is_some()
    })
    .await;
    let pulser = role(&status, "pulser");
    assert_eq!(pulser.model, "BNC 575");
    assert_eq!(pulser.selector, path_str(&link));
    assert!(pulser.next_attempt_in_s.is_some(), "{pulser:?}");
    assert!(!hw.all_connected());
    let err = hw.rig().err().expect("no rig without a pulser");
    assert!(
        err.contains("pulser") && err.contains(path_str(&link)),
        "{err}"
    );
    // The unconfigured roles say so instead of pretending to be on their way.
    assert!(
        role(&status, "dmd")
            .last_error
            .as_deref()
            .is_some_and(|e| e.contains("not configured")),
        "{status:#?}"
    );

    let emulator = PulserEmulator::spawn(BNC, None, FaultPlan::none()).expect("emulator");
    point(&link, emulator.path());
    let status = wait_for(&hw, "the pulser to connect", |s| {
        role(s, "pulser").state == "connected"
    })
    .await;
    let pulser = role(&status, "pulser");
    assert_eq!(pulser.reconnects, 0, "the first connect is not a reconnect");
    assert_eq!(pulser.next_attempt_in_s, None);
    assert!(
        pulser
            .identity
            .as_deref()
            .is_some_and(|i| i.contains("575")),
        "{pulser:?}"
    );
    // The emulator powers up live, as a unit left running from its front panel; connecting
    // must have switched it off.
    assert!(!emulator.is_armed());
    hw.shutdown();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lost_pulser_is_reconnected_and_gets_its_settings_back() {
    let (world, _layout) = pentagram_world(bins(), 7);
    let dir = tempfile::tempdir().expect("tempdir");
    let link = dir.path().join("ttyPULSER");
    let first = PulserEmulator::spawn(BNC, None, FaultPlan::none()).expect("first emulator");
    point(&link, first.path());
    let board = emulated_d4100(&world);
    let detector_emulator = HistogramFrameEmulator::spawn(world.clone(), FaultPlan::none())
        .expect("histogram-frame emulator");
    let devices = DevicesConfig {
        dmd: selector("usb:0451:af33"),
        pulser: selector(path_str(&link)),
        detector: selector(detector_emulator.path()),
    };
    let hw = HardwareDevices::start_with_dmd_opener(&devices, board.opener());
    wait_for(&hw, "the whole rig to connect", |s| {
        s.iter().all(|d| d.state == "connected")
    })
    .await;
    let mut rig = hw.rig().expect("a complete rig");

    let settings = software_pulses(5, 1e-8);
    rig.pulser
        .configure(&settings)
        .await
        .expect("configure the first pulser");
    first.shutdown().await;

    let err = rig.pulser.disarm().await.expect_err("the pulser is gone");
    assert_eq!(err.kind(), ErrorKind::Disconnected, "{err}");
    let status = wait_for(&hw, "the pulser to be marked disconnected", |s| {
        role(s, "pulser").state == "disconnected"
    })
    .await;
    assert!(role(&status, "pulser").last_error.is_some(), "{status:#?}");
    // While it is away, calls fail at once and say which device and why.
    let err = rig.pulser.arm().await.expect_err("no pulser to arm");
    assert_eq!(err.kind(), ErrorKind::Disconnected, "{err}");
    let message = err.to_string();
    assert!(
        message.contains("pulser") && message.contains(path_str(&link)),
        "{message}"
    );
    // Make-safe still parks the DMD and reports the pulser it could not reach.
    let report = rig.make_safe().await;
    assert!(!report.laser_disarmed && report.dmd_parked, "{report:?}");
    assert!(
        report.errors.iter().any(|e| e.contains("pulser")),
        "{report:?}"
    );

    let second = PulserEmulator::spawn(BNC, None, FaultPlan::none()).expect("second emulator");
    point(&link, second.path());
    let status = wait_for(&hw, "the pulser to reconnect", |s| {
        role(s, "pulser").state == "connected"
    })
    .await;
    assert_eq!(role(&status, "pulser").reconnects, 1, "{status:#?}");
    assert_eq!(role(&status, "dmd").reconnects, 0);
    assert!(hw.all_connected());
    // Re-applying disarms and configures, and never arms.
    assert!(!second.is_armed());
    assert!(!rig.pulser.is_armed());
    assert_eq!(second.bursts(), 0);

    // The new instrument holds the settings: arming works without a configure (the driver
    // refuses to arm an unconfigured unit), and a software trigger emits exactly the
    // configured burst, which the emulator counts from its own burst-mode state.
    rig.pulser
        .arm()
        .await
        .expect("arm with the re-applied settings");
    assert!(second.is_armed());
    rig.pulser.fire().await.expect("fire");
    assert_eq!(second.bursts(), 1);
    assert_eq!(second.pulses(), u64::from(settings.pulses_per_trigger));
    let report = rig.make_safe().await;
    assert!(report.laser_disarmed && report.dmd_parked, "{report:?}");
    assert!(!second.is_armed());
    let described = rig.pulser.describe();
    let ppt = described
        .settings
        .iter()
        .find(|s| s.name == "pulses_per_trigger")
        .expect("the driver reports its settings");
    assert_eq!(ppt.value, serde_json::json!(settings.pulses_per_trigger));
    hw.shutdown();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dmd_that_is_not_plugged_in_is_reported_not_fatal() {
    // No D4100 on this machine: libusb finds nothing (or cannot even start), and either way
    // the DMD shows disconnected with the reason.
    let devices = DevicesConfig {
        dmd: selector("usb:0451:af33"),
        ..DevicesConfig::default()
    };
    let hw = HardwareDevices::start(&devices);
    let status = wait_for(&hw, "the missing DMD to be reported", |s| {
        let d = role(s, "dmd");
        d.state == "disconnected" && d.last_error.is_some()
    })
    .await;
    let dmd = role(&status, "dmd");
    assert_eq!(dmd.model, "D4100");
    assert!(dmd.next_attempt_in_s.is_some(), "it keeps trying: {dmd:?}");
    let err = hw.rig().err().expect("no rig without a DMD");
    assert!(
        err.contains("dmd") && err.contains("usb:0451:af33"),
        "{err}"
    );
    hw.shutdown();

    // A USB id that is not the D4100's is a configuration error: reported, never retried.
    let devices = DevicesConfig {
        dmd: selector("usb:0403:6001"),
        ..DevicesConfig::default()
    };
    let hw = HardwareDevices::start(&devices);
    let dmd = role(&hw.status(), "dmd").clone();
    assert_eq!(dmd.state, "disconnected");
    assert_eq!(dmd.next_attempt_in_s, None);
    let why = dmd.last_error.expect("a reason");
    assert!(
        why.contains("0403:6001") && why.contains("0451:af33"),
        "{why}"
    );
    assert!(hw.rig().err().is_some_and(|e| e.contains("0403:6001")));
    hw.shutdown();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_acquisition_runs_through_the_proxies() {
    const PATTERNS: usize = 20;
    let (world, layout) = pentagram_world(bins(), 11);
    let board = emulated_d4100(&world);
    let pulser =
        PulserEmulator::spawn(BNC, Some(world.clone()), FaultPlan::none()).expect("pulser");
    let detector_emulator = HistogramFrameEmulator::spawn(world.clone(), FaultPlan::none())
        .expect("histogram-frame emulator");
    let devices = DevicesConfig {
        dmd: selector("usb:0451:af33"),
        pulser: selector(pulser.path()),
        detector: selector(detector_emulator.path()),
    };
    let hw = HardwareDevices::start_with_dmd_opener(&devices, board.opener());
    wait_for(&hw, "the whole rig to connect", |s| {
        s.iter().all(|d| d.state == "connected")
    })
    .await;
    let mut rig = hw.rig().expect("a complete rig");
    let described = rig.describe();
    assert_eq!(described.len(), 3);
    assert!(
        described.iter().all(|d| d.backend != "hardware"),
        "{described:#?}"
    );

    let plan = bernoulli_plan(PATTERNS, 5, bins());
    let stop = Arc::new(AtomicBool::new(false));
    let outcome = acquire(&mut rig, &layout, &plan, stop.clone(), |_, _| {}).await;
    assert_eq!(outcome.status, RunStatus::Succeeded, "{:?}", outcome.error);
    assert_eq!(outcome.histograms.len(), PATTERNS);
    assert!(outcome
        .histograms
        .iter()
        .all(|h| h.counts.len() == plan.bins.bins as usize));
    assert!(
        outcome.safety.laser_disarmed && outcome.safety.dmd_parked,
        "{:?}",
        outcome.safety
    );
    assert_eq!(pulser.bursts(), PATTERNS as u64);
    assert!(!pulser.is_armed() && board.is_parked());

    // The proxies add nothing to the measurement: the simulated rig on an identical world
    // records the same histograms.
    let (reference, _) = pentagram_world(bins(), 11);
    let mut sim = reference.rig();
    let expected = acquire(&mut sim, &layout, &plan, stop, |_, _| {}).await;
    assert_eq!(
        expected.status,
        RunStatus::Succeeded,
        "{:?}",
        expected.error
    );
    assert_eq!(outcome.histograms, expected.histograms);

    // A second make-safe through the proxies is as good as the first.
    let report = rig.make_safe().await;
    assert!(report.laser_disarmed && report.dmd_parked, "{report:?}");
    assert!(report.errors.is_empty(), "{report:?}");
    assert!(hw.status().iter().all(|s| s.reconnects == 0));
    hw.shutdown();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dmd_and_the_detector_come_back_too() {
    let (world, _layout) = pentagram_world(bins(), 3);
    let dir = tempfile::tempdir().expect("tempdir");
    let link = dir.path().join("ttyHistogramFrame");
    let board = emulated_d4100(&world);
    let pulser = PulserEmulator::spawn(BNC, None, FaultPlan::none()).expect("pulser");
    let first = HistogramFrameEmulator::spawn(world.clone(), FaultPlan::none())
        .expect("first histogram-frame emulator");
    point(&link, first.path());
    let devices = DevicesConfig {
        dmd: selector("usb:0451:af33"),
        pulser: selector(pulser.path()),
        detector: selector(path_str(&link)),
    };
    let hw = HardwareDevices::start_with_dmd_opener(&devices, board.opener());
    wait_for(&hw, "the whole rig to connect", |s| {
        s.iter().all(|d| d.state == "connected")
    })
    .await;
    let mut rig = hw.rig().expect("a complete rig");
    rig.detector
        .configure(&bins())
        .await
        .expect("configure the detector");

    // The cable comes out: the driver's own reopen attempts fail, the proxy gives it up.
    board.unplug();
    let err = rig.dmd.park().await.expect_err("the board is gone");
    assert_eq!(err.kind(), ErrorKind::Disconnected, "{err}");
    first.shutdown().await;
    let err = rig
        .detector
        .begin_pattern(0)
        .await
        .expect_err("the detector is gone");
    assert_eq!(err.kind(), ErrorKind::Disconnected, "{err}");
    wait_for(
        &hw,
        "the DMD and the detector to be marked disconnected",
        |s| role(s, "dmd").state != "connected" && role(s, "detector").state != "connected",
    )
    .await;
    assert!(hw.rig().is_err());

    board.replug();
    let second = HistogramFrameEmulator::spawn(world.clone(), FaultPlan::none())
        .expect("second histogram-frame emulator");
    point(&link, second.path());
    let status = wait_for(&hw, "the DMD and the detector to reconnect", |s| {
        s.iter().all(|d| d.state == "connected")
    })
    .await;
    assert_eq!(role(&status, "dmd").reconnects, 1, "{status:#?}");
    assert_eq!(role(&status, "detector").reconnects, 1, "{status:#?}");
    assert_eq!(role(&status, "pulser").reconnects, 0, "{status:#?}");

    // The new detector has the time axis back: the driver refuses a pattern before a configure,
    // and the histogram has the configured length.
    rig.detector
        .begin_pattern(0)
        .await
        .expect("begin with the re-applied bins");
    let h = rig.detector.end_pattern(0).await.expect("histogram");
    assert_eq!(h.counts.len(), bins().bins as usize);
    assert_eq!(second.histograms_sent(), 1);
    rig.dmd.park().await.expect("park the re-opened board");
    assert!(board.is_parked());
    hw.shutdown();
}
