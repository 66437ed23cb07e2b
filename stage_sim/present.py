"""The presentation layer: text tables, Table 2, model-file writing (figures: stage_sim.viz).

Everything here turns results of the pipeline (stage_sim.pipeline) or of a simulation into text or
files; nothing computes physics.
"""
from __future__ import annotations

import json

from .config import dump_design, load_design
from .io import write_text

PAPER = {  # paper Table 2
    "baseline": {"mass_kg": 2.21, "f1_hz": 259.0, "f2_hz": 804.0, "z_bandwidth_hz": 50.0,
                 "theta_x_bandwidth_hz": 100.0, "max_sensitivity": 1.94},
    "proposed": {"mass_kg": 1.68, "f1_hz": 46.0, "f2_hz": 577.0, "z_bandwidth_hz": 120.0,
                 "theta_x_bandwidth_hz": 100.0, "max_sensitivity": 1.92},
}




def _flatten(row):
    """Table 2 keys of a pipeline row: z / theta_x bandwidths and the sampling-only figures."""
    out = dict(row)
    bw = row["bandwidth_hz"]
    out["z_bandwidth_hz"], out["theta_x_bandwidth_hz"] = bw["z"], bw["theta_x"]
    so = row.get("sampling_only")
    if so:
        out["z_bandwidth_sampling_only_hz"] = so["bandwidth_hz"]["z"]
        out["theta_x_bandwidth_sampling_only_hz"] = so["bandwidth_hz"]["theta_x"]
        out["mimo_sensitivity_sampling_only"] = so["mimo_sensitivity"]
    return out


def table2_markdown(rows):
    """Markdown Table 2 of the pipeline rows {"baseline": row, "proposed": row} beside the paper's."""
    rows = {n: _flatten(r) for n, r in rows.items()}
    b, p = rows["baseline"], rows["proposed"]
    pb, pp = PAPER["baseline"], PAPER["proposed"]
    lines = ["| | baseline (ours) | baseline (paper) | proposed (ours) | proposed (paper) |",
             "|---|---|---|---|---|"]

    def add(label, key, fmt, paper=True):
        pbv = fmt.format(pb[key]) if paper and key in pb else "-"
        ppv = fmt.format(pp[key]) if paper and key in pp else "-"
        lines.append(f"| {label} | {fmt.format(b[key])} | {pbv} | {fmt.format(p[key])} | {ppv} |")

    add("stage mass [kg]", "mass_kg", "{:.3f}")
    add("first flexible mode [Hz]", "f1_hz", "{:.1f}")
    add("second flexible mode [Hz]", "f2_hz", "{:.1f}")
    add("z bandwidth [Hz]", "z_bandwidth_hz", "{:.1f}")
    add("theta_x bandwidth [Hz]", "theta_x_bandwidth_hz", "{:.1f}")
    add("max sensitivity (SISO)", "max_sensitivity", "{:.2f}")
    add("MIMO sensitivity peak", "mimo_sensitivity", "{:.2f}", paper=False)
    add("acceleration capability x [m/s^2]", "acceleration_x_m_s2", "{:.1f}", paper=False)
    lines.append("| *sampling-only timing (paper's analysis):* | | | | |")
    add("z bandwidth, sampling only [Hz]", "z_bandwidth_sampling_only_hz", "{:.1f}", paper=False)
    add("theta_x bandwidth, sampling only [Hz]", "theta_x_bandwidth_sampling_only_hz", "{:.1f}", paper=False)
    add("MIMO sensitivity peak, sampling only", "mimo_sensitivity_sampling_only", "{:.2f}", paper=False)
    lines.append("| *hardware timing, other channels:* | | | | |")
    for ch in ("x", "y", "theta_y", "theta_z", "q1"):
        vb = b["bandwidth_hz"].get(ch)
        vp = p["bandwidth_hz"].get(ch)
        fb = f"{vb:.1f}" if vb is not None else "-"
        fp = f"{vp:.1f}" if vp is not None else "-"
        lines.append(f"| {ch} bandwidth [Hz] | {fb} | - | {fp} | - |")
    red = 1 - p["mass_kg"] / b["mass_kg"]
    lines.append("")
    lines.append(f"Mass reduction {red * 100:.1f} % (paper 24 %); z bandwidth ratio "
                 f"{p['z_bandwidth_hz'] / b['z_bandwidth_hz']:.2f} with the hardware timing (one sample of "
                 f"computation delay), {p['z_bandwidth_sampling_only_hz'] / b['z_bandwidth_sampling_only_hz']:.2f} "
                 f"with sampling only (paper 2.4).")
    return "\n".join(lines)


def write_table2(out_dir, rows):
    """OUT/table2.md and OUT/table2.json of the pipeline rows; returns the markdown."""
    md = table2_markdown(rows)
    write_text(f"{out_dir}/table2.md", "# Table 2: baseline vs proposed (stage-sim)\n\n" + md + "\n")
    write_text(f"{out_dir}/table2.json", json_text(rows))
    return md


def json_text(data) -> str:
    """RFC 8259 JSON: NaN and +-inf become null (the schemas say where a value can be missing)."""
    return json.dumps(jsonable(data), indent=2, allow_nan=False) + "\n"


def jsonable(v):
    """Plain JSON types: dataclasses to dicts, arrays to nested lists, numpy scalars to Python,
    non-finite numbers to None."""
    import dataclasses
    import math

    import numpy as np

    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return jsonable(dataclasses.asdict(v))
    if isinstance(v, complex):
        return {"re": jsonable(v.real), "im": jsonable(v.imag)}
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return jsonable(v.tolist())
    if isinstance(v, (np.floating, float)):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def write_design(path, design, header: str) -> None:
    """Write a design file through its schema (atomically) and check that it reads back identically."""
    write_text(path, dump_design(design, header))
    back = load_design(path)
    if back.geometry != design.geometry or back.sensors != design.sensors:
        raise RuntimeError(f"{path}: the written design does not read back identically")


def loops_text(tables) -> str:
    """Plain-text table of loop_table results (Hz, dB, deg)."""
    lines = []
    for t in tables:
        m = t["mimo"]
        lines.append(f"Design '{t['design']}': MIMO closed loop {'stable' if m['stable'] else 'UNSTABLE'} "
                     f"(spectral radius {m['spectral_radius']:.6f}), MIMO sensitivity peak {m['mimo_ms']:.2f}")
        lines.append("  channel   bandwidth [Hz]    Ms   GM [dB]  PM [deg]")
        for r in t["channels"]:
            lines.append(f"  {r['channel']:8s}  {r['bandwidth_hz']:14.1f}  {r['ms']:5.2f}  {r['gain_margin_db']:7.1f}"
                         f"  {r['phase_margin_deg']:8.1f}")
    return "\n".join(lines)


def metrics_table(results):
    """Plain-text comparison of scenario metrics across designs (um, ms, A, V)."""
    names = list(results)
    lines = ["metric" + "".join(f"  {n:>14s}" for n in names)]

    def row(label, get):
        vals = []
        for n in names:
            try:
                vals.append(get(results[n]))
            except (KeyError, TypeError):
                vals.append("-")
        lines.append(f"{label:38s}" + "".join(f"  {v:>14s}" for v in vals))

    first = results[names[0]]
    scan_channel = (first.get("scan") or {}).get("channel")
    moved = list(dict.fromkeys([m["channel"] for m in first.get("moves", [])] + ([scan_channel] if scan_channel else [])))
    for ch in moved:
        row(f"{ch}: peak tracking error [um]", lambda m, c=ch: f"{m['channels'][c]['peak_error'] * 1e6:.3f}")
        row(f"{ch}: RMS tracking error [um]", lambda m, c=ch: f"{m['channels'][c]['rms_error'] * 1e6:.3f}")
    for i, mv in enumerate(first.get("moves", [])):
        row(f"move {i + 1} ({mv['channel']}): settling time [ms]",
            lambda m, i=i: "not settled" if m["moves"][i]["settling_time_s"] is None
            or m["moves"][i]["settling_time_s"] != m["moves"][i]["settling_time_s"]
            else f"{m['moves'][i]['settling_time_s'] * 1e3:.2f}")
        row(f"move {i + 1} ({mv['channel']}): settling band [nm]", lambda m, i=i: f"{m['moves'][i]['band'] * 1e9:.1f}")
    for ch in ("z", "theta_x", "theta_y"):
        row(f"{ch}: RMS tracking error [um or urad]", lambda m, c=ch: f"{m['channels'][c]['rms_error'] * 1e6:.3f}")
    if first.get("scan"):
        sc = first["scan"]["channel"]
        for c in dict.fromkeys([sc, "z"]):
            row(f"scan {c}: max |MA| [um]", lambda m, c=c: f"{m['scan']['ma_max'][c] * 1e6:.4f}")
            row(f"scan {c}: max MSD [um]", lambda m, c=c: f"{m['scan']['msd_max'][c] * 1e6:.4f}")
    row("peak phase current [A]", lambda m: f"{m['peak_current_a']:.2f}")
    row("peak phase voltage [V]", lambda m: f"{m['peak_voltage_v']:.2f}")
    row("saturated phases", lambda m: str(len(m["saturation_events"])))
    row("peak flexible deflection at sensors [um]", lambda m: f"{m['peak_flexible_deflection_at_sensors_m'] * 1e6:.3f}")
    row("sensors out of range", lambda m: str(len(m["sensor_out_of_range"])))
    row("real-time factor (after the first step)", lambda m: f"{m['real_time_factor']:.1f}")
    row("first step, kernels loaded/compiled [s]", lambda m: f"{m['first_step_s']:.2f}")
    return "\n".join(lines)
