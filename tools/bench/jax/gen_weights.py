"""Writes a random weights directory in the format of `gaitd-weights random --out DIR`.

For testing the JAX reference planner without the Rust tool: `DIR/manifest.toml` plus
`DIR/weights.safetensors` with `{net}.{i}.weight` [out, in] and `{net}.{i}.bias` [out]
(float32), layer sizes and activations as the planner's networks. The values are random
(He-scaled normal weights, small biases); only the shapes and the format matter.

    python gen_weights.py --out DIR [--seed 0]
"""

import argparse
import pathlib

import numpy as np
from safetensors.numpy import save_file

OBS = 70
ACT = 12
HISTORY = 30
NETWORKS = {
    "policy": [HISTORY * OBS, 256, 128, ACT],
    "dynamics": [OBS + ACT, 256, 128, OBS],
    "reward": [OBS + ACT, 256, 128, 4],
    "value": [OBS, 256, 128, 1],
}
TENSORS = "weights.safetensors"
ACTION_CLIP = 10.0


def _floats(values):
    return "[" + ", ".join(repr(float(v)) for v in values) + "]"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=pathlib.Path)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)

    tensors = {}
    for net, sizes in NETWORKS.items():
        for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            w = rng.standard_normal((n_out, n_in)) * np.sqrt(2.0 / n_in)
            if i == len(sizes) - 2:
                w *= 0.1  # small outputs keep the random rollouts bounded
            tensors[f"{net}.{i}.weight"] = w.astype(np.float32)
            tensors[f"{net}.{i}.bias"] = (0.01 * rng.standard_normal(n_out)).astype(np.float32)
    save_file(tensors, str(args.out / TENSORS))

    obs_mean = 0.1 * rng.standard_normal(OBS)
    obs_mean[0:3] = (0.0, 0.0, -1.0)
    obs_std = rng.uniform(0.5, 2.0, OBS)
    lines = [
        "# random weights for testing (tools/bench/jax/gen_weights.py)",
        "format = 1",
        f'tensors = "{TENSORS}"',
        "",
        "[normalisation]",
        f"obs_mean = {_floats(obs_mean)}",
        f"obs_std = {_floats(obs_std)}",
        "",
        "[control]",
        f"action_clip = {ACTION_CLIP!r}",
    ]
    for net, sizes in NETWORKS.items():
        acts = ["elu"] * (len(sizes) - 2) + ["identity"]
        lines += [
            "",
            f"[networks.{net}]",
            "sizes = [" + ", ".join(str(s) for s in sizes) + "]",
            "activations = [" + ", ".join(f'"{a}"' for a in acts) + "]",
        ]
    (args.out / "manifest.toml").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
