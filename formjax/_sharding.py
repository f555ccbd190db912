"""Programs over a block of runs, split over local devices, and what keys them.

Both Monte Carlo kernels (the batched engine of :func:`formjax.chunks.chunk_runner`
and the fixed-step kernel of :mod:`formjax.uncertainty`) integrate a block of runs whose
ids follow a first id. :func:`over_runs` turns a function of the block's run ids into the
block's program, dealing the runs over several devices with ``jax.shard_map`` (each
device runs the same function on its slice of the ids), and :func:`program_key` says what
a compiled program depends on, by value.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._fingerprint import fingerprint, system_key
from .sampling import _run_ids


def over_runs(local: Callable, runs: int, devices: Sequence[Any] | None = None) -> Callable:
    """``f(*args, start) = local(*args, ids)`` jitted, ``ids`` the ``(runs, 2)`` uint32 run
    ids from ``start`` (:func:`formjax.sampling._run_ids`).

    With several devices the ids are split evenly over them (``jax.shard_map`` over a
    ``runs`` axis) and ``args`` are replicated; every leaf ``local`` returns must have the
    runs as its last axis, where the devices' slices are joined. ``local`` sees only its
    own runs, so when its per-run results do not depend on how many runs it gets, neither
    do they depend on the devices.

    Raises:
        ValueError: ``runs`` not a multiple of the number of devices.
    """
    devices = list(devices) if devices is not None else [jax.local_devices()[0]]
    nd = len(devices)

    if nd == 1:

        def one(*args):
            *rep, start = args
            return local(*rep, _run_ids(start, runs))

        return jax.jit(one)

    if runs % nd:
        raise ValueError(f"`runs` = {runs} of a block must be a multiple of the {nd} devices")
    from jax.sharding import Mesh
    from jax.sharding import PartitionSpec as P

    mesh = Mesh(np.array(devices), ("runs",))

    def last(leaf):
        return P(*([None] * (leaf.ndim - 1)), "runs")

    def dealt(*args):
        *rep, start = args
        ids = _run_ids(start, runs)
        per_device = jax.ShapeDtypeStruct((runs // nd, *ids.shape[1:]), ids.dtype)
        out_specs = jax.tree_util.tree_map(last, jax.eval_shape(local, *rep, per_device))
        smap = jax.shard_map(
            local,
            mesh=mesh,
            in_specs=(*(P() for _ in rep), P("runs")),
            out_specs=out_specs,
            check_vma=False,
        )
        return smap(*rep, ids)

    return jax.jit(dealt)


def program_key(system, options, initial, params, devices, scenario=None) -> tuple:
    """What a compiled chunk program depends on, by value: the system's fingerprint
    (:func:`~formjax._fingerprint.system_key`) and the initial conditions' (``scenario``:
    the pair, computed once per study), the options, the shapes and dtypes of the params,
    the devices. Never an object's identity, the run count or the seed."""
    if scenario is None:
        scenario = (system_key(system), fingerprint(initial))
    leaves, tree = jax.tree_util.tree_flatten(params)
    signature = (str(tree), tuple((np.shape(v), str(jnp.asarray(v).dtype)) for v in leaves))
    devs = tuple((d.platform, d.id) for d in devices)
    return (*scenario, options, signature, devs)
