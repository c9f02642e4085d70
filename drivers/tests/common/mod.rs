//! What the real-instrument tests (`hardware.rs`, `hardware_conformance.rs`) share: reading the
//! environment variables that name the devices, and opening each device with the same options,
//! so that both suites talk to the same instrument the same way.

use r3dcgi_drivers::d4100::{D4100Options, D4100};
use r3dcgi_drivers::histogram_frame::HistogramFrameDetector;
use r3dcgi_drivers::pulser_serial::{default_baud, protocol::Dialect, SerialPulser};
use r3dcgi_drivers::serial::SerialSelector;
use r3dcgi_drivers::{BinSettings, PulserSettings, TriggerSource};
use std::time::Duration;

/// The variable's value, or `None` (printing why the test is skipped) when it is unset or empty.
pub fn var(name: &str) -> Option<String> {
    match std::env::var(name) {
        Ok(v) if !v.is_empty() => Some(v),
        _ => {
            eprintln!("skipped: {name} is not set");
            None
        }
    }
}

/// The D4100 named by `R3DCGI_TEST_D4100*`, or `None` when the test is to be skipped.
pub async fn open_d4100() -> Option<D4100> {
    var("R3DCGI_TEST_D4100")?;
    let options = D4100Options {
        fx2_firmware: std::env::var("R3DCGI_TEST_FX2_FIRMWARE")
            .ok()
            .map(Into::into),
        // R3DCGI_TEST_D4100_STRICT_ID=1 refuses a board whose register 0x00 is not 0xAC02;
        // by default the value read is only reported.
        strict_fpga_id: std::env::var("R3DCGI_TEST_D4100_STRICT_ID").is_ok_and(|v| !v.is_empty()),
        ..D4100Options::default()
    };
    Some(
        D4100::open_usb(std::env::var("R3DCGI_TEST_D4100_SERIAL").ok(), options)
            .await
            .expect("open the D4100"),
    )
}

/// The pulser named by `R3DCGI_TEST_PULSER` in the dialect `R3DCGI_TEST_PULSER_DIALECT`
/// (BNC 575 unless `dg645`), or `None` when the test is to be skipped.
pub async fn connect_pulser() -> Option<(SerialPulser, Dialect)> {
    let sel = var("R3DCGI_TEST_PULSER")?;
    let dialect = match std::env::var("R3DCGI_TEST_PULSER_DIALECT").as_deref() {
        Ok("dg645") => Dialect::Dg645,
        _ => Dialect::Bnc575 { echo: false },
    };
    let selector: SerialSelector = sel.parse().expect("selector");
    let pulser = SerialPulser::connect(
        &selector,
        dialect,
        default_baud(dialect),
        Duration::from_millis(500),
    )
    .await
    .expect("connect");
    Some((pulser, dialect))
}

/// A harmless pulse train: 10 pulses of 1 µs at 10 kHz on a software trigger.
pub fn pulser_settings() -> PulserSettings {
    PulserSettings {
        period_s: 1e-4,
        pulses_per_trigger: 10,
        trigger: TriggerSource::Software,
        width_s: 1e-6,
        delay_s: 0.0,
    }
}

/// The histogram-frame detector named by `R3DCGI_TEST_HISTOGRAM_FRAME`, or `None` when the test
/// is to be skipped. The variable's old name, `R3DCGI_TEST_TBD`, still selects it, so existing
/// lab scripts keep running.
pub async fn connect_histogram_frame() -> Option<HistogramFrameDetector> {
    let set = |name: &str| std::env::var(name).ok().filter(|v| !v.is_empty());
    let sel = set("R3DCGI_TEST_HISTOGRAM_FRAME")
        .or_else(|| set("R3DCGI_TEST_TBD"))
        .or_else(|| var("R3DCGI_TEST_HISTOGRAM_FRAME"))?;
    let selector: SerialSelector = sel.parse().expect("selector");
    Some(
        HistogramFrameDetector::connect(
            &selector,
            r3dcgi_drivers::histogram_frame::DEFAULT_BAUD,
            Duration::from_secs(1),
        )
        .await
        .expect("connect"),
    )
}

/// 1024 bins of 100 ps from the trigger.
pub fn bin_settings() -> BinSettings {
    BinSettings {
        bin_width_s: 100e-12,
        bins: 1024,
        offset_s: 0.0,
    }
}
