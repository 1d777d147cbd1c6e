//! A dynamics or reward network whose first layer is factored for a rollout's first step.
//!
//! Every candidate starts from the same observation, so at step 0 its input `(n(o), a)` differs
//! from the others only in the slots the candidate chooses: the gait, the clock it drives and
//! the action (23 of 85 values). The first layer's product with the shared part is computed
//! once per plan ([`Factored::shared_part`]) and enters each row as its bias, so step 0
//! multiplies 23 inputs per row instead of 85. Exact by linearity (up to the order of the
//! sums' rounding, the same for every row, thread and kernel).

use gaitd_mlp::{Kernel, Mlp, MlpError, Output, Scratch};
use gaitd_weights::obs::{slot, ACTION_DIM as A, OBS_DIM as O};
use gaitd_weights::Layer;

use crate::model::{pack_layers, PlannerError};

/// The inputs a step-0 row chooses: the normalised gait and clock slots, then the action
/// (`VARYING_LEN` of them).
pub(crate) const VARYING: [usize; VARYING_LEN] = varying();
pub const VARYING_LEN: usize =
    slot::GAIT.end - slot::GAIT.start + slot::CLOCK_COS.end - slot::CLOCK_SIN.start + A;

const fn varying() -> [usize; VARYING_LEN] {
    let mut v = [0; VARYING_LEN];
    let mut n = 0;
    let mut i = slot::GAIT.start;
    while i < slot::GAIT.end {
        v[n] = i;
        (n, i) = (n + 1, i + 1);
    }
    // The clock's sines and cosines are adjacent.
    i = slot::CLOCK_SIN.start;
    while i < slot::CLOCK_COS.end {
        v[n] = i;
        (n, i) = (n + 1, i + 1);
    }
    i = O;
    while i < O + A {
        v[n] = i;
        (n, i) = (n + 1, i + 1);
    }
    v
}

pub(crate) struct Factored {
    /// The first layer as given (steps after the first).
    first: Mlp,
    /// The first layer's columns of the varying inputs, no bias (step 0; the bias is the
    /// shared part).
    varying: Mlp,
    /// The first layer without its activation: the shared part's product and bias.
    linear: Mlp,
    /// The layers after the first, if any.
    rest: Option<Mlp>,
    hidden: usize,
}

/// A lane's buffers for one factored network.
pub(crate) struct FactoredScratch {
    first: Scratch,
    rest: Option<Scratch>,
}

impl Factored {
    pub fn new(name: &'static str, layers: &[Layer], kernel: Kernel) -> Result<Factored, PlannerError> {
        let Some(l0) = layers.first() else {
            return Err(PlannerError::Weights(format!("the {name} network has no layers")));
        };
        if l0.inputs != O + A || l0.weight.len() != l0.inputs * l0.outputs {
            return Err(PlannerError::Weights(format!(
                "the {name} network's first layer takes {} inputs (expected {})",
                l0.inputs,
                O + A
            )));
        }
        let mut varying = Layer {
            inputs: VARYING_LEN,
            weight: Vec::with_capacity(l0.outputs * VARYING_LEN),
            bias: vec![0.0; l0.outputs],
            ..l0.clone()
        };
        for o in 0..l0.outputs {
            for &i in &VARYING {
                varying.weight.push(l0.weight[o * l0.inputs + i]);
            }
        }
        let linear = Layer {
            activation: gaitd_weights::Activation::Identity,
            ..l0.clone()
        };
        Ok(Factored {
            first: pack_layers(name, std::slice::from_ref(l0), kernel)?,
            varying: pack_layers(name, &[varying], kernel)?,
            linear: pack_layers(name, &[linear], kernel)?,
            rest: match layers.len() {
                1 => None,
                _ => Some(pack_layers(name, &layers[1..], kernel)?),
            },
            hidden: l0.outputs,
        })
    }

    /// Outputs of the first layer.
    pub fn hidden(&self) -> usize {
        self.hidden
    }

    /// Multiply-adds per row of a full (not factored) step.
    pub fn macs_per_row(&self) -> usize {
        self.first.macs_per_row() + self.rest.as_ref().map_or(0, |r| r.macs_per_row())
    }

    pub fn scratch(&self, rows: usize) -> FactoredScratch {
        FactoredScratch {
            first: self.first.scratch(rows),
            rest: self.rest.as_ref().map(|r| r.scratch(rows)),
        }
    }

    /// The first layer's pre-activation for `shared` (an input row whose varying slots are 0),
    /// into `out` (`hidden` values).
    pub fn shared_part(
        &self,
        shared: &[f32],
        out: &mut [f32],
        s: &mut FactoredScratch,
    ) -> Result<(), MlpError> {
        let z = self.linear.forward(shared, O + A, 1, &mut s.first)?;
        out.copy_from_slice(z.row(0));
        Ok(())
    }

    /// Step 0: rows of the varying inputs (`VARYING_LEN` apart) on top of `shared_part`.
    pub fn forward_step0<'s>(
        &self,
        x: &[f32],
        rows: usize,
        shared_part: &[f32],
        s: &'s mut FactoredScratch,
    ) -> Result<Output<'s>, MlpError> {
        let h = self
            .varying
            .forward_with_bias(x, VARYING_LEN, rows, shared_part, &mut s.first)?;
        match (&self.rest, &mut s.rest) {
            (Some(rest), Some(sr)) => rest.forward(h.data, h.stride, rows, sr),
            _ => Ok(h),
        }
    }

    /// Any step: whole input rows (`O + A` apart).
    pub fn forward<'s>(
        &self,
        x: &[f32],
        rows: usize,
        s: &'s mut FactoredScratch,
    ) -> Result<Output<'s>, MlpError> {
        let h = self.first.forward(x, O + A, rows, &mut s.first)?;
        match (&self.rest, &mut s.rest) {
            (Some(rest), Some(sr)) => rest.forward(h.data, h.stride, rows, sr),
            _ => Ok(h),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_varying_inputs_are_the_gait_the_clock_and_the_action() {
        assert_eq!(VARYING_LEN, 3 + 8 + A);
        assert_eq!(
            &VARYING[..3],
            &[slot::GAIT.start, slot::GAIT.start + 1, slot::GAIT.start + 2]
        );
        assert_eq!(VARYING[3], slot::CLOCK_SIN.start);
        assert_eq!(VARYING[10], slot::CLOCK_COS.end - 1);
        assert_eq!(VARYING[11], O);
        assert_eq!(*VARYING.last().unwrap(), O + A - 1);
        assert_eq!(slot::CLOCK_SIN.end, slot::CLOCK_COS.start);
    }

    #[test]
    fn step_zero_on_the_shared_part_equals_the_whole_first_layer() {
        let d = gaitd_weights::random(9, &[64, 32]).unwrap();
        let f = Factored::new("dynamics", &d.dynamics.layers, Kernel::best()).unwrap();
        let mut s = f.scratch(5);
        let shared: Vec<f32> = (0..O + A).map(|i| ((i * 7) % 11) as f32 * 0.1 - 0.5).collect();
        let mut base = shared.clone();
        for &i in &VARYING {
            base[i] = 0.0;
        }
        let mut z = vec![0.0; f.hidden()];
        f.shared_part(&base, &mut z, &mut s).unwrap();
        // Five rows: the shared input with their own varying values.
        let mut full = Vec::new();
        let mut var = Vec::new();
        for r in 0..5 {
            let mut row = shared.clone();
            for (j, &i) in VARYING.iter().enumerate() {
                row[i] = (r * 3 + j) as f32 * 0.05 - 0.4;
                var.push(row[i]);
            }
            full.extend(row);
        }
        let want: Vec<Vec<f32>> = {
            let mut s2 = f.scratch(5);
            let o = f.forward(&full, 5, &mut s2).unwrap();
            (0..5).map(|r| o.row(r).to_vec()).collect()
        };
        let got = f.forward_step0(&var, 5, &z, &mut s).unwrap();
        for (r, w) in want.iter().enumerate() {
            for (a, b) in got.row(r).iter().zip(w) {
                assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "row {r}: {a} vs {b}");
            }
        }
    }
}
