//! The route table as data: every route's method, path and summary, and the result files a
//! capture serves. The router (`api.rs`) and the OpenAPI document (`openapi.rs`) both read it,
//! and neither reads the other.

/// One route: method, path (axum syntax), summary.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Route {
    pub method: &'static str,
    pub path: &'static str,
    pub summary: &'static str,
}

const fn r(method: &'static str, path: &'static str, summary: &'static str) -> Route {
    Route {
        method,
        path,
        summary,
    }
}

/// Every route the server answers.
pub const ROUTES: &[Route] = &[
    r(
        "get",
        "/",
        "The web console (HTML; served without the token, which it asks for)",
    ),
    r(
        "get",
        "/console/{file}",
        "The console's script and styles",
    ),
    r("get", "/healthz", "Liveness: the process answers"),
    r(
        "get",
        "/readyz",
        "Readiness: servo connected and homed, camera open (503 otherwise)",
    ),
    r("get", "/metrics", "Prometheus metrics"),
    r("get", "/v1/openapi.json", "This document"),
    r("get", "/v1/device", "Servo and camera state"),
    r(
        "get",
        "/v1/device/preview.jpg",
        "One live frame, downscaled to max_width (default 640) as JPEG; 409 while a capture or \
         sweep uses the camera (a preview never disturbs one), 429 while one is being taken",
    ),
    r(
        "get",
        "/v1/events",
        "Server-sent events: progress of every capture",
    ),
    r(
        "post",
        "/v1/captures",
        "Trigger a capture (202 with Location); honours Idempotency-Key",
    ),
    r(
        "get",
        "/v1/captures",
        "List captures, newest first (limit, before)",
    ),
    r(
        "get",
        "/v1/captures/{id}",
        "A capture's state, progress, timings and error",
    ),
    r(
        "delete",
        "/v1/captures/{id}",
        "Cancel a running capture, or delete a finished one",
    ),
    r(
        "get",
        "/v1/captures/{id}/{file}",
        "A result, under the names `focusd reconstruct` writes: depth_m.pfm, depth_mm.png, \
         depth_preview.png, confidence.png, allfocus.png, cloud.ply, targets.json, report.json, \
         stack.toml, job.json (the reconstruction job, as `focusd reconstruct --job` reads it; depth.pfm and depth.png: aliases of depth_m.pfm and depth_mm.png)",
    ),
    r(
        "get",
        "/v1/captures/{id}/frames",
        "The stack's frames: index, URL, focus distance, lens position, exposure",
    ),
    r(
        "get",
        "/v1/captures/{id}/frames/{frame}",
        "Raw frame k as frames/{k}.png (max_width: a box-filtered, smaller 8-bit copy)",
    ),
    r(
        "get",
        "/v1/captures/{id}/targets/{n}/cloud.ply",
        "Point cloud of target n",
    ),
    r(
        "get",
        "/v1/calibrations",
        "The lens calibration in progress: points measured, failed sweeps, the sweep running",
    ),
    r(
        "post",
        "/v1/calibrations",
        "Sweep the lens over the target now in place at distance_m (202; progress as \
         `calibration` events; 409 while a sweep runs)",
    ),
    r(
        "post",
        "/v1/calibrations/fit",
        "Fit the points measured: the file (written to calibration.file, else \
         <data_dir>/calibration.toml), each point's residual, the predicted error; 422 refused",
    ),
    r(
        "delete",
        "/v1/calibrations",
        "Forget the points measured (409 while a sweep runs)",
    ),
];

/// Public result names (aliases included) → files in the capture directory, with content
/// types; the OpenAPI document's `{file}` enum is this table's first column.
pub const RESULTS: &[(&str, &str, &str)] = &[
    ("depth_m.pfm", "depth_m.pfm", "image/x-portable-floatmap"),
    ("depth.pfm", "depth_m.pfm", "image/x-portable-floatmap"),
    ("depth_mm.png", "depth_mm.png", "image/png"),
    ("depth.png", "depth_mm.png", "image/png"),
    ("depth_preview.png", "depth_preview.png", "image/png"),
    ("confidence.png", "confidence.png", "image/png"),
    ("report.json", "report.json", "application/json"),
    ("allfocus.png", "allfocus.png", "image/png"),
    ("cloud.ply", "cloud.ply", "application/octet-stream"),
    ("targets.json", "targets.json", "application/json"),
    ("stack.toml", "stack.toml", "application/toml"),
    ("job.json", "job.json", "application/json"),
];

/// The pattern `api::canonical_index` accepts: a frame or target index in one spelling (plain
/// decimal, no sign, no leading zeros), for the OpenAPI document.
pub const INDEX_PATTERN: &str = "(0|[1-9][0-9]*)";
