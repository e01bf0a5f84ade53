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
* one tuning gradient step (forward mode, 3 gains) against the forward pass on one batch;
* ``ehss identify`` on the shipped sample log: seconds for seven and for eight parameters.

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
BLOCK = int(os.environ.get("BENCH_BLOCK", "2048"))  # rows per block program


def engine_rate(ctrl, n, precision, duration, sensors="bench", block=None, reps_s=1.0, shared=True, substeps=10):
    """The sweep engine's path: rows in blocks of ``block`` on every local device.

    The same program and placement as ``ehss sweep`` (``sweep.run_blocks``); the plant
    masses vary by +-10 % over the rows, everything else is nominal.
    """
    import jax

    import ehss_jax as E
    from ehss_jax.simulate import _block_program, broadcast_batch, run_blocks, specialise

    setup = E.paper()
    prm = setup.params._replace(sensors=E.SENSOR_PRESETS[sensors])
    dt = np.float64 if precision == "float64" else np.float32
    cfg = specialise(E.SimConfig(duration=duration, precision=precision, substeps=substeps), prm)
    sc = E.SCENARIOS["s30_050"]._replace(settle=0.1)
    masses = np.full(n, 40.0, dtype=dt) * np.linspace(0.9, 1.1, n, dtype=dt)
    prm = prm._replace(plant=prm.plant._replace(m=masses))
    batch = (setup.gains(ctrl), prm, sc, setup.model)
    if shared:  # as a sweep passes its fixed fields: one value for all rows
        batch = jax.tree_util.tree_map(lambda x: np.asarray(x, dtype=dt), batch)
    else:  # every field a column
        batch = jax.tree_util.tree_map(np.asarray, broadcast_batch(batch, n, dt))
    ids = np.arange(n, dtype=np.int32)
    zeros = np.zeros(n, dtype=np.int32)
    block = min(n, block or BLOCK)
    one = jax.tree_util.tree_map(lambda x: x[:block] if x.ndim else x, (batch, ids, zeros))
    t0 = time.perf_counter()
    # the sweep's program: the substep count is a runtime argument
    compiled = _block_program.lower(ctrl, cfg._replace(substeps=None), *one, 0, np.int32(substeps)).compile()
    compile_s = time.perf_counter() - t0
    run_blocks(ctrl, cfg, batch, ids, zeros, 0, block)  # warm-up: every device's executable
    reps, t = 0, 0.0
    while t < reps_s or reps < 2:
        t0 = time.perf_counter()
        run_blocks(ctrl, cfg, batch, ids, zeros, 0, block)
        t += time.perf_counter() - t0
        reps += 1
    per = t / reps
    try:
        ma = compiled.memory_analysis()
        mem = ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes
    except Exception:
        mem = float("nan")
    return {"substeps_s": n * cfg.n_steps * cfg.substeps / per, "variations_s": n / per, "run_s": per,
            "compile_s": compile_s, "mem": mem, "block": block}


# --- plain numpy baseline ------------------------------------------------------------------


def numpy_pid(n, duration, substeps=10, rate=1000.0):
    """Batched numpy closed loop: the engine's plant scheme and PID law, clean sensors."""
    import ehss_jax as E
    from ehss_jax.model.params import Params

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
    prm = E.model.params.Params()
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


def tune_step_ratio(ctrl, mode="forward", reps=2):
    """One step of `ehss tune` (sweeps/tune_<ctrl>.toml, its training batch, loss and optimiser)
    against the forward loss on the same batch: seconds each, and XLA's memory figures."""
    import jax
    import jax.numpy as jnp

    from ehss_jax.experiments import tune as T

    spec, cfg = T.load_tune(ROOT / "sweeps" / f"tune_{ctrl}.toml")
    if mode != cfg.mode:
        spec.tune = {**spec.tune, "mode": mode}
        cfg = T.tune_config(spec)
    config = spec.config()._replace(checkpoint_every=cfg.checkpoint_every if cfg.mode == "reverse" else 0)
    dtype = np.float64 if spec.precision == "float64" else np.float32
    train = T.make_batch(spec, spec.seed, spec.n_samples)
    loss = T.make_loss(spec, cfg, config)
    opt, _ = T.make_optimizer(cfg)
    step = T.make_step(loss, cfg, opt)
    phi = jnp.log(jnp.array([cfg.init[n] for n in cfg.gains], dtype=dtype))
    state = opt.init(phi)
    out = {"gains": len(cfg.gains), "rows": len(train[1]), "mode": cfg.mode, "precision": spec.precision,
           "duration": spec.duration}
    for name, fn, args in (("forward", loss, (phi, train)), ("step", step, (phi, state, train))):
        c = jax.jit(fn).lower(*args).compile()
        jax.block_until_ready(c(*args))
        best = float("inf")
        for _ in range(reps):
            t0 = time.perf_counter()
            jax.block_until_ready(c(*args))
            best = min(best, time.perf_counter() - t0)
        ma = c.memory_analysis()
        out[name] = best
        out[name + "_mem"] = ma.temp_size_in_bytes + ma.argument_size_in_bytes
    return out


def op_rates():
    """ns per element of XLA's elementwise code on this machine: float32, 2048 rows, every device busy.

    Each probe chains one operation k times inside a fused loop, with a scale before and a
    multiply-add after it (3 flops); the plain multiply-add probe gives the cost of a flop.
    The lower bound of a substep is its operation count times these (see roofline()).
    """
    import jax
    import jax.numpy as jnp

    # (operation, flops in one link of the chain besides the probed operation)
    ops = {"flop": (lambda a: a * 1.0001 + 0.01, 5), "exp": (jnp.exp, 3), "expm1": (jnp.expm1, 3),
           "log": (lambda a: jnp.log(jnp.abs(a) + 1.0), 5), "sqrt": (lambda a: jnp.sqrt(jnp.abs(a)), 4),
           "divide": (lambda a: 1.0 / (a + 2.0), 4)}
    devs = jax.local_devices()
    B, N, k, out = 2048, 400, 20, {}
    for name, (op, _) in ops.items():
        def run(x, op=op):
            def body(i, x):
                for j in range(k):
                    x = op(x * (1.0 + 1e-3 * j)) * 0.5 + 0.1
                return x
            return jax.lax.fori_loop(0, N, body, x)
        f = jax.jit(run)
        xs = [jax.device_put(jnp.full(B, 0.3, jnp.float32), d) for d in devs for _ in range(2)]
        jax.block_until_ready([f(x) for x in xs])
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready([f(x) for x in xs])
            best = min(best, time.perf_counter() - t0)
        out[name] = best / (len(xs) * B * N * k) * 1e9
    flop = out["flop"] / ops["flop"][1]
    return {"flop": flop, **{n: max(out[n] - ops[n][1] * flop, 0.0) for n in ops if n != "flop"}}


def roofline(rates):
    """XLA's own count of one plant substep's operations (float32, lam = 2), times the op rates."""
    import jax
    import jax.numpy as jnp

    import ehss_jax as E
    from ehss_jax.model import plant as P

    prm = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), E.paper().params)
    c = P.coefficients(prm, prm.plant.m, jnp.asarray(1e-4, jnp.float32), lam=2.0)

    def one(x):
        return jnp.stack(P._step(tuple(x[i] for i in range(6)), 0.3, 0.0, 0.0, c))

    ca = jax.jit(one).lower(jnp.full(6, 1e-3, jnp.float32)).compile().cost_analysis()
    ca = ca[0] if isinstance(ca, list) else ca
    flops, trans = float(ca.get("flops", 0.0)), float(ca.get("transcendentals", 0.0))
    # per substep (lam = 2): 4 exp (Stribeck), 4 expm1 (bristles), 8 sqrt (orifices), 8 divisions
    # (4 bristle rates, 4 volume products); XLA counts sqrt as a transcendental, a division as a flop
    t_ns = (flops - 8) * rates["flop"] + 4 * rates["exp"] + 4 * rates["expm1"] + 8 * rates["sqrt"] + \
        8 * rates["divide"]
    return {"flops": flops, "transcendentals": trans, "bound_ns": t_ns, "bound_substeps_s": 1e9 / t_ns}


def memory_vs_duration(durations=(0.5, 2.0, 8.0)):
    """XLA's temp + argument bytes of the block program at several horizons (no trajectory)."""
    import ehss_jax as E
    from ehss_jax.simulate import _block_program, broadcast_batch, specialise

    setup = E.paper()
    out = {}
    for d in durations:
        cfg = specialise(E.SimConfig(duration=d, precision="float32"), setup.params)
        batch = broadcast_batch((setup.wfc, setup.params, E.SCENARIOS["s30_050"], setup.model), 1024, np.float32)
        ids = np.arange(1024, dtype=np.int32)
        ma = _block_program.lower("wfc", cfg._replace(substeps=None), batch, ids, ids, 0,
                                  np.int32(cfg.substeps)).compile().memory_analysis()
        out[d] = ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes
    return out


def certified_rates(n=4096, duration=5.0, precisions=("float32", "float64")):
    """Closed loops of ``duration`` per second at a certified 1 um, per controller and precision.

    Two accuracy checks choose the count (``substeps = "auto"``, 1 um against 8x the
    substeps, quantiser and noise off): one on the nominal plant (the five paper scenarios),
    one on sweeps/monte_carlo.toml's box and scenarios (its probes: corners, design rows).
    The engine then runs ``n`` loops of bench sensors at each count, as ``ehss sweep`` does.
    """
    from ehss_jax.experiments import accuracy
    from ehss_jax.experiments.gains import paper
    from ehss_jax.experiments.spec import load_spec
    from ehss_jax.experiments.table import table_spec
    from ehss_jax.model.params import SimConfig

    rows = []
    for prec in precisions:
        mc = load_spec(ROOT / "sweeps" / "monte_carlo.toml", overrides={"precision": prec})
        t0 = time.perf_counter()
        mc_rec = accuracy.choose_substeps(mc)
        mc_s = time.perf_counter() - t0
        for ctrl in ("pid", "bsc", "wfc"):
            spec = table_spec(paper(), SimConfig(duration=duration, precision=prec), substeps="auto", controllers=[ctrl])
            nom = accuracy.choose_substeps(spec)
            for label, rec in (("nominal plant", nom), ("monte_carlo.toml box", mc_rec)):
                # each controller's own count, as a sweep runs its rows (the record's "substeps" is the largest)
                count = rec["substeps_by_controller"][ctrl]
                r = engine_rate(ctrl, n, prec, duration, substeps=count)
                r10 = engine_rate(ctrl, n, prec, duration, substeps=10)
                rows.append({"controller": ctrl, "precision": prec, "probes": label, "substeps": count,
                             "certified": rec["certified_by_controller"][ctrl], "max_dev_um": rec["max_dev_um"][ctrl],
                             "ill": rec["n_ill_conditioned"][ctrl], "n_probes": rec["n_probes"][ctrl],
                             "loops_s": r["variations_s"], "substeps_s": r["substeps_s"], "loops_s_10": r10["variations_s"],
                             "check_s": mc_s if label != "nominal plant" else nom["seconds"]})
                print(rows[-1], flush=True)
    return rows


def certified_lines(rows, n, duration):
    out = ["", f"Closed loops of {duration:g} s per second at a certified position accuracy (`substeps = \"auto\"`, "
           f"1 um against 8x the substeps, ill-conditioned probes left out), {n} loops of bench sensors as "
           "`ehss sweep` runs them, beside the old fixed 10 substeps:", "",
           "| controller | precision | probes | substeps | certified | largest deviation um | ill-conditioned / probes | "
           "loops/s | substeps/s | loops/s at 10 | speed-up | check s |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['controller']} | {r['precision']} | {r['probes']} | {r['substeps']} | {r['certified']} | "
                   f"{r['max_dev_um']:.3g} | {r['ill']} / {r['n_probes']} | {r['loops_s']:.4g} | {r['substeps_s']:.3g} | "
                   f"{r['loops_s_10']:.4g} | {r['loops_s'] / r['loops_s_10']:.2f} | {r['check_s']:.1f} |")
    return out


ISSUE14_PARAMS = ("plant.beta", "plant.Ct", "plant.B", "friction.Fc", "friction.Fs", "friction.sigma0",
                  "friction.sigma2")


def identify_lines():
    """``ehss identify``'s own path on the shipped sample log (10 s at 1 kHz, with pressures), for the
    issue's seven parameters and for the default set, wall time including compilation."""
    from ehss_jax.experiments import identify as idm
    from ehss_jax.experiments.gains import paper
    from ehss_jax.experiments.rig_log import read_log

    import json

    from ehss_jax.model.params import apply_overrides

    log = read_log(ROOT / "sweeps" / "sample_log.parquet")
    truth = json.loads((ROOT / "sweeps" / "sample_log_truth.json").read_text())["set"]
    lines = ["", f"Identification (`ehss identify`'s path, float64, window 50 ms, 4 substeps) on "
             f"sweeps/sample_log.parquet ({len(log.t)} samples at {log.rate:g} Hz, with pressures), "
             "wall time including compilation:", "",
             "| parameters | seconds | iterations | identified | not identified | residual y [um] |", "|---|---|---|---|---|---|"]
    for label, names in (("issue 14's seven (B and sigma2 act as their sum)", ISSUE14_PARAMS),
                         ("the default eight", idm.DEFAULT_PARAMS)):
        # the fields not fitted are known, as identify assumes: given at the log's truth
        known = [f"{k}={v!r}" for k, v in truth.items() if k not in names and not k.startswith("sensors.")]
        setup = apply_overrides(paper(), known)
        t0 = time.perf_counter()
        fit = idm.identify(log, setup, names)
        el = time.perf_counter() - t0
        ok = [n for n, i in zip(fit.names, fit.identified) if i]
        bad = [n for n, i in zip(fit.names, fit.identified) if not i]
        lines.append(f"| {label} | {el:.1f} | {fit.iterations} | {len(ok)} | {', '.join(bad) or 'none'} | "
                     f"{fit.rmse_y * 1e6:.3f} |")
        print(lines[-1], flush=True)
    return lines


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="smaller batches (a smoke run)")
    ap.add_argument("--certified-only", action="store_true",
                    help="only the closed loops per second at a certified 1 um (appended to RESULTS.md)")
    ap.add_argument("--identify-only", action="store_true",
                    help="only the identification timing on the sample log (appended to RESULTS.md)")
    args = ap.parse_args(argv)
    import jax

    import ehss_jax as E

    E.configure_cpu()  # the flags the ehss command uses, before JAX starts its backends
    E.enable_x64()
    if args.identify_only:
        text = "\n".join([f"\n## Identification speed ({datetime.date.today().isoformat()}, `python "
                          "benchmarks/bench.py --identify-only`)", f"JAX {jax.__version__}, {os.cpu_count()} cores."]
                         + identify_lines() + [""])
        print(text)
        with open(ROOT / "benchmarks" / "RESULTS.md", "a") as f:
            f.write(text + "\n")
        return
    if args.certified_only:
        n = 1024 if args.quick else 4096
        lines = [f"\n## Closed loops per second at 1 um ({datetime.date.today().isoformat()}, `python "
                 f"benchmarks/bench.py --certified-only{' --quick' if args.quick else ''}`)\n",
                 f"JAX {jax.__version__}, {jax.devices()[0].platform} x {len(jax.devices())} devices, {os.cpu_count()} "
                 "cores."] + certified_lines(certified_rates(n), n, 5.0) + [""]
        text = "\n".join(lines)
        print(text)
        with open(ROOT / "benchmarks" / "RESULTS.md", "a") as f:
            f.write(text + "\n")
        return
    dur = 0.2 if args.quick else 0.5
    batches = [1, 256, 4096] if args.quick else [1, 256, 4096, 16384, 65536]
    from ehss_jax import _platform

    lines = [f"\n## Engine throughput ({datetime.date.today().isoformat()}, `python benchmarks/bench.py"
             f"{' --quick' if args.quick else ''}`)\n",
             f"JAX {jax.__version__}, {jax.devices()[0].platform} x {len(jax.devices())} devices, {os.cpu_count()} "
             f"cores, XLA_FLAGS `{os.environ.get('XLA_FLAGS', '')}` (added by ehss_jax: "
             f"{' '.join(_platform.ADDED) or 'none'}); s30_050, bench sensors for the engine, {dur:g} s per "
             f"variation, 1 kHz x 10 substeps. The engine runs as `ehss sweep` does: blocks of at most {BLOCK} rows "
             "round-robin on the local devices, fixed fields shared by the rows, the masses varied.\n",
             "| controller | precision | batch | substeps/s | variations/s | compile s | block program MiB |",
             "|---|---|---|---|---|---|---|"]
    results = {}
    for ctrl in ("pid", "bsc", "wfc") if not os.environ.get("BENCH_SKIP_ENGINE") else ():
        for prec in ("float32", "float64"):
            for n in batches:
                if n > 16384 and not (ctrl == "wfc" and prec == "float32"):
                    continue
                r = engine_rate(ctrl, n, prec, dur)
                results[(ctrl, prec, n)] = r
                # a block program already compiled in this process (the same block shape) is cached
                comp = f"{r['compile_s']:.1f}" if r["compile_s"] >= 0.05 else "cached"
                lines.append(f"| {ctrl} | {prec} | {n} | {r['substeps_s']:.3g} | {r['variations_s']:.4g} | "
                             f"{comp} | {r['mem'] / 2**20:.1f} |")
                print(lines[-1], flush=True)
    nw = 4096 if args.quick else 16384
    cols = engine_rate("wfc", nw, "float32", dur, shared=False)
    shared = results.get(("wfc", "float32", nw)) or engine_rate("wfc", nw, "float32", dur)
    lines += ["", f"w/FC float32 at {nw}: {shared['substeps_s']:.3g} substeps/s with the fixed fields shared, "
              f"{cols['substeps_s']:.3g} with every field a column of its own (the worst case: every parameter "
              "varied), ratio {:.2f}.".format(shared["substeps_s"] / cols["substeps_s"])]
    rates = op_rates()
    rl = roofline(rates)
    lines += ["", "Operation probes of XLA's elementwise code here (ns per element, float32, all devices busy; each "
              "probe is a dependent chain of one operation, so these are upper bounds on the cost of an operation "
              "in a fused loop): " + ", ".join(f"{k} {v:.3f}" for k, v in rates.items()) + ".",
              f"One plant substep (lam = 2) is {rl['flops']:.0f} flops and {rl['transcendentals']:.0f} "
              "transcendentals by XLA's cost analysis (its flops count every select, clamp and compare; a "
              f"multiply-add is two); priced at the probes, {rl['bound_ns']:.1f} ns per row. XLA runs it as 32 loop "
              "fusions that recompute shared cheap terms; RESULTS.md shows that halving the operations did not "
              "change the time."]
    mem = memory_vs_duration((0.5, 2.0) if args.quick else (0.5, 2.0, 8.0))
    lines += ["", "Block program memory (w/FC, 1024 rows, float32, no trajectory) by horizon: "
              + ", ".join(f"{d:g} s: {b / 2**20:.2f} MiB" for d, b in mem.items()) + "."]
    print("\n".join(lines[-5:]), flush=True)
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
    lines += certified_lines(certified_rates(1024 if args.quick else 4096), 1024 if args.quick else 4096, 5.0)
    lines += identify_lines()
    gv = grad_vs_forward(nb, dur)
    (tf, mf), (tg, mg) = gv["forward"], gv["gradient (jacfwd, 3 gains)"]
    lines += ["", f"Gradient of the mean RMSE of {nb} PID runs, float32: forward {tf:.2f} s ({mf / 2**20:.1f} MiB), "
              f"gradient {tg:.2f} s ({mg / 2**20:.1f} MiB): {tg / tf:.1f} x the forward pass.", "",
              "One `ehss tune` step (its spec's training batch, loss, clipping and Adam) against the forward loss "
              "on the same batch:", "",
              "| controller | tuned gains | gradient mode | rows x horizon | forward s | step s | step / forward | "
              "step MiB |", "|---|---|---|---|---|---|---|---|"]
    for ctrl, mode in (("pid", "forward"), ("bsc", "forward"), ("wfc", "forward"), ("wfc", "reverse")):
        r = tune_step_ratio(ctrl, mode)
        lines.append(f"| {ctrl} | {r['gains']} | {r['mode']} | {r['rows']} x {r['duration']:g} s ({r['precision']}) | "
                     f"{r['forward']:.3f} | {r['step']:.3f} | {r['step'] / r['forward']:.1f} | "
                     f"{r['step_mem'] / 2**20:.1f} |")
        print(lines[-1], flush=True)
    lines.append("")
    text = "\n".join(lines)
    print(text)
    with open(ROOT / "benchmarks" / "RESULTS.md", "a") as f:
        f.write(text + "\n")


if __name__ == "__main__":
    main()
