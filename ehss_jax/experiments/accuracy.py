"""The accuracy check behind ``substeps = "auto"``: the fewest plant substeps that meet a tolerance.

Before a sweep runs, a set of probe rows is simulated at a candidate substep count n
and at 8n. Each controller gets its own count: a candidate is accepted for a controller
when, for every one of its probes, the largest deviation of the position y between the
two runs, over the whole run, is at most ``tolerance_um``. The candidates are tried from
the smallest up. (The record's ``substeps`` is the largest of the controllers' counts;
``substeps_by_controller`` holds each.)

What the check assumes, and how it guards against being fooled:

* **Probes.** For every controller: two directed corners of the spec's box on every
  scenario, the stiff one (largest bulk modulus, bristle stiffness and Stribeck peak,
  smallest mass, damping and leakage, fastest valve) and the least damped one (the same
  with the slowest valve and the least bristle damping); random corners of the box;
  rows drawn from the spec's own design; and, on a resume or rerun, the worst rows the
  dataset holds. The box of a distribution is its support, or its central 99.9 % where
  the support is unbounded; the box of a grid axis is its range.
* **Integration error, not noise.** The probes run with the position quantiser and the
  sensor noise off: under the 1 um quantiser two runs that differ only by rounding
  behave like two noise draws, which would make any count look wrong. The random load,
  a deterministic function of the row's key, is kept.
* **Ill-conditioned probes.** A loop that oscillates or sits near instability amplifies
  any perturbation, whatever the step. Each probe is also run at 8n + 1 substeps: a
  persistent perturbation of the dynamics far below the candidate's own error (the
  scheme's error at 8n is about 8^-4 of that at n). When the two references differ by
  more than ``REF_MARGIN`` times the tolerance, the reference cannot certify that
  tolerance, and the probe is ill-conditioned: it is left out of the decision (no count
  would pass it against that reference) until the deep check below judges it again.
  Once found ill-conditioned (or unstable), a probe stays out for the larger counts:
  near the edge of chaos the two references agree at one count and not at the next. A 10 nm nudge of the initial position is not enough of a test: it decays in
  a sticking phase, while the integration error persists (tried: it let through probes
  whose references then differed by millimetres).

  That test cannot tell an ill-conditioned probe from one whose 8n reference is itself
  inaccurate by more than a quarter of the tolerance, which happens at small n on the
  corners of a wide box: their loops chatter, with chambers held at a rail for part of every
  cycle, and converge slowly at small counts, so their 8n and 8n + 1 references can differ
  by that much even in float64. Once the
  count is chosen, every probe left out as ill-conditioned is therefore judged again
  against a float64 pair at D and D + 1 substeps (D = ``DEEP_SUBSTEPS``, at least 2 * 8n):
  where those two agree within ``REF_MARGIN`` times the tolerance the probe converges and
  is *resolved*. Its deviation is then taken from the deep reference (in float32 it
  includes the probe's own rounding, as the dataset's rows do), and a resolved probe
  beyond the tolerance makes its controller's count not certified. Only the probes whose
  deep references also differ stay ill-conditioned. The check does not raise the count for
  the resolved probes beyond: on the default box 1 um at every instant would take tens to
  hundreds of substeps. It estimates that count instead (``substeps_needed_estimate``, with
  ``substeps_needed_basis``) from the runs it has made anyway: each such probe's deviation from
  its deep reference at n, 2n and its candidates' 8x references up to a quarter of the deep
  count; the smallest of those counts that holds them all within the tolerance (measured), or
  else each probe's order p between the largest count kb and the largest at most kb / 2,
  extrapolated as kb (dev / tol)^(1/p), the largest over the probes whose p is at least
  ``MIN_ORDER``; those below it are counted apart (in float32 that is rounding: a count does
  not help them). Before session 33 it used n and 2n
  alone, the counts where a chattering probe converges slowest, and overstated the count
  (BSC on the default sweep: 496, against 63 by the present rule). Measured on
  sweeps/monte_carlo.toml (benchmarks/RESULTS.md, sessions 32 and 33; `make sweep`, float32,
  two devices): at PID 2, BSC 3 and w/FC 4 substeps the old rule leaves 17, 19 and 19 probes
  out; 11, 19 and 19 of them converge, 8, 16 and 13 lie beyond 1 um, by up to 733, 492 and
  300 um, and 6, 0 and 0 stay ill-conditioned; their RMSEs are within 0.84, 0.78 and 1.36 um
  of the deep references'. Before the plant clipped its pressures in every RK stage (session
  33) those probes converged at first order and were up to 1412, 767 and 715 um off (BSC's
  least-damped corners in float64: 658, 225, 85, 35 and 16 um at 3, 6, 12, 24 and 48
  substeps; now 407, 104, 22, 3.0 and 0.42 um on the s30_025 one). Comparing the
  reference spread with the candidate's own deviation (a ratio test) was tried instead and
  let chaotic probes in whenever their spread happened to be small against a millimetre
  deviation. ``n_left_out_beyond`` still counts the probes left out at a smaller count whose
  8n references agree at the chosen one and lie beyond the tolerance, where the deep check
  did not resolve them.
* **Divergence.** A probe that diverges at 8n is an unstable plant (reported, left
  out); one that diverges at n only fails the candidate.
* **A count no reference judged.** Where every probe is left out at a count by that count's own
  8n references (ill-conditioned or diverged there), passing it would rest on no evidence. The
  references can themselves be numerically unstable: with a bulk modulus of 1e12 Pa, 1 to 8
  substeps give bounded garbage (RMSE 21 to 24 mm against 0.157 at 32), so 8 and 9 disagree and
  the check used to take 1 substep, not certified. Such a count is therefore passed only after the
  float64 deep pair (below) has judged its probes: where one converges and its RMSE at n is off by
  more than max(``tolerance_um``, ``GROSS_RTOL`` = 1 %) of the deep one's (the sweep's
  conditioning rule), the count is refused, its exclusions are not carried on, and the next
  count is tried; so is one where the run at n diverges while the deep pair converges. Within
  that, the count stands as before (a chattering loop's instants beyond 1 um, its RMSE within
  1 %). The shipped specs' check records are unchanged by the rule (benchmarks/RESULTS.md,
  session 43).

* **Held-out design rows.** The probes decide the count; ``holdout_rows`` (128 unless the
  spec says otherwise) further design rows, none of them a probe, then test it, as a
  validation set tests a fit. Their share beyond the tolerance (of the rows judged, with a one-sided 95 %
  Clopper-Pearson bound) estimates the dataset's, which the probes cannot: on
  sweeps/monte_carlo.toml 54 of the 126 probes, most corners among them, are
  ill-conditioned and left out, and the counts the rest certify (PID 2, BSC 3) left 5.8 %
  and 5.7 % of 452 and 474 held-out rows beyond 1 um, by up to 129 and 83 um (float32; in
  float64, where fewer rows are ill-conditioned, 7.9 % of PID's at 2 substeps). Those rows
  converged slowly (about first order before session 33's stage clip), so raising the count
  for all rows bought little (PID at 8 substeps: 7 of 162 still beyond; benchmarks/RESULTS.md,
  session 26). The share is recorded and printed; with ``holdout_share`` set, a count must
  also bring the bound to at most that share, or the next count is tried. In float32 the
  8n + 1 reference drifts from the 8n one by rounding, more at larger counts, so a larger
  count leaves more rows out as ill-conditioned (PID: 60 of 512 at 2, 350 at 8): the share is
  of the rows the check can judge. Held-out rows that the 8n references cannot judge are
  judged against the deep pair below, as the probes are (``resolved`` in the record), so
  that the share is not biased towards the rows that converge fast.

A probe set that no candidate up to ``CANDIDATES[-1]`` (or the spec's ``substeps_max``)
satisfies gives that largest count with ``certified = False``; the sweep says so and
records the deviation it measured there, so the dataset states its own accuracy.
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import numpy as np

from .._ahead import Ahead
from ..simulate import NOISE_SCALES, TRAJ_FIELDS, run_blocks, vector_rows
from .schema import RATIO_FIELD
from .spec import needed_text
from .variations import column_names, plant_samples, rows, setup_from_columns

CANDIDATES = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64)
REF_FACTOR = 8
PROBE_BLOCK = 32  # at most; fewer probes get the smallest power of two that holds them per device
N_RANDOM_CORNERS = 16
N_DESIGN_ROWS = 16
N_WORST = 8
HOLDOUT_CONFIDENCE = 0.95
REF_MARGIN = 0.25  # a reference certifies a tolerance only when its own spread is within this share of it
MIN_ORDER = 0.5  # below this observed order a probe is said not to converge at these counts
GROSS_RTOL = 0.01  # a count no probe's references judged is refused where a deep-resolved RMSE is off by more
# The check's own programs (probes, held-out rows, deep pairs) run for a few seconds each and
# compile for as long: XLA's backend at optimisation level 1 compiles them about 30 % sooner
# (benchmarks/RESULTS.md, session 44). Their results are only compared with each other, never
# stored as a dataset's rows (the sweep's block programs keep XLA's default level).
PROBE_COMPILE = (("xla_backend_optimization_level", 1),)
DEEP_SUBSTEPS = 128  # the float64 pair (128 and 129 substeps) that re-judges the probes left out (docstring)

# For the directed corners: the end of each parameter's range that makes the plant stiffer
# (+1: high end, -1: low end). Parameters not named take their high end.
STIFF_END = {
    "plant.m": -1, "plant.beta": +1, "plant.Ct": -1, "plant.B": -1, "plant.tau_v": -1,
    "friction.sigma0": +1, "friction.sigma1": +1, "friction.sigma2": -1, "friction.Fc": +1,
    "friction.Fs": +1, RATIO_FIELD: +1, "friction.vs": -1,
}
# The least damped corner differs from the stiff one in these: a slow valve (phase lag) and
# little bristle damping.
LEAST_DAMPED = {**STIFF_END, "plant.tau_v": +1, "friction.sigma1": -1}

# The opposite ends: the softest plant (heavy, compliant oil, slow valve, little viscous and
# bristle damping), where a loop's hydraulic resonance is lowest and least damped, which is
# where aggressive gains lose stability first (robust tuning trains on it, tune.corners).
SOFT_END = {**{p: -e for p, e in STIFF_END.items()}, "plant.B": -1, "plant.tau_v": +1, "friction.sigma1": -1}
# the soft corner with the friction's stiff end: stick-slip on a sluggish loop
SOFT_STICKY = {**SOFT_END, "friction.sigma0": +1, "friction.Fc": +1, "friction.Fs": +1, RATIO_FIELD: +1}
DIRECTED = {"stiff": STIFF_END, "least-damped": LEAST_DAMPED, "soft": SOFT_END, "soft-sticky": SOFT_STICKY}

_Y = TRAJ_FIELDS.index("y")


def box(spec) -> dict[str, tuple[float, float]]:
    """(low, high) of every parameter the spec varies (distributions and grid axes)."""
    out: dict[str, tuple[float, float]] = {}
    for p, d in spec.dists:
        lo, hi = d.support()
        if d.kind in ("normal", "lognormal"):  # unbounded (lognormal: above): the central 99.9 %
            lo, hi = (float(v) for v in d.ppf(np.array([0.0005, 0.9995])))
        out[p] = (float(lo), float(hi))
    for _, grids in spec.blocks:
        for p, _, vals in grids:
            lo, hi = float(np.min(vals)), float(np.max(vals))
            if p in out:
                lo, hi = min(lo, out[p][0]), max(hi, out[p][1])
            out[p] = (lo, hi)
    return out


def _corner(bx, ends: dict) -> dict:
    return {p: (hi if ends.get(p, +1) > 0 else lo) for p, (lo, hi) in bx.items()}


def directed_corners(spec) -> dict[str, dict]:
    """{label: {parameter path: value}}: the directed corners of the spec's box (``DIRECTED``),
    duplicates dropped (a box of few parameters has fewer distinct corners)."""
    bx = box(spec)
    out: dict[str, dict] = {}
    for label, ends in DIRECTED.items():
        c = _corner(bx, ends)
        if bx and c not in out.values():
            out[label] = c
    return out


def probe_rows(spec, worst: dict | None = None) -> dict[str, tuple[dict, list[str]]]:
    """Per controller: the probe rows' columns (as :func:`variations.rows` gives them) and labels.

    Args:
        worst: optional {controller: columns} of dataset rows to include (the worst so far).
    """
    bx = box(spec)
    rng = np.random.default_rng(spec.seed + 7919)
    n_scen, per = len(spec.scenarios), spec.rows_per_controller
    plants: list[tuple[str, dict, int | None]] = []  # (label, overrides, scenario index or None: all)
    if bx:
        plants.append(("stiff corner", _corner(bx, STIFF_END), None))
        plants.append(("least-damped corner", _corner(bx, LEAST_DAMPED), None))
        names = sorted(bx)
        for i in range(N_RANDOM_CORNERS):
            bits = rng.integers(0, 2, len(names))
            plants.append((f"random corner {i}", {p: bx[p][b] for p, b in zip(names, bits)}, i % n_scen))
    out = {}
    samples = plant_samples(spec)
    for ci, ctrl in enumerate(spec.controllers):
        parts, labels = [], []
        for label, over, si in plants:
            scen = range(n_scen) if si is None else [si]
            for s in scen:
                r = ci * per + s * spec.n_plants  # the first plant of scenario s: a template row
                c = rows(spec, r, r + 1, samples)
                for p, v in over.items():
                    c[p] = np.array([v])
                parts.append(c)
                labels.append(f"{label}, {spec.scenarios[s][0]}")
        picks = rng.choice(per, size=min(N_DESIGN_ROWS, per), replace=False)
        for j in np.sort(picks):
            r = ci * per + int(j)
            c = rows(spec, r, r + 1, samples)
            parts.append(c)
            labels.append(f"design row {r}, {c['scenario'][0]}")
        if worst and ctrl in worst:
            w = worst[ctrl]
            for j in range(len(w["variation_id"])):
                parts.append({k: np.asarray(v)[j:j + 1] for k, v in w.items()})
                labels.append(f"worst row {int(w['variation_id'][j])}, {w['scenario'][j]}")
        cols = {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in parts[0]}
        if RATIO_FIELD in cols:  # Fs follows Fc and the ratio wherever the ratio is set
            ratio = cols[RATIO_FIELD]
            cols["friction.Fs"] = np.where(np.isnan(ratio), cols["friction.Fs"], cols["friction.Fc"] * ratio)
        out[ctrl] = (quiet(cols), labels)
    return out


QUIET_SENSORS = ("sensors.pos_quant", "sensors.pos_noise", "sensors.p_noise")


def quiet(cols: dict) -> dict:
    """Rows' columns with the position quantiser and the sensor noise off: the check measures
    integration error, not noise (see the module docstring)."""
    n = len(cols["variation_id"])
    return {**cols, **{k: np.zeros(n) for k in QUIET_SENSORS}}


def holdout_rows(spec, probes: dict, n: int | None = None) -> dict[str, dict]:
    """Per controller: the columns of up to n design rows that are not probes (quantiser and noise off).

    The probes decide the count; these rows only test it, as a validation set tests a fit.
    They are drawn from the spec's own design, so their share beyond the tolerance
    estimates the share of the dataset's rows beyond it (what the probes cannot: on
    sweeps/monte_carlo.toml most corners are ill-conditioned and left out, and the count
    they certified left 6 % of PID's and BSC's design rows beyond 1 um; benchmarks/RESULTS.md,
    session 26). An empty dict entry where every design row is a probe already.
    """
    n = spec.holdout_rows if n is None else n
    per = spec.rows_per_controller
    samples = plant_samples(spec) if n > 0 else None
    out = {}
    for ci, ctrl in enumerate(spec.controllers):
        probed = set(int(v) for v in probes[ctrl][0]["variation_id"])
        # one fixed order of the design's rows, the probes skipped: a rerun whose probes add the
        # dataset's worst rows drops those from the sample and redraws nothing else
        order = np.random.default_rng([spec.seed, 104729, ci]).permutation(per)
        pick = np.sort(np.array([j for j in order if ci * per + j not in probed][:max(n, 0)], dtype=np.int64))
        if pick.size == 0:
            out[ctrl] = {}
            continue
        c = rows(spec, ci * per + int(pick[0]), ci * per + int(pick[-1]) + 1, samples)
        out[ctrl] = quiet({k: np.asarray(v)[pick - pick[0]] for k, v in c.items()})
    return out


def share_upper(k: int, m: int, confidence: float = HOLDOUT_CONFIDENCE) -> float | None:
    """One-sided Clopper-Pearson upper bound on a share from k of m (None for m = 0)."""
    if m == 0:
        return None
    if k >= m:
        return 1.0
    from scipy.stats import beta

    return float(beta.ppf(confidence, k + 1, m - k))


def worst_rows(out_dir, spec, k: int = N_WORST) -> dict | None:
    """{controller: columns} of the dataset's k highest-RMSE rows per controller (None if no dataset)."""
    from pathlib import Path

    import pandas as pd

    out_dir = Path(out_dir)
    if not any(out_dir.glob("part-*.parquet")):
        return None
    want = ["variation_id", "sample_id", "scenario_index", "controller", "scenario", "rmse_mm"] + column_names(spec)
    try:
        df = pd.read_parquet(out_dir, columns=want)
    except Exception:  # a dataset of another spec: nothing to learn from it
        return None
    out = {}
    for ctrl, g in df.groupby("controller", sort=False):
        top = g.sort_values("rmse_mm", ascending=False, na_position="last").head(k)
        out[ctrl] = {c: top[c].to_numpy() for c in want if c != "rmse_mm"}
    return out


def _run_full(spec, ctrl, cols, n_sub, devices, exact=False):
    """(y trajectories, diverged, RMSE [mm]) of probe rows at n_sub substeps.

    ``exact``: blocks of the rows per device rounded up to whole vector steps
    (:func:`simulate.vector_rows`, up to ``PROBE_BLOCK``), for a program compiled once anyway,
    rather than the power of two that other calls share."""
    n = len(cols["variation_id"])
    res = run_blocks(*_probe_inputs(spec, ctrl, cols, n_sub, devices, exact), devices, PROBE_COMPILE)
    y = np.asarray(res.trajectory[:n, :, _Y], dtype=np.float64)
    return y, np.asarray(res.metrics.diverged[:n]), np.asarray(res.metrics.rmse_mm[:n], dtype=np.float64)


def _probe_inputs(spec, ctrl, cols, n_sub, devices, exact=False) -> tuple:
    """:func:`simulate.run_blocks`'s arguments (less the devices) for probe rows at n_sub substeps."""
    dtype = np.float64 if spec.precision == "float64" else np.float32
    n = len(cols["variation_id"])
    per_device = -(-n // len(devices or jax.local_devices()))
    if exact:  # whole vector steps: a remainder runs row by row (simulate.vector_rows)
        q = vector_rows(dtype)
        block = min(PROBE_BLOCK, -(-per_device // q) * q)
    else:
        block = min(PROBE_BLOCK, 1 << max(0, per_device - 1).bit_length())  # 5 table rows: 8, not 32
    pad = (-n) % block

    def padded(a):
        a = np.asarray(a)
        return np.concatenate([a, np.repeat(a[-1:], pad, axis=0)]) if pad else a

    names = set(column_names(spec))  # once, not once per column
    params = {k: padded(v).astype(dtype) for k, v in cols.items() if k in names}
    setup = setup_from_columns(params, ctrl)
    batch = (setup.gains(ctrl), setup.params, setup.scenario, setup.model)
    # the probes' own noise is off by construction (quiet), so their normals are not drawn at all
    # (benchmarks/RESULTS.md, session 41); a channel with a non-zero column keeps its normals
    off = tuple(ch for ch, p in NOISE_SCALES.items() if np.all(params[p] == 0))
    cfg = resolved(spec, n_sub).config()._replace(record_every=1, noiseless=off)
    return (ctrl, cfg, batch, padded(cols["sample_id"]).astype(np.int32),
            padded(cols["scenario_index"]).astype(np.int32), spec.seed, block)


def compile_probes_ahead(spec, controllers, worst: dict | None = None, devices=None, stop=None) -> None:
    """Compile the probe programs :func:`choose_substeps` will run for ``controllers`` (a helper
    thread's job: see :func:`simulate.compile_ahead`); ``stop``: an optional ``threading.Event``
    that ends the work before the next compile."""
    from ..simulate import compile_ahead

    devices = jax.local_devices() if devices is None else list(devices)
    probes = probe_rows(spec, worst)
    for ctrl in controllers:
        if stop is not None and stop.is_set():
            return
        compile_ahead(*_probe_inputs(spec, ctrl, probes[ctrl][0], 1, devices), devices, PROBE_COMPILE)


def _max_dev_um(a, b):
    d = np.abs(a - b)
    d = np.where(np.isfinite(d), d, np.inf)
    return 1e6 * d.max(axis=1)


def held_out_verdict(spec, ctrl, cols, n, tol, devices=None) -> dict:
    """Rows (quiet columns) judged at count n as a probe is, without the probes' history: beyond
    the tolerance when n is more than ``tol`` from 8n; where their 8n and 8n + 1 references
    differ by more than ``REF_MARGIN * tol``, judged against the float64 deep pair instead
    (``resolved``), and left out (``ill_conditioned``) where that pair differs too; left out as
    unstable where 8n diverges. The JSON-able ``held_out`` record."""
    devices = jax.local_devices() if devices is None else list(devices)
    st = _held_out_runs(spec, ctrl, cols, n, tol, devices)
    deep = _deep_check(spec, ctrl, st["cols"], st["y"], st["rmse"], n, tol, devices) if st["left"].size else None
    return _held_out_record(st, deep)


def _held_out_runs(spec, ctrl, cols, n, tol, devices) -> dict:
    """The held-out rows' runs at n, 8n and 8n + 1, and the rows the deep pair must judge."""
    y_n, _, r_n = _run_full(spec, ctrl, cols, n, devices)
    y_ref, div_ref, r_ref = _run_full(spec, ctrl, cols, REF_FACTOR * n, devices)
    y_pert, _, _ = _run_full(spec, ctrl, cols, REF_FACTOR * n + 1, devices)
    dev, spread = _max_dev_um(y_n, y_ref), _max_dev_um(y_ref, y_pert)
    ill = ~div_ref & (spread > REF_MARGIN * tol)
    left = np.flatnonzero(ill)
    return {"n": int(n), "tol": tol, "dev": dev, "ill": ill, "div_ref": div_ref, "r_ref": r_ref,
            "d_rmse": np.abs(r_n - r_ref), "left": left, "cols": {k: np.asarray(v)[left] for k, v in cols.items()},
            "y": y_n[left], "rmse": r_n[left]}


def _held_out_record(st: dict, deep: dict | None) -> dict:
    """The ``held_out`` record from :func:`_held_out_runs`'s state and the deep pair's verdict on
    its left-out rows (None: there were none)."""
    dev, ill, d_rmse, div_ref, r_ref, tol = (st["dev"].copy(), st["ill"].copy(), st["d_rmse"].copy(), st["div_ref"],
                                             st["r_ref"], st["tol"])
    resolved = 0
    if deep is not None:
        # left out, the rows the 8n references cannot judge would bias the share (in float32
        # most of them are only too rounded at 8n)
        ok = st["left"][deep["resolved"]]
        dev[ok], d_rmse[ok] = deep["dev_um"][deep["resolved"]], 1e-3 * deep["rmse_diff_um"][deep["resolved"]]
        ill[ok] = False
        resolved = int(ok.size)
    use = ~div_ref & ~ill
    k, m = int((dev[use] > tol).sum()), int(use.sum())
    # the metric the dataset reports moves far less than the worst instant of the trace
    # (session 26: rows 129 um off in position had RMSEs within 3e-5 of their 8n values)
    d_rmse = d_rmse[use]
    return {"substeps": st["n"], "rows": int(len(dev)), "well_conditioned": m, "beyond_tolerance": k,
            "share_beyond": k / m if m else None, "share_beyond_upper": share_upper(k, m),
            "confidence": HOLDOUT_CONFIDENCE, "ill_conditioned": int(ill.sum()), "unstable": int(div_ref.sum()),
            "resolved": resolved,
            "max_dev_um": _json_float(dev[use].max()) if m else None,
            "p99_dev_um": _json_float(np.percentile(dev[use], 99)) if m else None,
            "max_rmse_diff_um": _json_float(1e3 * d_rmse.max()) if m else None,
            "max_rmse_rel_diff": _json_float((d_rmse / np.maximum(np.abs(r_ref[use]), 1e-12)).max()) if m else None}


def choose_substeps(spec, tolerance_um: float | None = None, worst: dict | None = None, devices=None,
                    log=None, candidates=CANDIDATES, max_substeps: int | None = None) -> dict:
    """Run the accuracy check; returns a JSON-able record with the chosen ``substeps``.

    The record holds the tolerance, the chosen count, whether it is certified, the
    largest deviation per controller at the chosen count, every probe's label and
    deviation, and the ill-conditioned and unstable probes.
    """
    tol = spec.tolerance_um if tolerance_um is None else tolerance_um
    max_substeps = spec.substeps_max if max_substeps is None else max_substeps
    share_max = spec.holdout_share
    devices = jax.local_devices() if devices is None else list(devices)
    t0 = time.perf_counter()
    probes = probe_rows(spec, worst)
    held = holdout_rows(spec, probes)
    cache: dict = {}

    pending: dict = {}  # controller -> held-out runs whose deep verdict comes with the probes' (one deep run)

    def held_out_at(ctrl, n):
        if not held[ctrl]:
            return None
        if share_max is None:  # the verdict decides nothing: judge its rows with the probes' deep pair
            pending[ctrl] = _held_out_runs(spec, ctrl, held[ctrl], n, tol, devices)
            return None
        return held_out_verdict(spec, ctrl, held[ctrl], n, tol, devices)

    def log_held(ctrl, n, v):
        if log and v is not None:
            up = v["share_beyond_upper"]
            log(f"accuracy check: {ctrl} at {n} substeps on {v['rows']} held-out design rows: "
                f"{v['beyond_tolerance']} of {v['well_conditioned']} judged rows beyond {tol:g} um"
                + (f" (at most {100 * up:.3g} % at {100 * HOLDOUT_CONFIDENCE:g} % confidence; largest "
                   f"{v['max_dev_um']:.3g} um)" if up is not None else "")
                + f" ({v['resolved']} judged by the deep references), {v['ill_conditioned']} ill-conditioned"
                + (f"; their RMSEs within {v['max_rmse_diff_um']:.3g} um ({v['max_rmse_rel_diff']:.2g} relative) "
                   f"of the references" if v["max_rmse_diff_um"] is not None else ""))

    def run_at(ctrl, n):
        if (ctrl, n) not in cache:
            cache[ctrl, n] = _run_full(spec, ctrl, probes[ctrl][0], n, devices)
        return cache[ctrl, n]

    def y_at(ctrl, n):
        return run_at(ctrl, n)[:2]

    # each controller gets its own count: its rows are certified by its own probes, and one
    # controller's stiff design need not slow the others' rows (sweeps/monte_carlo.toml: 2, 6, 3)
    if isinstance(candidates, dict):
        per = {c: tuple(candidates[c]) for c in spec.controllers}
    else:
        per = {c: tuple(candidates) for c in spec.controllers}
    if max_substeps is not None:
        per = {c: tuple(n for n in v if n <= max_substeps) or (max_substeps,) for c, v in per.items()}
    # an ill-conditioned or unstable probe stays out once found so (see the module docstring)
    excluded = {c: np.zeros(len(probes[c][1]), bool) for c in spec.controllers}
    report, chosen, certified, worst_dev, verdict, needed, basis = {}, {}, {}, {}, {}, {}, {}
    deep_in = {}  # controller -> (left-out probes, their rows, positions, RMSEs, held-out runs)
    # Each controller's float64 deep-reference program compiles on a helper thread as soon as
    # its rows are known, while the check runs the next controller's candidates: the rows (the
    # probes its candidates left out, and held-out rows) fix the program's block shape. They
    # were the slowest part of a cold check (35 s of 67 s on sweeps/monte_carlo.toml, mostly
    # three compiles: benchmarks/RESULTS.md, session 35). Float64 is switched on in the helper
    # thread only (jax.enable_x64 is thread-local; _compile_deep does it).
    ahead = Ahead("ehss-deep-ahead")
    try:
        for ctrl in spec.controllers:
            certified[ctrl] = False
            for n in per[ctrl]:
                y_n, div_n = y_at(ctrl, n)
                y_ref, div_ref = y_at(ctrl, REF_FACTOR * n)
                y_pert, _ = y_at(ctrl, REF_FACTOR * n + 1)
                spread = _max_dev_um(y_ref, y_pert)
                dev = _max_dev_um(y_n, y_ref)
                judged = ~div_ref & ~(spread > REF_MARGIN * tol)  # by this count's own references
                prev = report.get(ctrl)
                unstable = div_ref | (prev["unstable"] if prev else False)
                ill = ~unstable & (~judged | (prev["ill"] if prev else False))
                use = ~unstable & ~ill
                excluded[ctrl] = ~use
                worst_dev[ctrl] = float(dev[use].max()) if use.any() else 0.0
                # left out at a smaller count, yet with references that agree at this one: the sticky
                # exclusion (module docstring) keeps them out, and they are reported, not judged
                later = ill & judged & (dev > tol)
                report[ctrl] = {"dev_um": dev, "spread_um": spread, "unstable": unstable, "ill": ill, "later": later}
                chosen[ctrl] = n
                if log:
                    log(f"accuracy check: {ctrl} at {n} substeps, largest deviation from {REF_FACTOR * n}: "
                        f"{worst_dev[ctrl]:.3g} um (tolerance {tol:g} um)")
                if not judged.any() and n != per[ctrl][-1]:
                    # no probe judged: the count would pass on no evidence. Where the 8n references
                    # are themselves numerically unstable (a plant far stiffer than the count's
                    # steps), that pass took RMSEs off by millimetres; ask the deep pair now
                    gross = _gross_probes(spec, ctrl, probes[ctrl][0], run_at(ctrl, n), n, tol, devices)
                    if gross.any():
                        if log:
                            log(f"accuracy check: {ctrl} at {n} substeps: no probe judged by the "
                                f"{REF_FACTOR * n}x references, and {int(gross.sum())} converge at the float64 "
                                f"deep references with RMSEs here off by more than max({tol:g} um, "
                                f"{100 * GROSS_RTOL:g} %) of theirs; trying the next count")
                        if prev is None:  # this count's exclusions are not carried on (they judged nothing)
                            report.pop(ctrl)
                        else:
                            report[ctrl] = prev
                        continue
                if not (use.any() and worst_dev[ctrl] > tol):
                    # the probes pass: the held-out design rows test the count (and, with
                    # holdout_share, must pass too, or the next count is tried)
                    verdict[ctrl] = held_out_at(ctrl, n)
                    v = verdict[ctrl]
                    if log and report[ctrl]["later"].any():
                        lt = report[ctrl]["later"]
                        log(f"accuracy check: {ctrl} at {n} substeps: {int(lt.sum())} probes left out as ill-conditioned "
                            f"at a smaller count have agreeing references at this one and lie beyond {tol:g} um "
                            f"(largest {float(dev[lt].max()):.3g} um); they stay out")
                    log_held(ctrl, n, v)
                    if share_max is None or v is None or v["share_beyond_upper"] is None or \
                            v["share_beyond_upper"] <= share_max:
                        certified[ctrl] = True
                        break
            # the probes left out as ill-conditioned, judged again against float64 references deep
            # enough to tell a chaotic loop from one that converges too slowly for its 8n reference
            left = np.flatnonzero(report[ctrl]["ill"])
            y_c, _, rmse_c = run_at(ctrl, chosen[ctrl])
            cols_d = {k: np.asarray(v)[left] for k, v in probes[ctrl][0].items()}
            y_d, rmse_d = y_c[left], rmse_c[left]
            st = pending.pop(ctrl, None)
            if st is not None and st["n"] != chosen[ctrl]:
                st = None  # cannot happen without holdout_share; never judge rows at another count
            if st is not None and st["left"].size:  # the held-out rows' with the probes': one deep run
                keys = [k for k in cols_d if k in st["cols"]]
                cols_d = {k: np.concatenate([cols_d[k], np.asarray(st["cols"][k])]) for k in keys}
                y_d, rmse_d = np.concatenate([y_d, st["y"]]), np.concatenate([rmse_d, st["rmse"]])
            deep_in[ctrl] = (left, cols_d, y_d, rmse_d, st)
            if len(y_d):
                ahead.submit(_compile_deep, spec, ctrl, cols_d, chosen[ctrl], devices)

        # the deep checks, once every controller's candidates have run: each controller's float64
        # program compiled on the helper thread meanwhile
        for ctrl in spec.controllers:
            left, cols_d, y_d, rmse_d, st = deep_in[ctrl]
            both = _deep_check(spec, ctrl, cols_d, y_d, rmse_d, chosen[ctrl], tol, devices) if len(y_d) else None
            deep = _rows_of(both, slice(0, left.size)) if both is not None and left.size else None
            if st is not None:
                verdict[ctrl] = _held_out_record(st, _rows_of(both, slice(left.size, None)) if st["left"].size else None)
                log_held(ctrl, chosen[ctrl], verdict[ctrl])
            r = report[ctrl]
            r["deep_dev_um"] = np.full(len(r["dev_um"]), np.nan)
            r["deep_spread_um"] = np.full(len(r["dev_um"]), np.nan)
            r["deep_rmse_diff_um"] = np.full(len(r["dev_um"]), np.nan)
            r["resolved"] = np.zeros(len(r["dev_um"]), bool)
            if deep is not None:
                r["deep_dev_um"][left], r["deep_spread_um"][left] = deep["dev_um"], deep["spread_um"]
                r["deep_rmse_diff_um"][left] = deep["rmse_diff_um"]
                r["resolved"][left] = deep["resolved"]
                r["ill"] = r["ill"] & ~r["resolved"]
                r["later"] = r["later"] & ~r["resolved"]
                excluded[ctrl] = r["ill"] | r["unstable"]
            r["resolved_beyond"] = r["resolved"] & (r["deep_dev_um"] > tol)
            r["order"] = np.full(len(r["dev_um"]), np.nan)
            r["needed"] = np.full(len(r["dev_um"]), np.nan)
            needed[ctrl], basis[ctrl] = None, None
            if r["resolved_beyond"].any():
                certified[ctrl] = False
                # what a certificate would cost: each such probe's deviation from its deep reference at
                # the larger counts the check has run anyway (its candidates' 8n references, and 2n),
                # the smallest that meets the tolerance, or else the order between the two largest
                # extrapolated to it (see _needed_from)
                idx = np.flatnonzero(r["resolved_beyond"])
                at = {int(i): j for j, i in enumerate(left)}
                n = chosen[ctrl]
                run_at(ctrl, 2 * n)
                tried = [m for m in per[ctrl] if m <= n]
                counts = sorted({k for m in tried for k in (m, REF_FACTOR * m)} | {2 * n})
                y_deep = deep["y"][[at[int(i)] for i in idx]]
                devs = {k: (r["deep_dev_um"][idx] if k == n else _max_dev_um(run_at(ctrl, k)[0][idx], y_deep))
                        for k in counts if k >= n}
                order, est_i, basis[ctrl] = _needed_from(devs, tol, _deep_count(n))
                r["order"][idx], r["needed"][idx] = order, est_i
                # over the probes that converge; the basis counts those that do not
                fin = est_i[np.isfinite(est_i)]
                est = float(basis[ctrl].get("measured", fin.max() if fin.size else math.inf))
                needed[ctrl] = int(math.ceil(est)) if math.isfinite(est) else None
            if log and deep is not None:
                rb = r["resolved_beyond"]
                log(f"accuracy check: {ctrl}: of {left.size} probes left out, {int(r['resolved'].sum())} converge "
                    f"(float64 references at {deep['substeps']} and {deep['substeps'] + 1} substeps agree within "
                    f"{REF_MARGIN * tol:g} um)" + (f"; {int(rb.sum())} of them lie beyond {tol:g} um at "
                                                   f"{chosen[ctrl]} substeps (largest {float(r['deep_dev_um'][rb].max()):.3g} um)"
                                                   if rb.any() else "")
                    + (f", their RMSEs within {float(r['deep_rmse_diff_um'][rb].max()):.3g} um of the deep reference's"
                       if rb.any() else "")
                    + ("; " + needed_text(tol, needed[ctrl], basis[ctrl]) if rb.any() else "")
                    + f"; {int(r['ill'].sum())} stay ill-conditioned")
            for c in list(cache):  # this controller's runs are no longer needed
                if c[0] == ctrl:
                    del cache[c]
    finally:
        ahead.close()
    probes_out = []
    for ctrl in spec.controllers:
        cols, labels = probes[ctrl]
        r = report[ctrl]
        for i, lab in enumerate(labels):
            probes_out.append({
                "controller": ctrl, "probe": lab, "variation_id": int(cols["variation_id"][i]),
                "dev_um": _json_float(r["dev_um"][i]), "perturbation_spread_um": _json_float(r["spread_um"][i]),
                "ill_conditioned": bool(r["ill"][i]), "unstable": bool(r["unstable"][i]),
                "left_out_beyond": bool(r["later"][i]),
                "deep_dev_um": _json_float(r["deep_dev_um"][i]), "deep_spread_um": _json_float(r["deep_spread_um"][i]),
                "deep_rmse_diff_um": _json_float(r["deep_rmse_diff_um"][i]),
                "order_estimate": _json_float(r["order"][i]), "substeps_needed_estimate": _json_float(r["needed"][i]),
                "resolved": bool(r["resolved"][i]), "resolved_beyond": bool(r["resolved_beyond"][i]),
            })
    return {
        "substeps": max(chosen.values()), "substeps_by_controller": chosen,
        "tolerance_um": float(tol), "certified": all(certified.values()), "certified_by_controller": certified,
        "reference_factor": REF_FACTOR,
        "max_dev_um": {c: _json_float(max(np.max(np.where(~excluded[c] & ~report[c]["resolved"], report[c]["dev_um"], 0.0)),
                                          np.max(np.where(report[c]["resolved"], report[c]["deep_dev_um"], 0.0))))
                       for c in spec.controllers},
        "n_probes": {c: len(probes[c][1]) for c in spec.controllers},
        "n_ill_conditioned": {c: int(report[c]["ill"].sum()) for c in spec.controllers},
        "n_unstable": {c: int(report[c]["unstable"].sum()) for c in spec.controllers},
        # probes left out at a smaller count whose references agree at the chosen one, beyond the tolerance
        "n_left_out_beyond": {c: int(report[c]["later"].sum()) for c in spec.controllers},
        "left_out_beyond_max_um": {c: _json_float(report[c]["dev_um"][report[c]["later"]].max())
                                   if report[c]["later"].any() else None for c in spec.controllers},
        # left out by the 8n references, then judged against the float64 deep ones (module docstring)
        "deep_substeps": {c: _deep_count(chosen[c]) for c in spec.controllers},
        "n_resolved": {c: int(report[c]["resolved"].sum()) for c in spec.controllers},
        "n_resolved_beyond": {c: int(report[c]["resolved_beyond"].sum()) for c in spec.controllers},
        # the count that would bring them within the tolerance: measured at a count the check ran,
        # or extrapolated by their order between two of them (``substeps_needed_basis``)
        "substeps_needed_estimate": needed,
        "substeps_needed_basis": basis,
        "resolved_beyond_max_um": {c: _json_float(report[c]["deep_dev_um"][report[c]["resolved_beyond"]].max())
                                   if report[c]["resolved_beyond"].any() else None for c in spec.controllers},
        # the metric moves far less than the worst instant of the position (module docstring)
        "resolved_rmse_max_diff_um": {c: _json_float(report[c]["deep_rmse_diff_um"][report[c]["resolved"]].max())
                                      if report[c]["resolved"].any() else None for c in spec.controllers},
        "held_out": {c: verdict.get(c) for c in spec.controllers},
        "holdout_share": share_max,
        "perturbation": f"{REF_FACTOR}n+1 substeps against {REF_FACTOR}n", "sensors": "quantiser and sensor noise off", "seconds": round(time.perf_counter() - t0, 2),
        "probes": probes_out,
    }


def _needed_from(devs: dict, tol: float, deep: int):
    """(order, count per probe, basis) from deviations ``devs`` {count: (probes,) um} against the deep
    reference at ``deep`` substeps, of probes beyond ``tol`` at the smallest count.

    A probe within ``tol`` at some count no larger than a quarter of ``deep`` needs that count
    (measured; the basis says "measured" where one such count holds all of them). Otherwise its
    order p between the largest such count kb and the largest ka <= kb / 2 is extrapolated:
    kb (dev(kb) / tol)^(1/p), infinite where p < ``MIN_ORDER`` (in float32, rounding that no
    count removes). A quarter, because the deep reference's own error is then at most
    (1/4)^p of the count's; over the largest baseline the check offers, because a chattering probe
    converges slowest at the smallest counts (sweeps/monte_carlo.toml, benchmarks/RESULTS.md,
    session 33). ``basis``: {"measured": count} where one count holds them all, else
    {"counts": [ka, kb], "min_order": MIN_ORDER, "probes": N, "not_converging": M}, M of the N
    probes with no finite count; the caller's estimate is the largest finite one.
    """
    ks = sorted(k for k in devs if k <= deep // 4) or [min(devs)]
    kb = ks[-1]
    ka = max((k for k in ks if 2 * k <= kb), default=ks[0])
    n_probes = len(devs[kb])
    meas = np.full(n_probes, np.inf)
    for k in reversed(ks):
        meas = np.where(devs[k] <= tol, k, meas)
    with np.errstate(divide="ignore", invalid="ignore"):
        order = (np.log(devs[ka] / np.maximum(devs[kb], 1e-300)) / np.log(kb / ka) if kb > ka
                 else np.full(n_probes, np.nan))
        extra = np.where(order >= MIN_ORDER, kb * (np.maximum(devs[kb], tol) / tol) ** (1.0 / np.maximum(order, MIN_ORDER)),
                         np.inf)
    est = np.where(np.isfinite(meas), meas, extra)
    # measured only where one count holds every probe within (a probe's deviation need not fall
    # monotonically with the count)
    ok = [k for k in ks if (devs[k] <= tol).all()]
    basis = ({"measured": int(ok[0])} if ok else
             {"counts": [int(ka), int(kb)], "min_order": MIN_ORDER, "probes": int(n_probes),
              "not_converging": int(np.sum(~np.isfinite(est)))})
    return order, est, basis


def _rows_of(deep: dict, rows: slice) -> dict:
    """Some rows of a :func:`_deep_check` verdict (its arrays sliced, its scalars kept)."""
    return {k: (v[rows] if isinstance(v, np.ndarray) else v) for k, v in deep.items()}


def _deep_count(n: int) -> int:
    """The deep references' count for a chosen count n: at least ``DEEP_SUBSTEPS`` and twice 8n."""
    return max(DEEP_SUBSTEPS, 2 * REF_FACTOR * int(n))


def _float64(spec):
    return dataclasses.replace(spec, precision="float64")


def _compile_deep(spec, ctrl, cols, n, devices) -> None:
    """Compile the program :func:`_deep_check` runs for these rows at the chosen count n (its
    D and D + 1 share it: the count is a runtime value), now (the check's helper thread's job)."""
    from ..simulate import compile_ahead

    with jax.enable_x64(True):
        compile_ahead(*_probe_inputs(_float64(spec), ctrl, cols, _deep_count(n), devices, exact=True), devices,
                      PROBE_COMPILE)


def _deep_check(spec, ctrl, cols, y_n, rmse_n, n, tol, devices) -> dict:
    """Probes left out as ill-conditioned, judged against float64 references at D and D + 1 substeps.

    ``y_n``, ``rmse_n``: their positions and RMSEs [mm] at the chosen count n, in the spec's
    own precision. A probe
    whose two deep references agree within ``REF_MARGIN * tol`` is resolved: it converges,
    its 8n reference was merely too coarse (or, in float32, too rounded) to judge it, and
    its deviation is measured from the deep reference instead. One whose deep references
    still differ stays ill-conditioned. Float64 is switched on for these runs only
    (``jax.enable_x64`` as a context: no global state changes), so a float32 sweep's
    deviation includes its own rounding, as its rows do.
    """
    d = _deep_count(n)
    spec64 = _float64(spec)
    with jax.enable_x64(True):
        y_d, div_d, rmse_d = _run_full(spec64, ctrl, cols, d, devices, exact=True)
        y_p, _, _ = _run_full(spec64, ctrl, cols, d + 1, devices, exact=True)
    spread = _max_dev_um(y_d, y_p)
    return {"substeps": d, "spread_um": spread, "dev_um": _max_dev_um(y_n, y_d), "y": y_d,
            "rmse_diff_um": 1e3 * np.abs(np.asarray(rmse_n, np.float64) - rmse_d), "rmse_mm": rmse_d,
            "resolved": ~np.asarray(div_d, bool) & (spread <= REF_MARGIN * tol)}


def _gross_probes(spec, ctrl, cols, run_n, n, tol, devices) -> np.ndarray:
    """Probes whose RMSE at n is off from their float64 deep reference's by more than
    max(``tol``, ``GROSS_RTOL`` of it), where that reference converges (:func:`_deep_check`).

    Asked only of a count whose own 8n references judged no probe: the same max(1 um, 1 %) in
    RMSE by which the sweep's conditioning flags a row (``sweep.conditioning_columns``)."""
    y_n, _, rmse_n = run_n
    deep = _deep_check(spec, ctrl, cols, y_n, rmse_n, n, tol, devices)
    off = deep["rmse_diff_um"]
    # a run that diverges at n, where the deep pair converges, is off by more than any share
    return deep["resolved"] & (~np.isfinite(off) | (off > np.maximum(tol, GROSS_RTOL * 1e3 * deep["rmse_mm"])))


def _json_float(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def resolved(spec, substeps):
    """A copy of ``spec`` that runs at ``substeps`` (its identity, hash included, unchanged).

    ``substeps``: one count for every controller, or ``{controller: count}`` (the check's
    ``substeps_by_controller``), which must name each of the spec's controllers."""
    if isinstance(substeps, dict):
        missing = [c for c in spec.controllers if c not in substeps]
        if missing:
            raise ValueError(f"substeps by controller: no count for {', '.join(missing)}")
        return dataclasses.replace(spec, substeps_run={c: int(substeps[c]) for c in spec.controllers})
    return dataclasses.replace(spec, substeps_run=int(substeps))
