//! A whole daemon run on the `hardware` backend, end to end over HTTP: the devices are opened by
//! their selectors through the real drivers, with the pulser and the histogram-frame detector as
//! byte-level emulators on real pseudo-terminals and the D4100 behind the emulated USB
//! transport. The run must succeed and say `hardware` in its spec, summary, catalogue entry and
//! API view, record the configured instrument, and carry no scene, no truth and no true
//! instrument.

mod common;

use common::{default_bins, emulated_d4100, scene_world, selector};
use r3dcgi::daemon::config::{AuthConfig, Token};
use r3dcgi::daemon::hardware::HardwareDevices;
use r3dcgi::daemon::{self, AppState, BackendChoice, Config};
use r3dcgi_drivers::pulser_serial::protocol::Dialect;
use r3dcgi_sim::emulators::d4100::EmulatedD4100;
use r3dcgi_sim::emulators::histogram_frame::HistogramFrameEmulator;
use r3dcgi_sim::emulators::pulser::PulserEmulator;
use r3dcgi_sim::faults::FaultPlan;
use r3dcgi_sim::{Scene, SimWorld};
use serde_json::{json, Value};
use std::time::{Duration, Instant};

const TOKEN: &str = "hardware-e2e-token-0123456789";
/// Longest any wait may take; connecting is sub-second and the run a few seconds.
const WAIT: Duration = Duration::from_secs(60);

/// What stands in front of the emulated rig: the pentagram, seen through the layout the run
/// asks for (8 x 8 over 25 mm) on the daemon's default time axis.
fn world() -> SimWorld {
    world_of(&Scene::load("pentagram").expect("built-in scene"))
}

/// `scene` in front of the emulated rig, as [`world`].
fn world_of(scene: &Scene) -> SimWorld {
    scene_world(scene, default_bins(), 7).0
}

async fn get_json(client: &reqwest::Client, base: &str, path: &str) -> Value {
    let r = client
        .get(format!("{base}{path}"))
        .bearer_auth(TOKEN)
        .send()
        .await
        .expect("request");
    assert!(r.status().is_success(), "GET {path}: {}", r.status());
    r.json().await.expect("JSON")
}

/// The emulated instruments a hardware daemon's selectors point at, and the config naming them
/// (the emulators run as long as this value lives).
struct Lab {
    board: EmulatedD4100,
    pulser: r3dcgi_sim::emulators::pulser::EmulatorHandle,
    detector: r3dcgi_sim::emulators::histogram_frame::HistogramFrameEmulatorHandle,
    dir: tempfile::TempDir,
    data_dir: std::path::PathBuf,
    config: Config,
}

/// The D4100 on the emulated USB transport, a BNC 575 and the histogram-frame detector on ptys,
/// all in front of `world`, and a hardware-backend config with a token that names them.
fn lab(world: &SimWorld) -> Lab {
    let board = emulated_d4100(world);
    let pulser = PulserEmulator::spawn(
        Dialect::Bnc575 { echo: false },
        Some(world.clone()),
        FaultPlan::none(),
    )
    .expect("pulser emulator");
    let detector = HistogramFrameEmulator::spawn(world.clone(), FaultPlan::none())
        .expect("histogram-frame emulator");
    let dir = tempfile::tempdir().expect("tempdir");
    let data_dir = dir.path().join("data");
    let mut config = Config {
        data_dir: data_dir.clone(),
        backend: BackendChoice::Hardware,
        auth: AuthConfig {
            tokens: vec![Token::new(TOKEN)],
            open_reads: false,
        },
        ..Config::default()
    };
    config.safety.emission_permitted = Some(true);
    config.devices.dmd = selector("usb:0451:af33");
    config.devices.pulser = selector(pulser.path());
    config.devices.detector = selector(detector.path());
    Lab {
        board,
        pulser,
        detector,
        dir,
        data_dir,
        config,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_daemon_run_on_the_hardware_backend_says_hardware_everywhere() {
    let world = world();
    let Lab {
        board,
        pulser,
        detector: _detector,
        dir,
        data_dir,
        mut config,
    } = lab(&world);
    // The rig's instrument, as a lab would configure it: not the default one.
    config.instrument.laser.pulse_energy_j = 2e-9;
    config.validate().expect("a valid hardware config");

    let devices = HardwareDevices::start_with_dmd_opener(&config.devices, board.opener());
    let state = AppState::open_with_devices(config.clone(), Some(devices)).expect("state");
    // A second owner of the same rig is refused while this daemon holds it.
    let second = AppState::open(config.clone()).expect_err("the rig is held");
    assert_eq!(second.kind(), "rig-busy", "{second}");
    assert!(second.to_string().contains("r3dcgi serve"), "{second}");

    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind loopback");
    let base = format!("http://{}", listener.local_addr().expect("addr"));
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(daemon::serve_listener(listener, state, async move {
        let _ = stopped.await;
    }));
    let client = reqwest::Client::builder()
        .timeout(WAIT)
        .no_proxy()
        .build()
        .expect("client");

    // The supervisors connect every device through its real driver.
    let deadline = Instant::now() + WAIT;
    loop {
        let devices = get_json(&client, &base, "/v1/devices").await;
        let connected = devices["devices"]
            .as_array()
            .is_some_and(|d| d.len() == 3 && d.iter().all(|x| x["state"] == "connected"));
        if connected {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "devices never connected: {devices}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }

    let r = client
        .post(format!("{base}/v1/runs"))
        .bearer_auth(TOKEN)
        .json(&json!({
            "layout": {"kind": "cartesian", "cols": 8, "rows": 8, "max_radius_mm": 25},
            "sampling_ratio": 1.0
        }))
        .send()
        .await
        .expect("POST");
    assert_eq!(r.status(), reqwest::StatusCode::ACCEPTED);
    let created: Value = r.json().await.expect("JSON");
    let id = created["id"].as_str().expect("id").to_owned();
    let deadline = Instant::now() + WAIT;
    let view = loop {
        let v = get_json(&client, &base, &format!("/v1/runs/{id}")).await;
        if !matches!(v["state"].as_str(), Some("queued" | "running")) {
            break v;
        }
        assert_eq!(v["backend"], "hardware", "{v}");
        assert!(Instant::now() < deadline, "the run never ended: {v}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(view["state"], "succeeded", "{view}");
    assert_eq!(view["backend"], "hardware");
    // The pulse energy the run used is the configured instrument's.
    assert_eq!(view["request"]["pulse_energy_j"], 2e-9);
    let summary = &view["summary"];
    assert_eq!(summary["backend"], "hardware");
    assert_eq!(summary["patterns_completed"], 64);
    assert_eq!(summary["safety"]["laser_disarmed"], true);
    assert_eq!(summary["safety"]["dmd_parked"], true);
    // No scene, no truth: every metric is null and no truth file was written.
    for s in summary["slices"].as_array().expect("slices") {
        assert!(
            s["snr_db"].is_null() && s["target_distance_m"].is_null(),
            "{s}"
        );
    }
    let run_dir = data_dir.join("runs").join(&id);
    assert!(run_dir.join("depth.npy").is_file());
    assert!(!run_dir.join("truth_0.npy").exists());
    assert!(!run_dir.join("truth_cells_0.npy").exists());

    // The catalogue lists it as a hardware run.
    let list = get_json(&client, &base, "/v1/runs").await;
    assert_eq!(list["runs"][0]["id"], id.as_str());
    assert_eq!(list["runs"][0]["backend"], "hardware");
    assert_eq!(list["runs"][0]["summary"]["backend"], "hardware");

    // spec.json: hardware, the configured instrument, no scene, no true instrument, and every
    // device's own description from its driver.
    let spec = get_json(&client, &base, &format!("/v1/runs/{id}/spec.json")).await;
    assert_eq!(spec["backend"], "hardware");
    assert!(spec["scene"].is_null(), "{}", spec["scene"]);
    assert_eq!(spec["scene_name"], "");
    assert!(spec["true_instrument"].is_null());
    assert_eq!(spec["instrument"]["laser"]["pulse_energy_j"], 2e-9);
    assert_eq!(spec["devices"].as_array().map(Vec::len), Some(3));

    // The emulated instruments saw the run: one burst per pattern, and left safe.
    assert_eq!(pulser.bursts(), 64);
    assert!(!pulser.is_armed() && board.is_parked());

    // The folder reconstructs again from its own files, as a run made anywhere else would.
    let again = r3dcgi::run::reconstruct_folder(&run_dir, None, Some(&dir.path().join("again")))
        .expect("reconstruct the hardware folder");
    assert_eq!(again.backend, "hardware");

    let _ = stop.send(());
    tokio::time::timeout(WAIT, server)
        .await
        .expect("server stops in time")
        .expect("server task")
        .expect("server result");
}

/// `POST /v1/calibrations` on the hardware backend: the dark run never fires the laser, the
/// panel run does, the calibration is stored as a hardware one (no true instrument), and the
/// next run of that layout uses it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_calibration_on_the_hardware_backend_is_measured_through_the_real_drivers() {
    // The operator has put a white panel at 6 m in front of the (emulated) rig.
    let world = world_of(&Scene::white_panel(6.0, 0.99, 5000.0).expect("panel"));
    let Lab {
        board,
        pulser,
        detector: _detector,
        dir: _dir,
        data_dir: _,
        config,
    } = lab(&world);
    config.validate().expect("a valid hardware config");
    let devices = HardwareDevices::start_with_dmd_opener(&config.devices, board.opener());
    let state = AppState::open_with_devices(config.clone(), Some(devices)).expect("state");
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind loopback");
    let base = format!("http://{}", listener.local_addr().expect("addr"));
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(daemon::serve_listener(listener, state, async move {
        let _ = stopped.await;
    }));
    let client = reqwest::Client::builder()
        .timeout(WAIT)
        .no_proxy()
        .build()
        .expect("client");
    let deadline = Instant::now() + WAIT;
    loop {
        let devices = get_json(&client, &base, "/v1/devices").await;
        if devices["devices"]
            .as_array()
            .is_some_and(|d| d.len() == 3 && d.iter().all(|x| x["state"] == "connected"))
        {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "devices never connected: {devices}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let layout = json!({"kind": "cartesian", "cols": 8, "rows": 8, "max_radius_mm": 25});

    // A simulated rig's true instrument has no meaning on hardware.
    let r = client
        .post(format!("{base}/v1/calibrations"))
        .bearer_auth(TOKEN)
        .json(&json!({"layout": layout, "true_instrument": {}}))
        .send()
        .await
        .expect("POST");
    assert_eq!(r.status().as_u16(), 422);
    let p: Value = r.json().await.expect("problem");
    assert_eq!(p["errors"][0]["field"], "true_instrument", "{p}");

    let r = client
        .post(format!("{base}/v1/calibrations"))
        .bearer_auth(TOKEN)
        .json(&json!({
            "layout": layout, "distance_m": 6.0, "pulses_per_pattern": 200, "dark_frames": 16
        }))
        .send()
        .await
        .expect("POST");
    assert_eq!(r.status(), reqwest::StatusCode::CREATED);
    let created: Value = r.json().await.expect("JSON");
    assert_eq!(created["backend"], "hardware");
    let cal_id = created["id"].as_str().expect("id").to_owned();
    // The dark frames never fired the laser: one burst per panel pattern (a Hadamard pass pair
    // of 64 cells), and the rig was left safe.
    assert_eq!(pulser.bursts(), 128);
    assert!(!pulser.is_armed() && board.is_parked());
    let record = get_json(&client, &base, &format!("/v1/calibrations/{cal_id}")).await;
    assert_eq!(record["rig"]["backend"], "hardware");
    assert!(record["rig"]["true_instrument"].is_null());
    assert_eq!(record["rig"]["devices"].as_array().map(Vec::len), Some(3));

    // The next run of the layout uses it.
    let r = client
        .post(format!("{base}/v1/runs"))
        .bearer_auth(TOKEN)
        .json(&json!({"layout": layout}))
        .send()
        .await
        .expect("POST");
    assert_eq!(r.status(), reqwest::StatusCode::ACCEPTED);
    let id = r.json::<Value>().await.expect("JSON")["id"]
        .as_str()
        .expect("id")
        .to_owned();
    let deadline = Instant::now() + WAIT;
    let view = loop {
        let v = get_json(&client, &base, &format!("/v1/runs/{id}")).await;
        if !matches!(v["state"].as_str(), Some("queued" | "running")) {
            break v;
        }
        assert!(Instant::now() < deadline, "the run never ended: {v}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(view["state"], "succeeded", "{view}");
    assert_eq!(view["summary"]["flat_field"], "measured");
    let spec = get_json(&client, &base, &format!("/v1/runs/{id}/spec.json")).await;
    assert_eq!(spec["calibration"]["id"], cal_id.as_str());

    let _ = stop.send(());
    tokio::time::timeout(WAIT, server)
        .await
        .expect("server stops in time")
        .expect("server task")
        .expect("server result");
}
