//! The V-shaped calibration board: its geometry, and its detection in scans and images.
//!
//! # The board
//!
//! Two planar wings joined along a vertical fold, standing on the floor with the fold towards
//! the sensors. Each wing is a right trapezoid: the fold (height `Hb`), a bottom edge of width
//! `w0` on the floor, a top edge of width `w1`, and a slanted outer edge. A horizontal scan plane
//! at height z crosses a wing along a segment of length `w(z) = w0 + (w1 - w0) z / Hb`.
//!
//! # Frames
//!
//! Board frame: origin at the foot of the fold, z up along the fold, +x pointing out of the
//! fold towards the viewer (along the bisector of the V). The wings run back from the fold; the
//! left wing (as seen by a viewer in front of the board) along `(-cos h, -sin h, 0)`, the right
//! wing along `(-cos h, sin h, 0)`, with `h` half the opening angle. Wing coordinates `(s, z)`:
//! `s` metres along the wing from the fold, `z` metres up.
//!
//! Detection is in [`scan`] (2D LiDAR) and [`image`] (camera).

pub mod image;
pub mod scan;

use nalgebra::{Point2, Point3, Vector3};
use serde::{Deserialize, Serialize};

/// Which wing of the board, as seen from the robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Wing {
    Left,
    Right,
}

impl Wing {
    pub const BOTH: [Wing; 2] = [Wing::Left, Wing::Right];
    pub fn index(self) -> usize {
        match self {
            Wing::Left => 0,
            Wing::Right => 1,
        }
    }
}

/// Geometry and colours of a V-board (the `[vboard]` table of a rig).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VBoard {
    /// Height of the fold, metres.
    pub fold_height_m: f64,
    /// Width of each wing at the floor, metres.
    pub bottom_width_m: f64,
    /// Width of each wing at the top, metres.
    pub top_width_m: f64,
    /// Angle between the wings, degrees (90-120 is typical).
    pub opening_angle_deg: f64,
    /// Colour of the left wing as the camera sees it, 8-bit RGB.
    pub left_wing_rgb: [u8; 3],
    /// Colour of the right wing, 8-bit RGB.
    pub right_wing_rgb: [u8; 3],
}

impl VBoard {
    /// Checks the geometry; on failure returns the offending key and why.
    pub fn check(&self) -> Result<(), (String, String)> {
        for (key, v) in [
            ("fold_height_m", self.fold_height_m),
            ("bottom_width_m", self.bottom_width_m),
            ("top_width_m", self.top_width_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err((key.into(), format!("must be a positive number, got {v}")));
            }
        }
        if (self.top_width_m - self.bottom_width_m).abs() < 0.1 * self.fold_height_m {
            return Err((
                "top_width_m".into(),
                format!(
                    "top_width_m ({}) must differ from bottom_width_m ({}) by at least a tenth of the fold height: \
                     the slant is what tells the scan plane's height",
                    self.top_width_m, self.bottom_width_m
                ),
            ));
        }
        if !(30.0..=170.0).contains(&self.opening_angle_deg) {
            return Err((
                "opening_angle_deg".into(),
                format!(
                    "must be within 30-170 degrees, got {}",
                    self.opening_angle_deg
                ),
            ));
        }
        if self.left_wing_rgb == self.right_wing_rgb {
            return Err((
                "right_wing_rgb".into(),
                "the two wings need different colours to be told apart".into(),
            ));
        }
        Ok(())
    }

    /// Width of a wing at height `z_m` above the floor.
    pub fn width_at(&self, z_m: f64) -> f64 {
        self.bottom_width_m + (self.top_width_m - self.bottom_width_m) * z_m / self.fold_height_m
    }

    /// Height at which a wing is `width_m` wide (inverse of [`Self::width_at`]).
    pub fn height_at_width(&self, width_m: f64) -> f64 {
        (width_m - self.bottom_width_m) * self.fold_height_m
            / (self.top_width_m - self.bottom_width_m)
    }

    /// Half the opening angle, radians.
    pub fn half_angle_rad(&self) -> f64 {
        0.5 * self.opening_angle_deg.to_radians()
    }

    /// Unit direction of a wing (from the fold outwards) in the board frame.
    pub fn wing_direction(&self, wing: Wing) -> Vector3<f64> {
        let h = self.half_angle_rad();
        match wing {
            Wing::Left => Vector3::new(-h.cos(), -h.sin(), 0.0),
            Wing::Right => Vector3::new(-h.cos(), h.sin(), 0.0),
        }
    }

    /// The board-frame point at wing coordinates `(s, z)`.
    pub fn board_point(&self, wing: Wing, wing_point: &Point2<f64>) -> Point3<f64> {
        Point3::from(self.wing_direction(wing) * wing_point.x + Vector3::z() * wing_point.y)
    }

    /// Unit normal of a wing's plane in the board frame, pointing to the viewer's side.
    pub fn wing_normal(&self, wing: Wing) -> Vector3<f64> {
        let n = self.wing_direction(wing).cross(&Vector3::z());
        if n.x < 0.0 { -n } else { n }
    }

    /// The four corners of a wing in wing coordinates, in the order fold bottom, outer bottom,
    /// outer top, fold top (a closed polygon).
    pub fn wing_corners(&self) -> [Point2<f64>; 4] {
        [
            Point2::new(0.0, 0.0),
            Point2::new(self.bottom_width_m, 0.0),
            Point2::new(self.top_width_m, self.fold_height_m),
            Point2::new(0.0, self.fold_height_m),
        ]
    }

    /// Colour of a wing.
    pub fn wing_rgb(&self, wing: Wing) -> [u8; 3] {
        match wing {
            Wing::Left => self.left_wing_rgb,
            Wing::Right => self.right_wing_rgb,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn board() -> VBoard {
        crate::rig::default_rig().vboard.unwrap()
    }

    #[test]
    fn width_and_height_are_inverse() {
        let b = board();
        assert!((b.width_at(0.0) - 0.15).abs() < 1e-12);
        assert!((b.width_at(0.8) - 1.0).abs() < 1e-12);
        for z in [0.12, 0.42, 0.7] {
            assert!((b.height_at_width(b.width_at(z)) - z).abs() < 1e-12);
        }
    }

    #[test]
    fn wings_open_by_the_opening_angle_and_face_the_viewer() {
        let b = board();
        let (l, r) = (b.wing_direction(Wing::Left), b.wing_direction(Wing::Right));
        assert!((l.angle(&r).to_degrees() - 100.0).abs() < 1e-9);
        for w in Wing::BOTH {
            let n = b.wing_normal(w);
            assert!(n.x > 0.0 && n.dot(&b.wing_direction(w)).abs() < 1e-12);
        }
        // Seen from +x (viewer faces -x, its left is -y), the left wing is at -y.
        assert!(l.y < 0.0 && r.y > 0.0);
    }
}
