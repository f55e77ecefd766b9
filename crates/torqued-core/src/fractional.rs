//! Riemann–Liouville fractional integrals and derivatives of a sampled signal, by Grünwald–Letnikov
//! (GL) sums with bounded cost per step.
//!
//! With step h and time origin at the first sample (the controller's start), the GL integral of
//! order μ ∈ (0, 1) is `I_n = h^μ Σ_{j=0}^{n} w_j f_{n−j}` with `w_0 = 1`,
//! `w_j = w_{j−1}(1 − (1 − μ)/j)`. paper-notes item 6: one integral of order 1 − λ gives both operators
//! of the sliding manifold, `D^(λ−1) f = I_n` and `D^λ f = (I_n − I_{n−1}) / h` (exact for GL,
//! because (1 − z)^λ = (1 − z)^(λ−1)(1 − z)).
//!
//! **Bounded cost (kernel compression).** A full-memory sum costs O(n) per step. Here the newest
//! [`WINDOW`] samples are summed exactly and the older part of the kernel is a sum of exponentials:
//! the GL weights have the integral form `w_j = −(sin πa/π) ∫₀^∞ e^(−s(j−a)) (1 − e^(−s))^a ds`
//! (a = −μ), discretised by the trapezoid rule in ln s (step 0.45, s from 1e-17 to 40/WINDOW,
//! first node with its Euler–Maclaurin end correction, the part below 1e-17 lumped into a pole at
//! s = 0). Each pole keeps one state updated by one multiply-add per step, so a step costs
//! [`WINDOW`] + 2·[`POLES`] multiply-adds whatever the session's length. The poles do not depend on
//! the order; the coefficients do.
//!
//! **Proven error.** For any input with |f| ≤ 1 the error against the full GL sum is at most
//! `h^μ Σ_{j≥W} |ŵ_j − w_j|` for the integral and `h^(μ−1)(|δ_W| + Σ_{j>W} |δ_j − δ_{j−1}|)` for the
//! derivative (δ = ŵ − w); [`error_bound`] evaluates both exactly up to a horizon. At h = 1 ms over
//! 3.6·10⁶ steps (1 h) they are below 1e-6 for the orders the tests check (0.02 … 0.98, including
//! λ = 0.9, i.e. μ = 0.1): see `tests/fractional.rs` and the README's table.
//!
//! ```
//! use torqued_core::fractional::FractionalDerivative;
//! // D^0.9 and D^(−0.1) of the constant 1 at t = 1 s (1 ms steps).
//! let mut op = FractionalDerivative::new(0.9, 1e-3).unwrap();
//! let mut out = op.push(1.0);
//! for _ in 0..1000 {
//!     out = op.push(1.0);
//! }
//! assert!((out.d_lambda - 0.10511).abs() < 1e-3);              // t^−0.9 / Γ(0.1)
//! assert!((out.d_lambda_minus_1 - 1.0511).abs() < 1e-3);       // t^0.1 / Γ(1.1)
//! ```

use std::f64::consts::PI;
use std::sync::{Arc, Mutex, PoisonError, Weak};

use thiserror::Error;

/// Samples summed exactly.
pub const WINDOW: usize = 16;
/// Exponential terms for the older part of the kernel (including the pole at s = 0).
pub const POLES: usize = 91;

/// Storage for the poles, padded to a multiple of [`LANES`] with zero coefficients.
const POLE_SLOTS: usize = 96;
/// Independent partial sums: a single running sum would be one chain of dependent additions.
const LANES: usize = 8;

const LOG_S_STEP: f64 = 0.45;
/// Pole states smaller than this are set to zero every FLUSH_EVERY steps (see
/// [`FractionalIntegral::push`]).
const FLUSH_BELOW: f64 = 1e-150;
const FLUSH_EVERY: u64 = 64;
const S_MIN: f64 = 1e-17;

/// A fractional operator could not be set up.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum FractionalError {
    #[error("order must be in (0, 1), got {0}")]
    Order(f64),
    #[error("step must be a positive finite number of seconds, got {0}")]
    Step(f64),
}

/// The decay rates s_k of the poles (the last one is s = 0).
fn pole_rates() -> [f64; POLES] {
    let mut s = [0.0; POLES];
    let x0 = S_MIN.ln();
    for (k, v) in s.iter_mut().take(POLES - 1).enumerate() {
        *v = (x0 + k as f64 * LOG_S_STEP).exp();
    }
    s
}

/// Sum-of-exponentials coefficients c_k (ŵ_j = Σ c_k e^(−s_k j) for j ≥ WINDOW) for a = −μ.
fn pole_coefficients(mu: f64, s: &[f64; POLES]) -> [f64; POLES] {
    let a = -mu;
    let pre = -(PI * a).sin() / PI;
    let mut c = [0.0; POLES];
    for k in 0..POLES - 1 {
        // (1 − e^(−s))^a with expm1: 1 − e^(−s) cancels catastrophically at small s.
        let g = (-(-s[k]).exp_m1()).powf(a) * (a * s[k]).exp();
        c[k] = pre * LOG_S_STEP * s[k] * g;
    }
    // The trapezoid's first node: half weight plus the Euler–Maclaurin end term, since the
    // integrand behaves as e^((1+a)x) there and the part below S_MIN is lumped separately.
    c[0] *= 0.5 + LOG_S_STEP * (1.0 + a) / 12.0;
    // Below S_MIN, e^(−s j) ≈ 1 for every j of interest: ∫₀^S_MIN s^a ds = S_MIN^(1+a)/(1+a).
    c[POLES - 1] = pre * S_MIN.powf(1.0 + a) / (1.0 + a);
    c
}

/// GL weights w_0..w_{len−1} of the integral of order μ.
pub fn gl_integral_weights(mu: f64, len: usize) -> Vec<f64> {
    let mut w = Vec::with_capacity(len);
    let mut v = 1.0;
    for j in 0..len {
        if j > 0 {
            v *= 1.0 - (1.0 - mu) / j as f64;
        }
        w.push(v);
    }
    w
}

/// An integral's tables, fixed by its order and step: shared by every integral of the same order
/// and step ([`KERNELS`]), so the joints and the sessions that share λ keep one copy in the cache
/// and each joint only its own history (1 KiB against 2.7 KiB with the tables).
#[derive(Debug)]
struct Kernel {
    scale: f64,
    /// w_{W−1}, …, w_0: reversed, so the window sum runs over a contiguous slice.
    weights_rev: [f64; WINDOW],
    coef: [f64; POLE_SLOTS],
    decay: [f64; POLE_SLOTS],
}

/// The kernels in use, by the bits of (order, step): every integral of one order and step in the
/// process reads one set of tables, so 100 sessions of one controller keep one copy in the cache
/// rather than 100 (the tables are 1.7 KiB, a session's histories 4 KiB). Only setting an integral
/// up takes the lock, never a push; an entry dies with the last integral using it.
static KERNELS: Mutex<KernelTable> = Mutex::new(Vec::new());

/// (the order's bits, the step's bits) and the tables, while any integral uses them.
type KernelTable = Vec<((u64, u64), Weak<Kernel>)>;

/// The table, locked. Nothing under the lock can leave it half-changed (a retain, a push), so a
/// panic elsewhere while it was held is no reason to stop: carry on with it.
fn kernels() -> std::sync::MutexGuard<'static, KernelTable> {
    KERNELS.lock().unwrap_or_else(PoisonError::into_inner)
}

impl Kernel {
    fn new(order: f64, step_s: f64) -> Self {
        let w = gl_integral_weights(order, WINDOW);
        let mut weights_rev = [0.0; WINDOW];
        for (i, v) in weights_rev.iter_mut().enumerate() {
            *v = w[WINDOW - 1 - i];
        }
        let s = pole_rates();
        let c = pole_coefficients(order, &s);
        // Slots past POLES keep coefficient and decay 0: they contribute nothing.
        let mut coef = [0.0; POLE_SLOTS];
        let mut decay = [0.0; POLE_SLOTS];
        for k in 0..POLES {
            // The tail starts at j = W: fold e^(−s_k W) into the coefficient.
            coef[k] = c[k] * (-s[k] * WINDOW as f64).exp();
            decay[k] = (-s[k]).exp();
        }
        Self {
            scale: step_s.powf(order),
            weights_rev,
            coef,
            decay,
        }
    }

    /// The tables of this order and step: those already in use, or new ones.
    fn shared(order: f64, step_s: f64) -> Arc<Self> {
        let key = (order.to_bits(), step_s.to_bits());
        let in_use = |table: &KernelTable| {
            table
                .iter()
                .find(|(k, _)| *k == key)
                .and_then(|(_, kernel)| kernel.upgrade())
        };
        if let Some(kernel) = in_use(&kernels()) {
            return kernel;
        }
        // Computed without the lock, so sessions set up at once on other threads do not wait
        // for it; if one of them made the same tables meanwhile, theirs are taken.
        let made = Arc::new(Self::new(order, step_s));
        let mut table = kernels();
        if let Some(kernel) = in_use(&table) {
            return kernel;
        }
        table.retain(|(_, kernel)| kernel.strong_count() > 0);
        table.push((key, Arc::downgrade(&made)));
        made
    }
}

/// The streaming GL integral of order μ with bounded cost per step.
#[derive(Debug, Clone)]
pub struct FractionalIntegral {
    order: f64,
    step_s: f64,
    kernel: Arc<Kernel>,
    /// Each sample is written twice (at i and i + W) so the newest W are always contiguous.
    buffer: [f64; 2 * WINDOW],
    state: [f64; POLE_SLOTS],
    n: u64,
}

impl FractionalIntegral {
    pub fn new(order: f64, step_s: f64) -> Result<Self, FractionalError> {
        if !(order > 0.0 && order < 1.0) {
            return Err(FractionalError::Order(order));
        }
        if !(step_s.is_finite() && step_s > 0.0) {
            return Err(FractionalError::Step(step_s));
        }
        Ok(Self {
            order,
            step_s,
            kernel: Kernel::shared(order, step_s),
            buffer: [0.0; 2 * WINDOW],
            state: [0.0; POLE_SLOTS],
            n: 0,
        })
    }

    /// An integral of the same order and step with no history, sharing this one's tables.
    pub fn empty_like(&self) -> Self {
        Self {
            order: self.order,
            step_s: self.step_s,
            kernel: Arc::clone(&self.kernel),
            buffer: [0.0; 2 * WINDOW],
            state: [0.0; POLE_SLOTS],
            n: 0,
        }
    }

    pub fn order(&self) -> f64 {
        self.order
    }
    pub fn step_s(&self) -> f64 {
        self.step_s
    }
    /// Samples pushed since the start (or the last reset).
    pub fn len(&self) -> u64 {
        self.n
    }
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Forgets all history: the next sample is at the time origin.
    pub fn reset(&mut self) {
        self.buffer = [0.0; 2 * WINDOW];
        self.state = [0.0; POLE_SLOTS];
        self.n = 0;
    }

    /// Feeds f_n and returns I_n.
    pub fn push(&mut self, f: f64) -> f64 {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: `push_avx` needs AVX and nothing more, and this CPU has it (checked above).
            return unsafe { self.push_avx(f) };
        }
        self.push_portable(f)
    }

    /// [`push`](Self::push) compiled for AVX: its 96-pole loop in 4-wide vectors instead of
    /// SSE2's 2-wide, ≈ 340 → ≈ 170 instructions a push (four a control step). The same bits
    /// as the portable build: every lane does the same IEEE multiplications and additions in the
    /// same order (the `LANES` partial sums fix it, not the vector width), and AVX alone brings no
    /// fused multiply-add (Rust never fuses one unasked).
    ///
    /// # Safety
    /// The CPU must have AVX. (An `unsafe fn` rather than a safe `#[target_feature]` one, which
    /// needs Rust 1.86, above this crate's `rust-version`.)
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx")]
    unsafe fn push_avx(&mut self, f: f64) -> f64 {
        self.push_portable(f)
    }

    #[inline(always)]
    fn push_portable(&mut self, f: f64) -> f64 {
        let kernel = &*self.kernel;
        let idx = (self.n % WINDOW as u64) as usize;
        let mut tail = 0.0;
        if self.n >= WINDOW as u64 {
            // f_{n−W} leaves the window and enters every pole's state.
            let leaving = self.buffer[idx];
            let mut acc = [0.0; LANES];
            let lanes = self
                .state
                .chunks_exact_mut(LANES)
                .zip(kernel.decay.chunks_exact(LANES))
                .zip(kernel.coef.chunks_exact(LANES));
            for ((state, decay), coef) in lanes {
                for l in 0..LANES {
                    let y = decay[l] * state[l] + leaving;
                    state[l] = y;
                    acc[l] += coef[l] * y;
                }
            }
            tail = acc.iter().sum();
        }
        if self.n % FLUSH_EVERY == 0 {
            // With a zero input the fast poles decay geometrically towards subnormal numbers,
            // which are ~100× slower to compute with. A state below FLUSH_BELOW contributes
            // nothing measurable; one above it can fall by at most e^(−s_max·FLUSH_EVERY) ≈ 1e-70
            // before the next sweep, so no state ever becomes subnormal.
            for y in &mut self.state {
                if y.abs() < FLUSH_BELOW {
                    *y = 0.0;
                }
            }
        }
        self.buffer[idx] = f;
        self.buffer[idx + WINDOW] = f;
        // buffer[idx + 1 + i] = f_{n−(W−1−i)}: pairs with w_{W−1−i}.
        let recent = &self.buffer[idx + 1..idx + 1 + WINDOW];
        let mut acc = [0.0; LANES];
        for (x, w) in recent
            .chunks_exact(LANES)
            .zip(kernel.weights_rev.chunks_exact(LANES))
        {
            for l in 0..LANES {
                acc[l] += x[l] * w[l];
            }
        }
        let head: f64 = acc.iter().sum();
        self.n += 1;
        kernel.scale * (head + tail)
    }
}

/// Both operators of the sliding manifold from one integral (paper-notes item 6).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FractionalOutput {
    /// D^λ f at the newest sample.
    pub d_lambda: f64,
    /// D^(λ−1) f = I^(1−λ) f at the newest sample.
    pub d_lambda_minus_1: f64,
}

/// D^λ and D^(λ−1) of a sampled signal, λ ∈ (0, 1), through one integral of order 1 − λ.
#[derive(Debug, Clone)]
pub struct FractionalDerivative {
    lambda: f64,
    integral: FractionalIntegral,
    previous: f64,
}

impl FractionalDerivative {
    pub fn new(lambda: f64, step_s: f64) -> Result<Self, FractionalError> {
        if !(lambda > 0.0 && lambda < 1.0) {
            return Err(FractionalError::Order(lambda));
        }
        Ok(Self {
            lambda,
            integral: FractionalIntegral::new(1.0 - lambda, step_s)?,
            previous: 0.0,
        })
    }

    pub fn lambda(&self) -> f64 {
        self.lambda
    }

    /// An operator of the same λ and step with no history, sharing this one's tables
    /// ([`FractionalIntegral::empty_like`]).
    pub fn empty_like(&self) -> Self {
        Self {
            lambda: self.lambda,
            integral: self.integral.empty_like(),
            previous: 0.0,
        }
    }

    pub fn reset(&mut self) {
        self.integral.reset();
        self.previous = 0.0;
    }

    /// Feeds one sample; D^λ_n = (I_n − I_{n−1}) / h with I_{−1} = 0.
    pub fn push(&mut self, f: f64) -> FractionalOutput {
        let i = self.integral.push(f);
        let d = (i - self.previous) / self.integral.step_s;
        self.previous = i;
        FractionalOutput {
            d_lambda: d,
            d_lambda_minus_1: i,
        }
    }
}

/// Worst-case errors, for any input with |f| ≤ 1 over `horizon` steps, of [`FractionalIntegral`]
/// of order μ against the full GL sum, and of the derivative (I_n − I_{n−1})/h built on it:
/// `(integral, derivative)`. Costs O(horizon · POLES); allocates (not for the control path).
pub fn error_bound(mu: f64, step_s: f64, horizon: usize) -> Result<(f64, f64), FractionalError> {
    let op = FractionalIntegral::new(mu, step_s)?;
    let exact = gl_integral_weights(mu, horizon.max(WINDOW + 1));
    let rates = pole_rates();
    let kernel = &*op.kernel;
    let mut power = kernel.coef; // C_k e^(−s_k (j − W)) at j = W
    let (mut sum_i, mut sum_d, mut prev) = (0.0, 0.0, 0.0);
    for (j, w) in exact.iter().enumerate().skip(WINDOW) {
        if (j - WINDOW) % 1024 == 0 {
            // Re-anchor: millions of repeated products would drift by rounding.
            for k in 0..POLES {
                power[k] = kernel.coef[k] * (-rates[k] * (j - WINDOW) as f64).exp();
            }
        }
        let approx: f64 = power.iter().sum();
        let delta = approx - w;
        sum_i += delta.abs();
        sum_d += if j == WINDOW {
            delta.abs()
        } else {
            (delta - prev).abs()
        };
        prev = delta;
        for (p, r) in power.iter_mut().zip(&kernel.decay) {
            *p *= r;
        }
    }
    Ok((kernel.scale * sum_i, kernel.scale / step_s * sum_d))
}

/// Γ(x) for x > 0 by the Lanczos approximation (g = 7, 9 terms; ~1e-15 relative), with the
/// reflection formula below 0.5. For tests and analytic checks, not the control path.
pub fn gamma(x: f64) -> f64 {
    const G: f64 = 7.0;
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        return PI / ((PI * x).sin() * gamma(1.0 - x));
    }
    let x = x - 1.0;
    let mut a = C[0];
    let t = x + G + 0.5;
    for (i, c) in C.iter().enumerate().skip(1) {
        a += c / (x + i as f64);
    }
    (2.0 * PI).sqrt() * t.powf(x + 0.5) * (-t).exp() * a
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An integral made with `empty_like` shares the tables and gives the bits of one made
    /// afresh, even when made from an integral with a history.
    #[test]
    fn an_empty_like_integral_is_a_fresh_one() {
        let mut first = FractionalDerivative::new(0.9, 1e-3).unwrap();
        for n in 0..100 {
            first.push((n as f64 * 0.1).sin());
        }
        let mut shared = first.empty_like();
        assert!(Arc::ptr_eq(&first.integral.kernel, &shared.integral.kernel));
        let mut fresh = FractionalDerivative::new(0.9, 1e-3).unwrap();
        for n in 0..3_000 {
            let f = (n as f64 * 0.01).cos();
            let (a, b) = (shared.push(f), fresh.push(f));
            assert_eq!(a.d_lambda.to_bits(), b.d_lambda.to_bits(), "step {n}");
            assert_eq!(a.d_lambda_minus_1.to_bits(), b.d_lambda_minus_1.to_bits());
        }
    }

    /// Integrals set up apart share their tables when order and step agree, and only then.
    #[test]
    fn integrals_of_one_order_and_step_share_their_tables() {
        // An order no other test uses, so that nothing else holds these tables.
        let a = FractionalIntegral::new(0.3711, 1e-3).unwrap();
        let b = FractionalIntegral::new(0.3711, 1e-3).unwrap();
        assert!(Arc::ptr_eq(&a.kernel, &b.kernel));
        let other_order = FractionalIntegral::new(0.3712, 1e-3).unwrap();
        let other_step = FractionalIntegral::new(0.3711, 2e-3).unwrap();
        assert!(!Arc::ptr_eq(&a.kernel, &other_order.kernel));
        assert!(!Arc::ptr_eq(&a.kernel, &other_step.kernel));
        assert_eq!(a.kernel.scale, 1e-3f64.powf(0.3711));
        assert_eq!(other_step.kernel.scale, 2e-3f64.powf(0.3711));
        // Once the last user is gone its tables go too; new ones are made alike.
        let coef = a.kernel.coef;
        let weak = Arc::downgrade(&a.kernel);
        drop((a, b));
        assert!(weak.upgrade().is_none());
        let again = FractionalIntegral::new(0.3711, 1e-3).unwrap();
        assert_eq!(again.kernel.coef.map(f64::to_bits), coef.map(f64::to_bits));
    }

    /// The AVX build of `push` gives the portable build's bits, step for step: long enough for
    /// the pole tail to carry, with zero stretches (the flush), sign changes and large values.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx_build_gives_the_portable_bits() {
        assert!(
            std::arch::is_x86_feature_detected!("avx"),
            "this test compares the AVX build and needs a CPU with AVX"
        );
        let mut seed = 0x2545_f491_4f6c_dd1d_u64;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        for order in [0.1, 0.5, 0.9] {
            let mut portable = FractionalIntegral::new(order, 1e-3).unwrap();
            let mut avx = portable.clone();
            for n in 0..5_000 {
                let f = match n / 500 % 4 {
                    0 => next(),
                    1 => 0.0,
                    2 => 1e6 * next(),
                    _ => (n as f64 * 1e-2).sin(),
                };
                let want = portable.push_portable(f);
                // SAFETY: the CPU has AVX (asserted above).
                let got = unsafe { avx.push_avx(f) };
                assert_eq!(got.to_bits(), want.to_bits(), "order {order} step {n}");
            }
        }
    }

    #[test]
    fn gamma_matches_known_values() {
        assert!((gamma(1.0) - 1.0).abs() < 1e-14);
        assert!((gamma(5.0) - 24.0).abs() < 1e-12);
        assert!((gamma(0.5) - PI.sqrt()).abs() < 1e-14);
        assert!((gamma(0.1) - 9.513_507_698_668_732).abs() < 1e-12);
    }

    #[test]
    fn poles_span_s_min_to_forty_over_the_window() {
        let s = pole_rates();
        let top = 40.0 / WINDOW as f64;
        assert!((s[0] - S_MIN).abs() < 1e-30);
        assert!(
            s[POLES - 2] <= top && s[POLES - 2] * LOG_S_STEP.exp() > top,
            "{}",
            s[POLES - 2]
        );
        assert_eq!(s[POLES - 1], 0.0);
    }

    #[test]
    fn rejects_orders_outside_zero_one() {
        assert!(FractionalIntegral::new(0.0, 1e-3).is_err());
        assert!(FractionalIntegral::new(1.0, 1e-3).is_err());
        assert!(FractionalDerivative::new(f64::NAN, 1e-3).is_err());
        assert!(FractionalIntegral::new(0.5, 0.0).is_err());
    }
}
