//! The real histogram-frame detector driver against the byte-level histogram-frame emulator,
//! through a real pseudo-terminal: the histograms it returns must be the simulated world's, and
//! every injected detector fault must fail (or, for saturation, flag) exactly the pattern it was
//! planned for.

use std::time::Duration;

use r3dcgi_drivers::histogram_frame::{HistogramFrameDetector, DEFAULT_BAUD};
use r3dcgi_drivers::{BinSettings, BucketDetector, DetectorError, DmdFrame, Histogram, Projection};
use r3dcgi_sim::emulators::histogram_frame::{
    HistogramFrameEmulator, HistogramFrameEmulatorHandle, CRC_FAULT_SENDS, SATURATE_CLIP,
};
use r3dcgi_sim::faults::{Fault, FaultPlan, Injection};
use r3dcgi_sim::{ForwardModel, Scene, SimTiming, SimWorld};

/// The driver's reply deadline in these tests.
const TIMEOUT: Duration = Duration::from_millis(300);
/// An outer bound on any one driver call: the driver must return by itself well before.
const GUARD: Duration = Duration::from_secs(10);
/// Pulses per pattern.
const PULSES: u32 = 10;
const SEED: u64 = 1;

fn bins() -> BinSettings {
    BinSettings {
        bin_width_s: 100e-12,
        bins: 1024,
        offset_s: 0.0,
    }
}

/// A world whose mirrors light the centre of the pentagram.
fn world() -> SimWorld {
    let scene = Scene::builtin("pentagram").expect("scene");
    let model = ForwardModel::new(
        &scene,
        &Default::default(),
        Projection::fit_field(25.0),
        &[],
        bins(),
    )
    .expect("model");
    let world = SimWorld::new(model, SEED, SimTiming::Fast);
    let mut frame = DmdFrame::dark();
    for r in 364..404 {
        for c in 492..532 {
            frame.set(r, c, true);
        }
    }
    world.mirrors_show(&frame);
    world
}

/// What the world gives for pattern `m` when its detector is driven directly.
fn direct(world: &SimWorld, m: u64) -> Histogram {
    world.detector_begin(m);
    world.laser_emit(PULSES);
    world.detector_end(m).expect("acquiring")
}

async fn rig(
    faults: &[Injection],
) -> (
    SimWorld,
    HistogramFrameEmulatorHandle,
    HistogramFrameDetector,
) {
    let world = world();
    let emu =
        HistogramFrameEmulator::spawn(world.clone(), FaultPlan::new(faults)).expect("emulator");
    let det = guard(HistogramFrameDetector::connect(
        &emu.selector(),
        DEFAULT_BAUD,
        TIMEOUT,
    ))
    .await
    .expect("connects");
    (world, emu, det)
}

async fn guard<T>(f: impl std::future::Future<Output = T>) -> T {
    tokio::time::timeout(GUARD, f)
        .await
        .expect("the driver keeps its own deadline")
}

/// One pattern through the driver: Open, the laser burst, Close.
async fn pattern(
    det: &mut HistogramFrameDetector,
    world: &SimWorld,
    m: u64,
) -> Result<Histogram, DetectorError> {
    guard(det.begin_pattern(m)).await?;
    world.laser_emit(PULSES);
    guard(det.end_pattern(m)).await
}

#[tokio::test]
async fn histograms_through_the_driver_are_the_worlds() {
    let (world, emu, mut det) = rig(&[]).await;
    assert_eq!(det.identity(), emu.identity());
    let info = det.describe();
    assert_eq!(info.backend, "histogram-frame");
    assert!(
        info.model.contains("histogram-frame emulator"),
        "{}",
        info.model
    );
    assert!(
        info.identity.contains("emu-histogram-frame-0"),
        "{}",
        info.identity
    );
    guard(det.configure(&bins())).await.expect("configures");
    let reference = self::world();
    for m in 0..4 {
        let h = pattern(&mut det, &world, m).await.expect("histogram");
        assert_eq!(h, direct(&reference, m), "pattern {m}");
        assert!(h.counts.iter().map(|&c| u64::from(c)).sum::<u64>() > 100);
        assert!(!h.saturated);
    }
    // A pattern index out of order restarts the run rather than being refused.
    let h = pattern(&mut det, &world, 10).await.expect("restarted");
    assert_eq!(h, direct(&reference, 10));
    assert_eq!((det.retries(), det.crc_errors()), (0, 0));
    assert_eq!(emu.histograms_sent(), 5);
    emu.shutdown().await;
}

#[tokio::test]
async fn a_time_axis_the_world_was_not_built_for_is_an_invalid_setting() {
    let (world, emu, mut det) = rig(&[]).await;
    let cases = [
        (
            BinSettings {
                bins: 512,
                ..bins()
            },
            "bins",
            true,
        ),
        (
            BinSettings {
                bins: 2048,
                ..bins()
            },
            "bins",
            false,
        ),
        (
            BinSettings {
                bin_width_s: 200e-12,
                ..bins()
            },
            "bin_width_s",
            true,
        ),
        (
            BinSettings {
                offset_s: 1e-9,
                ..bins()
            },
            "offset_s",
            true,
        ),
    ];
    for (b, name, reaches_device) in cases {
        let nacks = emu.nacks();
        match guard(det.configure(&b)).await {
            Err(DetectorError::InvalidSetting { setting, .. }) => assert_eq!(setting, name),
            other => panic!("{b:?}: {other:?}"),
        }
        // More bins than the device's maximum are refused before anything is sent.
        assert_eq!(emu.nacks() > nacks, reaches_device, "{b:?}");
    }
    guard(det.configure(&bins())).await.expect("the right axis");
    let h = pattern(&mut det, &world, 0).await.expect("histogram");
    assert_eq!(h, direct(&self::world(), 0));
}

/// Runs patterns 0..=K+1 with `fault` planned at K and returns the outcome of pattern K, after
/// checking that the patterns around it are intact.
async fn run_with(
    fault: Fault,
) -> (
    Result<Histogram, DetectorError>,
    HistogramFrameEmulatorHandle,
) {
    const K: u64 = 2;
    let (world, emu, mut det) = rig(&[Injection {
        fault,
        at_pattern: K,
    }])
    .await;
    guard(det.configure(&bins())).await.expect("configures");
    let reference = self::world();
    for m in 0..K {
        let h = pattern(&mut det, &world, m)
            .await
            .expect("before the fault");
        assert_eq!(h, direct(&reference, m), "{fault:?}: pattern {m}");
    }
    let outcome = pattern(&mut det, &world, K).await;
    direct(&reference, K);
    // The driver recovers: the next pattern is intact.
    let next = pattern(&mut det, &world, K + 1)
        .await
        .expect("after the fault");
    assert_eq!(
        next,
        direct(&reference, K + 1),
        "{fault:?}: pattern {}",
        K + 1
    );
    assert_eq!(emu.faults_seen(), vec![(K, fault)]);
    (outcome, emu)
}

#[tokio::test]
async fn frame_crc_fails_its_pattern_with_a_crc_error() {
    let (outcome, emu) = run_with(Fault::FrameCrc).await;
    match outcome {
        Err(DetectorError::Protocol(m)) => assert!(m.contains("crc error"), "{m}"),
        other => panic!("{other:?}"),
    }
    // The first send and the driver's one resend were both damaged.
    assert_eq!(emu.corrupted_sent(), u64::from(CRC_FAULT_SENDS));
}

#[tokio::test]
async fn frame_drop_fails_its_pattern_with_a_gap() {
    let (outcome, _) = run_with(Fault::FrameDrop).await;
    match outcome {
        Err(DetectorError::Protocol(m)) => {
            assert!(m.contains("1 device frame(s) lost"), "{m}");
            assert!(m.contains("pattern 2"), "{m}");
        }
        other => panic!("{other:?}"),
    }
}

#[tokio::test]
async fn frame_timeout_fails_its_pattern_with_a_timeout() {
    let (outcome, _) = run_with(Fault::FrameTimeout).await;
    match outcome {
        Err(DetectorError::Timeout { operation }) => assert_eq!(operation, "end_pattern"),
        other => panic!("{other:?}"),
    }
}

#[tokio::test]
async fn frame_saturate_flags_its_pattern() {
    let (outcome, _) = run_with(Fault::FrameSaturate).await;
    let h = outcome.expect("a saturated histogram is still a histogram");
    assert!(h.saturated);
    assert_eq!(h.pattern, 2);
    assert!(h.counts.iter().all(|&c| c <= SATURATE_CLIP));
    assert!(h.counts.contains(&SATURATE_CLIP), "the clamp shows");
}

#[tokio::test]
async fn a_stopped_emulator_is_a_disconnect() {
    let (world, emu, mut det) = rig(&[]).await;
    guard(det.configure(&bins())).await.expect("configures");
    pattern(&mut det, &world, 0).await.expect("histogram");
    emu.shutdown().await;
    let e = pattern(&mut det, &world, 1).await.expect_err("gone");
    assert!(matches!(e, DetectorError::Disconnected(_)), "{e:?}");
}
