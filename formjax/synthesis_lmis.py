"""The LMIs (12)-(13) of Theorem 1, as NumPy matrices and as cvxpy programs.

:func:`lmi12_matrix` and :func:`lmi13_matrix` evaluate the left-hand sides for given W
and M. The analytic-centre programs (log-det barriers of :mod:`formjax.theorem1`,
compiled once per plant with the scalars as Parameters) give W and M, driven to the exact
minimiser by Newton steps; the margin programs behind :func:`formjax.synthesis.feasibility_map`
and :func:`formjax.synthesis.largest_certifiable_gamma` are built here too. Used by
:mod:`formjax.synthesis`, which solves, checks and explains.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from . import _cvx
from . import theorem1 as t1
from .theorem1 import Plant, Theorem1Scalars

_SOLVED = _cvx.SOLVED


def _sym(X):
    return (X + X.T) / 2


def _kw12(sc: Theorem1Scalars) -> dict:
    return {"kappa": sc.kappa, "beta": sc.beta}


def _kw13(sc: Theorem1Scalars) -> dict:
    return {"r2": sc.r2, "r3": sc.r3, "margin": sc.margin13}


def lmi12_matrix(A, B, W, sc: Theorem1Scalars) -> np.ndarray:
    """The left-hand side of (12) for a given W (NumPy), see :func:`formjax.theorem1.lmi12`."""
    return t1.lmi12(t1.NUMPY, np.asarray(A), np.asarray(B), W, **_kw12(sc))


def lmi13_matrix(S, B, F, M, sc: Theorem1Scalars) -> np.ndarray:
    """The left-hand side of (13) for a given M (NumPy), see :func:`formjax.theorem1.lmi13`."""
    BF = np.asarray(B) @ np.asarray(F)
    return t1.lmi13(t1.NUMPY, np.asarray(S), BF.T @ BF, M, **_kw13(sc))


# --------------------------------------------------------------------------------------
# the solver
# --------------------------------------------------------------------------------------


def _sym_basis(n: int) -> np.ndarray:
    """Basis E_k of symmetric n x n matrices matching ``np.triu_indices(n)``."""
    out = []
    for i, j in zip(*np.triu_indices(n), strict=True):
        E = np.zeros((n, n))
        E[i, j] = E[j, i] = 1.0
        out.append(E)
    return np.array(out)


def _from_triu(x, n: int) -> np.ndarray:
    return np.tensordot(np.asarray(x), _sym_basis(n), axes=1)


def affine_terms(barrier, n: int):
    """The affine maps of a barrier of :mod:`formjax.theorem1` in triu coordinates.

    ``barrier(X) -> (matrices, linear)`` (NumPy) is affine in the symmetric ``(n, n)``
    X; its maps ``G0 + sum_k x_k Gk`` and linear coefficients are read off by evaluating
    it at 0 and at the basis matrices (so the polish uses the one definition).
    """
    zero, lin0 = barrier(np.zeros((n, n)))
    basis = _sym_basis(n)
    vals = [barrier(E) for E in basis]
    terms = [(G0, np.array([v[0][i] - G0 for v in vals])) for i, G0 in enumerate(zero)]
    lin = np.array([float(v[1]) - float(lin0) for v in vals])
    return terms, lin


def _polish(terms, lin, x0, steps: int = 8):
    """Newton's method for ``f(x) = -sum log det(G0 + sum_k x_k Gk) + lin . x``.

    ``terms`` is a list of ``(G0, [G1, ..., Gp])`` affine matrix maps. Gradient
    ``-tr(G^-1 Gk)``, Hessian ``tr(G^-1 Gk G^-1 Gl)``; a backtracking line search keeps
    every G positive definite. Used to drive the interior-point solution to the exact
    minimiser (Clarabel stops at ~1e-4 relative accuracy in the argument of these flat
    log-det objectives), so results are reproducible and smooth in the scalars.
    """

    def value(x):
        tot = float(lin @ x)
        for G0, Gs in terms:
            G = _sym(G0 + np.tensordot(x, Gs, axes=1))
            if not np.all(np.linalg.eigvalsh(G) > 0):
                return np.inf
            tot -= np.linalg.slogdet(G)[1]
        return tot

    x = np.asarray(x0, dtype=np.float64).copy()
    fx = value(x)
    if not np.isfinite(fx):
        return x
    for _ in range(steps):
        g = lin.astype(np.float64).copy()
        H = np.zeros((x.size, x.size))
        for G0, Gs in terms:
            Gi = np.linalg.inv(G0 + np.tensordot(x, Gs, axes=1))
            GiGs = np.einsum("ij,kjl->kil", Gi, Gs)
            g -= np.einsum("kii->k", GiGs)
            H += np.einsum("kij,lji->kl", GiGs, GiGs)
        try:
            step = np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            break
        t = 1.0
        while t > 1e-6:
            cand = x - t * step
            fc = value(cand)
            if fc <= fx:
                break
            t /= 2
        else:
            break
        x, fx = cand, fc
        if float(g @ step) < 1e-24:
            break
    return x


def _psd(expr):
    """A cvxpy expression symmetrised (cvxpy needs symmetric operands for ``>>``)."""
    return (expr + expr.T) / 2


def _neg_logdet(cp, mats):
    return sum(-cp.log_det(_psd(G)) for G in mats)


class _Programs:
    """The two analytic-centre programs as cvxpy problems with the scalars as Parameters
    (compiled once per plant, DPP), built from :func:`formjax.theorem1.barrier12` and
    ``barrier13``. Both objectives are strictly convex and smooth on the interior, so the
    solution is unique, varies smoothly with the scalars and lies well inside the LMIs.
    """

    def __init__(self, pl: Plant, margin: float):
        import cvxpy as cp

        n, s = pl.A.shape[0], pl.S.shape[0]
        cvx = t1.cvxpy_backend()
        self.pl, self.margin = pl, margin
        self.W = cp.Variable((n, n), symmetric=True)
        self.M = cp.Variable((s, s), symmetric=True)
        names = ("kappa", "beta", "r2", "r3", "margin13", "theta")
        self.par = {k: cp.Parameter(name=k) for k in names}
        b12, b13 = self._barrier_functions(cvx, self.par)
        mats12, _ = b12(self.W)
        mats13, lin13 = b13(self.M)
        self.p12 = cp.Problem(cp.Minimize(_neg_logdet(cp, mats12)), [self.W >> margin * np.eye(n)])
        self.p13 = cp.Problem(
            cp.Minimize(_neg_logdet(cp, mats13) + lin13), [self.M >> margin * np.eye(s)]
        )

    @staticmethod
    def values(sc: Theorem1Scalars) -> dict:
        """The parameter values for the scalars ``sc``."""
        return {
            "kappa": sc.kappa,
            "beta": sc.beta,
            "r2": sc.r2,
            "r3": sc.r3,
            "margin13": sc.margin13,
            "theta": float(t1.trace_weight(max(abs(sc.r2), 1e-12))),
        }

    def _barrier_functions(self, xp, v):
        """``W -> (matrices, linear)`` of (12) and ``M -> (matrices, linear)`` of (13) in the
        backend ``xp``, with the scalars ``v`` (cvxpy Parameters or numbers, by name)."""
        pl, m = self.pl, self.margin
        kw13 = {k: v[k] for k in ("r2", "r3", "margin13", "theta")}

        def b12(W):
            return t1.barrier12(xp, pl.A, pl.B, W, kappa=v["kappa"], beta=v["beta"], margin=m), 0.0

        def b13(M):
            return t1.barrier13(xp, pl.S, pl.X, M, **kw13, margin=m)

        return b12, b13

    def barriers(self, sc: Theorem1Scalars):
        """NumPy barriers of (12), (13) at ``sc`` (for the polish and the autodiff)."""
        return self._barrier_functions(t1.NUMPY, self.values(sc))

    def solve(self, sc: Theorem1Scalars, polish: bool = True, solver: str | None = None):
        """``[(status12, W), (status13, M)]`` (the matrix is None when not solved)."""
        for k, v in self.values(sc).items():
            self.par[k].value = v
        out = []
        for prob, var in ((self.p12, self.W), (self.p13, self.M)):
            status = _cvx.solve(prob, solver)
            out.append((status, None if var.value is None else np.array(var.value)))
        if polish:
            for k, barrier in enumerate(self.barriers(sc)):
                status, X = out[k]
                if status in _SOLVED and X is not None:
                    nn = X.shape[0]
                    x = _polish(*affine_terms(barrier, nn), X[np.triu_indices(nn)])
                    out[k] = (status, _from_triu(x, nn))
        return out


_CACHE: dict[Any, Any] = {}


def _cached(cls, pl: Plant, *args):
    key = (cls.__name__, pl.key(), *args)
    if key not in _CACHE:
        if len(_CACHE) > 32:
            _CACHE.clear()
        _CACHE[key] = cls(pl, *args)
    return _CACHE[key]


def _programs(pl: Plant, margin: float) -> _Programs:
    return _cached(_Programs, pl, float(margin))


# --------------------------------------------------------------------------------------
# the margin programs (feasibility map, largest certifiable gamma)
# --------------------------------------------------------------------------------------


def _affine_in_p1(fn, **kw) -> tuple[float, float]:
    """``(a0, a1)`` with ``fn(p1=x, **kw) = a0 + a1 x`` (r1, r2, r3 are affine in p1)."""
    a0 = float(fn(p1=0.0, **kw))
    a1 = float(fn(p1=1.0, **kw)) - a0
    if not np.isclose(float(fn(p1=2.0, **kw)), a0 + 2.0 * a1, rtol=1e-9, atol=1e-12):
        raise RuntimeError(f"{fn.__name__} is not affine in p1")  # a broken definition
    return a0, a1


class _MarginPrograms:
    """LMI margins and the two SDPs behind the largest certifiable gamma (cvxpy, DPP).

    * margins: max t s.t. (12) <= -t I (W >= 0), and max t s.t. (13) <= -t I (M >= 0);
    * beta_min(kappa): min beta s.t. (12) < 0 (the largest ``1/beta`` (12) tolerates);
    * p1_min: min p1 s.t. (13) < 0 for fixed (c, kappa, kappa1), where r2, r3 are affine
      in p1 with coefficients read off :func:`formjax.theorem1.r2` / ``r3``.
    """

    def __init__(self, pl: Plant):
        import cvxpy as cp

        n, s = pl.A.shape[0], pl.S.shape[0]
        cvx = t1.cvxpy_backend()
        self.par = {
            k: cp.Parameter(name=k)
            for k in ("kappa", "beta", "r2", "r3", "margin13", "a0", "a1", "b0", "b1")
        }
        p = self.par
        W, self.t12 = cp.Variable((n, n), symmetric=True), cp.Variable()
        lhs12 = t1.lmi12(cvx, pl.A, pl.B, W, kappa=p["kappa"], beta=p["beta"])
        self.p12 = cp.Problem(
            cp.Maximize(self.t12), [_psd(lhs12) << -self.t12 * np.eye(2 * n), W >> 0]
        )
        M, self.t13 = cp.Variable((s, s), symmetric=True), cp.Variable()
        lhs13 = t1.lmi13(cvx, pl.S, pl.X, M, r2=p["r2"], r3=p["r3"], margin=p["margin13"])
        # the cap keeps the program bounded when r2 mu <= 0
        self.p13 = cp.Problem(
            cp.Maximize(self.t13),
            [_psd(lhs13) << -self.t13 * np.eye(s), M >> 0, self.t13 <= 1e6],
        )
        Wb, self.bvar = cp.Variable((n, n), symmetric=True), cp.Variable()
        lhsb = t1.lmi12(cvx, pl.A, pl.B, Wb, kappa=p["kappa"], beta=self.bvar)
        self.pb = cp.Problem(
            cp.Minimize(self.bvar), [_psd(lhsb) << -1e-9 * np.eye(2 * n), Wb >> 1e-9 * np.eye(n)]
        )
        Mp, self.p1var = cp.Variable((s, s), symmetric=True), cp.Variable(nonneg=True)
        r2p = p["a0"] + p["a1"] * self.p1var
        r3p = p["b0"] + p["b1"] * self.p1var
        lhsp = t1.lmi13(cvx, pl.S, pl.X, Mp, r2=r2p, r3=r3p, margin=p["margin13"])
        self.pp = cp.Problem(
            cp.Minimize(self.p1var), [_psd(lhsp) << -1e-9 * np.eye(s), Mp >> 1e-9 * np.eye(s)]
        )

    def _set(self, **kw):
        for k, v in kw.items():
            self.par[k].value = float(v)

    def margins(self, sc: Theorem1Scalars, solver=None) -> tuple[float, float]:
        self._set(kappa=sc.kappa, beta=sc.beta, r2=sc.r2, r3=sc.r3, margin13=sc.margin13)
        st12, st13 = _cvx.solve(self.p12, solver), _cvx.solve(self.p13, solver)
        m12 = float(self.t12.value) if st12 in _SOLVED else np.nan
        m13 = float(self.t13.value) if st13 in _SOLVED else np.nan
        return m12, m13

    def beta_min(self, kappa: float, solver=None) -> float:
        self._set(kappa=kappa)
        st = _cvx.solve(self.pb, solver)
        return float(self.bvar.value) if st in _SOLVED else np.inf

    def p1_min(self, sc: Theorem1Scalars, solver=None) -> float:
        a0, a1 = _affine_in_p1(t1.r2, c=sc.c, kappa=sc.kappa, q_min=sc.q_min, q_max=sc.q_max)
        b0, b1 = _affine_in_p1(
            t1.r3, kappa=sc.kappa, q_min=sc.q_min, q_max=sc.q_max, lam_X=sc.lam_X
        )
        self._set(a0=a0, a1=a1, b0=b0, b1=b1, margin13=sc.margin13)
        st = _cvx.solve(self.pp, solver)
        return float(self.p1var.value) if st in _SOLVED else np.inf


def _margin_programs(pl: Plant) -> _MarginPrograms:
    return _cached(_MarginPrograms, pl)
