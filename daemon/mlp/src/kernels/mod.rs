//! The inner kernels: `y[r][..n_pad] = x[r][..k] · W + b` for `rows` rows. Sizes are checked
//! once by [`crate::Mlp::forward`]; the kernels index without checks inside their loops.

use crate::{Kernel, PackedLayer};

/// Calls `tile::<R>(args…)` with the block's row count `rows` as the const generic `R`
/// (the listed counts, else 1): every remainder block gets a fully unrolled tile.
macro_rules! by_rows {
    ($rows:expr, [$($n:literal)*], $tile:ident $args:tt) => {
        match $rows {
            $($n => $tile::<$n> $args,)*
            _ => $tile::<1> $args,
        }
    };
}

pub mod glam;
pub mod scalar;
#[cfg(target_arch = "x86_64")]
mod x86;

pub const AVX2_NR: usize = 16;
pub const AVX512_NR: usize = 32;
/// Rows per register tile.
pub const AVX2_MR: usize = 6;
pub const AVX512_MR: usize = 14;

/// Dispatches one layer with bias `b` (`n_pad` values: the layer's own or a caller's). `y` has
/// room for `rows` rows of stride `ldy ≥ n_pad`. Returns whether the kernel applied the
/// layer's activation itself.
// A GEMM's arguments (BLAS has more); a struct would only rename them.
#[allow(clippy::too_many_arguments)]
pub fn run(
    kernel: Kernel,
    layer: &PackedLayer,
    b: &[f32],
    x: &[f32],
    ldx: usize,
    rows: usize,
    y: &mut [f32],
    ldy: usize,
    pack: &mut [f32],
) -> bool {
    if rows == 0 {
        return true;
    }
    assert!(b.len() >= layer.n_pad);
    assert!(ldy >= layer.n_pad && y.len() >= (rows - 1) * ldy + layer.n_pad);
    assert!(ldx >= layer.k && x.len() >= (rows - 1) * ldx + layer.k);
    match kernel {
        Kernel::Scalar => scalar::gemm(layer, b, x, ldx, rows, y, ldy),
        Kernel::Glam => glam::gemm(layer, b, x, ldx, rows, y, ldy),
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `Mlp::new` only builds an Avx2/Avx512 network after checking the CPU has the
        // features; the sizes were asserted above.
        Kernel::Avx2 => {
            unsafe { x86::gemm_avx2(layer, b, x, ldx, rows, y, ldy) };
            return true;
        }
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Kernel::Avx512 => {
            assert!(pack.len() >= rows * layer.k);
            unsafe { x86::gemm_avx512(layer, b, x, ldx, rows, y, ldy, pack) };
            return true;
        }
        #[cfg(not(target_arch = "x86_64"))]
        Kernel::Avx2 | Kernel::Avx512 => unreachable!("Mlp::new refuses unavailable kernels"),
    }
    false
}

/// The wide kernels' packing alone (sizes checked by the caller); false where a kernel does
/// not pack.
pub fn pack(kernel: Kernel, x: &[f32], ldx: usize, rows: usize, k: usize, out: &mut [f32]) -> bool {
    match kernel {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: sizes checked by `probe::pack`; the packing is plain scalar code.
        Kernel::Avx512 => unsafe { x86::pack_rows(x.as_ptr(), ldx, rows, k, AVX512_MR, out.as_mut_ptr()) },
        _ => return false,
    }
    true
}
