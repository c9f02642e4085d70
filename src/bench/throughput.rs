//! `r3dcgi bench throughput`: how fast each stage runs, single-threaded, and with rayon's threads
//! where they help.
//!
//! - `frame`: one full-frame reconstruction of the paper scene (four slices) from data already
//!   acquired: bucket extraction over the four slice windows, the correlation of every slice and
//!   its normalisation. Slice detection and the flat field are timed apart (`setup_seconds`):
//!   they depend on the summed histogram, the layout and the depths, not on the correlation, and
//!   a running acquisition computes them once.
//! - `streaming`: folding one pattern's histogram into the running reconstruction (bucket
//!   extraction for four slices plus [`StreamingCorrelator::push`]).
//! - `simulator`: simulated acquisition through the device traits, patterns per second.
//! - `solver`: `cgls` and `tv` on one slice, with their `snr_db`, beside `gi` and the
//!   minimum-norm least-squares solution (the pseudo-inverse's answer, by CGLS to convergence).
//! - `upload`: the real D4100 driver against the byte-level emulator.
//!
//! Single-thread figures run inside a one-thread rayon pool; the `threads` figures in rayon's
//! global pool (one thread per core).

use crate::acquire::acquire;
use crate::error::{Error, Result};
use crate::imaging::kernels::{
    lit_sums_counts_parallel, lit_sums_parallel, StreamingCorrelator, MAX_COUNT_WEIGHT,
};
use crate::imaging::layout::LayoutSpec;
use crate::imaging::metrics::image_metrics;
use crate::imaging::patterns::PatternFamily;
use crate::imaging::recon::{
    frame_buckets, plan_frame, reconstruct_planned, slice_buckets, HistogramSet, Method,
    ReconSettings,
};
use crate::imaging::solvers::{cgls, CellProblem, CglsOptions};
use crate::run::{self, Backend, PreparedRun, RunRequest, SimulateRequest};
use r3dcgi_drivers::{Dmd, DmdFrame};
use r3dcgi_sim::emulators::d4100::{EmulatedD4100, EmulatorOptions};
use r3dcgi_sim::truth::{matching_distance, truth_cells};
use r3dcgi_sim::{Scene, SimTiming};
use serde::Serialize;
use std::collections::BTreeMap;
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
        run: RunRequest {
            layout,
            sampling_ratio: ratio,
            seed,
            patterns,
            method,
            pulses_per_pattern: 1,
            repetition_rate_hz: run::DEFAULT_REPETITION_RATE_HZ,
            image_size: run::DEFAULT_IMAGE_SIZE,
            bins: run::DEFAULT_BINS,
            bin_width_ps: run::DEFAULT_BIN_WIDTH_S * 1e12,
            offset_ns: 0.0,
            pulse_energy_j: None,
            inject: Vec::new(),
            true_instrument: None,
            calibration: None,
        },
        scene: scene_name.to_owned(),
        timing: SimTiming::Fast,
        backend: Backend::Sim,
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
    let histograms = run::histogram_set(&outcome.histograms, req.run.bins as usize);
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

/// One upload case: a layout's patterns through the real D4100 driver into the emulator, with
/// every transfer charged its modelled USB 2.0 bus time ([`BusModel::default`]).
#[derive(Debug, Clone, Serialize)]
pub struct UploadCase {
    /// Patterns measured (after the warm-up ones).
    pub patterns: usize,
    /// Bulk bytes per pattern on the wire (padding included), steady state.
    pub bytes_per_pattern: f64,
    /// Control transfers per pattern (upload and mirror switch), steady state.
    pub control_transfers_per_pattern: f64,
    /// Bulk transfers per pattern, steady state.
    pub bulk_transfers_per_pattern: f64,
    /// Patterns per second the modelled bus time allows (every transfer synchronous).
    pub modelled_patterns_per_s: f64,
    /// Patterns per second of host time against the emulator (no USB latency at all).
    pub host_patterns_per_s: f64,
    /// Patterns per second the bulk ceiling alone allows for `bytes_per_pattern`.
    pub bus_limit_patterns_per_s: f64,
    /// `modelled_patterns_per_s` over `bus_limit_patterns_per_s`.
    pub bus_limit_fraction: f64,
}

/// `upload`: the D4100 driver against the emulator.
#[derive(Debug, Clone, Serialize)]
pub struct UploadFigure {
    /// Frames uploaded and shown (the `retina_8x40` case).
    pub frames: usize,
    /// Frames per second of host time (the `retina_8x40` case).
    pub frames_per_s: f64,
    /// Bulk bytes per frame (the `retina_8x40` case).
    pub bytes_per_frame: f64,
    /// USB transfers per frame, upload and reset (the `retina_8x40` case).
    pub transfers_per_frame: f64,
    /// Frames per second the USB 2.0 bulk ceiling allows for that many bytes.
    pub usb2_limit_frames_per_s: f64,
    /// The retina 8 x 40 layout over a 25 mm field.
    pub retina_8x40: UploadCase,
    /// The 64 x 64 Cartesian layout (default field).
    pub cartesian_64x64: UploadCase,
    /// `retina_8x40` with the lean stream (see [`upload_case`]).
    pub retina_8x40_streamed: UploadCase,
    /// `cartesian_64x64` with the lean stream.
    pub cartesian_64x64_streamed: UploadCase,
}

/// Patterns uploaded before the steady-state count starts (the first frame after connect
/// writes every register).
const UPLOAD_WARMUP: usize = 2;

/// Uploads `patterns` Bernoulli patterns of `spec` (seed `seed`) and shows each, with the
/// driver's default options (TI's reset repetition and pacing, TI's per-fill FIFO clear), or
/// with `streamed` the lean stream (one switch cycle, no pacing, the FIFO shared between
/// fills): the fastest the device model allows, untested on hardware. Host pauses count as bus
/// time, since the bus idles through them.
pub async fn upload_case(
    spec: &LayoutSpec,
    patterns: usize,
    seed: u64,
    streamed: bool,
) -> Result<UploadCase> {
    use r3dcgi_drivers::usb::{BusModel, BusTimedTransport, UsbTransport};
    let fail = |e: String| Error::invalid("bench", format!("upload: {e}"));
    let layout = crate::imaging::layout::Layout::new(spec)
        .map_err(|e| Error::invalid("bench", format!("upload layout: {e}")))?;
    let model = BusModel::default();
    let board = EmulatedD4100::new(EmulatorOptions::default());
    let tally = Arc::new(std::sync::Mutex::new(
        r3dcgi_drivers::usb::BusTally::default(),
    ));
    let opener = board.opener();
    let charged = tally.clone();
    let timed: r3dcgi_drivers::d4100::UsbOpener = Box::new(move || {
        opener().map(|t| {
            Box::new(BusTimedTransport::sharing(t, model, charged.clone())) as Box<dyn UsbTransport>
        })
    });
    let mut dmd = r3dcgi_drivers::d4100::D4100::with_opener(timed, upload_options(streamed))
        .await
        .map_err(|e| fail(e.to_string()))?;
    let words = layout.len().div_ceil(64);
    let total = patterns.max(1) + UPLOAD_WARMUP;
    let mut frames = Vec::with_capacity(total);
    let mut bits = vec![0u64; words];
    for m in 0..total {
        crate::imaging::patterns::pattern_bits(
            PatternFamily::Bernoulli,
            seed,
            m as u64,
            layout.len(),
            &mut bits,
        );
        let mut frame = DmdFrame::dark();
        crate::imaging::patterns::render_frame(&layout, &bits, &mut frame);
        frames.push(frame);
    }
    let read = |t: &std::sync::Mutex<r3dcgi_drivers::usb::BusTally>| {
        *t.lock().unwrap_or_else(|p| p.into_inner())
    };
    let mut start = read(&tally);
    let mut paused = dmd.pauses().total;
    let mut t = Instant::now();
    for (m, frame) in frames.iter().enumerate() {
        if m == UPLOAD_WARMUP {
            start = read(&tally);
            paused = dmd.pauses().total;
            t = Instant::now();
        }
        dmd.load_frame(frame)
            .await
            .map_err(|e| fail(e.to_string()))?;
        dmd.show_loaded().await.map_err(|e| fail(e.to_string()))?;
        if board.displayed() != *frame {
            return Err(fail(format!(
                "pattern {m}: the mirrors do not show the frame"
            )));
        }
    }
    let host = t.elapsed().as_secs_f64();
    let d = read(&tally).since(&start);
    let n = (total - UPLOAD_WARMUP) as f64;
    let bytes = d.bulk_bytes as f64 / n;
    let pauses = dmd.pauses().total.saturating_sub(paused).as_secs_f64();
    let modelled = n / (d.seconds() + pauses).max(1e-12);
    let limit = model.bulk_bytes_per_s() / bytes.max(1.0);
    Ok(UploadCase {
        patterns: total - UPLOAD_WARMUP,
        bytes_per_pattern: bytes,
        control_transfers_per_pattern: d.control_transfers as f64 / n,
        bulk_transfers_per_pattern: d.bulk_transfers as f64 / n,
        modelled_patterns_per_s: modelled,
        host_patterns_per_s: n / host.max(1e-12),
        bus_limit_patterns_per_s: limit,
        bus_limit_fraction: modelled / limit,
    })
}

/// The driver options of an upload case (see [`upload_case`]).
fn upload_options(streamed: bool) -> r3dcgi_drivers::d4100::D4100Options {
    use r3dcgi_drivers::d4100::protocol::{BlockCycles, LoadStrategy, Pacing};
    let mut options = r3dcgi_drivers::d4100::D4100Options {
        backend: "emulated".into(),
        ..r3dcgi_drivers::d4100::D4100Options::default()
    };
    if streamed {
        options.block_cycles = BlockCycles::streamed();
        options.pacing = Pacing::none();
        options.config.strategy = LoadStrategy::SharedFifo;
    }
    options
}

/// The upload cases: retina 8 x 40 over a 25 mm field, Cartesian 64 x 64, each with the
/// driver's default options and with the lean stream.
pub async fn upload(frames: usize, seed: u64) -> Result<UploadFigure> {
    let retina_spec = LayoutSpec::retina(8, 40, 25.0);
    let cartesian_spec = LayoutSpec::cartesian(64, 64, 25.0);
    let retina = upload_case(&retina_spec, frames, seed, false).await?;
    let cartesian = upload_case(&cartesian_spec, frames, seed, false).await?;
    let retina_streamed = upload_case(&retina_spec, frames, seed, true).await?;
    let cartesian_streamed = upload_case(&cartesian_spec, frames, seed, true).await?;
    Ok(UploadFigure {
        frames: retina.patterns,
        frames_per_s: retina.host_patterns_per_s,
        bytes_per_frame: retina.bytes_per_pattern,
        transfers_per_frame: retina.control_transfers_per_pattern
            + retina.bulk_transfers_per_pattern,
        usb2_limit_frames_per_s: retina.bus_limit_patterns_per_s,
        retina_8x40: retina,
        cartesian_64x64: cartesian,
        retina_8x40_streamed: retina_streamed,
        cartesian_64x64_streamed: cartesian_streamed,
    })
}

/// The median of `repeats` timings of `f`, s, after one untimed call (first-touch page faults
/// and cold caches belong to no repeat).
pub fn median_time(repeats: usize, mut f: impl FnMut()) -> f64 {
    f();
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

/// The paper's Table 4: single-frame reconstruction times, s.
pub const PAPER_RETINA_8X40_S: f64 = 0.0670;
/// The paper's Table 4, T-3DCGI 64 x 64.
pub const PAPER_CARTESIAN_64X64_S: f64 = 0.3837;

/// What to measure and how often.
#[derive(Debug, Clone)]
pub struct ThroughputOptions {
    /// Timed repeats per figure (the median is reported).
    pub repeats: usize,
    /// Sampling ratio of the frame, streaming and solver cases (the paper's Table 4: 0.5).
    pub sampling_ratio: f64,
    /// Sampling ratio of the simulator run (long enough to time).
    pub simulator_sampling_ratio: f64,
    /// Frames of the upload figure.
    pub upload_frames: usize,
    /// Pattern seed.
    pub seed: u64,
}

impl Default for ThroughputOptions {
    fn default() -> Self {
        Self {
            repeats: 21,
            sampling_ratio: 0.5,
            simulator_sampling_ratio: 20.0,
            upload_frames: 300,
            seed: 1,
        }
    }
}

/// One full-frame reconstruction.
#[derive(Debug, Clone, Serialize)]
pub struct FrameFigure {
    /// Median wall time of the reconstruction of every slice (GI), s.
    pub seconds: f64,
    /// Median wall time of slice detection and the flat fields, s.
    pub setup_seconds: f64,
    /// Of `seconds`: the bucket pass alone (every slice's window summed from the histograms), s.
    pub bucket_seconds: f64,
    /// Of `seconds`: the correlation kernel alone (lit counts and one weighted sum per slice
    /// over all patterns; the exact integer kernel when the buckets are small counts), s.
    pub kernel_seconds: f64,
    /// Patterns of the frame.
    pub patterns: usize,
    /// Cells of the layout.
    pub cells: usize,
    /// Slices found and reconstructed.
    pub slices: usize,
    /// The paper's figure for this case, s, where it gives one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub paper_seconds: Option<f64>,
    /// The paper's time over ours.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub speedup_over_paper: Option<f64>,
}

/// Streaming: one pattern folded in.
#[derive(Debug, Clone, Serialize)]
pub struct StreamingFigure {
    /// Median over repeats of (time to fold every pattern) / patterns, s.
    pub seconds_per_pattern: f64,
    /// Time to turn the running sums into the four slices' cell estimates once, s.
    pub snapshot_seconds: f64,
    /// Patterns folded per repeat.
    pub patterns: usize,
    /// Slices per pattern.
    pub slices: usize,
    /// The largest relative difference between the streamed and the batch GI estimates.
    pub max_relative_difference: f64,
}

/// One solver on one slice.
#[derive(Debug, Clone, Serialize)]
pub struct SolverFigure {
    /// Median wall time, s.
    pub seconds: f64,
    /// Image error against the truth, dB (null when the slice has no truth).
    pub snr_db: Option<f64>,
}

/// Everything `r3dcgi bench throughput` measures.
#[derive(Debug, Clone, Serialize)]
pub struct ThroughputReport {
    /// The machine and build.
    pub machine: String,
    /// Threads of rayon's global pool (the `threads` figures).
    pub thread_count: usize,
    /// Full frames, single thread.
    pub frame: BTreeMap<String, FrameFigure>,
    /// Streaming, single thread.
    pub streaming: BTreeMap<String, StreamingFigure>,
    /// Solvers, single thread: `cgls_64x64`, `tv_64x64`, and for comparison `gi_64x64` and
    /// `pinv_64x64`.
    pub solver: BTreeMap<String, SolverFigure>,
    /// The simulator.
    pub simulator: SimulatorFigure,
    /// D4100 upload.
    pub upload: UploadFigure,
    /// The figures that rayon's threads change, under the same keys.
    pub threads: ThreadFigures,
}

/// Multi-thread figures.
#[derive(Debug, Clone, Serialize)]
pub struct ThreadFigures {
    /// Full frames with the correlation split over rayon's pool.
    pub frame: BTreeMap<String, FrameFigure>,
}

fn single_thread_pool() -> Result<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .map_err(|e| Error::invalid("bench", format!("cannot build a one-thread pool: {e}")))
}

fn settings_for(prepared: &PreparedRun, method: Method) -> ReconSettings<'_> {
    run::recon_settings(
        &prepared.layout,
        prepared.response(),
        &prepared.spec,
        method,
    )
}

/// The paper's Table 4 cases over its 25 mm field (§3.3), on the paper scene's four depths.
pub fn frame_cases() -> Vec<(String, LayoutSpec, Option<f64>)> {
    vec![
        (
            "retina_8x40".into(),
            LayoutSpec::retina(8, 40, 25.0),
            Some(PAPER_RETINA_8X40_S),
        ),
        (
            "retina_12x60".into(),
            LayoutSpec::retina(12, 60, 25.0),
            None,
        ),
        (
            "retina_16x80".into(),
            LayoutSpec::retina(16, 80, 25.0),
            None,
        ),
        (
            "cartesian_64x64".into(),
            LayoutSpec::cartesian(64, 64, 25.0),
            Some(PAPER_CARTESIAN_64X64_S),
        ),
    ]
}

fn frame_figure(
    data: &Acquired,
    repeats: usize,
    paper: Option<f64>,
    pool: Option<&rayon::ThreadPool>,
) -> FrameFigure {
    let settings = settings_for(&data.prepared, Method::Gi);
    let run = || {
        let setup_seconds = median_time(repeats, || {
            std::hint::black_box(plan_frame(&settings, &data.histograms));
        });
        let plan = plan_frame(&settings, &data.histograms);
        let seconds = median_time(repeats, || {
            std::hint::black_box(reconstruct_planned(
                &settings,
                &plan,
                &data.patterns,
                &data.histograms,
            ));
        });
        let m = data.patterns.len();
        let bucket_seconds = median_time(repeats, || {
            std::hint::black_box(frame_buckets(&settings, &plan, &data.histograms, m));
        });
        let buckets = frame_buckets(&settings, &plan, &data.histograms, m);
        let used = buckets.first().map(|(u, _)| u.clone()).unwrap_or_default();
        let weights: Vec<Vec<f64>> = buckets
            .iter()
            .map(|(_, b)| {
                let mean = b.iter().sum::<f64>() / b.len().max(1) as f64;
                b.iter().map(|x| x - mean).collect()
            })
            .filter(|w: &Vec<f64>| w.len() == used.len())
            .collect();
        let refs: Vec<&[f64]> = weights.iter().map(Vec::as_slice).collect();
        // The kernel GI runs: the exact integer one when the buckets are small photon counts.
        let counts: Vec<Vec<u64>> = buckets
            .iter()
            .map(|(_, b)| b.iter().map(|&x| x as u64).collect())
            .filter(|c: &Vec<u64>| c.len() == used.len())
            .collect();
        let count_refs: Vec<&[u64]> = counts.iter().map(Vec::as_slice).collect();
        let integer = counts.iter().flatten().all(|&c| c <= MAX_COUNT_WEIGHT);
        let kernel_seconds = median_time(repeats, || {
            if integer {
                std::hint::black_box(
                    lit_sums_counts_parallel(&data.patterns, &used, &count_refs).ok(),
                );
            } else {
                std::hint::black_box(lit_sums_parallel(&data.patterns, &used, &refs).ok());
            }
        });
        (
            setup_seconds,
            seconds,
            bucket_seconds,
            kernel_seconds,
            plan.slices.len(),
        )
    };
    let (setup_seconds, seconds, bucket_seconds, kernel_seconds, slices) = match pool {
        Some(p) => p.install(run),
        None => run(),
    };
    FrameFigure {
        seconds,
        setup_seconds,
        bucket_seconds,
        kernel_seconds,
        patterns: data.patterns.len(),
        cells: data.patterns.cells(),
        slices,
        paper_seconds: paper,
        speedup_over_paper: paper.map(|p| p / seconds.max(1e-12)),
    }
}

fn streaming_figure(data: &Acquired, repeats: usize) -> Result<StreamingFigure> {
    let settings = settings_for(&data.prepared, Method::Gi);
    let plan = plan_frame(&settings, &data.histograms);
    let windows: Vec<(usize, usize)> = plan
        .slices
        .iter()
        .map(|s| (s.window.first_bin, s.window.end_bin))
        .collect();
    let (patterns, histograms) = (&data.patterns, &data.histograms);
    let m = patterns.len().min(histograms.len());
    let fold_all = || -> Result<StreamingCorrelator> {
        let mut correlator = StreamingCorrelator::new(patterns.cells(), windows.len());
        let mut buckets = vec![0f64; windows.len()];
        for i in 0..m {
            let row = histograms.row(i);
            for (b, &(first, end)) in buckets.iter_mut().zip(&windows) {
                *b = row
                    .get(first..end)
                    .map_or(0, |w| w.iter().map(|&c| u64::from(c)).sum::<u64>())
                    as f64;
            }
            correlator
                .push(patterns.pattern(i), &buckets)
                .map_err(|e| Error::invalid("bench", format!("streaming: {e}")))?;
        }
        Ok(correlator)
    };
    let mut failure = None;
    let seconds = median_time(repeats, || {
        if let Err(e) = fold_all() {
            failure = Some(e);
        }
    });
    if let Some(e) = failure {
        return Err(e);
    }
    let correlator = fold_all()?;
    let snapshot_seconds = median_time(repeats, || {
        std::hint::black_box(correlator.snapshot());
    });
    // The streamed correlation must be the batch one: compare the centred numerators.
    let snapshot = correlator.snapshot();
    let batch = reconstruct_planned(&settings, &plan, patterns, histograms);
    let mut max_relative_difference: f64 = 0.0;
    for ((slice, stats), result) in plan.slices.iter().zip(&snapshot.slices).zip(&batch) {
        if result.empty_reason.is_some() {
            continue;
        }
        let mf = stats.patterns as f64;
        let scale = result.cells.iter().fold(0f64, |a, v| a.max(v.abs()));
        for c in 0..patterns.cells() {
            let x = f64::from(stats.lit[c]) / mf;
            let var_c = x * (1.0 - x);
            if var_c > 0.0 && slice.flat[c] > 0.0 {
                let streamed = stats.numerator[c] / mf / (var_c * slice.flat[c] * slice.scale);
                let d = (streamed - result.cells[c]).abs() / scale.max(f64::MIN_POSITIVE);
                max_relative_difference = max_relative_difference.max(d);
            }
        }
    }
    Ok(StreamingFigure {
        seconds_per_pattern: seconds / m.max(1) as f64,
        snapshot_seconds,
        patterns: m,
        slices: windows.len(),
        max_relative_difference,
    })
}

/// `solver`: cgls, tv, gi and the minimum-norm least-squares solution on one slice of the
/// pentagram scene, cartesian 64 x 64 over the 25 mm field.
async fn solver_figures(
    options: &ThroughputOptions,
    pool: &rayon::ThreadPool,
) -> Result<BTreeMap<String, SolverFigure>> {
    let scene = Scene::builtin("pentagram")?;
    let data = acquire_in_memory(
        &scene,
        "pentagram",
        LayoutSpec::cartesian(64, 64, 25.0),
        options.sampling_ratio,
        options.seed,
        PatternFamily::Bernoulli,
        Method::Gi,
    )
    .await?;
    let prepared = &data.prepared;
    let mut plan = plan_frame(&settings_for(prepared, Method::Gi), &data.histograms);
    // The slice of the target; the pentagram scene has one.
    plan.slices
        .retain(|s| matching_distance(&prepared.scene, s.window.depth_m).is_some());
    plan.slices.truncate(1);
    let Some(slice) = plan.slices.first().cloned() else {
        return Err(Error::invalid(
            "bench",
            "solver: the pentagram's slice was not found in the simulated data",
        ));
    };
    let distance = matching_distance(&prepared.scene, slice.window.depth_m);
    let truth = truth_cells(
        prepared.layout.mirror_sets(),
        prepared.layout.projection(),
        &prepared.scene,
        distance,
    );
    let mut out = BTreeMap::new();
    pool.install(|| {
        for method in [Method::Gi, Method::Cgls, Method::Tv] {
            let settings = settings_for(prepared, method);
            let seconds = median_time(options.repeats.min(11), || {
                std::hint::black_box(reconstruct_planned(
                    &settings,
                    &plan,
                    &data.patterns,
                    &data.histograms,
                ));
            });
            let result = reconstruct_planned(&settings, &plan, &data.patterns, &data.histograms);
            let snr_db = result
                .first()
                .and_then(|r| image_metrics(&r.cells, &truth).snr_db);
            out.insert(
                format!("{}_64x64", method.as_str()),
                SolverFigure { seconds, snr_db },
            );
        }
        // The pseudo-inverse's answer: CGLS from zero without early stopping converges to the
        // minimum-norm least-squares solution (in the solver's column scaling).
        let settings = settings_for(prepared, Method::Cgls);
        let (used, bucket) = slice_buckets(
            &settings,
            &data.histograms,
            data.patterns.len(),
            &slice.window,
        );
        let converged = CglsOptions {
            max_iterations: 2000,
            discrepancy: None,
            tolerance: 1e-12,
            ..CglsOptions::default()
        };
        let mut cells = Vec::new();
        let seconds = median_time(3, || {
            let problem =
                CellProblem::new(&data.patterns, &used, &bucket, &slice.flat, slice.scale);
            cells = cgls(&problem, &converged).cells;
        });
        out.insert(
            "pinv_64x64".into(),
            SolverFigure {
                seconds,
                snr_db: image_metrics(&cells, &truth).snr_db,
            },
        );
    });
    Ok(out)
}

/// Runs every figure. `progress(stage)` names each stage as it starts.
pub async fn throughput(
    options: &ThroughputOptions,
    mut progress: impl FnMut(&str) + Send,
) -> Result<ThroughputReport> {
    if options.repeats == 0 {
        return Err(Error::invalid("repeats", "must be at least 1"));
    }
    let pool = single_thread_pool()?;
    let scene = Scene::builtin("paper")?;
    let mut frame = BTreeMap::new();
    let mut threaded = BTreeMap::new();
    let mut streaming = BTreeMap::new();
    for (name, spec, paper) in frame_cases() {
        progress(&format!("frame {name}"));
        let data = acquire_in_memory(
            &scene,
            "paper",
            spec,
            options.sampling_ratio,
            options.seed,
            PatternFamily::Bernoulli,
            Method::Gi,
        )
        .await?;
        frame.insert(
            name.clone(),
            frame_figure(&data, options.repeats, paper, Some(&pool)),
        );
        threaded.insert(
            name.clone(),
            frame_figure(&data, options.repeats, paper, None),
        );
        if name == "retina_8x40" || name == "cartesian_64x64" {
            progress(&format!("streaming {name}"));
            let figure = pool.install(|| streaming_figure(&data, options.repeats))?;
            streaming.insert(name, figure);
        }
    }
    progress("solver");
    let solver = solver_figures(options, &pool).await?;
    progress("simulator");
    let simulator = simulator(options.simulator_sampling_ratio).await?;
    progress("upload");
    let upload = upload(options.upload_frames, options.seed).await?;
    Ok(ThroughputReport {
        machine: super::speed_error::machine_description(),
        thread_count: rayon::current_num_threads(),
        frame,
        streaming,
        solver,
        simulator,
        upload,
        threads: ThreadFigures { frame: threaded },
    })
}
