//! Motion model of the lens axis: trapezoidal velocity profile (speed and acceleration limits)
//! integrated in small time steps, and a backlash dead band between motor and lens carriage.
//! Pure functions of state and `dt_s`, so they are tested without clocks.

/// One integration step of a velocity-and-acceleration-limited approach to `target`.
///
/// Returns the new `(position, velocity)`; arrival is `position == target && velocity == 0`.
/// The speed follows min(accelerate, `max_speed`, braking curve ≈ √(2·a·distance)), so the axis
/// decelerates onto the target without creeping, and it snaps onto the target within half a
/// step (sub-step quantisation) instead of overshooting.
pub fn profile_step(
    position: f64,
    velocity: f64,
    target: f64,
    max_speed: f64,
    accel: f64,
    dt_s: f64,
) -> (f64, f64) {
    let dist = target - position;
    let dv = accel * dt_s;
    if dist == 0.0 && velocity == 0.0 {
        return (target, 0.0);
    }
    let dir = if dist > 0.0 { 1.0 } else { -1.0 };
    if velocity * dir < 0.0 {
        // Moving away from the target: brake at full deceleration first.
        let new_velocity = velocity - velocity.signum() * dv.min(velocity.abs());
        let new_position = position + 0.5 * (velocity + new_velocity) * dt_s;
        return (new_position, new_velocity);
    }
    let speed = velocity.abs();
    // Largest end-of-step speed s' from which we can still stop on the target after this step:
    // s'² ≤ 2a·(d − ½(s + s')·dt), solved for s'.
    let ad = accel * dt_s;
    let reserve = (dist.abs() - 0.5 * speed * dt_s).max(0.0);
    let braking_curve = 0.5 * (-ad + (ad * ad + 8.0 * accel * reserve).sqrt());
    let new_speed = (speed + dv)
        .min(max_speed)
        .min(braking_curve)
        .max(speed - dv)
        .max(0.0);
    let new_position = position + dir * 0.5 * (speed + new_speed) * dt_s;
    let remaining = (target - new_position) * dir;
    if remaining <= 0.5 {
        (target, 0.0)
    } else {
        (new_position, dir * new_speed)
    }
}

/// Time of a rest-to-rest trapezoidal move over `distance` (used by tests and the host's timeout
/// model): accelerate, cruise at `max_speed`, decelerate.
pub fn move_time_s(distance: f64, max_speed: f64, accel: f64) -> f64 {
    let d = distance.abs();
    let d_ramp = max_speed * max_speed / accel; // accelerate + decelerate
    if d >= d_ramp {
        2.0 * max_speed / accel + (d - d_ramp) / max_speed
    } else {
        2.0 * (d / accel).sqrt()
    }
}

/// Lens carriage position after the motor moved to `motor`, with a dead band of `backlash`:
/// the carriage moves only when the motor pushes it. Carriage ∈ [motor, motor + backlash]:
/// after a positive move carriage = motor, after a negative move carriage = motor + backlash.
pub fn backlash_follow(carriage: f64, motor: f64, backlash: f64) -> f64 {
    if motor > carriage {
        motor
    } else if motor + backlash < carriage {
        motor + backlash
    } else {
        carriage
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(start: f64, target: f64, vmax: f64, accel: f64, dt: f64) -> (f64, usize, f64) {
        let (mut p, mut v) = (start, 0.0);
        let mut peak: f64 = 0.0;
        for i in 0..1_000_000 {
            let (np, nv) = profile_step(p, v, target, vmax, accel, dt);
            assert!(nv.abs() <= vmax + 1e-9, "speed limit exceeded: {nv}");
            assert!(
                (nv - v).abs() <= accel * dt + 1e-9 || (np == target && nv == 0.0),
                "acceleration limit exceeded"
            );
            peak = peak.max(nv.abs());
            p = np;
            v = nv;
            if p == target && v == 0.0 {
                return (p, i + 1, peak);
            }
        }
        panic!("never arrived");
    }

    #[test]
    fn reaches_target_within_limits_and_near_the_analytic_time() {
        for &(start, target) in &[(0.0, 4000.0), (4000.0, 0.0), (100.0, 130.0), (0.0, 1.0)] {
            let dt = 0.001;
            let (p, ticks, peak) = run(start, target, 8000.0, 40_000.0, dt);
            assert_eq!(p, target);
            let t = ticks as f64 * dt;
            let want = move_time_s(target - start, 8000.0, 40_000.0);
            assert!((t - want).abs() <= 0.008 + 0.01 * want, "t {t} vs {want}");
            assert!(peak <= 8000.0);
        }
    }

    #[test]
    fn retarget_while_moving_reverses_smoothly() {
        let (mut p, mut v) = (0.0, 0.0);
        for _ in 0..100 {
            (p, v) = profile_step(p, v, 10_000.0, 8000.0, 40_000.0, 0.001);
        }
        assert!(v > 0.0);
        // New target behind us: the velocity must fall before it changes sign.
        let mut prev_v = v;
        for _ in 0..100_000 {
            (p, v) = profile_step(p, v, -500.0, 8000.0, 40_000.0, 0.001);
            if p == -500.0 && v == 0.0 {
                return;
            }
            assert!((v - prev_v).abs() <= 40.0 + 1e-9);
            prev_v = v;
        }
        panic!("never arrived after retarget");
    }

    #[test]
    fn trapezoid_time_formula() {
        // Triangle: d = 400 with a = 40,000 → t = 2·sqrt(0.01) = 0.2 s.
        assert!((move_time_s(400.0, 8000.0, 40_000.0) - 0.2).abs() < 1e-12);
        // Trapezoid: ramps cover 1600 steps in 0.4 s, cruise 2400 steps at 8000 → 0.7 s.
        assert!((move_time_s(4000.0, 8000.0, 40_000.0) - 0.7).abs() < 1e-12);
    }

    #[test]
    fn backlash_dead_band() {
        let b = 10.0;
        let mut c = 0.0;
        c = backlash_follow(c, 50.0, b);
        assert_eq!(c, 50.0);
        c = backlash_follow(c, 45.0, b); // reversing: slack taken up, carriage stays
        assert_eq!(c, 50.0);
        c = backlash_follow(c, 30.0, b);
        assert_eq!(c, 40.0);
        c = backlash_follow(c, 35.0, b);
        assert_eq!(c, 40.0);
        c = backlash_follow(c, 41.0, b);
        assert_eq!(c, 41.0);
    }
}
