//! Capture planning: which lens positions to visit for a stack, through the lens calibration.
//!
//! Pure: the service executes the plan on the servo and camera; this module only decides it.

use serde::{Deserialize, Serialize};
use thiserror::Error;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum AcquireError {
    #[error("calibration: {0}")]
    Calibration(String),
    #[error("focus plan: {0}")]
    Plan(String),
}

/// One calibration point: this lens position focuses that distance.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationPoint {
    pub lens_position_steps: i64,
    pub focus_distance_m: f64,
}

/// Lens calibration: `lens_position_steps ↔ focus_distance_m`, strictly monotonic, interpolated
/// linearly in dioptres (for a focusing lens the sensor distance is linear in the steps and the
/// dioptres nearly so, so few points suffice).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Calibration {
    /// Sorted by lens position; dioptres strictly monotonic along it.
    points: Vec<CalibrationPoint>,
}

impl Calibration {
    pub fn new(mut points: Vec<CalibrationPoint>) -> Result<Self, AcquireError> {
        if points.len() < 2 {
            return Err(AcquireError::Calibration(format!(
                "{} point(s): at least 2 are needed",
                points.len()
            )));
        }
        for p in &points {
            if !(p.focus_distance_m.is_finite() && p.focus_distance_m > 0.0) {
                return Err(AcquireError::Calibration(format!(
                    "focus_distance_m = {} at lens_position_steps = {} must be positive and finite",
                    p.focus_distance_m, p.lens_position_steps
                )));
            }
        }
        points.sort_by_key(|p| p.lens_position_steps);
        let increasing = points[1].focus_distance_m > points[0].focus_distance_m;
        for w in points.windows(2) {
            let ok = w[1].lens_position_steps > w[0].lens_position_steps
                && (w[1].focus_distance_m > w[0].focus_distance_m) == increasing
                && w[1].focus_distance_m != w[0].focus_distance_m;
            if !ok {
                return Err(AcquireError::Calibration(format!(
                    "not strictly monotonic between ({}, {} m) and ({}, {} m)",
                    w[0].lens_position_steps,
                    w[0].focus_distance_m,
                    w[1].lens_position_steps,
                    w[1].focus_distance_m
                )));
            }
        }
        Ok(Self { points })
    }

    pub fn points(&self) -> &[CalibrationPoint] {
        &self.points
    }

    /// The focus range covered, (near, far) in metres.
    pub fn range_m(&self) -> (f64, f64) {
        let a = self.points[0].focus_distance_m;
        let b = self.points[self.points.len() - 1].focus_distance_m;
        (a.min(b), a.max(b))
    }

    /// Lens position focusing `focus_distance_m` (rounded to the nearest step); outside the
    /// calibrated range is an error, never an extrapolation.
    pub fn steps_for(&self, focus_distance_m: f64) -> Result<i64, AcquireError> {
        let (near, far) = self.range_m();
        if !(focus_distance_m >= near && focus_distance_m <= far) {
            return Err(AcquireError::Plan(format!(
                "focus distance {focus_distance_m} m is outside the calibrated range {near} … {far} m"
            )));
        }
        let d = 1.0 / focus_distance_m;
        for w in self.points.windows(2) {
            let (d0, d1) = (1.0 / w[0].focus_distance_m, 1.0 / w[1].focus_distance_m);
            if (d - d0) * (d - d1) <= 0.0 {
                let t = if d1 == d0 { 0.0 } else { (d - d0) / (d1 - d0) };
                let s0 = w[0].lens_position_steps as f64;
                let s1 = w[1].lens_position_steps as f64;
                return Ok((s0 + t * (s1 - s0)).round() as i64);
            }
        }
        Err(AcquireError::Plan(format!(
            "no calibration segment holds {focus_distance_m} m"
        )))
    }

    /// Focus distance at a lens position (inside the calibrated positions).
    pub fn focus_for(&self, lens_position_steps: i64) -> Result<f64, AcquireError> {
        let first = self.points[0].lens_position_steps;
        let last = self.points[self.points.len() - 1].lens_position_steps;
        if lens_position_steps < first || lens_position_steps > last {
            return Err(AcquireError::Plan(format!(
                "lens position {lens_position_steps} is outside the calibrated {first} … {last} steps"
            )));
        }
        for w in self.points.windows(2) {
            let (s0, s1) = (w[0].lens_position_steps, w[1].lens_position_steps);
            if lens_position_steps >= s0 && lens_position_steps <= s1 {
                let t = (lens_position_steps - s0) as f64 / (s1 - s0) as f64;
                let (d0, d1) = (1.0 / w[0].focus_distance_m, 1.0 / w[1].focus_distance_m);
                return Ok(1.0 / (d0 + t * (d1 - d0)));
            }
        }
        Err(AcquireError::Plan(format!(
            "no calibration segment holds {lens_position_steps} steps"
        )))
    }
}

/// How focus distances spread over a range.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Spacing {
    /// Even in dioptres: even steps in defocus blur (the better default).
    Dioptres,
    /// Even in metres (the paper's 0.3 m steps).
    Metres,
}

/// What a capture asks for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum FocusRequest {
    /// Explicit lens positions.
    Positions { lens_positions_steps: Vec<i64> },
    /// A focus range and a frame count.
    Range {
        focus_near_m: f64,
        focus_far_m: f64,
        frames: usize,
        spacing: Spacing,
    },
}

/// One planned frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PlannedFrame {
    pub lens_position_steps: i64,
    pub focus_distance_m: f64,
}

/// Most frames one capture may have (memory and time bound).
pub const MAX_FRAMES: usize = 128;

/// Turn a request into lens positions, near → far, through the calibration.
pub fn plan(request: &FocusRequest, cal: &Calibration) -> Result<Vec<PlannedFrame>, AcquireError> {
    let mut frames = match request {
        FocusRequest::Positions {
            lens_positions_steps,
        } => lens_positions_steps
            .iter()
            .map(|&s| {
                Ok(PlannedFrame {
                    lens_position_steps: s,
                    focus_distance_m: cal.focus_for(s)?,
                })
            })
            .collect::<Result<Vec<_>, _>>()?,
        FocusRequest::Range {
            focus_near_m,
            focus_far_m,
            frames,
            spacing,
        } => {
            let (near, far, n) = (*focus_near_m, *focus_far_m, *frames);
            if !(near > 0.0 && far > near && near.is_finite() && far.is_finite()) {
                return Err(AcquireError::Plan(format!(
                    "need 0 < focus_near_m ({near}) < focus_far_m ({far})"
                )));
            }
            if !(3..=MAX_FRAMES).contains(&n) {
                return Err(AcquireError::Plan(format!(
                    "frames = {n}: use 3 … {MAX_FRAMES}"
                )));
            }
            (0..n)
                .map(|i| {
                    let t = i as f64 / (n - 1) as f64;
                    let z = match spacing {
                        Spacing::Metres => near + t * (far - near),
                        Spacing::Dioptres => 1.0 / (1.0 / near + t * (1.0 / far - 1.0 / near)),
                    };
                    Ok(PlannedFrame {
                        lens_position_steps: cal.steps_for(z)?,
                        focus_distance_m: z,
                    })
                })
                .collect::<Result<Vec<_>, _>>()?
        }
    };
    if frames.len() < 3 || frames.len() > MAX_FRAMES {
        return Err(AcquireError::Plan(format!(
            "{} frames: use 3 … {MAX_FRAMES}",
            frames.len()
        )));
    }
    frames.sort_by(|a, b| a.focus_distance_m.total_cmp(&b.focus_distance_m));
    for w in frames.windows(2) {
        if w[0].lens_position_steps == w[1].lens_position_steps {
            return Err(AcquireError::Plan(format!(
                "two frames map to lens position {} steps: fewer frames or a wider range",
                w[0].lens_position_steps
            )));
        }
    }
    Ok(frames)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A physical lens: sensor distance s = f + steps / steps_per_mm, focus z = f·s / (s − f).
    fn physical(steps: i64) -> f64 {
        let f = 25.0;
        let s = f + steps as f64 / 1000.0;
        f * s / (s - f) / 1000.0
    }

    fn cal() -> Calibration {
        Calibration::new(
            [150, 300, 600, 1200, 2400]
                .iter()
                .map(|&s| CalibrationPoint {
                    lens_position_steps: s,
                    focus_distance_m: physical(s),
                })
                .collect(),
        )
        .unwrap()
    }

    #[test]
    fn interpolation_round_trips_and_tracks_the_physics() {
        let c = cal();
        for steps in [150, 200, 450, 1000, 2400] {
            let z = c.focus_for(steps).unwrap();
            assert_eq!(c.steps_for(z).unwrap(), steps);
            // Dioptre interpolation follows the physical lens closely.
            assert!(
                (z - physical(steps)).abs() / physical(steps) < 0.01,
                "{steps}: {z}"
            );
        }
        assert!(c.steps_for(100.0).is_err());
        assert!(c.focus_for(5000).is_err());
    }

    #[test]
    fn calibration_must_be_strictly_monotonic() {
        let p = |s, z| CalibrationPoint {
            lens_position_steps: s,
            focus_distance_m: z,
        };
        assert!(Calibration::new(vec![p(0, 1.0)]).is_err());
        assert!(Calibration::new(vec![p(0, 2.0), p(10, 1.0), p(20, 1.5)]).is_err());
        assert!(Calibration::new(vec![p(0, 2.0), p(0, 1.0)]).is_err());
        assert!(Calibration::new(vec![p(0, -2.0), p(5, 1.0)]).is_err());
        assert!(Calibration::new(vec![p(10, 1.0), p(0, 2.0)]).is_ok());
    }

    #[test]
    fn plans_range_in_dioptres_and_metres() {
        let c = cal();
        let (near, far) = (0.3, 3.0);
        for spacing in [Spacing::Dioptres, Spacing::Metres] {
            let req = FocusRequest::Range {
                focus_near_m: near,
                focus_far_m: far,
                frames: 10,
                spacing,
            };
            let frames = plan(&req, &c).unwrap();
            assert_eq!(frames.len(), 10);
            assert!((frames[0].focus_distance_m - near).abs() < 1e-12);
            assert!((frames[9].focus_distance_m - far).abs() < 1e-12);
            let steps: Vec<f64> = frames
                .windows(2)
                .map(|w| match spacing {
                    Spacing::Dioptres => 1.0 / w[0].focus_distance_m - 1.0 / w[1].focus_distance_m,
                    Spacing::Metres => w[1].focus_distance_m - w[0].focus_distance_m,
                })
                .collect();
            assert!(steps.iter().all(|s| (s - steps[0]).abs() < 1e-9));
        }
        let bad = FocusRequest::Range {
            focus_near_m: 0.1,
            focus_far_m: 3.0,
            frames: 10,
            spacing: Spacing::Dioptres,
        };
        assert!(plan(&bad, &c)
            .unwrap_err()
            .to_string()
            .contains("calibrated range"));
        let dup = FocusRequest::Positions {
            lens_positions_steps: vec![300, 300, 600],
        };
        assert!(plan(&dup, &c).is_err());
        let ok = FocusRequest::Positions {
            lens_positions_steps: vec![2400, 300, 600],
        };
        let frames = plan(&ok, &c).unwrap();
        assert!(frames[0].focus_distance_m < frames[2].focus_distance_m);
    }
}
