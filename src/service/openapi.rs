//! The OpenAPI 3 document, generated from the route table so the two cannot drift apart.

use serde_json::{json, Map, Value};

use super::routes::{Route, INDEX_PATTERN, RESULTS};
use crate::calibrate::TARGET_DISTANCE_M;

/// Capture ids in their one spelling: lowercase, hyphenated (what `CaptureId` prints and
/// parses).
const ID_PATTERN: &str = "^[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}$";

/// 2⁵³ − 1: the largest integer every JSON reader holds exactly. Larger ones are refused by
/// the schema (a reader may round them to a float, which no count accepts).
const MAX_EXACT_INTEGER: u64 = (1 << 53) - 1;

/// Build the document for `routes`.
pub fn document(routes: &[Route]) -> Value {
    let mut paths = Map::new();
    for r in routes {
        let mut params: Vec<Value> = r
            .path
            .split('/')
            .filter_map(|seg| seg.strip_prefix('{').and_then(|s| s.strip_suffix('}')))
            .map(|name| {
                let schema = match name {
                    "id" => json!({"type": "string", "format": "uuid", "pattern": ID_PATTERN}),
                    "file" if r.path.starts_with("/console/") => json!({"type": "string",
                        "enum": super::console::ASSETS.iter().map(|a| a.0).collect::<Vec<_>>()}),
                    "file" => json!({"type": "string",
                                     "enum": RESULTS.iter().map(|r| r.0).collect::<Vec<_>>()}),
                    "frame" => json!({"type": "string",
                                      "pattern": format!("^{INDEX_PATTERN}\\.png$")}),
                    "n" => json!({"type": "string", "pattern": format!("^{INDEX_PATTERN}$")}),
                    _ => json!({"type": "string"}),
                };
                json!({"name": name, "in": "path", "required": true, "schema": schema})
            })
            .collect();
        match (r.method, r.path) {
            ("get", "/v1/captures") => params.extend([
                json!({"name": "limit", "in": "query", "required": false,
                       "description": "At most this many captures (default 50)",
                       "schema": {"type": "integer", "minimum": 1, "maximum": 1000}}),
                json!({"name": "before", "in": "query", "required": false,
                       "description": "Only captures older than this one (the last page's next_before)",
                       "schema": {"type": "string", "format": "uuid", "pattern": ID_PATTERN}}),
            ]),
            ("post", "/v1/captures") => params.push(
                json!({"name": "Idempotency-Key", "in": "header", "required": false,
                       "description": "A retry with the same key answers the capture the first request created",
                       "schema": {"type": "string", "minLength": 1, "maxLength": 200, "pattern": "^[\\x20-\\x7e]+$"}}),
            ),
            ("get", "/v1/device/preview.jpg" | "/v1/captures/{id}/frames/{frame}") => params.push(
                json!({"name": "max_width", "in": "query", "required": false,
                       "description": "A smaller copy at most this wide (a whole-factor box filter)",
                       "schema": {"type": "integer", "minimum": 16, "maximum": 4096}}),
            ),
            _ => {}
        }
        let mut op = json!({
            "summary": r.summary,
            "responses": {
                "default": {"description": "JSON error", "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}}
            }
        });
        let answers: &[(&str, &str)] = match (r.method, r.path) {
            ("post", "/v1/calibrations") => &[
                ("202", "Accepted: the sweep is queued"),
                ("409", "A sweep is running"),
                ("415", "The body is not declared application/json"),
            ],
            ("post", "/v1/calibrations/fit") => &[
                ("200", "The calibration file written and the fit"),
                ("409", "A sweep is running"),
                ("415", "The body is not declared application/json"),
                (
                    "422",
                    "Refused: too few points, not monotonic, residuals too large",
                ),
            ],
            ("delete", "/v1/calibrations") => &[("204", "Cleared"), ("409", "A sweep is running")],
            ("post", _) => &[
                ("202", "Accepted: queued (Location: the capture)"),
                (
                    "200",
                    "The capture an earlier request with this Idempotency-Key created",
                ),
                ("415", "The body is not declared application/json"),
                (
                    "429",
                    "The queue is full; nothing was created (Retry-After: seconds)",
                ),
            ],
            ("delete", _) => &[
                (
                    "202",
                    "Cancelling: the capture is now cancelled and its work stops",
                ),
                ("204", "Deleted (the capture had finished)"),
                (
                    "409",
                    "The capture finished while being cancelled; DELETE again to delete",
                ),
            ],
            ("get", "/v1/device/preview.jpg") => &[
                ("200", "A JPEG frame"),
                ("409", "A capture or sweep is using the camera"),
                ("429", "A preview is being taken"),
            ],
            _ => &[("200", "OK")],
        };
        for (code, what) in answers {
            op["responses"][*code] = json!({"description": what});
        }
        if !params.is_empty() {
            op["parameters"] = Value::Array(params);
        }
        let body = match (r.method, r.path) {
            ("post", "/v1/captures") => Some(("CaptureRequest", false)),
            ("post", "/v1/calibrations") => Some(("SweepRequest", true)),
            ("post", "/v1/calibrations/fit") => Some(("FitRequest", false)),
            _ => None,
        };
        if let Some((schema, required)) = body {
            op["requestBody"] = json!({"required": required, "content": {"application/json": {"schema": {"$ref": format!("#/components/schemas/{schema}")}}}});
        }
        let entry = paths.entry(r.path.to_string()).or_insert_with(|| json!({}));
        entry[r.method] = op;
    }
    // A focus range or lens positions, not both. A key whose value is null is absent to the
    // parser: each "not" names two keys present with non-null values (a type without
    // `nullable` refuses null).
    let focus_exclusive: Vec<Value> = [
        ("frames", "integer"),
        ("focus_near_m", "number"),
        ("focus_far_m", "number"),
        ("spacing", "string"),
    ]
    .into_iter()
    .map(|(field, kind)| {
        let mut present = serde_json::Map::new();
        present.insert(field.into(), json!({ "type": kind }));
        present.insert("lens_positions_steps".into(), json!({"type": "array"}));
        json!({"not": {"required": [field, "lens_positions_steps"], "properties": present}})
    })
    .collect();
    json!({
        "openapi": "3.0.3",
        "info": {"title": "focusd", "version": env!("CARGO_PKG_VERSION"),
                 "description": "Focus stack → depth, all-in-focus image, targets and point clouds"},
        "paths": paths,
        "components": {
            "securitySchemes": {"bearer": {"type": "http", "scheme": "bearer"}},
            "schemas": {
                "Error": {"type": "object", "properties": {"error": {"type": "object", "properties": {
                    "status": {"type": "integer"}, "message": {"type": "string"}, "field": {"type": "string"}}}}},
                "SweepRequest": {"type": "object", "additionalProperties": false,
                    "required": ["distance_m"],
                    "description": "the target is in place, square to the camera, at distance_m from the lens",
                    "properties": {
                        "distance_m": {"type": "number", "minimum": TARGET_DISTANCE_M.0, "maximum": TARGET_DISTANCE_M.1}
                    }},
                "FitRequest": {"type": "object", "additionalProperties": false,
                    "properties": {
                        "max_residual_percent": {"nullable": true, "type": "number", "minimum": 0.01, "maximum": 100}
                    }},
                "CaptureRequest": {"type": "object", "additionalProperties": false,
                    "description": "a focus range (frames, focus_near_m, focus_far_m, spacing) or lens_positions_steps, not both (null counts as absent)",
                    "allOf": focus_exclusive,
                    "properties": {
                    "frames": {"nullable": true, "type": "integer", "minimum": 3, "maximum": 128},
                    "focus_near_m": {"nullable": true, "type": "number", "exclusiveMinimum": true, "minimum": 0},
                    "focus_far_m": {"nullable": true, "type": "number", "exclusiveMinimum": true, "minimum": 0},
                    "spacing": {"nullable": true, "type": "string", "enum": ["dioptres", "metres", null]},
                    "lens_positions_steps": {"nullable": true, "type": "array", "items": {"type": "integer", "minimum": -2147483648, "maximum": 2147483647}, "minItems": 3, "maxItems": 128},
                    "exposure_us": {"nullable": true, "type": "number", "minimum": 1, "maximum": 10000000},
                    "gain_db": {"nullable": true, "type": "number", "minimum": 0, "maximum": 48},
                    "method": {"nullable": true, "type": "string", "enum": ["direct", "lightfield", null]},
                    "targets": {"nullable": true, "type": "array", "items": {"type": "string", "minLength": 1, "maxLength": 64}},
                    "outputs": {"nullable": true, "type": "array", "items": {"type": "string", "enum": ["depth", "allfocus", "cloud", "targets"]}},
                    "reconstruct": reconstruct_schema()
                }}
            }
        },
        "security": [{"bearer": []}, {}]
    })
}

/// The capture request's `reconstruct` object: `params` is the library's [`Params`], its
/// schema read off the defaults (every field optional, no field unknown), so that it follows
/// the code; `min_confidence` the cloud's threshold. Ranges the schema cannot hold are checked
/// by the server (422 naming the field).
fn reconstruct_schema() -> Value {
    use crate::reconstruct::register::Registration;
    use crate::reconstruct::{FocusMeasure, Method, Params, PeakFit};
    fn names<T: serde::Serialize>(all: &[T]) -> Value {
        all.iter()
            .filter_map(|v| serde_json::to_value(v).ok())
            .collect()
    }
    // Fields whose default says nothing of their type (None) or that take named values.
    let special = |path: &str| -> Option<Value> {
        Some(match path {
            "method" => json!({"type": "string", "enum": names(&Method::ALL)}),
            "registration.mode" => json!({"type": "string", "enum": names(&Registration::ALL)}),
            "direct.measure" => json!({"type": "string", "enum": names(&FocusMeasure::ALL)}),
            "direct.coarse_measure" => {
                json!({"nullable": true, "type": "string", "enum": names(&FocusMeasure::ALL)})
            }
            "direct.peak_fit" => json!({"type": "string", "enum": names(&PeakFit::ALL)}),
            "roi" => json!({"nullable": true, "type": "array", "minItems": 4, "maxItems": 4,
                            "description": "[x0, y0, x1, y1) in reference pixels",
                            "items": {"type": "integer", "minimum": 0,
                                      "maximum": MAX_EXACT_INTEGER}}),
            "lightfield.view_spacing" => json!({"nullable": true, "type": "number",
                                                "exclusiveMinimum": true, "minimum": 0}),
            _ => return None,
        })
    };
    fn walk(v: &Value, path: &str, special: &dyn Fn(&str) -> Option<Value>) -> Value {
        if let Some(s) = special(path) {
            return s;
        }
        match v {
            Value::Object(m) => {
                let props: Map<String, Value> = m
                    .iter()
                    .map(|(k, v)| {
                        let p = if path.is_empty() {
                            k.clone()
                        } else {
                            format!("{path}.{k}")
                        };
                        (k.clone(), walk(v, &p, special))
                    })
                    .collect();
                json!({"type": "object", "additionalProperties": false, "properties": props})
            }
            Value::Array(a) => json!({"type": "array", "minItems": a.len(), "maxItems": a.len(),
                                      "items": a.first().map_or(json!({}), |x| walk(x, path, special))}),
            Value::Bool(_) => json!({"type": "boolean"}),
            // Counts and sizes (usize): the schema's ceiling is the largest integer a JSON
            // number holds exactly; the server's own ranges (422) are tighter.
            Value::Number(n) if n.is_u64() => {
                json!({"type": "integer", "minimum": 0, "maximum": MAX_EXACT_INTEGER})
            }
            Value::Number(_) => json!({"type": "number"}),
            Value::String(_) => json!({"type": "string"}),
            Value::Null => json!({}),
        }
    }
    let defaults = serde_json::to_value(Params::default()).unwrap_or_default();
    json!({
        "nullable": true, "type": "object", "additionalProperties": false,
        "description": "the reconstruction's settings, as `focusd reconstruct --job` reads them \
                        (absent fields: the config's and the library's defaults)",
        "properties": {
            "params": walk(&defaults, "", &special),
            "min_confidence": {"nullable": true, "type": "number", "minimum": 0, "maximum": 1}
        }
    })
}
