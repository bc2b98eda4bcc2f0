//! The OpenAPI 3 document, generated from the route table so the two cannot drift apart.

use serde_json::{json, Map, Value};

use super::api::Route;

/// Build the document for `routes`.
pub fn document(routes: &[Route]) -> Value {
    let mut paths = Map::new();
    for r in routes {
        let params: Vec<Value> = r
            .path
            .split('/')
            .filter_map(|seg| seg.strip_prefix('{').and_then(|s| s.strip_suffix('}')))
            .map(|name| json!({"name": name, "in": "path", "required": true, "schema": {"type": "string"}}))
            .collect();
        let mut op = json!({
            "summary": r.summary,
            "responses": {
                "default": {"description": "JSON error", "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}}
            }
        });
        let ok = match (r.method, r.path) {
            ("post", _) => ("202", "Accepted"),
            ("delete", _) => ("204", "Deleted (or 202: cancelling)"),
            _ => ("200", "OK"),
        };
        op["responses"][ok.0] = json!({"description": ok.1});
        if !params.is_empty() {
            op["parameters"] = Value::Array(params);
        }
        if r.method == "post" {
            op["requestBody"] = json!({"required": false, "content": {"application/json": {"schema": {"$ref": "#/components/schemas/CaptureRequest"}}}});
        }
        let entry = paths.entry(r.path.to_string()).or_insert_with(|| json!({}));
        entry[r.method] = op;
    }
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
                "CaptureRequest": {"type": "object", "additionalProperties": false, "properties": {
                    "frames": {"type": "integer", "minimum": 3, "maximum": 128},
                    "focus_near_m": {"type": "number", "exclusiveMinimum": true, "minimum": 0},
                    "focus_far_m": {"type": "number", "exclusiveMinimum": true, "minimum": 0},
                    "spacing": {"type": "string", "enum": ["dioptres", "metres"]},
                    "lens_positions_steps": {"type": "array", "items": {"type": "integer"}, "minItems": 3, "maxItems": 128},
                    "exposure_us": {"type": "number", "minimum": 1, "maximum": 10000000},
                    "gain_db": {"type": "number", "minimum": 0, "maximum": 48},
                    "method": {"type": "string", "enum": ["direct", "lightfield"]},
                    "targets": {"type": "array", "items": {"type": "string"}},
                    "outputs": {"type": "array", "items": {"type": "string", "enum": ["depth", "allfocus", "cloud", "targets"]}}
                }}
            }
        },
        "security": [{"bearer": []}, {}]
    })
}
