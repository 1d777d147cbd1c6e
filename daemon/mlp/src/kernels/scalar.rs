//! The reference: a plain loop with f64 accumulation over the `[n][k]` weights.

use crate::PackedLayer;

pub fn gemm(layer: &PackedLayer, b: &[f32], x: &[f32], ldx: usize, rows: usize, y: &mut [f32], ldy: usize) {
    let (k, n) = (layer.k, layer.n);
    let w = layer.packed.as_slice();
    for r in 0..rows {
        let xr = &x[r * ldx..r * ldx + k];
        for o in 0..n {
            let wo = &w[o * k..o * k + k];
            let acc: f64 = xr.iter().zip(wo).map(|(a, b)| *a as f64 * *b as f64).sum();
            y[r * ldy + o] = (acc + b[o] as f64) as f32;
        }
    }
}
