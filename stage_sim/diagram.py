"""The closed-loop Drake Diagram of the stage (public API: build_closed_loop), the paper's Fig. 3.

By default (`structure="blocks"`) the Diagram is made of named systems a user can find and probe:

    setpoints --reference/feedforward/noise--+
                                             v
    modal_plant --sensor_readings--> sensors --measurements--> T_y --> error --> C_x ... C_q1 -->
        ^                                                  (r - T_y y)       (one per channel)
        |                                                                                  |
        +-- halbach <-- motion_hold <-- array_motion        feedforward_sum <-- efforts <--+
              ^                                                   |
              +-- pa12 <-- commutation <-- force_command <-- T_u <-+

Every linear block is a Drake C++ primitive built from control.loops.LoopBlocks, the matrices the loop
analysis uses. `structure="fused"` is the fast path: the whole loop as one system with one logger
(nonlinear actuators: one Python block, systems.actuators.NonlinearLoop, FAST_BATCH periods per update;
linear: a C++ ZeroOrderHold and a stateless SparseMatrixGain driven by one held track); both structures
give the same signals to round-off (tests/test_diagram.py).
`actuators="linear"` replaces the actuator systems (and the quantizing read-out) by C++ linear models.
Ports are named: `diagram.GetSubsystemByName("pa12").GetOutputPort("currents")`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import Adder, Demultiplexer, LogVectorOutput, Multiplexer, ZeroOrderHold

from .config import GRAVITY
from .errors import ModelError
from .sensors import sensor_model
from .setpoints import Profile
from .systems import loop as blocks_lib

ACTUATOR_MODES = ("nonlinear", "linear")
FAST_BATCH = 25  # controller periods per Python callback on the nonlinear fast path (~5 us of call overhead each)
STRUCTURES = ("blocks", "fused")


@dataclass(frozen=True)
class Scenario:
    """What to simulate: duration, setpoints, which physical effects are on, and how the Diagram is built.

    `disturbance` (optional): a function t -> (F,) extra force-channel forces (N) acting on the stage
    (e.g. a cable-slab force), sampled once per controller period before the run."""

    name: str = "hold"
    duration: float = 0.02  # s
    profile: Profile | None = None  # references per channel; None holds the levitation set point
    actuators: str = "nonlinear"  # "nonlinear" (commutation, PA12, Halbach) or "linear" (C++ primitives)
    noise: bool = True
    quantization: bool = True  # sensor resolution and measuring range (nonlinear actuators only)
    seed: int = 0
    initial_offset: tuple = field(default=())  # optional initial plant state offset (tests)
    structure: str = "blocks"  # "blocks" (the paper's Fig. 3, named systems) or "fused" (fast path)
    disturbance: object = None  # t (s) -> (F,) force-channel disturbance (N)
    log_every: int = 1  # log every this many controller periods (decimated logging; 1 = every period)


def feedforward_advance(blocks):
    """Samples by which the acceleration feedforward is advanced: the actuator pipeline's low-frequency
    group delay (computation delay, current loop, period averaging) plus half a sample of force hold."""
    A, B, C, D = blocks.actuator
    w = 2 * np.pi * 1.0
    z = np.exp(1j * w * blocks.dt)
    h = (C @ np.linalg.solve(z * np.eye(A.shape[0]) - A, B) + D)[0, 0]
    return int(round(-np.angle(h) / (w * blocks.dt) + 0.5))


def feedforward(blocks, profile):
    """(T, n_c) channel efforts: M_rr (a_ref + g e_z) on the rigid channels (paper Fig. 3 plant), the
    acceleration taken feedforward_advance samples ahead so that the force arrives with the setpoint."""
    M = blocks.plant.plant.rigid_mass
    n = feedforward_advance(blocks)
    acc = np.array(profile.acceleration[:, :6], float)
    acc = np.vstack([acc[n:], np.repeat(acc[-1:], n, axis=0)]) if n else acc
    acc[:, 2] += GRAVITY
    ff = np.zeros_like(profile.position)
    ff[:, :6] = acc @ M.T
    return ff


def measured_reference(blocks, profile):
    """(T, n_c) controller reference: what the decoupled sensors would read if the stage followed the
    setpoint exactly, T_y H_s(S_c r), with H_s the sensors' first-order bandwidths of the plant (sampled
    exactly). The loop then drives the true motion, not the lagging reading, onto the setpoint (a
    10 kHz sensor lags a 0.1 m/s scan by 1.6 um). The filters are sampled exactly for an input
    interpolated linearly between the setpoint samples (first-order hold)."""
    cp = blocks.plant.plant
    idx = np.arange(blocks.n_c)
    y = profile.position @ cp.S_eta[:, idx].T  # (T, 7) ideal readings
    ne = cp.n_eta
    wb = -np.diag(cp.A[2 * ne:, 2 * ne:])  # sensor bandwidths (rad/s)
    a = np.exp(-wb * blocks.dt)
    b1 = 1 - (1 - a) / (wb * blocks.dt)
    b0 = 1 - a - b1
    out = np.empty_like(y)
    out[0] = y[0]
    for k in range(len(y) - 1):  # exact for w/(s + w) with a piecewise-linear input
        out[k + 1] = a * out[k] + b0 * y[k] + b1 * y[k + 1]
    return out @ blocks.T_y.T


def hold_profile(blocks, duration):
    T = int(round(duration / blocks.dt)) + 1
    z = np.zeros((T, blocks.n_c))
    return Profile(blocks.dt, z, z.copy())


def _check(design, hardware, scenario):
    if scenario.actuators not in ACTUATOR_MODES:
        raise ModelError("<scenario>", "actuators", scenario.actuators, f"one of {ACTUATOR_MODES}")
    if scenario.structure not in STRUCTURES:
        raise ModelError("<scenario>", "structure", scenario.structure, f"one of {STRUCTURES}")
    if not (isinstance(scenario.log_every, int) and 1 <= scenario.log_every <= 10000):
        raise ModelError("<scenario>", "log_every", scenario.log_every, "an integer number of periods, 1 to 10000")
    if scenario.actuators == "nonlinear" and hardware.sampling.delay_samples != 1:
        raise ModelError(hardware.path, "sampling.delay_samples", hardware.sampling.delay_samples,
                         "the nonlinear actuator chain holds one sample of computation delay: use 1, or "
                         "actuators = 'linear' for the paper's sampling-only analysis (0)")


def build_closed_loop(design, hardware, scenario: Scenario, blocks):
    """(diagram, logs, info): the closed loop of tuned `blocks` (control.loops.LoopBlocks) for a scenario.

    logs maps logger names to VectorLogSinks. Loggers run at the period of the system they log (a
    logger at a multiple of the controller period would meet the updates at times that differ by
    round-off and log some samples one period late); `scenario.log_every` decimates: the nonlinear fast
    path stores only every log_every-th row, the other paths are decimated after the run
    (simulate.run).
    info["log_layout"] names, per logger, its signal groups and their column names in order (groups:
    sensor_readings, array_motion, modal_coordinates, measurements, reference, feedforward, forces (the
    actuators' wrench) and, with nonlinear actuators, currents, voltages, saturated). info also carries the
    blocks, the profile, the setpoint tracks ("reference", "feedforward": (T, n_c)) and the systems
    whose contexts a caller sets (initial states).
    Structures: "blocks" (Fig. 3, named systems; loggers plant, controller_input, actuator); "fused" (the
    whole loop as one system with one logger "loop" of its state: with nonlinear actuators one Python
    block, systems.actuators.NonlinearLoop; linear, C++ primitives, systems.loop.closed_loop). On the
    fused path the logged rows are states; info["log_map"]["loop"] = (M, N, rows per entry, periods
    between rows) gives the named signals M row + N tracks, info["tracks"] (T, .) = [unit noise,
    reference, feedforward, disturbance wrench (nonlinear always, linear when there is one)] at the
    sample times (simulate._unpack); info["initial_state"](x_p, x_a, x_c) lists the loop's state groups
    at the equilibrium (x_p, x_a, x_c) of LoopBlocks.equilibrium; info["periods_per_update"] is the
    period of its updates and logger.
    """
    _check(design, hardware, scenario)
    profile = scenario.profile or hold_profile(blocks, scenario.duration)
    n_c, n_s = blocks.n_c, blocks.n_s
    linear, fused = scenario.actuators == "linear", scenario.structure == "fused"
    sensors = sensor_model(design, hardware)
    readout = sensors if linear or scenario.quantization else sensors.ideal()
    T = profile.position.shape[0]
    w = np.random.default_rng(scenario.seed).standard_normal((T, n_s)) if scenario.noise else np.zeros((T, n_s))
    b = DiagramBuilder()
    reference, ff = measured_reference(blocks, profile), feedforward(blocks, profile)
    groups = blocks_lib.plant_output_groups(blocks)
    plant_layout = list(groups.items())
    inputs_layout = [("measurements", sensors.names), ("reference", tuple(f"reference.{c}" for c in blocks.channels)),
                     ("feedforward", tuple(f"feedforward.{c}" for c in blocks.channels))]
    act_names = _telemetry_names(design, linear)
    n_w = blocks.plant.plant.B_wrench.shape[1]
    act_layout = [("forces", act_names[:n_w])]
    if not linear:
        n_p = (len(act_names) - n_w) // 3
        act_layout += [(g, act_names[n_w + i * n_p:n_w + (i + 1) * n_p]) for i, g in enumerate(("currents", "voltages", "saturated"))]
    info = {"blocks": blocks, "profile": profile, "sensors": sensors, "linear": linear, "log_every": scenario.log_every,
            "reference": reference, "feedforward": ff, "motion_holds": [], "controllers": [], "actuators": {}}

    dist = None if scenario.disturbance is None else _disturbance_track(design, scenario.disturbance, profile, blocks.n_f)
    if fused:  # the whole loop as one system, its state logged; the named signals = M state + N tracks
        if dist is None and not linear:  # the Python loop always takes a disturbance track
            dist = np.zeros((T, blocks.plant.plant.B_wrench.shape[1]))
        tracks = {"noise": w, "reference": reference, "feedforward": ff, "disturbance": dist}
        info["tracks"] = np.hstack([v for v in tracks.values() if v is not None])
        if linear:
            loop = blocks_lib.closed_loop(blocks, sensors.noise_rms, profile.times, tracks, b)
            state, info["plant"] = loop.GetOutputPort("state"), loop.GetSubsystemByName("state")
            info["log_map"] = {"loop": loop.log_map + (1, 1)}
            info["initial_state"] = lambda x_p, x_a, x_c: [np.concatenate([x_p, x_a, x_c])]
            info["periods_per_update"] = 1
        else:
            state = _fused_nonlinear(b, design, hardware, blocks, readout, tracks, info, scenario.log_every)
        logs = {"loop": LogVectorOutput(state, b, info["periods_per_update"] * blocks.dt)}
        info.update(closed_loop=True, log_layout={"loop": plant_layout + inputs_layout + act_layout})
    else:
        sp = blocks_lib.setpoints(profile.times, w, reference, ff, b)
        plant = blocks_lib.modal_plant(blocks, b)
        command, logs = _structured_loop(b, design, hardware, blocks, plant, sp, readout, linear, info)
        wrench = logs.pop("wrench")
        info["log_layout"] = {"plant": plant_layout, "controller_input": inputs_layout, "actuator": act_layout}
        if dist is not None:
            wrench = _add_disturbance(b, wrench, blocks_lib.track_source(profile.times, dist, b, "disturbance")
                                      .get_output_port(0))
        b.Connect(wrench, plant.GetInputPort("wrench"))
        logs = {name: LogVectorOutput(port, b, blocks.dt) for name, port in logs.items()}
        info.update(plant=plant.GetSubsystemByName("modal_dynamics"), closed_loop=False)
    diagram = b.Build()
    diagram.set_name(f"stage_{design.name}_{scenario.name}")
    return diagram, logs, info


def _fused_nonlinear(b, design, hardware, blocks, sensors, tracks, info, every):
    """Fast path, nonlinear actuators: the whole loop as one Python block "loop.dynamics"
    (systems.actuators.NonlinearLoop: plant, read-out, controllers, actuator chain), FAST_BATCH periods
    (rounded up to a multiple of `every`) per update; its logged-rows port."""
    from .systems.actuators import NonlinearLoop

    n_s, n_c = blocks.n_s, blocks.n_c
    batch = every * -(-FAST_BATCH // every)
    loop = b.AddSystem(NonlinearLoop(design, hardware, blocks, sensors, tracks, batch, every))
    loop.set_name("loop.dynamics")
    n_tracks = info["tracks"].shape[1]
    info.update(plant=loop, actuators={"loop": loop}, periods_per_update=batch,
                log_map={"loop": loop.log_map(n_tracks, n_s + np.arange(2 * n_c), blocks_lib.plant_outputs(blocks))
                                  + (loop.rows_per_update, every)},
                initial_state=lambda x_p, x_a, x_c: loop.initial_state(x_p, x_c, blocks.actuator_bank()[2] @ x_a))
    return loop.GetOutputPort("rows")


def _structured_loop(b, design, hardware, blocks, plant, sp, sensors, linear, info):
    """The paper's Fig. 3 as named systems: sensors, T_y, error, C_x ... C_q1, feedforward_sum, T_u, and
    the actuators (commutation, pa12, motion_hold, halbach; or the linear pipeline)."""
    n_s, n_c = blocks.n_s, blocks.n_c
    if linear:
        readout = blocks_lib.linear_sensors(sensors, b)
    else:
        readout = b.AddSystem(blocks_lib.SensorReadout(sensors))
        readout.set_name("sensors")
    b.Connect(plant.GetOutputPort("sensor_readings"), readout.GetInputPort("sensor_readings"))
    b.Connect(sp.GetOutputPort("noise"), readout.GetInputPort("noise"))
    measurements = readout.GetOutputPort("measurements")
    command, info["controllers"] = _structured_controller(b, blocks, measurements, sp)
    log_mux = b.AddSystem(Multiplexer([n_s, n_c, n_c]))
    log_mux.set_name("controller_input")
    for i, port in enumerate((measurements, sp.GetOutputPort("reference"), sp.GetOutputPort("feedforward"))):
        b.Connect(port, log_mux.get_input_port(i))
    motion = plant.GetOutputPort("array_motion")
    if linear:
        act = blocks_lib.linear_actuators(blocks, b)
        b.Connect(command, act.GetInputPort("force_command"))
        wrench = telemetry = act.GetOutputPort("wrench")
        info["actuators"] = {"actuators": act.GetSubsystemByName("actuator_pipeline")}
    else:
        wrench, telemetry, info["actuators"], info["motion_holds"] = _structured_actuators(
            b, design, hardware, command, motion, blocks.dt)
    return command, {"plant": plant.GetOutputPort("outputs"), "controller_input": log_mux.get_output_port(0),
                     "actuator": telemetry, "wrench": wrench}


def _structured_controller(b, blocks, measurements, sp):
    """T_y, error, the SISO controllers by channel, feedforward sum and T_u as separate named systems."""
    n_c = blocks.n_c
    ty = b.AddSystem(blocks_lib.matrix_gain(blocks.T_y, "T_y"))
    b.Connect(measurements, ty.get_input_port(0))
    err = blocks_lib.error_block(n_c, b)
    b.Connect(sp.GetOutputPort("reference"), err.GetInputPort("reference"))
    b.Connect(ty.get_output_port(0), err.GetInputPort("decoupled"))
    split = b.AddSystem(Demultiplexer(n_c, 1))
    split.set_name("channel_errors")
    b.Connect(err.GetOutputPort("error"), split.get_input_port(0))
    join = b.AddSystem(Multiplexer(n_c))
    join.set_name("channel_efforts")
    controllers = []
    for k, c in enumerate(blocks_lib.siso_controllers(blocks)):
        c = b.AddSystem(c)
        b.Connect(split.get_output_port(k), c.get_input_port(0))
        b.Connect(c.get_output_port(0), join.get_input_port(k))
        controllers.append(c)
    ffsum = b.AddSystem(Adder(2, n_c))
    ffsum.set_name("feedforward_sum")
    b.Connect(join.get_output_port(0), ffsum.get_input_port(0))
    b.Connect(sp.GetOutputPort("feedforward"), ffsum.get_input_port(1))
    tu = b.AddSystem(blocks_lib.matrix_gain(blocks.T_u, "T_u"))
    b.Connect(ffsum.get_output_port(0), tu.get_input_port(0))
    return tu.get_output_port(0), controllers


def _structured_actuators(b, design, hardware, command, motion, dt):
    """Commutation -> PA12 amplifiers -> Halbach actuators as separate systems. The Halbach block reads
    the array position latched at the period start (a C++ ZeroOrderHold), the force-per-period model
    of the fused chain."""
    from .systems.actuators import Commutation, HalbachActuators, PA12Amplifiers

    com = b.AddSystem(Commutation(design, hardware))
    com.set_name("commutation")
    pa12 = b.AddSystem(PA12Amplifiers(design, hardware))
    pa12.set_name("pa12")
    hal = b.AddSystem(HalbachActuators(design, hardware))
    hal.set_name("halbach")
    hold = b.AddSystem(ZeroOrderHold(dt, com.model.n_motion))
    hold.set_name("motion_hold")
    b.Connect(command, com.GetInputPort("force_command"))
    b.Connect(motion, com.GetInputPort("array_motion"))
    b.Connect(com.GetOutputPort("current_command"), pa12.GetInputPort("current_command"))
    b.Connect(motion, pa12.GetInputPort("array_motion"))
    b.Connect(motion, hold.get_input_port(0))
    b.Connect(hold.get_output_port(0), hal.GetInputPort("array_motion"))
    b.Connect(pa12.GetOutputPort("currents"), hal.GetInputPort("currents"))
    tel = b.AddSystem(Multiplexer([com.model.n_wrench] + [com.model.n_phases] * 3))
    tel.set_name("actuator_telemetry")
    for i, port in enumerate((hal.GetOutputPort("wrench"), pa12.GetOutputPort("currents"),
                              pa12.GetOutputPort("voltages"), pa12.GetOutputPort("saturated"))):
        b.Connect(port, tel.get_input_port(i))
    return (hal.GetOutputPort("wrench"), tel.get_output_port(0), {"pa12": pa12, "halbach": hal, "commutation": com},
            [hold])


def _disturbance_track(design, disturbance, profile, n_f):
    """(T, 6A) wrench of a sampled external force-channel disturbance: each channel's force along its axis
    at the array centre (instruments.channel_wrench), at the profile's sample times."""
    from .instruments import channel_wrench

    values = np.array([np.broadcast_to(np.asarray(disturbance(ti), float), (n_f,)) for ti in profile.times])
    if not np.all(np.isfinite(values)):
        raise ModelError("<scenario>", "disturbance", "non-finite", "the disturbance must return finite forces (N)")
    return values @ channel_wrench(design).T


def _add_disturbance(b, wrench, disturbance):
    """wrench + disturbance (C++ Adder "disturbance_sum")."""
    add = b.AddSystem(Adder(2, wrench.size()))
    add.set_name("disturbance_sum")
    b.Connect(wrench, add.get_input_port(0))
    b.Connect(disturbance, add.get_input_port(1))
    return add.get_output_port(0)


def _telemetry_names(design, linear):
    from .instruments import telemetry_names, wrench_names

    return wrench_names(design) if linear else telemetry_names(design)


def diagram_svg(diagram, max_depth: int = 1) -> str:
    """SVG picture of the Diagram (Graphviz `dot`; the paper's Fig. 3 for the default structure)."""
    import shutil
    import subprocess

    dot = diagram.GetGraphvizString(max_depth=max_depth)
    exe = shutil.which("dot")
    if exe is None:
        raise ModelError("<system>", "graphviz", "dot", "Graphviz 'dot' is needed for the diagram picture "
                         "(Debian: apt-get install graphviz; `make demo` installs it)")
    return subprocess.run([exe, "-Tsvg"], input=dot, capture_output=True, text=True, check=True, timeout=60).stdout
