//! JSON Schemas of request fields whose types parse JSON by hand (so no derive can describe
//! them): built from the parser's own key lists and ranges.

use utoipa::openapi::schema::{Object, Schema};
use utoipa::openapi::RefOr;

/// `true_instrument` of a run or calibration request: an instrument (the instrument crate's
/// [`r3dcgi_instrument::json_schema`]) or `null`.
pub fn true_instrument() -> RefOr<Schema> {
    let mut schema = r3dcgi_instrument::json_schema();
    if let Some(obj) = schema.as_object_mut() {
        obj.insert("type".into(), serde_json::json!(["object", "null"]));
    }
    // The conversion only fails if the instrument crate wrote something that is not a schema,
    // which its tests rule out; an open object is the safe fallback.
    serde_json::from_value(schema).unwrap_or_else(|_| RefOr::T(Schema::Object(Object::new())))
}
