//! The daemon's calibrations over a real TCP listener: `POST /v1/calibrations` on the sim
//! backend with a true instrument unlike the nominal one, listed and fetched; a run then uses
//! it by default (summary `flat_field: "measured"`, the reflectivity within 5 % of the truth)
//! and not with `"calibration": "none"`; a calibration of another layout or a stale one is
//! refused with a field error (or warned about); a calibration holding the rig refuses runs.

mod common;

use common::daemon::{config, problem, Daemon, WAIT};
use r3dcgi::calibration::mismatch::{four_squares, Perturbation};
use r3dcgi::calibration::StalePolicy;
use r3dcgi::daemon::{AppState, Config};
use r3dcgi_instrument::Instrument;
use reqwest::StatusCode;
use serde_json::{json, Value};
use std::path::Path;
use std::time::{Duration, Instant};

/// A daemon whose simulator shows the four squares (no instrument sections of its own).
async fn start(config: Config) -> Daemon {
    let state = AppState::open(config).expect("state");
    let mut scene = four_squares();
    scene.instrument = None;
    state.runs().set_scene(scene).expect("scene");
    Daemon::serve(state).await
}

/// Posts a run and waits for its end; returns its view.
async fn run(d: &Daemon, body: &Value) -> Value {
    let id = d.post_run(body).await;
    let deadline = Instant::now() + WAIT;
    loop {
        let v = d.get_json(&format!("/v1/runs/{id}")).await;
        if !matches!(v["state"].as_str(), Some("queued") | Some("running")) {
            assert_eq!(v["state"], "succeeded", "{v}");
            // A run reads as ended just before its task lets go of the rig (the window
            // issue 14 names); the next step of a test wants the rig free, so wait for it.
            let runs = d.state.as_ref().expect("in-process daemon").runs();
            while runs.active_id().is_some() {
                assert!(Instant::now() < deadline, "the rig never came free: {v}");
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            return v;
        }
        assert!(Instant::now() < deadline, "run never ended: {v}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

fn field_message(problem: &Value, field: &str) -> String {
    problem["errors"]
        .as_array()
        .expect("errors")
        .iter()
        .find(|e| e["field"] == field)
        .unwrap_or_else(|| panic!("no error for `{field}`: {problem}"))["message"]
        .as_str()
        .expect("message")
        .to_owned()
}

fn grid16() -> Value {
    json!({"kind": "cartesian", "cols": 16, "rows": 16, "max_radius_mm": 40})
}

/// A run of the four squares on the 16 x 16 grid: a Hadamard pass pair (so GI inverts exactly
/// and what errors remain are the instrument's), through `true_instrument`.
fn run_body(true_instrument: &Instrument) -> Value {
    json!({
        "layout": grid16(),
        "sampling_ratio": 2.0,
        "patterns": "hadamard",
        "method": "gi",
        "pulses_per_pattern": 200,
        "true_instrument": true_instrument.to_json(),
    })
}

/// Mean over the targets of `|estimate / truth - 1|` on the cells a target covers wholly, read
/// from the run folder (the reconstruction's `cells_k.npy` against `truth_cells_k.npy`).
fn reflectivity_error(run_dir: &Path, summary: &Value) -> f64 {
    let read = |name: String| -> Vec<f64> {
        let a: ndarray::Array1<f64> = ndarray_npy::read_npy(run_dir.join(name)).expect("npy");
        a.to_vec()
    };
    let (mut total, mut found) = (0.0, 0);
    for s in summary["slices"].as_array().expect("slices") {
        if s["target_distance_m"].is_null() || s["empty"] == true {
            continue;
        }
        let k = s["index"].as_u64().expect("index");
        let cells = read(format!("cells_{k}.npy"));
        let truth = read(format!("truth_cells_{k}.npy"));
        let peak = truth.iter().fold(0f64, |a, &v| a.max(v));
        let inside: Vec<usize> = (0..truth.len())
            .filter(|&c| peak > 0.0 && truth[c] >= 0.999 * peak)
            .collect();
        if inside.is_empty() {
            continue;
        }
        let est: f64 = inside.iter().map(|&c| cells[c]).sum::<f64>();
        let tru: f64 = inside.iter().map(|&c| truth[c]).sum::<f64>();
        total += (est / tru - 1.0).abs();
        found += 1;
    }
    assert!(found >= 3, "targets found: {found}: {summary}");
    total / f64::from(found)
}

fn spec_of(data_dir: &Path, run: &Value) -> Value {
    let id = run["id"].as_str().expect("id");
    let text = std::fs::read_to_string(data_dir.join("runs").join(id).join("spec.json"))
        .expect("spec.json");
    serde_json::from_str(&text).expect("spec JSON")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_calibration_posted_to_the_daemon_is_the_default_of_its_layouts_runs() {
    let tmp = tempfile::tempdir().expect("tmp");
    let data = tmp.path().join("data");
    let d = start(config(&data)).await;
    let truth = Perturbation::typical(&Instrument::default()).true_instrument;

    // Typed body: unknown fields and wrong types are named (each of them), then the values are
    // checked; nothing runs.
    let r = d
        .post_json(
            "/v1/calibrations",
            &json!({"layout": grid16(), "distance": 6, "seed": "one"}),
        )
        .await;
    let p = problem(r, 422, "invalid-request").await;
    assert!(
        field_message(&p, "distance").contains("unknown field"),
        "{p}"
    );
    assert!(field_message(&p, "seed").contains("invalid type"), "{p}");
    let r = d
        .post_json(
            "/v1/calibrations",
            &json!({"layout": grid16(), "reflectivity": 1.5, "distance_m": -1}),
        )
        .await;
    let p = problem(r, 422, "invalid-request").await;
    assert!(field_message(&p, "reflectivity").contains("(0, 1]"), "{p}");
    assert!(field_message(&p, "distance_m").contains("positive"), "{p}");
    let r = d
        .post_json(
            "/v1/calibrations",
            &json!({"layout": grid16(), "pulses_per_pattern": 20_000}),
        )
        .await;
    let p = problem(r, 422, "invalid-request").await;
    assert!(
        field_message(&p, "pulses_per_pattern").contains("laser.max_pulses_per_pattern"),
        "{p}"
    );
    assert_eq!(
        d.get("/v1/calibrations")
            .await
            .json::<Value>()
            .await
            .expect("list")["calibrations"],
        json!([])
    );

    // The calibration: dark run and white panel, seen through the true instrument.
    let r = d
        .post_json(
            "/v1/calibrations",
            &json!({"layout": grid16(), "distance_m": 6.0, "true_instrument": truth.to_json()}),
        )
        .await;
    assert_eq!(r.status(), StatusCode::CREATED);
    let location = r
        .headers()
        .get("location")
        .and_then(|v| v.to_str().ok())
        .expect("Location")
        .to_owned();
    let created: Value = r.json().await.expect("view");
    let cal_id = created["id"].as_str().expect("id").to_owned();
    assert_eq!(location, format!("/v1/calibrations/{cal_id}"));
    assert_eq!(created["backend"], "sim");
    assert_eq!(created["cells"], 256);
    assert!(data
        .join("calibrations")
        .join(&cal_id)
        .join("calibration.json")
        .exists());
    let list: Value = d.get("/v1/calibrations").await.json().await.expect("list");
    assert_eq!(list["calibrations"][0]["id"], cal_id.as_str());
    let record: Value = d.get(&location).await.json().await.expect("record");
    assert_eq!(record["id"], cal_id.as_str());
    assert_eq!(record["schema_version"], 1);
    // It measured the true rig's 0.4 ns delay of time zero.
    let t0 = record["time_zero_s"].as_f64().expect("time zero");
    assert!((t0 - 0.4e-9).abs() < 30e-12, "{t0}");
    problem(
        d.get("/v1/calibrations/cal-none").await,
        404,
        "calibration-not-found",
    )
    .await;
    problem(
        d.get("/v1/calibrations/bad%24id").await,
        400,
        "invalid-calibration-id",
    )
    .await;

    // A run of that layout names no calibration: the latest of its layout is used.
    let measured = run(&d, &run_body(&truth)).await;
    assert_eq!(measured["summary"]["flat_field"], "measured", "{measured}");
    let spec = spec_of(&data, &measured);
    assert_eq!(spec["calibration"]["id"], cal_id.as_str());
    let dir = data.join("runs").join(measured["id"].as_str().expect("id"));
    let err_measured = reflectivity_error(&dir, &measured["summary"]);
    assert!(
        err_measured < 0.05,
        "calibrated reflectivity error {err_measured}"
    );

    // "none" forces the nominal instrument: the mismatch shows.
    let mut body = run_body(&truth);
    body["calibration"] = json!("none");
    let nominal = run(&d, &body).await;
    assert_eq!(nominal["summary"]["flat_field"], "nominal");
    assert!(spec_of(&data, &nominal)["calibration"].is_null());
    let dir = data.join("runs").join(nominal["id"].as_str().expect("id"));
    let err_nominal = reflectivity_error(&dir, &nominal["summary"]);
    eprintln!("mean reflectivity error: calibrated {err_measured:.4}, nominal {err_nominal:.4}");
    assert!(
        err_nominal > 0.10 && err_nominal > 3.0 * err_measured,
        "nominal {err_nominal} vs calibrated {err_measured}"
    );

    // Another layout: named explicitly it is refused with a field error; by default the
    // calibration of another layout is simply not taken.
    let grid8 = json!({"kind": "cartesian", "cols": 8, "rows": 8, "max_radius_mm": 40});
    let r = d
        .post_json("/v1/runs", &json!({"layout": grid8, "calibration": cal_id}))
        .await;
    let p = problem(r, 422, "invalid-request").await;
    assert!(field_message(&p, "calibration").contains("layout"), "{p}");
    let r = d
        .post_json(
            "/v1/runs",
            &json!({"layout": grid8, "calibration": "/no/such/folder"}),
        )
        .await;
    let p = problem(r, 422, "invalid-request").await;
    assert!(
        field_message(&p, "calibration").contains("no calibration here"),
        "{p}"
    );
    let other = run(&d, &json!({"layout": grid8})).await;
    assert_eq!(other["summary"]["flat_field"], "nominal");

    // While a calibration holds the rig, runs and other calibrations are refused.
    let held = d
        .state
        .as_ref()
        .expect("in-process daemon")
        .runs()
        .begin_calibration()
        .await
        .expect("reserve");
    problem(
        d.post_json("/v1/runs", &json!({"layout": grid8})).await,
        409,
        "instrument-busy",
    )
    .await;
    problem(
        d.post_json("/v1/calibrations", &json!({"layout": grid8}))
            .await,
        409,
        "instrument-busy",
    )
    .await;
    drop(held);
    run(&d, &json!({"layout": grid8, "calibration": "none"})).await;
    d.stop().await;

    // Older than the configured age: refused by default ...
    let mut stale = config(&data);
    stale.calibration.max_age_hours = Some(1e-9);
    let d = start(stale.clone()).await;
    let p = problem(
        d.post_json("/v1/runs", &run_body(&truth)).await,
        422,
        "invalid-request",
    )
    .await;
    let message = field_message(&p, "calibration");
    assert!(
        message.contains("old") && message.contains(&cal_id),
        "{message}"
    );
    d.stop().await;
    // ... used with a warning under on_stale = "warn" (here as the configured default).
    stale.calibration.on_stale = StalePolicy::Warn;
    stale.calibration.default = Some(cal_id.clone());
    let d = start(stale).await;
    let warned = run(&d, &run_body(&truth)).await;
    assert_eq!(warned["summary"]["flat_field"], "measured");
    let spec = spec_of(&data, &warned);
    assert_eq!(spec["calibration"]["id"], cal_id.as_str());
    assert!(
        spec["calibration"]["warnings"][0]
            .as_str()
            .is_some_and(|w| w.contains("old")),
        "{spec}"
    );
    d.stop().await;
}

/// deploy/r3dcgi.toml's `[calibration]` section is what the daemon reads.
#[test]
fn the_documented_calibration_section_parses() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/r3dcgi.toml");
    let text = std::fs::read_to_string(path).expect("deploy/r3dcgi.toml");
    let c = Config::from_toml_str(&text, "deploy/r3dcgi.toml").expect("parses");
    c.validate().expect("valid");
    assert_eq!(c.calibration.on_stale, StalePolicy::Refuse);
    assert_eq!(c.calibration.default, None);
}
