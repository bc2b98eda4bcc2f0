//! Every configuration key that a message in the source names (`section.key` in a string
//! literal) exists: in the daemon's config (`config/focusd.toml` with its defaults), in the
//! stack manifest (`stack.toml`), in a detector's model config or in a simulator scene. A message that names a key
//! the user cannot find sends them looking for nothing at 3 a.m.

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use focusd::stack::{CameraManifest, FrameManifest, Manifest, TruthManifest};

fn collect(prefix: &str, v: &toml::Value, out: &mut BTreeSet<String>) {
    match v {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                out.insert(key.clone());
                collect(&key, v, out);
            }
        }
        toml::Value::Array(a) => a.iter().for_each(|v| collect(prefix, v, out)),
        _ => {}
    }
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The contents of the string literals on a line (naive: split at unescaped quotes).
fn literals(line: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut cur = String::new();
    let (mut inside, mut escaped) = (false, false);
    for c in line.chars() {
        if inside {
            if escaped {
                escaped = false;
            } else if c == '\\' {
                escaped = true;
            } else if c == '"' {
                out.push(std::mem::take(&mut cur));
                inside = false;
                continue;
            }
            cur.push(c);
        } else if c == '"' {
            inside = true;
        }
    }
    out
}

#[test]
fn every_config_key_named_in_a_message_exists() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut keys = BTreeSet::new();
    // The daemon: the shipped file, and every default the code fills in.
    let config = focusd::config::Config::load(Some(&root.join("config/focusd.toml"))).unwrap();
    collect("", &toml::Value::try_from(&config).unwrap(), &mut keys);
    // A stack manifest with every optional field present.
    let manifest = Manifest {
        schema: 1,
        camera: CameraManifest {
            width_px: 2,
            height_px: 2,
            pixel_pitch_um: 5.0,
            focal_length_mm: 25.0,
            f_number: 1.6,
            principal_point_px: Some([1.0, 1.0]),
        },
        truth: Some(TruthManifest {
            depth_m: Some("d.pfm".into()),
            allfocus: Some("a.png".into()),
            disparity_px: Some("p.pfm".into()),
        }),
        frames: vec![FrameManifest {
            file: "f.png".into(),
            focus_distance_m: Some(1.0),
            focus_index: None,
            scale: Some(1.0),
            lens_position_steps: Some(0),
            exposure_us: Some(1.0),
            gain_db: Some(0.0),
        }],
    };
    collect("", &toml::from_str(&manifest.to_toml()).unwrap(), &mut keys);
    // Detector model configs and the simulator's scenes.
    let tables = std::fs::read_dir(root.join("config/detectors"))
        .unwrap()
        .chain(std::fs::read_dir(root.join("sim/scenes")).unwrap());
    for e in tables {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "toml") {
            let text = std::fs::read_to_string(&p).unwrap();
            collect("", &toml::from_str(&text).unwrap(), &mut keys);
        }
    }
    // Optional in a model config, absent from ours.
    keys.insert("runtime.ort_library".into());
    // The capture request's `reconstruct` object (REST field paths beside the config's
    // `reconstruct` section): a reconstruction job's fields.
    let job = focusd::products::ReconstructJob::default();
    collect(
        "reconstruct",
        &toml::Value::try_from(&job).unwrap(),
        &mut keys,
    );
    keys.insert("reconstruct.params.method".into());
    let sections: BTreeSet<String> = keys
        .iter()
        .map(|k| k.split('.').next().unwrap().to_string())
        .collect();
    assert!(sections.contains("detect") && sections.contains("camera"));

    let mut files = Vec::new();
    rust_files(&root.join("src"), &mut files);
    rust_files(&root.join("sim/src"), &mut files);
    let mut missing = Vec::new();
    let mut named = 0;
    for f in &files {
        let raw = std::fs::read_to_string(f).unwrap();
        // A literal continued with `\` at the end of a line goes on after the next line's
        // indentation (Rust's rule): join such lines, so keys in long messages are scanned.
        let mut text = String::with_capacity(raw.len());
        let mut lines = raw.lines().peekable();
        while let Some(line) = lines.next() {
            let mut line = line.to_string();
            while line.ends_with('\\') && !line.trim_start().starts_with("//") {
                line.pop();
                match lines.next() {
                    Some(next) => line.push_str(next.trim_start()),
                    None => break,
                }
                text.push('\n'); // keep the line numbers of what follows
            }
            text.push_str(&line);
            text.push('\n');
        }
        for (n, line) in text.lines().enumerate() {
            for lit in literals(line) {
                let words =
                    lit.split(|c: char| !(c.is_ascii_alphanumeric() || c == '_' || c == '.'));
                for w in words {
                    let w = w.trim_end_matches('.');
                    let Some((section, rest)) = w.split_once('.') else {
                        continue;
                    };
                    // File names (`servo.pty`, `stack.toml`) are not keys.
                    if !sections.contains(section)
                        || rest.is_empty()
                        || ["toml", "pty", "json", "png", "pfm", "ply", "log"]
                            .contains(&rest.rsplit('.').next().unwrap_or(""))
                    {
                        continue;
                    }
                    named += 1;
                    if !keys.contains(w) {
                        missing.push(format!("{}:{}: {w}", f.display(), n + 1));
                    }
                }
            }
        }
    }
    assert!(named > 20, "only {named} keys named: the scan is broken");
    assert!(
        missing.is_empty(),
        "messages name keys that do not exist:\n{}",
        missing.join("\n")
    );
}
