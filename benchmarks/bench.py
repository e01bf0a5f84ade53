"""Engine throughput against the alternatives, measured side by side in one run (`make bench`).

Same work everywhere: nominal plant, 1 kHz control, 10 substeps per sample, the
paper's s30_050 reference. Measured:

* the engine: plant substeps/s and variations/s per controller, float32 and float64, over
  batch sizes; compile time; XLA's memory figure for the program;
* plain numpy, batched over variations: the same plant and integrator (RK4 with the exact
  bristle and spool updates) and the PID loop with clean sensors, what a careful user
  writes without JAX;
* scipy ``solve_ivp`` (LSODA, one call per sample with the held command) on single
  variations, what most users write, timed on a few variations;
* ratios engine / numpy and engine / scipy for the PID loop, pair by pair;
* one tuning gradient step (forward mode, 3 gains) against the forward pass on one batch.

Figures are printed and appended to benchmarks/RESULTS.md; nothing is asserted.
Usage: python benchmarks/bench.py [--quick]
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def engine_rate(ctrl, n, precision, duration, sensors="bench"):
    import jax

    import ehss_jax as E

    setup = E.paper()
    prm = setup.params._replace(sensors=E.SENSOR_PRESETS[sensors])
    dt = np.float64 if precision == "float64" else np.float32
    cfg = E.SimConfig(duration=duration, precision=precision)
    sc = E.SCENARIOS["s30_050"]._replace(settle=0.1)
    masses = np.full(n, 40.0, dtype=dt) * np.linspace(0.9, 1.1, n, dtype=dt)
    prm = prm._replace(plant=prm.plant._replace(m=masses))
    keys = jax.random.split(jax.random.key(0), n)
    fn = jax.jit(lambda g, p, k: E.simulate_batch(ctrl, g, p, sc, k, cfg).metrics.rmse_mm)
    t0 = time.perf_counter()
    compiled = fn.lower(setup.gains(ctrl), prm, keys).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(setup.gains(ctrl), prm, keys))
    reps, t = 0, 0.0
    while t < 1.0 or reps < 2:
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(setup.gains(ctrl), prm, keys))
        t += time.perf_counter() - t0
        reps += 1
    per = t / reps
    try:
        ma = compiled.memory_analysis()
        mem = ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes
    except Exception:
        mem = float("nan")
    return {"substeps_s": n * cfg.n_steps * cfg.substeps / per, "variations_s": n / per, "run_s": per,
            "compile_s": compile_s, "mem": mem}


# --- plain numpy baseline ------------------------------------------------------------------


def numpy_pid(n, duration, substeps=10, rate=1000.0):
    """Batched numpy closed loop: the engine's plant scheme and PID law, clean sensors."""
    import ehss_jax as E
    from ehss_jax.params import Params

    g = E.paper().pid
    p, f = Params().plant, Params().friction
    A1, A2, Ps, beta, Ct, B, V01, V02, kq, tau, umax = (p.A1, p.A2, p.Ps, p.beta, p.Ct, p.B, p.V01, p.V02, p.kq,
                                                         p.tau_v, p.umax)
    s0, s1, s2, Fc, Fs, vs = f.sigma0, f.sigma1, f.sigma2, f.Fc, f.Fs, f.vs
    m = 40.0 * np.linspace(0.9, 1.1, n)
    T, h = 1.0 / rate, 1.0 / rate / substeps
    y, v, P1, P2, z, xv = (np.zeros(n), np.zeros(n), np.full(n, Ps / 2), np.full(n, Ps / 2), np.zeros(n),
                           np.zeros(n))
    integ, d_f, e_prev = np.zeros(n), np.zeros(n), np.zeros(n)

    def rate_a(vv):
        gF = Fc + (Fs - Fc) * np.exp(-(vv / vs) ** 2)
        return s0 * np.abs(vv) / gF

    def zadv(vv, a, hh):
        x = -a * hh
        phi = np.where(np.abs(x) < 1e-3, 1 + x / 2 + x * x / 6, np.expm1(x) / np.where(x == 0, 1, x))
        return z + hh * phi * (vv - a * z)

    def deriv(yy, vv, p1, p2, zz, xx):
        V1, V2 = V01 + A1 * yy, V02 - A2 * yy
        pos = xx >= 0
        R1 = np.sqrt(np.maximum(np.where(pos, Ps - p1, p1), 0))
        R2 = np.sqrt(np.maximum(np.where(pos, p2, Ps - p2), 0))
        leak = Ct * (p1 - p2)
        a = rate_a(vv)
        Ff = s0 * zz + s1 * (vv - a * zz) + s2 * vv
        return (vv, (A1 * p1 - A2 * p2 - Ff - B * vv) / m, beta / V1 * (kq * xx * R1 - A1 * vv - leak),
                beta / V2 * (-kq * xx * R2 + A2 * vv + leak))

    w = 2 * math.pi * 0.5
    for k in range(int(round(duration * rate))):
        t = k * T
        e = 0.03 * math.sin(w * t) - y
        d_f = d_f + T / (g.tf + T) * ((e - e_prev) / T - d_f)
        u = g.kp * e + g.ki * integ + g.kd * d_f
        free = (np.abs(u) < umax) | (np.sign(e) != np.sign(u))
        integ = integ + np.where(free, e * T, 0.0)
        e_prev = e
        us = np.clip(u, -umax, umax)
        for _ in range(substeps):
            xv0 = xv
            xa = lambda s: us + (xv0 - us) * math.exp(-s / tau)  # noqa: E731
            k1 = deriv(y, v, P1, P2, z, xa(0.0))
            q2 = [a + h / 2 * b for a, b in zip((y, v, P1, P2), k1)]
            k2 = deriv(*q2, zadv(v, rate_a(v), h / 2), xa(h / 2))
            q3 = [a + h / 2 * b for a, b in zip((y, v, P1, P2), k2)]
            k3 = deriv(*q3, zadv(q2[1], rate_a(q2[1]), h / 2), xa(h / 2))
            q4 = [a + h * b for a, b in zip((y, v, P1, P2), k3)]
            k4 = deriv(*q4, zadv(q3[1], rate_a(q3[1]), h), xa(h))
            znew = (zadv(v, rate_a(v), h) + 2 * zadv(q2[1], rate_a(q2[1]), h) + 2 * zadv(q3[1], rate_a(q3[1]), h)
                    + zadv(q4[1], rate_a(q4[1]), h)) / 6
            y, v, P1, P2 = (a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in
                            zip((y, v, P1, P2), k1, k2, k3, k4))
            P1, P2 = np.clip(P1, 0, Ps), np.clip(P2, 0, Ps)
            zb = max(Fs, Fc) / s0
            z = np.clip(znew, -zb, zb)
            xv = xa(h)
    return y


def numpy_rate(n, duration):
    t0 = time.perf_counter()
    numpy_pid(n, duration)
    t = time.perf_counter() - t0
    return {"substeps_s": n * duration * 1000 * 10 / t, "variations_s": n / t, "run_s": t}


def scipy_rate(n_var, duration):
    """LSODA per 1 ms hold with a PID on the solver's own samples (what most users write)."""
    sys.path.insert(0, str(ROOT / "tests"))
    from _reference import Plant

    import ehss_jax as E

    g = E.paper().pid
    prm = E.params.Params()
    t0 = time.perf_counter()
    for i in range(n_var):
        pl = Plant(prm.plant._replace(m=40.0 * (0.9 + 0.2 * i / max(1, n_var - 1))), prm.friction)
        x = pl.initial_state()
        integ = d_f = e_prev = 0.0
        for k in range(int(round(duration * 1000))):
            t = k * 1e-3
            e = 0.03 * math.sin(2 * math.pi * 0.5 * t) - x[0]
            d_f += 1e-3 / (g.tf + 1e-3) * ((e - e_prev) / 1e-3 - d_f)
            u = g.kp * e + g.ki * integ + g.kd * d_f
            if abs(u) < 10 or np.sign(e) != np.sign(u):
                integ += e * 1e-3
            e_prev = e
            x, _ = pl.hold(x, u, t, t + 1e-3, method="LSODA")
    t = time.perf_counter() - t0
    return {"substeps_s": n_var * duration * 1000 * 10 / t, "variations_s": n_var / t, "run_s": t}


def grad_vs_forward(n, duration):
    import jax
    import jax.numpy as jnp

    import ehss_jax as E

    setup = E.paper()
    cfg = E.SimConfig(duration=duration, precision="float32")
    sc = E.SCENARIOS["s30_050"]._replace(settle=0.1)
    masses = (40.0 * np.linspace(0.5, 2.0, n)).astype(np.float32)
    prm = setup.params._replace(plant=setup.plant._replace(m=masses))
    keys = jax.random.split(jax.random.key(0), n)

    def loss(phi):
        g = setup.pid._replace(kp=jnp.exp(phi[0]), ki=jnp.exp(phi[1]), kd=jnp.exp(phi[2]))
        return jnp.mean(E.simulate_batch("pid", g, prm, sc, keys, cfg).metrics.rmse_mm)

    phi = jnp.log(jnp.array([setup.pid.kp, setup.pid.ki, setup.pid.kd], dtype=jnp.float32))
    out = {}
    for name, f in (("forward", jax.jit(loss)), ("gradient (jacfwd, 3 gains)", jax.jit(jax.jacfwd(loss)))):
        c = f.lower(phi).compile()
        jax.block_until_ready(c(phi))
        t0 = time.perf_counter()
        jax.block_until_ready(c(phi))
        ma = c.memory_analysis()
        out[name] = (time.perf_counter() - t0, ma.temp_size_in_bytes + ma.argument_size_in_bytes)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="smaller batches (a smoke run)")
    args = ap.parse_args(argv)
    import jax

    import ehss_jax as E

    E.enable_x64()
    dur = 0.2 if args.quick else 0.5
    batches = [1, 256, 4096] if args.quick else [1, 256, 4096, 16384, 65536]
    lines = [f"\n## Engine throughput ({datetime.date.today().isoformat()}, `python benchmarks/bench.py"
             f"{' --quick' if args.quick else ''}`)\n",
             f"JAX {jax.__version__}, {jax.devices()[0].platform} x {len(jax.devices())}, {os.cpu_count()} cores; "
             f"s30_050, bench sensors for the engine, {dur:g} s per variation, 1 kHz x 10 substeps.\n",
             "| controller | precision | batch | substeps/s | variations/s | compile s | program MiB |",
             "|---|---|---|---|---|---|---|"]
    results = {}
    for ctrl in ("pid", "bsc", "wfc") if not os.environ.get("BENCH_SKIP_ENGINE") else ():
        for prec in ("float32", "float64"):
            for n in batches:
                if n > 16384 and not (ctrl == "wfc" and prec == "float32"):
                    continue
                r = engine_rate(ctrl, n, prec, dur)
                results[(ctrl, prec, n)] = r
                lines.append(f"| {ctrl} | {prec} | {n} | {r['substeps_s']:.3g} | {r['variations_s']:.4g} | "
                             f"{r['compile_s']:.1f} | {r['mem'] / 2**20:.1f} |")
                print(lines[-1], flush=True)
    nb = 4096 if not args.quick else 256
    npr = numpy_rate(nb, dur)
    sp = scipy_rate(2, dur)
    e_clean = engine_rate("pid", nb, "float64", dur, sensors="clean")
    e_clean1 = engine_rate("pid", 1, "float64", dur, sensors="clean")
    lines += ["", "PID loop, clean sensors, float64, side by side:", "",
              "| implementation | batch | substeps/s | engine / it |", "|---|---|---|---|",
              f"| engine | {nb} | {e_clean['substeps_s']:.3g} | 1 |",
              f"| numpy, batched | {nb} | {npr['substeps_s']:.3g} | {e_clean['substeps_s'] / npr['substeps_s']:.1f} |",
              f"| engine | 1 | {e_clean1['substeps_s']:.3g} | 1 |",
              f"| scipy solve_ivp (LSODA), one variation at a time | 2 runs | {sp['substeps_s']:.3g} | "
              f"{e_clean['substeps_s'] / sp['substeps_s']:.0f} (batched engine) / "
              f"{e_clean1['substeps_s'] / sp['substeps_s']:.1f} (engine at batch 1) |"]
    gv = grad_vs_forward(nb, dur)
    (tf, mf), (tg, mg) = gv["forward"], gv["gradient (jacfwd, 3 gains)"]
    lines += ["", f"Tuning step on {nb} PID runs, float32: forward {tf:.2f} s ({mf / 2**20:.1f} MiB), gradient "
              f"{tg:.2f} s ({mg / 2**20:.1f} MiB): {tg / tf:.1f} x the forward pass.", ""]
    text = "\n".join(lines)
    print(text)
    with open(ROOT / "benchmarks" / "RESULTS.md", "a") as f:
        f.write(text + "\n")


if __name__ == "__main__":
    main()
