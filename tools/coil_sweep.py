#!/usr/bin/env python3
"""Motor sizing: sweep the winding thickness at the PA12 limits (issue 3). `python tools/coil_sweep.py --help`.

For each thickness h the coil keeps its footprint (leg width, pitch, length), its AWG 19 wire and the
copper fill of models/hardware.toml (100 turns at 15 mm), so the turns scale as N = 100 h / 15 mm
(continuous, to show the trend rather than rounding steps): force per amp grows as N G_1(h) ~ 1 - exp(-k h) (the deeper turns see the field decayed by
exp(-k s)) while R grows as N. At DC the phase current is min(10 A, 34 V / R). Reported per thickness:
R, L, peak thrust per array (alone, and while carrying a quarter of the stage weight), force per sqrt(W)
(F / sqrt(P), P = (3/2) R I^2 per array), and the acceleration capability a_x = 2 F_peak / m (arrays 1
and 3 push along x) while hovering, for both model designs. The peak thrusts are the magpylib force
map's (stage_sim.actuation.Actuators.peak_thrust: worst position over the travel, every phase current
within the limit; one light map per thickness, cached); R, L, the force constant and the power are the
fundamental model's (stage_sim.magnetics). Writes out/coil_sweep.png.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from stage_sim import magnetics as mg
from stage_sim.actuation import Actuators, capability_spec
from stage_sim.config import GRAVITY, load_design, load_hardware
from stage_sim.paths import MODELS_DIR
from stage_sim.pipeline import acceleration_capability
from stage_sim.errors import ModelError
from stage_sim.geometry import build_stage
from stage_sim.viz.figures import _pyplot, save

DESIGNS = ("baseline", "proposed")
PAPER_THICKNESS = 0.015  # m, paper sec. 3B


def sweep(hardware, designs, thicknesses):
    """Rows of figures per thickness; designs = [(name, design, mass)]."""
    base = hardware.coils
    amp = hardware.amplifier
    rows = []
    for h in thicknesses:
        coils = dataclasses.replace(base, winding_thickness=float(h), turns=base.turns * h / base.winding_thickness)
        hw = dataclasses.replace(hardware, coils=coils)
        motor = mg.build_motor(designs[0][1], hw)
        actuators = Actuators(designs[0][1], hw, spec=capability_spec(designs[0][1], hw, motor))
        peak = actuators.peak_thrust(amp, 0.0)
        row = {"thickness_m": float(h), "turns": float(coils.turns), "resistance_ohm": motor.resistance,
               "inductance_h": motor.inductance, "peak_current_a": mg.peak_current(motor, amp),
               "limited_by": "current" if amp.current_limit * motor.resistance <= amp.voltage_limit else "voltage",
               "force_constant_n_per_a": 1.5 * float(motor.force_constant(motor.nominal_gap)),
               "peak_force_n": peak,
               "force_per_sqrt_w": 1.0 / float(np.sqrt(mg.steady_power(motor, [1.0, 0.0])[1])),
               "designs": {}}
        for name, design, mass in designs:
            n_arrays = len(design.arrays)
            hover = mass * GRAVITY / n_arrays
            light = Actuators(design, hw, spec=capability_spec(design, hw))  # the same map when the magnets agree
            cap = acceleration_capability(design, hw, mass, light)
            row["designs"][name] = {"mass_kg": mass, "peak_thrust_hovering_n": cap["peak_thrust_per_array_n"],
                                    "acceleration_m_s2": cap["acceleration_x_m_s2"],
                                    "hover_power_w": n_arrays * float(mg.steady_power(motor, [0.0, hover])[1])}
        rows.append(row)
        print(f"  {h * 1e3:.0f} mm: peak thrust {peak:.1f} N", file=sys.stderr, flush=True)
    return rows


def verdict(rows, hardware):
    """Is the paper's 15 mm the optimum of this model, and why."""
    h = np.array([r["thickness_m"] for r in rows])
    force = np.array([r["peak_force_n"] for r in rows])
    best = int(force.argmax())
    at15 = force[int(np.abs(h - PAPER_THICKNESS).argmin())]
    fpw = np.array([r["force_per_sqrt_w"] for r in rows])
    knee = h[int(np.argmax(force >= 0.95 * force.max()))]
    r15 = next(r["resistance_ohm"] for r in rows if abs(r["thickness_m"] - PAPER_THICKNESS) < 1e-9)
    amp = hardware.amplifier
    crossover = PAPER_THICKNESS * amp.voltage_limit / amp.current_limit / r15
    optimum = bool(abs(h[best] - PAPER_THICKNESS) < 1.5e-3)
    limited = {r["limited_by"] for r in rows}
    text = (f"15 mm is {'' if optimum else 'not '}the optimum of this model: the peak force is largest at "
            f"{h[best] * 1e3:.0f} mm ({force[best]:.1f} N per array); 15 mm gives {at15:.1f} N "
            f"({at15 / force[best]:.1%} of it) and 95 % of the maximum is reached at {knee * 1e3:.0f} mm. "
            f"Why: the phase is {'/'.join(sorted(limited))}-limited over the sweep (R = {rows[0]['resistance_ohm']:.2f}"
            f"-{rows[-1]['resistance_ohm']:.2f} Ohm; 34 V / R exceeds 10 A while R < 3.4 Ohm), so the peak force "
            f"is (3/2) K(h) x 10 A with K ~ N(h) G_1(h) ~ 1 - exp(-k h): turns added deeper see the field "
            f"decayed by exp(-k s) (1/k = {hardware.halbach.period / (2 * np.pi) * 1e3:.1f} mm), so the force "
            f"saturates while the resistance and the loss grow in proportion to h (force per sqrt(W) peaks at "
            f"{h[int(fpw.argmax())] * 1e3:.0f} mm). Past the thickness where 34 V / R = 10 A "
            f"(~{crossover * 1e3:.0f} mm here) the voltage limit would make the force fall: an interior optimum "
            f"such as the paper's 15 mm needs the phase resistance to reach 3.4 Ohm near 15 mm "
            f"(this winding has {r15:.2f} Ohm there). 15 mm is the knee of the curve, where more copper stops "
            f"paying.")
    return {"optimum_m": float(h[best]), "paper_is_optimum": optimum, "knee_95_percent_m": float(knee),
            "fraction_of_max_at_15mm": float(at15 / force[best]), "voltage_limit_thickness_m": float(crossover),
            "text": text}


def plot(path, rows):
    plt = _pyplot()
    h = np.array([r["thickness_m"] for r in rows]) * 1e3
    fig, axes = plt.subplots(1, 3, figsize=(15, 4), gridspec_kw={"wspace": 0.45})
    ax = axes[0]
    ax.plot(h, [r["peak_force_n"] for r in rows], "k-", label="peak thrust per array")
    ax.set_xlabel("winding thickness [mm]")
    ax.set_ylabel("peak force [N]")
    twin = ax.twinx()
    twin.plot(h, [r["resistance_ohm"] for r in rows], "C3--", label="phase resistance")
    twin.set_ylabel("R per phase [Ohm]", color="C3")
    ax.set_title("PA12 limits: min(10 A, 34 V / R)")
    axes[1].plot(h, [r["force_per_sqrt_w"] for r in rows], "k-")
    axes[1].set_xlabel("winding thickness [mm]")
    axes[1].set_ylabel("force per sqrt(W) [N / W^0.5]")
    axes[1].set_title("motor constant per array")
    for name in rows[0]["designs"]:
        d = [r["designs"][name] for r in rows]
        axes[2].plot(h, [x["acceleration_m_s2"] for x in d], label=f"{name} ({d[0]['mass_kg']:.2f} kg)")
    axes[2].set_xlabel("winding thickness [mm]")
    axes[2].set_ylabel("a_x = 2 F_peak / m [m/s^2]")
    axes[2].set_title("acceleration capability while hovering")
    axes[2].legend()
    for ax in axes:
        ax.axvline(PAPER_THICKNESS * 1e3, color="0.6", lw=0.8, ls=":")
        ax.grid(alpha=0.3)
    save(fig, path)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--hardware", default=str(MODELS_DIR / "hardware.toml"), help="hardware file (default: %(default)s)")
    p.add_argument("--out", default="out/coil_sweep.png", help="plot file (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = p.parse_args(argv)
    try:
        hardware = load_hardware(args.hardware)
        designs = []
        for name in DESIGNS:
            design = load_design(MODELS_DIR / f"stage_{name}.toml")
            designs.append((name, design, build_stage(design).mass))
        rows = sweep(hardware, designs, np.arange(5, 31) * 1e-3)
    except ModelError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    plot(args.out, rows)
    result = verdict(rows, hardware)
    if args.json:
        print(json.dumps({"rows": rows, "verdict": result, "plot": str(Path(args.out))}, indent=2))
        return 0
    names = list(rows[0]["designs"])
    print("h [mm]  N    R [Ohm]  L [mH]  I_pk [A]  F_pk [N]  N/sqrt(W)  " + "  ".join(f"a_x {n} [m/s^2]" for n in names))
    for r in rows:
        print(f"{r['thickness_m'] * 1e3:5.0f}  {r['turns']:3.0f}  {r['resistance_ohm']:7.3f}  {r['inductance_h'] * 1e3:6.3f}"
              f"  {r['peak_current_a']:8.2f}  {r['peak_force_n']:8.2f}  {r['force_per_sqrt_w']:9.2f}  "
              + "  ".join(f"{r['designs'][n]['acceleration_m_s2']:{len(n) + 15}.1f}" for n in names))
    print("\nmasses: " + ", ".join(f"{n} {rows[0]['designs'][n]['mass_kg']:.3f} kg" for n in names)
          + f"; plot: {args.out}\n\n{result['text']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
