"""Run a scenario on the closed-loop Diagram and return a log whose signals are read by name.

    log = run(design, hardware, Scenario("hold", 0.05), blocks)
    log["forces"]["array_1.force_z"], log["measurements"]["z1"], log["currents"]["array_2.phase_B.current"]

A diverging run stops early and names the channel: every `CHECK_PERIOD` (50 controller periods; every
LTI_CHECK_PERIOD for a stable all-linear loop, which cannot blow up in between) the plant state is
checked for blow-up (the modal coordinates' norm beyond 1 m, or not finite) and each channel in its own
units against DIVERGENCE_LIMITS, and after the run every logged row is checked against the same limits
(naming the first sample beyond them); nothing is written for such a run. (No per-step monitor: it
would be a second Python callback per period.)
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.systems.analysis import Simulator

from .diagram import Scenario, build_closed_loop
from .errors import ModelError, SimulationError

# |true tracking error| beyond which a loop counts as unstable: translations (m), rotations (rad), and the
# flexible deflection at any sensor (m)
DIVERGENCE_LIMITS = {"translation": 5e-3, "rotation": 5e-3, "deflection": 1e-3}
BLOW_UP = 1.0  # modal coordinates of this norm (or not finite) end the run at once
CHECK_PERIOD = 5e-3  # s between the per-channel checks during a run (every logged row is checked after it)
LTI_CHECK_PERIOD = 0.1  # s between them for a stable linear loop, which cannot blow up in between
HASH_SHOWN = 10  # hex digits of a sha256 shown in messages


@dataclass(frozen=True)
class NamedSignals:
    """Columns of a logged signal group, by name: `group["z1"]` (T,), `group[["z1", "z2"]]` (T, 2)."""

    names: tuple
    data: np.ndarray  # (T, len(names))

    def __getitem__(self, key):
        if isinstance(key, str):
            return self.data[:, self.index(key)]
        return self.data[:, [self.index(k) for k in key]]

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no signal '{name}'; signals here: {list(self.names)}") from None


@dataclass
class SimulationLog:
    """A run: time base, and named signal groups (signals[group][name]). Groups: sensor_readings (S,
    filtered, noise-free, m), measurements (S, what the controller read), reference and feedforward
    (n_c, controller reference and efforts), modal_coordinates (eta and rates), array_motion (6A),
    forces (the actuators' wrench, 6A: N, N m) and, with the nonlinear actuators, currents (A), voltages (V), saturated (flags)."""

    design: str  # design file
    scenario: str
    channels: tuple
    t: np.ndarray
    signals: dict  # group -> NamedSignals
    wall_time: float
    info: dict = field(default_factory=dict)

    def __getitem__(self, group: str) -> NamedSignals:
        return self.signals[group]

    @property
    def real_time_factor(self):
        """Simulated / wall time after the first step (which loads or compiles the kernels: first_step_s)."""
        simulated = self.info.get("simulated_s", self.t[-1] - self.t[0])
        return simulated / self.wall_time if self.wall_time > 0 else np.inf

    @property
    def n_c(self):
        return len(self.channels)

    @property
    def reference(self):
        """(T, n_c) the setpoint (m, rad) at the logged samples; the controller compared it, sensor-filtered,
        with the readings."""
        return self.info["profile"].position[::self.info.get("log_every", 1)][:len(self.t)]

    @property
    def controller_reference(self):
        return self.signals["reference"].data

    @property
    def feedforward(self):
        return self.signals["feedforward"].data

    @property
    def modal(self):
        """(T, 2 n_eta) modal coordinates and rates (true, noise-free)."""
        return self.signals["modal_coordinates"].data

    @property
    def position(self):
        """(T, n_c) true controlled coordinates (rigid CoM motion, q1)."""
        return self.signals["modal_coordinates"][list(self.channels)]

    @property
    def forces(self):
        """(T, 6A) the actuators' wrench on the stage (instruments.wrench_names: N, N m)."""
        return self.signals["forces"].data

    @property
    def tracking_error(self):
        """True tracking error r - (controlled coordinate), m / rad / modal units."""
        return self.reference - self.position

    @property
    def measured_readings(self):
        """(T, S) the readings the controller used (noise, quantization and range included)."""
        return self.signals["measurements"].data

    @property
    def measured_error(self):
        """The error the controller acted on (noise and quantization included)."""
        return self.controller_reference - self.measured_readings @ self.info["blocks"].T_y.T


def _unpack(raw, info, duration):
    """(rows per logger, times): one row per logged sample k (k % log_every == 0, k dt <= duration).
    A logger in info["log_map"] (M, N, R, spacing) logs R rows per entry, `spacing` periods apart (the
    first entry's last row is the initial sample), each row r a state whose named signals are
    M r + N tracks at its sample; the others log one row per period."""
    dt, every = info["blocks"].dt, info["log_every"]
    maps = info.get("log_map", {})
    for logger, data in raw.items():
        M, N, R, spacing = maps.get(logger, (None, None, 1, 1))
        width = data.shape[1] // R
        rows = np.vstack([data[:1, -width:], data[1:].reshape(-1, width)])
        k = np.arange(len(rows)) * spacing
        keep = (k % every == 0) & (k * dt <= duration + 1e-9 * dt)
        rows, k = rows[keep], k[keep]
        if M is not None:
            rows = rows @ M.T + info["tracks"][np.minimum(k, len(info["tracks"]) - 1)] @ N.T
        raw[logger] = rows
    return raw, k * dt


def _groups(raw, info):
    """Named signal groups from the raw logs (info["log_layout"]: per logger, its groups and their names)."""
    out = {}
    for logger, layout in info["log_layout"].items():
        i = 0
        for group, names in layout:
            out[group] = NamedSignals(tuple(names), raw[logger][:, i:i + len(names)])
            i += len(names)
    return out


def _initialize(context, info, scenario):
    """Start at the closed-loop equilibrium of the initial setpoint (levitating, statically deformed),
    plus the scenario's optional plant-state offset."""
    blocks, profile = info["blocks"], info["profile"]
    x_p, x_a, x_c = blocks.equilibrium(profile.position[0], info["feedforward"][0])
    if scenario.initial_offset:
        off = np.asarray(scenario.initial_offset, float)
        x_p = x_p.copy()
        x_p[:len(off)] += off
    plant_context = info["plant"].GetMyMutableContextFromRoot(context)
    if info["closed_loop"]:  # the fast path: one system, its state groups
        for group, value in enumerate(info["initial_state"](x_p, x_a, x_c)):
            plant_context.SetDiscreteState(group, value)
        return
    plant_context.SetDiscreteState(x_p)
    i = 0
    for c in info["controllers"]:  # one fused LinearSystem, or one per channel (states in channel order)
        ctx = c.GetMyMutableContextFromRoot(context)
        n = ctx.get_discrete_state_vector().size()
        ctx.SetDiscreteState(x_c[i:i + n])
        i += n
    cp = blocks.plant.plant
    motion = cp.C_arrays @ x_p
    for hold in info["motion_holds"]:
        hold.GetMyMutableContextFromRoot(context).SetDiscreteState(motion)
    acts = info["actuators"]
    if scenario.actuators == "linear":
        acts["actuators"].GetMyMutableContextFromRoot(context).SetDiscreteState(x_a)
        return
    forces = blocks.actuator_bank()[2] @ x_a  # D = 0 with one sample of delay
    acts["pa12"].set_steady_state(acts["pa12"].GetMyMutableContextFromRoot(context), forces, motion)


def _divergence(eta, setpoint, blocks):
    """The first row beyond DIVERGENCE_LIMITS among modal-coordinate rows eta (T, n_eta) against the
    setpoint rows (T, n_c; the rigid channels among the first six, zero for any not controlled): (row,
    channel, value, limit, unit), the channel the first of the translations, rotations, then the largest
    flexible deflection at a sensor; None if every row is inside (a non-finite value is outside)."""
    cp = blocks.plant.plant
    lim = DIVERGENCE_LIMITS
    limits = np.repeat([lim["translation"], lim["rotation"]], 3)
    reference = np.zeros((len(eta), 6))
    reference[:, :min(6, setpoint.shape[1])] = setpoint[:, :6]
    err = np.abs(eta[:, :6] - reference)
    deflection = np.abs(eta[:, 6:] @ cp.S_eta[:, 6:].T)
    rigid_out, flexible_out = ~(err <= limits), ~(deflection <= lim["deflection"])
    rows = np.flatnonzero(rigid_out.any(axis=1) | flexible_out.any(axis=1))
    if not len(rows):
        return None
    i = int(rows[0])
    if rigid_out[i].any():
        k = int(np.argmax(rigid_out[i]))
        return i, cp.coordinates[k], err[i, k], limits[k], "m" if k < 3 else "rad"
    j = int(np.argmax(np.nan_to_num(deflection[i], nan=np.inf)))
    return i, f"flexible deflection at sensor {cp.sensor_names[j]}", deflection[i, j], lim["deflection"], "m"


def _unstable(scenario, design, t, bad):
    _, name, value, limit, unit = bad
    return SimulationError(f"{scenario.name} on {design.name}: unstable at t = {t:.4f} s: '{name}' is {value:.3g} "
                           f"{unit} from its setpoint (limit {limit:g} {unit}); no results written")


def envelope(design, hardware, t, motion):
    """(collisions, travel) of array motions (T, 6A) (the array_motion signal names' order): the first
    instant each array's magnet-to-winding gap reaches zero, and each array's largest thrust-axis
    excursion beyond the travel over which every coil leg stays under it (magnetics.Motor.travel)."""
    from .instruments import array_names, motion_indices
    from .magnetics import build_motor

    motor = build_motor(design, hardware)
    pos, vert = motion_indices(design)
    gaps = motor.nominal_gap + motion[:, vert]
    collisions, travel = [], []
    for a, name in enumerate(array_names(design)):
        hit = np.flatnonzero(gaps[:, a] <= 0.0)
        if len(hit):
            collisions.append({"array": name, "t_s": float(t[hit[0]]), "gap_m": float(gaps[hit[0], a])})
        excess = np.abs(motion[:, pos[a]]).max() - motor.travel / 2
        if excess > 0:
            travel.append({"array": name, "beyond_m": float(excess), "travel_m": float(motor.travel),
                           "t_s": float(t[np.argmax(np.abs(motion[:, pos[a]]))])})
    return collisions, travel


def check_setpoint(design, hardware, profile, name):
    """Before any simulation: a setpoint that drives a magnet array into the stator is bad input
    (ModelError naming the array, the time and the smallest gap); one leaving the motors' travel is
    returned as warnings. Rigid-body kinematics of the array centres about the stage origin (small
    angles: d = r + theta x p); the simulated motion is checked exactly after the run."""
    from .instruments import array_points

    if profile is None:
        return []
    r = np.zeros((len(profile.position), 6))
    n = min(6, profile.position.shape[1])
    r[:, :n] = profile.position[:, :n]
    p = array_points(design)
    disp = r[:, None, :3] + np.cross(r[:, None, 3:], p[None])  # (T, A, 3)
    motion = np.concatenate([disp.reshape(len(r), -1), np.zeros_like(disp.reshape(len(r), -1))], axis=1)
    collisions, travel = envelope(design, hardware, profile.times, motion)
    if collisions:
        from .instruments import motion_indices
        from .magnetics import build_motor

        gap0 = build_motor(design, hardware).nominal_gap
        gaps = gap0 + motion[:, motion_indices(design)[1]]
        k, a = np.unravel_index(np.argmin(gaps), gaps.shape)
        raise ModelError(f"<scenario {name}>", "moves", f"{design.arrays[a].name} gap {gaps[k, a] * 1e3:.2f} mm at "
                         f"t = {profile.times[k]:.4f} s", f"the setpoint drives {design.arrays[a].name} into the "
                         f"stator (nominal gap {gap0 * 1e3:g} mm): keep z and tilt moves inside the gap")
    return travel


def _stable_lti(info, blocks):
    """Whether the loop is linear time-invariant (the all-linear option) with all closed-loop
    eigenvalues inside the unit circle."""
    return info["linear"] and np.abs(np.linalg.eigvals(blocks.closed_loop_matrix())).max() < 1.0


def run(design, hardware, scenario: Scenario, blocks, progress=None) -> SimulationLog:
    """Simulate the tuned `blocks` (control.loops.LoopBlocks); returns a SimulationLog (signals sampled
    every controller period)."""
    check_setpoint(design, hardware, scenario.profile, scenario.name)  # refuses collisions before the run
    diagram, logs, info = build_closed_loop(design, hardware, scenario, blocks)
    sim = Simulator(diagram)
    context = sim.get_mutable_context()
    _initialize(context, info, scenario)
    plant_state = info["plant"].GetMyContextFromRoot(context).get_discrete_state(0)  # starts with x_p
    ne = blocks.plant.plant.n_eta
    period = LTI_CHECK_PERIOD if _stable_lti(info, blocks) else CHECK_PERIOD
    sim.Initialize()
    profile = info["profile"]
    t_first = time.perf_counter()
    sim.AdvanceTo(blocks.dt)  # the first step loads (or compiles) the numba kernels: timed apart
    first_step = time.perf_counter() - t_first
    t0 = time.perf_counter()
    t = blocks.dt
    step = info.get("periods_per_update", 1)  # the fast path's state moves this many periods at a time
    end = -(-int(round(scenario.duration / blocks.dt)) // step) * step * blocks.dt
    while t < end - 1e-12:  # no per-step monitor: it would be a second Python callback
        t = min(t + period, end)
        sim.AdvanceTo(t)
        k = min(-(-int(round(t / blocks.dt)) // step) * step, len(profile.position) - 1)  # the state's sample
        eta = plant_state.value()[:ne]
        bad = _divergence(eta[None], profile.position[k:k + 1], blocks)
        norm = float(np.linalg.norm(eta))
        if bad is None and not norm < BLOW_UP:  # also for NaN
            bad = (0, "modal coordinates (norm)", norm, BLOW_UP, "(m, rad or modal)")
        if bad is not None:
            raise _unstable(scenario, design, t, bad)
        if progress:
            progress(t, scenario.duration)
    wall = time.perf_counter() - t0
    raw = {name: sink.FindLog(sim.get_context()).data().T.copy() for name, sink in logs.items()}
    for name, arr in raw.items():
        if not np.all(np.isfinite(arr)):
            raise SimulationError(f"{scenario.name} on {design.name}: non-finite values in '{name}'")
    raw, times = _unpack(raw, info, scenario.duration)
    groups = _groups(raw, info)
    k = np.minimum(np.rint(times / blocks.dt).astype(int), len(profile.position) - 1)
    bad = _divergence(groups["modal_coordinates"].data[:, :ne], profile.position[k], blocks)
    if bad is not None:  # between the checks during the run
        raise _unstable(scenario, design, times[bad[0]], bad)
    collisions, travel = envelope(design, hardware, times, groups["array_motion"].data)
    if collisions:
        c = collisions[0]
        raise SimulationError(f"{scenario.name} on {design.name}: {c['array']} touched the stator at t = "
                              f"{c['t_s']:.4f} s (gap {c['gap_m'] * 1e3:.3f} mm); no results written")
    return SimulationLog(design.path, scenario.name, blocks.channels, times, groups, wall,
                         {"profile": profile, "blocks": blocks, "sensors": info["sensors"], "diagram": diagram,
                          "log_every": info["log_every"],
                          "first_step_s": first_step, "simulated_s": end - blocks.dt,
                          "outside_travel": travel})


# ----------------------------------------------------------------------------------------------
# servo metrics
# ----------------------------------------------------------------------------------------------
def moving_stats(e, n):
    """Moving average and moving standard deviation of e (T, k) over windows of n samples (centred,
    'valid' part): the lithography MA / MSD metrics (e.g. Butler 2011, Fig. 4)."""
    c1 = np.cumsum(np.vstack([np.zeros((1, e.shape[1])), e]), axis=0)
    c2 = np.cumsum(np.vstack([np.zeros((1, e.shape[1])), e * e]), axis=0)
    ma = (c1[n:] - c1[:-n]) / n
    var = np.maximum((c2[n:] - c2[:-n]) / n - ma * ma, 0.0)
    return ma, np.sqrt(var)


def settling_time(t, e, t_from, t_to, factor, quiet):
    """Settling of one move: (settling time after t_from (s), band, noise floor); nan if not settled.

    Over the window [t_from, t_to) (the move's end to the next move or the end of the run) a straight
    line is fitted to the error over its last `quiet` seconds: the final value is the line's mean, the
    noise floor the RMS of the residual, the band `factor` times the floor. The channel has settled from
    the first instant after which |e - final| stays inside the band for the rest of the window; it has not
    (nan) if it still drifts (the line moves by more than the band over the quiet time) or leaves the band
    during the quiet tail."""
    window = (t >= t_from) & (t < t_to)
    tw, ew = t[window], e[window]
    tail = tw >= tw[-1] - quiet
    slope, offset = np.polyfit(tw[tail] - tw[-1], ew[tail], 1)
    final = float(np.mean(ew[tail]))
    floor = float(np.sqrt(np.mean((ew[tail] - (offset + slope * (tw[tail] - tw[-1]))) ** 2)))
    band = factor * floor
    outside = np.flatnonzero(np.abs(ew - final) > band)
    if abs(slope) * quiet > band or (len(outside) and tw[outside[-1]] >= tw[-1] - quiet):
        return float("nan"), band, floor
    return (0.0 if len(outside) == 0 else float(tw[outside[-1] + 1] - t_from)), band, floor


def move_windows(settings, profile, channels):
    """[(channel, start, end of motion, end of window)] of the scenario's moves (s)."""
    ends = []
    for m in settings.moves:
        k = channels.index(m.channel)
        moving = np.flatnonzero(np.abs(np.gradient(profile.position[:, k], profile.dt)) > 1e-12)
        ends.append((m.channel, m.start, float(profile.times[moving[-1]]) if len(moving) else m.start))
    starts = sorted([m.start for m in settings.moves] + ([settings.scan.start] if settings.scan else []))
    out = []
    for channel, start, end in ends:
        later = [s for s in starts if s > start]
        out.append((channel, start, end, min(later) if later else settings.duration))
    return out


def servo_metrics(log, settings):
    """Tracking, settling, MA/MSD, actuator and flexible-mode figures of a run (dict, SI units)."""
    t, e, ch = log.t, log.tracking_error, log.channels
    blocks = log.info["blocks"]
    profile = log.info["profile"]
    out = {"design": log.design, "scenario": log.scenario, "real_time_factor": log.real_time_factor,
           "first_step_s": log.info.get("first_step_s"), "outside_travel": log.info.get("outside_travel", []),
           "channels": {}}
    for k, name in enumerate(ch):
        out["channels"][name] = {"peak_error": float(np.abs(e[:, k]).max()),
                                 "rms_error": float(np.sqrt(np.mean(e[:, k] ** 2))),
                                 "rms_measured_error": float(np.sqrt(np.mean(log.measured_error[:, k] ** 2)))}
    out["moves"] = []
    for channel, start, end, stop in move_windows(settings, profile, ch):
        st, band, floor = settling_time(t, e[:, ch.index(channel)], end, stop, settings.settling_factor,
                                        settings.quiet_time)
        out["moves"].append({"channel": channel, "start_s": start, "motion_end_s": end, "window_end_s": stop,
                             "settling_time_s": st, "band": band, "noise_floor": floor})
    if settings.scan is not None:
        lab = profile.labels
        n = max(2, int(round(lab["exposure_time"] / (t[1] - t[0]))))
        window = (t >= lab["constant_start"]) & (t <= lab["constant_end"])
        ma, msd = moving_stats(e[window], n)
        out["scan"] = {"channel": ch[lab["scan_channel"]], "window_s": [lab["constant_start"], lab["constant_end"]],
                       "exposure_time_s": lab["exposure_time"],
                       "ma_max": {c: float(np.abs(ma[:, k]).max()) for k, c in enumerate(ch)},
                       "msd_max": {c: float(msd[:, k].max()) for k, c in enumerate(ch)}}
    wrench = log.signals["forces"]
    force_cols = [n for n in wrench.names if ".force_" in n]
    out["peak_force_n"] = float(np.abs(wrench[force_cols]).max())
    out["peak_torque_nm"] = float(np.abs(wrench[[n for n in wrench.names if ".torque_" in n]]).max())
    if "currents" in log.signals:
        cur, volt = log.signals["currents"], log.signals["voltages"]
        sat = log.signals["saturated"]
        out["peak_current_a"] = float(np.abs(cur.data).max())
        out["peak_voltage_v"] = float(np.abs(volt.data).max())
        flags = sat.data > 0.5
        out["saturation_events"] = [
            {"phase": name.removesuffix(".saturated"), "first_s": float(t[np.argmax(flags[:, p])]),
             "periods": int(flags[:, p].sum())} for p, name in enumerate(sat.names) if flags[:, p].any()]
    ne = blocks.plant.plant.n_eta
    q = log.modal[:, 6:ne]
    S = blocks.plant.plant.S_eta[:, 6:]
    out["peak_flexible_deflection_at_sensors_m"] = float(np.abs(q @ S.T).max())
    nc_flex = blocks.n_c - 6
    if nc_flex:
        out["peak_controlled_mode_deflection_m"] = float(np.abs(q[:, :nc_flex] @ S[:, :nc_flex].T).max())
    out["peak_uncontrolled_mode_deflection_m"] = float(np.abs(q[:, nc_flex:] @ S[:, nc_flex:].T).max())
    sensors = log.info["sensors"]
    bad = sensors.out_of_range(log.signals["sensor_readings"].data)
    out["sensor_out_of_range"] = [{"sensor": name, "first_s": float(t[np.argmax(bad[:, i])])}
                                  for i, name in enumerate(sensors.names) if bad[:, i].any()]
    return out


def save_run(log, metrics, out_dir, tag):
    """Write OUT/TAG.npz (every signal group with its names, modal coordinates for playback, the design
    file's sha256), TAG.csv (time, reference and true error per channel, the force channels; named
    columns) and TAG_metrics.json, atomically; returns the paths."""
    from .io import write_npz, write_text
    from .present import json_text

    out = Path(out_dir)
    npz = out / f"{tag}.npz"
    data = {}
    for group, sig in log.signals.items():
        data[f"signal_{group}"] = sig.data
        data[f"names_{group}"] = np.array(sig.names)
    data.update(t=log.t, q=log.modal[:, :log.info["blocks"].plant.plant.n_eta], channels=np.array(log.channels),
                design=np.array(str(Path(log.design).resolve())), design_sha256=np.array(file_hash(log.design)),
                scenario=np.array(log.scenario), metrics=np.array(json_text(metrics)))
    write_npz(npz, compressed=True, **data)
    forces = log.signals["forces"]
    header = (["t_s"] + [f"ref_{c}" for c in log.channels] + [f"error_{c}" for c in log.channels]
              + [f"{f}_{'Nm' if '.torque_' in f else 'N'}" for f in forces.names])
    table = np.column_stack([log.t, log.reference, log.tracking_error, forces.data])
    lines = [",".join(header)] + [",".join(f"{v:.9g}" for v in row) for row in table]
    write_text(out / f"{tag}.csv", "\n".join(lines) + "\n")
    write_text(out / f"{tag}_metrics.json", json_text(metrics))
    return npz, out / f"{tag}.csv", out / f"{tag}_metrics.json"


def file_hash(path) -> str:
    """sha256 of a file's bytes ("" if it cannot be read)."""
    import hashlib

    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return ""


def load_log(path):
    """(design path, t, q) of a saved run (save_run), for playback; refused if the design file changed
    since the run (its sha256 is stored in the log) or the file is not a complete log."""
    try:
        with np.load(path, allow_pickle=False) as z:
            design, t, q, digest = str(z["design"]), z["t"], z["q"], str(z["design_sha256"])
    except Exception as exc:  # noqa: BLE001 - any unreadable file (truncated zip, wrong content) is bad input
        raise ModelError(path, "<file>", str(path),
                         f"not a stage-sim simulation log (.npz from save_run): {type(exc).__name__}: {exc}") from None
    if t.ndim != 1 or q.ndim != 2 or len(t) != len(q) or not np.all(np.isfinite(q)):
        raise ModelError(path, "q", f"shape {q.shape}, t {t.shape}", "a log's modal coordinates (T, n) with T times")
    now = file_hash(design)
    if now != digest:
        raise ModelError(path, "design_sha256", digest[:HASH_SHOWN], f"the design file {design} "
                         + ("is gone" if not now else f"changed since the run (now {now[:HASH_SHOWN]}): re-run the scenario"))
    return design, t, q


def plot_data(log, name):
    """The arrays viz.figures.plot_run needs from a log."""
    blocks = log.info["blocks"]
    q = log.modal[:, 6:blocks.plant.plant.n_eta]
    cur = log.signals.get("currents")
    return {"name": name, "t": log.t, "reference": log.reference, "error": log.tracking_error,
            "channels": log.channels, "currents": None if cur is None else cur.data,
            "deflection": q @ blocks.plant.plant.S_eta[:, 6:].T}


def scenario_from_settings(settings, blocks, structure="blocks", disturbance=None, log_every=1) -> Scenario:
    """The Scenario of a settings file (scenarios/*.toml) for tuned blocks."""
    from .setpoints import profile_from_settings

    profile = profile_from_settings(settings, blocks.channels, blocks.dt)
    return Scenario(settings.name, settings.duration, profile, settings.actuators, settings.noise,
                    settings.quantization, settings.seed, structure=structure, disturbance=disturbance,
                    log_every=log_every)


def run_scenario(settings, evaluations, hardware, out_dir, progress=None, structure="blocks", log_every=1):
    """Run a scenario settings file on each evaluated design (pipeline.Evaluation, distinct names); save
    npz/CSV/metrics per design and one PNG; returns {name: metrics}."""
    from .viz.figures import plot_run

    names = [ev.design.name for ev in evaluations]
    if len(set(names)) != len(names):
        raise ModelError(evaluations[0].design.path, "name", names, "designs run together need distinct names "
                         "(their output files are named by them)")
    from .io import output_set

    results, curves = {}, []
    with output_set(out_dir) as tmp:  # every file of the run appears together, or none
        for ev in evaluations:
            design, blocks = ev.design, ev.blocks
            scenario = scenario_from_settings(settings, blocks, structure, log_every=log_every)
            if progress:
                progress(f"[{settings.name}] {design.name}: simulating {settings.duration:.3f} s at "
                         f"{1 / blocks.dt:.0f} Hz ({settings.actuators} actuators) ...")
            log = run(design, hardware, scenario, blocks)
            metrics = servo_metrics(log, settings)
            save_run(log, metrics, tmp, f"{settings.name}_{design.name}")
            results[design.name] = metrics
            curves.append(plot_data(log, design.name))
        plot_run(Path(tmp) / f"{settings.name}.png", curves, f"{settings.name}: " + " vs ".join(results))
    return results
