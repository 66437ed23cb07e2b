"""The lab commands on the shipped example: `stage-sim frf` (overlay, fit, updated design, retune) and
`stage-sim export-controller`."""
import json
import re

import numpy as np
import pytest

from stage_sim.cli import main
from stage_sim.config import load_design

from conftest import MODELS, ROOT

MEASURED = ROOT / "examples" / "lab" / "measured_frf.csv"


def true_factors():
    """The stiffening factors the example was made with (its header, tools/make_synthetic_frf.py)."""
    header = MEASURED.read_text().splitlines()[0]
    return np.array([float(v) for v in re.search(r"x \[([^\]]*)\]", header).group(1).split()])


@pytest.fixture(scope="module")
def frf_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("frf")
    args = ["frf", str(MEASURED), "--design", str(MODELS / "stage_proposed.toml"), "--plot", str(out / "frf.png"),
            "--update", str(out / "updated.toml"), "--retune", "--json"]
    return out, args


def test_frf_identifies_the_example_and_writes_an_updated_design(frf_run, capsys):
    """On the example (modes 3-5 % stiffer, damping 0.01, 1 % noise) the identified frequencies are within
    0.5 % and the damping ratios within 10 % for every mode the measurement resolves: modes with no other
    model mode within 2 % except degenerate partners (< 0.1 %, which share the true factor). The updated
    design reads back with those corrections, and the retuned loops meet the Ms bound."""
    out, args = frf_run
    assert main(args) == 0
    data = json.loads(capsys.readouterr().out)
    factors = true_factors()
    model_hz = np.array([m["model_hz"] for m in data["modes"]])
    checked = 0
    for i, m in enumerate(data["modes"]):
        r = model_hz / model_hz[i]
        close = np.abs(r - 1) < 0.02
        if np.any(close & (np.abs(r - 1) > 1e-3)) or m["measured_hz"] is None:
            continue
        checked += 1
        assert m["measured_hz"] == pytest.approx(model_hz[i] * factors[i], rel=0.005), m
        assert m["damping_ratio"] == pytest.approx(0.01, rel=0.10), m
    assert checked >= 8  # 9 resolved modes in this example
    updated = load_design(out / "updated.toml")
    scale = np.array(updated.model_update.frequency_scale)
    assert scale[0] == pytest.approx(factors[0], rel=0.005)  # the controlled twist
    assert all(r["ms"] <= 2.0 + 1e-6 for r in data["after"]["channels"])
    assert data["after"]["mimo"]["stable"] and (out / "frf.png").stat().st_size > 20_000


def test_frf_refuses_to_overwrite_and_bad_files(frf_run, tmp_path, capsys):
    out, args = frf_run
    (out / "taken.toml").write_text("x = 1\n")
    bad = [a if a != str(out / "updated.toml") else str(out / "taken.toml") for a in args]
    assert main(bad) == 2
    assert "exists" in capsys.readouterr().err
    broken = tmp_path / "broken.csv"
    broken.write_text("frequency_hz,z_re,z_im\n1,0.1,0.2\n0.5,0.1,0.2\n")
    assert main(["frf", str(broken), "--design", str(MODELS / "stage_proposed.toml")]) == 2
    assert "frequency_hz" in capsys.readouterr().err


def test_export_controller_writes_the_set(tmp_path, capsys):
    """JSON (no NaN/inf), C header + source, .mat; a second run writes nothing new; a changed file is
    not overwritten without --overwrite."""
    design = str(MODELS / "stage_proposed.toml")
    assert main(["export-controller", design, "--out", str(tmp_path)]) == 0
    names = {p.name for p in tmp_path.iterdir()}
    assert {"stage_controller.json", "stage_controller.h", "stage_controller.c", "stage_controller.mat"} <= names
    spec = json.loads((tmp_path / "stage_controller.json").read_text())
    assert spec["channels"][-1] == "q1" and len(spec["controllers"]) == 7
    assert main(["export-controller", design, "--out", str(tmp_path)]) == 0  # identical: a no-op
    (tmp_path / "stage_controller.c").write_text("/* edited */\n")
    capsys.readouterr()
    assert main(["export-controller", design, "--out", str(tmp_path)]) == 2
    assert "stage_controller.c" in capsys.readouterr().err
