"""The one declarative validator: every setting a sweep spec, a ``[tune]`` table or the CLI takes.

Each setting is a :class:`Key` (type, allowed range or choices, unit, what it means), held in
the tables :data:`SPEC`, :data:`SAMPLING` and :data:`TUNE`. :func:`check` validates one
value against its key and :func:`check_table` a whole table (unknown keys get a
did-you-mean hint); both raise :class:`SpecError` naming the field and what is allowed.
The spec parser, the tuner and the CLI's flags all go through here, so a setting has one
range wherever it is given.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

from ..model.params import FIELDS, ParamError, suggest

MAX_CHUNK = 1 << 20
MAX_ROWS = 1 << 31


class SpecError(ValueError):
    """A sweep specification is invalid; the message names the field and what is allowed."""


class Key(NamedTuple):
    """One setting: its type, allowed values and meaning."""

    type: type
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False  # True: value must be > lo
    choices: tuple | None = None
    doc: str = ""


_TYPE_NAMES = {str: "a string", int: "an integer", float: "a number", list: "a list", dict: "a table", bool: "true or false"}


def allowed(key: Key) -> str:
    """The allowed values of ``key`` in words, e.g. ``(0, 3600]`` or ``float32, float64``."""
    if key.choices is not None:
        return ", ".join(map(str, key.choices))
    lo = "-inf" if key.lo is None else f"{key.lo:g}"
    hi = "inf" if key.hi is None else f"{key.hi:g}"
    return f"{'(' if key.lo_open else '['}{lo}, {hi}{')' if key.hi is None else ']'}"


def check(where: str, value, key: Key):
    """``value`` converted to the key's type, or :class:`SpecError` naming ``where`` and what is allowed."""
    t = key.type
    if t is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    elif t is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    else:
        ok = isinstance(value, t)
    if not ok:
        raise SpecError(f"{where}: expected {_TYPE_NAMES[t]}, got {type(value).__name__} {value!r}")
    if t is float:
        value = float(value)
        if not math.isfinite(value):
            raise SpecError(f"{where} = {value!r} must be finite: allowed {allowed(key)}")
    if key.choices is not None and value not in key.choices:
        raise SpecError(f"{where} = {value!r}{suggest(str(value), map(str, key.choices))}; allowed: {allowed(key)}")
    if t in (int, float):
        lo_bad = key.lo is not None and (value <= key.lo if key.lo_open else value < key.lo)
        if lo_bad or (key.hi is not None and value > key.hi):
            raise SpecError(f"{where} = {value!r} is out of range: allowed {allowed(key)}")
    return value


def unknown(where: str, name: str, names) -> SpecError:
    names = sorted(names)
    return SpecError(f"{where}: unknown key '{name}'{suggest(name, names)}; allowed: {', '.join(names)}")


def check_table(where: str, table: dict, schema: dict[str, Key]) -> dict[str, Any]:
    """Every entry of ``table`` checked against ``schema`` (unknown keys refused)."""
    out = {}
    for k, v in table.items():
        if k not in schema:
            raise unknown(where, k, schema)
        out[k] = check(f"{where}.{k}" if where else k, v, schema[k])
    return out


def check_flag(flag: str, value, key: Key):
    """A CLI flag's value against the same key a spec uses (ParamError, so the CLI exits 2 naming the flag)."""
    try:
        return check(flag, value, key)
    except SpecError as exc:
        raise ParamError(str(exc)) from None


PRECISIONS = ("float32", "float64")

# Top level of a sweep spec (the tables inside [params], [[maps]] and scenarios have their own
# structure; their numbers are checked against ehss_jax.model.params.FIELDS).
SPEC: dict[str, Key] = {
    "name": Key(str, doc="dataset name; results/<name>/ unless out is given"),
    "description": Key(str),
    "seed": Key(int, 0, 2**31 - 1, doc="noise and sampling seed"),
    "precision": Key(str, choices=PRECISIONS),
    "duration": Key(float, 0.0, 3600.0, lo_open=True, doc="simulated time [s]"),
    "settle": Key(float, 0.0, doc="metrics ignore samples before this time [s]"),
    "rate": Key(float, 0.0, 1e6, lo_open=True, doc="controller sample rate [Hz]"),
    "substeps": Key(int, 1, 1000, doc='plant substeps per sample, or "auto" (the default): each controller\'s '
                    "fewest that meet tolerance_um (ehss_jax.experiments.accuracy); or a table of counts by "
                    "controller, e.g. { pid = 2, bsc = 6 }"),
    "tolerance_um": Key(float, 0.0, 1e4, lo_open=True,
                        doc="substeps = \"auto\": largest position deviation from 8x the substeps [um]"),
    "substeps_max": Key(int, 1, 1000, doc="substeps = \"auto\": the largest count the check tries"),
    "holdout_rows": Key(int, 0, 4096, doc="substeps = \"auto\": design rows per controller, not among the probes, "
                        "on which the check tests the count it chose (0: none)"),
    "holdout_share": Key(float, 0.0, 1.0, doc="substeps = \"auto\": the largest share of the held-out rows "
                         "(its 95 % upper bound) allowed beyond tolerance_um; unset: the share is reported only"),
    "conditioning": Key(bool, doc="also run every row at one substep more: rmse_spread_mm and ill_conditioned "
                                  "columns (the sweep costs about twice as much)"),
    "record_every": Key(int, 0, doc="record a trajectory point every this many samples (0: none)"),
    "chunk_size": Key(int, 1, MAX_CHUNK, doc="rows per chunk (one part file)"),
    "block": Key(int, 1, 1 << 16, doc="rows computed together in one vector shape"),
    "out": Key(str, doc="dataset directory"),
    "rmse_spec_mm": Key(float, 0.0, lo_open=True, doc="RMSE threshold of the yield [mm]"),
    "sensors": Key(str, doc="sensor preset"),
    "controllers": Key(list), "scenarios": Key(list), "gains_file": Key(str), "gains": Key(dict),
    "sampling": Key(dict), "params": Key(dict), "maps": Key(list), "tune": Key(dict),
}

SAMPLING: dict[str, Key] = {
    "design": Key(str, doc="sampling design"),
    "n": Key(int, 1, MAX_ROWS, doc="plant samples (base points for saltelli)"),
}

LOSSES = ("mse", "rmse", "cvar")
OPTIMIZERS = ("adam", "sgd")
SCHEDULES = ("constant", "cosine", "exponential")
MODES = ("forward", "reverse")
METHODS = ("gradient", "adam", "nelder-mead", "cmaes", "random", "none")  # optimisers.METHODS

TUNE: dict[str, Key] = {
    "gains": Key(list, doc="the gains to tune"), "init": Key(dict), "bounds": Key(dict),
    "loss": Key(str, choices=LOSSES), "alpha": Key(float, 0.0, 0.99, doc="CVaR level"),
    "effort_weight": Key(float, 0.0), "saturation_weight": Key(float, 0.0),
    "diverge_penalty_mm": Key(float, 0.0, lo_open=True), "optimizer": Key(str, choices=OPTIMIZERS),
    "chatter_weight": Key(float, 0.0, 1e3, doc="mm added to a run's error per V of its chatter, "
                          "umax tanh(du_rms / umax)"),
    "learning_rate": Key(float, 0.0, 10.0, lo_open=True), "schedule": Key(str, choices=SCHEDULES),
    "steps": Key(int, 1, 100000), "clip": Key(float, 0.0, lo_open=True), "validation_n": Key(int, 1, 1 << 20),
    "mode": Key(str, choices=MODES),
    "checkpoint_every": Key(int, 0, 1 << 30),
    "method": Key(str, choices=METHODS, doc="tuning method"),
    "budget_s": Key(float, 0.0, 1e6, lo_open=True, doc="wall-time budget after compilation [s]"),
    "max_evals": Key(float, 1.0, 1e9, doc="training-batch evaluations (a gradient counts its forward passes)"),
    "corners": Key(bool, doc="train on the box's directed corners too"),
    "validation_corners": Key(bool, doc="validate on the box's directed corners too"),
    "starts": Key(list, doc="gains files or shipped sets whose gains are candidate starts, or tables "
                            "{ gains = FILE-or-set, from = CONTROLLER } (w/FC: from = \"bsc\", through the nesting)"),
    "plants": Key(list, doc="ehss worst output directories whose found plants train too (on every scenario)"),
    "window_s": Key(float, 0.0, 1e4, lo_open=True, doc="shortest sensitivity window of method gradient [s]"),
    "sign_step": Key(float, 0.0, 2.0, doc="method gradient: the gradient's-sign step per gain tried when the "
                     "quasi-Newton step fails [log units]; 0: off"),
    "expand": Key(bool, doc="method gradient: a step whose trial at 1x or longer lowers the loss is doubled "
                  "while each doubling lowers it further (up to 2 log units)"),
    "batch_trials": Key(bool, doc="methods gradient and cmaes: the line search's first trials (1, 2 and 4 times "
                        "the step), or CMA-ES's population, in batched forward passes, each point charged one evaluation"),
    "stability": Key(bool, doc="method gradient: an unstable run's gradient is its linearised loop's stabilising direction"),
    "unstable_efolds": Key(float, 0.0, 1e3, lo_open=True, doc="method gradient with stability: a run counts as "
                           "unstable (and takes its stabilising direction) where its linearised loop grows by more "
                           "than this many e-folds over the run (growth rate x duration)"),
    "quantiser": Key(str, choices=("straight-through", "noise"), doc="method gradient: differentiate the position "
                     "quantiser straight through, or its additive-noise model (variance q^2/12)"),
    "log_sensitivity_cap": Key(float, 0.0, 1e6, doc="method gradient: each run's derivative at most this many times "
                               "its loss contribution per log unit of gains; 0: off"),
    "pathwise_fallback": Key(bool, doc="method gradient with stability: where the stability-informed gradient's steps "
                             "fail, the plain pathwise gradient is tried (and kept while it gives steps)"),
}

# CLI-only settings, with the same kind of key
CLI: dict[str, Key] = {
    "record_every": Key(int, 1, doc="trajectory decimation of ehss simulate"),
    "n": Key(int, 2, doc="candidates per round of ehss search-gains"),
    "num_processes": Key(int, 1), "chunk_size": SPEC["chunk_size"],
    "starts": Key(int, 1, 4096, doc="climbs of ehss worst per controller"),
    "steps": Key(int, 0, 1000, doc="ascent steps of each climb of ehss worst"),
    "window_s": Key(float, 0.0, 1e4, lo_open=True, doc="sensitivity window of ehss worst's gradients [s]"),
    "log_duration": Key(float, 1.0, 600.0, doc="length of an ehss synth-log log [s]"),
    "log_rate": Key(float, 100.0, 1e5, doc="sample rate of an ehss synth-log log [Hz]"),
    "log_substeps": Key(int, 1, 64, doc="truth plant substeps per sample of ehss synth-log"),
}


# Groups a spec may set or vary, in column order.
PARAM_GROUPS = ("plant", "friction", "load", "sensors", "scenario", "model.plant", "model.friction")
# Virtual field: friction.Fs = friction.Fc * friction.Fs_ratio (keeps Fs >= Fc by construction).
RATIO_FIELD = "friction.Fs_ratio"


def _field_paths() -> dict[str, object]:
    paths = {f"{g}.{name}": fs for g in PARAM_GROUPS for name, fs in FIELDS[g].items()}
    paths[RATIO_FIELD] = None
    return paths


# every parameter path a spec's [params] may name, with its allowed range (params.FIELDS)
FIELD_PATHS = _field_paths()
