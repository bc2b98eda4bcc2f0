//! The renderer against thin-lens physics: blur size, breathing, in-focus fidelity, determinism.

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

use std::path::Path;

use focusd_sim::render::{
    expose, render_stack, Exposure, LensCamera, Renderer, SensorWarp, StackOptions,
};
use focusd_sim::scene::{Scene, SceneFile};

/// A scene with one fronto-parallel quad at `z_m` carrying `texture` (TOML inline table).
fn plane_scene(
    z_m: f64,
    texture: &str,
    f_number: f64,
    width: u32,
    height: u32,
    sensor_mm: f64,
) -> Scene {
    let text = format!(
        r#"
name = "test"
[camera]
focal_length_mm = 25.0
f_number = {f_number}
sensor_width_mm = {sensor_mm}
width_px = {width}
height_px = {height}
[stack]
frames = 3
focus_near_m = 0.5
focus_far_m = {z_m}
spacing = "dioptres"
[light]
towards = [0.0, 0.0, -1.0]
ambient = 0.0
diffuse = 1.0
[[objects]]
kind = "quad"
center = [0.0, 0.0, {z_m}]
u = [2.0, 0.0, 0.0]
v = [0.0, 2.0, 0.0]
texture = {texture}
"#
    );
    let file: SceneFile = toml::from_str(&text).unwrap();
    Scene::compile(file, Path::new(".")).unwrap()
}

/// Mean over rows of the red channel: the edge profile across x.
fn row_profile(rgb: &[f32], w: usize, h: usize) -> Vec<f64> {
    let mut p = vec![0f64; w];
    for y in 0..h {
        for x in 0..w {
            p[x] += rgb[(y * w + x) * 3] as f64 / h as f64;
        }
    }
    p
}

/// Centroid and variance (px²) of the line-spread function (derivative of the edge profile).
fn lsf_moments(profile: &[f64]) -> (f64, f64) {
    let d: Vec<f64> = profile.windows(2).map(|w| (w[1] - w[0]).max(0.0)).collect();
    let total: f64 = d.iter().sum();
    // d[i] sits between pixels i and i+1.
    let mean = d
        .iter()
        .enumerate()
        .map(|(i, v)| (i as f64 + 0.5) * v)
        .sum::<f64>()
        / total;
    let var = d
        .iter()
        .enumerate()
        .map(|(i, v)| (i as f64 + 0.5 - mean).powi(2) * v)
        .sum::<f64>()
        / total;
    (mean, var)
}

fn thin_lens_s_mm(f_mm: f64, z_m: f64) -> f64 {
    let z = z_m * 1000.0;
    f_mm * z / (z - f_mm)
}

#[test]
fn edge_blur_matches_thin_lens_circle_of_confusion() {
    // 25 mm f/1.6, 5 µm pixels; an edge at 1.0 m, viewed focused in front of and behind it.
    let (w, h) = (128usize, 6usize);
    let pitch_mm = 0.005;
    let scene = plane_scene(
        1.0,
        r#"{ kind = "split", at_m = 2.0, a = [0.0, 0.0, 0.0], b = [1.0, 1.0, 1.0] }"#,
        1.6,
        w as u32,
        h as u32,
        pitch_mm * w as f64,
    );
    let camera = LensCamera::new(&scene, None, None);
    let renderer = Renderer::new(&scene, camera, 1600);
    for focus_m in [0.8, 1.3] {
        let img = renderer.render_defocus(focus_m, 7, 0, false, SensorWarp::IDENTITY);
        let (_, var) = lsf_moments(&row_profile(&img.rgb, w, h));
        // Disc PSF of diameter c: the LSF is a semicircle of variance (c/2)²/4; the pixel's box
        // filter adds 1/12 px².
        let measured_px = 4.0 * (var - 1.0 / 12.0).sqrt();
        let s = thin_lens_s_mm(25.0, focus_m);
        let s_z = thin_lens_s_mm(25.0, 1.0);
        let expected_px = (25.0 / 1.6) * (s - s_z).abs() / s_z / pitch_mm;
        let err = (measured_px - expected_px).abs() / expected_px;
        assert!(
            err < 0.05,
            "focus {focus_m} m: blur {measured_px:.2} px, thin lens {expected_px:.2} px ({:.1} %)",
            err * 100.0
        );
    }
}

#[test]
fn magnification_follows_the_sensor_distance() {
    // Near-pinhole aperture so the edge stays sharp; the edge sits off-axis at x = 6 mm, 1 m.
    let (w, h) = (160usize, 4usize);
    let pitch_mm = 0.005;
    let scene = plane_scene(
        1.0,
        r#"{ kind = "split", at_m = 2.006, a = [0.0, 0.0, 0.0], b = [1.0, 1.0, 1.0] }"#,
        400.0,
        w as u32,
        h as u32,
        pitch_mm * w as f64,
    );
    let camera = LensCamera::new(&scene, None, None);
    let renderer = Renderer::new(&scene, camera, 256);
    let pp = camera.principal_point_px[0];
    let mut offsets = Vec::new();
    for focus_m in [0.3, 5.0] {
        let img = renderer.render_defocus(focus_m, 3, 0, false, SensorWarp::IDENTITY);
        let (edge, _) = lsf_moments(&row_profile(&img.rgb, w, h));
        offsets.push(edge - pp);
    }
    let measured = offsets[0] / offsets[1];
    let expected = thin_lens_s_mm(25.0, 0.3) / thin_lens_s_mm(25.0, 5.0);
    assert!(
        (measured - expected).abs() / expected < 1e-3,
        "magnification ratio {measured:.5}, sensor-distance ratio {expected:.5}"
    );
    // Absolute position: the chief ray lands at x·s/z.
    let expected_px = 6.0 * thin_lens_s_mm(25.0, 5.0) / 1000.0 / pitch_mm;
    assert!(
        (offsets[1] - expected_px).abs() < 0.05,
        "{} vs {expected_px}",
        offsets[1]
    );
}

fn psnr(a: &[f32], b: &[f32]) -> f64 {
    let mse = a
        .iter()
        .zip(b)
        .map(|(x, y)| ((x - y) as f64).powi(2))
        .sum::<f64>()
        / a.len() as f64;
    10.0 * (1.0 / mse).log10()
}

#[test]
fn in_focus_plane_matches_the_pinhole_truth() {
    let dir = tempfile::tempdir().unwrap();
    let scene = plane_scene(
        1.5,
        r#"{ kind = "noise", scale_m = 0.06, octaves = 4, contrast = 1.5, a = [0.1, 0.2, 0.1], b = [0.9, 0.8, 0.7] }"#,
        1.6,
        96,
        64,
        12.42,
    );
    let opts = StackOptions {
        samples: Some(64),
        bit_depth: Some(16),
        noise: Some(false),
        ..Default::default()
    };
    let report = render_stack(&scene, &opts, dir.path(), |_, _| {}).unwrap();
    assert_eq!(report.reference_frame, 2);
    let frame = focusd::imageio::read_image(&dir.path().join("frame_02.png")).unwrap();
    let truth = focusd::imageio::read_image(&dir.path().join("truth_allfocus.png")).unwrap();
    let p = psnr(&frame.to_f32(), &truth.to_f32());
    assert!(p > 40.0, "PSNR {p:.1} dB");
    // And a defocused frame of the same plane is clearly different (the test can fail).
    let near = focusd::imageio::read_image(&dir.path().join("frame_00.png")).unwrap();
    assert!(psnr(&near.to_f32(), &truth.to_f32()) < 30.0);
    // The truth depth is the plane's distance everywhere.
    let depth = focusd::imageio::read_pfm(&dir.path().join("truth_depth_m.pfm")).unwrap();
    assert!(depth.data.iter().all(|&d| (d - 1.5).abs() < 1e-5));
    // The output is a valid stack whose scales are the sensor-distance ratios.
    let stack = focusd::stack::Stack::open(dir.path()).unwrap();
    let s_ref = thin_lens_s_mm(25.0, 1.5);
    for f in &stack.frames {
        let expect = thin_lens_s_mm(25.0, f.focus_distance_m.unwrap()) / s_ref;
        assert!((f.scale - expect).abs() < 1e-9);
    }
}

#[test]
fn same_seed_same_bytes_other_seed_other_noise() {
    let scene = plane_scene(
        1.0,
        r#"{ kind = "checker", size_m = 0.01, a = [0.2, 0.2, 0.2], b = [0.8, 0.8, 0.8] }"#,
        2.8,
        40,
        30,
        12.42,
    );
    let render = |seed: u64| {
        let dir = tempfile::tempdir().unwrap();
        let opts = StackOptions {
            samples: Some(9),
            seed: Some(seed),
            ..Default::default()
        };
        render_stack(&scene, &opts, dir.path(), |_, _| {}).unwrap();
        let mut files: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.file_name().unwrap() != "render.json")
            .map(|p| {
                (
                    p.file_name().unwrap().to_string_lossy().into_owned(),
                    std::fs::read(&p).unwrap(),
                )
            })
            .collect();
        files.sort();
        files
    };
    let a = render(5);
    assert_eq!(a.len(), 6, "3 frames, 2 truth files, stack.toml");
    assert_eq!(a, render(5));
    let b = render(6);
    assert_ne!(a[0].1, b[0].1, "another seed gives other noise");
}

#[test]
fn sensor_noise_follows_photon_statistics() {
    let scene = plane_scene(
        1.0,
        r#"{ kind = "solid", color = [0.5, 0.5, 0.5] }"#,
        1.6,
        64,
        64,
        12.42,
    );
    let camera = LensCamera::new(&scene, None, None);
    let radiance =
        Renderer::new(&scene, camera, 1).render_defocus(1.0, 1, 0, false, SensorWarp::IDENTITY);
    let mut sensor = scene.file.sensor.clone();
    sensor.bit_depth = 16;
    let exposure = Exposure {
        exposure_us: sensor.exposure_us,
        gain_db: 0.0,
    };
    let img = expose(&radiance, &sensor, exposure, true, 1, 0);
    let dn_per_e = 65535.0 / sensor.full_well_e;
    let e: Vec<f64> = img
        .to_f32()
        .iter()
        .map(|&v| v as f64 * 65535.0 / dn_per_e)
        .collect();
    let mean = e.iter().sum::<f64>() / e.len() as f64;
    let var = e.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / e.len() as f64;
    let expect_mean = 0.5 * sensor.white_e;
    let expect_var = expect_mean + sensor.read_noise_e.powi(2);
    assert!(
        (mean - expect_mean).abs() / expect_mean < 0.01,
        "mean {mean} e vs {expect_mean}"
    );
    assert!(
        (var - expect_var).abs() / expect_var < 0.1,
        "variance {var} e² vs {expect_var}"
    );
    // Doubling the exposure doubles the signal.
    let twice = expose(
        &radiance,
        &sensor,
        Exposure {
            exposure_us: 2.0 * sensor.exposure_us,
            ..exposure
        },
        false,
        1,
        0,
    );
    let m2 = twice.to_f32().iter().map(|&v| v as f64).sum::<f64>() / (64.0 * 64.0 * 3.0) * 65535.0
        / dn_per_e;
    assert!((m2 - 2.0 * expect_mean).abs() / expect_mean < 0.01, "{m2}");
}
