//! Planar homographies: normalised DLT, RANSAC, and Levenberg-Marquardt on pixel error.
//!
//! A homography `H` maps plane points `(x, y, 1)` (metres) to pixels `(u, v, 1)` up to scale.
//! Results are scaled so that `H[(2, 2)] = 1`.

use nalgebra::{DMatrix, DVector, Matrix3, Point2, Vector3};
use rand::Rng;
use rand::seq::index::sample;

use crate::calib::lm;

/// Errors of homography estimation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum HomographyError {
    #[error("a homography needs at least 4 correspondences, got {actual}")]
    TooFew { actual: usize },
    #[error("the points are degenerate (collinear or coincident)")]
    Degenerate,
}

/// Applies `h` to a plane point.
pub fn apply(h: &Matrix3<f64>, p: &Point2<f64>) -> Point2<f64> {
    let q = h * Vector3::new(p.x, p.y, 1.0);
    Point2::new(q.x / q.z, q.y / q.z)
}

/// Scales `h` so that its last element is 1 (when it is not near 0).
pub fn normalized(h: &Matrix3<f64>) -> Matrix3<f64> {
    if h[(2, 2)].abs() > 1e-12 {
        h / h[(2, 2)]
    } else {
        h / h.norm()
    }
}

/// Hartley's conditioning: translate to the centroid, scale to mean distance sqrt(2).
pub(crate) fn conditioner(points: &[Point2<f64>]) -> Option<Matrix3<f64>> {
    let n = points.len() as f64;
    let c = points
        .iter()
        .fold(Vector3::zeros(), |a, p| a + Vector3::new(p.x, p.y, 0.0))
        / n;
    let mean_dist = points
        .iter()
        .map(|p| ((p.x - c.x).powi(2) + (p.y - c.y).powi(2)).sqrt())
        .sum::<f64>()
        / n;
    if mean_dist < 1e-12 {
        return None;
    }
    let s = std::f64::consts::SQRT_2 / mean_dist;
    Some(Matrix3::new(
        s,
        0.0,
        -s * c.x,
        0.0,
        s,
        -s * c.y,
        0.0,
        0.0,
        1.0,
    ))
}

/// Normalised direct linear transform from at least four correspondences `src[i] -> dst[i]`.
pub fn dlt(src: &[Point2<f64>], dst: &[Point2<f64>]) -> Result<Matrix3<f64>, HomographyError> {
    if src.len() < 4 || src.len() != dst.len() {
        return Err(HomographyError::TooFew {
            actual: src.len().min(dst.len()),
        });
    }
    let ts = conditioner(src).ok_or(HomographyError::Degenerate)?;
    let td = conditioner(dst).ok_or(HomographyError::Degenerate)?;
    let n = src.len();
    // At least 9 rows so that the SVD yields the full right null space.
    let mut a = DMatrix::<f64>::zeros((2 * n).max(9), 9);
    for i in 0..n {
        let p = ts * Vector3::new(src[i].x, src[i].y, 1.0);
        let q = td * Vector3::new(dst[i].x, dst[i].y, 1.0);
        let (x, y, u, v) = (p.x / p.z, p.y / p.z, q.x / q.z, q.y / q.z);
        let r0 = [-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u];
        let r1 = [0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v];
        for k in 0..9 {
            a[(2 * i, k)] = r0[k];
            a[(2 * i + 1, k)] = r1[k];
        }
    }
    let svd = a.svd(false, true);
    let v_t = svd.v_t.ok_or(HomographyError::Degenerate)?;
    let sv = &svd.singular_values;
    let (imin, _) = sv
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .ok_or(HomographyError::Degenerate)?;
    // A second near-zero singular value means the null space is not unique: degenerate data.
    let mut sorted: Vec<f64> = sv.iter().copied().collect();
    sorted.sort_by(|a, b| a.total_cmp(b));
    if sorted[1] < 1e-9 * sorted[8].max(1e-300) {
        return Err(HomographyError::Degenerate);
    }
    let h = v_t.row(imin);
    let hn = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
    let inv_td = td.try_inverse().ok_or(HomographyError::Degenerate)?;
    Ok(normalized(&(inv_td * hn * ts)))
}

/// Outcome of [`ransac`].
#[derive(Debug, Clone, PartialEq)]
pub struct RansacResult {
    pub homography: Matrix3<f64>,
    pub inliers: Vec<bool>,
}

/// RANSAC over minimal 4-point samples, scored by inlier count at `threshold_px`, then DLT on
/// the inliers. The RNG is injected, so results are reproducible.
pub fn ransac(
    src: &[Point2<f64>],
    dst: &[Point2<f64>],
    threshold_px: f64,
    iterations: usize,
    rng: &mut impl Rng,
) -> Result<RansacResult, HomographyError> {
    let n = src.len();
    if n < 4 {
        return Err(HomographyError::TooFew { actual: n });
    }
    let score = |h: &Matrix3<f64>| -> (usize, f64, Vec<bool>) {
        let mut count = 0;
        let mut sum = 0.0;
        let inl: Vec<bool> = (0..n)
            .map(|i| {
                let e = (apply(h, &src[i]) - dst[i]).norm();
                let ok = e.is_finite() && e < threshold_px;
                if ok {
                    count += 1;
                    sum += e * e;
                }
                ok
            })
            .collect();
        (count, sum, inl)
    };
    let mut best: Option<(usize, f64, Vec<bool>)> = None;
    for _ in 0..iterations {
        let idx = sample(rng, n, 4);
        let s: Vec<Point2<f64>> = idx.iter().map(|i| src[i]).collect();
        let d: Vec<Point2<f64>> = idx.iter().map(|i| dst[i]).collect();
        let Ok(h) = dlt(&s, &d) else { continue };
        let sc = score(&h);
        if best
            .as_ref()
            .is_none_or(|b| sc.0 > b.0 || (sc.0 == b.0 && sc.1 < b.1))
        {
            best = Some(sc);
        }
    }
    let (_, _, inliers) = best.ok_or(HomographyError::Degenerate)?;
    let s: Vec<Point2<f64>> = (0..n).filter(|&i| inliers[i]).map(|i| src[i]).collect();
    let d: Vec<Point2<f64>> = (0..n).filter(|&i| inliers[i]).map(|i| dst[i]).collect();
    let h = dlt(&s, &d)?;
    let (_, _, inliers) = score(&h);
    Ok(RansacResult {
        homography: h,
        inliers,
    })
}

/// The 8 free parameters of a homography with `H[(2, 2)] = 1`.
pub fn to_params(h: &Matrix3<f64>) -> [f64; 8] {
    let r = to_row_major(h);
    [r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7]]
}

/// The nine elements of `h`, row-major, scaled so that the last is 1 (the file and JSON form).
pub fn to_row_major(h: &Matrix3<f64>) -> [f64; 9] {
    let h = normalized(h);
    std::array::from_fn(|i| h[(i / 3, i % 3)])
}

pub fn from_params(p: &[f64]) -> Matrix3<f64> {
    Matrix3::new(p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], 1.0)
}

/// Levenberg-Marquardt on the pixel reprojection error `|H src - dst|`, from `initial`.
/// Parameters live in Hartley-conditioned coordinates, so that their scales are alike.
pub fn refine(
    src: &[Point2<f64>],
    dst: &[Point2<f64>],
    initial: &Matrix3<f64>,
) -> Result<(Matrix3<f64>, lm::LmReport), HomographyError> {
    let ts = conditioner(src).ok_or(HomographyError::Degenerate)?;
    let td = conditioner(dst).ok_or(HomographyError::Degenerate)?;
    let (ts_inv, td_inv) = (
        ts.try_inverse().ok_or(HomographyError::Degenerate)?,
        td.try_inverse().ok_or(HomographyError::Degenerate)?,
    );
    let hn0 = normalized(&(td * initial * ts_inv));
    let f = |x: &DVector<f64>| {
        let h = td_inv * from_params(x.as_slice()) * ts;
        let mut r = DVector::zeros(2 * src.len());
        for i in 0..src.len() {
            let e = apply(&h, &src[i]) - dst[i];
            r[2 * i] = e.x;
            r[2 * i + 1] = e.y;
        }
        r
    };
    let report = lm::minimize(&f, DVector::from_row_slice(&to_params(&hn0)));
    let h = normalized(&(td_inv * from_params(report.params.as_slice()) * ts));
    Ok((h, report))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn closed_form() -> Matrix3<f64> {
        // K [r1 r2 t] for a plane seen 2 m ahead, turned 30 degrees: a homography in closed form.
        let (c, s) = (30f64.to_radians().cos(), 30f64.to_radians().sin());
        let k = Matrix3::new(500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0);
        let rt = Matrix3::new(c, 0.0, 0.1, 0.0, 1.0, -0.2, -s, 0.0, 2.0);
        normalized(&(k * rt))
    }

    fn grid() -> Vec<Point2<f64>> {
        (0..5)
            .flat_map(|i| {
                (0..4).map(move |j| Point2::new(-0.8 + 0.4 * i as f64, -0.6 + 0.4 * j as f64))
            })
            .collect()
    }

    #[test]
    fn dlt_recovers_a_closed_form_homography_from_exact_points() {
        let h = closed_form();
        let src = grid();
        let dst: Vec<_> = src.iter().map(|p| apply(&h, p)).collect();
        let est = dlt(&src, &dst).unwrap();
        assert!((est - h).norm() / h.norm() < 1e-9, "{est} vs {h}");
        // Four points in general position suffice.
        let pick = [0, 3, 16, 19];
        let est4 = dlt(&pick.map(|i| src[i]), &pick.map(|i| dst[i])).unwrap();
        for p in &src {
            assert!((apply(&est4, p) - apply(&h, p)).norm() < 1e-6);
        }
        // Hand check of one point: (0, 0) maps to K (0.1, -0.2, 2) = (345, 190).
        assert!((apply(&h, &Point2::origin()) - Point2::new(345.0, 190.0)).norm() < 1e-9);
    }

    #[test]
    fn collinear_points_are_degenerate() {
        let src: Vec<_> = (0..6)
            .map(|i| Point2::new(i as f64, 2.0 * i as f64))
            .collect();
        let dst: Vec<_> = (0..6)
            .map(|i| Point2::new(10.0 * i as f64, 5.0 * i as f64))
            .collect();
        assert_eq!(dlt(&src, &dst), Err(HomographyError::Degenerate));
        assert_eq!(
            dlt(&src[..3], &dst[..3]),
            Err(HomographyError::TooFew { actual: 3 })
        );
    }

    #[test]
    fn ransac_rejects_outliers_and_lm_reaches_the_noise_floor() {
        let h = closed_form();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let src: Vec<_> = (0..60)
            .map(|_| Point2::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)))
            .collect();
        let mut dst: Vec<_> = src
            .iter()
            .map(|p| {
                apply(&h, p)
                    + nalgebra::Vector2::new(
                        rng.random_range(-0.5..0.5),
                        rng.random_range(-0.5..0.5),
                    )
            })
            .collect();
        for d in dst.iter_mut().take(8) {
            *d += nalgebra::Vector2::new(40.0, -25.0);
        }
        let r = ransac(&src, &dst, 3.0, 200, &mut rng).unwrap();
        assert!(r.inliers[..8].iter().all(|i| !i));
        assert_eq!(r.inliers[8..].iter().filter(|i| **i).count(), 52);
        let (s, d): (Vec<_>, Vec<_>) = (0..60)
            .filter(|&i| r.inliers[i])
            .map(|i| (src[i], dst[i]))
            .unzip();
        let (refined, report) = refine(&s, &d, &r.homography).unwrap();
        assert!(report.converged);
        // Uniform noise of +-0.5 px per axis: the fit must be far closer to the truth than that.
        let err: f64 = grid()
            .iter()
            .map(|p| (apply(&refined, p) - apply(&h, p)).norm())
            .fold(0.0, f64::max);
        assert!(err < 0.25, "max error against truth {err} px");
    }
}
