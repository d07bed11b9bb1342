"""Parametric-bootstrap intervals (docs/calibration.md §6): the fit repeated on recordings
synthesised at the estimate.

On a rough loss (SCM over seconds: nodes enter and leave footprints at discrete steps) the
curvature of χ² at the estimate does not describe how far the estimate moves with the noise:
the minimum the LM reaches jumps between small dents, and the Laplace and profile intervals,
which read the local shape of one realisation's loss, undercover. The bootstrap measures that
scatter directly. With the estimate û, its residual r̂ and the residual variance σ̂²
(:func:`cobrax.calibrate.uncertainty.identifiability`), each replicate b gets data

    y*_b = y + (r̂ + σ̂ z_b) / scale,   z_b ~ N(0, 1) per residual entry,

i.e. the fitted model's observations (the aligned simulated positions, joint angles and
torques, final heights) plus fresh white noise of the fitted size, in every block of every
target (:func:`replicate_ys`); unfitted coordinates keep their recorded values. Each replicate
is fitted by the same Levenberg–Marquardt and Jacobian program as the fit, from one of the
fit's own initial guesses (so a replicate repeats the procedure that found û, where it stops
on a rough loss included), all replicates in one vmapped batch (:func:`refit`). A fit that began
with a global search (:mod:`cobrax.calibrate.search`) repeats it per replicate first: every
replicate's CMA-ES population is evaluated in one batch (:func:`replicate_losses`) and its LM
starts from the lowest point its search found. In raw (log /
logit) coordinates u, with the finite replicates' estimates u*_b,

    bias = mean(u*) − û,   s = sd(u*),   interval = û − bias ± t·s,
    t = the Student-t quantile of Φ(2) = 0.9772 with B − 1 degrees of freedom

(:func:`bootstrap_interval`; t → 2 as B grows, 2.43 at B = 8), mapped to θ. The bias term
corrects a procedure that stops short toward its start: the replicates stop short in the same
way. Replicates whose loss is not finite or whose ground flagged are left out and counted.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os

import jax
import jax.numpy as jnp
import numpy as np

from cobrax import io
from cobrax.calibrate.lm import TrainState, is_settled, lm_init, lm_update
from cobrax.calibrate.programs import data_signature

#: Φ(2): the one-sided level of a ±2σ interval (nominal coverage 95.45 %)
LEVEL_2SIGMA = 0.9772498680518208


def block_sizes(data, comps) -> list[int]:
    """Residual entries of each block of ``data`` (a list of :class:`~cobrax.calibrate.programs.
    Group`), in the residual's order."""
    out = []
    for g in data:
        for b in g.blocks:
            if b.kind in ("head", "links"):
                out.append(int(b.y.shape[0]) * len(comps))
            else:
                out.append(int(np.prod(b.y.shape)))
    return out


def replicate_ys(data, r_hat, sigma2: float, comps, n_rep: int, seed: int) -> list[np.ndarray]:
    """(per block, in order) the replicates' recorded values (n_rep, *y.shape): y + (r̂ + σ̂ z)/scale
    on the fitted entries (a head or link block's ``comps`` columns; a servo block's angle then
    torque columns, as the residual stacks them; a scan's heights), z standard normal drawn
    from ``seed``. ``r_hat`` (N,): the estimate's residual; ``sigma2``: its variance σ̂² in
    residual units (whitened: the factor on the stated σ's)."""
    r_hat = np.asarray(r_hat, np.float64)
    sizes = block_sizes(data, comps)
    if sum(sizes) != r_hat.size:
        raise ValueError(f"residual of {r_hat.size} entries, the data's blocks have {sum(sizes)}")
    if not (np.isfinite(sigma2) and sigma2 > 0):
        raise ValueError(f"the bootstrap needs a finite residual variance > 0, got {sigma2!r}")
    rng = np.random.default_rng(seed)
    out, k = [], 0
    blocks = [b for g in data for b in g.blocks]
    for b, m in zip(blocks, sizes):
        y = np.asarray(b.y, np.float64)
        scale = np.asarray(b.scale, np.float64)
        e = r_hat[k : k + m][None] + np.sqrt(sigma2) * rng.standard_normal((n_rep, m))
        k += m
        ys = np.repeat(y[None], n_rep, 0)
        if b.kind in ("head", "links"):
            ys[:, :, list(comps)] += e.reshape(n_rep, y.shape[0], len(comps)) / scale
        elif b.kind == "servo":  # the residual stacks every angle row, then every torque row
            ys += np.swapaxes(e.reshape(n_rep, 2, y.shape[0]), 1, 2) / scale
        else:
            ys += e / scale
        out.append(ys)
    return out


def replicate_data(path: str | None, key: str, u_best, make, resume: bool):
    """``(ys, digest)``: the replicates' recorded values (as :func:`replicate_ys`) and a digest of
    them that the bootstrap's saved search and LM state carry. Where ``resume`` finds the ones
    saved at ``path`` for this run (``key``) and this estimate ``u_best``, those (a resumed run on
    a GPU, whose rollouts are not bit-reproducible, so goes on with the data its saved state
    belongs to); else ``make()``, saved at ``path`` (atomically) before any replicate runs."""
    u_best = np.asarray(u_best, np.float64)
    ys = None
    if resume and path is not None and os.path.isfile(path):
        z = io.load_npz(path)
        if str(z.get("key", "")) == key and np.array_equal(z.get("u_best"), u_best):
            ys = [z[f"y{i}"] for i in range(int(z["n"]))]
    if ys is None:
        ys = [np.asarray(y) for y in make()]
        if path is not None:
            io.write_npz(path, key=np.asarray(key), u_best=u_best, n=np.asarray(len(ys)),
                         **{f"y{i}": y for i, y in enumerate(ys)})  # fmt: skip
    h = hashlib.sha256(key.encode())
    for y in ys:
        h.update(np.ascontiguousarray(y, np.float64).tobytes())
    return ys, h.hexdigest()[:16]


def with_ys(data, ys):
    """``data`` with each block's recorded values replaced by ``ys`` (per block, in order)."""
    it = iter(ys)
    return [
        dataclasses.replace(g, blocks=tuple(dataclasses.replace(b, y=next(it)) for b in g.blocks))
        for g in data
    ]


@functools.partial(jax.jit, static_argnums=0)
def replicate_rows(jac, U, ys, data, h):
    """(r, J, flags) of every row b of U (B, P) against its own recorded values ``ys`` (per
    block, leading axis B): the fit's Jacobian program ``jac(U, data, h)`` (a static argument:
    one compile per program and shape) vmapped over the rows."""

    def one(u, y):
        r, J, fl = jac(u[None], with_ys(data, y), h)
        return r[0], J[0], fl[0]

    return jax.vmap(one)(U, ys)


@functools.partial(jax.jit, static_argnums=0)
def replicate_losses(loss_only, X, ys, data):
    """(B, S) losses of every row b's points X[b] (S, P) against its own recorded values
    ``ys`` (per block, leading axis B): the fit's screening program ``loss_only(U, data)`` (a
    static argument) vmapped over the rows (the global search of each replicate)."""
    return jax.vmap(lambda x, y: loss_only(x, with_ys(data, y)))(X, ys)


#: ahead-of-time compiled replicate programs (the jit's own cache does not see them)
_AOT: dict = {}


def compile_replicates(jac, loss_only, data, n_rep: int, n_par: int, population: int, dtype):
    """:func:`replicate_rows` (and, with ``loss_only``, :func:`replicate_losses` for a search of
    ``population`` points) compiled ahead of time for ``n_rep`` replicates of ``data``'s blocks,
    so they can compile while the fit runs (``cobrax.calibrate.programs.COMPILE_AHEAD``).
    Returns ``(rows(U, ys, data, h), losses(X, ys, data) or None)``, cached by the programs and
    shapes."""
    key = (jac, loss_only, n_rep, n_par, population, str(jnp.dtype(dtype)),
           *data_signature(data))  # fmt: skip
    if key not in _AOT:
        spec = lambda *shape: jax.ShapeDtypeStruct(shape, dtype)  # noqa: E731
        ys = [spec(n_rep, *b.y.shape) for g in data for b in g.blocks]
        rows = replicate_rows.lower(jac, spec(n_rep, n_par), ys, data, spec()).compile()
        losses = None
        if loss_only is not None:
            X = spec(n_rep, population, n_par)
            losses = replicate_losses.lower(loss_only, X, ys, data).compile()
        _AOT[key] = (rows, losses)
    return _AOT[key]


def refit(jac_rows, u0, steps: int, tol: float, dof: int | None, progress=None,
          state_path: str | None = None, digest: str = "", resume: bool = False):  # fmt: skip
    """Levenberg–Marquardt from ``u0`` (B, P) raw for every row at once, ``jac_rows(U) ->
    (r, J, flags)`` (host or device arrays, row b against replicate b), at most ``steps``
    iterations; a row stops when it converges (:func:`~cobrax.calibrate.lm.lm_update`'s tests)
    or settles (:func:`~cobrax.calibrate.lm.is_settled` with ``dof`` residual degrees of
    freedom; None: no settle test). Returns (u (B, P) each row's accepted
    point, L (B,) its loss, flagged (B,) bool: a ground flag at the accepted point, iterations).
    ``state_path``: the LM state is saved there after every iteration (atomically, with
    ``digest``, the replicate data it belongs to); ``resume`` continues from a saved state of the
    same ``digest`` and shapes, so a killed bootstrap repeats no iteration.
    """
    U = jnp.asarray(u0)
    B = U.shape[0]
    st = TrainState(
        U, lm_init(U), jnp.asarray(0, jnp.int32), jnp.full((steps, B), jnp.nan, U.dtype)
    )
    flagged = np.zeros(B, bool)
    it = it0 = 0
    done = False
    if resume and state_path is not None and os.path.isfile(state_path):
        z = io.load_npz(state_path)
        leaves, tree = jax.tree.flatten(st)
        saved = [z.get(f"leaf{i}") for i in range(len(leaves))]
        if str(z.get("run", "")) == digest and all(
            a is not None and a.shape == np.shape(b) for a, b in zip(saved, leaves)
        ):
            st = jax.tree.unflatten(tree, [jnp.asarray(a, b.dtype) for a, b in zip(saved, leaves)])
            flagged, it0, done = z["flagged"].astype(bool), int(z["it"]), bool(z["done"])
    it = it0
    for it in range(it0 + 1, steps + 1):
        if done:
            it -= 1
            break
        u_eval = np.asarray(st.u)
        r, J, fl = jac_rows(st.u)
        st = lm_update(st, jnp.asarray(r, U.dtype), jnp.asarray(J, U.dtype), tol)
        took = np.all(np.asarray(st.opt_state.u) == u_eval, axis=1)
        flagged = np.where(took, np.asarray(fl).any(-1), flagged)
        conv = np.asarray(st.opt_state.conv) != 0
        hist, pred = np.asarray(st.history, np.float64), np.asarray(st.opt_state.pred)
        settled = np.array(
            [
                dof is not None and is_settled(hist[:, [k]], it, dof, pred[k]) is not None
                for k in range(B)
            ]
        )
        if progress is not None:
            progress(it, int(conv.sum()), int((settled & ~conv).sum()), B)
        done = bool((conv | settled).all())
        if state_path is not None:
            leaves = {f"leaf{i}": np.asarray(a) for i, a in enumerate(jax.tree.leaves(st))}
            io.write_npz(state_path, **leaves, flagged=flagged, it=np.asarray(it),
                         done=np.asarray(done), run=np.asarray(digest))  # fmt: skip
        if done:
            break
    u = np.asarray(st.opt_state.u, np.float64)
    L = np.asarray(st.opt_state.L, np.float64)
    return u, L, flagged, it


def t_factor(n: int) -> float:
    """The ±2σ-equivalent multiplier of a sample sd from ``n`` values: the Student-t quantile at
    Φ(2) with n − 1 degrees of freedom."""
    from scipy.stats import t as student_t

    return float(student_t.ppf(LEVEL_2SIGMA, n - 1))


def bootstrap_interval(pset, u_hat, u_star, ok) -> dict:
    """The bootstrap's 2σ interval (P, 2) in θ from the estimate ``u_hat`` (P,) raw and the
    replicates' estimates ``u_star`` (B, P) (rows with ``ok`` False left out): û − bias ± t·s
    in raw units (module docstring); NaN-free only with at least 3 usable replicates (else the
    interval is (−inf, inf) clipped to the parameter's bounds, and not identifiable)."""
    u_hat = np.asarray(u_hat, np.float64)
    us = np.asarray(u_star, np.float64)[np.asarray(ok, bool)]
    n = us.shape[0]
    lo_b = np.asarray([s.lo for s in pset.specs], np.float64)
    hi_b = np.asarray([s.hi for s in pset.specs], np.float64)
    if n < 3:
        return dict(interval=np.stack([lo_b, hi_b], 1), used=n, bias_raw=None, sd_raw=None,
                    factor=None, center_raw=None)  # fmt: skip
    bias = us.mean(0) - u_hat
    sd = us.std(0, ddof=1)
    f = t_factor(n)
    center = u_hat - bias
    ends = np.stack([center - f * sd, center + f * sd])  # (2, P) raw
    th = np.asarray(pset.to_physical(jnp.asarray(ends)), np.float64).T  # (P, 2)
    return dict(interval=np.clip(np.sort(th, 1), lo_b[:, None], hi_b[:, None]), used=n,
                bias_raw=bias, sd_raw=sd, factor=f, center_raw=center)  # fmt: skip
