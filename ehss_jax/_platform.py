"""CPU defaults applied when ehss_jax is imported before JAX starts its backends.

Two XLA settings, each measured in ``benchmarks/RESULTS.md``, and each only added when
the user has not set it (in ``XLA_FLAGS``) and ``EHSS_JAX_PLATFORM_DEFAULTS`` is not "0":

* one host device per CPU core (``--xla_force_host_platform_device_count``). XLA splits
  each large loop fusion of one program across the cores, which costs a
  synchronisation per fusion: the plant substep has about 30 of them. Whole blocks
  of rows on separate devices keep every core busy without those waits (the sweep
  engine places blocks round-robin on the local devices): 2.0x on 2 cores (plant loop).
* 512-bit vectors where the CPU has AVX-512 (``--xla_cpu_prefer_vector_width=512``;
  XLA's default is 256): 1.6x on the plant loop, 1.3x on the closed loop.

Once JAX's backends exist these flags are read no more, so importing ehss_jax after
the first JAX computation changes nothing.
"""

from __future__ import annotations

import os


def _has_avx512() -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return " avx512f " in f" {line.split(':', 1)[1].strip()} "
    except OSError:
        pass
    return False


def apply() -> list[str]:
    """Add the defaults to ``XLA_FLAGS``; returns the flags added."""
    if os.environ.get("EHSS_JAX_PLATFORM_DEFAULTS", "1") == "0":
        return []
    flags = os.environ.get("XLA_FLAGS", "")
    added = []
    if "xla_force_host_platform_device_count" not in flags:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        if n > 1:
            added.append(f"--xla_force_host_platform_device_count={n}")
    if "xla_cpu_prefer_vector_width" not in flags and _has_avx512():
        added.append("--xla_cpu_prefer_vector_width=512")
    if added:
        os.environ["XLA_FLAGS"] = " ".join([flags, *added]).strip()
    return added


ADDED = apply()
