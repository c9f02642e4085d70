//! The OpenAPI document against the code it describes: the request schemas against the typed
//! requests the handlers deserialise and the checks they run (fields, required fields, enums,
//! every numeric bound), the router's routes and methods against the document's, and the
//! answers (query problems, media types of files and metrics) against what the document says.

mod common;

use axum::body::Body;
use axum::http::{header, Method, Request, StatusCode};
use common::daemon::{config, problem, Daemon, TOKEN};
use http_body_util::BodyExt;
use r3dcgi::daemon::calibrations_api::{self, CalibrationRequest};
use r3dcgi::daemon::query::ListQuery;
use r3dcgi::daemon::runs_api::ResultFile;
use r3dcgi::daemon::{self, router, AppState, Config};
use r3dcgi::imaging::layout::{LayoutSpec, MAX_RINGS_OR_SECTORS};
use r3dcgi::run::{RunLimits, RunRequest};
use r3dcgi_drivers::{BinSettings, DMD_ROWS};
use serde_json::{json, Map, Value};
use std::collections::BTreeSet;
use std::time::Duration;
use tower::ServiceExt;

fn document() -> Value {
    daemon::api::openapi_document()
}

/// A schema of the document, following one `$ref`.
fn schema<'a>(doc: &'a Value, name: &str) -> &'a Value {
    let s = &doc["components"]["schemas"][name];
    assert!(s.is_object(), "no schema {name}");
    s
}

fn resolve<'a>(doc: &'a Value, s: &'a Value) -> &'a Value {
    match s["$ref"].as_str() {
        Some(r) => {
            let name = r.rsplit('/').next().expect("ref name");
            schema(doc, name)
        }
        None => s,
    }
}

fn properties(s: &Value) -> BTreeSet<String> {
    s["properties"]
        .as_object()
        .expect("properties")
        .keys()
        .cloned()
        .collect()
}

fn required(s: &Value) -> BTreeSet<String> {
    s["required"]
        .as_array()
        .map(|r| {
            r.iter()
                .map(|v| v.as_str().expect("name").to_owned())
                .collect()
        })
        .unwrap_or_default()
}

/// The fields serde accepts for `T`, read from its refusal of an unknown one (`unknown field
/// `x`, expected one of `a`, `b``): the type's own word, not a list kept by hand.
fn serde_fields<T: serde::de::DeserializeOwned + std::fmt::Debug>(
    mut body: Value,
) -> BTreeSet<String> {
    body.as_object_mut()
        .expect("object")
        .insert("zz_not_a_field".into(), json!(1));
    let err = serde_json::from_value::<T>(body)
        .expect_err("an unknown field is refused")
        .to_string();
    let list = err
        .split_once("expected one of ")
        .or_else(|| err.split_once("expected "))
        .map(|(_, l)| l)
        .unwrap_or_else(|| panic!("serde's message lists no fields: {err}"));
    list.split('`')
        .skip(1)
        .step_by(2)
        .map(str::to_owned)
        .collect()
}

fn cartesian() -> Value {
    json!({"kind": "cartesian", "cols": 8, "rows": 8})
}

#[test]
fn request_schemas_list_exactly_the_fields_the_typed_requests_take() {
    let doc = document();
    let run = schema(&doc, "RunRequest");
    assert_eq!(
        properties(run),
        serde_fields::<RunRequest>(json!({"layout": cartesian()}))
    );
    let calibration = schema(&doc, "CalibrationRequest");
    assert_eq!(
        properties(calibration),
        serde_fields::<CalibrationRequest>(json!({"layout": cartesian()}))
    );
    for s in [run, calibration] {
        assert_eq!(s["additionalProperties"], false, "{s}");
        assert_eq!(required(s), BTreeSet::from(["layout".to_owned()]));
        // Only `layout` is required: a body of it alone is a whole request, and one without
        // it is not.
        assert!(resolve(&doc, &s["properties"]["layout"])["oneOf"].is_array());
    }
    assert!(serde_json::from_value::<RunRequest>(json!({"layout": cartesian()})).is_ok());
    assert!(serde_json::from_value::<RunRequest>(json!({"seed": 1})).is_err());
    assert!(serde_json::from_value::<CalibrationRequest>(json!({"layout": cartesian()})).is_ok());

    // `layout` is a oneOf of its kinds, each closed, each naming exactly the variant's fields.
    let kinds = schema(&doc, "LayoutSpec")["oneOf"]
        .as_array()
        .expect("oneOf");
    let mut names = BTreeSet::new();
    for k in kinds {
        assert_eq!(k["additionalProperties"], false, "{k}");
        let kind = k["properties"]["kind"]["enum"][0]
            .as_str()
            .expect("kind")
            .to_owned();
        assert!(required(k).contains("kind"));
        let minimal: Map<String, Value> = required(k)
            .into_iter()
            .map(|f| {
                let v = if f == "kind" { json!(kind) } else { json!(8) };
                (f, v)
            })
            .collect();
        let minimal = Value::Object(minimal);
        let spec: LayoutSpec = serde_json::from_value(minimal.clone())
            .unwrap_or_else(|e| panic!("{minimal} (the required fields of {kind}): {e}"));
        match (&spec, kind.as_str()) {
            (LayoutSpec::Retina { .. }, "retina") | (LayoutSpec::Cartesian { .. }, "cartesian") => {
            }
            _ => panic!("{minimal} read as {spec:?}"),
        }
        let mut fields = serde_fields::<LayoutSpec>(minimal);
        fields.insert("kind".into());
        assert_eq!(properties(k), fields, "{kind}");
        names.insert(kind);
    }
    assert_eq!(names, BTreeSet::from(["cartesian".into(), "retina".into()]));
}

#[test]
fn enums_of_the_document_are_the_values_serde_takes() {
    let doc = document();
    let run = schema(&doc, "RunRequest");
    for field in ["patterns", "method"] {
        let values = resolve(&doc, &run["properties"][field])["enum"]
            .as_array()
            .expect("enum")
            .clone();
        assert!(values.len() >= 2, "{field}");
        for v in &values {
            let body = json!({"layout": cartesian(), field: v});
            assert!(
                serde_json::from_value::<RunRequest>(body.clone()).is_ok(),
                "{body}"
            );
        }
        let body = json!({"layout": cartesian(), field: "not-one-of-them"});
        let err = serde_json::from_value::<RunRequest>(body)
            .expect_err("an unknown name is refused")
            .to_string();
        // serde's own list of variants is the document's.
        let listed: BTreeSet<String> = err
            .split_once("expected one of ")
            .map(|(_, l)| l.split('`').skip(1).step_by(2).map(str::to_owned).collect())
            .unwrap_or_default();
        let documented: BTreeSet<String> = values
            .iter()
            .map(|v| v.as_str().expect("name").to_owned())
            .collect();
        assert_eq!(listed, documented, "{field}");
    }
    // The result files and run states the document lists are the ones the code serves.
    let files: Vec<Value> = schema(&doc, "ResultFile")["enum"]
        .as_array()
        .expect("enum")
        .clone();
    let names: Vec<Value> = ResultFile::ALL.iter().map(|f| json!(f.name())).collect();
    assert_eq!(files, names);
    let list = &doc["paths"]["/v1/runs"]["get"]["parameters"];
    let states = list
        .as_array()
        .expect("parameters")
        .iter()
        .find(|p| p["name"] == "state")
        .expect("state")["schema"]["enum"]
        .clone();
    let all: Vec<Value> = r3dcgi::storage::RunState::ALL
        .iter()
        .map(|s| json!(s.as_str()))
        .collect();
    assert_eq!(states, json!(all));
}

/// Whether the run request `body` passes every check that needs no rig: deserialisation, the
/// value checks against the built-in limits, the layout, the pattern count.
fn run_request_passes(body: &Value) -> Result<(), String> {
    let parsed = RunRequest::from_json(body);
    if !parsed.errors.is_empty() {
        return Err(format!("{:?}", parsed.errors));
    }
    let req = parsed.request;
    let errors = req.check_values(&RunLimits::default(), &[]);
    if !errors.is_empty() {
        return Err(format!("{errors:?}"));
    }
    let layout = req
        .build_layout(&RunLimits::default())
        .map_err(|e| format!("{e:?}"))?;
    req.pattern_count(layout.len())
        .map_err(|e| format!("{e:?}"))?;
    Ok(())
}

fn calibration_request_passes(body: &Value) -> Result<(), String> {
    let req = calibrations_api::parse_request(body).map_err(|e| format!("{e:?}"))?;
    calibrations_api::check_request(&Config::default(), req)
        .map(|_| ())
        .map_err(|e| format!("{e:?}"))
}

/// The numeric bounds of a property schema: (keyword, value).
fn bounds(s: &Value) -> Vec<(&'static str, f64)> {
    ["minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum"]
        .into_iter()
        .filter_map(|k| s[k].as_f64().map(|v| (k, v)))
        .collect()
}

fn is_integer(s: &Value) -> bool {
    match &s["type"] {
        Value::String(t) => t == "integer",
        Value::Array(ts) => ts.iter().any(|t| t == "integer"),
        _ => false,
    }
}

/// A value just past `bound` on the side the keyword excludes.
fn beyond(keyword: &str, bound: f64, integer: bool) -> f64 {
    let step = if integer {
        1.0
    } else {
        bound.abs().max(1.0) * 1e-6
    };
    match keyword {
        "minimum" => bound - step,
        "maximum" => bound + step,
        // The bound itself is outside.
        _ => bound,
    }
}

fn number(v: f64, integer: bool) -> Value {
    if integer {
        json!(v as i64)
    } else {
        json!(v)
    }
}

/// For each numeric property of `props` with bounds: a value beyond a bound is refused, and a
/// value on an inclusive bound is taken unless `relational` names the property (its bound is
/// reached only together with other fields, so the test checks the refusal side only).
fn check_bounds(
    props: &Map<String, Value>,
    place: &dyn Fn(&str, Value) -> Value,
    passes: &dyn Fn(&Value) -> Result<(), String>,
    relational: &[&str],
) -> usize {
    let mut checked = 0;
    for (name, s) in props {
        let integer = is_integer(s);
        for (keyword, bound) in bounds(s) {
            let outside = place(name, number(beyond(keyword, bound, integer), integer));
            assert!(
                passes(&outside).is_err(),
                "{name}: {keyword} {bound} in the document, but {outside} is taken"
            );
            checked += 1;
            if keyword.starts_with("exclusive") || relational.contains(&name.as_str()) {
                continue;
            }
            let on = place(name, number(bound, integer));
            if let Err(e) = passes(&on) {
                panic!("{name}: {keyword} {bound} in the document, but {on} is refused: {e}");
            }
        }
    }
    checked
}

#[test]
fn every_numeric_bound_of_the_document_is_the_one_the_server_checks() {
    let doc = document();
    let run = schema(&doc, "RunRequest")["properties"]
        .as_object()
        .expect("properties");
    // One cell: the pattern count is the sampling ratio itself, so its bound is reached alone.
    let base = json!({"layout": {"kind": "cartesian", "cols": 1, "rows": 1}});
    let place_top = |body: &Value| {
        let body = body.clone();
        move |name: &str, v: Value| {
            let mut b = body.clone();
            b[name] = v;
            b
        }
    };
    // A burst must fit the driver's wait (pulses / rate at most an hour), so the count's own
    // maximum is reached only together with a fast enough rate.
    let n = check_bounds(
        run,
        &place_top(&base),
        &run_request_passes,
        &["pulses_per_pattern"],
    );
    assert!(n >= 12, "only {n} bounds checked");

    // Each layout kind's own fields, in a layout that is otherwise valid.
    let kinds = schema(&doc, "LayoutSpec")["oneOf"]
        .as_array()
        .expect("oneOf");
    let retina = json!({"kind": "retina", "rings": 8, "sectors": 40, "max_radius_mm": 25});
    for k in kinds {
        let kind = k["properties"]["kind"]["enum"][0].as_str().expect("kind");
        let layout = if kind == "retina" {
            retina.clone()
        } else {
            cartesian()
        };
        let place = |name: &str, v: Value| {
            let mut l = layout.clone();
            l[name] = v;
            json!({"layout": l})
        };
        // A retina layout takes three of its four sizes: its bounds are reached with the
        // others moved as well, and its other fields depend on the field's size.
        let n = check_bounds(
            k["properties"].as_object().expect("properties"),
            &place,
            &run_request_passes,
            &[
                "rings",
                "sectors",
                "max_radius_mm",
                "fovea_radius_mm",
                "fovea_pitch_mm",
                "mm_per_mirror",
                "cols",
                "rows",
            ],
        );
        assert!(n >= 4, "{kind}: only {n} bounds checked");
    }
    // A grid as wide as the DMD is tall, one mirror per cell, is the largest that fits: the
    // document's maximum (48 mm at 0.125 mm per mirror is exactly 384 mirrors either way).
    let cols = &kinds
        .iter()
        .find(|k| k["properties"]["kind"]["enum"][0] == "cartesian")
        .expect("cartesian")["properties"]["cols"];
    assert_eq!(cols["maximum"], json!(DMD_ROWS));
    let widest = |cols: usize| {
        json!({"layout": {"kind": "cartesian", "cols": cols, "rows": 1,
                          "max_radius_mm": 48.0, "mm_per_mirror": 0.125}})
    };
    run_request_passes(&widest(DMD_ROWS)).expect("the widest grid");
    assert!(run_request_passes(&widest(DMD_ROWS + 1)).is_err());
    let rings = &kinds
        .iter()
        .find(|k| k["properties"]["kind"]["enum"][0] == "retina")
        .expect("retina")["properties"]["rings"];
    assert_eq!(rings["maximum"], json!(MAX_RINGS_OR_SECTORS));
    assert_eq!(run["bins"]["maximum"], json!(BinSettings::MAX_BINS), "bins");
    assert_eq!(
        run["repetition_rate_hz"]["maximum"].as_f64(),
        Some(r3dcgi::run::MAX_REPETITION_RATE_HZ)
    );
    assert_eq!(
        run["sampling_ratio"]["maximum"].as_f64(),
        Some(r3dcgi::run::MAX_PATTERNS as f64)
    );

    // The calibration request: its bins and offset meet the panel's round trip (the panel must
    // be inside the histogram window), and the daemon's config limits pulses and rate below
    // the built-in maximum, so those are checked on the refusing side only.
    let cal = schema(&doc, "CalibrationRequest")["properties"]
        .as_object()
        .expect("properties");
    let n = check_bounds(
        cal,
        &place_top(&base),
        &calibration_request_passes,
        &[
            "bins",
            "offset_ns",
            "distance_m",
            "bin_width_ps",
            "pulses_per_pattern",
            "repetition_rate_hz",
        ],
    );
    assert!(n >= 10, "only {n} calibration bounds checked");
    // Found by schemathesis: a ratio without an upper bound in the document is refused by the
    // pattern count, never an overflow.
    assert!(
        calibration_request_passes(&json!({"layout": cartesian(), "sampling_ratio": 1e285}))
            .is_err()
    );
    assert_eq!(
        cal["dark_frames"]["maximum"],
        json!(calibrations_api::MAX_DARK_FRAMES)
    );
}

/// Every leaf of an instrument schema: (dotted path, schema).
fn leaves(s: &Value, path: &str, out: &mut Vec<(String, Value)>) {
    match s["properties"].as_object() {
        Some(props) => {
            for (k, v) in props {
                let p = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                leaves(v, &p, out);
            }
        }
        None => out.push((path.to_owned(), s.clone())),
    }
}

/// `v` with every number as a float, so `0` and `0.0` compare equal.
fn numbers_as_f64(v: &Value) -> Value {
    match v {
        Value::Number(n) => json!(n.as_f64()),
        Value::Array(a) => Value::Array(a.iter().map(numbers_as_f64).collect()),
        Value::Object(o) => Value::Object(
            o.iter()
                .map(|(k, v)| (k.clone(), numbers_as_f64(v)))
                .collect(),
        ),
        other => other.clone(),
    }
}

fn nest(path: &str, v: Value) -> Value {
    path.rsplit('.').fold(v, |inner, key| json!({ key: inner }))
}

#[test]
fn the_true_instrument_schema_is_the_instrument_parser() {
    let doc = document();
    let s = &schema(&doc, "RunRequest")["properties"]["true_instrument"];
    let mut expected = r3dcgi_instrument::json_schema();
    expected["type"] = json!(["object", "null"]);
    assert_eq!(numbers_as_f64(s), numbers_as_f64(&expected));
    assert_eq!(
        numbers_as_f64(&schema(&doc, "CalibrationRequest")["properties"]["true_instrument"]),
        numbers_as_f64(&expected)
    );
    let parses = |v: &Value| {
        r3dcgi_instrument::Instrument::from_json_value(v)
            .map(|_| ())
            .map_err(|e| e.to_string())
    };
    assert!(parses(&json!({})).is_ok());
    let mut all = Vec::new();
    leaves(s, "", &mut all);
    assert!(all.len() >= 10, "{all:?}");
    for (path, leaf) in &all {
        if leaf["type"] == "array" {
            let item = &leaf["items"];
            let n = leaf["minItems"].as_u64().expect("minItems") as usize;
            let at = |v: f64| nest(path, json!(vec![v; n]));
            for (keyword, bound) in bounds(item) {
                assert!(
                    parses(&at(beyond(keyword, bound, false))).is_err(),
                    "{path}"
                );
                assert!(parses(&at(bound)).is_ok(), "{path} at {bound}");
            }
            assert!(
                parses(&nest(path, json!(vec![0.0; n + 1]))).is_err(),
                "{path}"
            );
            continue;
        }
        let integer = is_integer(leaf);
        for (keyword, bound) in bounds(leaf) {
            let outside = nest(path, number(beyond(keyword, bound, integer), integer));
            assert!(parses(&outside).is_err(), "{outside} is taken");
            if !keyword.starts_with("exclusive") {
                let on = nest(path, number(bound, integer));
                assert!(parses(&on).is_ok(), "{on} is refused");
            }
        }
    }
    // Each section is closed, as its schema says.
    for section in ["laser", "receiver", "detector"] {
        assert_eq!(s["properties"][section]["additionalProperties"], false);
        assert!(parses(&json!({ section: {"zz": 1} })).is_err(), "{section}");
    }
    assert!(parses(&json!({"zz": 1})).is_err());
}

/// The routes of `router()`, read from its source: (path, methods).
fn routed() -> BTreeSet<(String, String)> {
    let src = include_str!("../src/daemon/api.rs");
    let body = src.split_once("pub fn router(").expect("router()").1;
    let mut out = BTreeSet::new();
    let mut rest = body;
    while let Some(i) = rest.find(".route(") {
        rest = &rest[i + ".route(".len()..];
        let mut depth = 1;
        let end = rest
            .char_indices()
            .find(|&(_, c)| {
                match c {
                    '(' => depth += 1,
                    ')' => depth -= 1,
                    _ => {}
                }
                depth == 0
            })
            .map(|(j, _)| j)
            .expect("closing parenthesis");
        let call = &rest[..end];
        let path = call.split('"').nth(1).expect("a path literal").to_owned();
        for method in ["get", "post", "put", "delete", "patch"] {
            let needle = format!("{method}(");
            let found = call.match_indices(&needle).any(|(j, _)| {
                j == 0
                    || !call.as_bytes()[j - 1].is_ascii_alphanumeric()
                        && call.as_bytes()[j - 1] != b'_'
            });
            if found {
                out.insert((path.clone(), method.to_owned()));
            }
        }
        rest = &rest[end..];
    }
    out
}

fn documented(doc: &Value) -> BTreeSet<(String, String)> {
    let mut out = BTreeSet::new();
    for (path, ops) in doc["paths"].as_object().expect("paths") {
        for method in ops.as_object().expect("operations").keys() {
            if ["get", "post", "put", "delete", "patch"].contains(&method.as_str()) {
                out.insert((path.clone(), method.clone()));
            }
        }
    }
    out
}

fn request(method: Method, path: &str) -> Request<Body> {
    Request::builder()
        .method(method)
        .uri(path)
        .header(header::AUTHORIZATION, format!("Bearer {TOKEN}"))
        .header(header::CONTENT_TYPE, "application/json")
        .body(Body::from("{}"))
        .expect("request")
}

async fn answer(
    state: &AppState,
    req: Request<Body>,
) -> (StatusCode, axum::http::HeaderMap, Vec<u8>) {
    let resp = tokio::time::timeout(Duration::from_secs(60), router(state.clone()).oneshot(req))
        .await
        .expect("in time")
        .expect("infallible");
    let status = resp.status();
    let headers = resp.headers().clone();
    let body = resp
        .into_body()
        .collect()
        .await
        .expect("body")
        .to_bytes()
        .to_vec();
    (status, headers, body)
}

#[tokio::test]
async fn every_route_is_documented_with_exactly_the_methods_it_answers() {
    let doc = document();
    let routes = routed();
    assert!(routes.len() >= 19, "{routes:?}");
    assert_eq!(documented(&doc), routes);

    // And by behaviour: every other method on a documented path is a 405 problem whose
    // `Allow` names the documented ones.
    let dir = tempfile::tempdir().expect("tempdir");
    let state = AppState::open(config(dir.path())).expect("state");
    let paths: BTreeSet<&String> = routes.iter().map(|(p, _)| p).collect();
    for path in paths {
        let concrete = path
            .replace("{id}", "r-20260101T000000Z-000000")
            .replace("{file}", "summary.json")
            .replace("{slice}/logpolar.npy", "0/logpolar.npy")
            .replace("{slice}", "0.png");
        let allowed: BTreeSet<String> = routes
            .iter()
            .filter(|(p, _)| p == path)
            .map(|(_, m)| m.to_uppercase())
            .collect();
        for method in [
            Method::GET,
            Method::POST,
            Method::PUT,
            Method::DELETE,
            Method::PATCH,
        ] {
            if allowed.contains(method.as_str()) {
                continue;
            }
            let (status, headers, body) = answer(&state, request(method.clone(), &concrete)).await;
            assert_eq!(
                status,
                StatusCode::METHOD_NOT_ALLOWED,
                "{method} {concrete}"
            );
            let p: Value = serde_json::from_slice(&body).expect("problem");
            assert_eq!(p["type"], "urn:r3dcgi:problem:method-not-allowed");
            let allow: BTreeSet<String> = headers
                .get(header::ALLOW)
                .and_then(|v| v.to_str().ok())
                .unwrap_or("")
                .split(',')
                .map(|m| m.trim().to_owned())
                .filter(|m| !m.is_empty() && m != "HEAD")
                .collect();
            assert_eq!(allow, allowed, "Allow of {method} {concrete}");
        }
    }
}

#[test]
fn every_operation_documents_400_and_401_with_problem_json_where_they_can_happen() {
    let doc = document();
    for (path, ops) in doc["paths"].as_object().expect("paths") {
        for (method, op) in ops.as_object().expect("operations") {
            let responses = op["responses"].as_object().expect("responses");
            let public = op["security"]
                .as_array()
                .is_some_and(|s| s.iter().all(|r| r.as_object().is_some_and(Map::is_empty)));
            let takes_input = op["parameters"].as_array().is_some_and(|p| !p.is_empty())
                || op.get("requestBody").is_some();
            let mut expect = Vec::new();
            if !public || path == "/v1/openapi.json" {
                expect.push("401");
            }
            if takes_input {
                // Every path id, query and body can be malformed, except the headers-only
                // `events` (a bad Last-Event-ID is ignored) which still has its id.
                expect.push("400");
            }
            if op.get("requestBody").is_some() {
                expect.extend(["413", "415", "422"]);
            }
            for status in expect {
                let r = responses
                    .get(status)
                    .unwrap_or_else(|| panic!("{method} {path} does not document {status}"));
                assert!(
                    r["content"]["application/problem+json"]["schema"]["$ref"]
                        .as_str()
                        .is_some_and(|s| s.ends_with("/Problem")),
                    "{method} {path} {status}: {r}"
                );
            }
            // No operation documents a non-problem error body.
            for (status, r) in responses {
                if status.starts_with('4') || (status.starts_with('5') && path != "/v1/ready") {
                    let content = r["content"].as_object().expect("content");
                    assert_eq!(
                        content.keys().collect::<Vec<_>>(),
                        ["application/problem+json"],
                        "{method} {path} {status}"
                    );
                }
            }
        }
    }
}

#[tokio::test]
async fn the_list_query_is_two_optional_query_parameters_and_wrong_ones_are_problems() {
    let doc = document();
    let params = doc["paths"]["/v1/runs"]["get"]["parameters"]
        .as_array()
        .expect("parameters");
    let names: Vec<&str> = params
        .iter()
        .map(|p| p["name"].as_str().expect("name"))
        .collect();
    assert_eq!(names, ListQuery::PARAMETERS);
    for p in params {
        assert_eq!(p["in"], "query", "{p}");
        assert_eq!(p["required"], false, "{p}");
    }
    let limit = params.iter().find(|p| p["name"] == "limit").expect("limit");
    assert_eq!(limit["schema"]["minimum"], 1);
    assert_eq!(
        limit["schema"]["maximum"],
        json!(r3dcgi::daemon::query::MAX_LIST_LIMIT)
    );

    let dir = tempfile::tempdir().expect("tempdir");
    let d = Daemon::start(config(dir.path())).await;
    for query in [
        "",
        "?limit=1",
        "?limit=1000",
        "?state=failed",
        "?state=queued&limit=3",
    ] {
        let v = d.get_json(&format!("/v1/runs{query}")).await;
        assert!(v["runs"].is_array(), "{query}: {v}");
    }
    for (query, parameter, names) in [
        ("?limit=abc", "limit", "1..=1000"),
        ("?limit=0", "limit", "1..=1000"),
        ("?limit=1001", "limit", "1..=1000"),
        (
            "?state=FAILED",
            "state",
            "queued, running, succeeded, failed, cancelled, interrupted",
        ),
        ("?state=", "state", "succeeded"),
        ("?limt=5", "limt", "state, limit"),
    ] {
        let p = problem(
            d.get(&format!("/v1/runs{query}")).await,
            400,
            "invalid-query",
        )
        .await;
        let detail = p["detail"].as_str().expect("detail");
        assert!(
            detail.contains(&format!("`{parameter}`")),
            "{query}: {detail}"
        );
        assert!(detail.contains(names), "{query}: {detail}");
        assert_eq!(p["errors"][0]["field"], parameter, "{query}: {p}");
    }
    d.stop().await;
}

/// The media types the document gives an operation's 200.
fn media_types(doc: &Value, path: &str) -> BTreeSet<String> {
    doc["paths"][path]["get"]["responses"]["200"]["content"]
        .as_object()
        .unwrap_or_else(|| panic!("{path} has no 200 content"))
        .keys()
        .cloned()
        .collect()
}

fn content_type(r: &reqwest::Response) -> String {
    r.headers()
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_owned()
}

#[tokio::test]
async fn files_and_metrics_are_served_with_the_media_types_the_document_gives() {
    let doc = document();
    let dir = tempfile::tempdir().expect("tempdir");
    let d = Daemon::start(config(dir.path())).await;
    let id = d
        .post_run(
            &json!({"layout": {"kind": "cartesian", "cols": 8, "rows": 8}, "sampling_ratio": 1.0}),
        )
        .await;
    let end = d.wait_end(&id).await;
    assert_eq!(end["state"], "succeeded", "{end}");

    let file_types = media_types(&doc, "/v1/runs/{id}/{file}");
    for f in ResultFile::ALL {
        let r = d.get(&format!("/v1/runs/{id}/{}", f.name())).await;
        if r.status() == reqwest::StatusCode::NOT_FOUND {
            // Not every run writes every file (saturated.npy only when a bin clipped).
            continue;
        }
        assert_eq!(r.status(), 200, "{}", f.name());
        let ct = content_type(&r);
        assert_eq!(ct, f.content_type(), "{}", f.name());
        assert!(
            file_types.contains(&ct),
            "{}: {ct} is not documented",
            f.name()
        );
        let bytes = r.bytes().await.expect("body");
        match f.content_type() {
            "application/json" => {
                serde_json::from_slice::<Value>(&bytes).expect("JSON");
            }
            "image/png" => assert!(bytes.starts_with(b"\x89PNG\r\n\x1a\n")),
            "text/plain; charset=utf-8" => assert!(bytes.starts_with(b"ply\n")),
            _ => assert!(bytes.starts_with(b"\x93NUMPY"), "{}", f.name()),
        }
    }
    let slice_types = media_types(&doc, "/v1/runs/{id}/slices/{slice}");
    for (name, magic) in [("0.png", &b"\x89PNG"[..]), ("0.npy", &b"\x93NUMPY"[..])] {
        let r = d.get(&format!("/v1/runs/{id}/slices/{name}")).await;
        assert_eq!(r.status(), 200, "{name}");
        assert!(
            slice_types.contains(&content_type(&r)),
            "{name}: {}",
            content_type(&r)
        );
        assert!(r.bytes().await.expect("body").starts_with(magic), "{name}");
    }
    let r = d.get(&format!("/v1/runs/{id}/preview.png")).await;
    assert_eq!(r.status(), 200);
    assert!(media_types(&doc, "/v1/runs/{id}/preview.png").contains(&content_type(&r)));

    // /metrics: the Prometheus text format unless OpenMetrics is asked for; both documented.
    let metric_types = media_types(&doc, "/metrics");
    let plain = d.get("/metrics").await;
    assert_eq!(
        content_type(&plain),
        r3dcgi::daemon::metrics::PROMETHEUS_CONTENT_TYPE
    );
    let text = plain.text().await.expect("text");
    assert!(!text.contains("# EOF"), "{text}");
    assert!(
        text.contains("# TYPE r3dcgi_patterns_acquired_total counter"),
        "{text}"
    );
    let open = common::daemon::send(
        d.client
            .get(d.url("/metrics"))
            .bearer_auth(TOKEN)
            .header("accept", "application/openmetrics-text; version=1.0.0"),
    )
    .await;
    assert_eq!(
        content_type(&open),
        r3dcgi::daemon::metrics::OPENMETRICS_CONTENT_TYPE
    );
    assert!(open.text().await.expect("text").ends_with("# EOF\n"));
    assert_eq!(
        metric_types,
        BTreeSet::from([
            r3dcgi::daemon::metrics::PROMETHEUS_CONTENT_TYPE.to_owned(),
            r3dcgi::daemon::metrics::OPENMETRICS_CONTENT_TYPE.to_owned()
        ])
    );
    d.stop().await;
}
