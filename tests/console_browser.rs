//! The web console in a real browser: Debian's headless chromium, driven over WebDriver
//! (chromedriver), against `focusd demo --keep-running` on the simulated rig. The page loads
//! without console errors, a bad trigger shows the API's message at its field, a capture
//! triggered from the form reaches `done` on screen, the depth page reads metres under the
//! pointer (the same as depth_m.pfm there), and the 3D view draws points. Screenshots go to
//! `target/tmp/console-browser/`.
//!
//! Needs `chromium` and `chromium-driver` (scripts/setup.sh installs them); skipped with a
//! message where they are absent, except under CI, where that is a failure.

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{Ipv4Addr, SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

/// The key under which WebDriver returns an element reference.
const ELEMENT: &str = "element-6066-11e4-a52e-4f735466cecf";

fn find_tool(env: &str, names: &[&str]) -> Option<PathBuf> {
    if let Some(p) = std::env::var_os(env) {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .flat_map(|dir| names.iter().map(move |n| dir.join(n)))
        .find(|p| p.is_file())
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A child killed (and reaped) when dropped; SIGINT first for the demo, so it stops its rig.
struct Guard(Child);

impl Drop for Guard {
    fn drop(&mut self) {
        let _ = Command::new("kill")
            .args(["-INT", &self.0.id().to_string()])
            .status();
        let until = Instant::now() + Duration::from_secs(10);
        while Instant::now() < until {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// One HTTP/1.1 exchange: status and body. The body is read by its Content-Length (or its
/// chunks): chromedriver keeps the connection open whatever the request says.
fn http(addr: SocketAddr, method: &str, path: &str, body: Option<&Value>) -> (u16, Vec<u8>) {
    let s = TcpStream::connect_timeout(&addr, Duration::from_secs(5)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(120))).unwrap();
    let body = body.map(|b| b.to_string()).unwrap_or_default();
    let mut w = &s;
    write!(
        w,
        "{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    let mut r = BufReader::new(&s);
    let mut status_line = String::new();
    r.read_line(&mut status_line).unwrap();
    let status = status_line
        .split_whitespace()
        .nth(1)
        .unwrap()
        .parse()
        .unwrap();
    let (mut length, mut chunked) = (None, false);
    loop {
        let mut line = String::new();
        r.read_line(&mut line).unwrap();
        let line = line.trim_end();
        if line.is_empty() {
            break;
        }
        let (k, v) = line.split_once(':').unwrap_or((line, ""));
        match k.to_ascii_lowercase().as_str() {
            "content-length" => length = v.trim().parse::<usize>().ok(),
            "transfer-encoding" => chunked = v.to_ascii_lowercase().contains("chunked"),
            _ => {}
        }
    }
    let mut out = Vec::new();
    if chunked {
        loop {
            let mut size = String::new();
            r.read_line(&mut size).unwrap();
            let n = usize::from_str_radix(size.trim(), 16).unwrap_or(0);
            if n == 0 {
                break;
            }
            let mut chunk = vec![0; n + 2];
            r.read_exact(&mut chunk).unwrap();
            out.extend_from_slice(&chunk[..n]);
        }
    } else if let Some(n) = length {
        out.resize(n, 0);
        r.read_exact(&mut out).unwrap();
    } else {
        r.read_to_end(&mut out).unwrap();
    }
    (status, out)
}

/// A WebDriver session on chromedriver.
struct Browser {
    driver: SocketAddr,
    session: String,
    _chromedriver: Guard,
}

impl Browser {
    fn start(chromium: &Path, chromedriver: &Path) -> Browser {
        let port = free_port();
        let child = Command::new(chromedriver)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("spawn chromedriver");
        let guard = Guard(child);
        let driver = SocketAddr::from(([127, 0, 0, 1], port));
        let until = Instant::now() + Duration::from_secs(30);
        while TcpStream::connect(driver).is_err() {
            assert!(Instant::now() < until, "chromedriver did not listen");
            std::thread::sleep(Duration::from_millis(100));
        }
        let caps = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": {
                "binary": chromium.display().to_string(),
                "args": ["--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                         "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                         "--window-size=1400,1800"],
            },
            "goog:loggingPrefs": {"browser": "ALL"},
        }}});
        let (status, body) = http(driver, "POST", "/session", Some(&caps));
        let v: Value = serde_json::from_slice(&body).unwrap();
        assert_eq!(status, 200, "new session: {v}");
        Browser {
            driver,
            session: v["value"]["sessionId"].as_str().unwrap().to_string(),
            _chromedriver: guard,
        }
    }

    fn call(&self, method: &str, path: &str, body: Option<Value>) -> Value {
        let url = format!("/session/{}{path}", self.session);
        let body = body.or_else(|| (method == "POST").then(|| json!({})));
        let (status, bytes) = http(self.driver, method, &url, body.as_ref());
        let v: Value = serde_json::from_slice(&bytes).unwrap();
        assert_eq!(status, 200, "{method} {path}: {v}");
        v["value"].clone()
    }

    fn go(&self, url: &str) {
        self.call("POST", "/url", Some(json!({ "url": url })));
    }

    fn js(&self, script: &str, args: Value) -> Value {
        self.call(
            "POST",
            "/execute/sync",
            Some(json!({"script": script, "args": args})),
        )
    }

    fn element(&self, css: &str) -> String {
        let v = self.call(
            "POST",
            "/element",
            Some(json!({"using": "css selector", "value": css})),
        );
        v[ELEMENT].as_str().unwrap().to_string()
    }

    fn text(&self, css: &str) -> String {
        self.js(
            "const e = document.querySelector(arguments[0]); return e ? e.textContent : null;",
            json!([css]),
        )
        .as_str()
        .unwrap_or_default()
        .to_string()
    }

    fn click(&self, css: &str) {
        let e = self.element(css);
        self.call("POST", &format!("/element/{e}/click"), None);
    }

    fn type_into(&self, css: &str, text: &str) {
        let e = self.element(css);
        self.call("POST", &format!("/element/{e}/clear"), None);
        self.call(
            "POST",
            &format!("/element/{e}/value"),
            Some(json!({ "text": text })),
        );
    }

    /// Move the mouse to `(dx, dy)` from the element's centre.
    fn point_at(&self, css: &str, dx: i64, dy: i64) {
        let e = self.element(css);
        self.call(
            "POST",
            "/actions",
            Some(json!({"actions": [{
                "type": "pointer", "id": "mouse", "parameters": {"pointerType": "mouse"},
                "actions": [{"type": "pointerMove", "duration": 0,
                             "origin": {ELEMENT: e}, "x": dx, "y": dy}],
            }]})),
        );
    }

    /// Poll `css`'s text until `pred` holds.
    fn wait_text(&self, css: &str, limit: Duration, pred: impl Fn(&str) -> bool) -> String {
        let until = Instant::now() + limit;
        loop {
            let t = self.text(css);
            if pred(&t) {
                return t;
            }
            assert!(
                Instant::now() < until,
                "{css} still says {t:?} after {limit:?}"
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    fn screenshot(&self, to: &Path) {
        let b64 = self.call("GET", "/screenshot", None);
        std::fs::write(to, base64_decode(b64.as_str().unwrap())).unwrap();
    }

    /// The browser's console messages since the last call.
    fn logs(&self) -> Vec<Value> {
        self.call("POST", "/se/log", Some(json!({"type": "browser"})))
            .as_array()
            .cloned()
            .unwrap_or_default()
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let url = format!("/session/{}", self.session);
        let _ = std::panic::catch_unwind(|| http(self.driver, "DELETE", &url, None));
    }
}

fn base64_decode(s: &str) -> Vec<u8> {
    let val = |c: u8| match c {
        b'A'..=b'Z' => c - b'A',
        b'a'..=b'z' => c - b'a' + 26,
        b'0'..=b'9' => c - b'0' + 52,
        b'+' => 62,
        _ => 63,
    };
    let clean: Vec<u8> = s.bytes().filter(|c| !b"=\r\n".contains(c)).collect();
    let mut out = Vec::with_capacity(clean.len() * 3 / 4);
    for chunk in clean.chunks(4) {
        let mut n = 0u32;
        for (i, &c) in chunk.iter().enumerate() {
            n |= u32::from(val(c)) << (18 - 6 * i);
        }
        out.extend_from_slice(&n.to_be_bytes()[1..chunk.len()]);
    }
    out
}

/// Errors the page logged (SEVERE), other than `allowed` (a substring of the message).
fn severe(logs: &[Value], allowed: &[&str]) -> Vec<String> {
    logs.iter()
        .filter(|l| l["level"] == "SEVERE")
        .map(|l| l["message"].as_str().unwrap_or_default().to_string())
        .filter(|m| !allowed.iter().any(|a| m.contains(a)))
        .collect()
}

#[test]
fn the_console_shows_devices_triggers_a_capture_reads_depth_and_draws_the_cloud() {
    let chromium = find_tool("FOCUSD_CHROMIUM", &["chromium", "chromium-browser"]);
    let chromedriver = find_tool("FOCUSD_CHROMEDRIVER", &["chromedriver"]);
    let (Some(chromium), Some(chromedriver)) = (chromium, chromedriver) else {
        assert!(
            std::env::var_os("CI").is_none(),
            "chromium and chromium-driver are missing: scripts/setup.sh installs them"
        );
        eprintln!("skipped: no chromium / chromedriver (scripts/setup.sh installs them)");
        return;
    };
    let ip = Ipv4Addr::new(127, 0, 0, 96);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let shots = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("console-browser");
    std::fs::create_dir_all(&shots).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let mut demo = Command::new(env!("CARGO_BIN_EXE_focusd"));
    demo.current_dir(env!("CARGO_MANIFEST_DIR"))
        .args([
            "demo",
            "--sensor",
            "256x192",
            "--samples",
            "8",
            "--frames",
            "4",
            "--detector",
            "none",
            "--keep-running",
        ])
        .arg("--camera-ip")
        .arg(ip.to_string())
        .arg("--port")
        .arg(port.to_string())
        .arg("--out")
        .arg(dir.path().join("demo-out"))
        .stdout(Stdio::piped())
        .stderr(Stdio::null());
    let mut child = demo.spawn().expect("spawn focusd demo");
    let stdout = child.stdout.take().unwrap();
    let demo = Guard(child);
    let (tx, lines) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    // The demo runs its capture, then prints the console's URL and stays up.
    let until = Instant::now() + Duration::from_secs(600);
    let url = loop {
        let line = lines
            .recv_timeout(until.saturating_duration_since(Instant::now()))
            .expect("the demo ended or stalled before printing the console's URL");
        if let Some(rest) = line.trim().strip_prefix("console: ") {
            break rest.split_whitespace().next().unwrap().to_string();
        }
    };
    let addr = SocketAddr::from(([127, 0, 0, 1], port));
    assert_eq!(url, format!("http://{addr}/"));

    let b = Browser::start(&chromium, &chromedriver);
    b.go(&url);
    // Devices: ready, the lens position and the camera model from /v1/device.
    b.wait_text("#ready", Duration::from_secs(20), |t| t == "ready");
    let servo = b.wait_text("#servo-table", Duration::from_secs(10), |t| {
        t.contains("lens position")
    });
    assert!(servo.contains("steps"), "{servo}");
    assert!(b.text("#camera-table").contains("Fake"));
    b.wait_text("#link", Duration::from_secs(10), |t| t.contains("live"));
    // The demo's capture is listed, done.
    b.wait_text("#captures tbody", Duration::from_secs(10), |t| {
        t.contains("done")
    });
    // A preview frame on demand.
    b.click("#preview-once");
    b.wait_text("#preview-note", Duration::from_secs(30), |t| {
        t.starts_with("taken")
    });
    let preview_w = b.js(
        "return document.getElementById('preview-img').naturalWidth;",
        json!([]),
    );
    assert_eq!(preview_w, 256, "the preview is the camera's frame");
    b.screenshot(&shots.join("home.png"));
    let load_errors = severe(&b.logs(), &[]);
    assert!(load_errors.is_empty(), "console errors: {load_errors:?}");

    // A bad trigger: the API's own message, at the field.
    let bad = json!({"frames": 1, "outputs": ["depth", "allfocus", "cloud", "targets"]});
    let (status, body) = http(addr, "POST", "/v1/captures", Some(&bad));
    let api_error: Value = serde_json::from_slice(&body).unwrap();
    assert!((400..500).contains(&status), "{api_error}");
    assert_eq!(api_error["error"]["field"], "frames", "{api_error}");
    b.type_into("#trigger-form input[name=frames]", "1");
    b.click("#trigger-submit");
    let shown = b.wait_text(
        "#trigger-form .err[data-for=frames]",
        Duration::from_secs(10),
        |t| !t.is_empty(),
    );
    assert_eq!(shown, api_error["error"]["message"].as_str().unwrap());
    b.screenshot(&shots.join("bad-trigger.png"));

    // A capture from the form reaches done on screen (from the event stream).
    b.type_into("#trigger-form input[name=frames]", "4");
    b.click("#trigger-submit");
    let note = b.wait_text("#trigger-note", Duration::from_secs(10), |t| {
        t.starts_with("capture ")
    });
    let id = note.split_whitespace().nth(1).unwrap().to_string();
    // While it acquires, the camera is the capture's: a preview is refused, never taken
    // between its frames.
    let state = |id: &str| -> Value {
        let (s, b) = http(addr, "GET", &format!("/v1/captures/{id}"), None);
        assert_eq!(s, 200);
        serde_json::from_slice(&b).unwrap()
    };
    let until = Instant::now() + Duration::from_secs(120);
    loop {
        let v = state(&id);
        if v["state"] == "acquiring" && v["progress"]["frame"].as_u64() >= Some(1) {
            break;
        }
        assert!(
            matches!(v["state"].as_str(), Some("queued" | "acquiring")),
            "the capture left acquiring before a frame was seen: {v}"
        );
        assert!(Instant::now() < until, "not acquiring: {v}");
        std::thread::sleep(Duration::from_millis(10));
    }
    let (status, body) = http(addr, "GET", "/v1/device/preview.jpg?max_width=64", None);
    let still = state(&id)["state"] == "acquiring";
    eprintln!("a preview asked during the acquisition: {status} (still acquiring: {still})");
    if still {
        assert_eq!(status, 409, "{}", String::from_utf8_lossy(&body));
    }
    assert_eq!(b.text("#trigger-form .err[data-for=frames]"), "");
    let row = format!("#captures tr[data-id=\"{id}\"] td.state");
    b.wait_text(&row, Duration::from_secs(300), |t| {
        matches!(t, "done" | "failed" | "cancelled")
    });
    assert_eq!(b.text(&row), "done", "{}", b.text("#captures tbody"));

    // Its page: metres under the pointer, equal to depth_m.pfm at that pixel.
    b.go(&format!("{url}#/captures/{id}"));
    b.wait_text("#depth-readout", Duration::from_secs(30), |t| {
        t.starts_with("point at the depth map (")
    });
    b.point_at("#depth", 10, -5);
    let readout = b.wait_text("#depth-readout", Duration::from_secs(5), |t| {
        t.starts_with("x ")
    });
    let (xy, metres) = readout.split_once(": ").unwrap();
    let mut xy = xy
        .split(|c: char| !c.is_ascii_digit())
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().unwrap());
    let (x, y) = (xy.next().unwrap(), xy.next().unwrap());
    let shown_m: f32 = metres.strip_suffix(" m").unwrap().parse().unwrap();
    let (s, pfm) = http(addr, "GET", &format!("/v1/captures/{id}/depth_m.pfm"), None);
    assert_eq!(s, 200);
    let map = focusd::imageio::decode_pfm(&pfm).unwrap();
    let truth = map.data[y * map.width + x];
    assert!(
        (shown_m - truth).abs() < 1e-3,
        "shown {shown_m} m at ({x}, {y}); depth_m.pfm has {truth}"
    );
    // The pointer sat right of and above the centre.
    assert!(x > map.width / 2 && y < map.height / 2, "({x}, {y})");
    // The frames strip has the four frames, with their focus distances.
    let frames = b.wait_text("#frames", Duration::from_secs(10), |t| t.contains("#3"));
    assert!(frames.contains(" m"), "{frames}");

    // The 3D view draws points: pixels other than the background.
    b.wait_text("#cloud-note", Duration::from_secs(30), |t| {
        t.ends_with(" points")
    });
    let drawn = b.js(
        "const c = document.getElementById('cloud');
         const t = document.createElement('canvas');
         t.width = c.width; t.height = c.height;
         const g = t.getContext('2d');
         g.drawImage(c, 0, 0);
         const d = g.getImageData(0, 0, t.width, t.height).data;
         let n = 0;
         for (let i = 0; i < d.length; i += 4) {
           if (Math.abs(d[i] - 11) + Math.abs(d[i + 1] - 13) + Math.abs(d[i + 2] - 16) > 24) n++;
         }
         return [n, t.width * t.height];",
        json!([]),
    );
    let (lit, total) = (drawn[0].as_u64().unwrap(), drawn[1].as_u64().unwrap());
    assert!(
        lit * 100 > total,
        "the cloud canvas is nearly empty: {lit} of {total} pixels drawn"
    );
    b.screenshot(&shots.join("capture.png"));
    b.js(
        "document.getElementById('cloud').scrollIntoView();",
        json!([]),
    );
    b.screenshot(&shots.join("cloud.png"));
    let errors = severe(
        &b.logs(),
        // The bad trigger's answer, which the browser reports as a failed load.
        &["/v1/captures - Failed to load resource: the server responded with a status of 4"],
    );
    assert!(errors.is_empty(), "console errors: {errors:?}");
    drop(b);
    drop(demo);
}

#[test]
fn with_a_token_configured_the_console_asks_for_it_once_and_keeps_it_for_the_tab() {
    let (Some(chromium), Some(chromedriver)) = (
        find_tool("FOCUSD_CHROMIUM", &["chromium", "chromium-browser"]),
        find_tool("FOCUSD_CHROMEDRIVER", &["chromedriver"]),
    ) else {
        assert!(
            std::env::var_os("CI").is_none(),
            "chromium and chromium-driver are missing: scripts/setup.sh installs them"
        );
        eprintln!("skipped: no chromium / chromedriver (scripts/setup.sh installs them)");
        return;
    };
    // No rig: the daemon is up but not ready, which is all this page needs to show.
    let dir = tempfile::tempdir().unwrap();
    let addr = SocketAddr::from(([127, 0, 0, 1], free_port()));
    let serve = Command::new(env!("CARGO_BIN_EXE_focusd"))
        .args(["serve", "--config"])
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/focusd.toml"))
        .env("FOCUSD__SERVER__LISTEN", addr.to_string())
        .env("FOCUSD__SERVER__BEARER_TOKEN", "s3cret-token")
        .env("FOCUSD__STORAGE__DATA_DIR", dir.path().join("data"))
        .env("FOCUSD__SERVO__PORT", dir.path().join("no-such-tty"))
        .env("FOCUSD__CAMERA__DEVICE", "127.0.0.254")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let _serve = Guard(serve);
    let until = Instant::now() + Duration::from_secs(60);
    while TcpStream::connect(addr).is_err() {
        assert!(Instant::now() < until, "focusd serve did not listen");
        std::thread::sleep(Duration::from_millis(100));
    }
    let url = format!("http://{addr}/");
    let b = Browser::start(&chromium, &chromedriver);
    b.go(&url);
    let dialog_open = || {
        b.js("return document.getElementById('auth').open;", json!([]))
            .as_bool()
            .unwrap()
    };
    let wait_dialog = |what: &str| {
        let until = Instant::now() + Duration::from_secs(10);
        while !dialog_open() {
            assert!(Instant::now() < until, "no token dialog {what}");
            std::thread::sleep(Duration::from_millis(100));
        }
    };
    wait_dialog("at first");
    // A wrong token is refused, and asked for again.
    b.type_into("#auth-token", "wrong");
    b.click("#auth-form button[type=submit]");
    b.wait_text("#auth-error", Duration::from_secs(10), |t| {
        t.contains("refused")
    });
    wait_dialog("after a wrong token");
    // And it stays open (no stray close from the first prompt ends it).
    std::thread::sleep(Duration::from_millis(500));
    assert!(dialog_open(), "the dialog closed by itself");
    b.type_into("#auth-token", "s3cret-token");
    b.click("#auth-form button[type=submit]");
    b.wait_text("#ready", Duration::from_secs(10), |t| t == "not ready");
    b.wait_text("#captures tbody", Duration::from_secs(10), |t| {
        t.contains("no captures yet")
    });
    b.wait_text("#link", Duration::from_secs(10), |t| t.contains("live"));
    assert!(!dialog_open());
    // Reloaded in the same tab: not asked again.
    b.go(&url);
    b.wait_text("#ready", Duration::from_secs(10), |t| t == "not ready");
    std::thread::sleep(Duration::from_millis(500));
    assert!(!dialog_open(), "asked for the token again after a reload");
    let errors = severe(&b.logs(), &["the server responded with a status of 401"]);
    assert!(errors.is_empty(), "console errors: {errors:?}");
}
