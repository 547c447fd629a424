//! Branch-free `exp` and `ln` for the fused kernel's flat loops. Unlike the
//! libm calls they inline, so LLVM vectorizes the loops over a whole batch;
//! both are accurate to a few ulp (relative error below 1e-14). `FMA`
//! selects fused multiply-adds, for the levels that have them
//! (`Simd::HAS_FMA`: AVX2, AVX-512, NEON; elsewhere `mul_add` is a slow
//! libm call).

const MAGIC: f64 = 6755399441055744.0; // 1.5 * 2^52: adding it rounds to an integer

/// Below this `exp_neg` returns 0 (`exp(-708)` is about `3e-308`, the
/// smallest normal double). The kernel treats anything under its `TINY`
/// as underflowed and recomputes it in log space.
const EXP_MIN: f64 = -708.0;

/// `a * b + c`, fused when `FMA`.
#[inline(always)]
pub(crate) fn madd<const FMA: bool>(a: f64, b: f64, c: f64) -> f64 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// `exp(x)` for `x <= 0` (the argument of a max-shifted softmax); 0 below
/// `-708` and for `-inf`.
#[inline(always)]
pub(crate) fn exp_neg<const FMA: bool>(x: f64) -> f64 {
    const LOG2E: f64 = std::f64::consts::LOG2_E;
    const LN2_HI: f64 = 6.931_471_803_691_238e-1;
    const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
    // Taylor coefficients 1/11! .. 1/0!: error below 0.35^12 / 12! ~ 7e-15.
    const C: [f64; 12] = [
        1.0 / 39_916_800.0,
        1.0 / 3_628_800.0,
        1.0 / 362_880.0,
        1.0 / 40_320.0,
        1.0 / 5_040.0,
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
        1.0,
    ];
    let xc = if x < EXP_MIN { EXP_MIN } else { x };
    let t = madd::<FMA>(xc, LOG2E, MAGIC);
    let n = t - MAGIC;
    let r = madd::<FMA>(-n, LN2_LO, madd::<FMA>(-n, LN2_HI, xc)); // |r| <= ln(2)/2
    let mut p = C[0];
    for &c in &C[1..] {
        p = madd::<FMA>(p, r, c);
    }
    // 2^n from the integer left in t's low mantissa bits (n in [-1022, 0]).
    let ni = (t.to_bits() as i64).wrapping_sub(MAGIC.to_bits() as i64);
    let scale = f64::from_bits((ni.wrapping_add(1023) as u64) << 52);
    if x < EXP_MIN {
        0.0
    } else {
        p * scale
    }
}

/// `ln(x)` for positive normal `x` (the kernel's ratios lie in `[1e-250, 1]`).
#[inline(always)]
pub(crate) fn ln_pos<const FMA: bool>(x: f64) -> f64 {
    const SQRT2: f64 = std::f64::consts::SQRT_2;
    const LN2: f64 = std::f64::consts::LN_2;
    // 2 atanh(s) = 2 s (1 + s^2/3 + ... + s^16/17): error below 0.0295^9 / 19 ~ 1e-15.
    const C: [f64; 9] = [
        1.0 / 17.0,
        1.0 / 15.0,
        1.0 / 13.0,
        1.0 / 11.0,
        1.0 / 9.0,
        1.0 / 7.0,
        1.0 / 5.0,
        1.0 / 3.0,
        1.0,
    ];
    let bits = x.to_bits();
    // The biased exponent as a double, without an int -> float conversion.
    let e = f64::from_bits((bits >> 52) | 0x4330_0000_0000_0000) - 4_503_599_627_370_496.0 - 1023.0;
    let m = f64::from_bits((bits & 0x000f_ffff_ffff_ffff) | 0x3ff0_0000_0000_0000); // [1, 2)
    let big = m > SQRT2;
    let m = if big { m * 0.5 } else { m };
    let e = if big { e + 1.0 } else { e };
    // ln(m) = 2 atanh(s), s = (m - 1) / (m + 1), |s| <= 0.1716.
    let f = m - 1.0;
    let s = f / (2.0 + f);
    let s2 = s * s;
    let mut p = C[0];
    for &c in &C[1..] {
        p = madd::<FMA>(p, s2, c);
    }
    madd::<FMA>(e, LN2, 2.0 * s * p)
}

/// `log sum exp(x)` as `(m, l)` with the sum `m + l`: `m` the maximum and
/// `l = ln_1p(s)`, `s` the sum of `exp(x - m)` over every value but one
/// maximum. `(x_k - m) - l` is then `x_k`'s log-softmax with its digits: the
/// maximum's own `-l` stays `-4e-18` where `m + ln(1 + s)` rounds it to 0.
/// `(-inf, 0)` for an empty or all `-inf` input.
pub(crate) fn log_sum_exp_parts(x: &[f64]) -> (f64, f64) {
    let m = x.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if m == f64::NEG_INFINITY {
        return (m, 0.0);
    }
    (m, log1p_rest(x.iter().map(|&v| v - m)))
}

pub(crate) use legible_core::logspace::log1p_rest;

#[cfg(test)]
mod tests {
    use super::*;

    fn check_exp<const FMA: bool>() {
        let mut x = 0.0f64;
        while x > -708.0 {
            let (a, b) = (exp_neg::<FMA>(x), x.exp());
            assert!(((a - b) / b).abs() < 1e-14, "exp({x}): {a} vs {b}");
            x -= 0.0137;
        }
        assert_eq!(exp_neg::<FMA>(0.0), 1.0);
        assert_eq!(exp_neg::<FMA>(-1e6), 0.0);
        assert_eq!(exp_neg::<FMA>(f64::NEG_INFINITY), 0.0);
    }

    fn check_ln<const FMA: bool>() {
        let mut x = 1.0f64;
        while x > 1e-300 {
            let (a, b) = (ln_pos::<FMA>(x), x.ln());
            assert!((a - b).abs() <= 1e-14 * b.abs().max(1.0), "ln({x}): {a} vs {b}");
            x *= 0.9173;
        }
        assert_eq!(ln_pos::<FMA>(1.0), 0.0);
        for x in [0.5, 0.75, 0.999999, 1.0 - 1e-12, 1e-250] {
            assert!((ln_pos::<FMA>(x) - x.ln()).abs() < 1e-14 * x.ln().abs().max(1e-3));
        }
    }

    #[test]
    fn exp_matches_libm() {
        check_exp::<false>();
        check_exp::<true>();
    }

    #[test]
    fn ln_matches_libm() {
        check_ln::<false>();
        check_ln::<true>();
    }
}
