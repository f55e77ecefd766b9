//! Scalar functions of the sliding-mode literature.

/// sign(x) with sign(0) = 0, as in the paper's sgn (`f64::signum` gives 1 at +0).
pub fn sign(x: f64) -> f64 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// sig(x)^p = |x|^p·sign(x).
pub fn sig(x: f64, p: f64) -> f64 {
    x.abs().powf(p) * sign(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sign_of_zero_is_zero_and_sig_is_odd() {
        assert_eq!(sign(0.0), 0.0);
        assert_eq!(sign(-0.0), 0.0);
        assert_eq!(sign(-2.0), -1.0);
        assert_eq!(sig(-4.0, 0.5), -2.0);
        assert_eq!(sig(0.0, 0.8), 0.0);
    }
}
