//! The daemon end to end over a real TCP listener: runs created, followed over SSE, fetched and
//! compared with `simulate`; busy, auth, media-type, validation and not-found answers; cancel,
//! safety stop, idempotency, the scene, metrics; a fault through the emulated backend; and the
//! real binary killed with SIGKILL mid-run, restarted, and its run found interrupted with its data.

mod common;

use common::daemon::{client, config, follow, problem, send, Daemon, TOKEN, WAIT};

use r3dcgi::daemon::BackendChoice;
use r3dcgi::imaging::layout::LayoutSpec;
use r3dcgi_sim::SimTiming;
use reqwest::StatusCode;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

fn retina_8x40() -> Value {
    json!({"kind": "retina", "rings": 8, "sectors": 40, "max_radius_mm": 25})
}

async fn bytes(d: &Daemon, path: &str) -> Vec<u8> {
    let r = d.get(path).await;
    assert_eq!(r.status(), StatusCode::OK, "GET {path}");
    r.bytes().await.expect("body").to_vec()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_followed_to_the_end_gives_the_same_results_as_simulate() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = Daemon::start(config(&dir.path().join("data"))).await;
    let body = json!({"layout": retina_8x40(), "sampling_ratio": 0.3, "seed": 7});
    let id = d.post_run(&body).await;
    let events = follow(&d, &id, None).await;
    assert_eq!(events[0].event, "snapshot", "{events:?}");
    assert_eq!(events[0].data["id"], id.as_str());
    let last = events.last().expect("events");
    assert_eq!(last.event, "state");
    assert_eq!(last.data["state"], "succeeded");
    // Ids increase strictly after the snapshot.
    let ids: Vec<u64> = events.iter().skip(1).filter_map(|e| e.id).collect();
    assert!(ids.windows(2).all(|w| w[0] < w[1]), "{ids:?}");
    let progress: Vec<u64> = events
        .iter()
        .filter(|e| e.event == "progress")
        .filter_map(|e| e.data["done"].as_u64())
        .collect();
    assert!(progress.windows(2).all(|w| w[0] <= w[1]), "{progress:?}");

    let run = d.get_json(&format!("/v1/runs/{id}")).await;
    assert_eq!(run["state"], "succeeded");
    let total = run["progress"]["total"].as_u64().expect("total");
    assert_eq!(run["progress"]["done"], total);
    assert_eq!(run["summary"]["patterns_completed"], total);
    assert!(run["summary"]["safety"]["laser_disarmed"]
        .as_bool()
        .expect("safety"));

    // The same spec and seed through `simulate`.
    let out = dir.path().join("simulated");
    let req = common::request(
        "paper",
        LayoutSpec::Retina {
            rings: Some(8),
            sectors: Some(40),
            fovea_radius_mm: None,
            max_radius_mm: Some(25.0),
            fovea_pitch_mm: None,
            mm_per_mirror: None,
            snap_rows_to_4: None,
        },
        0.3,
        7,
        &out,
    );
    let summary = r3dcgi::run::simulate(
        &req,
        std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false)),
        |_, _| {},
    )
    .await
    .expect("simulate");
    assert_eq!(summary.patterns as u64, total);
    for (api, file) in [
        ("histograms.npy", "histograms.npy"),
        ("patterns.npy", "patterns.npy"),
        ("saturated.npy", "saturated.npy"),
        ("depth.npy", "depth.npy"),
        ("depth.png", "depth.png"),
        ("pointcloud.ply", "pointcloud.ply"),
        ("slices/0.npy", "slice_0.npy"),
        ("slices/0.png", "slice_0.png"),
        ("slices/0/logpolar.npy", "slice_0_logpolar.npy"),
    ] {
        let got = bytes(&d, &format!("/v1/runs/{id}/{api}")).await;
        let want = std::fs::read(out.join(file)).expect("simulated file");
        assert!(got == want, "{api} differs from simulate's {file}");
    }
    let served: Value =
        serde_json::from_slice(&bytes(&d, &format!("/v1/runs/{id}/summary.json")).await)
            .expect("summary");
    assert_eq!(
        served["slices"].as_array().map(Vec::len),
        Some(summary.slices.len())
    );
    for (a, b) in served["slices"]
        .as_array()
        .expect("slices")
        .iter()
        .zip(&summary.slices)
    {
        assert_eq!(a["depth_m"].as_f64(), Some(b.depth_m));
        assert_eq!(a["snr_db"].as_f64(), b.snr_db);
    }
    let spec: Value = serde_json::from_slice(&bytes(&d, &format!("/v1/runs/{id}/spec.json")).await)
        .expect("spec");
    assert_eq!(spec["daemon"]["run_id"], id.as_str());
    assert!(spec["devices"].as_array().is_some_and(|a| a.len() == 3));
    assert!(
        spec["daemon"]["config"]["auth"]["tokens"].is_number(),
        "tokens are not recorded"
    );
    assert!(!spec.to_string().contains(TOKEN));
    let png = bytes(&d, &format!("/v1/runs/{id}/preview.png")).await;
    assert_eq!(&png[1..4], b"PNG");

    // Resuming after an event replays exactly what followed it.
    let resume_from = ids[ids.len() / 2];
    let resumed = follow(&d, &id, Some(resume_from)).await;
    let resumed_ids: Vec<u64> = resumed.iter().filter_map(|e| e.id).collect();
    let expected: Vec<u64> = ids.iter().copied().filter(|i| *i > resume_from).collect();
    assert_eq!(resumed_ids, expected);

    // Listed, newest first, and filterable by state.
    let list = d.get_json("/v1/runs?state=succeeded").await;
    assert_eq!(list["runs"][0]["id"], id.as_str());
    let metrics = d.get("/metrics").await.text().await.expect("metrics");
    assert!(
        metrics.contains("r3dcgi_runs{state=\"succeeded\"} 1"),
        "{metrics}"
    );
    assert!(
        metrics.contains(&format!("r3dcgi_patterns_acquired_total {total}")),
        "{metrics}"
    );
    assert!(metrics.contains("r3dcgi_http_request_duration_seconds_bucket"));
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn busy_cancel_safety_stop_and_idempotency() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut c = config(&dir.path().join("data"));
    // Realistic device timing: ~5 ms per pattern, so the run is still going while we poke it.
    c.sim_timing = SimTiming::Realistic;
    let d = Daemon::start(c).await;
    let long = json!({"layout": retina_8x40(), "sampling_ratio": 2.0, "seed": 3});
    let first = {
        let r = send(
            d.client
                .post(d.url("/v1/runs"))
                .bearer_auth(TOKEN)
                .header("idempotency-key", "exp-42")
                .json(&long),
        )
        .await;
        assert_eq!(r.status(), StatusCode::ACCEPTED);
        let v: Value = r.json().await.expect("JSON");
        v["id"].as_str().expect("id").to_owned()
    };
    // The same key and body is the same run, not a second one (and not a 409).
    let again = send(
        d.client
            .post(d.url("/v1/runs"))
            .bearer_auth(TOKEN)
            .header("idempotency-key", "exp-42")
            .json(&long),
    )
    .await;
    assert_eq!(again.status(), StatusCode::ACCEPTED);
    let v: Value = again.json().await.expect("JSON");
    assert_eq!(v["id"], first.as_str());
    // The same key with another body is refused.
    let other = send(
        d.client
            .post(d.url("/v1/runs"))
            .bearer_auth(TOKEN)
            .header("idempotency-key", "exp-42")
            .json(&json!({"layout": retina_8x40(), "seed": 4})),
    )
    .await;
    problem(other, 422, "idempotency-key-reused").await;
    // A second run while the first is active: 409 naming it.
    let busy = d
        .post_json("/v1/runs", &json!({"layout": retina_8x40()}))
        .await;
    let p = problem(busy, 409, "instrument-busy").await;
    assert_eq!(p["active_run"], first.as_str());

    // While running: progress with an ETA, a live preview, results not yet.
    let running = d
        .wait_for(&first, |v| {
            v["progress"]["done"].as_u64().unwrap_or(0) >= 50
        })
        .await;
    assert_eq!(running["state"], "running");
    assert!(running["progress"]["eta_s"]
        .as_f64()
        .is_some_and(|e| e > 0.0));
    let png = bytes(&d, &format!("/v1/runs/{first}/preview.png")).await;
    assert_eq!(&png[1..4], b"PNG");
    problem(
        d.get(&format!("/v1/runs/{first}/histograms.npy")).await,
        409,
        "run-not-finished",
    )
    .await;

    // Cancel: the run ends cancelled and keeps what it measured.
    let r = d
        .post_json(&format!("/v1/runs/{first}/cancel"), &json!({}))
        .await;
    assert!(r.status() == StatusCode::OK || r.status() == StatusCode::ACCEPTED);
    let ended = d.wait_end(&first).await;
    assert_eq!(ended["state"], "cancelled", "{ended}");
    let kept = ended["summary"]["patterns_completed"]
        .as_u64()
        .expect("kept");
    assert!(kept >= 50 && kept < ended["progress"]["total"].as_u64().expect("total"));
    let h = bytes(&d, &format!("/v1/runs/{first}/histograms.npy")).await;
    assert!(h.len() > (kept * 1024 * 4) as usize);
    problem(
        d.post_json(&format!("/v1/runs/{first}/cancel"), &json!({}))
            .await,
        409,
        "run-finished",
    )
    .await;

    // A safety stop mid-run: the run fails, the laser is disarmed and the DMD parked.
    let second = d.post_run(&long).await;
    d.wait_for(&second, |v| {
        v["progress"]["done"].as_u64().unwrap_or(0) >= 20
    })
    .await;
    let r = d.post_json("/v1/safety/stop", &json!({})).await;
    assert_eq!(r.status(), StatusCode::OK);
    let report: Value = r.json().await.expect("JSON");
    assert_eq!(report["stopped_run"], second.as_str());
    assert_eq!(report["laser_disarmed"], true);
    assert_eq!(report["dmd_parked"], true);
    let ended = d.wait_end(&second).await;
    assert_eq!(ended["state"], "failed");
    assert_eq!(ended["error"]["kind"], "safety-stop");
    assert!(ended["summary"]["patterns_completed"].as_u64().unwrap_or(0) >= 20);
    // With nothing running it is still answered, never refused.
    let r = d.post_json("/v1/safety/stop", &json!({})).await;
    assert_eq!(r.status(), StatusCode::OK);
    let report: Value = r.json().await.expect("JSON");
    assert!(report["stopped_run"].is_null());
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_requests_get_problems_that_name_what_is_wrong() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut c = config(&dir.path().join("data"));
    c.laser.max_pulses_per_pattern = 100;
    let d = Daemon::start(c).await;
    // 401 with a challenge, on reads and writes.
    let r = send(d.client.get(d.url("/v1/runs"))).await;
    assert!(r.headers().contains_key("www-authenticate"));
    problem(r, 401, "unauthorized").await;
    let r = send(
        d.client
            .post(d.url("/v1/runs"))
            .bearer_auth("wrong-token-0123456789")
            .json(&json!({"layout": retina_8x40()})),
    )
    .await;
    problem(r, 401, "unauthorized").await;
    // 415.
    let r = send(
        d.client
            .post(d.url("/v1/runs"))
            .bearer_auth(TOKEN)
            .header("content-type", "text/plain")
            .body("layout=retina"),
    )
    .await;
    problem(r, 415, "unsupported-media-type").await;
    // 400 for JSON that is not an object.
    let r = send(
        d.client
            .post(d.url("/v1/runs"))
            .bearer_auth(TOKEN)
            .header("content-type", "application/json")
            .body("{not json"),
    )
    .await;
    problem(r, 400, "malformed-body").await;
    // 422 with one entry per invalid field, the laser limit included.
    let r = d
        .post_json(
            "/v1/runs",
            &json!({
                "layout": {"kind": "retina", "rings": 0, "sectors": 40, "max_radius_mm": 25},
                "pulses_per_pattern": 500,
                "method": "magic",
                "bins": "many",
                "colour": "blue"
            }),
        )
        .await;
    let p = problem(r, 422, "invalid-request").await;
    let fields: Vec<&str> = p["errors"]
        .as_array()
        .expect("errors")
        .iter()
        .filter_map(|e| e["field"].as_str())
        .collect();
    for f in [
        "layout.rings",
        "pulses_per_pattern",
        "method",
        "bins",
        "colour",
    ] {
        assert!(fields.contains(&f), "{f} missing from {fields:?}");
    }
    assert!(p["detail"]
        .as_str()
        .is_some_and(|s| s.contains("max_pulses_per_pattern")));
    // Nothing moved: no run was created.
    assert!(d.get_json("/v1/runs").await["runs"]
        .as_array()
        .is_some_and(Vec::is_empty));
    // 422 for the layout limit and for faults on the sim backend.
    let r = d
        .post_json(
            "/v1/runs",
            &json!({"layout": {"kind": "cartesian", "cols": 200, "rows": 200}, "inject": ["usb-stall@3"]}),
        )
        .await;
    let p = problem(r, 422, "invalid-request").await;
    let text = p.to_string();
    assert!(
        text.contains("max_cells") && text.contains("inject"),
        "{text}"
    );
    // 404 and 400 for runs and results.
    problem(
        d.get("/v1/runs/r-20260101T000000Z-abcdef").await,
        404,
        "run-not-found",
    )
    .await;
    problem(d.get("/v1/runs/..%2F..%2Fetc").await, 400, "invalid-run-id").await;
    problem(
        d.get("/v1/runs/r-20260101T000000Z-abcdef/histograms.npy")
            .await,
        404,
        "run-not-found",
    )
    .await;
    let id = d
        .post_run(&json!({"layout": {"kind": "cartesian", "cols": 16, "rows": 16}, "sampling_ratio": 0.5}))
        .await;
    d.wait_end(&id).await;
    problem(
        d.get(&format!("/v1/runs/{id}/secrets.txt")).await,
        404,
        "result-not-found",
    )
    .await;
    problem(
        d.get(&format!("/v1/runs/{id}/slices/99.png")).await,
        404,
        "result-not-found",
    )
    .await;
    problem(
        d.get(&format!("/v1/runs/{id}/slices/0/logpolar.npy")).await,
        404,
        "result-not-found",
    )
    .await;
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_scene_and_the_interlock() {
    let dir = tempfile::tempdir().expect("tempdir");
    let interlock = dir.path().join("interlock");
    std::fs::write(&interlock, "0\n").expect("write");
    let mut c = config(&dir.path().join("data"));
    c.safety.interlock_input = Some(interlock.clone());
    let d = Daemon::start(c).await;
    assert_eq!(d.get_json("/v1/sim/scene").await["name"], "paper");
    let r = send(
        d.client
            .put(d.url("/v1/sim/scene"))
            .bearer_auth(TOKEN)
            .json(&json!("pentagram")),
    )
    .await;
    assert_eq!(r.status(), StatusCode::OK);
    assert_eq!(d.get_json("/v1/sim/scene").await["name"], "pentagram");
    for bad in [
        json!("no-such-scene"),
        json!({"targets": [{"shape": "image", "path": "/etc/passwd", "distance_m": 5}]}),
        json!(42),
    ] {
        let r = send(
            d.client
                .put(d.url("/v1/sim/scene"))
                .bearer_auth(TOKEN)
                .json(&bad),
        )
        .await;
        problem(r, 422, "invalid-request").await;
    }
    // The interlock input reads 0: no run, and readiness says why.
    let ready = d.get_json("/v1/ready").await;
    assert_eq!(ready["interlock"]["emission_permitted"], false);
    let r = d
        .post_json("/v1/runs", &json!({"layout": retina_8x40()}))
        .await;
    problem(r, 409, "interlock").await;
    std::fs::write(&interlock, "1\n").expect("write");
    let id = d
        .post_run(&json!({"layout": retina_8x40(), "sampling_ratio": 0.1}))
        .await;
    let run = d.wait_end(&id).await;
    assert_eq!(run["state"], "succeeded");
    let spec: Value = serde_json::from_slice(&bytes(&d, &format!("/v1/runs/{id}/spec.json")).await)
        .expect("spec");
    assert_eq!(spec["scene_name"], "pentagram");
    d.stop().await;
    // The scene survives a restart.
    let d = Daemon::start(config(&dir.path().join("data"))).await;
    assert_eq!(d.get_json("/v1/sim/scene").await["name"], "pentagram");
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fault_in_the_emulated_backend_fails_the_run_safely_and_the_daemon_keeps_serving() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut c = config(&dir.path().join("data"));
    c.backend = BackendChoice::Emulated;
    let d = Daemon::start(c).await;
    let layout = json!({"kind": "cartesian", "cols": 16, "rows": 16});
    let id = d
        .post_run(
            &json!({"layout": layout, "sampling_ratio": 0.5, "inject": ["serial-timeout@40"]}),
        )
        .await;
    let run = d.wait_end(&id).await;
    assert_eq!(run["state"], "failed", "{run}");
    assert_eq!(run["error"]["device"], "pulser");
    assert_eq!(run["error"]["kind"], "timeout");
    assert_eq!(run["summary"]["patterns_completed"], 40);
    let safety = &run["summary"]["safety"];
    assert_eq!(safety["dmd_parked"], true, "{safety}");
    let h = bytes(&d, &format!("/v1/runs/{id}/histograms.npy")).await;
    assert!(h.len() > 40 * 1024 * 4);
    let metrics = d.get("/metrics").await.text().await.expect("metrics");
    assert!(
        metrics.contains("r3dcgi_device_errors_total{device=\"pulser\",kind=\"timeout\"} 1"),
        "{metrics}"
    );
    // Still serving, and the next run works.
    assert_eq!(d.get_json("/v1/health").await["status"], "ok");
    let next = d
        .post_run(&json!({"layout": layout, "sampling_ratio": 0.5}))
        .await;
    assert_eq!(d.wait_end(&next).await["state"], "succeeded");
    d.stop().await;
}

/// The real binary, as systemd would run it.
struct Process {
    child: std::process::Child,
    base: String,
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("free port")
}

async fn spawn_daemon(data: &Path) -> Process {
    let port = free_port();
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_r3dcgi"))
        .args(["serve", "--sim-timing", "realistic", "--bind"])
        .arg(format!("127.0.0.1:{port}"))
        .arg("--data-dir")
        .arg(data)
        .env("R3DCGI_TOKEN", TOKEN)
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("spawn r3dcgi serve");
    let base = format!("http://127.0.0.1:{port}");
    let c = client();
    let deadline = Instant::now() + WAIT;
    loop {
        if let Ok(r) = c.get(format!("{base}/v1/health")).send().await {
            if r.status() == StatusCode::OK {
                break;
            }
        }
        assert!(Instant::now() < deadline, "daemon did not come up");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    Process { child, base }
}

fn as_daemon(p: &Process) -> Daemon {
    Daemon::external(&p.base)
}

fn run_folder(data: &Path, id: &str) -> PathBuf {
    data.join("runs").join(id)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_9_mid_run_then_restart_leaves_the_run_interrupted_with_its_data() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let mut p = spawn_daemon(&data).await;
    let d = as_daemon(&p);
    let id = d
        .post_run(&json!({"layout": retina_8x40(), "sampling_ratio": 2.0, "seed": 5}))
        .await;
    let seen = d
        .wait_for(&id, |v| v["progress"]["done"].as_u64().unwrap_or(0) >= 100)
        .await;
    let done_seen = seen["progress"]["done"].as_u64().expect("done");
    p.child.kill().expect("SIGKILL");
    let _ = p.child.wait();

    let mut p = spawn_daemon(&data).await;
    let d = as_daemon(&p);
    let run = d.get_json(&format!("/v1/runs/{id}")).await;
    assert_eq!(run["state"], "interrupted", "{run}");
    let kept = run["summary"]["patterns_completed"].as_u64().expect("kept");
    assert!(
        kept >= done_seen,
        "{kept} < {done_seen} reported before the kill"
    );
    let h = bytes(&d, &format!("/v1/runs/{id}/histograms.npy")).await;
    let header_len = h.len() - (kept as usize) * 1024 * 4;
    assert!(
        header_len > 0 && header_len <= 256,
        "histograms.npy holds {kept} rows"
    );
    // The folder reconstructs with the CLI.
    let folder = run_folder(&data, &id);
    std::fs::remove_file(folder.join("histograms.npy")).expect("remove");
    std::fs::remove_file(folder.join("patterns.npy")).expect("remove");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_r3dcgi"))
        .arg("reconstruct")
        .arg(&folder)
        .output()
        .expect("reconstruct");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // And a new run starts normally.
    let next = d
        .post_run(&json!({"layout": retina_8x40(), "sampling_ratio": 0.1}))
        .await;
    assert_eq!(d.wait_end(&next).await["state"], "succeeded");

    // SIGTERM mid-run: the run ends interrupted and safe, and the process exits cleanly.
    let third = d
        .post_run(&json!({"layout": retina_8x40(), "sampling_ratio": 2.0}))
        .await;
    d.wait_for(&third, |v| {
        v["progress"]["done"].as_u64().unwrap_or(0) >= 20
    })
    .await;
    let status = std::process::Command::new("kill")
        .args(["-TERM", &p.child.id().to_string()])
        .status()
        .expect("kill -TERM");
    assert!(status.success());
    let deadline = Instant::now() + WAIT;
    let exit = loop {
        if let Some(s) = p.child.try_wait().expect("wait") {
            break s;
        }
        assert!(Instant::now() < deadline, "daemon did not exit on SIGTERM");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert!(exit.success(), "{exit:?}");
    let summary: Value = serde_json::from_slice(
        &std::fs::read(run_folder(&data, &third).join("summary.json")).expect("summary"),
    )
    .expect("JSON");
    assert_eq!(summary["status"], "interrupted");
    assert_eq!(summary["safety"]["laser_disarmed"], true);
    assert_eq!(summary["safety"]["dmd_parked"], true);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_hardware_backend_starts_without_its_devices_and_refuses_runs_until_they_are_there() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut c = config(&dir.path().join("data"));
    c.backend = BackendChoice::Hardware;
    c.safety.emission_permitted = Some(true);
    let sel = |s: &str| {
        Some(r3dcgi::daemon::config::DeviceSelector {
            selector: s.to_owned(),
            ..Default::default()
        })
    };
    c.devices.dmd = sel("usb:0451:af33");
    c.devices.pulser = sel(&dir.path().join("no-pulser").display().to_string());
    c.devices.detector = sel(&dir.path().join("no-detector").display().to_string());
    let d = Daemon::start(c).await;
    let devices = d.get_json("/v1/devices").await;
    assert_eq!(devices["backend"], "hardware");
    let states: Vec<(&str, &str)> = devices["devices"]
        .as_array()
        .expect("devices")
        .iter()
        .map(|x| {
            (
                x["role"].as_str().unwrap_or(""),
                x["state"].as_str().unwrap_or(""),
            )
        })
        .collect();
    assert_eq!(states.len(), 3);
    assert!(states.iter().all(|(_, s)| *s != "connected"), "{states:?}");
    let r = d.get("/v1/ready").await;
    assert_eq!(r.status(), StatusCode::SERVICE_UNAVAILABLE);
    let r = d
        .post_json("/v1/runs", &json!({"layout": retina_8x40()}))
        .await;
    let p = problem(r, 503, "device-unavailable").await;
    assert!(p["detail"].as_str().is_some_and(|s| s.contains("pulser")));
    problem(d.get("/v1/sim/scene").await, 409, "not-simulated").await;
    // A safety stop with no run still answers, making the (absent) devices as safe as it can.
    let r = d.post_json("/v1/safety/stop", &json!({})).await;
    assert_eq!(r.status(), StatusCode::OK);
    let report: Value = r.json().await.expect("JSON");
    assert_eq!(report["scope"], "idle-rig");
    assert_eq!(
        report["laser_disarmed"], false,
        "a missing pulser cannot confirm: {report}"
    );
    assert!(report["errors"][0]
        .as_str()
        .is_some_and(|e| e.contains("pulser")));
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panicking_engine_leaves_the_rig_safe_and_every_measured_histogram_stored() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = Daemon::start(config(&dir.path().join("data"))).await;
    let id = d
        .post_run(
            &json!({"layout": retina_8x40(), "sampling_ratio": 0.5, "inject": ["engine-panic@30"]}),
        )
        .await;
    let run = d.wait_end(&id).await;
    assert_eq!(run["state"], "failed", "{run}");
    assert_eq!(run["error"]["device"], "engine");
    assert_eq!(run["error"]["kind"], "panic");
    assert_eq!(run["summary"]["patterns_completed"], 30);
    assert_eq!(run["summary"]["safety"]["laser_disarmed"], true);
    assert_eq!(run["summary"]["safety"]["dmd_parked"], true);
    let h = bytes(&d, &format!("/v1/runs/{id}/histograms.npy")).await;
    assert!(h.len() > 30 * 1024 * 4);
    // The daemon goes on.
    let next = d
        .post_run(&json!({"layout": retina_8x40(), "sampling_ratio": 0.1}))
        .await;
    assert_eq!(d.wait_end(&next).await["state"], "succeeded");
    d.stop().await;
}

/// A timed-out idempotent step (here the simulated pulser's first disarm) is retried once: the
/// run succeeds and its summary says what was retried.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_retried_timeout_is_in_the_summary_of_a_run_that_succeeds() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = Daemon::start(config(&dir.path().join("data"))).await;
    let layout = json!({"kind": "cartesian", "cols": 16, "rows": 16});
    let id = d
        .post_run(&json!({"layout": layout, "sampling_ratio": 0.2, "inject": ["disarm-timeout@0"]}))
        .await;
    let run = d.wait_end(&id).await;
    assert_eq!(run["state"], "succeeded", "{run}");
    let retries = run["summary"]["retries"].as_array().expect("retries");
    assert_eq!(retries.len(), 1, "{retries:?}");
    assert_eq!(retries[0]["device"], "pulser");
    assert_eq!(retries[0]["operation"], "disarm");
    assert_eq!(retries[0]["succeeded"], true);
    // A clean run has no `retries` key at all.
    let clean = d
        .post_run(&json!({"layout": layout, "sampling_ratio": 0.2}))
        .await;
    let clean = d.wait_end(&clean).await;
    assert!(clean["summary"].get("retries").is_none(), "{clean}");
    d.stop().await;
}
