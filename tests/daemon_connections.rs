//! Held, slow and idle connections against the daemon (issue 14, item 3), and what the real
//! binary shows at start and at SIGTERM (item 7): no ANSI colours on a pipe, one "shutdown
//! make-safe" line, a final SSE `state` event, a read-only data directory named as such.

mod common;

use common::daemon::{client, follow, send, Daemon, TOKEN, WAIT};
use r3dcgi::daemon::config::ServerConfig;
use serde_json::json;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// The bound: with every slot held, these still answer within a second.
const PRIORITY_DEADLINE: Duration = Duration::from_secs(1);
/// Connections the test holds: more than the daemon's file limit of 1,024 allows.
const HELD: usize = 1_100;

/// The real binary under a file limit, with its stderr collected line by line.
struct Process {
    child: Child,
    addr: std::net::SocketAddr,
    stderr: Arc<Mutex<Vec<String>>>,
}

impl Process {
    /// `r3dcgi serve` with `ulimit -n 1024`, a token and `extra` arguments, started and
    /// listening (its address read from the start-up log line).
    fn start(data: &Path, extra: &[&str]) -> Self {
        Self::start_on(data, "127.0.0.1:0", extra)
    }

    /// [`Process::start`] on the listen address `bind`.
    fn start_on(data: &Path, bind: &str, extra: &[&str]) -> Self {
        let mut child = Command::new("sh")
            .arg("-c")
            .arg("ulimit -n 1024 && exec \"$@\"")
            .arg("sh")
            .arg(env!("CARGO_BIN_EXE_r3dcgi"))
            .args(["serve", "--backend", "sim", "--bind", bind])
            .arg("--data-dir")
            .arg(data)
            .args(extra)
            .env("R3DCGI_TOKEN", TOKEN)
            .env("RUST_LOG", "info")
            .env_remove("NO_COLOR")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn r3dcgi serve");
        let stderr = Arc::new(Mutex::new(Vec::new()));
        let pipe = child.stderr.take().expect("stderr");
        let (tx, rx) = std::sync::mpsc::channel::<String>();
        let lines = stderr.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(pipe).lines().map_while(Result::ok) {
                lines.lock().expect("lines").push(line.clone());
                let _ = tx.send(line);
            }
        });
        let deadline = Instant::now() + WAIT;
        let addr = loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let line = rx
                .recv_timeout(left)
                .unwrap_or_else(|_| panic!("no listening line: {:?}", stderr.lock()));
            let plain = strip_ansi(&line);
            if plain.contains("r3dcgi daemon listening") {
                let addr = plain
                    .split_whitespace()
                    .find_map(|w| w.strip_prefix("addr="))
                    .expect("addr field");
                break addr.parse().expect("socket address");
            }
        };
        Self {
            child,
            addr,
            stderr,
        }
    }

    fn base(&self) -> String {
        format!("http://{}", self.addr)
    }

    fn log(&self) -> Vec<String> {
        self.stderr.lock().expect("lines").clone()
    }

    /// SIGTERM, then waits (bounded) for the exit.
    fn terminate(&mut self) -> std::process::ExitStatus {
        let status = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status()
            .expect("kill -TERM");
        assert!(status.success());
        let deadline = Instant::now() + WAIT;
        loop {
            if let Some(s) = self.child.try_wait().expect("wait") {
                return s;
            }
            assert!(Instant::now() < deadline, "daemon did not exit on SIGTERM");
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn strip_ansi(s: &str) -> String {
    let mut out = String::new();
    let mut chars = s.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for d in chars.by_ref() {
                if d.is_ascii_alphabetic() {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

/// Lets this test process hold more sockets than the usual soft limit of 1,024.
fn raise_own_file_limit(wanted: u64) {
    use rustix::process::{getrlimit, setrlimit, Resource, Rlimit};
    let now = getrlimit(Resource::Nofile);
    let hard = now.maximum;
    let soft = now.current.unwrap_or(u64::MAX);
    if soft >= wanted {
        return;
    }
    let target = hard.map_or(wanted, |h| h.min(wanted));
    setrlimit(
        Resource::Nofile,
        Rlimit {
            current: Some(target),
            maximum: hard,
        },
    )
    .expect("raise the soft file limit");
    assert!(
        target >= wanted,
        "the hard file limit {hard:?} is below the {wanted} this test needs"
    );
}

/// A request with a deadline of [`PRIORITY_DEADLINE`]; the answer's status and how long it took.
async fn timed(req: reqwest::RequestBuilder) -> (u16, Duration) {
    timed_within(req, PRIORITY_DEADLINE).await
}

/// A request with a deadline; the answer's status and how long it took.
async fn timed_within(req: reqwest::RequestBuilder, deadline: Duration) -> (u16, Duration) {
    let t = Instant::now();
    let r = tokio::time::timeout(deadline, req.send())
        .await
        .unwrap_or_else(|_| panic!("no answer within {deadline:?}"))
        .expect("request");
    (r.status().as_u16(), t.elapsed())
}

/// Whether the peer closed `stream` within `within` (EOF or reset), reading whatever comes.
async fn closed_within(stream: &mut TcpStream, within: Duration) -> bool {
    let deadline = tokio::time::Instant::now() + within;
    let mut buf = [0u8; 4096];
    loop {
        match tokio::time::timeout_at(deadline, stream.read(&mut buf)).await {
            Err(_) => return false,
            Ok(Ok(0)) | Ok(Err(_)) => return true,
            Ok(Ok(_)) => continue,
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_1100_held_connections_safety_stop_health_and_ready_answer_within_a_second() {
    raise_own_file_limit(HELD as u64 + 256);
    let dir = tempfile::tempdir().expect("tempdir");
    let p = Process::start(&dir.path().join("data"), &[]);
    let mut held = Vec::with_capacity(HELD);
    for i in 0..HELD {
        let mut s = tokio::time::timeout(WAIT, TcpStream::connect(p.addr))
            .await
            .expect("connect in time")
            .expect("connect");
        // Half send nothing, half a partial header (a slow-loris start).
        if i % 2 == 1 {
            let _ = s
                .write_all(b"GET /v1/devices HTTP/1.1\r\nHost: x\r\n")
                .await;
        }
        held.push(s);
    }
    let c = client();
    let base = p.base();
    let mut latencies = Vec::new();
    for _ in 0..3 {
        let (status, took) =
            timed(c.post(format!("{base}/v1/safety/stop")).bearer_auth(TOKEN)).await;
        assert_eq!(status, 200, "safety stop");
        latencies.push(("safety-stop", took));
        let (status, took) = timed(c.get(format!("{base}/v1/health"))).await;
        assert_eq!(status, 200, "health");
        latencies.push(("health", took));
        let (status, took) = timed(c.get(format!("{base}/v1/ready")).bearer_auth(TOKEN)).await;
        assert_eq!(status, 200, "ready");
        latencies.push(("ready", took));
    }
    eprintln!("with {HELD} held connections: {latencies:?}");
    // The daemon made room by closing the oldest idle connections, not by running out of
    // descriptors: at least the excess over its cap was closed.
    let mut closed = 0;
    for s in &mut held {
        if closed_within(s, Duration::from_millis(1)).await {
            closed += 1;
        }
    }
    let cap = ServerConfig::default().max_connections;
    assert!(
        closed >= HELD - cap,
        "{closed} of {HELD} held connections closed; the cap is {cap}"
    );
    let metrics = send(c.get(format!("{base}/metrics")).bearer_auth(TOKEN)).await;
    let metrics = metrics.text().await.expect("metrics");
    let evicted: f64 = metrics
        .lines()
        .find_map(|l| l.strip_prefix("r3dcgi_connections_closed_total{reason=\"evicted\"} "))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("no eviction counter in {metrics}"));
    assert!(evicted >= (HELD - cap) as f64, "{evicted} evicted");
    drop(held);
}

fn server_config(f: impl FnOnce(&mut ServerConfig)) -> r3dcgi::daemon::Config {
    let dir = tempfile::tempdir().expect("tempdir").keep();
    let mut c = common::daemon::config(&dir.join("data"));
    f(&mut c.server);
    c.validate().expect("valid config");
    c
}

fn addr_of(d: &Daemon) -> String {
    d.base.trim_start_matches("http://").to_owned()
}

#[tokio::test]
async fn the_header_read_timeout_closes_a_slow_loris_connection() {
    let d = Daemon::start(server_config(|s| {
        s.header_read_timeout_s = 1;
        s.idle_timeout_s = 1;
    }))
    .await;
    let mut s = TcpStream::connect(addr_of(&d)).await.expect("connect");
    s.write_all(b"GET /v1/health HTTP/1.1\r\n")
        .await
        .expect("write");
    // A header line every 300 ms keeps bytes coming but never finishes the header.
    let started = Instant::now();
    let mut closed = false;
    for i in 0..40 {
        if s.write_all(format!("X-Slow-{i}: x\r\n").as_bytes())
            .await
            .is_err()
        {
            closed = true;
            break;
        }
        if closed_within(&mut s, Duration::from_millis(300)).await {
            closed = true;
            break;
        }
    }
    assert!(closed, "a header trickling for 12 s was never cut");
    eprintln!("slow-loris closed after {:?}", started.elapsed());
    // A whole request on a fresh connection is answered.
    assert_eq!(d.get_json("/v1/health").await["status"], "ok");
    d.stop().await;
}

#[tokio::test]
async fn the_idle_timeout_closes_an_idle_keep_alive_connection() {
    let d = Daemon::start(server_config(|s| {
        s.idle_timeout_s = 1;
        s.header_read_timeout_s = 30;
    }))
    .await;
    let mut s = TcpStream::connect(addr_of(&d)).await.expect("connect");
    s.write_all(b"GET /v1/health HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .expect("write");
    let mut buf = vec![0u8; 4096];
    let n = tokio::time::timeout(WAIT, s.read(&mut buf))
        .await
        .expect("answer in time")
        .expect("read");
    let head = String::from_utf8_lossy(&buf[..n]).into_owned();
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    // Kept alive, then nothing: closed after about a second, well before the 30 s header
    // timeout could.
    let t = Instant::now();
    assert!(
        closed_within(&mut s, Duration::from_secs(15)).await,
        "idle keep-alive connection stayed open"
    );
    eprintln!("idle keep-alive closed after {:?}", t.elapsed());
    // A connection that never sends a byte is closed the same way.
    let mut silent = TcpStream::connect(addr_of(&d)).await.expect("connect");
    assert!(closed_within(&mut silent, Duration::from_secs(15)).await);
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn at_the_cap_the_oldest_idle_connection_makes_room_and_streams_are_kept() {
    let mut c = server_config(|s| s.max_connections = 4);
    c.sim_timing = r3dcgi_sim::SimTiming::Realistic;
    let d = Daemon::start(c).await;
    let run = d.post_run(&long_run()).await;
    // A follower: its connection is busy (a response in flight), so it is never the one closed.
    let follower = {
        let d = Daemon::external(&d.base);
        let run = run.clone();
        tokio::spawn(async move { follow(&d, &run, None).await })
    };
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut held = Vec::new();
    for _ in 0..12 {
        held.push(TcpStream::connect(addr_of(&d)).await.expect("connect"));
    }
    // A safety stop during a run answers once the run is recorded ended, its partial results
    // written (issue 14's ordering), so its time is the run's end, not the connection's: this
    // test is about getting a connection at all, hence the longer deadline.
    let (status, took) = timed_within(
        d.client.post(d.url("/v1/safety/stop")).bearer_auth(TOKEN),
        WAIT,
    )
    .await;
    assert_eq!(status, 200);
    eprintln!("safety stop at a cap of 4 with 12 held: {took:?}");
    let (status, _) = timed(d.client.get(d.url("/v1/health"))).await;
    assert_eq!(status, 200);
    let mut closed = 0;
    for s in &mut held {
        if closed_within(s, Duration::from_millis(200)).await {
            closed += 1;
        }
    }
    assert!(
        closed >= 12 - 4,
        "only {closed} of 12 idle connections closed"
    );
    let events = tokio::time::timeout(WAIT, follower)
        .await
        .expect("stream ends")
        .expect("follower");
    let last = events.last().expect("events");
    assert_eq!(last.event, "state", "{events:?}");
    assert_eq!(last.data["state"], "failed", "{:?}", last.data);
    d.stop().await;
}

/// A run of a few seconds on realistic timing (640 patterns at about 5 ms).
fn long_run() -> serde_json::Value {
    json!({"layout": {"kind": "retina", "rings": 8, "sectors": 40, "max_radius_mm": 25}, "sampling_ratio": 2.0})
}

#[tokio::test]
async fn event_streams_outlive_the_request_timeout() {
    let mut c = server_config(|s| s.request_timeout_s = 1);
    c.sim_timing = r3dcgi_sim::SimTiming::Realistic;
    let d = Daemon::start(c).await;
    // A run of a few seconds (realistic timing) followed from start to end.
    let id = d.post_run(&long_run()).await;
    let events = follow(&d, &id, None).await;
    assert_eq!(events.last().map(|e| e.event.as_str()), Some("state"));
    d.stop().await;
}

#[cfg(unix)]
#[tokio::test]
async fn the_unix_socket_serves_the_same_router() {
    let dir = tempfile::tempdir().expect("tempdir");
    let sock = dir.path().join("r3dcgi.sock");
    let sock2 = sock.clone();
    let d = Daemon::start(server_config(move |s| s.unix_socket = Some(sock2))).await;
    // The socket is bound as the server task starts; wait (bounded) for it.
    let deadline = Instant::now() + WAIT;
    let mut s = loop {
        match tokio::net::UnixStream::connect(&sock).await {
            Ok(s) => break s,
            Err(e) => assert!(Instant::now() < deadline, "no unix socket: {e}"),
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    s.write_all(
        format!(
            "POST /v1/safety/stop HTTP/1.1\r\nHost: local\r\nAuthorization: Bearer {TOKEN}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
        )
        .as_bytes(),
    )
    .await
    .expect("write");
    let mut answer = Vec::new();
    tokio::time::timeout(WAIT, s.read_to_end(&mut answer))
        .await
        .expect("answer in time")
        .expect("read");
    let answer = String::from_utf8_lossy(&answer);
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    d.stop().await;
    assert!(!sock.exists(), "the socket file is removed at shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_ends_event_streams_with_a_final_state_and_logs_make_safe_once() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut p = Process::start(&dir.path().join("data"), &["--sim-timing", "realistic"]);
    let d = Daemon::external(&p.base());
    let id = d.post_run(&long_run()).await;
    d.wait_for(&id, |v| v["progress"]["done"].as_u64().unwrap_or(0) >= 10)
        .await;
    let follower = {
        let d = Daemon::external(&p.base());
        let id = id.clone();
        tokio::spawn(async move { follow(&d, &id, None).await })
    };
    // Let the follower subscribe before the signal.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let exit = p.terminate();
    assert!(exit.success(), "{exit:?}");
    let events = tokio::time::timeout(WAIT, follower)
        .await
        .expect("stream ends")
        .expect("follower");
    let last = events.last().expect("events");
    assert_eq!(last.event, "state", "{events:?}");
    assert_eq!(last.data["state"], "interrupted", "{:?}", last.data);
    let log = p.log();
    let make_safe = log
        .iter()
        .filter(|l| l.contains("shutdown make-safe"))
        .count();
    assert_eq!(make_safe, 1, "{log:#?}");
    assert!(
        log.iter().all(|l| !l.contains('\u{1b}')),
        "ANSI escapes in a piped log: {log:#?}"
    );
}

#[test]
fn a_read_only_data_directory_is_named_as_not_writable() {
    // Root ignores permission bits, so use a directory no one may create files in when needed.
    let dir = tempfile::tempdir().expect("tempdir");
    let ro = dir.path().join("ro");
    std::fs::create_dir(&ro).expect("mkdir");
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&ro, std::fs::Permissions::from_mode(0o555)).expect("chmod");
    let ro = if std::fs::write(ro.join("probe"), b"x").is_ok() {
        std::path::PathBuf::from("/proc/self/fdinfo")
    } else {
        ro
    };
    let out = Command::new(env!("CARGO_BIN_EXE_r3dcgi"))
        .args([
            "serve",
            "--backend",
            "sim",
            "--bind",
            "127.0.0.1:0",
            "--data-dir",
        ])
        .arg(&ro)
        .output()
        .expect("run");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains(&ro.display().to_string()) && stderr.contains("not writable"),
        "{stderr}"
    );
}

#[test]
fn weak_tokens_are_refused_at_start_naming_the_rule_not_the_token() {
    for (token, rule) in [
        ("aaaaaaaaaaaaaaaa", "at least 20 characters"),
        (
            "aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa",
            "different characters",
        ),
        ("abcdefghijklmnopqrstuvwx", "kinds of character"),
    ] {
        let dir = tempfile::tempdir().expect("tempdir");
        let out = Command::new(env!("CARGO_BIN_EXE_r3dcgi"))
            .args([
                "serve",
                "--backend",
                "sim",
                "--bind",
                "127.0.0.1:0",
                "--data-dir",
            ])
            .arg(dir.path())
            .env("R3DCGI_TOKEN", token)
            .output()
            .expect("run");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{token}: {stderr}");
        assert!(stderr.contains("R3DCGI_TOKEN"), "{stderr}");
        assert!(stderr.contains(rule), "{token}: {stderr}");
        assert!(!stderr.contains(token), "the token is echoed: {stderr}");
    }
}

#[test]
fn plain_http_on_a_non_loopback_address_with_tokens_is_warned_about() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut p = Process::start_on(&dir.path().join("data"), "0.0.0.0:0", &[]);
    let exit = p.terminate();
    assert!(exit.success());
    let log = p.log();
    assert!(
        log.iter()
            .any(|l| l.contains("WARN") && l.contains("plain HTTP")),
        "{log:#?}"
    );
}
