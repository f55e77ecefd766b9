//! Levant's robust exact differentiator of second order (Levant 2003, "Higher-order sliding modes,
//! differentiation and output-feedback control"), discretised by explicit Euler on sub-steps.
//!
//! For an input f with |f'''| ≤ L it converges in finite time to z0 = f, z1 = f', z2 = f'' in the
//! absence of noise; with quantisation noise of size ε the errors scale as ε^(2/3) (velocity) and
//! ε^(1/3) (acceleration). Gains λ = (2, 1.5, 1.1), Levant's standard choice. Used by the `hall`
//! sensor model and, on the server, to estimate velocities when a state sample carries none.
//!
//! ```
//! use torqued_core::differentiator::LevantDifferentiator;
//! let mut d = LevantDifferentiator::new(10.0, 1e-3, 10, 0.0);
//! let mut v = 0.0;
//! for k in 1..=3000 {
//!     let t = k as f64 * 1e-3;
//!     v = d.update(t.sin()); // the third derivative is bounded by 1 < L
//! }
//! assert!((v - 3.0_f64.cos()).abs() < 1e-2);
//! ```

use crate::math::sign;

/// One channel of the differentiator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LevantDifferentiator {
    lipschitz: f64,
    h: f64,
    substeps: u32,
    z0: f64,
    z1: f64,
    z2: f64,
}

impl LevantDifferentiator {
    /// `lipschitz`: the bound L on |f'''|; `period_s`: time between samples; `substeps`: Euler
    /// steps per sample (the input is held in between); `initial`: the first value of f, taken to
    /// be at rest.
    pub fn new(lipschitz: f64, period_s: f64, substeps: u32, initial: f64) -> Self {
        let substeps = substeps.max(1);
        Self {
            lipschitz,
            h: period_s / f64::from(substeps),
            substeps,
            z0: initial,
            z1: 0.0,
            z2: 0.0,
        }
    }

    /// Restarts at rest at `value`.
    pub fn reset(&mut self, value: f64) {
        self.z0 = value;
        self.z1 = 0.0;
        self.z2 = 0.0;
    }

    /// Feeds one sample and returns the derivative estimate z1.
    pub fn update(&mut self, f: f64) -> f64 {
        let l = self.lipschitz;
        let (l13, l12) = (l.cbrt(), l.sqrt());
        for _ in 0..self.substeps {
            let e0 = self.z0 - f;
            let v0 = -2.0 * l13 * (e0 * e0).cbrt() * sign(e0) + self.z1;
            let e1 = self.z1 - v0;
            let v1 = -1.5 * l12 * e1.abs().sqrt() * sign(e1) + self.z2;
            let v2 = -1.1 * l * sign(self.z2 - v1);
            self.z0 += self.h * v0;
            self.z1 += self.h * v1;
            self.z2 += self.h * v2;
        }
        self.z1
    }

    /// The current estimates (f, f', f'').
    pub fn state(&self) -> (f64, f64, f64) {
        (self.z0, self.z1, self.z2)
    }
}
