"""Time-invariant uncertain studies on the batched engine: one fixed loop per run.

An :class:`~formjax.Uncertainty` without link failures, noise or saturation
(:attr:`~formjax.Uncertainty.time_invariant`) gives each run a fixed semilinear loop of its
own. :func:`time_invariant_initial` hands such a study to the batched engine as per-run
graphs (:class:`WeightedGraphs`: edge weights) or per-run loops (:class:`PerturbedLoops`:
plant, exosystem and gamma draws, on the exponential kernel), whose draws are those the
fixed-step kernel of :mod:`formjax.uncertainty` gives each run, bit for bit;
:func:`time_invariant_columns` adds the columns that kernel reports.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .dynamics import FormationSystem, Params
from .engine import EngineOptions
from .sampling import InitialConditions, run_key
from .uncertainty_model import (
    UNCERTAINTY_STREAM,
    Realisation,
    Uncertainty,
    _Loop,
    _run_graph_key,
    sample_realisation,
)

__all__ = [
    "PerturbedLoop",
    "PerturbedLoops",
    "WeightedGraphs",
    "runs_batched",
    "time_invariant_columns",
    "time_invariant_initial",
]


class _OnBaseGraphs(eqx.Module):
    """Per-run draws on run i's graph: the draw of the subclass's ``base`` family for run
    i, or a fixed graph when ``base`` is None."""

    def check_feasible(self) -> None:
        """The base family's check (Assumption 4 possible at all)."""
        if self.base is not None:
            self.base.check_feasible()


class WeightedGraphs(_OnBaseGraphs):
    """Per-run graphs with the edge weights of :attr:`Uncertainty.edge_weights`.

    Run i's graph is ``base``'s draw for run i (or the fixed ``adjacency`` when ``base`` is
    None), each edge weighted by the uniform draw that :func:`sample_realisation` makes
    from run i's uncertainty key: the same weights, bit for bit, as the fixed-step kernel
    of :mod:`formjax.uncertainty` gives that run. Used as ``InitialConditions.graphs``, it
    hands a time-invariant uncertain study (:attr:`Uncertainty.time_invariant`) to the
    batched engine's per-run graphs.
    """

    base: Any
    adjacency: Any
    weight_lo: float = eqx.field(static=True)
    weight_hi: float = eqx.field(static=True)

    def sample_run(self, key, run_id):
        """``(weighted adjacency (N + 1, N + 1), ok)`` of run ``run_id`` of the study key."""
        a, ok, ukey = _run_graph_key(self.base, self.adjacency, key, run_id)
        kw = jax.random.split(ukey, 7)[0]  # the weights' key of sample_realisation
        f64 = jnp.result_type(float)
        lo, hi = jnp.asarray(self.weight_lo, f64), jnp.asarray(self.weight_hi, f64)
        wts = jax.random.uniform(kw, a.shape, minval=lo, maxval=hi, dtype=a.dtype)
        return jnp.where(a > 0, a * wts, 0.0), ok


class PerturbedLoop(NamedTuple):
    """One run's time-invariant uncertain loop, as the batched engine's per-run loop
    (:meth:`formjax.engine.BatchEngine.run`): the fields of its :class:`Realisation` that
    a loop without failures, noise and saturation reads.

    Attributes:
        adjacency: ``(N + 1, N + 1)`` weighted adjacency.
        dA, dB: ``(N, n, n)``, ``(N, n, m)`` the followers' plant perturbations.
        S_true: ``(s, s)`` the true exosystem.
        gamma: the run's gamma, or None: the params' gamma.
    """

    adjacency: Any
    dA: Any
    dB: Any
    S_true: Any
    gamma: Any = None

    def loop(self, system: FormationSystem, params: Params, gamma=None) -> _Loop:
        """The run's :class:`_Loop` (the fixed-step kernel's field) at ``gamma`` (default:
        the run's, else the params')."""
        if gamma is None:
            gamma = params.gamma if self.gamma is None else self.gamma
        real = Realisation(
            self.adjacency, self.dA, self.dB, self.S_true, gamma, jnp.inf, 0.0, 0.0, None, None
        )
        return _Loop(system, params, real, self.adjacency)

    def affine_maps(self, system: FormationSystem, params: Params):
        """``t, v -> (y', e, w_til, u)`` on stacked states at gamma = 0: the fixed-step
        kernel's drift (:meth:`_Loop.drift`) and the outputs it reports."""
        from .engine import flatten_state, unflatten_state

        loop = self.loop(system, params, jnp.zeros_like(jnp.asarray(params.gamma)))

        def vf(t, v):
            return flatten_state(system, loop.drift(t, unflatten_state(system, v)))

        def err(t, v):
            return jnp.ravel(system.formation_error(t, unflatten_state(system, v), loop.p))

        def obs(t, v):
            return jnp.ravel(system.observer_error(t, unflatten_state(system, v), loop.p))

        def ctl(t, v):
            return jnp.ravel(loop.applied_input(t, unflatten_state(system, v))[1])

        return vf, err, obs, ctl


class PerturbedLoops(_OnBaseGraphs):
    """Per-run loops with the plant, exosystem, gamma and edge-weight draws of a
    time-invariant :class:`Uncertainty`.

    Run i's :class:`PerturbedLoop` comes from :func:`sample_realisation` on run i's
    uncertainty key and graph (``base``'s draw, or the system's), so its draws are those
    the fixed-step kernel gives that run, bit for bit. Used as ``InitialConditions.graphs``,
    it hands a parametric time-invariant study to the batched engine's exponential kernel
    with per-run matrix functions.
    """

    system: Any
    base: Any
    uncertainty: Uncertainty = eqx.field(static=True)

    def sample_run(self, key, run_id):
        """``(PerturbedLoop, ok)`` of run ``run_id`` of the study key."""
        a, ok, ukey = _run_graph_key(self.base, self.system.adjacency, key, run_id)
        # gamma's own value does not matter here: without a gamma range the engine uses
        # the params' (the draw would be that value, lo = hi)
        real = sample_realisation(self.system, self.uncertainty._values(0.0), ukey, a, 1.0)
        gamma = None if self.uncertainty.gamma is None else real.gamma
        return PerturbedLoop(real.adjacency, real.dA, real.dB, real.S_true, gamma), ok


def runs_batched(unc: Uncertainty, system, options: EngineOptions) -> bool:
    """Whether ``run_study`` hands a study with ``unc`` to the batched engine: a
    time-invariant ``unc`` whose per-run loops the engine can integrate (edge weights on
    any kernel; plant, exosystem or gamma draws on the exponential kernel only, which
    ``options`` must resolve to with per-run graphs)."""
    if not unc.time_invariant:
        return False
    return not unc.parametric or options.integrator_for(system, per_run_graph=True) == "exp"


def time_invariant_initial(system, initial: InitialConditions, unc: Uncertainty):
    """``initial`` whose graphs carry ``unc``'s per-run draws, for a time-invariant
    ``unc``: :class:`PerturbedLoops` when the plant, exosystem or gamma is drawn,
    :class:`WeightedGraphs` for edge weights alone, ``initial`` itself for neither."""
    if not unc.time_invariant:
        raise ValueError(
            "the uncertainty is not time-invariant (link failures, noise or saturation)"
        )
    if unc.parametric:
        graphs = PerturbedLoops(system, getattr(initial, "graphs", None), unc)
        return dataclasses.replace(initial, graphs=graphs)
    if unc.edge_weights is None:
        return initial
    graphs = WeightedGraphs(
        getattr(initial, "graphs", None),
        np.asarray(system.adjacency, np.float64),
        float(unc.edge_weights[0]),
        float(unc.edge_weights[1]),
    )
    return dataclasses.replace(initial, graphs=graphs)


def _drawn_columns(loops: PerturbedLoops, params, seed: int, runs) -> tuple:
    """``(gamma, frequency_scale)`` of the given run ids, as the fixed-step kernel
    computes them (:func:`sample_realisation` on the traced values, the same expressions)."""
    system, unc = loops.system, loops.uncertainty
    s_norm2 = float(np.sum(np.asarray(system.S) ** 2))
    runs = np.asarray(runs, np.uint64)
    ids = np.stack([runs >> np.uint64(32), runs & np.uint64(0xFFFFFFFF)], 1).astype(np.uint32)
    adj = jnp.asarray(system.adjacency, jnp.result_type(float))

    @jax.jit
    def draws(values, key, ids):
        def one(rid):
            ukey = run_key(jax.random.fold_in(key, UNCERTAINTY_STREAM), rid)
            real = sample_realisation(system, values, ukey, adj, 1.0)
            return real.gamma, jnp.sum(real.S_true * system.S) / max(s_norm2, 1e-300)

        return jax.vmap(one)(ids)

    g, f = draws(unc.values(params), jax.random.PRNGKey(seed), jnp.asarray(ids))
    return np.asarray(g, np.float64), np.asarray(f, np.float64)


def time_invariant_columns(
    cols: dict, params, had_graphs: bool, graphs=None, seed: int = 0
) -> dict:
    """The columns the fixed-step kernel adds, for a time-invariant study run by the
    batched engine: no link is ever down, the leader is unheard in every interval exactly
    when the run's graph fails Assumption 4; gamma and the exosystem's scale are the
    runs' draws (``graphs`` a :class:`PerturbedLoops`, the study's ``seed``), else
    nominal."""
    out = dict(cols)
    n = out["run"].size
    ok = np.asarray(out.get("graph_ok", np.ones(n, bool)), bool)
    out["link_down_fraction"] = np.zeros(n)
    out["leader_unheard_tail"] = np.where(ok, 0.0, 1.0).astype(np.float32)  # as the kernel's
    out["leader_lost"] = ~ok
    if isinstance(graphs, PerturbedLoops):
        out["gamma"], out["frequency_scale"] = _drawn_columns(graphs, params, seed, out["run"])
    else:
        out["gamma"] = np.full(n, float(params.gamma))
        out["frequency_scale"] = np.ones(n)
    if not had_graphs:  # the fixed-step kernel reports graph columns for drawn graphs only
        out.pop("graph_ok", None)
        out.pop("graph_edges", None)
    return out
