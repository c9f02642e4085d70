//! Pattern families end to end: every family runs through the engine, is recorded in
//! `spec.json`, regenerates from it, reconstructs again to the same slices, measures the same on
//! the emulated drivers as on the simulated devices, and is selectable from the CLI and the REST
//! API.

mod common;

use axum::body::Body;
use axum::http::{header, Method as HttpMethod, Request, StatusCode};
use common::request;
use http_body_util::BodyExt;
use r3dcgi::acquire::RunStatus;
use r3dcgi::daemon::config::Token;
use r3dcgi::daemon::{self, router, AppState, Config};
use r3dcgi::imaging::layout::LayoutSpec;
use r3dcgi::imaging::patterns::{PatternFamily, PatternSet};
use r3dcgi::imaging::recon::Method;
use r3dcgi::run::{reconstruct_folder, simulate, Backend, Summary};
use serde_json::{json, Value};
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;
use tower::ServiceExt;

const TOKEN: &str = "test-token-0123456789abcdef";

fn retina_8x40() -> LayoutSpec {
    LayoutSpec::retina(8, 40, 25.0)
}

/// Runs pentagram with `family` to completion on a private multi-threaded runtime (the
/// emulated backend needs one).
fn run_family(
    family: PatternFamily,
    layout: LayoutSpec,
    sampling_ratio: f64,
    backend: Backend,
    out: &Path,
) -> Summary {
    let mut req = request("pentagram", layout, sampling_ratio, 1, out);
    req.run.patterns = family;
    req.backend = backend;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(simulate(&req, Arc::new(AtomicBool::new(false)), |_, _| {}))
        .expect("the run starts")
}

fn spec(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("spec.json")).expect("spec.json"))
        .expect("spec is JSON")
}

fn patterns_npy(dir: &Path) -> ndarray::Array2<u8> {
    ndarray_npy::read_npy(dir.join("patterns.npy")).expect("patterns.npy")
}

#[test]
fn every_family_runs_is_recorded_and_reconstructs_to_the_same_slices() {
    let cells = retina_8x40().build().expect("layout").len();
    let mut recorded = Vec::new();
    for family in PatternFamily::ALL {
        let dir = tempfile::tempdir().expect("tempdir");
        let s = run_family(family, retina_8x40(), 0.5, Backend::Sim, dir.path());
        assert_eq!(s.status, RunStatus::Succeeded, "{family}: {:?}", s.error);
        assert_eq!(s.patterns_completed, s.patterns, "{family}");
        assert!(!s.slices.is_empty(), "{family}: no slice");
        let spec = spec(dir.path());
        assert_eq!(spec["pattern_family"], family.as_str());
        // The spec alone regenerates every projected pattern.
        let seed = spec["seed"].as_u64().expect("seed");
        let bytes: Vec<u8> = patterns_npy(dir.path()).iter().copied().collect();
        assert_eq!(
            bytes,
            PatternSet::generate(family, seed, s.patterns, cells).to_bytes(),
            "{family}: patterns.npy is not what the spec says"
        );
        // Reconstructing the folder again gives the same slices, file for file.
        let again = tempfile::tempdir().expect("tempdir");
        let re = reconstruct_folder(dir.path(), None, Some(again.path())).expect("reconstructs");
        assert_eq!(re.slices, s.slices, "{family}");
        for k in 0..s.slices.len() {
            for f in [format!("cells_{k}.npy"), format!("slice_{k}.npy")] {
                assert_eq!(
                    std::fs::read(again.path().join(&f)).expect("again"),
                    std::fs::read(dir.path().join(&f)).expect("first"),
                    "{family}: {f}"
                );
            }
        }
        recorded.push(bytes);
    }
    assert_ne!(
        recorded[0], recorded[1],
        "complementary differs from bernoulli"
    );
    assert_ne!(recorded[0], recorded[2], "hadamard differs from bernoulli");
}

#[test]
fn complementary_runs_project_each_draw_then_its_complement() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = run_family(
        PatternFamily::Complementary,
        LayoutSpec::cartesian(16, 16, 25.0),
        0.5,
        Backend::Sim,
        dir.path(),
    );
    assert_eq!(s.status, RunStatus::Succeeded, "{:?}", s.error);
    let p = patterns_npy(dir.path());
    let bernoulli = PatternSet::bernoulli(1, s.patterns.div_ceil(2), p.ncols());
    for m in 0..p.nrows() {
        for c in 0..p.ncols() {
            let draw = u8::from(bernoulli.bit(m / 2, c));
            assert_eq!(p[[m, c]], if m % 2 == 0 { draw } else { 1 - draw });
        }
    }
}

#[test]
fn a_full_hadamard_pass_images_far_better_than_bernoulli_when_light_is_plenty() {
    // 16 x 16 = 256 cells, SR 1: exactly one full pass of the 256 x 256 matrix. With 100 pulses
    // per pattern the photon noise is small, so what is left is each family's cross-talk.
    let snr = |family| {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut req = request(
            "pentagram",
            LayoutSpec::cartesian(16, 16, 25.0),
            1.0,
            1,
            dir.path(),
        );
        req.run.patterns = family;
        req.run.pulses_per_pattern = 100;
        let s = common::run(&req);
        assert_eq!(s.status, RunStatus::Succeeded, "{family}");
        s.slices[0].snr_db.expect("pentagram has a truth")
    };
    let (bernoulli, hadamard) = (snr(PatternFamily::Bernoulli), snr(PatternFamily::Hadamard));
    assert!(
        hadamard > 12.0 && hadamard > bernoulli + 6.0,
        "hadamard {hadamard:.2} dB, bernoulli {bernoulli:.2} dB"
    );
}

#[test]
fn emulated_drivers_measure_non_bernoulli_families_like_the_simulated_devices() {
    for family in [PatternFamily::Hadamard, PatternFamily::Complementary] {
        let a = tempfile::tempdir().expect("tempdir");
        let b = tempfile::tempdir().expect("tempdir");
        let layout = LayoutSpec::cartesian(16, 16, 25.0);
        let sim = run_family(family, layout.clone(), 0.5, Backend::Sim, a.path());
        let emu = run_family(family, layout, 0.5, Backend::Emulated, b.path());
        assert_eq!(
            emu.status,
            RunStatus::Succeeded,
            "{family}: {:?}",
            emu.error
        );
        assert_eq!(emu.backend, "emulated");
        for f in ["patterns.npy", "histograms.npy"] {
            assert_eq!(
                std::fs::read(a.path().join(f)).expect("sim"),
                std::fs::read(b.path().join(f)).expect("emulated"),
                "{family}: {f}"
            );
        }
        assert_eq!(spec(b.path())["pattern_family"], family.as_str());
        assert_eq!(sim.slices.len(), emu.slices.len(), "{family}");
    }
}

#[test]
fn the_cli_selects_a_family_and_refuses_an_unknown_one() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("run");
    let args = |family: &str| {
        std::process::Command::new(env!("CARGO_BIN_EXE_r3dcgi"))
            .args([
                "simulate",
                "--scene",
                "pentagram",
                "--layout",
                "cartesian",
                "--cols",
                "16",
                "--rows",
                "16",
                "--max-radius-mm",
                "25",
                "--patterns",
                family,
                "--out",
            ])
            .arg(&out)
            .output()
            .expect("binary runs")
    };
    let ok = args("hadamard");
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    assert_eq!(spec(&out)["pattern_family"], "hadamard");
    let bad = args("walsh");
    assert_eq!(bad.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(
        stderr.contains("walsh") && stderr.contains("complementary"),
        "{stderr}"
    );
}

async fn send(
    state: &AppState,
    method: HttpMethod,
    path: &str,
    body: Option<Value>,
) -> (StatusCode, Value) {
    let mut b = Request::builder()
        .method(method)
        .uri(path)
        .header(header::AUTHORIZATION, format!("Bearer {TOKEN}"));
    let body = match body {
        Some(v) => {
            b = b.header(header::CONTENT_TYPE, "application/json");
            Body::from(v.to_string())
        }
        None => Body::empty(),
    };
    let resp = tokio::time::timeout(
        Duration::from_secs(20),
        router(state.clone()).oneshot(b.body(body).expect("request")),
    )
    .await
    .expect("response in time")
    .expect("infallible");
    let status = resp.status();
    let bytes = resp.into_body().collect().await.expect("body").to_bytes();
    (
        status,
        serde_json::from_slice(&bytes).unwrap_or(Value::Null),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_rest_api_takes_patterns_records_them_and_refuses_unknown_names() {
    let dir = tempfile::tempdir().expect("tempdir");
    let state = AppState::open(Config {
        data_dir: dir.path().to_path_buf(),
        auth: daemon::config::AuthConfig {
            tokens: vec![Token::new(TOKEN)],
            open_reads: false,
        },
        ..Config::default()
    })
    .expect("state");
    let layout = json!({"kind": "cartesian", "cols": 16, "rows": 16, "max_radius_mm": 25});

    for bad in [json!("walsh"), json!(3)] {
        let (status, p) = send(
            &state,
            HttpMethod::POST,
            "/v1/runs",
            Some(json!({"layout": layout, "patterns": bad})),
        )
        .await;
        assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{p}");
        let errors = p["errors"].as_array().expect("field errors");
        assert!(
            errors.iter().any(|e| e["field"] == "patterns"),
            "{bad}: {p}"
        );
    }

    for (body, expected) in [
        (
            json!({"layout": layout, "patterns": "hadamard"}),
            "hadamard",
        ),
        (json!({"layout": layout}), "bernoulli"),
    ] {
        let (status, created) = send(&state, HttpMethod::POST, "/v1/runs", Some(body)).await;
        assert_eq!(status, StatusCode::ACCEPTED, "{created}");
        let id = created["id"].as_str().expect("run id").to_owned();
        let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
        loop {
            let (_, view) = send(&state, HttpMethod::GET, &format!("/v1/runs/{id}"), None).await;
            if view["state"] == "succeeded" {
                break;
            }
            assert!(
                !["failed", "cancelled", "interrupted"]
                    .contains(&view["state"].as_str().unwrap_or("")),
                "{view}"
            );
            assert!(
                tokio::time::Instant::now() < deadline,
                "run did not finish: {view}"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let (status, spec) = send(
            &state,
            HttpMethod::GET,
            &format!("/v1/runs/{id}/spec.json"),
            None,
        )
        .await;
        assert_eq!(status, StatusCode::OK, "{spec}");
        assert_eq!(spec["pattern_family"], expected, "{spec}");
        assert_eq!(spec["daemon"]["request"]["patterns"], expected, "{spec}");
    }
}

#[test]
fn every_family_and_method_gives_a_finite_snr_on_pentagram_retina() {
    // Not an assertion of any ordering: prints the table the pattern families were judged by.
    for sr in [0.5, 1.0] {
        for family in PatternFamily::ALL {
            for method in [Method::Gi, Method::Dgi] {
                let dir = tempfile::tempdir().expect("tempdir");
                let mut req = request("pentagram", retina_8x40(), sr, 1, dir.path());
                req.run.patterns = family;
                req.run.method = method;
                let s = common::run(&req);
                assert_eq!(s.status, RunStatus::Succeeded);
                let snr = s.slices.first().and_then(|sl| sl.snr_db);
                assert!(
                    snr.is_some_and(f64::is_finite),
                    "{family} {method:?} SR {sr}"
                );
                eprintln!(
                    "SR {sr} {family:<13} {:<3} snr {:.2} dB",
                    method.as_str(),
                    snr.unwrap_or(f64::NAN)
                );
            }
        }
    }
}
