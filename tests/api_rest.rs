//! The REST API over real HTTP on loopback: routes = OpenAPI, bad requests, queue, auth.

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::sync::Arc;
use std::time::Duration;

use focusd::config::Config;
use focusd::service::api::{self, AppState, DeviceState, Inner, Job, ROUTES};
use focusd::service::events::Bus;
use focusd::service::metrics::Metrics;
use focusd::service::server;
use focusd::store::Store;
use tokio::sync::{mpsc, watch};

struct Server {
    addr: SocketAddr,
    _dir: tempfile::TempDir,
    /// Held so queued jobs stay queued (no orchestrator in these tests).
    _queue: mpsc::Receiver<Job>,
    _sweeps: mpsc::Receiver<focusd::service::calibration::SweepJob>,
}

fn start(token: &str, queue_capacity: usize) -> Server {
    start_with(token, queue_capacity, &[])
}

/// A server with more `FOCUSD__SERVER__*` settings (name without the prefix, value).
fn start_with(token: &str, queue_capacity: usize, server_env: &[(&str, &str)]) -> Server {
    let dir = tempfile::tempdir().unwrap();
    let mut env = vec![
        (
            "FOCUSD__SERVER__BEARER_TOKEN".to_string(),
            token.to_string(),
        ),
        (
            "FOCUSD__SERVER__MAX_BODY_BYTES".to_string(),
            "4096".to_string(),
        ),
    ];
    for (k, v) in server_env {
        env.push((format!("FOCUSD__SERVER__{k}"), v.to_string()));
    }
    let config =
        Config::load_with_env(Some(std::path::Path::new("config/focusd.toml")), env).unwrap();
    let cfg_server = config.server.clone();
    let store = Arc::new(Store::open(dir.path()).unwrap());
    let (tx, rx) = mpsc::channel(queue_capacity);
    let (_dev_tx, dev_rx) = watch::channel(DeviceState::default());
    let (calibration, sweeps) = focusd::service::calibration::Session::new();
    let state = AppState::new(Inner {
        config,
        store: focusd::service::db::Db::new(store),
        events: Bus::new(64),
        metrics: Arc::new(Metrics::new()),
        queue: tx,
        device: dev_rx,
        calibration,
        // No camera task: previews answer 503.
        preview: api::Previews::new(mpsc::channel(1).0),
    });
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    listener.set_nonblocking(true).unwrap();
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async move {
            let _keep = _dev_tx;
            let listener = tokio::net::TcpListener::from_std(listener).unwrap();
            let limits = server::Limits {
                header_timeout: Duration::from_millis(cfg_server.header_timeout_ms),
                max_connections: cfg_server.max_connections,
            };
            server::run(listener, api::router(state), limits, std::future::pending()).await;
        });
    });
    Server {
        addr,
        _dir: dir,
        _queue: rx,
        _sweeps: sweeps,
    }
}

struct Reply {
    status: u16,
    headers: String,
    body: String,
}

impl Reply {
    fn json(&self) -> serde_json::Value {
        serde_json::from_str(&self.body).unwrap_or_else(|e| panic!("{e}: {}", self.body))
    }
}

fn http(s: &Server, method: &str, path: &str, headers: &[(&str, &str)], body: &[u8]) -> Reply {
    let mut stream = TcpStream::connect(s.addr).unwrap();
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    if !headers.iter().any(|(k, _)| k.eq_ignore_ascii_case("host")) {
        req.push_str("Host: localhost\r\n");
    }
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    req.push_str("\r\n");
    stream.write_all(req.as_bytes()).unwrap();
    stream.write_all(body).unwrap();
    let mut raw = Vec::new();
    stream.read_to_end(&mut raw).unwrap();
    let text = String::from_utf8_lossy(&raw).into_owned();
    let (head, body) = text.split_once("\r\n\r\n").unwrap_or((&text, ""));
    let status = head.split(' ').nth(1).unwrap().parse().unwrap();
    // Undo chunked encoding where used (small bodies: one chunk).
    let body = if head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked")
    {
        let mut out = String::new();
        let mut rest = body;
        while let Some((size, after)) = rest.split_once("\r\n") {
            let n = usize::from_str_radix(size.trim(), 16).unwrap_or(0);
            if n == 0 {
                break;
            }
            out.push_str(&after[..n]);
            rest = &after[n + 2..];
        }
        out
    } else {
        body.to_string()
    };
    Reply {
        status,
        headers: head.to_string(),
        body,
    }
}

fn get(s: &Server, path: &str) -> Reply {
    http(s, "GET", path, &[], b"")
}

fn post(s: &Server, body: &str) -> Reply {
    http(
        s,
        "POST",
        "/v1/captures",
        &[("Content-Type", "application/json")],
        body.as_bytes(),
    )
}

#[test]
fn openapi_lists_exactly_the_routes_and_every_route_answers() {
    let s = start("", 4);
    let doc = get(&s, "/v1/openapi.json").json();
    let mut documented: Vec<(String, String)> = Vec::new();
    for (path, ops) in doc["paths"].as_object().unwrap() {
        for method in ops.as_object().unwrap().keys() {
            documented.push((method.clone(), path.clone()));
        }
    }
    let mut routes: Vec<(String, String)> = ROUTES
        .iter()
        .map(|r| (r.method.to_string(), r.path.to_string()))
        .collect();
    documented.sort();
    routes.sort();
    assert_eq!(documented, routes);
    let id = "0190d1b2-0000-7000-8000-000000000000";
    for r in ROUTES {
        if r.path == "/v1/events" {
            continue; // a stream that never ends
        }
        let path = r
            .path
            .replace("{id}", id)
            .replace("{file}", "depth.pfm")
            .replace("{frame}", "0.png")
            .replace("{n}", "0");
        let reply = http(&s, &r.method.to_ascii_uppercase(), &path, &[], b"");
        assert!(
            !reply.body.contains("no such route"),
            "{} {path}: {}",
            r.method,
            reply.body
        );
    }
    let reply = get(&s, "/v1/nothing");
    assert_eq!(reply.status, 404);
    assert!(reply.json()["error"]["message"]
        .as_str()
        .unwrap()
        .contains("no such route"));
}

#[test]
fn health_readiness_and_metrics() {
    let s = start("", 4);
    assert_eq!(get(&s, "/healthz").status, 200);
    let ready = get(&s, "/readyz");
    assert_eq!(ready.status, 503, "no devices connected");
    assert_eq!(ready.json()["ready"], false);
    let m = get(&s, "/metrics");
    assert_eq!(m.status, 200);
    assert!(
        m.body.contains("focusd_captures_started_total 0"),
        "{}",
        m.body
    );
}

#[test]
fn bad_requests_get_4xx_json_naming_the_field() {
    let s = start("", 4);
    let cases: &[(&str, u16, &str)] = &[
        ("{not json", 400, ""),
        (r#"{"frames": "many"}"#, 400, "frames"),
        (r#"{"framez": 3}"#, 400, "framez"),
        (r#"{"frames": 1}"#, 422, "frames"),
        (r#"{"exposure_us": -1}"#, 422, "exposure_us"),
        (r#"{"gain_db": 99}"#, 422, "gain_db"),
        (r#"{"method": "guess"}"#, 422, "method"),
        (
            r#"{"focus_near_m": 3, "focus_far_m": 1}"#,
            422,
            "focus_far_m",
        ),
        (
            r#"{"lens_positions_steps": [1, 2]}"#,
            422,
            "lens_positions_steps",
        ),
        (r#"{"outputs": ["everything"]}"#, 400, "outputs[0]"),
    ];
    for (body, status, field) in cases {
        let reply = post(&s, body);
        assert_eq!(reply.status, *status, "{body}: {}", reply.body);
        let err = &reply.json()["error"];
        assert!(err["message"].is_string(), "{body}");
        if !field.is_empty() {
            assert_eq!(err["field"], *field, "{body}: {}", reply.body);
        }
    }
    let big = format!("{{\"targets\": [\"{}\"]}}", "x".repeat(8000));
    let reply = post(&s, &big);
    assert_eq!(reply.status, 413, "{}", reply.body);
    assert!(reply.json()["error"]["message"].is_string());
    let bad_id = get(&s, "/v1/captures/..%2F..%2Fetc");
    assert_eq!(bad_id.status, 400);
    assert_eq!(bad_id.json()["error"]["field"], "id");
    assert_eq!(
        get(&s, "/v1/captures/0190d1b2-0000-7000-8000-000000000000").status,
        404
    );
    assert_eq!(get(&s, "/v1/captures?limit=0").status, 400);
    assert_eq!(get(&s, "/v1/captures?bogus=1").status, 400);
}

#[test]
fn triggers_queue_and_idempotency() {
    let s = start("", 1);
    let a = post(&s, r#"{"frames": 5}"#);
    assert_eq!(a.status, 202, "{}", a.body);
    // No devices here: the 202 says the capture cannot run yet, and why.
    let warning = a.json()["warning"].as_str().unwrap_or("").to_string();
    assert!(
        warning.contains("not ready") && warning.contains("/readyz"),
        "{}",
        a.body
    );
    let id = a.json()["id"].as_str().unwrap().to_string();
    assert!(
        a.headers.contains(&format!("/v1/captures/{id}")),
        "Location: {}",
        a.headers
    );
    // Queue of one, nobody consuming: the next trigger is refused.
    let b = post(&s, "{}");
    assert_eq!(b.status, 429, "{}", b.body);
    // A repeated Idempotency-Key answers with its capture, not a new one.
    let s2 = start("", 4);
    let k = [
        ("Idempotency-Key", "abc-123"),
        ("Content-Type", "application/json"),
    ];
    let first = http(&s2, "POST", "/v1/captures", &k, b"{}");
    let again = http(&s2, "POST", "/v1/captures", &k, b"{}");
    assert_eq!(first.status, 202);
    assert_eq!(again.status, 200);
    assert_eq!(first.json()["id"], again.json()["id"]);
    let list = get(&s2, "/v1/captures").json();
    assert_eq!(list["captures"].as_array().unwrap().len(), 1);
    let got = get(&s, &format!("/v1/captures/{id}")).json();
    assert_eq!(got["state"], "queued");
    assert_eq!(got["progress"]["of"], 5);
    // Cancel while queued, then delete.
    let del = http(&s, "DELETE", &format!("/v1/captures/{id}"), &[], b"");
    assert_eq!(del.status, 202);
    assert_eq!(
        get(&s, &format!("/v1/captures/{id}")).json()["state"],
        "cancelled"
    );
    assert_eq!(
        http(&s, "DELETE", &format!("/v1/captures/{id}"), &[], b"").status,
        204
    );
    assert_eq!(get(&s, &format!("/v1/captures/{id}")).status, 404);
}

#[test]
fn bearer_token_is_enforced() {
    let s = start("s3cret", 4);
    assert_eq!(get(&s, "/healthz").status, 200);
    assert_eq!(get(&s, "/v1/captures").status, 401);
    let wrong = http(
        &s,
        "GET",
        "/v1/captures",
        &[("Authorization", "Bearer nope")],
        b"",
    );
    assert_eq!(wrong.status, 401);
    let right = http(
        &s,
        "GET",
        "/v1/captures",
        &[("Authorization", "Bearer s3cret")],
        b"",
    );
    assert_eq!(right.status, 200);
}

#[test]
fn the_console_is_served_without_the_token_and_keeps_to_its_own_files() {
    let s = start("s3cret", 4);
    let page = get(&s, "/");
    assert_eq!(page.status, 200, "{}", page.body);
    let head = page.headers.to_ascii_lowercase();
    assert!(head.contains("content-type: text/html"), "{head}");
    assert!(
        head.contains("content-security-policy: default-src 'self'"),
        "{head}"
    );
    assert!(page.body.contains("/console/console.js"));
    let js = get(&s, "/console/console.js");
    assert_eq!(js.status, 200);
    assert!(js
        .headers
        .to_ascii_lowercase()
        .contains("content-type: text/javascript"));
    let missing = get(&s, "/console/../config/focusd.toml");
    assert_eq!(missing.status, 404, "{}", missing.body);
    assert_eq!(
        get(&s, "/console/secrets.txt").json()["error"]["field"],
        "file"
    );
    // The data the console shows still needs the token.
    assert_eq!(get(&s, "/v1/device").status, 401);
    assert_eq!(get(&s, "/v1/device/preview.jpg").status, 401);
}

#[test]
fn previews_and_thumbnails_refuse_bad_sizes_and_say_when_no_camera_answers() {
    let s = start("", 4);
    let none = get(&s, "/v1/device/preview.jpg");
    assert_eq!(none.status, 503, "{}", none.body);
    assert!(none.json()["error"]["message"]
        .as_str()
        .unwrap()
        .contains("camera"));
    for bad in ["max_width=3", "max_width=99999", "max_width=wide", "size=3"] {
        let r = get(&s, &format!("/v1/device/preview.jpg?{bad}"));
        assert_eq!(r.status, 400, "{bad}: {}", r.body);
    }
    let id = "0190d1b2-0000-7000-8000-000000000000";
    let r = get(&s, &format!("/v1/captures/{id}/frames/0.png?max_width=2"));
    assert_eq!(r.status, 400, "{}", r.body);
    assert_eq!(r.json()["error"]["field"], "max_width");
    assert_eq!(get(&s, &format!("/v1/captures/{id}/frames")).status, 404);
}

#[test]
fn a_full_queue_creates_nothing_even_with_an_idempotency_key() {
    let s = start("", 1);
    assert_eq!(post(&s, "{}").status, 202);
    let k = [
        ("Idempotency-Key", "while-full"),
        ("Content-Type", "application/json"),
    ];
    for _ in 0..2 {
        // Refused, with when to come back; and the refusal stored no row that would answer
        // the retry with 200 and then never run.
        let r = http(&s, "POST", "/v1/captures", &k, b"{}");
        assert_eq!(r.status, 429, "{}", r.body);
        assert!(
            r.headers.to_ascii_lowercase().contains("retry-after: 5"),
            "{}",
            r.headers
        );
        assert!(r.json()["error"]["message"].is_string());
    }
    let list = get(&s, "/v1/captures").json();
    assert_eq!(list["captures"].as_array().unwrap().len(), 1, "{list}");
}

#[test]
fn only_a_json_object_with_its_content_type_is_a_trigger() {
    let s = start("", 8);
    for body in [
        r#"{"frames": 5} x"#,
        r#"[5, 0.5, 2.0]"#,
        r#"{"frames": 5}{}"#,
    ] {
        let r = post(&s, body);
        assert_eq!(r.status, 400, "{body}: {}", r.body);
        assert_eq!(r.json()["error"]["field"], "body", "{body}");
    }
    // What a foreign page can POST without a preflight: refused.
    for ct in [
        Some("text/plain"),
        Some("application/x-www-form-urlencoded"),
        None,
    ] {
        let mut h = vec![];
        if let Some(ct) = ct {
            h.push(("Content-Type", ct));
        }
        let r = http(&s, "POST", "/v1/captures", &h, br#"{"frames": 5}"#);
        assert_eq!(r.status, 415, "{ct:?}: {}", r.body);
        assert_eq!(r.json()["error"]["field"], "Content-Type");
    }
    let r = http(
        &s,
        "POST",
        "/v1/captures",
        &[("Content-Type", "application/json; charset=utf-8")],
        br#"{"frames": 5}"#,
    );
    assert_eq!(r.status, 202, "{}", r.body);
    // An empty body is all defaults and needs no type.
    assert_eq!(http(&s, "POST", "/v1/captures", &[], b"").status, 202);
    assert_eq!(
        get(&s, "/v1/captures").json()["captures"]
            .as_array()
            .unwrap()
            .len(),
        2
    );
}

#[test]
fn wrong_methods_get_json_405_with_allow() {
    let s = start("", 4);
    let r = http(&s, "PUT", "/v1/captures", &[], b"");
    assert_eq!(r.status, 405, "{}", r.body);
    let allow = r
        .headers
        .lines()
        .find(|l| l.to_ascii_lowercase().starts_with("allow:"))
        .unwrap_or_else(|| panic!("no Allow: {}", r.headers))
        .to_ascii_uppercase();
    assert!(allow.contains("GET") && allow.contains("POST"), "{allow}");
    let msg = r.json()["error"]["message"].as_str().unwrap().to_string();
    assert!(msg.contains("PUT") && msg.contains("POST"), "{msg}");
    assert_eq!(
        http(&s, "PATCH", "/healthz", &[], b"").json()["error"]["status"],
        405
    );
}

#[test]
fn only_this_daemons_host_names_are_answered() {
    let s = start("", 4);
    for host in [
        "127.0.0.1:8740",
        "localhost",
        "[::1]:8740",
        "192.168.1.20",
        "LOCALHOST:1",
    ] {
        let r = http(&s, "GET", "/v1/captures", &[("Host", host)], b"");
        assert_eq!(r.status, 200, "{host}: {}", r.body);
    }
    // A DNS-rebinding page: its own name in Host.
    for host in [
        "attacker.example",
        "attacker.example:8740",
        "localhost.attacker.example",
    ] {
        let r = http(&s, "GET", "/v1/captures", &[("Host", host)], b"");
        assert_eq!(r.status, 421, "{host}: {}", r.body);
        assert!(r.json()["error"]["message"]
            .as_str()
            .unwrap()
            .contains("server.allowed_hosts"));
    }
}

#[test]
fn the_bearer_scheme_is_case_insensitive_and_the_token_exact() {
    let s = start("s3cret", 4);
    for (auth, status) in [
        ("bearer s3cret", 200),
        ("BEARER s3cret", 200),
        ("Bearer s3cre", 401),
        ("Bearer s3cretX", 401),
        ("Bearer ", 401),
        ("Basic s3cret", 401),
        ("s3cret", 401),
    ] {
        let r = http(&s, "GET", "/v1/captures", &[("Authorization", auth)], b"");
        assert_eq!(r.status, status, "{auth:?}: {}", r.body);
    }
}

/// Reads until the server closes the connection or `limit` passes; the bytes, and whether it
/// closed.
fn read_until_closed(s: &mut TcpStream, limit: Duration) -> (String, bool) {
    s.set_read_timeout(Some(limit)).unwrap();
    let mut out = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        match s.read(&mut buf) {
            Ok(0) => return (String::from_utf8_lossy(&out).into_owned(), true),
            Ok(n) => out.extend_from_slice(&buf[..n]),
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset => {
                return (String::from_utf8_lossy(&out).into_owned(), true)
            }
            Err(_) => return (String::from_utf8_lossy(&out).into_owned(), false),
        }
    }
}

#[test]
fn slow_clients_are_cut_off_and_connections_are_capped() {
    let s = start_with(
        "",
        4,
        &[
            ("HEADER_TIMEOUT_MS", "800"),
            ("BODY_TIMEOUT_MS", "800"),
            ("MAX_CONNECTIONS", "2"),
        ],
    );
    // Headers that never end: the connection is closed (hyper answers 408 or just closes).
    let mut slow = TcpStream::connect(s.addr).unwrap();
    slow.write_all(b"GET /v1/captures HTTP/1.1\r\nHost: localhost\r\n")
        .unwrap();
    let (_, closed) = read_until_closed(&mut slow, Duration::from_secs(20));
    assert!(closed, "a connection with unfinished headers stayed open");
    // A body shorter than it says: 408 in JSON.
    let mut short = TcpStream::connect(s.addr).unwrap();
    short
        .write_all(
            b"POST /v1/captures HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n{\"frames\"",
        )
        .unwrap();
    let (reply, _) = read_until_closed(&mut short, Duration::from_secs(20));
    assert!(reply.starts_with("HTTP/1.1 408"), "{reply}");
    assert!(reply.contains("server.body_timeout_ms"), "{reply}");
    // A huge declared length: 413 before any of it is sent.
    let mut huge = TcpStream::connect(s.addr).unwrap();
    huge.write_all(
        b"POST /v1/captures HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\nContent-Length: 1000000000\r\n\r\n",
    )
    .unwrap();
    let (reply, _) = read_until_closed(&mut huge, Duration::from_secs(20));
    assert!(reply.starts_with("HTTP/1.1 413"), "{reply}");
    drop((slow, short, huge));
    // Two idle connections take both slots: a third request waits for one of them to go
    // (cut off by the header deadline), then is answered.
    std::thread::sleep(Duration::from_millis(300));
    let idle: Vec<TcpStream> = (0..2)
        .map(|_| TcpStream::connect(s.addr).unwrap())
        .collect();
    std::thread::sleep(Duration::from_millis(100));
    let mut third = TcpStream::connect(s.addr).unwrap();
    third
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")
        .unwrap();
    third
        .set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let mut buf = [0u8; 64];
    assert!(
        third.read(&mut buf).is_err(),
        "answered while both slots were taken"
    );
    let (reply, _) = read_until_closed(&mut third, Duration::from_secs(20));
    assert!(reply.starts_with("HTTP/1.1 200"), "{reply}");
    drop(idle);
}

fn send(s: &Server, method: &str, path: &str, body: &str) -> Reply {
    http(
        s,
        method,
        path,
        &[("Content-Type", "application/json")],
        body.as_bytes(),
    )
}

#[test]
fn calibration_sweeps_one_at_a_time_and_refuses_bad_input_and_early_fits() {
    let s = start("", 4);
    let v = get(&s, "/v1/calibrations").json();
    assert_eq!(v["points"], serde_json::json!([]));
    assert!(v["sweeping"].is_null());
    // Nothing measured: the fit is refused with the reason.
    let r = send(&s, "POST", "/v1/calibrations/fit", "");
    assert_eq!(r.status, 422, "{}", r.body);
    assert!(r.body.contains("at least 4"), "{}", r.body);
    // Bad sweep requests name the field.
    for (body, field) in [
        ("", "distance_m"),
        (r#"{"distance_m": -1}"#, "distance_m"),
        (r#"{"distance_m": 1e9}"#, "distance_m"),
        (r#"{"distance_m": "far"}"#, "distance_m"),
        (r#"{"distance": 1.0}"#, "distance"),
        ("[1.0]", "body"),
    ] {
        let r = send(&s, "POST", "/v1/calibrations", body);
        assert_eq!(r.status, 400, "{body}: {}", r.body);
        assert_eq!(r.json()["error"]["field"], field, "{body}: {}", r.body);
    }
    let r = send(
        &s,
        "POST",
        "/v1/calibrations/fit",
        r#"{"max_residual_percent": 0}"#,
    );
    assert_eq!(r.status, 400, "{}", r.body);
    // A sweep is queued (no orchestrator here: it stays running); everything else waits.
    let r = send(&s, "POST", "/v1/calibrations", r#"{"distance_m": 1.2}"#);
    assert_eq!(r.status, 202, "{}", r.body);
    assert_eq!(r.json()["sweeping"], 1.2);
    let r = send(&s, "POST", "/v1/calibrations", r#"{"distance_m": 2.0}"#);
    assert_eq!(r.status, 409, "{}", r.body);
    assert!(r.body.contains("1.2 m is running"), "{}", r.body);
    assert_eq!(send(&s, "DELETE", "/v1/calibrations", "").status, 409);
    assert_eq!(send(&s, "POST", "/v1/calibrations/fit", "").status, 409);
    assert_eq!(get(&s, "/v1/calibrations").json()["sweeping"], 1.2);
    // A form post (what a foreign page can send) is no calibration.
    let r = http(
        &s,
        "POST",
        "/v1/calibrations",
        &[("Content-Type", "text/plain")],
        br#"{"distance_m": 1.0}"#,
    );
    assert_eq!(r.status, 415, "{}", r.body);
}
