"""Opt-in XLA CPU settings for throughput: :func:`configure_cpu`.

Importing ehss_jax changes no process state. The ``ehss`` command calls
:func:`configure_cpu` first thing; a library user who wants the same speed calls
``ehss_jax.configure_cpu()`` before JAX starts its backends (before the first
computation), or sets ``XLA_FLAGS`` to the same flags themselves.

Three XLA settings, each measured in ``benchmarks/RESULTS.md``, and each only added when
the user has not set it in ``XLA_FLAGS`` and ``EHSS_JAX_PLATFORM_DEFAULTS`` is not "0":

* one host device per CPU core (``--xla_force_host_platform_device_count``). XLA splits
  each large loop fusion of one program across the cores, which costs a
  synchronisation per fusion: the plant substep has about 30 of them. Whole blocks
  of rows on separate devices keep every core busy without those waits (the sweep
  engine places blocks round-robin on the local devices): 2.0x on 2 cores (plant loop).
* 512-bit vectors where the CPU has AVX-512 (``--xla_cpu_prefer_vector_width=512``;
  XLA's default is 256): 1.6x on the plant loop, 1.3x on the closed loop.
* each time loop compiled as one function (XLA's CPU backend option
  ``xla_cpu_small_while_loop_byte_threshold``, through ``--xla_backend_extra_options``).
  XLA runs a loop body as a sequence of separately dispatched fusions, at a fixed cost of
  about half a microsecond each; a loop whose body touches fewer bytes than the threshold
  (XLA's default: 1 KiB) is instead emitted as one function, with no dispatch inside. A
  closed-loop sample has about 40 fusions plus 30 per substep, so a tuning batch of 70 runs
  spent most of its forward pass on dispatch (benchmarks/RESULTS.md, session 23). With
  ``SMALL_LOOP_BYTES``, every closed-loop program of this package is one function: a tuning
  batch's forward pass ran 1.4x faster and its gradients 1.6x to 1.8x, a 2560-row sweep block
  6 % faster (sessions 27 and 28).
  The hoisted function runs on one thread, which is what one device per core wants anyway.
  XLA compiles the hoisted loop through another emitter, so results round differently in
  their last bits (through the bench sensors' quantiser, RMSEs move by about 1e-5 relative).

Once JAX's backends exist these flags are read no more, so a call after the first JAX
computation has no effect (it says so by returning the flags with ``active=False``).
"""

from __future__ import annotations

import os
import sys


def _has_avx512() -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return " avx512f " in f" {line.split(':', 1)[1].strip()} "
    except OSError:
        pass
    return False


def _backends_started() -> bool:
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(getattr(xla_bridge, "_backends", {}))
    except Exception:  # a JAX without this private detail: assume the worst
        return True


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity where the OS reports one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


ADDED: list[str] = []

SMALL_LOOP_BYTES = 100_000_000  # above a 2560-row float32 block's closed-loop body (between 1e6 and 1e7 bytes)


def configure_cpu() -> list[str]:
    """Add the throughput flags to ``XLA_FLAGS`` for this process; returns the flags added.

    Call before the first JAX computation. Flags the user already set are left alone;
    ``EHSS_JAX_PLATFORM_DEFAULTS=0`` turns the whole function off.

    Raises:
        RuntimeError: JAX's backends already exist, so the flags could no longer take effect.
    """
    if os.environ.get("EHSS_JAX_PLATFORM_DEFAULTS", "1") == "0":
        return []
    flags = os.environ.get("XLA_FLAGS", "")
    added = []
    if "xla_force_host_platform_device_count" not in flags:
        n = usable_cores()
        if n > 1:
            added.append(f"--xla_force_host_platform_device_count={n}")
    if "xla_cpu_prefer_vector_width" not in flags and _has_avx512():
        added.append("--xla_cpu_prefer_vector_width=512")
    if "xla_backend_extra_options" not in flags:
        added.append(f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={SMALL_LOOP_BYTES}")
    if added:
        if _backends_started():
            raise RuntimeError("ehss_jax.configure_cpu() must run before the first JAX computation: "
                               "JAX's backends exist already and read XLA_FLAGS no more")
        os.environ["XLA_FLAGS"] = " ".join([flags, *added]).strip()
        ADDED[:] = added
    return added


def compilation_cache_dir() -> str | None:
    """Where the ``ehss`` command keeps JAX's persistent compilation cache (None: off).

    ``JAX_COMPILATION_CACHE_DIR``, when set, is the user's choice and JAX reads it itself;
    otherwise ``$XDG_CACHE_HOME/ehss_jax/xla`` (``~/.cache/ehss_jax/xla``).
    ``EHSS_JAX_COMPILATION_CACHE=0`` turns it off.
    """
    if os.environ.get("EHSS_JAX_COMPILATION_CACHE", "1") == "0":
        return None
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "ehss_jax", "xla")


def use_compilation_cache() -> str | None:
    """Turn on JAX's persistent compilation cache at :func:`compilation_cache_dir` (the CLI calls this).

    A rerun of a sweep, table or check then loads its block programs instead of compiling
    them again (about 3 s per controller and device here). Compiled programs of any
    duration are kept: the cache is keyed by the program, so a stale entry is never used.
    """
    path = compilation_cache_dir()
    if path is None:
        return None
    import jax

    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        jax.config.update("jax_compilation_cache_dir", path)
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return path


def enable_x64(on: bool = True) -> None:
    """Switch JAX's 64-bit mode; call before any array is made (float64 runs need it)."""
    import jax

    jax.config.update("jax_enable_x64", on)
