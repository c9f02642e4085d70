//! `GET /metrics`: what an operator watches on a rig — runs by state, patterns acquired, device
//! errors by kind, request latencies — in the Prometheus text format (0.0.4), or in OpenMetrics
//! text (1.0.0) when the scraper's `Accept` prefers it (as Prometheus itself sends it).

use axum::extract::{MatchedPath, Request, State};
use axum::middleware::Next;
use axum::response::Response;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::registry::Registry;
use std::time::Instant;

/// Label of the per-state run gauge and counter.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct StateLabel {
    /// The run state (`succeeded`, `failed`, …).
    pub state: String,
}

/// Labels of a device error.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct DeviceErrorLabel {
    /// `dmd`, `pulser`, `detector`, `storage`, `engine`, `interlock`.
    pub device: String,
    /// The error kind (`timeout`, `disconnected`, `protocol`, …).
    pub kind: String,
}

/// Label of a storage failure: the file's name (its last path component, never the run's
/// folder, so the number of series stays bounded).
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct FileLabel {
    /// `histograms.chunks`, `catalogue.sqlite`, `histograms.npy`, ...
    pub file: String,
}

/// Labels of a request latency sample.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RequestLabel {
    /// HTTP method.
    pub method: String,
    /// The route template (`/v1/runs/{id}`), never the raw path, so ids do not explode the
    /// number of series.
    pub route: String,
    /// Status code.
    pub status: String,
}

/// Label of a deleted run.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ReasonLabel {
    /// Why it was deleted: `request` (`DELETE /v1/runs/{id}`) or `retention` (the policy).
    pub reason: String,
}

/// Label of an authentication failure: the status answered (`401` or `403`).
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct AuthStatusLabel {
    /// The status code.
    pub status: String,
}

/// Label of a connection the daemon closed itself.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct CloseReasonLabel {
    /// `evicted` (oldest idle one, to make room at the cap), `idle-timeout`, or `over-capacity`
    /// (the cap and its reserve were full of busy connections).
    pub reason: String,
}

/// The daemon's metrics and the registry they are exposed from.
#[derive(Debug)]
pub struct Metrics {
    registry: Registry,
    /// Runs in the catalogue by state, refreshed at each scrape.
    pub runs: Family<StateLabel, Gauge>,
    /// Runs that ended in this process, by final state.
    pub runs_finished: Family<StateLabel, Counter>,
    /// Histograms stored (durable) by this process.
    pub patterns_acquired: Counter,
    /// Device failures that ended or hit a run.
    pub device_errors: Family<DeviceErrorLabel, Counter>,
    /// Request latency.
    pub request_seconds: Family<RequestLabel, Histogram>,
    /// Safety stops and make-safes performed.
    pub make_safe_total: Counter,
    /// Runs deleted since the daemon started, by reason (`r3dcgi_runs_deleted_total`).
    pub runs_deleted: Family<ReasonLabel, Counter>,
    /// 1 while the daemon is latched unsafe (a make-safe could not confirm the laser disarmed),
    /// else 0.
    pub safety_unsafe: Gauge,
    /// Requests refused 401 or 403, by status.
    pub auth_failures: Family<AuthStatusLabel, Counter>,
    /// Connections open now (TCP and Unix socket).
    pub connections_open: Gauge,
    /// Connections the daemon closed itself, by reason.
    pub connections_closed: Family<CloseReasonLabel, Counter>,
    /// Writes that failed (full disk, I/O error), by file name.
    pub storage_failures: Family<FileLabel, Counter>,
}

fn latency_histogram() -> Histogram {
    // 100 µs to ~6.5 s: in-process answers are sub-millisecond, a stuck device shows in seconds.
    Histogram::new(exponential_buckets(1e-4, 2.0, 17))
}

impl Default for Metrics {
    fn default() -> Self {
        let mut registry = Registry::with_prefix("r3dcgi");
        let runs = Family::<StateLabel, Gauge>::default();
        let runs_finished = Family::<StateLabel, Counter>::default();
        let patterns_acquired = Counter::default();
        let device_errors = Family::<DeviceErrorLabel, Counter>::default();
        let request_seconds = Family::<RequestLabel, Histogram>::new_with_constructor(
            latency_histogram as fn() -> Histogram,
        );
        let make_safe_total = Counter::default();
        let runs_deleted = Family::<ReasonLabel, Counter>::default();
        let safety_unsafe = Gauge::default();
        let storage_failures = Family::<FileLabel, Counter>::default();
        registry.register("runs", "Runs in the catalogue by state", runs.clone());
        registry.register(
            "runs_finished",
            "Runs that ended since the daemon started, by final state",
            runs_finished.clone(),
        );
        registry.register(
            "patterns_acquired",
            "Histograms written to storage since the daemon started",
            patterns_acquired.clone(),
        );
        registry.register(
            "device_errors",
            "Device errors met by runs, by device and kind",
            device_errors.clone(),
        );
        registry.register(
            "http_request_duration_seconds",
            "Latency of HTTP requests by route and status (streams: time to the response head)",
            request_seconds.clone(),
        );
        registry.register(
            "make_safe",
            "Make-safe operations performed (end of run, stops, shutdown)",
            make_safe_total.clone(),
        );
        registry.register(
            "runs_deleted",
            "Runs deleted since the daemon started, by reason (request or retention)",
            runs_deleted.clone(),
        );
        registry.register(
            "safety_unsafe",
            "1 while latched unsafe: a make-safe could not confirm the laser disarmed (cleared by POST /v1/safety/acknowledge)",
            safety_unsafe.clone(),
        );
        let auth_failures = Family::<AuthStatusLabel, Counter>::default();
        registry.register(
            "auth_failures",
            "Requests refused for a missing or invalid token (401) or forbidden (403), by status",
            auth_failures.clone(),
        );
        let connections_open = Gauge::default();
        registry.register(
            "connections_open",
            "Client connections open now (TCP and Unix socket)",
            connections_open.clone(),
        );
        let connections_closed = Family::<CloseReasonLabel, Counter>::default();
        registry.register(
            "connections_closed",
            "Connections the daemon closed itself: evicted at the cap, idle timeout, over capacity",
            connections_closed.clone(),
        );
        // Every series exists from the start at 0, so an alert on its rate sees the first event.
        for status in ["401", "403"] {
            let _ = auth_failures.get_or_create(&AuthStatusLabel {
                status: status.to_owned(),
            });
        }
        for reason in ["evicted", "idle-timeout", "over-capacity"] {
            let _ = connections_closed.get_or_create(&CloseReasonLabel {
                reason: reason.to_owned(),
            });
        }
        registry.register(
            "storage_failures",
            "Writes to the data directory that failed (full disk, I/O error), by file name",
            storage_failures.clone(),
        );
        Self {
            registry,
            auth_failures,
            connections_open,
            connections_closed,
            runs,
            runs_finished,
            patterns_acquired,
            device_errors,
            request_seconds,
            make_safe_total,
            runs_deleted,
            safety_unsafe,
            storage_failures,
        }
    }
}

impl Metrics {
    /// Counts one device error.
    pub fn device_error(&self, device: &str, kind: &str) {
        self.device_errors
            .get_or_create(&DeviceErrorLabel {
                device: device.to_owned(),
                kind: kind.to_owned(),
            })
            .inc();
    }

    /// Counts one deleted run; `reason` is `request` or `retention`.
    pub fn run_deleted(&self, reason: &str) {
        self.runs_deleted
            .get_or_create(&ReasonLabel {
                reason: reason.to_owned(),
            })
            .inc();
    }

    /// Counts one request refused with `status` (401 or 403).
    pub fn auth_failure(&self, status: u16) {
        self.auth_failures
            .get_or_create(&AuthStatusLabel {
                status: status.to_string(),
            })
            .inc();
    }

    /// Counts one connection the daemon closed for `reason`.
    pub fn connection_closed(&self, reason: &str) {
        self.connections_closed
            .get_or_create(&CloseReasonLabel {
                reason: reason.to_owned(),
            })
            .inc();
    }

    /// Counts one failed write to the file at `path` (labelled by its name only).
    pub fn storage_failure(&self, path: &str) {
        let file = std::path::Path::new(path)
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("data-dir")
            .trim_end_matches(".tmp")
            .to_owned();
        self.storage_failures
            .get_or_create(&FileLabel { file })
            .inc();
    }

    /// Sets the per-state gauge from catalogue counts.
    pub fn set_run_counts(&self, counts: &[(String, u64)]) {
        for (state, n) in counts {
            self.runs
                .get_or_create(&StateLabel {
                    state: state.clone(),
                })
                .set(i64::try_from(*n).unwrap_or(i64::MAX));
        }
    }

    /// The OpenMetrics text exposition (what `prometheus-client` writes).
    pub fn encode(&self) -> String {
        let mut out = String::new();
        if prometheus_client::encoding::text::encode(&mut out, &self.registry).is_err() {
            out.clear();
        }
        out
    }

    /// The exposition in `format`.
    pub fn encode_as(&self, format: Exposition) -> String {
        let openmetrics = self.encode();
        match format {
            Exposition::OpenMetrics => openmetrics,
            Exposition::Prometheus => openmetrics_to_prometheus(&openmetrics),
        }
    }
}

/// The two text formats `/metrics` answers in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Exposition {
    /// The Prometheus text format 0.0.4: what `curl`, `promtool check metrics` and older
    /// scrapers read; the default.
    Prometheus,
    /// OpenMetrics text 1.0.0, for a client whose `Accept` prefers it.
    OpenMetrics,
}

/// `Content-Type` of the Prometheus text format.
pub const PROMETHEUS_CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";
/// `Content-Type` of OpenMetrics text.
pub const OPENMETRICS_CONTENT_TYPE: &str =
    "application/openmetrics-text; version=1.0.0; charset=utf-8";

impl Exposition {
    /// The format an `Accept` header asks for: OpenMetrics when it names
    /// `application/openmetrics-text` with a quality above zero and at least that of the
    /// Prometheus text format (`text/plain`, `text/*`); otherwise, and without the header, the
    /// Prometheus text format.
    pub fn for_accept(accept: Option<&str>) -> Self {
        let Some(accept) = accept else {
            return Exposition::Prometheus;
        };
        let mut openmetrics_q: f32 = 0.0;
        let mut text_q: f32 = 0.0;
        for range in accept.split(',') {
            let mut parts = range.split(';');
            let media = parts.next().unwrap_or("").trim().to_ascii_lowercase();
            let q = parts
                .filter_map(|p| p.split_once('='))
                .find(|(k, _)| k.trim().eq_ignore_ascii_case("q"))
                .and_then(|(_, v)| v.trim().parse::<f32>().ok())
                .filter(|q| q.is_finite())
                .unwrap_or(1.0)
                .clamp(0.0, 1.0);
            match media.as_str() {
                "application/openmetrics-text" => openmetrics_q = openmetrics_q.max(q),
                "text/plain" | "text/*" => text_q = text_q.max(q),
                _ => {}
            }
        }
        if openmetrics_q > 0.0 && openmetrics_q >= text_q {
            Exposition::OpenMetrics
        } else {
            Exposition::Prometheus
        }
    }

    /// The `Content-Type` of this format.
    pub fn content_type(self) -> &'static str {
        match self {
            Exposition::Prometheus => PROMETHEUS_CONTENT_TYPE,
            Exposition::OpenMetrics => OPENMETRICS_CONTENT_TYPE,
        }
    }
}

/// Rewrites OpenMetrics text as the Prometheus text format 0.0.4. The samples are the same; the
/// differences are in the metadata: a counter's `# HELP`/`# TYPE` name its samples' full name
/// (`foo_total`, where OpenMetrics names the family `foo`), `unknown` is `untyped`, and there is
/// no `# UNIT` line and no `# EOF` terminator (Prometheus text format, "Text format details" of
/// the exposition-formats documentation; OpenMetrics 1.0 "Counter" and "EOF").
pub fn openmetrics_to_prometheus(openmetrics: &str) -> String {
    let counters: Vec<&str> = openmetrics
        .lines()
        .filter_map(|l| l.strip_prefix("# TYPE "))
        .filter_map(|rest| rest.split_once(' '))
        .filter(|(_, kind)| kind.trim() == "counter")
        .map(|(name, _)| name)
        .collect();
    let mut out = String::with_capacity(openmetrics.len());
    for line in openmetrics.lines() {
        if line == "# EOF" || line.starts_with("# UNIT ") {
            continue;
        }
        let meta = ["# HELP ", "# TYPE "]
            .into_iter()
            .find_map(|p| line.strip_prefix(p).map(|rest| (p, rest)));
        match meta {
            Some((prefix, rest)) => {
                let (name, tail) = rest.split_once(' ').unwrap_or((rest, ""));
                let name = if counters.contains(&name) && !name.ends_with("_total") {
                    format!("{name}_total")
                } else {
                    name.to_owned()
                };
                let tail = if prefix == "# TYPE " && tail == "unknown" {
                    "untyped"
                } else {
                    tail
                };
                out.push_str(prefix);
                out.push_str(&name);
                out.push(' ');
                out.push_str(tail);
            }
            None => out.push_str(line),
        }
        out.push('\n');
    }
    out
}

/// Middleware: records each request's latency under its route template.
pub async fn track(
    State(metrics): State<std::sync::Arc<Metrics>>,
    req: Request,
    next: Next,
) -> Response {
    let started = Instant::now();
    let method = req.method().to_string();
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_owned())
        .unwrap_or_else(|| "unmatched".to_owned());
    let response = next.run(req).await;
    metrics
        .request_seconds
        .get_or_create(&RequestLabel {
            method,
            route,
            status: response.status().as_u16().to_string(),
        })
        .observe(started.elapsed().as_secs_f64());
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accept_picks_the_format() {
        use Exposition::*;
        for (accept, want) in [
            (None, Prometheus),
            (Some("*/*"), Prometheus),
            (Some("text/plain"), Prometheus),
            (Some("application/json"), Prometheus),
            (Some("application/openmetrics-text"), OpenMetrics),
            (Some("application/openmetrics-text;q=0"), Prometheus),
            (Some("text/plain;q=0.9, application/openmetrics-text;q=0.5"), Prometheus),
            // What Prometheus 2.x/3.x sends when it may scrape OpenMetrics.
            (
                Some("application/openmetrics-text;version=1.0.0,application/openmetrics-text;version=0.0.1;q=0.75,text/plain;version=0.0.4;q=0.5,*/*;q=0.1"),
                OpenMetrics,
            ),
            (Some("APPLICATION/OpenMetrics-Text; version=1.0.0"), OpenMetrics),
            (Some("application/openmetrics-text;q=nan"), OpenMetrics),
        ] {
            assert_eq!(Exposition::for_accept(accept), want, "{accept:?}");
        }
    }

    #[test]
    fn prometheus_text_names_counters_in_full_and_has_no_eof() {
        let m = Metrics::default();
        m.make_safe_total.inc();
        m.device_error("pulser", "timeout");
        m.set_run_counts(&[("succeeded".to_owned(), 2)]);
        let open = m.encode_as(Exposition::OpenMetrics);
        assert!(open.contains("# TYPE r3dcgi_make_safe counter\n"), "{open}");
        assert!(open.ends_with("# EOF\n"), "{open}");
        let text = m.encode_as(Exposition::Prometheus);
        assert!(
            text.contains("# TYPE r3dcgi_make_safe_total counter\n"),
            "{text}"
        );
        assert!(text.contains("# HELP r3dcgi_make_safe_total "), "{text}");
        assert!(text.contains("\nr3dcgi_make_safe_total 1\n"), "{text}");
        assert!(
            text.contains("r3dcgi_device_errors_total{device=\"pulser\",kind=\"timeout\"} 1"),
            "{text}"
        );
        assert!(text.contains("# TYPE r3dcgi_runs gauge\n"), "{text}");
        assert!(!text.contains("# EOF"), "{text}");
        // Every sample survives; only metadata lines change.
        let samples = |t: &str| t.lines().filter(|l| !l.starts_with('#')).count();
        assert_eq!(samples(&open), samples(&text));
    }
}
