//! This core's FMA peak, measured with independent FMA chains (enough of them to cover the
//! FMA latency on both ports), per vector width.

use std::time::Instant;

/// Peak GFLOP/s at `bits` (128, 256 or 512), or None where the CPU lacks the width.
pub fn fma_peak_gflops(bits: u32) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    {
        let ok = match bits {
            128 | 256 => is_x86_feature_detected!("fma") && is_x86_feature_detected!("avx2"),
            512 => is_x86_feature_detected!("avx512f"),
            _ => false,
        };
        if !ok {
            return None;
        }
        const ITERS: u64 = 20_000_000;
        let mut best = 0.0f64;
        for _ in 0..5 {
            let t = Instant::now();
            // SAFETY: the features were detected above.
            let sink = unsafe {
                match bits {
                    128 => x86::chains128(ITERS),
                    256 => x86::chains256(ITERS),
                    _ => x86::chains512(ITERS),
                }
            };
            let s = t.elapsed().as_secs_f64();
            std::hint::black_box(sink);
            let flops = ITERS as f64 * x86::CHAINS as f64 * (bits / 32) as f64 * 2.0;
            best = best.max(flops / s * 1e-9);
        }
        Some(best)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = bits;
        None
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    pub const CHAINS: usize = 12;

    macro_rules! chains {
        ($name:ident, $feat:literal, $t:ty, $set1:ident, $fma:ident, $add:ident, $cvt:ident) => {
            #[target_feature(enable = $feat)]
            pub unsafe fn $name(iters: u64) -> f32 {
                let m = $set1(std::hint::black_box(0.999_999));
                let c = $set1(std::hint::black_box(1e-7));
                let mut a: [$t; CHAINS] = [$set1(0.0); CHAINS];
                for (i, v) in a.iter_mut().enumerate() {
                    *v = $set1(std::hint::black_box(1.0 + i as f32));
                }
                for _ in 0..iters {
                    for v in a.iter_mut() {
                        *v = $fma(*v, m, c);
                    }
                }
                let mut s = a[0];
                for v in &a[1..] {
                    s = $add(s, *v);
                }
                $cvt(s)
            }
        };
    }
    chains!(
        chains128,
        "fma",
        __m128,
        _mm_set1_ps,
        _mm_fmadd_ps,
        _mm_add_ps,
        _mm_cvtss_f32
    );
    chains!(
        chains256,
        "avx2,fma",
        __m256,
        _mm256_set1_ps,
        _mm256_fmadd_ps,
        _mm256_add_ps,
        _mm256_cvtss_f32
    );
    chains!(
        chains512,
        "avx512f",
        __m512,
        _mm512_set1_ps,
        _mm512_fmadd_ps,
        _mm512_add_ps,
        _mm512_cvtss_f32
    );
}
