//! The base's velocity limits, and the clamp every velocity command goes through.
//!
//! A real Kobuki is rated 0.7 m/s and 180 deg/s; a command beyond that (a typo, a planner's
//! overshoot) would otherwise drive its wheels as fast as the 16-bit speed field allows. The
//! limits come from the rig (`[base] max_linear_m_s`, `max_angular_rad_s`) and default to a
//! Kobuki's. Both the driver and the emulator apply them.

use serde::Serialize;

use crate::rig::BaseSpec;

/// A Kobuki's rated top speed, m/s.
pub const KOBUKI_MAX_LINEAR_M_S: f64 = 0.7;
/// A Kobuki's rated top turn rate, rad/s (180 deg/s).
pub const KOBUKI_MAX_ANGULAR_RAD_S: f64 = std::f64::consts::PI;

/// The fastest a base may be told to go.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct VelocityLimits {
    pub max_linear_m_s: f64,
    pub max_angular_rad_s: f64,
}

impl Default for VelocityLimits {
    fn default() -> Self {
        VelocityLimits {
            max_linear_m_s: KOBUKI_MAX_LINEAR_M_S,
            max_angular_rad_s: KOBUKI_MAX_ANGULAR_RAD_S,
        }
    }
}

/// A velocity command after the clamp.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ClampedVelocity {
    pub linear_m_s: f64,
    pub angular_rad_s: f64,
    /// Whether the request was beyond the limits (or not a number) and was changed.
    pub clamped: bool,
}

impl VelocityLimits {
    /// The rig's limits, a Kobuki's where the rig does not say.
    pub fn from_base(base: &BaseSpec) -> Self {
        let d = Self::default();
        VelocityLimits {
            max_linear_m_s: base.max_linear_m_s.unwrap_or(d.max_linear_m_s),
            max_angular_rad_s: base.max_angular_rad_s.unwrap_or(d.max_angular_rad_s),
        }
    }

    /// `v` (m/s) and `w` (rad/s) brought within the limits. Both are scaled by one factor, so
    /// that the base keeps the arc it was asked to drive, only slower. A request that is not
    /// a number stops the base: nothing else is safe.
    pub fn clamp(&self, v: f64, w: f64) -> ClampedVelocity {
        if !(v.is_finite() && w.is_finite()) {
            return ClampedVelocity {
                linear_m_s: 0.0,
                angular_rad_s: 0.0,
                clamped: true,
            };
        }
        let scale = 1f64
            .min(self.max_linear_m_s / v.abs())
            .min(self.max_angular_rad_s / w.abs());
        if scale >= 1.0 {
            return ClampedVelocity {
                linear_m_s: v,
                angular_rad_s: w,
                clamped: false,
            };
        }
        ClampedVelocity {
            linear_m_s: v * scale,
            angular_rad_s: w * scale,
            clamped: true,
        }
    }

    /// Wheel speeds (left, right; m/s) of a base with wheel base `b` brought within the
    /// limits, as [`VelocityLimits::clamp`] does for the velocity they make.
    pub fn clamp_wheels(&self, (left, right): (f64, f64), b: f64) -> ((f64, f64), bool) {
        let c = self.clamp((left + right) / 2.0, (right - left) / b);
        let half = c.angular_rad_s * b / 2.0;
        ((c.linear_m_s - half, c.linear_m_s + half), c.clamped)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_within_the_limits_pass_and_others_keep_their_arc() {
        let l = VelocityLimits::default();
        let c = l.clamp(0.3, -1.0);
        assert_eq!(
            (c.linear_m_s, c.angular_rad_s, c.clamped),
            (0.3, -1.0, false)
        );
        let c = l.clamp(2.0, 0.0);
        assert!(c.clamped && (c.linear_m_s - 0.7).abs() < 1e-12 && c.angular_rad_s == 0.0);
        let c = l.clamp(-1.4, 1.0);
        assert!(c.clamped && (c.linear_m_s + 0.7).abs() < 1e-12);
        // Radius v / w kept.
        assert!((c.linear_m_s / c.angular_rad_s + 1.4).abs() < 1e-12);
        let c = l.clamp(0.1, 10.0);
        assert!((c.angular_rad_s - std::f64::consts::PI).abs() < 1e-12);
        assert!((c.linear_m_s / c.angular_rad_s - 0.01).abs() < 1e-12);
        for (v, w) in [
            (f64::NAN, 0.0),
            (0.1, f64::INFINITY),
            (1e300, f64::NEG_INFINITY),
        ] {
            let c = l.clamp(v, w);
            assert_eq!((c.linear_m_s, c.angular_rad_s, c.clamped), (0.0, 0.0, true));
        }
        let c = l.clamp(1e300, 0.0);
        assert!((c.linear_m_s - 0.7).abs() < 1e-12);
    }

    #[test]
    fn wheel_speeds_are_clamped_through_the_velocity_they_make() {
        let l = VelocityLimits::default();
        let b = 0.23;
        let ((vl, vr), clamped) = l.clamp_wheels((2.0, 2.0), b);
        assert!(clamped && (vl - 0.7).abs() < 1e-12 && (vr - 0.7).abs() < 1e-12);
        // Spinning in place at 5 rad/s: wheels at -/+ 0.575 m/s, brought to pi rad/s.
        let ((vl, vr), clamped) = l.clamp_wheels((-0.575, 0.575), b);
        assert!(clamped);
        assert!(((vr - vl) / b - std::f64::consts::PI).abs() < 1e-9);
        let (w, clamped) = l.clamp_wheels((0.2, 0.3), b);
        assert!(!clamped && (w.0 - 0.2).abs() < 1e-12 && (w.1 - 0.3).abs() < 1e-12);
    }
}
