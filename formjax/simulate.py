"""Simulation of one closed-loop run with diffrax (Eqs. (1), (2), (5), (6)).

:func:`simulate` integrates :func:`formjax.dynamics.vector_field` from an initial
:class:`~formjax.dynamics.State` and returns a :class:`Trajectory`: the saved states and
the outputs derived from them (formation errors e_i, observer errors w_hat_i - w_i,
control inputs u_i, ||e(t)||) with a status flag. Failures (step budget exhausted,
non-finite states, a solver breakdown) are reported in ``Trajectory.status`` and never
raised, so a run can sit inside ``jax.jit`` or ``jax.vmap``.

Default solver and why. The error system of the paper's example spans time scales from
about 1/60 s to about 12 s (its eigenvalues, ``docs/theory.md``): mildly stiff, so an
explicit method's step is partly limited by stability, but not enough for an implicit
method (Kvaerno5) to pay for its linear solves. The default is therefore Tsit5 with a PID
(here: integral) controller at rtol = atol = 1e-8 in float64 (in float32, x64 off,
64 units of round-off: 1e-8 is below its resolution); the README quotes the measured accuracy
against scipy's DOP853 and the cost of the alternatives. Every choice can be overridden.

Before integrating, :func:`simulate` checks what a jit-compiled solve could only report as
an opaque error: the shapes of ``params`` and ``y0`` against the system, and Remark 3's
condition (26) over any part of ``[t0, t1]`` beyond the grid checked when the
:class:`~formjax.dynamics.FormationSystem` was built.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_tolerance, dtype_rtol, finite_scalar, warn_if_no_x64
from ._errors import FormationFeasibilityError, ShapeError
from .dynamics import FormationSystem, Params, State, vector_field
from .model import check_formation_feasibility, check_true_exosystem

if TYPE_CHECKING:  # annotations only; diffrax is imported where a run is solved
    import diffrax

__all__ = [
    "DEFAULT_ATOL",
    "DEFAULT_MAX_STEPS",
    "DEFAULT_RTOL",
    "STATUS_MAX_STEPS",
    "STATUS_MESSAGES",
    "STATUS_NONFINITE",
    "STATUS_OK",
    "STATUS_SOLVER_FAILED",
    "Trajectory",
    "check_horizon",
    "check_params",
    "default_solver",
    "default_tolerances",
    "simulate",
]

DEFAULT_RTOL = 1e-8
DEFAULT_ATOL = 1e-8
DEFAULT_MAX_STEPS = 100_000

STATUS_OK = 0
STATUS_MAX_STEPS = 1
STATUS_NONFINITE = 2
STATUS_SOLVER_FAILED = 3
STATUS_MESSAGES = {
    STATUS_OK: "ok",
    STATUS_MAX_STEPS: "the solver used up max_steps before t1; increase `max_steps` or "
    "loosen rtol/atol (or the closed loop diverges)",
    STATUS_NONFINITE: "the state became non-finite or exceeded `divergence_threshold` in "
    "absolute value (the closed loop diverges for these gains), or the initial state is not "
    "finite",
    STATUS_SOLVER_FAILED: "the solver failed (step size underflow or another diffrax error)",
}


def default_tolerances(dtype=None) -> tuple[float, float]:
    """``(rtol, atol)`` of the default step-size controller for ``dtype`` (default: the
    floating dtype JAX computes in): :data:`DEFAULT_RTOL`, :data:`DEFAULT_ATOL` raised to 64
    units of round-off, so float64 keeps 1e-8 and float32 gets about 7.6e-6 (1e-8 is below
    float32's resolution, and the controller would shrink the step until ``max_steps``)."""
    return dtype_rtol(DEFAULT_RTOL, dtype), dtype_rtol(DEFAULT_ATOL, dtype)


def default_solver() -> diffrax.AbstractSolver:
    """The default solver, ``diffrax.Tsit5()`` (see the module docstring for why)."""
    import diffrax  # imported on first use: a study needs none of it

    return diffrax.Tsit5()


class Trajectory(eqx.Module):
    """One simulated run: saved states, derived outputs and the solver's verdict.

    Every field is an array (a pytree leaf), so a Trajectory can be returned from
    ``jax.jit`` and stacked by ``jax.vmap``; T is the number of saved times.

    Attributes:
        ts: ``(T,)`` saved times (s).
        ys: the :class:`State` with a leading time axis (leader ``(T, n)``, x ``(T, N, n)``,
            w and eta ``(T, N, s)``).
        formation_error: ``(T, N, n)``, e_i = x_i - d_i - x_0.
        observer_error: ``(T, N, s)``, w_til_i = w_hat_i - w_i (the paper's sign).
        control_input: ``(T, N, m)``, u_i of protocol (5).
        error_norm: ``(T,)``, ||e(t)|| over all followers stacked.
        status: int, one of ``STATUS_OK`` (0), ``STATUS_MAX_STEPS`` (1),
            ``STATUS_NONFINITE`` (2), ``STATUS_SOLVER_FAILED`` (3); see ``message``.
        num_steps: accepted plus rejected steps taken by the solver.
        num_rejected_steps: rejected steps.
    """

    ts: Any
    ys: State
    formation_error: Any
    observer_error: Any
    control_input: Any
    error_norm: Any
    status: Any
    num_steps: Any
    num_rejected_steps: Any

    @property
    def ok(self):
        """True where the run reached t1 with a finite state (a bool array under vmap)."""
        return self.status == STATUS_OK

    @property
    def message(self) -> str:
        """Human-readable status (host side; one run only)."""
        return STATUS_MESSAGES[int(self.status)]

    @property
    def observer_error_norm(self):
        """``(T,)``, ||w_hat - w|| over all followers stacked."""
        flat = self.observer_error.reshape(*self.observer_error.shape[:-2], -1)
        return jnp.linalg.norm(flat, axis=-1)

    @property
    def final_error_norm(self):
        """||e(t1)||."""
        return self.error_norm[..., -1]

    def tail_max(self, window, quantity: str = "error_norm"):
        """Maximum of ``quantity`` over the last ``window`` seconds, ``[t1 - window, t1]``.

        This is how an ultimate bound of ||e|| is read off a run: pick a window that
        starts after the slow observer modes have decayed (tau ~ 11.5 s in the paper's
        example, so a horizon of 60 s or more with a 20 s window).

        Args:
            window: length of the tail window in seconds (> 0).
            quantity: ``"error_norm"`` (default) or ``"observer_error_norm"``.

        Returns:
            The maximum (``inf`` for failed runs, whose unsaved entries are ``inf``).
        """
        if quantity not in ("error_norm", "observer_error_norm"):
            raise ValueError(
                f"`quantity` must be 'error_norm' or 'observer_error_norm', got {quantity!r}"
            )
        vals = getattr(self, quantity)
        mask = self.ts >= self.ts[..., -1:] - window
        return jnp.max(jnp.where(mask, vals, -jnp.inf), axis=-1)


def _is_concrete(tree) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def check_params(system: FormationSystem, params: Params) -> Params:
    """Check the shapes of ``params`` against ``system``; returns them unchanged.

    Raises:
        TypeError: if ``params`` is not a :class:`~formjax.dynamics.Params`.
        ShapeError: naming the field, the expected and the received shape, e.g.
            "`params.K` must have shape (m, n) = (1, 2), got (2, 1)".
    """
    if not isinstance(params, Params):
        raise TypeError(
            f"`params` must be a formjax Params (see FormationSystem.make_params), got "
            f"{type(params).__name__}"
        )
    _, n, m, s = system.dims
    for name, want, label in (
        ("c", (), "()"),
        ("K", (m, n), "(m, n)"),
        ("observer_gain", (s, n), "(s, n)"),
        ("gamma", (), "()"),
        ("S_true", (s, s), "(s, s)"),
    ):
        got = tuple(jnp.shape(getattr(params, name)))
        if got != want:
            raise ShapeError(
                f"`params.{name}` must have shape {label} = {want}, got {got}; build params "
                "with system.make_params(c, K, observer_gain)"
            )
    if _is_concrete(params.S_true):
        check_true_exosystem(params.S_true, "params.S_true")
    return params


def check_horizon(system: FormationSystem, params: Params, t1: float, *, per_second=100) -> None:
    """Remark 3's condition (26) on the part of ``[0, t1]`` not checked at construction.

    A :class:`~formjax.dynamics.FormationSystem` checks (26) on its ``feasibility_grid``
    (0 to 60 s by default). For a longer horizon the rest, up to ``t1``, is checked here
    with the formation parameters of ``params`` (``per_second`` points per second).
    Nothing is done for traced parameters (inside ``jax.jit``); check outside jit then.

    Raises:
        FormationFeasibilityError: naming the horizon and the first failing time.
    """
    start = float(system.feasibility_horizon)
    if not float(t1) > start or not _is_concrete(params.formation):
        return
    count = min(max(int((float(t1) - start) * per_second), 2), 1_000_000)
    grid = jnp.linspace(start, float(t1), count + 1)
    formation = eqx.tree_at(lambda f: f.params, system.formation, params.formation)
    try:
        check_formation_feasibility(system.model, formation, grid)
    except FormationFeasibilityError as err:
        raise FormationFeasibilityError(
            f"the horizon t1 = {float(t1):g} s reaches beyond the Remark 3 check made when the "
            f"system was built (0 to {start:g} s), and there: {err}"
        ) from None


def _all_finite(tree):
    return jnp.all(
        jnp.stack([jnp.all(jnp.isfinite(leaf)) for leaf in jax.tree_util.tree_leaves(tree)])
    )


def _max_abs(tree):
    return jnp.max(jnp.stack([jnp.max(jnp.abs(leaf)) for leaf in jax.tree_util.tree_leaves(tree)]))


def _status_code(result, y0: State, ys: State):
    import diffrax  # imported on first use: a study needs none of it

    R = diffrax.RESULTS
    code = jnp.where(
        result == R.successful,
        jnp.where(_all_finite(ys), STATUS_OK, STATUS_NONFINITE),
        jnp.where(
            result == R.max_steps_reached,
            STATUS_MAX_STEPS,
            jnp.where(
                (result == R.nonfinite) | (result == R.event_occurred),
                STATUS_NONFINITE,
                STATUS_SOLVER_FAILED,
            ),
        ),
    )
    # a non-finite y0 makes every step fail; report the cause, not the step budget
    code = jnp.where(_all_finite(y0), code, STATUS_NONFINITE)
    return code.astype(jnp.int32)


def _outputs(system: FormationSystem, params: Params, ts, ys: State):
    e = jax.vmap(system.formation_error, in_axes=(0, 0, None))(ts, ys, params)
    w_til = jax.vmap(system.observer_error, in_axes=(0, 0, None))(ts, ys, params)
    u = jax.vmap(system.control_input, in_axes=(0, 0, None))(ts, ys, params)
    e_norm = jnp.linalg.norm(e.reshape(e.shape[0], -1), axis=-1)
    return e, w_til, u, e_norm


@eqx.filter_jit
def _solve(system, params, y0, t0, t1, ts, solver, controller, dt0, adjoint, max_steps, bound):
    import diffrax  # imported on first use: a study needs none of it

    def diverged(t, y, args, **kwargs):
        return jnp.logical_not(_all_finite(y) & (_max_abs(y) < bound))

    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(vector_field),
        solver,
        t0,
        t1,
        dt0,
        y0,
        args=(system, params),
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=controller,
        adjoint=adjoint,
        max_steps=max_steps,
        event=diffrax.Event(diverged),
        throw=False,
    )
    ys = sol.ys
    outputs = _outputs(system, params, sol.ts, ys)  # e, w_til, u and ||e||, in field order
    status = _status_code(sol.result, y0, ys)
    steps = (sol.stats["num_steps"], sol.stats["num_rejected_steps"])
    return Trajectory(sol.ts, ys, *outputs, status, *steps)


def simulate(
    system: FormationSystem,
    params: Params,
    y0: State,
    t1,
    *,
    t0=0.0,
    saveat=None,
    n_save: int = 1001,
    solver: diffrax.AbstractSolver | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    rtol: float | None = None,
    atol: float | None = None,
    dt0=None,
    max_steps: int = DEFAULT_MAX_STEPS,
    adjoint: diffrax.AbstractAdjoint | None = None,
    divergence_threshold: float = 1e12,
) -> Trajectory:
    """Integrate the closed loop (1), (2), (5), (6) from ``y0`` over ``[t0, t1]``.

    ``system`` and ``params`` travel as arguments (pytrees), so ``jax.jit`` of a
    function calling this one compiles once and reruns for new values of c, K, the
    observer gain, gamma or the formation parameters. ``t0``, ``t1`` and the save
    times are converted to arrays, so new horizons do not recompile either (a new
    ``n_save`` or solver does). Nothing is raised from inside the solve: inspect
    ``Trajectory.ok`` / ``status``.

    Args:
        system: the network (static problem data).
        params: c, K, observer gain, gamma, S_true, formation parameters.
        y0: initial :class:`State` (e.g. from :func:`formjax.sample_run`).
        t1: final time (s).
        t0: initial time (s), default 0.
        saveat: ``None`` for ``n_save`` equally spaced times in ``[t0, t1]``, or an
            increasing array of times within ``[t0, t1]``.
        n_save: number of saved times when ``saveat`` is None (>= 2).
        solver: a diffrax solver; default :func:`default_solver` (Tsit5).
        stepsize_controller: default ``PIDController(rtol=rtol, atol=atol)``; when
            given, ``rtol``/``atol`` are not used. With ``diffrax.ConstantStepSize()``
            pass ``dt0``.
        rtol, atol: tolerances of the default controller; None gives
            :data:`DEFAULT_RTOL` and :data:`DEFAULT_ATOL` (1e-8) in float64 and 64 units of
            round-off in float32 (x64 off), where 1e-8 cannot be met (see
            :func:`default_tolerances`).
        dt0: initial step; None lets the controller choose.
        max_steps: step budget; reaching it gives ``status == STATUS_MAX_STEPS``.
        adjoint: diffrax adjoint for gradients. The default
            ``RecursiveCheckpointAdjoint`` serves reverse mode (``jax.grad``); pass
            ``diffrax.ForwardMode()`` for forward mode (``jax.jacfwd``, ``jax.jvp``).
        divergence_threshold: a run whose state exceeds this in absolute value (or
            turns non-finite) is stopped by a terminating event and reported as
            ``STATUS_NONFINITE``; the saved times after that point hold ``inf``.

    Returns:
        A :class:`Trajectory`.

    Raises:
        ShapeError: if ``y0`` or ``params`` do not match the system's dimensions.
        FormationFeasibilityError: if Remark 3 fails within ``[t0, t1]`` beyond the grid
            checked at construction (see :func:`check_horizon`).
        NonFiniteError: if ``t0`` or ``t1`` is NaN or infinite.
        PrecisionError: if ``rtol`` or ``atol`` is below what the dtype resolves (float32
            when x64 is off: enable float64 or loosen them).
        ValueError: on a bad ``n_save``, ``max_steps`` or ``saveat`` (checked outside
            jit where the values are concrete).

    Example:
        >>> import jax
        >>> jax.config.update("jax_enable_x64", True)
        >>> import formjax
        >>> ex = formjax.paper_example()
        >>> y0 = formjax.sample_run(jax.random.PRNGKey(0), 0, ex.system, ex.initial)
        >>> traj = simulate(ex.system, ex.params, y0, 20.0, n_save=201)
        >>> bool(traj.ok), traj.formation_error.shape
        (True, (201, 4, 2))
    """
    import diffrax  # imported on first use: a study needs none of it

    system.check_state(y0)
    check_params(system, params)
    if int(max_steps) < 1:
        raise ValueError(f"`max_steps` must be a positive integer, got {max_steps}")
    dtype = jnp.result_type(float)
    for name, t in (("t0", t0), ("t1", t1)):
        if not isinstance(t, jax.core.Tracer):
            finite_scalar(name, t)
    default_rtol, default_atol = default_tolerances(dtype)
    if stepsize_controller is None:
        rtol = default_rtol if rtol is None else check_tolerance("rtol", rtol, dtype)
        atol = default_atol if atol is None else check_tolerance("atol", atol, dtype)
    y0 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=dtype), y0)
    warn_if_no_x64("formjax.simulate")
    # arrays, not Python scalars, so eqx.filter_jit traces them instead of specialising;
    # formation parameters keep their own dtypes (they may hold integers)
    gains = params._replace(formation=None)
    gains = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=dtype), gains)
    formation = jax.tree_util.tree_map(
        lambda a: jnp.asarray(a) if isinstance(a, (bool, int, float, complex)) else a,
        params.formation,
    )
    params = gains._replace(formation=formation)
    t0 = jnp.asarray(t0, dtype=dtype)
    t1 = jnp.asarray(t1, dtype=dtype)
    concrete = not isinstance(t0, jax.core.Tracer) and not isinstance(t1, jax.core.Tracer)
    if concrete and not float(t1) > float(t0):
        raise ValueError(f"`t1` must be greater than t0 = {float(t0)}, got {float(t1)}")
    if concrete:
        check_horizon(system, params, float(t1))
    if saveat is None:
        if int(n_save) < 2:
            raise ValueError(f"`n_save` must be >= 2, got {n_save}")
        ts = jnp.linspace(t0, t1, int(n_save))
    else:
        ts = jnp.asarray(saveat, dtype=dtype)
        if ts.ndim != 1 or ts.shape[0] < 1:
            raise ValueError(f"`saveat` must be a 1-D array of times, got shape {ts.shape}")
        if concrete and not isinstance(ts, jax.core.Tracer):
            tsn = np.asarray(ts)
            if np.any(np.diff(tsn) < 0) or tsn[0] < float(t0) or tsn[-1] > float(t1):
                raise ValueError(
                    f"`saveat` must be increasing and within [t0, t1] = [{float(t0)}, "
                    f"{float(t1)}], got values from {tsn.min()} to {tsn.max()}"
                )
    solver = default_solver() if solver is None else solver
    if stepsize_controller is None:
        stepsize_controller = diffrax.PIDController(rtol=rtol, atol=atol)
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    bound = jnp.asarray(divergence_threshold, dtype=dtype)
    return _solve(
        system,
        params,
        y0,
        t0,
        t1,
        ts,
        solver,
        stepsize_controller,
        dt0,
        adjoint,
        int(max_steps),
        bound,
    )
