"""The variation table of a sweep spec: one row per run, ids and every parameter value.

Rows are the cross product

    controllers x scenarios x grid points x samples

in that nesting order; ``sample_id`` numbers the plant variations (grid point, sample),
shared by every controller and scenario, so results can be paired. Nothing about the
table depends on how it is later chunked: the plant samples are drawn once on the host.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..model.params import GAINS_TYPES, SENSOR_PRESETS, Model, Scenario, Setup, flatten
from .sampling import unit_design
from .schema import FIELD_PATHS, RATIO_FIELD

if TYPE_CHECKING:
    from .spec import Spec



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


def block_shared_columns(spec: Spec) -> set[str]:
    """Scenario columns that hold one value on every row of any one block of ``spec.block`` rows.

    A controller's rows run scenario by scenario, ``n_plants`` rows each, and chunks start at
    multiples of ``chunk_size`` (itself a multiple of ``block``), padded with their own last row.
    So where ``block`` divides ``n_plants``, no block spans two scenarios, and a scenario field
    that only the listed scenarios vary (no distribution or grid axis) is one value per block.
    The sweep passes such a column as a shared runtime scalar per block
    (``simulate.run_blocks``' ``uniform``): the reference is then computed once per sample, not
    once per row. On the Monte Carlo's blocks that cut PID's time by a quarter to a half, w/FC's
    by a third and BSC's by up to a sixth, with the same bits (benchmarks/RESULTS.md, session 45).
    Like :func:`shared_columns`, decided from the spec's structure only, so a row runs the same
    program however the rows are chunked.
    """
    if spec.n_plants % spec.block:
        return set()
    return listed_scenario_columns(spec)


def listed_scenario_columns(spec: Spec) -> set[str]:
    """Scenario columns that only the listed scenarios vary: one value per (controller, scenario)."""
    return {f"scenario.{k}" for k in Scenario._fields} - spec._varied - shared_columns(spec)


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


