//! `r3dcgi bench daemon`: request latency of the daemon while clients poll and follow a run,
//! the time from POST to the first stored pattern, and the make-safe latency.

use crate::daemon::config::{AuthConfig, Token};
use crate::daemon::{self, AppState, Config};
use r3dcgi_sim::SimTiming;
use serde::Serialize;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// What `r3dcgi bench daemon` measures.
#[derive(Debug, Clone)]
pub struct DaemonBenchOptions {
    /// Clients during the run: half poll `GET /v1/runs/{id}`, half follow its events.
    pub clients: usize,
    /// Pause between one poller's requests.
    pub poll_interval: Duration,
    /// Simulated device timing of the daemon.
    pub timing: SimTiming,
    /// Patterns per cell of the measured run (8 x 40 retina, 952 cells).
    pub sampling_ratio: f64,
}

impl Default for DaemonBenchOptions {
    fn default() -> Self {
        Self {
            clients: 8,
            poll_interval: Duration::from_millis(10),
            timing: SimTiming::Realistic,
            sampling_ratio: 1.0,
        }
    }
}

/// Latency percentiles, milliseconds.
#[derive(Debug, Clone, Serialize)]
pub struct Latency {
    /// Samples.
    pub n: usize,
    /// Median.
    pub p50_ms: f64,
    /// 95th percentile.
    pub p95_ms: f64,
    /// 99th percentile.
    pub p99_ms: f64,
    /// Largest.
    pub max_ms: f64,
}

impl Latency {
    fn of(mut samples: Vec<f64>) -> Self {
        samples.sort_by(f64::total_cmp);
        let at = |q: f64| {
            if samples.is_empty() {
                0.0
            } else {
                samples[((samples.len() - 1) as f64 * q).round() as usize] * 1e3
            }
        };
        Self {
            n: samples.len(),
            p50_ms: at(0.5),
            p95_ms: at(0.95),
            p99_ms: at(0.99),
            max_ms: at(1.0),
        }
    }
}

/// The report of `r3dcgi bench daemon`.
#[derive(Debug, Clone, Serialize)]
pub struct DaemonBenchReport {
    /// Clients during the run.
    pub clients: usize,
    /// `fast` or `realistic`.
    pub timing: SimTiming,
    /// Patterns of the measured run.
    pub patterns: u64,
    /// Duration of the measured run, s.
    pub run_s: f64,
    /// `GET /v1/runs/{id}` with no run and no other client.
    pub idle_get: Latency,
    /// `GET /v1/runs/{id}` by the pollers during the run.
    pub get_during_run: Latency,
    /// Events the followers received, in total.
    pub events_received: u64,
    /// From sending `POST /v1/runs` to its `202`, ms.
    pub post_ms: f64,
    /// From sending `POST /v1/runs` to the first histogram stored (the catalogue's time), ms.
    pub post_to_first_pattern_ms: f64,
    /// From sending `POST /v1/runs` to the first `progress` event at a follower, ms.
    pub post_to_first_progress_event_ms: f64,
    /// Round trip of `POST /v1/safety/stop` during a second run, ms.
    pub safety_stop_round_trip_ms: f64,
    /// The daemon's own make-safe latency in that stop (request to rig safe), ms.
    pub safety_stop_latency_ms: f64,
    /// Whether that stop confirmed the laser disarmed and the DMD parked.
    pub safety_stop_confirmed: bool,
}

/// Why the benchmark could not run.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// Starting the in-process daemon failed.
    #[error("daemon: {0}")]
    Daemon(String),
    /// A request failed or answered unexpectedly.
    #[error("request {what}: {message}")]
    Request {
        /// Which request.
        what: String,
        /// What went wrong.
        message: String,
    },
}

impl BenchError {
    /// A stable, machine-readable class of the error.
    pub fn kind(&self) -> &'static str {
        match self {
            BenchError::Daemon(_) => "bench-daemon",
            BenchError::Request { .. } => "bench-request",
        }
    }
}

const BENCH_TOKEN: &str = "bench-token-0123456789abcdef";
/// Longest any request of the benchmark may take.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(30);
/// Longest the measured run may take before the benchmark gives up.
const RUN_TIMEOUT: Duration = Duration::from_secs(600);

fn req_err(what: &str) -> impl Fn(reqwest::Error) -> BenchError + '_ {
    move |e| BenchError::Request {
        what: what.to_owned(),
        message: e.to_string(),
    }
}

fn now_unix_s() -> f64 {
    crate::storage::now_unix_s()
}

/// Runs the daemon benchmark against an in-process daemon on a loopback port, with its data in
/// a temporary directory under `scratch`.
pub async fn daemon_latency(
    options: &DaemonBenchOptions,
    scratch: &std::path::Path,
) -> Result<DaemonBenchReport, BenchError> {
    let config = Config {
        data_dir: scratch.to_path_buf(),
        sim_timing: options.timing,
        auth: AuthConfig {
            tokens: vec![Token::new(BENCH_TOKEN)],
            open_reads: false,
        },
        ..Config::default()
    };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .map_err(|e| BenchError::Daemon(e.to_string()))?;
    let addr = listener
        .local_addr()
        .map_err(|e| BenchError::Daemon(e.to_string()))?;
    let state = AppState::open(config).map_err(|e| BenchError::Daemon(e.to_string()))?;
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(daemon::serve_listener(listener, state, async move {
        let _ = stop_rx.await;
    }));
    let base = format!("http://{addr}");
    let client = reqwest::Client::builder()
        .timeout(REQUEST_TIMEOUT)
        .no_proxy()
        .build()
        .map_err(req_err("client"))?;
    let result = measure(options, &base, &client).await;
    let _ = stop_tx.send(());
    let _ = tokio::time::timeout(REQUEST_TIMEOUT, server).await;
    result
}

async fn post_run(
    client: &reqwest::Client,
    base: &str,
    sampling_ratio: f64,
) -> Result<String, BenchError> {
    let body = serde_json::json!({
        "layout": {"kind": "retina", "rings": 8, "sectors": 40, "max_radius_mm": 25},
        "sampling_ratio": sampling_ratio,
        "seed": 1
    });
    let r = client
        .post(format!("{base}/v1/runs"))
        .bearer_auth(BENCH_TOKEN)
        .json(&body)
        .send()
        .await
        .map_err(req_err("POST /v1/runs"))?;
    if r.status() != reqwest::StatusCode::ACCEPTED {
        return Err(BenchError::Request {
            what: "POST /v1/runs".into(),
            message: format!("answered {}", r.status()),
        });
    }
    let v: serde_json::Value = r.json().await.map_err(req_err("POST /v1/runs"))?;
    Ok(v["id"].as_str().unwrap_or_default().to_owned())
}

async fn get_run(
    client: &reqwest::Client,
    base: &str,
    id: &str,
) -> Result<serde_json::Value, BenchError> {
    client
        .get(format!("{base}/v1/runs/{id}"))
        .bearer_auth(BENCH_TOKEN)
        .send()
        .await
        .map_err(req_err("GET /v1/runs/{id}"))?
        .json()
        .await
        .map_err(req_err("GET /v1/runs/{id}"))
}

async fn wait_end(
    client: &reqwest::Client,
    base: &str,
    id: &str,
) -> Result<serde_json::Value, BenchError> {
    let deadline = Instant::now() + RUN_TIMEOUT;
    loop {
        let v = get_run(client, base, id).await?;
        if !matches!(v["state"].as_str(), Some("queued") | Some("running")) {
            return Ok(v);
        }
        if Instant::now() > deadline {
            return Err(BenchError::Request {
                what: "run".into(),
                message: format!("did not end within {} s", RUN_TIMEOUT.as_secs()),
            });
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

async fn measure(
    options: &DaemonBenchOptions,
    base: &str,
    client: &reqwest::Client,
) -> Result<DaemonBenchReport, BenchError> {
    // Baseline: a tiny run to have an id, then GETs with nothing else going on.
    let warm = post_run(client, base, 0.05).await?;
    wait_end(client, base, &warm).await?;
    let mut idle = Vec::with_capacity(200);
    for _ in 0..200 {
        let t = Instant::now();
        get_run(client, base, &warm).await?;
        idle.push(t.elapsed().as_secs_f64());
    }

    // The measured run, with pollers and followers.
    let posted_unix = now_unix_s();
    let t_post = Instant::now();
    let id = post_run(client, base, options.sampling_ratio).await?;
    let post_ms = t_post.elapsed().as_secs_f64() * 1e3;
    let running = Arc::new(AtomicBool::new(true));
    let first_progress = Arc::new(std::sync::Mutex::new(None::<f64>));
    let mut tasks = Vec::new();
    let followers = options.clients / 2;
    let pollers = options.clients - followers;
    for _ in 0..pollers {
        let (client, base, id, running) =
            (client.clone(), base.to_owned(), id.clone(), running.clone());
        let pause = options.poll_interval;
        tasks.push(tokio::spawn(async move {
            let mut samples = Vec::new();
            while running.load(Ordering::Relaxed) {
                let t = Instant::now();
                if get_run(&client, &base, &id).await.is_ok() {
                    samples.push(t.elapsed().as_secs_f64());
                }
                tokio::time::sleep(pause).await;
            }
            (samples, 0u64)
        }));
    }
    for _ in 0..followers {
        let (client, base, id) = (client.clone(), base.to_owned(), id.clone());
        let first_progress = first_progress.clone();
        tasks.push(tokio::spawn(async move {
            use futures_util::StreamExt;
            let mut events = 0u64;
            let Ok(r) = client
                .get(format!("{base}/v1/runs/{id}/events"))
                .bearer_auth(BENCH_TOKEN)
                .timeout(RUN_TIMEOUT)
                .send()
                .await
            else {
                return (Vec::new(), 0);
            };
            let mut stream = r.bytes_stream();
            while let Some(Ok(chunk)) = stream.next().await {
                let text = String::from_utf8_lossy(&chunk);
                let n = text.matches("\nevent: ").count() as u64
                    + u64::from(text.starts_with("event: "));
                events += n;
                if text.contains("event: progress") {
                    let mut f = match first_progress.lock() {
                        Ok(f) => f,
                        Err(p) => p.into_inner(),
                    };
                    if f.is_none() {
                        *f = Some(t_post.elapsed().as_secs_f64() * 1e3);
                    }
                }
            }
            (Vec::new(), events)
        }));
    }
    let ended = wait_end(client, base, &id).await?;
    running.store(false, Ordering::Relaxed);
    let mut during = Vec::new();
    let mut events_received = 0;
    for t in tasks {
        if let Ok(Ok((samples, events))) = tokio::time::timeout(REQUEST_TIMEOUT, t).await {
            during.extend(samples);
            events_received += events;
        }
    }
    let first_pattern = ended["first_pattern_unix_s"]
        .as_f64()
        .unwrap_or(posted_unix);
    let run_s = ended["finished_unix_s"].as_f64().unwrap_or(posted_unix)
        - ended["started_unix_s"].as_f64().unwrap_or(posted_unix);

    // A safety stop in the middle of a second run.
    let second = post_run(client, base, options.sampling_ratio).await?;
    let deadline = Instant::now() + RUN_TIMEOUT;
    loop {
        let v = get_run(client, base, &second).await?;
        if v["progress"]["done"].as_u64().unwrap_or(0) >= 50 || v["state"] != "running" {
            break;
        }
        if Instant::now() > deadline {
            break;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let t_stop = Instant::now();
    let report: serde_json::Value = client
        .post(format!("{base}/v1/safety/stop"))
        .bearer_auth(BENCH_TOKEN)
        .send()
        .await
        .map_err(req_err("POST /v1/safety/stop"))?
        .json()
        .await
        .map_err(req_err("POST /v1/safety/stop"))?;
    let safety_stop_round_trip_ms = t_stop.elapsed().as_secs_f64() * 1e3;
    wait_end(client, base, &second).await?;
    let first_progress_ms = match first_progress.lock() {
        Ok(f) => *f,
        Err(p) => *p.into_inner(),
    };
    Ok(DaemonBenchReport {
        clients: options.clients,
        timing: options.timing,
        patterns: ended["progress"]["total"].as_u64().unwrap_or(0),
        run_s,
        idle_get: Latency::of(idle),
        get_during_run: Latency::of(during),
        events_received,
        post_ms,
        post_to_first_pattern_ms: (first_pattern - posted_unix) * 1e3,
        post_to_first_progress_event_ms: first_progress_ms.unwrap_or(f64::NAN),
        safety_stop_round_trip_ms,
        safety_stop_latency_ms: report["latency_s"].as_f64().unwrap_or(f64::NAN) * 1e3,
        safety_stop_confirmed: report["laser_disarmed"] == true && report["dmd_parked"] == true,
    })
}
