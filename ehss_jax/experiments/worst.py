"""Worst-case plant search: projected ascent of a controller's RMSE over the spec's uncertainty box.

Sampling finds the worst of what it happens to draw; the loop is differentiable, so a
climb can go to the worst plant in the box. The procedure, per controller:

1. **Box.** Every parameter the spec varies (its distributions and grid axes), over the
   box of :func:`accuracy.box`: a distribution's bounds, or its central 99.9 % where it is
   unbounded. The climb runs in the unit cube ``u``: a log-distributed parameter
   (``loguniform``, ``lognormal``, a ``logspace`` axis) is ``lo * (hi/lo)**u``, any other
   ``lo + u (hi - lo)``. Projection onto the box is a clip of ``u`` to [0, 1].
2. **Starts.** ``n_starts`` rows (plant, scenario): the dataset's worst distinct plants
   when a dataset is given (up to half of them, each on the scenario of its worst row,
   with the row's own noise), then scrambled Sobol' plants of the box cycled over the
   spec's scenarios, with noise of their own (sample ids after the spec's).
3. **Climb.** Each start climbs its own row's RMSE [mm]. The gradient is reverse mode
   through the checkpointed scan. The starts take turns between sensitivity windows
   (``windows_s``; default the whole run and 0.1 s): a window truncates the sensitivities
   (the remedy gradient tuning uses for loops near instability,
   :func:`ehss_jax.simulate.simulate`), and neither kind found every controller's worst
   plant on its own. A step moves ``eta`` along the gradient's sign
   from the row's best point so far (the sign step of projected gradient ascent: the
   gradient of an oscillating loop has a usable direction far more often than a usable
   magnitude); a step that raises the RMSE is kept and the next one is 1.5x as long, one
   that does not is dropped and the next is half as long (a per-row backtracking line
   search; the result never falls below the start).
4. **Divergence is a finding.** A row whose closed loop diverges during the climb is a
   destabilising plant: its climb stops there, and it is recorded with its parameters and
   its time of divergence.
5. **Confirmation.** Every found plant is re-simulated by the plain engine
   (:func:`ehss_jax.simulate.run_blocks`, the sweep's own program) on every scenario of
   the spec; the reported RMSE is that, not the climb's.
6. **Cost** in closed loops (forward-pass equivalents): every value-and-gradient of a row
   counts the measured ratio of a gradient batch's wall time to a forward batch's (about
   9 on a 2-core CPU for a few dozen rows), and every confirmation run one. The nominal
   price of reverse mode, ``GRAD_COST`` (a checkpointed forward, its recomputation and the
   adjoint sweep), gives the figure ``closed_loops_spent_nominal`` beside it.

Assumptions: the controllers keep the spec's gains and nominal model (a robustness study
of fixed designs); the noise of a row is a function of its identity (``row_key``), so a
climb sees a fixed noise draw and its final metric is reproducible.
"""

from __future__ import annotations

import datetime
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .._version import __version__
from ..simulate import TRAJ_FIELDS, evaluate, run_blocks
from .accuracy import box as spec_box
from .sampling import unit_design
from .schema import RATIO_FIELD, SpecError
from .spec import Spec
from .tune import divisor_near
from .variations import column_names, rows, setup_from_columns

GRAD_COST = 4.0
LOG_KINDS = ("loguniform", "lognormal", "logspace")
RECORD_EVERY = 10  # trajectory decimation of the confirmed worst rows (10 ms at 1 kHz)


@dataclass(frozen=True)
class Box:
    """The uncertain parameters: paths, bounds and which are climbed in log space."""

    paths: tuple
    lo: np.ndarray
    hi: np.ndarray
    log: np.ndarray

    def values(self, u):
        """{path: value} at unit-cube points u (n, d); numpy or jax."""
        xp = jnp if isinstance(u, jax.Array) else np
        out = {}
        for j, p in enumerate(self.paths):
            lo, hi = float(self.lo[j]), float(self.hi[j])
            if self.log[j]:
                v = lo * xp.exp(u[:, j] * math.log(hi / lo))
            else:
                v = lo + u[:, j] * (hi - lo)
            # exp rounds the ends a few ulps outside the box; the traced path keeps its gradient there
            out[p] = np.clip(v, lo, hi) if xp is np else v
        return out

    def unit(self, cols: dict) -> np.ndarray:
        """Unit-cube coordinates of the plants in ``cols`` (clipped into the box)."""
        u = np.empty((len(cols[self.paths[0]]), len(self.paths)))
        for j, p in enumerate(self.paths):
            v = np.asarray(cols[p], dtype=float)
            lo, hi = self.lo[j], self.hi[j]
            u[:, j] = np.log(v / lo) / math.log(hi / lo) if self.log[j] else (v - lo) / (hi - lo)
        return np.clip(u, 0.0, 1.0)


def uncertain_box(spec: Spec) -> Box:
    """The box of the spec's uncertain parameters (distributions and grid axes).

    Raises:
        SpecError: when the spec varies nothing (there is no box to search).
    """
    bx = {p: b for p, b in spec_box(spec).items() if b[1] > b[0]}
    if not bx:
        raise SpecError(f"spec {spec.name!r} has no uncertain parameters: a worst-case search needs "
                        "distributions under [params] or grid axes to climb over")
    kinds = {p: d.kind for p, d in spec.dists}
    for _, grids in spec.blocks:
        for p, k, _ in grids:
            kinds.setdefault(p, k)
    paths = tuple(sorted(bx))
    lo = np.array([bx[p][0] for p in paths])
    hi = np.array([bx[p][1] for p in paths])
    log = np.array([kinds.get(p) in LOG_KINDS and bx[p][0] > 0 for p in paths])
    return Box(paths, lo, hi, log)


def _with_ratio(cols: dict) -> dict:
    if RATIO_FIELD in cols:  # Fs follows Fc and the ratio, as in the variation table
        cols = {**cols, "friction.Fs": cols["friction.Fc"] * cols[RATIO_FIELD]}
    return cols


def templates(spec: Spec, controller: str) -> dict:
    """{scenario index: the parameter columns of one row of that scenario} (the non-box fields)."""
    ci = spec.controllers.index(controller)
    per = spec.rows_per_controller
    out = {}
    for si in range(len(spec.scenarios)):
        r = ci * per + si * spec.n_plants
        out[si] = rows(spec, r, r + 1)
    return out


def _template_columns(temps: dict, names, scen: np.ndarray, dtype) -> dict:
    """The columns ``names`` of rows on scenarios ``scen`` (n,), from the scenarios' template rows."""
    return {k: np.concatenate([temps[int(s)][k] for s in scen]).astype(dtype) for k in names}


def _columns(spec: Spec, box: Box, u, scen: np.ndarray, temps: dict, dtype):
    """Parameter columns of rows at unit points u (n, d) on scenarios ``scen`` (n,)."""
    cols = _template_columns(temps, column_names(spec), scen, dtype)
    cols.update({p: v.astype(dtype) for p, v in box.values(u).items()})
    return _with_ratio(cols)


class Climb:
    """The compiled pieces of one controller's climb: value-and-gradient and forward value of rows."""

    def __init__(self, spec: Spec, controller: str, box: Box):
        self.spec, self.ctrl, self.box = spec, controller, box
        self.dtype = np.float64 if spec.precision == "float64" else np.float32
        n_steps = spec.n_steps
        ck = divisor_near(n_steps, math.sqrt(n_steps))
        self.config = spec.config(controller)._replace(checkpoint_every=ck)
        self.temps = templates(spec, controller)

        def rmse(u, scen_cols, sids, cids, seed, window):
            cols = {**scen_cols, **{p: v.astype(self.dtype) for p, v in box.values(u).items()}}
            setup = setup_from_columns(_with_ratio(cols), controller)
            m = evaluate(controller, self.config, (setup.gains(controller), setup.params, setup.scenario, setup.model),
                         sids, cids, seed, window=window).metrics
            return m.rmse_mm, m

        def vg(u, scen_cols, sids, cids, seed, window):
            def total(u):
                r, m = rmse(u, scen_cols, sids, cids, seed, window)
                return jnp.sum(jnp.where(m.diverged, 0.0, r)), m
            (_, m), g = jax.value_and_grad(total, has_aux=True)(u)
            return m, jnp.where(jnp.isfinite(g), g, 0.0)

        # the window is a runtime argument: one program serves every window (and the whole run)
        self._vg = jax.jit(vg)
        self._fwd = jax.jit(lambda u, c, s, i, seed: rmse(u, c, s, i, seed, None)[0])

    def window_samples(self, window_s: float | None) -> int:
        """A window in samples; None (or one as long as the run) cuts nothing."""
        return self.spec.n_steps if window_s is None else max(1, int(round(window_s * self.spec.rate)))

    def scenario_columns(self, scen: np.ndarray) -> dict:
        names = [k for k in column_names(self.spec) if k not in self.box.paths]
        return {k: jnp.asarray(v) for k, v in _template_columns(self.temps, names, scen, self.dtype).items()}

    def value_and_grad(self, u, scen_cols, sids, cids, seed, window: int):
        m, g = self._vg(jnp.asarray(u, self.dtype), scen_cols, sids, cids, seed, jnp.int32(window))
        return {k: np.asarray(v) for k, v in m._asdict().items()}, np.asarray(g, dtype=float)

    def measured_cost(self, u, scen, sids, seed) -> float:
        """Wall time of one value-and-gradient of these rows over one forward pass of them (both compiled)."""
        args = (jnp.asarray(u, self.dtype), self.scenario_columns(scen), jnp.asarray(sids, jnp.int32),
                jnp.asarray(scen, jnp.int32), seed)
        w = jnp.int32(self.spec.n_steps)
        jax.block_until_ready(self._fwd(*args))  # compile
        jax.block_until_ready(self._vg(*args, w))
        t = time.perf_counter(); jax.block_until_ready(self._fwd(*args)); tf = time.perf_counter() - t
        t = time.perf_counter(); jax.block_until_ready(self._vg(*args, w)); tg = time.perf_counter() - t
        return tg / max(tf, 1e-9)


def ascend(climb: Climb, u0: np.ndarray, scen: np.ndarray, sids: np.ndarray, seed: int, steps: int,
           window: int, labels=None, eta0: float = 0.25, eta_max: float = 0.5, log=None):
    """Projected sign ascent with per-row backtracking (module docstring, item 3).

    Args:
        window: the gradients' sensitivity window in samples (the run's length: no truncation).
        labels: the rows' start numbers in the path records (default 0..n-1).

    Returns (best u, best RMSE, start metrics, path records, times of divergence, calls).
    """
    n = len(u0)
    labels = np.arange(n) if labels is None else np.asarray(labels)
    cols = climb.scenario_columns(scen)
    sids_j, cids_j = jnp.asarray(sids, jnp.int32), jnp.asarray(scen, jnp.int32)
    m, g = climb.value_and_grad(u0, cols, sids_j, cids_j, seed, window)
    calls = 1
    start = m
    f = np.where(m["diverged"], np.inf, m["rmse_mm"]).astype(float)
    best_u, best_f, best_g = u0.copy(), f.copy(), g.copy()
    eta = np.full(n, eta0)
    done = m["diverged"].astype(bool).copy()
    t_div = np.where(done, m["t_diverge"], np.nan)
    path = [{"start": int(labels[i]), "step": 0, "window": int(window), "rmse_mm": float(f[i]), "accepted": True, "eta": eta0,
             **{f"u.{p}": float(u0[i, j]) for j, p in enumerate(climb.box.paths)}} for i in range(n)]
    for k in range(1, steps + 1):
        if done.all():
            break
        cand = np.clip(best_u + eta[:, None] * np.sign(best_g), 0.0, 1.0)
        cand[done] = best_u[done]
        m, g = climb.value_and_grad(cand, cols, sids_j, cids_j, seed, window)
        calls += 1
        div = m["diverged"].astype(bool) & ~done
        f = np.where(m["diverged"], np.inf, m["rmse_mm"]).astype(float)
        up = (f > best_f) & ~done
        best_u[up], best_f[up], best_g[up] = cand[up], f[up], g[up]
        t_div[div] = m["t_diverge"][div]
        eta = np.where(done, eta, np.where(up, np.minimum(eta * 1.5, eta_max), eta * 0.5))
        for i in np.flatnonzero(~done):
            path.append({"start": int(labels[i]), "step": k, "window": int(window), "rmse_mm": float(f[i]), "accepted": bool(up[i]),
                         "eta": float(eta[i]), **{f"u.{p}": float(cand[i, j]) for j, p in enumerate(climb.box.paths)}})
        done |= div
        if log:
            log(f"  step {k}: best RMSE max {np.max(np.where(np.isfinite(best_f), best_f, -1)):.4g} mm, "
                f"{int(done.sum())} diverged, median step {np.median(eta):.3g}")
    return best_u, best_f, start, path, t_div, calls


# --- the command: starts, climbs, confirmation, outputs --------------------------------------


def read_dataset(dataset, spec: Spec, box: Box) -> "pd.DataFrame":  # noqa: F821
    """The rows of a sweep dataset made from this very spec (its hash: same box, gains and runs).

    Raises:
        SpecError: the dataset is missing, or was made from another spec or other gains.
    """
    import pandas as pd

    from . import store

    d = Path(dataset)
    ident = store.read_identity(d)
    if ident is None or not any(d.glob("part-*.parquet")):
        raise SpecError(f"--dataset {d}: not a sweep dataset (no _dataset.json and part-*.parquet there)")
    if ident.get("spec_hash") != spec.hash:
        raise SpecError(f"--dataset {d}: made from spec {ident.get('name')!r} with hash {ident.get('spec_hash')}, "
                        f"not this spec ({spec.name!r}, hash {spec.hash}); the box, gains or runs differ "
                        "(a dataset run with --gains needs the same --gains here)")
    cols = ["controller", "sample_id", "scenario_index", "rmse_mm", "diverged", *box.paths]
    df = pd.read_parquet(d, columns=cols)
    df.attrs["accuracy"] = ident.get("accuracy")
    return df


def _dataset_starts(df, controller: str, k: int):
    """The k worst distinct plants of the controller's rows (a diverged row is the worst), each on
    the scenario of its worst row."""
    g = df[df["controller"] == controller]
    key = np.where(g["diverged"].to_numpy(), np.inf, g["rmse_mm"].fillna(np.inf).to_numpy())
    g = g.assign(_key=key).sort_values("_key", ascending=False, kind="stable")
    return g.drop_duplicates("sample_id").head(k)


def _sampled(df, controller: str) -> dict:
    g = df[df["controller"] == controller]
    fin = g["rmse_mm"][~g["diverged"]]
    return {"sampled_worst_rmse_mm": float(fin.max()) if len(fin) else None,
            "sampled_diverged": int(g["diverged"].sum()), "sampled_closed_loops": int(len(g))}


WINDOWS_S = (None, 0.1)


def run_worst(spec: Spec, controllers=None, dataset=None, n_starts: int = 24, steps: int = 10,
              windows_s=WINDOWS_S, out_dir=None, log=print, quiet: bool = False) -> list[dict]:
    """Climb to each controller's worst plant in the spec's box; confirm; write the outputs.

    Writes to ``out_dir`` (default ``results/worst/<spec name>``): ``found.parquet`` (one row
    per start: start and found plant, the climb's and the confirmed metrics),
    ``confirmed.parquet`` (every found plant on every scenario, re-simulated),
    ``path.parquet`` (every climb step), ``trajectories.parquet`` (the worst found rows'
    tracking) and ``summary.json``. Each file is written atomically; the summary last.

    Args:
        windows_s: the gradients' sensitivity windows [s] (None: the whole run); start i climbs
            with window ``windows_s[i % len(windows_s)]``. Neither kind wins everywhere on
            sweeps/monte_carlo.toml: whole-run gradients found the worst PID plant (16.9 mm
            against 8.1 mm with 0.1 s windows), windowed ones the worst w/FC plant (5.5 mm
            against 3.3 mm); benchmarks/RESULTS.md.

    Returns one summary dict per controller (the CLI prints each as a JSON line).
    """
    import pandas as pd

    from . import accuracy
    from .table import write_parquet
    from .store import atomic_write_bytes

    controllers = list(spec.controllers if controllers is None else controllers)
    box = uncertain_box(spec)
    df = read_dataset(dataset, spec, box) if dataset is not None else None
    if spec.substeps == "auto":  # the dataset's own count, so found and sampled are computed alike
        acc = df.attrs.get("accuracy") if df is not None else None
        if not acc:
            acc = accuracy.choose_substeps(spec, log=None if quiet else log)
        spec = accuracy.resolved(spec, acc.get("substeps_by_controller") or acc["substeps"])
    n_scen = len(spec.scenarios)
    first_free = spec.n_samples * spec.n_grid  # sample ids after the spec's own: noise of their own
    dtype = np.float64 if spec.precision == "float64" else np.float32
    found_rows, confirmed_rows, path_rows, traj_rows, summaries = [], [], [], [], []
    for ctrl in controllers:
        t0 = time.perf_counter()
        starts_u, scen, sids, kinds = [], [], [], []
        if df is not None:
            top = _dataset_starts(df, ctrl, n_starts // 2)
            starts_u.append(box.unit({p: top[p].to_numpy() for p in box.paths}))
            scen += top["scenario_index"].astype(int).tolist()
            sids += top["sample_id"].astype(int).tolist()
            kinds += ["dataset"] * len(top)
        n_q = n_starts - len(kinds)
        if n_q:
            starts_u.append(unit_design("sobol", n_q, len(box.paths), spec.seed + 104_729))
            scen += [j % n_scen for j in range(n_q)]
            sids += [first_free + j for j in range(n_q)]
            kinds += ["sobol"] * n_q
        u0 = np.concatenate(starts_u)
        scen, sids = np.array(scen), np.array(sids)
        climb = Climb(spec, ctrl, box)
        if not quiet:
            log(f"worst {ctrl}: {len(u0)} starts ({kinds.count('dataset')} from the dataset), {steps} steps, "
                f"{len(box.paths)} parameters, windows " + ", ".join("whole run" if w is None else f"{w:g} s"
                                                                     for w in windows_s))
        n = len(u0)
        best_u, best_f, t_div = np.empty_like(u0), np.empty(n), np.full(n, np.nan)
        start_m, path, row_grads = {}, [], 0
        for w_i, w in enumerate(windows_s):
            idx = np.arange(w_i, n, len(windows_s))
            if not len(idx):
                continue
            bu, bf, st, pth, td, calls = ascend(climb, u0[idx], scen[idx], sids[idx], spec.seed, steps,
                                                climb.window_samples(w), labels=idx, log=None if quiet else log)
            best_u[idx], best_f[idx], t_div[idx] = bu, bf, td
            for k, v in st.items():
                start_m.setdefault(k, np.empty(n, dtype=v.dtype))[idx] = v
            path += pth
            row_grads += calls * len(idx)
        climb_s = time.perf_counter() - t0
        g0 = np.arange(0, n, len(windows_s))  # a group's shape: the compiled one
        grad_cost_measured = climb.measured_cost(u0[g0], scen[g0], sids[g0], spec.seed)

        # confirmation: every found plant on every scenario, by the sweep's own program; it
        # records the trajectories too (a few MB), so the report's tracking needs no other run
        rep_u, rep_s = np.repeat(best_u, n_scen, axis=0), np.tile(np.arange(n_scen), n)
        rep_sid = np.repeat(sids, n_scen)
        cols = _columns(spec, box, rep_u, rep_s, climb.temps, dtype)
        m = _run(spec, ctrl, cols, rep_sid, rep_s, record_every=divisor_near(spec.n_steps, RECORD_EVERY))
        recorded = m.pop("trajectory")
        conf = pd.DataFrame({"controller": ctrl, "start": np.repeat(np.arange(n), n_scen), "sample_id": rep_sid,
                             "scenario_index": rep_s, "scenario": [spec.scenarios[s][0] for s in rep_s],
                             **{k: np.asarray(v) for k, v in m.items()},
                             **{p: np.asarray(cols[p], dtype=float) for p in (*box.paths, *(["friction.Fc", "friction.Fs"]
                                if RATIO_FIELD in box.paths and "friction.Fc" not in box.paths else
                                ["friction.Fs"] if RATIO_FIELD in box.paths else []))}})
        confirmed_rows.append(conf)
        here = conf[conf["scenario_index"].to_numpy() == np.repeat(scen, n_scen)].set_index("start").reindex(range(n))
        # each found plant's worst row (a diverged row is the worst), worst plants first
        ranked = conf.assign(_k=np.where(conf["diverged"], np.inf, conf["rmse_mm"])) \
            .sort_values("_k", ascending=False, kind="stable").drop_duplicates("start")
        worst_of = ranked.set_index("start").reindex(range(n))
        start_vals, found_vals = box.values(u0), box.values(best_u)
        fr = pd.DataFrame({
            "controller": ctrl, "start": np.arange(n), "start_kind": kinds, "sample_id": sids,
            "scenario_index": scen, "scenario": [spec.scenarios[s][0] for s in scen],
            "window_s": [windows_s[i % len(windows_s)] for i in range(n)],
            "start_rmse_mm": np.asarray(start_m["rmse_mm"], dtype=float),
            "start_diverged": np.asarray(start_m["diverged"], dtype=bool),
            "climb_rmse_mm": np.where(np.isfinite(best_f), best_f, np.nan),
            "climb_diverged": ~np.isfinite(best_f), "climb_t_diverge": t_div,
            "found_rmse_mm": here["rmse_mm"].to_numpy(), "found_diverged": here["diverged"].to_numpy(),
            "found_t_diverge": here["t_diverge"].to_numpy(),
            "worst_scenario": worst_of["scenario"].to_numpy(), "worst_scenario_rmse_mm": worst_of["rmse_mm"].to_numpy(),
            "worst_scenario_diverged": worst_of["diverged"].to_numpy(),
            **{f"start.{p}": np.asarray(v, dtype=float) for p, v in start_vals.items()},
            **{p: np.asarray(v, dtype=float) for p, v in found_vals.items()},
        })
        found_rows.append(fr)
        pth = pd.DataFrame(path)
        vals = box.values(pth[[f"u.{p}" for p in box.paths]].to_numpy())
        path_rows.append(pth.assign(controller=ctrl, **{p: v for p, v in vals.items()}))

        # the tracking of the worst found rows (distinct plants), for the report
        sel = ranked.head(N_TRAJ).index.to_numpy()
        for i in sel:
            traj = recorded[i]
            traj_rows.append(pd.DataFrame({"controller": ctrl, "start": int(conf["start"].iloc[i]),
                                           "scenario": conf["scenario"].iloc[i],
                                           **{f: traj[:, c] for c, f in enumerate(TRAJ_FIELDS)}}))

        confirm_loops = len(conf)
        spent = row_grads * grad_cost_measured + confirm_loops
        div_conf = conf[conf["diverged"]]
        fin_rmse = conf["rmse_mm"][~conf["diverged"]]
        summary = {
            "controller": ctrl, "found_worst_rmse_mm": float(fin_rmse.max()) if len(fin_rmse) else None,
            "found_destabilising": int(div_conf["start"].nunique()),
            "found_worst_scenario": (conf.loc[fin_rmse.idxmax(), "scenario"] if len(fin_rmse) else None),
            "start_worst_rmse_mm": float(np.nanmax(np.where(start_m["diverged"], np.nan, start_m["rmse_mm"]))),
            **(_sampled(df, ctrl) if df is not None else {}),
            "closed_loops_spent": float(spent),
            "closed_loops_spent_nominal": float(row_grads * GRAD_COST + confirm_loops), "grad_cost_nominal": GRAD_COST,
            "grad_cost_measured": grad_cost_measured, "starts": int(n), "starts_from_dataset": kinds.count("dataset"),
            "steps": int(steps), "row_gradients": int(row_grads), "windows_s": list(windows_s), "wall_s": round(climb_s, 2),
        }
        if df is not None and summary["sampled_closed_loops"]:
            summary["spent_share_of_sample"] = spent / summary["sampled_closed_loops"]
            s_w = summary["sampled_worst_rmse_mm"]
            summary["found_at_least_sampled"] = bool(summary["found_destabilising"] > 0 or (
                summary["found_worst_rmse_mm"] is not None and s_w is not None and summary["found_worst_rmse_mm"] >= s_w))
        summaries.append(summary)

    out_dir = Path(out_dir) if out_dir else Path("results") / "worst" / spec.name
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = {"kind": "worst_case", "spec": spec.text, "spec_name": spec.name, "spec_hash": spec.hash,
            "substeps": spec.run_substeps, "substeps_by_controller": spec.substeps_by_controller,
            "precision": spec.precision, "dataset": str(dataset) if dataset else None,
            "box": {p: [float(box.lo[j]), float(box.hi[j]), "log" if box.log[j] else "linear"]
                    for j, p in enumerate(box.paths)},
            "ehss_jax": __version__, "jax": jax.__version__, "date": datetime.date.today().isoformat()}
    write_parquet(pd.concat(found_rows, ignore_index=True), out_dir / "found.parquet", meta)
    write_parquet(pd.concat(confirmed_rows, ignore_index=True), out_dir / "confirmed.parquet", meta)
    write_parquet(pd.concat(path_rows, ignore_index=True), out_dir / "path.parquet", meta)
    write_parquet(pd.concat(traj_rows, ignore_index=True), out_dir / "trajectories.parquet", meta)
    atomic_write_bytes(out_dir / "summary.json", (json.dumps({**meta, "controllers": summaries}, indent=2,
                                                             default=_json_default) + "\n").encode())
    return summaries


N_TRAJ = 3  # tracking figures of the worst found plants per controller


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.bool_):
        return bool(x)
    raise TypeError(type(x))


def _run(spec: Spec, ctrl: str, cols: dict, sids, scen, record_every: int = 0) -> dict:
    """Rows through the plain engine (the sweep's block program), numpy out."""
    config = spec.config(ctrl)._replace(record_every=record_every)
    setup = setup_from_columns({k: np.asarray(v) for k, v in cols.items()}, ctrl)
    batch = (setup.gains(ctrl), setup.params, setup.scenario, setup.model)
    res = run_blocks(ctrl, config, batch, np.asarray(sids, np.int32), np.asarray(scen, np.int32), spec.seed,
                     block=len(sids))
    out = {k: np.asarray(v) for k, v in res.metrics._asdict().items()}
    if record_every:
        out["trajectory"] = np.asarray(res.trajectory)
    return out
