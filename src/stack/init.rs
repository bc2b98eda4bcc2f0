//! A `stack.toml` for a folder of photos (`focusd stack init`): the frames in name order, the
//! camera from EXIF where the maker recorded it and from the caller otherwise, focus distances
//! from the caller (evenly spaced over a range), from EXIF, or none at all (an order-only
//! stack, `focus_index`). Which end of the sweep is near comes from the caller or from the
//! images ([`sweep_evidence`]). Pure: files in, a [`Draft`] out; the CLI writes it.

use std::cmp::Ordering;
use std::path::{Path, PathBuf};

use serde::Serialize;
use thiserror::Error;

use super::{CameraManifest, FrameManifest, Manifest, SCHEMA_VERSION};

/// File extensions read as frames (any case).
pub const FRAME_EXTENSIONS: [&str; 5] = ["png", "jpg", "jpeg", "tif", "tiff"];

/// Errors of `stack init`.
#[derive(Debug, Error)]
pub enum InitError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{dir}: no frames (files ending in .png, .jpg, .jpeg, .tif or .tiff)")]
    NoFrames { dir: PathBuf },
    /// Camera fields (`stack.toml`'s `camera.*` names) that neither EXIF nor the caller gave.
    #[error("cannot write the manifest: {} not in the EXIF: give {}", names(.0), if .0.len() > 1 { "them" } else { "it" })]
    Missing(Vec<&'static str>),
    /// The focus range given is not 0 < near < far.
    #[error("focus range {near_m} … {far_m} m: need 0 < near < far")]
    FocusRange { near_m: f64, far_m: f64 },
}

/// `camera.a, camera.b`, with the verb's number.
fn names(fields: &[&str]) -> String {
    let list: Vec<String> = fields.iter().map(|f| format!("camera.{f}")).collect();
    format!(
        "{} {}",
        list.join(", "),
        if fields.len() > 1 { "are" } else { "is" }
    )
}

/// How focus distances are spread over the focus range given.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Spacing {
    /// Evenly in dioptres: a lens or servo stepped evenly (the usual case).
    Dioptres,
    /// Evenly in metres: a camera moved along a rail in equal steps.
    Metres,
}

/// What the caller gives; `None` leaves the field to EXIF.
#[derive(Debug, Clone, Default)]
pub struct InitOptions {
    pub pixel_pitch_um: Option<f64>,
    pub focal_length_mm: Option<f64>,
    pub f_number: Option<f64>,
    /// Both or neither: the focus range the frames sweep (ends included).
    pub focus_m: Option<[f64; 2]>,
    pub spacing: Option<Spacing>,
    /// Names (exact, or with `*` wildcards) to leave out, e.g. a stacker's own result.
    pub exclude: Vec<String>,
}

/// The camera fields one frame's EXIF gives (any may be absent).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ExifFields {
    pub focal_length_mm: Option<f64>,
    pub f_number: Option<f64>,
    /// `SubjectDistance` (m), where the maker records the focus distance.
    pub subject_distance_m: Option<f64>,
    /// From `FocalPlaneXResolution` (scaled to the file's width where the file was resized
    /// from `PixelXDimension`), else from `FocalLengthIn35mmFilm` (the 43.27 mm diagonal).
    pub pixel_pitch_um: Option<f64>,
    /// `Orientation` (1 = stored upright), where given.
    pub orientation: Option<u32>,
}

/// A manifest ready to write, and where each of its values came from (one line each, written
/// as comments above the manifest so the next reader knows what was measured and what assumed).
#[derive(Debug, Clone)]
pub struct Draft {
    pub manifest: Manifest,
    pub provenance: Vec<String>,
}

impl Draft {
    /// The manifest text: provenance comments, then the TOML.
    pub fn to_toml(&self) -> String {
        let mut s = String::from("# written by `focusd stack init`\n");
        for line in &self.provenance {
            s.push_str(&format!("# {line}\n"));
        }
        s.push('\n');
        s.push_str(&self.manifest.to_toml());
        s
    }
}

/// Compare names the way a person sorts them: digit runs by value ("frame_9" < "frame_10").
pub fn natural_cmp(a: &str, b: &str) -> Ordering {
    let (mut x, mut y) = (a.as_bytes(), b.as_bytes());
    loop {
        match (x.first(), y.first()) {
            (None, None) => return a.cmp(b),
            (None, Some(_)) => return Ordering::Less,
            (Some(_), None) => return Ordering::Greater,
            (Some(p), Some(q)) if p.is_ascii_digit() && q.is_ascii_digit() => {
                let run = |s: &[u8]| s.iter().take_while(|c| c.is_ascii_digit()).count();
                let (m, n) = (run(x), run(y));
                let trim = |s: &[u8]| {
                    let z = s
                        .iter()
                        .take_while(|&&c| c == b'0')
                        .count()
                        .min(s.len() - 1);
                    s[z..].to_vec()
                };
                let (dx, dy) = (trim(&x[..m]), trim(&y[..n]));
                let o = dx.len().cmp(&dy.len()).then_with(|| dx.cmp(&dy));
                if o != Ordering::Equal {
                    return o;
                }
                (x, y) = (&x[m..], &y[n..]);
            }
            (Some(p), Some(q)) => {
                let o = p.to_ascii_lowercase().cmp(&q.to_ascii_lowercase());
                if o != Ordering::Equal {
                    return o;
                }
                (x, y) = (&x[1..], &y[1..]);
            }
        }
    }
}

/// `*` matches any run of characters; everything else itself.
fn glob_match(pattern: &str, name: &str) -> bool {
    let parts: Vec<&str> = pattern.split('*').collect();
    if parts.len() == 1 {
        return pattern == name;
    }
    let mut rest = name;
    for (i, part) in parts.iter().enumerate() {
        if i == 0 {
            let Some(r) = rest.strip_prefix(part) else {
                return false;
            };
            rest = r;
        } else if i == parts.len() - 1 {
            return rest.ends_with(part);
        } else {
            match rest.find(part) {
                Some(at) => rest = &rest[at + part.len()..],
                None => return false,
            }
        }
    }
    true
}

/// The frame files of `dir` in name order (natural), without hidden files, the manifest's own
/// outputs (`truth_*`) and names matching `exclude`.
pub fn list_frames(dir: &Path, exclude: &[String]) -> Result<Vec<String>, InitError> {
    let io = |source| InitError::Io {
        path: dir.to_path_buf(),
        source,
    };
    let mut names = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let entry = entry.map_err(io)?;
        let Some(name) = entry.file_name().to_str().map(str::to_owned) else {
            continue;
        };
        let ext = Path::new(&name)
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        let is_frame = ext.is_some_and(|e| FRAME_EXTENSIONS.contains(&e.as_str()));
        let skipped = name.starts_with('.')
            || name.starts_with("truth_")
            || exclude.iter().any(|p| glob_match(p, &name));
        if is_frame && !skipped && entry.path().is_file() {
            names.push(name);
        }
    }
    if names.is_empty() {
        return Err(InitError::NoFrames {
            dir: dir.to_path_buf(),
        });
    }
    names.sort_by(|a, b| natural_cmp(a, b));
    Ok(names)
}

/// The camera fields of one file's EXIF; all `None` where it has none (or none readable).
pub fn read_exif(path: &Path, width_px: usize, height_px: usize) -> ExifFields {
    let Ok(file) = std::fs::File::open(path) else {
        return ExifFields::default();
    };
    let mut reader = std::io::BufReader::new(file);
    match exif::Reader::new().read_from_container(&mut reader) {
        Ok(e) => exif_fields(&e, width_px, height_px),
        Err(_) => ExifFields::default(),
    }
}

/// The camera fields of parsed EXIF, for a file of `width_px × height_px`.
pub fn exif_fields(e: &exif::Exif, width_px: usize, height_px: usize) -> ExifFields {
    use exif::{In, Tag, Value};
    let number = |tag: Tag| -> Option<f64> {
        let f = e.get_field(tag, In::PRIMARY)?;
        let v = match &f.value {
            Value::Rational(v) => v.first().map(|r| r.to_f64()),
            Value::SRational(v) => v.first().map(|r| r.to_f64()),
            other => other.get_uint(0).map(f64::from),
        }?;
        (v.is_finite() && v > 0.0).then_some(v)
    };
    let focal = number(Tag::FocalLength);
    let pitch_from_plane = number(Tag::FocalPlaneXResolution).and_then(|res| {
        let unit_um = match e
            .get_field(Tag::FocalPlaneResolutionUnit, In::PRIMARY)
            .and_then(|f| f.value.get_uint(0))
            .unwrap_or(2)
        {
            2 => 25_400.0,
            3 => 10_000.0,
            4 => 1_000.0,
            5 => 1.0,
            _ => return None,
        };
        // The resolution is the sensor's; a resized file has proportionally larger pixels.
        let full = number(Tag::PixelXDimension).unwrap_or(width_px as f64);
        Some(unit_um / res * full / width_px as f64)
    });
    let pitch_from_35mm = number(Tag::FocalLengthIn35mmFilm).and_then(|f35| {
        let diag_mm = 43.27 * focal? / f35;
        let diag_px = ((width_px * width_px + height_px * height_px) as f64).sqrt();
        Some(diag_mm * 1000.0 / diag_px)
    });
    ExifFields {
        focal_length_mm: focal,
        f_number: number(Tag::FNumber),
        // A numerator of 0xFFFFFFFF means infinity, 0 unknown: neither is a distance.
        subject_distance_m: match e
            .get_field(Tag::SubjectDistance, In::PRIMARY)
            .map(|f| &f.value)
        {
            Some(Value::Rational(v)) if v.first().is_some_and(|r| r.num == u32::MAX) => None,
            _ => number(Tag::SubjectDistance),
        },
        orientation: e
            .get_field(Tag::Orientation, In::PRIMARY)
            .and_then(|f| f.value.get_uint(0)),
        pixel_pitch_um: pitch_from_plane.or(pitch_from_35mm),
    }
}

/// Build the manifest for `files` (in `dir`, name order) of `width_px × height_px`, with
/// `exif[i]` read from `files[i]`. `far_to_near` reverses the sweep: the last file is then
/// the nearest focus. Every missing camera field is named at once.
pub fn draft(
    files: &[String],
    (width_px, height_px): (usize, usize),
    exif: &[ExifFields],
    opts: &InitOptions,
    far_to_near: bool,
) -> Result<Draft, InitError> {
    let mut provenance = Vec::new();
    let mut missing = Vec::new();
    // Each field from the first frame whose EXIF has it (a stacker's result or an edited
    // frame may have lost its EXIF).
    let found = |get: fn(&ExifFields) -> Option<f64>| {
        exif.iter()
            .zip(files)
            .find_map(|(e, f)| get(e).map(|v| (v, f.as_str())))
    };
    let mut field = |name: &'static str, given: Option<f64>, from_exif: Option<(f64, &str)>| match (
        given, from_exif,
    ) {
        (Some(v), _) => {
            provenance.push(format!("camera.{name} = {v}: given"));
            v
        }
        (None, Some((v, file))) => {
            provenance.push(format!("camera.{name} = {v}: from the EXIF of {file}"));
            v
        }
        (None, None) => {
            missing.push(name);
            f64::NAN
        }
    };
    let pixel_pitch_um = field(
        "pixel_pitch_um",
        opts.pixel_pitch_um,
        found(|e| e.pixel_pitch_um),
    );
    let focal_length_mm = field(
        "focal_length_mm",
        opts.focal_length_mm,
        found(|e| e.focal_length_mm),
    );
    let f_number = field("f_number", opts.f_number, found(|e| e.f_number));
    if !missing.is_empty() {
        return Err(InitError::Missing(missing));
    }
    let n = files.len();
    // Place in the sweep of file i: 0 = nearest focus.
    let place = |i: usize| if far_to_near { n - 1 - i } else { i };
    let exif_distances: Option<Vec<f64>> = exif.iter().map(|e| e.subject_distance_m).collect();
    let exif_distances = exif_distances.filter(|d| {
        let mut s = d.clone();
        s.sort_by(f64::total_cmp);
        d.len() == n && s.windows(2).all(|w| w[0] < w[1])
    });
    let focus: Vec<(Option<f64>, Option<f64>)> = match (opts.focus_m, exif_distances) {
        (Some([near, far]), _) => {
            if !(near > 0.0 && far > near && far.is_finite()) {
                return Err(InitError::FocusRange {
                    near_m: near,
                    far_m: far,
                });
            }
            let spacing = opts.spacing.unwrap_or(Spacing::Dioptres);
            provenance.push(format!(
                "focus_distance_m: {near} … {far} m given, evenly in {}, {}",
                match spacing {
                    Spacing::Dioptres => "dioptres",
                    Spacing::Metres => "metres",
                },
                sweep_words(far_to_near)
            ));
            (0..n)
                .map(|i| {
                    let t = place(i) as f64 / (n - 1).max(1) as f64;
                    let z = match spacing {
                        Spacing::Dioptres => 1.0 / (1.0 / near + t * (1.0 / far - 1.0 / near)),
                        Spacing::Metres => near + t * (far - near),
                    };
                    (Some(z), None)
                })
                .collect()
        }
        (None, Some(d)) => {
            provenance.push("focus_distance_m: each frame's EXIF SubjectDistance".into());
            d.into_iter().map(|z| (Some(z), None)).collect()
        }
        (None, None) => {
            provenance.push(format!(
                "order-only stack: no focus distance is known (a focus range gives metric \
                 depth); focus_index = place in the sweep, {}",
                sweep_words(far_to_near)
            ));
            (0..n).map(|i| (None, Some(place(i) as f64))).collect()
        }
    };
    let frames = files
        .iter()
        .zip(focus)
        .map(|(f, (z, k))| FrameManifest {
            file: PathBuf::from(f),
            focus_distance_m: z,
            focus_index: k,
            ..FrameManifest::default()
        })
        .collect();
    Ok(Draft {
        manifest: Manifest {
            schema: SCHEMA_VERSION,
            camera: CameraManifest {
                width_px: width_px as u32,
                height_px: height_px as u32,
                pixel_pitch_um,
                focal_length_mm,
                f_number,
                principal_point_px: None,
            },
            truth: None,
            frames,
        },
        provenance,
    })
}

fn sweep_words(far_to_near: bool) -> &'static str {
    if far_to_near {
        "files in name order sweep far → near"
    } else {
        "files in name order sweep near → far"
    }
}

/// What a relative depth map (focus index per pixel, name-order units) says about the sweep's
/// direction: in a scene seen from above its floor (a robot's table, a street, a keyboard on a
/// desk, the PCBs of the shared stacks) the bottom of the view is nearer than the top, so the
/// sharpest frame's index should rise toward the top when the files sweep near → far. A scene
/// prior, not physics: the optics alone cannot tell near from far (blur is symmetric about
/// focus; breathing's sign differs between a focus ring and a focus rail), so weak evidence
/// leaves the decision to the caller.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SweepEvidence {
    /// Confidence-weighted least-squares change of the index from the bottom row to the top.
    pub index_rise_bottom_to_top: f64,
    /// Weighted correlation of index and height in the image (−1 … 1).
    pub correlation: f64,
    /// `Some(true)` near → far, `Some(false)` far → near, `None` undecided.
    pub near_to_far: Option<bool>,
}

/// Least squares of `index` against height in the image (rows counted from the bottom),
/// weighted by `confidence`; decided where the rise is at least `MIN_RISE` of the sweep and the
/// correlation at least `MIN_CORRELATION` in size.
pub fn sweep_evidence(
    index: &[f32],
    confidence: &[f32],
    width: usize,
    height: usize,
    frames: usize,
) -> SweepEvidence {
    const MIN_RISE: f64 = 0.15;
    const MIN_CORRELATION: f64 = 0.2;
    let (mut sw, mut sy, mut sk, mut syy, mut skk, mut syk) = (0f64, 0f64, 0f64, 0f64, 0f64, 0f64);
    for (i, (&k, &c)) in index.iter().zip(confidence).enumerate() {
        if !(k.is_finite() && c > 0.0) || width == 0 {
            continue;
        }
        let (w, y, k) = (c as f64, (height - 1 - i / width) as f64, k as f64);
        sw += w;
        sy += w * y;
        sk += w * k;
        syy += w * y * y;
        skk += w * k * k;
        syk += w * y * k;
    }
    let undecided = SweepEvidence {
        index_rise_bottom_to_top: 0.0,
        correlation: 0.0,
        near_to_far: None,
    };
    if sw <= 0.0 {
        return undecided;
    }
    let (my, mk) = (sy / sw, sk / sw);
    let (vy, vk, cyk) = (syy / sw - my * my, skk / sw - mk * mk, syk / sw - my * mk);
    if !(vy > 0.0 && vk > 0.0) {
        return undecided;
    }
    let rise = cyk / vy * (height.saturating_sub(1)) as f64;
    let correlation = cyk / (vy * vk).sqrt();
    let span = (frames.saturating_sub(1)).max(1) as f64;
    let decided = rise.abs() >= MIN_RISE * span && correlation.abs() >= MIN_CORRELATION;
    SweepEvidence {
        index_rise_bottom_to_top: rise,
        correlation,
        near_to_far: decided.then_some(rise > 0.0),
    }
}

/// What the frames' measured magnification says about the sweep's direction: a lens that
/// focuses nearer by moving away from the sensor (unit focusing, a phone's voice-coil lens, the
/// thin lens) magnifies more, so the magnification falls along a near → far sweep. Not
/// universal (an internally focused lens can breathe the other way; a focus rail, which moves
/// the camera, does), hence only one of two cues. `scales[i]`: file i's magnification relative
/// to any one frame, measured by image registration. Decided where the magnification changes
/// by at least `MIN_CHANGE` over the sweep and steadily (|correlation with the index| ≥ 0.8).
pub fn breathing_evidence(scales: &[f64]) -> Option<bool> {
    const MIN_CHANGE: f64 = 2e-3;
    let pts: Vec<(f64, f64)> = scales
        .iter()
        .enumerate()
        .filter(|(_, s)| s.is_finite() && **s > 0.0)
        .map(|(i, s)| (i as f64, s.ln()))
        .collect();
    if pts.len() < 3 {
        return None;
    }
    let n = pts.len() as f64;
    let (mx, my) = (
        pts.iter().map(|p| p.0).sum::<f64>() / n,
        pts.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let (mut vx, mut vy, mut cxy) = (0.0, 0.0, 0.0);
    for (x, y) in &pts {
        vx += (x - mx) * (x - mx);
        vy += (y - my) * (y - my);
        cxy += (x - mx) * (y - my);
    }
    if !(vx > 0.0 && vy > 0.0) {
        return None;
    }
    let slope = cxy / vx;
    let span = pts[pts.len() - 1].0 - pts[0].0;
    let r = cxy / (vx * vy).sqrt();
    (slope.abs() * span >= MIN_CHANGE && r.abs() >= 0.8).then_some(slope < 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_sort_like_a_person_sorts_them() {
        let mut v = vec![
            "f10.png",
            "f9.png",
            "F1.png",
            "f010b.png",
            "a.png",
            "f2.png",
        ];
        v.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(
            v,
            [
                "a.png",
                "F1.png",
                "f2.png",
                "f9.png",
                "f10.png",
                "f010b.png"
            ]
        );
        assert_eq!(natural_cmp("x007", "x7"), "x007".cmp("x7"));
    }

    #[test]
    fn globs_match_whole_names() {
        assert!(glob_match("expected.jpg", "expected.jpg"));
        assert!(!glob_match("expected.jpg", "expected.jpg2"));
        assert!(glob_match("*.tif", "a.tif"));
        assert!(glob_match("res*_*.png", "result_1.png"));
        assert!(!glob_match("res*_*.png", "result1.png"));
        assert!(glob_match("*", "anything"));
    }

    #[test]
    fn listing_keeps_frames_in_name_order_and_leaves_the_rest() {
        let dir = tempfile::tempdir().unwrap();
        for n in [
            "im10.JPG",
            "im2.jpg",
            "im1.tif",
            ".hidden.png",
            "notes.txt",
            "truth_depth.png",
            "expected.jpg",
        ] {
            std::fs::write(dir.path().join(n), b"x").unwrap();
        }
        let v = list_frames(dir.path(), &["expected*".into()]).unwrap();
        assert_eq!(v, ["im1.tif", "im2.jpg", "im10.JPG"]);
        let empty = tempfile::tempdir().unwrap();
        assert!(matches!(
            list_frames(empty.path(), &[]),
            Err(InitError::NoFrames { .. })
        ));
    }

    /// EXIF as a camera writes it: a JPEG with an APP1 segment holding the TIFF structure.
    fn jpeg_with_exif(fields: &[exif::Field]) -> Vec<u8> {
        let mut w = exif::experimental::Writer::new();
        for f in fields {
            w.push_field(f);
        }
        let mut tiff = std::io::Cursor::new(Vec::new());
        w.write(&mut tiff, false).unwrap();
        let tiff = tiff.into_inner();
        let img = image::RgbImage::from_pixel(8, 6, image::Rgb([90, 120, 150]));
        let mut jpeg = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut jpeg),
            image::ImageFormat::Jpeg,
        )
        .unwrap();
        let mut app1 = b"Exif\0\0".to_vec();
        app1.extend_from_slice(&tiff);
        let len = (app1.len() + 2) as u16;
        let mut out = vec![0xff, 0xd8, 0xff, 0xe1];
        out.extend_from_slice(&len.to_be_bytes());
        out.extend_from_slice(&app1);
        out.extend_from_slice(&jpeg[2..]);
        out
    }

    fn rational(tag: exif::Tag, num: u32, denom: u32) -> exif::Field {
        exif::Field {
            tag,
            ifd_num: exif::In::PRIMARY,
            value: exif::Value::Rational(vec![exif::Rational { num, denom }]),
        }
    }

    fn short(tag: exif::Tag, v: u16) -> exif::Field {
        exif::Field {
            tag,
            ifd_num: exif::In::PRIMARY,
            value: exif::Value::Short(vec![v]),
        }
    }

    #[test]
    fn exif_gives_focal_length_f_number_distance_and_pitch() {
        use exif::Tag;
        let dir = tempfile::tempdir().unwrap();
        let unit = short(Tag::FocalPlaneResolutionUnit, 4);
        let full_width = exif::Field {
            tag: Tag::PixelXDimension,
            ifd_num: exif::In::PRIMARY,
            value: exif::Value::Long(vec![16]),
        };
        let bytes = jpeg_with_exif(&[
            rational(Tag::FocalLength, 254, 10),
            rational(Tag::FNumber, 28, 10),
            rational(Tag::SubjectDistance, 1250, 1000),
            // 250 px/mm on a 16 px wide sensor, stored at 8 px: 8 µm pixels in the file.
            rational(Tag::FocalPlaneXResolution, 250, 1),
            unit,
            full_width,
        ]);
        let path = dir.path().join("a.jpg");
        std::fs::write(&path, bytes).unwrap();
        let e = read_exif(&path, 8, 6);
        assert_eq!(e.focal_length_mm, Some(25.4));
        assert_eq!(e.f_number, Some(2.8));
        assert_eq!(e.subject_distance_m, Some(1.25));
        assert!((e.pixel_pitch_um.unwrap() - 8.0).abs() < 1e-9, "{e:?}");

        // 35 mm equivalent only: 4 mm, 28 mm equivalent, 3000×4000 px.
        let bytes = jpeg_with_exif(&[
            rational(Tag::FocalLength, 4, 1),
            short(Tag::FocalLengthIn35mmFilm, 28),
        ]);
        std::fs::write(&path, bytes).unwrap();
        let e = read_exif(&path, 3000, 4000);
        let expect = 43.27 * 4.0 / 28.0 * 1000.0 / 5000.0;
        assert!((e.pixel_pitch_um.unwrap() - expect).abs() < 1e-9, "{e:?}");
        assert_eq!(e.subject_distance_m, None);

        // SubjectDistance "infinity" is no distance; the orientation is read.
        let bytes = jpeg_with_exif(&[
            rational(Tag::SubjectDistance, u32::MAX, 1),
            short(Tag::Orientation, 3),
        ]);
        std::fs::write(&path, bytes).unwrap();
        let e = read_exif(&path, 8, 6);
        assert_eq!((e.subject_distance_m, e.orientation), (None, Some(3)));

        // No EXIF at all, and not an image at all: nothing, no error.
        let img = image::GrayImage::from_pixel(4, 4, image::Luma([7]));
        img.save(dir.path().join("b.png")).unwrap();
        assert_eq!(
            read_exif(&dir.path().join("b.png"), 4, 4),
            ExifFields::default()
        );
        std::fs::write(&path, b"garbage").unwrap();
        assert_eq!(read_exif(&path, 4, 4), ExifFields::default());
    }

    fn files(n: usize) -> Vec<String> {
        (0..n).map(|i| format!("f{i}.png")).collect()
    }

    #[test]
    fn draft_names_every_missing_field_at_once() {
        let err = draft(&files(3), (8, 6), &[], &InitOptions::default(), false).unwrap_err();
        assert!(
            matches!(&err, InitError::Missing(m) if m == &["pixel_pitch_um", "focal_length_mm", "f_number"]),
            "{err:?}"
        );
        assert!(
            err.to_string()
                .contains("camera.f_number are not in the EXIF"),
            "{err}"
        );
        let exif = vec![
            ExifFields {
                focal_length_mm: Some(4.0),
                f_number: Some(1.8),
                ..ExifFields::default()
            };
            3
        ];
        let err = draft(&files(3), (8, 6), &exif, &InitOptions::default(), false).unwrap_err();
        assert!(
            matches!(&err, InitError::Missing(m) if m == &["pixel_pitch_um"]),
            "{err:?}"
        );
        assert!(err
            .to_string()
            .contains("camera.pixel_pitch_um is not in the EXIF: give it"));
    }

    #[test]
    fn draft_spaces_distances_or_writes_an_order_only_stack() {
        let opts = InitOptions {
            pixel_pitch_um: Some(3.0),
            focal_length_mm: Some(25.0),
            f_number: Some(2.0),
            focus_m: Some([0.5, 2.0]),
            ..InitOptions::default()
        };
        // Evenly in dioptres, the last file nearest when the sweep runs far → near.
        let d = draft(&files(4), (8, 6), &[], &opts, true).unwrap();
        let z: Vec<f64> = d
            .manifest
            .frames
            .iter()
            .map(|f| f.focus_distance_m.unwrap())
            .collect();
        let dio: Vec<f64> = z.iter().map(|z| 1.0 / z).collect();
        assert!(
            (z[3] - 0.5).abs() < 1e-12 && (z[0] - 2.0).abs() < 1e-12,
            "{z:?}"
        );
        assert!((dio[3] - dio[2] - (dio[1] - dio[0])).abs() < 1e-12);
        let text = d.to_toml();
        assert!(
            text.starts_with("# written by `focusd stack init`"),
            "{text}"
        );
        assert!(text.contains("camera.pixel_pitch_um = 3: given"), "{text}");
        assert!(
            Manifest::from_toml(&text).unwrap() == d.manifest,
            "the comments do not change the manifest"
        );

        let metres = InitOptions {
            spacing: Some(Spacing::Metres),
            ..opts.clone()
        };
        let d = draft(&files(3), (8, 6), &[], &metres, false).unwrap();
        assert_eq!(d.manifest.frames[1].focus_distance_m, Some(1.25));

        // No range, no EXIF distance: order only.
        let order = InitOptions {
            focus_m: None,
            ..opts.clone()
        };
        let d = draft(&files(3), (8, 6), &[], &order, true).unwrap();
        let k: Vec<Option<f64>> = d.manifest.frames.iter().map(|f| f.focus_index).collect();
        assert_eq!(k, [Some(2.0), Some(1.0), Some(0.0)]);
        assert!(d
            .manifest
            .frames
            .iter()
            .all(|f| f.focus_distance_m.is_none()));

        // EXIF distances, distinct for every frame, are used as they are; repeated ones not.
        let ex = |z: f64| ExifFields {
            subject_distance_m: Some(z),
            ..ExifFields::default()
        };
        let d = draft(
            &files(3),
            (8, 6),
            &[ex(0.3), ex(0.4), ex(0.5)],
            &order,
            false,
        )
        .unwrap();
        assert_eq!(d.manifest.frames[2].focus_distance_m, Some(0.5));
        let d = draft(
            &files(3),
            (8, 6),
            &[ex(0.3), ex(0.3), ex(0.5)],
            &order,
            false,
        )
        .unwrap();
        assert!(d.manifest.frames[0].focus_index.is_some());

        let bad = InitOptions {
            focus_m: Some([2.0, 1.0]),
            ..opts
        };
        assert!(draft(&files(3), (8, 6), &[], &bad, false).is_err());
    }

    #[test]
    fn breathing_reads_a_falling_magnification_as_near_to_far() {
        // The thin lens, 25 mm, focus 0.5 → 2 m: the sensor distance (magnification) falls.
        let s: Vec<f64> = (0..6)
            .map(|i| {
                let z = 0.5 + 0.3 * i as f64;
                25.0 * z / (z - 0.025)
            })
            .collect();
        assert_eq!(breathing_evidence(&s), Some(true));
        let rev: Vec<f64> = s.iter().rev().copied().collect();
        assert_eq!(breathing_evidence(&rev), Some(false));
        // No breathing (a telecentric lens, or scale 1 everywhere) or noise: no evidence.
        assert_eq!(breathing_evidence(&[1.0; 6]), None);
        let noise = [1.0, 1.0004, 0.9997, 1.0003, 0.9999, 1.0002];
        assert_eq!(breathing_evidence(&noise), None);
        let zigzag = [1.0, 1.01, 0.99, 1.01, 0.99, 1.0];
        assert_eq!(breathing_evidence(&zigzag), None);
    }

    #[test]
    fn sweep_evidence_reads_a_floor_and_declines_a_flat_scene() {
        let (w, h, n) = (40, 30, 9);
        let conf = vec![1.0f32; w * h];
        // Index rising toward the top (row 0): near → far in name order.
        let rising: Vec<f32> = (0..w * h)
            .map(|i| 8.0 * (h - 1 - i / w) as f32 / (h - 1) as f32)
            .collect();
        let e = sweep_evidence(&rising, &conf, w, h, n);
        assert_eq!(e.near_to_far, Some(true), "{e:?}");
        assert!((e.index_rise_bottom_to_top - 8.0).abs() < 1e-6);
        let falling: Vec<f32> = rising.iter().map(|k| 8.0 - k).collect();
        assert_eq!(
            sweep_evidence(&falling, &conf, w, h, n).near_to_far,
            Some(false)
        );
        // Depth varying left to right only: no evidence.
        let sideways: Vec<f32> = (0..w * h).map(|i| (i % w) as f32 / 5.0).collect();
        assert_eq!(sweep_evidence(&sideways, &conf, w, h, n).near_to_far, None);
        // No confidence anywhere: no evidence.
        let zero = vec![0.0f32; w * h];
        assert_eq!(sweep_evidence(&rising, &zero, w, h, n).near_to_far, None);
    }
}
