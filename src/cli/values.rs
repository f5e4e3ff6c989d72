//! Value parsers for every number given on the command line.
//!
//! A number is checked where it enters, by clap, so that NaN, infinities, negative values
//! where they mean nothing and sizes that only allocate (4e9 scans, a 100000x100000 board) are
//! refused before any work starts. clap's message then names the option and the value; ours
//! says the allowed range. Each parser is a closure over its bounds, so one definition serves
//! every option with the same kind of number.

use std::fmt::Display;

/// One side of a range: whether the bound itself is allowed.
#[derive(Debug, Clone, Copy)]
enum Bound {
    Closed(f64),
    Open(f64),
}

/// A range of real numbers, always finite (bounds included), for messages and checks.
#[derive(Debug, Clone, Copy)]
struct RealRange {
    low: Bound,
    high: f64,
}

impl RealRange {
    fn contains(&self, v: f64) -> bool {
        let above = match self.low {
            Bound::Closed(l) => v >= l,
            Bound::Open(l) => v > l,
        };
        v.is_finite() && above && v <= self.high
    }

    fn describe(&self) -> String {
        match self.low {
            Bound::Closed(l) => format!("[{l}, {}]", self.high),
            Bound::Open(l) => format!("({l}, {}]", self.high),
        }
    }

    fn parse(&self, s: &str) -> Result<f64, String> {
        let v: f64 = s
            .trim()
            .parse()
            .map_err(|_| format!("`{s}` is not a number"))?;
        if self.contains(v) {
            Ok(v)
        } else {
            Err(format!(
                "must be a finite number in {}, got {s}",
                self.describe()
            ))
        }
    }
}

/// A real number in `[low, high]`.
pub fn number_in(
    low: f64,
    high: f64,
) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync + 'static {
    let range = RealRange {
        low: Bound::Closed(low),
        high,
    };
    move |s| range.parse(s)
}

/// A real number in `(0, high]`: durations, sizes, rates.
pub fn positive_up_to(
    high: f64,
) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync + 'static {
    let range = RealRange {
        low: Bound::Open(0.0),
        high,
    };
    move |s| range.parse(s)
}

/// A probability or a fraction: `[0, 1]`.
pub fn probability(s: &str) -> Result<f64, String> {
    number_in(0.0, 1.0)(s)
}

/// A real number in `[low, high]`, for options the library takes as `f32`.
pub fn number_in_f32(
    low: f32,
    high: f32,
) -> impl Fn(&str) -> Result<f32, String> + Clone + Send + Sync + 'static {
    let range = RealRange {
        low: Bound::Closed(low as f64),
        high: high as f64,
    };
    // In range as f64 and the bounds are f32: the conversion is exact enough and finite.
    move |s| range.parse(s).map(|v| v as f32)
}

/// A whole number in `[low, high]`.
pub fn count_in<T>(
    low: T,
    high: T,
) -> impl Fn(&str) -> Result<T, String> + Clone + Send + Sync + 'static
where
    T: std::str::FromStr + PartialOrd + Copy + Display + Send + Sync + 'static,
{
    move |s| {
        let v: T = s
            .trim()
            .parse()
            .map_err(|_| format!("`{s}` is not a whole number (allowed: {low} to {high})"))?;
        if v >= low && v <= high {
            Ok(v)
        } else {
            Err(format!(
                "must be a whole number from {low} to {high}, got {s}"
            ))
        }
    }
}

/// Most inner corners a checkerboard may have along one side: far beyond any printed target,
/// small enough that a typo cannot start a search over ten billion corners.
pub const MAX_BOARD_CORNERS: usize = 64;

/// `COLSxROWS` inner corners, each from 2 to [`MAX_BOARD_CORNERS`].
pub fn board_size(s: &str) -> Result<(usize, usize), String> {
    let (c, r) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected COLSxROWS such as 9x6, got `{s}`"))?;
    let side = count_in(2usize, MAX_BOARD_CORNERS);
    let parse = |v: &str| {
        side(v).map_err(|_| {
            format!(
                "expected COLSxROWS with counts from 2 to {MAX_BOARD_CORNERS} such as 9x6, got `{s}`"
            )
        })
    };
    Ok((parse(c)?, parse(r)?))
}

/// Longest run (record, emulate, stream) in seconds: 30 days. Beyond it a number is a typo,
/// and `Duration::from_secs_f64` would overflow long before f64 does.
pub const MAX_RUN_SECONDS: f64 = 30.0 * 86400.0;

/// Longest simulated drive or session, seconds (an hour; every second costs memory).
pub const MAX_SIM_SECONDS: f64 = 3600.0;

/// Highest camera frame rate, frames per second.
pub const MAX_FPS: f64 = 60.0;

/// `--model`: a lens model by its ROS name (`fisheye` is equidistant).
pub fn lens_model(s: &str) -> Result<lidarcam::camera::LensModel, String> {
    lidarcam::camera::LensModel::from_ros_name(s).ok_or_else(|| {
        format!(
            "`{s}` is not a lens model: plumb_bob, rational_polynomial or equidistant (fisheye)"
        )
    })
}

/// A simulated camera's profile by name: `linear` or `realistic`.
pub fn camera_profile(s: &str) -> Result<lidarcam::sim::camera::CameraProfile, String> {
    use lidarcam::sim::camera::CameraProfile;
    [CameraProfile::Linear, CameraProfile::Realistic]
        .into_iter()
        .find(|p| p.name() == s)
        .ok_or_else(|| format!("`{s}` is not a camera profile: linear or realistic"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn real_ranges_refuse_non_finite_and_out_of_range() {
        let p = positive_up_to(10.0);
        assert_eq!(p("2.5"), Ok(2.5));
        assert_eq!(p("10"), Ok(10.0));
        for bad in ["0", "-1", "nan", "NaN", "inf", "-inf", "1e300", "10.0001"] {
            let e = p(bad).unwrap_err();
            assert!(e.contains("(0, 10]") && e.contains(bad), "{bad}: {e}");
        }
        assert!(p("x").unwrap_err().contains("not a number"));
        assert_eq!(probability("0"), Ok(0.0));
        assert_eq!(probability("1"), Ok(1.0));
        assert!(probability("1.5").unwrap_err().contains("[0, 1]"));
        let f = number_in_f32(0.0, 1.0);
        assert_eq!(f("0.25"), Ok(0.25f32));
        assert!(f("nan").is_err());
    }

    #[test]
    fn counts_and_boards() {
        let c = count_in(1usize, 1000);
        assert_eq!(c("1000"), Ok(1000));
        for bad in ["0", "1001", "4000000000", "-1", "1.5"] {
            assert!(c(bad).unwrap_err().contains("1 to 1000"), "{bad}");
        }
        assert_eq!(board_size("9x6"), Ok((9, 6)));
        assert_eq!(board_size("64X2"), Ok((64, 2)));
        for bad in ["100000x100000", "1x6", "9x65", "9", "ax6"] {
            assert!(board_size(bad).is_err(), "{bad}");
        }
    }
}
