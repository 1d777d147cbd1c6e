//! `n(o) = (o − mean) / std` with the manifest's statistics: what every network reads.

use gaitd_weights::obs::OBS_DIM as O;
use gaitd_weights::Normalisation;

use crate::model::PlannerError;

#[derive(Clone, Copy)]
pub(crate) struct Normaliser {
    mean: [f32; O],
    inv_std: [f32; O],
}

impl Normaliser {
    pub(crate) fn new(n: &Normalisation) -> Result<Normaliser, PlannerError> {
        if n.obs_mean.len() != O || n.obs_std.len() != O {
            return Err(PlannerError::Weights(format!(
                "normalisation has {} means and {} deviations, the observation has {O}",
                n.obs_mean.len(),
                n.obs_std.len()
            )));
        }
        Ok(Normaliser {
            mean: std::array::from_fn(|j| n.obs_mean[j]),
            inv_std: std::array::from_fn(|j| 1.0 / n.obs_std[j]),
        })
    }

    /// Slot `i` of `n(o)` from its raw value (the same arithmetic as [`Normaliser::apply`]).
    pub(crate) fn slot(&self, i: usize, v: f32) -> f32 {
        (v - self.mean[i]) * self.inv_std[i]
    }

    /// The first `O` values of `out` from those of `o`; a non-finite value stays non-finite.
    pub(crate) fn apply(&self, o: &[f32], out: &mut [f32]) {
        for j in 0..O {
            out[j] = (o[j] - self.mean[j]) * self.inv_std[j];
        }
    }
}
