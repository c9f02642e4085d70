//! Timings of the correlation kernels (`r3dcgi::imaging::kernels`) against the plain lit-bit
//! loop, on the two reference workloads: cartesian 64x64 at sampling ratio 0.5 and retina 8x40,
//! both with 4 slices. Run with `cargo run --release --example kernels_bench`.
//!
//! Every figure is the median of at least 21 repeats, single thread.

use r3dcgi::imaging::kernels::{
    lit_sums, lit_sums_counts, lit_sums_reference, pattern_sums, pattern_sums_reference,
    StreamingCorrelator,
};
use r3dcgi::imaging::patterns::PatternSet;
use std::hint::black_box;
use std::time::{Duration, Instant};

const REPEATS: usize = 31;
const SLICES: usize = 4;

struct Workload {
    name: &'static str,
    cells: usize,
    patterns: usize,
    target_frame: Duration,
    target_stream: Duration,
}

/// Median wall time of `f` over `repeats` runs (after one warm-up run).
fn median(repeats: usize, mut f: impl FnMut()) -> Duration {
    f();
    let mut times: Vec<Duration> = (0..repeats)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed()
        })
        .collect();
    times.sort_unstable();
    times[times.len() / 2]
}

/// Centred, slice-like weights: a smooth random walk per slice so the sums are not trivial.
fn weights(m: usize, slices: usize) -> Vec<Vec<f64>> {
    let mut x = 0x9e37_79b9_7f4a_7c15u64;
    (0..slices)
        .map(|_| {
            let v: Vec<f64> = (0..m)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    (x >> 11) as f64 / (1u64 << 53) as f64 * 1000.0
                })
                .collect();
            let mean = v.iter().sum::<f64>() / m.max(1) as f64;
            v.into_iter().map(|b| b - mean).collect()
        })
        .collect()
}

fn micros(d: Duration) -> f64 {
    d.as_secs_f64() * 1e6
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let workloads = [
        Workload {
            name: "cartesian 64x64, ratio 0.5",
            cells: 4096,
            patterns: 2048,
            target_frame: Duration::from_millis(1),
            target_stream: Duration::from_micros(10),
        },
        Workload {
            name: "retina 8x40",
            cells: 952,
            patterns: 476,
            target_frame: Duration::from_micros(100),
            target_stream: Duration::from_micros(2),
        },
    ];
    println!("kernels_bench: median of {REPEATS} repeats, single thread, {SLICES} slices");
    for w in &workloads {
        let set = PatternSet::bernoulli(42, w.patterns, w.cells);
        let used: Vec<usize> = (0..w.patterns).collect();
        let ws = weights(w.patterns, SLICES);
        let refs: Vec<&[f64]> = ws.iter().map(|v| &v[..]).collect();
        let flat: Vec<f64> = (0..w.cells).map(|c| 1.0 + (c % 7) as f64 * 0.1).collect();
        let flats: Vec<&[f64]> = (0..SLICES).map(|_| &flat[..]).collect();

        let fast = lit_sums(&set, &used, &refs)?;
        let slow = lit_sums_reference(&set, &used, &refs)?;
        let worst = fast
            .sums
            .iter()
            .flatten()
            .zip(slow.sums.iter().flatten())
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        if fast.lit != slow.lit || worst > 1e-6 {
            return Err(
                format!("{}: fast and reference kernels disagree ({worst})", w.name).into(),
            );
        }

        let t_ref = median(REPEATS, || {
            black_box(lit_sums_reference(&set, &used, black_box(&refs)).ok());
        });
        let t_fast = median(REPEATS, || {
            black_box(lit_sums(&set, &used, black_box(&refs)).ok());
        });
        // Photon-count buckets (0..=40, a few photons per bin over a slice window).
        let counts: Vec<Vec<u64>> = ws
            .iter()
            .map(|v| v.iter().map(|x| (x.abs() as u64) % 41).collect())
            .collect();
        let count_refs: Vec<&[u64]> = counts.iter().map(|v| &v[..]).collect();
        let t_counts = median(REPEATS, || {
            black_box(lit_sums_counts(&set, &used, black_box(&count_refs)).ok());
        });
        let t_pref = median(REPEATS, || {
            black_box(pattern_sums_reference(&set, &used, black_box(&flats)).ok());
        });
        let t_pfast = median(REPEATS, || {
            black_box(pattern_sums(&set, &used, black_box(&flats)).ok());
        });

        // Streaming: push the whole acquisition, per-pattern cost = total / patterns.
        let buckets: Vec<[f64; SLICES]> = (0..w.patterns)
            .map(|m| std::array::from_fn(|j| 1e9 + ws[j][m]))
            .collect();
        let t_stream = median(REPEATS, || {
            let mut s = StreamingCorrelator::new(w.cells, SLICES);
            for (m, b) in buckets.iter().enumerate() {
                // The sizes match by construction; an error would only make the figure too good.
                black_box(s.push(set.pattern(m), b).is_ok());
            }
            black_box(&s);
        });
        let mut full = StreamingCorrelator::new(w.cells, SLICES);
        for (m, b) in buckets.iter().enumerate() {
            full.push(set.pattern(m), b)?;
        }
        let t_snap = median(REPEATS, || {
            black_box(full.snapshot());
        });
        let per_pattern = t_stream / w.patterns as u32;

        println!();
        println!(
            "{} ({} cells, {} patterns, {SLICES} weight vectors)",
            w.name, w.cells, w.patterns
        );
        println!(
            "  lit_sums            reference {:>9.1} us   fast {:>8.1} us   x{:.1}   target {:.0} us: {}",
            micros(t_ref),
            micros(t_fast),
            t_ref.as_secs_f64() / t_fast.as_secs_f64(),
            micros(w.target_frame),
            if t_fast <= w.target_frame { "met" } else { "MISSED" }
        );
        println!(
            "  lit_sums_counts     (integer buckets 0..=40, 16-bit lanes)   {:>8.1} us",
            micros(t_counts)
        );
        println!(
            "  pattern_sums (x{SLICES}) reference {:>9.1} us   fast {:>8.1} us   x{:.1}",
            micros(t_pref),
            micros(t_pfast),
            t_pref.as_secs_f64() / t_pfast.as_secs_f64()
        );
        println!(
            "  streaming push      {:>8.3} us/pattern   target {:.0} us: {}   (snapshot {:.1} us)",
            micros(per_pattern),
            micros(w.target_stream),
            if per_pattern <= w.target_stream {
                "met"
            } else {
                "MISSED"
            },
            micros(t_snap)
        );
        let lookups = (w.patterns.div_ceil(8) * w.cells.div_ceil(64) * 64) as f64;
        println!(
            "  fast lit_sums: {:.2} ns per (cell, 8-pattern group) for {SLICES} vectors",
            t_fast.as_secs_f64() * 1e9 / lookups
        );
    }
    Ok(())
}
