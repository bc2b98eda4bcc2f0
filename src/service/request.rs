//! The capture trigger (`POST /v1/captures`): parsing with field-naming errors, validation.

use serde::{Deserialize, Serialize};

use crate::acquire::{FocusRequest, Spacing, MAX_FRAMES};
use crate::config::Config;
use crate::products::ReconstructJob;
use crate::reconstruct::Params;

/// A request error that names the offending field.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldError {
    pub field: String,
    pub message: String,
}

/// The body of `POST /v1/captures`; every field is optional (config supplies defaults).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CaptureRequest {
    /// Number of frames over the focus range.
    pub frames: Option<usize>,
    pub focus_near_m: Option<f64>,
    pub focus_far_m: Option<f64>,
    pub spacing: Option<Spacing>,
    /// Explicit lens positions instead of a range.
    pub lens_positions_steps: Option<Vec<i64>>,
    pub exposure_us: Option<f64>,
    pub gain_db: Option<f64>,
    /// `direct` or `lightfield`.
    pub method: Option<String>,
    /// Class filter for the targets (class names); empty or absent: all classes.
    pub targets: Option<Vec<String>>,
    /// Which results to produce; absent: all.
    pub outputs: Option<Vec<Output>>,
    /// Reconstruction settings (see [`ReconstructRequest`]).
    pub reconstruct: Option<ReconstructRequest>,
}

/// Result files a capture may produce.
pub use crate::products::Product as Output;

/// A capture's reconstruction settings: a partial [`ReconstructJob`] (`params`: any of the
/// method's, registration's and stages' parameters, as in `focusd reconstruct --job`;
/// `min_confidence`). Absent fields take the config's and the library's defaults; targets and
/// outputs are the request's own fields.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReconstructRequest {
    pub params: Option<serde_json::Map<String, serde_json::Value>>,
    pub min_confidence: Option<f32>,
}

/// A request with the config's defaults filled in and every value checked.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CapturePlan {
    pub focus: FocusRequest,
    pub exposure_us: f64,
    pub gain_db: f64,
    /// The reconstruction, complete but for its targets' source (known once acquired).
    pub job: ReconstructJob,
}

/// `base` with the request's parameters laid on top; a field of the wrong type or name is
/// named (`reconstruct.params.direct.window_radius`).
fn params_over(
    base: &Params,
    over: &serde_json::Map<String, serde_json::Value>,
) -> Result<Params, FieldError> {
    let mut merged = serde_json::to_value(base)
        .map_err(|e| err("reconstruct", format!("the defaults do not encode: {e}")))?;
    if let serde_json::Value::Object(b) = &mut merged {
        merge_json(b, over);
    }
    serde_path_to_error::deserialize(merged).map_err(|e| {
        let path = format!("reconstruct.params.{}", e.path());
        in_words(&path, e.into_inner())
    })
}

/// `base` with `over`'s fields laid on top, objects merged field by field.
fn merge_json(
    base: &mut serde_json::Map<String, serde_json::Value>,
    over: &serde_json::Map<String, serde_json::Value>,
) {
    for (k, v) in over {
        match (base.get_mut(k), v) {
            (Some(serde_json::Value::Object(b)), serde_json::Value::Object(o)) => merge_json(b, o),
            _ => {
                base.insert(k.clone(), v.clone());
            }
        }
    }
}

fn err(field: &str, message: impl Into<String>) -> FieldError {
    FieldError {
        field: field.into(),
        message: message.into(),
    }
}

const EXAMPLE: &str = r#"{"frames": 17, "focus_near_m": 0.5, "focus_far_m": 2.0}"#;

/// Parse JSON, naming the field at fault (`serde_path_to_error`), in words a user reads: what
/// was expected where, not the parser's token names.
pub fn parse(body: &[u8]) -> Result<CaptureRequest, FieldError> {
    if body.iter().all(u8::is_ascii_whitespace) {
        return Ok(CaptureRequest::default());
    }
    let first = body.iter().find(|b| !b.is_ascii_whitespace());
    // Objects only: serde would also take a struct in its array form (`[5, 0.5, 2.0]`).
    if first != Some(&b'{') {
        let kind = match serde_json::from_slice::<serde_json::Value>(body) {
            Ok(serde_json::Value::Array(_)) => "a list",
            Ok(serde_json::Value::String(_)) => "a string",
            Ok(serde_json::Value::Number(_)) => "a number",
            Ok(serde_json::Value::Bool(_)) => "a boolean",
            Ok(_) => "null",
            Err(_) => "something that is not JSON",
        };
        return Err(err(
            "body",
            format!("must be a JSON object, e.g. {EXAMPLE}; got {kind}"),
        ));
    }
    let de = &mut serde_json::Deserializer::from_slice(body);
    let req: CaptureRequest = serde_path_to_error::deserialize(&mut *de).map_err(|e| {
        let path = e.path().to_string();
        in_words(&path, e.into_inner())
    })?;
    // Nothing but whitespace may follow the object (`{"frames": 5} x` is not a request).
    de.end().map_err(|e| in_words(".", e))?;
    // The reconstruction's parameters, typed now (their ranges are checked by `plan`).
    if let Some(over) = req.reconstruct.as_ref().and_then(|r| r.params.as_ref()) {
        params_over(&Params::default(), over)?;
    }
    Ok(req)
}

/// A parse error as a field and a sentence.
fn in_words(path: &str, inner: serde_json::Error) -> FieldError {
    let (line, column) = (inner.line(), inner.column());
    let raw = inner.to_string();
    // The parser's text without its " at line L column C" suffix.
    let what = raw.split(" at line ").next().unwrap_or(&raw).to_string();
    if inner.is_syntax() || inner.is_eof() {
        return err(
            "body",
            format!(
                "not valid JSON at line {line}, column {column}: {}; send a JSON object, \
                 e.g. {EXAMPLE}",
                syntax_in_words(&what)
            ),
        );
    }
    if let Some(name) = what.strip_prefix("unknown field `") {
        let name = name.split('`').next().unwrap_or("");
        if path.contains('.') {
            // Inside an object: serde's message lists that object's fields.
            return err(
                path,
                format!(
                    "unknown field \"{name}\"{}",
                    what.split_once('`')
                        .and_then(|(_, r)| r.split_once(", "))
                        .map(|(_, r)| format!("; {r}"))
                        .unwrap_or_default()
                ),
            );
        }
        return err(
            name,
            format!(
                "unknown field \"{name}\"; the fields are {}",
                FIELDS.join(", ")
            ),
        );
    }
    let field = if path == "." { "body" } else { path };
    err(field, data_in_words(&what))
}

/// The request's fields, for the unknown-field message.
const FIELDS: [&str; 11] = [
    "frames",
    "focus_near_m",
    "focus_far_m",
    "spacing",
    "lens_positions_steps",
    "exposure_us",
    "gain_db",
    "method",
    "targets",
    "outputs",
    "reconstruct",
];

/// serde_json's syntax messages, said plainly.
fn syntax_in_words(what: &str) -> String {
    match what {
        "expected ident" => "a bare word where a value was expected (strings and keys go in \
                             double quotes; the literals are true, false and null)"
            .into(),
        "key must be a string" => "a key without double quotes (write \"frames\": 17)".into(),
        "trailing comma" => "a comma before a closing bracket or brace".into(),
        "expected `:`" => "a key without a colon and value after it".into(),
        "expected `,` or `}`" => "a missing comma or closing brace between fields".into(),
        "expected `,` or `]`" => "a missing comma or closing bracket in a list".into(),
        "expected value" => "no value where one was expected".into(),
        "trailing characters" => "more text after the JSON object".into(),
        w if w.starts_with("EOF while parsing") => "the body ends before the JSON does".into(),
        w => w.to_string(),
    }
}

/// serde's type messages (`invalid type: string "x", expected usize`), said plainly.
fn data_in_words(what: &str) -> String {
    let plain = |t: &str| -> String {
        match t {
            "usize" | "u32" | "u64" => "a whole number (0 or more)".into(),
            "i64" | "i32" => "a whole number".into(),
            "f64" | "f32" => "a number".into(),
            "a sequence" => "a list [ … ]".into(),
            t if t.starts_with("struct ") => "a JSON object { … }".into(),
            t if t.starts_with("variant identifier") || t.starts_with("one of") => t.into(),
            t => t.to_string(),
        }
    };
    if let Some(rest) = what.strip_prefix("invalid type: ") {
        if let Some((got, expected)) = rest.split_once(", expected ") {
            return format!("expected {}, got {got}", plain(expected));
        }
    }
    if let Some(rest) = what.strip_prefix("invalid value: ") {
        if let Some((got, expected)) = rest.split_once(", expected ") {
            return format!("expected {}, got {got}", plain(expected));
        }
    }
    if let Some(rest) = what.strip_prefix("unknown variant ") {
        return format!("unknown value {rest}");
    }
    what.to_string()
}

impl CaptureRequest {
    /// Fill defaults from the config and check ranges; the first problem is reported.
    pub fn plan(&self, cfg: &Config) -> Result<CapturePlan, FieldError> {
        let focus = match &self.lens_positions_steps {
            Some(positions) => {
                for f in ["frames", "focus_near_m", "focus_far_m", "spacing"] {
                    let set = match f {
                        "frames" => self.frames.is_some(),
                        "focus_near_m" => self.focus_near_m.is_some(),
                        "focus_far_m" => self.focus_far_m.is_some(),
                        _ => self.spacing.is_some(),
                    };
                    if set {
                        return Err(err(
                            f,
                            "give either lens_positions_steps or a focus range, not both",
                        ));
                    }
                }
                if !(3..=MAX_FRAMES).contains(&positions.len()) {
                    return Err(err(
                        "lens_positions_steps",
                        format!("{} positions: use 3 … {MAX_FRAMES}", positions.len()),
                    ));
                }
                FocusRequest::Positions {
                    lens_positions_steps: positions.clone(),
                }
            }
            None => {
                let frames = self.frames.unwrap_or(cfg.capture.frames);
                if !(3..=MAX_FRAMES).contains(&frames) {
                    return Err(err("frames", format!("{frames}: use 3 … {MAX_FRAMES}")));
                }
                let near = self.focus_near_m.unwrap_or(cfg.capture.focus_near_m);
                let far = self.focus_far_m.unwrap_or(cfg.capture.focus_far_m);
                for (f, v) in [("focus_near_m", near), ("focus_far_m", far)] {
                    if !(v.is_finite() && v > 0.0) {
                        return Err(err(f, format!("{v} must be positive")));
                    }
                }
                if far <= near {
                    return Err(err(
                        "focus_far_m",
                        format!("{far} must exceed focus_near_m ({near})"),
                    ));
                }
                FocusRequest::Range {
                    focus_near_m: near,
                    focus_far_m: far,
                    frames,
                    spacing: self.spacing.unwrap_or(cfg.capture.spacing),
                }
            }
        };
        let exposure_us = self.exposure_us.unwrap_or(cfg.camera.exposure_us);
        if !(exposure_us.is_finite() && (1.0..=10_000_000.0).contains(&exposure_us)) {
            return Err(err(
                "exposure_us",
                format!("{exposure_us}: use 1 … 10000000"),
            ));
        }
        let gain_db = self.gain_db.unwrap_or(cfg.camera.gain_db);
        if !(gain_db.is_finite() && (0.0..=48.0).contains(&gain_db)) {
            return Err(err("gain_db", format!("{gain_db}: use 0 … 48")));
        }
        let method = self
            .method
            .clone()
            .unwrap_or_else(|| cfg.reconstruct.method.clone());
        if !matches!(method.as_str(), "direct" | "lightfield") {
            return Err(err(
                "method",
                format!("{method:?}: use \"direct\" or \"lightfield\""),
            ));
        }
        let targets = self.targets.clone().unwrap_or_default();
        if let Some(t) = targets
            .iter()
            .find(|t| t.is_empty() || t.chars().count() > 64)
        {
            return Err(err(
                "targets",
                format!("class name {t:?} must be 1 … 64 characters"),
            ));
        }
        let outputs = self.outputs.clone().unwrap_or_else(|| Output::ALL.to_vec());
        let job = self.job(cfg, &method, targets, outputs)?;
        // Check the focus plan against the calibration now, so the client hears of it at once.
        let cal = cfg
            .calibration()
            .map_err(|e| err("calibration", e.to_string()))?;
        crate::acquire::plan(&focus, &cal).map_err(|e| {
            // Name the end of the range the lens cannot reach.
            let field = match &focus {
                FocusRequest::Positions { .. } => "lens_positions_steps",
                FocusRequest::Range { focus_far_m, .. } if cal.steps_for(*focus_far_m).is_err() => {
                    "focus_far_m"
                }
                FocusRequest::Range { .. } => "focus_near_m",
            };
            err(field, e.to_string())
        })?;
        Ok(CapturePlan {
            focus,
            exposure_us,
            gain_db,
            job,
        })
    }

    /// The reconstruction job: the config's method and registration, the request's settings
    /// laid over them, checked; a bad value names its field (`reconstruct.params.direct.…`).
    fn job(
        &self,
        cfg: &Config,
        method: &str,
        target_classes: Vec<String>,
        outputs: Vec<Output>,
    ) -> Result<ReconstructJob, FieldError> {
        let config_err = |what: &str, e: serde_json::Error| {
            err(what, format!("the config's value is not usable: {e}"))
        };
        let mut params = Params {
            method: serde_json::from_value(serde_json::Value::String(method.into()))
                .map_err(|e| err("method", e.to_string()))?,
            ..Params::default()
        };
        params.registration.mode = serde_json::from_value(serde_json::Value::String(
            cfg.reconstruct.registration.clone(),
        ))
        .map_err(|e| config_err("reconstruct.registration", e))?;
        let over = self.reconstruct.as_ref();
        if let Some(o) = over.and_then(|r| r.params.as_ref()) {
            params = params_over(&params, o)?;
            if o.contains_key("method") && self.method.is_some() {
                return Err(err(
                    "reconstruct.params.method",
                    "give the method once: here or as the request's method",
                ));
            }
        }
        let mut job = ReconstructJob {
            params,
            target_classes,
            outputs,
            ..ReconstructJob::default()
        };
        if let Some(c) = over.and_then(|r| r.min_confidence) {
            job.min_confidence = c;
        }
        job.validate().map_err(|e| {
            let field = format!("reconstruct.{}", e.field);
            err(&field, e.problem)
        })?;
        Ok(job)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> Config {
        Config::load_with_env(Some(std::path::Path::new("config/focusd.toml")), Vec::new()).unwrap()
    }

    #[test]
    fn parse_errors_name_the_field() {
        let e = parse(br#"{"frames": "many"}"#).unwrap_err();
        assert_eq!(e.field, "frames");
        let e = parse(br#"{"frame": 3}"#).unwrap_err();
        assert_eq!(e.field, "frame", "{e:?}");
        let e = parse(br#"{"outputs": ["depth", "hologram"]}"#).unwrap_err();
        assert!(e.field.starts_with("outputs"), "{e:?}");
        let e = parse(b"{not json").unwrap_err();
        assert_eq!(e.field, "body");
        assert!(
            e.message.contains("line 1, column 2") && e.message.contains("double quotes"),
            "{e:?}"
        );
        assert!(!e.message.contains("ident"), "{e:?}");
        let e = parse(br#"{"frames": "many"}"#).unwrap_err();
        assert_eq!(
            e.message,
            r#"expected a whole number (0 or more), got string "many""#
        );
        let e = parse(br#"{"frames": 17,}"#).unwrap_err();
        assert!(e.message.contains("a comma before a closing"), "{e:?}");
        let e = parse(br#"{"frames": 17"#).unwrap_err();
        assert!(e.message.contains("ends before"), "{e:?}");
        let e = parse(br#"[17]"#).unwrap_err();
        assert!(e.message.contains("a JSON object"), "{e:?}");
        let e = parse(br#"{"framez": 3}"#).unwrap_err();
        assert_eq!(e.field, "framez");
        assert!(e.message.contains("the fields are frames,"), "{e:?}");
        assert_eq!(parse(b"").unwrap(), CaptureRequest::default());
    }

    #[test]
    fn only_one_json_object_is_a_request() {
        // Trailing text after the object, and the struct's array form, are refused.
        for bad in [
            &br#"{"frames": 5} x"#[..],
            br#"{"frames": 5}{"frames": 6}"#,
            br#"[5, 0.5, 2.0]"#,
            br#"[5, 0.5, 2.0] x"#,
            b"5",
            b"null",
        ] {
            let e = parse(bad).unwrap_err();
            assert_eq!(e.field, "body", "{}: {e:?}", String::from_utf8_lossy(bad));
        }
        let e = parse(br#"{"frames": 5} x"#).unwrap_err();
        assert!(
            e.message.contains("more text after the JSON object"),
            "{e:?}"
        );
        // Whitespace around the object is fine.
        assert_eq!(parse(b" {\"frames\": 5}\n\t ").unwrap().frames, Some(5));
    }

    #[test]
    fn defaults_and_ranges() {
        let cfg = cfg();
        let plan = CaptureRequest::default().plan(&cfg).unwrap();
        assert_eq!(
            serde_json::to_value(plan.job.params.method).unwrap(),
            cfg.reconstruct.method.as_str()
        );
        let bad = |json: &[u8]| parse(json).unwrap().plan(&cfg).unwrap_err().field;
        assert_eq!(bad(br#"{"frames": 2}"#), "frames");
        assert_eq!(bad(br#"{"exposure_us": 0}"#), "exposure_us");
        assert_eq!(bad(br#"{"gain_db": 100}"#), "gain_db");
        assert_eq!(bad(br#"{"method": "magic"}"#), "method");
        assert_eq!(
            bad(br#"{"focus_near_m": 2, "focus_far_m": 1}"#),
            "focus_far_m"
        );
        assert_eq!(bad(br#"{"focus_near_m": 0.01}"#), "focus_near_m");
        // Beyond the calibration's far end: the far end is named.
        assert_eq!(bad(br#"{"focus_far_m": 1000}"#), "focus_far_m");
        assert_eq!(
            bad(br#"{"lens_positions_steps": [100, 200]}"#),
            "lens_positions_steps"
        );
        assert_eq!(
            bad(br#"{"lens_positions_steps": [100, 200, 300], "frames": 3}"#),
            "frames"
        );
        assert!(parse(br#"{"lens_positions_steps": [100, 200, 400]}"#)
            .unwrap()
            .plan(&cfg)
            .is_ok());
        // Class names are 1 … 64 characters, as the OpenAPI schema's maxLength counts them
        // (characters, not UTF-8 bytes).
        let targets = |name: String| {
            let body = serde_json::json!({ "targets": [name] }).to_string();
            parse(body.as_bytes()).unwrap().plan(&cfg).map(|_| ())
        };
        assert!(targets("é".repeat(64)).is_ok());
        assert_eq!(targets("é".repeat(65)).unwrap_err().field, "targets");
        assert_eq!(targets(String::new()).unwrap_err().field, "targets");
    }

    #[test]
    fn reconstruction_settings_reach_the_job_and_bad_ones_are_named() {
        let cfg = cfg();
        let body = br#"{"method": "direct", "targets": ["cup"], "outputs": ["depth", "cloud"],
                        "reconstruct": {"params": {"direct": {"window_radius": 3},
                                                   "registration": {"iterations": 6}},
                                        "min_confidence": 0.5}}"#;
        let job = parse(body).unwrap().plan(&cfg).unwrap().job;
        assert_eq!(job.params.direct.window_radius, 3);
        assert_eq!(job.params.registration.iterations, 6);
        // The fields not given keep the config's and the library's values.
        let defaults = Params::default();
        assert_eq!(job.params.direct.coarse_gain, defaults.direct.coarse_gain);
        assert_eq!(
            serde_json::to_value(job.params.registration.mode).unwrap(),
            cfg.reconstruct.registration.as_str()
        );
        assert_eq!(job.min_confidence, 0.5);
        assert_eq!(job.target_classes, ["cup"]);
        assert_eq!(job.outputs, [Output::Depth, Output::Cloud]);
        // Wrong types and names: 400 at parse, naming the nested field.
        let e = parse(br#"{"reconstruct": {"params": {"direct": {"window_radius": "x"}}}}"#)
            .unwrap_err();
        assert_eq!(e.field, "reconstruct.params.direct.window_radius", "{e:?}");
        assert!(e.message.contains("whole number"), "{e:?}");
        let e = parse(br#"{"reconstruct": {"params": {"direct": {"gain": 1}}}}"#).unwrap_err();
        // (Joined: a dotted literal here would read as a config key to tests/config_keys.rs.)
        assert_eq!(
            e.field,
            ["reconstruct", "params", "direct", "gain"].join(".")
        );
        assert!(
            e.message.contains("\"gain\"") && e.message.contains("coarse_gain"),
            "{e:?}"
        );
        let e = parse(br#"{"reconstruct": {"threshold": 1}}"#).unwrap_err();
        assert!(e.field.starts_with("reconstruct"), "{e:?}");
        // Out of range: refused by the plan, naming the field.
        let bad = |json: &[u8]| parse(json).unwrap().plan(&cfg).unwrap_err().field;
        assert_eq!(
            bad(br#"{"reconstruct": {"params": {"direct": {"window_radius": 0}}}}"#),
            "reconstruct.params.direct.window_radius"
        );
        assert_eq!(
            bad(br#"{"reconstruct": {"params": {"disparity": {"tv_iterations": 1000000000}}}}"#),
            "reconstruct.params.disparity.tv_iterations"
        );
        assert_eq!(
            bad(br#"{"reconstruct": {"min_confidence": 2}}"#),
            "reconstruct.min_confidence"
        );
        assert_eq!(
            bad(br#"{"method": "direct", "reconstruct": {"params": {"method": "lightfield"}}}"#),
            "reconstruct.params.method"
        );
    }
}
