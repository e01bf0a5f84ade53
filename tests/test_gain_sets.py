"""The shipped gain sets (robust, the default; nominal), selected by name, and merged gains files."""

import json
import os
import stat

import pytest

from ehss_jax import cli
from ehss_jax.experiments.gains import (GAIN_SETS, default_gains, merge_gains_files, read_gains_file,
                                        shipped_gains, write_gains_data)
from ehss_jax.experiments.spec import SpecError, parse_spec
from ehss_jax.model.params import GAINS_TYPES


def run(capsys, *argv):
    try:
        rc = cli.main(list(argv))
    except SystemExit as exc:
        rc = exc.code
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_every_shipped_set_is_complete_and_says_where_it_came_from():
    for name in GAIN_SETS:
        g = shipped_gains(name)
        assert set(g) == set(GAINS_TYPES), name
        for c, fields in g.items():
            assert set(fields) == set(GAINS_TYPES[c]._fields), (name, c)
        assert shipped_gains(name, meta=True), f"{name} has no _meta"
    meta = shipped_gains("robust", meta=True)["controllers"]
    for c in GAINS_TYPES:  # provenance: command, seed, losses and date of each controller's tuning
        for k in ("procedure", "seed", "spec", "validation_before", "validation_after", "date", "max_evals"):
            assert k in meta[c], (c, k)
        assert meta[c]["validation_after"] < meta[c]["validation_before"], c
    assert default_gains() == shipped_gains("robust")
    assert shipped_gains("robust") != shipped_gains("nominal")


def test_a_set_is_chosen_by_name_on_the_command_line(capsys):
    common = ("simulate", "--controller", "pid", "--duration", "1.2", "--sensors", "clean")
    rc_n, out_n, _ = run(capsys, *common, "--gains", "nominal")
    nominal = shipped_gains("nominal")["pid"]
    rc_s, out_s, _ = run(capsys, *common, *[a for k, v in nominal.items() for a in ("--set", f"pid.{k}={v!r}")])
    rc_d, out_d, _ = run(capsys, *common)
    assert rc_n == rc_s == rc_d == 0
    assert json.loads(out_n)["rmse_mm"] == json.loads(out_s)["rmse_mm"]
    assert json.loads(out_n)["rmse_mm"] != json.loads(out_d)["rmse_mm"]  # the default is the robust set


def test_a_spec_names_a_set_and_an_unknown_name_is_refused(tmp_path):
    base = 'name = "t"\ncontrollers = ["wfc"]\n'
    spec = parse_spec(base + 'gains_file = "nominal"\n', source="t.toml", base_dir=tmp_path)
    assert spec.gains["wfc"]._asdict() == {**GAINS_TYPES["wfc"]()._asdict(), **shipped_gains("nominal")["wfc"]}
    with pytest.raises(SpecError, match="nominl"):
        parse_spec(base + 'gains_file = "nominl"\n', source="t.toml", base_dir=tmp_path)


def test_merge_keeps_each_controllers_provenance_and_refuses_a_controller_twice(tmp_path, capsys):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps({"pid": {"kp": 500.0}, "_meta": {"procedure": "ehss tune x", "seed": 3, "junk": 1}}))
    b.write_text(json.dumps({"bsc": {"k1": 90.0}, "_meta": {"procedure": "ehss tune y", "seed": 4}}))
    out = tmp_path / "m.json"
    rc, _, _ = run(capsys, "merge-gains", str(a), str(b), "--note", "two", "--out", str(out))
    assert rc == 0
    data = json.loads(out.read_text())
    assert data["pid"] == {"kp": 500.0} and data["bsc"] == {"k1": 90.0}
    assert data["_meta"]["controllers"] == {"pid": {"procedure": "ehss tune x", "seed": 3, "source": str(a)},
                                            "bsc": {"procedure": "ehss tune y", "seed": 4, "source": str(b)}}
    assert read_gains_file(out) == {"pid": {"kp": 500.0}, "bsc": {"k1": 90.0}}
    # an ordinary file under the umask (the temporary file's 0600 used to survive the rename)
    mask = os.umask(0o022)
    os.umask(mask)
    assert stat.S_IMODE(out.stat().st_mode) == 0o666 & ~mask
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    c = tmp_path / "c.json"
    c.write_text(json.dumps({"pid": {"kp": 600.0}}))
    out2 = tmp_path / "m2.json"
    rc, _, err = run(capsys, "merge-gains", str(a), str(c), "--out", str(out2))
    assert rc == 2 and "pid" in err and not out2.exists()
    with pytest.raises(Exception, match="pid.kp"):
        write_gains_data(out2, {"pid": {"kp": -1.0}})
    assert not out2.exists()
    with pytest.raises(Exception):
        merge_gains_files([tmp_path / "missing.json"])


def test_pick_keeps_the_lower_validation_loss_and_records_every_candidate(tmp_path, capsys):
    a, b, c = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "c.json"
    a.write_text(json.dumps({"pid": {"kp": 500.0}, "_meta": {"method": "gradient", "validation_after": 0.4}}))
    b.write_text(json.dumps({"pid": {"kp": 700.0}, "_meta": {"method": "nelder-mead", "validation_after": 0.3}}))
    c.write_text(json.dumps({"bsc": {"k1": 90.0}, "_meta": {"method": "gradient", "validation_after": 0.2}}))
    out = tmp_path / "m.json"
    rc, _, _ = run(capsys, "merge-gains", "--pick", "validation", str(a), str(b), str(c), "--out", str(out))
    assert rc == 0
    data = json.loads(out.read_text())
    assert data["pid"] == {"kp": 700.0} and data["bsc"] == {"k1": 90.0}
    pid = data["_meta"]["controllers"]["pid"]
    assert pid["method"] == "nelder-mead" and pid["source"] == str(b)
    assert pid["candidates_validation_after"] == {str(a): 0.4, str(b): 0.3}
    # a tie keeps the earlier file: an incumbent listed first is replaced only by a better design
    e = tmp_path / "e.json"
    e.write_text(json.dumps({"pid": {"kp": 800.0}, "_meta": {"method": "none", "validation_after": 0.3}}))
    rc, _, _ = run(capsys, "merge-gains", "--pick", "validation", str(e), str(b), "--out", str(out))
    assert rc == 0 and json.loads(out.read_text())["pid"] == {"kp": 800.0}
    rc, _, _ = run(capsys, "merge-gains", "--pick", "validation", str(e), str(a), str(b), "--out", str(out))
    assert rc == 0 and json.loads(out.read_text())["_meta"]["controllers"]["pid"]["source"] == str(e)
    d = tmp_path / "d.json"
    d.write_text(json.dumps({"pid": {"kp": 1.0}}))  # nothing to pick it by
    rc, _, err = run(capsys, "merge-gains", "--pick", "validation", str(a), str(d), "--out", str(tmp_path / "n.json"))
    assert rc == 2 and "validation_after" in err and not (tmp_path / "n.json").exists()
