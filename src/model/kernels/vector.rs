//! The vector maths the fused CPU kernels share: branch-free `exp`, `ln` and sigmoid that
//! vectorise, sums in interleaved accumulator lanes (a fixed order, so the same bits on every
//! path), and the smallest task worth handing to the thread pool.

#[inline(always)]
pub(crate) fn sigmoid(z: f32) -> f32 {
    1.0 / (1.0 + exp(-z))
}

/// `e^x` for f32 to about 2e-7 relative (degree-6 polynomial on `x - n ln 2`, `|x - n ln 2|
/// <= ln 2 / 2`), without branches or a libm call, so the loops above vectorise: libm's
/// scalar `expf` was the largest single cost of burn's SiLU here. Saturates below -87.3
/// (to about 1e-38) and above 88.3; NaN stays NaN.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // ln 2 split so that n · LN2_HI is exact for the n that occur.
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // Adding and subtracting 1.5 · 2^23 rounds to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.3, 88.3);
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    // The low bits of `t` hold n in two's complement: 2^n is their sum with the exponent
    // bias, shifted into the exponent field (no float-to-int conversion, which vectorises
    // badly).
    p * f32::from_bits(t.to_bits().wrapping_add(127) << 23)
}

/// `ln x` for positive normal f32 `x` to about 2e-7 (absolute below 1, relative above),
/// without branches or a libm call, so the loops that call it vectorise as [`exp`]'s do: libm's
/// scalar `logf` was most of the latents' mixed log-softmax. `x = m 2^e` with `m` in
/// `[√½, √2)` from the float's bits, then Cephes' `logf` polynomial in `m - 1`. NaN stays NaN;
/// zero, negative, subnormal and infinite `x` are outside its domain.
#[inline(always)]
pub(crate) fn ln_positive(x: f32) -> f32 {
    let bits = x.to_bits();
    // The mantissa as a float in [1, 2), and the unbiased exponent.
    let m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    let e = ((bits >> 23) & 0xff) as i32 - 127;
    let big = m >= std::f32::consts::SQRT_2;
    let (m, e) = if big { (m * 0.5, e + 1) } else { (m, e) };
    let e = e as f32;
    let f = m - 1.0;
    let z = f * f;
    let p = 7.037_683_6e-2;
    let p = p * f - 1.151_461e-1;
    let p = p * f + 1.167_699_9e-1;
    let p = p * f - 1.242_014_1e-1;
    let p = p * f + 1.424_932_3e-1;
    let p = p * f - 1.666_805_8e-1;
    let p = p * f + 2.000_071_4e-1;
    let p = p * f - 2.499_999_4e-1;
    let p = p * f + 3.333_333e-1;
    // ln 2 split as in `exp`, so e · 0.693359375 is exact.
    let y = p * f * z + e * -2.121_944_4e-4 - 0.5 * z;
    let ln = f + y + e * 0.693_359_4;
    if x.is_nan() { x } else { ln }
}

/// Lanes of partial sums: a float sum in one accumulator is a serial chain the compiler may
/// not reorder, so it would not vectorise.
pub(crate) const LANES: usize = 8;

/// Elements per block where a loop writes values and then sums them (1 KiB, in L1).
pub(crate) const SUM_BLOCK: usize = 256;

/// Sums of `f(x)` over `xs` in [`LANES`] interleaved accumulators.
#[inline(always)]
pub(crate) fn lane_sum<F: Fn(f32) -> f32>(xs: &[f32], f: F) -> f32 {
    let mut s = [0f32; LANES];
    let whole = xs.len() / LANES * LANES;
    for chunk in xs[..whole].chunks_exact(LANES) {
        for i in 0..LANES {
            s[i] += f(chunk[i]);
        }
    }
    for &x in &xs[whole..] {
        s[0] += f(x);
    }
    s.iter().sum()
}

/// `Σ f(a_i, b_i)` in [`LANES`] interleaved accumulators (a fixed order).
#[inline(always)]
pub(crate) fn lane_dot<F: Fn(f32, f32) -> f32>(a: &[f32], b: &[f32], f: F) -> f32 {
    let mut s = [0f32; LANES];
    let whole = a.len() / LANES * LANES;
    for (a, b) in a[..whole].chunks_exact(LANES).zip(b.chunks_exact(LANES)) {
        for i in 0..LANES {
            s[i] += f(a[i], b[i]);
        }
    }
    for (&a, &b) in a[whole..].iter().zip(&b[whole..]) {
        s[0] += f(a, b);
    }
    s.iter().sum()
}

/// Fewest values per parallel task of the normalisation kernels: handing work to the thread
/// pool from outside it costs about 11 µs a call here (2-core EPYC, measured with a bare
/// `par_chunks_mut`), more than normalising a few rows or one frame's small planes (the
/// acting step). A single task runs on the calling thread.
pub(crate) const MIN_TASK_VALUES: usize = 1 << 14;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ln_is_close_to_libm() {
        use std::f32::consts::SQRT_2;
        let mut worst = 0f32;
        let mut x = 1.2e-38f32;
        while x < 3.0e38 {
            for y in [
                x,
                x * 1.000_123,
                x * SQRT_2 * 0.999_99,
                x * SQRT_2 * 1.000_01,
                x * 1.999_9,
            ] {
                let want = y.ln();
                worst = worst.max((ln_positive(y) - want).abs() / want.abs().max(1.0));
            }
            x *= 1.37;
        }
        for i in 1..20_000 {
            let y = i as f32 * 1e-4;
            let want = y.ln();
            worst = worst.max((ln_positive(y) - want).abs() / want.abs().max(1.0));
        }
        assert!(worst < 3e-7, "worst error {worst}");
        assert_eq!(ln_positive(1.0), 0.0);
        assert!(ln_positive(f32::NAN).is_nan());
    }

    #[test]
    fn exp_is_close_to_libm() {
        let mut worst = 0f32;
        for i in -8700..=8800 {
            let x = i as f32 * 0.01 + 0.003;
            let want = x.exp();
            worst = worst.max(((exp(x) - want) / want).abs());
        }
        assert!(worst < 1e-6, "worst relative error {worst}");
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(-1000.0) >= 0.0 && exp(-1000.0) < 1e-37);
        assert!(exp(1000.0).is_finite());
        // A NaN stays NaN, so the train step's non-finite guard still sees it.
        assert!(exp(f32::NAN).is_nan() && sigmoid(f32::NAN).is_nan());
    }
}
