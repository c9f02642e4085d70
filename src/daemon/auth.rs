//! Bearer-token access control, applied to every request before routing so that an
//! unauthenticated client learns nothing about which paths exist.
//!
//! Rules: `GET`/`HEAD` of `/v1/health` is answered whatever the `Authorization` header says, so
//! a liveness probe keeps working across a token rotation; `GET`/`HEAD` of the other public
//! paths ([`PUBLIC_PATHS`]: the API description) need nothing; other reads need a valid token
//! unless `auth.open_reads` is set; every other method (anything that could change state) always
//! needs a valid token. Elsewhere a token that is given but wrong is refused even where none is
//! needed, so a client with a revoked token finds out.
//!
//! Every 401 and 403 is counted (`r3dcgi_auth_failures_total{status}`) and logged at warn, at most
//! one line per [`AUTH_LOG_INTERVAL`] with the number of refusals not logged since the previous
//! line, so a client hammering the API with bad tokens cannot flood the journal.

use super::problem::ApiError;
use super::AppState;
use crate::daemon::config::Token;
use axum::extract::{Request, State};
use axum::http::{header, Method};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Shortest time between two log lines about refused requests.
pub const AUTH_LOG_INTERVAL: Duration = Duration::from_secs(1);

/// The liveness path: answered without looking at credentials (see the module rules).
pub const HEALTH_PATH: &str = "/v1/health";

/// The rate limit of the refused-request log: when the last line was written and how many
/// refusals were left out since.
#[derive(Debug, Default)]
pub struct FailureLog {
    window: Mutex<LogWindow>,
}

#[derive(Debug, Default)]
struct LogWindow {
    last_line: Option<Instant>,
    suppressed: u64,
}

impl FailureLog {
    /// Logs one refusal at warn unless a line was written less than [`AUTH_LOG_INTERVAL`] ago;
    /// then it is only counted, and the next line says how many were left out. Whether a line
    /// was written.
    pub fn record(&self, status: u16, method: &Method, path: &str, peer: &str) -> bool {
        let now = Instant::now();
        let suppressed = {
            let mut w = match self.window.lock() {
                Ok(w) => w,
                Err(p) => p.into_inner(),
            };
            if w.last_line
                .is_some_and(|t| now.duration_since(t) < AUTH_LOG_INTERVAL)
            {
                w.suppressed += 1;
                return false;
            }
            w.last_line = Some(now);
            std::mem::take(&mut w.suppressed)
        };
        tracing::warn!(
            status,
            %method,
            path = ?path,
            peer,
            suppressed,
            "request refused: missing, invalid or insufficient credentials ({suppressed} more refused since the previous line)"
        );
        true
    }
}

/// Paths any client may read without a token: probes and tooling need them before they hold one.
pub const PUBLIC_PATHS: &[&str] = &["/v1/health", "/v1/openapi.json"];

/// Compares two byte strings in time that depends only on their lengths, not on where they
/// differ, so a network attacker cannot find a token byte by byte.
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let mut diff = a.len() ^ b.len();
    for i in 0..a.len().max(b.len()) {
        let x = a.get(i).copied().unwrap_or(0);
        let y = b.get(i).copied().unwrap_or(0);
        diff |= usize::from(x ^ y);
    }
    std::hint::black_box(diff) == 0
}

/// Whether `presented` equals any of `tokens`; every token is compared (no early exit), so the
/// time does not reveal which one matched.
pub fn token_matches(tokens: &[Token], presented: &[u8]) -> bool {
    tokens.iter().fold(false, |found, t| {
        found | constant_time_eq(t.as_bytes(), presented)
    })
}

/// The token of an `Authorization: Bearer <token>` header (scheme case-insensitive, RFC 6750).
/// `Err` when a header is present but is not a bearer credential.
fn bearer(req: &Request) -> Result<Option<&[u8]>, ApiError> {
    let Some(value) = req.headers().get(header::AUTHORIZATION) else {
        return Ok(None);
    };
    let bytes = value.as_bytes();
    let (scheme, rest) = match bytes.iter().position(|&b| b == b' ') {
        Some(i) => (&bytes[..i], &bytes[i + 1..]),
        None => return Err(ApiError::InvalidToken),
    };
    if !scheme.eq_ignore_ascii_case(b"bearer") {
        return Err(ApiError::InvalidToken);
    }
    let token = rest.trim_ascii();
    if token.is_empty() {
        return Err(ApiError::InvalidToken);
    }
    Ok(Some(token))
}

fn is_read(method: &Method) -> bool {
    method == Method::GET || method == Method::HEAD
}

/// Middleware enforcing the rules of this module, counting and logging what it (or a handler
/// behind it) refuses with 401 or 403.
pub async fn require_auth(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let method = req.method().clone();
    let path = req.uri().path().to_owned();
    let peer = req
        .extensions()
        .get::<super::conn::Peer>()
        .map_or_else(|| "unknown".to_owned(), |p| p.0.clone());
    let response = check(&state, req, next).await;
    let status = response.status().as_u16();
    if status == 401 || status == 403 {
        state.metrics().auth_failure(status);
        state.auth_log().record(status, &method, &path, &peer);
    }
    response
}

async fn check(state: &AppState, req: Request, next: Next) -> Response {
    let config = state.config();
    if is_read(req.method()) && req.uri().path() == HEALTH_PATH {
        return next.run(req).await;
    }
    let presented = match bearer(&req) {
        Ok(p) => p,
        Err(e) => return e.into_response(),
    };
    if let Some(token) = presented {
        if !token_matches(&config.auth.tokens, token) {
            return ApiError::InvalidToken.into_response();
        }
        return next.run(req).await;
    }
    let read = is_read(req.method());
    let public = read && PUBLIC_PATHS.contains(&req.uri().path());
    if public || (read && config.auth.open_reads) {
        return next.run(req).await;
    }
    ApiError::MissingToken.into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_time_eq_is_equality() {
        assert!(constant_time_eq(b"abc", b"abc"));
        assert!(!constant_time_eq(b"abc", b"abd"));
        assert!(!constant_time_eq(b"abc", b"abcd"));
        assert!(!constant_time_eq(b"", b"a"));
        assert!(constant_time_eq(b"", b""));
    }

    #[test]
    fn token_matches_any() {
        let tokens = vec![
            Token::new("first-token-aaaaaaaa"),
            Token::new("second-token-bbbbbbb"),
        ];
        assert!(token_matches(&tokens, b"second-token-bbbbbbb"));
        assert!(!token_matches(&tokens, b"third"));
        assert!(!token_matches(&[], b"anything"));
    }

    #[test]
    fn the_refusal_log_writes_at_most_one_line_per_interval() {
        let log = FailureLog::default();
        assert!(log.record(401, &Method::GET, "/v1/runs", "127.0.0.1:1"));
        for _ in 0..100 {
            assert!(!log.record(401, &Method::GET, "/v1/runs", "127.0.0.1:1"));
        }
        let w = log.window.lock().expect("lock");
        assert_eq!(w.suppressed, 100);
    }
}
