"""Worst-case plant search (ehss worst): the climb against a dense grid sweep of the same box,
the box kept, confirmation, reproducibility, the dataset's starts, and bad input."""

import json

import numpy as np
import pandas as pd
import pytest

from ehss_jax.cli import main
from ehss_jax.experiments.schema import SpecError
from ehss_jax.experiments.spec import parse_spec
from ehss_jax.experiments.sweep import run_sweep
from ehss_jax.experiments.worst import run_worst, uncertain_box

HEAD = """
seed = 5
precision = "float64"
duration = 1.0
settle = 0.2
rate = 1000.0
substeps = 2
sensors = "clean"
scenarios = ["s30_050"]
"""
# one uncertain parameter, so that a dense grid of it is an independent reference for the worst:
# with the nominal-plant PID gains the RMSE falls from 4 mm at the softest oil to a 0.025 mm plateau
ONE = HEAD.replace("settle = 0.2", "settle = 0.5\ngains_file = \"nominal\"").replace("duration = 1.0", "duration = 1.5") + """
name = "worst_one"
controllers = ["pid"]
[sampling]
design = "sobol"
n = 8
[params.plant]
beta = { dist = "loguniform", low = 2e8, high = 1.4e9 }
"""
GRID = ONE.split("[sampling]")[0].replace('"worst_one"', '"worst_one_grid"') + """
[params.plant]
beta = { logspace = [2e8, 1.4e9, 96] }
"""
# three parameters, two scenarios, bench sensors (noise of each row's own key); the run settings
# of ONE, so that the compiled programs are shared
THREE = """
name = "worst_three"
seed = 11
precision = "float64"
duration = 1.5
settle = 0.5
rate = 1000.0
substeps = 2
sensors = "bench"
controllers = ["pid"]
scenarios = ["s30_050", "s50_025"]
block = 16
chunk_size = 32
[sampling]
design = "sobol"
n = 16
[params.plant]
beta = { dist = "loguniform", low = 2e8, high = 1.4e9 }
m = { dist = "loguniform", low = 20.0, high = 300.0 }
[params.friction]
Fs_ratio = { dist = "uniform", low = 1.0, high = 2.0 }
"""


@pytest.fixture(scope="module")
def one(tmp_path_factory):
    out = tmp_path_factory.mktemp("one")
    spec = parse_spec(ONE)
    summ = run_worst(spec, n_starts=8, steps=8, out_dir=out, quiet=True)
    return spec, summ[0], pd.read_parquet(out / "found.parquet"), pd.read_parquet(out / "path.parquet"), out


@pytest.mark.slow  # uses the module's climb fixture (about 21 s to build)
def test_climb_reaches_the_worst_of_a_dense_grid(one, tmp_path):
    """The reference: the plain sweep engine on 96 log-spaced values of the one parameter."""
    _, summ, found, _, _ = one
    grid = parse_spec(GRID)
    run_sweep(grid, tmp_path / "grid", quiet=True)
    ref = pd.read_parquet(tmp_path / "grid")
    worst_grid = ref["rmse_mm"].max()
    assert summ["found_worst_rmse_mm"] >= 0.98 * worst_grid
    # and it climbed: every start on the slope (off the plateau, below the top) went up by 5 % or more
    slope = found[(found["start_rmse_mm"] > 0.05) & (found["start_rmse_mm"] < 0.95 * worst_grid)]
    assert len(slope) >= 2
    assert (slope["found_rmse_mm"] > 1.05 * slope["start_rmse_mm"]).all()
    assert (found["found_rmse_mm"] >= found["start_rmse_mm"] * (1 - 1e-12)).all()
    # the grid's worst beta and the found one agree to a grid spacing or so (one maximum here)
    b_grid = ref.loc[ref["rmse_mm"].idxmax(), "plant.beta"]
    b_found = found.loc[found["found_rmse_mm"].idxmax(), "plant.beta"]
    assert b_grid == pytest.approx(2e8) and b_found == pytest.approx(2e8, rel=1e-9)  # the soft end


@pytest.mark.slow  # uses the module's climb fixture (about 21 s to build)
def test_found_plants_and_the_path_stay_in_the_box(one):
    spec, _, found, path, _ = one
    lo, hi = 2e8, 1.4e9
    for col in (found["plant.beta"], found["start.plant.beta"], path["plant.beta"]):
        assert (col >= lo * (1 - 1e-12)).all() and (col <= hi * (1 + 1e-12)).all()
    assert path["u.plant.beta"].between(0.0, 1.0).all()


@pytest.mark.slow  # uses the module's climb fixture (about 21 s to build)
def test_resimulation_equals_the_climbs_final_metric(one):
    _, _, found, path, _ = one
    # confirmed by the plain block program, not the climb's checkpointed gradient program
    np.testing.assert_allclose(found["found_rmse_mm"], found["climb_rmse_mm"], rtol=1e-9)
    # and the climb's best is the best value its path visited
    best = path.groupby("start")["rmse_mm"].max()
    np.testing.assert_allclose(found.set_index("start")["climb_rmse_mm"], best, rtol=0)


@pytest.mark.slow  # uses the module's climb fixture (about 21 s to build)
def test_runs_are_reproducible(one, tmp_path):
    spec, _, found, _, _ = one
    run_worst(spec, n_starts=8, steps=8, out_dir=tmp_path, quiet=True)
    again = pd.read_parquet(tmp_path / "found.parquet")
    pd.testing.assert_frame_equal(found, again)


@pytest.mark.slow  # a sweep, then climbs from its rows: about 30 s
def test_dataset_starts_reproduce_its_rows_and_the_report_line(tmp_path):
    spec = parse_spec(THREE)
    run_sweep(spec, tmp_path / "ds", quiet=True)
    ds = pd.read_parquet(tmp_path / "ds")
    summ = run_worst(spec, ["pid"], dataset=tmp_path / "ds", n_starts=8, steps=3, out_dir=tmp_path / "w", quiet=True)
    s = summ[0]
    g = ds[ds["controller"] == "pid"]
    assert s["sampled_worst_rmse_mm"] == pytest.approx(g["rmse_mm"].max(), rel=0)
    assert s["sampled_closed_loops"] == len(g) == 32
    assert s["starts_from_dataset"] == 4
    found = pd.read_parquet(tmp_path / "w" / "found.parquet")
    fromds = found[found["start_kind"] == "dataset"]
    # the four worst distinct plants, each on its worst row's scenario, with that row's noise
    top = g.sort_values("rmse_mm", ascending=False).drop_duplicates("sample_id").head(4)
    assert fromds["sample_id"].tolist() == top["sample_id"].tolist()
    assert fromds["scenario_index"].tolist() == top["scenario_index"].tolist()
    np.testing.assert_allclose(fromds["start_rmse_mm"], top["rmse_mm"], rtol=1e-6)
    # Fs follows Fc and the climbed ratio in the confirmed rows
    conf = pd.read_parquet(tmp_path / "w" / "confirmed.parquet")
    assert len(conf) == 8 * 2
    np.testing.assert_allclose(conf["friction.Fs"], conf["friction.Fs_ratio"] * conf["friction.Fc"], rtol=1e-12)
    assert s["found_worst_rmse_mm"] == pytest.approx(conf["rmse_mm"][~conf["diverged"]].max(), rel=0)
    assert s["found_worst_rmse_mm"] >= s["sampled_worst_rmse_mm"]
    assert s["closed_loops_spent"] > s["closed_loops_spent_nominal"] / 4  # both count the climb's runs
    traj = pd.read_parquet(tmp_path / "w" / "trajectories.parquet")
    assert set(traj["start"]) <= set(found["start"]) and len(traj) == 3 * 150  # 3 rows, 1.5 s at 10 ms


# a half stroke just above the reference's reach: a soft plant's overshoot leaves it (a divergence)
DIV = ONE.replace('name = "worst_one"', 'name = "worst_div"').replace("[params.plant]", "[params.plant]\nstroke = 0.031")


@pytest.mark.slow  # the climb's programs compiled for 8 starts: about 30 s (make test keeps the CLI's climb)
def test_a_climb_that_diverges_is_recorded_as_a_destabilising_plant(tmp_path):
    spec = parse_spec(DIV)
    summ = run_worst(spec, n_starts=8, steps=6, out_dir=tmp_path, quiet=True)[0]  # the fixture's shapes
    found = pd.read_parquet(tmp_path / "found.parquet")
    path = pd.read_parquet(tmp_path / "path.parquet")
    climbed = found[~found["start_diverged"] & found["climb_diverged"]]  # stable at the start, not at the end
    assert len(climbed) >= 1
    assert summ["found_destabilising"] == int(found["found_diverged"].sum()) >= len(climbed)
    # the plain engine confirms each divergence at the climb's time of divergence
    assert climbed["found_diverged"].all()
    np.testing.assert_allclose(climbed["found_t_diverge"], climbed["climb_t_diverge"], rtol=0)
    assert (climbed["found_t_diverge"] > 0).all() and (climbed["found_t_diverge"] <= spec.duration).all()
    assert climbed["found_rmse_mm"].isna().all()
    # and the climb stopped there: its last path step is the diverging one
    for i in climbed["start"]:
        last = path[path["start"] == i].sort_values("step").iloc[-1]
        assert not np.isfinite(last["rmse_mm"])


def test_a_spec_without_uncertain_parameters_is_refused():
    spec = parse_spec(HEAD + 'name = "fixed"\ncontrollers = ["pid"]\n')
    with pytest.raises(SpecError, match="no uncertain parameters"):
        uncertain_box(spec)


@pytest.mark.parametrize("extra, needle", [
    (("--controller", "wfc"), "--controller wfc: not a controller of"),
    (("--starts", "0"), "--starts"),
    (("--steps", "-1"), "--steps"),
    (("--window-s", "0"), "--window-s"),
    (("--window-s", "full,soon"), "--window-s: 'soon' is neither"),
    (("--dataset", "nowhere"), "--dataset nowhere: not a sweep dataset"),
])
def test_bad_input_exits_2_and_writes_nothing(capsys, tmp_path, extra, needle):
    spec = tmp_path / "one.toml"
    spec.write_text(ONE)
    out = tmp_path / "out"
    assert main(["worst", str(spec), "--out", str(out), *extra]) == 2
    assert needle in capsys.readouterr().err
    assert not out.exists()


def test_cli_refuses_a_spec_without_a_box(capsys, tmp_path):
    spec = tmp_path / "fixed.toml"
    spec.write_text(HEAD + 'name = "fixed"\ncontrollers = ["pid"]\n')
    assert main(["worst", str(spec), "--out", str(tmp_path / "o")]) == 2
    assert "no uncertain parameters" in capsys.readouterr().err


def test_cli_prints_one_json_line_per_controller(capsys, tmp_path):
    spec = tmp_path / "one.toml"
    spec.write_text(ONE)
    # the fixture's shapes (8 starts): where the slow checks run too, its compiled programs serve this run
    assert main(["worst", str(spec), "--starts", "8", "--steps", "1", "--out", str(tmp_path / "o"), "--quiet"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [x["controller"] for x in lines] == ["pid"]
    assert {"found_worst_rmse_mm", "closed_loops_spent"} <= set(lines[0])
    assert (tmp_path / "o" / "summary.json").exists()
    # one step of the climb, confirmed by the plain engine: never below where it started
    found = pd.read_parquet(tmp_path / "o" / "found.parquet")
    assert len(found) == 8 and (found["found_rmse_mm"] >= found["start_rmse_mm"] * (1 - 1e-12)).all()
    assert lines[0]["found_worst_rmse_mm"] == pytest.approx(found["found_rmse_mm"].max(), rel=1e-12)


@pytest.mark.slow  # uses the module's climb fixture (about 21 s to build)
def test_report_shows_found_against_the_box_and_the_tracking(one, tmp_path):
    import re

    from ehss_jax.report import build_report, classify

    _, summ, found, _, out = one
    assert classify(out)[0] == "worst"
    page = build_report([out], tmp_path / "rep").read_text()
    assert 'id="worst-case"' in page
    cell = re.search(r'data-col="worst found RMSE \[mm\]" data-value="([^"]+)"', page)
    assert float(cell.group(1)) == pytest.approx(summ["found_worst_rmse_mm"], rel=1e-12)
    figs = re.findall(r'<img src="([^"]+)"', page)
    assert {"worst_one0.png", "worst_box_one0.png"} <= set(figs)
    assert sum(f.startswith("worst_track_") for f in figs) == 3
    assert all((tmp_path / "rep" / f).stat().st_size > 1000 for f in figs)


@pytest.mark.slow  # uses the module's climb fixture (about 21 s to build)
def test_found_plants_join_a_tuning_batch_on_every_scenario(one, tmp_path):
    from ehss_jax.experiments.tune import make_batch, tune_config

    _, _, found, _, out = one
    text = THREE.replace('name = "worst_three"', 'name = "tune_three"') + f"""
[tune]
gains = ["kp"]
method = "nelder-mead"
max_evals = 5
plants = ["{out}"]
"""
    spec = parse_spec(text)
    cfg = tune_config(spec)
    assert [p["plant.beta"] for p in cfg.plants] == found["plant.beta"].tolist()
    setup, sids, cids, _ = make_batch(spec, spec.seed, spec.n_samples, plants=cfg.plants)
    n_sampled = spec.n_samples * len(spec.scenarios)
    beta = np.asarray(setup.params.plant.beta)[n_sampled:]
    # each found plant on each scenario, after the sampled plants, with sample ids of their own
    np.testing.assert_array_equal(beta, np.repeat(found["plant.beta"].to_numpy(), 2))
    np.testing.assert_array_equal(cids[n_sampled:], np.tile([0, 1], len(found)))
    assert set(sids[n_sampled:]) == set(range(spec.n_samples, spec.n_samples + len(found)))
    # the other uncertain parameters keep the values of the scenario's first row (ONE varies beta only)
    m = np.asarray(setup.params.plant.m)
    np.testing.assert_array_equal(m[n_sampled:], np.tile(m[[0, spec.n_samples]], len(found)))
    bad = text.replace(f'plants = ["{out}"]', f'plants = ["{tmp_path}"]')
    with pytest.raises(SpecError, match=r"tune.plants\[0\]: .* is not an ehss worst output"):
        tune_config(parse_spec(bad))
