//! Batched MLP inference for the planner's hot path.
//!
//! An [`Mlp`] is immutable after [`Mlp::new`]: its weights are packed once, for the chosen
//! [`Kernel`], into 64-byte-aligned panels. A [`Scratch`] holds the activations of one batch
//! and is allocated once at start-up; [`Mlp::forward`] allocates nothing and never panics on
//! a wrong size (it returns [`MlpError`]).
//!
//! Kernels (all compute `y = act(x·Wᵀ + b)` for a batch of rows):
//! - [`Kernel::Scalar`]: the plain reference, f64 accumulation, for tests;
//! - [`Kernel::Glam`]: portable 128-bit SIMD through glam's `Vec4` (SSE on x86-64, NEON on
//!   aarch64), a 4 × 12 register tile;
//! - [`Kernel::Avx2`]: 256-bit FMA, a 6 × 16 tile;
//! - [`Kernel::Avx512`]: 512-bit FMA, a 14 × 32 tile.
//!
//! The wide kernels are picked at run time only where the CPU has them.

mod activation;
mod aligned;
mod kernels;

pub use activation::{activate, Activation};
pub use aligned::AlignedBuf;

/// Which inner kernel a network runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Kernel {
    Scalar,
    Glam,
    Avx2,
    Avx512,
}

impl Kernel {
    pub const ALL: [Kernel; 4] = [Kernel::Scalar, Kernel::Glam, Kernel::Avx2, Kernel::Avx512];

    pub const fn name(self) -> &'static str {
        match self {
            Kernel::Scalar => "scalar",
            Kernel::Glam => "glam",
            Kernel::Avx2 => "avx2",
            Kernel::Avx512 => "avx512",
        }
    }

    pub fn from_name(name: &str) -> Option<Kernel> {
        Kernel::ALL.into_iter().find(|k| k.name() == name)
    }

    /// Whether this CPU can run the kernel.
    pub fn available(self) -> bool {
        match self {
            Kernel::Scalar | Kernel::Glam => true,
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"),
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => is_x86_feature_detected!("avx512f"),
            #[cfg(not(target_arch = "x86_64"))]
            Kernel::Avx2 | Kernel::Avx512 => false,
        }
    }

    /// The fastest available kernel (the project's benchmark orders them: 512 > 256 > glam).
    pub fn best() -> Kernel {
        [Kernel::Avx512, Kernel::Avx2, Kernel::Glam]
            .into_iter()
            .find(|k| k.available())
            .unwrap_or(Kernel::Glam)
    }

    /// Rows of one register tile: batches cut into multiples of it keep every tile full.
    pub const fn row_tile(self) -> usize {
        match self {
            Kernel::Scalar => 1,
            Kernel::Glam => kernels::glam::MR,
            Kernel::Avx2 => kernels::AVX2_MR,
            Kernel::Avx512 => kernels::AVX512_MR,
        }
    }

    /// Output columns per packed panel.
    const fn panel_width(self) -> usize {
        match self {
            Kernel::Scalar => 1,
            Kernel::Glam => kernels::glam::NR,
            Kernel::Avx2 => kernels::AVX2_NR,
            Kernel::Avx512 => kernels::AVX512_NR,
        }
    }
}

/// One dense layer as given by the weights file: `weight` is `[outputs][inputs]`, row-major.
#[derive(Debug, Clone, Copy)]
pub struct LayerSpec<'a> {
    pub inputs: usize,
    pub outputs: usize,
    pub activation: Activation,
    pub weight: &'a [f32],
    pub bias: &'a [f32],
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MlpError {
    #[error("kernel {0} is not available on this CPU")]
    KernelUnavailable(&'static str),
    #[error("network has no layers")]
    Empty,
    #[error("layer {layer}: {what} has {found} values, expected {expected}")]
    LayerShape {
        layer: usize,
        what: &'static str,
        expected: usize,
        found: usize,
    },
    #[error("layer {layer} takes {inputs} inputs but the previous layer gives {previous}")]
    Chain {
        layer: usize,
        inputs: usize,
        previous: usize,
    },
    #[error("batch of {batch} rows exceeds the scratch capacity of {capacity}")]
    BatchTooLarge { batch: usize, capacity: usize },
    #[error("input of {found} values is too short for {rows} rows of stride {stride} and {inputs} inputs")]
    InputTooShort {
        found: usize,
        rows: usize,
        stride: usize,
        inputs: usize,
    },
    #[error("scratch was made for another network (width {found}, needs {expected})")]
    ScratchMismatch { expected: usize, found: usize },
}

/// A layer packed for one kernel: `panels` holds `ceil(n / nr)` panels of `k × nr` values
/// (column `j` of panel `p` is output `p·nr + j`, zero beyond `n`); the scalar kernel keeps
/// the `[n][k]` layout.
#[derive(Debug)]
struct PackedLayer {
    k: usize,
    n: usize,
    n_pad: usize,
    activation: Activation,
    packed: AlignedBuf,
    bias: AlignedBuf,
}

/// An immutable network packed for one kernel.
#[derive(Debug)]
pub struct Mlp {
    kernel: Kernel,
    layers: Vec<PackedLayer>,
    /// Widest padded layer output: the scratch row stride.
    width: usize,
    /// Widest layer input (the packing buffer's depth).
    max_k: usize,
}

/// Activations of one batch: two ping-pong buffers of `capacity × width`.
#[derive(Debug)]
pub struct Scratch {
    capacity: usize,
    width: usize,
    bufs: [AlignedBuf; 2],
    pack: AlignedBuf,
    /// A caller's first-layer bias, padded ([`Mlp::forward_with_bias`]).
    bias: AlignedBuf,
}

/// The last layer's output inside a [`Scratch`]: `rows` rows of `outputs` values, `stride` apart.
#[derive(Debug, Clone, Copy)]
pub struct Output<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub outputs: usize,
    pub stride: usize,
}

impl<'a> Output<'a> {
    pub fn row(&self, r: usize) -> &'a [f32] {
        &self.data[r * self.stride..r * self.stride + self.outputs]
    }
}

impl Mlp {
    pub fn new(layers: &[LayerSpec], kernel: Kernel) -> Result<Mlp, MlpError> {
        if !kernel.available() {
            return Err(MlpError::KernelUnavailable(kernel.name()));
        }
        if layers.is_empty() {
            return Err(MlpError::Empty);
        }
        let nr = kernel.panel_width();
        let mut packed_layers = Vec::with_capacity(layers.len());
        let mut width = 0;
        for (i, l) in layers.iter().enumerate() {
            if l.weight.len() != l.inputs * l.outputs {
                return Err(MlpError::LayerShape {
                    layer: i,
                    what: "weight",
                    expected: l.inputs * l.outputs,
                    found: l.weight.len(),
                });
            }
            if l.bias.len() != l.outputs {
                return Err(MlpError::LayerShape {
                    layer: i,
                    what: "bias",
                    expected: l.outputs,
                    found: l.bias.len(),
                });
            }
            if i > 0 && layers[i - 1].outputs != l.inputs {
                return Err(MlpError::Chain {
                    layer: i,
                    inputs: l.inputs,
                    previous: layers[i - 1].outputs,
                });
            }
            let (k, n) = (l.inputs, l.outputs);
            let n_pad = n.div_ceil(nr) * nr;
            let mut packed = AlignedBuf::zeroed(k * n_pad);
            let mut bias = AlignedBuf::zeroed(n_pad);
            bias.as_mut_slice()[..n].copy_from_slice(l.bias);
            let p = packed.as_mut_slice();
            if kernel == Kernel::Scalar {
                p.copy_from_slice(l.weight);
            } else {
                for o in 0..n {
                    let (panel, j) = (o / nr, o % nr);
                    for kk in 0..k {
                        p[(panel * k + kk) * nr + j] = l.weight[o * k + kk];
                    }
                }
            }
            width = width.max(n_pad);
            packed_layers.push(PackedLayer {
                k,
                n,
                n_pad,
                activation: l.activation,
                packed,
                bias,
            });
        }
        let max_k = layers.iter().map(|l| l.inputs).max().unwrap_or(0);
        Ok(Mlp {
            kernel,
            layers: packed_layers,
            width,
            max_k,
        })
    }

    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    pub fn inputs(&self) -> usize {
        self.layers[0].k
    }

    pub fn outputs(&self) -> usize {
        self.layers[self.layers.len() - 1].n
    }

    /// Multiply-adds per input row (real, not padded).
    pub fn macs_per_row(&self) -> usize {
        self.layers.iter().map(|l| l.k * l.n).sum()
    }

    /// Scratch for batches of up to `capacity` rows (allocate once, at start-up).
    pub fn scratch(&self, capacity: usize) -> Scratch {
        Scratch {
            capacity,
            width: self.width,
            bufs: [
                AlignedBuf::zeroed(capacity * self.width),
                AlignedBuf::zeroed(capacity * self.width),
            ],
            pack: AlignedBuf::zeroed(capacity * self.max_k),
            bias: AlignedBuf::zeroed(self.width),
        }
    }

    /// Runs `rows` inputs, row `r` at `x[r·stride ..][..inputs]`. Allocation-free.
    pub fn forward<'s>(
        &self,
        x: &[f32],
        stride: usize,
        rows: usize,
        scratch: &'s mut Scratch,
    ) -> Result<Output<'s>, MlpError> {
        self.run(x, stride, rows, false, scratch)
    }

    /// [`Mlp::forward`] with `bias` (one value per output of the first layer) in place of the
    /// first layer's own: a part of the input that every row shares, multiplied once by the
    /// caller, enters here. Allocation-free.
    pub fn forward_with_bias<'s>(
        &self,
        x: &[f32],
        stride: usize,
        rows: usize,
        bias: &[f32],
        scratch: &'s mut Scratch,
    ) -> Result<Output<'s>, MlpError> {
        let n = self.layers[0].n;
        if bias.len() != n {
            return Err(MlpError::LayerShape {
                layer: 0,
                what: "caller's bias",
                expected: n,
                found: bias.len(),
            });
        }
        if scratch.bias.len() < self.layers[0].n_pad {
            return Err(MlpError::ScratchMismatch {
                expected: self.width,
                found: scratch.width,
            });
        }
        scratch.bias.as_mut_slice()[..n].copy_from_slice(bias);
        self.run(x, stride, rows, true, scratch)
    }

    fn run<'s>(
        &self,
        x: &[f32],
        stride: usize,
        rows: usize,
        caller_bias: bool,
        scratch: &'s mut Scratch,
    ) -> Result<Output<'s>, MlpError> {
        if scratch.width != self.width || scratch.pack.len() < scratch.capacity * self.max_k {
            return Err(MlpError::ScratchMismatch {
                expected: self.width,
                found: scratch.width,
            });
        }
        if rows > scratch.capacity {
            return Err(MlpError::BatchTooLarge {
                batch: rows,
                capacity: scratch.capacity,
            });
        }
        let k0 = self.inputs();
        if rows > 0 && (stride < k0 || x.len() < (rows - 1) * stride + k0) {
            return Err(MlpError::InputTooShort {
                found: x.len(),
                rows,
                stride,
                inputs: k0,
            });
        }
        let ld = self.width;
        let [a, b] = &mut scratch.bufs;
        let pack = scratch.pack.as_mut_slice();
        let given = scratch.bias.as_slice();
        let (mut src, mut dst) = (a.as_mut_slice(), b.as_mut_slice());
        for (i, layer) in self.layers.iter().enumerate() {
            let (input, input_stride): (&[f32], usize) = if i == 0 { (x, stride) } else { (&*src, ld) };
            let bias = if caller_bias && i == 0 {
                given
            } else {
                layer.bias.as_slice()
            };
            if !kernels::run(self.kernel, layer, bias, input, input_stride, rows, dst, ld, pack) {
                activate(layer.activation, dst, rows, layer.n, ld);
            }
            std::mem::swap(&mut src, &mut dst);
        }
        let last = &self.layers[self.layers.len() - 1];
        Ok(Output {
            data: src,
            rows,
            outputs: last.n,
            stride: ld,
        })
    }
}

/// What the benchmark's roofline needs to split a layer's time: the wide kernels' input
/// packing on its own (the same routine the kernels run).
#[doc(hidden)]
pub mod probe {
    use crate::Kernel;

    /// Packs `rows` rows of `k` inputs (`ldx` apart) as `kernel` does before its tiles;
    /// false for kernels that read the rows in place (scalar, glam, avx2) or are unavailable.
    pub fn pack(kernel: Kernel, x: &[f32], ldx: usize, rows: usize, k: usize, out: &mut [f32]) -> bool {
        if !kernel.available() || rows == 0 || x.len() < (rows - 1) * ldx + k || out.len() < rows * k {
            return false;
        }
        crate::kernels::pack(kernel, x, ldx, rows, k, out)
    }
}

#[cfg(test)]
mod tests;
