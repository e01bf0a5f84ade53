"""Bad input exits 2 naming the field and writing nothing; one declarative range per setting; the
theta-at-bound flag (MODEL.md section 3)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from ehss_jax import cli
from ehss_jax.experiments import schema
from ehss_jax.experiments.gains import paper
from ehss_jax.experiments.spec import SpecError, parse_spec
from ehss_jax.model.params import SENSOR_PRESETS, SimConfig
from ehss_jax.model.scenarios import SCENARIOS
from ehss_jax.simulate import simulate_jit

BASE = 'name = "v"\nduration = 0.5\nsettle = 0.1\nscenarios = ["s30_050"]\n'


def _cli(capsys, tmp_path, *argv):
    before = set(tmp_path.rglob("*"))
    code = cli.main(list(argv))
    err = capsys.readouterr().err
    assert set(tmp_path.rglob("*")) == before, "something was written"
    return code, err


def test_spec_that_is_not_utf8_exits_2(capsys, tmp_path):
    p = tmp_path / "bad.toml"
    p.write_bytes(b'name = "x"\n\xff\xfe\x00 binary')
    before = set(tmp_path.rglob("*"))
    assert cli.main(["sweep", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "not UTF-8" in err and str(p) in err and "Traceback" not in err
    assert set(tmp_path.rglob("*")) == before


def test_gains_file_that_is_not_utf8_exits_2(capsys, tmp_path):
    p = tmp_path / "g.json"
    p.write_bytes(b"\xff\xfe{}")
    assert cli.main(["simulate", "--controller", "pid", "--gains", str(p), "--duration", "0.2"]) == 2
    assert "not a UTF-8 JSON file" in capsys.readouterr().err


def test_reference_beyond_the_stroke_is_refused(capsys, tmp_path):
    text = BASE.replace('scenarios = ["s30_050"]', 'scenarios = [{ id = "big", amp = 0.12, amp2 = 0.05, freq = 0.5 }]')
    with pytest.raises(SpecError, match=r"scenario\.amp.*stroke"):
        parse_spec(text)
    # within the stroke it is accepted; a shorter stroke makes the same scenario fail
    parse_spec(text.replace("amp2 = 0.05", "amp2 = 0.01"))
    with pytest.raises(SpecError, match="stroke"):
        parse_spec(text.replace("amp2 = 0.05", "amp2 = 0.01") + "[params.plant]\nstroke = 0.1\n")
    code, err = _cli(capsys, tmp_path, "simulate", "--controller", "pid", "--set", "scenario.amp=0.2",
                     "--duration", "0.2")
    assert code == 2 and "scenario.amp" in err and "plant.stroke" in err


@pytest.mark.parametrize("path", ["pid.kp", "pid.ki", "pid.kd", "bsc.k2", "wfc.k2s1", "wfc.G1"])
def test_negative_gains_are_refused(capsys, tmp_path, path):
    code, err = _cli(capsys, tmp_path, "simulate", "--controller", path.split(".")[0], "--set", f"{path}=-1",
                     "--duration", "0.2")
    assert code == 2 and path in err and "allowed [0, inf)" in err
    ctrl, name = path.split(".")
    with pytest.raises(SpecError, match=rf"{ctrl}\.{name}"):
        parse_spec(BASE + f"[gains.{ctrl}]\n{name} = -1.0\n")


@pytest.mark.parametrize("key,flag,bad", [("substeps", "--substeps", "0"), ("duration", "--duration", "-1"),
                                          ("rate", "--rate", "0"), ("seed", "--seed", "-3")])
def test_a_setting_has_one_range_in_spec_and_cli(capsys, tmp_path, key, flag, bad):
    """The spec key and the CLI flag are checked against the same schema entry, so they give the same range."""
    rng = schema.allowed(schema.SPEC[key])
    value = float(bad) if schema.SPEC[key].type is float else int(bad)
    with pytest.raises(SpecError) as exc:
        parse_spec(f"{key} = {value!r}\n" + BASE.replace("duration = 0.5\n", "") if key == "duration" else
                   BASE + f"{key} = {value!r}\n")
    assert key in str(exc.value) and rng in str(exc.value)
    code, err = _cli(capsys, tmp_path, "table", flag, bad)
    assert code == 2 and flag in err and rng in err


def test_tune_table_uses_the_schema():
    spec = parse_spec(BASE.replace('name = "v"', 'name = "v"\ncontrollers = ["pid"]')
                      + '[tune]\ngains = ["kp"]\nalpha = 1.5\n')
    from ehss_jax.experiments.tune import tune_config

    with pytest.raises(SpecError, match=r"tune\.alpha = 1\.5 is out of range: allowed \[0, 0\.99\]"):
        tune_config(spec)


def _wfc_bound_fracs(**gains):
    s = paper()
    g = s.wfc._replace(**gains)
    cfg = SimConfig(duration=0.5, precision="float64")
    sc = SCENARIOS["s30_050"]._replace(settle=0.1)
    prm = s.params._replace(sensors=SENSOR_PRESETS["clean"])
    m = simulate_jit("wfc", g, prm, sc, jax.random.key(0), cfg, s.model).metrics
    return np.array([float(getattr(m, f"th{i}_bound_frac")) for i in range(1, 5)]), bool(m.theta_at_bound), m


def test_theta_at_bound_share():
    # bounds collapsed onto the nominal values: every estimate sits at its bound in every sample
    fr, flag, m = _wfc_bound_fracs(th_lo=1.0, th_hi=1.0, th4_max=0.0)
    assert not bool(m.diverged)
    np.testing.assert_array_equal(fr, 1.0)
    assert flag
    # no adaptation and wide bounds: the estimates stay at nominal, strictly inside
    fr, flag, _ = _wfc_bound_fracs(G1=0.0, G2=0.0, G3=0.0, G4=0.0, th_lo=0.1, th_hi=10.0, th4_max=500.0)
    np.testing.assert_array_equal(fr, 0.0)
    assert not flag
    # only theta4 pinned (|theta4| <= 0): one share is 1, the others 0
    fr, flag, _ = _wfc_bound_fracs(G1=0.0, G2=0.0, G3=0.0, G4=0.0, th4_max=0.0)
    np.testing.assert_array_equal(fr, [0.0, 0.0, 0.0, 1.0])
    # controllers without estimates: undefined shares, no flag
    s = paper()
    m = simulate_jit("pid", s.pid, s.params, SCENARIOS["s30_050"]._replace(settle=0.1), jax.random.key(0),
                     SimConfig(duration=0.5), s.model).metrics
    assert np.isnan(float(m.th1_bound_frac)) and not bool(m.theta_at_bound)
