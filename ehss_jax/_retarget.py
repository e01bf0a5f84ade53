"""One compile of a single-device program, loaded onto every other local device.

XLA's CPU executables are machine code plus a device assignment. A block program is
compiled once, for the first device that needs it; for each further device the same
executable is serialised and loaded again with that device assigned, which takes about
0.3 s instead of a compile of 3 to 4 s, and runs the identical code, so rows stay
bit-identical to the one-device program (one ``shard_map`` or ``pmap`` executable for all
devices compiles once as well, but its code rounds differently: float32 RMSEs moved by
up to 2e-3 mm, so rows would depend on the device count).

Only an executable compiled in this process is loaded onto other devices: one that JAX
took from its persistent compilation cache serialises incompletely (loaded onto another
device it failed with "Function compare_reduce_fusion not found"), so each device takes
its own from the cache, which is as quick.

Loading onto another device uses JAX's executable serialisation
(``jax.experimental.serialize_executable``) with a device map and compile options of our
own, which reach into JAX internals. If any of that fails (another JAX version), the
program is simply compiled for that device as before: :data:`STATS` counts which way each
executable came.
"""

from __future__ import annotations

import io
import threading

import jax
import numpy as np

STATS = {"compiled": 0, "loaded": 0, "load_failed": 0, "from_cache": 0}
_CACHE: dict = {}  # (signature, device id) -> (executable, may serve as a donor)
_LOCK = threading.Lock()
_PENDING: dict = {}  # (signature, device id) -> threading.Event set when its executable is in _CACHE
_HITS = threading.local()  # persistent-cache hits of this thread: JAX reports them in the compiling thread
_listening = [False]


def _on_event(event: str, **_):
    if event == "/jax/compilation_cache/cache_hits":
        _HITS.n = getattr(_HITS, "n", 0) + 1


def _signature(args) -> tuple:
    leaves, tree = jax.tree_util.tree_flatten(args)

    def aval(x):
        a = jax.typeof(x) if hasattr(jax, "typeof") else jax.core.get_aval(x)
        return a.shape, str(a.dtype), bool(getattr(a, "weak_type", False))

    return tree, tuple(aval(x) for x in leaves)


def _load_onto(donor, device):
    """``donor`` (a one-device ``jax.stages.Compiled``) loaded again to run on ``device``."""
    from jax._src.lib import xla_client as xc
    from jax.experimental import serialize_executable as se

    payload, in_tree, out_tree = se.serialize(donor)
    backend = device.client

    class _Unpickler(se._JaxPjrtUnpickler):
        def __init__(self, f):
            super().__init__(f, backend, [device])
            self.devices_by_id = {d.id: device for d in backend.devices()}  # every device reference -> device

        def persistent_load(self, pid):
            if pid[0] == "exec":
                opts = xc.CompileOptions()
                opts.device_assignment = xc.DeviceAssignment.create(np.array([[device.id]]))
                return backend.deserialize_executable(pid[1], executable_devices=self.execution_devices,
                                                      compile_options=opts)
            return super().persistent_load(pid)

    unloaded, args_info_flat, no_kwargs = _Unpickler(io.BytesIO(payload)).load()
    return jax.stages.Compiled(unloaded.load(), [], in_tree.unflatten(args_info_flat), out_tree, no_kwargs=no_kwargs)


def executable(jitted, static: tuple, args: tuple, device, compiler_options: tuple = ()):
    """The compiled ``jitted(*static, *args)`` for ``args`` placed on ``device`` (cached).

    ``static`` are the jitted function's static arguments (hashable), ``args`` its dynamic
    ones, already on ``device``. The first device compiles; the others load its executable.
    ``compiler_options``: ``(name, value)`` pairs of XLA debug options for this program's
    compile (``jax.stages.Lowered.compile``'s ``compiler_options``); part of the cache key.

    Thread-safe: a thread that asks for an executable another thread is compiling waits for
    it (:func:`compile_ahead` compiles programs on a helper thread while the caller works).
    """
    with _LOCK:
        if not _listening[0]:  # on first use, not at import: importing the package changes nothing
            jax.monitoring.register_event_listener(_on_event)
            _listening[0] = True
    sig = (id(jitted), static, _signature(args), tuple(compiler_options))
    key = (sig, device.id)
    while True:
        with _LOCK:
            if key in _CACHE:
                return _CACHE[key][0]
            wait = _PENDING.get(key)
            if wait is None:
                _PENDING[key] = threading.Event()
                break
        wait.wait()
    try:
        with _LOCK:
            donor = next((e for (s, _), (e, ok) in _CACHE.items() if s == sig and ok), None)
        ex, fresh, how = None, False, None
        if donor is not None:
            try:
                ex, how = _load_onto(donor, device), "loaded"
            except Exception:  # a JAX whose internals differ: compile for this device instead
                with _LOCK:
                    STATS["load_failed"] += 1
                ex = None
        if ex is None:
            hits = getattr(_HITS, "n", 0)
            ex = jitted.lower(*static, *args).compile(compiler_options=dict(compiler_options) or None)
            fresh = getattr(_HITS, "n", 0) == hits
            how = "compiled" if fresh else "from_cache"
        with _LOCK:
            _CACHE[key] = (ex, fresh)
            STATS[how] += 1
    finally:
        with _LOCK:
            _PENDING.pop(key).set()
    return ex
