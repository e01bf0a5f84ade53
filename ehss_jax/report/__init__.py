"""Robustness report: sweep datasets and tuning results -> a self-contained HTML folder with PNG figures.

``build_report(inputs, out_dir)`` accepts any dataset directory the sweep engine writes
(``_dataset.json`` + parts) and any tuning output directory (``summary.json`` +
``history.parquet``). Sections appear when their data does: Table 2 beside the paper
(from datasets of nominal rows), tracking over time (from recorded trajectories), robustness maps of 2-D grids, Monte Carlo
distributions and yield, rank-correlation sensitivity, tuning curves, provenance. The
folder holds ``index.html``, the PNGs and the Parquet files behind its tables; nothing
is fetched from a network.
"""

from __future__ import annotations

import datetime
import html
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from ..model.controllers import LABELS
from ..experiments.spec import SCHEMA_VERSION, needed_text, substeps_text
from . import _figures as fig

REQUIRED_COLUMNS = ("variation_id", "sample_id", "controller", "scenario", "rmse_mm", "diverged")


class ReportError(ValueError):
    """An input is not a dataset or tuning result this report understands (exit 2)."""


def classify(path: Path) -> tuple[str, dict]:
    """('sweep', identity), ('tune', summary), ('worst', summary) or ('identify', identified.json);
    raises :class:`ReportError` otherwise."""
    path = Path(path)
    if not path.is_dir():
        raise ReportError(f"'{path}' is not a directory")
    if (path / "_dataset.json").is_file():
        ident = json.loads((path / "_dataset.json").read_text())
        if ident.get("schema_version") != SCHEMA_VERSION:
            raise ReportError(f"'{path}': dataset schema version {ident.get('schema_version')!r}, this report "
                              f"reads version {SCHEMA_VERSION}")
        parts = sorted(path.glob("part-*.parquet"))
        if not parts:
            raise ReportError(f"'{path}': the dataset has no part files yet (run the sweep first)")
        import pyarrow.parquet as pq

        cols = set(pq.read_schema(parts[0]).names)
        missing = [c for c in REQUIRED_COLUMNS if c not in cols]
        if missing:
            raise ReportError(f"'{path}': schema mismatch, columns missing: {', '.join(missing)}")
        return "sweep", ident
    if (path / "identified.json").is_file() and (path / "fit.parquet").is_file():
        res = json.loads((path / "identified.json").read_text())
        if res.get("kind") != "identification" or "params" not in res:
            raise ReportError(f"'{path}': identified.json is not an identification result")
        return "identify", res
    if (path / "summary.json").is_file() and (path / "found.parquet").is_file():
        summary = json.loads((path / "summary.json").read_text())
        if summary.get("kind") != "worst_case" or "controllers" not in summary:
            raise ReportError(f"'{path}': found.parquet without a worst-case summary.json")
        return "worst", summary
    if (path / "summary.json").is_file() and (path / "history.parquet").is_file():
        summary = json.loads((path / "summary.json").read_text())
        for k in ("controller", "gains_before", "gains_after", "loss_before", "loss_after"):
            if k not in summary:
                raise ReportError(f"'{path}': tuning summary lacks '{k}'")
        return "tune", summary
    raise ReportError(f"'{path}' is neither a sweep dataset (_dataset.json), a tuning result (summary.json and "
                      "history.parquet), a worst-case search (summary.json and found.parquet) nor an "
                      "identification (identified.json and fit.parquet)")


# --- HTML helpers ------------------------------------------------------------------


def _e(x) -> str:
    return html.escape(str(x))


def _fmt(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    try:
        f = float(v)
    except (TypeError, ValueError):
        return _e(v)
    if math.isnan(f):
        return "&ndash;"
    return f"{f:.4g}"


def _table(df: pd.DataFrame, table_id: str, raw_cols: tuple = ()) -> str:
    """HTML table; numeric cells carry their full value in data-value for machine checks."""
    head = "".join(f"<th>{_e(c)}</th>" for c in df.columns)
    body = []
    for _, r in df.iterrows():
        cells = []
        for c in df.columns:
            v = r[c]
            num = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
            attr = f' data-col="{_e(c)}" data-value="{float(v)!r}"' if num else f' data-col="{_e(c)}"'
            cells.append(f"<td{attr}>{_fmt(v)}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return (f'<div class="tw"><table id="{_e(table_id)}"><thead><tr>{head}</tr></thead>'
            f'<tbody>{"".join(body)}</tbody></table></div>')


def _img(name: str, alt: str) -> str:
    return f'<figure><img src="{_e(name)}" alt="{_e(alt)}"><figcaption>{_e(alt)}</figcaption></figure>'


CSS = """body{font-family:system-ui,sans-serif;max-width:1150px;margin:2em auto;padding:0 1em;color:#222}
h1{font-size:1.6em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;font-size:.85em;margin:.6em 0}td,th{border:1px solid #ddd;padding:.25em .5em;
text-align:right}th{background:#f3f3f3}td[data-col=controller],td[data-col=scenario]{text-align:left}
figure{display:inline-block;margin:.5em}img{max-width:100%}figcaption{font-size:.8em;color:#555}
.held{color:#2a7a2a}.nothold{color:#b22}pre{background:#f7f7f7;padding:.6em;overflow-x:auto;font-size:.8em}
nav a{margin-right:1em}.tw{overflow-x:auto;max-width:100%}"""


# --- sections ------------------------------------------------------------------------


def is_table(ident: dict) -> bool:
    """A dataset of nominal rows only (no grid axis, no distribution): Table 2's kind."""
    return not ident.get("distributions") and not any(b["axes"] for b in ident.get("grid_blocks", [])) and \
        ident.get("n_samples", 1) == 1


def _label(path: Path, ident: dict) -> str:
    return ident["name"] if path.name == ident["name"] else f"{ident['name']} ({path.name})"


def _table2_section(path: Path, ident: dict, df: pd.DataFrame, out: Path) -> str:
    from ..experiments.table import ordering, paper_columns

    label = _label(path, ident)
    key = f"table2_{path.name}"
    t2 = paper_columns(df)
    t2.to_parquet(out / f"{key}.parquet", index=False)
    meta = _part_meta(path)
    show = t2[["scenario", "controller", "ptp_mm", "paper_ptp_mm", "mse_mm2", "paper_mse_mm2", "rmse_mm",
               "paper_rmse_mm", "me_mm", "paper_me_mm", "sigma_mm", "paper_sigma_mm"]].copy()
    show["controller"] = show["controller"].map(LABELS)
    parts = [f'<h2 id="table2-{_e(path.name)}">Table 2 in simulation: {_e(label)}</h2>',
             f"<p>The rows of dataset <code>{_e(path)}</code> ({_e(meta.get('precision'))}, seed "
             f"{_e(meta.get('seed'))}; the same numbers as <code>ehss table</code> with its settings), ours "
             "beside the paper's experimental numbers.</p>", _table(show, key)]
    if {"pid", "bsc", "wfc"} <= set(df["controller"]):
        verdict = ordering(t2)
        parts.append("<p>The paper's claim RMSE(PID) &gt; RMSE(BSC) &gt; RMSE(w/FC), per scenario:</p><ul>" + "".join(
            f'<li class="{"held" if v else "nothold"}">{_e(s)}: ordering {"holds" if v else "does not hold"}</li>'
            for s, v in verdict.items()) + f"</ul><p>Held in {sum(verdict.values())} of {len(verdict)} scenarios.</p>")
    return "\n".join(parts)


def _tracking_section(path: Path, ident: dict, df: pd.DataFrame, out: Path) -> str:
    from ..experiments.store import read_trajectories
    from ..model.scenarios import DESCRIPTIONS

    tr = read_trajectories(path)
    if tr is None:
        return ""
    figs = []
    for sid, g in tr.groupby("scenario", sort=False):
        traj = {c: {f: h[f].to_numpy() for f in ("t", "x1d", "y", "e")} for c, h in g.groupby("controller", sort=False)}
        figs.append(fig.tracking(traj, f"tracking_{path.name}_{sid}.png", f"{DESCRIPTIONS.get(sid, sid)} ({sid})", out))
    every = _part_meta(path / "_trajectories").get("record_every")
    return (f'<h2 id="tracking-{_e(path.name)}">Tracking and error over time: {_e(_label(path, ident))}</h2>'
            f"<p>The recorded trajectories of the same rows (every {_e(every)} samples; in "
            f"<code>{_e(path)}/_trajectories/</code>), as in the paper's Figures 2 to 4.</p>"
            + "".join(_img(f, f"tracking {f[:-4]}") for f in figs))


def _part_meta(path: Path) -> dict:
    import pyarrow.parquet as pq

    return json.loads(pq.read_schema(sorted(path.glob("part-*.parquet"))[0]).metadata[b"ehss"])


def _varied(ident: dict) -> list[tuple[str, str]]:
    """[(param, kind)] of every varied parameter (grid axes and distributions)."""
    out = []
    for b in ident.get("grid_blocks", []):
        for a in b["axes"]:
            out.append((a["param"], a["kind"]))
    for d in ident.get("distributions", []):
        out.append((d["param"], d["dist"]))
    seen, uniq = set(), []
    for p, k in out:
        if p not in seen:
            seen.add(p)
            uniq.append((p, k))
    return uniq


def _maps_section(name: str, df: pd.DataFrame, ident: dict, out: Path) -> str:
    html_parts = []
    for b in ident.get("grid_blocks", []):
        if len(b["axes"]) != 2:
            continue
        sub = df[df["map"] == b["map"]] if b["map"] and "map" in df else df
        sc = sub["scenario"].iloc[0]
        sub = sub[sub["scenario"] == sc]
        x, y = (b["axes"][0]["param"], b["axes"][0]["kind"]), (b["axes"][1]["param"], b["axes"][1]["kind"])
        tag = f"{name}_{b['map'] or 'grid'}"
        figs = []
        ctrls = list(dict.fromkeys(sub["controller"]))
        for c in ctrls:
            figs.append(fig.heatmap(sub[sub.controller == c], x, y, "rmse_mm", f"{LABELS[c]}: RMSE, {sc}",
                                    f"map_{tag}_{c}.png", out))
        for a in ("pid", "bsc"):
            if a in ctrls and "wfc" in ctrls:
                figs.append(fig.heatmap(sub, x, y, "rmse_mm", f"RMSE ratio {LABELS[a]} / w/FC, {sc}",
                                        f"map_{tag}_{a}_over_wfc.png", out, ratio_of=(a, "wfc")))
        n_div = int(sub["diverged"].sum())
        html_parts.append(f"<h3>{_e(name)}: {_e(b['map'] or 'grid')} ({_e(x[0])} x {_e(y[0])}, scenario "
                          f"{_e(sc)})</h3><p>{len(sub)} runs, {n_div} diverged (black cells). Median RMSE per "
                          "cell; colour scales are logarithmic.</p>" + "".join(_img(f, f) for f in figs))
    if not html_parts:
        return ""
    return '<h2 id="maps">Robustness maps</h2>' + "".join(html_parts)


def _mc_summary(df: pd.DataFrame, spec_mm: float) -> list[dict]:
    out = []
    for c, g in df.groupby("controller", sort=False):
        ok = g.loc[~g["diverged"], "rmse_mm"]
        out.append({"controller": LABELS[c], "runs": len(g), "median_rmse_mm": ok.median(),
                    "p95_rmse_mm": ok.quantile(0.95), f"yield_at_{spec_mm:g}mm": (ok < spec_mm).sum() / len(g),
                    "diverged": int(g["diverged"].sum())})
    return out


def gain_set_of(df: pd.DataFrame) -> str | None:
    """The shipped gain set (``robust``, ``nominal``) every row of a dataset ran with, if one.

    Read from the rows' own gain columns (``pid.kp``, ...): the values the runs used, so a
    float32 run's are the set's values rounded to float32."""
    from ..experiments.gains import GAIN_SETS, shipped_gains

    def ran_with(c, g, ref):
        cols = [(f"{c}.{k}", v) for k, v in ref.get(c, {}).items()]
        return bool(cols) and all(col in g.columns and ((g[col] == v) | (g[col] == float(np.float32(v)))).all()
                                  for col, v in cols)

    for name in GAIN_SETS:
        ref = shipped_gains(name)
        if len(df) and all(ran_with(c, g, ref) for c, g in df.groupby("controller", sort=False)):
            return name
    return None


def _mc_section(path: Path, ident: dict, df: pd.DataFrame, gset: str | None, out: Path) -> str:
    if not ident.get("distributions"):
        return ""
    name, label = path.name, _label(path, ident)
    spec_mm = float(ident.get("rmse_spec_mm", 0.05))
    figs = [fig.cdf(df, f"{label}: RMSE distribution", f"cdf_{name}.png", out),
            fig.yield_curve(df, spec_mm, f"{label}: yield against the RMSE threshold", f"yield_{name}.png", out)]
    summary = pd.DataFrame(_mc_summary(df, spec_mm))
    varied = [p for p, _ in _varied(ident) if p in df.columns]
    keyed = df.assign(_key=df["rmse_mm"].fillna(np.inf))  # diverged runs are the worst
    worst = pd.concat([g.sort_values("_key", ascending=False, kind="stable").head(10)
                       for _, g in keyed.groupby("controller", sort=False)]).drop(columns="_key")
    cols = ["variation_id", "controller", "scenario", "rmse_mm", "diverged"] + varied
    worst = worst[cols].copy()
    worst["controller"] = worst["controller"].map(LABELS)
    worst.to_parquet(out / f"worst_{name}.parquet", index=False)
    return (f'<h2 id="mc-{_e(name)}">Monte Carlo: {_e(label)}</h2>'
            f"<p>{len(df)} runs over {df['sample_id'].nunique()} plant variations"
            + (f", with the <b>{_e(gset)}</b> gain set" if gset else ", with gains of its own (see provenance)")
            + ".</p>"
            + _table(summary, f"mc_summary_{name}") + "".join(_img(f, f) for f in figs)
            + "<h3>The ten worst variations per controller</h3>" + _table(worst, f"worst_{name}"))


def _mc_compare_section(group: list, out: Path) -> str:
    """Datasets of one Monte Carlo spec run with different gains: their CDFs on one figure."""
    name = group[0][1]["name"]
    spec_mm = float(group[0][1].get("rmse_spec_mm", 0.05))
    labelled = {}
    for path, ident, df, gset in group:
        label = gset or path.name
        labelled[label if label not in labelled else f"{label} ({path.name})"] = df
    f = fig.cdf_compare(labelled, f"{name}: RMSE distribution, gain sets compared", f"cdf_compare_{name}.png", out)
    rows = [{"gains": lab, **r} for lab, df in labelled.items() for r in _mc_summary(df, spec_mm)]
    return (f'<h2 id="mc-compare-{_e(name)}">Monte Carlo {_e(name)}: gain sets compared</h2>'
            f"<p>The same plants, scenarios and noise ({_e(', '.join(str(g[0]) for g in group))}), run with "
            "each gain set. Solid: the first listed; dashed and dotted: the others. Diverged runs count as "
            "beyond every threshold.</p>" + _table(pd.DataFrame(rows), f"mc_compare_{name}") + _img(f, f))


def _sensitivity_section(name: str, df: pd.DataFrame, ident: dict, out: Path) -> str:
    from scipy.stats import spearmanr

    varied = [p for p, _ in _varied(ident) if p in df.columns and df[p].nunique() > 1]
    if not varied:
        return ""
    corr = {}
    for c, g in df.groupby("controller", sort=False):
        r = g["rmse_mm"].fillna(np.inf).to_numpy()  # a diverged run ranks worst
        corr[c] = {p: spearmanr(g[p].to_numpy(), r).correlation for p in varied}
    corr = pd.DataFrame(corr).fillna(0.0)
    corr = corr.loc[corr.abs().max(axis=1).sort_values().index]
    f = fig.sensitivity(corr, f"{name}: which parameters drive RMSE", f"sensitivity_{name}.png", out)
    table = corr.iloc[::-1].reset_index().rename(columns={"index": "parameter", **LABELS})
    text = (f'<h2 id="sens-{_e(name)}">Sensitivity: {_e(name)}</h2><p>Spearman rank correlation between each '
            "varied parameter and RMSE (diverged runs rank worst), for any design.</p>"
            + _img(f, f) + _table(table, f"sensitivity_{name}"))
    return text + _sobol_part(name, df, ident, out)


def _sobol_part(name: str, df: pd.DataFrame, ident: dict, out: Path) -> str:
    """First-order and total Sobol indices when the sweep used a Saltelli design (no grid axes)."""
    from .sensitivity import sobol_indices

    dists = ident.get("distributions", [])
    if ident.get("design") != "saltelli" or not dists or any(b["axes"] for b in ident.get("grid_blocks", [])):
        return ('<p>Variance-based (Sobol) indices: sweep with <code>design = "saltelli"</code> under '
                "[sampling] (and no grid axes) to get them.</p>")
    d = len(dists)
    params = [x["param"] for x in dists]
    sc = df["scenario"].iloc[0]
    S, ST = {}, {}
    for c, g in df[df.scenario == sc].groupby("controller", sort=False):
        g = g.sort_values("sample_id")
        r = g["rmse_mm"].to_numpy(float)
        logr = np.log10(np.where(r > 0, r, np.nan))
        worst = np.nanmax(logr) if np.isfinite(logr).any() else 0.0
        f_out = np.where(np.isfinite(logr), logr, worst + 1.0)  # a diverged run: a decade beyond the worst
        s1, st = sobol_indices(f_out, d)
        S[c], ST[c] = dict(zip(params, s1)), dict(zip(params, st))
    S, ST = pd.DataFrame(S), pd.DataFrame(ST)
    order = ST.max(axis=1).sort_values().index
    figs = [fig.sensitivity(S.loc[order], f"{name}: first-order Sobol indices of log10 RMSE, {sc}",
                            f"sobol_first_{name}.png", out, xlabel="first-order index S_i", xlim=(-0.1, 1)),
            fig.sensitivity(ST.loc[order], f"{name}: total Sobol indices of log10 RMSE, {sc}",
                            f"sobol_total_{name}.png", out, xlabel="total index ST_i", xlim=(-0.1, 1))]
    both = pd.concat({"S": S, "ST": ST}, axis=1).loc[order[::-1]]
    both.columns = [f"{k} {LABELS.get(c, c)}" for k, c in both.columns]
    both = both.reset_index().rename(columns={"index": "parameter"})
    n_base = len(df[df.scenario == sc]) // max(1, df["controller"].nunique()) // (d + 2)
    return (f"<h3>Sobol indices ({_e(sc)})</h3><p>Saltelli design with {n_base} base points; "
            "estimators of Saltelli et al. (2010) on "
            "log10 RMSE (a diverged run counts as a decade beyond the worst finite one).</p>"
            + "".join(_img(x, x) for x in figs) + _table(both, f"sobol_{name}"))


def _tune_section(tunes: list, out: Path) -> str:
    if not tunes:
        return ""
    parts = ['<h2 id="tuning">Tuning</h2>']
    by_problem: dict = {}  # one comparison per problem: the same spec (hash) and controller
    for path, s in tunes:
        by_problem.setdefault((s["controller"], s.get("spec_hash")), []).append((path, s))
    per_ctrl = {}
    for (c, _), group in by_problem.items():
        per_ctrl[c] = per_ctrl.get(c, 0) + 1
    for (c, _), group in by_problem.items():
        methods = {s.get("method", "gradient") for _, s in group}
        if len(methods) > 1:  # a method comparison: validation against wall time, one line each
            spec = group[0][1].get("spec")
            tag = f"{c}" if per_ctrl[c] == 1 or not spec else f"{c}_{spec}"
            hists = {f"{s.get('method', 'gradient')} ({_fmt(s.get('validation_after'))})":
                     pd.read_parquet(p / "history.parquet") for p, s in group}
            f = fig.method_curves(hists, f"{LABELS[c]}: tuning methods, validation loss of the incumbent",
                                  f"methods_{tag}.png", out)
            parts.append(f"<h3>{_e(LABELS[c])}: methods compared" + (f" on {_e(spec)}" if spec else "")
                         + "</h3><p>Each method's best training point, "
                         "validated on held-out plants as it ran (same problem and budget).</p>" + _img(f, f))
    names = [p.name for p, _ in tunes]
    for path, s in tunes:
        hist = pd.read_parquet(path / "history.parquet")
        c = s["controller"]
        key = path.name if names.count(path.name) == 1 else f"{path.parent.name}_{path.name}"
        f = fig.loss_curves(hist, f"{LABELS[c]}: {s.get('loss', '')} loss", f"loss_{c}_{key}.png", out)
        g = pd.DataFrame({"gain": list(s["gains_after"]), "before": [s["gains_before"][k] for k in s["gains_after"]],
                          "after": list(s["gains_after"].values())})
        parts.append(f"<h3>{_e(LABELS[c])} ({_e(path.name)}, {_e(s.get('method', 'gradient'))})</h3><p>training loss {_fmt(s['loss_before'])} &rarr; "
                     f"{_fmt(s['loss_after'])}, validation {_fmt(s.get('validation_before'))} &rarr; "
                     f"{_fmt(s.get('validation_after'))} (best step {_e(s.get('best_step'))}), "
                     f"{_e(s.get('variations_spent'))} variations, {_fmt(s.get('wall_s'))} s.</p>"
                     + _img(f, f) + _table(g, f"gains_{c}_{key}"))
    return "".join(parts)


def _worst_section(worsts: list, out: Path) -> str:
    """Found against sampled worst cases, where the found plants sit in the box, their tracking."""
    if not worsts:
        return ""
    from ..model.scenarios import DESCRIPTIONS

    parts = ['<h2 id="worst-case">Worst case: climbed against sampled</h2>',
             "<p>Projected gradient ascent of each controller's RMSE over the spec's uncertainty box "
             "(<code>ehss worst</code>); every found plant is re-simulated on every scenario, and the "
             "figures below are those re-simulations. Closed loops count a gradient at its measured price "
             "in forward passes.</p>"]
    for path, s in worsts:
        key = path.name
        rows = []
        for c in s["controllers"]:
            rows.append({"controller": LABELS.get(c["controller"], c["controller"]),
                         "worst found RMSE [mm]": c.get("found_worst_rmse_mm"),
                         "on scenario": c.get("found_worst_scenario"),
                         "destabilising plants found": c.get("found_destabilising"),
                         "worst sampled RMSE [mm]": c.get("sampled_worst_rmse_mm", math.nan),
                         "sampled closed loops": c.get("sampled_closed_loops", math.nan),
                         "closed loops spent": c.get("closed_loops_spent"),
                         "share of the sample": c.get("spent_share_of_sample", math.nan),
                         "starts (from dataset)": f"{c.get('starts')} ({c.get('starts_from_dataset')})"})
        found = pd.read_parquet(path / "found.parquet")
        f1 = fig.worst_bars(s["controllers"], f"{s.get('spec_name')}: worst RMSE per controller",
                            f"worst_{key}.png", out)
        f2 = fig.box_positions(found, s["box"], "found plants in the box (marker size: RMSE)", f"worst_box_{key}.png", out)
        parts.append(f"<h3>{_e(s.get('spec_name'))} ({_e(path)})</h3><p>spec hash {_e(s.get('spec_hash'))}, "
                     f"{_e(s.get('precision'))}, {_e(substeps_text(s))} substeps"
                     + (f", starts from dataset <code>{_e(s['dataset'])}</code>" if s.get("dataset") else "")
                     + f", {_e(s.get('date'))}.</p>" + _table(pd.DataFrame(rows), f"worst_{key}")
                     + _img(f1, f1) + _img(f2, f2))
        tr_path = path / "trajectories.parquet"
        if tr_path.is_file():
            tr = pd.read_parquet(tr_path)
            conf = pd.read_parquet(path / "confirmed.parquet")
            for (c, start, sid), g in tr.groupby(["controller", "start", "scenario"], sort=False):
                r = conf[(conf["controller"] == c) & (conf["start"] == start) & (conf["scenario"] == sid)]
                rm = float(r["rmse_mm"].iloc[0]) if len(r) else math.nan
                name = f"worst_track_{key}_{c}_{start}.png"
                f = fig.tracking({c: {k: g[k].to_numpy() for k in ("t", "x1d", "y", "e")}}, name,
                                 f"{LABELS.get(c, c)}: found plant {start}, {DESCRIPTIONS.get(sid, sid)} "
                                 f"({sid}), RMSE {rm:.3g} mm", out)
                parts.append(_img(f, f))
    return "".join(parts)


def _identify_section(idents: list, out: Path) -> str:
    """Identified parameters with their standard errors, the fit, and the residuals."""
    if not idents:
        return ""
    parts = ['<h2 id="identification">Identification</h2>',
             "<p>Plant and friction parameters fitted to a rig's log by <code>ehss identify</code>: multiple "
             "shooting over short windows, Levenberg-Marquardt in log-parameters, standard errors from the "
             "Gauss-Newton information with the noise the residuals show. A parameter whose relative standard "
             "error exceeds the threshold, or that ends on a bound, is reported as not identified and gets no "
             "value in the file's <code>set</code>.</p>"]
    for path, res in idents:
        key = path.name
        rows = [{"parameter": n, "value": q["value"] if q["identified"] else "-",
                 "std error": q["se"] if q["identified"] else "-",
                 "relative": "unbounded" if q["rel_se"] is None else q["rel_se"],
                 "unit": q.get("unit", ""), "identified": "yes" if q["identified"] else
                 ("no (at a bound)" if q.get("at_bound") else "no"), "given": q.get("given")}
                for n, q in res["params"].items()]
        d, f_, nz, m = res["data"], res["fit"], res["noise"], res["method"]
        frame = pd.read_parquet(path / "fit.parquet")
        f1 = fig.identification_fit(frame, f"{Path(d['file']).name}: measured and identified model",
                                    f"ident_fit_{key}.png", out)
        f2 = fig.identification_residuals(frame, "position residual", f"ident_res_{key}.png", out)
        f3 = fig.identification_errors(res["params"], "relative standard errors", f"ident_se_{key}.png", out)
        weak = "".join(f"<li>relative standard error {'unbounded' if w['rel_se'] is None else format(w['rel_se'], '.3g')}: "
                       + ", ".join(f"{_e(k)} {v:+.2f}" for k, v in w["loadings"].items()) + "</li>"
                       for w in res.get("weak_directions", []))
        parts.append(
            f"<h3>{_e(Path(d['file']).name)} ({_e(path)})</h3>"
            f"<p>{d['samples_used']} samples at {d['rate_hz']:g} Hz ({d['duration_s']:g} s), "
            f"{'with' if d['pressures'] else 'without'} pressures, sha256 {_e(d['sha256'][:16])}; "
            f"{m['windows']} windows of {m['window_s']:g} s, {m['substeps']} substeps; "
            f"{f_['iterations']} iterations, converged {f_['converged']}, {f_.get('seconds', math.nan):.1f} s. "
            f"Residual RMS: position {f_['rmse_y_m'] * 1e6:.3g} um"
            + (f", pressure {f_['rmse_p_pa']:.3g} Pa" if f_.get("rmse_p_pa") is not None else "")
            + f"; estimated noise: position {nz['y_std_m'] * 1e6:.3g} um"
            + (f", pressure {nz['P_std_pa']:.3g} Pa" if nz.get("P_std_pa") is not None else "") + ".</p>"
            + _table(pd.DataFrame(rows), f"ident_{key}")
            + (f"<p>Near-singular directions (the data leave these combinations free):</p><ul>{weak}</ul>"
               if weak else "")
            + _img(f1, f1) + _img(f2, f2) + _img(f3, f3))
    return "".join(parts)


def _needed_text(acc: dict) -> str:
    """The check's estimate of the count that would meet the tolerance, per controller it made one for."""
    est = {c: v for c, v in (acc.get("substeps_needed_estimate") or {}).items() if (acc.get("n_resolved_beyond") or {}).get(c)}
    if not est:
        return ""
    basis = acc.get("substeps_needed_basis") or {}
    return "; " + "; ".join(f"{LABELS.get(c, c)}: {needed_text(acc.get('tolerance_um'), v, basis.get(c))}"
                            for c, v in est.items())


def _accuracy_text(acc: dict) -> str:
    """The dataset's substep counts and what the accuracy check measured of them, in one line:
    the probes' verdict, then the held-out design rows' share beyond the tolerance (what
    tells how far the probes' verdict carries to the rows)."""
    tol = acc.get("tolerance_um")
    worst = max((v for v in (acc.get("max_dev_um") or {}).values() if v is not None), default=0.0)
    slow = sum((acc.get("n_resolved_beyond") or {}).values())
    text = (f"substeps {substeps_text(acc)}; {'certified' if acc.get('certified') else 'NOT certified'} on "
            f"{sum((acc.get('n_probes') or {}).values())} probes (largest deviation {worst:.3g} um, "
            f"tolerance {tol:g} um, {sum((acc.get('n_ill_conditioned') or {}).values())} ill-conditioned left out"
            + (f"; {slow} converge too slowly for {acc.get('reference_factor')}x the substeps to judge them and lie "
               f"beyond the tolerance, by float64 references at {max(acc['deep_substeps'].values())} substeps"
               + _needed_text(acc) if slow else "") + ")")
    held = {c: v for c, v in (acc.get("held_out") or {}).items() if v}
    if held:
        text += "; held-out design rows beyond the tolerance: " + ", ".join(
            f"{LABELS.get(c, c)} {v['beyond_tolerance']} of {v['well_conditioned']}"
            + (f" (at most {100 * v['share_beyond_upper']:.2g} % at {100 * v['confidence']:g} % confidence)"
               if v.get("share_beyond_upper") is not None else "")
            + (f", RMSE within {v['max_rmse_diff_um']:.2g} um" if v.get("max_rmse_diff_um") is not None else "")
            for c, v in held.items())
    return text


def _provenance(sweeps: list, tunes: list) -> str:
    import jax
    import pyarrow.parquet as pq

    from .._version import __version__

    parts = ['<h2 id="provenance">Provenance</h2>',
             f"<p>Report built {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')} with "
             f"ehss-jax {_e(__version__)}, JAX {_e(jax.__version__)}.</p>"]
    for path, ident in sweeps:
        meta = json.loads(pq.read_schema(sorted(path.glob("part-*.parquet"))[0]).metadata[b"ehss"])
        try:
            manifest = json.loads((path / "_manifest.json").read_text())
        except FileNotFoundError:
            manifest = {}
        last = manifest.get("last_run", {})
        rows = {"dataset": str(path), "spec hash": ident["spec_hash"], "seed": meta.get("seed"),
                "precision": meta.get("precision"), "ehss-jax": meta.get("ehss_jax"), "JAX": meta.get("jax"),
                "devices x processes": f"{meta.get('device_count')} x {meta.get('process_count')}",
                "rows": f"{manifest.get('rows_present', '?')} of {ident['n_rows']}",
                "last run": f"{last.get('finished', '?')}, {last.get('wall_s', '?')} s"}
        if ident.get("accuracy"):
            rows["integration accuracy"] = _accuracy_text(ident["accuracy"])
        parts.append(f"<h3>{_e(ident['name'])}</h3><table>" + "".join(
            f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in rows.items()) + "</table>"
            f"<details><summary>spec text</summary><pre>{_e(ident['spec'])}</pre></details>")
    for path, s in tunes:
        parts.append(f"<h3>tuning {_e(path.name)}</h3><p>spec hash {_e(s.get('spec_hash'))}, "
                     f"{_e(s.get('date'))}, ehss-jax {_e(s.get('ehss_jax'))}, JAX {_e(s.get('jax'))}, "
                     f"{_e(s.get('mode'))} mode.</p>")
    return "".join(parts)


def build_report(inputs, out_dir) -> Path:
    """Write ``out_dir/index.html`` and its figures from sweep and tuning directories.

    Nothing is simulated: every number and figure comes from the given results (a Table 2
    section from each dataset of nominal rows, such as ``sweeps/paper_table2.toml``'s, and
    tracking figures from the trajectories such a dataset recorded), so the page shows
    what was computed and rebuilding it takes seconds.

    Args:
        inputs: dataset and/or tuning directories.
        out_dir: report folder (created).

    Raises:
        ReportError: an input is missing, of another kind, or of a mismatched schema.
    """
    classified = [(Path(p), *classify(p)) for p in inputs]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sweeps = [(p, info) for p, kind, info in classified if kind == "sweep"]
    tunes = [(p, info) for p, kind, info in classified if kind == "tune"]
    worsts = [(p, info) for p, kind, info in classified if kind == "worst"]
    idents = [(p, info) for p, kind, info in classified if kind == "identify"]
    body = []
    mc: dict[str, list] = {}
    for path, ident in sweeps:
        df = pd.read_parquet(path)
        name = ident["name"]
        if is_table(ident):
            body += [_table2_section(path, ident, df, out), _tracking_section(path, ident, df, out)]
        else:
            gset = gain_set_of(df) if ident.get("distributions") else None
            if ident.get("distributions"):
                mc.setdefault(name, []).append((path, ident, df, gset))
            body += [_tracking_section(path, ident, df, out), _maps_section(name, df, ident, out),
                     _mc_section(path, ident, df, gset, out), _sensitivity_section(name, df, ident, out)]
    body += [_mc_compare_section(g, out) for g in mc.values() if len(g) > 1]
    body += [_identify_section(idents, out), _worst_section(worsts, out), _tune_section(tunes, out),
             _provenance(sweeps, tunes)]
    sections = [b for b in body if b]
    import re

    # one link per section heading, in page order
    nav = "".join(f'<a href="#{i}">{t}</a>' for sec in sections
                  for i, t in re.findall(r'<h2 id="([^"]+)">(.*?)</h2>', sec))
    page = (f"<!doctype html><html lang=en><head><meta charset=utf-8><title>EHSS robustness report</title>"
            f"<style>{CSS}</style></head><body><h1>Electro-hydraulic servo position control: robustness report</h1>"
            f"<nav>{nav}</nav>" + "\n".join(sections) + "</body></html>")
    (out / "index.html").write_text(page)
    return out / "index.html"
