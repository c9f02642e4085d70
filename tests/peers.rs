//! The peer check: r3dcgi's `gi`, `dgi` and least squares (`cgls` to convergence) against the
//! independent numpy implementation in `bench/peers/reference.py`, within 1e-9 relative, on
//! small simulated run folders.
//!
//! The reference needs Python 3 with numpy (`R3DCGI_PYTHON` names the interpreter, default
//! `python3`). Without them the comparisons are skipped with a note, except under CI (`CI` set),
//! where a skipped peer check would be a silent hole: there they fail.

mod common;

use common::{request, run};
use r3dcgi::imaging::layout::LayoutSpec;
use r3dcgi::imaging::recon::Method;
use r3dcgi::run::{reconstruct_folder_with, CglsStop, Summary};
use r3dcgi::Error;
use std::path::{Path, PathBuf};
use std::process::Command;

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("bench/peers/reference.py")
}

/// The interpreter to run the reference with, or `None` (after saying why) when the check
/// cannot run here.
fn python_with_numpy() -> Option<String> {
    let python = std::env::var("R3DCGI_PYTHON").unwrap_or_else(|_| "python3".into());
    let problem = match Command::new(&python)
        .args(["-c", "import numpy; print(numpy.__version__)"])
        .output()
    {
        Ok(o) if o.status.success() => {
            eprintln!(
                "peer check with {python}, numpy {}",
                String::from_utf8_lossy(&o.stdout).trim()
            );
            return Some(python);
        }
        // The traceback's last line says what is missing.
        Ok(o) => format!(
            "`{python}` cannot import numpy: {}",
            String::from_utf8_lossy(&o.stderr)
                .lines()
                .rev()
                .find(|l| !l.trim().is_empty())
                .unwrap_or("")
        ),
        Err(e) => format!("cannot run `{python}`: {e}"),
    };
    if std::env::var_os("CI").is_some_and(|v| !v.is_empty()) {
        panic!("{problem}; CI must run the peer check (set R3DCGI_PYTHON to a Python with numpy)");
    }
    // Straight to the stream, not through eprintln!: the test harness hides what passing tests
    // print, and a skipped check should be seen.
    use std::io::Write as _;
    let _ = writeln!(std::io::stderr(), "skipping the peer check: {problem}");
    None
}

/// The reference on `dir` with one BLAS thread: the tests already run in parallel on small
/// machines, and BLAS threads spinning against them made `lstsq` ten times slower on 2 cores.
fn reference(python: &str, dir: &Path) -> Command {
    let mut command = Command::new(python);
    command.arg(script()).arg(dir);
    for var in ["OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"] {
        command.env(var, "1");
    }
    command
}

/// Runs the reference's check on `dir` and returns its report; fails the test on a mismatch.
fn check(python: &str, dir: &Path) -> serde_json::Value {
    let output = reference(python, dir)
        .args(["--check", "--json"])
        .output()
        .expect("the reference runs");
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "peer check failed on {} ({}):\n{stdout}\n{}",
        dir.display(),
        output.status,
        String::from_utf8_lossy(&output.stderr)
    );
    let report: serde_json::Value = serde_json::from_str(&stdout).expect("a JSON report");
    let entry = &report["methods"][0];
    eprintln!(
        "{}: {} max relative error {}",
        dir.display(),
        entry["method"],
        entry["max_relative_error"]
    );
    report
}

fn reconstruct(dir: &Path, method: Method, stop: CglsStop, name: &str) -> (PathBuf, Summary) {
    let out = dir.join(name);
    let summary =
        reconstruct_folder_with(dir, Some(method), stop, Some(&out)).expect("reconstructs");
    (out, summary)
}

fn nonempty(summary: &Summary) -> usize {
    summary.slices.iter().filter(|s| !s.empty).count()
}

#[test]
fn gi_and_dgi_match_the_numpy_reference() {
    let Some(python) = python_with_numpy() else {
        return;
    };
    let tmp = tempfile::tempdir().expect("tempdir");
    let cases = [
        ("retina_sr05", LayoutSpec::retina(8, 40, 25.0), 0.5),
        ("retina_sr2", LayoutSpec::retina(8, 40, 25.0), 2.0),
        ("cartesian_sr1", LayoutSpec::cartesian(32, 32, 25.0), 1.0),
    ];
    for (name, layout, ratio) in cases {
        let dir = tmp.path().join(name);
        let summary = run(&request("pentagram", layout, ratio, 3, &dir));
        assert!(nonempty(&summary) > 0, "{name}: no image to compare");
        check(&python, &dir);
        let (dgi, _) = reconstruct(&dir, Method::Dgi, CglsStop::Discrepancy, "dgi");
        check(&python, &dgi);
    }
}

#[test]
fn several_slices_a_noise_floor_and_saturated_patterns_match_too() {
    let Some(python) = python_with_numpy() else {
        return;
    };
    let tmp = tempfile::tempdir().expect("tempdir");
    // The paper scene: four slices at different depths, so four windows, flat fields and scales.
    let dir = tmp.path().join("paper");
    let summary = run(&request(
        "paper",
        LayoutSpec::retina(8, 40, 40.0),
        0.5,
        1,
        &dir,
    ));
    assert!(summary.slices.len() > 1, "{:?}", summary.slices);
    check(&python, &dir);
    let (dgi, _) = reconstruct(&dir, Method::Dgi, CglsStop::Discrepancy, "dgi");
    check(&python, &dgi);

    // Ambient light for a noise floor (0.2 counts per bin per pattern), and a detector that
    // clips near the typical peak, so that about a quarter of the patterns saturate: the
    // reference must drop exactly the patterns r3dcgi dropped.
    let scene = tmp.path().join("scene.json");
    std::fs::write(
        &scene,
        r#"{"targets": [{"shape": "pentagram", "radius_mm": 7.3, "scale": 2, "distance_m": 6, "reflectivity": 0.7}],
            "detector": {"saturation_counts_per_bin": 2150, "ambient_rate_hz": 2e7}}"#,
    )
    .expect("write scene");
    let dir = tmp.path().join("saturated");
    let mut req = request(
        &scene.display().to_string(),
        LayoutSpec::retina(8, 40, 25.0),
        1.0,
        2,
        &dir,
    );
    req.run.pulses_per_pattern = 100;
    let summary = run(&req);
    let s = summary.slices.first().expect("a slice");
    assert!(s.patterns_saturated > 0 && !s.empty, "{s:?}");
    assert!(s.floor_per_bin > 0.0, "{s:?}");
    check(&python, &dir);
    let (dgi, _) = reconstruct(&dir, Method::Dgi, CglsStop::Discrepancy, "dgi");
    check(&python, &dgi);
    // Without the detector's flags (external data) both sides fall back on the counts in the
    // window reaching the saturation level.
    let flags = dgi.join("saturated.npy");
    let m = summary.patterns_completed;
    ndarray_npy::write_npy(&flags, &ndarray::Array1::<u8>::zeros(m)).expect("clear flags");
    let again = reconstruct_folder_with(&dgi, Some(Method::Dgi), CglsStop::Discrepancy, None)
        .expect("reconstructs again");
    assert!(
        again.slices[0].patterns_saturated > 0,
        "{:?}",
        again.slices[0]
    );
    check(&python, &dgi);
}

#[test]
fn converged_least_squares_matches_numpy_lstsq() {
    let Some(python) = python_with_numpy() else {
        return;
    };
    let tmp = tempfile::tempdir().expect("tempdir");
    let cases = [
        ("retina_sr2", LayoutSpec::retina(8, 40, 25.0)),
        ("cartesian_sr2", LayoutSpec::cartesian(32, 32, 25.0)),
    ];
    for (name, layout) in cases {
        let dir = tmp.path().join(name);
        run(&request("pentagram", layout, 2.0, 5, &dir));
        let (lsq, summary) = reconstruct(&dir, Method::Cgls, CglsStop::Converged, "lsq");
        assert_eq!(summary.cgls_stop, Some(CglsStop::Converged));
        assert!(nonempty(&summary) > 0, "{name}: no image to compare");
        for s in summary.slices.iter().filter(|s| !s.empty) {
            let solver = s.solver.as_ref().expect("cgls reports its solve");
            assert_eq!(
                solver.stop,
                r3dcgi::imaging::solvers::StopReason::Converged,
                "{name}: {solver:?}"
            );
        }
        let report = check(&python, &lsq);
        for slice in report["methods"][0]["slices"].as_array().expect("slices") {
            if slice["empty"] == false {
                assert_eq!(
                    slice["rank"], slice["modulated_cells"],
                    "{name}: the compared problem must have full rank"
                );
            }
        }
    }
}

#[test]
fn the_reference_notices_a_wrong_estimate() {
    let Some(python) = python_with_numpy() else {
        return;
    };
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("run");
    run(&request(
        "pentagram",
        LayoutSpec::cartesian(16, 16, 25.0),
        1.0,
        1,
        &dir,
    ));
    let path = dir.join("cells_0.npy");
    let mut cells: ndarray::Array1<f64> = ndarray_npy::read_npy(&path).expect("cells");
    let peak = cells.iter().fold(0f64, |m, v| m.max(v.abs()));
    // A change a hundred times the tolerance, in one cell.
    cells[7] += 1e-7 * peak;
    ndarray_npy::write_npy(&path, &cells).expect("write cells");
    let output = reference(&python, &dir)
        .arg("--check")
        .output()
        .expect("the reference runs");
    assert_eq!(
        output.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&output.stdout)
    );
}

#[test]
fn converged_cgls_is_refused_for_other_methods() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("run");
    run(&request(
        "pentagram",
        LayoutSpec::cartesian(16, 16, 25.0),
        0.5,
        1,
        &dir,
    ));
    let err = reconstruct_folder_with(&dir, Some(Method::Gi), CglsStop::Converged, None)
        .expect_err("gi has no iteration to converge");
    assert!(
        matches!(&err, Error::Invalid { field, .. } if field == "cgls-stop"),
        "{err}"
    );
    assert!(err.to_string().contains("cgls only"), "{err}");
}
