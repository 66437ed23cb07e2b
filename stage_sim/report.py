"""The main job (`make demo` = `stage-sim report`): Table 2 of the co-design's saved result, mode shapes,
loop gains, the Diagram's picture (paper Fig. 3), step and scan scenarios for both designs, and a
markdown report with the figures in OUT/."""
from __future__ import annotations

import time
from pathlib import Path

from .config import load_design, load_hardware, load_scenario
from .io import write_text
from .paths import model_path, scenario_path
from .pipeline import evaluate
from .present import metrics_table, write_table2

DESIGNS = ("baseline", "proposed")
SCENARIOS = ("step_move", "scan_move")


def diagram_picture(out: Path, design, hardware, blocks) -> Path:
    """OUT/diagram.svg: Graphviz picture of the default (structured) closed-loop Diagram."""
    from .diagram import Scenario, build_closed_loop, diagram_svg

    diagram, _, _ = build_closed_loop(design, hardware, Scenario("diagram", 0.001), blocks)
    path = out / "diagram.svg"
    write_text(path, diagram_svg(diagram))
    return path


def run_report(out_dir="out", hardware_path=None, redo_codesign=False, progress=print) -> Path:
    """The main job; redo_codesign re-optimizes both geometries first (and rewrites the model files)."""
    from .control.loops import loop_gains
    from .simulate import run_scenario
    from .viz.figures import plot_loop_gains, plot_mode_shapes

    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    hardware_path = hardware_path or model_path("hardware.toml")
    models = {n: model_path(f"stage_{n}.toml") for n in DESIGNS}
    scenarios = {n: load_scenario(scenario_path(f"{n}.toml")) for n in SCENARIOS}  # validated before any work
    if redo_codesign:
        from .design.codesign import run_codesign

        run_codesign(str(models["baseline"]), str(models["proposed"]), hardware_path, str(out), progress=progress)
    hardware = load_hardware(hardware_path)
    progress("[report] Table 2 of the committed co-design result (models/stage_*.toml; "
             "`stage-sim codesign` re-optimizes) ...")
    evals = {n: evaluate(load_design(p), hardware, sampling_only=True, progress=progress) for n, p in models.items()}
    table2 = write_table2(out, {n: ev.row for n, ev in evals.items()})
    lines = ["# stage-sim report", "",
             "Baseline (no flexible mode controlled, every mode above 250 Hz) vs proposed (first mode "
             "below 50 Hz and actively controlled, the others above 600 Hz), both optimized by "
             "`stage-sim codesign` within the same five-parameter family.", "",
             table2.strip(), ""]
    curves, loop_lines = [], []
    for name, ev in evals.items():
        plot_mode_shapes(out / f"{name}_modes.png", ev.model, ev.design)
        omega, L, _, _ = loop_gains(ev.blocks)
        curves.append((name, omega, L, ev.table["channels"]))
        loop_lines.append(f"| {name} | " + "; ".join(f"{r['channel']} {r['bandwidth_hz']:.0f} Hz (Ms {r['ms']:.2f})"
                                                       for r in ev.table["channels"])
                          + f" | {ev.table['mimo']['mimo_ms']:.2f} |")
        progress(f"[report] {name}: modes and loops done")
    plot_loop_gains(out / "loops.png", curves, channels=("y", "z"))
    svg = diagram_picture(out, evals["proposed"].design, hardware, evals["proposed"].blocks)
    lines += ["## Mode shapes", "", "![baseline modes](baseline_modes.png)", "", "![proposed modes](proposed_modes.png)",
              "", "## Loop gains (paper Fig. 5 style)", "", "![loop gains](loops.png)", "",
              "| design | channel bandwidths (SISO Ms) | MIMO sensitivity peak |", "|---|---|---|", *loop_lines, "",
              "## The closed-loop Diagram (paper Fig. 3)", "",
              "Named Drake systems: setpoints, modal plant, sensors, T_y, error, one controller per channel "
              "(C_x ... C_q1), feedforward sum, T_u, commutation, PA12 amplifiers, motion hold, Halbach "
              "actuators.", "", f"![diagram]({svg.name})", ""]
    for name, settings in scenarios.items():
        results = run_scenario(settings, list(evals.values()), hardware, out, progress=progress)
        lines += [f"## Scenario `{name}`", "", f"![{name}]({name}.png)", "", "```",
                  metrics_table(results), "```", ""]
    lines += ["Logs: `out/*_baseline.npz`, `out/*_proposed.npz` (play them with `stage-sim playback LOG`), "
              "CSV time series and `*_metrics.json` beside them.", "",
              f"Generated in {time.perf_counter() - t0:.0f} s."]
    write_text(out / "report.md", "\n".join(lines) + "\n")
    progress(f"[report] wrote {out / 'report.md'}")
    return out / "report.md"
