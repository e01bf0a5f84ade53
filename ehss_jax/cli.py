"""The ``ehss`` command: a thin shell over the Python API.

Bad input exits with status 2 and a message naming the field and the allowed
values, before any simulation runs and before anything is written.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

from .model.controllers import NAMES
from .model.params import SENSOR_PRESETS, ParamError
from .model.scenarios import SCENARIOS
from .experiments.schema import CLI, METHODS, SPEC, SpecError, check_flag

EXIT_USAGE = 2
# the identifier's default set, written here so that --help needs no JAX import (a test keeps them equal)
IDENTIFY_DEFAULT = ("plant.beta", "plant.m", "plant.Ct", "plant.B", "friction.Fc", "friction.Fs", "friction.vs",
                    "friction.sigma0")
DEFAULT_SPEC = "sweeps/monte_carlo.toml"


class UsageError(Exception):
    pass


def _number(name):
    """argparse type: a number (its range is checked against the schema, as a spec's would be)."""
    def parse(text):
        try:
            return float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} = '{text}' is not a number") from None

    return parse


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sensors", choices=sorted(SENSOR_PRESETS), default="bench", help="sensor preset (default bench)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="GROUP.FIELD=VALUE",
                   help="override a parameter, e.g. plant.m=80, friction.sigma0=1e6, pid.kp=400 (repeatable)")
    p.add_argument("--gains", metavar="FILE.json|robust|nominal", action="append", default=[],
                   help="gains file, or a shipped set (robust, the default; nominal, tuned on the nominal plant "
                        "only), applied over the defaults (repeatable, later ones win)")
    p.add_argument("--duration", type=_number("--duration"), default=8.0, help="simulated time [s] (default 8)")
    p.add_argument("--rate", type=_number("--rate"), default=1000.0, help="control sample rate [Hz]")
    p.add_argument("--substeps", default="auto",
                   help='plant substeps per sample, or "auto" (default): the fewest whose position deviation from '
                        "8x as many is within --tolerance-um on these runs")
    p.add_argument("--tolerance-um", type=_number("--tolerance-um"), default=1.0,
                   help="--substeps auto: the position tolerance [um] (default 1)")
    p.add_argument("--precision", choices=("float32", "float64"), default="float64")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ehss", description="Electro-hydraulic servo position control in JAX.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="one closed-loop run; prints its metrics as one JSON line")
    p.add_argument("--controller", choices=NAMES, required=True)
    p.add_argument("--scenario", choices=list(SCENARIOS), default="s30_025")
    p.add_argument("--trajectory", metavar="FILE.parquet", help="also write the trajectory to this Parquet file")
    p.add_argument("--record-every", type=int, default=1, help="trajectory decimation in samples (default 1)")
    _add_common(p)

    p = sub.add_parser("table", help="the paper's Table 2 in simulation, beside the paper's numbers")
    p.add_argument("--out", metavar="FILE.parquet", help="write the table as Parquet")
    _add_common(p)

    p = sub.add_parser("sweep", help="run (or resume) a sweep spec into a Parquet dataset")
    p.add_argument("spec", nargs="?", default=DEFAULT_SPEC, metavar="SPEC.toml",
                   help=f"sweep specification (default {DEFAULT_SPEC})")
    p.add_argument("--out", metavar="DIR", help="dataset directory (default results/<name>/)")
    p.add_argument("--overwrite", action="store_true", help="replace the dataset in the output directory: a different one, or this spec's own "
                   "(then substeps auto chooses again, with the old rows' worst among its probes)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--chunk-size", type=int, help="rows per compiled batch (overrides the spec)")
    p.add_argument("--block", type=int,
                   help="rows computed together in one vector shape (overrides the spec; chunk-size must be a "
                        "multiple). A GPU wants tens of thousands; part of the dataset's identity, since results "
                        "depend on it at float rounding")
    p.add_argument("--gains", metavar="FILE.json|robust|nominal", action="append", default=[],
                   help="gains file, or a shipped set (robust, nominal), applied over the spec's gains "
                        "(repeatable, later ones win)")
    p.add_argument("--precision", choices=("float32", "float64"), help="overrides the spec")
    p.add_argument("--conditioning", action="store_true",
                   help="also run every row at one substep more and flag ill-conditioned rows (about 2x the cost)")
    p.add_argument("--coordinator", metavar="HOST:PORT", help="jax.distributed coordinator (multi-host)")
    p.add_argument("--num-processes", type=int, default=1, help="processes in a multi-host run (default 1)")
    p.add_argument("--process-id", type=int, default=0, help="this process's index in [0, num-processes)")

    p = sub.add_parser("tune", help="tune one controller's gains robustly over a batch of plants")
    p.add_argument("spec", metavar="SPEC.toml", help="tune specification (a sweep spec with a [tune] table)")
    p.add_argument("--method", choices=METHODS,
                   help="gradient (windowed, stability-informed sensitivities, line search on the true loss), "
                        "adam, nelder-mead, cmaes, random, or none (score the start on the same training and "
                        "validation plants, tuning nothing); overrides tune.method (default gradient)")
    p.add_argument("--gains", metavar="FILE.json|robust|nominal", action="append", default=[],
                   help="start from this gains file's or shipped set's gains (applied over the spec's, as for "
                        "ehss sweep; default bounds are taken about them); its provenance goes into the summary")
    p.add_argument("--budget-s", type=float, metavar="S", help="wall-time budget after compilation [s]; "
                   "overrides tune.budget_s")
    p.add_argument("--max-evals", type=float, metavar="N", help="budget in training-batch evaluations (a gradient "
                   "counts its forward passes); overrides tune.max_evals")
    p.add_argument("--out", metavar="DIR", help="output directory (default results/tune/<name>/)")
    p.add_argument("--quiet", action="store_true", help="only the final summary")

    p = sub.add_parser("worst", help="worst-case plant search: gradient ascent of each controller's RMSE over the "
                                     "spec's uncertainty box, confirmed by re-simulation")
    p.add_argument("spec", nargs="?", default=DEFAULT_SPEC, metavar="SPEC.toml",
                   help=f"sweep specification whose box and scenarios are searched (default {DEFAULT_SPEC})")
    p.add_argument("--controller", action="append", metavar="C",
                   help="a controller of the spec (repeatable; default: all of them)")
    p.add_argument("--dataset", metavar="DIR", help="the spec's sweep dataset: its worst rows are starts, and its "
                   "worst RMSE is reported beside the found one")
    p.add_argument("--starts", type=int, default=24, help="climbs per controller (default 24; half from --dataset)")
    p.add_argument("--steps", type=int, default=10, help="ascent steps per climb (default 10)")
    p.add_argument("--window-s", metavar="LIST", default="full,0.1",
                   help="the gradients' sensitivity windows, comma-separated seconds or 'full' (the whole run); "
                        "the starts take turns (default full,0.1)")
    p.add_argument("--gains", metavar="FILE.json|robust|nominal", action="append", default=[],
                   help="gains file or shipped set applied over the spec's gains (as for ehss sweep)")
    p.add_argument("--precision", choices=("float32", "float64"), help="overrides the spec")
    p.add_argument("--out", metavar="DIR", help="output directory (default results/worst/<name>/)")
    p.add_argument("--quiet", action="store_true", help="only the JSON lines")

    p = sub.add_parser("identify", help="identify plant and friction parameters from a rig's log (multiple "
                                        "shooting, Levenberg-Marquardt), with standard errors")
    p.add_argument("data", metavar="LOG.parquet|LOG.csv",
                   help="columns t [s], u [V] (applied command), y [m]; optional P1, P2 [Pa]")
    p.add_argument("--params", metavar="LIST", default=None,
                   help="comma-separated --set paths to identify (default: " + ",".join(IDENTIFY_DEFAULT) + ")")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="GROUP.FIELD=VALUE",
                   help="known values (and first guesses of the identified ones); @FILE.json reads a file's \"set\"")
    p.add_argument("--window-s", type=_number("--window-s"), default=0.05,
                   help="multiple-shooting window [s] (default 0.05)")
    p.add_argument("--substeps", type=int, default=4, help="plant substeps per log sample (default 4)")
    p.add_argument("--max-rel-se", type=_number("--max-rel-se"), default=0.1,
                   help="a parameter whose relative standard error exceeds this is reported as not identified "
                        "(default 0.1)")
    p.add_argument("--out", metavar="DIR", help="output directory (default results/identify/<log name>/)")
    p.add_argument("--quiet", action="store_true", help="only the JSON line")

    p = sub.add_parser("synth-log", help="a synthetic rig log (chirp, steps and dither in closed loop) from a "
                                         "given truth, to test an identification or an excitation")
    p.add_argument("--out", metavar="LOG.parquet|LOG.csv", required=True)
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="GROUP.FIELD=VALUE",
                   help="the truth: overrides of the nominal plant (repeatable; @FILE.json reads a file)")
    p.add_argument("--sensors", choices=sorted(SENSOR_PRESETS), default="bench", help="sensor preset (default bench)")
    p.add_argument("--duration", type=_number("--duration"), default=10.0, help="log length [s] (default 10)")
    p.add_argument("--rate", type=_number("--rate"), default=1000.0, help="sample rate [Hz] (default 1000)")
    p.add_argument("--substeps", type=int, default=10, help="truth plant substeps per sample (default 10)")
    p.add_argument("--seed", type=int, default=0, help="noise and dither seed (default 0)")
    p.add_argument("--no-pressure", action="store_true", help="leave the pressure columns out")

    p = sub.add_parser("report", help="HTML robustness report from sweep datasets and tuning results")
    p.add_argument("inputs", nargs="+", metavar="RESULTS_DIR", help="sweep dataset or tuning output directories")
    p.add_argument("--out", metavar="DIR", default="results/report", help="report folder (default results/report)")

    p = sub.add_parser("merge-gains", help="combine gains files (e.g. one ehss tune output per controller) into one, "
                                           "keeping each one's provenance")
    p.add_argument("files", nargs="+", metavar="FILE.json", help="gains files; each controller may come from one only")
    p.add_argument("--note", default="", help="a line on how the set was made, stored in _meta")
    p.add_argument("--pick", choices=("validation",),
                   help="several files may give a controller: keep the one with the lowest validation loss")
    p.add_argument("--out", metavar="FILE.json", required=True, help="where to write the combined gains file")

    p = sub.add_parser("search-gains", help="rerun the seeded nominal-plant search that produced the 'nominal' gain set")
    p.add_argument("--n", type=int, default=256, help="candidates per round per controller (default 256)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--precision", choices=("float32", "float64"), default="float64")
    p.add_argument("--out", metavar="FILE.json", required=True, help="where to write the gains file")
    return parser


def _setup_from(args, scenario: str | None = None):
    """Nominal set, then the gains file, sensor preset and scenario, then ``--set`` overrides."""
    from .experiments.gains import apply_gains, default_gains, paper, read_gains_file
    from .model.params import apply_overrides, expand_set_files

    args.sets = expand_set_files(args.sets)  # @FILE.json items become their assignments
    setup = paper(default_gains=False)
    setup = apply_gains(setup, default_gains())
    for path in args.gains:
        setup = apply_gains(setup, read_gains_file(path))
    setup = setup._replace(sensors=SENSOR_PRESETS[args.sensors])
    if scenario is None:
        fixed = [s for s in args.sets if s.strip().startswith("scenario.")]
        if fixed:
            raise UsageError(f"--set {fixed[0]}: the table runs the paper's five scenarios as defined; "
                             "scenario fields cannot be overridden here (use 'ehss simulate')")
    else:
        setup = setup._replace(scenario=SCENARIOS[scenario])
    return apply_overrides(setup, args.sets)


def _substeps_from(args):
    """--substeps as "auto" or a checked int."""
    if args.substeps == "auto":
        check_flag("--tolerance-um", args.tolerance_um, SPEC["tolerance_um"])
        return "auto"
    try:
        n = int(args.substeps)
    except ValueError:
        raise UsageError(f"--substeps = '{args.substeps}': allowed \"auto\" or an integer in "
                         f"[{SPEC['substeps'].lo:g}, {SPEC['substeps'].hi:g}]") from None
    return check_flag("--substeps", n, SPEC["substeps"])


def _config_from(args, settle: float, record_every=None):
    """The SimConfig of the flags; with --substeps auto its count is a placeholder (resolve it first).

    ``settle``: the scenario's settle time [s]; the metrics ignore the samples before it, so a
    duration that does not pass it would leave every metric empty. ``record_every``: None when
    no trajectory is recorded."""
    from .model.params import SimConfig

    substeps = _substeps_from(args)
    check_flag("--duration", args.duration, SPEC["duration"])
    if args.duration <= settle:
        raise UsageError(f"--duration = {args.duration:g} s must be longer than the scenario's settle time "
                         f"({settle:g} s): the metrics ignore the samples before it")
    check_flag("--rate", args.rate, SPEC["rate"])
    check_flag("--seed", args.seed, SPEC["seed"])
    if record_every is not None:
        check_flag("--record-every", record_every, CLI["record_every"])
    config = SimConfig(duration=args.duration, rate=args.rate, substeps=1 if substeps == "auto" else substeps,
                       precision=args.precision, record_every=record_every or 0)
    if config.n_steps < 1:
        raise UsageError("--duration * --rate gives no sample: increase --duration or --rate")
    if record_every and config.n_steps % record_every:
        raise UsageError(f"--record-every = {record_every} must divide the run's {config.n_steps} samples")
    return config


def _json_value(v):
    v = v.item() if hasattr(v, "item") else v
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def cmd_simulate(args) -> int:
    import jax
    import numpy as np

    from .model.scenarios import SCENARIOS
    from .simulate import TRAJ_FIELDS, row_key, simulate_jit

    setup = _setup_from(args, args.scenario)
    config = _config_from(args, float(setup.scenario.settle),
                          record_every=args.record_every if args.trajectory else None)
    if args.trajectory and not args.trajectory.endswith(".parquet"):
        raise UsageError(f"--trajectory = '{args.trajectory}' must name a .parquet file")
    t0 = time.perf_counter()
    check = None
    if _substeps_from(args) == "auto":  # the accuracy check on this one run
        from .experiments import accuracy
        from .experiments.table import table_spec

        spec = table_spec(setup, config, args.seed, record_every=0, substeps="auto", tolerance_um=args.tolerance_um,
                          controllers=[args.controller], scenarios=[(args.scenario, setup.scenario)])
        check = accuracy.choose_substeps(spec, devices=jax.local_devices()[:1])
        config = config._replace(substeps=check["substeps"])
    res = simulate_jit(args.controller, setup.gains(args.controller), setup.params, setup.scenario,
                       row_key(args.seed, 0, list(SCENARIOS).index(args.scenario)),  # the table's row key
                       config, setup.model)
    res = jax.block_until_ready(res)
    wall = time.perf_counter() - t0
    out = {"controller": args.controller, "scenario": args.scenario, "sensors": args.sensors,
           "precision": args.precision, "duration_s": args.duration, "substeps": config.substeps}
    if check is not None:
        out["accuracy"] = {"tolerance_um": check["tolerance_um"], "certified": check["certified"],
                           "max_dev_um": check["max_dev_um"][args.controller],
                           "ill_conditioned": check["n_ill_conditioned"][args.controller] > 0}
    out.update({k: _json_value(v) for k, v in res.metrics._asdict().items()})
    out["diverged"] = bool(out["diverged"])
    out["wall_s"] = round(wall, 3)
    if args.trajectory:
        import pandas as pd

        from .experiments.table import write_parquet

        traj = pd.DataFrame(np.asarray(res.trajectory), columns=list(TRAJ_FIELDS))
        write_parquet(traj, args.trajectory, {"kind": "trajectory", **out, "sets": args.sets})
        out["trajectory"] = args.trajectory
    print(json.dumps(out))
    return 0


def cmd_table(args) -> int:
    import jax

    from ._version import __version__
    from .experiments.spec import substeps_text
    from .experiments.table import format_table, ordering, run_table, write_parquet

    setup = _setup_from(args)
    config = _config_from(args, float(setup.scenario.settle))
    if args.out and not args.out.endswith(".parquet"):
        raise UsageError(f"--out = '{args.out}' must name a .parquet file")
    from .experiments.gains import DEFAULT_SET

    t0 = time.perf_counter()
    df, timing = run_table(setup, config, args.seed, substeps=_substeps_from(args), tolerance_um=args.tolerance_um)
    wall = time.perf_counter() - t0
    print(f"Table 2 in simulation ({args.sensors} sensors, {args.precision}, {args.duration:g} s, "
          f"metrics after {float(setup.scenario.settle):g} s, seed {args.seed}; gains: "
          f"{', '.join(args.gains) if args.gains else DEFAULT_SET})")
    print(format_table(df))
    print(f"{wall:.1f} s including compilation (15 closed loops x {config.n_steps} samples x "
          f"{substeps_text(timing)} substeps; the rows of 'ehss sweep sweeps/paper_table2.toml')")
    if "accuracy" in timing:
        print(_accuracy_line(timing["accuracy"]))
    if args.out:
        meta = {"kind": "table2", "sensors": args.sensors, "precision": args.precision, "seed": args.seed,
                "duration_s": args.duration, "sets": args.sets, "gains": args.gains or [DEFAULT_SET],
                "ordering": ordering(df), "ehss_jax": __version__, "jax": jax.__version__, **timing}
        write_parquet(df, args.out, meta)
        print(f"wrote {args.out}")
    return 0


def _needed_text(acc: dict, ctrls) -> str:
    """The check's estimate of the counts that would meet the tolerance, where it made one."""
    from .experiments.spec import needed_text

    est = acc.get("substeps_needed_estimate")
    if not est:
        return ""
    basis = acc.get("substeps_needed_basis") or {}
    return "; " + "; ".join(f"{c}: {needed_text(acc['tolerance_um'], est.get(c), basis.get(c))}" for c in ctrls)


def _accuracy_line(acc: dict) -> str:
    """One line on the accuracy check: the count, the largest deviation and what was left out."""
    from .experiments.spec import substeps_text

    worst = max((v for v in acc["max_dev_um"].values() if v is not None), default=0.0)
    ill = sum(acc["n_ill_conditioned"].values())
    unstable = sum(acc["n_unstable"].values())
    probes = sum(acc["n_probes"].values())
    counts = substeps_text(acc)
    held = {c: v for c, v in (acc.get("held_out") or {}).items() if v}
    if acc["certified"]:
        verdict = "certified on the probes" if held else "certified"
        if held and acc.get("holdout_share") is not None:
            verdict += f" and on the held-out rows (share beyond at most {100 * acc['holdout_share']:g} %)"
    else:
        failed = [c for c, ok in acc.get("certified_by_controller", {}).items() if not ok]
        beyond = acc.get("n_resolved_beyond") or {}
        slow = [c for c in failed if beyond.get(c)]
        searched = [c for c in failed if not beyond.get(c)]
        reasons = []
        if searched:
            reasons.append(f"for {', '.join(searched)} no count up to {acc['substeps']} met it"
                           + (f" on the probes and the held-out rows (share beyond at most "
                              f"{100 * acc['holdout_share']:g} %)" if held and acc.get("holdout_share") is not None else ""))
        if slow:
            far = max(acc["resolved_beyond_max_um"][c] or 0.0 for c in slow)
            reasons.append(f"for {', '.join(slow)}, {sum(beyond[c] for c in slow)} probes converge too slowly for "
                           f"their {acc['reference_factor']}x references to judge them and lie beyond the tolerance "
                           f"(largest {far:.3g} um from float64 references at "
                           f"{max(acc['deep_substeps'][c] for c in slow)} substeps"
                           + (f"; the resolved probes' RMSEs within {rm:.3g} um of theirs"
                              if (rm := max((acc.get('resolved_rmse_max_diff_um') or {}).get(c) or 0.0 for c in slow))
                              else "")
                           + _needed_text(acc, slow) + ")")
        verdict = "NOT certified: " + "; ".join(reasons) if reasons else "NOT certified"
    line = (f"substeps auto: {counts} ({verdict}; largest position deviation from the references {worst:.3g} um, "
            f"tolerance {acc['tolerance_um']:g} um, {probes} probes, {ill} ill-conditioned "
            f"and {unstable} unstable left out, {acc['seconds']:.1f} s)")
    later = sum((acc.get("n_left_out_beyond") or {}).values())
    if later:
        far = max(v for v in acc["left_out_beyond_max_um"].values() if v is not None)
        line += (f"\n{later} of the probes left out at a smaller count have agreeing references at the chosen "
                 f"count and lie beyond {acc['tolerance_um']:g} um there (largest {far:.3g} um)")
    if held:
        # the probes decide; the held-out design rows say how far their verdict carries to the dataset
        parts = [f"{c} {v['beyond_tolerance']}/{v['well_conditioned']}"
                 + (f" (<= {100 * v['share_beyond_upper']:.2g} %, largest {v['max_dev_um']:.3g} um)"
                    if v["share_beyond_upper"] is not None and v["beyond_tolerance"] else "")
                 for c, v in held.items()]
        rmse = [f"{c} {v['max_rmse_diff_um']:.2g} um" for c, v in held.items() if v.get("max_rmse_diff_um") is not None]
        line += (f"\nheld-out design rows beyond {acc['tolerance_um']:g} um at those counts (of the rows judged; "
                 f"bound at {100 * next(iter(held.values()))['confidence']:g} % confidence): " + ", ".join(parts)
                 + ("; their RMSEs' largest difference from the references: " + ", ".join(rmse) if rmse else ""))
    return line


def cmd_search_gains(args) -> int:
    from .experiments.gain_search import search_all
    from .experiments.gains import write_gains_file
    from .model.params import SimConfig

    check_flag("--n", args.n, CLI["n"])
    check_flag("--seed", args.seed, SPEC["seed"])
    setup, meta = search_all(n=args.n, seed=args.seed, config=SimConfig(precision=args.precision),
                             log=lambda s: print(s, file=sys.stderr))
    write_gains_file(args.out, setup, NAMES, meta)
    print(json.dumps(meta["results"]))
    return 0


def cmd_merge_gains(args) -> int:
    from .experiments.gains import merge_gains_files, write_gains_data

    data = merge_gains_files(args.files, note=args.note, pick=args.pick)
    write_gains_data(args.out, data)
    print(f"wrote {args.out}: " + ", ".join(c for c in data if not c.startswith("_")))
    return 0


def cmd_sweep(args) -> int:
    from pathlib import Path

    from .experiments.spec import load_spec

    check_flag("--num-processes", args.num_processes, CLI["num_processes"])
    if not 0 <= args.process_id < args.num_processes:
        raise UsageError(f"--process-id = {args.process_id} is out of range: allowed [0, {args.num_processes - 1}]")
    if args.num_processes > 1 and not args.coordinator:
        raise UsageError("--coordinator HOST:PORT is required with --num-processes > 1")
    if args.num_processes > 1 and args.overwrite:
        raise UsageError("--overwrite is not supported with several processes: clear the directory first")
    spec = load_spec(args.spec, overrides={"chunk_size": args.chunk_size, "block": args.block, "precision": args.precision,
                                           "out": args.out, "conditioning": True if args.conditioning else None},
                     gains_files=args.gains)
    if spec.tune is not None:
        raise UsageError(f"{args.spec} is a tune spec (it has a [tune] table): run it with 'ehss tune'")
    if spec.precision == "float64":
        from ._platform import enable_x64

        enable_x64()
    import jax

    if args.coordinator:
        jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.num_processes,
                                   process_id=args.process_id, local_device_ids=None)
    n_dev = len(jax.local_devices())
    from .experiments import store
    from .experiments.spec import substeps_text
    from .experiments.sweep import check_fit, default_out_dir, run_sweep, summarize

    try:
        check_fit(spec, n_dev)
    except ValueError as exc:
        raise UsageError(str(exc)) from None

    out_dir = Path(args.out) if args.out else default_out_dir(spec)
    say = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr))
    say(f"sweep '{spec.name}': {spec.n_rows} variations = {len(spec.controllers)} controllers x "
        f"{len(spec.scenarios)} scenarios x {spec.n_plants} plants, {spec.precision}, chunks of {spec.chunk_size}, "
        f"{n_dev} device(s), process {args.process_id + 1}/{args.num_processes} -> {out_dir}")
    try:
        info = run_sweep(spec, out_dir, overwrite=args.overwrite, quiet=args.quiet, process_id=args.process_id,
                         num_processes=args.num_processes)
    except store.DatasetMismatch as exc:
        raise UsageError(str(exc)) from None
    if info["interrupted"]:
        print(f"interrupted after {info['rows_simulated']} new variations; rerun the same command to resume "
              f"({out_dir})", file=sys.stderr)
        return 130
    rate = info["variations_per_s"]
    print(f"{info['rows_simulated']} variations simulated ({info['rows_skipped']} already present) in "
          f"{info['wall_s']:.1f} s: {rate:.4g} variations/s, {info['substeps_per_s']:.3g} plant substeps/s at "
          f"{substeps_text(info)} substeps")
    if info.get("accuracy"):
        print(_accuracy_line(info["accuracy"]))
    if info["complete"]:
        print(f"summary (RMSE spec {spec.rmse_spec_mm:g} mm):")
        summary = summarize(out_dir, spec.rmse_spec_mm)
        cond = "ill_conditioned" in summary[0]
        print(f"  {'controller':<10}{'runs':>8}{'median RMSE':>14}{'p95 RMSE':>12}{'under spec':>12}{'diverged':>10}"
              f"{'p95 du_rms':>13}" + (f"{'ill-conditioned':>17}" if cond else ""))
        for r in summary:
            print(f"  {r['controller']:<10}{r['runs']:>8}{r['median_rmse_mm']:>11.4g} mm{r['p95_rmse_mm']:>9.4g} mm"
                  f"{100 * r['share_under_spec']:>11.1f}%{r['diverged']:>10}{r['p95_du_rms']:>11.3g} V"
                  + (f"{r['ill_conditioned']:>17}" if cond else ""))
    else:
        print("this process's chunks are done; the dataset is complete when every process has finished")
    print(f"dataset: {out_dir}")
    return 0


def cmd_tune(args) -> int:
    from .experiments.tune import load_tune, run_tune, tune_overrides

    spec, cfg = load_tune(args.spec, gains_files=args.gains)
    for name in ("budget_s", "max_evals"):
        v = getattr(args, name)
        if v is not None and not v > 0:
            raise UsageError(f"--{name.replace('_', '-')} = {v:g}: must be > 0")
    cfg = tune_overrides(cfg, method=args.method, budget_s=args.budget_s, max_evals=args.max_evals)
    if spec.precision == "float64":
        from ._platform import enable_x64

        enable_x64()
    say = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr))
    info = run_tune(spec, cfg, args.out, log=say, quiet=args.quiet)
    mem = info["peak_bytes_step"]
    print(f"{info['controller']} by {info['method']}: loss {info['loss_before']:.4g} -> {info['loss_after']:.4g} "
          f"(training{picked_start(info)}), validation {info['validation_before']:.4g} -> {info['validation_after']:.4g} "
          f"({info['stopped']}); {info['evaluations']:g} evaluations, {info['closed_loops_spent']:.0f} closed "
          f"loops, {info['wall_s']:.1f} s + {info['compile_s']:.1f} s compile"
          + (f", step program {mem / 2**20:.2f} MiB (XLA memory analysis)" if mem else ""))
    print("tuned gains: " + ", ".join(f"{k} = {v:.5g}" for k, v in info["gains_after"].items()))
    print(f"wrote {info['out_dir']}/gains.json, history.parquet, summary.json")
    return 0


def picked_start(info: dict) -> str:
    """Where the method began, when a candidate start beat the spec's own gains: the summary's
    "loss before" is the spec's gains' loss, and beside a picked start's it would overstate
    what the tuning did (tune_wfc: 18.4 mm for the w/FC gains, 0.168 for the nested BSC design
    every method begins from)."""
    label = info.get("start", "init")
    if label == "init" or label not in info.get("start_losses", {}):
        return ""
    return f"; began from the start {label}, {info['start_losses'][label]:.4g}"


def cmd_worst(args) -> int:
    from .experiments.spec import load_spec
    from .experiments.worst import run_worst

    check_flag("--starts", args.starts, CLI["starts"])
    check_flag("--steps", args.steps, CLI["steps"])
    windows = []
    for item in str(args.window_s).split(","):
        item = item.strip()
        if item == "full":
            windows.append(None)
            continue
        try:
            v = float(item)
        except ValueError:
            raise UsageError(f"--window-s: {item!r} is neither 'full' nor a number of seconds") from None
        windows.append(check_flag("--window-s", v, CLI["window_s"]))
    spec = load_spec(args.spec, overrides={"precision": args.precision}, gains_files=args.gains)
    if spec.tune is not None:
        raise UsageError(f"{args.spec} is a tune spec (it has a [tune] table): give the sweep spec of its box")
    ctrls = args.controller or list(spec.controllers)
    for c in ctrls:
        if c not in spec.controllers:
            raise UsageError(f"--controller {c}: not a controller of {args.spec}; allowed: {', '.join(spec.controllers)}")
    if len(set(ctrls)) != len(ctrls):
        raise UsageError("--controller: a controller is given twice")
    if spec.precision == "float64":
        from ._platform import enable_x64

        enable_x64()
    from .experiments.worst import uncertain_box

    uncertain_box(spec)  # a spec without uncertain parameters fails here, before anything runs
    say = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr))
    out = run_worst(spec, ctrls, dataset=args.dataset, n_starts=args.starts, steps=args.steps,
                    windows_s=tuple(windows), out_dir=args.out, log=say, quiet=args.quiet)
    for s in out:
        print(json.dumps({k: _json_value(v) for k, v in s.items()}))
    return 0


def cmd_identify(args) -> int:
    from pathlib import Path

    from .experiments.gains import paper
    from .experiments.identify import run_identify
    from .model.params import apply_overrides, expand_set_files

    sets = expand_set_files(args.sets)
    setup = apply_overrides(paper(), sets)
    names = IDENTIFY_DEFAULT if args.params is None else tuple(args.params.split(","))
    out = args.out or str(Path("results") / "identify" / Path(args.data).stem)
    say = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr))
    res = run_identify(args.data, setup, names, out_dir=out, sets=sets, window_s=args.window_s,
                       substeps=args.substeps, max_rel_se=args.max_rel_se, log_fn=say)
    if not args.quiet:
        print(f"{'parameter':18s} {'value':>12s} {'std error':>11s} {'rel':>8s}", file=sys.stderr)
        for n, q in res["params"].items():
            if q["identified"]:
                print(f"{n:18s} {q['value']:12.5g} {q['se']:11.3g} {q['rel_se']:8.2%}", file=sys.stderr)
            else:
                why = ("on a bound" if q["at_bound"] else "no information" if q["rel_se"] is None
                       else f"relative std error {q['rel_se']:.3g}")
                print(f"{n:18s} {'not identified':>12s} ({why})", file=sys.stderr)
        if not res["fit"]["adequate"]:
            print(f"the model does not explain the log (converged {res['fit']['converged']}, position residual "
                  f"autocorrelation {res['fit']['residual_correlation']:.3g}): nothing is reported as identified",
                  file=sys.stderr)
        for w in res["weak_directions"]:
            se = "unbounded" if w["rel_se"] is None else f"{w['rel_se']:.3g}"
            print(f"weak direction (rel. std error {se}): "
                  + ", ".join(f"{k} {v:+.2f}" for k, v in w["loadings"].items()), file=sys.stderr)
        print(f"wrote {out}/identified.json, fit.parquet, identified_sweep.toml, identified_tune_*.toml",
              file=sys.stderr)
    line = {"out": out, "adequate": res["fit"]["adequate"],
            "identified": {n: q["value"] for n, q in res["params"].items() if q["identified"]},
            "rel_se": {n: q["rel_se"] for n, q in res["params"].items()}, "unidentified": res["unidentified"],
            "rmse_y_um": res["fit"]["rmse_y_m"] * 1e6, "converged": res["fit"]["converged"],
            "seconds": res["fit"]["seconds"]}
    print(json.dumps({k: _json_value(v) for k, v in line.items()}))
    return 0


def cmd_synth_log(args) -> int:
    from .experiments.gains import paper
    from .experiments.identify import Excitation, synth_log
    from .experiments.rig_log import write_log
    from .model.params import apply_overrides, expand_set_files
    from ._platform import enable_x64

    enable_x64()
    if not str(args.out).lower().endswith((".parquet", ".csv")):
        raise UsageError(f"--out '{args.out}': the log is written as .parquet or .csv")
    check_flag("--substeps", args.substeps, CLI["log_substeps"])
    check_flag("--rate", args.rate, CLI["log_rate"])
    check_flag("--duration", args.duration, CLI["log_duration"])
    check_flag("--seed", args.seed, SPEC["seed"])
    sets = expand_set_files(args.sets)
    setup = paper()._replace(sensors=SENSOR_PRESETS[args.sensors])
    setup = apply_overrides(setup, sets)
    log = synth_log(setup, duration=args.duration, rate=args.rate, substeps=args.substeps, seed=args.seed)
    meta = {"kind": "synthetic_log", "truth_sets": sets, "sensors": args.sensors, "duration_s": args.duration,
            "rate_hz": args.rate, "substeps": args.substeps, "seed": args.seed,
            "excitation": Excitation()._asdict()}
    write_log(args.out, log["t"], log["u"], log["y"], None if args.no_pressure else log["P1"],
              None if args.no_pressure else log["P2"], meta=meta)
    print(json.dumps({"out": args.out, "samples": len(log["t"]), **{k: meta[k] for k in ("truth_sets", "seed")}}))
    return 0


def cmd_report(args) -> int:
    from .report import ReportError, build_report, classify

    try:
        for p in args.inputs:  # every input is checked before anything is written
            classify(p)
    except ReportError as exc:
        raise UsageError(str(exc)) from None
    index = build_report(args.inputs, args.out)
    print(f"wrote {index}")
    return 0


COMMANDS = {"simulate": cmd_simulate, "table": cmd_table, "sweep": cmd_sweep, "tune": cmd_tune, "report": cmd_report,
            "search-gains": cmd_search_gains, "merge-gains": cmd_merge_gains, "worst": cmd_worst,
            "identify": cmd_identify, "synth-log": cmd_synth_log}


def main(argv=None) -> int:
    from ._platform import configure_cpu, use_compilation_cache

    # The command owns its process, so it takes the throughput flags and the persistent
    # compilation cache (the library does neither).
    try:
        configure_cpu()
    except RuntimeError:  # called in-process after JAX started (tests, notebooks): keep the devices there are
        pass
    use_compilation_cache()
    parser = build_parser()
    args = parser.parse_args(argv)  # argparse itself exits 2 on unknown choices
    if args.command == "identify":  # identification runs in float64 (Gauss-Newton on 1e-7 m residuals)
        from ._platform import enable_x64

        enable_x64()
    if getattr(args, "precision", None) == "float64" and args.command not in ("sweep", "tune"):  # specs decide
        from ._platform import enable_x64

        enable_x64()
    try:
        return COMMANDS[args.command](args)
    except (ParamError, UsageError, SpecError) as exc:
        print(f"ehss {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
