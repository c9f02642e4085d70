//! Where calibrations live and which one a run uses: a folder given by path, an id under a
//! store (the daemon's `<data_dir>/calibrations/<id>/`), or the store's latest for the run's
//! layout; and the `[calibration]` section of the daemon's config that decides the default.

use super::{Calibration, CalibrationError, StalePolicy};
use crate::imaging::layout::Layout;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The daemon's `[calibration]` section.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CalibrationConfig {
    /// The calibration every run uses unless it names one: an id in the store or a folder path.
    /// Unset: the latest calibration in the store measured on the run's layout (none: nominal).
    pub default: Option<String>,
    /// Calibrations older than this many hours are stale. Unset: no limit.
    pub max_age_hours: Option<f64>,
    /// What a stale calibration does: `refuse` (default) the run or `warn` in its record.
    pub on_stale: StalePolicy,
}

impl CalibrationConfig {
    /// Checks the values, naming the key.
    pub fn validate(&self) -> Result<(), (String, String)> {
        if let Some(h) = self.max_age_hours {
            if !(h.is_finite() && h > 0.0) {
                return Err((
                    "calibration.max_age_hours".into(),
                    format!("must be a positive number of hours, got {h}"),
                ));
            }
        }
        if self.default.as_deref().is_some_and(str::is_empty) {
            return Err((
                "calibration.default".into(),
                "must name a calibration id or folder, not be empty".into(),
            ));
        }
        Ok(())
    }
}

/// The store of a data directory: `<data_dir>/calibrations`, where the daemon (and `r3dcgi
/// calibrate --config`) keep calibrations, one folder per id.
pub fn store_dir(data_dir: &Path) -> PathBuf {
    data_dir.join("calibrations")
}

/// A folder for a new calibration `id` in `store`: `<store>/<id>`, or `<id>-2`, `<id>-3`, ... when
/// that is taken (two calibrations in the same second); the id to record is the folder's name.
pub fn new_folder(store: &Path, id: &str) -> (String, PathBuf) {
    let mut n = 1u32;
    loop {
        let candidate = if n == 1 {
            id.to_owned()
        } else {
            format!("{id}-{n}")
        };
        let dir = store.join(&candidate);
        if !dir.exists() || n >= 10_000 {
            return (candidate, dir);
        }
        n += 1;
    }
}

/// One calibration as a listing shows it.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct CalibrationListing {
    /// Identifier.
    pub id: String,
    /// When it was measured, UTC.
    pub created_utc: String,
    /// Seconds since the Unix epoch.
    pub created_unix_s: f64,
    /// Backend of the rig.
    pub backend: String,
    /// Cells of its layout.
    pub cells: usize,
    /// The resolved layout.
    #[schema(value_type = Object)]
    pub layout: serde_json::Value,
    /// Panel distances, m.
    pub panel_distances_m: Vec<f64>,
    /// Time zero, s.
    pub time_zero_s: f64,
    /// RMS relative residual of the beam fit (first panel).
    pub fit_rms_relative: f64,
    /// Digest of the record and arrays.
    pub digest: String,
}

impl CalibrationListing {
    /// The listing of `cal`.
    pub fn of(cal: &Calibration) -> Self {
        let r = &cal.record;
        CalibrationListing {
            id: r.id.clone(),
            created_utc: r.created_utc.clone(),
            created_unix_s: r.created_unix_s,
            backend: r.rig.backend.clone(),
            cells: r.cells,
            layout: serde_json::to_value(&r.layout).unwrap_or_default(),
            panel_distances_m: r.panels.iter().map(|p| p.distance_m).collect(),
            time_zero_s: r.time_zero_s,
            fit_rms_relative: r
                .panels
                .first()
                .map_or(0.0, |p| p.beam.residuals.rms_relative),
            digest: cal.digest(),
        }
    }
}

/// The calibrations of a store folder (each a subfolder holding `calibration.json`), newest
/// first. Subfolders that are not loadable calibrations are skipped.
pub fn list(root: &Path) -> Vec<Calibration> {
    let Ok(entries) = std::fs::read_dir(root) else {
        return Vec::new();
    };
    let mut out: Vec<Calibration> = entries
        .flatten()
        .filter(|e| e.path().is_dir())
        .filter_map(|e| Calibration::load(&e.path()).ok())
        .collect();
    out.sort_by(|a, b| b.record.created_unix_s.total_cmp(&a.record.created_unix_s));
    out
}

/// Whether `id` is a plain calibration id (so joining it to a store cannot leave the store).
pub fn is_plain_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= 128
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.')
        && !id.starts_with('.')
}

/// A calibration by reference: a plain id found in `store`, else a folder path.
pub fn resolve(reference: &str, store: Option<&Path>) -> Result<Calibration, CalibrationError> {
    if let Some(root) = store {
        if is_plain_id(reference) {
            let dir = root.join(reference);
            if dir.join(super::RECORD_FILE).exists() {
                return Calibration::load(&dir);
            }
        }
    }
    Calibration::load(&PathBuf::from(reference))
}

/// The newest calibration in `store` measured on `layout`, if any.
pub fn latest_for_layout(store: &Path, layout: &Layout) -> Option<Calibration> {
    list(store)
        .into_iter()
        .find(|c| c.check_layout(layout).is_ok())
}

/// The calibration a run uses, checked for its layout and age: the one the run names, else the
/// configured default, else the store's latest for the layout; `None` when there is none (the
/// run then uses the nominal response). A calibration the run or the config names explicitly
/// must fit; the store's latest is only taken when it does.
pub fn choose_for_run(
    requested: Option<&str>,
    config: &CalibrationConfig,
    store: Option<&Path>,
    layout: &Layout,
    now_unix_s: f64,
) -> Result<Option<(Calibration, Vec<String>)>, CalibrationError> {
    let named = requested.or(config.default.as_deref());
    let cal = match named {
        Some(reference) => Some(resolve(reference, store)?),
        None => store.and_then(|root| latest_for_layout(root, layout)),
    };
    match cal {
        Some(c) => {
            let warnings =
                c.check_use(layout, config.max_age_hours, config.on_stale, now_unix_s)?;
            Ok(Some((c, warnings)))
        }
        None => Ok(None),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::daemon::config::Config;

    #[test]
    fn the_calibration_section_parses_and_rejects_bad_values() {
        let c = Config::from_toml_str(
            "[calibration]\ndefault = \"cal-1\"\nmax_age_hours = 24\non_stale = \"warn\"\n",
            "t",
        )
        .expect("parse");
        c.validate().expect("valid");
        assert_eq!(c.calibration.default.as_deref(), Some("cal-1"));
        assert_eq!(c.calibration.max_age_hours, Some(24.0));
        assert_eq!(c.calibration.on_stale, StalePolicy::Warn);
        let c = Config::from_toml_str("[calibration]\nmax_age_hours = -1\n", "t").expect("parse");
        let e = c.validate().expect_err("negative age");
        assert!(e.to_string().contains("calibration.max_age_hours"), "{e}");
        let e = Config::from_toml_str("[calibration]\non_stale = \"ignore\"\n", "t")
            .expect_err("unknown policy");
        assert!(
            e.to_string().contains("on_stale") || e.to_string().contains("ignore"),
            "{e}"
        );
        let e =
            Config::from_toml_str("[calibration]\nmax_age = 3\n", "t").expect_err("unknown key");
        assert!(e.to_string().contains("max_age"), "{e}");
    }

    #[test]
    fn ids_that_could_leave_the_store_are_not_plain() {
        assert!(is_plain_id("cal-20261217T212000-retina_8x40"));
        for bad in ["", "../x", "a/b", ".hidden", "a\\b"] {
            assert!(!is_plain_id(bad), "{bad}");
        }
    }
}
