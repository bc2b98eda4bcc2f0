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

/// Image magnification at a lens position (relative: captures use ratios of two positions).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BreathingPoint {
    pub lens_position_steps: i64,
    pub magnification: f64,
}

/// Lens calibration: `lens_position_steps ↔ focus_distance_m`, strictly monotonic, interpolated
/// in dioptres by a monotone cubic (Fritsch–Carlson). For a focusing lens the sensor distance
/// is linear in the steps and the dioptres nearly so (1/z = δ/(f(f + δ)) for a lens moved δ from
/// infinity), but not enough for straight segments: between the shipped points they are off by
/// up to 0.5 % of the distance, which goes straight into the depth; the cubic follows the curve
/// to 0.06 % and, being monotone, never folds back between points.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Calibration {
    /// Sorted by lens position; dioptres strictly monotonic along it.
    points: Vec<CalibrationPoint>,
    /// dD/dsteps at each point (Fritsch–Carlson tangents).
    #[serde(skip)]
    tangents: Vec<f64>,
    /// Measured breathing (`focusd calibrate`), sorted by lens position; empty: the thin lens.
    breathing: Vec<BreathingPoint>,
}

/// Monotone cubic tangents (Fritsch–Carlson, with the shape-preserving three-point ends).
fn pchip_tangents(x: &[f64], y: &[f64]) -> Vec<f64> {
    let n = x.len();
    let h: Vec<f64> = x.windows(2).map(|w| w[1] - w[0]).collect();
    let d: Vec<f64> = (0..n - 1).map(|k| (y[k + 1] - y[k]) / h[k]).collect();
    if n == 2 {
        return vec![d[0], d[0]];
    }
    let mut m = vec![0f64; n];
    for k in 1..n - 1 {
        if d[k - 1] * d[k] > 0.0 {
            let (w1, w2) = (2.0 * h[k] + h[k - 1], h[k] + 2.0 * h[k - 1]);
            m[k] = (w1 + w2) / (w1 / d[k - 1] + w2 / d[k]);
        }
    }
    let end = |h0: f64, h1: f64, d0: f64, d1: f64| {
        let m = ((2.0 * h0 + h1) * d0 - h0 * d1) / (h0 + h1);
        if m * d0 <= 0.0 {
            0.0
        } else if d0 * d1 <= 0.0 && m.abs() > 3.0 * d0.abs() {
            3.0 * d0
        } else {
            m
        }
    };
    m[0] = end(h[0], h[1], d[0], d[1]);
    m[n - 1] = end(h[n - 2], h[n - 3], d[n - 2], d[n - 3]);
    m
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
        let x: Vec<f64> = points
            .iter()
            .map(|p| p.lens_position_steps as f64)
            .collect();
        let y: Vec<f64> = points.iter().map(|p| 1.0 / p.focus_distance_m).collect();
        let tangents = pchip_tangents(&x, &y);
        Ok(Self {
            points,
            tangents,
            breathing: Vec::new(),
        })
    }

    /// With measured breathing: at least two points, distinct positions, positive finite
    /// magnifications.
    pub fn with_breathing(
        mut self,
        mut breathing: Vec<BreathingPoint>,
    ) -> Result<Self, AcquireError> {
        if breathing.is_empty() {
            return Ok(self);
        }
        breathing.sort_by_key(|b| b.lens_position_steps);
        let bad = breathing.len() < 2
            || breathing
                .windows(2)
                .any(|w| w[0].lens_position_steps == w[1].lens_position_steps)
            || breathing
                .iter()
                .any(|b| !(b.magnification.is_finite() && b.magnification > 0.0));
        if bad {
            return Err(AcquireError::Calibration(
                "breathing: at least 2 points at distinct lens positions with positive, finite \
                 magnifications"
                    .into(),
            ));
        }
        self.breathing = breathing;
        Ok(self)
    }

    /// Measured magnification at a lens position (linear between the points, the end values
    /// beyond them); None without measured breathing.
    pub fn magnification_at(&self, lens_position_steps: i64) -> Option<f64> {
        let b = &self.breathing;
        let (first, last) = (b.first()?, b.last()?);
        if lens_position_steps <= first.lens_position_steps {
            return Some(first.magnification);
        }
        if lens_position_steps >= last.lens_position_steps {
            return Some(last.magnification);
        }
        b.windows(2).find_map(|w| {
            let (p0, p1) = (w[0].lens_position_steps, w[1].lens_position_steps);
            (lens_position_steps >= p0 && lens_position_steps <= p1).then(|| {
                let t = (lens_position_steps - p0) as f64 / (p1 - p0) as f64;
                w[0].magnification + t * (w[1].magnification - w[0].magnification)
            })
        })
    }

    pub fn points(&self) -> &[CalibrationPoint] {
        &self.points
    }

    /// Dioptres at a (fractional) lens position on segment k (cubic Hermite).
    fn dioptres_on(&self, k: usize, steps: f64) -> f64 {
        let (p0, p1) = (&self.points[k], &self.points[k + 1]);
        let (s0, s1) = (p0.lens_position_steps as f64, p1.lens_position_steps as f64);
        let h = s1 - s0;
        let t = (steps - s0) / h;
        let (t2, t3) = (t * t, t * t * t);
        let (y0, y1) = (1.0 / p0.focus_distance_m, 1.0 / p1.focus_distance_m);
        (2.0 * t3 - 3.0 * t2 + 1.0) * y0
            + (t3 - 2.0 * t2 + t) * h * self.tangents[k]
            + (-2.0 * t3 + 3.0 * t2) * y1
            + (t3 - t2) * h * self.tangents[k + 1]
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
        for (k, w) in self.points.windows(2).enumerate() {
            let (d0, d1) = (1.0 / w[0].focus_distance_m, 1.0 / w[1].focus_distance_m);
            if (d - d0) * (d - d1) <= 0.0 {
                // The cubic is monotone on the segment: bisect for the position.
                let (mut lo, mut hi) = (
                    w[0].lens_position_steps as f64,
                    w[1].lens_position_steps as f64,
                );
                for _ in 0..64 {
                    let mid = 0.5 * (lo + hi);
                    if (self.dioptres_on(k, mid) - d) * (d1 - d0) < 0.0 {
                        lo = mid;
                    } else {
                        hi = mid;
                    }
                }
                return Ok((0.5 * (lo + hi)).round() as i64);
            }
        }
        Err(AcquireError::Plan(format!(
            "no calibration segment holds {focus_distance_m} m"
        )))
    }

    /// Focus distance at a fractional lens position (a fitted best focus), inside the
    /// calibrated positions.
    pub fn focus_at(&self, lens_position_steps: f64) -> Result<f64, AcquireError> {
        let first = self.points[0].lens_position_steps as f64;
        let last = self.points[self.points.len() - 1].lens_position_steps as f64;
        if !(lens_position_steps >= first && lens_position_steps <= last) {
            return Err(AcquireError::Plan(format!(
                "lens position {lens_position_steps} is outside the calibrated {first} … {last} steps"
            )));
        }
        let k = self
            .points
            .windows(2)
            .position(|w| lens_position_steps <= w[1].lens_position_steps as f64)
            .unwrap_or(self.points.len() - 2);
        Ok(1.0 / self.dioptres_on(k, lens_position_steps))
    }

    /// Focus distance at a lens position (inside the calibrated positions).
    pub fn focus_for(&self, lens_position_steps: i64) -> Result<f64, AcquireError> {
        self.focus_at(lens_position_steps as f64)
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
        // Everywhere between the points, to a small fraction of the depth accuracy (1 %).
        for steps in 150..=2400 {
            let z = c.focus_for(steps).unwrap();
            let e = (z - physical(steps)).abs() / physical(steps);
            assert!(e < 1e-3, "{steps}: {z} vs {} ({e})", physical(steps));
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
