"""Test-wide set-up.

* One JAX persistent compilation cache for the whole session, in a fresh temporary folder
  (never a user's or a previous run's): pytest-xdist workers and the ``ehss`` subprocesses
  the tests start inherit it, so a program that several processes compile is compiled once.
  Set before JAX is imported, because JAX reads these variables then.
* The CLI's CPU flags (so in-process runs see the devices ``ehss`` sees), then 64-bit mode on
  before any array is made (float32 runs cast explicitly).
"""

import os
import tempfile

_OWN_CACHE = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:  # the xdist controller makes it; workers inherit it
    _OWN_CACHE = os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="ehss-jax-test-cache-")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import ehss_jax  # noqa: E402

ehss_jax.configure_cpu()
ehss_jax.enable_x64()


def pytest_sessionfinish(session, exitstatus):
    """The process that made the cache folder removes it (workers never made one)."""
    if _OWN_CACHE is not None:
        import shutil

        shutil.rmtree(_OWN_CACHE, ignore_errors=True)
