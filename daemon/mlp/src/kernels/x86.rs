//! The wide x86-64 kernels, compiled for their ISA and entered only after run-time detection.
//! AVX2: 6 rows × 16 columns (12 accumulators). AVX-512: 14 rows × 32 columns (28 of 32
//! registers), enough independent FMAs to cover their latency on both FMA ports.

use std::arch::x86_64::*;

use super::{AVX2_MR, AVX2_NR, AVX512_MR, AVX512_NR};
use crate::activation::ROUND_MAGIC;
use crate::{Activation, PackedLayer};

/// Interleaves each block of `mr` rows k-major into `pack` (`rows · k` values), so a tile
/// broadcasts from one moving pointer instead of `mr` row pointers (whose address arithmetic
/// would compete with the loads).
///
/// # Safety
/// `x` holds `rows` rows of `k` values `ldx` apart; `xp` has room for `rows · k` values.
#[inline(always)]
pub unsafe fn pack_rows(x: *const f32, ldx: usize, rows: usize, k: usize, mr_max: usize, xp: *mut f32) {
    let mut r = 0;
    while r < rows {
        let mr = (rows - r).min(mr_max);
        let block = xp.add(r * k);
        for rr in 0..mr {
            let src = x.add((r + rr) * ldx);
            for kk in 0..k {
                *block.add(kk * mr + rr) = *src.add(kk);
            }
        }
        r += mr;
    }
}

/// # Safety
/// The CPU must support AVX2 and FMA; sizes as asserted in `kernels::run`.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn gemm_avx2(
    layer: &PackedLayer,
    bias: &[f32],
    x: &[f32],
    ldx: usize,
    rows: usize,
    y: &mut [f32],
    ldy: usize,
) {
    let k = layer.k;
    let panels = layer.n_pad / AVX2_NR;
    let w = layer.packed.as_slice().as_ptr();
    let b = bias.as_ptr();
    let (x, y) = (x.as_ptr(), y.as_mut_ptr());
    let act = layer.activation;
    // Panel-outer: one weight panel (k × 16, at most 16 KiB for k = 256) stays in L1 while
    // every row block passes over it. The rows are read in place: on Zen 3 six row pointers
    // with one shared index cost nothing on the FMA ports, and packing them first measured
    // slower (`make bench`, the paper plan 62.8 → 54.7 ms without it).
    if rows == 1 {
        // One row (the estimator and the history frame, every tick): a 1 × 16 tile has only
        // two FMA chains, latency-bound; six panels at once give the tile's twelve, in the
        // same order per output, so the same bits.
        let mut p = 0;
        while p < panels {
            let np = (panels - p).min(GEMV_PANELS);
            let (wp, bp, yp) = (w.add(p * k * AVX2_NR), b.add(p * AVX2_NR), y.add(p * AVX2_NR));
            by_rows!(np, [6 5 4 3 2], gemv_avx2(x, k, wp, bp, yp, act));
            p += np;
        }
        return;
    }
    for p in 0..panels {
        let wp = w.add(p * k * AVX2_NR);
        let bp = b.add(p * AVX2_NR);
        let mut r = 0;
        while r < rows {
            let mr = (rows - r).min(AVX2_MR);
            let xb = x.add(r * ldx);
            let yr = y.add(r * ldy + p * AVX2_NR);
            by_rows!(mr, [6 5 4 3 2], tile_avx2(xb, ldx, k, wp, bp, yr, ldy, act));
            r += mr;
        }
    }
}

// A GEMM tile's arguments, as `kernels::run`'s.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn tile_avx2<const R: usize>(
    x: *const f32,
    ldx: usize,
    k: usize,
    w: *const f32,
    b: *const f32,
    y: *mut f32,
    ldy: usize,
    act: Activation,
) {
    let bias = [_mm256_loadu_ps(b), _mm256_loadu_ps(b.add(8))];
    let mut acc = [bias; R];
    for kk in 0..k {
        let w0 = _mm256_load_ps(w.add(kk * AVX2_NR));
        let w1 = _mm256_load_ps(w.add(kk * AVX2_NR + 8));
        for (rr, a) in acc.iter_mut().enumerate() {
            let xv = _mm256_broadcast_ss(&*x.add(rr * ldx + kk));
            a[0] = _mm256_fmadd_ps(xv, w0, a[0]);
            a[1] = _mm256_fmadd_ps(xv, w1, a[1]);
        }
    }
    for (rr, a) in acc.iter().enumerate() {
        _mm256_storeu_ps(y.add(rr * ldy), act256(a[0], act));
        _mm256_storeu_ps(y.add(rr * ldy + 8), act256(a[1], act));
    }
}

/// Panels a one-row product works on at once (two accumulators each).
const GEMV_PANELS: usize = 6;

/// One row through `P` adjacent weight panels (`P · 16` columns).
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn gemv_avx2<const P: usize>(
    x: *const f32,
    k: usize,
    w: *const f32,
    b: *const f32,
    y: *mut f32,
    act: Activation,
) {
    let mut acc: [[__m256; 2]; P] = std::array::from_fn(|j| {
        [
            _mm256_loadu_ps(b.add(j * AVX2_NR)),
            _mm256_loadu_ps(b.add(j * AVX2_NR + 8)),
        ]
    });
    for kk in 0..k {
        let xv = _mm256_broadcast_ss(&*x.add(kk));
        for (j, a) in acc.iter_mut().enumerate() {
            let wk = w.add((j * k + kk) * AVX2_NR);
            a[0] = _mm256_fmadd_ps(xv, _mm256_load_ps(wk), a[0]);
            a[1] = _mm256_fmadd_ps(xv, _mm256_load_ps(wk.add(8)), a[1]);
        }
    }
    for (j, a) in acc.iter().enumerate() {
        _mm256_storeu_ps(y.add(j * AVX2_NR), act256(a[0], act));
        _mm256_storeu_ps(y.add(j * AVX2_NR + 8), act256(a[1], act));
    }
}

/// The activation on a register, fused into the tile's store (`crate::activation`'s
/// operations in the same order, so the same bits).
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn act256(v: __m256, act: Activation) -> __m256 {
    let zero = _mm256_setzero_ps();
    match act {
        Activation::Identity => v,
        Activation::Relu => _mm256_max_ps(v, zero),
        Activation::Elu => {
            let (p, scale) = exp_neg256(_mm256_min_ps(v, zero));
            _mm256_add_ps(
                _mm256_fmadd_ps(p, scale, _mm256_set1_ps(-1.0)),
                _mm256_max_ps(v, zero),
            )
        }
        Activation::Tanh => {
            let sign = _mm256_set1_ps(-0.0);
            let ax = _mm256_andnot_ps(sign, v);
            let (p, scale) = exp_neg256(_mm256_mul_ps(ax, _mm256_set1_ps(-2.0)));
            let e = _mm256_mul_ps(p, scale);
            let one = _mm256_set1_ps(1.0);
            let t = _mm256_div_ps(_mm256_sub_ps(one, e), _mm256_add_ps(one, e));
            _mm256_or_ps(t, _mm256_and_ps(v, sign))
        }
    }
}

/// `crate::activation::exp_neg_parts` on 8 lanes, for x ≤ 0 (callers pass non-positive
/// values, so only the −87 clamp is needed).
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn exp_neg256(x: __m256) -> (__m256, __m256) {
    let x = _mm256_max_ps(x, _mm256_set1_ps(-87.0));
    let magic = _mm256_set1_ps(ROUND_MAGIC);
    let t = _mm256_fmadd_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E), magic);
    let n = _mm256_sub_ps(t, magic);
    let r = _mm256_fmadd_ps(n, _mm256_set1_ps(-0.693_145_75), x);
    let r = _mm256_fmadd_ps(n, _mm256_set1_ps(-1.428_606_8e-6), r);
    let mut p = _mm256_set1_ps(1.987_569_1e-4);
    for c in [1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5] {
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
    }
    let p = _mm256_add_ps(_mm256_fmadd_ps(p, _mm256_mul_ps(r, r), r), _mm256_set1_ps(1.0));
    let bits = _mm256_add_epi32(
        _mm256_slli_epi32::<23>(_mm256_castps_si256(t)),
        _mm256_set1_epi32(127 << 23),
    );
    (p, _mm256_castsi256_ps(bits))
}

/// # Safety
/// The CPU must support AVX-512F; sizes as asserted in `kernels::run`; `pack` holds
/// `rows · k` values.
// The seven operands of `gemm_avx2` plus the packing buffer: one flat signature shared by
// the dispatch in `kernels::run`, rather than a struct built per call on the hot path.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f")]
pub unsafe fn gemm_avx512(
    layer: &PackedLayer,
    bias: &[f32],
    x: &[f32],
    ldx: usize,
    rows: usize,
    y: &mut [f32],
    ldy: usize,
    pack: &mut [f32],
) {
    let k = layer.k;
    let panels = layer.n_pad / AVX512_NR;
    let w = layer.packed.as_slice().as_ptr();
    let b = bias.as_ptr();
    let (x, y) = (x.as_ptr(), y.as_mut_ptr());
    let xp = pack.as_mut_ptr();
    let act = layer.activation;
    pack_rows(x, ldx, rows, k, AVX512_MR, xp);
    for p in 0..panels {
        let wp = w.add(p * k * AVX512_NR);
        let bp = b.add(p * AVX512_NR);
        let mut r = 0;
        while r < rows {
            let mr = (rows - r).min(AVX512_MR);
            let xb = xp.add(r * k);
            let yr = y.add(r * ldy + p * AVX512_NR);
            by_rows!(mr, [14 13 12 11 10 9 8 7 6 5 4 3 2], tile_avx512(xb, k, wp, bp, yr, ldy, act));
            r += mr;
        }
    }
}

#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn tile_avx512<const R: usize>(
    xp: *const f32,
    k: usize,
    w: *const f32,
    b: *const f32,
    y: *mut f32,
    ldy: usize,
    act: Activation,
) {
    let bias = [_mm512_loadu_ps(b), _mm512_loadu_ps(b.add(16))];
    let mut acc = [bias; R];
    for kk in 0..k {
        let w0 = _mm512_load_ps(w.add(kk * AVX512_NR));
        let w1 = _mm512_load_ps(w.add(kk * AVX512_NR + 16));
        let xk = xp.add(kk * R);
        for (rr, a) in acc.iter_mut().enumerate() {
            let xv = _mm512_set1_ps(*xk.add(rr));
            a[0] = _mm512_fmadd_ps(xv, w0, a[0]);
            a[1] = _mm512_fmadd_ps(xv, w1, a[1]);
        }
    }
    for (rr, a) in acc.iter().enumerate() {
        _mm512_storeu_ps(y.add(rr * ldy), act512(a[0], act));
        _mm512_storeu_ps(y.add(rr * ldy + 16), act512(a[1], act));
    }
}

/// The activation on a register, fused into the tile's store (as `act256`, on 16 lanes).
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn act512(v: __m512, act: Activation) -> __m512 {
    let zero = _mm512_setzero_ps();
    match act {
        Activation::Identity => v,
        Activation::Relu => _mm512_max_ps(v, zero),
        Activation::Elu => {
            let (p, scale) = exp_neg512(_mm512_min_ps(v, zero));
            _mm512_add_ps(
                _mm512_fmadd_ps(p, scale, _mm512_set1_ps(-1.0)),
                _mm512_max_ps(v, zero),
            )
        }
        Activation::Tanh => {
            let sign = _mm512_set1_epi32(i32::MIN);
            let vi = _mm512_castps_si512(v);
            let ax = _mm512_castsi512_ps(_mm512_andnot_si512(sign, vi));
            let (p, scale) = exp_neg512(_mm512_mul_ps(ax, _mm512_set1_ps(-2.0)));
            let e = _mm512_mul_ps(p, scale);
            let one = _mm512_set1_ps(1.0);
            let t = _mm512_div_ps(_mm512_sub_ps(one, e), _mm512_add_ps(one, e));
            _mm512_castsi512_ps(_mm512_or_si512(
                _mm512_castps_si512(t),
                _mm512_and_si512(vi, sign),
            ))
        }
    }
}

/// `exp_neg256` on 16 lanes (same constants, same result).
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn exp_neg512(x: __m512) -> (__m512, __m512) {
    let x = _mm512_max_ps(x, _mm512_set1_ps(-87.0));
    let magic = _mm512_set1_ps(ROUND_MAGIC);
    let t = _mm512_fmadd_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E), magic);
    let n = _mm512_sub_ps(t, magic);
    let r = _mm512_fmadd_ps(n, _mm512_set1_ps(-0.693_145_75), x);
    let r = _mm512_fmadd_ps(n, _mm512_set1_ps(-1.428_606_8e-6), r);
    let mut p = _mm512_set1_ps(1.987_569_1e-4);
    for c in [1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5] {
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
    }
    let p = _mm512_add_ps(_mm512_fmadd_ps(p, _mm512_mul_ps(r, r), r), _mm512_set1_ps(1.0));
    let bits = _mm512_add_epi32(
        _mm512_slli_epi32::<23>(_mm512_castps_si512(t)),
        _mm512_set1_epi32(127 << 23),
    );
    (p, _mm512_castsi512_ps(bits))
}
