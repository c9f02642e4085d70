//! An in-process daemon on a loopback port, and the HTTP helpers the daemon tests share.

use r3dcgi::daemon::config::{AuthConfig, Token};
use r3dcgi::daemon::{self, AppState, Config};
use reqwest::StatusCode;
use serde_json::Value;
use std::path::Path;
use std::time::{Duration, Instant};

/// The bearer token every test daemon accepts.
pub const TOKEN: &str = "e2e-token-0123456789abcdef";
/// Longest any single wait in these tests may take; a healthy run finishes far sooner.
pub const WAIT: Duration = Duration::from_secs(120);

/// A sim-backend configuration with [`TOKEN`] and reads closed.
pub fn config(data_dir: &Path) -> Config {
    Config {
        data_dir: data_dir.to_path_buf(),
        auth: AuthConfig {
            tokens: vec![Token::new(TOKEN)],
            open_reads: false,
        },
        ..Config::default()
    }
}

/// A daemon served in-process on a loopback port.
pub struct Daemon {
    /// `http://127.0.0.1:<port>`.
    pub base: String,
    /// A client with a deadline on every request.
    pub client: reqwest::Client,
    /// The daemon's state, for tests that look inside (`None` for a separate process).
    pub state: Option<AppState>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    server: Option<tokio::task::JoinHandle<Result<(), daemon::DaemonError>>>,
}

impl Daemon {
    /// Opens the state from `config` and serves it.
    pub async fn start(config: Config) -> Self {
        Self::serve(AppState::open(config).expect("state")).await
    }

    /// Serves an already opened state (a test that sets a scene or devices first).
    pub async fn serve(state: AppState) -> Self {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind loopback");
        let addr = listener.local_addr().expect("addr");
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(daemon::serve_listener(
            listener,
            state.clone(),
            async move {
                let _ = stopped.await;
            },
        ));
        Self {
            base: format!("http://{addr}"),
            client: client(),
            state: Some(state),
            stop: Some(stop),
            server: Some(server),
        }
    }

    /// A daemon run by another process at `base` (stopping it is the caller's business).
    pub fn external(base: &str) -> Self {
        Self {
            base: base.to_owned(),
            client: client(),
            state: None,
            stop: None,
            server: None,
        }
    }

    /// The address of `path` on this daemon.
    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// GET with the token.
    pub async fn get(&self, path: &str) -> reqwest::Response {
        send(self.client.get(self.url(path)).bearer_auth(TOKEN)).await
    }

    /// GET with the token, asserting 200 and a JSON body.
    pub async fn get_json(&self, path: &str) -> Value {
        let r = self.get(path).await;
        assert_eq!(r.status(), StatusCode::OK, "GET {path}");
        r.json().await.expect("JSON")
    }

    /// POST a JSON body with the token.
    pub async fn post_json(&self, path: &str, body: &Value) -> reqwest::Response {
        send(
            self.client
                .post(self.url(path))
                .bearer_auth(TOKEN)
                .json(body),
        )
        .await
    }

    /// POST /v1/runs, asserting 202 and the Location header; the run's id.
    pub async fn post_run(&self, body: &Value) -> String {
        let r = self.post_json("/v1/runs", body).await;
        let status = r.status();
        let location = r
            .headers()
            .get("location")
            .and_then(|v| v.to_str().ok())
            .map(str::to_owned);
        let v: Value = r.json().await.expect("JSON");
        assert_eq!(status, StatusCode::ACCEPTED, "{v}");
        let id = v["id"].as_str().expect("id").to_owned();
        assert_eq!(location.as_deref(), Some(format!("/v1/runs/{id}").as_str()));
        id
    }

    /// Polls the run until `pred` holds.
    pub async fn wait_for(&self, id: &str, pred: impl Fn(&Value) -> bool) -> Value {
        let deadline = Instant::now() + WAIT;
        loop {
            let v = self.get_json(&format!("/v1/runs/{id}")).await;
            if pred(&v) {
                return v;
            }
            assert!(Instant::now() < deadline, "run never got there: {v}");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// Polls the run until it is neither queued nor running.
    pub async fn wait_end(&self, id: &str) -> Value {
        self.wait_for(id, |v| {
            !matches!(v["state"].as_str(), Some("queued") | Some("running"))
        })
        .await
    }

    /// Stops the server and waits (bounded) for it to end cleanly.
    pub async fn stop(mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(h) = self.server.take() {
            tokio::time::timeout(WAIT, h)
                .await
                .expect("server stops in time")
                .expect("server task")
                .expect("server result");
        }
    }
}

/// A client with a deadline and no proxy.
pub fn client() -> reqwest::Client {
    reqwest::Client::builder()
        .timeout(WAIT)
        .no_proxy()
        .build()
        .expect("client")
}

/// Sends with a deadline.
pub async fn send(req: reqwest::RequestBuilder) -> reqwest::Response {
    tokio::time::timeout(WAIT, req.send())
        .await
        .expect("answer in time")
        .expect("request")
}

/// Asserts a problem+json answer of `status` and `kind`; its body.
pub async fn problem(r: reqwest::Response, status: u16, kind: &str) -> Value {
    assert_eq!(r.status().as_u16(), status);
    assert_eq!(
        r.headers()
            .get("content-type")
            .and_then(|v| v.to_str().ok()),
        Some("application/problem+json")
    );
    let v: Value = r.json().await.expect("problem JSON");
    assert_eq!(v["type"], format!("urn:r3dcgi:problem:{kind}"), "{v}");
    v
}

/// One SSE event.
#[derive(Debug, Clone)]
pub struct Sse {
    /// The event id.
    pub id: Option<u64>,
    /// The event name.
    pub event: String,
    /// The JSON data.
    pub data: Value,
}

/// Follows `/events` until the stream ends (or `WAIT`), returning every event.
pub async fn follow(d: &Daemon, id: &str, last_event_id: Option<u64>) -> Vec<Sse> {
    use futures_util::StreamExt;
    let mut req = d
        .client
        .get(d.url(&format!("/v1/runs/{id}/events")))
        .bearer_auth(TOKEN);
    if let Some(l) = last_event_id {
        req = req.header("last-event-id", l.to_string());
    }
    let r = send(req).await;
    assert_eq!(r.status(), StatusCode::OK);
    assert!(r
        .headers()
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .is_some_and(|c| c.starts_with("text/event-stream")));
    let mut stream = r.bytes_stream();
    let mut buf = String::new();
    let mut events = Vec::new();
    let deadline = tokio::time::Instant::now() + WAIT;
    loop {
        let next = tokio::time::timeout_at(deadline, stream.next())
            .await
            .expect("stream ends in time");
        match next {
            Some(Ok(bytes)) => buf.push_str(&String::from_utf8_lossy(&bytes)),
            Some(Err(e)) => panic!("stream error: {e}"),
            None => break,
        }
        while let Some(end) = buf.find("\n\n") {
            let block: String = buf.drain(..end + 2).collect();
            let mut ev = Sse {
                id: None,
                event: "message".into(),
                data: Value::Null,
            };
            let mut data = String::new();
            for line in block.lines() {
                if let Some(v) = line.strip_prefix("id:") {
                    ev.id = v.trim().parse().ok();
                } else if let Some(v) = line.strip_prefix("event:") {
                    ev.event = v.trim().to_owned();
                } else if let Some(v) = line.strip_prefix("data:") {
                    data.push_str(v.trim_start());
                }
            }
            if data.is_empty() {
                continue; // a keep-alive comment
            }
            ev.data = serde_json::from_str(&data).expect("event JSON");
            events.push(ev);
        }
    }
    events
}
