//! Fractional operators against things that cannot be wrong: the closed form of the weights,
//! analytic fractional derivatives, the exact GL identity, a brute-force full-memory sum, and the
//! exhaustively evaluated worst-case bound of the kernel compression.

use torqued_core::fractional::{
    error_bound, gamma, gl_integral_weights, FractionalDerivative, FractionalIntegral, WINDOW,
};

/// The full-memory GL integral of order μ of samples f_0..f_n, at every n.
fn brute_force(mu: f64, h: f64, f: &[f64]) -> Vec<f64> {
    let w = gl_integral_weights(mu, f.len());
    let scale = h.powf(mu);
    (0..f.len())
        .map(|n| scale * (0..=n).map(|j| w[j] * f[n - j]).sum::<f64>())
        .collect()
}

#[test]
fn weight_recursion_matches_the_gamma_closed_form() {
    // w_j = Γ(j − a) / (Γ(−a) Γ(j + 1)) with a = −μ.
    for mu in [0.1, 0.5, 0.9] {
        let w = gl_integral_weights(mu, 30);
        for (j, wj) in w.iter().enumerate() {
            let closed = gamma(j as f64 + mu) / (gamma(mu) * gamma(j as f64 + 1.0));
            assert!(
                (wj - closed).abs() < 1e-12 * closed.abs().max(1.0),
                "μ={mu} j={j}"
            );
        }
    }
    // The field notes' figures: 1, 0.1, 0.055 for the integral of order 0.1.
    let w = gl_integral_weights(0.1, 3);
    assert!((w[1] - 0.1).abs() < 1e-15 && (w[2] - 0.055).abs() < 1e-15);
}

/// D^a t^k = Γ(k+1)/Γ(k+1−a) t^(k−a) at t = 1, with a ∈ {0.9 (derivative), −0.1 (integral)}.
fn analytic_error(lambda: f64, k: f64, h: f64) -> (f64, f64) {
    let mut op = FractionalDerivative::new(lambda, h).unwrap();
    let n = (1.0 / h).round() as usize;
    let mut out = op.push(0f64.powf(k));
    for i in 1..=n {
        out = op.push((i as f64 * h).powf(k));
    }
    let d_exact = gamma(k + 1.0) / gamma(k + 1.0 - lambda);
    let i_exact = gamma(k + 1.0) / gamma(k + 2.0 - lambda);
    (
        (out.d_lambda - d_exact).abs(),
        (out.d_lambda_minus_1 - i_exact).abs(),
    )
}

#[test]
fn analytic_power_laws_converge_as_h_halves() {
    for k in [0.0, 0.8, 1.0, 2.0] {
        let mut prev = analytic_error(0.9, k, 2e-3);
        assert!(prev.0 < 0.05 && prev.1 < 0.05, "k={k}: {prev:?}");
        for h in [1e-3, 5e-4, 2.5e-4] {
            let e = analytic_error(0.9, k, h);
            // First-order method: each halving should cut the error (by ~2 for smooth t^k).
            assert!(
                e.0 < prev.0 * 0.8 + 1e-9,
                "D^0.9 t^{k} at h={h}: {} then {}",
                prev.0,
                e.0
            );
            assert!(
                e.1 < prev.1 * 0.8 + 1e-9,
                "I^0.1 t^{k} at h={h}: {} then {}",
                prev.1,
                e.1
            );
            prev = e;
        }
    }
    // The field notes' analytic values.
    let (d, i) = analytic_error(0.9, 0.0, 1e-4);
    assert!(d < 1e-3 && i < 1e-3, "{d} {i}");
}

#[test]
fn derivative_is_the_difference_of_integrals_to_1e9() {
    // GL with the derivative's own weights (order λ, scale h^−λ) equals (I_n − I_{n−1})/h with the
    // integral of order 1 − λ, both full memory: (1 − z)^λ = (1 − z)^(λ−1)(1 − z).
    let h = 1e-3;
    let lambda = 0.9;
    let f: Vec<f64> = (0..3000).map(|n| (n as f64 * 0.013).sin() + 0.3).collect();
    let integral = brute_force(1.0 - lambda, h, &f);
    let mut wd = vec![1.0; f.len()];
    for j in 1..f.len() {
        wd[j] = wd[j - 1] * (1.0 - (lambda + 1.0) / j as f64);
    }
    for n in 0..f.len() {
        let direct = h.powf(-lambda) * (0..=n).map(|j| wd[j] * f[n - j]).sum::<f64>();
        let prev = if n == 0 { 0.0 } else { integral[n - 1] };
        let via_integral = (integral[n] - prev) / h;
        assert!(
            (direct - via_integral).abs() < 1e-9 * direct.abs().max(1.0),
            "step {n}"
        );
    }
}

#[test]
fn streaming_derivative_matches_the_full_memory_one() {
    let h = 1e-3;
    let mut op = FractionalDerivative::new(0.9, h).unwrap();
    let f: Vec<f64> = (0..20_000)
        .map(|n| (n as f64 * 0.013).sin() * 0.7 + 0.3)
        .collect();
    let full = brute_force(0.1, h, &f);
    for (n, x) in f.iter().enumerate() {
        let out = op.push(*x);
        let prev = if n == 0 { 0.0 } else { full[n - 1] };
        let d_full = (full[n] - prev) / h;
        assert!(
            (out.d_lambda - d_full).abs() < 1e-6,
            "step {n}: {} vs {d_full}",
            out.d_lambda
        );
        assert!((out.d_lambda_minus_1 - full[n]).abs() < 1e-6, "step {n}");
    }
}

#[test]
fn streaming_matches_the_full_memory_sum_for_1e5_steps() {
    // A bounded, sign-changing input like sig(e)^α; checkpoints every 997 steps and at the end.
    let h = 1e-3;
    let n = 100_000;
    let f: Vec<f64> = (0..n)
        .map(|k| {
            let t = k as f64 * h;
            let e = 0.6 * (1.3 * t).sin() * (-0.05 * t).exp() + 0.2 * (7.0 * t).cos();
            e.abs().powf(0.8) * e.signum()
        })
        .collect();
    for mu in [0.1, 0.5, 0.9] {
        let w = gl_integral_weights(mu, n);
        let scale = h.powf(mu);
        let mut op = FractionalIntegral::new(mu, h).unwrap();
        for k in 0..n {
            let stream = op.push(f[k]);
            if k % 997 == 0 || k == n - 1 || k < 3 * WINDOW {
                let full = scale * (0..=k).map(|j| w[j] * f[k - j]).sum::<f64>();
                assert!(
                    (stream - full).abs() < 1e-6,
                    "μ={mu} step {k}: {stream} vs {full}"
                );
            }
        }
    }
}

#[test]
fn reset_forgets_the_history() {
    let mut a = FractionalDerivative::new(0.9, 1e-3).unwrap();
    for k in 0..500 {
        a.push((k as f64).sin());
    }
    a.reset();
    let mut b = FractionalDerivative::new(0.9, 1e-3).unwrap();
    for k in 0..100 {
        let x = (k as f64 * 0.1).cos();
        assert_eq!(a.push(x), b.push(x));
    }
}

#[test]
fn worst_case_bound_over_one_hour_is_below_1e6_for_every_checked_order() {
    // Exhaustive: Σ|δ_j| over all 3.6·10⁶ steps of one hour at 1 kHz (|input| ≤ 1).
    for mu in [0.02, 0.1, 0.3, 0.5, 0.7, 0.9, 0.98] {
        let (ei, ed) = error_bound(mu, 1e-3, 3_600_000).unwrap();
        assert!(ei <= 1e-6, "integral of order {mu}: bound {ei:e}");
        assert!(ed <= 1e-6, "derivative of order {}: bound {ed:e}", 1.0 - mu);
    }
}

#[test]
#[ignore = "prints the bound table for the README: cargo test --release -p torqued-core --test core -- --ignored --nocapture"]
fn print_bound_table() {
    println!("| order μ of the integral (λ = 1 − μ) | bound, integral | bound, derivative |");
    println!("|---|---|---|");
    for mu in [0.02, 0.1, 0.3, 0.5, 0.7, 0.9, 0.98] {
        let (ei, ed) = error_bound(mu, 1e-3, 3_600_000).unwrap();
        println!("| {mu} (λ = {:.2}) | {ei:.2e} | {ed:.2e} |", 1.0 - mu);
    }
}

#[test]
fn one_hour_at_1khz_matches_brute_force_at_checkpoints() {
    // λ = 0.9 (integral of order 0.1), 3.6·10⁶ steps; the brute-force sum is evaluated at the
    // checkpoints and the step before each (for D^λ), O(n) each.
    let (h, n, lambda) = (1e-3, 3_600_000usize, 0.9);
    let input = |k: usize| {
        let t = k as f64 * h;
        let e = 0.5 * (0.9 * t).sin() + 0.3 * (5.3 * t + 1.0).cos() * (-t / 900.0).exp();
        e.abs().powf(0.8) * e.signum()
    };
    let f: Vec<f64> = (0..n).map(input).collect();
    let w = gl_integral_weights(1.0 - lambda, n);
    let scale = h.powf(1.0 - lambda);
    let full = |k: usize| scale * (0..=k).map(|j| w[j] * f[k - j]).sum::<f64>();
    let checkpoints = [
        1_000usize,
        65_537,
        360_000,
        1_000_003,
        1_800_000,
        2_999_999,
        n - 1,
    ];
    let mut op = FractionalDerivative::new(lambda, h).unwrap();
    let mut next = 0;
    for (k, x) in f.iter().enumerate() {
        let out = op.push(*x);
        if next < checkpoints.len() && k == checkpoints[next] {
            let (i_k, i_prev) = (full(k), full(k - 1));
            assert!((out.d_lambda_minus_1 - i_k).abs() < 1e-6, "I at step {k}");
            assert!(
                (out.d_lambda - (i_k - i_prev) / h).abs() < 1e-6,
                "D at step {k}"
            );
            next += 1;
        }
    }
    assert_eq!(next, checkpoints.len());
}
