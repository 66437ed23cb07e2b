#!/usr/bin/env python3
"""Write examples/lab/measured_frf.csv: a synthetic "measurement" of the proposed stage for the README's
lab walk-through (stage-sim frf / export-controller).

The "measured" stage is the model with every flexible mode 3-5 % stiffer (a seeded factor per mode;
modes the model has as symmetric pairs keep one factor), damping ratio 0.01 instead of the design's
0.005, and 1 % complex noise: lab.frf.synthetic_measurement on a log grid of 3000 points, 1-4500 Hz.
The true factors are printed and stored in the file's header comments, so the identification can be
checked against them.

    python tools/make_synthetic_frf.py [--out examples/lab/measured_frf.csv] [--seed 0]
"""
import argparse
import sys
from pathlib import Path

import numpy as np

from stage_sim.config import load_design, load_hardware
from stage_sim.errors import exit_status
from stage_sim.lab import frf as L
from stage_sim.paths import model_path
from stage_sim.pipeline import evaluate

ROOT = Path(__file__).resolve().parents[1]


def true_scale(omegas, seed):
    """Per-mode stiffening factor in [1.03, 1.05], shared by modes within 1 % of each other (pairs)."""
    rng = np.random.default_rng(seed)
    scale = np.empty(len(omegas))
    for i, w in enumerate(omegas):
        partner = [j for j in range(i) if abs(omegas[j] / w - 1) < 0.01]
        scale[i] = scale[partner[0]] if partner else rng.uniform(1.03, 1.05)
    return scale


def make(args):
    design, hardware = load_design(model_path("stage_proposed.toml")), load_hardware(model_path("hardware.toml"))
    blocks = evaluate(design, hardware).blocks
    scale = true_scale(blocks.plant.plant.omegas, args.seed)
    grid = np.geomspace(1.0, 4500.0, 3000)
    meas = L.synthetic_measurement(blocks, grid, scale, 0.01, 0.01, seed=args.seed)
    L.write_frf_csv(args.out, meas, overwrite=args.overwrite)
    lines = Path(args.out).read_text().splitlines()
    factors = " ".join(f"{v:.4f}" for v in scale)
    out = [f"# synthetic measurement of the proposed stage (tools/make_synthetic_frf.py, seed {args.seed}): "
           f"flexible modes 1-{len(scale)} x [{factors}], damping 0.01, 1 % complex noise"]
    for line in lines:  # 7 significant digits: far below the 1 % noise, a third of the file size
        out.append(line if line.startswith("#") or line.startswith("frequency") else
                   ",".join(f"{float(v):.7g}" for v in line.split(",")))
    Path(args.out).write_text("\n".join(out) + "\n")
    print(f"wrote {args.out}: true frequency factors {np.round(scale, 4)}")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(ROOT / "examples" / "lab" / "measured_frf.csv"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overwrite", action="store_true", help="replace an existing file")
    sys.exit(exit_status(make, p.parse_args(), prog="make_synthetic_frf"))
