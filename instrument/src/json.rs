//! Reading JSON objects of known keys, shared by the instrument format and the simulator's
//! scene format (whose `laser`, `receiver` and `detector` sections are the instrument's), so
//! that both name a bad field, a wrong type or a stray key in the same words.

use serde_json::{Map, Value};

/// An error type that can report the two problems every field reader finds.
pub trait FieldError: Sized {
    /// A key the format does not define, by its dotted path.
    fn unknown_field(field: String) -> Self;
    /// A value of the wrong type or out of range, by its dotted path, with what was wrong.
    fn invalid_value(field: String, message: String) -> Self;
}

/// The dotted path of `key` inside the object at `path` (the root's path is empty).
pub fn join(path: &str, key: &str) -> String {
    if path.is_empty() {
        key.to_string()
    } else {
        format!("{path}.{key}")
    }
}

/// The JSON type of `v`, as a message names it ("a number", "an object", ...).
pub fn type_name(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

/// `field` held `found` where `expected` (e.g. "a number") belongs.
pub fn wrong_type<E: FieldError>(field: &str, expected: &str, found: &Value) -> E {
    E::invalid_value(
        field.to_string(),
        format!("expected {expected}, found {}", type_name(found)),
    )
}

/// Rejects any key outside `allowed`, naming it by its full dotted path: a typo would otherwise
/// be silently ignored and its default used.
pub fn check_keys<E: FieldError>(
    map: &Map<String, Value>,
    path: &str,
    allowed: &[&str],
) -> Result<(), E> {
    match map.keys().find(|k| !allowed.contains(&k.as_str())) {
        Some(key) => Err(E::unknown_field(join(path, key))),
        None => Ok(()),
    }
}

/// A limit for a message: 1e-7 or 1e12 read better in exponent form than as long digit strings.
pub fn short(v: f64) -> String {
    if v == 0.0 || (1e-3..1e6).contains(&v.abs()) {
        v.to_string()
    } else {
        format!("{v:e}")
    }
}
