//! `r3dcgi bench throughput`: how fast each stage runs, single-threaded.
//!
//! - `frame`: one full-frame reconstruction of the paper scene (four slices) from data already
//!   acquired: bucket extraction over the four slice windows, the correlation of every slice and
//!   its normalisation. Slice detection and the flat field are timed apart (`frame_setup`): they
//!   depend on the layout and the depths, not on the patterns, and a running acquisition
//!   computes them once.
//! - `streaming`: folding one pattern's histogram into the running reconstruction.
//! - `simulator`: simulated acquisition through the device traits, patterns per second.
//! - `solver`: `cgls` and `tv` on one slice.
//! - `upload`: the real D4100 driver against the byte-level emulator.

use crate::acquire::acquire;
use crate::error::{Error, Result};
use crate::imaging::layout::LayoutSpec;
use crate::imaging::patterns::PatternFamily;
use crate::imaging::recon::{HistogramSet, Method};
use crate::run::{self, Backend, PreparedRun, SimulateRequest};
use r3dcgi_drivers::{BinSettings, Dmd, DmdFrame};
use r3dcgi_sim::emulators::d4100::{EmulatedD4100, EmulatorOptions};
use r3dcgi_sim::{Scene, SimTiming};
use serde::Serialize;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;

/// USB 2.0 high-speed bulk ceiling: 13 packets of 512 bytes per 125 us microframe.
pub const USB2_BULK_BYTES_PER_S: f64 = 13.0 * 512.0 * 8000.0;

/// A simulated acquisition kept in memory.
pub struct Acquired {
    /// The run as prepared.
    pub prepared: PreparedRun,
    /// Its patterns.
    pub patterns: crate::imaging::patterns::PatternSet,
    /// Its histograms.
    pub histograms: HistogramSet,
    /// Wall time of the acquisition through the simulated rig, s.
    pub seconds: f64,
}

/// Simulates `layout` at `ratio` on `scene` (fast timing) and keeps the data in memory.
pub async fn acquire_in_memory(
    scene: &Scene,
    scene_name: &str,
    layout: LayoutSpec,
    ratio: f64,
    seed: u64,
    patterns: PatternFamily,
    method: Method,
) -> Result<Acquired> {
    let req = SimulateRequest {
        scene: scene_name.to_owned(),
        layout,
        sampling_ratio: ratio,
        seed,
        patterns,
        method,
        pulses_per_pattern: 1,
        repetition_rate_hz: run::DEFAULT_REPETITION_RATE_HZ,
        bins: BinSettings {
            bin_width_s: run::DEFAULT_BIN_WIDTH_S,
            bins: run::DEFAULT_BINS,
            offset_s: 0.0,
        },
        image_size: run::DEFAULT_IMAGE_SIZE,
        timing: SimTiming::Fast,
        backend: Backend::Sim,
        faults: Vec::new(),
        out: std::path::PathBuf::new(),
    };
    let prepared = run::prepare(&req, scene.clone())?;
    let (mut rig, _none) = run::open_sim_rig(&prepared, Backend::Sim, &[]).await?;
    let t = Instant::now();
    let outcome = acquire(
        &mut rig,
        &prepared.layout,
        &prepared.plan,
        Arc::new(AtomicBool::new(false)),
        |_, _| {},
    )
    .await;
    let seconds = t.elapsed().as_secs_f64();
    if let Some(e) = outcome.error {
        return Err(Error::invalid(
            "bench",
            format!("the simulated acquisition failed: {}", e.message),
        ));
    }
    let histograms = run::histogram_set(&outcome.histograms, req.bins.bins as usize);
    Ok(Acquired {
        prepared,
        patterns: outcome.patterns,
        histograms,
        seconds,
    })
}

/// `simulator`: patterns per second of the simulated acquisition.
#[derive(Debug, Clone, Serialize)]
pub struct SimulatorFigure {
    /// Patterns acquired.
    pub patterns: usize,
    /// Patterns per second through the simulated device traits (pattern generation, frame
    /// rendering, the forward model and Poisson noise).
    pub patterns_per_s: f64,
}

/// Measures the simulator on the paper scene, retina 8 x 40 at 40 mm, SR `ratio`.
pub async fn simulator(ratio: f64) -> Result<SimulatorFigure> {
    let scene = Scene::builtin("paper")?;
    let a = acquire_in_memory(
        &scene,
        "paper",
        LayoutSpec::retina(8, 40, 40.0),
        ratio,
        1,
        PatternFamily::Bernoulli,
        Method::Gi,
    )
    .await?;
    Ok(SimulatorFigure {
        patterns: a.patterns.len(),
        patterns_per_s: a.patterns.len() as f64 / a.seconds.max(1e-12),
    })
}

/// `upload`: the D4100 driver against the emulator.
#[derive(Debug, Clone, Serialize)]
pub struct UploadFigure {
    /// Frames uploaded and shown.
    pub frames: usize,
    /// Frames per second against the emulator (host side only: the emulator has no USB timing).
    pub frames_per_s: f64,
    /// Bulk bytes per frame (a 25 mm retina field: 760 rows).
    pub bytes_per_frame: f64,
    /// USB transfers per frame, upload and reset.
    pub transfers_per_frame: f64,
    /// Frames per second the USB 2.0 bulk ceiling allows for that many bytes.
    pub usb2_limit_frames_per_s: f64,
}

/// Uploads `frames` alternating frames over the rows a 25 mm field uses.
pub async fn upload(frames: usize) -> Result<UploadFigure> {
    let fail = |e: String| Error::invalid("bench", format!("upload: {e}"));
    let board = EmulatedD4100::new(EmulatorOptions::default());
    let mut dmd = board
        .connect_driver(r3dcgi_drivers::d4100::D4100Options::default())
        .await
        .map_err(|e| fail(e.to_string()))?;
    let mut a = DmdFrame::dark();
    let mut b = DmdFrame::dark();
    for r in 4..764 {
        for c in 132..892 {
            let h = (r * 1031 + c * 7919) % 13;
            a.set(r, c, h < 6);
            b.set(r, c, h >= 6);
        }
    }
    let t = Instant::now();
    let (mut bytes, mut transfers) = (0u64, 0u64);
    for i in 0..frames {
        dmd.load_frame(if i % 2 == 0 { &a } else { &b })
            .await
            .map_err(|e| fail(e.to_string()))?;
        dmd.show_loaded().await.map_err(|e| fail(e.to_string()))?;
        if let Some(s) = dmd.wire_stats_last_upload() {
            bytes += s.bulk_bytes as u64;
            transfers += (s.control_transfers + s.bulk_transfers) as u64 + 7;
        }
    }
    let secs = t.elapsed().as_secs_f64();
    let per_frame = bytes as f64 / frames.max(1) as f64;
    Ok(UploadFigure {
        frames,
        frames_per_s: frames as f64 / secs.max(1e-12),
        bytes_per_frame: per_frame,
        transfers_per_frame: transfers as f64 / frames.max(1) as f64,
        usb2_limit_frames_per_s: USB2_BULK_BYTES_PER_S / per_frame.max(1.0),
    })
}

/// The median of `repeats` timings of `f`, s.
pub fn median_time(repeats: usize, mut f: impl FnMut()) -> f64 {
    let mut t: Vec<f64> = (0..repeats.max(1))
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}
