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
analysis uses. `structure="fused"` is the fast path: T_y, the SISO bank and T_u in one LinearSystem
("controller") and commutation, PA12 and Halbach force in one discrete step ("actuator_chain", one
Python callback); both structures give the same signals to round-off (tests/test_diagram.py).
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
    if scenario.actuators == "nonlinear" and hardware.sampling.delay_samples != 1:
        raise ModelError(hardware.path, "sampling.delay_samples", hardware.sampling.delay_samples,
                         "the nonlinear actuator chain holds one sample of computation delay: use 1, or "
                         "actuators = 'linear' for the paper's sampling-only analysis (0)")


def build_closed_loop(design, hardware, scenario: Scenario, blocks):
    """(diagram, logs, info): the closed loop of tuned `blocks` (control.loops.LoopBlocks) for a scenario.

    logs maps names to VectorLogSinks, logged every controller period: `plant` (the modal plant's
    stacked outputs, systems.loop.plant_output_groups), `controller_input` ([measurements S, reference
    n_c, feedforward n_c]; the fused path also logs the unit noise S after the measurements, and its
    linear option the noise-free readings, the noise being added in the controller) and `actuator`
    (nonlinear: the wrench 6A, phase currents, voltages, saturation flags; linear: the wrench 6A). info carries the blocks, the profile, the systems whose contexts a caller
    sets (initial states) and the names of every logged column (`log_names`).
    """
    _check(design, hardware, scenario)
    profile = scenario.profile or hold_profile(blocks, scenario.duration)
    n_c, dt, n_s, n_f = blocks.n_c, blocks.dt, blocks.n_s, blocks.n_f
    linear, fused = scenario.actuators == "linear", scenario.structure == "fused"
    sensors = sensor_model(design, hardware)
    b = DiagramBuilder()

    plant = blocks_lib.modal_plant(blocks, b, nest=not fused)
    T = profile.position.shape[0]
    w = np.random.default_rng(scenario.seed).standard_normal((T, n_s)) if scenario.noise else np.zeros((T, n_s))
    sp = blocks_lib.setpoints(profile.times, w, measured_reference(blocks, profile), feedforward(blocks, profile),
                              b, nest=not fused)
    noise_in_controller = fused and linear  # the fast linear path adds the noise in the controller's matrices
    if noise_in_controller:
        measurements = plant.GetOutputPort("sensor_readings")
    else:
        if linear:
            readout = blocks_lib.linear_sensors(sensors, b)
        else:
            readout = b.AddSystem(blocks_lib.SensorReadout(sensors if scenario.quantization else sensors.ideal()))
            readout.set_name("sensors")
        b.Connect(plant.GetOutputPort("sensor_readings"), readout.GetInputPort("sensor_readings"))
        b.Connect(sp.GetOutputPort("noise") if not fused else _noise_part(b, sp, n_s), readout.GetInputPort("noise"))
        measurements = readout.GetOutputPort("measurements")

    if fused:
        ctrl = blocks_lib.fused_controller(blocks, sensors.noise_rms if noise_in_controller else np.zeros(n_s), b)
        b.Connect(measurements, ctrl.GetInputPort("measurements"))
        b.Connect(sp.GetOutputPort("all"), ctrl.GetInputPort("setpoints"))
        command, controller_input = ctrl.GetOutputPort("force_command"), ctrl.GetOutputPort("inputs")
        controllers = [ctrl.GetSubsystemByName("decoupling_bank_recoupling")]
        input_groups = [("measurements", n_s), ("noise", n_s), ("reference", n_c), ("feedforward", n_c)]
    else:
        command, controllers = _structured_controller(b, blocks, measurements, sp)
        log_mux = b.AddSystem(Multiplexer([n_s, n_c, n_c]))
        log_mux.set_name("controller_input")
        for i, port in enumerate((measurements, sp.GetOutputPort("reference"), sp.GetOutputPort("feedforward"))):
            b.Connect(port, log_mux.get_input_port(i))
        controller_input = log_mux.get_output_port(0)
        input_groups = [("measurements", n_s), ("reference", n_c), ("feedforward", n_c)]

    motion = plant.GetOutputPort("array_motion")
    holds = []
    if linear:
        act = blocks_lib.linear_actuators(blocks, b, nest=not fused)
        b.Connect(command, act.GetInputPort("force_command"))
        wrench = telemetry = act.GetOutputPort("wrench")
        actuator_systems = {"actuators": act.GetSubsystemByName("actuator_pipeline")}
    elif fused:
        from .systems.actuators import ActuatorChain

        act = b.AddSystem(ActuatorChain(design, hardware))
        act.set_name("actuator_chain")
        b.Connect(command, act.GetInputPort("force_command"))
        b.Connect(motion, act.GetInputPort("array_motion"))
        wrench, telemetry = act.GetOutputPort("wrench"), act.GetOutputPort("telemetry")
        actuator_systems = {"chain": act}
    else:
        wrench, telemetry, actuator_systems, holds = _structured_actuators(b, design, hardware, command, motion, dt)
    if scenario.disturbance is not None:
        wrench = _add_disturbance(b, design, wrench, scenario.disturbance, profile, n_f)
    b.Connect(wrench, plant.GetInputPort("wrench"))

    logs = {"plant": LogVectorOutput(plant.GetOutputPort("outputs"), b, dt),
            "controller_input": LogVectorOutput(controller_input, b, dt),
            "actuator": LogVectorOutput(telemetry, b, dt)}
    diagram = b.Build()
    diagram.set_name(f"stage_{design.name}_{scenario.name}")
    groups = blocks_lib.plant_output_groups(blocks)
    label = {"measurements": sensors.names, "noise": tuple(f"noise.{n}" for n in sensors.names),
             "reference": tuple(f"reference.{c}" for c in blocks.channels),
             "feedforward": tuple(f"feedforward.{c}" for c in blocks.channels)}
    input_names = sum((label[g] for g, _ in input_groups), ())
    names = {"plant": sum(groups.values(), ()), "controller_input": input_names,
             "actuator": _telemetry_names(design, linear)}
    info = {"blocks": blocks, "profile": profile, "plant": plant.GetSubsystemByName("modal_dynamics"),
            "actuators": actuator_systems, "controllers": controllers, "motion_holds": holds,
            "sensors": sensors, "log_names": names, "plant_groups": groups, "linear": linear,
            "controller_input_groups": input_groups, "noise_in_controller": noise_in_controller}
    return diagram, logs, info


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


def _noise_part(b, sp, n_s):
    """The unit-noise part of the stacked setpoints (fast path: one C++ Demultiplexer)."""
    split = b.AddSystem(Demultiplexer([n_s, sp.GetOutputPort("all").size() - n_s]))
    split.set_name("setpoints.noise")
    b.Connect(sp.GetOutputPort("all"), split.get_input_port(0))
    return split.get_output_port(0)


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


def _add_disturbance(b, design, wrench, disturbance, profile, n_f):
    """wrench + a sampled external force-channel disturbance, each channel's force along its axis at the
    array centre (instruments.channel_wrench; a TrajectorySource, first-order hold)."""
    from .instruments import channel_wrench

    from pydrake.systems.primitives import TrajectorySource
    from pydrake.trajectories import PiecewisePolynomial

    t = profile.times
    values = np.array([np.broadcast_to(np.asarray(disturbance(ti), float), (n_f,)) for ti in t])
    if not np.all(np.isfinite(values)):
        raise ModelError("<scenario>", "disturbance", "non-finite", "the disturbance must return finite forces (N)")
    if len(t) < 2:
        t, values = np.array([0.0, 1.0]), np.vstack([values, values])
    values = values @ channel_wrench(design).T
    src = b.AddSystem(TrajectorySource(PiecewisePolynomial.FirstOrderHold(t, values.T)))
    src.set_name("disturbance")
    add = b.AddSystem(Adder(2, values.shape[1]))
    add.set_name("disturbance_sum")
    b.Connect(wrench, add.get_input_port(0))
    b.Connect(src.get_output_port(0), add.get_input_port(1))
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
