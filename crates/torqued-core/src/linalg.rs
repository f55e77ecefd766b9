//! Fixed-capacity joint-space vectors and matrices, so that nothing in a control or simulation step
//! allocates. Sized by [`MAX_JOINTS`]; only the leading `n × n` block is meaningful.

use crate::model::MAX_JOINTS;

/// A joint-space vector of at most [`MAX_JOINTS`] entries, stored inline.
pub type JointArray = [f64; MAX_JOINTS];

/// An `n × n` joint-space matrix (the mass matrix, its Cholesky factor), stored inline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointMatrix {
    n: usize,
    data: [[f64; MAX_JOINTS]; MAX_JOINTS],
}

/// The matrix was not symmetric positive definite (Cholesky found a pivot ≤ 0 at `pivot`).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("matrix is not positive definite (pivot {pivot})")]
pub struct NotPositiveDefinite {
    pub pivot: usize,
}

impl JointMatrix {
    /// An `n × n` zero matrix. Panics if `n > MAX_JOINTS` (a model cannot have more joints).
    pub fn zeros(n: usize) -> Self {
        assert!(n <= MAX_JOINTS, "at most {MAX_JOINTS} joints");
        Self {
            n,
            data: [[0.0; MAX_JOINTS]; MAX_JOINTS],
        }
    }

    pub fn dim(&self) -> usize {
        self.n
    }

    pub fn get(&self, i: usize, j: usize) -> f64 {
        debug_assert!(i < self.n && j < self.n);
        self.data[i][j]
    }

    pub fn set(&mut self, i: usize, j: usize, v: f64) {
        debug_assert!(i < self.n && j < self.n);
        self.data[i][j] = v;
    }

    /// Row `i`, the first `n` entries.
    pub fn row(&self, i: usize) -> &[f64] {
        &self.data[i][..self.n]
    }

    /// `out = self · x` over the first `n` entries.
    pub fn mul_vec(&self, x: &[f64], out: &mut [f64]) {
        for (i, o) in out.iter_mut().enumerate().take(self.n) {
            *o = self.data[i][..self.n]
                .iter()
                .zip(x)
                .map(|(a, b)| a * b)
                .sum();
        }
    }

    /// Rows as vectors (for printing and JSON; allocates, not for the hot path).
    pub fn to_rows(&self) -> Vec<Vec<f64>> {
        (0..self.n).map(|i| self.row(i).to_vec()).collect()
    }

    /// Overwrites `self` with its lower Cholesky factor L (self = L·Lᵀ). Only the lower triangle of
    /// the input is read.
    pub fn cholesky_in_place(&mut self) -> Result<(), NotPositiveDefinite> {
        let n = self.n;
        for j in 0..n {
            let mut d = self.data[j][j];
            for k in 0..j {
                d -= self.data[j][k] * self.data[j][k];
            }
            if d <= 0.0 || !d.is_finite() {
                return Err(NotPositiveDefinite { pivot: j });
            }
            let d = d.sqrt();
            self.data[j][j] = d;
            for i in (j + 1)..n {
                let mut s = self.data[i][j];
                for k in 0..j {
                    s -= self.data[i][k] * self.data[j][k];
                }
                self.data[i][j] = s / d;
            }
            for i in 0..j {
                self.data[i][j] = 0.0;
            }
        }
        Ok(())
    }

    /// With `self` a lower Cholesky factor L, solves L·Lᵀ·x = b in place (`x` holds b on entry).
    pub fn cholesky_solve_in_place(&self, x: &mut [f64]) {
        let n = self.n;
        for i in 0..n {
            let mut s = x[i];
            for k in 0..i {
                s -= self.data[i][k] * x[k];
            }
            x[i] = s / self.data[i][i];
        }
        for i in (0..n).rev() {
            let mut s = x[i];
            for k in (i + 1)..n {
                s -= self.data[k][i] * x[k];
            }
            x[i] = s / self.data[i][i];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cholesky_solves_a_known_system() {
        let mut a = JointMatrix::zeros(3);
        let rows = [[4.0, 2.0, 0.4], [2.0, 5.0, 1.0], [0.4, 1.0, 3.0]];
        for (i, r) in rows.iter().enumerate() {
            for (j, v) in r.iter().enumerate() {
                a.set(i, j, *v);
            }
        }
        let x_true = [1.0, -2.0, 0.5];
        let mut b = [0.0; 3];
        a.mul_vec(&x_true, &mut b);
        let mut l = a;
        l.cholesky_in_place().unwrap();
        l.cholesky_solve_in_place(&mut b);
        for k in 0..3 {
            assert!((b[k] - x_true[k]).abs() < 1e-14);
        }
    }

    #[test]
    fn cholesky_rejects_indefinite() {
        let mut a = JointMatrix::zeros(2);
        a.set(0, 0, 1.0);
        a.set(1, 0, 2.0);
        a.set(0, 1, 2.0);
        a.set(1, 1, 1.0);
        assert_eq!(a.cholesky_in_place(), Err(NotPositiveDefinite { pivot: 1 }));
    }
}
