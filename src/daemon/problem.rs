//! RFC 9457 problem details: every error the daemon answers is one `application/problem+json`
//! object, so clients branch on a stable `type` instead of parsing prose.
//!
//! Problem types are URNs of the form `urn:r3dcgi:problem:<name>` (for example
//! `urn:r3dcgi:problem:unauthorized`). A URN, rather than an `https://` address, because there is
//! no documentation site to dereference and RFC 9457 §3.1.1 allows non-resolvable type URIs; the
//! `<name>` part is [`ApiError::kind`] and never changes once released. `title` is the same for
//! every occurrence of a type; `detail` explains this occurrence.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// The media type of every error body (RFC 9457 §3).
pub const PROBLEM_CONTENT_TYPE: &str = "application/problem+json";

/// Prefix of every problem `type`; the suffix is the error's [`ApiError::kind`].
pub const PROBLEM_TYPE_PREFIX: &str = "urn:r3dcgi:problem:";

/// The body of an error response, as RFC 9457 defines it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct Problem {
    /// Stable identifier of the problem class, `urn:r3dcgi:problem:<name>`.
    #[serde(rename = "type")]
    pub problem_type: String,
    /// Short summary, the same for every occurrence of the type.
    pub title: String,
    /// HTTP status code, repeated so the body stands on its own in logs.
    pub status: u16,
    /// What went wrong this time, in words an operator can act on.
    pub detail: String,
    /// The request path the problem is about, when it helps.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub instance: Option<String>,
}

/// Everything a request can fail with; each variant maps to one status and one problem type.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ApiError {
    /// No `Authorization: Bearer` header where one is required.
    #[error("this request needs `Authorization: Bearer <token>`")]
    MissingToken,
    /// A bearer token was given but matches none of the configured ones.
    #[error("the bearer token is not valid")]
    InvalidToken,
    /// No route has this path.
    #[error("no resource at `{path}`")]
    NotFound {
        /// The request path.
        path: String,
    },
    /// The path exists but not with this method.
    #[error("`{method}` is not allowed on `{path}`")]
    MethodNotAllowed {
        /// The request method.
        method: String,
        /// The request path.
        path: String,
    },
    /// The request body is larger than the configured limit.
    #[error("the request body is larger than {limit} bytes")]
    PayloadTooLarge {
        /// The limit, bytes.
        limit: usize,
    },
    /// A bug or an unexpected failure; the detail shown to clients is generic.
    #[error("internal error")]
    Internal {
        /// What happened, for the log only.
        message: String,
    },
}

impl ApiError {
    /// Stable, machine-readable name; also the suffix of the problem `type`.
    pub fn kind(&self) -> &'static str {
        match self {
            ApiError::MissingToken | ApiError::InvalidToken => "unauthorized",
            ApiError::NotFound { .. } => "not-found",
            ApiError::MethodNotAllowed { .. } => "method-not-allowed",
            ApiError::PayloadTooLarge { .. } => "payload-too-large",
            ApiError::Internal { .. } => "internal",
        }
    }

    /// The HTTP status this error is answered with.
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::MissingToken | ApiError::InvalidToken => StatusCode::UNAUTHORIZED,
            ApiError::NotFound { .. } => StatusCode::NOT_FOUND,
            ApiError::MethodNotAllowed { .. } => StatusCode::METHOD_NOT_ALLOWED,
            ApiError::PayloadTooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::Internal { .. } => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// The fixed title of the problem type.
    pub fn title(&self) -> &'static str {
        match self {
            ApiError::MissingToken | ApiError::InvalidToken => "Unauthorized",
            ApiError::NotFound { .. } => "Not found",
            ApiError::MethodNotAllowed { .. } => "Method not allowed",
            ApiError::PayloadTooLarge { .. } => "Payload too large",
            ApiError::Internal { .. } => "Internal error",
        }
    }

    /// The problem body; internal details stay out of it (they go to the log).
    pub fn problem(&self) -> Problem {
        let instance = match self {
            ApiError::NotFound { path } | ApiError::MethodNotAllowed { path, .. } => {
                Some(path.clone())
            }
            _ => None,
        };
        Problem {
            problem_type: format!("{PROBLEM_TYPE_PREFIX}{}", self.kind()),
            title: self.title().to_owned(),
            status: self.status().as_u16(),
            detail: self.to_string(),
            instance,
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if let ApiError::Internal { message } = &self {
            tracing::error!(kind = self.kind(), "{message}");
        }
        let body = serde_json::to_vec(&self.problem()).unwrap_or_default();
        let mut response = (self.status(), body).into_response();
        let headers = response.headers_mut();
        headers.insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static(PROBLEM_CONTENT_TYPE),
        );
        // RFC 6750 §3: a challenge on every 401; `invalid_token` tells a client its token (not
        // its request) is what to fix.
        match self {
            ApiError::MissingToken => {
                headers.insert(
                    header::WWW_AUTHENTICATE,
                    HeaderValue::from_static("Bearer realm=\"r3dcgi\""),
                );
            }
            ApiError::InvalidToken => {
                headers.insert(
                    header::WWW_AUTHENTICATE,
                    HeaderValue::from_static("Bearer realm=\"r3dcgi\", error=\"invalid_token\""),
                );
            }
            _ => {}
        }
        response
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn problem_type_is_the_kind_under_the_urn_prefix() {
        let p = ApiError::NotFound { path: "/x".into() }.problem();
        assert_eq!(p.problem_type, "urn:r3dcgi:problem:not-found");
        assert_eq!(p.status, 404);
        assert_eq!(p.instance.as_deref(), Some("/x"));
    }

    #[test]
    fn internal_detail_is_masked() {
        let p = ApiError::Internal {
            message: "secret path /etc/x".into(),
        }
        .problem();
        assert!(!p.detail.contains("secret"));
    }
}
