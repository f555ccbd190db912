"""Theorem 1 as a differentiable JAX function: implicit differentiation of the synthesis.

The forward pass is :mod:`formjax.synthesis` (Clarabel and the Newton polish, on the
host through ``jax.pure_callback``); the derivatives come from the implicit function
theorem applied to the optimality conditions of the two analytic-centre programs, whose
objectives are the barriers of :mod:`formjax.theorem1` evaluated with ``jax.numpy``. The
gains and the bound are :func:`formjax.theorem1.gains` and :func:`formjax.theorem1.bound`
in jnp: no formula of the theorem is written here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import theorem1 as t1
from ._errors import InfeasibleLMIError
from .graph import Lemma1
from .model import formation_sup_norm
from .synthesis import _SOLVED, _lemma, _programs

__all__ = ["differentiable_synthesis"]


def _vec2sym(v, n):
    iu = np.triu_indices(n)
    S = jnp.zeros((n, n), dtype=v.dtype).at[iu].set(v)
    return S + S.T - jnp.diag(jnp.diag(S))


def _logdet(X):
    sign, ld = jnp.linalg.slogdet((X + X.T) / 2)
    return jnp.where(sign > 0, ld, -jnp.inf)


def differentiable_synthesis(
    system, *, q: str | Lemma1 = "paper", eps0=None, margin=1e-6, solver: str | None = None
):
    """Theorem 1 as a differentiable JAX function of (c, kappa, p1, gamma, kappa1).

    Returns ``f(theta) -> dict(K, observer_gain, e_bound, W, M, r1, r2, r3)`` with
    ``theta = jnp.array([c, kappa, p1, gamma, kappa1])``. The forward pass solves the two
    programs of :func:`formjax.synthesize` (through ``jax.pure_callback``), polished to the
    exact minimiser by Newton's method on the host. Both objectives are smooth and
    strictly convex on the interior of the LMI sets and their minimisers are interior
    points (log-det barriers), so ``w*(theta)`` satisfies ``grad_w f(w*, theta) = 0`` and

        dw*/dtheta = -[hess_ww f]^{-1} d(grad_w f)/dtheta,

    implemented as a ``jax.custom_jvp`` (forward mode; reverse mode by JAX's
    transposition of the linear tangent map). Infeasible theta give NaN outputs.

    Example:
        >>> import jax, jax.numpy as jnp
        >>> jax.config.update("jax_enable_x64", True)
        >>> from formjax import paper_example
        >>> f = differentiable_synthesis(paper_example(gamma=0.005).system)
        >>> th = jnp.array([6.0, 0.03, 400.0, 0.005, 1e-4])
        >>> jax.jit(jax.jacfwd(lambda t: f(t)["K"]))(th).shape  # jit: one compile, not op by op
        (1, 2, 5)
    """
    pl = t1.plant(system)
    lem = _lemma(system, q, solver)
    eps0 = formation_sup_norm(system.formation) if eps0 is None else float(eps0)
    n, s = pl.A.shape[0], pl.S.shape[0]
    A, B, F, S, X = (jnp.asarray(a) for a in (pl.A, pl.B, pl.F, pl.S, pl.X))
    fixed = {"q_min": float(lem.q_min), "q_max": float(lem.q_max)}
    consts = {**fixed, "norm_L1": pl.norm_L1, "lam_X": pl.lam_X}
    nw, nm = n * (n + 1) // 2, s * (s + 1) // 2
    progs = _programs(pl, margin)

    def scalars(th):
        c, kappa, p1, gamma, kappa1 = (th[i] for i in range(5))
        sc = t1.scalars_from(c=c, kappa=kappa, p1=p1, gamma=gamma, kappa1=kappa1, **consts)
        sc["beta"] = t1.beta(gamma=gamma, r1=sc["r1"], kappa1=kappa1, q_min=fixed["q_min"])
        sc["margin13"] = t1.margin13(kappa1=kappa1, q_min=fixed["q_min"])
        sc["theta"] = t1.trace_weight(sc["r2"])
        return sc

    def f12(w, th):
        sc = scalars(th)
        mats = t1.barrier12(
            t1.JAX, A, B, _vec2sym(w, n), kappa=th[1], beta=sc["beta"], margin=margin
        )
        return -sum(_logdet(G) for G in mats)

    def f13(m, th):
        sc = scalars(th)
        mats, lin = t1.barrier13(
            t1.JAX,
            S,
            X,
            _vec2sym(m, s),
            r2=sc["r2"],
            r3=sc["r3"],
            margin13=sc["margin13"],
            theta=sc["theta"],
            margin=margin,
        )
        return -sum(_logdet(G) for G in mats) + lin

    def host(th):
        th = np.asarray(th, dtype=np.float64)
        try:
            sc = t1.theorem1_scalars(
                pl, lem, c=th[0], kappa=th[1], p1=th[2], gamma=th[3], kappa1=th[4]
            )
            (st12, W), (st13, M) = progs.solve(sc, solver=solver)
        except (ValueError, InfeasibleLMIError):
            st12 = st13 = "error"
            W = M = None
        w = W[np.triu_indices(n)] if st12 in _SOLVED and W is not None else np.full(nw, np.nan)
        m = M[np.triu_indices(s)] if st13 in _SOLVED and M is not None else np.full(nm, np.nan)
        return w.astype(np.float64), m.astype(np.float64)

    @jax.custom_jvp
    def solve(th):
        shapes = (
            jax.ShapeDtypeStruct((nw,), jnp.float64),
            jax.ShapeDtypeStruct((nm,), jnp.float64),
        )
        return jax.pure_callback(host, shapes, th, vmap_method="sequential")

    @solve.defjvp
    def _solve_jvp(primals, tangents):
        (th,), (dth,) = primals, tangents
        w, m = solve(th)
        out = []
        for fun, x in ((f12, w), (f13, m)):
            H = jax.hessian(fun)(x, th)
            cross = jax.jvp(lambda t, x=x, fun=fun: jax.grad(fun)(x, t), (th,), (dth,))[1]
            out.append(-jnp.linalg.solve(H, cross))
        return (w, m), tuple(out)

    def f(theta):
        th = jnp.asarray(theta, dtype=jnp.float64)
        w, m = solve(th)
        W, M = _vec2sym(w, n), _vec2sym(m, s)
        P, K, Lo = t1.gains(t1.JAX, B, F, W, M, p1=th[2])
        sc = scalars(th)
        b = t1.bound(
            t1.JAX,
            jnp.linalg.eigvalsh(P),
            jnp.linalg.eigvalsh(M),
            gamma=th[3],
            r1=sc["r1"],
            kappa1=th[4],
            eps0=eps0,
            **fixed,
        )
        return {
            "K": K,
            "observer_gain": Lo,
            "e_bound": b["e_bound"],
            "W": W,
            "M": M,
            "r1": sc["r1"],
            "r2": sc["r2"],
            "r3": sc["r3"],
        }

    return f
