//! The `r3dcgi` binary: output formats and exit codes.

use std::process::Command;

fn r3dcgi(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_r3dcgi"))
        .args(args)
        .output()
        .expect("binary runs")
}

#[test]
fn layout_json_has_the_documented_fields() {
    let out = r3dcgi(&[
        "layout",
        "--rings",
        "8",
        "--sectors",
        "40",
        "--max-radius-mm",
        "25",
        "--json",
    ]);
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    for key in [
        "kind",
        "rings",
        "sectors",
        "r0_mm",
        "max_radius_mm",
        "eps",
        "fovea_pitch_mm",
        "fovea_cells",
        "periphery_cells",
        "total_cells",
        "mirrors_per_cell_min",
        "mirrors_per_cell_max",
    ] {
        assert!(v.get(key).is_some(), "{key} missing");
    }
    assert_eq!(v["kind"], "retina");
    assert_eq!(v["periphery_cells"], 320);
    assert!((v["r0_mm"].as_f64().expect("number") - 7.11).abs() < 0.01);
    let out = r3dcgi(&[
        "layout",
        "--layout",
        "cartesian",
        "--cols",
        "64",
        "--rows",
        "64",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(v["total_cells"], 4096);
    assert_eq!(v["kind"], "cartesian");
}

#[test]
fn bad_layouts_exit_2_with_one_line_naming_the_parameter() {
    for (args, name) in [
        (
            vec![
                "layout",
                "--rings",
                "8",
                "--sectors",
                "2",
                "--max-radius-mm",
                "25",
            ],
            "sectors",
        ),
        (
            vec![
                "layout",
                "--sectors",
                "40",
                "--fovea-radius-mm",
                "0",
                "--max-radius-mm",
                "25",
            ],
            "fovea_radius_mm",
        ),
        (
            vec![
                "layout",
                "--sectors",
                "40",
                "--fovea-radius-mm",
                "30",
                "--max-radius-mm",
                "25",
            ],
            "max_radius_mm",
        ),
        (
            vec![
                "layout",
                "--rings",
                "8",
                "--sectors",
                "40",
                "--max-radius-mm",
                "NaN",
            ],
            "max_radius_mm",
        ),
        (
            vec![
                "layout",
                "--rings",
                "8",
                "--sectors",
                "40",
                "--max-radius-mm",
                "25",
                "--mm-per-mirror",
                "0.01",
            ],
            "mm_per_mirror",
        ),
        (
            vec![
                "layout",
                "--rings",
                "8",
                "--sectors",
                "40",
                "--max-radius-mm",
                "25",
                "--fovea-pitch-mm",
                "0.001",
            ],
            "fovea_pitch_mm",
        ),
    ] {
        let out = r3dcgi(&args);
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
        assert!(err.contains(name), "{args:?}: {err}");
    }
}

#[test]
fn layout_png_draws_the_cell_map() {
    let dir = tempfile::tempdir().expect("tempdir");
    let png = dir.path().join("layout.png");
    let out = r3dcgi(&[
        "layout",
        "--rings",
        "8",
        "--sectors",
        "40",
        "--max-radius-mm",
        "25",
        "--png",
        png.to_str().expect("utf8"),
    ]);
    assert!(out.status.success());
    let bytes = std::fs::read(&png).expect("png written");
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
}

#[test]
fn simulate_json_prints_the_summary_and_reconstruct_reads_it_back() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run = dir.path().join("run");
    let out = r3dcgi(&[
        "simulate",
        "--scene",
        "pentagram",
        "--max-radius-mm",
        "25",
        "--sampling-ratio",
        "0.5",
        "--seed",
        "4",
        "--out",
        run.to_str().expect("utf8"),
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    for key in [
        "status",
        "backend",
        "layout",
        "field_radius_mm",
        "patterns",
        "patterns_completed",
        "sampling_ratio",
        "seed",
        "method",
        "bin_width_s",
        "slices",
        "timings",
        "error",
    ] {
        assert!(v.get(key).is_some(), "{key} missing");
    }
    assert_eq!(v["status"], "succeeded");
    assert_eq!(v["backend"], "sim");
    for key in [
        "index", "depth_m", "empty", "snr_db", "psnr_db", "rmse", "rrr", "rer",
    ] {
        assert!(v["slices"][0].get(key).is_some(), "slices[0].{key} missing");
    }
    for key in ["simulate_s", "reconstruct_s", "total_s"] {
        assert!(v["timings"][key].is_number());
    }
    let out = r3dcgi(&[
        "reconstruct",
        run.to_str().expect("utf8"),
        "--method",
        "dgi",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(v["method"], "dgi");
}

#[test]
fn bad_simulate_and_reconstruct_inputs_exit_2() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out_dir = dir.path().join("x");
    let o = out_dir.to_str().expect("utf8");
    for args in [
        vec!["simulate", "--scene", "nosuchscene.json", "--out", o],
        vec![
            "simulate",
            "--scene",
            "paper",
            "--sampling-ratio",
            "0",
            "--out",
            o,
        ],
        vec![
            "simulate",
            "--scene",
            "paper",
            "--rings",
            "8",
            "--sectors",
            "1",
            "--out",
            o,
        ],
        vec!["simulate", "--scene", "paper", "--bins", "0", "--out", o],
        vec!["reconstruct", o],
    ] {
        let out = r3dcgi(&args);
        assert_eq!(
            out.status.code(),
            Some(2),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(!out.stderr.is_empty());
    }
}

fn fixture(name: &str) -> String {
    format!(
        "{}/firmware-protocols/tests/fixtures/ptu/{name}",
        env!("CARGO_MANIFEST_DIR")
    )
}

#[test]
fn ptu_info_reports_the_counts_of_the_real_files() {
    let out = r3dcgi(&["ptu", "info", &fixture("hydraharp_v2_t3.ptu"), "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(v["record_type_code"], 0x0101_0304);
    assert_eq!(v["counts"]["records"], 106_349);
    assert_eq!(v["counts"]["photons_per_channel"]["0"], 45_012);
    assert_eq!(v["counts"]["photons_per_channel"]["1"], 32_871);
    assert_eq!(v["counts"]["overflow_records"], 28_466);
    assert_eq!(v["counts"]["overflows"], 48_827);
    assert_eq!(v["counts"]["last_photon_time"], 49_999_358u64);
    let out = r3dcgi(&[
        "ptu",
        "info",
        &fixture("hydraharp_v2_t3_markers.ptu"),
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(v["counts"]["markers_per_mask"]["4"], 50);
    assert_eq!(v["counts"]["markers_per_mask"]["8"], 50);
    assert_eq!(v["counts"]["overflows"], 412_333);
    assert_eq!(v["counts"]["last_photon_time"], 422_229_850u64);
}

#[test]
fn ptu_histograms_writes_one_row_per_marker_segment() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = r3dcgi(&[
        "ptu",
        "histograms",
        &fixture("hydraharp_v2_t3_markers.ptu"),
        "--marker",
        "4",
        "--bin-width-ps",
        "16",
        "--bins",
        "1600",
        "--out",
        dir.path().to_str().expect("utf8"),
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let h: ndarray::Array2<u32> =
        ndarray_npy::read_npy(dir.path().join("histograms.npy")).expect("npy");
    assert_eq!(h.dim(), (50, 1600));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(
        h.iter().map(|&c| u64::from(c)).sum::<u64>(),
        v["photons_binned"].as_u64().expect("count")
    );
    let bad = r3dcgi(&[
        "ptu",
        "histograms",
        &fixture("hydraharp_v2_t3.ptu"),
        "--marker",
        "0",
        "--bin-width-ps",
        "16",
        "--bins",
        "10",
        "--out",
        "/tmp/x",
    ]);
    assert_eq!(bad.status.code(), Some(2));
    let not_ptu = r3dcgi(&["ptu", "info", env!("CARGO_MANIFEST_DIR")]);
    assert_ne!(not_ptu.status.code(), Some(0));
}

#[test]
fn devices_lists_what_it_finds_without_failing() {
    let out = r3dcgi(&["devices", "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    for d in v.as_array().expect("array") {
        assert!(d["usable"].is_boolean());
        if d["usable"] == false {
            assert!(d["reason"].is_string(), "an unusable device says why: {d}");
        }
    }
}

#[test]
fn acquire_on_the_emulated_config_writes_a_run_folder_that_reconstruct_reads() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = dir.path().join("r3dcgi.toml");
    std::fs::write(
        &config,
        format!(
            "backend = \"emulated\"\ndata_dir = \"{}\"\n[instrument.laser]\npulse_energy_j = 2e-9\n",
            dir.path().join("data").display()
        ),
    )
    .expect("write config");
    let out = dir.path().join("run");
    let args = [
        "acquire",
        "--config",
        config.to_str().expect("utf-8"),
        "--scene",
        "pentagram",
        "--layout",
        "cartesian",
        "--cols",
        "8",
        "--rows",
        "8",
        "--sampling-ratio",
        "0.5",
        "--out",
        out.to_str().expect("utf-8"),
        "--json",
    ];
    let o = r3dcgi(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).expect("summary JSON");
    assert_eq!(summary["status"], "succeeded");
    assert_eq!(summary["backend"], "emulated");
    assert_eq!(summary["patterns_completed"], 32);
    let spec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("spec.json")).expect("spec"))
            .expect("spec JSON");
    assert_eq!(spec["backend"], "emulated");
    assert_eq!(spec["scene_name"], "pentagram");
    // The configured instrument is the nominal one, the scene having none of its own.
    assert_eq!(spec["instrument"]["laser"]["pulse_energy_j"], 2e-9);
    let again = r3dcgi(&["reconstruct", out.to_str().expect("utf-8"), "--json"]);
    assert!(
        again.status.success(),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
}

#[test]
fn acquire_refuses_the_sim_backend_and_a_rig_a_daemon_holds() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let sim = dir.path().join("sim.toml");
    std::fs::write(&sim, "backend = \"sim\"\n").expect("write config");
    let out = dir.path().join("run");
    let o = r3dcgi(&[
        "acquire",
        "--config",
        sim.to_str().expect("utf-8"),
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("r3dcgi simulate"));

    // A hardware config whose rig is held (as a daemon on the hardware backend holds it).
    let hardware = dir.path().join("hardware.toml");
    std::fs::write(
        &hardware,
        format!(
            "backend = \"hardware\"\ndata_dir = \"{}\"\n[safety]\nemission_permitted = true\n\
             [devices.dmd]\nselector = \"usb:0451:af33\"\n[devices.pulser]\nselector = \"{}\"\n\
             [devices.detector]\nselector = \"{}\"\n",
            data.display(),
            dir.path().join("no-pulser").display(),
            dir.path().join("no-detector").display()
        ),
    )
    .expect("write config");
    let held = r3dcgi::rig_open::lock_rig(&data, "r3dcgi serve").expect("lock");
    let o = r3dcgi(&[
        "acquire",
        "--config",
        hardware.to_str().expect("utf-8"),
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("the rig is in use") && stderr.contains("r3dcgi serve"),
        "{stderr}"
    );
    assert!(!out.join("spec.json").exists(), "nothing ran");
    drop(held);
}

#[test]
fn calibrate_on_the_emulated_config_stores_a_calibration_that_acquire_and_simulate_use() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let config = dir.path().join("r3dcgi.toml");
    std::fs::write(
        &config,
        format!(
            "backend = \"emulated\"\ndata_dir = \"{}\"\n",
            data.display()
        ),
    )
    .expect("write config");
    let grid = [
        "--layout",
        "cartesian",
        "--cols",
        "8",
        "--rows",
        "8",
        "--max-radius-mm",
        "25",
    ];
    let cfg = config.to_str().expect("utf-8");
    // Without --out, the calibration goes into the config's store.
    let mut args = vec!["calibrate", "--config", cfg, "--distance-m", "5"];
    args.extend(grid);
    args.extend([
        "--pulses-per-pattern",
        "200",
        "--dark-frames",
        "16",
        "--json",
    ]);
    let o = r3dcgi(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let record: serde_json::Value = serde_json::from_slice(&o.stdout).expect("record JSON");
    assert_eq!(record["rig"]["backend"], "emulated");
    assert_eq!(record["cells"], 64);
    let id = record["id"].as_str().expect("id").to_owned();
    let folder = data.join("calibrations").join(&id);
    assert!(folder.join("calibration.json").exists());

    // acquire on the same config takes it as the latest calibration of the layout.
    let out = dir.path().join("run");
    let mut args = vec!["acquire", "--config", cfg, "--scene", "pentagram"];
    args.extend(grid);
    args.extend(["--out", out.to_str().expect("utf-8"), "--json"]);
    let o = r3dcgi(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).expect("summary");
    assert_eq!(summary["flat_field"], "measured");
    let spec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("spec.json")).expect("spec"))
            .expect("spec JSON");
    assert_eq!(spec["calibration"]["id"], id.as_str());

    // simulate --calibration FOLDER uses it; `none`, or another layout, do not.
    let sim_out = dir.path().join("sim");
    let cal = folder.to_str().expect("utf-8");
    let mut args = vec!["simulate", "--scene", "pentagram", "--calibration", cal];
    args.extend(grid);
    args.extend(["--out", sim_out.to_str().expect("utf-8"), "--json"]);
    let o = r3dcgi(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).expect("summary");
    assert_eq!(summary["flat_field"], "measured");
    let o = r3dcgi(&[
        "simulate",
        "--scene",
        "pentagram",
        "--calibration",
        cal,
        "--layout",
        "cartesian",
        "--cols",
        "16",
        "--rows",
        "16",
        "--out",
        sim_out.to_str().expect("utf-8"),
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("calibration") && stderr.contains("layout"),
        "{stderr}"
    );
}

#[test]
fn calibrate_on_hardware_needs_the_config_and_the_rig_lock() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("cal");
    let o = r3dcgi(&[
        "calibrate",
        "--backend",
        "hardware",
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--config"));

    let data = dir.path().join("data");
    let hardware = dir.path().join("hardware.toml");
    std::fs::write(
        &hardware,
        format!(
            "backend = \"hardware\"\ndata_dir = \"{}\"\n[safety]\nemission_permitted = true\n\
             [devices.dmd]\nselector = \"usb:0451:af33\"\n[devices.pulser]\nselector = \"{}\"\n\
             [devices.detector]\nselector = \"{}\"\n",
            data.display(),
            dir.path().join("no-pulser").display(),
            dir.path().join("no-detector").display()
        ),
    )
    .expect("write config");
    let cfg = hardware.to_str().expect("utf-8");
    // The config says hardware: --backend sim contradicts it.
    let o = r3dcgi(&["calibrate", "--config", cfg, "--backend", "sim"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("contradicts"));
    let o = r3dcgi(&[
        "calibrate",
        "--config",
        cfg,
        "--distance-m",
        "4",
        "--distance-m",
        "6",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("one panel distance"));
    // A daemon holds the rig: refused before anything is opened.
    let held = r3dcgi::rig_open::lock_rig(&data, "r3dcgi serve").expect("lock");
    let o = r3dcgi(&["calibrate", "--config", cfg]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("the rig is in use") && stderr.contains("r3dcgi serve"),
        "{stderr}"
    );
    assert!(!data.join("calibrations").exists(), "nothing was stored");
    drop(held);
}
