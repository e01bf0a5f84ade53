"""The package's shape: importing it changes no global state, and imports run one way.

Layers, bottom to top: ``model`` < ``simulate`` (and ``stability``, its linearisation) < ``experiments`` < ``report`` < ``cli``
(the package ``__init__`` re-exports and sits above all of them). A module may import
from its own layer or any layer below it, never above.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "ehss_jax"
LAYERS = {"model": 0, "simulate": 1, "stability": 1, "experiments": 2, "report": 3, "cli": 4}
# shared leaves every layer may read
LEAVES = {"_version", "_platform", "_retarget", "_ahead", "data"}


def _layer(parts: list[str]) -> int | None:
    head = parts[0] if parts else None
    if head in LEAVES:
        return -1
    return LAYERS.get(head)


def _imports(path: Path):
    """(target parts relative to ehss_jax) of every import in a module, relative ones resolved."""
    rel = path.relative_to(PKG).with_suffix("").parts
    pkg = list(rel[:-1]) if rel[-1] != "__init__" else list(rel[:-1])
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[: len(pkg) - (node.level - 1)] if node.level > 1 else pkg
                mod = base + (node.module.split(".") if node.module else [])
                if node.module is None:  # from . import x
                    for a in node.names:
                        yield mod + [a.name], node.lineno
                else:
                    yield mod, node.lineno
            elif node.module and node.module.startswith("ehss_jax"):
                yield node.module.split(".")[1:], node.lineno
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("ehss_jax"):
                    yield a.name.split(".")[1:], node.lineno


def test_imports_run_only_downwards():
    bad = []
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG).with_suffix("").parts
        if rel == ("__init__",):
            continue  # the public surface re-exports from every layer
        own = _layer(list(rel))
        assert own is not None, f"{path}: not in a known layer"
        for target, line in _imports(path):
            t = _layer(target)
            if target == [] or t is None:
                bad.append(f"{path.relative_to(PKG)}:{line} imports the package's public surface")
            elif t > own:
                bad.append(f"{path.relative_to(PKG)}:{line} imports {'.'.join(target)} (a layer above)")
    assert not bad, "\n".join(bad)


def test_model_knows_no_gains_files():
    for path in (PKG / "model").rglob("*.py"):
        for target, line in _imports(path):
            assert target[:1] != ["experiments"], f"{path}:{line}"


def _fresh_interpreter(code: str):
    """The JSON last printed by ``code`` in a new Python without XLA_FLAGS or the opt-out set."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "EHSS_JAX_PLATFORM_DEFAULTS")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_importing_the_package_changes_no_global_state():
    """XLA_FLAGS and the device count are untouched by ``import ehss_jax`` (fresh interpreter)."""
    code = ("import os, json; before = os.environ.get('XLA_FLAGS'); import ehss_jax, ehss_jax.cli, "
            "ehss_jax.report, ehss_jax.experiments.sweep, ehss_jax.experiments.tune; import jax; "
            "print(json.dumps([before, os.environ.get('XLA_FLAGS'), jax.device_count(), "
            "jax.config.read('jax_enable_x64')]))")
    before, after, n_dev, x64 = _fresh_interpreter(code)
    assert before is None and after is None
    assert n_dev == 1 and x64 is False


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="one core: there is no device count to add")
def test_configure_cpu_is_the_documented_opt_in():
    code = ("import os, json, ehss_jax; added = ehss_jax.configure_cpu(); import jax, jax.numpy as jnp; "
            "jnp.zeros(1).block_until_ready(); late = None\n"
            "try:\n    os.environ.pop('XLA_FLAGS'); ehss_jax.configure_cpu()\nexcept RuntimeError as e:\n"
            "    late = str(e)\nprint(json.dumps([added, jax.device_count(), late]))")
    added, n_dev, late = _fresh_interpreter(code)
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert f"--xla_force_host_platform_device_count={n}" in added and n_dev == n
    assert late and "before the first JAX computation" in late  # too late is an error, not a silent no-op


def test_configure_cpu_compiles_a_closed_loop_as_one_function():
    """The small-loop option reaches XLA: a closed loop's time loop is hoisted into one call.

    XLA ignores a backend option it does not know, so a renamed option would only show as a
    slower tuning run; the compiled program's text says whether the hoisting happened. Every
    loop of the closed loop (time, substeps, RK stages) becomes a call with the option; without
    it only the stage loop is small enough for XLA's default of 1 KiB.
    """
    code = ("import json, ehss_jax; added = ehss_jax.configure_cpu(); import jax, jax.numpy as jnp\n"
            "from ehss_jax.simulate import simulate\n"
            "s = ehss_jax.paper(); cfg = ehss_jax.SimConfig(duration=0.05, precision='float32')\n"
            "f = jax.jit(lambda g: simulate('pid', g, s.params, s.scenario, jax.random.PRNGKey(0), cfg).metrics.rmse_mm)\n"
            "txt = f.lower(s.gains('pid')).compile().as_text()\n"
            "print(json.dumps([added, txt.count('xla_cpu_small_call'), txt.count(' while(')]))")
    added, hoisted, loops = _fresh_interpreter(code)
    assert any("xla_cpu_small_while_loop_byte_threshold" in a for a in added)
    assert loops == 3 and hoisted == loops
    # and without it (XLA's default threshold of 1 KiB), the time and substep loops are not hoisted
    plain = code.replace("added = ehss_jax.configure_cpu()", "added = []")
    _, hoisted, loops = _fresh_interpreter(plain)
    assert loops == 3 and hoisted == 1
