"""JAX reference of the gaitd MPPI planner (daemon/planner/README.md), for benchmarking only.

One plan is ONE jit-compiled function of (weights, inputs, rng key) returning
(action, gait, new mean). It does the work the Rust planner does: Mpi*H policy forwards,
(Mpi + N*M)*H dynamics and reward forwards, Mpi + N*M value forwards, the same sampling,
elites, circular-gait refit, momentum ("new_fit") and output ("sample").

    python planner_jax.py --weights DIR --profile paper|realtime \
        [--horizon H --iterations N --samples M --policy-samples MPI --elites E] \
        --plans 50 --warmup 5 --seed 0

prints one line of JSON with the latency percentiles. The process runs XLA single-threaded;
the caller pins it to one core with `taskset -c CORE`.
"""

import os

# Single-threaded XLA on the CPU; must be set before jax is imported.
os.environ["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
os.environ["JAX_PLATFORMS"] = "cpu"
os.environ["OMP_NUM_THREADS"] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tomllib  # noqa: E402
from dataclasses import dataclass, replace  # noqa: E402

import numpy as np  # noqa: E402
from safetensors.numpy import load_file  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

# ---------------------------------------------------------------------------------------------
# Sizes and observation layout (gaitd-weights::obs)
OBS, ACT, GAIT, HISTORY, TERMS = 73, 12, 3, 30, 4
FORMAT_VERSION = 3
D = ACT + GAIT
DT = 1.0 / 330.0
# base_lin_vel (6..9) is the estimator's, filled in before the plan (the estimator runs once
# per tick outside it, so it is not part of the timed plan here or in Rust): predicted.
GRAVITY, ANG_VEL, LIN_VEL = slice(0, 3), slice(3, 6), slice(6, 9)
COMMAND, GAIT_SL, FREQ, DUTY = slice(9, 12), slice(12, 15), 15, 16
CLOCK_SIN, CLOCK_COS = slice(17, 21), slice(21, 25)
JOINTS = slice(25, 49)  # joint_pos 25..37, joint_vel 37..49: predicted, never grounded
ACTION, LAST_ACTION = slice(49, 61), slice(61, 73)
# The slots the dynamics model predicts (gaitd_weights::obs::slot::PREDICTED).
PREDICTED = np.r_[0:9, 25:49]

NETWORKS = {
    "policy": [HISTORY * OBS, 256, 128, ACT],
    "dynamics": [OBS + ACT, 256, 128, OBS],
    "reward": [OBS + ACT, 256, 128, TERMS],
    # One discounted return per reward term, combined with the planner's alphas.
    "value": [OBS, 256, 128, TERMS],
}
ACTIVATIONS = {
    "identity": lambda x: x,
    "relu": jax.nn.relu,
    "elu": jax.nn.elu,
    "tanh": jnp.tanh,
}


@dataclass(frozen=True)
class Config:
    """A planner profile; the values of the Rust config's `paper` profile."""

    horizon: int = 6
    iterations: int = 6
    samples: int = 500
    policy_samples: int = 30
    elites: int = 60
    gamma: float = 0.99
    beta: float = 0.95  # momentum "new_fit": mu = beta * mu_elite + (1 - beta) * mu_prev
    temperature: float = 0.5
    sigma_init_action: float = 0.5
    sigma_init_gait: float = 0.1
    sigma_min: float = 0.05
    sigma_max: float = 2.0
    sigma_policy: float = 0.1
    alphas: tuple = (1.0, 1.0, 1.0, 1.0, 0.1, 1.0)


PAPER = Config()


# ---------------------------------------------------------------------------------------------
# Weights


def load_weights(directory, gamma):
    """Reads DIR/manifest.toml and its safetensors into (arrays pytree, static activations).
    Refuses weights whose value was trained with another discount than `gamma`, as the Rust
    planner does."""
    directory = pathlib.Path(directory)
    with open(directory / "manifest.toml", "rb") as f:
        manifest = tomllib.load(f)
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"format_version is {manifest.get('format_version')}, this script reads {FORMAT_VERSION}"
        )
    tensors = load_file(str(directory / manifest["tensors"]))
    norm = manifest["normalisation"]
    reward = manifest["reward"]
    params = {
        "obs_mean": np.asarray(norm["obs_mean"], np.float32),
        "obs_std": np.asarray(norm["obs_std"], np.float32),
        "action_clip": np.float32(manifest["control"]["action_clip"]),
    }
    if params["obs_mean"].shape != (OBS,) or params["obs_std"].shape != (OBS,):
        raise ValueError(f"normalisation: obs_mean/obs_std must have {OBS} values")
    if abs(float(np.float32(reward["gamma"])) - float(np.float32(gamma))) > 1e-6:
        raise ValueError(f"the value was trained with gamma {reward['gamma']}, the planner uses {gamma}")
    activations = {}
    for net, expected in NETWORKS.items():
        spec = manifest["networks"][net]
        sizes, acts = list(spec["sizes"]), list(spec["activations"])
        if sizes != expected:
            raise ValueError(f"{net}: sizes {sizes}, expected {expected}")
        if len(acts) != len(sizes) - 1 or any(a not in ACTIVATIONS for a in acts):
            raise ValueError(f"{net}: bad activations {acts}")
        layers = []
        for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            w = tensors[f"{net}.{i}.weight"].astype(np.float32)
            b = tensors[f"{net}.{i}.bias"].astype(np.float32)
            if w.shape != (n_out, n_in) or b.shape != (n_out,):
                raise ValueError(f"{net}.{i}: shapes {w.shape} {b.shape}")
            layers.append((w, b))
        if net == "dynamics":
            # Only the predicted slots' rows, as the Rust planner packs them: the grounded
            # slots' outputs would be overwritten (the trainer exports them as zeros).
            w, b = layers[-1]
            layers[-1] = (w[PREDICTED], b[PREDICTED])
        params[net] = layers
        activations[net] = tuple(acts)
    return params, activations


def mlp(layers, acts, x):
    for (w, b), act in zip(layers, acts):
        x = ACTIVATIONS[act](jnp.dot(x, w.T) + b)
    return x


# ---------------------------------------------------------------------------------------------
# The plan


def wrap_half(d):
    """d wrapped to [-0.5, 0.5): the difference of two gaits on the circle."""
    return d - jnp.floor(d + 0.5)


def mod1(x):
    return x - jnp.floor(x)


def make_plan(cfg, activations, loop="fori"):
    """Returns the jit-compiled plan(params, inputs, key) -> (action, gait, new_mean).

    The horizon loops (warm start and candidate returns) are unrolled Python loops; the
    iteration loop is `lax.fori_loop` (loop="fori") or unrolled (loop="unroll")."""
    H, N, M, MPI, E = cfg.horizon, cfg.iterations, cfg.samples, cfg.policy_samples, cfg.elites
    if not 0 < E <= M + MPI:
        raise ValueError("elites must be in 1..=samples + policy_samples")
    if MPI < 1:
        raise ValueError("policy_samples must be at least 1 (copy 0 is the cloned reference)")
    alpha_r = jnp.asarray(cfg.alphas[:4], jnp.float32)
    alpha_clone, alpha_gait = cfg.alphas[4], cfg.alphas[5]
    discounts = [cfg.gamma**k for k in range(H + 1)]

    def plan(params, inputs, key):
        mean, std, clip = params["obs_mean"], params["obs_std"], params["action_clip"]
        o = inputs["obs"]  # raw current observation [73]
        hist = inputs["history"]  # normalised, oldest first [30, 73]
        c_t = inputs["clock"]
        g_prev = inputs["g_prev"]  # [3]
        mu0 = inputs["prev_mean"]  # previous mean, already shifted [H, 15]
        norm = lambda x: (x - mean) / std  # noqa: E731
        freq = o[FREQ]

        def ground(pred, k, g, a_last, a_last2):
            """Writes the known slots into the predicted raw observations pred [B, 73]:
            command/freq/duty from o, gait g, the gait clock advanced k steps, the actions."""
            b = pred.shape[0]
            phi = c_t + freq * DT * k
            th1, th2, th3 = g[:, 0:1], g[:, 1:2], g[:, 2:3]
            offsets = mod1(jnp.concatenate([th2, th1 + th2 + th3, th1, th3], axis=1))
            angle = 2.0 * jnp.pi * (phi + offsets)
            bc = lambda v: jnp.broadcast_to(v, (b, v.shape[-1]))  # noqa: E731
            return jnp.concatenate(
                [
                    pred[:, 0:9],  # gravity, body rates, the estimate: predicted
                    bc(o[COMMAND]),
                    g,
                    bc(o[FREQ : DUTY + 1]),
                    jnp.sin(angle),
                    jnp.cos(angle),
                    pred[:, JOINTS],
                    bc(a_last),
                    bc(a_last2),
                ],
                axis=1,
            )

        def step(pred, k, a, g, g_last, a_last, a_last2, a_cloned_k):
            """One model step of a batch: grounded obs, reward r_k and the next prediction."""
            x = ground(pred, k, g, a_last, a_last2)
            z = jnp.concatenate([norm(x), a], axis=1)
            delta = mlp(params["dynamics"], activations["dynamics"], z)
            terms = mlp(params["reward"], activations["reward"], z)
            r = terms @ alpha_r
            r = r - alpha_clone * jnp.sum((a - a_cloned_k) ** 2, axis=1)
            r = r - alpha_gait * jnp.sum(wrap_half(g - g_last) ** 2, axis=1)
            nxt = jnp.concatenate(
                [x[:, 0:9] + delta[:, 0:9], x[:, 9:25], x[:, JOINTS] + delta[:, 9:], x[:, 49:]],
                axis=1,
            )
            return nxt, r

        def terminal(pred, g, a_last, a_last2):
            x = ground(pred, H, g, a_last, a_last2)
            # One return per reward term, weighed with the running reward's alphas.
            return mlp(params["value"], activations["value"], norm(x)) @ alpha_r

        # 1. Warm start: MPI policy copies through the dynamics; copy 0 is noise-free.
        key, k_pi = jax.random.split(key)
        eps_pi = cfg.sigma_policy * jax.random.normal(k_pi, (H, MPI, ACT))
        eps_pi = eps_pi.at[:, 0].set(0.0).at[0].set(0.0)
        frames = jnp.broadcast_to(hist, (MPI, HISTORY, OBS))
        pred = jnp.broadcast_to(o, (MPI, OBS))
        a_last = jnp.broadcast_to(o[ACTION], (MPI, ACT))
        a_last2 = jnp.broadcast_to(o[LAST_ACTION], (MPI, ACT))
        g_pi = jnp.broadcast_to(g_prev, (MPI, GAIT))
        ret_pi = jnp.zeros((MPI,))
        a_pi = []
        for k in range(H):
            a = mlp(params["policy"], activations["policy"], frames.reshape(MPI, HISTORY * OBS))
            a = jnp.clip(a + eps_pi[k], -clip, clip)
            # copy 0's own action is its reference, so its divergence term is zero
            pred, r = step(pred, k, a, g_pi, g_pi, a_last, a_last2, a[0])
            ret_pi = ret_pi + discounts[k] * r
            a_last2, a_last = a_last, a
            a_pi.append(a)
            if k + 1 < H:
                new = norm(ground(pred, k + 1, g_pi, a_last, a_last2))
                frames = jnp.concatenate([frames[:, 1:], new[:, None]], axis=1)
        ret_pi = ret_pi + discounts[H] * terminal(pred, g_pi, a_last, a_last2)
        a_pi = jnp.stack(a_pi, axis=1)  # [MPI, H, 12]
        a_cloned = a_pi[0]  # [H, 12]
        x_pi = jnp.concatenate([a_pi, jnp.broadcast_to(g_prev, (MPI, H, GAIT))], axis=2)

        def returns(x):
            """Discounted return of candidates x [B, H, 15] (actions clipped, gaits wrapped)."""
            b = x.shape[0]
            pred = jnp.broadcast_to(o, (b, OBS))
            a_last = jnp.broadcast_to(o[ACTION], (b, ACT))
            a_last2 = jnp.broadcast_to(o[LAST_ACTION], (b, ACT))
            g_last = jnp.broadcast_to(g_prev, (b, GAIT))
            ret = jnp.zeros((b,))
            for k in range(H):
                a, g = x[:, k, :ACT], x[:, k, ACT:]
                pred, r = step(pred, k, a, g, g_last, a_last, a_last2, a_cloned[k])
                ret = ret + discounts[k] * r
                a_last2, a_last, g_last = a_last, a, g
            return ret + discounts[H] * terminal(pred, g_last, a_last, a_last2)

        # 2. Initial distribution.
        sigma0 = jnp.concatenate(
            [
                jnp.full((H, ACT), cfg.sigma_init_action, jnp.float32),
                jnp.full((H, GAIT), cfg.sigma_init_gait, jnp.float32),
            ],
            axis=1,
        )

        # 3.-5. Iterations: sample, evaluate, refit on the elites, momentum.
        key, k_iter, k_out = jax.random.split(key, 3)

        def iteration(i, carry):
            mu, sigma = carry
            eps = jax.random.normal(jax.random.fold_in(k_iter, i), (M, H, D))
            x = mu + sigma * eps
            x = jnp.concatenate(
                [jnp.clip(x[..., :ACT], -clip, clip), mod1(x[..., ACT:])], axis=2
            )
            cand = jnp.concatenate([x, x_pi], axis=0)
            ret = jnp.concatenate([returns(x), ret_pi], axis=0)
            top, idx = jax.lax.top_k(ret, E)
            xe = cand[idx]  # [E, H, 15]
            w = jnp.exp(cfg.temperature * (top - top[0]))
            w = (w / jnp.sum(w))[:, None, None]
            xa = xe[..., :ACT]
            mu_a = jnp.sum(w * xa, axis=0)
            sd_a = jnp.sqrt(jnp.sum(w * (xa - mu_a) ** 2, axis=0))
            dev = wrap_half(xe[..., ACT:] - mu[:, ACT:])  # around the previous mean
            md = jnp.sum(w * dev, axis=0)
            sd_g = jnp.sqrt(jnp.sum(w * (dev - md) ** 2, axis=0))
            sd = jnp.clip(jnp.concatenate([sd_a, sd_g], axis=1), cfg.sigma_min, cfg.sigma_max)
            mu_new = jnp.concatenate(
                [
                    cfg.beta * mu_a + (1.0 - cfg.beta) * mu[:, :ACT],
                    mod1(mu[:, ACT:] + cfg.beta * md),  # beta*mu_elite + (1-beta)*mu on the circle
                ],
                axis=1,
            )
            return mu_new, cfg.beta * sd + (1.0 - cfg.beta) * sigma

        carry = (mu0, sigma0)
        if loop == "fori":
            carry = jax.lax.fori_loop(0, N, iteration, carry)
        else:
            for i in range(N):
                carry = iteration(i, carry)
        mu, sigma = carry

        # 6. Output: sampled first action, mean gait, the mean shifted by one step.
        n0 = jax.random.normal(k_out, (ACT,))
        action = jnp.clip(mu[0, :ACT] + sigma[0, :ACT] * n0, -clip, clip)
        gait = mod1(mu[0, ACT:])
        new_mean = jnp.concatenate([mu[1:], mu[-1:]], axis=0)
        return action, gait, new_mean

    return jax.jit(plan)


def make_inputs(params, cfg):
    """A plausible observation (gravity (0, 0, -1), zeros elsewhere), 30 copies of its
    normalised value as history, clock phase 0, trot g_prev and a zero previous mean."""
    obs = np.zeros(OBS, np.float32)
    obs[GRAVITY] = (0.0, 0.0, -1.0)
    normed = (obs - params["obs_mean"]) / params["obs_std"]
    return {
        "obs": obs,
        "history": np.tile(normed, (HISTORY, 1)).astype(np.float32),
        "clock": np.float32(0.0),
        "g_prev": np.asarray([0.5, 0.0, 0.0], np.float32),
        "prev_mean": np.zeros((cfg.horizon, D), np.float32),
    }


def main():
    ap = argparse.ArgumentParser(description="JAX reference MPPI planner benchmark")
    ap.add_argument("--weights", required=True, help="weights directory (manifest.toml)")
    ap.add_argument("--profile", choices=["paper", "realtime"], default="paper")
    ap.add_argument("--horizon", type=int)
    ap.add_argument("--iterations", type=int)
    ap.add_argument("--samples", type=int)
    ap.add_argument("--policy-samples", type=int)
    ap.add_argument("--elites", type=int)
    ap.add_argument("--plans", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--loop",
        choices=["fori", "unroll"],
        default="fori",
        help="iteration loop inside jit: lax.fori_loop (default: as fast as the unrolled loop "
        "when measured side by side, and compiles about 3x faster) or an unrolled Python loop",
    )
    args = ap.parse_args()

    cfg = PAPER
    overrides = {
        "horizon": args.horizon,
        "iterations": args.iterations,
        "samples": args.samples,
        "policy_samples": args.policy_samples,
        "elites": args.elites,
    }
    if args.profile == "realtime":
        missing = [k for k, v in overrides.items() if v is None]
        if missing:
            ap.error("profile realtime needs --" + ", --".join(m.replace("_", "-") for m in missing))
        cfg = replace(cfg, **overrides)
    elif any(v is not None for v in overrides.values()):
        ap.error("--horizon/--iterations/--samples/--policy-samples/--elites are for realtime")
    if args.plans < 1 or args.warmup < 0:
        ap.error("--plans must be >= 1 and --warmup >= 0")

    try:
        params_np, activations = load_weights(args.weights, cfg.gamma)
    except (ValueError, KeyError) as e:
        print(f"planner_jax: weights {args.weights}: {e}", file=sys.stderr)
        sys.exit(2)
    params = jax.device_put(params_np)
    inputs = jax.device_put(make_inputs(params_np, cfg))
    plan = make_plan(cfg, activations, loop=args.loop)

    keys = list(jax.random.split(jax.random.PRNGKey(args.seed), args.warmup + args.plans))
    t0 = time.perf_counter()
    plan = plan.lower(params, inputs, keys[0]).compile()
    compile_s = time.perf_counter() - t0

    times = []
    for i, key in enumerate(keys):
        t = time.perf_counter_ns()
        action, gait, new_mean = plan(params, inputs, key)
        jax.block_until_ready((action, gait, new_mean))
        dt = time.perf_counter_ns() - t
        if i >= args.warmup:
            times.append(dt / 1e6)
        inputs["prev_mean"] = new_mean  # warm start of the next plan, as the daemon does
    if not np.all(np.isfinite(np.asarray(action))) or not np.all(np.isfinite(np.asarray(gait))):
        print("planner_jax: non-finite plan output", file=sys.stderr)
        sys.exit(1)

    t = np.asarray(times)
    result = {
        "framework": "jax",
        "jax_version": jax.__version__,
        "profile": args.profile,
        "H": cfg.horizon,
        "N": cfg.iterations,
        "M": cfg.samples,
        "M_pi": cfg.policy_samples,
        "elites": cfg.elites,
        "loop": args.loop,
        "plans": args.plans,
        "p50_ms": float(np.percentile(t, 50)),
        "p99_ms": float(np.percentile(t, 99)),
        "p999_ms": float(np.percentile(t, 99.9)),
        "mean_ms": float(t.mean()),
        "min_ms": float(t.min()),
        "max_ms": float(t.max()),
        "compile_s": compile_s,
        "sample_steps": (cfg.policy_samples + cfg.iterations * cfg.samples) * cfg.horizon,
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
