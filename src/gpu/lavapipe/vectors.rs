//! llvmpipe's vector width. lavapipe compiles every kernel for `LP_NATIVE_VECTOR_WIDTH` bits,
//! which it reads once per process, when the driver loads: 256 by default on AVX hosts
//! (subgroups of 8 lanes), 512 where asked (subgroups of 16). On a core that runs 512-bit
//! arithmetic at full rate (AMD Zen 5) 512 bits run the model stages faster, on one that
//! splits it into two 256-bit halves (Zen 4) slower (BENCHMARKS.md, "lavapipe vector width").
//! [`choose_width`] asks for 512 bits where a short probe finds them twice as fast, unless the
//! variable is set already; the caller (the CLI, first thing in `main`) sets it.

/// The variable llvmpipe reads.
pub const VAR: &str = "LP_NATIVE_VECTOR_WIDTH";

/// Fewest 512-bit over 256-bit FLOP/s for which the wide vectors pay: a core that executes
/// 512-bit FMAs natively gives about 2, one that splits them about 1.
const WIDE_MIN_RATIO: f64 = 1.5;

/// What [`choose_width`] decided.
#[derive(Clone, Debug, PartialEq)]
pub enum WidthChoice {
    /// The variable was set before (by the user): left as it is.
    Set(String),
    /// Set to 512: this CPU's 512-bit FMAs ran at `ratio` times the 256-bit FLOP rate.
    Wide { ratio: f64 },
    /// Left unset (llvmpipe's default): no AVX-512, or 512-bit FMAs at only `ratio` times the
    /// 256-bit rate.
    Default { ratio: Option<f64> },
}

impl std::fmt::Display for WidthChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            WidthChoice::Set(v) => write!(f, "{VAR}={v} (set by the environment)"),
            WidthChoice::Wide { ratio } => write!(f, "{VAR}=512: 512-bit FMAs ran {ratio:.2}x the 256-bit FLOP rate here ({VAR}=256 keeps llvmpipe's default)"),
            WidthChoice::Default { ratio: Some(r) } => write!(f, "llvmpipe's default: 512-bit FMAs ran only {r:.2}x the 256-bit FLOP rate here"),
            WidthChoice::Default { ratio: None } => write!(f, "llvmpipe's default: no AVX-512 here"),
        }
    }
}

/// What to do about `LP_NATIVE_VECTOR_WIDTH`, whose value is `current`: [`WidthChoice::Wide`]
/// where it is unset and this CPU runs 512-bit FMAs at least `WIDE_MIN_RATIO` times as fast as
/// 256-bit ones (a probe of 1–2 ms). The caller sets the variable to
/// [`WidthChoice::value_to_set`] before lavapipe loads, that is before any thread exists and
/// before any [`Gpu`](crate::Gpu) or adapter list. GPUs ignore the variable.
pub fn choose_width(current: Option<String>) -> WidthChoice {
    decide(current, wide_fma_ratio)
}

impl WidthChoice {
    /// The value the caller of [`choose_width`] sets the variable to, if any.
    pub fn value_to_set(&self) -> Option<&'static str> {
        matches!(self, WidthChoice::Wide { .. }).then_some("512")
    }
}

/// The choice for a variable already `set` (or not) and the probe `ratio`, run only if needed.
fn decide(set: Option<String>, ratio: impl FnOnce() -> Option<f64>) -> WidthChoice {
    if let Some(v) = set {
        return WidthChoice::Set(v);
    }
    match ratio() {
        Some(ratio) if ratio >= WIDE_MIN_RATIO => WidthChoice::Wide { ratio },
        ratio => WidthChoice::Default { ratio },
    }
}

/// 512-bit over 256-bit FMA FLOP/s on this core, or None without AVX-512.
pub fn wide_fma_ratio() -> Option<f64> {
    fma_gflops().map(|[narrow, wide]| wide / narrow)
}

/// GFLOP/s of one thread's 256-bit and 512-bit FMAs (best of 5 runs each), or None without
/// AVX-512.
pub fn fma_gflops() -> Option<[f64; 2]> {
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx512f")
            && is_x86_feature_detected!("avx2")
            && is_x86_feature_detected!("fma")
        {
            const ITERS: usize = 100_000;
            let gflops = |lanes: usize, f: &dyn Fn() -> f32| {
                let best = (0..5)
                    .map(|_| {
                        let t0 = std::time::Instant::now();
                        std::hint::black_box(f());
                        t0.elapsed().as_secs_f64()
                    })
                    .fold(f64::INFINITY, f64::min);
                (2 * lanes * x86::CHAINS * ITERS) as f64 / best.max(1e-9) / 1e9
            };
            // SAFETY: the features each function enables were detected above.
            let narrow = gflops(8, &|| unsafe { x86::fma256(std::hint::black_box(ITERS)) });
            let wide = gflops(16, &|| unsafe { x86::fma512(std::hint::black_box(ITERS)) });
            return Some([narrow, wide]);
        }
    }
    None
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;
    use std::hint::black_box;

    /// Chains of dependent FMAs: 12 cover 2 pipes × 4–6 cycles of latency.
    pub const CHAINS: usize = 12;

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn fma256(iters: usize) -> f32 {
        // Values the compiler cannot see, so that it keeps every FMA.
        let (m, a) = (
            _mm256_set1_ps(black_box(0.999_9)),
            _mm256_set1_ps(black_box(1e-4)),
        );
        let mut acc = [_mm256_set1_ps(black_box(0.5)); CHAINS];
        for _ in 0..iters {
            for x in acc.iter_mut() {
                *x = _mm256_fmadd_ps(*x, m, a);
            }
        }
        let mut out = [0f32; 8];
        _mm256_storeu_ps(
            out.as_mut_ptr(),
            acc.iter()
                .fold(_mm256_setzero_ps(), |s, &x| _mm256_add_ps(s, x)),
        );
        out.iter().sum()
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn fma512(iters: usize) -> f32 {
        let (m, a) = (
            _mm512_set1_ps(black_box(0.999_9)),
            _mm512_set1_ps(black_box(1e-4)),
        );
        let mut acc = [_mm512_set1_ps(black_box(0.5)); CHAINS];
        for _ in 0..iters {
            for x in acc.iter_mut() {
                *x = _mm512_fmadd_ps(*x, m, a);
            }
        }
        _mm512_reduce_add_ps(
            acc.iter()
                .fold(_mm512_setzero_ps(), |s, &x| _mm512_add_ps(s, x)),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_probe_times_real_fmas_where_there_is_avx512() {
        match fma_gflops() {
            // One core: above 1 GFLOP/s, and far below what folded-away FMAs would read (one
            // run of the folded probe took well under a microsecond).
            Some(rates) => assert!(rates.iter().all(|&r| r > 1.0 && r < 1000.0), "{rates:?}"),
            None => eprintln!("no AVX-512 here"),
        }
    }

    #[test]
    fn a_set_width_wins_and_only_a_full_rate_core_goes_wide() {
        let never = || -> Option<f64> { panic!("no probe where the variable is set") };
        assert_eq!(
            decide(Some("256".into()), never),
            WidthChoice::Set("256".into())
        );
        assert_eq!(
            decide(None, || Some(1.97)),
            WidthChoice::Wide { ratio: 1.97 }
        );
        assert_eq!(
            decide(None, || Some(1.02)),
            WidthChoice::Default { ratio: Some(1.02) }
        );
        assert_eq!(decide(None, || None), WidthChoice::Default { ratio: None });
        assert!(WidthChoice::Wide { ratio: 1.97 }
            .to_string()
            .contains("LP_NATIVE_VECTOR_WIDTH=256 keeps"));
    }
}
