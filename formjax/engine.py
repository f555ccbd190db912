"""Batched fixed-step integrator of the closed loop (1), (2), (5), (6) with running metrics.

The closed loop of :meth:`formjax.FormationSystem.vector_field` is semilinear. Stacking one
run's state as ``y = (x0, x_1..x_N, w_1..w_N, eta_1..eta_N)`` (agent-major, ``D = n + N n +
2 N s`` entries; 26 for the paper's example) it reads

    y' = M(params) y + g(t, params) + Phi(y),   Phi(y) = gamma * nonlinearity on x0 and x_i,

where ``M`` is the linear part of (1), (2), (5), (6) with v_i of Remark 3, ``g(t)`` the
formation and command-input terms (the same for every run) and ``Phi`` the Lipschitz term.
``M`` and ``g`` are obtained from the system's own vector field (the Jacobian and the value
at ``y = 0`` with ``gamma = 0``), inside the traced program, so they stay differentiable in
c, K, the observer gain and S_true.

The batch is laid out **batch-last**: a state block ``(D, B)`` for B runs. Each step is
classical RK4 with a fixed step ``dt``; the products ``M y`` are written as explicit sums
over the structural non-zeros of M (found once from the system's matrices), in a fixed
order, so every run goes through exactly the same floating-point operations whatever B
is: a batch gives bitwise the results of a loop over single runs, of ``jax.vmap`` of the
single-run function, of any chunking and of any sharding over devices.

Metrics (see :mod:`formjax.metrics` for the definitions) are kept as running values on the
observation grid; trajectories are never stored except ``||e||`` when requested.

Why fixed steps: the loop is stability-bound (error-system eigenvalues from about -58.5 to
-0.086 in the example), so adaptive steppers sit near the explicit stability limit anyway.
Choice of dt, measured on the example against DOP853 (rtol 1e-12) on the same grid, relative
error of the ultimate bound for RK4 at a fraction f of the stability limit h_max = 0.0450 s:

    dt = 0.04   (f = 0.89): 2.3e-4   (fails the 1e-4 target: R(z) is poor near the edge)
    dt = 1/30   (f = 0.74): 7.1e-5
    dt = 0.025  (f = 0.56): 6.9e-6   <- default (obs_dt = 0.05, two steps per grid point)
    dt = 0.02   (f = 0.44): 4.8e-7

so the automatic rule takes the largest ``obs_dt / k`` below ``step_fraction = 0.6`` of
h_max, a 14x margin on the 1e-4 target for the example.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .dynamics import FormationSystem, Params, State

__all__ = [
    "SIMD_PAD",
    "BatchEngine",
    "EngineOptions",
    "LinearForm",
    "RawMetrics",
    "fast_sin",
    "flatten_state",
    "linear_form",
    "rk4_stability_limit",
    "state_size",
    "unflatten_state",
]

#: runs per block are padded to a multiple of this (see BatchEngine.run)
SIMD_PAD = 8

# RK4's stability interval on the negative real axis: |R(z)| <= 1 for z in [-2.7853, 0].
RK4_REAL_LIMIT = 2.785293563405282


# --------------------------------------------------------------------------------------
# fast sine
# --------------------------------------------------------------------------------------

# pi/2 split in three parts (Cody-Waite): q * _P1 and q * _P2 are exact for |q| < 2**20.
_P1 = 1.5707963267341256
_P2 = 6.077100628276286e-11
_P3 = 2.0222662487959506e-21
_TWO_OVER_PI = 0.6366197723675814
# Taylor coefficients; on |r| <= pi/4 the truncation errors are below 5e-17.
_SIN_C = tuple((-1) ** k / math.factorial(2 * k + 1) for k in range(1, 8))
_COS_C = tuple((-1) ** k / math.factorial(2 * k) for k in range(1, 9))


def _sin_quadrant(x, shift):
    """sin(x + shift * pi/2) by range reduction to [-pi/4, pi/4] and polynomials."""
    q = jnp.round(x * _TWO_OVER_PI)
    r = ((x - q * _P1) - q * _P2) - q * _P3
    r2 = r * r
    ps = _SIN_C[-1]
    for c in _SIN_C[-2::-1]:
        ps = ps * r2 + c
    s = r + r * r2 * ps
    pc = _COS_C[-1]
    for c in _COS_C[-2::-1]:
        pc = pc * r2 + c
    co = 1.0 + r2 * pc
    n = q + shift
    n = n - 4.0 * jnp.floor(n * 0.25)  # n mod 4 in {0, 1, 2, 3}
    val = jnp.where((n == 1.0) | (n == 3.0), co, s)
    return jnp.where(n >= 2.0, -val, val)


@jax.custom_jvp
def fast_sin(x):
    """``sin(x)`` written as jnp operations (about 5x faster than XLA:CPU's float64 sin).

    Cody-Waite range reduction by pi/2 in three parts and Taylor polynomials of degree 15
    (sin) and 16 (cos) on [-pi/4, pi/4]. Accurate to a few ulp for ``|x| < 1e5`` (tested
    against ``numpy.sin`` to 1e-14); the derivative is ``fast_sin(x + pi/2) = cos(x)``.
    Meant for the engine's inner loop where ``nonlinearity is jnp.sin``.
    """
    return _sin_quadrant(x, 0.0)


@fast_sin.defjvp
def _fast_sin_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return _sin_quadrant(x, 0.0), _sin_quadrant(x, 1.0) * dx


# element-wise nonlinearities with a faster in-loop replacement
_ELEMENTWISE_FAST = {id(jnp.sin): fast_sin, id(np.sin): fast_sin}


# --------------------------------------------------------------------------------------
# state layout and the linear form
# --------------------------------------------------------------------------------------


def state_size(system: FormationSystem) -> int:
    """D = n + N n + 2 N s, the length of one run's stacked state."""
    N, n, _, s = system.dims
    return n + N * n + 2 * N * s


def flatten_state(system: FormationSystem, y: State):
    """Stack a :class:`State` as ``(x0, x_1..x_N, w_1..w_N, eta_1..eta_N)``, shape (D,)."""
    return jnp.concatenate([jnp.ravel(y.leader), jnp.ravel(y.x), jnp.ravel(y.w), jnp.ravel(y.eta)])


def unflatten_state(system: FormationSystem, v) -> State:
    """Inverse of :func:`flatten_state` for one run (``v`` of shape (D,))."""
    N, n, _, s = system.dims
    i1, i2, i3 = n, n + N * n, n + N * n + N * s
    return State(
        leader=v[:i1], x=v[i1:i2].reshape(N, n), w=v[i2:i3].reshape(N, s), eta=v[i3:].reshape(N, s)
    )


class LinearForm(NamedTuple):
    """Affine maps of one run's stacked state y (see the module docstring).

    Attributes:
        M: ``(D, D)`` linear part of the closed loop.
        Me: ``(N n, D)`` map to the formation error e = x - d - 1 x0 (plus ``-d(t)``).
        Mw: ``(N s, D)`` map to the observer error w_til = w_hat - w (plus a d-term).
        Mu: ``(N m, D)`` map to the control input u of (5) (plus a d- and v-term).
    """

    M: Any
    Me: Any
    Mw: Any
    Mu: Any


def _affine_maps(system: FormationSystem, params: Params):
    """The four affine functions ``t, y -> (y', e, w_til, u)`` with gamma = 0 (no Phi)."""
    p0 = params._replace(gamma=jnp.zeros_like(jnp.asarray(params.gamma)))

    def vf(t, v):
        return flatten_state(system, system.vector_field(t, unflatten_state(system, v), p0))

    def err(t, v):
        return jnp.ravel(system.formation_error(t, unflatten_state(system, v), p0))

    def obs(t, v):
        return jnp.ravel(system.observer_error(t, unflatten_state(system, v), p0))

    def ctl(t, v):
        return jnp.ravel(system.control_input(t, unflatten_state(system, v), p0))

    return vf, err, obs, ctl


def linear_form(system: FormationSystem, params: Params) -> LinearForm:
    """The matrices of the affine closed loop and outputs (traceable in ``params``)."""
    D = state_size(system)
    z = jnp.zeros(D, dtype=jnp.result_type(float))
    t0 = jnp.zeros((), dtype=z.dtype)
    return LinearForm(*(jax.jacfwd(f, argnums=1)(t0, z) for f in _affine_maps(system, params)))


def _offsets(system: FormationSystem, params: Params, t):
    """``(g(t), -d(t), w_til offset, u offset)``: the affine maps at y = 0."""
    D = state_size(system)
    z = jnp.zeros(D, dtype=jnp.result_type(float))
    return tuple(f(t, z) for f in _affine_maps(system, params))


def _generic_params(system: FormationSystem, params: Params) -> Params:
    """Params with random entries: their linear form has every structural non-zero."""
    rng = np.random.default_rng(12345)
    _N, n, m, s = system.dims
    return Params(
        c=np.float64(1.0 + rng.random()),
        K=rng.normal(size=(m, n)),
        observer_gain=rng.normal(size=(s, n)),
        gamma=np.float64(0.0),
        S_true=rng.normal(size=(s, s)),
        formation=params.formation,
    )


def _pattern(mat: np.ndarray) -> tuple[tuple[int, ...], ...]:
    return tuple(tuple(int(j) for j in np.flatnonzero(row)) for row in mat)


def rk4_stability_limit(system: FormationSystem, params: Params) -> float:
    """Largest dt for which RK4 is stable on every decaying mode of M (NumPy, concrete params).

    Computed by bisection on ``max_k |R(dt lambda_k)| <= 1`` over the eigenvalues of M with
    negative real part, ``R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24``; modes on or right of the
    imaginary axis (the exosystem, an unstable A) do not limit it. The Lipschitz term
    (at most gamma) is ignored, hence the safety factor used by :class:`EngineOptions`.
    """
    M = np.asarray(jax.device_get(linear_form(system, params).M), dtype=np.float64)
    lam = np.linalg.eigvals(M)
    lam = lam[lam.real < -1e-12]
    if lam.size == 0:
        return math.inf

    def stable(h):
        z = h * lam
        r = 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24
        return bool(np.all(np.abs(r) <= 1 + 1e-12))

    lo, hi = 0.0, 3.0 / float(np.max(np.abs(lam)))
    while stable(hi):
        lo, hi = hi, 2 * hi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo


# --------------------------------------------------------------------------------------
# options
# --------------------------------------------------------------------------------------


def _multiple(name, value, unit, unit_name):
    k = value / unit
    if abs(k - round(k)) > 1e-9 * max(1.0, k) or round(k) < 1:
        raise ValueError(
            f"`{name}` = {value} must be a positive integer multiple of {unit_name} = {unit}"
        )
    return round(k)


@dataclasses.dataclass(frozen=True)
class EngineOptions:
    """Static settings of the batched engine (hashable; changing them recompiles).

    Args:
        horizon: final time T (s); default 60 s (the observer's slow modes need it).
        tail: length tau of the tail window [T - tau, T] (s); default 20 s.
        obs_dt: spacing of the observation grid on which every metric is defined (s);
            horizon and tail must be multiples of it. Default 0.05 s.
        dt: integrator step; must divide ``obs_dt``. ``None`` picks the largest
            ``obs_dt / k`` at most ``step_fraction`` times the RK4 stability limit of the
            params (0.025 s for the paper's example; see the module docstring).
        step_fraction: fraction of the stability limit allowed for an automatic dt (0.6,
            chosen by the accuracy measurement above).
        safety: an explicit dt above ``safety`` times the stability limit raises (0.95).
        envelope_dt: block length of the stored envelope (max of ||e|| per block),
            which gives the settling time; a multiple of ``obs_dt`` dividing the horizon.
        settle_rtol: a run is *settled* when the maximum of ||e|| over the window before
            the tail is at most ``(1 + settle_rtol)`` times the ultimate bound.
        tube: settling tube factor: the settling time is when ||e|| enters and stays in
            ``tube * ultimate_bound`` (resolution envelope_dt).
        divergence_bound: a run whose ||e|| or ||w_til|| exceeds it (or turns non-finite)
            is *failed*.
        soft_temperature: if set, also compute a smooth surrogate of the ultimate bound
            (temperature-weighted log-mean-exp of ||e|| over the tail) for gradients.
        fast_sin: use :func:`fast_sin` when the nonlinearity is ``jnp.sin``.
        linear: ``"sparse"`` (explicit sums over the structural non-zeros of M, bitwise
            independent of the batch size) or ``"dense"`` (``M @ Y`` matmuls).
        checkpoint: wrap each envelope block in ``jax.checkpoint`` (reverse mode memory).
        record_error_norm: also return ||e(t_j)|| on the whole observation grid (keep the
            batch small).
    """

    horizon: float = 60.0
    tail: float = 20.0
    obs_dt: float = 0.05
    dt: float | None = None
    step_fraction: float = 0.6
    safety: float = 0.95
    envelope_dt: float = 0.5
    settle_rtol: float = 0.05
    tube: float = 1.1
    divergence_bound: float = 1e6
    soft_temperature: float | None = None
    fast_sin: bool = True
    linear: str = "sparse"
    checkpoint: bool = False
    record_error_norm: bool = False

    def __post_init__(self):
        for name in (
            "horizon",
            "tail",
            "obs_dt",
            "envelope_dt",
            "divergence_bound",
            "safety",
            "step_fraction",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"`{name}` must be a finite number > 0, got {v!r}")
        if self.dt is not None and not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"`dt` must be a finite number > 0, got {self.dt!r}")
        if self.tail > self.horizon:
            raise ValueError(
                f"`tail` = {self.tail} s must not exceed `horizon` = {self.horizon} s "
                "(the tail window is [horizon - tail, horizon])"
            )
        if self.linear not in ("sparse", "dense"):
            raise ValueError(f"`linear` must be 'sparse' or 'dense', got {self.linear!r}")
        if self.soft_temperature is not None and not self.soft_temperature > 0:
            raise ValueError(f"`soft_temperature` must be > 0, got {self.soft_temperature!r}")
        if self.settle_rtol < 0 or self.tube < 1:
            raise ValueError(
                f"`settle_rtol` must be >= 0 and `tube` >= 1, got {self.settle_rtol}, {self.tube}"
            )
        _multiple("horizon", self.horizon, self.obs_dt, "obs_dt")
        _multiple("tail", self.tail, self.obs_dt, "obs_dt")
        k = _multiple("envelope_dt", self.envelope_dt, self.obs_dt, "obs_dt")
        if self.n_obs % k:
            raise ValueError(
                f"`envelope_dt` = {self.envelope_dt} must divide `horizon` = {self.horizon}"
            )
        if self.dt is not None:
            _multiple("obs_dt", self.obs_dt, self.dt, "dt")

    @property
    def n_obs(self) -> int:
        """Number of observation intervals: the grid is t_j = j obs_dt, j = 0..n_obs."""
        return round(self.horizon / self.obs_dt)

    @property
    def tail_start(self) -> int:
        """Index j0 of the first grid point of the tail window."""
        return self.n_obs - round(self.tail / self.obs_dt)

    @property
    def obs_per_block(self) -> int:
        """Observation points per envelope block."""
        return round(self.envelope_dt / self.obs_dt)

    def steps_per_obs(self) -> int:
        """RK4 steps per observation interval (dt must be resolved)."""
        if self.dt is None:
            raise ValueError("dt is not resolved; use EngineOptions.resolve(system, params)")
        return round(self.obs_dt / self.dt)

    def resolve(self, system: FormationSystem, params: Params, *, check: bool = True):
        """Options with dt chosen (dt=None) or checked against the RK4 stability limit.

        Raises:
            ValueError: if an explicit dt exceeds ``safety`` times the stability limit
                (pass ``check=False`` to run anyway).
        """
        h_max = rk4_stability_limit(system, params)
        if self.dt is None:
            k = (
                max(1, math.ceil(self.obs_dt / (self.step_fraction * h_max)))
                if math.isfinite(h_max)
                else 1
            )
            return dataclasses.replace(self, dt=self.obs_dt / k)
        if check and self.dt > self.safety * h_max:
            raise ValueError(
                f"`dt` = {self.dt} exceeds {self.safety} x the RK4 stability limit "
                f"{h_max:.4g} s of these params (fastest decaying mode of M); use a smaller "
                "dt (obs_dt / k) or dt=None to choose it automatically"
            )
        if self.dt > h_max:
            warnings.warn(
                f"dt = {self.dt} is above the RK4 stability limit {h_max:.4g}", stacklevel=2
            )
        return self


class RawMetrics(NamedTuple):
    """Per-run metrics straight from the engine, batch last (see :mod:`formjax.metrics`)."""

    ultimate_bound: Any  # (B,)
    ultimate_bound_follower: Any  # (N, B)
    previous_window_max: Any  # (B,)
    peak_error: Any  # (B,)
    peak_observer_error: Any  # (B,)
    final_observer_error: Any  # (B,)
    final_error: Any  # (B,)
    control_energy: Any  # (B,)
    finite: Any  # (B,) bool
    envelope: Any  # (n_blocks, B)
    soft_bound: Any  # (B,) or None
    error_norm: Any  # (n_obs + 1, B) or None


# --------------------------------------------------------------------------------------
# the engine
# --------------------------------------------------------------------------------------


def _safe_sqrt(ss):
    """sqrt with a finite (zero) gradient at 0."""
    pos = ss > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, ss, 1.0)), 0.0)


class BatchEngine:
    """RK4 over a batch-last block of runs with running metrics.

    Args:
        system: the static problem data (closed over: a constant of the compiled program).
        options: :class:`EngineOptions` with ``dt`` resolved (see ``EngineOptions.resolve``).

    The two entry points are pure functions of ``params`` (a traced pytree: changing c, K,
    observer gain, gamma or S_true does not recompile) and the initial states:
    :meth:`run` for a ``(D, B)`` block and :meth:`run_single` for one ``(D,)`` run.
    Both are differentiable in forward and reverse mode.
    """

    def __init__(
        self, system: FormationSystem, options: EngineOptions, params: Params | None = None
    ):
        if options.dt is None:
            raise ValueError("`options.dt` is None; call options.resolve(system, params) first")
        self.system = system
        self.options = options
        N, n, m, s = system.dims
        self.dims = (N, n, m, s)
        self.D = state_size(system)
        gp = _generic_params(system, params if params is not None else _default_params(system))
        with jax.ensure_compile_time_eval():
            lf = jax.device_get(linear_form(system, gp))
        self._pattern = {k: _pattern(np.asarray(v)) for k, v in lf._asdict().items()}
        fn = system.model.nonlinearity
        self._elementwise = _ELEMENTWISE_FAST.get(id(fn)) if options.fast_sin else None
        if self._elementwise is None and id(fn) in _ELEMENTWISE_FAST:
            self._elementwise = jnp.sin
        self._nonlinearity = fn
        self._unroll = 1

    # --- pieces -----------------------------------------------------------------------

    def _matvec(self, name, mat, rows):
        """Rows of ``mat @ Y`` for Y given as a list of rows (each (B,))."""
        if self.options.linear == "dense":
            out = jnp.dot(mat, jnp.stack(rows), precision=jax.lax.Precision.HIGHEST)
            return [out[i] for i in range(out.shape[0])]
        res = []
        zero = jnp.zeros_like(rows[0])
        for i, cols in enumerate(self._pattern[name]):
            if not cols:
                res.append(zero)
                continue
            acc = mat[i, cols[0]] * rows[cols[0]]
            for j in cols[1:]:
                acc = acc + mat[i, j] * rows[j]
            res.append(acc)
        return res

    def _phi(self, rows, gamma):
        """gamma * nonlinearity on the leader's and followers' rows (the first n + N n)."""
        N, n, _, _ = self.dims
        k = n * (N + 1)
        if self._elementwise is not None:
            return [gamma * self._elementwise(r) for r in rows[:k]]
        X = jnp.stack(rows[:k]).reshape(N + 1, n, -1)
        out = jax.vmap(jax.vmap(self._nonlinearity, in_axes=1, out_axes=1))(X).reshape(k, -1)
        return [gamma * out[i] for i in range(k)]

    def _field(self, lf, g, gamma, rows):
        lin = self._matvec("M", lf.M, rows)
        phi = self._phi(rows, gamma)
        out = [lin[i] + g[i] for i in range(self.D)]
        for i, p in enumerate(phi):
            out[i] = out[i] + p
        return out

    def _step(self, lf, gamma, g_stages, h, y):
        """One classical RK4 step of the whole block; ``y`` is a tuple of D rows (B,).

        ``g_stages`` (4, D) holds g at t, t + h/2, t + h/2, t + h. The four stages run as
        one loop (one compiled kernel) carrying the next stage's argument
        ``z = y + a k`` and the weighted sum ``acc = ((k1 + 2 k2) + 2 k3) + k4``, so each
        stage is a single fused pass over the batch; the step returns
        ``y + (h / 6) acc``. Rows are separate arrays so every fused loop runs over the
        batch axis (SIMD across runs).
        """
        dtype = y[0].dtype
        a_next = jnp.asarray([0.5 * h, 0.5 * h, h, 0.0], dtype)
        weight = jnp.asarray([1.0, 2.0, 2.0, 1.0], dtype)

        def stage(carry, xs):
            z, acc = carry
            g, a, wgt = xs
            k = self._field(lf, g, gamma, list(z))
            acc = tuple(ai + wgt * ki for ai, ki in zip(acc, k, strict=True))
            z = tuple(yi + a * ki for yi, ki in zip(y, k, strict=True))
            return (z, acc), None

        zeros = tuple(jnp.zeros_like(r) for r in y)
        (_, acc), _ = jax.lax.scan(
            stage, (y, zeros), (g_stages, a_next, weight), unroll=self._unroll
        )
        return tuple(yi + (h / 6.0) * ai for yi, ai in zip(y, acc, strict=True))

    def _observe(self, lf, ge, gw, gu, y):
        """(||e||, per-follower ||e_i|| (N, B), ||w_til||, ||u||^2) from rows ``y``."""
        N, n, _m, _s = self.dims
        y = list(y)
        e = [a + b for a, b in zip(self._matvec("Me", lf.Me, y), ge, strict=True)]
        wt = [a + b for a, b in zip(self._matvec("Mw", lf.Mw, y), gw, strict=True)]
        u = [a + b for a, b in zip(self._matvec("Mu", lf.Mu, y), gu, strict=True)]
        ef = []
        for i in range(N):
            acc = e[i * n] * e[i * n]
            for r in e[i * n + 1 : (i + 1) * n]:
                acc = acc + r * r
            ef.append(acc)
        ee = ef[0]
        for a in ef[1:]:
            ee = ee + a
        ww = wt[0] * wt[0]
        for a in wt[1:]:
            ww = ww + a * a
        uu = u[0] * u[0]
        for a in u[1:]:
            uu = uu + a * a
        return _safe_sqrt(ee), jnp.stack([_safe_sqrt(a) for a in ef]), _safe_sqrt(ww), uu

    # --- entry points ------------------------------------------------------------------

    def run(self, params: Params, Y0) -> RawMetrics:
        """Integrate a block of runs ``Y0`` of shape ``(D, B)`` and return its metrics.

        The block is padded with zero states to a multiple of :data:`SIMD_PAD` runs: XLA:CPU
        vectorises the loop over the batch 8 wide, and a run that falls in the scalar
        remainder loop may be rounded differently (a multiply-add contracted or not), so
        padding is what makes a run's result bitwise independent of the block size.
        """
        Y0 = jnp.asarray(Y0)
        if Y0.ndim != 2 or Y0.shape[0] != self.D:
            raise ValueError(f"`Y0` must have shape (D, B) = ({self.D}, B), got {Y0.shape}")
        B = Y0.shape[1]
        Bp = -(-B // SIMD_PAD) * SIMD_PAD
        if Bp != B:
            Y0 = jnp.concatenate([Y0, jnp.zeros((self.D, Bp - B), Y0.dtype)], axis=1)
        out = self._run_padded(params, Y0)
        return jax.tree_util.tree_map(lambda a: a[..., :B], out)

    def _run_padded(self, params: Params, Y0) -> RawMetrics:
        o = self.options
        N = self.dims[0]
        dtype = Y0.dtype
        lf = linear_form(self.system, params)
        lf = LinearForm(*(jnp.asarray(a, dtype) for a in lf))
        params = params._replace(gamma=jnp.asarray(params.gamma, dtype))
        k_steps = o.steps_per_obs()
        h = o.dt
        j0, n_tail = o.tail_start, o.n_obs - o.tail_start
        jp = max(0, j0 - n_tail)
        K = o.obs_per_block
        n_blocks = o.n_obs // K
        T_s = o.soft_temperature
        B = Y0.shape[1]

        # offsets shared by every run: g at the step points and half points, and the
        # output offsets on the observation grid (computed once, outside the loop)
        n_steps = o.n_obs * k_steps
        t_full = jnp.arange(n_steps + 1).astype(dtype) * h
        t_half = t_full[:-1] + 0.5 * h
        g_full = jax.vmap(lambda t: _offsets(self.system, params, t)[0])(t_full)
        g_half = jax.vmap(lambda t: _offsets(self.system, params, t)[0])(t_half)
        t_obs = jnp.arange(o.n_obs + 1).astype(dtype) * o.obs_dt
        _, ge_all, gw_all, gu_all = jax.vmap(lambda t: _offsets(self.system, params, t))(t_obs)
        # the system's matrices are float64: keep every offset in the state's dtype
        g_full, g_half, ge_all, gw_all, gu_all = (
            jnp.asarray(a, dtype) for a in (g_full, g_half, ge_all, gw_all, gu_all)
        )

        def observe(j, y):
            return self._observe(lf, ge_all[j], gw_all[j], gu_all[j], y)

        y0 = tuple(Y0[i] for i in range(self.D))
        ne0, nf0, nw0, uu0 = observe(0, y0)
        neg = jnp.full((B,), -jnp.inf, dtype)
        in_tail0 = j0 == 0
        in_prev0 = jp <= 0 < j0
        carry0 = dict(
            Y=y0,
            ub=jnp.where(in_tail0, ne0, neg),
            ubf=jnp.where(in_tail0, nf0, jnp.full((N, B), -jnp.inf, dtype)),
            prev=jnp.where(in_prev0, ne0, neg),
            peak=ne0,
            peak_w=nw0,
            energy=jnp.zeros((B,), dtype),
            uu=uu0,
            ne=ne0,
            nw=nw0,
            soft_m=jnp.where(in_tail0, ne0, neg),
            soft_a=jnp.where(in_tail0, 1.0, 0.0).astype(dtype) * jnp.ones((B,), dtype),
        )

        def obs_step(c, j):
            # j: index of the grid point reached at the end of this interval (1..n_obs)
            Y = c["Y"]
            base = (j - 1) * k_steps

            def one_step(q, Y):
                i = base + q
                gs = jnp.stack([g_full[i], g_half[i], g_half[i], g_full[i + 1]])
                return self._step(lf, params.gamma, gs, h, Y)

            Y = jax.lax.fori_loop(0, k_steps, one_step, Y) if k_steps > 1 else one_step(0, Y)
            ne, nf, nw, uu = observe(j, Y)
            in_tail = j >= j0
            in_prev = (j >= jp) & (j < j0)
            out = dict(
                Y=Y,
                ub=jnp.where(in_tail, jnp.maximum(c["ub"], ne), c["ub"]),
                ubf=jnp.where(in_tail, jnp.maximum(c["ubf"], nf), c["ubf"]),
                prev=jnp.where(in_prev, jnp.maximum(c["prev"], ne), c["prev"]),
                peak=jnp.maximum(c["peak"], ne),
                peak_w=jnp.maximum(c["peak_w"], nw),
                energy=c["energy"] + (0.5 * o.obs_dt) * (c["uu"] + uu),
                uu=uu,
                ne=ne,
                nw=nw,
                soft_m=c["soft_m"],
                soft_a=c["soft_a"],
            )
            if T_s is not None:
                m_new = jnp.where(in_tail, jnp.maximum(c["soft_m"], ne), c["soft_m"])
                m_fin = jnp.where(jnp.isfinite(m_new), m_new, 0.0)
                m_old = jnp.where(jnp.isfinite(c["soft_m"]), c["soft_m"], m_fin)
                # mask the exponent, not its value: exp of an unmasked argument before
                # the tail overflows, and 0 * inf in the where's gradient is NaN
                arg = jnp.where(in_tail, (ne - m_fin) / T_s, -jnp.inf)
                acc = c["soft_a"] * jnp.exp((m_old - m_fin) / T_s) + jnp.exp(arg)
                out["soft_m"], out["soft_a"] = m_new, acc
            return out, ne

        def block(c, b):
            js = b * K + 1 + jnp.arange(K)
            c, ys = jax.lax.scan(obs_step, c, js)
            return c, (jnp.max(ys, axis=0), ys if o.record_error_norm else None)

        if o.checkpoint:
            block = jax.checkpoint(block)

        c, (env, ys) = jax.lax.scan(block, carry0, jnp.arange(n_blocks))
        env = env.at[0].max(ne0)
        Yf = c["Y"]
        finite = (
            jnp.all(jnp.isfinite(jnp.stack(Yf)), axis=0)
            & jnp.isfinite(c["peak"])
            & jnp.isfinite(c["peak_w"])
        )
        finite = finite & (c["peak"] <= o.divergence_bound) & (c["peak_w"] <= o.divergence_bound)
        ne_f, nw_f = c["ne"], c["nw"]
        soft = None
        if T_s is not None:
            soft = c["soft_m"] + T_s * jnp.log(c["soft_a"] / (n_tail + 1))
        err_norm = None
        if o.record_error_norm:
            err_norm = jnp.concatenate([ne0[None, :], ys.reshape(n_blocks * K, B)], axis=0)
        return RawMetrics(
            ultimate_bound=c["ub"],
            ultimate_bound_follower=c["ubf"],
            previous_window_max=c["prev"],
            peak_error=c["peak"],
            peak_observer_error=c["peak_w"],
            final_observer_error=nw_f,
            final_error=ne_f,
            control_energy=c["energy"],
            finite=finite,
            envelope=env,
            soft_bound=soft,
            error_norm=err_norm,
        )

    def run_single(self, params: Params, y0) -> RawMetrics:
        """One run (``y0`` of shape (D,)): :meth:`run` on a block of one, batch axis dropped."""
        y0 = jnp.asarray(y0)
        if y0.shape != (self.D,):
            raise ValueError(f"`y0` must have shape (D,) = ({self.D},), got {y0.shape}")
        out = self.run(params, y0[:, None])
        return jax.tree_util.tree_map(lambda a: a[..., 0], out)


def _default_params(system: FormationSystem) -> Params:
    _N, n, m, s = system.dims
    return Params(
        c=np.float64(1.0),
        K=np.zeros((m, n)),
        observer_gain=np.zeros((s, n)),
        gamma=np.float64(0.0),
        S_true=np.asarray(system.S),
        formation=system.formation.params,
    )
