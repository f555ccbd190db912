"""Studies on a Dask distributed cluster: each chunk one task, retried when a worker dies.

:func:`formjax.run_study` with ``cluster=`` sends every missing chunk of the study to a
Dask scheduler as one task. Tasks are scheduled dynamically (a fast worker takes more),
a task whose worker dies is rescheduled on another one by Dask, and the chunk's columns
come back to the process that called ``run_study``, which writes them through the one
integrity path (:class:`formjax.store.StudyStore`: atomic Parquet, hash in the index). So
workers need no shared file system, the study directory has one writer, and the stored
table is the one a single process would write, bit for bit: a run's result depends only on
its id, and the chunk program is the same one.

The study is pickled with :func:`dumps`, which ships every object that is a module
attribute (``jax.numpy.sin`` for one) by its import path, so a worker sees the very object
the client does. cloudpickle alone rebuilds a jitted function such as ``jnp.sin`` as a new
object, and the engine, which recognises an element-wise sine by identity to put its fast
polynomial sine in the loop, then compiled XLA's sine instead: 1 ulp apart in a few runs,
and slower. A worker refuses a study whose client runs other versions of formjax, jax,
jaxlib, numpy or Python (or another machine architecture). Workers compile the chunk
program once (cached per worker process) and run with the client's float64 setting. At
most ``4 x workers`` tasks are in flight, so the client's memory does not grow with the
number of chunks.

Dask distributed is an optional dependency (``pip install formjax[cluster]``).
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import io
import pickle
import types
from collections.abc import Iterator, Sequence

from ._version import __version__

__all__ = ["check_cluster", "connect", "dumps", "map_chunks"]

_WORKER_SPECS: dict[str, object] = {}


def _require():
    try:
        import distributed
    except ImportError as err:  # pragma: no cover - the test extra installs it
        raise ImportError(
            "`cluster=` needs Dask distributed: pip install 'formjax[cluster]'"
        ) from err
    return distributed


def _import_attr(module: str, qualname: str):
    obj = importlib.import_module(module)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj


def _module_attr(obj) -> tuple[str, str] | None:
    """``(module, qualname)`` when ``obj`` is that attribute of an importable module."""
    if isinstance(obj, type | types.FunctionType | types.ModuleType):
        return None  # cloudpickle's own rules (by reference when importable)
    try:
        module, name = obj.__module__, obj.__qualname__
    except AttributeError:
        return None
    if not (isinstance(module, str) and isinstance(name, str)) or module == "__main__":
        return None
    try:
        return (module, name) if _import_attr(module, name) is obj else None
    except (ImportError, AttributeError):
        return None


@functools.cache
def _pickler_class():
    import cloudpickle

    class _ByReference(cloudpickle.Pickler):
        def reducer_override(self, obj):
            ref = _module_attr(obj)
            if ref is not None:
                return _import_attr, ref
            return super().reducer_override(obj)

    return _ByReference


def dumps(obj) -> bytes:
    """cloudpickle ``obj``, with module attributes (e.g. ``jnp.sin``) by reference."""
    buf = io.BytesIO()
    _pickler_class()(buf, protocol=pickle.HIGHEST_PROTOCOL).dump(obj)
    return buf.getvalue()


#: seconds a scheduler address may take to accept a TCP connection in :func:`check_cluster`
REACH_TIMEOUT = 2.0

_SCHEMES = ("tcp", "tls", "ws", "wss")


def _local_workers(cluster: str) -> int:
    text = cluster[len("local:") :].strip()
    n = int(text) if text.isdigit() else 0
    if n < 1:
        raise ValueError(f"`cluster` = {cluster!r}: expected 'local:N' with N >= 1 workers")
    return n


def _host_port(cluster: str) -> tuple[str, int]:
    """``(host, port)`` of a scheduler address ``[scheme://]host:port``."""
    usage = "expected a scheduler address such as 'tcp://host:8786' or 'local:N'"
    scheme, sep, rest = cluster.partition("://")
    if not sep:
        scheme, rest = "tcp", cluster
    if scheme not in _SCHEMES:
        raise ValueError(
            f"`cluster` = {cluster!r}: unknown protocol {scheme!r} (one of {_SCHEMES}); {usage}"
        )
    rest = rest.rstrip("/")
    host, colon, port = rest.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host  # [::1]
    if not colon or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"`cluster` = {cluster!r}: no host:port (port 1 .. 65535); {usage}")
    return host, int(port)


def check_cluster(cluster, *, timeout: float = REACH_TIMEOUT) -> None:
    """Validate ``cluster`` before any computation: Dask is installed, the address is well
    formed (``local:N`` with N >= 1, or ``[tcp|tls|ws|wss://]host:port``), and a scheduler
    address accepts a TCP connection within ``timeout`` seconds.

    Raises:
        ValueError: one line naming the address and what is wrong with it.
        ImportError: Dask distributed is not installed.
    """
    if cluster is None:
        return
    distributed = _require()
    if isinstance(cluster, distributed.Client):
        return
    if not isinstance(cluster, str) or not cluster:
        raise ValueError(
            f"`cluster` must be a dask Client, a scheduler address (tcp://host:8786) or "
            f"'local:N', got {cluster!r}"
        )
    if cluster.startswith("local:"):
        _local_workers(cluster)
        return
    import socket

    host, port = _host_port(cluster)
    try:
        sock = socket.create_connection((host, port), timeout=timeout)
    except OSError as err:
        why = "timed out" if isinstance(err, TimeoutError) else (err.strerror or str(err))
        raise ValueError(
            f"`cluster` = {cluster!r}: no scheduler answers at {host}:{port} within "
            f"{timeout:g} s ({why}); start one (dask scheduler) or use 'local:N'"
        ) from None
    with sock:
        if cluster.partition("://")[0] in ("tcp", cluster):  # plain TCP: read the greeting
            _expect_handshake(sock, cluster, timeout)


def _expect_handshake(sock, cluster: str, timeout: float) -> None:
    """A Dask scheduler greets a new TCP connection at once with a framed message whose
    first 8 bytes are a small little-endian length; anything else is not a scheduler."""
    head = b""
    try:
        while len(head) < 8:
            part = sock.recv(8 - len(head))
            if not part:
                break
            head += part
    except OSError:
        pass
    size = int.from_bytes(head, "little") if len(head) == 8 else 0
    if not 0 < size < 2**24:
        raise ValueError(
            f"`cluster` = {cluster!r}: something accepts connections there but did not greet "
            f"like a Dask scheduler within {timeout:g} s; check the address and port"
        )


def connect(cluster):
    """``(client, close)`` for a Client, a scheduler address or ``"local:N"``.

    ``close`` is None when the caller passed its own Client (it stays open).
    """
    distributed = _require()
    if isinstance(cluster, distributed.Client):
        return cluster, None
    if not isinstance(cluster, str) or not cluster:
        raise ValueError(
            f"`cluster` must be a dask Client, a scheduler address (tcp://host:8786) or "
            f"'local:N', got {cluster!r}"
        )
    if cluster.startswith("local:"):
        n = _local_workers(cluster)
        lc = distributed.LocalCluster(
            n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None
        )
        client = distributed.Client(lc)

        def close():
            client.close()
            lc.close()

        return client, close
    _host_port(cluster)
    try:
        client = distributed.Client(cluster, timeout=f"{10 * REACH_TIMEOUT:g}s")
    except Exception as err:  # refused, timed out, or not a scheduler: one line, no traceback
        raise ValueError(
            f"`cluster` = {cluster!r}: cannot connect to a Dask scheduler ({type(err).__name__}: "
            f"{' '.join(str(err).split())[:200]})"
        ) from None
    return client, client.close


def _software() -> dict[str, str]:
    """What a chunk's bits depend on besides the study: the versions of the stack."""
    import platform

    import jax
    import jaxlib
    import numpy

    return {
        "formjax": __version__,
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "numpy": numpy.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }


def _worker_chunk(blob: bytes, digest: str, x64: bool, software: dict, first: int, n: int):
    """Run on a worker: unpickle the study once per process, compute one chunk."""
    spec = _WORKER_SPECS.get(digest)
    if spec is None:
        import cloudpickle
        import jax

        mine = _software()
        if mine != software:
            diff = ", ".join(
                f"{k} {mine.get(k)} here, {software.get(k)} on the client"
                for k in sorted(set(mine) | set(software))
                if mine.get(k) != software.get(k)
            )
            raise RuntimeError(
                f"this worker's software differs from the client's ({diff}): its chunks "
                "would not be bitwise those of one process; install the same versions"
            )
        jax.config.update("jax_enable_x64", x64)  # the client's precision, set in the worker
        spec = cloudpickle.loads(blob)
        _WORKER_SPECS.clear()
        _WORKER_SPECS[digest] = spec
    import jax

    return spec.compute(first, n, [jax.local_devices()[0]])


def map_chunks(client, spec, tasks: Sequence[tuple[int, int]]) -> Iterator[tuple[dict, float]]:
    """Compute ``(first, n)`` chunks of ``spec`` on ``client``'s workers, yield as completed.

    Yields ``(columns, compile_seconds)`` pairs in completion order.
    """
    distributed = _require()
    import jax

    blob = dumps(spec)
    digest = hashlib.sha256(blob).hexdigest()
    x64 = bool(jax.config.jax_enable_x64)
    software = _software()
    n_workers = max(1, len(client.scheduler_info().get("workers", {})))
    window = 4 * n_workers
    pending = iter(tasks)

    def submit(first, n):
        return client.submit(
            _worker_chunk,
            blob,
            digest,
            x64,
            software,
            first,
            n,
            key=f"formjax-{digest[:16]}-{first}-{n}",
        )

    ac = distributed.as_completed()
    for first, n in pending:
        ac.add(submit(first, n))
        if ac.count() >= window:
            break
    for fut in ac:
        result = fut.result()
        fut.release()
        nxt = next(pending, None)
        if nxt is not None:
            ac.add(submit(*nxt))
        yield result
