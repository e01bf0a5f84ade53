"""Sweep specs: shipped specs, every class of bad spec (exit 2, nothing written), samplers, the variation table."""

import textwrap
import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from ehss_jax import cli
from ehss_jax.experiments.sampling import Distribution, grid_values, unit_design
from ehss_jax.experiments.spec import SpecError, load_spec, parse_spec
from ehss_jax.experiments.variations import column_names, rows

ROOT = Path(__file__).resolve().parents[1]

BASE = """
name = "t"
duration = 0.2
settle = 0.1
chunk_size = 8
block = 4
controllers = ["pid"]
scenarios = ["s30_050"]
"""


def spec_of(extra: str, base: str = BASE):
    return parse_spec(textwrap.dedent(base) + textwrap.dedent(extra))


def test_shipped_specs():
    mc = load_spec(ROOT / "sweeps/monte_carlo.toml")
    assert mc.n_plants >= 10_000 and mc.controllers == ["pid", "bsc", "wfc"] and len(mc.scenarios) == 5
    varied = {p for p, _ in mc.dists}
    for p in ("friction.sigma0", "friction.Fc", "friction.Fs_ratio", "friction.vs", "plant.beta", "plant.m",
              "plant.Ct", "plant.B", "plant.tau_v", "sensors.pos_noise", "sensors.p_noise"):
        assert p in varied
    rm = load_spec(ROOT / "sweeps/robustness_map.toml")
    assert [name for name, _ in rm.maps] == ["sigma0_Fc", "beta_m"]
    assert rm.block_sizes == [64 * 64, 64 * 64] and rm.controllers == ["pid", "bsc", "wfc"]
    t2 = load_spec(ROOT / "sweeps/paper_table2.toml")
    assert t2.n_rows == 15 and t2.n_plants == 1


def test_the_robust_specs_are_one_procedure_over_the_monte_carlo_box():
    """Issue 12 item 4: the robust default gains come from one procedure applied equally to the
    three controllers, over the default sweep's box. Read as plain TOML (not through the spec
    parser), so a setting changed in one spec only fails here, whatever the parser does with it."""
    raw = {c: tomllib.loads((ROOT / f"sweeps/robust_{c}.toml").read_text()) for c in ("pid", "bsc", "wfc")}
    mc = tomllib.loads((ROOT / "sweeps/monte_carlo.toml").read_text())
    per_controller_top = {"name", "description", "controllers"}
    per_controller_tune = {"gains", "mode", "starts"}  # what is tuned, the cheaper derivative mode, w/FC's nested starts
    for c, d in raw.items():
        assert d["controllers"] == [c] and d["name"] == f"robust_{c}"
        assert d["params"] == mc["params"], c  # the Monte Carlo's whole uncertainty box
        for k in ("scenarios", "sensors", "duration", "settle", "rate"):
            assert d[k] == mc[k], (c, k)
    ref = raw["pid"]
    for c in ("bsc", "wfc"):
        d = raw[c]
        tune = {k: v for k, v in d["tune"].items() if k not in per_controller_tune}
        assert tune == {k: v for k, v in ref["tune"].items() if k not in per_controller_tune}, c
        assert {k for k in set(d) | set(ref) if k != "tune" and d.get(k) != ref.get(k)} <= per_controller_top, c
    # the informed field's bar measured for all three (benchmarks/RESULTS.md, sessions 39 and 40)
    assert {d["tune"].get("unstable_efolds") for d in raw.values()} == {5.0}


BAD = {
    "unknown top key": ('chunk_sise = 4', "did you mean 'chunk_size'"),
    "unknown parameter": ('[params.plant]\nmas = 3', "did you mean 'plant.m'"),
    "unknown group": ('[params.plnt]\nm = 3', "did you mean 'plant'"),
    "wrong type": ('seed = "one"', "seed: expected an integer"),
    "wrong type in params": ('[params.plant]\nm = "heavy"', "params.plant.m: expected a number"),
    "non-physical fixed": ('[params.plant]\nm = -1.0', "plant.m = -1.0 is out of range"),
    "non-physical grid value": ('[params.plant]\nm = { values = [40.0, 0.0] }', "plant.m = 0.0"),
    "low >= high": ('[sampling]\nn = 4\n[params.plant]\nm = { dist = "uniform", low = 50.0, high = 50.0 }',
                    "low = 50 must be below high = 50"),
    "unknown distribution": ('[sampling]\nn = 4\n[params.plant]\nm = { dist = "gauss", mean = 1, std = 1 }',
                             "unknown distribution 'gauss'"),
    "missing distribution argument": ('[sampling]\nn = 4\n[params.plant]\nm = { dist = "normal", mean = 40.0 }',
                                      "'std' is missing"),
    "normal on a positive field": ('[sampling]\nn = 4\n[params.plant]\nm = { dist = "normal", mean = 40.0, std = 5.0 }',
                                   "truncnormal"),
    "unknown design": ('[sampling]\nn = 4\ndesign = "halton"\n[params.plant]\nm = { dist = "uniform", low = 20.0, '
                       'high = 30.0 }', "allowed: random, lhs, sobol"),
    "missing n": ('[params.plant]\nm = { dist = "uniform", low = 20.0, high = 30.0 }', "sampling.n: required"),
    "logspace exponent": ('[params.friction]\nsigma0 = { logspace = [-4.0, 8.0, 5] }', "must be > 0"),
    "Fs below Fc somewhere": ('[params.friction]\nFc = { values = [10.0, 100.0] }', "Fs_ratio"),
    "Fs and Fs_ratio": ('[params.friction]\nFs = 60.0\nFs_ratio = 1.5', "not both"),
    "substeps": ('substeps = 0', "substeps = 0 is out of range"),
    "precision": ('precision = "float16"', "allowed: float32, float64"),
}


@pytest.mark.parametrize("case", BAD, ids=list(BAD))
def test_bad_spec_raises_naming_the_field(case):
    extra, message = BAD[case]
    with pytest.raises(SpecError) as exc:
        spec_of(extra)
    assert message in str(exc.value)


BAD_BASE = {
    "unknown controller": ('controllers = ["pid", "mpc"]', "unknown controller 'mpc'"),
    "unknown scenario": ('scenarios = ["s30_05"]', "did you mean 's30_050'"),
    "chunk size zero": ("chunk_size = 0", "chunk_size = 0 is out of range"),
    "chunk size too big": ("chunk_size = 99999999", "chunk_size = 99999999 is out of range"),
    "bad TOML": ("name = ", "not valid TOML"),
    "settle beyond duration": ("settle = 5.0", "settle = 5 s must be shorter"),
    "missing name": ("", "'name' is required"),
}


@pytest.mark.parametrize("case", BAD_BASE, ids=list(BAD_BASE))
def test_bad_spec_base_fields(case):
    line, message = BAD_BASE[case]
    base = "\n".join(x for x in BASE.splitlines() if not x.startswith(line.split("=")[0].strip() + " ")
                     and not (case == "missing name" and x.startswith("name")))
    with pytest.raises(SpecError) as exc:
        parse_spec(base + "\n" + line)
    assert message in str(exc.value)


def test_bad_spec_cli_exits_2_and_writes_nothing(tmp_path, capsys):
    spec = tmp_path / "bad.toml"
    spec.write_text(BASE + '\n[params.friction]\nsigma0 = { dist = "loguniform", low = 1e4, high = 1e3 }\n'
                    "[sampling]\nn = 8\n")
    out = tmp_path / "out"
    rc = cli.main(["sweep", str(spec), "--out", str(out), "--quiet"])
    assert rc == 2
    assert "friction.sigma0" in capsys.readouterr().err
    assert not out.exists()
    rc = cli.main(["sweep", str(tmp_path / "missing.toml"), "--out", str(out)])
    assert rc == 2 and not out.exists()
    good = tmp_path / "good.toml"
    good.write_text(BASE)
    rc = cli.main(["sweep", str(good), "--out", str(out), "--chunk-size", "-3"])
    assert rc == 2 and not out.exists()


# --- samplers ---------------------------------------------------------------------


@pytest.mark.parametrize("design", ["random", "lhs", "sobol"])
def test_designs_shape_range_and_seed(design):
    u = unit_design(design, 256, 3, seed=5)
    assert u.shape == (256, 3) and np.all((u >= 0) & (u < 1))
    np.testing.assert_array_equal(u, unit_design(design, 256, 3, seed=5))
    assert not np.array_equal(u, unit_design(design, 256, 3, seed=6))
    # every design covers the cube roughly uniformly
    assert stats.kstest(u[:, 0], "uniform").pvalue > 1e-3


@pytest.mark.parametrize("n", [1, 2, 24, 100])
def test_sobol_design_is_scipys_prefix_without_its_warning(n):
    # scipy's own draw of n points (its warning for n not a power of two silenced here only)
    import warnings

    from scipy.stats import qmc

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = qmc.Sobol(3, scramble=True, seed=5).random(n)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the design itself warns of nothing, on any thread
        u = unit_design("sobol", n, 3, seed=5)
    np.testing.assert_array_equal(u, ref)


def test_lhs_is_stratified():
    n = 50
    u = unit_design("lhs", n, 4, seed=1)
    for j in range(4):
        assert sorted(np.floor(u[:, j] * n).astype(int)) == list(range(n))


def test_sobol_is_more_uniform_than_random():
    def discrepancy(u):
        from scipy.stats import qmc

        return qmc.discrepancy(u)

    assert discrepancy(unit_design("sobol", 512, 2, 0)) < 0.5 * discrepancy(unit_design("random", 512, 2, 0))


def test_distributions_bounds_and_moments():
    u = unit_design("random", 20000, 1, seed=3)[:, 0]
    x = Distribution("uniform", {"low": 2.0, "high": 5.0}).ppf(u)
    assert x.min() >= 2.0 and x.max() <= 5.0 and abs(x.mean() - 3.5) < 0.05
    x = Distribution("loguniform", {"low": 1e4, "high": 1e8}).ppf(u)
    assert x.min() >= 1e4 and x.max() <= 1e8 and abs(np.median(np.log10(x)) - 6.0) < 0.05
    x = Distribution("truncnormal", {"mean": 1.0, "std": 1.0, "low": 0.5, "high": 1.2}).ppf(u)
    assert x.min() >= 0.5 and x.max() <= 1.2
    x = Distribution("normal", {"mean": 3.0, "std": 2.0}).ppf(u)
    assert abs(x.mean() - 3.0) < 0.05 and abs(x.std() - 2.0) < 0.05
    x = Distribution("lognormal", {"median": 7e8, "sigma": 0.3}).ppf(u)
    assert x.min() > 0 and abs(np.median(x) / 7e8 - 1) < 0.02


def test_grid_values():
    np.testing.assert_allclose(grid_values("logspace", [1e4, 1e8, 5]), [1e4, 1e5, 1e6, 1e7, 1e8])
    np.testing.assert_allclose(grid_values("linspace", [10, 300, 3]), [10, 155, 300])
    np.testing.assert_allclose(grid_values("values", [1, 2]), [1, 2])


# --- the variation table -----------------------------------------------------------


def test_cross_product_and_columns():
    s = spec_of("""
        controllers = ["pid", "wfc"]
        scenarios = ["s30_025", "s50_050", { id = "mine", amp = 0.01, freq = 2.0 }]
        [sampling]
        design = "lhs"
        n = 5
        [params.plant]
        m = { values = [30.0, 60.0] }
        beta = { dist = "loguniform", low = 3e8, high = 1e9 }
        [params.friction]
        sigma0 = { logspace = [1e4, 1e6, 3] }
        """, base="name = 't'\n")
    assert s.n_plants == 2 * 3 * 5 and s.n_rows == 2 * 3 * 30
    r = rows(s, 0, s.n_rows)
    assert set(column_names(s)) <= set(r) and "wfc.k1" in r and "plant.V01" in r
    assert len(r["variation_id"]) == s.n_rows
    # sample_id pairs plants across controllers and scenarios: same id, same plant
    for sid in range(s.n_plants):
        sel = r["sample_id"] == sid
        assert sel.sum() == 6
        assert len(set(r["plant.m"][sel])) == 1 and len(set(r["plant.beta"][sel])) == 1
    assert set(r["plant.m"]) == {30.0, 60.0} and set(np.round(r["friction.sigma0"])) == {1e4, 1e5, 1e6}
    assert np.all((r["plant.beta"] >= 3e8) & (r["plant.beta"] <= 1e9))
    mine = r["scenario"] == "mine"
    assert np.all(r["scenario.amp"][mine] == 0.01) and np.all(r["scenario.freq"][mine] == 2.0)
    # gains columns belong to their controller's rows only
    assert np.all(np.isnan(r["pid.kp"][r["controller"] == "wfc"]))
    assert np.all(np.isfinite(r["pid.kp"][r["controller"] == "pid"]))
    # any slice equals the same rows of the whole table (chunking cannot change a row)
    part = rows(s, 37, 101)
    for k, v in part.items():
        np.testing.assert_array_equal(v, r[k][37:101])


def test_fs_ratio_and_maps():
    s = load_spec(ROOT / "sweeps/robustness_map.toml")
    r = rows(s, 0, s.n_rows)
    assert np.all(r["friction.Fs"] >= r["friction.Fc"])
    np.testing.assert_allclose(r["friction.Fs"], 1.5 * r["friction.Fc"])
    a = r["map"] == "sigma0_Fc"
    assert len(set(r["friction.sigma0"][a])) == 64 and set(r["plant.m"][a]) == {40.0}
    b = r["map"] == "beta_m"
    assert len(set(r["plant.beta"][b])) == 64 and set(r["friction.sigma0"][b]) == {1e4}


def test_saltelli_design_structure():
    from ehss_jax.experiments.sampling import saltelli

    n, d = 16, 3
    u = unit_design("saltelli", n * (d + 2), d, seed=4)
    assert u.shape == (n * (d + 2), d)
    np.testing.assert_array_equal(u, saltelli(n, d, 4))
    A, B = u[:n], u[n:2 * n]
    for i in range(d):
        AB = u[(2 + i) * n:(3 + i) * n]
        np.testing.assert_array_equal(AB[:, i], B[:, i])
        np.testing.assert_array_equal(np.delete(AB, i, axis=1), np.delete(A, i, axis=1))
    s = spec_of("""
        [sampling]
        design = "saltelli"
        n = 8
        [params.plant]
        m = { dist = "loguniform", low = 20.0, high = 300.0 }
        beta = { dist = "uniform", low = 3e8, high = 1e9 }
        """)
    assert s.n_samples == 8 * (2 + 2)


def test_sobol_estimators_on_the_ishigami_function():
    """First-order and total indices against the Ishigami function's analytic values."""
    from ehss_jax.report.sensitivity import sobol_indices

    n, d = 1 << 13, 3
    x = -np.pi + 2 * np.pi * unit_design("saltelli", n * (d + 2), d, seed=0)
    a, b = 7.0, 0.1
    f = np.sin(x[:, 0]) + a * np.sin(x[:, 1]) ** 2 + b * x[:, 2] ** 4 * np.sin(x[:, 0])
    S, ST = sobol_indices(f, d)
    V = a**2 / 8 + b * np.pi**4 / 5 + b**2 * np.pi**8 / 18 + 0.5
    V1 = 0.5 * (1 + b * np.pi**4 / 5) ** 2
    V2 = a**2 / 8
    V13 = b**2 * np.pi**8 * (1 / 18 - 1 / 50)
    np.testing.assert_allclose(S, [V1 / V, V2 / V, 0.0], atol=0.03)
    np.testing.assert_allclose(ST, [(V1 + V13) / V, V2 / V, V13 / V], atol=0.03)
