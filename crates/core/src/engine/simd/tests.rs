use super::*;

#[test]
fn detect_is_supported_and_portable_always_is() {
    assert!(SimdLevel::detect().is_supported());
    assert!(SimdLevel::Portable.is_supported());
    assert_eq!(supported_levels()[0], SimdLevel::Portable);
    assert_eq!(*supported_levels().last().unwrap(), SimdLevel::detect());
}

#[test]
fn names_parse_and_errors_say_what_is_wrong() {
    for l in supported_levels() {
        assert_eq!(SimdLevel::parse_supported(l.name()).unwrap(), l);
        assert_eq!(SimdLevel::parse_supported(&l.name().to_uppercase()).unwrap(), l);
    }
    let e = SimdLevel::parse_supported("sse9").unwrap_err().to_string();
    assert!(
        e.contains("LEGIBLE_SIMD") && e.contains("sse9") && e.contains("portable"),
        "{e}"
    );
    if let Some(l) = ALL.into_iter().find(|l| !l.is_supported()) {
        let e = SimdLevel::parse_supported(l.name()).unwrap_err().to_string();
        assert!(e.contains("does not support") && e.contains(l.name()), "{e}");
        assert!(with_level(l, || ()).is_err());
    }
}

#[test]
fn with_level_overrides_this_thread_and_restores() {
    let before = level();
    for l in supported_levels() {
        assert_eq!(with_level(l, level).unwrap(), l);
        struct Probe;
        impl WithSimd for Probe {
            type Output = SimdLevel;
            fn with_simd<S: Simd>(self, _: S) -> SimdLevel {
                S::LEVEL
            }
        }
        assert_eq!(with_level(l, || dispatch(Probe)).unwrap(), l);
    }
    assert_eq!(level(), before);
    let r = std::panic::catch_unwind(|| run_at(SimdLevel::Portable, || panic!("inside")));
    assert!(r.is_err());
    assert_eq!(level(), before);
}

/// Every token's primitives against plain arithmetic, NaN included.
#[test]
fn primitives_agree_at_every_level() {
    struct Check;
    impl WithSimd for Check {
        type Output = ();
        #[inline(always)]
        fn with_simd<S: Simd>(self, s: S) {
            let a: Vec<f32> = (0..16).map(|i| i as f32 - 7.5).collect();
            let mut b = a.clone();
            b[3] = f32::NAN;
            b[4] = f32::NEG_INFINITY;
            let n = S::LANES;
            let mut out = [0f32; 16];
            // SAFETY: every pointer addresses 16 floats, LANES <= 16.
            unsafe {
                let (va, vb) = (s.load(a.as_ptr()), s.load(b.as_ptr()));
                s.store(out.as_mut_ptr(), s.fma(va, s.splat(2.0), vb));
                for i in 0..n {
                    let want = a[i] * 2.0 + b[i];
                    assert!(
                        out[i] == want || (want.is_nan() && out[i].is_nan()),
                        "{:?} fma lane {i}",
                        S::LEVEL
                    );
                }
                s.store(out.as_mut_ptr(), s.relu(vb));
                for i in 0..n {
                    let want = if b[i] < 0.0 { 0.0 } else { b[i] };
                    assert!(
                        out[i] == want || (b[i].is_nan() && out[i].is_nan()),
                        "{:?} relu lane {i}",
                        S::LEVEL
                    );
                }
                out = [9.0; 16];
                s.store_partial(
                    out.as_mut_ptr(),
                    s.add(s.load_partial(a.as_ptr(), n - 1), s.zero()),
                    n - 1,
                );
                assert_eq!(&out[..n - 1], &a[..n - 1]);
                assert_eq!(out[n - 1], 9.0, "{:?} partial store wrote past n", S::LEVEL);
            }
        }
    }
    for l in supported_levels() {
        with_level(l, || dispatch(Check)).unwrap();
    }
}
