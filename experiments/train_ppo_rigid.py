"""PPO (brax.training) on CobraEnv over rigid ground: move the COM along the heading.

    python experiments/train_ppo_rigid.py --quick            # CPU, a few PPO iterations (~minutes)
    python experiments/train_ppo_rigid.py                    # full settings, for a GPU
    python experiments/train_ppo_rigid.py --action-mode gait # policy outputs gait parameters
    python experiments/train_ppo_rigid.py --replay OUT/ppo_params.npz   # roll the policy out

Writes to ``--out``: ``ppo_params.npz`` (normaliser, policy, value params as the flat leaves of
their pytree, no pickle), ``ppo_run.json`` (env and PPO settings, learning curve: enough to
rebuild the networks and the env), ``learning_curve.png``.

Replay: ``--replay PATH`` rebuilds the env from the ``ppo_run.json`` beside PATH, the networks
with ``ppo_networks.make_ppo_networks`` (same observation normaliser) and runs the deterministic
policy for one episode, printing the COM displacement along the heading. In your own code::

    nets = ppo_networks.make_ppo_networks(env.observation_size, env.action_size,
                                          preprocess_observations_fn=running_statistics.normalize)
    params = load_params(path, template_params(env, nets))   # this module's helpers
    policy = ppo_networks.make_inference_fn(nets)(params, deterministic=True)
    action, _ = policy(state.obs, key)
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import cobrax  # noqa: E402,F401  (XLA CPU flags before JAX starts)

# isort: split
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from brax.training.acme import running_statistics  # noqa: E402
from brax.training.agents.ppo import networks as ppo_networks  # noqa: E402
from brax.training.agents.ppo import train as ppo  # noqa: E402

from cobrax import io  # noqa: E402
from cobrax.brax_env import CobraEnv  # noqa: E402

CONFIG = "configs/sidewinding_rigid.yaml"

if not hasattr(jax, "device_put_replicated"):
    # brax 0.14.2's PPO still calls jax.device_put_replicated, which jax 0.10 removed from the
    # public namespace; the implementation is still there.
    from jax._src import api as _jax_api

    jax.device_put_replicated = _jax_api.device_put_replicated
QUICK = dict(
    num_timesteps=2 * 8 * 4 * 10,
    num_evals=3,
    episode_length=50,
    num_envs=8,
    batch_size=8,
    num_minibatches=4,
    unroll_length=10,
    num_updates_per_batch=2,
    num_eval_envs=8,
    hidden=(32, 32),
)
FULL = dict(
    num_timesteps=20_000_000,
    num_evals=20,
    episode_length=500,
    num_envs=2048,
    batch_size=1024,
    num_minibatches=32,
    unroll_length=20,
    num_updates_per_batch=4,
    num_eval_envs=128,
    hidden=(128, 128, 128, 128),
)


def make_env(a_mode: str, n_substeps: int, heading_deg: float) -> CobraEnv:
    return CobraEnv(
        config=CONFIG,
        overrides=["output.plot=false"],
        action_mode=a_mode,
        n_substeps=n_substeps,
        heading_deg=heading_deg,
    )


def make_networks(env: CobraEnv, hidden):
    return functools.partial(
        ppo_networks.make_ppo_networks,
        policy_hidden_layer_sizes=tuple(hidden),
        value_hidden_layer_sizes=tuple(hidden),
    )


def train(a):
    s = dict(QUICK if a.quick else FULL)
    hidden = s.pop("hidden")
    env = make_env(a.action_mode, a.n_substeps, a.heading_deg)
    print(
        f"CobraEnv rigid, {a.action_mode}: obs {env.observation_size}, act {env.action_size}, "
        f"{a.n_substeps} substeps/step (control {1 / env.dt:g} Hz), settings {s}",
        flush=True,
    )
    curve, t0 = [], time.perf_counter()

    def progress(step, metrics):
        r = float(metrics.get("eval/episode_reward", np.nan))
        v = float(metrics.get("eval/episode_forward_speed", np.nan)) / s["episode_length"]
        curve.append({"step": int(step), "reward": r, "forward_speed": v,
                      "wall_s": time.perf_counter() - t0})  # fmt: skip
        print(f"  step {step:>9d}  eval reward {r:9.3f}  mean forward speed {v:+.4f} m/s  "
              f"({time.perf_counter() - t0:6.1f} s)", flush=True)  # fmt: skip

    make_policy, params, _ = ppo.train(
        environment=env,
        network_factory=make_networks(env, hidden),
        normalize_observations=True,
        reward_scaling=1.0,
        discounting=0.97,
        learning_rate=3e-4,
        entropy_cost=1e-3,
        seed=a.seed,
        progress_fn=progress,
        **s,
    )
    os.makedirs(a.out, exist_ok=True)
    path = os.path.join(a.out, "ppo_params.npz")
    save_params(path, params)
    run = {"config": CONFIG, "action_mode": a.action_mode, "n_substeps": a.n_substeps,
           "heading_deg": a.heading_deg, "hidden": list(hidden), "settings": s,
           "curve": curve, "wall_s": time.perf_counter() - t0}  # fmt: skip
    io.write_json(os.path.join(a.out, "ppo_run.json"), run)
    plot(curve, os.path.join(a.out, "learning_curve.png"))
    print(f"saved {path} (replay: python {sys.argv[0]} --replay {path})")


def plot(curve, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([c["step"] for c in curve], [c["reward"] for c in curve], "o-")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("eval episode reward")
    ax.set_title("PPO, CobraEnv on rigid ground")
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


def save_params(path, params):
    """(normaliser, policy, value) params as the flat leaves of the pytree in an ``.npz`` (no
    pickle: brax.io.model pickles), written atomically."""
    leaves = jax.tree.leaves(params)
    io.write_npz(path, **{f"leaf_{i:04d}": np.asarray(x) for i, x in enumerate(leaves)})


def template_params(env, nets):
    """A freshly initialised (normaliser, policy, value) tuple: the structure to restore into."""
    from brax.training import acme

    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    spec = acme.specs.Array((env.observation_size,), jnp.float32)
    return (running_statistics.init_state(spec), nets.policy_network.init(k1),
            nets.value_network.init(k2))  # fmt: skip


def load_params(path, template):
    with np.load(path, allow_pickle=False) as z:
        leaves = [z[f"leaf_{i:04d}"] for i in range(len(z.files))]
    ref, treedef = jax.tree.flatten(template)
    if len(ref) != len(leaves) or any(np.shape(r) != x.shape for r, x in zip(ref, leaves)):
        raise ValueError(f"{path}: parameters do not match this network (hidden sizes?)")
    return jax.tree.unflatten(treedef, [jnp.asarray(x) for x in leaves])


def replay(path, steps):
    with open(os.path.join(os.path.dirname(path), "ppo_run.json")) as f:
        run = json.load(f)
    env = make_env(run["action_mode"], run["n_substeps"], run["heading_deg"])
    nets = make_networks(env, run["hidden"])(
        env.observation_size,
        env.action_size,
        preprocess_observations_fn=running_statistics.normalize,
    )
    params = load_params(path, template_params(env, nets))
    policy = ppo_networks.make_inference_fn(nets)(params, deterministic=True)
    step, pol = jax.jit(env.step), jax.jit(policy)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    com0, ret = np.asarray(state.pipeline_state.com), 0.0
    key = jax.random.PRNGKey(1)
    for _ in range(steps or run["settings"]["episode_length"]):
        act, _ = pol(state.obs, key)
        state = step(state, act)
        ret += float(state.reward)
    d = np.asarray(state.pipeline_state.com) - com0
    h = np.deg2rad(run["heading_deg"])
    fwd = float(d[0] * np.cos(h) + d[1] * np.sin(h))
    print(f"replay: return {ret:.3f}, COM displacement along heading {fwd:+.4f} m, done "
          f"{float(state.done):g}, final action {np.round(np.asarray(act), 2)}")  # fmt: skip
    return jnp.asarray(fwd)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny CPU settings")
    ap.add_argument("--action-mode", default="joint_targets", choices=["joint_targets", "gait"])
    ap.add_argument("--n-substeps", type=int, default=20, help="1 ms steps per env step")
    ap.add_argument("--heading-deg", type=float, default=90.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/ppo_rigid")
    ap.add_argument("--replay", metavar="PARAMS", help="roll out saved params instead")
    ap.add_argument("--replay-steps", type=int, default=0)
    a = ap.parse_args()
    if a.replay:
        replay(a.replay, a.replay_steps)
    else:
        train(a)


if __name__ == "__main__":
    main()
