"""Sweep specifications (TOML): schema, validation and expansion into a variation table.

A spec names the controllers, scenarios and sensors of a sweep and says, for every
parameter, whether it is fixed, a grid axis or a distribution. Validation happens
entirely before any simulation: a bad spec raises :class:`SpecError` naming the field
and what is allowed (the CLI turns it into exit status 2 and writes nothing).

Rows of the variation table are the cross product

    controllers x scenarios x grid points x samples

in that nesting order; ``sample_id`` numbers the plant variations (grid point, sample),
shared by every controller and scenario, so results can be paired. Nothing about the
table depends on how it is later chunked.

See README.md ("Sweep specifications") for a full example.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..model.controllers import NAMES as CONTROLLER_NAMES
from .gains import parse_gains, read_gains_file
from ..model.params import (FIELDS, GAINS_TYPES, SENSOR_PRESETS, Model, ParamError, Scenario, Setup, check_setup,
                     check_value, flatten, suggest)
from .sampling import DESIGNS, DIST_ARGS, DISTRIBUTIONS, Distribution, grid_values, unit_design
from ..model.scenarios import SCENARIOS

SCHEMA_VERSION = 1

# Groups a spec may set or vary, in column order.
PARAM_GROUPS = ("plant", "friction", "load", "sensors", "scenario", "model.plant", "model.friction")
# Virtual field: friction.Fs = friction.Fc * friction.Fs_ratio (keeps Fs >= Fc by construction).
RATIO_FIELD = "friction.Fs_ratio"

TOP_KEYS = {
    "name": str, "description": str, "seed": int, "precision": str, "duration": float, "settle": float,
    "rate": float, "substeps": int, "chunk_size": int, "block": int, "out": str, "rmse_spec_mm": float, "sensors": str,
    "controllers": list, "scenarios": list, "gains_file": str, "gains": dict, "sampling": dict, "params": dict,
    "maps": list, "tune": dict,
}
SAMPLING_KEYS = {"design": str, "n": int}
GRID_KINDS = ("values", "linspace", "logspace")
MAX_CHUNK = 1 << 20
MAX_ROWS = 1 << 31


class SpecError(ValueError):
    """A sweep specification is invalid; the message names the field and what is allowed."""


@dataclass
class Spec:
    name: str
    text: str
    seed: int = 0
    precision: str = "float32"
    duration: float = 8.0
    settle: float = 1.0
    rate: float = 1000.0
    substeps: int = 10
    chunk_size: int = 4096
    block: int = 2048  # rows computed together in one vector shape (results depend on it at float rounding)
    out: str | None = None
    description: str = ""
    rmse_spec_mm: float = 0.05
    sensors: str = "bench"
    controllers: list = field(default_factory=lambda: list(CONTROLLER_NAMES))
    gains: dict = field(default_factory=dict)  # controller -> gains pytree
    scenarios: list = field(default_factory=list)  # [(id, Scenario)]
    fixed: dict = field(default_factory=dict)  # path -> float
    grids: list = field(default_factory=list)  # [(path, kind, np.ndarray)] of the single grid block
    maps: list = field(default_factory=list)  # [(name, grids)]: several grid blocks, rows = their union
    dists: list = field(default_factory=list)  # [(path, Distribution)]
    design: str = "sobol"
    n_samples: int = 1
    tune: dict | None = None  # the raw [tune] table of a tune spec (validated by ehss_jax.tune)

    # --- sizes ----------------------------------------------------------------
    @property
    def blocks(self) -> list:
        """[(name, grids)]: the grid blocks whose points, united, are the plant grid."""
        return self.maps if self.maps else [("", self.grids)]

    @property
    def block_sizes(self) -> list[int]:
        return [int(np.prod([len(v) for _, _, v in g])) if g else 1 for _, g in self.blocks]

    @property
    def n_grid(self) -> int:
        return sum(self.block_sizes)

    @property
    def n_plants(self) -> int:
        return self.n_grid * self.n_samples

    @property
    def rows_per_controller(self) -> int:
        return len(self.scenarios) * self.n_plants

    @property
    def n_rows(self) -> int:
        return len(self.controllers) * self.rows_per_controller

    def identity(self) -> dict:
        """What determines the dataset's values (not where or in what chunks it is written)."""
        return {
            "schema_version": SCHEMA_VERSION, "name": self.name, "seed": self.seed, "precision": self.precision,
            "duration": self.duration, "settle": self.settle, "rate": self.rate, "substeps": self.substeps,
            "sensors": self.sensors, "controllers": self.controllers, "block": self.block,
            "gains": {c: {k: float(v) for k, v in self.gains[c]._asdict().items()} for c in self.controllers},
            "scenarios": [[sid, {k: float(v) for k, v in sc._asdict().items()}] for sid, sc in self.scenarios],
            "fixed": self.fixed,
            "blocks": [[name, [[p, k, [float(x) for x in v]] for p, k, v in g]] for name, g in self.blocks],
            "dists": [[p, d.kind, d.args] for p, d in self.dists], "design": self.design, "n_samples": self.n_samples,
        }

    @property
    def hash(self) -> str:
        return hashlib.sha256(json.dumps(self.identity(), sort_keys=True).encode()).hexdigest()[:16]

    def config(self):
        """The runs' SimConfig; the Stribeck exponent is compiled in when no row can differ from 2."""
        from ..model.params import FrictionParams, SimConfig

        varied = {p for _, g in self.blocks for p, _, _ in g} | {p for p, _ in self.dists}
        lam = self.fixed.get("friction.lam", FrictionParams().lam)
        exponent = 2.0 if "friction.lam" not in varied and lam == 2.0 else None
        return SimConfig(duration=self.duration, rate=self.rate, substeps=self.substeps, precision=self.precision,
                         stribeck_exponent=exponent)


# --- parsing ---------------------------------------------------------------------


def _type_name(t) -> str:
    return {str: "a string", int: "an integer", float: "a number", list: "a list", dict: "a table"}[t]


def _check_type(where: str, value, t):
    if t is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    elif t is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    else:
        ok = isinstance(value, t)
    if not ok:
        raise SpecError(f"{where}: expected {_type_name(t)}, got {type(value).__name__} {value!r}")
    return float(value) if t is float else value


def _unknown(where: str, key: str, allowed) -> SpecError:
    allowed = sorted(allowed)
    return SpecError(f"{where}: unknown key '{key}'{suggest(key, allowed)}; allowed: {', '.join(allowed)}")


def _range(where, value, lo=None, hi=None, lo_open=False):
    if (lo is not None and (value <= lo if lo_open else value < lo)) or (hi is not None and value > hi):
        lo_t = "-inf" if lo is None else f"{lo:g}"
        hi_t = "inf" if hi is None else f"{hi:g}"
        raise SpecError(f"{where} = {value!r} is out of range: allowed {'(' if lo_open else '['}{lo_t}, {hi_t}]")


def _field_paths() -> dict[str, object]:
    paths = {}
    for g in PARAM_GROUPS:
        for name, spec in FIELDS[g].items():
            paths[f"{g}.{name}"] = spec
    paths[RATIO_FIELD] = None
    return paths


FIELD_PATHS = _field_paths()


def _flatten_params(tree: dict, prefix: str = "params", root: str = "params") -> dict[str, object]:
    """{"plant.m": value-or-table} from the nested [params.*] tables."""
    out = {}
    for key, value in tree.items():
        path = f"{prefix}.{key}"
        rel = path[len(root) + 1:]
        is_leaf = not isinstance(value, dict) or any(k in value for k in ("dist",) + GRID_KINDS)
        if is_leaf:
            if rel not in FIELD_PATHS:
                raise SpecError(f"{path}: unknown parameter '{rel}'{suggest(rel, FIELD_PATHS)}; groups: "
                                f"{', '.join(PARAM_GROUPS)}")
            out[rel] = value
        else:
            group = rel
            if not any(g == group or g.startswith(group + ".") for g in PARAM_GROUPS):
                raise SpecError(f"{path}: unknown parameter group '{group}'{suggest(group, PARAM_GROUPS)}; "
                                f"allowed: {', '.join(PARAM_GROUPS)}")
            out.update(_flatten_params(value, path, root))
    return out


def _check_param_value(path: str, value: float, where: str):
    if path == RATIO_FIELD:
        _range(where, value, 1.0, None)
        return
    try:
        check_value(path, value)
    except ParamError as exc:
        raise SpecError(f"{where}: {exc}") from None


def _parse_param(path: str, value, spec: Spec, grids: list | None = None, where_prefix: str = "params"):
    where = f"{where_prefix}.{path}"
    grids = spec.grids if grids is None else grids
    if not isinstance(value, dict):
        v = _check_type(where, value, float)
        _check_param_value(path, v, where)
        spec.fixed[path] = v
        return
    kinds = [k for k in ("dist",) + GRID_KINDS if k in value]
    if len(kinds) != 1:
        raise SpecError(f"{where}: give exactly one of dist, values, linspace, logspace (got {kinds or 'none'})")
    kind = kinds[0]
    if kind == "dist":
        if where_prefix != "params":
            raise SpecError(f"{where}: a map varies its parameters on a grid; put distributions under [params]")
        dist = _check_type(f"{where}.dist", value["dist"], str)
        if dist not in DISTRIBUTIONS:
            raise SpecError(f"{where}.dist: unknown distribution '{dist}'{suggest(dist, DISTRIBUTIONS)}; "
                            f"allowed: {', '.join(DISTRIBUTIONS)}")
        need = DIST_ARGS[dist]
        for k in value:
            if k != "dist" and k not in need:
                raise _unknown(where, k, ("dist",) + need)
        args = {}
        for k in need:
            if k not in value:
                raise SpecError(f"{where}: distribution '{dist}' needs {', '.join(need)}; '{k}' is missing")
            args[k] = _check_type(f"{where}.{k}", value[k], float)
            if not math.isfinite(args[k]):
                raise SpecError(f"{where}.{k} = {args[k]} must be finite")
        if "low" in args and args["low"] >= args["high"]:
            raise SpecError(f"{where}: low = {args['low']:g} must be below high = {args['high']:g}")
        if dist == "loguniform" and args["low"] <= 0:
            raise SpecError(f"{where}.low = {args['low']:g} is out of range for loguniform: allowed (0, inf)")
        for k in ("std", "sigma", "median"):
            if k in args:
                _range(f"{where}.{k}", args[k], 0.0, None, lo_open=True)
        d = Distribution(dist, args)
        lo, hi = d.support()
        _check_support(path, where, dist, lo, hi)
        spec.dists.append((path, d))
        return
    for k in value:
        if k != kind:
            raise _unknown(where, k, (kind,))
    arg = value[kind]
    if kind == "values":
        if not isinstance(arg, list) or not arg:
            raise SpecError(f"{where}.values: expected a non-empty list of numbers")
        vals = [_check_type(f"{where}.values[{i}]", x, float) for i, x in enumerate(arg)]
    else:
        if not (isinstance(arg, list) and len(arg) == 3):
            raise SpecError(f"{where}.{kind}: expected [start, stop, num]")
        start = _check_type(f"{where}.{kind}[0]", arg[0], float)
        stop = _check_type(f"{where}.{kind}[1]", arg[1], float)
        num = _check_type(f"{where}.{kind}[2]", arg[2], int)
        _range(f"{where}.{kind}[2] (num)", num, 1, 1 << 20)
        if start >= stop:
            raise SpecError(f"{where}.{kind}: start = {start:g} must be below stop = {stop:g}")
        if kind == "logspace" and start <= 0:
            raise SpecError(f"{where}.logspace: start = {start:g} must be > 0 (logspace takes the values, "
                            "not their exponents)")
        vals = [start, stop, num]
    grid = grid_values(kind, vals)
    for x in grid:
        _check_param_value(path, float(x), where)
    grids.append((path, kind, grid))


def _check_support(path, where, dist, lo, hi):
    """A distribution must not be able to produce values outside the field's allowed range."""
    if path == RATIO_FIELD:
        allowed_lo, allowed_hi, lo_open = 1.0, math.inf, False
    else:
        fs = FIELD_PATHS[path]
        allowed_lo, allowed_hi, lo_open = fs.lo, fs.hi, fs.lo_open
    bad_lo = lo < allowed_lo or (lo == allowed_lo and lo_open and dist not in ("lognormal", "loguniform"))
    if bad_lo or hi > allowed_hi:
        rng = f"{'(' if lo_open else '['}{allowed_lo:g}, {allowed_hi:g}]"
        hint = " (use truncnormal with low/high, or lognormal, for a bounded field)" if dist == "normal" else ""
        raise SpecError(f"{where}: a {dist} distribution reaches [{lo:g}, {hi:g}], outside the allowed {rng}{hint}")


def _parse_scenarios(items) -> list:
    if not items:
        raise SpecError("scenarios: expected a non-empty list of scenario ids or tables")
    out, seen = [], set()
    for i, item in enumerate(items):
        where = f"scenarios[{i}]"
        if isinstance(item, str):
            if item not in SCENARIOS:
                raise SpecError(f"{where}: unknown scenario '{item}'{suggest(item, SCENARIOS)}; "
                                f"allowed: {', '.join(SCENARIOS)} or a table {{ id = ..., amp = ..., freq = ... }}")
            sid, sc = item, SCENARIOS[item]
        elif isinstance(item, dict):
            if "id" not in item:
                raise SpecError(f"{where}: a custom scenario needs an 'id'")
            sid = _check_type(f"{where}.id", item["id"], str)
            sc = Scenario()
            for k, v in item.items():
                if k == "id":
                    continue
                if k not in Scenario._fields:
                    raise _unknown(where, k, ("id",) + Scenario._fields)
                v = _check_type(f"{where}.{k}", v, float)
                _check_param_value(f"scenario.{k}", v, f"{where}.{k}")
                sc = sc._replace(**{k: v})
        else:
            raise SpecError(f"{where}: expected a scenario id or a table, got {item!r}")
        if sid in seen:
            raise SpecError(f"{where}: scenario id '{sid}' appears twice")
        seen.add(sid)
        out.append((sid, sc))
    return out


def parse_spec(text: str, source: str = "spec", overrides: dict | None = None, base_dir: Path | None = None) -> Spec:
    """Parse and validate a spec.

    Args:
        text: TOML text.
        source: name for messages.
        overrides: top-level keys to replace after parsing (the CLI's flags), e.g.
            ``{"chunk_size": 1024, "precision": "float64", "out": "DIR"}``.
        base_dir: directory relative paths (gains files) are resolved against.

    Raises:
        SpecError: naming the first offending field and the allowed values.
    """
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{source}: not valid TOML: {exc}") from None
    raw = {**raw, **{k: v for k, v in (overrides or {}).items() if v is not None}}
    for key in raw:
        if key not in TOP_KEYS:
            raise _unknown(source, key, TOP_KEYS)
    values = {k: _check_type(k, v, TOP_KEYS[k]) for k, v in raw.items()}
    if "name" not in values:
        raise SpecError(f"{source}: 'name' is required")
    name = values["name"]
    if not name or any(c in name for c in "/\\") or name.startswith("."):
        raise SpecError(f"name = {name!r}: use a plain name (it becomes results/<name>/)")
    spec = Spec(name=name, text=text)
    for k in ("description", "out", "sensors"):
        if k in values:
            setattr(spec, k, values[k])
    if "seed" in values:
        _range("seed", values["seed"], 0, 2**31 - 1)
        spec.seed = values["seed"]
    if "precision" in values:
        if values["precision"] not in ("float32", "float64"):
            raise SpecError(f"precision = {values['precision']!r}: allowed float32, float64")
        spec.precision = values["precision"]
    for k, lo, hi, open_ in (("duration", 0.0, 3600.0, True), ("settle", 0.0, None, False),
                             ("rate", 0.0, 1e6, True), ("rmse_spec_mm", 0.0, None, True)):
        if k in values:
            _range(k, values[k], lo, hi, lo_open=open_)
            setattr(spec, k, values[k])
    if spec.settle >= spec.duration:
        raise SpecError(f"settle = {spec.settle:g} s must be shorter than duration = {spec.duration:g} s")
    if "substeps" in values:
        _range("substeps", values["substeps"], 1, 1000)
        spec.substeps = values["substeps"]
    if round(spec.duration * spec.rate) < 1:
        raise SpecError("duration * rate gives no control sample")
    if "block" in values:
        _range("block", values["block"], 1, 1 << 16)
        spec.block = values["block"]
    if "chunk_size" in values:
        _range("chunk_size", values["chunk_size"], 1, MAX_CHUNK)
        spec.chunk_size = values["chunk_size"]
    if spec.chunk_size % spec.block:
        raise SpecError(f"chunk_size = {spec.chunk_size} does not fit block = {spec.block}: "
                        f"use a multiple of {spec.block}")
    if spec.sensors not in SENSOR_PRESETS:
        raise SpecError(f"sensors = {spec.sensors!r}: unknown preset{suggest(spec.sensors, SENSOR_PRESETS)}; "
                        f"allowed: {', '.join(SENSOR_PRESETS)} (vary single fields under [params.sensors])")

    # controllers and their gains
    if "controllers" in values:
        ctrls = values["controllers"]
        if not ctrls:
            raise SpecError("controllers: expected a non-empty list")
        for i, c in enumerate(ctrls):
            if c not in CONTROLLER_NAMES:
                raise SpecError(f"controllers[{i}]: unknown controller {c!r}{suggest(str(c), CONTROLLER_NAMES)}; "
                                f"allowed: {', '.join(CONTROLLER_NAMES)}")
        if len(set(ctrls)) != len(ctrls):
            raise SpecError("controllers: a controller is listed twice")
        spec.controllers = list(ctrls)
    from .gains import default_gains

    gains = {c: GAINS_TYPES[c]()._replace(**default_gains().get(c, {})) for c in CONTROLLER_NAMES}
    try:
        if "gains_file" in values:
            path = Path(values["gains_file"])
            if base_dir is not None and not path.is_absolute() and not path.exists():
                path = base_dir / path
            for c, f in read_gains_file(path).items():
                gains[c] = gains[c]._replace(**f)
        if "gains" in values:
            for c, f in parse_gains(values["gains"], source="gains").items():
                gains[c] = gains[c]._replace(**f)
    except ParamError as exc:
        raise SpecError(str(exc)) from None
    spec.gains = {c: gains[c] for c in spec.controllers}

    spec.scenarios = _parse_scenarios(values.get("scenarios", ["s30_025"]))

    sampling = values.get("sampling", {})
    for k, v in sampling.items():
        if k not in SAMPLING_KEYS:
            raise _unknown("sampling", k, SAMPLING_KEYS)
        _check_type(f"sampling.{k}", v, SAMPLING_KEYS[k])
    spec.design = sampling.get("design", "sobol")
    if spec.design not in DESIGNS:
        raise SpecError(f"sampling.design = {spec.design!r}: unknown design{suggest(spec.design, DESIGNS)}; "
                        f"allowed: {', '.join(DESIGNS)}")

    params = _flatten_params(values.get("params", {}))
    for path, value in params.items():
        _parse_param(path, value, spec)
    if "friction.Fs" in params and RATIO_FIELD in params:
        raise SpecError("params.friction: give friction.Fs or friction.Fs_ratio, not both")
    if "maps" in values:
        _parse_maps(values["maps"], spec, params)
    spec.tune = values.get("tune")
    if spec.dists:
        if "n" not in sampling:
            raise SpecError("sampling.n: required when a parameter has a distribution")
        _range("sampling.n", sampling["n"], 1, MAX_ROWS)
        # a Saltelli design takes n base points and evaluates n * (d + 2) plants
        spec.n_samples = sampling["n"] * (len(spec.dists) + 2 if spec.design == "saltelli" else 1)
    elif "n" in sampling:
        raise SpecError("sampling.n: no parameter has a distribution, so there is nothing to sample")
    if spec.n_rows > MAX_ROWS:
        raise SpecError(f"the sweep has {spec.n_rows} rows; at most {MAX_ROWS} are supported")
    _check_cross_fields(spec)
    return spec


def _parse_maps(items, spec: Spec, params: dict) -> None:
    if spec.grids:
        raise SpecError(f"params.{spec.grids[0][0]}: with [[maps]], grid axes belong inside the maps "
                        "(the rows are the union of the maps' grids)")
    if not items:
        raise SpecError("maps: expected at least one [[maps]] table")
    names = set()
    for i, m in enumerate(items):
        where = f"maps[{i}]"
        if not isinstance(m, dict):
            raise SpecError(f"{where}: expected a table with 'name' and 'params'")
        for k in m:
            if k not in ("name", "params"):
                raise _unknown(where, k, ("name", "params"))
        name = _check_type(f"{where}.name", m.get("name", f"map{i}"), str)
        if name in names:
            raise SpecError(f"{where}.name: map '{name}' appears twice")
        names.add(name)
        grids: list = []
        mparams = _flatten_params(_check_type(f"{where}.params", m.get("params", {}), dict),
                                  f"{where}.params", f"{where}.params")
        for path, value in mparams.items():
            if not isinstance(value, dict):
                raise SpecError(f"{where}.params.{path}: a map's parameters are grid axes "
                                "(values, linspace or logspace); fix constants under [params]")
            if path in params:
                raise SpecError(f"{where}.params.{path}: also set under [params]; set it in one place")
            _parse_param(path, value, spec, grids, f"{where}.params")
        if not grids:
            raise SpecError(f"{where}: a map needs at least one grid axis")
        spec.maps.append((name, grids))


def load_spec(path, overrides: dict | None = None) -> Spec:
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise SpecError(f"spec file '{path}' does not exist") from None
    return parse_spec(text, source=str(path), overrides=overrides, base_dir=path.parent)


# --- the variation table ------------------------------------------------------------


def base_setup(spec: Spec) -> Setup:
    return Setup(sensors=SENSOR_PRESETS[spec.sensors])


def column_names(spec: Spec) -> list[str]:
    """Parameter columns, in a fixed order: every field of every group, then the gains."""
    cols = [p for p in FIELD_PATHS if p != RATIO_FIELD]
    if any(p == RATIO_FIELD for p, _ in spec.dists) or RATIO_FIELD in spec.fixed or \
            any(p == RATIO_FIELD for _, g in spec.blocks for p, _, _ in g):
        cols.append(RATIO_FIELD)
    for c in spec.controllers:
        cols += [f"{c}.{k}" for k in GAINS_TYPES[c]._fields]
    return cols


def shared_columns(spec: Spec) -> set[str]:
    """Parameter columns that hold one value on every row of any one controller.

    Decided from the spec's structure (never from the values of a chunk), so a row is
    computed by the same program however the rows are chunked: the sweep passes these
    as one shared runtime scalar per block instead of a column per row.
    """
    varied = {p for _, g in spec.blocks for p, _, _ in g} | {p for p, _ in spec.dists}
    if RATIO_FIELD in varied:
        varied.add("friction.Fs")
    for k in Scenario._fields:
        if len({float(getattr(sc, k)) for _, sc in spec.scenarios}) > 1:
            varied.add(f"scenario.{k}")
    return {c for c in column_names(spec) if c not in varied and c != RATIO_FIELD}


def plant_samples(spec: Spec) -> np.ndarray:
    """(n_samples, n_dists) values of the distributed parameters (host, once per spec)."""
    u = unit_design(spec.design, spec.n_samples, len(spec.dists), spec.seed)
    return np.stack([d.ppf(u[:, j]) for j, (_, d) in enumerate(spec.dists)], axis=1) if spec.dists \
        else np.zeros((spec.n_samples, 0))


def rows(spec: Spec, start: int, stop: int, samples: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Columns of rows [start, stop) of the variation table (ids and every parameter value).

    Args:
        samples: the output of :func:`plant_samples` (computed if None).
    """
    samples = plant_samples(spec) if samples is None else samples
    r = np.arange(start, stop, dtype=np.int64)
    n_scen = len(spec.scenarios)
    ci, si, gi, ki = np.unravel_index(r, (len(spec.controllers), n_scen, spec.n_grid, spec.n_samples))
    n = len(r)
    base = flatten(base_setup(spec))
    cols: dict[str, np.ndarray] = {}
    for p in FIELD_PATHS:
        if p != RATIO_FIELD:
            cols[p] = np.full(n, float(base[p]))
    for k in Scenario._fields:  # the listed scenarios first, then any [params.scenario]
        vals = np.array([float(getattr(sc, k)) for _, sc in spec.scenarios])
        cols[f"scenario.{k}"] = vals[si]
    cols["scenario.settle"] = np.full(n, spec.settle)
    for p, v in spec.fixed.items():
        cols[p] = np.full(n, v)
    starts = np.cumsum([0] + spec.block_sizes)
    bi = np.searchsorted(starts, gi, side="right") - 1
    for b, (_, grids) in enumerate(spec.blocks):
        sel = bi == b
        if not grids or not sel.any():
            continue
        local = np.unravel_index(gi[sel] - starts[b], [len(v) for _, _, v in grids])
        for (p, _, vals), ix in zip(grids, local):
            cols[p] = cols[p].copy() if p in cols else np.full(n, np.nan)
            cols[p][sel] = vals[ix]
    for j, (p, _) in enumerate(spec.dists):
        cols[p] = samples[ki, j]
    if RATIO_FIELD in cols:  # rows of a map that does not vary the ratio keep their Fs
        ratio = cols[RATIO_FIELD]
        cols["friction.Fs"] = np.where(np.isnan(ratio), cols["friction.Fs"], cols["friction.Fc"] * ratio)
    for c in spec.controllers:
        for k, v in spec.gains[c]._asdict().items():
            cols[f"{c}.{k}"] = np.where(ci == spec.controllers.index(c), float(v), np.nan)
    ids = {
        "variation_id": r,
        "sample_id": gi * spec.n_samples + ki,
        "scenario_index": si.astype(np.int64),
        "controller": np.array(spec.controllers, dtype=object)[ci],
        "scenario": np.array([sid for sid, _ in spec.scenarios], dtype=object)[si],
    }
    if spec.maps:
        ids["map"] = np.array([name for name, _ in spec.maps], dtype=object)[bi]
    return {**ids, **{p: cols[p] for p in column_names(spec)}}


def setup_from_columns(cols: dict[str, np.ndarray], controller: str) -> Setup:
    """Batched :class:`Setup` (one leading axis) from the columns of :func:`rows`."""
    def group(tp, prefix):
        return tp(**{k: cols[f"{prefix}.{k}"] for k in tp._fields})

    from ..model.params import FrictionParams, LoadParams, PlantParams, SensorParams

    setup = Setup(
        plant=group(PlantParams, "plant"), friction=group(FrictionParams, "friction"), load=group(LoadParams, "load"),
        sensors=group(SensorParams, "sensors"), scenario=group(Scenario, "scenario"),
        model=Model(group(PlantParams, "model.plant"), group(FrictionParams, "model.friction")),
    )
    return setup._replace(**{controller: group(GAINS_TYPES[controller], controller)})


def _check_cross_fields(spec: Spec) -> None:
    """Constraints between fields (Fs >= Fc, Pr < Ps, stroke vs volumes), over every plant variation."""
    n = spec.n_plants
    step = 1 << 16
    samples = plant_samples(spec)
    for start in range(0, min(n, MAX_ROWS), step):  # rows of the first controller and scenario = all plants
        stop = min(n, start + step)
        cols = rows(spec, start, stop, samples)
        setup = setup_from_columns(cols, spec.controllers[0])
        try:
            check_setup(setup)
        except ParamError as exc:
            hint = " (vary friction.Fs_ratio instead of friction.Fs to keep Fs >= Fc)" if "Fs" in str(exc) else ""
            raise SpecError(f"params: some variations are not physical: {exc}{hint}") from None
