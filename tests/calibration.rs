//! The test that breaks the inverse crime: data simulated through a true instrument that
//! differs from the nominal one, reconstructed with the nominal flat field and with a
//! calibration measured (dark run + white panel) on that same true instrument.

use r3dcgi::calibration::mismatch::{
    composite, run_mismatch, table_markdown, write_comparison_png, MismatchRow, MismatchSetup,
    Perturbation,
};
use r3dcgi::calibration::{Calibration, SCHEMA_VERSION};
use r3dcgi_instrument::Instrument;

fn check(row: &MismatchRow) {
    let (n, c) = (&row.nominal, &row.calibrated);
    assert_eq!(n.targets_found, 4, "{row:#?}");
    assert_eq!(c.targets_found, 4, "{row:#?}");
    // With the calibration: every target's reflectivity within 5 % and its depth within 5 mm.
    assert!(c.reflectivity_rel_max < 0.05, "{row:#?}");
    assert!(c.depth_abs_max_m < 0.005, "{row:#?}");
    // Without it the mismatch shows: reflectivity off by more than 10 % on average, or the
    // depth off by more than 2 cm.
    assert!(
        n.reflectivity_rel > 0.10 || n.depth_abs_max_m > 0.02,
        "the nominal reconstruction should show the mismatch: {row:#?}"
    );
    assert!(n.reflectivity_rel > 2.0 * c.reflectivity_rel, "{row:#?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_calibration_measured_on_the_true_instrument_removes_the_mismatch() {
    let nominal = Instrument::default();
    let setup = MismatchSetup::default();
    let tmp = tempfile::tempdir().expect("tmp");
    let typical = Perturbation::typical(&nominal);
    let row = run_mismatch(&setup, &typical, &tmp.path().join("typical"))
        .await
        .expect("typical");
    check(&row);
    // The rig: the efficiency alone makes the nominal image ~30 % too dark (less the
    // narrower beam's brighter centre), and the 0.4 ns offset puts every depth 6 cm too far.
    assert!(row.nominal.depth_abs_max_m > 0.05, "{row:#?}");

    // The calibration found what was wrong.
    let cal = Calibration::load(&row.folders[2]).expect("load");
    let r = &cal.record;
    assert_eq!(r.schema_version, SCHEMA_VERSION);
    assert!((r.time_zero_s - 0.4e-9).abs() < 20e-12, "{}", r.time_zero_s);
    let beam = &r.panels[0].beam;
    assert!((beam.waist_mm - 18.75).abs() < 0.5, "{beam:?}");
    assert!((beam.center_mm[0] - 3.0).abs() < 0.3, "{beam:?}");
    assert!(beam.center_mm[1].abs() < 0.3, "{beam:?}");
    assert!(beam.residuals.rms_relative < 0.02, "{beam:?}");

    // spec.json of the calibrated reconstruction names the calibration; summary.json says which
    // flat field was used.
    let spec: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(row.folders[1].join("spec.json")).expect("spec"),
    )
    .expect("json");
    assert_eq!(spec["calibration"]["id"], r.id.as_str());
    assert_eq!(spec["calibration"]["digest"], cal.digest().as_str());
    for (folder, kind) in [(&row.folders[0], "nominal"), (&row.folders[1], "measured")] {
        let summary: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(folder.join("summary.json")).expect("summary"),
        )
        .expect("json");
        assert_eq!(summary["flat_field"], kind);
    }

    let other = Perturbation::wide_and_noisy(&nominal);
    let row = run_mismatch(&setup, &other, &tmp.path().join("wide"))
        .await
        .expect("wide");
    check(&row);
}

/// The README's table and picture (what `r3dcgi bench calibration` prints), for the test
/// profile's build: `R3DCGI_CALIBRATION_OUT=docs/images cargo test --test calibration --
/// --ignored`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "writes the README's figures"]
async fn mismatch_table_for_the_readme() {
    let Ok(out) = std::env::var("R3DCGI_CALIBRATION_OUT") else {
        return;
    };
    let out = std::path::PathBuf::from(out);
    let nominal = Instrument::default();
    let tmp = tempfile::tempdir().expect("tmp");
    let mut rows = Vec::new();
    let mut images = Vec::new();
    for (i, p) in [
        Perturbation::typical(&nominal),
        Perturbation::wide_and_noisy(&nominal),
        Perturbation::weak_laser(&nominal),
    ]
    .iter()
    .enumerate()
    {
        let row = run_mismatch(
            &MismatchSetup::default(),
            p,
            &tmp.path().join(i.to_string()),
        )
        .await
        .expect("run");
        images.push(vec![
            composite(&row.folders[0], 64, false).expect("nominal"),
            composite(&row.folders[1], 64, false).expect("calibrated"),
            composite(&row.folders[0], 64, true).expect("truth"),
        ]);
        rows.push(row);
    }
    std::fs::create_dir_all(&out).expect("out");
    write_comparison_png(&out.join("calibration_mismatch.png"), &images, 64).expect("png");
    let table = table_markdown(&rows);
    std::fs::write(out.join("calibration_mismatch.md"), &table).expect("md");
    println!("{table}");
    println!("{}", serde_json::to_string_pretty(&rows).expect("json"));
}
