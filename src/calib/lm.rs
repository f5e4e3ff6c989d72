//! Levenberg-Marquardt on a residual closure, with a numeric Jacobian.
//!
//! A thin layer over the `levenberg-marquardt` crate (a MINPACK port): the problems here have
//! at most a few dozen parameters and cheap residuals, so central differences cost little and
//! keep each model in one place (the residual function).

use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::{DMatrix, DVector, Dyn, Owned};

/// The outcome of a minimisation.
#[derive(Debug, Clone, PartialEq)]
pub struct LmReport {
    pub params: DVector<f64>,
    /// Half the sum of squared residuals at the solution.
    pub cost: f64,
    pub evaluations: usize,
    /// Whether the solver stopped on a convergence criterion (not on the evaluation limit or a
    /// numerical failure).
    pub converged: bool,
    /// The solver's own termination reason, for messages.
    pub termination: String,
}

struct Problem<'a> {
    x: DVector<f64>,
    f: &'a dyn Fn(&DVector<f64>) -> DVector<f64>,
}

/// Jacobian of `f` at `x` by central differences.
pub fn numeric_jacobian(
    f: &dyn Fn(&DVector<f64>) -> DVector<f64>,
    x: &DVector<f64>,
) -> DMatrix<f64> {
    let r0 = f(x);
    let mut j = DMatrix::zeros(r0.len(), x.len());
    for k in 0..x.len() {
        let h = 1e-6 * x[k].abs().max(1e-2);
        let mut xp = x.clone();
        let mut xm = x.clone();
        xp[k] += h;
        xm[k] -= h;
        let d = (f(&xp) - f(&xm)) / (2.0 * h);
        j.set_column(k, &d);
    }
    j
}

impl LeastSquaresProblem<f64, Dyn, Dyn> for Problem<'_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, Dyn>;
    type ParameterStorage = Owned<f64, Dyn>;

    fn set_params(&mut self, x: &DVector<f64>) {
        self.x.copy_from(x);
    }

    fn params(&self) -> DVector<f64> {
        self.x.clone()
    }

    fn residuals(&self) -> Option<DVector<f64>> {
        let r = (self.f)(&self.x);
        r.iter().all(|v| v.is_finite()).then_some(r)
    }

    fn jacobian(&self) -> Option<DMatrix<f64>> {
        let j = numeric_jacobian(self.f, &self.x);
        j.iter().all(|v| v.is_finite()).then_some(j)
    }
}

/// Minimises `0.5 * |f(x)|^2` from `x0`.
pub fn minimize(f: &dyn Fn(&DVector<f64>) -> DVector<f64>, x0: DVector<f64>) -> LmReport {
    let (problem, report) = LevenbergMarquardt::new().minimize(Problem { x: x0, f });
    LmReport {
        params: problem.x,
        cost: report.objective_function,
        evaluations: report.number_of_evaluations,
        converged: report.termination.was_successful(),
        termination: format!("{:?}", report.termination),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solves_rosenbrock_and_the_jacobian_matches_the_analytic_one() {
        let f = |x: &DVector<f64>| DVector::from_vec(vec![10.0 * (x[1] - x[0] * x[0]), 1.0 - x[0]]);
        let r = minimize(&f, DVector::from_vec(vec![-1.2, 1.0]));
        assert!(r.converged, "{}", r.termination);
        assert!((r.params[0] - 1.0).abs() < 1e-8 && (r.params[1] - 1.0).abs() < 1e-8);
        let x = DVector::from_vec(vec![0.3, -0.7]);
        let j = numeric_jacobian(&f, &x);
        let analytic = DMatrix::from_row_slice(2, 2, &[-20.0 * x[0], 10.0, -1.0, 0.0]);
        assert!((j - analytic).norm() < 1e-6);
    }
}
