"""cobrax.mathx.tie_to: values unchanged; under vmap every array leaf comes out batched (so
lax.scan's batching rule needs one pass over the step body instead of a fixpoint), which is
what cut tracing of the calibration's Jacobian program 2x (benchmarks/trace_calibration.py)."""

import jax
import jax.numpy as jnp
import numpy as np

from cobrax.mathx import tie_to

TREE = {
    "f": jnp.array([1.5, -0.0, jnp.inf]),
    "i": jnp.array([3, -2], jnp.int32),
    "b": jnp.array([True, False]),
    "np": np.array([2.0, 4.0]),
    "py": 7,
}
SOURCE = {"k": jnp.array([2.0, jnp.inf]), "n": jnp.int32(4)}  # inf bounds must not poison it


def test_values_and_dtypes_unchanged():
    out = tie_to(TREE, SOURCE)
    for k in ("f", "i", "b", "np"):
        np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(TREE[k]))
        assert jnp.result_type(out[k]) == jnp.result_type(TREE[k])
    assert out["py"] == 7
    assert tie_to(TREE, {"n": jnp.int32(1)}) is TREE  # no floating source leaf: nothing to tie


def test_every_array_leaf_batched_under_vmap():
    batched = {"k": jnp.array([[2.0, 1.0], [3.0, 1.0], [4.0, jnp.inf]]), "n": jnp.int32(4)}
    out = jax.vmap(lambda s: tie_to(TREE, s), in_axes=({"k": 0, "n": None},))(batched)
    for k in ("f", "i", "b", "np"):
        assert out[k].shape == (3, *np.shape(TREE[k])), k
        np.testing.assert_array_equal(np.asarray(out[k][2]), np.asarray(TREE[k]))


def test_float_leaves_carry_a_zero_tangent():
    t = {"k": jnp.array([1.0, 1.0]), "n": np.zeros((), jax.dtypes.float0)}
    _, tan = jax.jvp(lambda s: tie_to(TREE, s), (SOURCE,), (t,))
    np.testing.assert_array_equal(np.asarray(tan["f"]), 0.0)
