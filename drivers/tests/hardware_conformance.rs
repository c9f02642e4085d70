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

mod common;

use common::{bin_settings, connect_histogram_frame, connect_pulser, open_d4100, pulser_settings};
use r3dcgi_drivers::conformance::{check_detector, check_dmd, check_pulser, PulserChecks};
use std::time::Duration;

/// Deadline of every call: the slowest real step (a D4100 frame upload on a loaded host, a
/// DG645 round trip at 9600 baud) is far inside it.
const DEADLINE: Duration = Duration::from_secs(10);

#[tokio::test]
async fn the_d4100_conforms() {
    let Some(mut dmd) = open_d4100().await else {
        return;
    };
    let passed = check_dmd(&mut dmd, DEADLINE).await.expect("conforms");
    eprintln!("D4100 passed {passed:?}");
}

#[tokio::test]
async fn the_pulser_conforms() {
    let Some((mut p, dialect)) = connect_pulser().await else {
        return;
    };
    let checks = PulserChecks {
        settings: pulser_settings(),
        allow_emission: std::env::var("R3DCGI_TEST_ALLOW_EMISSION").as_deref() == Ok("1"),
        deadline: DEADLINE,
    };
    let passed = check_pulser(&mut p, &checks).await.expect("conforms");
    eprintln!("{} passed {passed:?}", dialect.name());
}

#[tokio::test]
async fn the_histogram_frame_detector_conforms() {
    let Some(mut d) = connect_histogram_frame().await else {
        return;
    };
    let passed = check_detector(&mut d, &bin_settings(), DEADLINE)
        .await
        .expect("conforms");
    eprintln!("histogram-frame detector passed {passed:?}");
}
