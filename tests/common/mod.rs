//! Helpers shared by the integration tests.
#![allow(dead_code)]

pub mod daemon;

use r3dcgi::acquire::{AcquisitionPlan, LaserUse};
use r3dcgi::daemon::config::DeviceSelector;
use r3dcgi::daemon::hardware::{DeviceStatus, HardwareDevices};
use r3dcgi::imaging::layout::{Layout, LayoutSpec};
use r3dcgi::imaging::patterns::PatternFamily;
use r3dcgi::run::{simulate, RunRequest, SimulateRequest, Summary};
use r3dcgi_drivers::{BinSettings, MirrorSet, PulserSettings, TriggerSource};
use r3dcgi_sim::emulators::d4100::{EmulatedD4100, EmulatorOptions};
use r3dcgi_sim::{ForwardModel, Scene, SimTiming, SimWorld};
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;
use tokio::time::Instant;

/// The CLI's default time axis.
pub fn default_bins() -> BinSettings {
    BinSettings {
        bin_width_s: 100e-12,
        bins: 1024,
        offset_s: 0.0,
    }
}

/// A simulate request with the CLI's defaults.
pub fn request(
    scene: &str,
    layout: LayoutSpec,
    sampling_ratio: f64,
    seed: u64,
    out: &Path,
) -> SimulateRequest {
    SimulateRequest {
        run: RunRequest {
            sampling_ratio,
            seed,
            image_size: 64,
            ..RunRequest::new(layout)
        },
        scene: scene.to_owned(),
        timing: SimTiming::Fast,
        backend: r3dcgi::run::Backend::Sim,
        out: out.to_path_buf(),
    }
}

/// Runs a simulation to completion on a private runtime.
pub fn run(req: &SimulateRequest) -> Summary {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(simulate(req, Arc::new(AtomicBool::new(false)), |_, _| {}))
        .expect("simulation runs")
}

/// Reads an f32 2-D array from a run folder.
pub fn read_f32(path: &Path) -> ndarray::Array2<f32> {
    ndarray_npy::read_npy(path).expect("readable npy")
}

/// Pearson correlation of two equally long slices.
pub fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let ma = a.iter().sum::<f64>() / n;
    let mb = b.iter().sum::<f64>() / n;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma) * (x - ma);
        sbb += (y - mb) * (y - mb);
    }
    if saa == 0.0 || sbb == 0.0 {
        0.0
    } else {
        sab / (saa * sbb).sqrt()
    }
}

/// The first slice of a run whose detector saturates: saturated patterns are counted and
/// dropped, every pattern is either used or saturated, and a slice left with fewer than two
/// patterns says that saturation emptied it.
pub fn assert_saturation_accounted(summary: &Summary) {
    assert!(!summary.slices.is_empty());
    let s = &summary.slices[0];
    assert!(s.patterns_saturated > 0, "{s:?}");
    assert_eq!(s.patterns_saturated + s.patterns_used, summary.patterns);
    if s.patterns_used < 2 {
        assert!(
            s.empty
                && s.empty_reason
                    .as_deref()
                    .is_some_and(|r| r.contains("saturated"))
        );
    }
}

/// A device section of the daemon's config holding only `s` as its selector.
pub fn selector(s: &str) -> Option<DeviceSelector> {
    Some(DeviceSelector {
        selector: s.to_owned(),
        ..DeviceSelector::default()
    })
}

/// A small world for the hardware-backend tests: the pentagram seen through an 8 x 8 Cartesian
/// layout over 25 mm, on the time axis `bins`, with the default instrument.
pub fn pentagram_world(bins: BinSettings, noise_seed: u64) -> (SimWorld, Layout) {
    scene_world(
        &Scene::load("pentagram").expect("built-in scene"),
        bins,
        noise_seed,
    )
}

/// `scene` in front of the simulated rig, as [`pentagram_world`] sees the pentagram.
pub fn scene_world(scene: &Scene, bins: BinSettings, noise_seed: u64) -> (SimWorld, Layout) {
    let layout = LayoutSpec::cartesian(8, 8, 25.0).build().expect("layout");
    let hints: Vec<MirrorSet> = layout.cells().iter().map(|c| c.mirrors.clone()).collect();
    let model = ForwardModel::new(
        scene,
        &Default::default(),
        layout.projection(),
        &hints,
        bins,
    )
    .expect("forward model");
    (SimWorld::new(model, noise_seed, SimTiming::Fast), layout)
}

/// An emulated D4100 board whose mirrors light `world`.
pub fn emulated_d4100(world: &SimWorld) -> EmulatedD4100 {
    EmulatedD4100::new(EmulatorOptions {
        world: Some(world.clone()),
        ..EmulatorOptions::default()
    })
}

/// A software-triggered burst of `pulses_per_trigger` pulses of `width_s` at 10 kHz.
pub fn software_pulses(pulses_per_trigger: u32, width_s: f64) -> PulserSettings {
    PulserSettings {
        period_s: 1e-4,
        pulses_per_trigger,
        trigger: TriggerSource::Software,
        width_s,
        delay_s: 0.0,
    }
}

/// `patterns` Bernoulli patterns (from `seed`) on the time axis `bins`, one 10 ns pulse each,
/// with the laser emitting: what a hardware-backend acquisition test runs.
pub fn bernoulli_plan(patterns: usize, seed: u64, bins: BinSettings) -> AcquisitionPlan {
    AcquisitionPlan {
        patterns,
        seed,
        family: PatternFamily::Bernoulli,
        pulser: software_pulses(1, 1e-8),
        bins,
        laser: LaserUse::Emit,
    }
}

/// Polls the hardware backend's device status until `done` holds, failing the test (naming
/// `what` and the last status) after `wait`.
pub async fn wait_for_devices(
    hw: &HardwareDevices,
    what: &str,
    wait: Duration,
    done: impl Fn(&[DeviceStatus]) -> bool,
) -> Vec<DeviceStatus> {
    let deadline = Instant::now() + wait;
    loop {
        let status = hw.status();
        if done(&status) {
            return status;
        }
        assert!(
            Instant::now() < deadline,
            "gave up waiting for {what}: {status:#?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
