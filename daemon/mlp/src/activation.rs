//! Activations applied in place over a batch. ELU and tanh need `exp`, which would cost more
//! than the matrix products if called per element through libm, so they use a branchless
//! polynomial `exp` that the compiler vectorises.

/// Activation of a layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Activation {
    Identity,
    Relu,
    Elu,
    Tanh,
}

impl Activation {
    /// Reference definition (libm `exp`), for tests and the scalar kernel.
    pub fn reference(self, x: f32) -> f32 {
        match self {
            Activation::Identity => x,
            Activation::Relu => x.max(0.0),
            Activation::Elu => {
                if x > 0.0 {
                    x
                } else {
                    ((x as f64).exp() - 1.0) as f32
                }
            }
            Activation::Tanh => (x as f64).tanh() as f32,
        }
    }
}

/// 1.5 · 2²³: adding it to a float below 2²² in magnitude rounds it to an integer held in the
/// low mantissa bits, which then shift straight into an exponent (one op instead of a
/// round, a convert and an add).
pub(crate) const ROUND_MAGIC: f32 = 12_582_912.0;

/// e^x for x ≤ 0 (clamped at −87), relative error below 5e-7, as `p · scale`: Cody–Waite
/// range reduction to r ∈ [−ln2/2, ln2/2], a degree-6 polynomial `p`, and `scale` = 2^n
/// built in the exponent bits. The wide kernels run the same operations in the same order,
/// so every kernel gives the same bits.
#[inline(always)]
fn exp_neg_parts(x: f32) -> (f32, f32) {
    let x = x.clamp(-87.0, 0.0);
    let t = x.mul_add(std::f32::consts::LOG2_E, ROUND_MAGIC);
    let n = t - ROUND_MAGIC;
    let r = n.mul_add(-0.693_145_75, x);
    let r = n.mul_add(-1.428_606_8e-6, r);
    let mut p = 1.987_569_1e-4f32;
    p = p.mul_add(r, 1.398_199_9e-3);
    p = p.mul_add(r, 8.333_452e-3);
    p = p.mul_add(r, 4.166_579_6e-2);
    p = p.mul_add(r, 0.166_666_65);
    p = p.mul_add(r, 0.5);
    p = p.mul_add(r * r, r) + 1.0;
    // n ∈ [−126, 0] sits in t's low bits; shifted by 23 and biased it is 2^n.
    let scale = f32::from_bits((t.to_bits() << 23).wrapping_add(127 << 23));
    (p, scale)
}

#[inline(always)]
fn exp_neg(x: f32) -> f32 {
    let (p, scale) = exp_neg_parts(x);
    p * scale
}

/// ELU as max(x, 0) + (e^min(x, 0) − 1), the −1 folded into the last multiply.
#[inline(always)]
fn elu(x: f32) -> f32 {
    let (p, scale) = exp_neg_parts(x.min(0.0));
    p.mul_add(scale, -1.0) + x.max(0.0)
}

#[inline(always)]
fn tanh(x: f32) -> f32 {
    let e = exp_neg(-2.0 * x.abs());
    let t = (1.0 - e) / (1.0 + e);
    t.copysign(x)
}

/// Applies `act` to the first `cols` values of each of `rows` rows, `stride` apart.
pub fn activate(act: Activation, y: &mut [f32], rows: usize, cols: usize, stride: usize) {
    if act == Activation::Identity {
        return;
    }
    for r in 0..rows {
        let row = &mut y[r * stride..r * stride + cols];
        match act {
            Activation::Identity => {}
            Activation::Relu => row.iter_mut().for_each(|v| *v = v.max(0.0)),
            Activation::Elu => row.iter_mut().for_each(|v| *v = elu(*v)),
            Activation::Tanh => row.iter_mut().for_each(|v| *v = tanh(*v)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_exp_is_accurate_over_its_range() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x <= 0.0 {
            let exact = (x as f64).exp();
            let rel = ((exp_neg(x) as f64) - exact).abs() / exact;
            worst = worst.max(rel);
            x += 0.001;
        }
        assert!(worst < 5e-7, "worst relative error {worst}");
        assert_eq!(exp_neg(-200.0), exp_neg(-87.0));
        assert!(exp_neg(-1000.0) > 0.0);
    }

    #[test]
    fn activations_match_their_definitions() {
        for act in [Activation::Relu, Activation::Elu, Activation::Tanh] {
            let mut v: Vec<f32> = (-400..=400).map(|i| i as f32 * 0.05).collect();
            let orig = v.clone();
            let n = v.len();
            activate(act, &mut v, 1, n, n);
            for (a, x) in v.iter().zip(&orig) {
                let want = act.reference(*x);
                assert!(
                    (a - want).abs() <= 2e-6 * (1.0 + want.abs()),
                    "{act:?}({x}) = {a}, want {want}"
                );
            }
        }
    }

    #[test]
    fn only_the_given_columns_change() {
        let mut v = vec![-1.0f32; 8];
        activate(Activation::Relu, &mut v, 2, 3, 4);
        assert_eq!(v, [0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0]);
    }
}
