//! Bearer-token access control, applied to every request before routing so that an
//! unauthenticated client learns nothing about which paths exist.
//!
//! Rules: `GET`/`HEAD` of the public paths ([`PUBLIC_PATHS`]: liveness and the API description)
//! need nothing; other reads need a valid token unless `auth.open_reads` is set; every other
//! method (anything that could change state) always needs a valid token. A token that is given
//! but wrong is refused even where none is needed, so a client with a revoked token finds out.

use super::problem::ApiError;
use super::AppState;
use crate::daemon::config::Token;
use axum::extract::{Request, State};
use axum::http::{header, Method};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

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

/// Middleware enforcing the rules of this module.
pub async fn require_auth(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let config = state.config();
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
}
