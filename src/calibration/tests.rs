use super::beam::{BeamFit, FitResiduals};
use super::*;
use crate::imaging::layout::LayoutSpec;
use crate::imaging::recon::for_each_lit;
use r3dcgi_instrument::gaussian_fraction;

const BINS: BinSettings = BinSettings {
    bin_width_s: 1e-10,
    bins: 500,
    offset_s: 25e-9,
};

fn true_beam() -> BeamFit {
    BeamFit {
        radius_at_panel_mm: 0.0,
        waist_mm: 18.75,
        center_mm: [3.0, 0.0],
        scale_photon_m2: 7.8e9 * 0.14 * (12.7e-3f64).powi(2),
        wavelength_m: 1550e-9,
        residuals: FitResiduals {
            rms_relative: 0.0,
            max_relative: 0.0,
            cells: 0,
            evaluations: 0,
        },
    }
}

/// Expected (noise-free, rounded) histograms of a panel at `distance_m` seen through
/// `true_beam`, with a return delayed by `offset_s` and a floor of `floor` counts per bin.
fn panel_run(
    layout: &Layout,
    patterns: &PatternSet,
    distance_m: f64,
    reflectivity: f64,
    pulses: u32,
    offset_s: f64,
    floor: f64,
) -> HistogramSet {
    let flat = true_beam().flat_field(layout, distance_m);
    let t0 = 2.0 * distance_m / SPEED_OF_LIGHT_M_S + offset_s;
    let sigma = 1.0e-9;
    let profile: Vec<f64> = (0..BINS.bins as usize)
        .map(|b| {
            let a = BINS.offset_s + b as f64 * BINS.bin_width_s;
            gaussian_fraction(t0, sigma, a, a + BINS.bin_width_s)
        })
        .collect();
    let nb = BINS.bins as usize;
    let mut counts = Vec::with_capacity(patterns.len() * nb);
    for m in 0..patterns.len() {
        let mut s = 0.0;
        for_each_lit(patterns.pattern(m), layout.len(), |c| s += flat[c]);
        let photons = s * reflectivity * f64::from(pulses);
        counts.extend(profile.iter().map(|p| (photons * p + floor).round() as u32));
    }
    HistogramSet {
        bins: nb,
        counts,
        saturated: Vec::new(),
    }
}

fn dark_run(floor: f64, m: usize) -> HistogramSet {
    HistogramSet {
        bins: BINS.bins as usize,
        counts: vec![floor as u32; m * BINS.bins as usize],
        saturated: Vec::new(),
    }
}

fn calibrate(layout: &Layout, distances: &[f64]) -> Calibration {
    let n = layout.len();
    let h = beam_hadamard_count(n);
    let patterns = PatternSet::generate(PatternFamily::Hadamard, 0, h, n);
    let runs: Vec<HistogramSet> = distances
        .iter()
        .map(|&d| panel_run(layout, &patterns, d, 0.99, 100, 0.4e-9, 3.0))
        .collect();
    let dark = dark_run(3.0, 16);
    let inputs = CalibrationInputs {
        layout,
        bins: BINS,
        dark: &dark,
        dark_pulses_per_pattern: 100,
        panels: distances
            .iter()
            .zip(&runs)
            .map(|(&d, r)| PanelRun {
                distance_m: d,
                reflectivity: 0.99,
                patterns: &patterns,
                family: PatternFamily::Hadamard,
                seed: 0,
                histograms: r,
                pulses_per_pattern: 100,
            })
            .collect(),
        rig: RigRecord {
            backend: "sim".into(),
            devices: serde_json::Value::Null,
            true_instrument: serde_json::Value::Null,
        },
        wavelength_m: 1550e-9,
        nominal_waist_mm: 25.0,
        saturation_counts: Some(1_000_000),
        created_unix_s: 1_797_552_000.0,
    };
    Calibration::estimate(&inputs).expect("estimate")
}

/// Two full Hadamard passes (plain and complemented) for `n` cells.
fn beam_hadamard_count(n: usize) -> usize {
    2 * crate::imaging::patterns::hadamard_size(n) as usize
}

#[test]
fn a_panel_run_gives_flat_field_time_zero_shape_and_beam() {
    let layout = LayoutSpec::cartesian(12, 12, 25.0).build().expect("layout");
    let cal = calibrate(&layout, &[6.0]);
    let truth = true_beam().flat_field(&layout, 6.0);
    let got = cal.flat_field_at(&layout, 6.0);
    for (g, t) in got.iter().zip(&truth) {
        assert!((g / t - 1.0).abs() < 0.01, "{g} vs {t}");
    }
    let r = &cal.record;
    assert!((r.time_zero_s - 0.4e-9).abs() < 5e-12, "{}", r.time_zero_s);
    assert!(
        (r.response.sigma_s - 1e-9).abs() < 0.02e-9,
        "{}",
        r.response.sigma_s
    );
    let beam = &r.panels[0].beam;
    assert!((beam.waist_mm - 18.75).abs() < 0.2, "{beam:?}");
    assert!((beam.center_mm[0] - 3.0).abs() < 0.1, "{beam:?}");
    assert!(beam.center_mm[1].abs() < 0.1, "{beam:?}");
    assert!((beam.scale_photon_m2 / true_beam().scale_photon_m2 - 1.0).abs() < 0.01);
    // Another depth: the inverse square (the beam hardly grows within its Rayleigh range).
    let far = cal.flat_field_at(&layout, 9.0);
    for (f, t) in far.iter().zip(&truth) {
        assert!((f / (t * 4.0 / 9.0) - 1.0).abs() < 0.01);
    }
    // The measured shape holds the whole return: a wide window around the centroid holds it all.
    let c = r.panels[0].return_centroid_s;
    assert!((cal.measured_window_fraction(c, c - 1e-8, c + 1e-8) - 1.0).abs() < 1e-9);
    let half = cal.measured_window_fraction(c, c - 1e-8, c);
    assert!((half - 0.5).abs() < 0.02, "{half}");
    assert!((r.dark.floor_mean_per_bin_per_pulse - 0.03).abs() < 1e-12);
    assert!((cal.run_floor()[0] - 3.0).abs() < 1e-9);
    // A run with twice the exposure and half-width bins sees the same floor per second.
    let run = cal.for_run(
        BinSettings {
            bin_width_s: 0.5e-10,
            bins: 1000,
            offset_s: 25e-9,
        },
        200,
    );
    assert!((run.run_floor()[10] - 3.0).abs() < 1e-12);
}

#[test]
fn two_panels_interpolate_between_and_extrapolate_beyond() {
    let layout = LayoutSpec::cartesian(8, 8, 25.0).build().expect("layout");
    let cal = calibrate(&layout, &[9.0, 5.0]);
    assert_eq!(cal.record.panels[0].distance_m, 5.0);
    for depth in [4.0, 5.0, 7.0, 9.0, 12.0] {
        let truth = true_beam().flat_field(&layout, depth);
        for (g, t) in cal.flat_field_at(&layout, depth).iter().zip(&truth) {
            assert!((g / t - 1.0).abs() < 0.01, "{depth}: {g} vs {t}");
        }
    }
}

#[test]
fn save_and_load_round_trip_and_every_broken_folder_is_named() {
    let layout = LayoutSpec::cartesian(8, 8, 25.0).build().expect("layout");
    let mut cal = calibrate(&layout, &[6.0]);
    let dir = tempfile::tempdir().expect("tmp");
    let path = dir.path().join("cal");
    cal.save(&path).expect("save");
    let back = Calibration::load(&path).expect("load");
    assert_eq!(back.record, cal.record);
    assert_eq!(back.flats, cal.flats);
    assert_eq!(back.digest(), cal.digest());
    assert!(back.digest().starts_with("crc32:"));
    assert_eq!(back.record.created_utc, "2026-12-18T00:00:00Z");

    let e = Calibration::load(&dir.path().join("nothing")).expect_err("missing");
    assert_eq!(e.kind(), "calibration-missing");

    let json = std::fs::read_to_string(path.join(RECORD_FILE)).expect("read");
    let wrong = json.replacen("\"schema_version\": 1", "\"schema_version\": 7", 1);
    std::fs::write(path.join(RECORD_FILE), &wrong).expect("write");
    let e = Calibration::load(&path).expect_err("schema");
    assert_eq!(e.kind(), "calibration-schema");
    assert!(e.to_string().contains("version 7"), "{e}");

    std::fs::write(path.join(RECORD_FILE), "{\"schema_version\": 1, \"id\": 3}").expect("write");
    let e = Calibration::load(&path).expect_err("corrupt");
    assert_eq!(e.kind(), "calibration-corrupt");

    std::fs::write(path.join(RECORD_FILE), &json).expect("write");
    std::fs::write(path.join("flat_0.npy"), b"not numpy").expect("write");
    let e = Calibration::load(&path).expect_err("corrupt array");
    assert!(e.to_string().contains("flat_0.npy"), "{e}");
}

#[test]
fn another_layout_or_an_old_calibration_is_refused_or_warned() {
    let layout = LayoutSpec::cartesian(8, 8, 25.0).build().expect("layout");
    let cal = calibrate(&layout, &[6.0]);
    let other = LayoutSpec::cartesian(9, 8, 25.0).build().expect("layout");
    let e = cal
        .check_use(&other, None, StalePolicy::Refuse, 0.0)
        .expect_err("layout");
    assert_eq!(e.kind(), "calibration-layout-mismatch");
    let now = cal.record.created_unix_s + 48.0 * 3600.0;
    let e = cal
        .check_use(&layout, Some(24.0), StalePolicy::Refuse, now)
        .expect_err("stale");
    assert_eq!(e.kind(), "calibration-stale");
    let warnings = cal
        .check_use(&layout, Some(24.0), StalePolicy::Warn, now)
        .expect("warn");
    assert_eq!(warnings.len(), 1);
    assert!(warnings[0].contains("48.0 h old"), "{warnings:?}");
    assert!(cal
        .check_use(&layout, Some(72.0), StalePolicy::Refuse, now)
        .expect("fresh")
        .is_empty());
}

#[test]
fn utc_times_are_civil_dates() {
    assert_eq!(utc_rfc3339(0.0), "1970-01-01T00:00:00Z");
    assert_eq!(utc_rfc3339(951_782_400.0), "2000-02-29T00:00:00Z");
    assert_eq!(utc_rfc3339(1_797_554_645.9), "2026-12-18T00:44:05Z");
}
