//! The portable kernel: glam `Vec4` (SSE on x86-64, NEON on aarch64) in a 4-row × 12-column
//! register tile (12 accumulators + 3 weight vectors + 1 broadcast = 16 registers).
//! `mul_add` is one FMA instruction when the build enables FMA (x86-64-v3, or any aarch64).

use glam::Vec4;

use crate::PackedLayer;

pub const NR: usize = 12;
pub const MR: usize = 4;

pub fn gemm(layer: &PackedLayer, b: &[f32], x: &[f32], ldx: usize, rows: usize, y: &mut [f32], ldy: usize) {
    let k = layer.k;
    let panels = layer.n_pad / NR;
    let w = layer.packed.as_slice();
    let mut r = 0;
    while r < rows {
        let mr = (rows - r).min(MR);
        for p in 0..panels {
            let wp = &w[p * k * NR..(p + 1) * k * NR];
            let bp = &b[p * NR..(p + 1) * NR];
            let xr = &x[r * ldx..];
            let yr = &mut y[r * ldy + p * NR..];
            by_rows!(mr, [4 3 2], tile(xr, ldx, k, wp, bp, yr, ldy));
        }
        r += mr;
    }
}

#[inline(always)]
fn load4(s: &[f32], i: usize) -> Vec4 {
    // SAFETY: callers pass `i + 4 ≤ s.len()` (panel offsets are multiples of NR within `k·NR`).
    unsafe { s.as_ptr().add(i).cast::<[f32; 4]>().read_unaligned().into() }
}

#[inline(always)]
fn tile<const R: usize>(x: &[f32], ldx: usize, k: usize, w: &[f32], b: &[f32], y: &mut [f32], ldy: usize) {
    let bias = [load4(b, 0), load4(b, 4), load4(b, 8)];
    let mut acc = [bias; R];
    debug_assert!(w.len() >= k * NR && x.len() >= (R - 1) * ldx + k);
    for kk in 0..k {
        let w0 = load4(w, kk * NR);
        let w1 = load4(w, kk * NR + 4);
        let w2 = load4(w, kk * NR + 8);
        for (rr, a) in acc.iter_mut().enumerate() {
            // SAFETY: rr < R rows of `k` inputs each fit in `x` (checked once in `kernels::run`).
            let xv = Vec4::splat(unsafe { *x.get_unchecked(rr * ldx + kk) });
            a[0] = w0.mul_add(xv, a[0]);
            a[1] = w1.mul_add(xv, a[1]);
            a[2] = w2.mul_add(xv, a[2]);
        }
    }
    for (rr, a) in acc.iter().enumerate() {
        let out = &mut y[rr * ldy..rr * ldy + NR];
        a[0].write_to_slice(&mut out[0..4]);
        a[1].write_to_slice(&mut out[4..8]);
        a[2].write_to_slice(&mut out[8..12]);
    }
}
