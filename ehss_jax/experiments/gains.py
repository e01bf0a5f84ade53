"""Gains files: JSON ``{"pid": {...}, "bsc": {...}, "wfc": {...}, "_meta": {...}}``.

Any subset of controllers and fields may be given; missing fields keep their
defaults. Keys starting with ``_`` are metadata (how the gains were obtained).

Two gain sets ship with the package, each with its provenance in ``_meta``, and are
selected by name wherever a gains file is accepted (``--gains nominal``,
``gains_file = "nominal"``):

* ``robust`` (the default): each controller tuned by one procedure over
  sweeps/monte_carlo.toml's uncertainty box (``make robust-gains``);
* ``nominal``: the earlier defaults, a seeded search on the nominal plant alone
  (``ehss search-gains``).

A name is looked up before a path, so a file called ``nominal`` in the working directory
is given as ``./nominal``.
"""

from __future__ import annotations

import json
import math
from importlib import resources
from pathlib import Path

from ..model.params import GAINS_TYPES, ParamError, Setup, check_value, suggest
from .store import atomic_write_bytes

GAIN_SETS = {"robust": "robust_gains.json", "nominal": "nominal_gains.json"}
DEFAULT_SET = "robust"


def shipped_gains(name: str, meta: bool = False) -> dict:
    """A shipped gain set by name (``GAIN_SETS``), parsed; with ``meta``, its ``_meta`` instead."""
    if name not in GAIN_SETS:
        raise ParamError(f"unknown gain set '{name}'{suggest(name, GAIN_SETS)}; allowed: {', '.join(GAIN_SETS)}")
    data = _read_json(name)
    return data.get("_meta", {}) if meta else parse_gains(data, source=GAIN_SETS[name])


def read_gains_file(path) -> dict:
    """Parse a gains file, or a shipped set named in ``GAIN_SETS``, into ``{controller: {field: float}}`` (validated)."""
    if isinstance(path, str) and path in GAIN_SETS:
        return shipped_gains(path)
    return parse_gains(_read_json(path), source=str(path))


def _read_json(path) -> dict:
    """A gains file's raw content, ``_meta`` included; a missing or broken file is a ParamError naming it."""
    if isinstance(path, str) and path in GAIN_SETS:
        return json.loads(resources.files("ehss_jax.data").joinpath(GAIN_SETS[path]).read_text())
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ParamError(f"gains file '{path}' does not exist") from None
    except (IsADirectoryError, UnicodeDecodeError):
        raise ParamError(f"gains file '{path}' is not a UTF-8 JSON file") from None
    except json.JSONDecodeError as exc:
        raise ParamError(f"gains file '{path}' is not valid JSON: {exc}") from None


def parse_gains(data: dict, source: str = "gains") -> dict:
    if not isinstance(data, dict):
        raise ParamError(f"{source}: expected a JSON object of controllers")
    out: dict[str, dict[str, float]] = {}
    for ctrl, fields in data.items():
        if ctrl.startswith("_"):
            continue
        if ctrl not in GAINS_TYPES:
            raise ParamError(f"{source}: unknown controller '{ctrl}'{suggest(ctrl, GAINS_TYPES)}; "
                             f"allowed: {', '.join(GAINS_TYPES)}")
        if not isinstance(fields, dict):
            raise ParamError(f"{source}: '{ctrl}' must map gain names to numbers")
        allowed = GAINS_TYPES[ctrl]._fields
        out[ctrl] = {}
        for name, value in fields.items():
            if name not in allowed:
                raise ParamError(f"{source}: unknown field '{ctrl}.{name}'"
                                 f"{suggest(name, allowed)}; allowed: {', '.join(allowed)}")
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ParamError(f"{source}: {ctrl}.{name} = {value!r} is not a number")
            check_value(f"{ctrl}.{name}", value)
            out[ctrl][name] = float(value)
    return out


def apply_gains(setup: Setup, gains: dict) -> Setup:
    """Return ``setup`` with the gains of a parsed gains file applied."""
    for ctrl, fields in gains.items():
        setup = setup._replace(**{ctrl: getattr(setup, ctrl)._replace(**fields)})
    return setup


def default_gains() -> dict:
    """The default gain set (``DEFAULT_SET``; its ``_meta`` says how it was obtained)."""
    return shipped_gains(DEFAULT_SET)


def write_gains_file(path, setup: Setup, controllers, meta: dict | None = None) -> None:
    """Write the gains of ``controllers`` from ``setup`` atomically (temp file, then rename)."""
    data = {c: {k: float(v) for k, v in getattr(setup, c)._asdict().items()} for c in controllers}
    if meta:
        data["_meta"] = meta
    _atomic_json(path, data)


def _atomic_json(path, data: dict) -> None:
    # store's writer: it also gives the file the umask's mode (mkstemp's is 0600, which left
    # gains files unreadable to the group) and removes the temporary file on failure.
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, (json.dumps(data, indent=2) + "\n").encode())


def paper(default_gains: bool = True) -> Setup:
    """The ``paper`` nominal set of MODEL.md section 1 with ``bench`` sensors.

    Lives here, not in the model, because the model knows no gains files.

    Args:
        default_gains: apply the default gain set (``robust``, module docstring); False keeps
            the class defaults.
    """
    setup = Setup()
    return apply_gains(setup, _shipped()) if default_gains else setup


_shipped = default_gains  # paper()'s argument shadows the function's name


# What of a tuning run's summary is the provenance of its gains (the rest is in its summary.json).
PROVENANCE = ("procedure", "spec", "spec_hash", "seed", "method", "loss", "tuned", "budget_s", "max_evals",
              "evaluations", "closed_loops_spent", "train_runs", "validation_runs", "loss_before", "loss_after",
              "validation_before", "validation_after", "n_diverged_after", "substeps", "date", "ehss_jax", "jax",
              "engine_revision", "start_provenance")


def provenance_of(ref, ctrl: str) -> dict:
    """How the ``ctrl`` gains of a gains file or shipped set were made, from its ``_meta``.

    A merged file (``merge_gains_files``) keeps it per controller (``_meta.controllers.<ctrl>``);
    one tuning run's file keeps it at the top (the ``PROVENANCE`` fields); a file without
    ``_meta`` gives ``{}``.
    """
    data = _read_json(ref)
    meta = data.get("_meta", {}) if isinstance(data, dict) else {}
    if not isinstance(meta, dict):
        return {}
    per = meta.get("controllers")
    if isinstance(per, dict) and isinstance(per.get(ctrl), dict):
        return dict(per[ctrl])
    return {k: meta[k] for k in PROVENANCE if k in meta}


def merge_gains_files(paths, note: str = "", pick: str | None = None) -> dict:
    """One gains file's content from several (e.g. one ``ehss tune`` output per controller).

    Each file's ``_meta`` is kept, as the provenance of its controllers' gains, under
    ``_meta.controllers.<name>`` (the fields in ``PROVENANCE`` where present).

    Args:
        pick: None: each controller may come from one file only. ``"validation"``: several
            files may give a controller (e.g. one per tuning method); the one whose
            ``_meta.validation_after`` is lowest is kept, and every candidate's is recorded.
            On a tie the earlier file wins, so an incumbent listed first (its gains scored by
            ``ehss tune --method none`` on the same spec) is replaced only by a better one.

    Raises:
        ParamError: a file that does not parse, two files that give a controller (without
            ``pick``), or, with ``pick``, a candidate without ``_meta.validation_after``.
    """
    out: dict = {}
    meta: dict = {"note": note, "sources": [str(p) for p in paths], "controllers": {}}
    if pick is not None:
        meta["picked_by"] = "lowest validation_after among the candidates"
    scores: dict = {}
    for path in paths:
        data = _read_json(path)  # read once: the gains (validated) and their _meta
        gains = parse_gains(data, source=str(path))
        src = data.get("_meta", {}) if isinstance(data, dict) else {}
        for ctrl, fields in gains.items():
            prov = {k: src[k] for k in PROVENANCE if k in src}
            if pick is None:
                if ctrl in out:
                    raise ParamError(f"{path}: controller '{ctrl}' is already given by an earlier file")
            else:
                v = src.get("validation_after")
                if not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ParamError(f"{path}: no finite _meta.validation_after to pick '{ctrl}' by")
                scores.setdefault(ctrl, {})[str(path)] = v
                if ctrl in out and v >= meta["controllers"][ctrl]["validation_after"]:
                    continue
            out[ctrl] = fields
            meta["controllers"][ctrl] = {**prov, "source": str(path)}
    for ctrl, cands in scores.items():
        meta["controllers"][ctrl]["candidates_validation_after"] = cands
    out["_meta"] = meta
    return out


def write_gains_data(path, data: dict) -> None:
    """Write a gains file's content atomically (temp file, then rename); it is validated first."""
    parse_gains(data, source=str(path))
    _atomic_json(path, data)
