//! The device-trait conformance suite (`r3dcgi_drivers::conformance`) run against every backend
//! that can run in CI: the simulated devices and the real drivers on the emulators (the D4100
//! behind the emulated USB transport, the BNC 575, the DG645 and the histogram-frame detector
//! on pseudo-terminals). The real instruments run the same functions in
//! `drivers/tests/hardware_conformance.rs`, behind the `hardware-tests` feature.
//!
//! One function per trait, called for each backend, so a rule kept by one backend and broken
//! by another fails here by name.

mod common;

use common::{default_bins as bins, software_pulses};
use r3dcgi_drivers::conformance::{
    check_detector, check_dmd, check_pulser, check_silent, PulserChecks,
};
use r3dcgi_drivers::{DeviceRole, MirrorSet, Projection, PulserSettings, SequenceKey};
use r3dcgi_sim::devices::PatternSequence;
use r3dcgi_sim::emulated::{EmulatedRig, EmulatedRigOptions, PulserModel};
use r3dcgi_sim::faults::{FaultPlan, Injection};
use r3dcgi_sim::{ForwardModel, Scene, SimTiming, SimWorld};
use std::sync::Arc;
use std::time::Duration;

/// Deadline of every call in the suite: generous for a loaded 2-core CI machine; what matters
/// is that every call returns, not how fast.
const DEADLINE: Duration = Duration::from_secs(10);

fn settings() -> PulserSettings {
    software_pulses(4, 1e-5)
}

fn pulser_checks() -> PulserChecks {
    PulserChecks {
        settings: settings(),
        // No laser behind a simulated or emulated pulser.
        allow_emission: true,
        deadline: DEADLINE,
    }
}

/// A world of two cells (the centre of the target and a corner of the background).
fn world(faults: &[&str]) -> SimWorld {
    let scene = Scene::builtin("pentagram").expect("scene");
    let mut centre = MirrorSet::new();
    for r in 374..394u16 {
        for c in 502..522u16 {
            centre.push_mirror(r, c);
        }
    }
    let mut corner = MirrorSet::new();
    for r in 10..20u16 {
        for c in 10..20u16 {
            corner.push_mirror(r, c);
        }
    }
    let model = ForwardModel::new(
        &scene,
        &Default::default(),
        Projection::fit_field(25.0),
        &[centre, corner],
        bins(),
    )
    .expect("model");
    let injections: Vec<Injection> = faults
        .iter()
        .map(|f| f.parse().expect("injection"))
        .collect();
    SimWorld::new(model, 5, SimTiming::Fast).with_faults(FaultPlan::new(&injections))
}

fn plan(faults: &[&str]) -> FaultPlan {
    let injections: Vec<Injection> = faults
        .iter()
        .map(|f| f.parse().expect("injection"))
        .collect();
    FaultPlan::new(&injections)
}

async fn emulated(faults: &[&str], pulser: PulserModel) -> EmulatedRig {
    let options = EmulatedRigOptions {
        pulser,
        ..EmulatedRigOptions::default()
    };
    EmulatedRig::start_with(&world(&[]), plan(faults), options)
        .await
        .expect("emulated rig")
}

const EVERY_DMD_RULE: [&str; 4] = [
    "describe-role",
    "show-before-load",
    "park-idempotent",
    "load-show-park",
];
const EVERY_PULSER_RULE: [&str; 7] = [
    "describe-role",
    "disarm-idempotent",
    "fire-before-arm",
    "arm-before-configure",
    "invalid-setting",
    "configure-idempotent",
    "arm-fire-disarm",
];
const EVERY_DETECTOR_RULE: [&str; 6] = [
    "describe-role",
    "invalid-setting",
    "configure-idempotent",
    "read-before-begin",
    "begin-end",
    "read-other-pattern",
];

#[tokio::test]
async fn simulated_devices_conform() {
    let mut rig = world(&[]).rig();
    let dmd = check_dmd(rig.dmd.as_mut(), DEADLINE).await.expect("dmd");
    assert_eq!(dmd, EVERY_DMD_RULE);
    let pulser = check_pulser(rig.pulser.as_mut(), &pulser_checks())
        .await
        .expect("pulser");
    assert_eq!(pulser, EVERY_PULSER_RULE);
    let detector = check_detector(rig.detector.as_mut(), &bins(), DEADLINE)
        .await
        .expect("detector");
    assert_eq!(detector, EVERY_DETECTOR_RULE);
}

/// A simulated DMD with the pattern-sequence capability keeps every rule; its show before any
/// upload plays the stored sequence instead of being refused.
#[tokio::test]
async fn a_simulated_dmd_holding_a_sequence_conforms() {
    let key = SequenceKey {
        family: "bernoulli".into(),
        seed: 3,
        cells: 2,
    };
    let sequence = PatternSequence::new(
        key.clone(),
        2,
        Arc::new(|m: u64, out: &mut [u64]| out[0] = m % 4),
    );
    let world = world(&[])
        .with_pattern_sequence(sequence)
        .expect("sequence");
    let mut rig = world.rig();
    assert_eq!(rig.dmd.pattern_sequence().map(|c| c.key), Some(key));
    let passed = check_dmd(rig.dmd.as_mut(), DEADLINE).await.expect("dmd");
    assert_eq!(passed, EVERY_DMD_RULE);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn emulated_devices_conform_with_either_pulser() {
    for model in [PulserModel::Bnc575, PulserModel::Dg645] {
        let mut emu = emulated(&[], model).await;
        let mut rig = emu.take_rig().expect("rig");
        let dmd = check_dmd(rig.dmd.as_mut(), DEADLINE).await.expect("dmd");
        assert_eq!(dmd, EVERY_DMD_RULE);
        let pulser = check_pulser(rig.pulser.as_mut(), &pulser_checks())
            .await
            .unwrap_or_else(|v| panic!("{model:?}: {v}"));
        assert_eq!(pulser, EVERY_PULSER_RULE, "{model:?}");
        // The instrument itself, not only the driver, ends unable to emit.
        assert!(
            !emu.pulser.would_emit(),
            "{model:?}: {}",
            emu.pulser.emission_reason()
        );
        let detector = check_detector(rig.detector.as_mut(), &bins(), DEADLINE)
            .await
            .expect("detector");
        assert_eq!(detector, EVERY_DETECTOR_RULE);
    }
}

/// Simulated devices that do not complete an operation report the driver's timeout.
#[tokio::test]
async fn simulated_devices_that_do_not_answer_time_out() {
    let mut rig = world(&["park-timeout@0", "disarm-timeout@0", "configure-timeout@0"]).rig();
    check_silent(DeviceRole::Dmd, "park", DEADLINE, rig.dmd.park(), |e| {
        e.kind()
    })
    .await
    .expect("dmd");
    check_silent(
        DeviceRole::Pulser,
        "disarm",
        DEADLINE,
        rig.pulser.disarm(),
        |e| e.kind(),
    )
    .await
    .expect("pulser");
    check_silent(
        DeviceRole::Detector,
        "configure",
        DEADLINE,
        rig.detector.configure(&bins()),
        |e| e.kind(),
    )
    .await
    .expect("detector");
    // One-shot faults: the same operations succeed the second time.
    rig.dmd.park().await.expect("park again");
    rig.pulser.disarm().await.expect("disarm again");
    rig.detector
        .configure(&bins())
        .await
        .expect("configure again");
}

/// The real drivers on emulators that stop answering end each call by their own deadline, with
/// the timeout kind: the D4100 on a USB transfer that never completes, the pulser on a trigger
/// it does not answer, the detector on a frame it does not send.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn emulated_devices_that_do_not_answer_time_out() {
    let mut emu = emulated(
        &["usb-timeout@0", "serial-timeout@0", "frame-timeout@0"],
        PulserModel::Bnc575,
    )
    .await;
    let mut rig = emu.take_rig().expect("rig");
    let frame = r3dcgi_drivers::DmdFrame::dark();
    check_silent(
        DeviceRole::Dmd,
        "load_frame",
        DEADLINE,
        rig.dmd.load_frame(&frame),
        |e| e.kind(),
    )
    .await
    .expect("dmd");
    rig.pulser.configure(&settings()).await.expect("configure");
    rig.pulser.arm().await.expect("arm");
    check_silent(
        DeviceRole::Pulser,
        "fire",
        DEADLINE,
        rig.pulser.fire(),
        |e| e.kind(),
    )
    .await
    .expect("pulser");
    rig.pulser.disarm().await.expect("disarm");
    rig.detector.configure(&bins()).await.expect("configure");
    rig.detector.begin_pattern(0).await.expect("begin");
    check_silent(
        DeviceRole::Detector,
        "end_pattern",
        DEADLINE,
        rig.detector.end_pattern(0),
        |e| e.kind(),
    )
    .await
    .expect("detector");
}
