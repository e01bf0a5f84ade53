"""substeps = "auto": the accuracy check picks the fewest substeps meeting the tolerance, and is checked
here against runs it did not make (40 substeps, the plain single-run entry point)."""

import json

import jax
import numpy as np
import pandas as pd
import pytest

import ehss_jax as E
from ehss_jax import cli
from ehss_jax.experiments import accuracy
from ehss_jax.experiments.schema import SpecError
from ehss_jax.experiments.spec import parse_spec
from ehss_jax.experiments.sweep import run_sweep
from ehss_jax.experiments.variations import rows, setup_from_columns
from ehss_jax.experiments import store
from ehss_jax.simulate import TRAJ_FIELDS, row_key, simulate, specialise

# A stiff plant (20 kg, beta 1.4e9, 200 Hz valve, sigma0 1e8) under the nominal-plant BSC (its
# stiff gains; the robust defaults are gentler) at a 500 Hz control rate: 2 ms samples, so a
# few substeps are far too coarse (measured: 11 um at 2, 0.85 at 4).
STIFF = """
name = "stiff"
gains_file = "nominal"
precision = "float64"
duration = 1.0
settle = 0.2
rate = 500.0
sensors = "clean"
substeps = "auto"
controllers = ["bsc"]
scenarios = ["s30_050"]
chunk_size = 4
block = 4
record_every = 1
[params.plant]
m = 20.0
beta = 1.4e9
tau_v = 7.958e-4
[params.friction]
sigma0 = 1e8
"""

# A benign box for the sweep-level check (every row well-conditioned).
BOX = """
name = "box"
seed = 3
precision = "float64"
duration = 1.0
settle = 0.2
sensors = "clean"
substeps = "auto"
tolerance_um = 0.5
controllers = ["bsc"]
scenarios = ["s30_050"]
chunk_size = 4
block = 4
record_every = 1
[sampling]
design = "sobol"
n = 4
[params.plant]
m = { dist = "uniform", low = 36.0, high = 44.0 }
[params.friction]
sigma0 = { dist = "loguniform", low = 1e5, high = 1e6 }
"""


# the plain single run, with the substep count a runtime argument: one program per controller
# serves every count these tests compare (a static count compiles one per count)
_single = jax.jit(simulate, static_argnames=("controller", "config"))


def _y(spec, n_sub, row=0, ctrl=None):
    """y(t) of one row by the plain jitted single run (not the check's batched path), at n_sub substeps."""
    ctrl = ctrl or spec.controllers[0]
    row += spec.controllers.index(ctrl) * spec.rows_per_controller  # the rows are controller-major
    cols = rows(spec, row, row + 1)
    setup = setup_from_columns({k: v[0] for k, v in cols.items() if isinstance(v[0], float)}, ctrl)
    cfg = E.SimConfig(duration=spec.duration, rate=spec.rate, substeps=1, precision=spec.precision, record_every=1)
    key = row_key(spec.seed, int(cols["sample_id"][0]), int(cols["scenario_index"][0]))
    res = _single(ctrl, setup.gains(ctrl), setup.params, setup.scenario, key, specialise(cfg, setup.params),
                  setup.model, np.int32(n_sub))
    return np.asarray(res.trajectory)[:, TRAJ_FIELDS.index("y")]


def test_auto_picks_more_where_two_substeps_are_not_enough():
    """Each controller gets its own fewest count: on this plant the stiff BSC needs more than 2
    substeps, the PID does not (measured: 2 and 4)."""
    spec = parse_spec(STIFF.replace('controllers = ["bsc"]', 'controllers = ["pid", "bsc"]'))
    rec = accuracy.choose_substeps(spec)
    by = rec["substeps_by_controller"]
    assert rec["certified"] and by["bsc"] > 2 and by["pid"] < by["bsc"] and rec["substeps"] == by["bsc"]
    for ctrl in ("pid", "bsc"):
        # the claim, checked independently against 40 substeps by the single-run path
        y40 = _y(spec, 40, ctrl=ctrl)
        assert 1e6 * np.max(np.abs(_y(spec, by[ctrl], ctrl=ctrl) - y40)) <= 1.0
        # and a count below the chosen one misses the tolerance against its 8x reference
        below = [p for p in accuracy.CANDIDATES if p < by[ctrl]][-1]
        assert 1e6 * np.max(np.abs(_y(spec, below, ctrl=ctrl) - _y(spec, 8 * below, ctrl=ctrl))) > 1.0
    assert 1e6 * np.max(np.abs(_y(spec, 2, ctrl="bsc") - _y(spec, 40, ctrl="bsc"))) > 1.0, \
        "2 substeps should really miss 1 um here"


def test_auto_sweep_rows_are_within_the_tolerance_of_40_substeps(tmp_path):
    info = run_sweep(parse_spec(BOX), tmp_path / "auto", quiet=True)
    ref = run_sweep(parse_spec(BOX.replace('substeps = "auto"\ntolerance_um = 0.5', "substeps = 40")),
                    tmp_path / "forty", quiet=True)
    assert info["accuracy"]["certified"] and info["substeps"] == info["accuracy"]["substeps"]
    assert ref["accuracy"] is None and ref["substeps"] == 40
    ta = store.read_trajectories(tmp_path / "auto").sort_values(["variation_id", "t"])
    tb = store.read_trajectories(tmp_path / "forty").sort_values(["variation_id", "t"])
    dev = np.abs(ta["y"].to_numpy() - tb["y"].to_numpy())
    assert len(ta) == len(tb) == 4 * 1000 and 1e6 * dev.max() <= 0.5
    a = pd.read_parquet(tmp_path / "auto").sort_values("variation_id")
    b = pd.read_parquet(tmp_path / "forty").sort_values("variation_id")
    np.testing.assert_allclose(a["rmse_mm"], b["rmse_mm"], rtol=0, atol=0.5e-3)


def test_the_choice_is_recorded_and_a_resume_keeps_it(tmp_path, capsys):
    p = tmp_path / "box.toml"
    p.write_text(BOX)
    assert cli.main(["sweep", str(p), "--out", str(tmp_path / "d"), "--quiet"]) == 0
    out = capsys.readouterr().out
    ident = json.loads((tmp_path / "d" / "_dataset.json").read_text())
    acc = ident["accuracy"]
    assert f"substeps auto: {acc['substeps']} (certified" in out
    assert acc["tolerance_um"] == 0.5 and acc["reference_factor"] == 8
    assert len(acc["probes"]) == acc["n_probes"]["bsc"] >= 4 + 4  # 4 design rows, corners of a 2-d box
    assert {"stiff corner, s30_050", "least-damped corner, s30_050"} <= {q["probe"] for q in acc["probes"]}
    import pyarrow.parquet as pq

    meta = json.loads(pq.read_schema(tmp_path / "d" / "part-000000.parquet").metadata[b"ehss"])
    assert meta["substeps"] == acc["substeps"] and meta["accuracy"]["certified"]
    # a rerun of the finished dataset keeps its count and checks it again on its worst rows
    assert cli.main(["sweep", str(p), "--out", str(tmp_path / "d"), "--quiet"]) == 0
    again = json.loads((tmp_path / "d" / "_dataset.json").read_text())["accuracy"]
    assert again["substeps"] == acc["substeps"]
    worst = [q for q in again["resume_check"]["n_probes"].values()][0]
    assert worst > acc["n_probes"]["bsc"]  # the dataset's worst rows joined the probes
    # a rerun with --overwrite chooses again, the old rows' worst among the probes, and rewrites the rows
    before = (tmp_path / "d" / "part-000000.parquet").stat().st_mtime_ns
    assert cli.main(["sweep", str(p), "--out", str(tmp_path / "d"), "--quiet", "--overwrite"]) == 0
    fresh = json.loads((tmp_path / "d" / "_dataset.json").read_text())["accuracy"]
    assert "resume_check" not in fresh and fresh["n_probes"]["bsc"] == worst
    assert (tmp_path / "d" / "part-000000.parquet").stat().st_mtime_ns != before


def test_probes_cover_the_box_corners():
    spec = parse_spec(BOX)
    bx = accuracy.box(spec)
    assert bx["plant.m"] == (36.0, 44.0) and bx["friction.sigma0"] == (1e5, 1e6)
    cols, labels = accuracy.probe_rows(spec)["bsc"]
    stiff = labels.index("stiff corner, s30_050")
    assert cols["plant.m"][stiff] == 36.0 and cols["friction.sigma0"][stiff] == 1e6
    # integration error, not noise: quantiser and sensor noise are off on every probe
    assert not cols["sensors.pos_quant"].any() and not cols["sensors.pos_noise"].any()
    # an unbounded distribution's box is its central 99.9 % (z = 3.2905)
    n = parse_spec(BOX.replace('m = { dist = "uniform", low = 36.0, high = 44.0 }',
                               'm = { dist = "lognormal", median = 40.0, sigma = 0.1 }'))
    lo, hi = accuracy.box(n)["plant.m"]
    assert lo == pytest.approx(40.0 * np.exp(-0.32905), rel=1e-4) and hi == pytest.approx(40.0 * np.exp(0.32905), rel=1e-4)


@pytest.mark.parametrize("line, field", [
    ('substeps = "fast"', "substeps"),
    ("substeps = 0", "substeps"),
    ('substeps = "auto"\ntolerance_um = 0.0', "tolerance_um"),
    ("substeps = 4\ntolerance_um = 1.0", "tolerance_um"),
    ('substeps = "auto"\nsubsteps_max = 0', "substeps_max"),
    ("substeps = { bsc = 0 }", r"substeps\.bsc = 0 is out of range"),
    ("substeps = { pid = 2 }", "substeps: .*missing bsc; not in controllers: pid"),
    ("substeps = 4\nholdout_share = 0.1", "holdout_share applies to substeps"),
    ('substeps = "auto"\nholdout_share = 1.5', "holdout_share"),
    ('substeps = "auto"\nholdout_rows = -1', "holdout_rows"),
    # 0 of 20 rows beyond gives a 95 % bound of 0.139: a share of 0.1 cannot be shown on 20 rows
    ('substeps = "auto"\nholdout_rows = 20\nholdout_share = 0.1', r"holdout_share = 0.1 cannot be shown on holdout_rows = 20.*0\.139"),
])
def test_bad_substeps_settings_name_the_field(line, field):
    text = BOX.replace('substeps = "auto"\ntolerance_um = 0.5', line)
    with pytest.raises(SpecError, match=field):
        parse_spec(text)


def test_a_table_of_counts_runs_each_controller_at_its_own(tmp_path):
    """substeps = { pid = 1, bsc = 3 }: each controller's rows equal the plain single run at its
    count, and each part records its count."""
    import pyarrow.parquet as pq

    text = (BOX.replace('substeps = "auto"\ntolerance_um = 0.5', "substeps = { pid = 1, bsc = 3 }")
            .replace('controllers = ["bsc"]', 'controllers = ["pid", "bsc"]').replace("n = 4", "n = 1"))
    spec = parse_spec(text)
    info = run_sweep(spec, tmp_path / "d", quiet=True)
    assert info["substeps_by_controller"] == {"pid": 1, "bsc": 3} and info["substeps"] == 3
    tr = store.read_trajectories(tmp_path / "d")
    for part in sorted((tmp_path / "d").glob("part-*.parquet")):
        meta = json.loads(pq.read_schema(part).metadata[b"ehss"])
        assert meta["substeps"] == {"pid": 1, "bsc": 3}[meta["controller"]]
    for ctrl, n in (("pid", 1), ("bsc", 3)):
        y = tr[tr.controller == ctrl].sort_values("t")["y"].to_numpy()
        np.testing.assert_allclose(y, _y(spec, n, ctrl=ctrl), rtol=0, atol=1e-12)
    assert np.max(np.abs(_y(spec, 1, ctrl="bsc") - _y(spec, 3, ctrl="bsc"))) > 1e-9  # the counts differ visibly


def test_simulate_reports_its_substeps_and_accuracy(capsys):
    # a short run (metrics after 0.2 s): a run that ends at the settle time is refused
    short = ["--duration", "0.5", "--set", "scenario.settle=0.2"]
    assert cli.main(["simulate", "--controller", "pid", *short, "--sensors", "clean",
                     "--precision", "float64"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["accuracy"]["certified"] and out["accuracy"]["max_dev_um"] <= 1.0
    assert out["substeps"] in accuracy.CANDIDATES
    assert cli.main(["simulate", "--controller", "pid", *short, "--substeps", "7"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["substeps"] == 7 and "accuracy" not in out
    assert cli.main(["simulate", "--controller", "pid", "--substeps", "many"]) == 2
    assert "--substeps" in capsys.readouterr().err


def test_runtime_and_static_substep_counts_agree():
    """The block program takes the count at run time; the single run compiles it in."""
    spec = parse_spec(STIFF.replace('substeps = "auto"', "substeps = 3"))
    ta = _y(spec, 3)
    cols = rows(spec, 0, 1)
    from ehss_jax.simulate import run_blocks

    setup = setup_from_columns({k: np.repeat(v, 4) for k, v in cols.items() if isinstance(v[0], float)}, "bsc")
    res = run_blocks("bsc", spec.config(), (setup.gains("bsc"), setup.params, setup.scenario, setup.model),
                     np.zeros(4, np.int32), np.zeros(4, np.int32), spec.seed, 4, jax.local_devices()[:1])
    tb = res.trajectory[0, :, TRAJ_FIELDS.index("y")]
    np.testing.assert_allclose(tb, ta, rtol=0, atol=1e-12)


def test_conditioning_flags_rows_whose_rmse_moves_with_one_substep_more(tmp_path):
    """The flag, recomputed here from two plain sweeps at n and n + 1 substeps."""
    text = BOX.replace('substeps = "auto"\ntolerance_um = 0.5', "substeps = 2\nconditioning = true")
    text = text.replace('sensors = "clean"', 'sensors = "bench"').replace("record_every = 1\n", "")
    text = text.replace('controllers = ["bsc"]', 'controllers = ["pid", "bsc"]')
    text = text.replace('high = 44.0', 'high = 300.0').replace('low = 1e5, high = 1e6', 'low = 1e4, high = 1e8')
    run_sweep(parse_spec(text), tmp_path / "c", quiet=True)
    plain = text.replace("conditioning = true\n", "")
    run_sweep(parse_spec(plain), tmp_path / "n2", quiet=True)
    run_sweep(parse_spec(plain.replace("substeps = 2", "substeps = 3")), tmp_path / "n3", quiet=True)
    c, a, b = (pd.read_parquet(tmp_path / d).sort_values("variation_id").reset_index(drop=True) for d in ("c", "n2", "n3"))
    np.testing.assert_array_equal(c["rmse_mm"], a["rmse_mm"])  # the flagged dataset's own rows are the plain ones
    spread = np.abs(a["rmse_mm"] - b["rmse_mm"])
    ok = ~a["diverged"] & ~b["diverged"]
    np.testing.assert_allclose(c["rmse_spread_mm"][ok], spread[ok], rtol=0, atol=0)
    want = (a["diverged"] != b["diverged"]) | (ok & (spread > np.maximum(1e-3, 0.01 * a["rmse_mm"])))
    np.testing.assert_array_equal(c["ill_conditioned"].to_numpy(), want.to_numpy())
    assert c["ill_conditioned"].dtype == bool and "ill_conditioned" not in a.columns


def test_sweep_conditioning_flag_adds_the_columns_and_the_summary_count(tmp_path, capsys):
    p = tmp_path / "box.toml"
    p.write_text(BOX.replace('substeps = "auto"\ntolerance_um = 0.5', "substeps = 2").replace("record_every = 1\n", ""))
    assert cli.main(["sweep", str(p), "--out", str(tmp_path / "c"), "--quiet", "--conditioning"]) == 0
    out = capsys.readouterr().out
    assert "ill-conditioned" in out
    df = pd.read_parquet(tmp_path / "c")
    assert {"rmse_spread_mm", "ill_conditioned"} <= set(df.columns)
    assert json.loads((tmp_path / "c" / "_dataset.json").read_text())["spec_hash"] != parse_spec(p.read_text()).hash


def test_a_tuning_run_rechecks_its_count_at_the_tuned_gains():
    """Tuning certifies its count at the start gains; the tuned design is checked again at that
    count (tune._accuracy_after). At 3 substeps on this plant the gentle robust BSC design is
    certified and the stiff nominal one is not (against 40 substeps: 0.58 and 2.97 um), and the
    single-run path agrees on both verdicts."""
    import dataclasses

    from ehss_jax.experiments import tune as T
    from ehss_jax.experiments.gains import shipped_gains

    spec = accuracy.resolved(parse_spec(STIFF), 3)  # as if the start's check had chosen 3
    stiff = spec.gains["bsc"]
    gentle = stiff._replace(**shipped_gains("robust")["bsc"])
    assert gentle != stiff
    verdicts = {}
    for name, g in (("gentle", gentle), ("stiff", stiff)):
        rec = T._accuracy_after(spec, "bsc", g)
        assert rec["substeps_by_controller"] == {"bsc": 3} and "probes" not in rec
        verdicts[name] = rec["certified"]
        # independently: the plain single run of the same design at 3 against 40 substeps
        with_g = dataclasses.replace(spec, gains={"bsc": g})
        dev = 1e6 * np.max(np.abs(_y(with_g, 3) - _y(with_g, 40)))
        assert (dev <= 1.0) == rec["certified"], (name, dev, rec["max_dev_um"])
    assert verdicts == {"gentle": True, "stiff": False}
    explicit = parse_spec(STIFF.replace('substeps = "auto"', "substeps = 3"))
    assert T._accuracy_after(explicit, "bsc", stiff) is None  # an explicit count: no check


# The Monte Carlo box's kind of plants (wide mass, oil, valve and friction ranges) over 3 s, where
# PID's slow events make a few design rows converge slowly: the probes pass at 3 substeps and 2 of
# the 31 held-out rows do not (measured, session 26).
WIDE = """
name = "wide"
seed = 3
precision = "float64"
duration = 3.0
settle = 0.2
sensors = "clean"
substeps = "auto"
holdout_rows = 32
controllers = ["pid"]
scenarios = ["s30_050"]
chunk_size = 4
block = 4
[sampling]
design = "sobol"
n = 48
[params.plant]
m = { dist = "loguniform", low = 20.0, high = 300.0 }
beta = { dist = "loguniform", low = 2e8, high = 1.4e9 }
Ct = { dist = "loguniform", low = 1e-14, high = 1e-11 }
B = { dist = "uniform", low = 0.0, high = 1e4 }
tau_v = { dist = "loguniform", low = 7.958e-4, high = 3.183e-3 }
[params.friction]
sigma0 = { dist = "loguniform", low = 1e4, high = 1e8 }
Fc = { dist = "loguniform", low = 10.0, high = 300.0 }
Fs_ratio = { dist = "uniform", low = 1.0, high = 2.0 }
vs = { dist = "loguniform", low = 1e-3, high = 5e-2 }
"""


def test_share_upper_is_the_one_sided_clopper_pearson_bound():
    """The bound p on a share from k of m is where P(X <= k | m, p) falls to 5 % (the binomial's own
    CDF, not the beta quantile the code uses); with none beyond it is 1 - 0.05^(1/m)."""
    from scipy.stats import binom

    for k, m in [(0, 128), (2, 31), (26, 452), (30, 31)]:
        p = accuracy.share_upper(k, m)
        assert binom.cdf(k, m, p) == pytest.approx(0.05, rel=1e-6) and k / m < p < 1.0
    assert accuracy.share_upper(0, 128) == pytest.approx(1.0 - 0.05 ** (1 / 128), rel=1e-9)
    assert accuracy.share_upper(5, 5) == 1.0 and accuracy.share_upper(0, 0) is None


def test_held_out_rows_are_design_rows_that_are_not_probes():
    spec = parse_spec(WIDE)
    probes = accuracy.probe_rows(spec)
    held = accuracy.holdout_rows(spec, probes)["pid"]
    ids, probed = held["variation_id"], set(probes["pid"][0]["variation_id"].tolist())
    # 16 design rows and the template row of the corners are probes: 31 of the 48 rows are free
    assert len(probed) == 17 and len(ids) == 31 == len(set(ids.tolist())) and not set(ids.tolist()) & probed
    for j, v in enumerate(ids):  # each is the design's own row, quantiser and noise off
        own = rows(spec, int(v), int(v) + 1)
        assert held["plant.m"][j] == own["plant.m"][0] and held["friction.sigma0"][j] == own["friction.sigma0"][0]
    assert not held["sensors.pos_quant"].any() and not held["sensors.pos_noise"].any()
    assert accuracy.holdout_rows(spec, probes, n=0)["pid"] == {}
    # a rerun's probes add the dataset's worst rows: those leave the sample, no other row does
    small = accuracy.holdout_rows(spec, probes, n=12)["pid"]["variation_id"]
    gone = [int(v) for v in small[:3]]
    worst = {"pid": {k: np.concatenate([rows(spec, r, r + 1)[k] for r in gone]) for k in rows(spec, 0, 1)}}
    again = accuracy.holdout_rows(spec, accuracy.probe_rows(spec, worst), n=12)["pid"]["variation_id"]
    assert set(small.tolist()) - set(gone) <= set(again.tolist()) and not set(gone) & set(again.tolist())
    assert len(again) == 12
    # a design whose rows are all probes leaves none to hold out
    assert accuracy.holdout_rows(parse_spec(BOX), accuracy.probe_rows(parse_spec(BOX)))["bsc"] == {}


@pytest.mark.slow  # two checks and 31 rows at three counts by the single-run path: about 40 s
def test_held_out_rows_catch_what_the_probes_pass_and_holdout_share_raises_the_count():
    spec = parse_spec(WIDE)
    rec = accuracy.choose_substeps(spec)
    n = rec["substeps_by_controller"]["pid"]
    v = rec["held_out"]["pid"]
    # not certified: probes its 8n references could not judge converge, and lie beyond 1 um
    assert not rec["certified"] and rec["n_resolved_beyond"]["pid"] >= 1
    assert v["substeps"] == n and v["rows"] == 31 and v["beyond_tolerance"] >= 1
    held = accuracy.holdout_rows(spec, accuracy.probe_rows(spec))["pid"]

    def beyond(count):
        """Held-out rows beyond 1 um of 8x the count, by the plain single run (not the check's batched path)."""
        out = []
        for vid in held["variation_id"]:
            d = 1e6 * np.max(np.abs(_y(spec, count, row=int(vid)) - _y(spec, 8 * count, row=int(vid))))
            out.append(d > spec.tolerance_um)
        return int(np.sum(out))

    # the record's count of rows beyond (no row of this clean, 3 s box is ill-conditioned or unstable)
    assert v["ill_conditioned"] == 0 and v["unstable"] == 0 and beyond(n) == v["beyond_tolerance"]
    # the probes left out by their 8n references are judged again against 128 and 129 substeps
    left = [q for q in rec["probes"] if q["deep_spread_um"] is not None]
    resolved = [q for q in left if q["resolved"]]
    assert rec["deep_substeps"]["pid"] == 128 and rec["n_resolved"]["pid"] == len(resolved) >= 1
    assert rec["n_ill_conditioned"]["pid"] == len(left) - len(resolved) == sum(q["ill_conditioned"] for q in left)
    assert rec["max_dev_um"]["pid"] == pytest.approx(max(q["deep_dev_um"] for q in resolved))
    design = [q for q in resolved if q["probe"].startswith("design row ")]
    assert any(q["resolved_beyond"] for q in design)  # measured: design row 2, 13.5 um (and 4 corners)
    for q in design:  # a design row: the single-run path can check it
        r = int(q["probe"].split()[2].rstrip(","))
        ref = _y(spec, 128, row=r)
        assert 1e6 * np.max(np.abs(_y(spec, 129, row=r) - ref)) <= 0.25 * spec.tolerance_um
        dev = 1e6 * np.max(np.abs(_y(spec, n, row=r) - ref))
        assert dev == pytest.approx(q["deep_dev_um"], rel=1e-2) and (dev > 1.0) == q["resolved_beyond"]
        # why the check's first stage left it out: its 8n and 8n + 1 references disagree (at some count up to n)
        assert any(1e6 * np.max(np.abs(_y(spec, 8 * k + 1, row=r) - _y(spec, 8 * k, row=r))) > 0.25
                   for k in range(1, n + 1))
    # asked for a share of at most 15 %, the check goes on to a count whose held-out bound meets it
    strict = parse_spec(WIDE.replace("holdout_rows = 32", "holdout_rows = 32\nholdout_share = 0.15"))
    rec2 = accuracy.choose_substeps(strict)
    n2 = rec2["substeps_by_controller"]["pid"]
    v2 = rec2["held_out"]["pid"]
    assert n2 > n and v2["substeps"] == n2 and v2["share_beyond_upper"] <= 0.15
    assert rec2["certified"] == (rec2["n_resolved_beyond"]["pid"] == 0)
    assert accuracy.share_upper(v["beyond_tolerance"], v["well_conditioned"]) > 0.15  # why n did not do
    assert beyond(n2) == v2["beyond_tolerance"] < v["beyond_tolerance"]


def test_deep_references_resolve_a_slowly_converging_probe_and_keep_a_chaotic_one_out(monkeypatch):
    """The check's rule on three synthetic probes whose errors are known in closed form (the
    engine is replaced by them): one converges fast (0.1 um at 1 substep), one at first order
    (e(k) = 300 um / k: its 8- and 9-substep references differ by 4.2 um, so the first stage
    leaves it out, while 128 and 129 differ by 0.018 um), one is chaotic (every count another
    trajectory). One substep passes the first; the deep pair resolves the second, 300 um x
    (1 - 1/128) from its 128-substep reference, so the count is not certified; the third stays
    ill-conditioned. Held out, the fast and the slow rows are judged the same way."""
    t = np.linspace(0.0, 1.0, 64)

    def y(vid, k):
        if vid == 0:
            return 1e-3 * np.sin(t) + 1e-7 * k ** -4.0 * t
        if vid == 1:
            return 1e-3 * np.sin(t) + 3e-4 / k * t
        return 1e-3 * np.sin(t + np.random.default_rng(k).normal())

    def fake_run(spec, ctrl, cols, n, devices, exact=False):
        ids = np.asarray(cols["variation_id"])
        ys = np.stack([y(int(v), n) for v in ids])
        return ys, np.zeros(len(ids), bool), 1e3 * np.sqrt(np.mean(ys ** 2, axis=1))

    spec = parse_spec(STIFF)
    cols = {"variation_id": np.arange(3)}
    monkeypatch.setattr(accuracy, "probe_rows", lambda spec, worst=None: {"bsc": (cols, ["fast", "slow", "chaotic"])})
    # held out: a fast row and a slow one, which the deep pair judges along with the probes
    monkeypatch.setattr(accuracy, "holdout_rows", lambda spec, probes, n=None: {"bsc": {"variation_id": np.array([0, 1])}})
    monkeypatch.setattr(accuracy, "_run_full", fake_run)
    rec = accuracy.choose_substeps(spec)
    want = 1e6 * 3e-4 * (1 - 1 / 128)
    assert rec["substeps"] == 1 and not rec["certified"] and rec["deep_substeps"]["bsc"] == 128
    assert rec["n_resolved"]["bsc"] == rec["n_resolved_beyond"]["bsc"] == rec["n_ill_conditioned"]["bsc"] == 1
    assert rec["resolved_beyond_max_um"]["bsc"] == pytest.approx(want) == rec["max_dev_um"]["bsc"]
    by = {q["probe"]: q for q in rec["probes"]}
    assert by["fast"]["deep_dev_um"] is None and by["fast"]["dev_um"] == pytest.approx(0.1 * (1 - 8 ** -4.0))
    assert by["slow"]["resolved_beyond"] and not by["slow"]["ill_conditioned"]
    assert by["slow"]["deep_spread_um"] == pytest.approx(1e6 * 3e-4 * (1 / 128 - 1 / 129))
    assert by["chaotic"]["ill_conditioned"] and not by["chaotic"]["resolved"]
    rms = [1e3 * np.sqrt(np.mean(y(1, k) ** 2)) for k in (1, 128)]  # the slow probe's RMSE [mm] at 1 and 128
    assert by["slow"]["deep_rmse_diff_um"] == pytest.approx(1e3 * abs(rms[0] - rms[1]))
    assert rec["resolved_rmse_max_diff_um"]["bsc"] == pytest.approx(1e3 * abs(rms[0] - rms[1]))
    # what 1 um would cost: the check ran 1, 2 (= 2n) and 8 (the 8n reference) substeps; none is
    # within 1 um of the 128-substep reference, so the order between 2 and 8 (the largest count
    # within a quarter of 128, and the largest at most half of it) is extrapolated from 8
    d2, d8 = (1e6 * 3e-4 * (1 / k - 1 / 128) for k in (2, 8))
    order = np.log(d2 / d8) / np.log(4.0)
    assert by["slow"]["order_estimate"] == pytest.approx(order)
    assert by["slow"]["substeps_needed_estimate"] == pytest.approx(8 * d8 ** (1 / order))
    assert rec["substeps_needed_estimate"]["bsc"] == int(np.ceil(8 * d8 ** (1 / order))) == 250
    assert rec["substeps_needed_basis"]["bsc"] == {"counts": [2, 8], "min_order": 0.5, "probes": 1, "not_converging": 0}
    v = rec["held_out"]["bsc"]
    assert v["rows"] == v["well_conditioned"] == 2 and v["resolved"] == v["beyond_tolerance"] == 1
    assert v["ill_conditioned"] == 0 and v["max_dev_um"] == pytest.approx(want)
    line = cli._accuracy_line(rec)
    assert "NOT certified: for bsc, 1 probes converge too slowly" in line and "298 um" in line
    assert "bsc: 1 um would take about 250 substeps by their convergence from 2 to 8" in line


def _one_probe_check(monkeypatch, y):
    """choose_substeps on STIFF with one probe whose position at k substeps is ``y(k)`` (the engine
    replaced by it, as above; a non-finite one diverged), no held-out rows."""
    def fake_run(spec, ctrl, cols, n, devices, exact=False):
        ys = np.stack([y(n) for _ in np.asarray(cols["variation_id"])])
        div = ~np.all(np.isfinite(ys), axis=1)
        return ys, div, np.where(div, np.nan, 1e3 * np.sqrt(np.mean(ys ** 2, axis=1)))

    cols = {"variation_id": np.arange(1)}
    monkeypatch.setattr(accuracy, "probe_rows", lambda spec, worst=None: {"bsc": (cols, ["probe"])})
    monkeypatch.setattr(accuracy, "holdout_rows", lambda spec, probes, n=None: {"bsc": {}})
    monkeypatch.setattr(accuracy, "_run_full", fake_run)
    return accuracy.choose_substeps(parse_spec(STIFF))


@pytest.mark.parametrize("garbage", ["wobble", "diverged"])
def test_a_count_no_reference_could_judge_is_refused_where_its_rmse_is_grossly_off(monkeypatch, garbage):
    """Below 12 substeps this synthetic probe is numerically unstable garbage, another 5 mm
    wobble at every count (a plant far stiffer than the steps: ``ehss simulate --set
    plant.beta=1e12`` at 1 to 8 substeps); from 12 on it converges at fourth order. At 1 substep
    its 8 and 9 references are both garbage, so they judge nothing, and the check used to pass 1
    substep on that (not certified, 5 mm off in RMSE). The deep pair converges, the RMSE at 1 is off
    by far more than max(1 um, 1 %), so 1 is refused; 2 to 8 fail against their converged 8n
    references, and 12 is within 0.5 um of 96. The same where the garbage diverges instead: at 1
    the 8n references diverge too (an "unstable plant"), the deep pair does not."""
    t = np.linspace(0.0, 1.0, 64)
    base = 1e-3 * np.sin(t)

    def y(k):
        if k >= 12:
            return base + 5e-7 * (12 / k) ** 4 * t
        return base + 5e-3 * np.sin(7 * t + k) if garbage == "wobble" else np.full_like(t, np.nan)

    rec = _one_probe_check(monkeypatch, y)
    assert rec["substeps"] == 12 and rec["certified"]
    assert rec["max_dev_um"]["bsc"] == pytest.approx(0.5 * (1 - 8 ** -4.0))
    assert rec["n_ill_conditioned"]["bsc"] == rec["n_resolved"]["bsc"] == 0


def test_a_count_no_reference_could_judge_stands_where_its_rmse_is_within_one_percent(monkeypatch):
    """The rule above changes nothing where the deep pair finds the RMSE close: a slowly
    converging probe (first order, 30 um / k on a 10 mm wave: its 8 and 9 references differ by
    0.42 um, beyond the 0.25 um that would judge it) keeps 1 substep, not certified, as before."""
    t = np.linspace(0.0, 1.0, 64)

    def y(k):
        return 1e-2 * np.sin(t) + 3e-5 / k * t

    rms = [1e3 * np.sqrt(np.mean(y(k) ** 2)) for k in (1, 128)]
    assert 1e3 * abs(rms[0] - rms[1]) < 0.01 * 1e3 * rms[1]  # within 1 % of the deep RMSE
    assert 1e6 * 3e-5 * (1 / 8 - 1 / 9) > 0.25  # the 8n pair cannot judge it
    rec = _one_probe_check(monkeypatch, y)
    assert rec["substeps"] == 1 and not rec["certified"]
    assert rec["n_resolved_beyond"]["bsc"] == 1
    assert rec["max_dev_um"]["bsc"] == pytest.approx(1e6 * 3e-5 * (1 - 1 / 128))


def test_auto_takes_the_steps_a_far_stiffer_plant_needs(capsys):
    """The real case behind the rule: bulk modulus 1e12 Pa (oil is about 1.5e9) under the robust
    PID. At 8 substeps the run is bounded garbage (the clipped chambers slam between the rails),
    so the check's first references judged nothing; auto now takes a count whose RMSE is the
    64-substep run's, certified."""
    run = ["simulate", "--controller", "pid", "--set", "plant.beta=1e12", "--sensors", "clean",
           "--precision", "float64", "--duration", "0.5", "--set", "scenario.settle=0.2"]
    out = {}
    for sub in ("auto", "8", "64"):
        assert cli.main(run + ["--substeps", sub]) == 0
        out[sub] = json.loads(capsys.readouterr().out)
    assert abs(out["8"]["rmse_mm"] - out["64"]["rmse_mm"]) > 1.0, "8 substeps should be far off here"
    auto = out["auto"]
    assert auto["accuracy"]["certified"] and auto["substeps"] >= 12
    assert abs(auto["rmse_mm"] - out["64"]["rmse_mm"]) <= max(1e-3, 0.01 * out["64"]["rmse_mm"])


def test_the_count_estimate_measures_where_it_can_and_counts_the_probes_that_do_not_converge():
    """``_needed_from`` on deviations written here in closed form, against a 128-substep reference."""
    from ehss_jax.experiments.accuracy import _needed_from

    ks = (3, 6, 8, 16, 24)
    # two probes at third order: 1 um is met at 24 by both (and at 16 by the second alone)
    devs = {k: np.array([400.0 * (3 / k) ** 3, 100.0 * (3 / k) ** 3]) for k in ks}
    assert devs[16][0] > 1.0 >= devs[24][0] and devs[16][1] <= 1.0 < devs[8][1]
    order, est, basis = _needed_from(devs, 1.0, 128)
    assert basis == {"measured": 24} and list(est) == [24, 16]
    np.testing.assert_allclose(order, 3.0)  # between 8 and 24: the largest count, and the largest at most half of it
    # a first-order probe beyond 1 um at 24, and one that does not converge (float32 rounding)
    devs = {k: np.array([300.0 / k, 5.0]) for k in ks}
    order, est, basis = _needed_from(devs, 1.0, 128)
    assert basis == {"counts": [8, 24], "min_order": 0.5, "probes": 2, "not_converging": 1}
    np.testing.assert_allclose(order, [1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(est[0], 24 * (300.0 / 24) ** 1.0)
    assert est[1] == np.inf
    # counts beyond a quarter of the deep reference are not used: its own error would show
    devs = {**devs, 48: np.array([300.0 / 48, 5.0])}
    assert _needed_from(devs, 1.0, 128)[2]["counts"] == [8, 24]
    assert _needed_from(devs, 1.0, 256)[2]["counts"] == [24, 48]


def test_the_deep_programs_are_compiled_ahead_once_each_for_the_rows_the_check_runs(monkeypatch):
    """The float64 deep-reference programs are compiled on a helper thread (``_DeepAhead``) for
    exactly the block shape the check then runs: one program per controller and one per probe
    program, whoever compiles it (a helper compiling another shape would count more). The
    check's record does not depend on the helper."""
    import sys
    import threading

    from ehss_jax import _retarget
    from ehss_jax._platform import usable_cores
    from ehss_jax.simulate import compile_ahead

    # the default sweep's box, short: both controllers leave probes to the deep references
    text = (open("sweeps/monte_carlo.toml").read()
            .replace("duration = 5.0", "duration = 0.3").replace("settle = 1.0", "settle = 0.2")
            .replace('controllers = ["pid", "bsc", "wfc"]', 'controllers = ["pid", "bsc"]')
            .replace("n = 10240", "n = 16").replace("chunk_size = 10240", "chunk_size = 16")
            .replace("block = 2560", "block = 16")
            .replace('scenarios = ["s30_025", "s30_050", "s50_025", "s50_050", "s30_050_load"]', 'scenarios = ["s50_050"]'))
    spec = parse_spec(text)
    threads = []

    def spy(*a, **k):
        threads.append((threading.current_thread().name, a[1].precision))
        return compile_ahead(*a, **k)

    monkeypatch.setattr(sys.modules["ehss_jax.simulate"], "compile_ahead", spy)  # the package's simulate is a function
    before = dict(_retarget.STATS)
    rec = accuracy.choose_substeps(spec)
    assert all(rec["n_resolved"][c] + rec["n_ill_conditioned"][c] > 0 for c in spec.controllers)
    made = {k: _retarget.STATS[k] - before[k] for k in before}
    assert made["compiled"] + made["from_cache"] == 4  # two probe programs, two deep ones
    # loaded, never compiled again, onto every other device a program's blocks reach (a deep set that
    # fits one block of whole vector steps runs on one device)
    assert made["loaded"] <= 4 * (len(jax.local_devices()) - 1) and made["load_failed"] == 0
    if usable_cores() >= 2:
        assert ("ehss-deep-ahead", "float64") in threads
    else:
        assert threads == []
    # the same record without the helper (its compiles already cached: nothing but the runs)
    monkeypatch.setattr("ehss_jax._platform.usable_cores", lambda: 1)
    rec2 = accuracy.choose_substeps(spec)
    rec.pop("seconds"), rec2.pop("seconds")
    assert rec2 == rec


def test_the_deep_references_run_in_whole_vector_steps_and_their_rows_do_not_depend_on_it():
    """The float64 deep pair's blocks are rounded up to whole vector steps of XLA's CPU loops (a
    remainder runs row by row: 14 float64 rows per device took 2.5x as long as 16). Padding rows
    must not move a row: the same rows in blocks of exactly their count per device give the same
    bits."""
    from ehss_jax.simulate import run_blocks, vector_rows

    text = (open("sweeps/monte_carlo.toml").read()
            .replace("duration = 5.0", "duration = 0.3").replace("settle = 1.0", "settle = 0.2")
            .replace("n = 10240", "n = 16").replace("chunk_size = 10240", "chunk_size = 16")
            .replace("block = 2560", "block = 16"))
    spec64 = accuracy._float64(parse_spec(text))
    cols = {k: np.asarray(v)[:14] for k, v in accuracy.probe_rows(spec64)["pid"][0].items()}
    devices = jax.local_devices()[:2]
    with jax.enable_x64(True):
        inputs = accuracy._probe_inputs(spec64, "pid", cols, 16, devices, exact=True)
        block = inputs[-1]
        assert block % vector_rows(np.float64) == 0 and block >= -(-14 // len(devices))
        y, div, rmse = accuracy._run_full(spec64, "pid", cols, 16, devices, exact=True)
        # the same rows, unpadded: blocks of exactly 14 / devices rows
        ctrl, cfg, batch, sids, scen, seed, _ = inputs
        per = 14 // len(devices)
        cut = jax.tree_util.tree_map(lambda a: np.asarray(a)[:14] if np.ndim(a) else a, (batch, sids, scen))
        res = run_blocks(ctrl, cfg, *cut, seed, per, devices, accuracy.PROBE_COMPILE)
    assert y.shape == (14, 300) and not div.any()
    np.testing.assert_array_equal(y, np.asarray(res.trajectory[:, :, TRAJ_FIELDS.index("y")], np.float64))
    np.testing.assert_array_equal(rmse, np.asarray(res.metrics.rmse_mm, np.float64))


def test_the_check_compiles_its_programs_at_level_1_and_the_sweep_its_rows_at_xla_defaults(tmp_path, monkeypatch):
    """The check's short-lived programs compile at XLA's backend optimisation level 1 (a third
    sooner); the rows a dataset stores come from the block program at XLA's defaults, so that a
    dataset's rows do not depend on whether a check ran before them."""
    from ehss_jax.experiments import sweep as sweep_mod

    seen = {"sweep": [], "check": []}

    def spy(where, real):
        def run(*a, **k):
            seen[where].append(tuple(a[8] if len(a) > 8 else k.get("compiler_options", ())))
            return real(*a, **k)
        return run

    monkeypatch.setattr(sweep_mod, "dispatch_blocks", spy("sweep", sweep_mod.dispatch_blocks))
    monkeypatch.setattr(accuracy, "run_blocks", spy("check", accuracy.run_blocks))
    run_sweep(parse_spec(BOX), tmp_path / "auto", quiet=True)
    assert seen["check"] and set(seen["check"]) == {accuracy.PROBE_COMPILE}
    assert seen["sweep"] and set(seen["sweep"]) == {()}
