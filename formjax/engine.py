"""Batched integrator of the closed loop (1), (2), (5), (6) with running metrics.

The closed loop of :meth:`formjax.FormationSystem.vector_field` is semilinear. Stacking one
run's state as ``y = (x0, x_1..x_N, w_1..w_N, eta_1..eta_N)`` (agent-major, ``D = n + N n +
2 N s`` entries) it reads

    y' = M(params) y + g(t, params) + Phi(y),   Phi(y) = gamma * nonlinearity on x0 and x_i,

where ``M`` is the linear part (the Jacobian of the system's own vector field at y = 0 with
gamma = 0, taken inside the traced program, so it stays differentiable in c, K, the observer
gain, S_true and the graph's weights), ``g(t)`` the formation and command-input terms, the
same for every run, and ``Phi`` the Lipschitz term.

Two kernels, both with a traced program whose size does not depend on N (the structure is
in array shapes and contractions, never in Python loops over agents or non-zeros):

``"exp"`` (exponential integrator)
    ETDRK4 of Cox and Matthews on the deviation ``U = y - y_p`` from a particular solution
    ``y_p' = M y_p + g(t)`` that is the same for every run: ``U' = M U + Phi(U + y_p(t))``.
    The linear part is integrated exactly with ``exp(M h)`` and ``phi_k(M h)`` (one matrix
    exponential of a 4D x 4D block matrix per study); ``y_p`` is tabulated once per study by
    the exact propagator plus 3-point Gauss-Legendre quadrature of the forcing (order 6 on
    sub-steps of at most 0.05 s), so any smooth forcing is treated, harmonic or not, at the
    same per-run cost. The step is limited by the accuracy on the Lipschitz term only, not
    by the stiff linear modes. The batch is laid out runs-first, ``(B, D)``, and every
    product is ``Y @ W`` with the batch as the GEMM's rows: XLA:CPU's GEMM computes each
    row with the same operations whatever the number of rows (measured; the column layout
    ``W @ Y`` is not), so a run's result is bitwise independent of the batch. The stages
    are formed on the nonlinear rows only (:class:`ExpStep`). Outputs on the observation
    grid between step ends: the scheme's exact dense output in a phase starting at t = 0,
    Hermite interpolation from the last three step ends after the start-up phase
    (``EngineOptions.dense_output``).

    Per-run graphs (``graphs`` of :meth:`BatchEngine.run`: random topologies, random edge
    weights): each run's matrix functions are computed inside the batched program (vmapped
    over the graphs, :meth:`BatchEngine.prepare`) and the step's products are per run. The
    particular solution is then the formation trajectory ``y* = (0, d(t), 0, 0)``
    (:func:`formation_solution`), which solves the affine part for every graph (the
    relative state z vanishes on it), so it is shared and costs nothing per run; ETDRK4
    carries the homogeneous difference between two particular solutions exactly, so the
    steps equal those of the shared path to round-off (with Hermite output inside the
    steps, to the interpolation's error of that difference).
``"rk4"`` (explicit)
    Classical RK4. Up to ``RK4_DENSE_MAX_STATE`` states and one graph for all runs: on the
    dense linear form, one batch-first GEMM ``Y @ M^T`` per stage (bitwise like the
    exponential kernel). Otherwise (large networks, and studies where every run has its
    own graph) the network kernel of :mod:`formjax.network_kernel`: per-agent blocks
    derived from the vector field, agents' arrays with the runs last, the Laplacian an
    edge list with ``segment_sum``; its cost per run is linear in the number of edges.

The step is chosen by accuracy (:func:`choose_step`): step doubling on a pilot batch (the
first runs of seed 0, whatever the study's seed, so that the step, like the compiled
program, is one per scenario), the largest step whose estimated relative error of the
ultimate bound is at most ``rtol`` (default 1e-5). Metrics (see :mod:`formjax.metrics`)
are kept as running values on the observation grid; trajectories are never stored except
``||e||`` when requested.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import runge_kutta
from ._fingerprint import fingerprint, system_key
from ._grid import ENVELOPE_DT, OBS_DT, check_grid, ratio, step_layout
from .dynamics import FormationSystem, Params, State
from .sampling import InitialConditions, run_key, sample_graph

__all__ = [
    "SIMD_PAD",
    "BatchEngine",
    "EngineOptions",
    "LinearForm",
    "RawMetrics",
    "StepChoice",
    "StepSizeError",
    "choose_step",
    "exp_table_bytes",
    "fast_sin",
    "flatten_state",
    "formation_solution",
    "linear_form",
    "rk4_stability_limit",
    "state_size",
    "unflatten_state",
]

#: runs per block are padded to a multiple of this (see BatchEngine.run)
SIMD_PAD = 8

#: the "auto" integrator uses the exponential kernel up to this stacked state size D. Its
#: per-study matrix functions cost O(D^3) (:func:`_phi_functions`: 2-3 s at D = 386, where
#: it ran 15x (random digraph, N = 64) to 127x (complete digraph) as many runs/s as RK4;
#: 16 s at D = 1,538 (N = 256), for 5x, and the step choice prepares three step sizes)
EXP_MAX_STATE = 512

#: the "auto" integrator uses the exponential kernel for studies whose runs have their own
#: graphs up to this D: each run then computes its own matrix functions, O(D^3) per run
#: (:meth:`BatchEngine.prepare` with ``graphs``), which outgrows RK4's O(D^2) per step
EXP_PER_RUN_MAX_STATE = 64

#: the exponential kernel with per-run graphs integrates a block this many runs at a time
#: (:meth:`BatchEngine.run`): each step reads every run's own matrices, which for larger
#: blocks fall out of the cache
PER_RUN_BLOCK = 128

#: RK4 with one graph for all runs: the dense linear form (one D x D GEMM per stage) up to
#: this D, the network kernel (linear in N) above; measured equal at N = 64 (D = 386)
RK4_DENSE_MAX_STATE = 400

#: "auto" Laplacian of the RK4 network kernel: the system's edge list above this many
#: followers, else the dense contraction (the edge list was faster at every N measured)
SPARSE_MIN_FOLLOWERS = 0

# RK4's stability interval on the negative real axis: |R(z)| <= 1 for z in [-2.7853, 0].
RK4_REAL_LIMIT = 2.785293563405282


class StepSizeError(ValueError):
    """No step meets the accuracy target within the allowed work (or an explicit dt misses it)."""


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
    return _sin_quadrants(x, (shift,))[0]


def _sin_quadrants(x, shifts):
    """``sin(x + k pi/2)`` for each k in ``shifts``, sharing one range reduction and one
    evaluation of both polynomials (the sine and its derivative in one pass)."""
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
    out = []
    for shift in shifts:
        n = q + shift
        n = n - 4.0 * jnp.floor(n * 0.25)  # n mod 4 in {0, 1, 2, 3}
        val = jnp.where((n == 1.0) | (n == 3.0), co, s)
        out.append(jnp.where(n >= 2.0, -val, val))
    return out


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
    sin, cos = _sin_quadrants(x, (0.0, 1.0))
    return sin, cos * dx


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


_LINEAR_FNS: dict = {}


def concrete_linear_form(system: FormationSystem, params: Params) -> LinearForm:
    """:func:`linear_form` at concrete ``params``, by one jitted program per system (kept
    per process by :func:`~formjax._fingerprint.system_key`) instead of op by op: the
    step rules, the step checks and the tuners call it for every gain they try."""

    def build():
        return jax.jit(lambda p: linear_form(system, p))

    fn = _memo(_LINEAR_FNS, system_key(system), build)
    return fn(jax.tree_util.tree_map(np.asarray, params))


def _offsets(system: FormationSystem, params: Params, t):
    """``(g(t), -d(t), w_til offset, u offset)``: the affine maps at y = 0."""
    D = state_size(system)
    z = jnp.zeros(D, dtype=jnp.result_type(float))
    return tuple(f(t, z) for f in _affine_maps(system, params))


def formation_solution(system: FormationSystem, params: Params, t):
    """``y*(t)``: the leader at rest at 0, every follower on its formation point
    ``x_i = d_i(t)``, ``w = 0`` and ``eta = 0`` (stacked, shape (D,)).

    It solves the closed loop's affine part ``y' = M y + g(t)`` for every graph and every
    gain: with ``x - d = 0`` and ``x0 = 0`` the relative state z of (5) vanishes, so does
    ``w_hat``, ``u`` is the command input v and ``x' = A d + B v = d'`` by condition (26) of
    Remark 3 (which the system checks at construction). The exponential kernel uses it as
    the particular solution of studies whose runs have their own graphs; what a formation
    leaves of (26) in round-off is kept as a forcing (:meth:`BatchEngine.prepare`).
    """
    N, n, _, s = system.dims
    d = jnp.asarray(system.formation(t, params.formation))
    y = State(
        leader=jnp.zeros(n, d.dtype),
        x=d,
        w=jnp.zeros((N, s), d.dtype),
        eta=jnp.zeros((N, s), d.dtype),
    )
    return flatten_state(system, y)


def rk4_stability_limit(system: FormationSystem, params: Params) -> float:
    """Largest dt for which RK4 is stable on every decaying mode of M (NumPy, concrete params).

    Computed by bisection on ``max_k |R(dt lambda_k)| <= 1`` over the eigenvalues of M with
    negative real part, ``R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24``; modes on or right of the
    imaginary axis (the exosystem, an unstable A) do not limit it. The Lipschitz term
    (at most gamma) is ignored, hence the safety factor used by :class:`EngineOptions`.
    """
    M = np.asarray(jax.device_get(concrete_linear_form(system, params).M), dtype=np.float64)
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
# options and the step choice
# --------------------------------------------------------------------------------------


_ratio = ratio


class StepChoice(NamedTuple):
    """How the step was chosen, for a study's summary.

    Attributes:
        integrator: ``"exp"`` or ``"rk4"``.
        dt: the step (s).
        rule: ``"accuracy"`` (step doubling on a pilot batch), ``"explicit"`` (the user's
            dt, checked on the pilot) or ``"stability"`` (RK4's stability rule, no check).
        rtol: the target relative error of the ultimate bound.
        estimated_error: ``max_r |ub_r(dt) - ub_r(dt / 2)| / ub_r(dt / 2)`` over the pilot
            runs (an estimate of the error at dt, pessimistic by the order's factor: the
            error at dt / 2 is about 16 times smaller), NaN if not estimated.
        pilot_runs: runs of the pilot batch (the first runs of the pilot seed).
        tried: ``((dt, estimated_error), ...)`` in the order tried.
        note: why a candidate was rejected or why no estimate exists.
    """

    integrator: str
    dt: float
    rule: str
    rtol: float
    estimated_error: float
    pilot_runs: int
    tried: tuple = ()
    note: str = ""

    @property
    def met(self) -> bool | None:
        """The accuracy verdict: the estimated error is at most ``rtol`` (None: the error
        was not estimated, e.g. the stability rule or an unchecked explicit dt)."""
        if math.isnan(self.estimated_error):
            return None
        return bool(self.estimated_error <= self.rtol)

    def to_dict(self) -> dict:
        d = self._asdict()
        d["tried"] = [list(t) for t in self.tried]
        d["met"] = self.met
        return d


@dataclasses.dataclass(frozen=True)
class EngineOptions:
    """Static settings of the batched engine (hashable; changing them recompiles).

    Args:
        horizon: final time T (s); default 60 s (the observer's slow modes need it).
        tail: length tau of the tail window [T - tau, T] (s); default 20 s.
        obs_dt: spacing of the observation grid on which every metric is defined (s);
            horizon and tail must be multiples of it. Default 0.05 s. The ultimate bound is
            a maximum over the grid points, so a coarse grid measures a smaller number than
            the continuous-time supremum; "right" means equal, to ``rtol``, to the same
            grid maximum of the exact solution (what the step choice controls).
        dt: integrator step: ``obs_dt / k``, or (exponential integrator only) ``k obs_dt``
            dividing ``envelope_dt``. ``None`` chooses it by accuracy (:func:`choose_step`).
        integrator: ``"auto"`` (``"exp"`` when the stacked state has at most
            :data:`EXP_MAX_STATE` entries, or :data:`EXP_PER_RUN_MAX_STATE` when every run
            has its own graph, else ``"rk4"``),
            ``"exp"`` (ETDRK4 on the semilinear loop) or ``"rk4"`` (explicit, structured).
        rtol: target relative error of the ultimate bound for the step choice (1e-5).
        step: ``"accuracy"`` (default) or ``"stability"`` (RK4 only: the largest
            ``obs_dt / k`` below ``step_fraction`` times the RK4 stability limit, no pilot).
        pilot_runs: runs of the pilot batch of the step choice (16).
        max_steps: the most steps per run the step choice may pick; beyond it the study
            is refused (:class:`StepSizeError`).
        warmup: exponential integrator: length (s) of a start-up phase with a smaller step
            (rounded down to envelope blocks, ending before the tail): the initial
            transient (x far from the formation, sin(x) far from polynomial over a long
            step) would otherwise leave an error that the slow observer modes carry into
            the tail. 0 disables it.
        warmup_factor: the start-up step is ``obs_dt / k``, the largest at most
            ``dt / warmup_factor``.
        dense_output: exponential integrator, steps longer than obs_dt: how the outputs at
            the grid points inside a step are computed. ``"exact"``: the scheme's own
            continuous extension (the stage values of the nonlinearity integrated exactly;
            a (D + 3r) x (k q) product per step, right in the initial transient whose fast
            modes change inside a step); ``"hermite"``: Hermite interpolation of the
            outputs from their values and derivatives at the step ends (a (D + r) x 2q
            product per step): the quintic through the ends t - h, t, t + h (sixth order
            where the solution is smooth on the step's scale; the cubic through t, t + h,
            fourth order, on a phase's first step, where t - h is not a step end).
            ``"auto"`` (default): exact in a phase that starts at t = 0, Hermite
            after the start-up phase (whose small steps cover the transient). The step
            choice measures the result either way.
        check_dt: check an explicit dt on the pilot batch (:func:`check_step`) when the
            options are resolved (True); False trusts it (RK4's stability guard still
            applies).
        step_fraction, safety: the stability rule's fraction, and the fraction of the RK4
            stability limit above which an explicit RK4 dt raises (0.6, 0.95).
        envelope_dt: block length of the stored envelope (max of ||e|| per block),
            which gives the settling time; a multiple of ``obs_dt`` dividing the horizon.
        settle_rtol: a run is *settled* when the maximum of ||e|| over the window before
            the tail and the ultimate bound (the tail's maximum) agree within a factor
            ``1 + settle_rtol`` either way (neither still shrinking nor rising).
        growth_factor: a run is *growing* (flagged, and kept out of the statistics) when
            its ultimate bound exceeds ``growth_factor`` times the maximum over the window
            before the tail and, within the tail, the maximum over its second half exceeds
            ``sqrt(growth_factor)`` times that over its first half: the two growth ratios
            of an error that grows exponentially at the rate ``ln(growth_factor) / tail``
            (see :mod:`formjax.metrics`).
        tube: settling tube factor: the settling time is when ||e|| enters and stays in
            ``tube * ultimate_bound`` (resolution envelope_dt).
        divergence_bound: a run whose ||e|| or ||w_til|| exceeds it (or turns non-finite)
            is *failed*.
        soft_temperature: if set, also compute a smooth surrogate of the ultimate bound
            (temperature-weighted log-mean-exp of ||e|| over the tail) for gradients.
        fast_sin: use :func:`fast_sin` for ``jnp.sin``; ``None`` (default) does on the CPU
            backend only (XLA:CPU's float64 sin is slow; GPUs have a fast one).
        laplacian: ``"auto"``, ``"dense"`` (contraction with the adjacency rows) or
            ``"sparse"`` (edge list + ``segment_sum``) for the RK4 network kernel's
            Laplacian; auto is sparse above :data:`SPARSE_MIN_FOLLOWERS` followers.
        checkpoint: wrap each envelope block in ``jax.checkpoint`` (reverse mode memory).
        record_error_norm: also return ||e(t_j)|| on the whole observation grid (keep the
            batch small).
        accuracy: the :class:`StepChoice` that resolved dt (set by :meth:`resolve`; not part
            of the options' identity).
    """

    horizon: float = 60.0
    tail: float = 20.0
    obs_dt: float = OBS_DT
    dt: float | None = None
    integrator: str = "auto"
    rtol: float = 1e-5
    step: str = "accuracy"
    pilot_runs: int = 16
    max_steps: int = 400_000
    warmup: float = 5.0
    warmup_factor: int = 5
    dense_output: str = "auto"
    check_dt: bool = True
    step_fraction: float = 0.6
    safety: float = 0.95
    envelope_dt: float = ENVELOPE_DT
    settle_rtol: float = 0.05
    growth_factor: float = 2.0
    tube: float = 1.1
    divergence_bound: float = 1e6
    soft_temperature: float | None = None
    fast_sin: bool | None = None
    laplacian: str = "auto"
    checkpoint: bool = False
    record_error_norm: bool = False
    accuracy: StepChoice | None = dataclasses.field(default=None, compare=False, repr=False)

    def __post_init__(self):
        for name in (
            "horizon",
            "tail",
            "obs_dt",
            "envelope_dt",
            "divergence_bound",
            "safety",
            "step_fraction",
            "rtol",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"`{name}` must be a finite number > 0, got {v!r}")
        if self.dt is not None and not (
            isinstance(self.dt, int | float) and math.isfinite(self.dt) and self.dt > 0
        ):
            raise ValueError(f"`dt` must be a finite number > 0, got {self.dt!r}")
        for name, allowed in (
            ("integrator", ("auto", "exp", "rk4")),
            ("step", ("accuracy", "stability")),
            ("laplacian", ("auto", "dense", "sparse")),
            ("dense_output", ("auto", "exact", "hermite")),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"`{name}` must be one of {', '.join(map(repr, allowed))}, "
                    f"got {getattr(self, name)!r}"
                )
        if self.step == "stability" and self.integrator == "exp":
            raise ValueError("`step` = 'stability' is RK4's rule; use integrator='rk4' or 'auto'")
        if not (isinstance(self.warmup, int | float) and 0 <= self.warmup < math.inf):
            raise ValueError(f"`warmup` must be a finite number >= 0, got {self.warmup!r}")
        for name in ("pilot_runs", "max_steps", "warmup_factor"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"`{name}` must be an integer >= 1, got {v!r}")
        if self.soft_temperature is not None and not self.soft_temperature > 0:
            raise ValueError(f"`soft_temperature` must be > 0, got {self.soft_temperature!r}")
        if not (isinstance(self.growth_factor, int | float) and 1 < self.growth_factor < math.inf):
            raise ValueError(
                f"`growth_factor` must be a finite number > 1, got {self.growth_factor!r}"
            )
        if self.settle_rtol < 0 or self.tube < 1:
            raise ValueError(
                f"`settle_rtol` must be >= 0 and `tube` >= 1, got {self.settle_rtol}, {self.tube}"
            )
        # the grid (tail window, multiples of obs_dt, dt's layout, max_steps): the one
        # validator the CLI runs on its flags too; an explicit dt is held to max_steps
        # when the options are resolved (check_max_steps), so that internal copies at
        # other steps (the pilots) are not refused here
        check_grid(
            **self.grid_keywords(),
            dt=self.dt,
            integrator=self.integrator,
            step=self.step,
            max_steps=self.max_steps,
        )

    # --- grid ---------------------------------------------------------------------------

    def grid_keywords(self) -> dict:
        """The observation grid by keyword: ``horizon, tail, obs_dt, envelope_dt``."""
        return dict(
            horizon=self.horizon, tail=self.tail, obs_dt=self.obs_dt, envelope_dt=self.envelope_dt
        )

    def metric_keywords(self) -> dict:
        """The grid and the metric settings by the keywords of
        :func:`formjax.metrics.metrics_from_samples` (the NumPy reference of
        :func:`formjax.metrics.finalize`)."""
        return dict(
            self.grid_keywords(),
            settle_rtol=self.settle_rtol,
            growth_factor=self.growth_factor,
            tube=self.tube,
            divergence_bound=self.divergence_bound,
        )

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

    def _step_layout(self, dt, integrator):
        """``(steps per macro interval, grid points per macro interval)`` for step dt."""
        return step_layout(dt, self.obs_dt, self.envelope_dt, integrator)

    def _warmup_step(self, dt) -> float:
        """The start-up step for main step dt: the largest valid step (``obs_dt / k``, or
        ``k obs_dt`` dividing ``envelope_dt``) at most ``dt / warmup_factor``. It scales with
        dt, so that the step choice, which compares dt with a smaller step, refines the
        start-up phase too (a start-up step fixed at obs_dt for every dt >= 0.25 s made the
        two pilots identical whenever the bound was set in the start-up phase, and the
        estimated error exactly 0)."""
        return self._valid_step_at_most(dt / self.warmup_factor)

    def _valid_step_at_most(self, target) -> float:
        """The largest valid step (``obs_dt / k``, or ``k obs_dt`` dividing ``envelope_dt``)
        at most ``target``."""
        if target >= self.obs_dt * (1 - 1e-9):
            K = self.obs_per_block
            m = max(
                m for m in range(1, K + 1) if K % m == 0 and m * self.obs_dt <= target * (1 + 1e-9)
            )
            return m * self.obs_dt
        return self.obs_dt / math.ceil(self.obs_dt / target - 1e-9)

    def steps_per_obs(self) -> int:
        """Integrator steps per observation interval (1 when dt >= obs_dt)."""
        if self.dt is None:
            raise ValueError("dt is not resolved; use EngineOptions.resolve(system, params)")
        return self._step_layout(self.dt, self.integrator)[0]

    def n_steps(self) -> int:
        """Steps per run over the horizon (dt resolved)."""
        return round(self.horizon / self.dt)

    # --- resolution ----------------------------------------------------------------------

    def integrator_for(self, system: FormationSystem, per_run_graph: bool = False) -> str:
        """The integrator ``"auto"`` resolves to for this system (``per_run_graph``: every
        run has its own graph, so the exponential kernel's matrix functions are per run and
        ``"auto"`` takes it only up to :data:`EXP_PER_RUN_MAX_STATE` states)."""
        if self.integrator != "auto":
            return self.integrator
        limit = EXP_PER_RUN_MAX_STATE if per_run_graph else EXP_MAX_STATE
        if self.step == "stability" or state_size(system) > limit:
            return "rk4"
        return "exp"

    def resolve(
        self,
        system: FormationSystem,
        params: Params,
        *,
        check: bool = True,
        initial=None,
        seed: int = 0,
    ) -> EngineOptions:
        """Options with the integrator and dt resolved (and an explicit dt checked).

        Args:
            system, params: the scenario (concrete params).
            check: check an explicit dt on the pilot batch (warns when its estimated error
                exceeds ``rtol``); RK4 above ``safety`` times its stability limit raises.
            initial: the study's :class:`~formjax.InitialConditions` (the pilot runs are
                drawn from it); default the paper's distribution.
            seed: the pilot's seed: its runs are ``0 .. pilot_runs - 1`` of this seed
                (:func:`formjax.run_study` uses 0 for every study, so the step does not
                depend on the study's seed).

        Raises:
            StepSizeError: when no step meets ``rtol`` within ``max_steps`` steps per run.
            ValueError: an explicit RK4 dt above ``safety`` times the stability limit.
        """
        per_run = getattr(initial, "graphs", None) is not None
        integ = self.integrator_for(system, per_run)
        rk4_guard = check
        check = check and self.check_dt
        o = dataclasses.replace(self, integrator=integ)
        if integ == "rk4" and self.step == "stability":
            return o._resolve_stability(system, params, check)
        if self.dt is None:
            return choose_step(system, params, o, initial=initial, seed=seed)
        check_max_steps(o, self.dt)
        if integ == "rk4" and rk4_guard and state_size(system) <= 2048:
            h_max = rk4_stability_limit(system, params)
            if self.dt > self.safety * h_max:
                raise ValueError(
                    f"`dt` = {self.dt} exceeds {self.safety} x the RK4 stability limit "
                    f"{h_max:.4g} s of these params (fastest decaying mode of M); use a "
                    "smaller dt (obs_dt / k), the exponential integrator, or dt=None"
                )
        if not check:
            choice = StepChoice(
                integ,
                float(self.dt),
                "explicit",
                self.rtol,
                math.nan,
                0,
                note="not checked (check=False)",
            )
            return dataclasses.replace(o, accuracy=choice)
        return check_step(system, params, o, initial=initial, seed=seed)

    def _resolve_stability(self, system, params, check):
        h_max = rk4_stability_limit(system, params)
        if self.dt is None:
            k = (
                max(1, math.ceil(self.obs_dt / (self.step_fraction * h_max)))
                if math.isfinite(h_max)
                else 1
            )
            dt = self.obs_dt / k
        else:
            dt = self.dt
            if check and dt > self.safety * h_max:
                raise ValueError(
                    f"`dt` = {dt} exceeds {self.safety} x the RK4 stability limit "
                    f"{h_max:.4g} s of these params (fastest decaying mode of M); use a "
                    "smaller dt (obs_dt / k) or dt=None to choose it automatically"
                )
        check_max_steps(self, dt)
        choice = StepChoice(
            "rk4",
            float(dt),
            "stability",
            self.rtol,
            math.nan,
            0,
            note=f"RK4 stability limit {h_max:.4g} s; accuracy not estimated",
        )
        return dataclasses.replace(self, dt=dt, integrator="rk4", accuracy=choice)


def check_max_steps(options: EngineOptions, dt: float) -> None:
    """:class:`StepSizeError` when step ``dt`` needs more than ``options.max_steps`` steps
    per run over the horizon (an explicit dt is held to the same budget as a chosen one)."""
    steps = round(options.horizon / float(dt))
    if steps > options.max_steps:
        raise StepSizeError(
            f"`dt` = {float(dt):.4g} s needs {steps} steps per run over `horizon` = "
            f"{options.horizon} s, more than `max_steps` = {options.max_steps}; raise "
            "`max_steps`, use a larger dt or shorten the horizon"
        )


def exp_table_bytes(system: FormationSystem, options: EngineOptions) -> int:
    """Memory of the exponential kernel's per-study tables for ``options.dt``, with the
    temporaries that build them (0 for RK4 or an unresolved dt).

    :meth:`BatchEngine.prepare` tabulates the particular solution on a fine grid that
    divides every half step and the observation step (sub-steps of at most 0.05 s): the
    forcing at 4 quadrature nodes per sub-step (``g``, the output offsets, their slices),
    its propagated sum and ``y_p`` itself, about ``12 D + 4 q + 2 r`` values per sub-step
    (D states, q outputs, r nonlinear rows), plus the matrix functions (a few ``D x D`` per
    tabulated step) and the outputs on the observation grid. The fine grid follows the
    smallest half step, the start-up phase's included, so it grows as ``horizon / dt``.
    """
    if options.dt is None:
        return 0
    integ = options.integrator
    if integ == "auto":
        integ = options.integrator_for(system)
    if integ != "exp":
        return 0
    eng = BatchEngine(system, dataclasses.replace(options, integrator=integ))
    n_fine = round(options.horizon / eng.fine_dt)
    D, r, q = eng.D, eng.r, eng.q
    n_taus = 1 + sum(1 + (ph.k_obs if ph.k_obs > 1 and not ph.hermite else 0) for ph in eng.phases)
    per_fine = 12 * D + 4 * q + 2 * r
    return 8 * (n_fine * per_fine + (options.n_obs + 1) * (D + 2 * q) + n_taus * 6 * D * D)


def _check_table_memory(system, o: EngineOptions, h: float, tried) -> None:
    """Refuse a pilot step whose exponential-kernel tables cannot fit, before compiling."""
    from ._size import COMPILE_BYTES, ResourceError, memory_budget

    need = exp_table_bytes(system, dataclasses.replace(o, dt=h)) + COMPILE_BYTES
    avail = memory_budget()
    if need > avail:
        gib = 2.0**30
        why = (
            "; estimated errors so far "
            + ", ".join(f"{float(f'{a:.4g}')} s: {float(f'{e:.2g}')}" for a, e in tried)
            if tried
            else ""
        )
        raise ResourceError(
            f"the step choice needs a step of {h:.4g} s or less with the exponential "
            f"integrator{why}; its per-study tables (the particular solution on a fine grid of "
            f"{o.horizon:g} s / {BatchEngine(system, dataclasses.replace(o, dt=h)).fine_dt:.3g}"
            f" s) would take about {need / gib:,.2f} GiB but {avail / gib:,.1f} GiB are "
            "available (half the memory free now); shorten the horizon, lower gamma, loosen "
            "`rtol`, or use integrator = 'rk4' (no tables; [engine] integrator in a scenario "
            "file)"
        )


def step_rtol(rtol: float) -> tuple[float, str]:
    """The tolerance the step choice can honour in JAX's float, and a note when it differs.

    The accuracy estimate is the difference of two long integrations (at h and h / 2). In
    float32 (x64 off) their accumulated round-off is of the order of ``sqrt(eps)`` (3.5e-4)
    relative to the ultimate bound, and grows as the step shrinks, so below that floor
    round-off, not the step, sets the estimate and no step would pass: ``rtol`` is raised to
    it, with a note for the record. In float64 the same round-off is far below any rtol the
    step budget can meet, and ``rtol`` is kept.
    """
    dtype = np.dtype(jnp.result_type(float))
    floor = math.sqrt(float(np.finfo(dtype).eps))
    if dtype == np.float64 or float(rtol) >= floor:
        return float(rtol), ""
    return floor, (
        f"rtol {float(rtol):g} raised to {floor:.2g} = sqrt(eps) of {dtype.name}, the "
        "round-off floor of the step-doubling estimate (enable x64 for the float64 tolerance)"
    )


def _candidates(o: EngineOptions, system, params) -> list[float]:
    """Steps to try, largest first (all valid for ``o``): the divisors of ``envelope_dt``
    that are multiples of obs_dt (exponential integrator, at most 0.5 s), then
    ``obs_dt / 2^i`` (RK4: from its stability limit down)."""
    K = o.obs_per_block
    out = []
    if o.integrator == "exp":
        out += [
            m * o.obs_dt
            for m in range(K, 1, -1)
            if K % m == 0 and m * o.obs_dt <= 0.5 and m * o.obs_dt * o.max_steps >= o.horizon
        ]
        k0 = 1
    else:
        h_max = rk4_stability_limit(system, params) if state_size(system) <= 2048 else None
        if h_max is None:
            h_max = _spectral_step_bound(system, params)
        k0 = max(1, math.ceil(o.obs_dt / (0.95 * h_max))) if math.isfinite(h_max) else 1
    k = k0
    while len(out) < 40:
        h = o.obs_dt / k
        if h * o.max_steps < o.horizon:
            break
        out.append(h)
        k *= 2
    return out


def _spectral_step_bound(system, params) -> float:
    """RK4 stability bound from a power-iteration estimate of M's spectral radius."""
    D = state_size(system)
    p0 = params._replace(gamma=jnp.zeros_like(jnp.asarray(params.gamma)))

    def mv(v):
        def vf(u):
            return flatten_state(system, system.vector_field(0.0, unflatten_state(system, u), p0))

        return jax.jvp(vf, (jnp.zeros(D),), (v,))[1]

    v = jax.random.normal(jax.random.PRNGKey(1), (D,))
    mvj = jax.jit(mv)
    rho = 0.0
    for _ in range(30):
        w = mvj(v / jnp.linalg.norm(v))
        rho = float(jnp.linalg.norm(w))
        v = w
    return RK4_REAL_LIMIT / (1.25 * rho) if rho > 0 else math.inf


def _pilot(system, params, o: EngineOptions, initial, seed, first=0, exclude=True):
    """The pilot batch: initial states (D, P) and per-run graphs (P, N+1, N+1) or None.

    Runs ``first .. first + o.pilot_runs - 1`` of ``seed``, with the keys of a study's
    runs; ``exclude``: drop the runs whose graph fails Assumption 4."""

    initial = InitialConditions() if initial is None else initial
    key = jax.random.PRNGKey(int(seed))
    idx = int(first) + jnp.arange(o.pilot_runs)
    Y0 = jax.vmap(
        lambda i: flatten_state(system, initial.sample(jax.random.fold_in(key, i), system))
    )(idx).T
    graphs = None
    if getattr(initial, "graphs", None) is not None:
        ids = jnp.stack([jnp.zeros_like(idx), idx], axis=1).astype(jnp.uint32)
        graphs, ok = jax.vmap(lambda i: sample_graph(initial.graphs, key, i))(ids)
        if exclude:
            Y0 = Y0[:, np.asarray(ok)]
            graphs = jax.tree_util.tree_map(lambda a: a[np.asarray(ok)], graphs)
    return Y0, graphs


def _pilot_outputs(raw):
    return raw.ultimate_bound, raw.finite, raw.error_norm


_PILOT_FNS: dict = {}
_PILOT_NEUTRAL = {
    f.name: f.default
    for f in dataclasses.fields(EngineOptions)
    if f.name
    in (
        "rtol",
        "pilot_runs",
        "max_steps",
        "check_dt",
        "step_fraction",
        "safety",
        "settle_rtol",
        "growth_factor",
    )
}


def _pilot_program(system, o: EngineOptions):
    """The jitted pilot program of one (system, options, step), kept per process.

    The gains, gamma and the graphs are arguments of the program, so a sweep, a tuner or a
    notebook that tries many gains on one system compiles each pilot step once, not once
    per gain. The bound, the flag and ||e(t_j)|| leave the program (XLA drops the other
    metrics); the error norm serves a study's trace plot (:func:`error_traces`), so that
    plot costs no program of its own.
    """

    def build():
        eng = BatchEngine(system, o)
        return jax.jit(lambda p, y, g: _pilot_outputs(eng.run(p, y, g)))

    return _memo(_PILOT_FNS, (system_key(system), o), build)


def _pilot_run(system, params, o, dt, Y0, graphs):
    # the fields that do not change the pilot's kernel are set to their defaults, so that
    # the step choice, the check of an explicit dt and the traces share compiled programs
    po = dataclasses.replace(
        o,
        dt=dt,
        accuracy=None,
        soft_temperature=None,
        record_error_norm=True,
        checkpoint=False,
        **_PILOT_NEUTRAL,
    )
    # concrete, strongly typed leaves: a gain given as a Python float must not retrace
    params = jax.tree_util.tree_map(np.asarray, params)
    return _pilot_program(system, po)(params, Y0, graphs)


def _pilot_bounds(system, params, o, dt, Y0, graphs):
    ub, ok, _ = _pilot_run(system, params, o, dt, Y0, graphs)
    ub = np.asarray(ub, np.float64)
    ok = np.asarray(ok) & np.isfinite(ub)
    return ub, ok


def error_traces(system, params, options: EngineOptions, *, initial=None, seed: int = 0, n=8):
    """``||e(t_j)||`` on the observation grid for runs ``0 .. n-1`` of ``seed`` (the keys
    and per-run graphs of a study's runs), shape ``(n_obs + 1, n)``, at ``options.dt``.

    Runs on the step choice's pilot program, ``pilot_runs`` runs at a time, so a study
    whose step was chosen or checked compiles nothing for its trace plot."""
    o = options
    if o.dt is None:
        raise ValueError("`options.dt` must be set (choose the step first)")
    parts = []
    for first in range(0, int(n), o.pilot_runs):
        Y0, graphs = _pilot(system, params, o, initial, seed, first=first, exclude=False)
        parts.append(np.asarray(_pilot_run(system, params, o, o.dt, Y0, graphs)[2]))
    return np.concatenate(parts, axis=1)[:, : int(n)]


def _rel_error(ub, ok, ub2, ok2, ratio):
    """Estimated relative error of the ultimate bound at step h from the bounds at h and at
    h2 = ratio h (ratio < 1): ``|ub - ub2| / (1 - ratio^4)`` (fourth-order schemes),
    relative to ub2, the maximum over the runs. inf when the refined runs are fine but the
    coarse ones failed; NaN when every run fails at both."""
    both = ok & ok2
    if np.any(ok2 & ~ok):
        return math.inf
    if not both.any():
        return math.nan
    rel = np.abs(ub[both] - ub2[both]) / np.maximum(np.abs(ub2[both]), 1e-300)
    return float(np.max(rel) / (1.0 - ratio**4))


_STEP_CACHE: dict = {}


def _digest(tree) -> str:
    import hashlib

    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(tree):
        a = np.asarray(leaf)
        h.update(str((a.dtype, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _memo(store: dict, key, build, limit: int = 64):
    """``store[key]``, built by ``build()`` on a miss; the store is emptied past ``limit``
    entries. Keys hold what the value depends on (the system by :func:`system_key`), never
    an object's identity, so an equal system built again is a hit."""
    if key in store:
        return store[key]
    out = build()
    if len(store) > limit:
        store.clear()
    store[key] = out
    return out


def _cached(fn):
    """Memoise a step choice per (system, options, params, initial, pilot seed) in the
    process, the system and the initial conditions by their fingerprints: sweeps, resumed
    studies and repeated studies of one scenario pay for one pilot."""

    def wrapper(system, params, options, *, initial=None, seed=0):
        init = InitialConditions() if initial is None else initial
        key = (system_key(system), options, _digest(params), fingerprint(init), int(seed))

        def build():
            return fn(system, params, options, initial=initial, seed=seed)

        return _memo(_STEP_CACHE, key, build)

    wrapper.__doc__, wrapper.__name__ = fn.__doc__, fn.__name__
    return wrapper


@_cached
def choose_step(system, params, options: EngineOptions, *, initial=None, seed: int = 0):
    """The largest step whose estimated error of the ultimate bound is at most ``rtol``.

    Step doubling on a pilot batch (the first ``pilot_runs`` runs of ``seed``, their own
    graphs included): for each candidate h (largest first; for RK4 from its stability limit
    down), the ultimate bounds at h and h / 2 give the estimate
    ``max_r |ub_r(h) - ub_r(h/2)| / ub_r(h/2)``, which accounts for everything that limits
    accuracy (the stiff linear modes, gamma's Lipschitz term, the forcing, the initial
    transient). The first candidate that meets ``rtol`` is taken. If every pilot run fails
    at three successive steps the closed loop itself diverges: the first step is taken
    (failed runs are flagged anyway) with a note.

    Returns:
        ``options`` with ``dt``, ``integrator`` and ``accuracy`` (:class:`StepChoice`) set.

    Raises:
        StepSizeError: no candidate down to ``horizon / max_steps`` meets ``rtol``.
    """
    o = options
    integ = o.integrator_for(system, getattr(initial, "graphs", None) is not None)
    o = dataclasses.replace(o, integrator=integ)
    rtol, floor_note = step_rtol(o.rtol)
    cands = _candidates(o, system, params)
    if len(cands) < 2:
        raise StepSizeError(
            f"`max_steps` = {o.max_steps} allows no step for `horizon` = {o.horizon} s with "
            f"the {integ} integrator (a step of at least {o.horizon / o.max_steps:.3g} s; the "
            "step choice needs two candidate steps, the largest "
            f"{o.obs_per_block * o.obs_dt if integ == 'exp' else o.obs_dt:g} s); raise "
            "`max_steps` or shorten the horizon"
        )
    Y0, graphs = _pilot(system, params, o, initial, seed)
    tried = []
    cache = {}

    def bounds(h):
        if h not in cache:
            _check_table_memory(system, o, h, tried)
            cache[h] = _pilot_bounds(system, params, o, h, Y0, graphs)
        return cache[h]

    n_nan, i = 0, 0
    while i < len(cands) - 1:
        h, h2 = cands[i], cands[i + 1]
        err = _rel_error(*bounds(h), *bounds(h2), h2 / h)
        tried.append((h, err))
        if math.isnan(err):
            n_nan += 1
            if n_nan >= 2:
                choice = StepChoice(
                    integ,
                    cands[0],
                    "accuracy",
                    rtol,
                    math.nan,
                    Y0.shape[1],
                    tuple(tried),
                    "every pilot run fails at every step tried: the closed loop "
                    "diverges; accuracy not estimated",
                )
                return dataclasses.replace(o, dt=cands[0], accuracy=choice)
            i += 1
            continue
        if err <= rtol:
            choice = StepChoice(
                integ, h, "accuracy", rtol, err, Y0.shape[1], tuple(tried), floor_note
            )
            return dataclasses.replace(o, dt=h, accuracy=choice)
        # jump to the largest candidate the fourth-order error model expects to pass; each
        # new candidate is one more compiled pilot (no safety margin: a margin skips
        # candidates that would pass when the error model is slightly pessimistic)
        target = h * (rtol / err) ** 0.25 if math.isfinite(err) and err > 0 else h2
        j = next((k for k in range(i + 1, len(cands)) if cands[k] <= target), len(cands) - 1)
        i = max(i + 1, min(j, len(cands) - 2)) if j > i + 1 else i + 1
    gam = float(np.asarray(params.gamma))
    raise StepSizeError(
        f"no step down to {cands[-1]:.3g} s ({o.max_steps} steps per run, `max_steps`) meets "
        f"`rtol` = {rtol:g} on the ultimate bound with the {integ} integrator; estimated "
        f"errors {[(float(f'{h:.4g}'), float(f'{e:.2g}')) for h, e in tried]}. The loop is "
        f"too stiff for this budget (gamma = {gam:g} scales the Lipschitz term, which every "
        "integrator treats explicitly); raise `max_steps`, loosen `rtol`, or shorten the "
        "horizon"
    )


@_cached
def step_error(system, params, options: EngineOptions, *, initial=None, seed: int = 0):
    """``(estimated relative error, pilot runs)`` of the ultimate bound at ``options.dt`` on
    ``options.integrator``: step doubling on the pilot batch (runs ``0 .. pilot_runs - 1``
    of ``seed``), as the step choice estimates it."""
    o = options
    Y0, graphs = _pilot(system, params, o, initial, seed)
    h = float(o.dt)
    # the comparison step is the one the step choice would compare h with, so that both
    # share compiled pilot programs
    h2 = o._valid_step_at_most(h / 2)
    if o.integrator == "exp":
        _check_table_memory(system, o, h2, ())
    err = _rel_error(
        *_pilot_bounds(system, params, o, h, Y0, graphs),
        *_pilot_bounds(system, params, o, h2, Y0, graphs),
        h2 / h,
    )
    return err, Y0.shape[1]


def check_step(system, params, options: EngineOptions, *, initial=None, seed: int = 0):
    """An explicit dt checked on the pilot batch (step doubling); warns if it misses rtol."""
    o = options
    rtol, floor_note = step_rtol(o.rtol)
    h = float(o.dt)
    err, n_pilot = step_error(system, params, o, initial=initial, seed=seed)
    note = floor_note
    if not err <= rtol:
        note = (
            f"explicit dt = {h} misses rtol = {rtol:g}: estimated relative error of the "
            f"ultimate bound {err:.2g} (pilot of {n_pilot} runs); use dt=None to choose "
            "the step by accuracy"
        )
        warnings.warn(note, stacklevel=3)
    choice = StepChoice(o.integrator, h, "explicit", rtol, err, n_pilot, ((h, err),), note)
    return dataclasses.replace(o, accuracy=choice)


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


def _root(ss):
    """The norm from a (running maximum of a) squared norm; -inf (an empty window) stays."""
    return jnp.where(ss < 0, -jnp.inf, _safe_sqrt(ss))


def _mm(a, b):
    return jnp.matmul(a, b, precision=jax.lax.Precision.HIGHEST)


def _dot(S, W):
    """``S (B, i) @ W``: one GEMM for a shared ``W (i, j)``, a product per run for per-run
    matrices ``W (B, i, j)``."""
    if W.ndim == 2:
        return _mm(S, W)
    return jnp.einsum("bi,bij->bj", S, W, precision=jax.lax.Precision.HIGHEST)


#: row sums over at most this many columns are element-wise adds (see _row_sum)
_ROW_SUM_ADDS = 8


def _row_sum(x):
    """Sum over the last axis of non-negative terms (squares, exponentials), the same
    operations for every row whatever the number of rows (XLA:CPU's reduce rounds rows
    differently from about 512 rows on; measured).

    Up to :data:`_ROW_SUM_ADDS` columns: element-wise adds of the columns, in the order of
    XLA:CPU's matrix-vector product with ones (four lanes ``l`` summing the columns ``4 j + l``,
    then ``(l0 + l2) + (l1 + l3)``, then the remaining columns; fewer than four columns in
    sequence), so the sums are bitwise those of the product, which wider rows still use. The
    adds fuse with their neighbours, where a product with a vector of 1 to 8 ones is a slow
    kernel of its own. ``max(x, 0)``, which is x for these terms, keeps the multiply that
    formed a term from being contracted with the add into a multiply-add."""
    K = x.shape[-1]
    if K > _ROW_SUM_ADDS:
        return _mm(x, jnp.ones(K, x.dtype))
    x = jnp.maximum(x, jnp.zeros((), x.dtype))
    cols = [x[..., i] for i in range(K)]
    if K < 4:
        total = cols[0]
        for c in cols[1:]:
            total = total + c
        return total
    lanes = cols[:4]
    for j in range(4, K - K % 4, 4):
        lanes = [a + c for a, c in zip(lanes, cols[j : j + 4], strict=True)]
    total = (lanes[0] + lanes[2]) + (lanes[1] + lanes[3])
    rest = cols[K - K % 4 :]
    if rest:
        tail = rest[0]
        for c in rest[1:]:
            tail = tail + c
        total = total + tail
    return total


_EXPM_DEGREE = 14
_EXPM_MAX_SQUARINGS = 20


def expm(A):
    """``exp(A)`` by scaling and squaring with a degree-14 Taylor polynomial (traceable).

    The scaling ``s = ceil(log2(||A||_1 / 0.5))`` is data-dependent but the loops have fixed
    lengths (squarings beyond s are masked), so the function is differentiable in forward
    and reverse mode and compiles to a small program (``jax.scipy.linalg.expm`` takes
    seconds to compile). ``||A / 2^s|| <= 0.5`` bounds the truncation error by 3e-17;
    ``||A||_1`` up to ``0.5 * 2^20`` is covered.
    """
    norm = jnp.max(jnp.sum(jnp.abs(A), axis=-2))
    s = jnp.clip(jnp.ceil(jnp.log2(jnp.maximum(norm, 1e-300) / 0.5)), 0, _EXPM_MAX_SQUARINGS)
    X = A / jnp.exp2(s)
    eye = jnp.eye(A.shape[-1], dtype=A.dtype)

    def horner(k, P):
        c = 1.0 / (_EXPM_DEGREE - k)
        return eye + c * _mm(X, P)

    P = jax.lax.fori_loop(0, _EXPM_DEGREE, horner, eye)

    def square(i, P):
        return jax.lax.cond(i < s, lambda P: _mm(P, P), lambda P: P, P)

    return jax.lax.fori_loop(0, _EXPM_MAX_SQUARINGS, square, P)


def _phi_functions(Mh, k=3):
    """``[exp(Mh), phi_1(Mh), .., phi_k(Mh)]`` by scaling and squaring of the phi functions
    themselves, on D x D matrices (traceable, differentiable like :func:`expm`).

    With ``s`` chosen as in :func:`expm` (``||Mh / 2^s||_1 <= 0.5``), the Taylor series
    ``phi_j(z) = sum_i z^i / (i + j)!`` to degree 14 (truncation below 3e-17) from one set of
    powers of z, then s doublings ``phi_j(2 z) = 2^-j [phi_0(z) phi_j(z) + sum_{l=1..j}
    phi_l(z) / (j - l)!]``, each one product ``phi_0 [phi_0 | .. | phi_k]``. About 14 + s
    products of D x D matrices, where the exponential of the ((k + 1) D)-square block matrix
    that holds the same functions costs (k + 1)^3 = 125 times more per product (k = 4):
    this is what makes the exponential kernel's per-study setup affordable at D in the
    hundreds."""
    D = Mh.shape[-1]
    dt = Mh.dtype
    norm = jnp.max(jnp.sum(jnp.abs(Mh), axis=-2))
    s = jnp.clip(jnp.ceil(jnp.log2(jnp.maximum(norm, 1e-300) / 0.5)), 0, _EXPM_MAX_SQUARINGS)
    X = Mh / jnp.exp2(s)
    eye = jnp.eye(D, dtype=dt)

    def power(P, _):
        P = _mm(X, P)
        return P, P

    _, Ps = jax.lax.scan(power, eye, None, length=_EXPM_DEGREE)
    Ps = jnp.concatenate([eye[None], Ps], axis=0)  # X^0 .. X^14
    coef = np.array(
        [[1.0 / math.factorial(i + j) for i in range(_EXPM_DEGREE + 1)] for j in range(k + 1)]
    )
    # highest powers first: the small terms are summed before the large ones
    phis = jnp.einsum(
        "ji,iab->jab",
        jnp.asarray(coef[:, ::-1], dt),
        Ps[::-1],
        precision=jax.lax.Precision.HIGHEST,
    )
    inv_fact = [1.0 / math.factorial(i) for i in range(k + 1)]

    def double(ps):
        prods = _mm(ps[0], jnp.concatenate(list(ps), axis=1))  # (D, (k + 1) D)
        out = [prods[:, :D]]
        for j in range(1, k + 1):
            acc = prods[:, j * D : (j + 1) * D]
            for l in range(1, j + 1):
                acc = acc + inv_fact[j - l] * ps[l]
            out.append(acc * (0.5**j))
        return jnp.stack(out)

    def square(i, ps):
        return jax.lax.cond(i < s, double, lambda ps: ps, ps)

    phis = jax.lax.fori_loop(0, _EXPM_MAX_SQUARINGS, square, phis)
    return [phis[j] for j in range(k + 1)]


def _phi_functions_at(M, taus, cols=None):
    """``phi_0..3(tau M)`` for each tau, a list of lists ``[tau][k]`` of ``(D, D)``: the functions
    of :func:`_phi_functions` for a matrix that differs per run (vmapped over runs).

    One set of powers ``M^i`` serves every tau (``(tau M)^i = tau^i M^i``), and the scaling
    ``s`` is chosen from ``alpha = max(||(tau M)^4||^(1/4), ||(tau M)^5||^(1/5))`` instead of
    ``||tau M||_1``: the Taylor remainder beyond degree 14 is bounded by the same series in
    alpha (Al-Mohy and Higham 2009, Theorem 4.2, degree 14 >= 4 * 3 - 1), and alpha is
    often far smaller (strong coupling gains make M far from normal), so the doublings,
    which dominate the cost, are fewer. The doublings run in a while loop of ``s``
    iterations: vmapped, only up to the batch's largest ``s``, each run keeping its own
    (its result does not depend on the other runs). ``cols``: phi_1..3 only on their first
    ``cols`` columns (the doubling formula is column by column given the whole phi_0),
    all that ETDRK4 needs of them (the nonlinear rows, :class:`ExpStep`)."""
    dt = M.dtype
    # lists of matrices, not stacked arrays: vmapped over runs, stacking and slicing the
    # small matrices cost more than the products (measured)
    Ps = [jnp.eye(M.shape[-1], dtype=dt)]
    for _ in range(_EXPM_DEGREE):
        Ps.append(_mm(M, Ps[-1]))  # M^0 .. M^14
    n4, n5 = (jnp.max(jnp.sum(jnp.abs(Ps[i]), axis=-2)) for i in (4, 5))
    coef = [[1.0 / math.factorial(i + j) for i in range(_EXPM_DEGREE + 1)] for j in range(4)]
    out = []
    for tau in taus:
        alpha = tau * jnp.maximum(n4 ** (1 / 4), n5 ** (1 / 5))
        s = jnp.clip(jnp.ceil(jnp.log2(jnp.maximum(alpha, 1e-300) / 0.5)), 0, _EXPM_MAX_SQUARINGS)
        x = tau / jnp.exp2(s)
        # X^i = x^i M^i; highest powers first: the small terms summed before the large ones
        scaled = [Ps[i] * (x**i) for i in range(_EXPM_DEGREE + 1)]
        phis = []
        for j in range(4):
            part = scaled if j == 0 or cols is None else [P[:, :cols] for P in scaled]
            acc = coef[j][_EXPM_DEGREE] * part[_EXPM_DEGREE]
            for i in range(_EXPM_DEGREE - 1, -1, -1):
                acc = acc + coef[j][i] * part[i]
            phis.append(acc)
        _, phis = jax.lax.while_loop(
            lambda c, s=s: c[0] < s,
            lambda c: (c[0] + 1, tuple(_double_phis(list(c[1])))),
            (jnp.zeros((), dt), tuple(phis)),
        )
        out.append(list(phis))
    return out


def _double_phis(p):
    """``phi_k(2z)`` from ``phi_0..3(z)``: ``2^-k [phi_0 phi_k + sum_j phi_j / (k - j)!]``."""
    p0, p1, p2, p3 = p
    q0 = _mm(p0, p0)
    q1 = (_mm(p0, p1) + p1) / 2
    q2 = (_mm(p0, p2) + p1 + p2) / 4
    q3 = (_mm(p0, p3) + p1 / 2 + p2 + p3) / 8
    return [q0, q1, q2, q3]


# the forcing over a fine step is interpolated by the cubic through 4 Gauss-Legendre nodes
# x_i of [0, 1]; ``_LAGRANGE[i, k]`` are the monomial coefficients of the i-th Lagrange
# basis polynomial, so that int_0^delta exp(M (delta - s)) l_i(s / delta) ds
# = delta sum_k _LAGRANGE[i, k] k! phi_{k+1}(M delta)
_GL_X = tuple(float(x) for x in (np.polynomial.legendre.leggauss(4)[0] + 1) / 2)
_LAGRANGE = np.linalg.inv(np.vander(np.asarray(_GL_X), 4, increasing=True)).T


def _hermite_weights(k, nodes):
    """Weights ``(2 len(nodes), k - 1)`` of ``[z, h z']`` at each node (in steps from the
    step's start) giving the Hermite interpolant at ``theta = 1/k .. (k-1)/k``."""
    deg = 2 * len(nodes)
    rows = []
    for s in nodes:
        rows.append([s**j for j in range(deg)])
        rows.append([j * s ** (j - 1) if j else 0.0 for j in range(deg)])
    inv = np.linalg.inv(np.asarray(rows, float))  # monomial coefficients per datum
    th = np.arange(1, k) / k
    return (np.vander(th, deg, increasing=True) @ inv).T


class _HermiteTable(dict):
    """``k -> (6, k - 1)`` weights of ``[z, h z']`` at t - h, t, t + h, built on first use."""

    def __init__(self, nodes):
        super().__init__()
        self.nodes = nodes

    def __missing__(self, k):
        w = _hermite_weights(k, self.nodes)
        if len(self.nodes) == 2:
            w = np.concatenate([np.zeros((2, k - 1)), w], axis=0)
        self[k] = w
        return w


# quintic through the three step ends t - h, t, t + h; cubic through the last two
_HERMITE_QUINTIC = _HermiteTable((-1.0, 0.0, 1.0))
_HERMITE_CUBIC = _HermiteTable((0.0, 1.0))


def _is_loop_draw(graphs) -> bool:
    """Whether per-run ``graphs`` are loop objects (``affine_maps``), not adjacencies."""
    return hasattr(graphs, "affine_maps")


def _per_run_maps(system, params, draw):
    """The four affine maps of :func:`_affine_maps` for one run: on its own graph (an
    adjacency), or its own loop's (an object with ``affine_maps(system, params)``)."""
    if _is_loop_draw(draw):
        return draw.affine_maps(system, params)
    return _affine_maps(system, params._replace(graph=draw))


def _pad_runs(graphs, extra: int):
    """Per-run ``graphs`` (an array or a pytree, runs first) with ``extra`` more runs,
    copies of the first."""

    def pad(a):
        return jnp.concatenate([a, jnp.broadcast_to(a[:1], (extra, *a.shape[1:]))], axis=0)

    return jax.tree_util.tree_map(pad, graphs)


def _defect_at(tb, i_fine, i_step):
    """The defect rows: shared ``(1, r)`` at fine-grid index ``i_fine``, or per run
    ``(B, r)`` at step-grid index ``i_step`` (:meth:`BatchEngine._step_grid`)."""
    if tb.defect_rows.ndim == 2:
        return tb.defect_rows[i_fine][None, :]
    return tb.defect_rows[i_step]


class ExpStep(NamedTuple):
    """ETDRK4 matrices of one step size (batch-first products ``Y @ W``; r nonlinear rows).

    Only the first r entries of the three stages enter the nonlinearity, so the stages are
    formed on those rows alone (``E = E2 E2`` gives the third stage's linear part from the
    product ``U E^T`` that the update needs anyway): about 2,100 multiply-adds per step for
    the paper's example instead of 4,300 for full stages.
    """

    W_lin: Any  # (D, D + r): [E^T | (E2^T)[:, :r]], the linear parts of the update and a, b
    Q_T: Any  # (r, r): (h/2 phi_1(M h/2))[:r, :r]^T, the nonlinear part of a and b
    W_c: Any  # (2 r, r): c_r = (E U)_r + [N(U), N(b)] W_c
    W_new: Any  # (3 r, D): U_1 = E U + [N(U), N(a) + N(b), N(c)] W_new
    # outputs inside a step, as a pair (formation error e, the other outputs w_til and u):
    # exact: (D + 3r, k ne), (D + 3r, k (q - ne)) at the k grid points; hermite: (D + r, 2 ne),
    # (D + r, 2 (q - ne)), values and h times derivatives at the step end; None when k = 1.
    # Two products, so that a program which reads only e-metrics (the ultimate bound: the
    # step choice's pilots, the benchmarks) drops the second one.
    W_dense: Any


class ExpTables(NamedTuple):
    """What the exponential kernel needs, computed once per study from the params.

    With per-run graphs (:meth:`BatchEngine.prepare` with ``graphs``) the matrices of
    ``steps`` and ``C_T`` carry a leading run axis ``(B, ., .)``, the particular solution is
    the formation trajectory (the same for every graph, see :func:`formation_solution`),
    ``y_shift`` its value at t = 0 and ``defect_rows`` what it leaves of the forcing."""

    steps: tuple  # one ExpStep per phase (warm-up, main)
    C_T: Any  # the outputs' linear map, transposed, as a pair: (D, ne) for e, (D, q - ne)
    yp_rows: Any  # (n_fine + 1, r): y_p on the fine grid, nonlinear rows
    out_offset: Any  # (n_obs + 1, q): outputs of y_p plus the affine offsets
    gamma: Any
    y_shift: Any = None  # (D,): y_p(0), subtracted from the initial states; None: y_p(0) = 0
    # y_p' - M y_p - g on the nonlinear rows, or None: (n_fine + 1, r) shared, or per run
    # (n_step_grid, B, r) on BatchEngine._step_grid
    defect_rows: Any = None


class _Phase(NamedTuple):
    dt: float
    n_blocks: int
    k_in: int  # steps per macro interval
    k_obs: int  # grid points per macro interval
    j0: int  # grid index at the phase's start
    t0: float  # time at the phase's start
    hermite: bool = False  # outputs inside a step by quintic Hermite interpolation


class BatchEngine:
    """Integrator of a block of runs with running metrics (see the module docstring).

    Args:
        system: the static problem data (closed over: a constant of the compiled program).
        options: :class:`EngineOptions` with ``dt`` resolved (see ``EngineOptions.resolve``).
        on_block: progress hook, ``on_block(blocks_done, blocks_total)`` on the host.
        max_reports: call ``on_block`` at most this often per :meth:`run` (evenly spaced,
            always after the last block); None: after every envelope block.

    :meth:`run` integrates a ``(D, B)`` block, :meth:`run_single` one ``(D,)`` run; both are
    pure functions of ``params`` (a traced pytree: new c, K, observer gain, gamma, S_true or
    graph weights do not recompile), differentiable in forward and reverse mode.
    """

    def __init__(
        self,
        system: FormationSystem,
        options: EngineOptions,
        *,
        on_block: Callable[[int, int], None] | None = None,
        max_reports: int | None = None,
    ):
        if options.dt is None:
            raise ValueError("`options.dt` is None; call options.resolve(system, params) first")
        self.system = system
        # progress hook: called on the host as on_block(blocks_done, blocks_total) after each
        # envelope block of a run() (once per device when sharded); it reads no result, so
        # the numbers are those of an engine without it
        self.on_block = on_block
        # at most this many on_block calls per run() (None: after every block); each host
        # callback is a round trip through Python on the device's thread
        self.max_reports = max_reports
        integ = options.integrator
        if integ == "auto":
            integ = options.integrator_for(system)
        self.integrator = integ
        self.options = dataclasses.replace(options, integrator=integ)
        self.phases = self._make_phases()
        self.fine_dt = self._fine_dt()
        N, n, m, s = system.dims
        self.dims = (N, n, m, s)
        self.D = state_size(system)
        self.r = n * (N + 1)  # rows of Phi: the leader and the followers' x
        self.q = N * (n + s + m)  # outputs: e, w_til, u
        fn = system.model.nonlinearity
        use_fast = options.fast_sin
        if use_fast is None:
            use_fast = jax.default_backend() == "cpu"
        self._elementwise = None
        if id(fn) in _ELEMENTWISE_FAST:
            self._elementwise = fast_sin if use_fast else jnp.sin
        self._nonlinearity = fn
        lap = options.laplacian
        if lap == "auto":
            lap = "sparse" if N > SPARSE_MIN_FOLLOWERS else "dense"
        self.laplacian = lap

    def _make_phases(self):
        """Warm-up (exp: a smaller step over the initial transient) and main phase."""
        o = self.options
        K = o.obs_per_block
        n_blocks = o.n_obs // K
        nb_w, h_w = 0, None
        if self.integrator == "exp" and o.warmup > 0:
            nb_w = min(round(o.warmup / o.envelope_dt), o.tail_start // K)
            h_w = o._warmup_step(o.dt)
            if h_w >= o.dt:
                nb_w = 0
        phases, j0, t0 = [], 0, 0.0
        for h, nb in ((h_w, nb_w), (o.dt, n_blocks - nb_w)):
            if nb == 0:
                continue
            k_in, k_obs = o._step_layout(h, self.integrator)
            mode = o.dense_output
            hermite = mode == "hermite" or (mode == "auto" and j0 > 0)
            phases.append(_Phase(h, nb, k_in, k_obs, j0, t0, hermite))
            j0 += nb * K
            t0 += nb * o.envelope_dt
        return tuple(phases)

    def _fine_dt(self):
        o = self.options
        den = 1
        for ph in self.phases:
            d = _ratio(ph.dt / 2, o.obs_dt).denominator
            den = den * d // math.gcd(den, d)
        delta = o.obs_dt / den
        return delta / max(1, math.ceil(delta / 0.05 - 1e-9))

    # --- shared pieces ------------------------------------------------------------------

    def _phi_rows(self, X, gamma):
        """gamma * nonlinearity on ``X (B, r)`` (agent-major rows of x0 and the x_i)."""
        if self._elementwise is not None:
            return gamma * self._elementwise(X)
        B = X.shape[0]
        n = self.dims[1]
        out = jax.vmap(self._nonlinearity)(X.reshape(-1, n)).reshape(B, -1)
        return gamma * out

    def _norms(self, e, wt, u):
        """Squared norms ``(||e||^2, ||e_i||^2 (B, k, N), ||w_til||^2, ||u||^2)`` from
        ``(B, k, .)`` outputs. The metrics are maxima of norms, kept as maxima of squares
        and rooted once at the end (:func:`_root`): sqrt is monotone and correctly rounded,
        so the numbers are the same, without a square root per grid point."""
        N, n, _, _ = self.dims
        ef2 = _row_sum(jnp.square(e.reshape(*e.shape[:2], N, n)))
        return (
            _row_sum(ef2),
            ef2,
            _row_sum(jnp.square(wt)),
            _row_sum(jnp.square(u)),
        )

    # --- exponential kernel ----------------------------------------------------------------

    def _linear_maps(self, params, dtype):
        """``(M, C)``: the linear part and the outputs' map ``[Me; Mw; Mu]``."""
        lf = linear_form(self.system, params)
        C = jnp.concatenate([lf.Me, lf.Mw, lf.Mu], axis=0).astype(dtype)
        return jnp.asarray(lf.M, dtype), C

    def _step_taus(self):
        """The times tau of the phases' matrix functions: h / 2 and the exact dense output's
        ``theta h`` of each phase, in the order of :meth:`_steps_from`."""
        taus = []
        for ph in self.phases:
            taus.append(ph.dt / 2)
            if ph.k_obs > 1 and not ph.hermite:
                taus += [ph.dt * i / ph.k_obs for i in range(1, ph.k_obs + 1)]
        return taus

    def _steps_from(self, M, C, phis):
        """One :class:`ExpStep` per phase from the matrix functions at :meth:`_step_taus`."""
        steps, i = [], 0
        for ph in self.phases:
            n_dense = ph.k_obs if ph.k_obs > 1 and not ph.hermite else 0
            steps.append(self._exp_matrices(M, C, ph, phis[i], phis[i + 1 : i + 1 + n_dense]))
            i += 1 + n_dense
        return steps

    def _output_split(self, C):
        ne = self.dims[0] * self.dims[1]
        return (C[:ne].T, C[ne:].T)

    def prepare(self, params: Params, dtype=None, graphs=None) -> ExpTables | None:
        """The per-study tables of the exponential kernel (None for RK4): matrix functions
        of M h and the particular solution. Traceable and differentiable in ``params``.

        With per-run ``graphs (B, N + 1, N + 1)`` every run gets its own matrix functions
        (vmapped over the graphs, inside the program), and the particular solution is
        :func:`formation_solution`, the same for every graph: ETDRK4 integrates the linear
        part exactly, so it gives the same steps from any particular solution (they differ
        by a homogeneous solution, which it carries exactly) and this one costs nothing per
        run."""
        if self.integrator != "exp":
            return None
        dtype = jnp.result_type(float) if dtype is None else dtype
        if graphs is not None:
            return self._prepare_per_run(params, dtype, graphs)
        o, sysm = self.options, self.system
        D, r = self.D, self.r
        M, C = self._linear_maps(params, dtype)
        # every matrix function in one vmapped exponential: phi_0..4 at each tau
        delta = self.fine_dt
        taus = [delta, *self._step_taus()]
        phis = jax.lax.map(
            lambda tau: jnp.stack(_phi_functions(M * tau, k=4)), jnp.asarray(taus, dtype)
        )
        steps = self._steps_from(M, C, phis[1:])
        # the particular solution y_p(0) = 0 on a fine grid dividing every h/2 and obs_dt:
        # exact propagator, the forcing integrated against it with its cubic interpolant
        n_fine = round(o.horizon / delta)
        Ed = phis[0, 0]
        P = [
            delta
            * sum(float(_LAGRANGE[i, k] * math.factorial(k)) * phis[0, k + 1] for k in range(4))
            for i in range(4)
        ]
        base = jnp.arange(n_fine, dtype=dtype) * delta
        t_obs = jnp.arange(o.n_obs + 1, dtype=dtype) * o.obs_dt
        t_all = jnp.concatenate([*(base + x * delta for x in _GL_X), t_obs])
        g_all, ge, gw, gu = jax.vmap(lambda t: _offsets(sysm, params, t))(t_all)
        gs = g_all[: 4 * n_fine].astype(dtype).reshape(4, n_fine, D)
        G = sum(_mm(gs[i], P[i].T) for i in range(4))

        def prop(y, gk):
            y = _mm(y, Ed.T) + gk
            return y, y

        _, yp = jax.lax.scan(prop, jnp.zeros((D,), dtype), G)
        yp = jnp.concatenate([jnp.zeros((1, D), dtype), yp], axis=0)  # (n_fine + 1, D)
        m_obs = round(o.obs_dt / delta)
        sl = slice(4 * n_fine, None)
        off = jnp.concatenate([ge[sl], gw[sl], gu[sl]], axis=1).astype(dtype)
        out_offset = _mm(yp[::m_obs], C.T) + off
        gam = jnp.asarray(params.gamma, dtype)
        return ExpTables(steps, self._output_split(C), yp[:, :r], out_offset, gam)

    def per_run_linear_form(self, params, draw, dtype=None):
        """``(M, C)`` of one run's loop (``draw``: its adjacency, or a per-run loop object,
        see :meth:`run`): the Jacobian of its four affine maps at y = 0, gamma = 0."""
        dtype = jnp.result_type(float) if dtype is None else dtype
        D = self.D
        z = jnp.zeros(D, dtype)
        # one Jacobian of the four affine maps together: the terms they share (z, the
        # Laplacian's products) are formed once per run
        maps = _per_run_maps(self.system, params, draw)
        J = jax.jacfwd(lambda v: jnp.concatenate([f(z[0], v) for f in maps]))(z)
        return J[:D].astype(dtype), J[D:].astype(dtype)

    def _prepare_per_run(self, params, dtype, graphs):
        """:meth:`prepare` for per-run graphs: matrix functions per run, the formation
        trajectory as the particular solution (shared).

        With per-run loops (``graphs`` an object with ``affine_maps``, see :meth:`run`)
        the formation trajectory leaves each run a defect of its own (a perturbed plant
        does not keep the formation by condition (26)), tabulated per run as
        ``(n_step_grid, B, r)`` at the times the steps read (:meth:`_step_grid`), and gamma
        may be per run."""
        o, sysm, r = self.options, self.system, self.r
        taus = self._step_taus()
        loops = _is_loop_draw(graphs)

        def tables_of(draw):
            M, C = self.per_run_linear_form(params, draw, dtype)
            phis = _phi_functions_at(M, taus, cols=r)
            return self._steps_from(M, C, phis), self._output_split(C)

        steps, C_T = jax.vmap(tables_of)(graphs if loops else jnp.asarray(graphs, dtype))
        # y*, its rate and the outputs on it, with the system's own graph: z = 0 on y*, so
        # none of them depends on the graph (nor on the plant: the outputs read x, w, eta)
        vf, err, obs, ctl = _affine_maps(sysm, params)

        def ystar(t):
            return formation_solution(sysm, params, t).astype(dtype)

        def defect(t, vf=vf):
            y, rate = jax.jvp(ystar, (t,), (jnp.ones_like(t),))
            return (vf(t, y) - rate)[:r]

        t_fine = jnp.arange(round(o.horizon / self.fine_dt) + 1, dtype=dtype) * self.fine_dt
        t_obs = jnp.arange(o.n_obs + 1, dtype=dtype) * o.obs_dt
        yp_rows = jax.vmap(ystar)(t_fine)[:, :r]
        if loops:
            # only at the times the steps read (each phase's half steps, _step_grid): a
            # field per run and time, the bulk of these tables
            t_half = jnp.asarray(self._step_grid(), dtype)
            ys, rates = jax.vmap(lambda t: jax.jvp(ystar, (t,), (jnp.ones_like(t),)))(t_half)

            def run_defect(draw):
                vf_run = _per_run_maps(sysm, params, draw)[0]
                return jax.vmap(lambda t, y, rate: (vf_run(t, y) - rate)[:r])(t_half, ys, rates)

            defect_rows = jnp.moveaxis(jax.vmap(run_defect)(graphs), 0, 1).astype(dtype)
        else:
            defect_rows = jax.vmap(defect)(t_fine).astype(dtype)
        out_offset = jax.vmap(lambda t: jnp.concatenate([f(t, ystar(t)) for f in (err, obs, ctl)]))(
            t_obs
        ).astype(dtype)
        gam = jnp.asarray(params.gamma, dtype)
        if loops and getattr(graphs, "gamma", None) is not None:
            gam = jnp.asarray(graphs.gamma, dtype)[:, None]  # (B, 1): each run's own
        y0 = ystar(jnp.zeros((), dtype))
        # materialised before the integration: without the barrier XLA moves parts of the
        # per-run matrix functions into the time loop's body (measured 1.7x slower)
        steps, C_T = jax.lax.optimization_barrier((steps, C_T))
        return ExpTables(steps, C_T, yp_rows, out_offset, gam, y0, defect_rows)

    def _step_grid(self) -> list[float]:
        """The times the steps read the forcing at: each phase's start and half steps,
        ``t0 + j h / 2`` for ``j = 0 .. 2 n_steps``, phase after phase (a phase's first
        time repeats the previous phase's last); :meth:`_step_index` indexes it."""
        K = self.options.obs_per_block
        out = []
        for ph in self.phases:
            n = ph.n_blocks * (K // ph.k_obs) * ph.k_in
            out += [ph.t0 + j * (ph.dt / 2) for j in range(2 * n + 1)]
        return out

    def _step_index(self, pi: int) -> int:
        """Index in :meth:`_step_grid` of phase ``pi``'s start."""
        K = self.options.obs_per_block
        return sum(2 * ph.n_blocks * (K // ph.k_obs) * ph.k_in + 1 for ph in self.phases[:pi])

    def _exp_matrices(self, M, C, phase, p_half, p_dense) -> ExpStep:
        """ETDRK4's maps for one phase from phi_k(M h/2) and phi_k(M theta_i h)."""
        r = self.r
        h, k_obs = phase.dt, phase.k_obs
        E2, q1 = p_half[0], p_half[1]
        E, p1, p2, p3 = _double_phis(list(p_half[:4]))
        Q = (h / 2) * q1
        F1, F2, F3 = h * (p1 - 3 * p2 + 4 * p3), h * (p2 - 2 * p3), h * (-p2 + 4 * p3)
        W_lin = jnp.concatenate([E.T, E2[:r].T], axis=1)
        Q_T = Q[:r, :r].T
        # c = E2 a + Q (2 N(b) - N(U)) with a = E2 U + Q N(U): c_r = (E U)_r + N(U) (E2 Q -
        # Q)_r^T + 2 N(b) Q_r^T (E2 E2 is E exactly: _double_phis squares E2)
        G_T = _mm(E2[:r], Q[:, :r]).T
        W_c = jnp.concatenate([G_T - Q_T, 2 * Q_T], axis=0)
        W_new = jnp.concatenate([F1[:, :r].T, 2 * F2[:, :r].T, F3[:, :r].T], axis=0)
        ne = self.dims[0] * self.dims[1]
        if k_obs == 1:
            W_dense = None
        elif phase.hermite:
            # value and h times the derivative of the deviation outputs z = C U at a step
            # end: z' = C M U + C_r N(U)
            def value_and_slope(Cp):
                top = jnp.concatenate([Cp.T, h * _mm(Cp, M).T], axis=1)
                zero = jnp.zeros((r, Cp.shape[0]), Cp.dtype)
                bot = jnp.concatenate([zero, h * Cp[:, :r].T], axis=1)
                return jnp.concatenate([top, bot], axis=0)

            W_dense = (value_and_slope(C[:ne]), value_and_slope(C[ne:]))
        else:
            # exact dense output: the quadratic through the stage values of N integrated
            # exactly over [t, t + theta h] (theta = 1 is the step itself), one map per point
            Ws = []
            for i in range(k_obs):
                theta = (i + 1) / k_obs
                f0, f1, f2, f3 = (p_dense[i][k] for k in range(4))
                th = theta * h
                b1 = th * (f1 - 3 * theta * f2 + 4 * theta**2 * f3)
                b2 = th * (2 * theta * f2 - 4 * theta**2 * f3)
                b3 = th * (-theta * f2 + 4 * theta**2 * f3)
                W = jnp.concatenate([f0.T, b1[:, :r].T, b2[:, :r].T, b3[:, :r].T], axis=0)
                Ws.append(_mm(W, C.T))
            W_dense = (
                jnp.concatenate([W[:, :ne] for W in Ws], axis=1),
                jnp.concatenate([W[:, ne:] for W in Ws], axis=1),
            )
        return ExpStep(W_lin, Q_T, W_c, W_new, W_dense)

    def _hermite_ends(self, st, U, Nu):
        """``[z, h z']`` ``(B, 2 p)`` of both output groups at a step end."""
        S = jnp.concatenate([U, Nu], axis=1)
        return tuple(_dot(S, W) for W in st.W_dense)

    def _hermite(self, Vs, V1, ph, first):
        """Deviation outputs ``(B, k, p)`` at the k grid points of a step (exact at its end)
        by Hermite interpolation of the values z and h z' at the step ends ``t - h``, t and
        t + h: the quintic through the three ends (``Vs = (V(t - h), V(t))``, ``V = [z, h
        z']`` of shape ``(B, 2 p)``), or on a phase's first step (``first``, traced) the
        cubic through the last two."""
        p = V1.shape[-1] // 2
        cf = jnp.where(first, _HERMITE_CUBIC[ph.k_obs], _HERMITE_QUINTIC[ph.k_obs])
        cf = cf.astype(V1.dtype)[:, None, :, None]  # (6, 1, k - 1, 1)
        parts = [V[:, None, i * p : (i + 1) * p] for V in (*Vs, V1) for i in range(2)]
        inner = cf[0] * parts[0]
        for c, v in zip(cf[1:], parts[1:], strict=True):
            inner = inner + c * v
        return jnp.concatenate([inner, parts[4]], axis=1)

    def _exp_step(self, tb: ExpTables, st: ExpStep, U, Nu, i_mid, i_end, c_ends=(None, None)):
        """One ETDRK4 step; ``i_mid``, ``i_end`` index y_p's fine grid at t + h/2, t + h,
        ``c_ends`` the step grid (:meth:`_step_grid`) there (per-run defect tables).

        Returns ``(U1, N(U1), S)`` with S the stage matrix of the exact dense output.
        """
        D = self.D
        ym, ye = tb.yp_rows[i_mid], tb.yp_rows[i_end]
        gam = tb.gamma

        if tb.defect_rows is None:

            def N_(Z, yp, _i):
                return self._phi_rows(Z + yp[None, :], gam)
        else:

            def N_(Z, yp, i):
                return self._phi_rows(Z + yp[None, :], gam) + _defect_at(tb, *i)

        P = _dot(U, st.W_lin)
        EU, E2U = P[:, :D], P[:, D:]
        at_mid, at_end = (i_mid, c_ends[0]), (i_end, c_ends[1])
        Na = N_(E2U + _dot(Nu, st.Q_T), ym, at_mid)
        Nb = N_(E2U + _dot(Na, st.Q_T), ym, at_mid)
        Nc = N_(EU[:, : self.r] + _dot(jnp.concatenate([Nu, Nb], axis=1), st.W_c), ye, at_end)
        Ns = jnp.concatenate([Nu, Na + Nb, Nc], axis=1)
        U1 = EU + _dot(Ns, st.W_new)
        return U1, N_(U1[:, : self.r], ye, at_end), (U, Ns)

    # --- RK4 kernel ---------------------------------------------------------------------------

    def _rk4_fns(self, params, graphs, dtype):
        """The network kernel's ``(field, outputs, pack, unpack)`` (:mod:`.network_kernel`)."""
        from .network_kernel import NetworkRK4

        n = self.dims[1]
        gam = params.gamma

        def phi_rows(X):  # (R, n, B): the leader's and the followers' x, runs last
            if self._elementwise is not None:
                return gam * self._elementwise(X)
            R, _, B = X.shape
            rows = jnp.moveaxis(X, 1, -1).reshape(-1, n)
            out = jax.vmap(self._nonlinearity)(rows).reshape(R, B, n)
            return gam * jnp.moveaxis(out, -1, 1)

        net = NetworkRK4(self.system, params, graphs, self.laplacian, phi_rows, dtype)
        return net, net.outputs, net.pack, net.unpack

    def _rk4_step(self, field, h, Y):
        """One classical RK4 step (:func:`formjax.runge_kutta.step`); ``field(j, Y)`` at
        the step's start (j = 0), middle (1) and end (2)."""
        where = jnp.asarray([0, 1, 1, 2])
        return runge_kutta.step(lambda i, Yi: field(where[i], Yi), Y, h, runge_kutta.RK4)

    # --- metrics -------------------------------------------------------------------------------

    def _init_metrics(self, ne0, nf0, nw0, uu0):
        o = self.options
        j0, n_tail = o.tail_start, o.n_obs - o.tail_start
        jp = max(0, j0 - n_tail)
        dtype = ne0.dtype
        neg = jnp.full_like(ne0, -jnp.inf)
        in_tail0, in_prev0 = j0 == 0, jp <= 0 < j0
        return dict(
            ub=jnp.where(in_tail0, ne0, neg),
            ubf=jnp.where(in_tail0, nf0, jnp.full_like(nf0, -jnp.inf)),
            prev=jnp.where(in_prev0, ne0, neg),
            peak=ne0,
            peak_w=nw0,
            energy=jnp.zeros_like(ne0),
            uu=uu0,
            ne=ne0,
            nw=nw0,
            soft_m=jnp.where(in_tail0, _safe_sqrt(ne0), neg),
            soft_a=jnp.where(in_tail0, 1.0, 0.0).astype(dtype) * jnp.ones_like(ne0),
        )

    def _accumulate(self, c, js, ne, nf, nw, uu):
        """Running metrics after the grid points ``js (k,)`` with values ``(B, k, ...)``."""
        o = self.options
        j0, n_tail = o.tail_start, o.n_obs - o.tail_start
        jp = max(0, j0 - n_tail)
        in_tail = (js >= j0)[None, :]
        in_prev = ((js >= jp) & (js < j0))[None, :]
        neg = -jnp.inf
        out = dict(c)
        out["ub"] = jnp.maximum(c["ub"], jnp.max(jnp.where(in_tail, ne, neg), axis=1))
        out["ubf"] = jnp.maximum(c["ubf"], jnp.max(jnp.where(in_tail[:, :, None], nf, neg), axis=1))
        out["prev"] = jnp.maximum(c["prev"], jnp.max(jnp.where(in_prev, ne, neg), axis=1))
        out["peak"] = jnp.maximum(c["peak"], jnp.max(ne, axis=1))
        out["peak_w"] = jnp.maximum(c["peak_w"], jnp.max(nw, axis=1))
        uu_prev = jnp.concatenate([c["uu"][:, None], uu[:, :-1]], axis=1)
        out["energy"] = c["energy"] + _row_sum((0.5 * o.obs_dt) * (uu_prev + uu))
        out["uu"], out["ne"], out["nw"] = uu[:, -1], ne[:, -1], nw[:, -1]
        T_s = o.soft_temperature
        if T_s is not None:
            ne = _safe_sqrt(ne)
            m_new = jnp.maximum(c["soft_m"], jnp.max(jnp.where(in_tail, ne, neg), axis=1))
            m_fin = jnp.where(jnp.isfinite(m_new), m_new, 0.0)
            m_old = jnp.where(jnp.isfinite(c["soft_m"]), c["soft_m"], m_fin)
            # mask the exponent, not its value: exp of an unmasked argument before the
            # tail overflows, and 0 * inf in the where's gradient is NaN
            arg = jnp.where(in_tail, (ne - m_fin[:, None]) / T_s, -jnp.inf)
            acc = c["soft_a"] * jnp.exp((m_old - m_fin) / T_s) + _row_sum(jnp.exp(arg))
            out["soft_m"], out["soft_a"] = m_new, acc
        return out

    # --- entry points ----------------------------------------------------------------------

    def run(self, params: Params, Y0, graphs=None, *, tables: ExpTables | None = None):
        """Integrate a block of runs ``Y0 (D, B)`` and return its :class:`RawMetrics`.

        Args:
            params: the scenario (traced).
            Y0: initial states, one column per run.
            graphs: optional per-run adjacency matrices ``(B, N + 1, N + 1)``; the
                exponential kernel then computes each run's matrix functions here. Or
                per-run loops (exponential kernel only): a pytree, runs first, with an
                ``adjacency`` ``(B, N + 1, N + 1)``, a ``gamma`` (``(B,)``, or None for
                ``params.gamma``) and a method ``affine_maps(system, params)`` giving one
                run's ``t, y -> (y', e, w_til, u)`` at gamma = 0 on stacked states, the
                field being that affine part plus gamma times the nonlinearity
                (:class:`formjax.uncertainty.PerturbedLoop`: a perturbed plant).
            tables: the exponential kernel's :meth:`prepare` output, to reuse across calls
                (computed here when omitted; not with per-run ``graphs``).

        The block is padded with zero states to a multiple of :data:`SIMD_PAD` runs: a run
        in XLA:CPU's scalar remainder loop may be rounded differently (a multiply-add
        contracted or not), so padding keeps a run's result bitwise independent of the
        block size.
        """
        Y0 = jnp.asarray(Y0)
        if Y0.ndim != 2 or Y0.shape[0] != self.D:
            raise ValueError(f"`Y0` must have shape (D, B) = ({self.D}, B), got {Y0.shape}")
        B = Y0.shape[1]
        if graphs is not None:
            if tables is not None and self.integrator == "exp":
                raise ValueError(
                    "`tables` are one study's matrix functions; with per-run `graphs` the "
                    "exponential kernel computes each run's own: pass tables=None"
                )
            N = self.dims[0]
            if _is_loop_draw(graphs):
                if self.integrator != "exp":
                    raise ValueError(
                        "per-run loops in `graphs` (a perturbed plant per run) need the "
                        f"exponential kernel, got integrator {self.integrator!r}; use "
                        "integrator='exp' or the fixed-step kernel of formjax.uncertainty"
                    )
                adjacency = graphs.adjacency
            else:
                graphs = adjacency = jnp.asarray(graphs)
            if adjacency.shape != (B, N + 1, N + 1):
                raise ValueError(
                    f"`graphs` must have shape (B, N + 1, N + 1) = ({B}, {N + 1}, {N + 1}), "
                    f"got {adjacency.shape}"
                )
        Bp = -(-B // SIMD_PAD) * SIMD_PAD
        X0 = Y0.T
        if Bp != B:
            X0 = jnp.concatenate([X0, jnp.zeros((Bp - B, self.D), X0.dtype)], axis=0)
            if graphs is not None:
                graphs = _pad_runs(graphs, Bp - B)
        blk = PER_RUN_BLOCK
        if self.integrator == "exp" and graphs is not None and Bp > blk:
            out = self._run_blocks(params, X0, graphs, blk)
        else:
            out = self._run_padded(params, X0, graphs, tables)
        return jax.tree_util.tree_map(lambda a: a[..., :B], out)

    def _run_blocks(self, params, X0, graphs, blk):
        """Per-run tables: the block integrated in balanced sub-blocks of at most about
        ``blk`` runs (a multiple of 8), one after the other in the program, so that the
        memory of the runs' matrix functions is bounded and the matrices read at every step
        stay closer to the cache (a run's result does not depend on the runs beside it, so
        neither on the sub-blocks)."""
        Bp = X0.shape[0]
        nb = -(-Bp // blk)
        per = -(-Bp // nb)
        blk = -(-per // SIMD_PAD) * SIMD_PAD  # balanced, a multiple of 8
        extra = nb * blk - Bp
        if extra:
            X0 = jnp.concatenate([X0, jnp.zeros((extra, self.D), X0.dtype)], axis=0)
            graphs = _pad_runs(graphs, extra)
        X0 = X0.reshape(nb, blk, self.D)
        graphs = jax.tree_util.tree_map(lambda a: a.reshape(nb, blk, *a.shape[1:]), graphs)
        out = jax.lax.map(lambda xg: self._run_padded(params, xg[0], xg[1], None), (X0, graphs))

        def join(a):  # (nb, ..., blk) -> (..., nb blk)
            a = jnp.moveaxis(a, 0, -2)
            return a.reshape(*a.shape[:-2], nb * blk)

        return jax.tree_util.tree_map(join, out)

    def _run_padded(self, params, X0, graphs, tables):
        o = self.options
        dtype = X0.dtype
        K = o.obs_per_block
        params = params._replace(gamma=jnp.asarray(params.gamma, dtype))

        if self.integrator == "exp":
            tb = self.prepare(params, dtype, graphs) if tables is None else tables
            N, n, _m, s = self.dims
            ne = N * n

            def norms_at(Zs, j_first):
                # Zs: deviation outputs (e (B, k, ne), the others (B, k, q - ne)) at the grid
                # points j_first .. j_first + k - 1
                Ze, Zo = Zs
                offs = jax.lax.dynamic_slice_in_dim(tb.out_offset, j_first, Ze.shape[1], 0)
                e, wu = Ze + offs[None, :, :ne], Zo + offs[None, :, ne:]
                return self._norms(e, wu[..., : N * s], wu[..., N * s :])

            def outputs(S, Ws, k=1):
                # the two output groups of S (B, .) through the pair of maps Ws, (B, k, .)
                return tuple(_dot(S, W).reshape(S.shape[0], k, -1) for W in Ws)

            U0 = X0 if tb.y_shift is None else X0 - tb.y_shift[None, :]
            Nu0 = self._phi_rows(U0[:, : self.r] + tb.yp_rows[0][None, :], tb.gamma)
            if tb.defect_rows is not None:
                Nu0 = Nu0 + _defect_at(tb, 0, 0)
            first = norms_at(outputs(U0, tb.C_T), 0)
            state0 = (U0, Nu0)

            def macro(pi, ph, state, mi):
                st = tb.steps[pi]
                m_half = round(ph.dt / 2 / self.fine_dt)
                f_start = round(ph.t0 / self.fine_dt)

                c_start = self._step_index(pi)

                def step(k, U, Nu):
                    f0 = f_start + 2 * m_half * k
                    c0 = c_start + 2 * k  # per-run defect tables: the step grid's index
                    return self._exp_step(
                        tb, st, U, Nu, f0 + m_half, f0 + 2 * m_half, (c0 + 1, c0 + 2)
                    )

                U, Nu = state[:2]
                if ph.k_in == 1:
                    U1, N1, (Us, Ns) = step(mi, U, Nu)
                    j_next = ph.j0 + mi * ph.k_obs + 1
                    if ph.k_obs > 1 and ph.hermite:
                        V1 = self._hermite_ends(st, U1, N1)
                        Vm, V0 = state[2]
                        Zs = tuple(
                            self._hermite((Vm[i], V0[i]), V1[i], ph, mi == 0) for i in range(2)
                        )
                        return (U1, N1, (V0, V1)), norms_at(Zs, j_next)
                    if ph.k_obs > 1:
                        S = jnp.concatenate([Us, Ns], axis=1)
                        return (U1, N1), norms_at(outputs(S, st.W_dense, ph.k_obs), j_next)
                else:

                    def body(i, c):
                        return step(mi * ph.k_in + i, *c)[:2]

                    U1, N1 = jax.lax.fori_loop(0, ph.k_in, body, (U, Nu))
                return (U1, N1), norms_at(outputs(U1, tb.C_T), ph.j0 + mi + 1)

            def enter(pi, ph, state):
                # a Hermite phase carries the outputs and their derivative at the last two
                # step ends
                if ph.k_obs > 1 and ph.hermite:
                    U, Nu = state
                    V = self._hermite_ends(tb.steps[pi], U, Nu)
                    return (U, Nu, (V, V))  # V(t - h) is not known: unused on the first step
                return state

            def leave(state):
                return state[:2]

            def final_state(state):
                return state[0]

        elif graphs is None and self.D <= RK4_DENSE_MAX_STATE:
            # RK4 on the dense linear form: one batch-first GEMM per stage (bitwise
            # independent of the batch, like the exponential kernel)
            sysm = self.system
            lf = linear_form(sysm, params)
            M_T = jnp.asarray(lf.M, dtype).T
            C_T = jnp.concatenate([lf.Me, lf.Mw, lf.Mu], axis=0).astype(dtype).T
            N, n, _m, s = self.dims
            i_e, i_w = N * n, N * n + N * s
            r, D = self.r, self.D
            (ph0,) = self.phases
            n_half = 2 * round(o.horizon / ph0.dt) + 1
            t_half = jnp.arange(n_half, dtype=dtype) * (ph0.dt / 2)
            t_obs = jnp.arange(o.n_obs + 1, dtype=dtype) * o.obs_dt
            g_half = jax.vmap(lambda t: _offsets(sysm, params, t)[0])(t_half).astype(dtype)
            _, ge, gw, gu = jax.vmap(lambda t: _offsets(sysm, params, t))(t_obs)
            off = jnp.concatenate([ge, gw, gu], axis=1).astype(dtype)
            gam = params.gamma

            def field(Y, g):
                phi = self._phi_rows(Y[:, :r], gam)
                pad = jnp.zeros((Y.shape[0], D - r), dtype)
                return _mm(Y, M_T) + g[None, :] + jnp.concatenate([phi, pad], axis=1)

            def norms_y(Y, j):
                full = _mm(Y, C_T)[:, None, :] + off[j][None, None, :]
                return self._norms(full[..., :i_e], full[..., i_e:i_w], full[..., i_w:])

            first = norms_y(X0, 0)
            state0 = X0

            def macro(pi, ph, Y, mi):
                h = ph.dt

                def body(i, Y):
                    k = mi * ph.k_in + i
                    g0, g1, g2 = g_half[2 * k], g_half[2 * k + 1], g_half[2 * k + 2]
                    k1 = field(Y, g0)
                    k2 = field(Y + (0.5 * h) * k1, g1)
                    k3 = field(Y + (0.5 * h) * k2, g1)
                    k4 = field(Y + h * k3, g2)
                    return Y + (h / 6.0) * (((k1 + 2 * k2) + 2 * k3) + k4)

                Y = jax.lax.fori_loop(0, ph.k_in, body, Y) if ph.k_in > 1 else body(0, Y)
                return Y, norms_y(Y, mi + 1)

            def final_state(Y):
                return Y

            def enter(pi, ph, Y):
                return Y

            def leave(Y):
                return Y

        else:
            net, outputs, pack, unpack = self._rk4_fns(params, graphs, dtype)
            Y = pack(X0)
            first = self._norms(*outputs(jnp.zeros((), dtype), Y))
            state0 = Y

            def macro(pi, ph, Y, mi):
                # the forcing at every stage time of the macro interval, computed once
                j = (2 * mi * ph.k_in + jnp.arange(2 * ph.k_in + 1)).astype(dtype)
                tab = net.forcing(ph.t0 + j * (ph.dt / 2))

                def body(i, Y):
                    def field(k, Y):
                        return net.field(jax.tree_util.tree_map(lambda a: a[2 * i + k], tab), Y)

                    return self._rk4_step(field, ph.dt, Y)

                Y = jax.lax.fori_loop(0, ph.k_in, body, Y) if ph.k_in > 1 else body(0, Y)
                t = ph.t0 + ((mi + 1) * ph.k_in).astype(dtype) * ph.dt
                return Y, self._norms(*outputs(t, Y))

            def final_state(Y):
                return unpack(Y)

            def enter(pi, ph, Y):
                return Y

            def leave(Y):
                return Y

        ne0, nf0, nw0, uu0 = (a[:, 0] for a in first)
        carry = (state0, self._init_metrics(ne0, nf0, nw0, uu0))
        envs, yss = [], []
        total_blocks = sum(ph.n_blocks for ph in self.phases)
        stride = max(1, -(-total_blocks // (self.max_reports or total_blocks)))

        def report(done, marker):
            jax.debug.callback(self._report_block, done, total_blocks, marker)

        first_block = 0
        for pi, ph in enumerate(self.phases):
            mpb = K // ph.k_obs

            def macro_acc(carry, mi, pi=pi, ph=ph):
                state, mets = carry
                state, (ne, nf, nw, uu) = macro(pi, ph, state, mi)
                js = ph.j0 + mi * ph.k_obs + 1 + jnp.arange(ph.k_obs)
                mets = self._accumulate(mets, js, ne, nf, nw, uu)
                return (state, mets), ne

            def block(carry, b, mpb=mpb, macro_acc=macro_acc, first=first_block):
                mis = b * mpb + jnp.arange(mpb)
                carry, nes = jax.lax.scan(macro_acc, carry, mis)
                nes = jnp.moveaxis(nes, 0, 1).reshape(nes.shape[1], -1)  # (B, K)
                if self.on_block is not None:
                    # the block's output as an operand orders the call after the block
                    done = first + b + 1
                    due = (done % stride == 0) | (done == total_blocks)
                    jax.lax.cond(due, report, lambda _d, _m: None, done, nes[0, 0])
                return carry, (jnp.max(nes, axis=1), nes if o.record_error_norm else None)

            if o.checkpoint:
                block = jax.checkpoint(block)
            carry = (enter(pi, ph, carry[0]), carry[1])
            carry, (env, ys) = jax.lax.scan(block, carry, jnp.arange(ph.n_blocks))
            carry = (leave(carry[0]), carry[1])
            first_block += ph.n_blocks
            envs.append(env)
            yss.append(ys)
        state, c = carry
        env = jnp.concatenate(envs, axis=0)
        ys = jnp.concatenate(yss, axis=0) if o.record_error_norm else None
        env = _root(env.at[0].max(ne0))  # (n_blocks, B)
        c = dict(c)
        for name in ("ub", "ubf", "prev", "peak", "peak_w", "nw", "ne"):
            c[name] = _root(c[name])
        Xf = final_state(state)
        finite = (
            jnp.all(jnp.isfinite(Xf), axis=1) & jnp.isfinite(c["peak"]) & jnp.isfinite(c["peak_w"])
        )
        finite = finite & (c["peak"] <= o.divergence_bound) & (c["peak_w"] <= o.divergence_bound)
        soft = None
        if o.soft_temperature is not None:
            n_tail = o.n_obs - o.tail_start
            soft = c["soft_m"] + o.soft_temperature * jnp.log(c["soft_a"] / (n_tail + 1))
        err_norm = None
        if o.record_error_norm:
            Bp = ne0.shape[0]
            seq = jnp.moveaxis(ys, 0, 1).reshape(Bp, -1)  # (B, n_obs)
            err_norm = _root(jnp.concatenate([ne0[:, None], seq], axis=1).T)
        return RawMetrics(
            ultimate_bound=c["ub"],
            ultimate_bound_follower=c["ubf"].T,
            previous_window_max=c["prev"],
            peak_error=c["peak"],
            peak_observer_error=c["peak_w"],
            final_observer_error=c["nw"],
            final_error=c["ne"],
            control_energy=c["energy"],
            finite=finite,
            envelope=env,
            soft_bound=soft,
            error_norm=err_norm,
        )

    def _report_block(self, done, total, _marker) -> None:
        self.on_block(int(done), int(total))

    def run_single(self, params: Params, y0, graph=None, *, tables=None) -> RawMetrics:
        """One run (``y0`` of shape (D,)): :meth:`run` on a block of one, batch axis dropped."""
        y0 = jnp.asarray(y0)
        if y0.shape != (self.D,):
            raise ValueError(f"`y0` must have shape (D,) = ({self.D},), got {y0.shape}")
        g = None if graph is None else jnp.asarray(graph)[None]
        out = self.run(params, y0[:, None], g, tables=tables)
        return jax.tree_util.tree_map(lambda a: a[..., 0], out)


def sample_runs(system: FormationSystem, initial: InitialConditions, key, ids):
    """What a study samples for runs ``ids`` (``(B, 2)`` ``(hi, lo)`` pairs, :func:`run_key`)
    of the study ``key``: ``(states, adjacency, extra)``, the stacked initial
    :class:`formjax.State` of the runs, their ``(B, N + 1, N + 1)`` graphs (None without
    ``initial.graphs``) and the sampled columns ``disturbance_amplitude`` (max_i ||w_i(0)||)
    and, with per-run graphs, ``graph_ok`` (Assumption 4 holds) and ``graph_edges``.

    Every protocol's study draws its runs here, so run i is the same run in each.
    """
    states = jax.vmap(lambda i: initial.sample(run_key(key, i), system))(ids)
    # per run, element-wise over its own (N, s) block: the same operations whatever the
    # batch (a reduction over a batch-minor layout was not)
    w = states.w
    extra = {"disturbance_amplitude": jnp.sqrt(jnp.max(_row_sum(w * w), axis=-1))}
    adj, graphs = None, getattr(initial, "graphs", None)
    if graphs is not None:
        adj, ok = jax.vmap(lambda i: sample_graph(graphs, key, i))(ids)
        extra["graph_ok"] = ok
        a = getattr(adj, "adjacency", adj)  # per-run loops carry their graph
        extra["graph_edges"] = jnp.sum(a > 0, axis=(1, 2)).astype(jnp.int32)
    return states, adj, extra
