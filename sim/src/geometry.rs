//! Minimal 3D geometry for the ray tracer: vectors, rays and primitive intersection.
//!
//! World frame = camera frame: lens centre at the origin, +z forward along the optical axis,
//! +x right, +y down (image convention). Distances in metres.

use std::ops::{Add, Mul, Neg, Sub};

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Vec3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl Vec3 {
    pub const fn new(x: f64, y: f64, z: f64) -> Self {
        Self { x, y, z }
    }
    pub fn from_array(a: [f64; 3]) -> Self {
        Self::new(a[0], a[1], a[2])
    }
    #[inline]
    pub fn dot(self, o: Self) -> f64 {
        self.x * o.x + self.y * o.y + self.z * o.z
    }
    #[inline]
    pub fn cross(self, o: Self) -> Self {
        Self::new(
            self.y * o.z - self.z * o.y,
            self.z * o.x - self.x * o.z,
            self.x * o.y - self.y * o.x,
        )
    }
    #[inline]
    pub fn length(self) -> f64 {
        self.dot(self).sqrt()
    }
    #[inline]
    pub fn normalized(self) -> Self {
        let l = self.length();
        if l > 0.0 {
            self * (1.0 / l)
        } else {
            self
        }
    }
}

impl Add for Vec3 {
    type Output = Self;
    #[inline]
    fn add(self, o: Self) -> Self {
        Self::new(self.x + o.x, self.y + o.y, self.z + o.z)
    }
}
impl Sub for Vec3 {
    type Output = Self;
    #[inline]
    fn sub(self, o: Self) -> Self {
        Self::new(self.x - o.x, self.y - o.y, self.z - o.z)
    }
}
impl Mul<f64> for Vec3 {
    type Output = Self;
    #[inline]
    fn mul(self, k: f64) -> Self {
        Self::new(self.x * k, self.y * k, self.z * k)
    }
}
impl Neg for Vec3 {
    type Output = Self;
    #[inline]
    fn neg(self) -> Self {
        Self::new(-self.x, -self.y, -self.z)
    }
}

/// A ray `origin + t·dir`, `dir` normalised.
#[derive(Debug, Clone, Copy)]
pub struct Ray {
    pub origin: Vec3,
    pub dir: Vec3,
}

/// Where a ray met a surface: distance, normal (facing the ray) and texture coordinates (m).
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    pub t: f64,
    pub point: Vec3,
    pub normal: Vec3,
    pub uv_m: [f64; 2],
}

/// Intersectable shapes, with what `hit` needs precomputed.
#[derive(Debug, Clone)]
pub enum Shape {
    /// Parallelogram `center + a·u + b·v`, a, b ∈ [−1, 1] (u, v: half-edge vectors).
    Quad {
        center: Vec3,
        u: Vec3,
        v: Vec3,
        normal: Vec3,
        u_len: f64,
        v_len: f64,
        /// Rows of the inverse of [u v n]ᵀ restricted to the plane (dual basis).
        du: Vec3,
        dv: Vec3,
    },
    /// Infinite plane through `point` with `normal`; texture axes `tu`, `tv`.
    Plane {
        point: Vec3,
        normal: Vec3,
        tu: Vec3,
        tv: Vec3,
    },
    /// Box of half extents `half` around `center`, rotated by `yaw` about the vertical (y) axis.
    Box {
        center: Vec3,
        half: Vec3,
        cos_yaw: f64,
        sin_yaw: f64,
    },
    Sphere {
        center: Vec3,
        radius: f64,
    },
    /// Vertical (y-axis) capped cylinder centred at `center`.
    Cylinder {
        center: Vec3,
        radius: f64,
        half_height: f64,
    },
}

const EPS: f64 = 1e-9;

impl Shape {
    pub fn quad(center: Vec3, u: Vec3, v: Vec3) -> Self {
        let n = u.cross(v);
        let normal = n.normalized();
        // Dual basis: du·u = 1, du·v = 0, and likewise dv.
        let nn = n.dot(n).max(EPS);
        let du = v.cross(n) * (1.0 / nn);
        let dv = n.cross(u) * (1.0 / nn);
        Shape::Quad {
            center,
            u,
            v,
            normal,
            u_len: u.length(),
            v_len: v.length(),
            du,
            dv,
        }
    }

    pub fn plane(point: Vec3, normal: Vec3) -> Self {
        let normal = normal.normalized();
        let helper = if normal.y.abs() < 0.9 {
            Vec3::new(0.0, 1.0, 0.0)
        } else {
            Vec3::new(1.0, 0.0, 0.0)
        };
        let tu = helper.cross(normal).normalized();
        let tv = normal.cross(tu);
        Shape::Plane {
            point,
            normal,
            tu,
            tv,
        }
    }

    /// A sphere enclosing the shape (`None`: unbounded), for a cheap rejection test.
    pub fn bounding_sphere(&self) -> Option<(Vec3, f64)> {
        match *self {
            Shape::Quad { center, u, v, .. } => Some((center, (u.dot(u) + v.dot(v)).sqrt())),
            Shape::Plane { .. } => None,
            Shape::Box { center, half, .. } => Some((center, half.length())),
            Shape::Sphere { center, radius } => Some((center, radius)),
            Shape::Cylinder {
                center,
                radius,
                half_height,
            } => Some((center, (radius * radius + half_height * half_height).sqrt())),
        }
    }

    /// Nearest intersection with `t > t_min`.
    pub fn hit(&self, ray: &Ray, t_min: f64) -> Option<Hit> {
        match *self {
            Shape::Quad {
                center,
                u,
                v,
                normal,
                u_len,
                v_len,
                du,
                dv,
            } => {
                let denom = normal.dot(ray.dir);
                if denom.abs() < EPS {
                    return None;
                }
                let t = normal.dot(center - ray.origin) / denom;
                if t <= t_min {
                    return None;
                }
                let p = ray.origin + ray.dir * t;
                let d = p - center;
                let a = du.dot(d);
                let b = dv.dot(d);
                if a.abs() > 1.0 || b.abs() > 1.0 {
                    return None;
                }
                let _ = (u, v);
                Some(Hit {
                    t,
                    point: p,
                    normal: facing(normal, ray.dir),
                    uv_m: [(a + 1.0) * u_len, (b + 1.0) * v_len],
                })
            }
            Shape::Plane {
                point,
                normal,
                tu,
                tv,
            } => {
                let denom = normal.dot(ray.dir);
                if denom.abs() < EPS {
                    return None;
                }
                let t = normal.dot(point - ray.origin) / denom;
                if t <= t_min {
                    return None;
                }
                let p = ray.origin + ray.dir * t;
                let d = p - point;
                Some(Hit {
                    t,
                    point: p,
                    normal: facing(normal, ray.dir),
                    uv_m: [tu.dot(d), tv.dot(d)],
                })
            }
            Shape::Box {
                center,
                half,
                cos_yaw,
                sin_yaw,
            } => {
                // Into box-local coordinates (rotate by −yaw about y).
                let to_local = |w: Vec3| {
                    Vec3::new(
                        cos_yaw * w.x - sin_yaw * w.z,
                        w.y,
                        sin_yaw * w.x + cos_yaw * w.z,
                    )
                };
                let to_world = |l: Vec3| {
                    Vec3::new(
                        cos_yaw * l.x + sin_yaw * l.z,
                        l.y,
                        -sin_yaw * l.x + cos_yaw * l.z,
                    )
                };
                let o = to_local(ray.origin - center);
                let d = to_local(ray.dir);
                let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
                let mut axis0 = 0usize;
                let mut axis1 = 0usize;
                for (axis, (oc, dc, h)) in
                    [(o.x, d.x, half.x), (o.y, d.y, half.y), (o.z, d.z, half.z)]
                        .into_iter()
                        .enumerate()
                {
                    if dc.abs() < EPS {
                        if oc.abs() > h {
                            return None;
                        }
                        continue;
                    }
                    let (mut a, mut b) = ((-h - oc) / dc, (h - oc) / dc);
                    if a > b {
                        std::mem::swap(&mut a, &mut b);
                    }
                    if a > t0 {
                        t0 = a;
                        axis0 = axis;
                    }
                    if b < t1 {
                        t1 = b;
                        axis1 = axis;
                    }
                    if t0 > t1 {
                        return None;
                    }
                }
                let (t, axis) = if t0 > t_min {
                    (t0, axis0)
                } else if t1 > t_min {
                    (t1, axis1)
                } else {
                    return None;
                };
                let pl = o + d * t;
                let mut nl = Vec3::default();
                let uv_m = match axis {
                    0 => {
                        nl.x = pl.x.signum();
                        [pl.z + half.z, pl.y + half.y]
                    }
                    1 => {
                        nl.y = pl.y.signum();
                        [pl.x + half.x, pl.z + half.z]
                    }
                    _ => {
                        nl.z = pl.z.signum();
                        [pl.x + half.x, pl.y + half.y]
                    }
                };
                Some(Hit {
                    t,
                    point: ray.origin + ray.dir * t,
                    normal: facing(to_world(nl), ray.dir),
                    uv_m,
                })
            }
            Shape::Sphere { center, radius } => {
                let oc = ray.origin - center;
                let b = oc.dot(ray.dir);
                let c = oc.dot(oc) - radius * radius;
                let disc = b * b - c;
                if disc < 0.0 {
                    return None;
                }
                let sq = disc.sqrt();
                let t = if -b - sq > t_min {
                    -b - sq
                } else if -b + sq > t_min {
                    -b + sq
                } else {
                    return None;
                };
                let p = ray.origin + ray.dir * t;
                let n = (p - center) * (1.0 / radius);
                let lon = n.x.atan2(-n.z);
                let lat = n.y.clamp(-1.0, 1.0).asin();
                Some(Hit {
                    t,
                    point: p,
                    normal: facing(n, ray.dir),
                    uv_m: [(lon + std::f64::consts::PI) * radius, (lat + 1.6) * radius],
                })
            }
            Shape::Cylinder {
                center,
                radius,
                half_height,
            } => {
                let o = ray.origin - center;
                let d = ray.dir;
                let mut best: Option<(f64, Vec3, [f64; 2])> = None;
                // Side: x² + z² = r².
                let a = d.x * d.x + d.z * d.z;
                if a > EPS {
                    let b = o.x * d.x + o.z * d.z;
                    let c = o.x * o.x + o.z * o.z - radius * radius;
                    let disc = b * b - a * c;
                    if disc >= 0.0 {
                        let sq = disc.sqrt();
                        for t in [(-b - sq) / a, (-b + sq) / a] {
                            if t > t_min {
                                let p = o + d * t;
                                if p.y.abs() <= half_height {
                                    let n = Vec3::new(p.x / radius, 0.0, p.z / radius);
                                    let ang = p.x.atan2(-p.z) + std::f64::consts::PI;
                                    best = Some((t, n, [ang * radius, p.y + half_height]));
                                    break;
                                }
                            }
                        }
                    }
                }
                // Caps.
                if d.y.abs() > EPS {
                    for cap in [-half_height, half_height] {
                        let t = (cap - o.y) / d.y;
                        if t > t_min && best.is_none_or(|(bt, _, _)| t < bt) {
                            let p = o + d * t;
                            if p.x * p.x + p.z * p.z <= radius * radius {
                                let n = Vec3::new(0.0, cap.signum(), 0.0);
                                best = Some((t, n, [p.x + radius, p.z + radius]));
                            }
                        }
                    }
                }
                best.map(|(t, n, uv_m)| Hit {
                    t,
                    point: ray.origin + ray.dir * t,
                    normal: facing(n, ray.dir),
                    uv_m,
                })
            }
        }
    }
}

/// The normal turned towards the incoming ray (surfaces are two-sided).
#[inline]
fn facing(n: Vec3, dir: Vec3) -> Vec3 {
    if n.dot(dir) > 0.0 {
        -n
    } else {
        n
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ray(o: [f64; 3], d: [f64; 3]) -> Ray {
        Ray {
            origin: Vec3::from_array(o),
            dir: Vec3::from_array(d).normalized(),
        }
    }

    #[test]
    fn quad_hit_and_bounds() {
        let q = Shape::quad(
            Vec3::new(0.0, 0.0, 2.0),
            Vec3::new(0.5, 0.0, 0.0),
            Vec3::new(0.0, 0.25, 0.0),
        );
        let h = q.hit(&ray([0.0, 0.0, 0.0], [0.0, 0.0, 1.0]), 0.0).unwrap();
        assert!((h.t - 2.0).abs() < 1e-12);
        assert!((h.uv_m[0] - 0.5).abs() < 1e-12 && (h.uv_m[1] - 0.25).abs() < 1e-12);
        assert!(h.normal.z < 0.0, "normal faces the camera");
        assert!(q.hit(&ray([0.0, 0.0, 0.0], [0.3, 0.0, 1.0]), 0.0).is_none());
    }

    #[test]
    fn sphere_box_cylinder_front_faces() {
        let r = ray([0.0, 0.0, 0.0], [0.0, 0.0, 1.0]);
        let s = Shape::Sphere {
            center: Vec3::new(0.0, 0.0, 3.0),
            radius: 0.5,
        };
        assert!((s.hit(&r, 0.0).unwrap().t - 2.5).abs() < 1e-12);
        let b = Shape::Box {
            center: Vec3::new(0.0, 0.0, 3.0),
            half: Vec3::new(0.2, 0.2, 0.2),
            cos_yaw: 1.0,
            sin_yaw: 0.0,
        };
        assert!((b.hit(&r, 0.0).unwrap().t - 2.8).abs() < 1e-12);
        let yaw = std::f64::consts::FRAC_PI_4;
        let b45 = Shape::Box {
            center: Vec3::new(0.0, 0.0, 3.0),
            half: Vec3::new(0.2, 0.2, 0.2),
            cos_yaw: yaw.cos(),
            sin_yaw: yaw.sin(),
        };
        assert!((b45.hit(&r, 0.0).unwrap().t - (3.0 - 0.2 * 2f64.sqrt())).abs() < 1e-9);
        let c = Shape::Cylinder {
            center: Vec3::new(0.0, 0.0, 3.0),
            radius: 0.3,
            half_height: 0.5,
        };
        let h = c.hit(&r, 0.0).unwrap();
        assert!((h.t - 2.7).abs() < 1e-12 && h.normal.z < -0.99);
        // From above, the cap.
        let down = ray([0.0, -2.0, 3.0], [0.0, 1.0, 0.0]);
        assert!((c.hit(&down, 0.0).unwrap().t - 1.5).abs() < 1e-12);
    }

    #[test]
    fn plane_texture_axes_are_orthonormal() {
        if let Shape::Plane { normal, tu, tv, .. } =
            Shape::plane(Vec3::new(0.0, 1.0, 0.0), Vec3::new(0.0, -1.0, 0.2))
        {
            assert!(tu.dot(normal).abs() < 1e-12 && tv.dot(normal).abs() < 1e-12);
            assert!((tu.length() - 1.0).abs() < 1e-12 && tu.dot(tv).abs() < 1e-12);
        } else {
            unreachable!()
        }
    }
}
