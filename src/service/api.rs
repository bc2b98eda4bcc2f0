//! The REST API (axum) under `/v1`, plus `/healthz`, `/readyz`, `/metrics`. The route table
//! [`ROUTES`] (in `routes.rs`) is the single source of both the router and the OpenAPI document.

use std::convert::Infallible;
use std::sync::Arc;

use axum::body::{Body, Bytes};
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{DefaultBodyLimit, Path, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{delete, get, post, MethodRouter};
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use serde_json::json;
use tokio::sync::{mpsc, oneshot, watch};
use tokio_stream::{Stream, StreamExt};

use super::events::{Bus, BusEvent, Event};
use super::metrics::Metrics;
use super::request;
use super::routes::RESULTS;
pub use super::routes::{Route, ROUTES};
use crate::config::Config;
use crate::store::{CaptureId, CaptureRecord, CaptureState, StoreError};

/// What the device tasks report for `/v1/device` and `/readyz`.
#[derive(Debug, Clone, Default, Serialize)]
pub struct DeviceState {
    /// Servo connected, identified and homed; camera open.
    pub ready: bool,
    pub servo: serde_json::Value,
    pub camera: serde_json::Value,
    /// Device counters exported as Prometheus counters: (name, help, value).
    #[serde(skip)]
    pub counters: Vec<(String, String, u64)>,
}

/// One preview frame asked of the task that owns the camera, answered on the oneshot.
pub type PreviewReply = oneshot::Sender<Result<crate::imageio::Image, PreviewError>>;

/// The way to the camera task for previews: one preview at a time.
pub struct Previews {
    tx: mpsc::Sender<PreviewReply>,
    one: tokio::sync::Semaphore,
}

impl Previews {
    /// Previews asked on `tx` (answered by `orchestrator::answer_previews`).
    pub fn new(tx: mpsc::Sender<PreviewReply>) -> Self {
        Previews {
            tx,
            one: tokio::sync::Semaphore::new(1),
        }
    }
}

/// Why no preview frame came.
#[derive(Debug, Clone, thiserror::Error)]
pub enum PreviewError {
    /// A capture or a calibration sweep holds the camera: a preview never disturbs it.
    #[error("a capture or calibration sweep is using the camera; previews resume when it ends")]
    Busy,
    #[error("the camera is not connected")]
    NoCamera,
    #[error("camera: {0}")]
    Camera(String),
}

/// A capture waiting for the orchestrator.
#[derive(Debug, Clone)]
pub struct Job {
    pub id: CaptureId,
    pub plan: request::CapturePlan,
}

/// Shared state of the HTTP handlers.
#[derive(Clone)]
pub struct AppState(Arc<Inner>);

pub struct Inner {
    pub config: Config,
    /// The capture store, its blocking calls kept off the runtime's threads.
    pub store: super::db::Db,
    pub events: Bus,
    pub metrics: Arc<Metrics>,
    pub queue: mpsc::Sender<Job>,
    pub device: watch::Receiver<DeviceState>,
    /// The lens calibration in progress (`/v1/calibrations`).
    pub calibration: super::calibration::Session,
    /// Preview frames (`/v1/device/preview.jpg`), one at a time.
    pub preview: Previews,
}

impl AppState {
    pub fn new(inner: Inner) -> Self {
        Self(Arc::new(inner))
    }
    pub fn inner(&self) -> &Inner {
        &self.0
    }
}

fn method_router(route: &Route) -> MethodRouter<AppState> {
    match (route.method, route.path) {
        ("get", "/healthz") => get(healthz),
        ("get", "/readyz") => get(readyz),
        ("get", "/metrics") => get(metrics),
        ("get", "/v1/openapi.json") => get(openapi),
        ("get", "/") => get(console_index),
        ("get", "/console/{file}") => get(console_asset),
        ("get", "/v1/device") => get(device),
        ("get", "/v1/device/preview.jpg") => get(device_preview),
        ("get", "/v1/events") => get(events),
        ("post", "/v1/captures") => post(create_capture),
        ("get", "/v1/captures") => get(list_captures),
        ("get", "/v1/captures/{id}") => get(get_capture),
        ("delete", "/v1/captures/{id}") => delete(delete_capture),
        ("get", "/v1/captures/{id}/{file}") => get(get_result),
        ("get", "/v1/captures/{id}/frames") => get(list_frames),
        ("get", "/v1/captures/{id}/frames/{frame}") => get(get_frame),
        ("get", "/v1/captures/{id}/targets/{n}/cloud.ply") => get(get_target_cloud),
        ("get", "/v1/calibrations") => get(get_calibration),
        ("post", "/v1/calibrations") => post(start_sweep),
        ("post", "/v1/calibrations/fit") => post(fit_calibration),
        ("delete", "/v1/calibrations") => delete(clear_calibration),
        _ => get(|| async { ApiError::new(StatusCode::NOT_FOUND, "no such route") }),
    }
}

/// The router over [`ROUTES`], with auth, body limit and JSON 404s.
pub fn router(state: AppState) -> Router {
    let mut by_path: Vec<(&str, MethodRouter<AppState>)> = Vec::new();
    for route in ROUTES {
        let mr = method_router(route);
        match by_path.iter_mut().find(|(p, _)| *p == route.path) {
            Some((_, existing)) => *existing = std::mem::take(existing).merge(mr),
            None => by_path.push((route.path, mr)),
        }
    }
    let mut app = Router::new();
    for (path, mr) in by_path {
        app = app.route(path, mr);
    }
    let limit = state.0.config.server.max_body_bytes;
    app.fallback(|| async { ApiError::new(StatusCode::NOT_FOUND, "no such route") })
        .layer(DefaultBodyLimit::max(limit))
        .layer(middleware::from_fn_with_state(state.clone(), read_body))
        .layer(middleware::from_fn(json_errors))
        .layer(middleware::from_fn_with_state(state.clone(), auth))
        .layer(middleware::from_fn_with_state(state.clone(), check_host))
        .with_state(state)
}

/// A JSON error: `{"error": {"status": 400, "message": "...", "field": "frames"}}`.
#[derive(Debug)]
pub struct ApiError {
    status: StatusCode,
    message: String,
    field: Option<String>,
}

impl ApiError {
    pub fn new(status: StatusCode, message: impl Into<String>) -> Self {
        Self {
            status,
            message: message.into(),
            field: None,
        }
    }
    fn field(status: StatusCode, field: &str, message: impl Into<String>) -> Self {
        Self {
            status,
            message: message.into(),
            field: Some(field.into()),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut body = json!({"status": self.status.as_u16(), "message": self.message});
        if let Some(f) = self.field {
            body["field"] = json!(f);
        }
        (self.status, Json(json!({ "error": body }))).into_response()
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::NotFound(_) => ApiError::new(StatusCode::NOT_FOUND, e.to_string()),
            StoreError::BadId(_) => ApiError::field(StatusCode::BAD_REQUEST, "id", e.to_string()),
            StoreError::BadName(_) => ApiError::new(StatusCode::NOT_FOUND, e.to_string()),
            other => {
                tracing::error!(error = %other, "store error");
                ApiError::new(StatusCode::SERVICE_UNAVAILABLE, format!("storage: {other}"))
            }
        }
    }
}

async fn auth(State(st): State<AppState>, req: Request, next: Next) -> Response {
    let token = st.0.config.server.bearer_token.trim();
    // The console's page and files hold no data; what they show they fetch with the token.
    let path = req.uri().path();
    if token.is_empty() || path == "/healthz" || super::console::is_console_path(path) {
        return next.run(req).await;
    }
    // The scheme is case-insensitive (RFC 7235 §2.1).
    let ok = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split_once(' '))
        .filter(|(scheme, _)| scheme.eq_ignore_ascii_case("bearer"))
        .is_some_and(|(_, t)| constant_time_eq(t.trim().as_bytes(), token.as_bytes()));
    if ok {
        next.run(req).await
    } else {
        let mut resp = ApiError::new(StatusCode::UNAUTHORIZED, "missing or wrong bearer token")
            .into_response();
        resp.headers_mut()
            .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        resp
    }
}

/// The whole body, read before any handler sees the request: refused at once (413) when its
/// declared length is over `server.max_body_bytes`, cut off (408) when it does not arrive
/// within `server.body_timeout_ms`.
async fn read_body(State(st): State<AppState>, req: Request, next: Next) -> Response {
    let limit = st.0.config.server.max_body_bytes;
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok());
    let too_big = || {
        ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            format!("the body is larger than server.max_body_bytes ({limit} bytes)"),
        )
        .into_response()
    };
    if declared.is_some_and(|n| n > limit as u64) {
        return too_big();
    }
    let (parts, body) = req.into_parts();
    let wait = std::time::Duration::from_millis(st.0.config.server.body_timeout_ms.max(1));
    let bytes = match tokio::time::timeout(wait, axum::body::to_bytes(body, limit)).await {
        Ok(Ok(b)) => b,
        // The limit (chunked bodies have no declared length), or a client that hung up.
        Ok(Err(e)) if e.to_string().contains("length limit") => return too_big(),
        Ok(Err(e)) => {
            return ApiError::new(StatusCode::BAD_REQUEST, format!("reading the body: {e}"))
                .into_response()
        }
        Err(_) => {
            return ApiError::new(
                StatusCode::REQUEST_TIMEOUT,
                format!(
                    "the body did not arrive within server.body_timeout_ms ({} ms)",
                    wait.as_millis()
                ),
            )
            .into_response()
        }
    };
    next.run(Request::from_parts(parts, Body::from(bytes)))
        .await
}

/// Compares a candidate with the secret in time that depends only on the secret's length:
/// no early return on the first differing byte, nor on a length mismatch.
fn constant_time_eq(candidate: &[u8], secret: &[u8]) -> bool {
    let mut diff = u8::from(candidate.len() != secret.len());
    for (i, s) in secret.iter().enumerate() {
        let c = candidate.get(i).copied().unwrap_or(!*s);
        diff |= c ^ s;
    }
    std::hint::black_box(diff) == 0
}

/// Refuse a `Host` that names neither an IP address, `localhost`, nor a configured name
/// (DNS rebinding: a page on attacker.example resolving to 127.0.0.1 must not reach us).
async fn check_host(State(st): State<AppState>, req: Request, next: Next) -> Response {
    let host = req
        .headers()
        .get(header::HOST)
        .and_then(|v| v.to_str().ok())
        .map(str::to_string);
    match host {
        Some(h) if !host_allowed(&h, &st.0.config.server.allowed_hosts) => ApiError::new(
            StatusCode::MISDIRECTED_REQUEST,
            format!(
                "Host {h:?} is not this daemon's: use its IP address or localhost, or add the \
                 name to server.allowed_hosts"
            ),
        )
        .into_response(),
        _ => next.run(req).await,
    }
}

/// Whether a `Host` header value (`name[:port]`, `[v6]:port`) may reach the API.
fn host_allowed(host: &str, allowed: &[String]) -> bool {
    let name = match host.strip_prefix('[') {
        Some(rest) => rest.split(']').next().unwrap_or(""),
        None => host.rsplit_once(':').map_or(host, |(n, _)| n),
    };
    let name = name.trim_end_matches('.');
    name.parse::<std::net::IpAddr>().is_ok()
        || name.eq_ignore_ascii_case("localhost")
        || allowed
            .iter()
            .any(|a| a.trim_end_matches('.').eq_ignore_ascii_case(name))
}

/// Every error is JSON: axum's own 405 gets a JSON body too (axum adds its `Allow` header
/// after this layer has run, around the route's fallback).
async fn json_errors(req: Request, next: Next) -> Response {
    let method = req.method().clone();
    let path = req.uri().path().to_string();
    let resp = next.run(req).await;
    if resp.status() != StatusCode::METHOD_NOT_ALLOWED {
        return resp;
    }
    let allowed = allowed_methods(&path);
    let mut out = ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        format!(
            "{method} is not allowed on {path}; allowed: {}",
            if allowed.is_empty() {
                "none".to_string()
            } else {
                allowed.join(", ")
            }
        ),
    )
    .into_response();
    if let Ok(v) = HeaderValue::from_str(&allowed.join(", ")) {
        out.headers_mut().insert(header::ALLOW, v);
    }
    out
}

/// The methods [`ROUTES`] serve on a concrete path (`{name}` matches one segment).
fn allowed_methods(path: &str) -> Vec<String> {
    let segments: Vec<&str> = path.trim_end_matches('/').split('/').collect();
    let mut methods: Vec<String> = ROUTES
        .iter()
        .filter(|r| {
            let pattern: Vec<&str> = r.path.split('/').collect();
            pattern.len() == segments.len()
                && pattern
                    .iter()
                    .zip(&segments)
                    .all(|(p, s)| p.starts_with('{') || p == s)
        })
        .map(|r| r.method.to_ascii_uppercase())
        .collect();
    if methods.iter().any(|m| m == "GET") {
        methods.push("HEAD".into());
    }
    methods.sort();
    methods.dedup();
    methods
}

async fn healthz() -> Json<serde_json::Value> {
    Json(json!({"status": "ok"}))
}

async fn readyz(State(st): State<AppState>) -> Response {
    let d = st.0.device.borrow().clone();
    let status = if d.ready {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (
        status,
        Json(json!({"ready": d.ready, "servo": d.servo, "camera": d.camera})),
    )
        .into_response()
}

async fn metrics(State(st): State<AppState>) -> Response {
    let d = st.0.device.borrow().clone();
    let extra: Vec<(&str, &str, u64)> = d
        .counters
        .iter()
        .map(|(n, h, v)| (n.as_str(), h.as_str(), *v))
        .collect();
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        st.0.metrics.render(&extra),
    )
        .into_response()
}

async fn openapi() -> Json<serde_json::Value> {
    Json(super::openapi::document(ROUTES))
}

/// The console's headers: its content type, the policy that keeps it to this daemon's own
/// files, and no caching across daemon versions.
fn console_file(content_type: &'static str, text: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, content_type),
            (
                header::CONTENT_SECURITY_POLICY,
                super::console::CONTENT_SECURITY_POLICY,
            ),
            (header::CACHE_CONTROL, "no-cache"),
            (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
        ],
        text,
    )
        .into_response()
}

async fn console_index() -> Response {
    console_file("text/html; charset=utf-8", super::console::INDEX_HTML)
}

async fn console_asset(Path(file): Path<String>) -> Result<Response, ApiError> {
    let (ty, text) = super::console::asset(&file).ok_or_else(|| {
        ApiError::field(
            StatusCode::NOT_FOUND,
            "file",
            format!("the console has no file {file:?}"),
        )
    })?;
    Ok(console_file(ty, text))
}

/// `max_width` of an image route: a smaller copy for a screen.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SizeQuery {
    max_width: Option<usize>,
}

/// The largest `max_width` accepted (a larger one is a 400; without `max_width`, the frame
/// routes send the full frame).
const MAX_THUMBNAIL_WIDTH: usize = 4096;

fn max_width(q: Result<Query<SizeQuery>, QueryRejection>) -> Result<Option<usize>, ApiError> {
    let Query(q) = q.map_err(|e| ApiError::new(StatusCode::BAD_REQUEST, e.body_text()))?;
    match q.max_width {
        Some(w) if !(16..=MAX_THUMBNAIL_WIDTH).contains(&w) => Err(ApiError::field(
            StatusCode::BAD_REQUEST,
            "max_width",
            format!("use 16 … {MAX_THUMBNAIL_WIDTH}"),
        )),
        w => Ok(w),
    }
}

/// Encode on the blocking pool (a full-size frame takes tens of milliseconds).
async fn encode_off_runtime(
    img: crate::imageio::Image,
    max_width: Option<usize>,
    jpeg: bool,
) -> Result<Vec<u8>, ApiError> {
    tokio::task::spawn_blocking(move || {
        let small = match max_width {
            Some(w) if w < img.width => crate::imageio::thumbnail(&img, w),
            _ => img,
        };
        if jpeg {
            crate::imageio::encode_jpeg(&small, 85)
        } else {
            crate::imageio::encode_png(&small)
        }
    })
    .await
    .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, format!("encoder: {e}")))?
    .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, format!("encoding: {e}")))
}

/// How long a preview may take: one exposure and transfer, with margin for a simulated
/// camera that renders the frame.
const PREVIEW_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(20);

async fn device_preview(
    State(st): State<AppState>,
    q: Result<Query<SizeQuery>, QueryRejection>,
) -> Result<Response, ApiError> {
    let width = max_width(q)?.unwrap_or(640);
    let _one = st.0.preview.one.try_acquire().map_err(|_| {
        ApiError::new(
            StatusCode::TOO_MANY_REQUESTS,
            "a preview frame is being taken; ask again when it has come",
        )
    })?;
    let (tx, rx) = oneshot::channel();
    st.0.preview
        .tx
        .send(tx)
        .await
        .map_err(|_| ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "no camera task is running"))?;
    let frame = match tokio::time::timeout(PREVIEW_TIMEOUT, rx).await {
        Ok(Ok(Ok(img))) => img,
        Ok(Ok(Err(e @ PreviewError::Busy))) => {
            return Err(ApiError::new(StatusCode::CONFLICT, e.to_string()))
        }
        Ok(Ok(Err(e))) => {
            return Err(ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                e.to_string(),
            ))
        }
        Ok(Err(_)) => {
            return Err(ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "the camera task stopped",
            ))
        }
        Err(_) => {
            return Err(ApiError::new(
                StatusCode::GATEWAY_TIMEOUT,
                format!("no frame within {} s", PREVIEW_TIMEOUT.as_secs()),
            ))
        }
    };
    let bytes = encode_off_runtime(frame, Some(width), true).await?;
    Ok((
        [
            (header::CONTENT_TYPE, "image/jpeg"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        Body::from(bytes),
    )
        .into_response())
}

async fn device(State(st): State<AppState>) -> Json<DeviceState> {
    Json(st.0.device.borrow().clone())
}

async fn events(
    State(st): State<AppState>,
) -> Sse<impl Stream<Item = Result<SseEvent, Infallible>>> {
    Sse::new(sse_events(st.0.events.subscribe())).keep_alive(KeepAlive::default())
}

/// The bus as server-sent events: `progress` for each event, and `lagged` (with the count
/// missed and where to re-read the state) when this subscriber fell behind the bus.
fn sse_events(
    rx: tokio::sync::broadcast::Receiver<BusEvent>,
) -> impl Stream<Item = Result<SseEvent, Infallible>> {
    use tokio_stream::wrappers::errors::BroadcastStreamRecvError;
    tokio_stream::wrappers::BroadcastStream::new(rx).map(
        |e: Result<BusEvent, BroadcastStreamRecvError>| {
            let unserialisable = |_| SseEvent::default().comment("unserialisable event");
            Ok(match e {
                Ok(BusEvent::Progress(e)) => SseEvent::default()
                    .event("progress")
                    .json_data(&e)
                    .unwrap_or_else(unserialisable),
                Ok(BusEvent::Calibration(e)) => SseEvent::default()
                    .event("calibration")
                    .json_data(&e)
                    .unwrap_or_else(unserialisable),
                // A client too slow for the bus missed events: tell it to re-read the list.
                Err(BroadcastStreamRecvError::Lagged(n)) => SseEvent::default()
                    .event("lagged")
                    .json_data(json!({
                        "missed": n,
                        "resync": "/v1/captures",
                    }))
                    .unwrap_or_else(|_| SseEvent::default().comment("lagged")),
            })
        },
    )
}

/// A capture as the API shows it.
#[derive(Debug, Serialize)]
struct CaptureView {
    id: CaptureId,
    state: CaptureState,
    created_unix_ms: i64,
    updated_unix_ms: i64,
    progress: serde_json::Value,
    error: Option<String>,
    request: serde_json::Value,
    timings: serde_json::Value,
    /// What the camera went through during the acquisition (disconnects it survived, timeouts,
    /// rejected buffers); null until the acquisition has completed (and for one that failed:
    /// its error says why).
    camera: serde_json::Value,
    links: serde_json::Value,
    /// Only in the answer to a trigger taken while the devices are not ready.
    #[serde(skip_serializing_if = "Option::is_none")]
    warning: Option<String>,
}

fn view(st: &AppState, rec: CaptureRecord) -> CaptureView {
    let base = format!("/v1/captures/{}", rec.id);
    let timings = std::fs::read(st.0.store.capture_dir(rec.id).join("timings.json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .unwrap_or(serde_json::Value::Null);
    CaptureView {
        id: rec.id,
        state: rec.state,
        created_unix_ms: rec.created_unix_ms,
        updated_unix_ms: rec.updated_unix_ms,
        progress: json!({"frame": rec.frames_done, "of": rec.frames_total, "stage": rec.stage}),
        error: rec.error,
        request: serde_json::from_str(&rec.request).unwrap_or(serde_json::Value::Null),
        timings,
        warning: None,
        camera: std::fs::read(st.0.store.capture_dir(rec.id).join("camera.json"))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or(serde_json::Value::Null),
        links: json!({
            "self": base,
            "depth_pfm": format!("{base}/depth.pfm"),
            "depth_png": format!("{base}/depth.png"),
            "depth_preview": format!("{base}/depth_preview.png"),
            "confidence": format!("{base}/confidence.png"),
            "report": format!("{base}/report.json"),
            "allfocus": format!("{base}/allfocus.png"),
            "cloud": format!("{base}/cloud.ply"),
            "targets": format!("{base}/targets.json"),
            "stack": format!("{base}/stack.toml"),
            "job": format!("{base}/job.json"),
        }),
    }
}

async fn create_capture(
    State(st): State<AppState>,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, ApiError> {
    let body = body.map_err(|e| ApiError::new(e.status(), e.body_text()))?;
    // A JSON body says so: a form or text/plain POST (what a foreign web page can send
    // without a CORS preflight) is refused. An empty body (all defaults) needs no type.
    if !body.iter().all(u8::is_ascii_whitespace) && !is_json(&headers) {
        return Err(ApiError::field(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "Content-Type",
            "send the JSON body with Content-Type: application/json",
        ));
    }
    let req = request::parse(&body)
        .map_err(|e| ApiError::field(StatusCode::BAD_REQUEST, &e.field, e.message))?;
    let plan = req
        .plan(&st.0.config)
        .map_err(|e| ApiError::field(StatusCode::UNPROCESSABLE_ENTITY, &e.field, e.message))?;
    let key = match headers.get("idempotency-key") {
        Some(v) => {
            let k = v.to_str().map_err(|_| {
                ApiError::field(
                    StatusCode::BAD_REQUEST,
                    "Idempotency-Key",
                    "must be visible ASCII",
                )
            })?;
            if k.is_empty() || k.len() > 200 {
                return Err(ApiError::field(
                    StatusCode::BAD_REQUEST,
                    "Idempotency-Key",
                    "1 … 200 characters",
                ));
            }
            Some(k.to_string())
        }
        None => None,
    };
    // Refuse before creating anything when the queue is full.
    let permit = st.0.queue.try_reserve().map_err(|_| {
        Metrics::inc(&st.0.metrics.captures_rejected);
        let mut resp = ApiError::new(
            StatusCode::TOO_MANY_REQUESTS,
            "capture queue is full; retry later",
        )
        .into_response();
        resp.headers_mut()
            .insert(header::RETRY_AFTER, HeaderValue::from_static("5"));
        resp
    });
    let request_json = serde_json::to_string(&req).unwrap_or_default();
    let frames_total = match &plan.focus {
        crate::acquire::FocusRequest::Positions {
            lens_positions_steps,
        } => lens_positions_steps.len(),
        crate::acquire::FocusRequest::Range { frames, .. } => *frames,
    } as u32;
    if let Some(k) = &key {
        // A repeated key answers with the original capture even when the queue is full; a
        // new key with a full queue creates nothing (no row that would never run).
        if let Some(rec) = st.0.store.find_by_key(k)? {
            return Ok(accepted(&st, rec, StatusCode::OK));
        }
    }
    let permit = match permit {
        Ok(p) => p,
        Err(resp) => return Ok(resp),
    };
    let (rec, created) =
        st.0.store
            .create(&request_json, key.as_deref(), frames_total)?;
    if !created {
        // The same key raced us here: the other request queued it.
        return Ok(accepted(&st, rec, StatusCode::OK));
    }
    Metrics::inc(&st.0.metrics.captures_started);
    permit.send(Job { id: rec.id, plan });
    st.0.events.publish(Event {
        capture: rec.id,
        state: CaptureState::Queued,
        stage: "queued".into(),
        frames_done: 0,
        frames_total,
        error: None,
        step: None,
    });
    Ok(accepted(&st, rec, StatusCode::ACCEPTED))
}

/// A body that, when not empty, says it is JSON and is an object of optional numbers named in
/// `fields` (anything else is a 400 naming the field).
fn number_fields(
    headers: &HeaderMap,
    body: Result<Bytes, BytesRejection>,
    fields: &[&str],
) -> Result<Vec<Option<f64>>, ApiError> {
    let body = body.map_err(|e| ApiError::new(e.status(), e.body_text()))?;
    if body.iter().all(u8::is_ascii_whitespace) {
        return Ok(vec![None; fields.len()]);
    }
    if !is_json(headers) {
        return Err(ApiError::field(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "Content-Type",
            "send the JSON body with Content-Type: application/json",
        ));
    }
    let bad = |field: &str, m: String| ApiError::field(StatusCode::BAD_REQUEST, field, m);
    let value: serde_json::Value =
        serde_json::from_slice(&body).map_err(|e| bad("body", e.to_string()))?;
    let serde_json::Value::Object(map) = value else {
        return Err(bad("body", "expected a JSON object".into()));
    };
    if let Some(k) = map.keys().find(|k| !fields.contains(&k.as_str())) {
        return Err(bad(
            k,
            format!("unknown field; expected one of {}", fields.join(", ")),
        ));
    }
    fields
        .iter()
        .map(|f| match map.get(*f) {
            None | Some(serde_json::Value::Null) => Ok(None),
            Some(v) => v
                .as_f64()
                .map(Some)
                .ok_or_else(|| bad(f, format!("{v}: expected a number"))),
        })
        .collect()
}

async fn get_calibration(State(st): State<AppState>) -> Json<serde_json::Value> {
    Json(json!(st.0.calibration.snapshot()))
}

async fn start_sweep(
    State(st): State<AppState>,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, ApiError> {
    let fields = number_fields(&headers, body, &["distance_m"])?;
    let (lo, hi) = crate::calibrate::TARGET_DISTANCE_M;
    let z = fields[0].ok_or_else(|| {
        ApiError::field(
            StatusCode::BAD_REQUEST,
            "distance_m",
            "the target's distance from the lens (m) is required",
        )
    })?;
    if !(z.is_finite() && (lo..=hi).contains(&z)) {
        return Err(ApiError::field(
            StatusCode::BAD_REQUEST,
            "distance_m",
            format!("{z}: a target distance is {lo} … {hi} m"),
        ));
    }
    st.0.calibration.start(z).map_err(|e| {
        ApiError::new(
            match e {
                super::calibration::SessionError::Busy(_) => StatusCode::CONFLICT,
                super::calibration::SessionError::Closed => StatusCode::SERVICE_UNAVAILABLE,
            },
            e.to_string(),
        )
    })?;
    st.0.events
        .publish_calibration(super::events::CalibrationEvent {
            distance_m: Some(z),
            ..super::events::CalibrationEvent::new("queued")
        });
    Ok((
        StatusCode::ACCEPTED,
        Json(json!(st.0.calibration.snapshot())),
    )
        .into_response())
}

async fn fit_calibration(
    State(st): State<AppState>,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, ApiError> {
    let fields = number_fields(&headers, body, &["max_residual_percent"])?;
    let max = fields[0].unwrap_or(crate::calibrate::MAX_RESIDUAL_PERCENT);
    if !(max.is_finite() && (0.01..=100.0).contains(&max)) {
        return Err(ApiError::field(
            StatusCode::BAD_REQUEST,
            "max_residual_percent",
            format!("{max}: 0.01 … 100"),
        ));
    }
    let (file, summary) = st.0.calibration.fit(max).map_err(|e| match e {
        super::calibration::FitError::Busy(b) => ApiError::new(StatusCode::CONFLICT, b.to_string()),
        super::calibration::FitError::Refused(_) => {
            ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, e.to_string())
        }
    })?;
    let configured = &st.0.config.calibration.file;
    let path = if configured.as_os_str().is_empty() {
        st.0.config.storage.data_dir.join("calibration.toml")
    } else {
        configured.clone()
    };
    let text = file.document("POST /v1/calibrations/fit");
    let tmp = path.with_extension("toml.tmp");
    let written = async {
        tokio::fs::write(&tmp, text).await?;
        tokio::fs::rename(&tmp, &path).await
    }
    .await;
    if let Err(e) = written {
        return Err(ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("writing {}: {e} (the points are kept)", path.display()),
        ));
    }
    st.0.events
        .publish_calibration(super::events::CalibrationEvent::new("fitted"));
    // Captures read calibration.file each time: a file written there is in use at once.
    let active = !configured.as_os_str().is_empty();
    Ok(Json(json!({
        "file": path.display().to_string(),
        "active": active,
        "note": if active { "in use from the next capture" }
                else { "set calibration.file to this path and restart focusd to use it" },
        "fit": summary,
    }))
    .into_response())
}

async fn clear_calibration(State(st): State<AppState>) -> Result<StatusCode, ApiError> {
    st.0.calibration
        .clear()
        .map_err(|e| ApiError::new(StatusCode::CONFLICT, e.to_string()))?;
    st.0.events
        .publish_calibration(super::events::CalibrationEvent::new("cleared"));
    Ok(StatusCode::NO_CONTENT)
}

/// `Content-Type: application/json` (parameters such as `charset` allowed).
fn is_json(headers: &HeaderMap) -> bool {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split(';').next())
        .is_some_and(|t| t.trim().eq_ignore_ascii_case("application/json"))
}

/// Why a capture taken now may not run (devices not ready), for the 202's `warning`.
fn readiness_warning(st: &AppState) -> Option<String> {
    let d = st.0.device.borrow().clone();
    if d.ready {
        return None;
    }
    let brief = |v: &serde_json::Value| match v {
        serde_json::Value::Null => "absent".to_string(),
        serde_json::Value::String(s) => s.clone(),
        v => match v.get("connected").and_then(|c| c.as_bool()) {
            Some(true) => "connected".into(),
            Some(false) => "not connected".into(),
            None => v
                .get("state")
                .and_then(|s| s.as_str())
                .map(str::to_string)
                .unwrap_or_else(|| v.to_string()),
        },
    };
    Some(format!(
        "queued, but the devices are not ready (servo: {}; camera: {}): the capture waits up to \
         30 s for the servo and fails if the camera is still not connected; GET /readyz says \
         when they are",
        brief(&d.servo),
        brief(&d.camera)
    ))
}

fn accepted(st: &AppState, rec: CaptureRecord, status: StatusCode) -> Response {
    let location = format!("/v1/captures/{}", rec.id);
    let mut v = view(st, rec);
    if status == StatusCode::ACCEPTED {
        v.warning = readiness_warning(st);
    }
    let mut resp = (status, Json(v)).into_response();
    if let Ok(v) = HeaderValue::from_str(&location) {
        resp.headers_mut().insert(header::LOCATION, v);
    }
    resp
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ListQuery {
    limit: Option<usize>,
    before: Option<String>,
}

async fn list_captures(
    State(st): State<AppState>,
    q: Result<Query<ListQuery>, QueryRejection>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let Query(q) = q.map_err(|e| ApiError::new(StatusCode::BAD_REQUEST, e.body_text()))?;
    let limit = q.limit.unwrap_or(50);
    if !(1..=1000).contains(&limit) {
        return Err(ApiError::field(
            StatusCode::BAD_REQUEST,
            "limit",
            "use 1 … 1000",
        ));
    }
    let before = q
        .before
        .as_deref()
        .map(CaptureId::parse)
        .transpose()
        .map_err(|e| ApiError::field(StatusCode::BAD_REQUEST, "before", e.to_string()))?;
    let records = st.0.store.list(limit, before)?;
    let next = (records.len() == limit)
        .then(|| records.last().map(|r| r.id.to_string()))
        .flatten();
    // view() reads each capture's timings and camera files.
    let items: Vec<CaptureView> =
        super::db::blocking(|| records.into_iter().map(|r| view(&st, r)).collect());
    Ok(Json(json!({"captures": items, "next_before": next})))
}

async fn get_capture(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<CaptureView>, ApiError> {
    let id = CaptureId::parse(&id)?;
    let rec = st.0.store.get(id)?;
    Ok(Json(super::db::blocking(|| view(&st, rec))))
}

async fn delete_capture(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let id = CaptureId::parse(&id)?;
    let rec = st.0.store.get(id)?;
    if rec.state.is_final() {
        st.0.store.delete(id)?;
        Ok(StatusCode::NO_CONTENT.into_response())
    } else {
        // The orchestrator sees the state at its next step (or, reconstructing, within a
        // fraction of a second) and stops there.
        match st
            .0
            .store
            .set_state(id, CaptureState::Cancelled, Some("cancelled by request"))
        {
            Ok(()) => {}
            Err(StoreError::Transition { from, .. }) => {
                return Err(ApiError::new(
                    StatusCode::CONFLICT,
                    format!("the capture became {from} meanwhile; DELETE again to delete it"),
                ))
            }
            Err(e) => return Err(e.into()),
        }
        st.0.events.publish(Event {
            capture: id,
            state: CaptureState::Cancelled,
            stage: rec.stage,
            frames_done: rec.frames_done,
            frames_total: rec.frames_total,
            error: Some("cancelled by request".into()),
            step: None,
        });
        Ok((
            StatusCode::ACCEPTED,
            Json(json!({"id": id, "state": "cancelled"})),
        )
            .into_response())
    }
}

fn result_file(name: &str) -> Option<(&'static str, &'static str)> {
    RESULTS
        .iter()
        .find(|r| r.0 == name)
        .map(|&(_, file, ty)| (file, ty))
}

/// An index in a URL, in its one spelling: plain decimal, no sign, no leading zeros (so
/// `frames/+0.png` and `frames/00.png` are not a second URL for frame 0).
fn canonical_index(s: &str) -> Option<usize> {
    let plain = !s.is_empty()
        && s.bytes().all(|b| b.is_ascii_digit())
        && (s.len() == 1 || !s.starts_with('0'));
    plain.then(|| s.parse().ok()).flatten()
}

/// A file of a capture that exists: 404 with `missing` when the file is not there (yet),
/// 503 when it cannot be read.
async fn read_capture_file(
    st: &AppState,
    id: CaptureId,
    name: &str,
    missing: impl FnOnce() -> String,
) -> Result<Vec<u8>, ApiError> {
    st.0.store.get(id)?;
    let path = st.0.store.file_path(id, name)?;
    match tokio::fs::read(&path).await {
        Ok(bytes) => Ok(bytes),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            Err(ApiError::new(StatusCode::NOT_FOUND, missing()))
        }
        Err(e) => Err(ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            format!("reading {name}: {e}"),
        )),
    }
}

async fn send_file(
    st: &AppState,
    id: CaptureId,
    name: &str,
    content_type: &'static str,
) -> Result<Response, ApiError> {
    let bytes = read_capture_file(st, id, name, || {
        format!("{name} is not (yet) available for capture {id}")
    })
    .await?;
    Ok(([(header::CONTENT_TYPE, content_type)], Body::from(bytes)).into_response())
}

async fn get_result(
    State(st): State<AppState>,
    Path((id, file)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    let id = CaptureId::parse(&id)?;
    let (name, ty) = result_file(&file).ok_or_else(|| {
        ApiError::field(
            StatusCode::NOT_FOUND,
            "file",
            format!(
                "no result named {file:?}; results: {}",
                RESULTS.iter().map(|r| r.0).collect::<Vec<_>>().join(", ")
            ),
        )
    })?;
    send_file(&st, id, name, ty).await
}

async fn get_frame(
    State(st): State<AppState>,
    Path((id, frame)): Path<(String, String)>,
    q: Result<Query<SizeQuery>, QueryRejection>,
) -> Result<Response, ApiError> {
    let id = CaptureId::parse(&id)?;
    let k = frame
        .strip_suffix(".png")
        .and_then(canonical_index)
        .ok_or_else(|| ApiError::field(StatusCode::NOT_FOUND, "frame", "use frames/{k}.png"))?;
    let name = format!("frame_{k:02}.png");
    let Some(width) = max_width(q)? else {
        return send_file(&st, id, &name, "image/png").await;
    };
    let bytes = read_capture_file(&st, id, &name, || {
        format!("frame {k} is not (yet) available for capture {id}")
    })
    .await?;
    let img = tokio::task::spawn_blocking(move || {
        crate::imageio::decode_image(&bytes, std::path::Path::new(&name))
    })
    .await
    .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, format!("decoder: {e}")))?
    .map_err(|e| ApiError::new(StatusCode::SERVICE_UNAVAILABLE, e.to_string()))?;
    let bytes = encode_off_runtime(img, Some(width), false).await?;
    Ok(([(header::CONTENT_TYPE, "image/png")], Body::from(bytes)).into_response())
}

/// The stack's frames as its manifest lists them: where each was taken and its URL.
async fn list_frames(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let id = CaptureId::parse(&id)?;
    let bytes = read_capture_file(&st, id, "stack.toml", || {
        format!("capture {id} has no stack yet (its frames are listed once acquired)")
    })
    .await?;
    let text = String::from_utf8_lossy(&bytes);
    let manifest = crate::stack::Manifest::from_toml(&text).map_err(|e| {
        ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("stack.toml: {e}"),
        )
    })?;
    let frames: Vec<serde_json::Value> = manifest
        .frames
        .iter()
        .enumerate()
        .map(|(k, f)| {
            json!({
                "index": k,
                "url": format!("/v1/captures/{id}/frames/{k}.png"),
                "focus_distance_m": f.focus_distance_m,
                "focus_index": f.focus_index,
                "lens_position_steps": f.lens_position_steps,
                "scale": f.scale,
                "exposure_us": f.exposure_us,
                "gain_db": f.gain_db,
            })
        })
        .collect();
    Ok(Json(json!({ "frames": frames })))
}

async fn get_target_cloud(
    State(st): State<AppState>,
    Path((id, n)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    let id = CaptureId::parse(&id)?;
    let n = canonical_index(&n).ok_or_else(|| {
        ApiError::field(StatusCode::NOT_FOUND, "n", "target index must be a number")
    })?;
    send_file(
        &st,
        id,
        &format!("targets/{n}/cloud.ply"),
        "application/octet-stream",
    )
    .await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_subscriber_that_falls_behind_is_told_how_much_it_missed_and_to_resync() {
        let (tx, rx) = tokio::sync::broadcast::channel(2);
        for k in 0..5 {
            tx.send(BusEvent::Progress(Event {
                capture: CaptureId::new(),
                state: CaptureState::Acquiring,
                stage: "acquiring".into(),
                frames_done: k,
                frames_total: 5,
                error: None,
                step: None,
            }))
            .unwrap();
        }
        // The sender gone, the stream ends after what the bus still holds.
        drop(tx);
        let body = Sse::new(sse_events(rx)).into_response().into_body();
        let bytes = axum::body::to_bytes(body, 1 << 20).await.unwrap();
        let text = String::from_utf8(bytes.to_vec()).unwrap();
        let events: Vec<(&str, serde_json::Value)> = text
            .split("\n\n")
            .filter(|e| !e.is_empty())
            .map(|e| {
                let field = |name: &str| {
                    e.lines()
                        .find_map(|l| l.strip_prefix(name))
                        .unwrap_or_default()
                };
                let data = serde_json::from_str(field("data: ")).unwrap();
                (field("event: "), data)
            })
            .collect();
        // Three of five were pushed out of a bus of two before it read: it hears that first,
        // then the two the bus kept, in order.
        assert_eq!(events.len(), 3, "{text}");
        assert_eq!(events[0].0, "lagged");
        assert_eq!(events[0].1["missed"], 3);
        assert_eq!(events[0].1["resync"], "/v1/captures");
        assert_eq!(events[1].0, "progress");
        assert_eq!(events[1].1["frames_done"], 3);
        assert_eq!(events[2].1["frames_done"], 4);
    }

    #[test]
    fn indices_in_urls_have_one_spelling() {
        for (s, k) in [("0", 0), ("7", 7), ("12", 12), ("127", 127)] {
            assert_eq!(canonical_index(s), Some(k), "{s}");
        }
        for bad in [
            "",
            "+0",
            "00",
            "01",
            "-1",
            "1a",
            " 1",
            "1.0",
            "99999999999999999999999",
        ] {
            assert_eq!(canonical_index(bad), None, "{bad:?}");
        }
        // Every public result name resolves, aliases to the same file.
        for (name, file, _) in RESULTS {
            assert_eq!(result_file(name).map(|r| r.0), Some(*file));
        }
        assert_eq!(result_file("depth.pfm"), result_file("depth_m.pfm"));
        assert_eq!(result_file("frame_00.png"), None);
    }

    #[test]
    fn token_comparison_is_exact() {
        assert!(constant_time_eq(b"s3cret", b"s3cret"));
        for bad in [&b"s3cre"[..], b"s3cretX", b"", b"S3cret", b"s3cres"] {
            assert!(!constant_time_eq(bad, b"s3cret"), "{bad:?}");
        }
        assert!(constant_time_eq(b"", b""));
    }

    #[test]
    fn host_names_ip_literals_localhost_and_the_allow_list() {
        let allowed = vec!["robot-7.local".to_string()];
        for ok in [
            "127.0.0.1",
            "127.0.0.1:8740",
            "[::1]:8740",
            "[fe80::1]",
            "10.0.0.5:80",
            "localhost:8740",
            "localhost.",
            "ROBOT-7.local:8740",
            "robot-7.local.",
        ] {
            assert!(host_allowed(ok, &allowed), "{ok}");
        }
        for bad in [
            "evil.example",
            "robot-8.local",
            "127.0.0.1.evil.example",
            "",
            "localhost.evil",
        ] {
            assert!(!host_allowed(bad, &allowed), "{bad}");
        }
    }
}
