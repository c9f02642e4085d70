//! The device-trait conformance suite (`r3dcgi_drivers::conformance`) on real instruments,
//! behind the `hardware-tests` feature; never run in CI. The same functions run on the
//! simulated and the emulated devices in the root crate's `tests/conformance.rs`.
//!
//! ```text
//! R3DCGI_TEST_D4100=1 [R3DCGI_TEST_D4100_SERIAL=...] [R3DCGI_TEST_FX2_FIRMWARE=file.hex]
//! R3DCGI_TEST_PULSER=/dev/ttyUSB0|usb:VID:PID[:SERIAL]  R3DCGI_TEST_PULSER_DIALECT=bnc575|dg645
//! [R3DCGI_TEST_ALLOW_EMISSION=1]
//! R3DCGI_TEST_HISTOGRAM_FRAME=/dev/ttyACM0|usb:VID:PID[:SERIAL]
//! cargo test -p r3dcgi-drivers --features hardware-tests --test hardware_conformance -- --test-threads 1
//! ```
//!
//! The variables are those of `tests/hardware.rs`; a device whose variable is unset is skipped
//! (the test prints why). Each device must be freshly powered or reconnected: the suite checks
//! the state rules of a device with nothing loaded and nothing configured. The pulser's checks
//! that arm and fire run only with `R3DCGI_TEST_ALLOW_EMISSION=1`: set it only with the laser's
//! own interlock open or its output blocked.
#![cfg(feature = "hardware-tests")]

use r3dcgi_drivers::conformance::{check_detector, check_dmd, check_pulser, PulserChecks};
use r3dcgi_drivers::d4100::{D4100Options, D4100};
use r3dcgi_drivers::histogram_frame::HistogramFrameDetector;
use r3dcgi_drivers::pulser_serial::{default_baud, protocol::Dialect, SerialPulser};
use r3dcgi_drivers::serial::SerialSelector;
use r3dcgi_drivers::{BinSettings, PulserSettings, TriggerSource};
use std::time::Duration;

/// Deadline of every call: the slowest real step (a D4100 frame upload on a loaded host, a
/// DG645 round trip at 9600 baud) is far inside it.
const DEADLINE: Duration = Duration::from_secs(10);

fn var(name: &str) -> Option<String> {
    match std::env::var(name) {
        Ok(v) if !v.is_empty() => Some(v),
        _ => {
            eprintln!("skipped: {name} is not set");
            None
        }
    }
}

#[tokio::test]
async fn the_d4100_conforms() {
    if var("R3DCGI_TEST_D4100").is_none() {
        return;
    }
    let options = D4100Options {
        fx2_firmware: std::env::var("R3DCGI_TEST_FX2_FIRMWARE")
            .ok()
            .map(Into::into),
        ..D4100Options::default()
    };
    let mut dmd = D4100::open_usb(std::env::var("R3DCGI_TEST_D4100_SERIAL").ok(), options)
        .await
        .expect("open the D4100");
    let passed = check_dmd(&mut dmd, DEADLINE).await.expect("conforms");
    eprintln!("D4100 passed {passed:?}");
}

#[tokio::test]
async fn the_pulser_conforms() {
    let Some(sel) = var("R3DCGI_TEST_PULSER") else {
        return;
    };
    let dialect = match std::env::var("R3DCGI_TEST_PULSER_DIALECT").as_deref() {
        Ok("dg645") => Dialect::Dg645,
        _ => Dialect::Bnc575 { echo: false },
    };
    let selector: SerialSelector = sel.parse().expect("selector");
    let mut p = SerialPulser::connect(
        &selector,
        dialect,
        default_baud(dialect),
        Duration::from_millis(500),
    )
    .await
    .expect("connect");
    let checks = PulserChecks {
        settings: PulserSettings {
            period_s: 1e-4,
            pulses_per_trigger: 10,
            trigger: TriggerSource::Software,
            width_s: 1e-6,
            delay_s: 0.0,
        },
        allow_emission: std::env::var("R3DCGI_TEST_ALLOW_EMISSION").as_deref() == Ok("1"),
        deadline: DEADLINE,
    };
    let passed = check_pulser(&mut p, &checks).await.expect("conforms");
    eprintln!("{} passed {passed:?}", dialect.name());
}

#[tokio::test]
async fn the_histogram_frame_detector_conforms() {
    let set = |name: &str| std::env::var(name).ok().filter(|v| !v.is_empty());
    let Some(sel) = set("R3DCGI_TEST_HISTOGRAM_FRAME")
        .or_else(|| set("R3DCGI_TEST_TBD"))
        .or_else(|| var("R3DCGI_TEST_HISTOGRAM_FRAME"))
    else {
        return;
    };
    let selector: SerialSelector = sel.parse().expect("selector");
    let mut d = HistogramFrameDetector::connect(
        &selector,
        r3dcgi_drivers::histogram_frame::DEFAULT_BAUD,
        Duration::from_secs(1),
    )
    .await
    .expect("connect");
    let bins = BinSettings {
        bin_width_s: 100e-12,
        bins: 1024,
        offset_s: 0.0,
    };
    let passed = check_detector(&mut d, &bins, DEADLINE)
        .await
        .expect("conforms");
    eprintln!("histogram-frame detector passed {passed:?}");
}
