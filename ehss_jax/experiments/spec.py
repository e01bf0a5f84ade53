"""Sweep specifications: TOML text parsed and validated into a :class:`Spec`.

The settings' types and ranges are :mod:`.schema`'s; the rows a spec expands into are
:mod:`.variations`'. A spec names the controllers, scenarios and sensors of a sweep and says, for every
parameter, whether it is fixed, a grid axis or a distribution. Validation happens
entirely before any simulation: a bad spec raises :class:`SpecError` naming the field
and what is allowed (the CLI turns it into exit status 2 and writes nothing).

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
from .gains import GAIN_SETS, parse_gains, read_gains_file
from ..model.params import GAINS_TYPES, SENSOR_PRESETS, ParamError, Scenario, check_setup, check_value, suggest
from . import schema
from .schema import FIELD_PATHS, MAX_ROWS, PARAM_GROUPS, RATIO_FIELD, Key, SpecError, check, check_table, unknown
from .variations import plant_samples, rows, setup_from_columns
from .sampling import DESIGNS, DIST_ARGS, DISTRIBUTIONS, Distribution, grid_values
from ..model.scenarios import SCENARIOS

SCHEMA_VERSION = 4  # 2: theta bound metrics, record_every and _trajectories/; 3: substeps "auto", runtime substep count, conditioning; 4: du_rms
GRID_KINDS = ("values", "linspace", "logspace")


@dataclass
class Spec:
    name: str
    text: str
    seed: int = 0
    precision: str = "float32"
    duration: float = 8.0
    settle: float = 1.0
    rate: float = 1000.0
    # "auto": chosen by the accuracy check (ehss_jax.experiments.accuracy), as every shipped spec says;
    # a spec that says nothing keeps the count it always had
    substeps: int | str = 10
    tolerance_um: float = 1.0  # the accuracy check's bound on the position deviation [um]
    substeps_max: int | None = None  # the accuracy check tries no count above this
    holdout_rows: int = 128  # held-out design rows per controller on which the check tests its count
    holdout_share: float | None = None  # the largest share of them beyond the tolerance (None: reported only)
    conditioning: bool = False  # also run every row at one substep more and flag ill-conditioned rows
    # the count the rows run at once resolved (not part of the identity): one for every controller,
    # or {controller: count} (the accuracy check chooses each controller's own)
    substeps_run: int | dict | None = None
    record_every: int = 0  # record a trajectory point every this many samples (0: none)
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
            **({"tolerance_um": self.tolerance_um, "substeps_max": self.substeps_max}
               if self.substeps == "auto" else {}),
            # only where set: they can change the count only with holdout_share, and the
            # datasets written before them keep their identity
            **({"holdout_rows": self.holdout_rows, "holdout_share": self.holdout_share}
               if self.substeps == "auto" and self.holdout_share is not None else {}),
            "record_every": self.record_every, **({"conditioning": True} if self.conditioning else {}),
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

    @property
    def n_steps(self) -> int:
        """Control samples per run."""
        return int(round(self.duration * self.rate))

    def _counts(self):
        n = self.substeps_run if self.substeps_run is not None else self.substeps
        if n == "auto":
            raise RuntimeError("substeps = 'auto' is not resolved yet: run the accuracy check first "
                               "(ehss_jax.experiments.accuracy.choose_substeps, then accuracy.resolved)")
        return n

    @property
    def run_substeps(self) -> int:
        """The substep count the rows run at: the explicit one, or the accuracy check's choice.

        Where the controllers run at counts of their own, the largest of them
        (:meth:`substeps_for` gives each controller's)."""
        n = self._counts()
        return max(int(n[c]) for c in self.controllers) if isinstance(n, dict) else int(n)

    def substeps_for(self, controller: str) -> int:
        """The substep count ``controller``'s rows run at."""
        n = self._counts()
        return int(n[controller]) if isinstance(n, dict) else int(n)

    @property
    def substeps_by_controller(self) -> dict:
        return {c: self.substeps_for(c) for c in self.controllers}

    @property
    def _varied(self) -> set:
        """Parameter paths some row of the spec varies (grid axes and distributions)."""
        return {p for _, g in self.blocks for p, _, _ in g} | {p for p, _ in self.dists}

    def config(self, controller: str | None = None):
        """The runs' SimConfig (``controller``'s substep count; without one, :attr:`run_substeps`);
        the Stribeck exponent is compiled in when no row can differ from 2."""
        from ..model.params import FrictionParams, SimConfig

        varied = self._varied
        lam = self.fixed.get("friction.lam", FrictionParams().lam)
        exponent = 2.0 if "friction.lam" not in varied and lam == 2.0 else None
        n = self.run_substeps if controller is None else self.substeps_for(controller)
        return SimConfig(duration=self.duration, rate=self.rate, substeps=n, precision=self.precision,
                         record_every=self.record_every, stribeck_exponent=exponent)

    @property
    def noiseless(self) -> tuple:
        """The noise channels (``ehss_jax.simulate.NOISE_SCALES``) that the spec fixes at zero for
        every row: scale not varied, and zero in the sensor preset or ``[params]``.

        Decided from the spec's structure, never from a chunk's values, so that every row runs
        the same program whatever the chunking (:func:`ehss_jax.experiments.variations.shared_columns`).
        """
        from ..simulate import NOISE_SCALES
        from ..model.params import flatten
        from .variations import base_setup

        varied = self._varied
        base = flatten(base_setup(self))
        return tuple(ch for ch, p in NOISE_SCALES.items()
                     if p not in varied and float(self.fixed.get(p, base[p])) == 0.0)

    def sweep_config(self, controller: str | None = None):
        """:meth:`config` with the :attr:`noiseless` channels compiled out: the program of the
        rows the spec itself defines (sweep, table). Not for tune or worst, whose batches can
        hold plants from outside the spec's structure (``tune.plants``) or a quantiser's noise model."""
        return self.config(controller)._replace(noiseless=self.noiseless)


def substeps_text(rec: dict) -> str:
    """A record's substep count (``substeps``), or each controller's where they differ
    (``substeps_by_controller``: "pid 2, bsc 6")."""
    by = rec.get("substeps_by_controller") or {}
    return ", ".join(f"{c} {n}" for c, n in by.items()) if len(set(by.values())) > 1 else str(rec.get("substeps"))


def needed_text(tol: float, needed, basis) -> str:
    """An accuracy record's estimate of the count that would meet the tolerance ``tol`` [um], in words:
    ``needed`` (``substeps_needed_estimate[c]``) and ``basis`` (``substeps_needed_basis[c]``; absent
    from records before session 33, whose estimate came from the order over one doubling)."""
    if basis is None:
        return (f"{tol:g} um would take about {needed} substeps by their convergence over one doubling"
                if needed is not None else "no count found (order below 0.5 over one doubling)")
    if "measured" in basis:
        return f"{tol:g} um takes {needed} substeps (measured against the deep references)"
    ka, kb = basis["counts"]
    stalled, n = basis.get("not_converging", 0), basis.get("probes", 0)
    not_conv = f"order below {basis['min_order']:g} from {ka} to {kb} substeps"
    if needed is None:
        return f"no count found: none of them converges ({not_conv})"
    return (f"{tol:g} um would take about {needed} substeps by their convergence from {ka} to {kb}"
            + (f", for {n - stalled} of them; {stalled} {'does' if stalled == 1 else 'do'} not converge ({not_conv})"
               if stalled else ""))


# --- parsing ---------------------------------------------------------------------


# thin forms of the schema's check for the structured tables ([params], [[maps]], scenarios)
def _check_type(where: str, value, t):
    return check(where, value, Key(t))


def _range(where, value, lo=None, hi=None, lo_open=False):
    check(where, value, Key(int if isinstance(value, int) and not isinstance(value, bool) else float, lo, hi, lo_open))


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
                raise unknown(where, k, ("dist",) + need)
        args = {}
        for k in need:
            if k not in value:
                raise SpecError(f"{where}: distribution '{dist}' needs {', '.join(need)}; '{k}' is missing")
            args[k] = _check_type(f"{where}.{k}", value[k], float)  # finite, by the schema's check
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
            raise unknown(where, k, (kind,))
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
                    raise unknown(where, k, ("id",) + Scenario._fields)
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


def parse_spec(text: str, source: str = "spec", overrides: dict | None = None, base_dir: Path | None = None,
               gains_files=()) -> Spec:
    """Parse and validate a spec.

    Args:
        text: TOML text.
        source: name for messages.
        overrides: top-level keys to replace after parsing (the CLI's flags), e.g.
            ``{"chunk_size": 1024, "precision": "float64", "out": "DIR"}``.
        base_dir: directory relative paths (gains files) are resolved against.
        gains_files: gains files applied after the spec's own gains (the CLI's ``--gains``).

    Raises:
        SpecError: naming the first offending field and the allowed values.
    """
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{source}: not valid TOML: {exc}") from None
    raw = {**raw, **{k: v for k, v in (overrides or {}).items() if v is not None}}
    for key in raw:
        if key not in schema.SPEC:
            raise unknown(source, key, schema.SPEC)
    auto = raw.get("substeps") == "auto"
    by_controller = raw.get("substeps") if isinstance(raw.get("substeps"), dict) else None
    if auto or by_controller is not None:
        raw = {k: v for k, v in raw.items() if k != "substeps"}
    if by_controller is not None:  # {controller: count}: each controller's rows at their own count
        by_controller = {c: check(f"substeps.{c}", n, schema.SPEC["substeps"]) for c, n in by_controller.items()}
    elif isinstance(raw.get("substeps"), str):
        raise SpecError(f"substeps = {raw['substeps']!r}: allowed \"auto\" or an integer in "
                        f"{schema.allowed(schema.SPEC['substeps'])}")
    values = check_table("", raw, schema.SPEC)  # types, ranges and choices of every top-level setting
    if "name" not in values:
        raise SpecError(f"{source}: 'name' is required")
    name = values["name"]
    if not name or any(c in name for c in "/\\") or name.startswith("."):
        raise SpecError(f"name = {name!r}: use a plain name (it becomes results/<name>/)")
    spec = Spec(name=name, text=text)
    for k in ("description", "out", "sensors"):
        if k in values:
            setattr(spec, k, values[k])
    for k in ("seed", "precision", "duration", "settle", "rate", "rmse_spec_mm", "substeps", "block", "chunk_size",
              "tolerance_um", "substeps_max", "conditioning", "holdout_rows", "holdout_share"):
        if k in values:
            setattr(spec, k, values[k])
    if auto:
        spec.substeps = "auto"
    if by_controller is not None:
        spec.substeps = by_controller
    for k in ("tolerance_um", "substeps_max", "holdout_rows", "holdout_share"):
        if k in values and spec.substeps != "auto":
            raise SpecError(f"{k} applies to substeps = \"auto\" only (this spec sets substeps = {spec.substeps})")
    if spec.holdout_share is not None:
        # the bound is a one-sided 95 % one: with m rows, none beyond still allows 1 - 0.05^(1/m)
        m = spec.holdout_rows
        best = 1.0 - 0.05 ** (1.0 / m) if m > 0 else 1.0
        if spec.holdout_share < best:
            raise SpecError(f"holdout_share = {spec.holdout_share:g} cannot be shown on holdout_rows = {m}: with "
                            f"none of them beyond the tolerance the 95 % bound is {best:.3g}; allowed holdout_share "
                            f">= {best:.3g}, or more rows (about {math.ceil(3.0 / max(spec.holdout_share, 1e-9))} "
                            "for this share)")
    if spec.settle >= spec.duration:
        raise SpecError(f"settle = {spec.settle:g} s must be shorter than duration = {spec.duration:g} s")
    n_steps = int(round(spec.duration * spec.rate))
    if n_steps < 1:
        raise SpecError("duration * rate gives no control sample")
    if "record_every" in values:
        if values["record_every"] and n_steps % values["record_every"]:
            raise SpecError(f"record_every = {values['record_every']} must divide the {n_steps} samples "
                            "(duration * rate)")
        spec.record_every = values["record_every"]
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
    if by_controller is not None:
        unknown_c = [c for c in by_controller if c not in spec.controllers]
        missing = [c for c in spec.controllers if c not in by_controller]
        if unknown_c or missing:
            raise SpecError(f"substeps: a table of counts names each of the spec's controllers "
                            f"({', '.join(spec.controllers)}) and no other"
                            + (f"; missing {', '.join(missing)}" if missing else "")
                            + (f"; not in controllers: {', '.join(unknown_c)}" if unknown_c else ""))
    from .gains import default_gains

    gains = {c: GAINS_TYPES[c]()._replace(**default_gains().get(c, {})) for c in CONTROLLER_NAMES}
    try:
        if "gains_file" in values:
            path = values["gains_file"]  # a shipped set's name, or a path
            if path not in GAIN_SETS:
                path = Path(path)
                if base_dir is not None and not path.is_absolute() and not path.exists():
                    path = base_dir / path
            for c, f in read_gains_file(path).items():
                gains[c] = gains[c]._replace(**f)
        if "gains" in values:
            for c, f in parse_gains(values["gains"], source="gains").items():
                gains[c] = gains[c]._replace(**f)
        for path in gains_files:
            for c, f in read_gains_file(path).items():
                gains[c] = gains[c]._replace(**f)
    except ParamError as exc:
        raise SpecError(str(exc)) from None
    spec.gains = {c: gains[c] for c in spec.controllers}

    spec.scenarios = _parse_scenarios(values.get("scenarios", ["s30_025"]))

    sampling = check_table("sampling", values.get("sampling", {}), schema.SAMPLING)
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
                raise unknown(where, k, ("name", "params"))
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


def load_spec(path, overrides: dict | None = None, gains_files=()) -> Spec:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SpecError(f"spec file '{path}' does not exist") from None
    except IsADirectoryError:
        raise SpecError(f"spec file '{path}' is a directory, not a TOML file") from None
    except UnicodeDecodeError as exc:
        raise SpecError(f"spec file '{path}' is not UTF-8 text (byte {exc.start}): a spec is a TOML file") from None
    return parse_spec(text, source=str(path), overrides=overrides, base_dir=path.parent, gains_files=gains_files)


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
