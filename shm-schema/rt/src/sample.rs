//! The one uniform sampler of the workspace's seeded generators, so that every random draw
//! (initial poses, random weights, gait vectors, fuzz inputs) maps a generator's 64 bits to a
//! float the same way.

/// A uniform sample in [0, 1) from the top 53 bits of `bits` (one `next_u64` of a generator):
/// every multiple of 2⁻⁵³ in [0, 1) is equally likely, and the result is exact (53 bits fit an
/// `f64` mantissa and the scaling is by a power of two).
#[inline]
pub fn unit_f64(bits: u64) -> f64 {
    (bits >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn covers_zero_to_just_below_one() {
        assert_eq!(unit_f64(0), 0.0);
        assert_eq!(unit_f64(u64::MAX), 1.0 - f64::EPSILON / 2.0);
        assert!(unit_f64(u64::MAX) < 1.0);
        assert_eq!(unit_f64(1 << 63), 0.5);
        // Only the top 53 bits count.
        assert_eq!(unit_f64(0x7ff), 0.0);
        assert_eq!(unit_f64(1 << 11), 1.0 / (1u64 << 53) as f64);
    }

    /// The same bits as the formulas it replaced: the reciprocal product and the quotient.
    #[test]
    fn matches_the_inline_formulas_bit_for_bit() {
        let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
        for _ in 0..100_000 {
            // splitmix64 steps: a spread of bit patterns.
            x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = x;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^= z >> 31;
            let u = unit_f64(z);
            assert_eq!(
                u.to_bits(),
                ((z >> 11) as f64 * (1.0 / (1u64 << 53) as f64)).to_bits()
            );
            assert_eq!(u.to_bits(), ((z >> 11) as f64 / (1u64 << 53) as f64).to_bits());
            assert!((0.0..1.0).contains(&u));
        }
    }
}
