//! The estimator (the paper's adaptation module): the last `HISTORY` frames → the body's linear
//! velocity, which no sensor measures. Its output fills the frame's `base_lin_vel` slot before
//! the policy, the dynamics and the reward see the frame. The daemon and the training tool run
//! this one implementation, so the estimate the networks were trained on is the one they get
//! (a planner with the estimator in its rollouts sums the same network by frame: equal within
//! 1e-5, `model::tests`).
//!
//! The estimator never reads its own earlier estimates: the `base_lin_vel` columns of its
//! first layer are zeroed when it is packed, exactly as training masks those inputs.

use gaitd_mlp::{Kernel, Mlp, Scratch};
use gaitd_weights::obs::{slot, HISTORY as L, LIN_VEL_DIM, OBS_DIM as O};
use gaitd_weights::{Network, Normalisation};

use crate::model::{pack_layers, PlannerError};
use crate::normalise::Normaliser;

/// Largest speed an estimate may claim (m/s); beyond it is a broken input, not a robot.
pub const MAX_ESTIMATE: f32 = 5.0;

/// The packed estimator and the normalisation it reads frames with (immutable).
#[derive(Clone)]
pub struct Estimator {
    net: std::sync::Arc<Mlp>,
    norm: Normaliser,
}

/// One robot's estimator history, allocated at start-up.
pub struct EstimatorState {
    /// Normalised frames, oldest first, `[L][O]`.
    hist: Box<[f32]>,
    has_history: bool,
    scratch: Scratch,
}

impl Estimator {
    pub fn new(net: &Network, norm: &Normalisation, kernel: Kernel) -> Result<Estimator, PlannerError> {
        if net.inputs() != L * O || net.outputs() != LIN_VEL_DIM {
            return Err(PlannerError::Weights(format!(
                "the estimator takes {} inputs and gives {} (expected {} and {LIN_VEL_DIM})",
                net.inputs(),
                net.outputs(),
                L * O
            )));
        }
        let norm = Normaliser::new(norm)?;
        let mut layers = net.layers.clone();
        let first = &mut layers[0];
        for o in 0..first.outputs {
            for t in 0..L {
                let row = o * first.inputs + t * O;
                first.weight[row + slot::BASE_LIN_VEL.start..row + slot::BASE_LIN_VEL.end].fill(0.0);
            }
        }
        Ok(Estimator {
            net: std::sync::Arc::new(pack_layers("estimator", &layers, kernel)?),
            norm,
        })
    }

    pub fn state(&self) -> EstimatorState {
        EstimatorState {
            hist: vec![0.0; L * O].into_boxed_slice(),
            has_history: false,
            scratch: self.net.scratch(1),
        }
    }

    /// Appends `frame` to the history and writes the estimate into its `base_lin_vel` slot.
    /// Until `L` frames have arrived the oldest repeat the first (as the policy's history
    /// does). A non-finite input value counts as 0; a non-finite estimate is written as 0 and
    /// any other is clamped to ±[`MAX_ESTIMATE`]. Allocates nothing.
    pub fn push(&self, st: &mut EstimatorState, frame: &mut [f32; O]) -> [f32; LIN_VEL_DIM] {
        if st.has_history {
            st.hist.copy_within(O.., 0);
        }
        let newest = &mut st.hist[(L - 1) * O..];
        self.norm.apply(frame, newest);
        for v in newest.iter_mut() {
            if !v.is_finite() {
                *v = 0.0;
            }
        }
        if !st.has_history {
            for t in 0..L - 1 {
                st.hist.copy_within((L - 1) * O.., t * O);
            }
            st.has_history = true;
        }
        let mut v = [0.0; LIN_VEL_DIM];
        if let Ok(out) = self.net.forward(&st.hist, L * O, 1, &mut st.scratch) {
            for (d, &s) in v.iter_mut().zip(out.row(0)) {
                *d = if s.is_finite() {
                    s.clamp(-MAX_ESTIMATE, MAX_ESTIMATE)
                } else {
                    0.0
                };
            }
        }
        frame[slot::BASE_LIN_VEL].copy_from_slice(&v);
        v
    }

    /// Forgets the history (the next frame starts a new one).
    pub fn reset(&self, st: &mut EstimatorState) {
        st.has_history = false;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn estimator() -> Estimator {
        let d = gaitd_weights::random(3, &[16, 8]).unwrap();
        Estimator::new(&d.estimator, &d.manifest.normalisation, Kernel::Glam).unwrap()
    }

    fn reference(d: &gaitd_weights::Dreamer, frames: &[[f32; O]]) -> Vec<f32> {
        let mut x = Vec::with_capacity(L * O);
        for f in frames {
            let mut f = *f;
            f[slot::BASE_LIN_VEL].fill(0.0);
            x.extend_from_slice(&f);
        }
        d.estimator.forward_reference(&x)
    }

    #[test]
    fn the_estimate_is_the_network_of_the_padded_history_without_its_own_slot() {
        let d = gaitd_weights::random(3, &[16, 8]).unwrap();
        let e = estimator();
        let mut st = e.state();
        let frame = |i: usize| -> [f32; O] { std::array::from_fn(|j| ((i * 7 + j) % 11) as f32 * 0.1 - 0.5) };
        let mut seen = Vec::new();
        for i in 0..L + 5 {
            let mut f = frame(i);
            // Whatever the slot held before must not matter.
            f[slot::BASE_LIN_VEL].fill(100.0 * i as f32);
            let v = e.push(&mut st, &mut f);
            assert_eq!(&f[slot::BASE_LIN_VEL], &v);
            seen.push(frame(i));
            let window: Vec<[f32; O]> = (0..L).map(|k| seen[(seen.len() + k).saturating_sub(L)]).collect();
            let want = reference(&d, &window);
            for (a, b) in v.iter().zip(&want) {
                assert!((a - b).abs() < 1e-4, "tick {i}: {v:?} vs {want:?}");
            }
        }
    }

    #[test]
    fn bad_inputs_give_a_finite_bounded_estimate_and_reset_restarts() {
        let e = estimator();
        let mut st = e.state();
        let mut f = [f32::NAN; O];
        let v = e.push(&mut st, &mut f);
        assert!(
            v.iter().all(|x| x.is_finite() && x.abs() <= MAX_ESTIMATE),
            "{v:?}"
        );
        let mut a = [0.3; O];
        let first = e.push(&mut e.state(), &mut a);
        e.reset(&mut st);
        let mut b = [0.3; O];
        assert_eq!(e.push(&mut st, &mut b), first, "a reset history is a fresh one");
    }

    #[test]
    fn a_network_of_the_wrong_shape_is_refused() {
        let d = gaitd_weights::random(3, &[16, 8]).unwrap();
        let e = Estimator::new(&d.value, &d.manifest.normalisation, Kernel::Glam)
            .err()
            .unwrap();
        assert!(e.to_string().contains("estimator takes"), "{e}");
    }
}
