//! The query of `GET /v1/runs`, read by hand so every wrong query is a problem+json 400 that
//! names the parameter and what it takes (axum's `Query` answers a text/plain 400 that names
//! neither).

use super::problem::ApiError;
use crate::storage::RunState;
use axum::extract::FromRequestParts;
use axum::http::request::Parts;
use utoipa::IntoParams;

/// Runs one `GET /v1/runs` returns when the query does not say.
pub const DEFAULT_LIST_LIMIT: u32 = 100;
/// Most runs one `GET /v1/runs` returns.
pub const MAX_LIST_LIMIT: u32 = 1000;

/// Query of `GET /v1/runs`. Both parameters are optional; an unknown or repeated parameter is
/// refused, as an unknown body field is, so a typo (`?limt=5`) cannot silently fall back to a
/// default.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ListQuery {
    /// Only runs in this state.
    #[param(inline)]
    pub state: Option<RunState>,
    /// At most this many runs, newest first (default 100).
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<u32>,
}

impl ListQuery {
    /// The parameters the query takes, in the order the document lists them.
    pub const PARAMETERS: [&'static str; 2] = ["state", "limit"];

    /// The number of runs to return.
    pub fn limit_or_default(&self) -> usize {
        self.limit.unwrap_or(DEFAULT_LIST_LIMIT) as usize
    }

    /// Reads a raw query string (without the `?`); `None` is no query.
    pub fn parse(raw: Option<&str>) -> Result<Self, ApiError> {
        let pairs: Vec<(String, String)> = match raw {
            None => Vec::new(),
            Some(raw) => form_pairs(raw)?,
        };
        let mut query = ListQuery::default();
        let mut seen: Vec<&str> = Vec::new();
        for (name, value) in &pairs {
            let invalid = |message: String| ApiError::InvalidQuery {
                parameter: name.clone(),
                message,
            };
            if seen.contains(&name.as_str()) {
                return Err(invalid("given more than once".into()));
            }
            match name.as_str() {
                "state" => {
                    let state = RunState::ALL
                        .into_iter()
                        .find(|s| s.as_str() == value)
                        .ok_or_else(|| {
                            invalid(format!(
                                "`{value}` is not a run state; one of {}",
                                RunState::ALL.map(RunState::as_str).join(", ")
                            ))
                        })?;
                    query.state = Some(state);
                }
                "limit" => {
                    let n = value
                        .parse::<u32>()
                        .ok()
                        .filter(|n| (1..=MAX_LIST_LIMIT).contains(n))
                        .ok_or_else(|| {
                            invalid(format!(
                                "`{value}` is not a whole number in 1..={MAX_LIST_LIMIT}"
                            ))
                        })?;
                    query.limit = Some(n);
                }
                _ => {
                    return Err(invalid(format!(
                        "unknown parameter; this endpoint takes {}",
                        Self::PARAMETERS.join(", ")
                    )))
                }
            }
            seen.push(name.as_str());
        }
        Ok(query)
    }
}

/// Splits `a=1&b=2` into decoded pairs (`+` is a space, `%XX` a byte; the result must be UTF-8).
fn form_pairs(raw: &str) -> Result<Vec<(String, String)>, ApiError> {
    let mut pairs = Vec::new();
    for part in raw.split('&').filter(|p| !p.is_empty()) {
        let (name, value) = part.split_once('=').unwrap_or((part, ""));
        let name = percent_decode(name).ok_or_else(|| ApiError::InvalidQuery {
            parameter: name.to_owned(),
            message: "the name is not valid percent-encoded UTF-8".into(),
        })?;
        let value = percent_decode(value).ok_or_else(|| ApiError::InvalidQuery {
            parameter: name.clone(),
            message: "the value is not valid percent-encoded UTF-8".into(),
        })?;
        pairs.push((name, value));
    }
    Ok(pairs)
}

/// Decodes `application/x-www-form-urlencoded` text; `None` for a broken escape or bytes that
/// are not UTF-8.
fn percent_decode(s: &str) -> Option<String> {
    let bytes = s.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while let Some(&b) = bytes.get(i) {
        match b {
            b'+' => out.push(b' '),
            b'%' => {
                let hex = bytes.get(i + 1..i + 3)?;
                let hex = std::str::from_utf8(hex).ok()?;
                out.push(u8::from_str_radix(hex, 16).ok()?);
                i += 2;
            }
            _ => out.push(b),
        }
        i += 1;
    }
    String::from_utf8(out).ok()
}

impl<S: Send + Sync> FromRequestParts<S> for ListQuery {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, _state: &S) -> Result<Self, ApiError> {
        ListQuery::parse(parts.uri.query())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn kind(raw: &str) -> String {
        match ListQuery::parse(Some(raw)) {
            Ok(_) => "ok".into(),
            Err(e) => e.kind().into(),
        }
    }

    #[test]
    fn both_parameters_are_optional_and_read() {
        assert_eq!(ListQuery::parse(None), Ok(ListQuery::default()));
        assert_eq!(ListQuery::parse(Some("")), Ok(ListQuery::default()));
        assert_eq!(
            ListQuery::parse(Some("state=failed&limit=7")),
            Ok(ListQuery {
                state: Some(RunState::Failed),
                limit: Some(7)
            })
        );
        assert_eq!(
            ListQuery::parse(Some("limit=1000")).map(|q| q.limit_or_default()),
            Ok(1000)
        );
        assert_eq!(ListQuery::default().limit_or_default(), 100);
    }

    #[test]
    fn wrong_values_name_the_parameter_and_what_it_takes() {
        for (raw, parameter, says) in [
            ("state=FAILED", "state", "queued, running, succeeded"),
            ("limit=abc", "limit", "1..=1000"),
            ("limit=0", "limit", "1..=1000"),
            ("limit=1001", "limit", "1..=1000"),
            ("limit=-1", "limit", "1..=1000"),
            ("limit=", "limit", "1..=1000"),
            ("limt=5", "limt", "state, limit"),
            ("limit=5&limit=6", "limit", "more than once"),
            ("state=%ff", "state", "UTF-8"),
            ("state=%4", "state", "UTF-8"),
        ] {
            let Err(e) = ListQuery::parse(Some(raw)) else {
                panic!("{raw} was accepted");
            };
            assert_eq!(e.kind(), "invalid-query", "{raw}");
            assert_eq!(e.status().as_u16(), 400, "{raw}");
            let p = e.problem();
            assert!(
                p.detail.contains(&format!("`{parameter}`")),
                "{raw}: {}",
                p.detail
            );
            assert!(p.detail.contains(says), "{raw}: {}", p.detail);
            let errors = p.errors.unwrap_or_default();
            assert_eq!(errors.len(), 1, "{raw}");
            assert_eq!(errors[0].field, parameter, "{raw}");
        }
    }

    #[test]
    fn escapes_decode() {
        assert_eq!(percent_decode("a%20b+c"), Some("a b c".into()));
        assert_eq!(percent_decode("%e2%9c%93"), Some("\u{2713}".into()));
        assert_eq!(percent_decode("%zz"), None);
    }

    proptest! {
        #[test]
        fn any_query_is_read_or_refused_as_invalid_query(raw in ".{0,64}") {
            let k = kind(&raw);
            prop_assert!(k == "ok" || k == "invalid-query", "{raw}: {k}");
        }

        #[test]
        fn every_limit_in_range_is_taken(n in 1u32..=MAX_LIST_LIMIT) {
            let q = ListQuery::parse(Some(&format!("limit={n}")));
            prop_assert_eq!(q.map(|q| q.limit), Ok(Some(n)));
        }
    }
}
