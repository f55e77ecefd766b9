//! Velocity-estimation error of the `hall` sensor model: `cargo run --release --example hall_estimator`.
//!
//! Quantises two test signals to 0.3° at 1 kHz and compares velocity estimators against the true
//! derivative (RMS over t ∈ [1 s, 10 s], after the start-up transient): a backward difference, a
//! first-order low-pass of it, and the second-order Levant differentiator used by the simulator
//! (several L). Signal A is the field notes' (20° at 0.2 Hz + 5° at 0.53 Hz); signal B is joint 4
//! of `paper-benchmark` (0.8 rad at 0.25 Hz).

use std::f64::consts::TAU;

use torqued::differentiator::LevantDifferentiator;

/// A test signal: t ↦ (q, q̇).
type Signal = Box<dyn Fn(f64) -> (f64, f64)>;

fn main() {
    let res = 0.3f64.to_radians();
    let h = 1e-3;
    let signals: [(&str, Signal); 2] = [
        (
            "A: 20° 0.2 Hz + 5° 0.53 Hz",
            Box::new(|t: f64| {
                let (a1, f1, a2, f2) = (20f64.to_radians(), 0.2, 5f64.to_radians(), 0.53);
                (
                    a1 * (TAU * f1 * t).sin() + a2 * (TAU * f2 * t).sin(),
                    a1 * TAU * f1 * (TAU * f1 * t).cos() + a2 * TAU * f2 * (TAU * f2 * t).cos(),
                )
            }),
        ),
        (
            "B: 0.8 rad 0.25 Hz",
            Box::new(|t: f64| {
                (
                    0.8 * (TAU * 0.25 * t).sin(),
                    0.8 * TAU * 0.25 * (TAU * 0.25 * t).cos(),
                )
            }),
        ),
    ];
    println!("RMS velocity error, rad/s (0.3° quantisation, 1 kHz, t in [1, 10] s)");
    for (name, f) in &signals {
        let quant = |t: f64| (f(t).0 / res).round() * res;
        let rms = |mut est: Box<dyn FnMut(f64) -> f64>| {
            let (mut sq, mut count) = (0.0, 0);
            for k in 0..=10_000 {
                let t = k as f64 * h;
                let v = est(quant(t));
                if t >= 1.0 {
                    sq += (v - f(t).1).powi(2);
                    count += 1;
                }
            }
            (sq / count as f64).sqrt()
        };
        let backward = rms(Box::new({
            let mut prev = 0.0;
            move |q| {
                let v = (q - prev) / h;
                prev = q;
                v
            }
        }));
        let lowpass = rms(Box::new({
            let (mut prev, mut y) = (0.0, 0.0);
            let a = h / (h + 1.0 / (TAU * 5.0));
            move |q| {
                y += a * ((q - prev) / h - y);
                prev = q;
                y
            }
        }));
        println!("{name}");
        println!("  backward difference            {backward:.4}");
        println!("  5 Hz low-pass of it            {lowpass:.4}");
        for l in [3.0, 10.0, 30.0] {
            let e = rms(Box::new({
                let mut d = LevantDifferentiator::new(l, h, 10, 0.0);
                move |q| d.update(q)
            }));
            println!("  Levant 2nd order, L = {l:<4}     {e:.4}");
        }
    }
}
