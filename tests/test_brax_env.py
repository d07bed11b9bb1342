"""CobraEnv (Brax Env API, rigid ground, few substeps) and the gait-parameter optimiser."""

import brax.envs
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training

from cobrax.brax_env import CobraEnv, GaitBounds, make_gait_optimizer
from cobrax.config import load_config
from cobrax.simulate import make_simulation

CONFIG = "configs/sidewinding_rigid.yaml"
N_SUB = 2
# The compiled tests use a 6-link, 5-joint robot on the same rigid ground: compile time grows with
# the number of links (MJX unrolls the body tree), and the env code does not depend on it.
SMALL = ["robot.n_links=6", "robot.length=0.85", "robot.mass=3.0"]
NJ = 5


@pytest.fixture(scope="module")
def env():
    return CobraEnv(config=CONFIG, overrides=SMALL, n_substeps=N_SUB)


def test_sizes_and_registry():
    full = CobraEnv(config=CONFIG, n_substeps=N_SUB)
    assert full.action_size == 11
    assert full.observation_size == 11 + 11 + 4 + 1 + 3 + 11
    assert full.backend == "mjx"
    assert full.dt == pytest.approx(N_SUB * 1e-3)
    g = brax.envs.get_environment(
        "cobra", simulation=full.simulation, action_mode="gait", n_substeps=N_SUB
    )
    assert isinstance(g, CobraEnv)
    assert g.action_size == 4 + 11 and g.observation_size == 30 + 15
    with pytest.raises(ValueError, match="action_mode"):
        CobraEnv(simulation=full.simulation, action_mode="torque")


def test_jit_vmap_round_trip(env):
    """vmapped reset/step equal the single-env jitted ones; shapes, finiteness; NaN → done."""
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    acts = jnp.stack([jnp.full(NJ, 0.5), jnp.linspace(-1.0, 1.0, NJ)])
    step = jax.jit(env.step)
    vstep = jax.jit(jax.vmap(env.step))
    vreset = jax.jit(jax.vmap(env.reset))
    vs = vreset(keys)
    assert vs.obs.shape == (2, env.observation_size)
    for _ in range(3):
        vs = vstep(vs, acts)
    assert vs.reward.shape == (2,) and np.all(np.isfinite(vs.reward))
    assert np.all(np.asarray(vs.done) == 0)
    s = jax.tree.map(lambda x: x[1], vreset(keys))
    for _ in range(3):
        s = step(s, acts[1])
    np.testing.assert_allclose(s.obs, vs.obs[1], rtol=1e-5, atol=1e-6)
    # the previous action is the observation's tail
    np.testing.assert_allclose(s.obs[-NJ:], acts[1])
    # the servo set-point moves toward the command at the speed bound (3.1 rad/s)
    step_max = 3 * N_SUB * 3.1e-3
    expect = np.clip(np.asarray(acts[1]) * np.pi / 2, -step_max, step_max)
    np.testing.assert_allclose(s.pipeline_state.sim.target, expect, atol=1e-6)
    assert set(s.metrics) >= {"forward_speed", "torque_penalty"}
    # a blown-up state ends the episode with a finite observation and zero reward
    d = s.pipeline_state.sim.data
    bad = s.pipeline_state._replace(
        sim=s.pipeline_state.sim._replace(data=d.replace(qvel=d.qvel.at[0].set(jnp.nan)))
    )
    b = step(s.replace(pipeline_state=bad), acts[1])
    assert float(b.done) == 1.0 and float(b.reward) == 0.0
    assert np.all(np.isfinite(b.obs))


def test_brax_training_wrappers_auto_reset(env):
    """brax.envs.training.wrap (Vmap + Episode + AutoReset, what PPO uses): episodes of 3 steps
    restart by themselves, rewards stay finite."""
    w = brax_training.wrap(env, episode_length=3)
    reset, step = jax.jit(w.reset), jax.jit(w.step)
    s = reset(jax.random.split(jax.random.PRNGKey(1), 2))
    obs0 = np.asarray(s.obs)
    a = jnp.full((2, env.action_size), 0.8)
    dones, rewards = [], []
    for _ in range(4):
        s = step(s, a)
        dones.append(np.asarray(s.done))
        rewards.append(np.asarray(s.reward))
    assert np.all(np.isfinite(rewards))
    np.testing.assert_array_equal(np.stack(dones)[:, 0], [0, 0, 1, 0])
    assert np.asarray(s.info["steps"])[0] == 1
    # step 3 ended the episode: auto-reset put the first observation back, step 4 moved on
    assert not np.allclose(np.asarray(s.obs), obs0)
    assert "forward_speed" in s.info["episode_metrics"]


def test_gait_optimizer_reduces_loss():
    """A few adam steps on bounded gait parameters (gradients through a 0.5 s rollout of a
    6-link robot, to keep compile time small) reduce −displacement per cycle by a clear margin
    (measured: 0.083 → −0.16 in 5 steps)."""
    s = make_simulation(
        load_config(
            CONFIG,
            SMALL
            + [
                "sim.duration=0.5",
                "sim.log_rate=100",
                "gait.t_settle=0",
                "gait.t_ramp=0.1",
                "gait.freq=1.0",
            ],
        )
    )
    init, train_step, to_gait = make_gait_optimizer(
        s, GaitBounds(freq=(1.0, 1.0)), 90.0, 0.1, learning_rate=0.2, checkpoint=False
    )
    st = init(s.params.gait)
    ts = jax.jit(train_step)
    losses = []
    for _ in range(5):
        st, m = ts(st)
        losses.append(float(m["loss"]))
    assert np.all(np.isfinite(losses))
    assert losses[-1] < losses[0] - 0.1, losses
    g = to_gait(st.z)
    assert float(g.freq) == pytest.approx(1.0)  # a fixed range stays fixed
    assert 0.0 <= float(g.amp_pitch) <= np.deg2rad(60.0) + 1e-6
