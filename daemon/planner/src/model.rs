//! The planner: an immutable [`Model`] (networks packed for one kernel, normalisation,
//! config) and a [`Workspace`] holding every buffer one plan touches, allocated by
//! [`Model::workspace`] at start-up. [`Model::plan`] is Algorithm 1 (see the crate README)
//! and allocates nothing.

use std::ops::Range;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use gaitd_mlp::{Activation as MlpActivation, Kernel, LayerSpec, Mlp, MlpError, Scratch};
use gaitd_weights::obs::{self, slot, ACTION_DIM as A, GAIT_DIM as G, HISTORY as L, OBS_DIM as O};
use gaitd_weights::{Activation, Dreamer, Network};
use rand_core::{RngCore, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::config::{
    Budget, ConfigError, InitMean, Momentum, OutputMode, PlannerConfig, RolloutVelocity, MAX_HORIZON,
};
use crate::estimator::{Estimator, EstimatorState, MAX_ESTIMATE};
use crate::factored::{Factored, FactoredScratch, VARYING, VARYING_LEN};
use crate::normalise::Normaliser;
use crate::pool::Pool;

/// Values sampled per step: the joint action and the gait vector.
pub const D: usize = A + G;
/// Dynamics and reward input: the normalised observation and the action.
const IN: usize = O + A;
/// Reward terms: the reward net's outputs and the value net's, one return per term.
const R: usize = gaitd_weights::REWARD_TERMS.len();

#[derive(Debug, thiserror::Error)]
pub enum PlannerError {
    #[error("planner kernel '{0}' is not available on this CPU")]
    KernelUnavailable(String),
    #[error("{network} network: {source}")]
    Network { network: &'static str, source: MlpError },
    #[error("weights: {0}")]
    Weights(String),
    #[error(
        "the weights' value network was trained with gamma {weights} (reward.gamma in their manifest) \
         but planner.gamma is {config}: the terminal value means a return discounted by its own gamma, \
         so set planner.gamma = {weights} or use weights trained with {config}"
    )]
    Gamma { weights: f32, config: f32 },
}

/// Largest difference between the weights' γ and the planner's that still counts as the same.
pub const GAMMA_TOLERANCE: f32 = 1e-6;

/// Why a tick's action is the warm-start action instead of the plan's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fallback {
    None,
    /// The next iteration would have finished after the deadline.
    Deadline,
    /// Every candidate's return was non-finite (bad weights).
    InvalidReturns,
    /// The observation had a non-finite value (the daemon's observation builder prevents it).
    InvalidInput,
}

impl Fallback {
    /// The telemetry code (`Telemetry::plan_fallback`): 0 none, 1 deadline, 2 invalid
    /// returns, 3 invalid input.
    pub const fn code(self) -> u32 {
        match self {
            Fallback::None => 0,
            Fallback::Deadline => 1,
            Fallback::InvalidReturns => 2,
            Fallback::InvalidInput => 3,
        }
    }
}

/// Where one plan's time went.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PlanTimings {
    pub warm_start_ns: u64,
    pub rollout_ns: u64,
    pub refit_ns: u64,
    pub total_ns: u64,
}

#[derive(Debug, Clone, Copy)]
pub struct PlanOutput {
    /// The action to send, in the weights' action space, clipped.
    pub action: [f32; A],
    /// The gait to command next (θ1, θ2, θ3), wrapped to [0, 1).
    pub gait: [f32; G],
    pub iterations: u32,
    pub fallback: Fallback,
    /// Best candidate return of the last iteration, and the elites' weighted mean.
    pub best_return: f32,
    pub elite_return: f32,
    pub timings: PlanTimings,
    /// Deadline minus the plan's end, ns (negative: it overran); 0 without a deadline.
    pub slack_ns: i64,
}

/// What one tick gives the planner.
#[derive(Debug, Clone, Copy)]
pub struct PlanInput<'a> {
    /// The current raw observation (already pushed into the workspace history).
    pub obs: &'a [f32; O],
    /// The gait clock's global phase in [0, 1).
    pub clock_phase: f32,
    /// The gait commanded last tick.
    pub gait_prev: [f32; G],
    /// CLOCK_MONOTONIC deadline for the plan, or 0 for none (lockstep, benchmarks).
    pub deadline_ns: u64,
}

impl<'a> PlanInput<'a> {
    /// A plan without a deadline (lockstep, warm-up, benchmarks).
    pub fn untimed(obs: &'a [f32; O], clock_phase: f32, gait_prev: [f32; G]) -> Self {
        PlanInput {
            obs,
            clock_phase,
            gait_prev,
            deadline_ns: 0,
        }
    }
}

/// The packed networks: shared by models that differ only in their budget.
struct Networks {
    /// The cloned policy's first layer factored by frame: a history is 30 frames, and W₁·x is the
    /// sum of one product per frame. `policy_frames` gives all 30 per-frame products of one
    /// new frame (computed once, when the frame arrives); `policy_tails[k − 1]` applies the
    /// last k frame blocks to a copy's k predicted frames at warm-start step k; the products
    /// of the real frames are summed from the ring. Exact by linearity, and each tick streams
    /// the 2190-input layer once instead of once per step.
    policy_frames: Mlp,
    policy_tails: Vec<Mlp>,
    /// The policy after its first layer.
    policy_head: Mlp,
    /// Both factored for the rollouts' first step ([`Factored`]).
    dynamics: Factored,
    reward: Factored,
    value: Mlp,
    /// The estimator on rolled-out frames, its first layer factored by frame as the policy's
    /// (its `base_lin_vel` columns zeroed): `est_frames` gives a real frame's products with
    /// every frame block, `est_tails[k − 1]` (with the first layer's activation; the real
    /// frames' sum enters as its bias) the last k blocks on a row's k predicted frames, for
    /// k = 1..=H (H: the terminal frame). Empty when the dynamics predicts the slot.
    est_frames: Option<Mlp>,
    est_tails: Vec<Mlp>,
    est_head: Option<Mlp>,
}

#[derive(Clone)]
pub struct Model {
    cfg: PlannerConfig,
    /// Fills each frame's estimated velocity before the frame enters the history.
    estimator: Estimator,
    kernel: Kernel,
    nets: Arc<Networks>,
    policy_b1: Vec<f32>,
    policy_act1: MlpActivation,
    hidden1: usize,
    /// The estimator's first-layer bias and width (rollout estimates).
    est_b1: Vec<f32>,
    est_act1: MlpActivation,
    est_hidden: usize,
    /// Inputs of the dynamics' last layer (for the plain algorithm's count of work).
    dynamics_last_inputs: usize,
    /// Rows of a rollout chunk between two deadline checks.
    chunk_rows: usize,
    norm: Normaliser,
    action_clip: f32,
    dt: f32,
    /// γ^k for k = 0..=H.
    discount: heapless::Vec<f32, { MAX_HORIZON + 1 }>,
}

/// Everything one plan writes, sized once for the model's config.
pub struct Workspace {
    rng: Xoshiro256PlusPlus,
    est: EstimatorState,
    /// Candidate trajectories `[C][H][D]`: the `M` samples, then the `Mπ` policy copies.
    xs: Box<[f32]>,
    returns: Box<[f32]>,
    order: Box<[u32]>,
    /// Elite weights exp(T·(R − R_max)).
    weights: Box<[f32]>,
    /// One per planner thread: lane 0 is the calling thread's (it also rolls out the warm
    /// start), lane `i` worker `i`'s.
    lanes: Box<[Lane]>,
    pool: Pool,
    /// This plan's shared part of the dynamics' and the reward's first layers at step 0.
    z0_dynamics: Box<[f32]>,
    z0_reward: Box<[f32]>,
    /// Per-frame first-layer products of the last `L` frames, a ring `[L][L · hidden]`;
    /// `z_oldest` is the slot of the oldest frame. `ezring` is the same for the estimator
    /// (rollout estimates only), and `est_shared[k − 1]` the real frames' part of its first
    /// layer at rollout step k, bias included, `[H][hidden]`.
    zring: Box<[f32]>,
    z_oldest: usize,
    ezring: Box<[f32]>,
    est_shared: Box<[f32]>,
    s_est_frames: Option<Scratch>,
    /// The tick's estimate: its first layer's sum, and the layers after it.
    est_pre: Box<[f32]>,
    s_est_head: Option<Scratch>,
    s_frames: Scratch,
    s_tails: Vec<Scratch>,
    s_head: Scratch,
    /// First hidden layer of the copies `[Mπ][hidden]`, and its shared part.
    h1: Box<[f32]>,
    pre: Box<[f32]>,
    /// The head's actions `[Mπ][A]`.
    pol_out: Box<[f32]>,
    mu: [[f32; D]; MAX_HORIZON],
    sigma: [[f32; D]; MAX_HORIZON],
    prev_mu: [[f32; D]; MAX_HORIZON],
    have_prev: bool,
    /// Copy 0's (noise-free) policy actions: the actor-divergence reference.
    cloned: [[f32; A]; MAX_HORIZON],
    /// The current observation, normalised (the real frames enter the policy only through
    /// their products in `zring`).
    frame: [f32; O],
    /// Whether any observation has arrived since the start or the last reset.
    has_history: bool,
    /// What the pieces of a plan cost, for the deadline checks.
    costs: Costs,
    clock: fn() -> u64,
}

/// One thread's rollout buffers, for the block of samples it works on, and its own cost
/// estimates.
struct Lane {
    /// Raw predicted observations `[rows][O]`.
    obs: Box<[f32]>,
    /// Dynamics and reward input `[rows][IN]`.
    inp: Box<[f32]>,
    /// Value input `[rows][O]`.
    vin: Box<[f32]>,
    /// Step 0's varying inputs `[rows][VARYING_LEN]`.
    var: Box<[f32]>,
    /// Each row's rolled-out frames ô_1..ô_H as the networks read them (grounded, normalised,
    /// the velocity slot filled), `[rows][H][O]`: the estimator's and, for the policy copies
    /// (lane 0's first rows), the policy's predicted history.
    hist: Box<[f32]>,
    s_dynamics: FactoredScratch,
    s_reward: FactoredScratch,
    s_value: Scratch,
    /// One scratch for every estimator tail: made for the widest, it fits the narrower ones.
    s_est_tail: Option<Scratch>,
    s_est_head: Option<Scratch>,
    sample_row_ns: f64,
    rollout_row_ns: f64,
    value_row_ns: f64,
    /// Whether its last rollout finished before the deadline.
    finished: bool,
}

/// What every lane reads during a rollout.
#[derive(Clone, Copy)]
struct Shared<'a> {
    input: &'a PlanInput<'a>,
    cloned: &'a [[f32; A]; MAX_HORIZON],
    mu: &'a [[f32; D]; MAX_HORIZON],
    sigma: &'a [[f32; D]; MAX_HORIZON],
    /// This iteration's draw, which seeds every candidate's noise stream.
    seed: u64,
    z0_dynamics: &'a [f32],
    z0_reward: &'a [f32],
    est_shared: &'a [f32],
    deadline: u64,
    clock: fn() -> u64,
}

/// A workspace split into what every planner thread reads ([`Shared`]) and the buffers the
/// threads write, each a disjoint borrow.
struct Parts<'a> {
    shared: Shared<'a>,
    lanes: &'a mut [Lane],
    xs: &'a mut [f32],
    returns: &'a mut [f32],
    pool: &'a Pool,
}

impl Workspace {
    fn parts<'a>(&'a mut self, input: &'a PlanInput<'a>, seed: u64, deadline: u64) -> Parts<'a> {
        Parts {
            shared: Shared {
                input,
                cloned: &self.cloned,
                mu: &self.mu,
                sigma: &self.sigma,
                seed,
                z0_dynamics: &self.z0_dynamics,
                z0_reward: &self.z0_reward,
                est_shared: &self.est_shared,
                deadline,
                clock: self.clock,
            },
            lanes: &mut self.lanes,
            xs: &mut self.xs,
            returns: &mut self.returns,
            pool: &self.pool,
        }
    }
}

/// A pointer each thread offsets to its own lane or rows only.
struct Disjoint<T>(*mut T);

// SAFETY: the pointer is only offset to elements that one thread alone touches.
unsafe impl<T> Sync for Disjoint<T> {}

impl<T> Disjoint<T> {
    fn get(&self) -> *mut T {
        self.0
    }
}

/// Running estimates of what each piece of a plan costs (ns): one warm-start step (the
/// policy copies and their dynamics), and per row: sampling a trajectory, one rollout step
/// (dynamics and reward), the terminal value. Calibration measures them; every plan keeps
/// them current.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Costs {
    pub warm_step_ns: f64,
    pub sample_row_ns: f64,
    pub rollout_row_ns: f64,
    pub value_row_ns: f64,
}

/// A running mean of one piece's cost.
fn record(mean: &mut f64, ns: f64) {
    *mean = if *mean == 0.0 {
        ns
    } else {
        // One stall inside a piece (a pre-emption, the machine stopping) moves the mean by
        // 5 % at most, so it does not make the following ticks fall back.
        0.95 * *mean + 0.05 * ns.min(2.0 * *mean)
    };
}

/// Whether `units` of a piece costing `mean` each, started at `now_ns`, would not fit before
/// `deadline_ns` with `safety` times its estimate (0: no deadline). A piece it refuses is not
/// measured, so the refusal lowers the estimate a little: an inflated one recovers.
fn would_miss(safety: f32, mean: &mut f64, units: usize, now_ns: u64, deadline_ns: u64) -> bool {
    let miss = deadline_ns > 0 && now_ns as f64 + safety as f64 * *mean * units as f64 > deadline_ns as f64;
    if miss {
        *mean *= 0.99;
    }
    miss
}

/// How many of up to `max_rows` rows, costing `mean` each, started at `now_ns`, fit before
/// `deadline_ns` with `safety` times their estimate (all of them without a deadline or an
/// estimate); 0 refuses, as [`would_miss`] does. When the whole chunk does not fit it is cut
/// to the whole row tiles (`tile` rows: a part of a tile costs the kernel as much as a whole
/// one) that do, each with its reserve: a slowed piece still ends in time, and a tight machine still
/// finishes its plan instead of giving it up at its largest piece.
fn rows_that_fit(
    safety: f32,
    mean: &mut f64,
    max_rows: usize,
    tile: usize,
    now_ns: u64,
    deadline_ns: u64,
) -> usize {
    if deadline_ns == 0 {
        return max_rows;
    }
    let left = deadline_ns as f64 - now_ns as f64;
    let per_row = safety as f64 * *mean;
    let n = if left < 0.0 {
        0
    } else if per_row * max_rows as f64 <= left {
        max_rows
    } else {
        let tile = tile.max(1);
        ((left / (per_row * tile as f64)).floor() as usize * tile).min(max_rows)
    };
    if n == 0 {
        *mean *= 0.99;
    }
    n
}

impl Workspace {
    /// The current cost estimates.
    pub fn costs(&self) -> Costs {
        Costs {
            sample_row_ns: self.lanes[0].sample_row_ns,
            rollout_row_ns: self.lanes[0].rollout_row_ns,
            value_row_ns: self.lanes[0].value_row_ns,
            ..self.costs
        }
    }

    /// Planner threads (the caller and its workers).
    pub fn threads(&self) -> usize {
        self.pool.threads()
    }

    /// Starts the deadline checks from measured costs (calibration, warm-up) instead of the
    /// first plans' (cold caches, page faults).
    pub fn seed_costs(&mut self, c: Costs) {
        self.costs = c;
        for l in self.lanes.iter_mut() {
            (l.sample_row_ns, l.rollout_row_ns, l.value_row_ns) =
                (c.sample_row_ns, c.rollout_row_ns, c.value_row_ns);
        }
    }

    /// Replaces the clock of the deadline checks and timings (tests drive it by hand).
    pub fn set_clock(&mut self, clock: fn() -> u64) {
        self.clock = clock;
    }

    /// The distribution the last plan left (μ, σ, the next tick's warm start, whether it is
    /// used), for the fingerprint.
    #[cfg(test)]
    pub(crate) fn distribution(&self) -> (&Steps, &Steps, &Steps, bool) {
        (&self.mu, &self.sigma, &self.prev_mu, self.have_prev)
    }
}

/// One value per step and sampled dimension.
#[cfg(test)]
type Steps = [[f32; D]; MAX_HORIZON];

/// A step's action (as sampled) and its gait wrapped to [0, 1).
fn split_step(x: &[f32; D]) -> ([f32; A], [f32; G]) {
    let mut action = [0.0; A];
    action.copy_from_slice(&x[..A]);
    let mut gait = [0.0; G];
    for (g, v) in gait.iter_mut().zip(&x[A..]) {
        *g = obs::wrap01(*v);
    }
    (action, gait)
}

/// `to[k] = from[k + 1]` for the first `h` steps, the last repeated: the next tick's warm start.
fn shift(from: &[[f32; D]; MAX_HORIZON], to: &mut [[f32; D]; MAX_HORIZON], h: usize) {
    for k in 0..h {
        to[k] = from[(k + 1).min(h - 1)];
    }
}

/// Deadline minus `end_ns` (0 without a deadline).
fn slack(deadline_ns: u64, end_ns: u64) -> i64 {
    if deadline_ns == 0 {
        0
    } else {
        (deadline_ns as i128 - end_ns as i128).clamp(i64::MIN as i128, i64::MAX as i128) as i64
    }
}

impl PlanOutput {
    /// `action` before any iteration: no returns yet, only the given timings.
    fn before_iterations(
        action: [f32; A],
        gait: [f32; G],
        fallback: Fallback,
        timings: PlanTimings,
    ) -> PlanOutput {
        PlanOutput {
            action,
            gait,
            iterations: 0,
            fallback,
            best_return: f32::NAN,
            elite_return: f32::NAN,
            timings,
            slack_ns: 0,
        }
    }

    /// A tick that sends `action` without planning (see [`Fallback`]).
    fn unplanned(
        action: [f32; A],
        gait: [f32; G],
        fallback: Fallback,
        t0: u64,
        now: u64,
        deadline_ns: u64,
    ) -> PlanOutput {
        let timings = PlanTimings {
            total_ns: now.saturating_sub(t0),
            ..PlanTimings::default()
        };
        PlanOutput {
            slack_ns: slack(deadline_ns, now),
            ..PlanOutput::before_iterations(action, gait, fallback, timings)
        }
    }
}

fn activation(a: Activation) -> MlpActivation {
    match a {
        Activation::Identity => MlpActivation::Identity,
        Activation::Relu => MlpActivation::Relu,
        Activation::Elu => MlpActivation::Elu,
        Activation::Tanh => MlpActivation::Tanh,
    }
}

pub(crate) fn pack_layers(
    name: &'static str,
    layers: &[gaitd_weights::Layer],
    kernel: Kernel,
) -> Result<Mlp, PlannerError> {
    let specs: Vec<LayerSpec> = layers
        .iter()
        .map(|l| LayerSpec {
            inputs: l.inputs,
            outputs: l.outputs,
            activation: activation(l.activation),
            weight: &l.weight,
            bias: &l.bias,
        })
        .collect();
    Mlp::new(&specs, kernel).map_err(|source| PlannerError::Network {
        network: name,
        source,
    })
}

fn pack(name: &'static str, net: &Network, kernel: Kernel) -> Result<Mlp, PlannerError> {
    pack_layers(name, &net.layers, kernel)
}

/// The dynamics network with its last layer cut to the rows of `slot::PREDICTED`, in that
/// order: the planner grounds every other slot, so the other outputs would be computed only
/// to be overwritten (the trainer exports them as exact zeros).
fn predicted_dynamics(net: &Network) -> Result<Vec<gaitd_weights::Layer>, PlannerError> {
    let mut layers = net.layers.clone();
    let last = layers
        .last_mut()
        .ok_or_else(|| PlannerError::Weights("the dynamics network has no layers".into()))?;
    if last.outputs != O || last.weight.len() != O * last.inputs || last.bias.len() != O {
        return Err(PlannerError::Weights(format!(
            "the dynamics network's last layer gives {} outputs (expected {O}) with {} weights and {} biases",
            last.outputs,
            last.weight.len(),
            last.bias.len()
        )));
    }
    let k = last.inputs;
    let (mut weight, mut bias) = (Vec::new(), Vec::new());
    for o in slot::PREDICTED.into_iter().flatten() {
        weight.extend_from_slice(&last.weight[o * k..(o + 1) * k]);
        bias.push(last.bias[o]);
    }
    (last.outputs, last.weight, last.bias) = (slot::PREDICTED_LEN, weight, bias);
    Ok(layers)
}

/// Rows of a rollout chunk: `configured`, or (0) the multiple of the kernel's row tile
/// nearest 48 rows (about 0.1 ms of dynamics and reward on one core of this project's
/// machines), so every tile stays full and a check comes every tenth of a millisecond.
fn chunk_rows(configured: usize, kernel: Kernel) -> usize {
    if configured > 0 {
        return configured;
    }
    let tile = kernel.row_tile();
    tile * ((48 + tile / 2) / tile).max(1)
}

/// One layer without a bias from a weight matrix.
fn linear(
    name: &'static str,
    inputs: usize,
    outputs: usize,
    weight: &[f32],
    activation: MlpActivation,
    kernel: Kernel,
) -> Result<Mlp, PlannerError> {
    let bias = vec![0.0; outputs];
    let spec = LayerSpec {
        inputs,
        outputs,
        activation,
        weight,
        bias: &bias,
    };
    Mlp::new(&[spec], kernel).map_err(|source| PlannerError::Network {
        network: name,
        source,
    })
}

/// The weights' normaliser, after refusing weights the planner cannot use with `cfg`: a
/// value trained with another γ, reward or value nets without one output per reward term,
/// bad normalisation statistics, a policy that does not read the history.
fn check_weights(dreamer: &Dreamer, cfg: &PlannerConfig) -> Result<Normaliser, PlannerError> {
    let reward = &dreamer.manifest.reward;
    // Written so that a NaN γ is refused too.
    let same_gamma = (reward.gamma - cfg.gamma).abs() <= GAMMA_TOLERANCE;
    if !same_gamma {
        return Err(PlannerError::Gamma {
            weights: reward.gamma,
            config: cfg.gamma,
        });
    }
    if dreamer.reward.outputs() != R || dreamer.value.outputs() != R {
        return Err(PlannerError::Weights(format!(
            "the reward and value nets need one output per reward term ({R}), they have {} and {}",
            dreamer.reward.outputs(),
            dreamer.value.outputs()
        )));
    }
    let norm = Normaliser::new(&dreamer.manifest.normalisation)?;
    let first = &dreamer.policy.layers[0];
    if first.inputs != L * O || dreamer.policy.layers.len() < 2 {
        return Err(PlannerError::Weights(format!(
            "the policy's first layer takes {} inputs (expected {}) and it has {} layers (at least 2)",
            first.inputs,
            L * O,
            dreamer.policy.layers.len()
        )));
    }
    Ok(norm)
}

/// Writes `frame`'s products with every frame block (`net`) into ring slot `slot` (every slot
/// when `first`: until `L` frames have arrived the oldest repeat the first); zeros if the
/// product fails (sizes are fixed at start-up, so it does not).
fn push_products(net: &Mlp, frame: &[f32], ring: &mut [f32], s: &mut Scratch, slot: usize, first: bool) {
    let zlen = ring.len() / L;
    match net.forward(frame, O, 1, s) {
        Ok(z) => ring[slot * zlen..(slot + 1) * zlen].copy_from_slice(z.row(0)),
        Err(_) => ring[slot * zlen..(slot + 1) * zlen].fill(0.0),
    }
    if first {
        for t in 1..L {
            ring.copy_within(0..zlen, t * zlen);
        }
    }
}

/// A history network's first layer factored by frame ([`Networks::policy_frames`] and
/// [`Networks::policy_tails`]): the per-frame products of one frame, and the last k frame
/// blocks for k = 1..=`tails`, the tails with `tail_activation` (and no bias).
fn factor_by_frame(
    name: &'static str,
    first: &gaitd_weights::Layer,
    tails: usize,
    tail_activation: MlpActivation,
    kernel: Kernel,
) -> Result<(Mlp, Vec<Mlp>), PlannerError> {
    let hid = first.outputs;
    // Row (t, o) of the per-frame matrix is W₁[o][Ot .. Ot + O].
    let mut by_frame = vec![0.0; L * hid * O];
    for t in 0..L {
        for o in 0..hid {
            let src = &first.weight[o * L * O + t * O..o * L * O + (t + 1) * O];
            by_frame[(t * hid + o) * O..(t * hid + o + 1) * O].copy_from_slice(src);
        }
    }
    let frames = linear(name, O, L * hid, &by_frame, MlpActivation::Identity, kernel)?;
    let mut out = Vec::with_capacity(tails);
    for k in 1..=tails {
        // The last k frame blocks: columns O(L − k) .. L·O.
        let mut tail = vec![0.0; hid * k * O];
        for o in 0..hid {
            let row = &first.weight[o * L * O..(o + 1) * L * O];
            tail[o * k * O..(o + 1) * k * O].copy_from_slice(&row[(L - k) * O..]);
        }
        out.push(linear(name, k * O, hid, &tail, tail_activation, kernel)?);
    }
    Ok((frames, out))
}

/// The estimator packed for the rollouts ([`Networks::est_frames`], `est_tails`, `est_head`):
/// its `base_lin_vel` columns zeroed, as [`Estimator::new`] packs it.
type RolloutEstimator = (Mlp, Vec<Mlp>, Mlp);

fn rollout_estimator(
    net: &Network,
    horizon: usize,
    kernel: Kernel,
) -> Result<RolloutEstimator, PlannerError> {
    if net.inputs() != L * O || net.layers.len() < 2 {
        return Err(PlannerError::Weights(format!(
            "the estimator takes {} inputs in {} layers (expected {} in at least 2)",
            net.inputs(),
            net.layers.len(),
            L * O
        )));
    }
    let mut first = net.layers[0].clone();
    for o in 0..first.outputs {
        for t in 0..L {
            let row = o * first.inputs + t * O;
            first.weight[row + slot::BASE_LIN_VEL.start..row + slot::BASE_LIN_VEL.end].fill(0.0);
        }
    }
    let (frames, tails) =
        factor_by_frame("estimator", &first, horizon, activation(first.activation), kernel)?;
    Ok((frames, tails, pack_layers("estimator", &net.layers[1..], kernel)?))
}

/// `out = bias + Σ_{t ≤ L−1−k} W₁,t · h_{t+k}` from a ring of per-frame products: the part of
/// a history network's first layer that the real frames contribute `k` steps into a rollout.
fn ring_sum(ring: &[f32], oldest: usize, bias: &[f32], k: usize, out: &mut [f32]) {
    let hid = bias.len();
    out.copy_from_slice(bias);
    for t in 0..L - k {
        let slot = (oldest + t + k) % L;
        let z = &ring[(slot * L + t) * hid..(slot * L + t + 1) * hid];
        for (p, v) in out.iter_mut().zip(z) {
            *p += v;
        }
    }
}

impl Model {
    pub fn new(dreamer: &Dreamer, cfg: PlannerConfig) -> Result<Model, PlannerError> {
        let kernel = if cfg.kernel == "auto" {
            Kernel::best()
        } else {
            Kernel::from_name(&cfg.kernel)
                .filter(|k| k.available())
                .ok_or_else(|| PlannerError::KernelUnavailable(cfg.kernel.clone()))?
        };
        let norm = check_weights(dreamer, &cfg)?;
        let m = &dreamer.manifest;
        let first = &dreamer.policy.layers[0];
        let tails = cfg.horizon.max(1) - 1;
        let (policy_frames, policy_tails) =
            factor_by_frame("policy", first, tails, MlpActivation::Identity, kernel)?;
        let (est_frames, est_tails, est_head) = match cfg.rollout_velocity {
            RolloutVelocity::Estimator => {
                let (f, t, h) = rollout_estimator(&dreamer.estimator, cfg.horizon, kernel)?;
                (Some(f), t, Some(h))
            }
            RolloutVelocity::Dynamics => (None, Vec::new(), None),
        };
        let est1 = dreamer
            .estimator
            .layers
            .first()
            .ok_or_else(|| PlannerError::Weights("the estimator network has no layers".into()))?;
        let mut discount = heapless::Vec::new();
        for k in 0..=cfg.horizon {
            let _ = discount.push(cfg.gamma.powi(k as i32));
        }
        let nets = Networks {
            policy_frames,
            policy_tails,
            policy_head: pack_layers("policy", &dreamer.policy.layers[1..], kernel)?,
            dynamics: Factored::new("dynamics", &predicted_dynamics(&dreamer.dynamics)?, kernel)?,
            reward: Factored::new("reward", &dreamer.reward.layers, kernel)?,
            value: pack("value", &dreamer.value, kernel)?,
            est_frames,
            est_tails,
            est_head,
        };
        Ok(Model {
            estimator: Estimator::new(&dreamer.estimator, &m.normalisation, kernel)?,
            kernel,
            nets: Arc::new(nets),
            policy_b1: first.bias.clone(),
            policy_act1: activation(first.activation),
            hidden1: first.outputs,
            est_b1: est1.bias.clone(),
            est_act1: activation(est1.activation),
            est_hidden: est1.outputs,
            dynamics_last_inputs: dreamer.dynamics.layers.last().map_or(0, |l| l.inputs),
            chunk_rows: chunk_rows(cfg.chunk_rows, kernel),
            norm,
            action_clip: m.control.action_clip,
            dt: m.control.dt_s as f32,
            discount,
            cfg,
        })
    }

    /// The same networks with another budget (start-up only: it shares the packed weights).
    pub fn with_budget(&self, b: Budget) -> Result<Model, ConfigError> {
        Ok(Model {
            cfg: self.cfg.with_budget(b)?,
            ..self.clone()
        })
    }

    pub fn config(&self) -> &PlannerConfig {
        &self.cfg
    }

    /// The end of the chunk that starts at row `b` of `rows` at `now_ns`: at most
    /// `chunk_rows` rows, fewer when they do not fit ([`rows_that_fit`]); `b` itself when not one tile does.
    fn chunk_end(&self, mean: &mut f64, b: usize, rows: usize, now_ns: u64, deadline_ns: u64) -> usize {
        let max = self.chunk_rows.min(rows - b);
        b + rows_that_fit(
            self.cfg.deadline_safety,
            mean,
            max,
            self.kernel.row_tile(),
            now_ns,
            deadline_ns,
        )
    }

    /// Rows of a rollout chunk: the most work between two deadline checks.
    pub fn chunk_rows(&self) -> usize {
        self.chunk_rows
    }

    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Multiply-adds of one plan (networks only), for throughput figures.
    pub fn macs_per_plan(&self) -> u64 {
        let c = &self.cfg;
        let (h, m, p, n) = (
            c.horizon as u64,
            c.samples as u64,
            c.policy_samples as u64,
            c.iterations as u64,
        );
        let nets = &self.nets;
        // The plain algorithm's dynamics predicts every slot.
        let dynamics = nets.dynamics.macs_per_row() + (O - slot::PREDICTED_LEN) * self.dynamics_last_inputs;
        let step = (dynamics + nets.reward.macs_per_row()) as u64;
        let policy = (L * O * self.hidden1 + nets.policy_head.macs_per_row()) as u64;
        // The plain algorithm runs the whole estimator on each rolled-out frame, the
        // terminal one included.
        let estimator = match &nets.est_head {
            Some(head) => h * (L * O * self.est_hidden + head.macs_per_row()) as u64,
            None => 0,
        };
        p * h * policy + (p + n * m) * (h * step + nets.value.macs_per_row() as u64 + estimator)
    }

    /// Allocates the one workspace the loop reuses.
    pub fn workspace(&self) -> Workspace {
        let c = &self.cfg;
        let (h, m, p) = (c.horizon, c.samples, c.policy_samples);
        let cands = m + p;
        let nets = &self.nets;
        let threads = c.threads.max(1);
        let share = self.lane_rows(threads);
        let lane = |rows: usize| Lane {
            obs: vec![0.0; rows * O].into_boxed_slice(),
            inp: vec![0.0; rows * IN].into_boxed_slice(),
            vin: vec![0.0; rows * O].into_boxed_slice(),
            var: vec![0.0; rows * VARYING_LEN].into_boxed_slice(),
            hist: vec![0.0; rows * h * O].into_boxed_slice(),
            s_dynamics: nets.dynamics.scratch(rows),
            s_reward: nets.reward.scratch(rows),
            s_value: nets.value.scratch(rows),
            s_est_tail: nets.est_tails.last().map(|t| t.scratch(rows)),
            s_est_head: nets.est_head.as_ref().map(|e| e.scratch(rows)),
            sample_row_ns: 0.0,
            rollout_row_ns: 0.0,
            value_row_ns: 0.0,
            finished: true,
        };
        Workspace {
            rng: Xoshiro256PlusPlus::seed_from_u64(c.seed),
            est: self.estimator.state(),
            xs: vec![0.0; cands * h * D].into_boxed_slice(),
            returns: vec![0.0; cands].into_boxed_slice(),
            order: (0..cands as u32).collect(),
            weights: vec![0.0; cands].into_boxed_slice(),
            lanes: (0..threads)
                .map(|i| lane(if i == 0 { share.max(p) } else { share }))
                .collect(),
            pool: Pool::new(threads, &c.worker_cpus),
            z0_dynamics: vec![0.0; nets.dynamics.hidden()].into_boxed_slice(),
            z0_reward: vec![0.0; nets.reward.hidden()].into_boxed_slice(),
            zring: vec![0.0; L * L * self.hidden1].into_boxed_slice(),
            z_oldest: 0,
            ezring: match nets.est_frames {
                Some(_) => vec![0.0; L * L * self.est_hidden].into_boxed_slice(),
                None => Box::new([]),
            },
            est_shared: vec![0.0; nets.est_tails.len() * self.est_hidden].into_boxed_slice(),
            s_est_frames: nets.est_frames.as_ref().map(|e| e.scratch(1)),
            est_pre: vec![0.0; self.est_hidden].into_boxed_slice(),
            s_est_head: nets.est_head.as_ref().map(|e| e.scratch(1)),
            s_frames: nets.policy_frames.scratch(1),
            s_tails: nets.policy_tails.iter().map(|t| t.scratch(p)).collect(),
            s_head: nets.policy_head.scratch(p),
            h1: vec![0.0; p * self.hidden1].into_boxed_slice(),
            pre: vec![0.0; self.hidden1].into_boxed_slice(),
            pol_out: vec![0.0; p * A].into_boxed_slice(),
            mu: [[0.0; D]; MAX_HORIZON],
            sigma: [[0.0; D]; MAX_HORIZON],
            prev_mu: [[0.0; D]; MAX_HORIZON],
            have_prev: false,
            cloned: [[0.0; A]; MAX_HORIZON],
            frame: [0.0; O],
            has_history: false,
            costs: Costs::default(),
            // CLOCK_MONOTONIC unless a test installs another (`set_clock`).
            clock: gaitd_rt::monotonic_ns,
        }
    }

    /// A lane's capacity in rows: an equal share of the samples, rounded up to whole row tiles
    /// (one thread takes them all at once; with several, a block is at most this).
    fn lane_rows(&self, threads: usize) -> usize {
        let tile = self.kernel.row_tile();
        self.cfg.samples.div_ceil(threads).div_ceil(tile) * tile
    }

    /// The estimator this model fills frames with.
    pub fn estimator(&self) -> &Estimator {
        &self.estimator
    }

    /// Completes the current raw observation with the estimator's velocity (written into
    /// `o`'s `base_lin_vel` slot, so the caller plans from the same frame) and appends it to
    /// the history: its normalised frame's products with every frame block of the policy's
    /// first layer. Until `L` frames have arrived the oldest slots repeat the first one.
    pub fn push_observation(&self, ws: &mut Workspace, o: &mut [f32; O]) {
        let first = !ws.has_history;
        ws.has_history = true;
        let slot = if first { 0 } else { ws.z_oldest };
        let oldest = if first { 0 } else { (ws.z_oldest + 1) % L };
        match (&self.nets.est_frames, &mut ws.s_est_frames) {
            // With the rollouts' ring the estimate is its sum: the whole estimator's first
            // layer, by frame, so the tick streams no third 2190-input matrix.
            (Some(net), Some(s)) => {
                self.normalise(o, &mut ws.frame);
                push_products(net, &ws.frame, &mut ws.ezring, s, slot, first);
                ring_sum(&ws.ezring, oldest, &self.est_b1, 0, &mut ws.est_pre);
                let v = self.tick_estimate(ws);
                o[slot::BASE_LIN_VEL].copy_from_slice(&v);
                // Only the velocity slots changed since the frame was normalised.
                for i in slot::BASE_LIN_VEL {
                    let n = self.norm.slot(i, o[i]);
                    ws.frame[i] = if n.is_finite() { n } else { 0.0 };
                }
            }
            _ => {
                self.estimator.push(&mut ws.est, o);
                self.normalise(o, &mut ws.frame);
            }
        }
        push_products(
            &self.nets.policy_frames,
            &ws.frame,
            &mut ws.zring,
            &mut ws.s_frames,
            slot,
            first,
        );
        ws.z_oldest = oldest;
    }

    /// The estimate from the first layer's sum in `est_pre`, as [`Estimator::push`] gives it:
    /// a non-finite estimate is 0, any other clamped to ±[`MAX_ESTIMATE`].
    fn tick_estimate(&self, ws: &mut Workspace) -> [f32; obs::LIN_VEL_DIM] {
        let mut v = [0.0; obs::LIN_VEL_DIM];
        let (Some(head), Some(s)) = (&self.nets.est_head, &mut ws.s_est_head) else {
            return v;
        };
        let hid = self.est_hidden;
        gaitd_mlp::activate(self.est_act1, &mut ws.est_pre, 1, hid, hid);
        if let Ok(out) = head.forward(&ws.est_pre, hid, 1, s) {
            for (d, &e) in v.iter_mut().zip(out.row(0)) {
                *d = if e.is_finite() {
                    e.clamp(-MAX_ESTIMATE, MAX_ESTIMATE)
                } else {
                    0.0
                };
            }
        }
        v
    }

    /// `pre = b₁ + Σ_{t ≤ L−1−k} W₁,t · h_{t+k}`: the first layer's part that the real
    /// frames contribute at warm-start step `k`.
    fn shared_first_layer(&self, ws: &mut Workspace, k: usize) {
        ring_sum(&ws.zring, ws.z_oldest, &self.policy_b1, k, &mut ws.pre);
    }

    /// The first `rows` rows of `h1` (first hidden layer, before its activation) through the
    /// rest of the policy, into `pol_out`.
    fn policy_head_rows(&self, ws: &mut Workspace, rows: usize) {
        let hid = self.hidden1;
        gaitd_mlp::activate(self.policy_act1, &mut ws.h1, rows, hid, hid);
        match self.nets.policy_head.forward(&ws.h1, hid, rows, &mut ws.s_head) {
            Ok(out) => {
                for r in 0..rows {
                    ws.pol_out[r * A..(r + 1) * A].copy_from_slice(out.row(r));
                }
            }
            Err(_) => ws.pol_out[..rows * A].fill(f32::NAN),
        }
    }

    /// Forgets the history and the previous plan (after the robot was stopped).
    pub fn reset(&self, ws: &mut Workspace) {
        self.estimator.reset(&mut ws.est);
        ws.has_history = false;
        ws.have_prev = false;
    }

    /// `n(o)` for a history frame: a non-finite value becomes 0, so one bad measurement
    /// cannot poison the 30 ticks it stays in the history.
    pub fn normalise(&self, o: &[f32], out: &mut [f32]) {
        self.normalised(o, out);
        for v in out.iter_mut().take(O) {
            if !v.is_finite() {
                *v = 0.0;
            }
        }
    }

    /// `n(o)` for the rollouts: non-finite predictions stay non-finite, so their returns are.
    fn normalised(&self, o: &[f32], out: &mut [f32]) {
        self.norm.apply(o, out);
    }

    /// The cloned policy's action for the current history (the `policy` mode's controller).
    pub fn policy_action(&self, ws: &mut Workspace) -> [f32; A] {
        let mut a = [0.0; A];
        self.shared_first_layer(ws, 0);
        let hid = self.hidden1;
        ws.h1[..hid].copy_from_slice(&ws.pre);
        self.policy_head_rows(ws, 1);
        for (d, s) in a.iter_mut().zip(&ws.pol_out[..A]) {
            *d = s.clamp(-self.action_clip, self.action_clip);
        }
        if !a.iter().all(|v| v.is_finite()) {
            a = [0.0; A];
        }
        a
    }

    /// Algorithm 1: one plan from the current observation (TD-MPC2's `_plan`: warm start,
    /// initial distribution, then per iteration sample, roll out and score, select the elites
    /// and refit; see the crate README). Never allocates, never panics on bad values
    /// (non-finite returns fall back to the warm-start action).
    pub fn plan(&self, ws: &mut Workspace, input: &PlanInput) -> PlanOutput {
        let c = &self.cfg;
        let (clock, deadline) = (ws.clock, input.deadline_ns);
        let t0 = clock();
        if !input.obs.iter().all(|v| v.is_finite()) {
            ws.have_prev = false;
            let action = self.policy_action(ws);
            let gait = input.gait_prev;
            return PlanOutput::unplanned(action, gait, Fallback::InvalidInput, t0, clock(), deadline);
        }
        // No time even for the warm start (the tick woke late): the previous plan, shifted.
        let shifted = c.init_mean == InitMean::Shifted && ws.have_prev;
        if shifted && would_miss(c.deadline_safety, &mut ws.costs.warm_step_ns, 1, t0, deadline) {
            return self.late(ws, t0, deadline);
        }
        // 1. Warm start: the policy copies through the dynamics, scored like every candidate.
        let fallback = self.warm_start(ws, input);
        let warm_start_ns = clock() - t0;
        // 2. The initial distribution. Its first step is the warm-start action a tick falls
        // back to when the plan cannot finish in time.
        self.initial_distribution(ws, input, shifted);
        let (action, gait) = split_step(&ws.mu[0]);
        let timings = PlanTimings {
            warm_start_ns,
            ..PlanTimings::default()
        };
        let mut out = PlanOutput::before_iterations(action, gait, fallback, timings);
        // 3–5. Iterations: sample, roll out and score, select the elites and refit.
        if fallback == Fallback::None {
            self.iterate(ws, input, &mut out);
        }
        // 6. Output, and the shifted mean for the next tick.
        self.output(ws, &mut out, t0, deadline);
        out
    }

    /// A tick with no time even for the warm start (it woke late): it sends the previous
    /// plan's shifted first step, which is this tick's warm-start mean, and does no work.
    fn late(&self, ws: &mut Workspace, t0: u64, deadline: u64) -> PlanOutput {
        let (action, gait) = split_step(&ws.prev_mu[0]);
        let prev = ws.prev_mu;
        shift(&prev, &mut ws.prev_mu, self.cfg.horizon);
        PlanOutput::unplanned(action, gait, Fallback::Deadline, t0, (ws.clock)(), deadline)
    }

    /// Step 1: the `Mπ` policy copies through the dynamics for `H` steps and the terminal
    /// value, on lane 0, after the part of step 0's first layers every candidate shares. Their
    /// returns are candidates' like the samples'. Step 0 always runs (copy 0's action is the
    /// fallback); a later step, or the value, that would miss the deadline stops it.
    fn warm_start(&self, ws: &mut Workspace, input: &PlanInput) -> Fallback {
        let c = &self.cfg;
        let (m, p) = (c.samples, c.policy_samples);
        let (clock, deadline) = (ws.clock, input.deadline_ns);
        self.shared_parts(ws, input);
        for b in 0..p {
            ws.lanes[0].obs[b * O..(b + 1) * O].copy_from_slice(input.obs);
        }
        // The copies keep the last gait at every step.
        for x in ws.xs[m * c.horizon * D..(m + p) * c.horizon * D].chunks_exact_mut(D) {
            x[A..].copy_from_slice(&input.gait_prev);
        }
        ws.returns[m..m + p].fill(0.0);
        for k in 0..c.horizon {
            let step_start = clock();
            let warm_step_ns = &mut ws.costs.warm_step_ns;
            if k > 0 && would_miss(c.deadline_safety, warm_step_ns, 1, step_start, deadline) {
                return Fallback::Deadline;
            }
            self.warm_step(ws, input, k);
            record(&mut ws.costs.warm_step_ns, (clock() - step_start) as f64);
        }
        let Parts {
            shared,
            lanes,
            returns,
            ..
        } = ws.parts(input, 0, deadline);
        if self.terminal(&mut lanes[0], &shared, &mut returns[m..m + p], p) {
            Fallback::None
        } else {
            Fallback::Deadline
        }
    }

    /// Warm-start step `k`: each copy's frame ô_k completed (appended to its history), its
    /// action from the policy, then one dynamics and reward step.
    fn warm_step(&self, ws: &mut Workspace, input: &PlanInput, k: usize) {
        let c = &self.cfg;
        let (h, m, p) = (c.horizon, c.samples, c.policy_samples);
        {
            let Parts {
                shared, lanes, xs, ..
            } = ws.parts(input, 0, input.deadline_ns);
            self.prepare(&mut lanes[0], &shared, &xs[m * h * D..], 0..p, k);
        }
        self.policy_step(ws, m, k);
        let Parts {
            shared,
            lanes,
            xs,
            returns,
            ..
        } = ws.parts(input, 0, input.deadline_ns);
        self.advance(
            &mut lanes[0],
            &shared,
            &xs[m * h * D..],
            &mut returns[m..m + p],
            0..p,
            k,
        );
    }

    /// Step 2: μ⁰ is the previous plan's mean shifted one step (`shifted`) or copy 0's
    /// trajectory with the last gait; σ⁰ the configured initial deviations.
    fn initial_distribution(&self, ws: &mut Workspace, input: &PlanInput, shifted: bool) {
        let c = &self.cfg;
        for k in 0..c.horizon {
            if shifted {
                ws.mu[k] = ws.prev_mu[k];
            } else {
                ws.mu[k][..A].copy_from_slice(&ws.cloned[k]);
                ws.mu[k][A..].copy_from_slice(&input.gait_prev);
            }
            for d in 0..D {
                ws.sigma[k][d] = if d < A {
                    c.sigma_init_action
                } else {
                    c.sigma_init_gait
                };
            }
        }
    }

    /// Steps 3–5, for up to `N` iterations: sample and roll out the `M` trajectories (scored
    /// by their returns), select the elites and refit the distribution with momentum. The
    /// rollouts check the deadline before every chunk of rows, so a piece slowed while it runs
    /// (the machine busy elsewhere, a pre-emption) overruns by one chunk at most. Records the
    /// iterations, their returns and timings, and why they stopped early, in `out`.
    fn iterate(&self, ws: &mut Workspace, input: &PlanInput, out: &mut PlanOutput) {
        let clock = ws.clock;
        for _ in 0..self.cfg.iterations {
            let start = clock();
            if !self.rollouts(ws, input, input.deadline_ns) {
                out.fallback = Fallback::Deadline;
                return;
            }
            let rolled = clock();
            let Some((best, elite)) = self.refit(ws) else {
                out.fallback = Fallback::InvalidReturns;
                return;
            };
            (out.best_return, out.elite_return) = (best, elite);
            let done = clock();
            out.timings.rollout_ns += rolled - start;
            out.timings.refit_ns += done - rolled;
            out.iterations += 1;
        }
    }

    /// Step 6: a plan that finished sends μ_N[0] (sampled with σ_N[0] in the `sample` mode,
    /// clipped), one that did not keeps the warm-start action `out` holds. μ_N shifted one
    /// step is the next tick's warm start when the plan finished.
    fn output(&self, ws: &mut Workspace, out: &mut PlanOutput, t0: u64, deadline: u64) {
        if out.fallback == Fallback::None {
            let (mut a, g) = split_step(&ws.mu[0]);
            for (j, v) in a.iter_mut().enumerate() {
                if self.cfg.output == OutputMode::Sample {
                    *v += ws.sigma[0][j] * Distribution::<f32>::sample(&StandardNormal, &mut ws.rng);
                }
                *v = v.clamp(-self.action_clip, self.action_clip);
            }
            (out.action, out.gait) = (a, g);
        }
        shift(&ws.mu, &mut ws.prev_mu, self.cfg.horizon);
        ws.have_prev = out.fallback == Fallback::None;
        let end = (ws.clock)();
        out.timings.total_ns = end - t0;
        out.slack_ns = slack(deadline, end);
    }

    /// The policy copies' actions at warm-start step `k`, written into their candidate rows;
    /// copy 0's are the actor-divergence reference.
    fn policy_step(&self, ws: &mut Workspace, m: usize, k: usize) {
        let c = &self.cfg;
        let (h, p) = (c.horizon, c.policy_samples);
        // First hidden layer: the real frames' part (shared), plus at k > 0 each copy's
        // predicted frames through the last k blocks of W₁.
        self.shared_first_layer(ws, k);
        let hid = self.hidden1;
        let rows = if k == 0 { 1 } else { p };
        if k == 0 {
            ws.h1[..hid].copy_from_slice(&ws.pre);
        } else if let Ok(tail) =
            self.nets.policy_tails[k - 1].forward(&ws.lanes[0].hist, h * O, p, &mut ws.s_tails[k - 1])
        {
            for copy in 0..p {
                let row = &mut ws.h1[copy * hid..(copy + 1) * hid];
                for ((v, t), s) in row.iter_mut().zip(tail.row(copy)).zip(ws.pre.iter()) {
                    *v = t + s;
                }
            }
        }
        self.policy_head_rows(ws, rows);
        for copy in 0..p {
            let r = if k == 0 { 0 } else { copy };
            let x = ((m + copy) * h + k) * D;
            for j in 0..A {
                let noise = if copy > 0 && k > 0 {
                    c.sigma_policy * Distribution::<f32>::sample(&StandardNormal, &mut ws.rng)
                } else {
                    0.0
                };
                let a = ws.pol_out[r * A + j] + noise;
                ws.xs[x + j] = if a.is_finite() {
                    a.clamp(-self.action_clip, self.action_clip)
                } else {
                    0.0
                };
            }
        }
        let x0 = (m * h + k) * D;
        ws.cloned[k].copy_from_slice(&ws.xs[x0..x0 + A]);
    }

    /// The first layers' product with what every candidate's step 0 shares: the current
    /// observation, normalised, its varying slots (and the action) zero.
    fn shared_parts(&self, ws: &mut Workspace, input: &PlanInput) {
        let lane = &mut ws.lanes[0];
        let row = &mut lane.inp[..IN];
        self.normalised(input.obs, row);
        for &i in &VARYING {
            row[i] = 0.0;
        }
        let row = &lane.inp[..IN];
        let ok = self
            .nets
            .dynamics
            .shared_part(row, &mut ws.z0_dynamics, &mut lane.s_dynamics)
            .and_then(|_| {
                self.nets
                    .reward
                    .shared_part(row, &mut ws.z0_reward, &mut lane.s_reward)
            });
        if ok.is_err() {
            // Sizes are fixed at start-up, so this does not happen; NaN makes every return
            // invalid and the plan falls back instead of using stale values.
            ws.z0_dynamics.fill(f32::NAN);
            ws.z0_reward.fill(f32::NAN);
        }
        let hid = self.est_hidden;
        for k in 1..=self.nets.est_tails.len() {
            let out = &mut ws.est_shared[(k - 1) * hid..k * hid];
            ring_sum(&ws.ezring, ws.z_oldest, &self.est_b1, k, out);
        }
    }

    /// One iteration's `M` trajectories, sampled and rolled out through every step and the
    /// terminal value, the planner threads taking blocks of them, each on its own lane. Row
    /// `j`'s noise comes from its own stream (seeded from this iteration's draw and `j`) and
    /// every row is computed the same whichever thread and chunk it falls in, so the returns,
    /// and the plan, do not depend on the thread count. False when the deadline stopped any
    /// thread.
    fn rollouts(&self, ws: &mut Workspace, input: &PlanInput, deadline: u64) -> bool {
        let (m, hd) = (self.cfg.samples, self.cfg.horizon * D);
        let seed = ws.rng.next_u64();
        let Parts {
            shared,
            lanes,
            xs,
            returns,
            pool,
            ..
        } = ws.parts(input, seed, deadline);
        if lanes.len() == 1 {
            return self.roll_lane(&mut lanes[0], &shared, &mut xs[..m * hd], &mut returns[..m], 0);
        }
        // Threads take blocks of rows as they come free, so a core slowed by something else
        // does fewer of them; a block is one deadline chunk (at most a lane's capacity).
        let block = self.chunk_rows.min(self.lane_rows(lanes.len()));
        let blocks = m.div_ceil(block);
        let next = AtomicUsize::new(0);
        let lane_ptr = Disjoint(lanes.as_mut_ptr());
        let (xs_ptr, ret_ptr) = (Disjoint(xs.as_mut_ptr()), Disjoint(returns.as_mut_ptr()));
        pool.run(&|w| {
            // SAFETY: thread `w` alone touches lane `w`; `run` returns only after every
            // thread is done with it.
            let lane = unsafe { &mut *lane_ptr.get().add(w) };
            lane.finished = true;
            while lane.finished {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= blocks {
                    break;
                }
                let (first, end) = (i * block, ((i + 1) * block).min(m));
                // SAFETY: block `i` is taken by one thread only (the counter hands each index
                // out once) and lies within `m`; `run` returns only after every thread is done.
                let (x, ret) = unsafe {
                    (
                        std::slice::from_raw_parts_mut(xs_ptr.get().add(first * hd), (end - first) * hd),
                        std::slice::from_raw_parts_mut(ret_ptr.get().add(first), end - first),
                    )
                };
                lane.finished = self.roll_lane(lane, &shared, x, ret, first);
            }
        });
        lanes.iter().all(|l| l.finished)
    }

    /// Candidates `first..first + returns.len()` (trajectories `xs`) on `lane`, a chunk of
    /// rows at a time with a deadline check before each: sampled from N(μ, σ) (actions
    /// clipped, gaits wrapped), then from the current observation through every step, then the
    /// terminal value. False when the deadline stopped it.
    fn roll_lane(
        &self,
        lane: &mut Lane,
        sh: &Shared,
        xs: &mut [f32],
        returns: &mut [f32],
        first: usize,
    ) -> bool {
        let (rows, h) = (returns.len(), self.cfg.horizon);
        let mut b = 0;
        while b < rows {
            let t = (sh.clock)();
            let e = self.chunk_end(&mut lane.sample_row_ns, b, rows, t, sh.deadline);
            if e == b {
                return false;
            }
            for j in b..e {
                self.sample(sh, &mut xs[j * h * D..(j + 1) * h * D], first + j);
            }
            record(
                &mut lane.sample_row_ns,
                ((sh.clock)() - t) as f64 / (e - b) as f64,
            );
            b = e;
        }
        for b in 0..rows {
            lane.obs[b * O..(b + 1) * O].copy_from_slice(sh.input.obs);
        }
        returns.fill(0.0);
        for k in 0..h {
            let mut b = 0;
            while b < rows {
                let t = (sh.clock)();
                let e = self.chunk_end(&mut lane.rollout_row_ns, b, rows, t, sh.deadline);
                if e == b {
                    return false;
                }
                self.prepare(lane, sh, xs, b..e, k);
                self.advance(lane, sh, xs, returns, b..e, k);
                record(
                    &mut lane.rollout_row_ns,
                    ((sh.clock)() - t) as f64 / (e - b) as f64,
                );
                b = e;
            }
        }
        self.terminal(lane, sh, returns, rows)
    }

    /// Candidate `id`'s trajectory `x` (`[H][D]`) from N(μ, σ), actions clipped and gaits
    /// wrapped, with the candidate's own noise stream (SplitMix64 seeding decorrelates
    /// neighbouring ids).
    #[inline]
    fn sample(&self, sh: &Shared, x: &mut [f32], id: usize) {
        let id = id as u64;
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(sh.seed ^ id.wrapping_mul(0x9e37_79b9_7f4a_7c15));
        for (k, x) in x.chunks_exact_mut(D).enumerate() {
            for (d, xd) in x.iter_mut().enumerate() {
                let n: f32 = StandardNormal.sample(&mut rng);
                let v = sh.mu[k][d] + sh.sigma[k][d] * n;
                *xd = if d < A {
                    v.clamp(-self.action_clip, self.action_clip)
                } else {
                    obs::wrap01(v)
                };
            }
        }
    }

    /// Completes frame ô_k of lane rows `rows`: grounded with the step's gait and the clock
    /// advanced `k` steps; at step 0 only its varying inputs are written (the rest is in the
    /// shared parts), later the whole frame, normalised, into the row's history with the
    /// velocity slot estimated ([`Model::estimate`]), and into the networks' input.
    fn prepare(&self, lane: &mut Lane, sh: &Shared, xs: &[f32], rows: Range<usize>, k: usize) {
        let h = self.cfg.horizon;
        let freq = sh.input.obs[slot::GAIT_FREQ.start];
        let phase = obs::wrap01(sh.input.clock_phase + freq * self.dt * k as f32);
        for b in rows.clone() {
            let x = &xs[(b * h + k) * D..(b * h + k + 1) * D];
            let o = &mut lane.obs[b * O..(b + 1) * O];
            obs::ground(o, Some((phase, [x[A], x[A + 1], x[A + 2]])), None);
            if k == 0 {
                let v = &mut lane.var[b * VARYING_LEN..(b + 1) * VARYING_LEN];
                for (vi, &i) in v.iter_mut().zip(&VARYING[..VARYING_LEN - A]) {
                    *vi = self.norm.slot(i, o[i]);
                }
            } else {
                self.normalised(o, &mut lane.hist[(b * h + k - 1) * O..(b * h + k) * O]);
            }
        }
        if k > 0 {
            self.estimate(lane, sh, rows.clone(), k);
            for b in rows {
                let f = (b * h + k - 1) * O;
                lane.inp[b * IN..b * IN + O].copy_from_slice(&lane.hist[f..f + O]);
            }
        }
    }

    /// With `rollout_velocity = "estimator"`, the velocity slot of frame ô_k (k ≥ 1) of lane
    /// rows `rows`, whose history holds ô_1..ô_k: the estimator on the real frames k.. and
    /// those k, written raw into the row's observation and normalised into its history.
    /// Finite estimates are clamped as the daemon's are; a non-finite one stays, so the
    /// candidate's return does.
    fn estimate(&self, lane: &mut Lane, sh: &Shared, rows: Range<usize>, k: usize) {
        let (Some(head), Some(s_head), Some(s_tail)) =
            (&self.nets.est_head, &mut lane.s_est_head, &mut lane.s_est_tail)
        else {
            return;
        };
        let (h, hid, n) = (self.cfg.horizon, self.est_hidden, rows.len());
        let hist = &mut lane.hist;
        let shared = &sh.est_shared[(k - 1) * hid..k * hid];
        let v = self.nets.est_tails[k - 1]
            .forward_with_bias(&hist[rows.start * h * O..], h * O, n, shared, s_tail)
            .and_then(|z| head.forward(z.data, z.stride, n, s_head));
        for (r, b) in rows.enumerate() {
            let (o, f) = (b * O, (b * h + k - 1) * O);
            for (d, i) in slot::BASE_LIN_VEL.enumerate() {
                let e = match &v {
                    Ok(v) if v.row(r)[d].is_finite() => v.row(r)[d].clamp(-MAX_ESTIMATE, MAX_ESTIMATE),
                    Ok(v) => v.row(r)[d],
                    Err(_) => f32::NAN,
                };
                lane.obs[o + i] = e;
                hist[f + i] = self.norm.slot(i, e);
            }
        }
    }

    /// Step `k`'s networks for lane rows `rows` (ô_k prepared): the actions into their inputs,
    /// dynamics and reward, the discounted reward and the two deployment terms added to the
    /// returns, the observations advanced and the step's actions grounded.
    fn advance(
        &self,
        lane: &mut Lane,
        sh: &Shared,
        xs: &[f32],
        returns: &mut [f32],
        rows: Range<usize>,
        k: usize,
    ) {
        let h = self.cfg.horizon;
        for b in rows.clone() {
            let a = &xs[(b * h + k) * D..(b * h + k) * D + A];
            if k == 0 {
                lane.var[(b + 1) * VARYING_LEN - A..(b + 1) * VARYING_LEN].copy_from_slice(a);
            } else {
                lane.inp[b * IN + O..(b + 1) * IN].copy_from_slice(a);
            }
        }
        let Lane {
            inp,
            var,
            s_dynamics,
            s_reward,
            obs: predicted,
            ..
        } = lane;
        let n = rows.len();
        let (dynamics, reward) = (&self.nets.dynamics, &self.nets.reward);
        let (delta, rew) = if k == 0 {
            let chunk = &var[rows.start * VARYING_LEN..];
            (
                dynamics.forward_step0(chunk, n, sh.z0_dynamics, s_dynamics),
                reward.forward_step0(chunk, n, sh.z0_reward, s_reward),
            )
        } else {
            let chunk = &inp[rows.start * IN..];
            (
                dynamics.forward(chunk, n, s_dynamics),
                reward.forward(chunk, n, s_reward),
            )
        };
        let (Ok(delta), Ok(rew)) = (delta, rew) else {
            returns[rows].fill(f32::NAN);
            return;
        };
        for (r, b) in rows.enumerate() {
            returns[b] += self.discount[k] * self.step_reward(sh, xs, rew.row(r), b, k);
            let o = &mut predicted[b * O..(b + 1) * O];
            // The command, frequency and duty stay as the rollout's start copied them.
            for (i, dv) in slot::PREDICTED.into_iter().flatten().zip(delta.row(r)) {
                o[i] += dv;
            }
            let action = &xs[(b * h + k) * D..(b * h + k) * D + A];
            let last = if k == 0 {
                &sh.input.obs[slot::ACTION]
            } else {
                &xs[(b * h + k - 1) * D..(b * h + k - 1) * D + A]
            };
            obs::ground(o, None, Some((action, last)));
        }
    }

    /// Candidate `b`'s reward at step `k`, before the discount: the reward net's terms `rw`
    /// weighed with α1..α4, less α5 times the actor divergence and α6 times the gait change.
    #[inline]
    fn step_reward(&self, sh: &Shared, xs: &[f32], rw: &[f32], b: usize, k: usize) -> f32 {
        let (h, al) = (self.cfg.horizon, &self.cfg.alphas);
        let x = &xs[(b * h + k) * D..(b * h + k + 1) * D];
        let learned = al[0] * rw[0] + al[1] * rw[1] + al[2] * rw[2] + al[3] * rw[3];
        let mut divergence = 0.0;
        for (a, cloned) in x[..A].iter().zip(&sh.cloned[k]) {
            let d = a - cloned;
            divergence += d * d;
        }
        let mut gait_change = 0.0;
        for i in 0..G {
            let before = if k == 0 {
                sh.input.gait_prev[i]
            } else {
                xs[(b * h + k - 1) * D + A + i]
            };
            let d = obs::wrap_half(x[A + i] - before);
            gait_change += d * d;
        }
        learned - al[4] * divergence - al[5] * gait_change
    }

    /// Adds γ^H·Σ_i α_i·V(n(ô_H))_i to the returns of the lane's first `rows` rows: the
    /// value's per-term returns weighed with the running reward's α, so retuning α keeps the
    /// two consistent. A chunk at a time with a deadline check before each. False when the
    /// deadline stopped it.
    fn terminal(&self, lane: &mut Lane, sh: &Shared, returns: &mut [f32], rows: usize) -> bool {
        let c = &self.cfg;
        let discount = self.discount[self.cfg.horizon];
        let mut b = 0;
        while b < rows {
            let t = (sh.clock)();
            let e = self.chunk_end(&mut lane.value_row_ns, b, rows, t, sh.deadline);
            if e == b {
                return false;
            }
            self.terminal_frames(lane, sh, b..e);
            match self
                .nets
                .value
                .forward(&lane.vin[b * O..], O, e - b, &mut lane.s_value)
            {
                Ok(v) => {
                    let al = &c.alphas;
                    for (i, ret) in returns[b..e].iter_mut().enumerate() {
                        let v = v.row(i);
                        let value = al[0] * v[0] + al[1] * v[1] + al[2] * v[2] + al[3] * v[3];
                        *ret += discount * value;
                    }
                }
                Err(_) => returns[b..e].fill(f32::NAN),
            }
            record(&mut lane.value_row_ns, ((sh.clock)() - t) as f64 / (e - b) as f64);
            b = e;
        }
        true
    }

    /// The terminal frames ô_H of lane rows `rows`, normalised into the value's input: the
    /// clock advanced `H` steps (the gait stays the last step's), the velocity slot estimated
    /// as at every step.
    fn terminal_frames(&self, lane: &mut Lane, sh: &Shared, rows: Range<usize>) {
        let h = self.cfg.horizon;
        let freq = sh.input.obs[slot::GAIT_FREQ.start];
        let phase = obs::wrap01(sh.input.clock_phase + freq * self.dt * h as f32);
        for r in rows.clone() {
            let o = &mut lane.obs[r * O..(r + 1) * O];
            let g = [
                o[slot::GAIT.start],
                o[slot::GAIT.start + 1],
                o[slot::GAIT.start + 2],
            ];
            obs::ground(o, Some((phase, g)), None);
            self.normalised(o, &mut lane.vin[r * O..(r + 1) * O]);
        }
        if self.nets.est_head.is_some() {
            for r in rows.clone() {
                let f = (r * h + h - 1) * O;
                lane.hist[f..f + O].copy_from_slice(&lane.vin[r * O..(r + 1) * O]);
            }
            self.estimate(lane, sh, rows.clone(), h);
            for r in rows {
                let f = (r * h + h - 1) * O + slot::BASE_LIN_VEL.start;
                lane.vin[r * O + slot::BASE_LIN_VEL.start..r * O + slot::BASE_LIN_VEL.end]
                    .copy_from_slice(&lane.hist[f..f + slot::BASE_LIN_VEL.len()]);
            }
        }
    }

    /// Top elites, softmax weights, weighted fit, clamp, momentum. Returns (best, elite mean)
    /// or None when no candidate has a finite return.
    fn refit(&self, ws: &mut Workspace) -> Option<(f32, f32)> {
        let (elites, best, total, elite_mean) = self.select_elites(ws)?;
        for k in 0..self.cfg.horizon {
            for d in 0..D {
                self.refit_value(ws, elites, total, k, d);
            }
        }
        Some((best, elite_mean))
    }

    /// The top `elites` candidates by return, first in `ws.order`, and their weights
    /// exp(T·(R − R_max)) in `ws.weights`: (elites, best return, total weight, the elites'
    /// weighted mean return), or None when no return is finite.
    fn select_elites(&self, ws: &mut Workspace) -> Option<(usize, f32, f32, f32)> {
        let c = &self.cfg;
        for r in ws.returns.iter_mut() {
            if !r.is_finite() {
                *r = f32::NEG_INFINITY;
            }
        }
        for (i, o) in ws.order.iter_mut().enumerate() {
            *o = i as u32;
        }
        let returns = &ws.returns;
        let k_el = c.elites.min(c.candidates());
        ws.order.select_nth_unstable_by(k_el - 1, |a, b| {
            returns[*b as usize].total_cmp(&returns[*a as usize])
        });
        let elites = &ws.order[..k_el];
        let best = elites
            .iter()
            .map(|&e| returns[e as usize])
            .fold(f32::NEG_INFINITY, f32::max);
        if !best.is_finite() {
            return None;
        }
        let mut total = 0.0;
        let mut elite_mean = 0.0;
        for (w, &e) in ws.weights.iter_mut().zip(elites) {
            *w = (c.temperature * (returns[e as usize] - best)).exp();
            total += *w;
            elite_mean += *w * returns[e as usize];
        }
        elite_mean /= total;
        Some((k_el, best, total, elite_mean))
    }

    /// μ[k][d] and σ[k][d] refit to the weighted elites (σ clamped), with momentum. Gait values
    /// live on the circle: their deviations from the previous mean are fitted.
    #[inline]
    fn refit_value(&self, ws: &mut Workspace, elites: usize, total: f32, k: usize, d: usize) {
        let c = &self.cfg;
        let h = c.horizon;
        let (elites, weights) = (&ws.order[..elites], &ws.weights[..elites]);
        let at = |e: u32| ws.xs[(e as usize * h + k) * D + d];
        let reference = ws.mu[k][d];
        let dev = |e: u32| {
            if d < A {
                at(e) - reference
            } else {
                obs::wrap_half(at(e) - reference)
            }
        };
        let mut mean_dev = 0.0;
        for (&e, &w) in elites.iter().zip(weights) {
            mean_dev += w * dev(e);
        }
        mean_dev /= total;
        let mut var = 0.0;
        for (&e, &w) in elites.iter().zip(weights) {
            let q = dev(e) - mean_dev;
            var += w * q * q;
        }
        let fit_mu = reference + mean_dev;
        let fit_sigma = (var / total).sqrt().clamp(c.sigma_min, c.sigma_max);
        let beta = c.momentum_beta;
        let (mu, sigma) = (&mut ws.mu[k][d], &mut ws.sigma[k][d]);
        match c.momentum {
            Momentum::NewFit => {
                *mu = beta * fit_mu + (1.0 - beta) * *mu;
                *sigma = beta * fit_sigma + (1.0 - beta) * *sigma;
            }
            Momentum::Previous => {
                *mu = beta * *mu + (1.0 - beta) * fit_mu;
                *sigma = beta * *sigma + (1.0 - beta) * fit_sigma;
            }
        }
        if d >= A {
            *mu = obs::wrap01(*mu);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn near_the_deadline_a_chunk_shrinks_to_the_row_tiles_that_fit() {
        let mut mean = 10.0;
        // No deadline, or no estimate yet: the whole chunk.
        assert_eq!(rows_that_fit(4.0, &mut mean, 48, 6, 1000, 0), 48);
        let mut unknown = 0.0;
        assert_eq!(rows_that_fit(4.0, &mut unknown, 48, 6, 1000, 2000), 48);
        // 400 ns left at 4 × 10 ns a row: a whole chunk of 8 fits; of 48, one tile of 6 (two
        // would need 480 ns).
        assert_eq!(rows_that_fit(4.0, &mut mean, 8, 6, 1600, 2000), 8);
        assert_eq!(rows_that_fit(4.0, &mut mean, 48, 6, 1600, 2000), 6);
        assert_eq!(rows_that_fit(4.0, &mut mean, 48, 1, 1600, 2000), 10);
        assert_eq!(rows_that_fit(4.0, &mut mean, 48, 6, 1000, 2000), 24);
        assert_eq!(mean, 10.0, "a chunk that runs keeps its estimate");
        // Not one tile fits: refused, the estimate lowered so that an inflated one recovers.
        assert_eq!(rows_that_fit(4.0, &mut mean, 48, 6, 1800, 2000), 0);
        assert!(mean < 10.0);
        let mut mean = 10.0;
        assert_eq!(
            rows_that_fit(4.0, &mut mean, 48, 6, 2100, 2000),
            0,
            "past the deadline"
        );
        let mut unknown = 0.0;
        assert_eq!(rows_that_fit(4.0, &mut unknown, 48, 6, 2100, 2000), 0);
    }

    /// A model on random weights with a 33-frame real history pushed, the last 30 frames of
    /// it normalised as an unfactored network reads them, and the current observation.
    fn with_history(d: &Dreamer, cfg: PlannerConfig) -> (Model, Workspace, Vec<f32>, [f32; O]) {
        let model = Model::new(d, cfg).unwrap();
        let mut ws = model.workspace();
        let mut o = [0.0; O];
        o[slot::PROJECTED_GRAVITY][2] = -1.0;
        o[slot::GAIT_FREQ.start] = 3.0;
        let mut history = Vec::new();
        for i in 0..33 {
            o[slot::JOINT_POS][i % 12] = 0.1 * (i % 5) as f32;
            o[slot::BASE_ANG_VEL][i % 3] = 0.05 * (i % 7) as f32;
            model.push_observation(&mut ws, &mut o);
            let mut f = [0.0; O];
            model.normalise(&o, &mut f);
            history.extend_from_slice(&f);
        }
        let history = history[history.len() - L * O..].to_vec();
        (model, ws, history, o)
    }

    /// The paper profile cut to one iteration of `samples` samples and `copies` policy copies.
    fn one_iteration(horizon: usize, samples: usize, copies: usize) -> PlannerConfig {
        PlannerConfig {
            horizon,
            iterations: 1,
            samples,
            policy_samples: copies,
            elites: 4,
            ..PlannerConfig::paper()
        }
    }

    /// Row `b`'s input `k` steps into its rollout: the real frames k.., then its k predicted
    /// frames from the lane's history.
    fn window(history: &[f32], lane: &Lane, h: usize, b: usize, k: usize) -> Vec<f32> {
        let mut x = vec![0.0; L * O];
        x[..(L - k) * O].copy_from_slice(&history[k * O..]);
        x[(L - k) * O..].copy_from_slice(&lane.hist[b * h * O..(b * h + k) * O]);
        x
    }

    #[test]
    fn every_warm_start_step_matches_the_whole_policy_on_the_shifted_history() {
        let d = gaitd_weights::random(11, &[64, 32]).unwrap();
        let cfg = PlannerConfig {
            // Noise-free copies, so every copy is checked exactly.
            sigma_policy: 0.0,
            ..one_iteration(5, 8, 3)
        };
        let (model, mut ws, history, o) = with_history(&d, cfg);
        let input = PlanInput::untimed(&o, 0.3, [0.5, 0.0, 0.0]);
        assert_eq!(model.warm_start(&mut ws, &input), Fallback::None);
        let (h, m, p) = (5, 8, 3);
        for copy in 0..p {
            for k in 0..h {
                let want = d
                    .policy
                    .forward_reference(&window(&history, &ws.lanes[0], h, copy, k));
                let got = &ws.xs[((m + copy) * h + k) * D..((m + copy) * h + k) * D + A];
                for (g, w) in got.iter().zip(&want) {
                    let w = w.clamp(-model.action_clip, model.action_clip);
                    assert!(
                        (g - w).abs() <= 1e-4 * (1.0 + w.abs()),
                        "copy {copy} step {k}: {got:?} vs {want:?}"
                    );
                }
            }
        }
    }

    /// The rolled-out frames' velocity is the whole estimator's on each row's shifted history,
    /// at every step and the terminal frame, for the policy copies and for samples rolled out
    /// in chunks that do not divide the rows.
    #[test]
    fn every_rolled_out_velocity_is_the_whole_estimator_on_the_shifted_history() {
        let d = gaitd_weights::random(5, &[64, 32]).unwrap();
        let cfg = PlannerConfig {
            chunk_rows: 4,
            ..one_iteration(4, 11, 3)
        };
        let (h, m, p) = (4, 11, 3);
        let (model, mut ws, history, o) = with_history(&d, cfg);
        let input = PlanInput::untimed(&o, 0.7, [0.25, 0.5, 0.0]);
        let check = |ws: &Workspace, rows: usize, what: &str| {
            for b in 0..rows {
                for k in 1..=h {
                    let mut x = window(&history, &ws.lanes[0], h, b, k);
                    for t in 0..L {
                        x[t * O + slot::BASE_LIN_VEL.start..t * O + slot::BASE_LIN_VEL.end].fill(0.0);
                    }
                    let want = d.estimator.forward_reference(&x);
                    let got = &ws.lanes[0].hist[(b * h + k - 1) * O..][slot::BASE_LIN_VEL];
                    for ((g, w), i) in got.iter().zip(&want).zip(slot::BASE_LIN_VEL) {
                        let w = model.norm.slot(i, w.clamp(-MAX_ESTIMATE, MAX_ESTIMATE));
                        assert!(
                            (g - w).abs() <= 1e-4 * (1.0 + w.abs()),
                            "{what} {b} step {k}: {g} vs {w}"
                        );
                    }
                }
            }
        };
        assert_eq!(model.warm_start(&mut ws, &input), Fallback::None);
        check(&ws, p, "copy");
        let out = model.plan(&mut ws, &input);
        assert_eq!((out.fallback, out.iterations), (Fallback::None, 1));
        check(&ws, m, "sample");
        // The dynamics' own prediction differs (random weights), so the check could fail.
        let mut direct = model.clone();
        direct.cfg.rollout_velocity = RolloutVelocity::Dynamics;
        let direct = Model::new(&d, direct.cfg.clone()).unwrap();
        let (_, mut ws2, _, _) = with_history(&d, direct.cfg.clone());
        assert_eq!(direct.warm_start(&mut ws2, &input), Fallback::None);
        let (a, b) = (&ws.lanes[0].hist[..p * h * O], &ws2.lanes[0].hist[..p * h * O]);
        assert!(a.iter().zip(b).any(|(x, y)| (x - y).abs() > 1e-3));
    }

    /// With the rollouts' estimator ring, the tick's estimate is taken from it: it must be
    /// the whole estimator's (`Estimator::push`, what training filled the frames with)
    /// through the padded start, a non-finite value and a reset.
    #[test]
    fn the_ticks_estimate_from_the_ring_is_the_estimators() {
        let d = gaitd_weights::random(8, &[64, 32]).unwrap();
        let model = Model::new(&d, PlannerConfig::realtime()).unwrap();
        assert!(model.nets.est_frames.is_some());
        let mut ws = model.workspace();
        let est = Estimator::new(&d.estimator, &d.manifest.normalisation, model.kernel).unwrap();
        let mut st = est.state();
        for i in 0..45 {
            if i == 37 {
                model.reset(&mut ws);
                est.reset(&mut st);
            }
            let mut o: [f32; O] = std::array::from_fn(|j| ((i * 5 + j * 3) % 13) as f32 * 0.08 - 0.4);
            if i == 20 {
                o[slot::JOINT_VEL.start] = f32::NAN;
            }
            let mut want = o;
            let w = est.push(&mut st, &mut want);
            model.push_observation(&mut ws, &mut o);
            for (g, w) in o[slot::BASE_LIN_VEL].iter().zip(&w) {
                assert!((g - w).abs() <= 1e-5 * (1.0 + w.abs()), "tick {i}: {g} vs {w}");
            }
        }
    }
}
