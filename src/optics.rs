//! Thin-lens optics shared by registration, depth conversion and the point cloud.
//!
//! Conventions: object distances (`focus_distance_m`, `depth_m`) are measured from the lens
//! plane along the optical axis; image-side distances (`sensor_distance_mm`) from the lens
//! plane to the sensor. Gaussian thin-lens equation 1/f = 1/z + 1/s.

/// Sensor distance (mm) that brings an object at `focus_distance_m` into focus.
///
/// Returns `None` when the object is not beyond the focal length (no real image).
pub fn sensor_distance_mm(focal_length_mm: f64, focus_distance_m: f64) -> Option<f64> {
    let z_mm = focus_distance_m * 1000.0;
    let real_image = focal_length_mm > 0.0 && z_mm > focal_length_mm && z_mm.is_finite();
    if !real_image {
        return None;
    }
    Some(focal_length_mm * z_mm / (z_mm - focal_length_mm))
}

/// Object distance (m) in focus when the sensor sits at `sensor_distance_mm`.
pub fn focus_distance_m(focal_length_mm: f64, sensor_distance_mm: f64) -> Option<f64> {
    let real_object = focal_length_mm > 0.0 && sensor_distance_mm > focal_length_mm;
    if !real_object {
        return None;
    }
    Some(focal_length_mm * sensor_distance_mm / (sensor_distance_mm - focal_length_mm) / 1000.0)
}

/// Aperture diameter (mm) of a lens of `focal_length_mm` at `f_number`.
pub fn aperture_mm(focal_length_mm: f64, f_number: f64) -> f64 {
    focal_length_mm / f_number
}

/// Diameter (mm, on the sensor) of the blur disc of a point at `depth_m` when the sensor sits
/// at `sensor_distance_mm`: c = D · |s − s_z| / s_z, with s_z the point's own image distance.
pub fn blur_diameter_mm(
    focal_length_mm: f64,
    f_number: f64,
    sensor_distance_mm: f64,
    depth_m: f64,
) -> Option<f64> {
    let s_z = self::sensor_distance_mm(focal_length_mm, depth_m)?;
    Some(aperture_mm(focal_length_mm, f_number) * (sensor_distance_mm - s_z).abs() / s_z)
}

/// Magnification of a frame focused at `focus_distance_m` relative to one focused at
/// `reference_focus_distance_m`: chief rays through the lens centre land at `s·tanθ`, so image
/// coordinates scale with the sensor distance.
pub fn breathing_scale(
    focal_length_mm: f64,
    focus_distance_m: f64,
    reference_focus_distance_m: f64,
) -> Option<f64> {
    Some(
        sensor_distance_mm(focal_length_mm, focus_distance_m)?
            / sensor_distance_mm(focal_length_mm, reference_focus_distance_m)?,
    )
}

/// Dioptres (1/m) of a distance in metres.
pub fn dioptres(distance_m: f64) -> f64 {
    1.0 / distance_m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thin_lens_round_trip() {
        for z in [0.3, 0.5, 1.0, 5.0, 100.0] {
            let s = sensor_distance_mm(25.0, z).unwrap();
            let back = focus_distance_m(25.0, s).unwrap();
            assert!((back - z).abs() / z < 1e-12, "{z} -> {s} -> {back}");
        }
    }

    #[test]
    fn no_image_inside_focal_length() {
        assert!(sensor_distance_mm(25.0, 0.025).is_none());
        assert!(sensor_distance_mm(25.0, 0.01).is_none());
        assert!(sensor_distance_mm(25.0, f64::NAN).is_none());
        assert!(sensor_distance_mm(-1.0, 1.0).is_none());
    }

    #[test]
    fn in_focus_point_has_no_blur_and_near_frames_magnify() {
        let s = sensor_distance_mm(25.0, 1.0).unwrap();
        assert!(blur_diameter_mm(25.0, 1.6, s, 1.0).unwrap() < 1e-12);
        // 25 mm lens at f/1.6, focused at 1 m, point at 2 m: D = 15.625 mm,
        // s = 25.641 mm, s_z = 25.3165 mm → c = 15.625 · 0.3245 / 25.3165 ≈ 0.2003 mm.
        let c = blur_diameter_mm(25.0, 1.6, s, 2.0).unwrap();
        assert!((c - 0.2003).abs() < 1e-3, "{c}");
        assert!(breathing_scale(25.0, 0.5, 5.0).unwrap() > 1.0);
    }
}
