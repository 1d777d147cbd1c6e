//! Plain MLPs as stored: the fast kernels live in gaitd-mlp; `forward_reference` is the
//! slow, obviously right version they are tested against.

use serde::{Deserialize, Serialize};

use crate::manifest::NetworkSpec;
use crate::obs::{ACTION_DIM, HISTORY, LIN_VEL_DIM, OBS_DIM};
use crate::REWARD_TERMS;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Identity,
    Relu,
    Elu,
    Tanh,
}

impl Activation {
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Activation::Identity => x,
            Activation::Relu => {
                if x > 0.0 {
                    x
                } else {
                    0.0
                }
            }
            Activation::Elu => {
                if x > 0.0 {
                    x
                } else {
                    x.exp_m1()
                }
            }
            Activation::Tanh => x.tanh(),
        }
    }

    /// The manifest's name.
    pub fn name(self) -> &'static str {
        match self {
            Activation::Identity => "identity",
            Activation::Relu => "relu",
            Activation::Elu => "elu",
            Activation::Tanh => "tanh",
        }
    }
}

impl core::fmt::Display for Activation {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

/// The five networks of the dreamer; the role fixes a network's input and output sizes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Role {
    Policy,
    Dynamics,
    Reward,
    Value,
    /// The history → body linear velocity (the paper's adaptation module), written into the
    /// frame's `base_lin_vel` slot every tick.
    Estimator,
}

impl Role {
    pub const ALL: [Role; 5] = [
        Role::Policy,
        Role::Dynamics,
        Role::Reward,
        Role::Value,
        Role::Estimator,
    ];

    /// The network's name in the manifest and in tensor names.
    pub fn name(self) -> &'static str {
        match self {
            Role::Policy => "policy",
            Role::Dynamics => "dynamics",
            Role::Reward => "reward",
            Role::Value => "value",
            Role::Estimator => "estimator",
        }
    }

    pub fn from_name(name: &str) -> Option<Role> {
        Role::ALL.into_iter().find(|r| r.name() == name)
    }

    pub fn inputs(self) -> usize {
        match self {
            Role::Policy | Role::Estimator => HISTORY * OBS_DIM,
            Role::Dynamics | Role::Reward => OBS_DIM + ACTION_DIM,
            Role::Value => OBS_DIM,
        }
    }

    pub fn outputs(self) -> usize {
        match self {
            Role::Policy => ACTION_DIM,
            Role::Dynamics => OBS_DIM,
            Role::Estimator => LIN_VEL_DIM,
            // One discounted return per reward term, so the planner weighs them with its own α.
            Role::Reward | Role::Value => REWARD_TERMS.len(),
        }
    }
}

/// One dense layer: `y = activation(W x + b)`.
#[derive(Clone, Debug, PartialEq)]
pub struct Layer {
    pub inputs: usize,
    pub outputs: usize,
    pub activation: Activation,
    /// `[outputs][inputs]`, row-major (PyTorch's layout).
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Network {
    /// The role's name: policy, dynamics, reward, value or estimator.
    pub name: String,
    pub layers: Vec<Layer>,
}

impl Network {
    pub fn inputs(&self) -> usize {
        self.layers.first().map_or(0, |l| l.inputs)
    }

    pub fn outputs(&self) -> usize {
        self.layers.last().map_or(0, |l| l.outputs)
    }

    /// Weights and biases, all layers.
    pub fn parameters(&self) -> usize {
        self.layers.iter().map(|l| l.weight.len() + l.bias.len()).sum()
    }

    /// Layer sizes and activations, as the manifest records them.
    pub fn spec(&self) -> NetworkSpec {
        let mut sizes = vec![self.inputs()];
        sizes.extend(self.layers.iter().map(|l| l.outputs));
        NetworkSpec {
            sizes,
            activations: self.layers.iter().map(|l| l.activation).collect(),
        }
    }

    /// One input through every layer with f64 accumulation. Slow; for tests and tools.
    /// Panics if `x.len() != self.inputs()`.
    pub fn forward_reference(&self, x: &[f32]) -> Vec<f32> {
        assert_eq!(x.len(), self.inputs(), "network {}: input length", self.name);
        let mut cur = x.to_vec();
        for l in &self.layers {
            cur = (0..l.outputs)
                .map(|o| {
                    let row = &l.weight[o * l.inputs..(o + 1) * l.inputs];
                    let acc = row
                        .iter()
                        .zip(&cur)
                        .fold(l.bias[o] as f64, |acc, (&w, &v)| acc + w as f64 * v as f64);
                    l.activation.apply(acc as f32)
                })
                .collect();
        }
        cur
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn activations() {
        assert_eq!(Activation::Identity.apply(-2.0), -2.0);
        assert_eq!(Activation::Relu.apply(-2.0), 0.0);
        assert_eq!(Activation::Relu.apply(2.0), 2.0);
        assert_eq!(Activation::Elu.apply(2.0), 2.0);
        assert!((Activation::Elu.apply(-1.0) - ((-1.0f32).exp() - 1.0)).abs() < 1e-7);
        assert!((Activation::Tanh.apply(0.5) - 0.5f32.tanh()).abs() < 1e-7);
    }

    #[test]
    fn forward_of_a_small_network() {
        let net = Network {
            name: "value".into(),
            layers: vec![
                Layer {
                    inputs: 2,
                    outputs: 2,
                    activation: Activation::Relu,
                    weight: vec![1.0, 2.0, -1.0, -1.0],
                    bias: vec![0.5, 0.0],
                },
                Layer {
                    inputs: 2,
                    outputs: 1,
                    activation: Activation::Identity,
                    weight: vec![2.0, 3.0],
                    bias: vec![-1.0],
                },
            ],
        };
        // Hidden: relu(1 + 4 + 0.5) = 5.5, relu(−3) = 0; out: 11 − 1 = 10.
        assert_eq!(net.forward_reference(&[1.0, 2.0]), vec![10.0]);
        assert_eq!(net.parameters(), 9);
        assert_eq!(net.spec().sizes, vec![2, 2, 1]);
    }

    #[test]
    fn role_sizes() {
        assert_eq!(Role::Policy.inputs(), 2190);
        assert_eq!(Role::Estimator.inputs(), 2190);
        assert_eq!(Role::Estimator.outputs(), 3);
        assert_eq!(Role::Dynamics.inputs(), 85);
        assert_eq!(Role::Reward.outputs(), 4);
        assert_eq!(Role::Value.outputs(), 4);
        assert_eq!(Role::from_name("reward"), Some(Role::Reward));
        assert_eq!(Role::from_name("critic"), None);
    }
}
