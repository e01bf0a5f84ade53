"""Calibration of ``ehss identify`` on synthetic logs (issue 14).

Truths are drawn (seeded, uniformly in the unit cube of the box, log axes for log-uniform
fields) inside sweeps/monte_carlo.toml's box for every identified field, Fs through the box's
Fs/Fc ratio, with bench sensors whose position and pressure noise are drawn from the box too;
the fields not identified stay nominal (the fit assumes them known). Each truth gives a 10 s,
1 kHz log of the shipped excitation (``identify.Excitation``), generated at 10 substeps and
fitted at the default 4.

Printed per truth: seconds, iterations, residual, and per parameter truth -> fit (log standard
error) and the standardised error z = (log fit - log truth) / se; '?' marks a parameter the fit
reported as not identified. Then the issue's two criteria over every identified parameter:
the share with |z| <= 3 (target >= 95 %) and the median |z| (target 0.3 .. 3).

    python benchmarks/identify_calibration.py [--n 24] [--seed 0] [--params a,b,...] [--no-pressure]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import ehss_jax  # noqa: E402

ehss_jax.enable_x64()

from ehss_jax.experiments import identify as idm  # noqa: E402
from ehss_jax.experiments.gains import paper  # noqa: E402
from ehss_jax.experiments.spec import load_spec  # noqa: E402
from ehss_jax.experiments.worst import uncertain_box  # noqa: E402
from ehss_jax.model.params import replace_path  # noqa: E402


def draw_truths(names, n, seed, spec_path=ROOT / "sweeps" / "monte_carlo.toml"):
    """[(truth setup, {name: value})]: the box's fields in ``names`` drawn, the rest nominal."""
    box = uncertain_box(load_spec(spec_path))
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        val = {p: float(v[0]) for p, v in box.values(rng.uniform(size=(1, len(box.paths)))).items()}
        truth = paper()
        tv = {}
        for p in names:
            if p in val:
                tv[p] = val[p]
        if "friction.Fs" in names:
            fc = tv.get("friction.Fc", float(truth.friction.Fc))
            tv["friction.Fs"] = fc * val.get("friction.Fs_ratio", float(truth.friction.Fs / truth.friction.Fc))
        for p, v in tv.items():
            truth = replace_path(truth, p, v)
        for p in ("sensors.pos_noise", "sensors.p_noise"):
            if p in val:
                truth = replace_path(truth, p, val[p])
        flat = _flat(truth)
        for p in names:
            tv.setdefault(p, flat[p])
        out.append((truth, tv))
    return out


def _flat(setup):
    from ehss_jax.model.params import flatten

    return {k: float(v) for k, v in flatten(setup).items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=24)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--params", default=",".join(idm.DEFAULT_PARAMS))
    ap.add_argument("--no-pressure", action="store_true", help="fit the position alone")
    ap.add_argument("--json", metavar="FILE", help="also write the per-parameter rows as JSON")
    args = ap.parse_args(argv)
    names = tuple(args.params.split(","))
    rows, times = [], []
    for i, (truth, tv) in enumerate(draw_truths(names, args.n, args.seed)):
        log = idm.synth_log(truth, duration=10.0, rate=1000.0, seed=1000 + i)
        L = SimpleNamespace(t=log["t"], u=log["u"], y=log["y"], rate=1000.0,
                            P1=None if args.no_pressure else log["P1"], P2=None if args.no_pressure else log["P2"])
        t0 = time.perf_counter()
        fit = idm.identify(L, paper(), names)
        el = time.perf_counter() - t0
        times.append(el)
        parts = []
        for n, v, se, ok in zip(fit.names, fit.value, fit.log_se, fit.identified):
            z = float((np.log(v) - np.log(tv[n])) / se) if se > 0 else float("nan")
            rows.append({"truth": i, "param": n, "true": tv[n], "fit": float(v), "log_se": float(se),
                         "z": z, "identified": bool(ok), "adequate": fit.adequate, "seconds": el})
            parts.append(f"{n.split('.')[1]} {tv[n]:.3g}->{v:.3g} ({se:.1e}){'' if ok else '?'} z {z:+.1f}")
        print(f"truth {i:2d}: {el:5.1f} s, {fit.iterations} it, converged {fit.converged}, adequate {fit.adequate} "
              f"(residual correlation {fit.whiteness:.3f}), "
              f"rms y {fit.rmse_y * 1e6:.3f} um | " + "; ".join(parts), flush=True)
    n_bad = len({r["truth"] for r in rows if not r["adequate"]})
    print(f"\nfits flagged inadequate (nothing reported): {n_bad} of {args.n}")
    z = np.array([r["z"] for r in rows if r["identified"]])
    az = np.abs(z)
    print(f"\n{args.n} truths, {len(z)} identified parameter values of {len(rows)}; "
          f"within 3 SE: {np.mean(az <= 3) * 100:.1f} % (target >= 95 %); median |z|: {np.median(az):.2f} "
          f"(target 0.3 .. 3); seconds per fit: median {np.median(times):.1f}, max {np.max(times):.1f}")
    for n in names:
        zn = np.array([abs(r["z"]) for r in rows if r["param"] == n and r["identified"]])
        k = sum(1 for r in rows if r["param"] == n and not r["identified"])
        print(f"  {n:18s} identified {len(zn):3d}, not {k:3d}; within 3 SE {np.mean(zn <= 3) * 100 if len(zn) else float('nan'):5.1f} %, "
              f"median |z| {np.median(zn) if len(zn) else float('nan'):.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
