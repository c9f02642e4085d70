//! Bounds on what one request may make the daemon store (`[limits]`): patterns per run,
//! histogram bins, the estimated bytes of the run folder and the size of the whole data
//! directory. They are checked before a run or a calibration is created, so a request for
//! terabytes is refused in milliseconds with the limit named, instead of filling the disk hours
//! later.
//!
//! The figures are upper bounds the operator sets for the machine (its disk, its memory); the
//! per-request value checks (ranges of the physical quantities) are in [`crate::run::request`].

use super::problem::ApiError;
use crate::run::{estimated_run_bytes, RunShape, MAX_PATTERNS, MAX_SLICES};
use r3dcgi_drivers::BinSettings;
use serde::Deserialize;
use std::path::Path;

/// Default `limits.max_patterns_per_run`: a 128 x 128 layout sampled 60 times over, far beyond
/// what a reconstruction needs, still refuses the issue's 2 M-pattern request.
pub const DEFAULT_MAX_PATTERNS_PER_RUN: u64 = 1_000_000;
/// Default `limits.max_bins`: 65,536 bins, twice what the largest TCSPC histogram of the boards
/// we know (PicoQuant TimeHarp 260, 32,768 bins) can hold.
pub const DEFAULT_MAX_BINS: u32 = 65_536;
/// Default `limits.max_run_bytes`: 64 GiB for one run folder.
pub const DEFAULT_MAX_RUN_BYTES: u64 = 64 << 30;

/// `[limits]` of the config.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LimitsConfig {
    /// Most patterns one run (or calibration: dark frames plus panel patterns) may project.
    pub max_patterns_per_run: u64,
    /// Most histogram bins per pattern.
    pub max_bins: u32,
    /// Largest estimated run folder, bytes.
    pub max_run_bytes: u64,
    /// Largest the data directory may grow to with a new run, bytes; unset: no limit (the
    /// free-space check of the file system still applies).
    pub max_data_dir_bytes: Option<u64>,
}

impl Default for LimitsConfig {
    fn default() -> Self {
        Self {
            max_patterns_per_run: DEFAULT_MAX_PATTERNS_PER_RUN,
            max_bins: DEFAULT_MAX_BINS,
            max_run_bytes: DEFAULT_MAX_RUN_BYTES,
            max_data_dir_bytes: None,
        }
    }
}

impl LimitsConfig {
    /// Checks the values; the error names the key (`limits.max_bins`) and says why.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let bad = |key: &str, message: String| Err((format!("limits.{key}"), message));
        if !(1..=MAX_PATTERNS as u64).contains(&self.max_patterns_per_run) {
            return bad(
                "max_patterns_per_run",
                format!(
                    "must be 1 ..= {MAX_PATTERNS} (what a run can hold in memory), got {}",
                    self.max_patterns_per_run
                ),
            );
        }
        if !(1..=BinSettings::MAX_BINS).contains(&self.max_bins) {
            return bad(
                "max_bins",
                format!(
                    "must be 1 ..= {} (the largest histogram a detector is asked for), got {}",
                    BinSettings::MAX_BINS,
                    self.max_bins
                ),
            );
        }
        if self.max_run_bytes == 0 {
            return bad("max_run_bytes", "must be at least 1 byte".into());
        }
        if self.max_data_dir_bytes == Some(0) {
            return bad(
                "max_data_dir_bytes",
                "must be at least 1 byte (leave it out for no limit)".into(),
            );
        }
        Ok(())
    }
}

/// What a new run or calibration would create, for the limit checks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Demand {
    /// Its patterns (every stored histogram counts).
    pub patterns: u64,
    /// Its shape, for the byte estimate.
    pub shape: RunShape,
}

impl Demand {
    /// A run of `patterns` patterns over `cells` cells, `bins` bins, with the daemon's slice
    /// images of `image_size` pixels a side.
    pub fn run(patterns: u64, cells: u64, bins: u32, image_size: u64) -> Self {
        Self {
            patterns,
            shape: RunShape {
                patterns,
                cells,
                bins: u64::from(bins),
                slices: MAX_SLICES as u64,
                image_pixels: image_size.saturating_mul(image_size),
            },
        }
    }

    /// A calibration: its frames and their histograms, and no slice images.
    pub fn calibration(patterns: u64, cells: u64, bins: u32) -> Self {
        Self {
            patterns,
            shape: RunShape {
                patterns,
                cells,
                bins: u64::from(bins),
                slices: 0,
                image_pixels: 0,
            },
        }
    }
}

fn exceeded(limit: &str, requested: u64, allowed: u64, detail: String) -> ApiError {
    ApiError::LimitExceeded {
        limit: format!("limits.{limit}"),
        requested,
        allowed,
        detail,
    }
}

/// Checks `demand` against `limits`, in the order patterns, bins, run bytes, data-directory
/// bytes; the first one exceeded is the answer. Measuring the data directory reads the file
/// system, so call it off the async threads.
pub fn check(limits: &LimitsConfig, data_dir: &Path, demand: Demand) -> Result<(), ApiError> {
    if demand.patterns > limits.max_patterns_per_run {
        return Err(exceeded(
            "max_patterns_per_run",
            demand.patterns,
            limits.max_patterns_per_run,
            format!(
                "the request asks for {} patterns, more than the limit \
                 limits.max_patterns_per_run = {} (lower sampling_ratio or use a smaller layout)",
                demand.patterns, limits.max_patterns_per_run
            ),
        ));
    }
    if demand.shape.bins > u64::from(limits.max_bins) {
        return Err(exceeded(
            "max_bins",
            demand.shape.bins,
            u64::from(limits.max_bins),
            format!(
                "the request asks for {} bins per histogram, more than the limit \
                 limits.max_bins = {}",
                demand.shape.bins, limits.max_bins
            ),
        ));
    }
    // An estimate beyond u64 is beyond every limit.
    let bytes = estimated_run_bytes(demand.shape).unwrap_or(u64::MAX);
    if bytes > limits.max_run_bytes {
        return Err(exceeded(
            "max_run_bytes",
            bytes,
            limits.max_run_bytes,
            format!(
                "the run folder would need an estimated {bytes} bytes, more than the limit \
                 limits.max_run_bytes = {} bytes",
                limits.max_run_bytes
            ),
        ));
    }
    if let Some(max) = limits.max_data_dir_bytes {
        let held = dir_bytes(data_dir);
        let after = held.saturating_add(bytes);
        if after > max {
            return Err(exceeded(
                "max_data_dir_bytes",
                after,
                max,
                format!(
                    "the data directory holds {held} bytes and this run needs an estimated \
                     {bytes} more, {after} in all, more than the limit \
                     limits.max_data_dir_bytes = {max} bytes (delete runs, or set [retention])"
                ),
            ));
        }
    }
    Ok(())
}

/// [`check`] with the daemon's `[limits]` and data directory, off the async threads.
pub async fn check_for(state: &super::AppState, demand: Demand) -> Result<(), ApiError> {
    let limits = state.config().limits.clone();
    let data_dir = state.config().data_dir.clone();
    tokio::task::spawn_blocking(move || check(&limits, &data_dir, demand))
        .await
        .map_err(|e| ApiError::Internal {
            message: format!("the limit check panicked: {e}"),
        })?
}

/// What a prepared run would store.
pub fn run_demand(prepared: &crate::run::PreparedRun) -> Demand {
    Demand::run(
        prepared.plan.patterns as u64,
        prepared.layout.len() as u64,
        prepared.plan.bins.bins,
        prepared.spec.image_size as u64,
    )
}

/// Bytes of the regular files under `dir` (their lengths, symbolic links not followed). Files
/// that vanish while it counts (a run being deleted) are skipped; an unreadable directory counts
/// as empty.
pub fn dir_bytes(dir: &Path) -> u64 {
    let mut total = 0u64;
    let mut pending = vec![dir.to_path_buf()];
    while let Some(d) = pending.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for entry in entries.flatten() {
            let Ok(meta) = entry.path().symlink_metadata() else {
                continue;
            };
            if meta.is_dir() {
                pending.push(entry.path());
            } else if meta.is_file() {
                total = total.saturating_add(meta.len());
            }
        }
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_issue_request_is_refused_by_its_pattern_count_and_each_limit_is_named() {
        let limits = LimitsConfig::default();
        let dir = std::path::Path::new("/nonexistent");
        // 128 x 128 cells at sampling ratio 122, 1,048,576 bins.
        let e = check(&limits, dir, Demand::run(1_998_848, 16_384, 1 << 20, 64)).expect_err("huge");
        assert!(
            matches!(&e, ApiError::LimitExceeded { limit, requested: 1_998_848, .. } if limit == "limits.max_patterns_per_run"),
            "{e:?}"
        );
        let e = check(&limits, dir, Demand::run(1000, 16_384, 1 << 20, 64)).expect_err("bins");
        assert!(e.to_string().contains("limits.max_bins"), "{e}");
        let small = LimitsConfig {
            max_run_bytes: 1 << 20,
            ..LimitsConfig::default()
        };
        let e = check(&small, dir, Demand::run(1000, 4096, 1024, 64)).expect_err("bytes");
        assert!(e.to_string().contains("limits.max_run_bytes"), "{e}");
        check(&limits, dir, Demand::run(1000, 4096, 1024, 64)).expect("a normal run fits");
    }

    #[test]
    fn the_data_directory_counts_what_it_holds() {
        let dir = tempfile::tempdir().expect("tempdir");
        std::fs::create_dir_all(dir.path().join("runs/a")).expect("mkdir");
        std::fs::write(dir.path().join("runs/a/x"), vec![0u8; 3000]).expect("write");
        std::fs::write(dir.path().join("y"), vec![0u8; 500]).expect("write");
        assert_eq!(dir_bytes(dir.path()), 3500);
        let demand = Demand::run(10, 16, 8, 8);
        let need = estimated_run_bytes(demand.shape).expect("small");
        let limits = LimitsConfig {
            max_data_dir_bytes: Some(3500 + need - 1),
            ..LimitsConfig::default()
        };
        let e = check(&limits, dir.path(), demand).expect_err("one byte short");
        assert!(
            matches!(&e, ApiError::LimitExceeded { requested, .. } if *requested == 3500 + need),
            "{e:?}"
        );
        let limits = LimitsConfig {
            max_data_dir_bytes: Some(3500 + need),
            ..LimitsConfig::default()
        };
        check(&limits, dir.path(), demand).expect("fits exactly");
    }

    #[test]
    fn bad_values_name_their_key() {
        for (limits, key) in [
            (
                LimitsConfig {
                    max_patterns_per_run: 0,
                    ..Default::default()
                },
                "limits.max_patterns_per_run",
            ),
            (
                LimitsConfig {
                    max_bins: BinSettings::MAX_BINS + 1,
                    ..Default::default()
                },
                "limits.max_bins",
            ),
            (
                LimitsConfig {
                    max_run_bytes: 0,
                    ..Default::default()
                },
                "limits.max_run_bytes",
            ),
            (
                LimitsConfig {
                    max_data_dir_bytes: Some(0),
                    ..Default::default()
                },
                "limits.max_data_dir_bytes",
            ),
        ] {
            assert_eq!(limits.validate().expect_err(key).0, key);
        }
        LimitsConfig::default()
            .validate()
            .expect("defaults are valid");
    }
}
