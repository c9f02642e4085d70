//! The emulated backend: the real drivers against byte-level emulators of the D4100 (USB), the
//! BNC 575 or DG645 and the histogram-frame detector (both on real pseudo-terminals), with fault
//! injection.

mod common;

use common::request;
use r3dcgi::acquire::RunStatus;
use r3dcgi::imaging::layout::LayoutSpec;
use r3dcgi::run::{simulate, Backend, Summary};
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

fn run(backend: Backend, faults: &[&str], seed: u64, out: &Path) -> Summary {
    let mut req = request(
        "pentagram",
        LayoutSpec::cartesian(16, 16, 25.0),
        0.5,
        seed,
        out,
    );
    req.backend = backend;
    req.run.inject = faults.iter().map(|f| (*f).to_owned()).collect();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(simulate(&req, Arc::new(AtomicBool::new(false)), |_, _| {}))
        .expect("the run starts")
}

fn histogram_rows(dir: &Path) -> usize {
    let h: ndarray::Array2<u32> =
        ndarray_npy::read_npy(dir.join("histograms.npy")).expect("histograms");
    h.nrows()
}

#[test]
fn emulated_and_simulated_backends_record_identical_histograms() {
    let a = tempfile::tempdir().expect("tempdir");
    let b = tempfile::tempdir().expect("tempdir");
    let sim = run(Backend::Sim, &[], 21, a.path());
    let emu = run(Backend::Emulated, &[], 21, b.path());
    assert_eq!(emu.status, RunStatus::Succeeded, "{:?}", emu.error);
    assert_eq!(emu.backend, "emulated");
    for f in ["patterns.npy", "histograms.npy"] {
        assert_eq!(
            std::fs::read(a.path().join(f)).expect("a"),
            std::fs::read(b.path().join(f)).expect("b"),
            "{f}"
        );
    }
    assert_eq!(sim.slices.len(), emu.slices.len());
    let safety = emu.safety.expect("make-safe");
    assert!(safety.laser_disarmed && safety.dmd_parked, "{safety:?}");
    let spec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(b.path().join("spec.json")).expect("spec"))
            .expect("json");
    let backends: Vec<&str> = spec["devices"]
        .as_array()
        .expect("devices")
        .iter()
        .filter_map(|d| d["backend"].as_str())
        .collect();
    assert_eq!(backends.len(), 3, "{backends:?}");
}

/// (fault, device, operation, error kind): the run fails there, keeps what came before and
/// makes the rig safe.
const FAILING: [(&str, &str, &str, &str); 11] = [
    ("usb-disconnect@20", "dmd", "load_frame", "disconnected"),
    ("usb-timeout@10", "dmd", "load_frame", "timeout"),
    ("usb-stall@10", "dmd", "load_frame", "device"),
    ("serial-timeout@10", "pulser", "fire", "timeout"),
    ("serial-garbled@10", "pulser", "fire", "protocol"),
    ("serial-partial@10", "pulser", "fire", "protocol"),
    ("pulser-error@10", "pulser", "fire", "device"),
    ("serial-disconnect@10", "pulser", "fire", "disconnected"),
    ("frame-crc@20", "detector", "end_pattern", "protocol"),
    ("frame-drop@20", "detector", "end_pattern", "protocol"),
    ("frame-timeout@20", "detector", "end_pattern", "timeout"),
];

#[test]
fn every_injected_fault_ends_the_run_safely_and_keeps_the_data() {
    for (fault, device, operation, kind) in FAILING {
        let dir = tempfile::tempdir().expect("tempdir");
        let s = run(Backend::Emulated, &[fault], 4, dir.path());
        let at: usize = fault
            .split('@')
            .nth(1)
            .and_then(|n| n.parse().ok())
            .expect("pattern");
        assert_eq!(s.status, RunStatus::Failed, "{fault}");
        assert_eq!(
            s.patterns_completed, at,
            "{fault}: every pattern before the fault is kept"
        );
        assert_eq!(histogram_rows(dir.path()), at, "{fault}");
        let e = s.error.as_ref().expect("error recorded");
        assert_eq!(
            (e.device.as_str(), e.operation.as_str(), e.kind.as_str()),
            (device, operation, kind),
            "{fault}: {e:?}"
        );
        assert_eq!(e.pattern, Some(at as u64), "{fault}");
        let safety = s.safety.as_ref().expect("make-safe ran");
        assert!(safety.at_unix_s > 0.0);
        if fault.starts_with("serial-disconnect") {
            // The pulser's port is gone: the disarm cannot be confirmed, and the report says so.
            assert!(
                !safety.laser_disarmed && !safety.errors.is_empty(),
                "{fault}: {safety:?}"
            );
        } else {
            assert!(safety.laser_disarmed, "{fault}: {safety:?}");
        }
        if fault.starts_with("usb-disconnect") {
            assert!(!safety.dmd_parked, "a vanished DMD cannot be parked");
        }
        // The partial folder still reconstructs.
        r3dcgi::run::reconstruct_folder(dir.path(), None, None).expect("reconstructs");
    }
}

#[test]
fn a_saturated_pattern_is_kept_flagged_and_left_out_of_the_image() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = run(Backend::Emulated, &["frame-saturate@5"], 4, dir.path());
    assert_eq!(s.status, RunStatus::Succeeded);
    assert_eq!(s.patterns_completed, s.patterns);
    let flags: ndarray::Array1<u8> =
        ndarray_npy::read_npy(dir.path().join("saturated.npy")).expect("flags");
    assert_eq!(flags.iter().map(|&f| usize::from(f)).sum::<usize>(), 1);
    assert_eq!(flags[5], 1);
    assert_eq!(s.slices[0].patterns_saturated, 1);
}

#[test]
fn faults_need_the_emulated_backend() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut req = request(
        "pentagram",
        LayoutSpec::cartesian(16, 16, 25.0),
        0.5,
        1,
        dir.path(),
    );
    req.run.inject = vec!["frame-crc@1".into()];
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    let err = rt
        .block_on(simulate(&req, Arc::new(AtomicBool::new(false)), |_, _| {}))
        .expect_err("sim has no emulators");
    assert!(err.to_string().contains("--backend emulated"), "{err}");
}

/// The engine on the emulated rig with a DG645, stopped midway from outside: the make-safe
/// leaves the DG645 unable to fire, as the emulator (written from the SRS manual) judges it and
/// as the unit itself reports.
#[test]
fn a_dg645_run_stopped_midway_leaves_the_laser_silent() {
    use r3dcgi::acquire::acquire;
    use r3dcgi::run::{forward_model, prepare};
    use r3dcgi_sim::emulated::{EmulatedRig, EmulatedRigOptions, PulserModel};
    use r3dcgi_sim::faults::FaultPlan;
    use r3dcgi_sim::scene::Scene;
    use r3dcgi_sim::SimWorld;
    use std::sync::atomic::Ordering;

    let dir = tempfile::tempdir().expect("tempdir");
    let mut req = request(
        "pentagram",
        LayoutSpec::cartesian(16, 16, 25.0),
        0.5,
        7,
        dir.path(),
    );
    req.backend = Backend::Emulated;
    let prepared = prepare(&req, Scene::load(&req.scene).expect("scene")).expect("prepare");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(async {
        let model = forward_model(&prepared).expect("model");
        let world = SimWorld::new(model, prepared.spec.noise_seed, prepared.spec.timing);
        let mut emulated = EmulatedRig::start_with(
            &world,
            FaultPlan::none(),
            EmulatedRigOptions {
                pulser: PulserModel::Dg645,
                ..EmulatedRigOptions::default()
            },
        )
        .await
        .expect("emulated rig with a DG645");
        assert!(!emulated.pulser.would_emit(), "silent after connect");
        let mut rig = emulated.take_rig().expect("drivers");
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let stop_after = 5;
        let outcome = acquire(
            &mut rig,
            &prepared.layout,
            &prepared.plan,
            stop,
            move |i, _| {
                if i + 1 >= stop_after {
                    flag.store(true, Ordering::SeqCst);
                }
            },
        )
        .await;
        assert_ne!(outcome.status, RunStatus::Succeeded, "the run was stopped");
        assert_eq!(outcome.histograms.len(), stop_after);
        assert!(outcome.safety.laser_disarmed, "{:?}", outcome.safety);
        assert!(
            emulated.pulser.bursts() >= stop_after as u64,
            "the DG645 fired while armed"
        );
        assert!(
            !emulated.pulser.would_emit(),
            "{}",
            emulated.pulser.emission_reason()
        );
        let status = rig.pulser.emission_status().await.expect("status");
        assert!(!status.can_emit, "{}: {:?}", status.reason, status.report);
    });
}
