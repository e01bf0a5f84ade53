"""The HTML report: figures exist and are PNGs, links resolve, table numbers equal the data, bad inputs exit 2."""

import json
import re
from html.parser import HTMLParser
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest

from ehss_jax import cli
from ehss_jax.report import build_report
from ehss_jax.model.scenarios import PAPER_TABLE2
from ehss_jax.experiments.spec import SCHEMA_VERSION, parse_spec
from ehss_jax.experiments.sweep import run_sweep
from ehss_jax.experiments.gains import paper
from ehss_jax.experiments.table import table_spec
from ehss_jax.experiments.tune import run_tune, tune_config
from ehss_jax.model.params import Scenario, SimConfig

SWEEP = """
name = "small_{kind}"
seed = 2
precision = "float32"
duration = 0.6
settle = 0.2
substeps = 4
chunk_size = 12
block = 4
controllers = ["pid", "bsc", "wfc"]
scenarios = ["s30_050"]
{body}
"""
GRID = """
[params.friction]
Fs_ratio = 1.5
[[maps]]
name = "m_sigma0_Fc"
[maps.params.friction]
sigma0 = { logspace = [1e4, 1e8, 3] }
Fc = { linspace = [10.0, 300.0, 4] }
"""
# the Monte Carlo varies the grid's own parameters, so both sweeps run the same block programs
MC = """
[sampling]
n = 8
[params.friction]
Fs_ratio = 1.5
sigma0 = { dist = "loguniform", low = 1e4, high = 1e8 }
Fc = { dist = "uniform", low = 10.0, high = 300.0 }
"""


# the report reads datasets; they need not be computed on every device (saves a compile per device)
ONE = jax.local_devices()[:1]


class Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.refs, self.cells, self._table = [], [], None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.refs.append(a["src"])
        if tag == "a" and not a.get("href", "#").startswith("#"):
            self.refs.append(a["href"])
        if tag == "table":
            self._table = a.get("id")
        if tag == "td" and "data-value" in a:
            self.cells.append((self._table, a["data-col"], float(a["data-value"])))


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    d = tmp_path_factory.mktemp("rep")
    for kind, body in (("grid", GRID), ("mc", MC)):
        run_sweep(parse_spec(SWEEP.format(kind=kind, body=body)), d / kind, quiet=True, devices=ONE)
    tune_spec = parse_spec(SWEEP.format(kind="tune", body=MC).replace('["pid", "bsc", "wfc"]', '["pid"]')
                           + '[tune]\ngains = ["kp", "ki"]\nmax_evals = 6\nvalidation_n = 8\n')  # the training batch's shape: one program
    # derivative-free methods: the report reads any method's files alike (tests/test_tune.py
    # checks that), and a gradient would cost its compile here for nothing the page shows
    cfg_n = tune_config(tune_spec)
    cfg_n.method = "nelder-mead"
    run_tune(tune_spec, cfg_n, d / "tune", log=lambda s: None)
    cfg_r = tune_config(tune_spec)
    cfg_r.method = "random"  # a second method on the same problem: the comparison figure
    run_tune(tune_spec, cfg_r, d / "tune_random", log=lambda s: None)
    # Table 2's kind of dataset (nominal rows, trajectories recorded), short
    t2 = table_spec(paper()._replace(scenario=Scenario(settle=0.2)), SimConfig(duration=0.6, precision="float32",
                                                                               substeps=4))
    run_sweep(t2, d / "paper_table2", quiet=True, devices=ONE)
    import shutil

    shutil.copytree(d / "mc", d / "mc2")  # a second dataset of the same spec: the gain-set comparison
    out = d / "report"
    build_report([d / "paper_table2", d / "grid", d / "mc", d / "mc2", d / "tune", d / "tune_random"], out)
    page = Page()
    page.feed((out / "index.html").read_text())
    return d, out, page


def test_every_figure_is_a_png_and_every_reference_resolves(report):
    _, out, page = report
    pngs = sorted(out.glob("*.png"))
    assert len(pngs) >= 5 + 3 + 2 + 2 + 1 + 1  # tracking, maps + ratios, CDF + yield, sensitivity, loss
    for p in pngs:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000, p.name
    assert page.refs
    for ref in page.refs:
        assert (out / ref).is_file(), ref
    assert set(p.name for p in pngs) <= set(page.refs)  # no orphan figure either
    text = (out / "index.html").read_text()
    assert "http://" not in text and "https://" not in text  # self-contained
    for section in ("Table 2 in simulation", "Tracking and error over time", "Robustness maps",
                    "Monte Carlo: small_mc (mc)", "Sensitivity: small_mc", "Tuning", "PID: methods compared",
                    "Monte Carlo small_mc: gain sets compared",
                    "Provenance"):
        assert section in text, section
    assert (out / "methods_pid.png").is_file() and (out / "cdf_compare_small_mc.png").is_file()
    # the gain set is read from the rows' own gain columns (float32 runs: rounded values)
    assert "with the <b>robust</b> gain set" in text


def test_table_numbers_equal_the_data(report):
    d, out, page = report
    cells = {}
    for table, col, v in page.cells:
        cells.setdefault((table, col), []).append(v)
    # Table 2: the HTML equals the Parquet written beside it, and the paper's columns equal the paper's
    t2 = pd.read_parquet(out / "table2_paper_table2.parquet")
    np.testing.assert_allclose(cells[("table2_paper_table2", "rmse_mm")], t2["rmse_mm"], rtol=1e-12)
    paper_rmse = [PAPER_TABLE2.get((s, c), (np.nan,) * 5)[2] for s, c in zip(t2["scenario"], t2["controller"])]
    np.testing.assert_allclose(cells[("table2_paper_table2", "paper_rmse_mm")], paper_rmse)
    # and the Parquet beside the table holds the dataset's own rows
    src = pd.read_parquet(d / "paper_table2").set_index(["scenario", "controller"])
    for _, r in t2.iterrows():
        assert r["rmse_mm"] == src.loc[(r["scenario"], r["controller"]), "rmse_mm"]
    # Monte Carlo: medians and the worst rows against the dataset itself
    df = pd.read_parquet(d / "mc")
    med = [df[(df.controller == c) & ~df.diverged]["rmse_mm"].median() for c in ("pid", "bsc", "wfc")]
    np.testing.assert_allclose(cells[("mc_summary_mc", "median_rmse_mm")], med, rtol=1e-12)
    # the comparison of the two datasets (here the same rows twice): each one's medians
    np.testing.assert_allclose(cells[("mc_compare_small_mc", "median_rmse_mm")], med + med, rtol=1e-12)
    ids = cells[("worst_mc", "variation_id")]
    rmse = cells[("worst_mc", "rmse_mm")]
    by_id = df.set_index("variation_id")
    for i, r in zip(ids, rmse):
        ref = by_id.loc[int(i), "rmse_mm"]
        assert (np.isnan(r) and np.isnan(ref)) or r == pytest.approx(ref, rel=1e-12)
    worst_pid = df[df.controller == "pid"]["rmse_mm"].fillna(np.inf).nlargest(1).index
    assert int(df.loc[worst_pid[0], "variation_id"]) == int(ids[0])


def test_mismatched_or_unknown_inputs_exit_2(tmp_path, report, capsys):
    d, _, _ = report
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "_dataset.json").write_text(json.dumps({"schema_version": 99, "name": "x"}))
    out = tmp_path / "rep"
    assert cli.main(["report", str(d / "grid"), str(bad), "--out", str(out)]) == 2
    assert "schema version 99" in capsys.readouterr().err and not out.exists()
    other = tmp_path / "other"
    other.mkdir()
    pd.DataFrame({"a": [1]}).to_parquet(other / "part-000000.parquet")
    (other / "_dataset.json").write_text(json.dumps({"schema_version": SCHEMA_VERSION, "name": "x"}))
    assert cli.main(["report", str(other), "--out", str(out)]) == 2
    assert "columns missing" in capsys.readouterr().err and not out.exists()
    assert cli.main(["report", str(tmp_path / "nothing"), "--out", str(out)]) == 2
    assert cli.main(["report", str(tmp_path), "--out", str(out)]) == 2


def test_maps_per_controller_and_ratios(report):
    _, out, _ = report
    maps = sorted(Path(out).glob("map_small_grid_m_sigma0_Fc_*.png"))
    assert len(maps) == 5  # three controllers and two ratio maps
    html = (out / "index.html").read_text()
    assert re.search(r"friction\.sigma0 x friction\.Fc", html)


def _chromium():
    import shutil

    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(_chromium() is None, reason="Debian's chromium is not installed on this machine")
def test_headless_browser_renders_the_page(report, tmp_path):
    """The page renders offline in headless Chromium: the screenshot exists and is not blank."""
    import subprocess

    from PIL import Image

    _, out, _ = report
    shot = tmp_path / "shot.png"
    cmd = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1200,2400", f"--screenshot={shot}",
           (out / "index.html").as_uri()]
    subprocess.run(cmd, capture_output=True, timeout=120)
    assert shot.is_file()
    img = np.asarray(Image.open(shot).convert("L"))
    assert img.shape[0] >= 2000 and img.std() > 10  # text, tables and figures, not an empty page


def test_sobol_section_for_a_saltelli_sweep(tmp_path):
    body = MC.replace("[sampling]\nn = 8", '[sampling]\ndesign = "saltelli"\nn = 8')
    run_sweep(parse_spec(SWEEP.format(kind="sal", body=body).replace("chunk_size = 12", "chunk_size = 16")),
              tmp_path / "sal", quiet=True, devices=ONE)
    out = tmp_path / "rep"
    build_report([tmp_path / "sal"], out)
    html = (out / "index.html").read_text()
    assert "Sobol indices" in html and 'id="sobol_small_sal"' in html
    for name in ("sobol_first_small_sal.png", "sobol_total_small_sal.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    page = Page()
    page.feed(html)
    st = [v for t, c, v in page.cells if t == "sobol_small_sal" and c.startswith("ST ")]
    assert len(st) == 2 * 3 and all(np.isfinite(st))


def test_provenance_states_the_probes_and_the_held_out_share():
    """A dataset's accuracy record becomes one provenance line: counts, the probes' verdict, and the
    held-out rows' share beyond the tolerance with its bound (the figures of the record below)."""
    from ehss_jax.experiments.accuracy import share_upper
    from ehss_jax.report import _accuracy_text

    acc = {"substeps": 3, "substeps_by_controller": {"pid": 2, "bsc": 3}, "tolerance_um": 1.0, "certified": True,
           "reference_factor": 8, "max_dev_um": {"pid": 0.868, "bsc": 0.911}, "n_probes": {"pid": 42, "bsc": 42},
           "n_ill_conditioned": {"pid": 20, "bsc": 10},
           "held_out": {"pid": {"beyond_tolerance": 4, "well_conditioned": 115, "confidence": 0.95,
                                "share_beyond_upper": share_upper(4, 115)}, "bsc": None}}
    text = _accuracy_text(acc)
    assert "substeps pid 2, bsc 3" in text and "certified on 84 probes" in text and "0.911 um" in text
    assert "30 ill-conditioned" in text and "PID 4 of 115 (at most 7.8 % at 95 % confidence)" in text
    assert "BSC" not in text.split("held-out")[1]  # no held-out rows for BSC: nothing said of them
    assert "held-out" not in _accuracy_text({**acc, "held_out": {"pid": None, "bsc": None}})
    # not certified: probes the deep references resolved lie beyond, and what the tolerance would cost
    slow = _accuracy_text({**acc, "certified": False, "n_resolved_beyond": {"pid": 3, "bsc": 1},
                           "deep_substeps": {"pid": 128, "bsc": 128}, "substeps_needed_estimate": {"pid": 2521, "bsc": None}})
    assert "NOT certified on 84 probes" in slow and "4 converge too slowly for 8x the substeps" in slow
    # a record from before session 33 has no basis: its estimate came from one doubling
    assert ("PID: 1 um would take about 2521 substeps by their convergence over one doubling; "
            "BSC: no count found (order below 0.5 over one doubling)") in slow
    # since then the record says what the estimate rests on: counts the check ran, or a measurement
    based = _accuracy_text({**acc, "certified": False, "n_resolved_beyond": {"pid": 3, "bsc": 1},
                            "deep_substeps": {"pid": 128, "bsc": 128}, "substeps_needed_estimate": {"pid": 70, "bsc": 24},
                            "substeps_needed_basis": {"pid": {"counts": [8, 16], "min_order": 0.5, "probes": 3,
                                                              "not_converging": 1},
                                                      "bsc": {"measured": 24}}})
    assert ("PID: 1 um would take about 70 substeps by their convergence from 8 to 16, for 2 of them; 1 does "
            "not converge (order below 0.5 from 8 to 16 substeps); "
            "BSC: 1 um takes 24 substeps (measured against the deep references)") in based
