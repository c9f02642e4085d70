//! Tests on real instruments, behind the `hardware-tests` feature:
//!
//! ```text
//! R3DCGI_TEST_D4100=1 [R3DCGI_TEST_D4100_SERIAL=...] [R3DCGI_TEST_FX2_FIRMWARE=file.hex]
//! R3DCGI_TEST_PULSER=/dev/ttyUSB0|usb:VID:PID[:SERIAL]  R3DCGI_TEST_PULSER_DIALECT=bnc575|dg645
//! R3DCGI_TEST_HISTOGRAM_FRAME=/dev/ttyACM0|usb:VID:PID[:SERIAL]
//! cargo test -p r3dcgi-drivers --features hardware-tests --test hardware -- --test-threads 1
//! ```
//!
//! A test whose variable is unset is skipped (it prints why). The pulser test arms the outputs:
//! run it with the laser's own interlock closed or its output blocked. The histogram-frame
//! detector's variable was once called `R3DCGI_TEST_TBD`; that name still works, so lab scripts
//! keep running.
#![cfg(feature = "hardware-tests")]

mod common;

use common::{bin_settings, connect_histogram_frame, connect_pulser, open_d4100, pulser_settings};
use r3dcgi_drivers::{BucketDetector, Dmd, DmdFrame, Pulser};

#[tokio::test]
async fn d4100_loads_shows_and_parks() {
    let Some(mut dmd) = open_d4100().await else {
        return;
    };
    let mut frame = DmdFrame::dark();
    for r in 300..468 {
        for c in 400..624 {
            frame.set(r, c, (r / 8 + c / 8) % 2 == 0);
        }
    }
    dmd.load_frame(&frame).await.expect("load");
    dmd.show_loaded().await.expect("show");
    dmd.park().await.expect("park");
    eprintln!("{:?}", dmd.describe());
    eprintln!(
        "identity {:?}, host pauses {:?}",
        dmd.identity(),
        dmd.pauses()
    );
}

#[tokio::test]
async fn pulser_configures_arms_fires_and_disarms() {
    let Some((mut p, _)) = connect_pulser().await else {
        return;
    };
    p.configure(&pulser_settings()).await.expect("configure");
    p.arm().await.expect("arm");
    p.fire().await.expect("fire");
    p.disarm().await.expect("disarm");
    assert!(!p.is_armed());
}

#[tokio::test]
async fn histogram_frame_detector_returns_one_histogram_per_pattern() {
    let Some(mut d) = connect_histogram_frame().await else {
        return;
    };
    d.configure(&bin_settings()).await.expect("configure");
    for m in 0..3 {
        d.begin_pattern(m).await.expect("begin");
        let h = d.end_pattern(m).await.expect("end");
        assert_eq!(h.counts.len(), 1024);
        assert_eq!(h.pattern, m);
    }
}
