"""CobraEnv (Brax Env API, rigid ground, few substeps) and the gait-parameter optimiser."""

import brax.envs
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training

from cobrax.brax_env import CobraEnv
from cobrax.config import load_config
from cobrax.gait_opt import GaitBounds, displacement_per_cycle, make_gait_optimizer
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


@pytest.fixture(scope="module")
def wrapped(env):
    """brax.envs.training.wrap (Vmap + Episode + AutoReset, what PPO uses), episodes of 3 steps;
    jitted once for the module (2 worlds)."""
    w = brax_training.wrap(env, episode_length=3)
    return w, jax.jit(w.reset), jax.jit(w.step)


def test_jit_vmap_round_trip_and_auto_reset(env, wrapped):
    """Under brax's training wrappers (vmapped) reset/step equal the single-env jitted step;
    shapes, finiteness, the servo rate limit; a NaN state → done with finite observation and
    zero reward; episodes end at the episode length and auto-reset."""
    _, wreset, wstep = wrapped
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    acts = jnp.stack([jnp.full(NJ, 0.5), jnp.linspace(-1.0, 1.0, NJ)])
    step = jax.jit(env.step)
    vs = wreset(keys)
    assert vs.obs.shape == (2, env.observation_size)
    s = jax.tree.map(lambda x: x[1], vs)
    for _ in range(2):
        vs = wstep(vs, acts)
        s = step(s, acts[1])
    assert vs.reward.shape == (2,) and np.all(np.isfinite(vs.reward))
    assert np.all(np.asarray(vs.done) == 0)
    np.testing.assert_allclose(s.obs, vs.obs[1], rtol=1e-5, atol=1e-6)
    # the previous action is the observation's tail
    np.testing.assert_allclose(s.obs[-NJ:], acts[1])
    # the servo set-point moves toward the command at the speed bound (3.1 rad/s)
    step_max = 2 * N_SUB * 3.1e-3
    expect = np.clip(np.asarray(acts[1]) * np.pi / 2, -step_max, step_max)
    np.testing.assert_allclose(s.pipeline_state.sim.target, expect, atol=1e-6)
    assert set(s.metrics) >= {"forward_speed", "torque_penalty"}
    d = s.pipeline_state.sim.data
    bad = s.pipeline_state._replace(
        sim=s.pipeline_state.sim._replace(data=d.replace(qvel=d.qvel.at[0].set(jnp.nan)))
    )
    b = step(s.replace(pipeline_state=bad), acts[1])
    assert float(b.done) == 1.0 and float(b.reward) == 0.0
    assert np.all(np.isfinite(b.obs))
    # training wrappers: the 3-step episode ends at step 3 and restarts by itself at step 4
    dones = [np.asarray(vs.done)]
    for _ in range(2):
        vs = wstep(vs, acts)
        dones.append(np.asarray(vs.done))
        assert np.all(np.isfinite(vs.reward))
    np.testing.assert_array_equal(np.stack(dones)[:, 0], [0, 1, 0])
    np.testing.assert_array_equal(np.asarray(vs.info["steps"]), [1, 1])
    assert "forward_speed" in vs.info["episode_metrics"]


@pytest.fixture(scope="module")
def small_sim():
    """A 0.4 s rollout of the 6-link robot at a 1 Hz gait (compile time stays small)."""
    return make_simulation(
        load_config(
            CONFIG,
            SMALL
            + [
                "sim.duration=0.4",
                "sim.log_rate=100",
                "gait.t_settle=0",
                "gait.t_ramp=0.1",
                "gait.freq=1.0",
            ],
        )
    )


@pytest.fixture(scope="module")
def analytic_opt(small_sim):
    """(init, jitted train_step, to_gait) of the reverse-mode optimiser, compiled once."""
    init, train_step, to_gait = make_gait_optimizer(
        small_sim, GaitBounds(freq=(1.0, 1.0)), 90.0, 0.1, learning_rate=0.2, checkpoint=False
    )
    return init, jax.jit(train_step), to_gait


@pytest.mark.slow
def test_gait_optimizer_reduces_loss(small_sim, analytic_opt):
    """A few adam steps on bounded gait parameters (gradients through a 0.4 s rollout of a
    6-link robot, to keep compile time small) reduce −displacement per cycle by a clear margin
    (measured: 0.013 → −0.244 in 4 steps; asserted: a drop of at least 0.1)."""
    s = small_sim
    init, ts, to_gait = analytic_opt
    st = init(s.params.gait)
    losses = []
    for _ in range(4):
        st, m = ts(st)
        losses.append(float(m["loss"]))
    assert np.all(np.isfinite(losses))
    assert losses[-1] < losses[0] - 0.1, losses
    g = to_gait(st.z)
    assert float(g.freq) == pytest.approx(1.0)  # a fixed range stays fixed
    assert 0.0 <= float(g.amp_pitch) <= np.deg2rad(60.0) + 1e-6
    # a whole-cycle window: n_cycles cycles after t_start at the gait's own frequency (1 Hz here,
    # log at 100 Hz: 0.15 cycles = samples 10 → 25), divided by the cycles actually spanned
    p = s.params._replace(gait=g)
    d, log = jax.jit(
        lambda p: displacement_per_cycle(s.model, p, s.qpos0, 90.0, 0.1, False, n_cycles=0.15)
    )(p)
    com, t = np.asarray(log.com), np.asarray(log.t)
    np.testing.assert_allclose(float(d), (com[25, 1] - com[10, 1]) / (t[25] - t[10]), rtol=1e-4)


@pytest.mark.slow
@pytest.mark.run_bound  # antithetic pairs of rollouts: 28 s optimised, 52 s at level 0
def test_smoothed_gradient_matches_analytic_on_smooth_ground(small_sim, analytic_opt):
    """On rigid ground the loss is smooth, so at a small smoothing scale the antithetic estimator
    of the smoothed gradient agrees with reverse mode (cosine and norm, 128 pairs; its error
    shrinks as sqrt(dim / pairs)), and smoothed adam steps reduce the loss as well."""
    s, b = small_sim, GaitBounds(freq=(1.0, 1.0))
    init, step_a, _ = analytic_opt
    init_s, step_s, _ = make_gait_optimizer(
        s, b, 90.0, 0.1, 0.2, checkpoint=False, gradient="smoothed", sigma=1e-3, pairs=128
    )
    step_s = jax.jit(step_s)
    st = init(s.params.gait)
    _, ma = step_a(st)
    st, ms = step_s(init_s(s.params.gait))
    ga, gs = np.asarray(ma["grad"]), np.asarray(ms["grad"])
    cos = ga @ gs / (np.linalg.norm(ga) * np.linalg.norm(gs))
    assert cos > 0.85, (cos, ga, gs)
    assert 0.6 < np.linalg.norm(gs) / np.linalg.norm(ga) < 1.6
    assert float(ms["loss"]) == pytest.approx(float(ma["loss"]), rel=1e-3)  # vmapped, float32
    losses = [float(ms["loss"])]
    for _ in range(3):
        st, m = step_s(st)
        losses.append(float(m["loss"]))
    assert np.all(np.isfinite(losses)) and np.isfinite(float(m["smoothed_loss"]))
    assert losses[-1] < losses[0] - 0.1, losses


def test_gait_optimizer_rejects_bad_estimator(small_sim):
    with pytest.raises(ValueError, match="gradient"):
        make_gait_optimizer(small_sim, GaitBounds(), 90.0, 0.1, gradient="es")
    with pytest.raises(ValueError, match="sigma"):
        make_gait_optimizer(small_sim, GaitBounds(), 90.0, 0.1, gradient="smoothed", sigma=0.0)
