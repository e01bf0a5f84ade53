"""Gains files: JSON ``{"pid": {...}, "bsc": {...}, "wfc": {...}, "_meta": {...}}``.

Any subset of controllers and fields may be given; missing fields keep their
defaults. Keys starting with ``_`` are metadata (how the gains were obtained).
"""

from __future__ import annotations

import json
import os
import tempfile
from importlib import resources
from pathlib import Path

from ..model.params import GAINS_TYPES, ParamError, Setup, check_value, suggest

DEFAULT_GAINS_RESOURCE = "default_gains.json"


def read_gains_file(path) -> dict:
    """Parse a gains file into ``{controller: {field: float}}`` (validated)."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ParamError(f"gains file '{path}' does not exist") from None
    except (IsADirectoryError, UnicodeDecodeError):
        raise ParamError(f"gains file '{path}' is not a UTF-8 JSON file") from None
    except json.JSONDecodeError as exc:
        raise ParamError(f"gains file '{path}' is not valid JSON: {exc}") from None
    return parse_gains(data, source=str(path))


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
    """The shipped default gains (see the ``_meta`` note in the file for their origin)."""
    ref = resources.files("ehss_jax.data").joinpath(DEFAULT_GAINS_RESOURCE)
    if not ref.is_file():
        return {}
    return parse_gains(json.loads(ref.read_text()), source=DEFAULT_GAINS_RESOURCE)


def write_gains_file(path, setup: Setup, controllers, meta: dict | None = None) -> None:
    """Write the gains of ``controllers`` from ``setup`` atomically (temp file, then rename)."""
    data = {c: {k: float(v) for k, v in getattr(setup, c)._asdict().items()} for c in controllers}
    if meta:
        data["_meta"] = meta
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=2)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def paper(default_gains: bool = True) -> Setup:
    """The ``paper`` nominal set of MODEL.md section 1 with ``bench`` sensors.

    Lives here, not in the model, because the model knows no gains files.

    Args:
        default_gains: apply the shipped default gains (``ehss_jax/data/default_gains.json``,
            obtained by :mod:`ehss_jax.experiments.gain_search`); False keeps the class defaults.
    """
    setup = Setup()
    return apply_gains(setup, _shipped()) if default_gains else setup


_shipped = default_gains  # paper()'s argument shadows the function's name
