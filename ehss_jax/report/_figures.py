"""Report figures (matplotlib, Agg backend, PNG files); each function writes one figure and returns its name."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402

from ..model.controllers import LABELS  # noqa: E402

COLORS = {"pid": "#d62728", "bsc": "#1f77b4", "wfc": "#2ca02c"}


def unit_of(param: str) -> str:
    from ..model.params import FIELDS

    group, _, name = param.rpartition(".")
    spec = FIELDS.get(group, {}).get(name)
    return spec.unit if spec else "-"


def _save(fig, out: Path, name: str) -> str:
    fig.savefig(out / name, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return name


def _finish(fig, ax, title: str, out: Path, name: str) -> str:
    """The common ending of the line plots: grid, legend, title, save."""
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    return _save(fig, out, name)


def tracking(traj: dict, name: str, title: str, out: Path) -> str:
    """Reference vs position and the error, for the three controllers (the paper's Figures 2-4)."""
    fig, (a, b) = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    first = next(iter(traj.values()))
    a.plot(first["t"], 1e3 * first["x1d"], "k--", lw=1.2, label="reference")
    for ctrl, tr in traj.items():
        a.plot(tr["t"], 1e3 * tr["y"], color=COLORS[ctrl], lw=1, label=LABELS[ctrl])
        b.plot(tr["t"], 1e3 * tr["e"], color=COLORS[ctrl], lw=1, label=LABELS[ctrl])
    a.set_ylabel("position [mm]")
    b.set_ylabel("error x1d - y [mm]")
    b.set_xlabel("time [s]")
    a.legend(loc="upper right", fontsize=8)
    a.set_title(title)
    for ax in (a, b):
        ax.grid(alpha=0.3)
    return _save(fig, out, name)


def heatmap(df: pd.DataFrame, x: tuple, y: tuple, value: str, title: str, name: str, out: Path,
            ratio_of: tuple | None = None) -> str:
    """RMSE (or a ratio of two controllers' RMSEs) over a 2-D grid; diverged cells hatched in black."""
    xp, xkind = x
    yp, ykind = y
    fig, ax = plt.subplots(figsize=(5.2, 4.3))
    if ratio_of:
        a, b = ratio_of
        pa = df[df.controller == a].pivot_table(index=yp, columns=xp, values="rmse_mm", aggfunc="median")
        pb = df[df.controller == b].pivot_table(index=yp, columns=xp, values="rmse_mm", aggfunc="median")
        grid = pa / pb
        div = None
        label = f"RMSE({LABELS[a]}) / RMSE({LABELS[b]})"
    else:
        grid = df.pivot_table(index=yp, columns=xp, values="rmse_mm", aggfunc="median")
        div = df.pivot_table(index=yp, columns=xp, values="diverged", aggfunc="max").reindex_like(grid)
        label = "RMSE [mm]"
    xs, ys = grid.columns.to_numpy(float), grid.index.to_numpy(float)
    z = grid.to_numpy(float)
    finite = z[np.isfinite(z) & (z > 0)]
    norm = LogNorm(vmin=finite.min(), vmax=finite.max()) if finite.size and finite.max() > finite.min() else None
    mesh = ax.pcolormesh(_edges(xs, xkind), _edges(ys, ykind), np.ma.masked_invalid(z), norm=norm,
                         cmap="viridis", shading="flat")
    if div is not None and div.to_numpy(bool).any():
        d = np.where(div.to_numpy(bool), 1.0, np.nan)
        ax.pcolormesh(_edges(xs, xkind), _edges(ys, ykind), np.ma.masked_invalid(d), cmap="Greys", vmin=0, vmax=1,
                      shading="flat")
        ax.plot([], [], "s", color="k", label="diverged")
        ax.legend(loc="upper right", fontsize=8)
    fig.colorbar(mesh, ax=ax, label=label)
    if xkind == "logspace":
        ax.set_xscale("log")
    if ykind == "logspace":
        ax.set_yscale("log")
    ax.set_xlabel(f"{xp} [{unit_of(xp)}]")
    ax.set_ylabel(f"{yp} [{unit_of(yp)}]")
    ax.set_title(title, fontsize=10)
    return _save(fig, out, name)


def _edges(v: np.ndarray, kind: str) -> np.ndarray:
    if len(v) == 1:
        return np.array([v[0] * 0.9, v[0] * 1.1]) if kind == "logspace" else np.array([v[0] - 0.5, v[0] + 0.5])
    if kind == "logspace":
        lv = np.log(v)
        mid = (lv[1:] + lv[:-1]) / 2
        return np.exp(np.concatenate([[2 * lv[0] - mid[0]], mid, [2 * lv[-1] - mid[-1]]]))
    mid = (v[1:] + v[:-1]) / 2
    return np.concatenate([[2 * v[0] - mid[0]], mid, [2 * v[-1] - mid[-1]]])


def cdf(df: pd.DataFrame, title: str, name: str, out: Path) -> str:
    """Empirical CDF of RMSE per controller (diverged runs count as beyond every threshold)."""
    return cdf_compare({None: df}, title, name, out, figsize=(6.5, 4))


def cdf_compare(datasets: dict, title: str, name: str, out: Path, figsize=(7, 4.5)) -> str:
    """Empirical RMSE CDFs per controller of several datasets ({label: df}), one line style each
    (a label of None: the controller's name alone)."""
    fig, ax = plt.subplots(figsize=figsize)
    styles = ["-", "--", ":", "-."]
    for i, (label, df) in enumerate(datasets.items()):
        for ctrl, g in df.groupby("controller", sort=False):
            r = np.sort(g["rmse_mm"].to_numpy(float))
            r = r[np.isfinite(r)]
            if r.size:
                ax.step(r, np.arange(1, r.size + 1) / len(g), where="post", color=COLORS.get(ctrl),
                        ls=styles[i % len(styles)], label=LABELS[ctrl] if label is None else f"{LABELS[ctrl]} ({label})")
    ax.set_xscale("log")
    ax.set_xlabel("RMSE [mm]")
    ax.set_ylabel("share of variations with RMSE <= x")
    return _finish(fig, ax, title, out, name)


def yield_curve(df: pd.DataFrame, spec_mm: float, title: str, name: str, out: Path) -> str:
    """Yield (share of variations under an RMSE threshold) against the threshold."""
    fig, ax = plt.subplots(figsize=(6.5, 4))
    finite = df["rmse_mm"][np.isfinite(df["rmse_mm"]) & (df["rmse_mm"] > 0)]
    lo, hi = (finite.min(), finite.max()) if len(finite) else (1e-3, 1.0)
    th = np.geomspace(lo, hi, 200)
    for ctrl, g in df.groupby("controller", sort=False):
        r = g["rmse_mm"].to_numpy(float)
        ax.plot(th, [(np.nan_to_num(r, nan=np.inf) < t).mean() for t in th], color=COLORS.get(ctrl),
                label=LABELS[ctrl])
    ax.axvline(spec_mm, color="k", ls=":", lw=1, label=f"spec {spec_mm:g} mm")
    ax.set_xscale("log")
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("RMSE threshold [mm]")
    ax.set_ylabel("yield")
    return _finish(fig, ax, title, out, name)


def sensitivity(corr: pd.DataFrame, title: str, name: str, out: Path,
                xlabel: str = "Spearman rank correlation with RMSE", xlim=(-1, 1)) -> str:
    """One bar per (parameter, controller): rank correlations or Sobol indices."""
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(corr) + 1.2))
    n = len(corr.columns)
    y = np.arange(len(corr))
    for i, ctrl in enumerate(corr.columns):
        ax.barh(y + (i - (n - 1) / 2) * 0.8 / n, corr[ctrl], height=0.8 / n, color=COLORS.get(ctrl),
                label=LABELS.get(ctrl, ctrl))
    ax.set_yticks(y, corr.index)
    ax.axvline(0, color="k", lw=0.8)
    ax.set_xlim(*xlim)
    ax.set_xlabel(xlabel)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, axis="x")
    return _save(fig, out, name)


def method_curves(hists: dict, title: str, name: str, out: Path) -> str:
    """Validation loss of each method's incumbent against wall time (one line per method)."""
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for label, hist in hists.items():
        v = hist.dropna(subset=["val_loss"])
        ax.step(v["wall_s"], v["val_loss"], where="post", marker="o", ms=3, label=label)
    ax.set_yscale("log")
    ax.set_xlabel("wall time after compilation [s]")
    ax.set_ylabel("validation loss [mm]")
    return _finish(fig, ax, title, out, name)


def loss_curves(hist: pd.DataFrame, title: str, name: str, out: Path) -> str:
    fig, ax = plt.subplots(figsize=(6.5, 4))
    ax.plot(hist["step"], hist["train_loss"], label="training")
    v = hist.dropna(subset=["val_loss"])
    ax.plot(v["step"], v["val_loss"], "o-", label="validation")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss [mm]")
    return _finish(fig, ax, title, out, name)


def worst_bars(summaries: list, title: str, name: str, out: Path) -> str:
    """Per controller: the worst RMSE of the climbs' starts, of the sample (if any) and found."""
    fig, ax = plt.subplots(figsize=(6.5, 4))
    x = np.arange(len(summaries))
    bars = [("start_worst_rmse_mm", "worst start", 0.35), ("sampled_worst_rmse_mm", "worst sampled", 0.6),
            ("found_worst_rmse_mm", "worst found (re-simulated)", 1.0)]
    for i, (key, label, alpha) in enumerate(bars):
        vals = [s.get(key) for s in summaries]
        if any(v is not None for v in vals):
            ax.bar(x + (i - 1) * 0.27, [np.nan if v is None else v for v in vals], width=0.27, alpha=alpha,
                   color=[COLORS.get(s["controller"]) for s in summaries], edgecolor="k", label=label)
    ax.set_xticks(x, [LABELS.get(s["controller"], s["controller"]) for s in summaries])
    ax.set_ylabel("RMSE [mm]")
    return _finish(fig, ax, title, out, name)


def box_positions(found: pd.DataFrame, box: dict, title: str, name: str, out: Path) -> str:
    """Where the found plants sit in the box: each parameter's position, 0 at its low end and 1 at
    its high end (log scale for log-distributed parameters); one marker per climb, per controller."""
    params = list(box)
    fig, ax = plt.subplots(figsize=(max(6.5, 0.7 * len(params) + 2), 4))
    ctrls = list(dict.fromkeys(found["controller"]))
    for k, ctrl in enumerate(ctrls):
        g = found[found["controller"] == ctrl]
        top = g["worst_scenario_rmse_mm"].to_numpy(float)
        size = 12 + 60 * np.nan_to_num(top / np.nanmax(top), nan=1.0) if np.isfinite(top).any() else 20
        for j, p in enumerate(params):
            lo, hi, scale = box[p]
            v = g[p].to_numpy(float)
            pos = np.log(v / lo) / np.log(hi / lo) if scale == "log" else (v - lo) / (hi - lo)
            ax.scatter(np.full(len(v), j) + (k - (len(ctrls) - 1) / 2) * 0.22, pos, s=size, alpha=0.6,
                       color=COLORS.get(ctrl), label=LABELS.get(ctrl, ctrl) if j == 0 else None)
    ax.set_xticks(np.arange(len(params)), params, rotation=45, ha="right", fontsize=8)
    ax.set_ylim(-0.05, 1.05)
    ax.set_ylabel("position in the box (0 low end, 1 high end)")
    return _finish(fig, ax, title, out, name)


def identification_fit(frame: pd.DataFrame, title: str, name: str, out: Path) -> str:
    """Measured against simulated position (and pressures), with the position residual."""
    has_p = "P1" in frame.columns
    n = 3 if has_p else 2
    fig, axes = plt.subplots(n, 1, figsize=(9, 2.3 * n + 0.8), sharex=True)
    t = frame["t"].to_numpy()
    axes[0].plot(t, 1e3 * frame["y"], "k", lw=1.0, label="measured")
    axes[0].plot(t, 1e3 * frame["y_sim"], color="#1f77b4", lw=0.8, ls="--", label="identified model")
    axes[0].set_ylabel("position [mm]")
    axes[0].legend(fontsize=8, loc="upper right")
    axes[1].plot(t, 1e6 * frame["y_res"], color="#d62728", lw=0.5)
    axes[1].set_ylabel("residual y [um]")
    if has_p:
        for k, c in (("P1", "#2ca02c"), ("P2", "#9467bd")):
            axes[2].plot(t, 1e-6 * frame[k], color=c, lw=0.6, alpha=0.6, label=f"{k} measured")
            axes[2].plot(t, 1e-6 * frame[f"{k}_sim"], color="k", lw=0.5, ls="--", label=f"{k} model")
        axes[2].set_ylabel("pressure [MPa]")
        axes[2].legend(fontsize=7, ncol=2, loc="upper right")
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title(title, fontsize=10)
    for ax in axes:
        ax.grid(alpha=0.3)
    return _save(fig, out, name)


def identification_residuals(frame: pd.DataFrame, title: str, name: str, out: Path) -> str:
    """Histogram and autocorrelation of the position residual: white residuals mean the model explains the log."""
    r = frame["y_res"].to_numpy()
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.2))
    a.hist(1e6 * r, bins=60, color="#7f7f7f")
    a.set_xlabel("position residual [um]")
    a.set_ylabel("samples")
    rc = r - r.mean()
    lags = np.arange(0, min(200, len(r) // 4))
    den = float(np.dot(rc, rc)) or 1.0
    ac = np.array([np.dot(rc[: len(rc) - k], rc[k:]) / den for k in lags])
    b.stem(lags, ac, basefmt=" ", markerfmt=" ")
    b.axhline(2.0 / np.sqrt(len(r)), color="k", ls=":", lw=0.8)
    b.axhline(-2.0 / np.sqrt(len(r)), color="k", ls=":", lw=0.8)
    b.set_xlabel("lag [samples]")
    b.set_ylabel("autocorrelation")
    for ax in (a, b):
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    return _save(fig, out, name)


def identification_errors(params: dict, title: str, name: str, out: Path) -> str:
    """Relative standard error per parameter (log axis); hatched bars are not identified."""
    names = list(params)
    # an unbounded error (a direction with no information) is drawn at 1e3, off the useful scale
    se = [1e3 if params[n]["rel_se"] is None else max(params[n]["rel_se"], 1e-12) for n in names]
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(names) + 1.2))
    bars = ax.barh(names, se, color=["#1f77b4" if params[n]["identified"] else "#bbbbbb" for n in names])
    for bar, n in zip(bars, names):
        if not params[n]["identified"]:
            bar.set_hatch("//")
    ax.set_xscale("log")
    ax.invert_yaxis()
    ax.set_xlabel("relative standard error (of the log)")
    ax.grid(alpha=0.3, axis="x", which="both")
    ax.set_title(title, fontsize=10)
    return _save(fig, out, name)
