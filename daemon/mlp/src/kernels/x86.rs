//! The wide x86-64 kernels, compiled for their ISA and entered only after run-time detection.
//! AVX2: 6 rows × 16 columns (12 accumulators). AVX-512: 14 rows × 32 columns (28 of 32
//! registers), enough independent FMAs to cover their latency on both FMA ports.

use std::arch::x86_64::*;

use super::{AVX2_MR, AVX2_NR, AVX512_MR, AVX512_NR};
use crate::{Activation, PackedLayer};

/// # Safety
/// The CPU must support AVX2 and FMA; sizes as asserted in `kernels::run`.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn gemm_avx2(layer: &PackedLayer, x: &[f32], ldx: usize, rows: usize, y: &mut [f32], ldy: usize) {
    let k = layer.k;
    let panels = layer.n_pad / AVX2_NR;
    let w = layer.packed.as_slice().as_ptr();
    let b = layer.bias.as_slice().as_ptr();
    let (x, y) = (x.as_ptr(), y.as_mut_ptr());
    let mut r = 0;
    while r < rows {
        let mr = (rows - r).min(AVX2_MR);
        for p in 0..panels {
            let wp = w.add(p * k * AVX2_NR);
            let bp = b.add(p * AVX2_NR);
            let xr = x.add(r * ldx);
            let yr = y.add(r * ldy + p * AVX2_NR);
            by_rows!(mr, [6 5 4 3 2], tile_avx2(xr, ldx, k, wp, bp, yr, ldy));
        }
        r += mr;
    }
}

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
) {
    let bias = [_mm256_loadu_ps(b), _mm256_loadu_ps(b.add(8))];
    let mut acc = [bias; R];
    for kk in 0..k {
        let w0 = _mm256_loadu_ps(w.add(kk * AVX2_NR));
        let w1 = _mm256_loadu_ps(w.add(kk * AVX2_NR + 8));
        for (rr, a) in acc.iter_mut().enumerate() {
            let xv = _mm256_broadcast_ss(&*x.add(rr * ldx + kk));
            a[0] = _mm256_fmadd_ps(xv, w0, a[0]);
            a[1] = _mm256_fmadd_ps(xv, w1, a[1]);
        }
    }
    for (rr, a) in acc.iter().enumerate() {
        _mm256_storeu_ps(y.add(rr * ldy), a[0]);
        _mm256_storeu_ps(y.add(rr * ldy + 8), a[1]);
    }
}

/// # Safety
/// The CPU must support AVX-512F; sizes as asserted in `kernels::run`; `pack` holds
/// `rows · k` values.
#[target_feature(enable = "avx512f")]
pub unsafe fn gemm_avx512(
    layer: &PackedLayer,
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
    let b = layer.bias.as_slice().as_ptr();
    let (x, y) = (x.as_ptr(), y.as_mut_ptr());
    let xp = pack.as_mut_ptr();
    let act = layer.activation;
    // Interleave every row block k-major once, so a tile broadcasts from one moving pointer
    // (12 row pointers would cost integer ops on the FMA ports). Then each weight panel stays
    // in L1 while every row block passes over it.
    let mut r = 0;
    while r < rows {
        let mr = (rows - r).min(AVX512_MR);
        let block = xp.add(r * k);
        for kk in 0..k {
            for rr in 0..mr {
                *block.add(kk * mr + rr) = *x.add((r + rr) * ldx + kk);
            }
        }
        r += mr;
    }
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

/// The activation on a register, fused into the tile's store.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn act512(v: __m512, act: Activation) -> __m512 {
    let zero = _mm512_setzero_ps();
    match act {
        Activation::Identity => v,
        Activation::Relu => _mm512_max_ps(v, zero),
        Activation::Elu => {
            let e = _mm512_sub_ps(exp_neg512(_mm512_min_ps(v, zero)), _mm512_set1_ps(1.0));
            let pos = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(v, zero);
            _mm512_mask_blend_ps(pos, e, v)
        }
        Activation::Tanh => {
            let sign = _mm512_set1_epi32(i32::MIN);
            let vi = _mm512_castps_si512(v);
            let ax = _mm512_castsi512_ps(_mm512_andnot_si512(sign, vi));
            let e = exp_neg512(_mm512_mul_ps(ax, _mm512_set1_ps(-2.0)));
            let one = _mm512_set1_ps(1.0);
            let t = _mm512_div_ps(_mm512_sub_ps(one, e), _mm512_add_ps(one, e));
            _mm512_castsi512_ps(_mm512_or_si512(
                _mm512_castps_si512(t),
                _mm512_and_si512(vi, sign),
            ))
        }
    }
}

/// `crate::activation::exp_neg` on 16 lanes (same constants, same result).
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn exp_neg512(x: __m512) -> __m512 {
    let x = _mm512_max_ps(_mm512_min_ps(x, _mm512_setzero_ps()), _mm512_set1_ps(-87.0));
    let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm512_mul_ps(
        x,
        _mm512_set1_ps(std::f32::consts::LOG2_E),
    ));
    let r = _mm512_fmadd_ps(n, _mm512_set1_ps(-0.693_145_75), x);
    let r = _mm512_fmadd_ps(n, _mm512_set1_ps(-1.428_606_8e-6), r);
    let mut p = _mm512_set1_ps(1.987_569_1e-4);
    for c in [1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5] {
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
    }
    let p = _mm512_add_ps(_mm512_fmadd_ps(p, _mm512_mul_ps(r, r), r), _mm512_set1_ps(1.0));
    let bits = _mm512_slli_epi32::<23>(_mm512_add_epi32(_mm512_cvtps_epi32(n), _mm512_set1_epi32(127)));
    _mm512_mul_ps(p, _mm512_castsi512_ps(bits))
}
