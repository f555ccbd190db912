"""Agents, disturbance exosystem and formation (Eqs. (1), (2), Remark 3).

Each agent obeys ``x' = A x + B u + phi(x) + B F w`` (1) with ``w' = S w`` (2). The
nonlinearity is written ``phi(x) = gamma * nonlinearity(x)`` where ``nonlinearity`` is
a JAX-traceable map R^n -> R^n with Lipschitz constant at most 1 and ``gamma`` the
declared Lipschitz constant of phi; keeping gamma apart makes it a parameter that can
be swept or differentiated without rebuilding the model.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from ._checks import as_matrix, dtype_rtol, positive_scalar
from ._errors import (
    ControllabilityError,
    ExosystemAssumptionError,
    FormationFeasibilityError,
    LipschitzWarning,
    NonFiniteError,
    NonlinearityError,
    ObservabilityError,
    ShapeError,
)

__all__ = [
    "AgentModel",
    "FeasibilityReport",
    "Formation",
    "check_formation_feasibility",
    "check_true_exosystem",
    "estimate_lipschitz",
    "formation_sup_norm",
    "input_decomposition",
]


#: a nonlinearity whose sampled Lipschitz constant is below this is taken to be pre-scaled
_UNDER_NORMALISED = 0.5


def _rank(mat: np.ndarray) -> int:
    s = np.linalg.svd(mat, compute_uv=False)
    return int(np.sum(s > max(mat.shape) * np.finfo(float).eps * max(s.max(initial=0), 1.0)))


def estimate_lipschitz(fn: Callable, n: int, *, samples: int = 512, scale: float = 20.0, seed=0):
    """Sampled lower estimate of the Lipschitz constant of ``fn`` on ``[-scale, scale]^n``.

    The estimate is the largest spectral norm of the Jacobian at random points (and of
    difference quotients between nearby points), so it never exceeds the true constant.
    """
    rng = np.random.default_rng(seed)
    pts = jnp.asarray(rng.uniform(-scale, scale, size=(samples, n)))
    step = jnp.asarray(rng.normal(size=(samples, n)) * 1e-3)
    return max(float(v) for v in _per_function(_sampled_lipschitz, fn)(fn, pts, step))


def _per_function(program, fn):
    """``program`` (jitted, ``fn`` its static first argument; compiled once per function),
    or the same computation op by op when ``fn`` is not hashable."""
    try:
        hash(fn)
    except TypeError:
        return program.__wrapped__
    return program


@functools.partial(jax.jit, static_argnums=0)
def _sampled_lipschitz(fn, pts, step):
    """The largest Jacobian spectral norm at ``pts`` and difference quotient over ``step``:
    one compiled program per nonlinearity (op by op, a fresh process paid about 0.6 s of
    small compilations for it)."""
    jac = jax.vmap(jax.jacfwd(fn))(pts)
    jac_norm = jnp.max(jnp.linalg.norm(jac, ord=2, axis=(1, 2)))
    diff = jax.vmap(fn)(pts + step) - jax.vmap(fn)(pts)
    quot = jnp.max(jnp.linalg.norm(diff, axis=1) / jnp.linalg.norm(step, axis=1))
    return jac_norm, quot


def check_true_exosystem(S_true, name: str = "S_true") -> None:
    """Refuse an exosystem that generates an unbounded disturbance.

    The paper's analysis needs a bounded disturbance w (Assumption 1: the eigenvalues of
    the exosystem on the imaginary axis). A true exosystem ``S_true`` that differs from the
    model's S (a mismatch study) may move its eigenvalues into the open left half-plane
    (a decaying w, still bounded), never into the right one (a w that grows without bound,
    so that no ultimate bound exists).

    Raises:
        ExosystemAssumptionError: naming ``name``, Assumption 1 and the eigenvalues.
        NonFiniteError: ``S_true`` holds NaN or infinity.
    """
    S_true = np.asarray(S_true, float)
    if not np.all(np.isfinite(S_true)):
        raise NonFiniteError(f"`{name}` must be finite, got {S_true.tolist()}")
    eig = np.linalg.eigvals(S_true)
    scale = max(1.0, float(np.max(np.abs(eig), initial=0.0)))
    growing = eig.real > 1e-9 * scale
    if np.any(growing):
        raise ExosystemAssumptionError(
            f"Assumption 1 fails for `{name}`: its eigenvalues "
            f"{np.round(eig, 6).tolist()} include real parts "
            f"{np.round(eig.real[growing], 6).tolist()} > 0, so the disturbance w it "
            "generates grows without bound; the true exosystem must have its eigenvalues "
            "on the imaginary axis (or decaying, in the open left half-plane)"
        )


class AgentModel(eqx.Module):
    """The agent dynamics (1) and the disturbance exosystem (2), validated once.

    Args:
        A: ``(n, n)`` state matrix.
        B: ``(n, m)`` input matrix.
        F: ``(m, s)`` disturbance output matrix (the disturbance enters as ``B F w``).
        S: ``(s, s)`` exosystem matrix (Assumption 1: distinct eigenvalues on the
            imaginary axis).
        nonlinearity: traceable map ``(n,) -> (n,)`` with ``nonlinearity(0) = 0`` and
            Lipschitz constant <= 1; the agent's phi is ``gamma * nonlinearity``.
        gamma: declared Lipschitz constant of phi (>= 0). It is only the *default*
            that :meth:`FormationSystem.make_params` puts into :class:`Params`; the
            simulation, sweeps and gradients read gamma from Params alone.
        check_lipschitz: sample the Jacobian of the nonlinearity and warn
            (LipschitzWarning) when phi's estimate exceeds gamma, or when the nonlinearity
            is far below Lipschitz constant 1 (a nonlinearity scaled twice, e.g.
            ``nonlinearity=lambda x: 0.01 * jnp.sin(x), gamma=0.01``).

    Raises:
        ShapeError: on inconsistent shapes, naming the argument.
        ControllabilityError: if (A, B) is not controllable.
        ObservabilityError: if (S, BF) is not observable.
        ExosystemAssumptionError: if Assumption 1 fails.
        NonlinearityError: if ``nonlinearity(0) != 0`` or it returns the wrong shape.

    Example:
        >>> import jax.numpy as jnp
        >>> m = AgentModel(A=[[-1, 1], [0, 0]], B=[[0], [1]], F=[[1, 1]],
        ...                S=[[0, -0.1], [0.1, 0]], nonlinearity=jnp.sin, gamma=0.03)
        >>> m.n, m.m, m.s
        (2, 1, 2)
    """

    A: np.ndarray
    B: np.ndarray
    F: np.ndarray
    S: np.ndarray
    gamma: float
    nonlinearity: Callable = eqx.field(static=True)
    #: sampled Lipschitz constant of ``nonlinearity`` (:func:`estimate_lipschitz`; the
    #: declared one is 1), or None when ``check_lipschitz`` was False
    lipschitz_estimate: float | None = eqx.field(static=True, metadata={"fingerprint": False})

    def __init__(self, A, B, F, S, nonlinearity, gamma, *, check_lipschitz: bool = True):
        A = as_matrix("A", A, (None, None))
        n = A.shape[0]
        if A.shape != (n, n):
            raise ShapeError(f"`A` must be square (n, n), got {A.shape}")
        B = as_matrix("B", B, (n, None))
        m = B.shape[1]
        S = as_matrix("S", S, (None, None))
        s = S.shape[0]
        if S.shape != (s, s):
            raise ShapeError(f"`S` must be square (s, s), got {S.shape}")
        F = as_matrix("F", F, (m, s))
        self.A, self.B, self.F, self.S = A, B, F, S
        # a NumPy scalar, not a Python float: eqx.filter_jit treats Python floats as static
        self.gamma = np.float64(positive_scalar("gamma", gamma, allow_zero=True))
        if not callable(nonlinearity):
            raise TypeError(f"`nonlinearity` must be callable, got {type(nonlinearity)}")
        self.nonlinearity = nonlinearity

        ctrb = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(n)])
        if _rank(ctrb) < n:
            raise ControllabilityError(
                f"(A, B) must be controllable (Section 2): the controllability matrix has "
                f"rank {_rank(ctrb)} < n = {n}"
            )
        BF = B @ F
        obsv = np.vstack([BF @ np.linalg.matrix_power(S, k) for k in range(s)])
        if _rank(obsv) < s:
            raise ObservabilityError(
                f"(S, BF) must be observable (Section 2): the observability matrix has rank "
                f"{_rank(obsv)} < s = {s}, so the observer (6) cannot see every disturbance mode"
            )
        eig = np.linalg.eigvals(S)
        scale = max(1.0, float(np.max(np.abs(eig))))
        off_axis = np.abs(eig.real) > 1e-9 * scale
        if np.any(off_axis):
            off = np.round(eig.real[off_axis], 6).tolist()
            raise ExosystemAssumptionError(
                f"Assumption 1 fails: the eigenvalues of S must lie on the imaginary axis, got "
                f"{np.round(eig, 6).tolist()} (real parts {off})"
            )
        gaps = np.abs(eig[:, None] - eig[None, :]) + np.eye(s) * scale
        if s > 1 and gaps.min() < 1e-9 * scale:
            raise ExosystemAssumptionError(
                f"Assumption 1 fails: the eigenvalues of S must be distinct, got "
                f"{np.round(eig, 6).tolist()}"
            )
        _check_traceable(nonlinearity, n)
        try:
            out0 = jnp.asarray(nonlinearity(jnp.zeros(n)))
        except Exception as err:
            raise NonlinearityError(f"`nonlinearity` failed on zeros({n}): {err}") from err
        if out0.shape != (n,):
            raise NonlinearityError(
                f"`nonlinearity` must map shape ({n},) to ({n},), got {out0.shape}"
            )
        if float(jnp.max(jnp.abs(out0))) > 1e-12:
            raise NonlinearityError(
                f"phi(0) = 0 is required (Section 2), got nonlinearity(0) = {np.asarray(out0)}"
            )
        self.lipschitz_estimate = None
        if check_lipschitz:
            est = estimate_lipschitz(nonlinearity, n)
            self.lipschitz_estimate = float(est)
            if est < _UNDER_NORMALISED and self.gamma > 0:
                warnings.warn(
                    f"`nonlinearity` has a sampled Lipschitz constant of only {est:.3g} while "
                    f"gamma = {self.gamma:.4g} also scales it: phi = gamma * nonlinearity has "
                    f"Lipschitz constant about {self.gamma * est:.3g}, not gamma. Pass the "
                    "normalised function (e.g. jnp.sin, Lipschitz constant 1) and put the "
                    "scale in gamma only (it is scaled twice otherwise)",
                    LipschitzWarning,
                    stacklevel=2,
                )
            if self.gamma > 0 and est > 1.0 + 1e-6:
                warnings.warn(
                    f"sampled Lipschitz constant of phi = gamma * nonlinearity is "
                    f"{self.gamma * est:.4g}, above the declared gamma = {self.gamma:.4g}: the "
                    "certificates of Theorem 1 assume the declared value",
                    LipschitzWarning,
                    stacklevel=2,
                )

    @property
    def default_gamma(self) -> float:
        """The gamma that Params get when none is given (``gamma`` is the same value)."""
        return float(self.gamma)

    @property
    def n(self) -> int:
        """State dimension."""
        return self.A.shape[0]

    @property
    def m(self) -> int:
        """Input dimension."""
        return self.B.shape[1]

    @property
    def s(self) -> int:
        """Exosystem dimension."""
        return self.S.shape[0]

    def phi(self, x, gamma=None):
        """phi(x) = gamma * nonlinearity(x) for one state ``(n,)``."""
        g = self.gamma if gamma is None else gamma
        return g * self.nonlinearity(x)


def _check_traceable(fn: Callable, n: int) -> None:
    """NonlinearityError unless ``fn`` accepts a traced ``(n,)`` array (jit, vmap, grad)."""
    if isinstance(fn, np.ufunc):
        hint = f"jnp.{fn.__name__}" if hasattr(jnp, fn.__name__) else "its jax.numpy version"
        raise NonlinearityError(
            f"`nonlinearity` = np.{fn.__name__} is a NumPy ufunc, which JAX cannot trace; "
            f"use {hint}"
        )
    try:
        jax.eval_shape(fn, jax.ShapeDtypeStruct((n,), jnp.result_type(float)))
    except Exception as err:
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise NonlinearityError(
            f"`nonlinearity` must be JAX-traceable (written with jax.numpy, no NumPy or "
            f"Python control flow on values); calling it on a traced array of shape ({n},) "
            f"failed: {type(err).__name__}: {first}"
        ) from err


def input_decomposition(B) -> tuple[np.ndarray, np.ndarray]:
    """``(Bbar, Btil)`` of Remark 3: ``[Bbar; Btil]`` nonsingular, ``Bbar B = I``, ``Btil B = 0``.

    Bbar is the Moore-Penrose left inverse and the rows of Btil an orthonormal basis of
    the left null space of B.
    """
    B = np.asarray(B, dtype=np.float64)
    bbar = np.linalg.pinv(B)
    btil = scipy.linalg.null_space(B.T).T
    return bbar, btil


class Formation(eqx.Module):
    """A time-varying formation ``d(t) = fn(t, params)`` of shape ``(N, n)`` (Assumption 2).

    Args:
        fn: traceable ``(t, params) -> (N, n)``; its time derivative is taken by autodiff.
        params: pytree of formation parameters (phases, radii, ...) that travels in the
            simulation's ``params`` so it can be swept or differentiated.
        n_followers, n: expected output shape, checked at construction.

    Raises:
        ShapeError: if ``fn(0, params)`` does not have shape ``(n_followers, n)``.
        NonFiniteError: if d(0) or d'(0) holds NaN or infinity.
    """

    fn: Callable = eqx.field(static=True)
    params: Any
    n_followers: int = eqx.field(static=True)
    n: int = eqx.field(static=True)

    def __init__(self, fn, params, n_followers: int, n: int):
        self.fn, self.params, self.n_followers, self.n = fn, params, int(n_followers), int(n)
        t0 = jnp.zeros((), jnp.result_type(float))
        try:
            d0, rate0 = _per_function(_value_and_rate_at, fn)(fn, params, t0)
        except (TypeError, ValueError) as err:
            first = (str(err).strip().splitlines() or [type(err).__name__])[0]
            raise ValueError(
                "`formation` must be JAX-traceable in t (written with jax.numpy, no NumPy or "
                "Python control flow on values); computing d(0) and d'(0) failed: "
                f"{type(err).__name__}: {first}"
            ) from err
        if jnp.shape(d0) != (self.n_followers, self.n):
            raise ShapeError(
                f"`formation` must return shape (n_followers, n) = ({self.n_followers}, "
                f"{self.n}) at t = 0.0, got {jnp.shape(d0)}"
            )
        if not (bool(jnp.all(jnp.isfinite(d0))) and bool(jnp.all(jnp.isfinite(rate0)))):
            raise NonFiniteError(
                f"`formation` must be finite: d(0) = {np.asarray(d0).tolist()}, d'(0) = "
                f"{np.asarray(rate0).tolist()} (check the formation function and its params)"
            )

    def __call__(self, t, params=None):
        """d(t), shape (N, n)."""
        return self.fn(t, self.params if params is None else params)

    def value_and_rate(self, t, params=None):
        """(d(t), d'(t)) with d' by forward-mode autodiff in t."""
        p = self.params if params is None else params
        t = jnp.asarray(t, dtype=jnp.result_type(float))
        return jax.jvp(lambda tt: self.fn(tt, p), (t,), (jnp.ones_like(t),))


@functools.partial(jax.jit, static_argnums=0)
def _value_and_rate_at(fn, params, t):
    """``(d(t), d'(t))`` of the formation function ``fn``: one compiled program per function
    (op by op, a fresh process paid about 0.45 s of small compilations for the check at
    t = 0)."""
    return jax.jvp(lambda tt: fn(tt, params), (t,), (jnp.ones_like(t),))


class FeasibilityReport(eqx.Module):
    """Result of the Remark 3 check: worst residual of ``Btil (A d_i - d_i')`` on a grid."""

    max_residual: float
    worst_time: float
    worst_follower: int
    tolerance: float
    t_max: float = 0.0  # the last time checked


@eqx.filter_jit
def _feasibility_residuals(formation, A, btil, ts):
    """``||Btil (A d_i(t) - d_i'(t))||`` (T, N), whether d and d' are finite at each time,
    ``max |A d|`` and ``max |d'|``: one compiled program (op by op, a fresh process paid
    about 0.5 s of small compilations for this check)."""
    d, dd = jax.vmap(formation.value_and_rate)(ts)  # (T, N, n)
    Ad = jnp.einsum("ij,tkj->tki", A, d)
    res = jnp.einsum("ij,tkj->tki", btil, Ad - dd)
    res_norm = jnp.linalg.norm(res, axis=-1)
    finite = jnp.all(jnp.isfinite(d), axis=(1, 2)) & jnp.all(jnp.isfinite(dd), axis=(1, 2))
    return res_norm, finite, jnp.max(jnp.abs(Ad)), jnp.max(jnp.abs(dd))


def check_formation_feasibility(
    model: AgentModel,
    formation: Formation,
    t_grid=None,
    *,
    rtol: float = 1e-9,
    raise_on_failure: bool = True,
) -> FeasibilityReport:
    """Check condition (26) of Remark 3 on a time grid.

    The residual ``Btil (A d_i(t) - d_i'(t))`` must vanish; it is evaluated at every
    grid time for every follower.

    Args:
        model: the agent model.
        formation: the formation d(t).
        t_grid: times to check (default ``linspace(0, 60, 6001)``).
        rtol: tolerance relative to ``max(1, max |A d|, max |d'|)``, raised to 64 units
            of round-off of the computing dtype (float32 without x64).
        raise_on_failure: raise instead of returning a failing report.

    Raises:
        FormationFeasibilityError: with the worst residual, its time and its follower.
        NonFiniteError: if d(t) or d'(t) is not finite at a grid time.
    """
    ts = jnp.linspace(0.0, 60.0, 6001) if t_grid is None else jnp.asarray(t_grid, float)
    _, btil = input_decomposition(model.B)
    res_norm, finite, ad_max, dd_max = _feasibility_residuals(
        formation, jnp.asarray(model.A), jnp.asarray(btil), ts
    )
    res_norm, finite = np.asarray(res_norm), np.asarray(finite)
    if not finite.all():
        bad = float(ts[int(np.argmin(finite))])
        raise NonFiniteError(f"`formation` d(t) or d'(t) is not finite at t = {bad:.6g} s")
    scale = max(1.0, float(ad_max), float(dd_max))
    tol = dtype_rtol(rtol, ad_max.dtype) * scale
    t_idx, i_idx = np.unravel_index(int(np.argmax(res_norm)), res_norm.shape)
    report = FeasibilityReport(
        max_residual=float(res_norm.max()),
        worst_time=float(ts[t_idx]),
        worst_follower=int(i_idx) + 1,
        tolerance=tol,
        t_max=float(ts[-1]),
    )
    if raise_on_failure and report.max_residual > tol:
        raise FormationFeasibilityError(
            "Remark 3, condition (26) fails: Btil (A d_i - d_i') must vanish, but its norm "
            f"reaches {report.max_residual:.3g} (tolerance {tol:.2g}) for follower "
            f"{report.worst_follower} at t = {report.worst_time:.4g} s. The formation cannot be "
            "tracked by inputs through B; change d(t) or A."
        )
    return report


def formation_sup_norm(
    formation: Formation, *, t_max: float | None = None, samples: int = 4001, params=None
) -> float:
    """``eps0 = sup_t ||d(t)||`` (stacked over followers) on a time grid (Assumption 2).

    The grid spans ``[0, t_max]`` (default ``20 pi``, several periods of the paper's
    ring). A grid maximum is a lower estimate of the supremum; for the paper's ring
    ``||d(t)|| = 2 sqrt(3)`` is constant, so the grid value is exact there.

    Raises:
        ValueError: if ``t_max`` is not positive or d(t) is not finite on the grid.
    """
    t_max = 20 * np.pi if t_max is None else positive_scalar("t_max", t_max)
    ts = jnp.linspace(0.0, t_max, int(samples))
    d = np.asarray(jax.vmap(lambda t: formation(t, params))(ts))
    if not np.all(np.isfinite(d)):
        raise ValueError("`formation` d(t) must be finite on [0, t_max] (Assumption 2)")
    return float(np.max(np.sqrt(np.sum(d**2, axis=(1, 2)))))
