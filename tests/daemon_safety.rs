//! The latched unsafe state: a make-safe that cannot confirm the laser disarmed (the pulser's
//! serial adapter gone mid-run, injected into the pulser emulator) latches the daemon. Then
//! `/v1/ready` is 503 naming it, `r3dcgi_safety_unsafe` is 1, runs and calibrations are refused
//! with `unsafe-latched`, a restart keeps the latch, and only `POST /v1/safety/acknowledge`
//! whose make-safe confirms the laser disarmed clears it. On the hardware backend (emulators
//! behind real pseudo-terminals and the emulated USB transport), the acknowledge is refused
//! while the pulser stays gone, and accepted once a working pulser is there.

mod common;

use common::daemon::{config, problem, send, Daemon};
use common::{default_bins, emulated_d4100, scene_world, selector};

use r3dcgi::daemon::hardware::HardwareDevices;
use r3dcgi::daemon::{AppState, BackendChoice, Config};
use r3dcgi_drivers::pulser_serial::protocol::Dialect;
use r3dcgi_sim::emulators::d4100::EmulatedD4100;
use r3dcgi_sim::emulators::histogram_frame::{
    HistogramFrameEmulator, HistogramFrameEmulatorHandle,
};
use r3dcgi_sim::emulators::pulser::{EmulatorHandle, PulserEmulator};
use r3dcgi_sim::faults::FaultPlan;
use r3dcgi_sim::Scene;
use reqwest::StatusCode;
use serde_json::{json, Value};
use std::path::Path;
use std::time::{Duration, Instant};

fn grid(n: u32) -> Value {
    json!({"kind": "cartesian", "cols": n, "rows": n})
}

fn gauge(text: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix("r3dcgi_safety_unsafe ")?.trim().parse().ok())
}

async fn metrics(d: &Daemon) -> String {
    d.get("/metrics").await.text().await.expect("metrics")
}

/// Asserts the daemon is latched: ready 503 naming the latch, the gauge at 1, runs and
/// calibrations refused. The ready body.
async fn assert_latched(d: &Daemon, run: Option<&str>) -> Value {
    let r = d.get("/v1/ready").await;
    assert_eq!(r.status(), StatusCode::SERVICE_UNAVAILABLE);
    let ready: Value = r.json().await.expect("JSON");
    assert_eq!(ready["ready"], false, "{ready}");
    assert_eq!(ready["safety"]["ok"], false, "{ready}");
    let detail = ready["safety"]["detail"].as_str().unwrap_or("");
    assert!(
        detail.contains("latched unsafe")
            && detail.contains("could not confirm the laser disarmed")
            && detail.contains("/v1/safety/acknowledge"),
        "{ready}"
    );
    if let Some(run) = run {
        assert!(detail.contains(run), "{ready}");
    }
    assert_eq!(gauge(&metrics(d).await), Some(1.0));
    let p = problem(
        d.post_json("/v1/runs", &json!({"layout": grid(8)})).await,
        409,
        "unsafe-latched",
    )
    .await;
    assert!(
        p["detail"]
            .as_str()
            .is_some_and(|m| m.contains("acknowledge")),
        "{p}"
    );
    problem(
        d.post_json("/v1/calibrations", &json!({"layout": grid(8)}))
            .await,
        409,
        "unsafe-latched",
    )
    .await;
    ready
}

async fn assert_not_latched(d: &Daemon) {
    let r = d.get("/v1/ready").await;
    let status = r.status();
    let ready: Value = r.json().await.expect("JSON");
    assert_eq!(status, StatusCode::OK, "{ready}");
    assert_eq!(ready["safety"]["ok"], true, "{ready}");
    assert_eq!(gauge(&metrics(d).await), Some(0.0));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unconfirmed_disarm_latches_the_daemon_until_acknowledged_even_across_a_restart() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let mut c = config(&data);
    c.backend = BackendChoice::Emulated;
    let d = Daemon::start(c.clone()).await;
    assert_not_latched(&d).await;

    // The pulser's serial adapter disappears at pattern 30: the run fails, and its make-safe
    // cannot reach the pulser to confirm it disarmed.
    let id = d
        .post_run(
            &json!({"layout": grid(16), "sampling_ratio": 0.5, "inject": ["serial-disconnect@30"]}),
        )
        .await;
    let run = d.wait_end(&id).await;
    assert_eq!(run["state"], "failed", "{run}");
    assert_eq!(run["summary"]["safety"]["laser_disarmed"], false, "{run}");
    let message = run["error"]["message"].as_str().unwrap_or("");
    assert!(
        message.contains("could not confirm the laser disarmed") && message.contains("latched"),
        "{run}"
    );
    assert_latched(&d, Some(&id)).await;

    // A safety stop still answers, and its report shows the latch.
    let r = d.post_json("/v1/safety/stop", &json!({})).await;
    assert_eq!(r.status(), StatusCode::OK);
    let report: Value = r.json().await.expect("JSON");
    assert_eq!(report["unsafe_latched"]["run"], id.as_str(), "{report}");
    assert_eq!(report["unsafe_latched"]["source"], "run-failed", "{report}");

    // A restart does not clear it.
    d.stop().await;
    let d = Daemon::start(c.clone()).await;
    assert_latched(&d, Some(&id)).await;

    // Acknowledging needs a token.
    let r = send(d.client.post(d.url("/v1/safety/acknowledge"))).await;
    problem(r, 401, "unauthorized").await;
    // The emulated instruments ended with their run: nothing open can emit, so the make-safe
    // confirms, and the latch is cleared.
    let r = d.post_json("/v1/safety/acknowledge", &json!({})).await;
    let status = r.status();
    let ack: Value = r.json().await.expect("JSON");
    assert_eq!(status, StatusCode::OK, "{ack}");
    assert_eq!(ack["laser_disarmed"], true, "{ack}");
    assert_eq!(ack["cleared"]["run"], id.as_str(), "{ack}");
    assert_not_latched(&d).await;
    // A second acknowledge is harmless.
    let r = d.post_json("/v1/safety/acknowledge", &json!({})).await;
    assert_eq!(r.status(), StatusCode::OK);
    let ack: Value = r.json().await.expect("JSON");
    assert!(ack["cleared"].is_null(), "{ack}");

    // Runs are accepted again, and a healthy one leaves the daemon unlatched.
    let next = d
        .post_run(&json!({"layout": grid(8), "sampling_ratio": 0.5}))
        .await;
    let run = d.wait_end(&next).await;
    assert_eq!(run["state"], "succeeded", "{run}");
    assert_not_latched(&d).await;
    d.stop().await;
    assert!(!Path::new(&data).join("safety-latch.json").exists());
}

/// The emulated instruments a hardware daemon's selectors name (alive as long as this is).
struct Lab {
    board: EmulatedD4100,
    pulser: EmulatorHandle,
    _detector: HistogramFrameEmulatorHandle,
    config: Config,
}

fn lab(data_dir: &Path, pulser_faults: FaultPlan) -> Lab {
    let world = scene_world(&Scene::load("pentagram").expect("scene"), default_bins(), 7).0;
    let board = emulated_d4100(&world);
    let pulser = PulserEmulator::spawn(
        Dialect::Bnc575 { echo: false },
        Some(world.clone()),
        pulser_faults,
    )
    .expect("pulser emulator");
    let detector =
        HistogramFrameEmulator::spawn(world, FaultPlan::none()).expect("detector emulator");
    let mut config = config(data_dir);
    config.backend = BackendChoice::Hardware;
    config.safety.emission_permitted = Some(true);
    config.devices.dmd = selector("usb:0451:af33");
    config.devices.pulser = selector(pulser.path());
    config.devices.detector = selector(detector.path());
    config.validate().expect("a valid hardware config");
    Lab {
        board,
        pulser,
        _detector: detector,
        config,
    }
}

async fn serve_lab(lab: &Lab) -> Daemon {
    let devices = HardwareDevices::start_with_dmd_opener(&lab.config.devices, lab.board.opener());
    let state = AppState::open_with_devices(lab.config.clone(), Some(devices)).expect("state");
    Daemon::serve(state).await
}

/// Waits until every device reads `connected`.
async fn wait_connected(d: &Daemon) {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let devices = d.get_json("/v1/devices").await;
        let all = devices["devices"]
            .as_array()
            .is_some_and(|v| v.len() == 3 && v.iter().all(|x| x["state"] == "connected"));
        if all {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "devices never connected: {devices}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn on_hardware_the_acknowledge_is_refused_while_the_pulser_is_gone_and_accepted_with_a_working_one(
) {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let broken: FaultPlan = FaultPlan::new(&["serial-disconnect@5".parse().expect("injection")]);
    let first = lab(&data, broken);
    let d = serve_lab(&first).await;
    wait_connected(&d).await;
    let id = d
        .post_run(&json!({"layout": grid(8), "sampling_ratio": 0.5}))
        .await;
    let run = d.wait_end(&id).await;
    assert_eq!(run["state"], "failed", "{run}");
    assert_eq!(run["summary"]["safety"]["laser_disarmed"], false, "{run}");
    assert!(first.pulser.is_disconnected());
    assert_latched(&d, Some(&id)).await;

    // The pulser stays gone: the acknowledge's make-safe cannot confirm, and the latch stays.
    let r = d.post_json("/v1/safety/acknowledge", &json!({})).await;
    let p = problem(r, 409, "unsafe-latched").await;
    let detail = p["detail"].as_str().unwrap_or("");
    assert!(
        detail.contains("could not confirm the laser disarmed") && detail.contains("still"),
        "{p}"
    );
    assert_latched(&d, Some(&id)).await;
    d.stop().await;
    drop(first);

    // The pulser replaced (a working unit on a new port), the daemon restarted: still latched
    // until acknowledged, and the acknowledge's make-safe now confirms.
    let second = lab(&data, FaultPlan::none());
    let d = serve_lab(&second).await;
    wait_connected(&d).await;
    assert_latched(&d, Some(&id)).await;
    let r = d.post_json("/v1/safety/acknowledge", &json!({})).await;
    let status = r.status();
    let ack: Value = r.json().await.expect("JSON");
    assert_eq!(status, StatusCode::OK, "{ack}");
    assert_eq!(ack["scope"], "idle-rig", "{ack}");
    assert_eq!(ack["cleared"]["run"], id.as_str(), "{ack}");
    assert!(
        !second.pulser.would_emit(),
        "{}",
        second.pulser.emission_reason()
    );
    assert_not_latched(&d).await;
    let next = d
        .post_run(&json!({"layout": grid(8), "sampling_ratio": 0.5}))
        .await;
    let run = d.wait_end(&next).await;
    assert_eq!(run["state"], "succeeded", "{run}");
    assert_not_latched(&d).await;
    d.stop().await;
}
