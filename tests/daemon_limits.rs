//! Issue 14, item 2, over a real TCP listener: requests that would store terabytes are refused
//! naming the `[limits]` key, duplicate JSON keys are refused naming the key, a repetition rate
//! whose period no pulser holds is refused at validation, and runs are deleted on request
//! (`DELETE /v1/runs/{id}`, never while active), marked kept (`PATCH`), and removed by the
//! retention policy (by age, by size, by its timer), which spares kept and active runs.

mod common;

use common::daemon::{config, problem, send, Daemon, TOKEN, WAIT};

use r3dcgi::daemon::limits::dir_bytes;
use r3dcgi::daemon::retention::{retention_pass, RetentionConfig};
use r3dcgi::daemon::Config;
use r3dcgi_sim::SimTiming;
use reqwest::StatusCode;
use serde_json::{json, Value};
use std::path::Path;
use std::time::{Duration, Instant};

fn retina_8x40() -> Value {
    json!({"kind": "retina", "rings": 8, "sectors": 40, "max_radius_mm": 25})
}

/// A small run that ends in well under a second on the fast simulator.
fn small_run() -> Value {
    json!({"layout": {"kind": "cartesian", "cols": 8, "rows": 8}, "sampling_ratio": 0.5})
}

/// POSTs `body` as it is written (so it can hold what `serde_json::Value` cannot: a key twice).
async fn post_text(d: &Daemon, path: &str, body: &str) -> reqwest::Response {
    send(
        d.client
            .post(d.url(path))
            .bearer_auth(TOKEN)
            .header("content-type", "application/json")
            .body(body.to_owned()),
    )
    .await
}

async fn run_count(d: &Daemon) -> usize {
    d.get_json("/v1/runs").await["runs"]
        .as_array()
        .expect("runs")
        .len()
}

fn run_folders(data_dir: &Path) -> usize {
    std::fs::read_dir(data_dir.join("runs")).map_or(0, |r| r.count())
}

async fn delete(d: &Daemon, id: &str) -> reqwest::Response {
    send(
        d.client
            .delete(d.url(&format!("/v1/runs/{id}")))
            .bearer_auth(TOKEN),
    )
    .await
}

async fn patch(d: &Daemon, id: &str, body: &Value) -> reqwest::Response {
    send(
        d.client
            .patch(d.url(&format!("/v1/runs/{id}")))
            .bearer_auth(TOKEN)
            .json(body),
    )
    .await
}

async fn metrics_text(d: &Daemon) -> String {
    let r = d.get("/metrics").await;
    assert_eq!(r.status(), StatusCode::OK);
    r.text().await.expect("metrics text")
}

/// A finished small run's id.
async fn ended_run(d: &Daemon) -> String {
    let id = d.post_run(&small_run()).await;
    let v = d.wait_end(&id).await;
    assert_eq!(v["state"], "succeeded", "{v}");
    id
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_issue_request_for_terabytes_is_refused_naming_the_limit_and_creates_no_run() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let d = Daemon::start(config(&data)).await;
    // The issue's request: ~2 M patterns of 1,048,576 bins, about 8 TB of histograms.
    let huge = json!({"layout": {"kind": "cartesian", "cols": 128, "rows": 128},
                      "sampling_ratio": 122, "bins": 1048576});
    let p = problem(d.post_json("/v1/runs", &huge).await, 422, "limit-exceeded").await;
    assert_eq!(p["limit"], "limits.max_patterns_per_run", "{p}");
    assert_eq!(p["requested"], 1_998_848, "{p}");
    assert_eq!(p["allowed"], 1_000_000, "{p}");
    assert!(
        p["detail"]
            .as_str()
            .is_some_and(|t| t.contains("limits.max_patterns_per_run")),
        "{p}"
    );
    // The bins alone are over their own limit.
    let wide = json!({"layout": retina_8x40(), "bins": 1048576});
    let p = problem(d.post_json("/v1/runs", &wide).await, 422, "limit-exceeded").await;
    assert_eq!(p["limit"], "limits.max_bins", "{p}");
    assert_eq!(p["requested"], 1_048_576);
    assert_eq!(run_count(&d).await, 0);
    assert_eq!(run_folders(&data), 0);
    d.stop().await;

    // A byte limit below an ordinary run's estimate refuses it, runs and calibrations alike.
    let c = Config {
        limits: r3dcgi::daemon::limits::LimitsConfig {
            max_run_bytes: 1_000_000,
            max_patterns_per_run: 50,
            ..Default::default()
        },
        ..config(&data)
    };
    let d = Daemon::start(c).await;
    let p = problem(
        d.post_json("/v1/runs", &small_run()).await,
        422,
        "limit-exceeded",
    )
    .await;
    assert_eq!(p["limit"], "limits.max_run_bytes", "{p}");
    assert!(
        p["requested"].as_u64().expect("requested") > 1_000_000,
        "{p}"
    );
    assert_eq!(p["allowed"], 1_000_000);
    // 64 dark frames and the panel's patterns are more than 50.
    let p = problem(
        d.post_json(
            "/v1/calibrations",
            &json!({"layout": {"kind": "cartesian", "cols": 8, "rows": 8}}),
        )
        .await,
        422,
        "limit-exceeded",
    )
    .await;
    assert_eq!(p["limit"], "limits.max_patterns_per_run", "{p}");
    assert_eq!(
        d.get_json("/v1/calibrations").await["calibrations"],
        json!([])
    );
    assert_eq!(run_count(&d).await, 0);
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_data_directory_limit_counts_what_is_stored() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let d = Daemon::start(config(&data)).await;
    ended_run(&d).await;
    d.stop().await;
    // The directory as it is now is the limit: no further run fits.
    let held = dir_bytes(&data);
    let c = Config {
        limits: r3dcgi::daemon::limits::LimitsConfig {
            max_data_dir_bytes: Some(held),
            ..Default::default()
        },
        ..config(&data)
    };
    let d = Daemon::start(c).await;
    let p = problem(
        d.post_json("/v1/runs", &small_run()).await,
        422,
        "limit-exceeded",
    )
    .await;
    assert_eq!(p["limit"], "limits.max_data_dir_bytes", "{p}");
    assert_eq!(p["allowed"], held);
    assert!(p["requested"].as_u64().expect("requested") > held, "{p}");
    assert_eq!(run_count(&d).await, 1);
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn duplicate_keys_and_a_period_no_pulser_holds_are_refused_by_field() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let d = Daemon::start(config(&data)).await;
    // The issue's body: the last `sampling_ratio` used to win.
    let body = r#"{"layout": {"kind": "cartesian", "cols": 8, "rows": 8},
                   "sampling_ratio": 0.5, "sampling_ratio": 99999}"#;
    let p = problem(
        post_text(&d, "/v1/runs", body).await,
        422,
        "invalid-request",
    )
    .await;
    assert_eq!(p["errors"][0]["field"], "sampling_ratio", "{p}");
    // Nested keys are named by their path, in every body that takes JSON.
    let body = r#"{"layout": {"kind": "cartesian", "cols": 8, "rows": 8, "cols": 9}}"#;
    let p = problem(
        post_text(&d, "/v1/runs", body).await,
        422,
        "invalid-request",
    )
    .await;
    assert_eq!(p["errors"][0]["field"], "layout.cols", "{p}");
    let p = problem(
        post_text(&d, "/v1/calibrations", body).await,
        422,
        "invalid-request",
    )
    .await;
    assert_eq!(p["errors"][0]["field"], "layout.cols", "{p}");
    let scene = r#"{"name": "a", "name": "b", "targets": []}"#;
    let r = send(
        d.client
            .put(d.url("/v1/sim/scene"))
            .bearer_auth(TOKEN)
            .header("content-type", "application/json")
            .body(scene),
    )
    .await;
    let p = problem(r, 422, "invalid-request").await;
    assert_eq!(p["errors"][0]["field"], "name", "{p}");

    // 5e-324 Hz is a period of 1/5e-324 = infinity: refused before a run exists.
    let slow = json!({"layout": retina_8x40(), "repetition_rate_hz": 5e-324});
    let p = problem(d.post_json("/v1/runs", &slow).await, 422, "invalid-request").await;
    let fields: Vec<&str> = p["errors"]
        .as_array()
        .expect("errors")
        .iter()
        .filter_map(|e| e["field"].as_str())
        .collect();
    assert_eq!(fields, ["repetition_rate_hz"], "{p}");
    // Subnormal and negative values of the other numbers are refused by name too.
    for (field, value) in [
        ("pulse_energy_j", json!(5e-324)),
        ("bin_width_ps", json!(5e-324)),
        ("offset_ns", json!(-1.0)),
        ("sampling_ratio", json!(5e-324)),
    ] {
        let mut body = json!({"layout": retina_8x40()});
        body[field] = value;
        let p = problem(d.post_json("/v1/runs", &body).await, 422, "invalid-request").await;
        assert_eq!(p["errors"][0]["field"], field, "{p}");
    }
    let cal = json!({"layout": {"kind": "cartesian", "cols": 8, "rows": 8}, "repetition_rate_hz": 5e-324});
    let p = problem(
        d.post_json("/v1/calibrations", &cal).await,
        422,
        "invalid-request",
    )
    .await;
    assert_eq!(p["errors"][0]["field"], "repetition_rate_hz", "{p}");
    assert_eq!(run_count(&d).await, 0);
    assert_eq!(run_folders(&data), 0);
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn runs_are_deleted_once_ended_and_refused_while_active() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let mut c = config(&data);
    // Realistic device timing, so the long run is still going while it is asked to go.
    c.sim_timing = SimTiming::Realistic;
    let d = Daemon::start(c).await;
    let long = d
        .post_run(&json!({"layout": retina_8x40(), "sampling_ratio": 8.0}))
        .await;
    let p = problem(delete(&d, &long).await, 409, "run-active").await;
    assert!(
        matches!(p["state"].as_str(), Some("queued") | Some("running")),
        "{p}"
    );
    assert!(data.join("runs").join(&long).is_dir());
    let r = d
        .post_json(&format!("/v1/runs/{long}/cancel"), &json!({}))
        .await;
    assert!(r.status() == StatusCode::OK || r.status() == StatusCode::ACCEPTED);
    assert_eq!(d.wait_end(&long).await["state"], "cancelled");
    // Ended: 204, the folder and the row are gone.
    let r = delete(&d, &long).await;
    assert_eq!(r.status(), StatusCode::NO_CONTENT);
    assert!(!data.join("runs").join(&long).exists());
    problem(
        d.get(&format!("/v1/runs/{long}")).await,
        404,
        "run-not-found",
    )
    .await;
    assert_eq!(run_count(&d).await, 0);
    // Unknown and malformed ids.
    problem(delete(&d, &long).await, 404, "run-not-found").await;
    problem(delete(&d, "not-a-run").await, 400, "invalid-run-id").await;
    assert!(metrics_text(&d)
        .await
        .contains("r3dcgi_runs_deleted_total{reason=\"request\"} 1"));
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kept_is_set_by_patch_shown_in_the_view_and_spared_by_retention_by_age() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let d = Daemon::start(config(&data)).await;
    let old = ended_run(&d).await;
    let kept = ended_run(&d).await;
    assert_eq!(d.get_json(&format!("/v1/runs/{kept}")).await["kept"], false);
    let r = patch(&d, &kept, &json!({"kept": true})).await;
    assert_eq!(r.status(), StatusCode::OK);
    let v: Value = r.json().await.expect("view");
    assert_eq!(v["kept"], true);
    assert_eq!(v["id"], kept.as_str());
    assert_eq!(d.get_json(&format!("/v1/runs/{kept}")).await["kept"], true);
    // Unknown fields, a wrong type, a duplicate, an unknown run.
    let p = problem(
        patch(&d, &kept, &json!({"kept": true, "label": "x"})).await,
        422,
        "invalid-request",
    )
    .await;
    assert_eq!(p["errors"][0]["field"], "label", "{p}");
    problem(
        patch(&d, &kept, &json!({"kept": "yes"})).await,
        422,
        "invalid-request",
    )
    .await;
    let r = send(
        d.client
            .patch(d.url(&format!("/v1/runs/{kept}")))
            .bearer_auth(TOKEN)
            .header("content-type", "application/json")
            .body(r#"{"kept": true, "kept": false}"#),
    )
    .await;
    problem(r, 422, "invalid-request").await;
    problem(
        patch(&d, "r-20000101T000000Z-000000", &json!({"kept": true})).await,
        404,
        "run-not-found",
    )
    .await;

    // A pass a year from now with a one-day limit: the old run goes, the kept one stays.
    let state = d.state.clone().expect("in-process");
    let policy = RetentionConfig {
        max_age_days: Some(1.0),
        ..Default::default()
    };
    let now = r3dcgi::storage::now_unix_s();
    let report = tokio::task::spawn_blocking({
        let (state, policy, data) = (state.clone(), policy.clone(), data.clone());
        move || retention_pass(state.runs(), state.metrics(), &policy, &data, now)
    })
    .await
    .expect("pass");
    assert!(
        report.deleted.is_empty(),
        "nothing is a day old yet: {report:?}"
    );
    let report = tokio::task::spawn_blocking({
        let (state, data) = (state.clone(), data.clone());
        move || {
            retention_pass(
                state.runs(),
                state.metrics(),
                &policy,
                &data,
                now + 365.0 * 86_400.0,
            )
        }
    })
    .await
    .expect("pass");
    assert_eq!(report.deleted, std::slice::from_ref(&old));
    assert!(report.errors.is_empty(), "{report:?}");
    problem(
        d.get(&format!("/v1/runs/{old}")).await,
        404,
        "run-not-found",
    )
    .await;
    assert!(!data.join("runs").join(&old).exists());
    assert_eq!(d.get_json(&format!("/v1/runs/{kept}")).await["kept"], true);
    assert!(metrics_text(&d)
        .await
        .contains("r3dcgi_runs_deleted_total{reason=\"retention\"} 1"));
    // DELETE is the operator's explicit word: it removes a kept run too.
    assert_eq!(delete(&d, &kept).await.status(), StatusCode::NO_CONTENT);
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn retention_by_size_deletes_the_longest_ended_runs_until_the_total_fits() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let d = Daemon::start(config(&data)).await;
    let ids = [
        ended_run(&d).await,
        ended_run(&d).await,
        ended_run(&d).await,
    ];
    let sizes: Vec<u64> = ids
        .iter()
        .map(|id| dir_bytes(&data.join("runs").join(id)))
        .collect();
    assert!(sizes.iter().all(|s| *s > 0), "{sizes:?}");
    // Room for everything but the oldest run (with half a run to spare).
    let total = dir_bytes(&data);
    let policy = RetentionConfig {
        max_total_bytes: Some(total - sizes[0] + sizes[1] / 2),
        ..Default::default()
    };
    let state = d.state.clone().expect("in-process");
    let report = tokio::task::spawn_blocking({
        let data = data.clone();
        move || {
            retention_pass(
                state.runs(),
                state.metrics(),
                &policy,
                &data,
                r3dcgi::storage::now_unix_s(),
            )
        }
    })
    .await
    .expect("pass");
    assert_eq!(report.deleted, ids[..1], "{report:?}");
    assert_eq!(run_count(&d).await, 2);
    for id in &ids[1..] {
        assert_eq!(
            d.get_json(&format!("/v1/runs/{id}")).await["state"],
            "succeeded"
        );
    }
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_retention_timer_spares_a_running_run_and_deletes_it_once_ended() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let mut c = config(&data);
    c.sim_timing = SimTiming::Realistic;
    // Everything ended more than ~0.1 s ago goes, checked every second.
    c.retention = RetentionConfig {
        max_age_days: Some(1e-6),
        max_total_bytes: None,
        interval_s: 1,
    };
    let d = Daemon::start(c).await;
    let id = d
        .post_run(&json!({"layout": retina_8x40(), "sampling_ratio": 8.0}))
        .await;
    d.wait_for(&id, |v| v["progress"]["done"].as_u64().unwrap_or(0) >= 1)
        .await;
    // Two passes at least while it runs: it is still there.
    tokio::time::sleep(Duration::from_millis(2500)).await;
    let v = d.get_json(&format!("/v1/runs/{id}")).await;
    assert_eq!(v["state"], "running", "{v}");
    let r = d
        .post_json(&format!("/v1/runs/{id}/cancel"), &json!({}))
        .await;
    assert!(r.status() == StatusCode::OK || r.status() == StatusCode::ACCEPTED);
    // Once ended, the timer's next pass removes it.
    let deadline = Instant::now() + WAIT;
    loop {
        let r = d.get(&format!("/v1/runs/{id}")).await;
        if r.status() == StatusCode::NOT_FOUND {
            break;
        }
        assert!(Instant::now() < deadline, "retention never deleted {id}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(!data.join("runs").join(&id).exists());
    assert!(metrics_text(&d)
        .await
        .contains("r3dcgi_runs_deleted_total{reason=\"retention\"} 1"));
    d.stop().await;
}
