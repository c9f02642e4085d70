//! The daemon's REST API, driven in-process through the router and once over a real loopback
//! TCP listener; plus config parsing and the OpenAPI drift check.

use axum::body::Body;
use axum::http::{header, HeaderMap, Method, Request, StatusCode};
use http_body_util::BodyExt;
use r3dcgi::daemon::config::{Token, TOKEN_ENV_VAR};
use r3dcgi::daemon::{self, router, AppState, BackendChoice, Config, ConfigError, Overrides};
use serde_json::Value;
use std::path::Path;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tower::ServiceExt;

const TOKEN: &str = "test-token-0123456789abcdef";
const WAIT: Duration = Duration::from_secs(20);

fn config(data_dir: &Path) -> Config {
    Config {
        data_dir: data_dir.to_path_buf(),
        auth: daemon::config::AuthConfig {
            tokens: vec![Token::new(TOKEN)],
            open_reads: false,
        },
        ..Config::default()
    }
}

struct Reply {
    status: StatusCode,
    headers: HeaderMap,
    body: Vec<u8>,
}

impl Reply {
    fn json(&self) -> Value {
        serde_json::from_slice(&self.body).expect("JSON body")
    }

    fn content_type(&self) -> &str {
        self.headers
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
    }

    /// Asserts an RFC 9457 body of `kind` with `status`.
    fn assert_problem(&self, status: u16, kind: &str) -> Value {
        assert_eq!(self.status.as_u16(), status);
        assert_eq!(self.content_type(), "application/problem+json");
        let p = self.json();
        assert_eq!(p["type"], format!("urn:r3dcgi:problem:{kind}"));
        assert_eq!(p["status"], status);
        assert!(p["title"].as_str().is_some_and(|t| !t.is_empty()), "{p}");
        assert!(p["detail"].as_str().is_some_and(|t| !t.is_empty()), "{p}");
        p
    }
}

async fn send(config: Config, req: Request<Body>) -> Reply {
    send_to(AppState::open(config).expect("state"), req).await
}

async fn send_to(state: AppState, req: Request<Body>) -> Reply {
    let app = router(state);
    let resp = tokio::time::timeout(WAIT, app.oneshot(req))
        .await
        .expect("response in time")
        .expect("infallible");
    let status = resp.status();
    let headers = resp.headers().clone();
    let body = tokio::time::timeout(WAIT, resp.into_body().collect())
        .await
        .expect("body in time")
        .expect("body")
        .to_bytes()
        .to_vec();
    Reply {
        status,
        headers,
        body,
    }
}

fn get(path: &str, token: Option<&str>) -> Request<Body> {
    let mut b = Request::builder().method(Method::GET).uri(path);
    if let Some(t) = token {
        b = b.header(header::AUTHORIZATION, format!("Bearer {t}"));
    }
    b.body(Body::empty()).expect("request")
}

fn www_authenticate(r: &Reply) -> &str {
    r.headers
        .get(header::WWW_AUTHENTICATE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
}

#[tokio::test]
async fn health_is_public() {
    let dir = tempfile::tempdir().expect("tempdir");
    let r = send(config(dir.path()), get("/v1/health", None)).await;
    assert_eq!(r.status, StatusCode::OK);
    assert!(r.content_type().starts_with("application/json"));
    let v = r.json();
    assert_eq!(v["status"], "ok");
    assert_eq!(v["version"], env!("CARGO_PKG_VERSION"));
    assert!(v["uptime_s"].as_f64().is_some_and(|s| s >= 0.0));
}

#[tokio::test]
async fn ready_reports_storage_backend_and_interlock() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("not-yet-created");
    let r = send(config(&data), get("/v1/ready", Some(TOKEN))).await;
    assert_eq!(
        r.status,
        StatusCode::OK,
        "{}",
        String::from_utf8_lossy(&r.body)
    );
    let v = r.json();
    assert_eq!(v["ready"], true);
    assert_eq!(v["storage"]["ok"], true);
    assert_eq!(v["backend"]["ok"], true);
    assert_eq!(v["interlock"]["emission_permitted"], true);
    assert_eq!(v["interlock"]["source"], "config");
    assert!(
        data.is_dir(),
        "the readiness check creates the data directory"
    );
    assert!(
        !data.join(".r3dcgi-ready-probe").exists(),
        "the probe file is removed"
    );
}

#[tokio::test]
async fn ready_is_503_when_storage_is_not_writable() {
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("a-file");
    std::fs::write(&file, b"x").expect("write");
    // A data directory that cannot be created stops the daemon at start-up, naming it.
    let e = AppState::open(config(&file.join("below-a-file"))).expect_err("refused");
    assert!(e.to_string().contains("below-a-file"), "{e}");
    // One that stops being writable later makes the daemon unready.
    let data = dir.path().join("data");
    let mut c = config(&data);
    c.safety.emission_permitted = Some(false);
    let state = AppState::open(c).expect("state");
    std::fs::remove_dir_all(&data).expect("remove");
    std::fs::write(&data, b"now a file").expect("write");
    let r = send_to(state, get("/v1/ready", Some(TOKEN))).await;
    assert_eq!(r.status, StatusCode::SERVICE_UNAVAILABLE);
    let v = r.json();
    assert_eq!(v["ready"], false);
    assert_eq!(v["storage"]["ok"], false);
    assert!(v["storage"]["detail"]
        .as_str()
        .is_some_and(|d| d.contains("not writable")));
    assert_eq!(v["interlock"]["emission_permitted"], false);
}

#[tokio::test]
async fn devices_lists_the_simulated_rig() {
    let dir = tempfile::tempdir().expect("tempdir");
    let r = send(config(dir.path()), get("/v1/devices", Some(TOKEN))).await;
    assert_eq!(r.status, StatusCode::OK);
    let v = r.json();
    assert_eq!(v["backend"], "sim");
    let roles: Vec<&str> = v["devices"]
        .as_array()
        .expect("devices")
        .iter()
        .map(|d| d["role"].as_str().unwrap_or(""))
        .collect();
    assert_eq!(roles, ["dmd", "pulser", "detector"]);
    assert!(v["devices"]
        .as_array()
        .expect("devices")
        .iter()
        .all(|d| d["backend"] == "sim" && d["state"] == "connected"));
    assert!(v["discovered"].is_array());
}

#[tokio::test]
async fn devices_follow_the_emulated_backend() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut c = config(dir.path());
    c.backend = BackendChoice::Emulated;
    let v = send(c, get("/v1/devices", Some(TOKEN))).await.json();
    assert_eq!(v["backend"], "emulated");
    assert_eq!(v["devices"].as_array().map(Vec::len), Some(3));
    assert!(v["devices"]
        .as_array()
        .expect("devices")
        .iter()
        .all(|d| d["backend"] == "emulated"));
}

#[tokio::test]
async fn reads_without_a_token_are_401_with_a_bearer_challenge() {
    let dir = tempfile::tempdir().expect("tempdir");
    for path in ["/v1/ready", "/v1/devices"] {
        let r = send(config(dir.path()), get(path, None)).await;
        r.assert_problem(401, "unauthorized");
        assert_eq!(www_authenticate(&r), "Bearer realm=\"r3dcgi\"");
    }
}

#[tokio::test]
async fn a_wrong_or_malformed_token_is_401_invalid_token() {
    let dir = tempfile::tempdir().expect("tempdir");
    let r = send(
        config(dir.path()),
        get("/v1/devices", Some("wrong-token-0123456789")),
    )
    .await;
    r.assert_problem(401, "unauthorized");
    assert!(www_authenticate(&r).contains("error=\"invalid_token\""));
    // A prefix of the right token is not the right token.
    let r = send(config(dir.path()), get("/v1/devices", Some(&TOKEN[..10]))).await;
    assert_eq!(r.status, StatusCode::UNAUTHORIZED);
    for value in [
        format!("Basic {TOKEN}"),
        "Bearer".to_owned(),
        "Bearer   ".to_owned(),
    ] {
        let req = Request::builder()
            .uri("/v1/devices")
            .header(header::AUTHORIZATION, value)
            .body(Body::empty())
            .expect("request");
        let r = send(config(dir.path()), req).await;
        r.assert_problem(401, "unauthorized");
        assert!(www_authenticate(&r).starts_with("Bearer"));
    }
}

#[tokio::test]
async fn the_right_token_is_accepted_and_the_scheme_is_case_insensitive() {
    let dir = tempfile::tempdir().expect("tempdir");
    let r = send(config(dir.path()), get("/v1/devices", Some(TOKEN))).await;
    assert_eq!(r.status, StatusCode::OK);
    let req = Request::builder()
        .uri("/v1/ready")
        .header(header::AUTHORIZATION, format!("bearer {TOKEN}"))
        .body(Body::empty())
        .expect("request");
    assert_eq!(send(config(dir.path()), req).await.status, StatusCode::OK);
}

#[tokio::test]
async fn open_reads_on_loopback_open_reads_only() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut c = config(dir.path());
    c.auth.open_reads = true;
    c.validate().expect("loopback bind may open reads");
    assert_eq!(
        send(c.clone(), get("/v1/devices", None)).await.status,
        StatusCode::OK
    );
    assert_eq!(
        send(c.clone(), get("/v1/ready", None)).await.status,
        StatusCode::OK
    );
    // A wrong token is still refused: a client with a revoked token must find out.
    let r = send(
        c.clone(),
        get("/v1/devices", Some("revoked-token-0123456789")),
    )
    .await;
    assert_eq!(r.status, StatusCode::UNAUTHORIZED);
    // Anything that is not a read still needs a token, whatever the path.
    for path in ["/v1/runs", "/v1/health", "/v1/safety/stop"] {
        let req = Request::builder()
            .method(Method::POST)
            .uri(path)
            .header(header::CONTENT_TYPE, "application/json")
            .body(Body::from("{}"))
            .expect("request");
        let r = send(c.clone(), req).await;
        r.assert_problem(401, "unauthorized");
        assert_eq!(www_authenticate(&r), "Bearer realm=\"r3dcgi\"");
    }
}

#[test]
fn open_reads_are_refused_on_a_non_loopback_bind() {
    let c = Config::from_toml_str(
        "bind = \"0.0.0.0:7878\"\n[auth]\nopen_reads = true\n",
        "test.toml",
    )
    .expect("parses");
    let e = c.validate().expect_err("must be refused");
    assert_eq!(e.kind(), "config-invalid");
    assert!(
        matches!(&e, ConfigError::Invalid { field, .. } if field == "auth.open_reads"),
        "{e}"
    );
    // The same through a command-line override of a loopback file.
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("r3dcgi.toml");
    std::fs::write(&path, "[auth]\nopen_reads = true\n").expect("write");
    let e = Config::resolve(
        Some(&path),
        Overrides {
            bind: Some("192.168.1.10:7878".parse().expect("addr")),
            ..Overrides::default()
        },
        None,
    )
    .expect_err("override to a LAN address must be refused");
    assert!(e.to_string().contains("auth.open_reads"), "{e}");
    // IPv6 loopback is loopback.
    let c = Config::from_toml_str("bind = \"[::1]:7878\"\n[auth]\nopen_reads = true\n", "t")
        .expect("parses");
    c.validate().expect("::1 is loopback");
}

#[tokio::test]
async fn unknown_paths_are_404_problems_but_only_with_a_token() {
    let dir = tempfile::tempdir().expect("tempdir");
    let r = send(config(dir.path()), get("/v1/nothing/here", Some(TOKEN))).await;
    let p = r.assert_problem(404, "not-found");
    assert_eq!(p["instance"], "/v1/nothing/here");
    assert!(p["detail"]
        .as_str()
        .is_some_and(|d| d.contains("/v1/nothing/here")));
    let r = send(config(dir.path()), get("/", Some(TOKEN))).await;
    r.assert_problem(404, "not-found");
    // Without a token nothing reveals which paths exist.
    let r = send(config(dir.path()), get("/v1/nothing/here", None)).await;
    r.assert_problem(401, "unauthorized");
}

#[tokio::test]
async fn a_wrong_method_is_a_405_problem() {
    let dir = tempfile::tempdir().expect("tempdir");
    let req = Request::builder()
        .method(Method::DELETE)
        .uri("/v1/devices")
        .header(header::AUTHORIZATION, format!("Bearer {TOKEN}"))
        .body(Body::empty())
        .expect("request");
    let r = send(config(dir.path()), req).await;
    r.assert_problem(405, "method-not-allowed");
}

#[tokio::test]
async fn an_oversized_body_is_a_413_problem() {
    let dir = tempfile::tempdir().expect("tempdir");
    let big = vec![b' '; (1 << 20) + 1];
    let req = Request::builder()
        .method(Method::POST)
        .uri("/v1/runs")
        .header(header::AUTHORIZATION, format!("Bearer {TOKEN}"))
        .header(header::CONTENT_TYPE, "application/json")
        .header(header::CONTENT_LENGTH, big.len())
        .body(Body::from(big))
        .expect("request");
    let r = send(config(dir.path()), req).await;
    let p = r.assert_problem(413, "payload-too-large");
    assert!(p["detail"].as_str().is_some_and(|d| d.contains("1048576")));
    // Exactly at the limit it is not refused for size (but for its missing content type).
    let ok = vec![b' '; 1 << 20];
    let req = Request::builder()
        .method(Method::POST)
        .uri("/v1/runs")
        .header(header::AUTHORIZATION, format!("Bearer {TOKEN}"))
        .header(header::CONTENT_LENGTH, ok.len())
        .body(Body::from(ok))
        .expect("request");
    assert_eq!(
        send(config(dir.path()), req).await.status,
        StatusCode::UNSUPPORTED_MEDIA_TYPE
    );
}

#[tokio::test]
async fn cors_is_off_by_default() {
    let dir = tempfile::tempdir().expect("tempdir");
    let req = Request::builder()
        .uri("/v1/health")
        .header(header::ORIGIN, "https://evil.example")
        .body(Body::empty())
        .expect("request");
    let r = send(config(dir.path()), req).await;
    assert_eq!(r.status, StatusCode::OK);
    assert!(r.headers.get(header::ACCESS_CONTROL_ALLOW_ORIGIN).is_none());
}

fn committed_openapi() -> Value {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi.json");
    let text = std::fs::read_to_string(&path).expect("openapi.json is committed at the repo root");
    serde_json::from_str(&text).expect("openapi.json is JSON")
}

#[test]
fn committed_openapi_json_matches_the_code() {
    let generated: Value =
        serde_json::from_str(&daemon::api::openapi_json_string()).expect("generated JSON");
    assert!(
        committed_openapi() == generated,
        "openapi.json drifted from the code: regenerate it with \
         `cargo run -- serve --print-openapi > openapi.json`"
    );
    assert_eq!(generated["openapi"], "3.1.0");
}

#[tokio::test]
async fn openapi_is_served_and_every_documented_path_is_routed() {
    let dir = tempfile::tempdir().expect("tempdir");
    let r = send(config(dir.path()), get("/v1/openapi.json", None)).await;
    assert_eq!(r.status, StatusCode::OK);
    assert!(r.content_type().starts_with("application/json"));
    let served = r.json();
    assert_eq!(served, committed_openapi());
    let paths = served["paths"].as_object().expect("paths");
    for path in ["/v1/health", "/v1/ready", "/v1/devices", "/v1/openapi.json"] {
        assert!(paths.contains_key(path), "{path} is missing from the spec");
    }
    for (path, ops) in paths {
        // Path parameters get plausible values: an unknown run is `run-not-found`, which still
        // proves the route exists (only `not-found` and `method-not-allowed` would not).
        let concrete = path
            .replace("{id}", "r-20260101T000000Z-000000")
            .replace("{file}", "summary.json")
            .replace("{slice}", "0.png")
            .replace("{k}", "0");
        for method in ops.as_object().expect("operations").keys() {
            let req = Request::builder()
                .method(method.to_uppercase().as_str())
                .uri(&concrete)
                .header(header::AUTHORIZATION, format!("Bearer {TOKEN}"))
                .header(header::CONTENT_TYPE, "application/json")
                .body(Body::from("{}"))
                .expect("request");
            let r = send(config(dir.path()), req).await;
            if r.content_type() == "application/problem+json" {
                let kind = r.json()["type"].as_str().unwrap_or("").to_owned();
                assert!(
                    !kind.ends_with(":not-found") && !kind.ends_with(":method-not-allowed"),
                    "documented {method} {path} is not routed ({kind})"
                );
            }
        }
    }
    let schemes = &served["components"]["securitySchemes"]["bearer"];
    assert_eq!(schemes["scheme"], "bearer");
}

#[tokio::test]
async fn serves_over_a_real_loopback_listener_and_shuts_down_gracefully() {
    let dir = tempfile::tempdir().expect("tempdir");
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind loopback");
    let addr = listener.local_addr().expect("addr");
    assert!(addr.ip().is_loopback());
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(daemon::serve_listener(
        listener,
        AppState::open(config(dir.path())).expect("state"),
        async move {
            let _ = stopped.await;
        },
    ));

    let exchange = |request: String| async move {
        let mut stream = tokio::time::timeout(WAIT, tokio::net::TcpStream::connect(addr))
            .await
            .expect("connect in time")
            .expect("connect");
        tokio::time::timeout(WAIT, stream.write_all(request.as_bytes()))
            .await
            .expect("write in time")
            .expect("write");
        let mut answer = Vec::new();
        tokio::time::timeout(WAIT, stream.read_to_end(&mut answer))
            .await
            .expect("read in time")
            .expect("read");
        String::from_utf8_lossy(&answer).into_owned()
    };

    let answer = exchange(format!(
        "GET /v1/health HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    ))
    .await;
    assert!(answer.starts_with("HTTP/1.1 200 OK\r\n"), "{answer}");
    assert!(answer.contains("\"status\":\"ok\""), "{answer}");

    let answer = exchange(format!(
        "GET /v1/devices HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    ))
    .await;
    assert!(
        answer.starts_with("HTTP/1.1 401 Unauthorized\r\n"),
        "{answer}"
    );
    let lower = answer.to_ascii_lowercase();
    assert!(lower.contains("\r\nwww-authenticate: bearer"), "{answer}");
    assert!(
        lower.contains("\r\ncontent-type: application/problem+json"),
        "{answer}"
    );

    let answer = exchange(format!(
        "GET /v1/devices HTTP/1.1\r\nHost: {addr}\r\nAuthorization: Bearer {TOKEN}\r\nConnection: close\r\n\r\n"
    ))
    .await;
    assert!(answer.starts_with("HTTP/1.1 200 OK\r\n"), "{answer}");

    stop.send(()).expect("server still running");
    tokio::time::timeout(WAIT, server)
        .await
        .expect("graceful shutdown in time")
        .expect("server task")
        .expect("server ended without error");
}

#[test]
fn no_config_means_the_simulator_on_loopback() {
    let c = Config::resolve(None, Overrides::default(), None).expect("defaults are valid");
    assert_eq!(c.bind.to_string(), "127.0.0.1:7878");
    assert_eq!(c.backend, BackendChoice::Sim);
    assert!(!c.auth.open_reads);
    assert!(c.auth.tokens.is_empty());
    assert_eq!(c.max_body_bytes, 1 << 20);
    assert_eq!(Config::from_toml_str("", "empty").expect("empty file"), c);
}

#[test]
fn the_example_config_parses_and_validates() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/r3dcgi.toml");
    let c = Config::from_file(&path).expect("deploy/r3dcgi.toml parses");
    c.validate().expect("deploy/r3dcgi.toml validates");
    // Its commented device selectors are valid too, once uncommented.
    let text = std::fs::read_to_string(&path).expect("read");
    let uncommented: String = text
        .lines()
        .map(|l| {
            let t = l.strip_prefix("# ").unwrap_or(l);
            if t.starts_with("[devices.")
                || t.starts_with("selector")
                || t.starts_with("baud")
                || t.starts_with("model")
                || t.starts_with("interlock_input")
            {
                format!("{t}\n")
            } else {
                format!("{l}\n")
            }
        })
        .collect();
    let c = Config::from_toml_str(&uncommented, "uncommented").expect("parses");
    c.validate().expect("validates");
    assert!(c.devices.dmd.is_some() && c.devices.pulser.is_some() && c.devices.detector.is_some());
    assert_eq!(
        c.devices.pulser.as_ref().and_then(|p| p.model.as_deref()),
        Some("bnc575")
    );
    assert!(c.safety.interlock_input.is_some());
}

#[test]
fn a_full_config_is_read_and_overrides_win() {
    let text = r#"
bind = "127.0.0.1:9000"
data_dir = "/tmp/r3dcgi-test"
backend = "emulated"
max_body_bytes = 4096

[laser]
max_repetition_rate_hz = 5000.0
max_pulses_per_pattern = 50
max_pulse_energy_j = 2e-7

[layouts]
max_cells = 4096

[auth]
tokens = ["file-token-0123456789"]
open_reads = true

[safety]
emission_permitted = false

[devices.dmd]
selector = "usb:0451:af33"

[devices.pulser]
selector = "/dev/ttyUSB0"
baud = 115200

[devices.detector]
selector = "usb:0403:6001:A1B2C3"
"#;
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("r3dcgi.toml");
    std::fs::write(&path, text).expect("write");
    let c = Config::resolve(
        Some(&path),
        Overrides {
            bind: Some("127.0.0.1:9100".parse().expect("addr")),
            data_dir: Some(dir.path().join("data")),
            backend: Some(BackendChoice::Sim),
            sim_timing: None,
        },
        Some("env-token-0123456789".to_owned()),
    )
    .expect("valid");
    assert_eq!(c.bind.port(), 9100);
    assert_eq!(c.data_dir, dir.path().join("data"));
    assert_eq!(c.backend, BackendChoice::Sim);
    assert_eq!(c.max_body_bytes, 4096);
    assert_eq!(c.laser.max_repetition_rate_hz, 5000.0);
    assert_eq!(c.laser.max_pulses_per_pattern, 50);
    assert_eq!(c.laser.max_pulse_energy_j, 2e-7);
    assert_eq!(c.layouts.max_cells, 4096);
    assert!(c.auth.open_reads);
    assert_eq!(c.safety.emission_permitted, Some(false));
    assert_eq!(
        c.auth.tokens,
        [
            Token::new("file-token-0123456789"),
            Token::new("env-token-0123456789")
        ]
    );
    assert_eq!(c.devices.pulser.as_ref().and_then(|d| d.baud), Some(115200));
    // Tokens never reach a log line through Debug.
    assert!(!format!("{c:?}").contains("token-0123456789"));
    // An exported but empty R3DCGI_TOKEN adds nothing.
    let c = Config::resolve(None, Overrides::default(), Some(String::new())).expect("valid");
    assert!(c.auth.tokens.is_empty());
    assert_eq!(TOKEN_ENV_VAR, "R3DCGI_TOKEN");
}

fn invalid_field(text: &str) -> String {
    let c = Config::from_toml_str(text, "t.toml").expect("parses");
    match c.validate() {
        Err(ConfigError::Invalid { field, .. }) => field,
        other => panic!("expected an invalid field for {text:?}, got {other:?}"),
    }
}

#[test]
fn config_errors_name_the_field() {
    assert_eq!(
        invalid_field("[laser]\nmax_pulse_energy_j = -1.0\n"),
        "laser.max_pulse_energy_j"
    );
    assert_eq!(
        invalid_field("[laser]\nmax_repetition_rate_hz = nan\n"),
        "laser.max_repetition_rate_hz"
    );
    assert_eq!(
        invalid_field("[laser]\nmax_pulses_per_pattern = 0\n"),
        "laser.max_pulses_per_pattern"
    );
    assert_eq!(
        invalid_field("[layouts]\nmax_cells = 0\n"),
        "layouts.max_cells"
    );
    assert_eq!(invalid_field("max_body_bytes = 0\n"), "max_body_bytes");
    assert_eq!(
        invalid_field("[auth]\ntokens = [\"long-enough-token-12\", \"short\"]\n"),
        "auth.tokens[1]"
    );
    assert_eq!(
        invalid_field("[auth]\ntokens = [\"has a space in the token\"]\n"),
        "auth.tokens[0]"
    );
    assert_eq!(
        invalid_field("[devices.dmd]\nselector = \"usb:zz:af33\"\n"),
        "devices.dmd.selector"
    );
    assert_eq!(
        invalid_field("[devices.dmd]\nselector = \"/dev/ttyUSB0\"\n"),
        "devices.dmd.selector"
    );
    assert_eq!(
        invalid_field("[devices.pulser]\nselector = \"\"\n"),
        "devices.pulser.selector"
    );
    assert_eq!(
        invalid_field("[devices.pulser]\nselector = \"/dev/ttyS0\"\nbaud = 0\n"),
        "devices.pulser.baud"
    );
}

#[test]
fn unknown_keys_and_bad_values_are_parse_errors_that_quote_the_key() {
    for (text, needle) in [
        ("bnid = \"127.0.0.1:1\"\n", "bnid"),
        ("[laser]\nmax_pulse_energy = 1.0\n", "max_pulse_energy"),
        ("backend = \"real\"\n", "backend"),
        ("bind = \"localhost\"\n", "bind"),
        ("[auth]\ntokens = \"one\"\n", "tokens"),
    ] {
        let e = Config::from_toml_str(text, "r3dcgi.toml").expect_err(text);
        assert_eq!(e.kind(), "config-parse");
        let msg = e.to_string();
        assert!(msg.starts_with("r3dcgi.toml: "), "{msg}");
        assert!(msg.contains(needle), "{text:?}: {msg}");
    }
    let e = Config::from_file(Path::new("/nonexistent/r3dcgi.toml")).expect_err("missing");
    assert_eq!(e.kind(), "config-read");
    assert!(e.to_string().contains("/nonexistent/r3dcgi.toml"));
}

#[tokio::test]
async fn health_answers_200_whatever_the_authorization_header_says() {
    let dir = tempfile::tempdir().expect("tempdir");
    let state = AppState::open(config(dir.path())).expect("state");
    for value in [
        "Bearer wrong-token-0123456789".to_owned(),
        "Basic dXNlcjpwYXNz".to_owned(),
        "Bearer".to_owned(),
        format!("Bearer {TOKEN}"),
    ] {
        let req = Request::builder()
            .uri("/v1/health")
            .header(header::AUTHORIZATION, value.clone())
            .body(Body::empty())
            .expect("request");
        let r = send_to(state.clone(), req).await;
        assert_eq!(r.status, StatusCode::OK, "{value}");
        assert_eq!(r.json()["status"], "ok");
    }
    // The other public path still tells a client that its token is wrong.
    let r = send_to(
        state,
        get("/v1/openapi.json", Some("wrong-token-0123456789")),
    )
    .await;
    r.assert_problem(401, "unauthorized");
}

#[tokio::test]
async fn refused_requests_are_counted_in_metrics_by_status() {
    let dir = tempfile::tempdir().expect("tempdir");
    let state = AppState::open(config(dir.path())).expect("state");
    for _ in 0..3 {
        send_to(state.clone(), get("/v1/devices", None))
            .await
            .assert_problem(401, "unauthorized");
    }
    send_to(
        state.clone(),
        get("/v1/runs", Some("wrong-token-0123456789")),
    )
    .await
    .assert_problem(401, "unauthorized");
    // Health with a wrong token is not a refusal.
    let ok = send_to(
        state.clone(),
        get("/v1/health", Some("wrong-token-0123456789")),
    )
    .await;
    assert_eq!(ok.status, StatusCode::OK);
    let r = send_to(state, get("/metrics", Some(TOKEN))).await;
    assert_eq!(r.status, StatusCode::OK);
    let text = String::from_utf8_lossy(&r.body).into_owned();
    let line = text
        .lines()
        .find(|l| l.starts_with("r3dcgi_auth_failures_total{status=\"401\"}"))
        .unwrap_or_else(|| panic!("no 401 counter in {text}"));
    let count: f64 = line
        .rsplit(' ')
        .next()
        .and_then(|v| v.parse().ok())
        .expect("a number");
    assert_eq!(count, 4.0, "{line}");
}

#[test]
fn weak_tokens_are_refused_naming_the_rule() {
    use r3dcgi::daemon::config::token_weakness;
    // Long enough, varied enough: the tokens the tests and the docs use.
    for good in [
        TOKEN,
        "e2e-token-0123456789abcdef",
        "calibration-token-0123456789",
        "file-token-0123456789",
        // `openssl rand -hex 32`: two kinds of character, but 64 of them.
        "3f9a1c0e7b2d4a6f8e1c3b5d7f9a0c2e4b6d8f1a3c5e7b9d0f2a4c6e8b1d3f5a",
    ] {
        assert_eq!(token_weakness(good), None, "{good}");
    }
    for (weak, rule) in [
        ("aaaaaaaaaaaaaaaa", "at least 20 characters"),
        ("Xk7-pQ2_mZ9!rT4#", "at least 20 characters"),
        (
            "aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa",
            "different characters",
        ),
        ("aA1!aA1!aA1!aA1!aA1!aA1!", "different characters"),
        ("abcdefghijklmnopqrstuvwx", "kinds of character"),
        ("abcdefghij0123456789", "kinds of character"),
    ] {
        let why = token_weakness(weak).unwrap_or_else(|| panic!("{weak} accepted"));
        assert!(why.contains(rule), "{weak}: {why}");
        assert!(!why.contains(weak), "the message quotes the token: {why}");
    }
    // At config load the error names the key.
    assert_eq!(
        invalid_field("[auth]\ntokens = [\"aaaaaaaaaaaaaaaaaaaaaaaa\"]\n"),
        "auth.tokens[0]"
    );
    let e = Config::resolve(None, Overrides::default(), Some("a".repeat(16))).expect_err("weak");
    assert!(
        matches!(&e, ConfigError::Invalid { field, .. } if field == TOKEN_ENV_VAR),
        "{e}"
    );
}

#[test]
fn the_server_section_is_read_and_checked() {
    let text = "[server]\nheader_read_timeout_s = 20\nrequest_timeout_s = 120\nidle_timeout_s = 15\nmax_connections = 200\nunix_socket = \"/run/r3dcgi/api.sock\"\n";
    let c = Config::from_toml_str(text, "t.toml").expect("parses");
    c.validate().expect("valid");
    assert_eq!(c.server.header_read_timeout_s, 20);
    assert_eq!(c.server.request_timeout_s, 120);
    assert_eq!(c.server.idle_timeout_s, 15);
    assert_eq!(c.server.max_connections, 200);
    assert_eq!(
        c.server.unix_socket.as_deref(),
        Some(Path::new("/run/r3dcgi/api.sock"))
    );
    for (text, field) in [
        (
            "[server]\nheader_read_timeout_s = 0\n",
            "server.header_read_timeout_s",
        ),
        (
            "[server]\nrequest_timeout_s = 0\n",
            "server.request_timeout_s",
        ),
        ("[server]\nidle_timeout_s = 0\n", "server.idle_timeout_s"),
        ("[server]\nidle_timeout_s = 11\n", "server.idle_timeout_s"),
        ("[server]\nmax_connections = 0\n", "server.max_connections"),
        ("[server]\nunix_socket = \"\"\n", "server.unix_socket"),
    ] {
        assert_eq!(invalid_field(text), field, "{text}");
    }
}
