"""Drake systems of the loop's linear blocks, the setpoints and the sensor read-out (thin adapters).

Every linear block is a Drake C++ primitive built from the very matrices of control.loops.LoopBlocks
(the analysis model), so the simulated loop is the analyzed one. Blocks with several signals are small
Diagrams that export *named* ports (a C++ primitive's own ports are `u0`/`y0`); callers look ports up
by name. Only the sensor read-out with quantization and range is a Python LeafSystem.
"""
from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import (Adder, AffineSystem, Demultiplexer, LinearSystem, MatrixGain,
                                        Multiplexer, TrajectorySource)
from pydrake.trajectories import PiecewisePolynomial

from ..sensors import SensorModel


def _named(builder, name):
    diagram = builder.Build()
    diagram.set_name(name)
    return diagram


def _split(b, port, parts, names):
    """Demultiplex `port` into named exported outputs of the given sizes."""
    demux = b.AddSystem(Demultiplexer(list(parts)))
    b.Connect(port, demux.get_input_port(0))
    for i, name in enumerate(names):
        b.ExportOutput(demux.get_output_port(i), name)


def plant_output_groups(blocks) -> dict[str, tuple[str, ...]]:
    """Names of the modal plant's stacked output `outputs`, per group, in order."""
    p = blocks.plant.plant
    coords = p.coordinates
    return {"sensor_readings": p.sensor_names, "array_motion": p.motion_names,
            "modal_coordinates": coords + tuple(f"{c}.rate" for c in coords)}


def modal_plant(blocks):
    """Diagram "modal_plant": the sampled plant (AffineSystem, plant.ModalPlant), input `forces` (F);
    outputs `sensor_readings` (S, filtered, m), `array_motion` (6A), `modal_coordinates` (2 n_eta) and
    `outputs` (all three stacked, for one logger)."""
    p = blocks.plant
    C = np.vstack([p.plant.C_sensors, p.plant.C_arrays, p.plant.C_modal])
    b = DiagramBuilder()
    sys = b.AddSystem(AffineSystem(p.Ad, p.Bd, p.gd, C, np.zeros((C.shape[0], p.Bd.shape[1])), np.zeros(C.shape[0]),
                                   p.dt))
    sys.set_name("modal_dynamics")
    b.ExportInput(sys.get_input_port(0), "forces")
    groups = plant_output_groups(blocks)
    _split(b, sys.get_output_port(0), [len(v) for v in groups.values()], list(groups))
    b.ExportOutput(sys.get_output_port(0), "outputs")
    return _named(b, "modal_plant")


def setpoints(times, noise, reference, feedforward):
    """Diagram "setpoints": one C++ TrajectorySource (first-order hold) of the pre-drawn unit sensor noise
    (T, S), the controller reference (T, n_c) and the feedforward efforts (T, n_c); outputs `noise`,
    `reference`, `feedforward`."""
    values = np.hstack([noise, reference, feedforward])
    if len(times) < 2:
        times, values = np.array([0.0, 1.0]), np.vstack([values, values])
    b = DiagramBuilder()
    src = b.AddSystem(TrajectorySource(PiecewisePolynomial.FirstOrderHold(times, values.T)))
    src.set_name("trajectory")
    _split(b, src.get_output_port(0), [noise.shape[1], reference.shape[1], feedforward.shape[1]],
           ["noise", "reference", "feedforward"])
    return _named(b, "setpoints")


class SensorReadout(LeafSystem):
    """Noise, measuring range and quantization of the sensors (sensors.SensorModel), feed-through.

    Inputs `sensor_readings` (S, m) and `noise` (S, unit Gaussian samples drawn seeded beforehand); output
    `measurements` (S): clip(y + sigma w) quantized to the resolution. One Python callback per step;
    out-of-range events are reported from the logged readings afterwards (simulate.py).
    """

    def __init__(self, model: SensorModel):
        from .kernels import readout

        super().__init__()
        n = len(model.names)
        self._model = model
        self._kernel = readout
        self._y = self.DeclareVectorInputPort("sensor_readings", n)
        self._w = self.DeclareVectorInputPort("noise", n)
        self.DeclareVectorOutputPort("measurements", BasicVector(n), self._calc)
        self._out = np.empty(n)
        self._args = (model.noise_rms, model.low, model.high, model.resolution, self._out)

    def _calc(self, context, output):
        self._kernel(self._y.Eval(context), self._w.Eval(context), *self._args)  # = model.read(y + sigma w)
        output.SetFromVector(self._out)


def linear_sensors(model: SensorModel):
    """Diagram "sensors" of the all-linear option: measurements = readings + diag(noise_rms) noise (C++)."""
    n = len(model.names)
    b = DiagramBuilder()
    gain = b.AddSystem(MatrixGain(np.diag(model.noise_rms)))
    add = b.AddSystem(Adder(2, n))
    b.ExportInput(add.get_input_port(0), "sensor_readings")
    b.ExportInput(gain.get_input_port(0), "noise")
    b.Connect(gain.get_output_port(0), add.get_input_port(1))
    b.ExportOutput(add.get_output_port(0), "measurements")
    return _named(b, "sensors")


def fused_controller(blocks):
    """Diagram "controller" (fast path): T_y, the SISO bank and T_u fused into one LinearSystem.

    Inputs `measurements` (S), `reference` (n_c), `feedforward` (n_c); output `force_command` (F) =
    T_u (C(r - T_y y) + u_ff); `inputs` is its stacked input (logged)."""
    A, B, C, D = blocks.controller_bank()
    Ty, Tu, n, ns = blocks.T_y, blocks.T_u, blocks.n_c, blocks.n_s
    E = np.hstack([-Ty, np.eye(n), np.zeros((n, n))])  # e = E v, v = [y, r, u_ff]
    F = np.hstack([np.zeros((n, ns + n)), np.eye(n)])  # u_ff = F v
    b = DiagramBuilder()
    mux = b.AddSystem(Multiplexer([ns, n, n]))
    lin = b.AddSystem(LinearSystem(A, B @ E, Tu @ C, Tu @ (D @ E + F), blocks.dt))
    lin.set_name("decoupling_bank_recoupling")
    for i, name in enumerate(("measurements", "reference", "feedforward")):
        b.ExportInput(mux.get_input_port(i), name)
    b.Connect(mux.get_output_port(0), lin.get_input_port(0))
    b.ExportOutput(lin.get_output_port(0), "force_command")
    b.ExportOutput(mux.get_output_port(0), "inputs")
    return _named(b, "controller")


def error_block(n_c):
    """Diagram "error": `error` = `reference` - `decoupled` (n_c each), a C++ MatrixGain [I, -I]."""
    b = DiagramBuilder()
    mux = b.AddSystem(Multiplexer([n_c, n_c]))
    gain = b.AddSystem(MatrixGain(np.hstack([np.eye(n_c), -np.eye(n_c)])))
    b.ExportInput(mux.get_input_port(0), "reference")
    b.ExportInput(mux.get_input_port(1), "decoupled")
    b.Connect(mux.get_output_port(0), gain.get_input_port(0))
    b.ExportOutput(gain.get_output_port(0), "error")
    return _named(b, "error")


def siso_controllers(blocks):
    """One discrete LinearSystem per channel, named "C_<channel>" (paper eq. 7, Tustin)."""
    from ..control.siso import discrete_state_space

    out = []
    for name, pid in zip(blocks.channels, blocks.controllers):
        sys = LinearSystem(*discrete_state_space(pid, blocks.dt), blocks.dt)
        sys.set_name(f"C_{name}")
        out.append(sys)
    return out


def matrix_gain(matrix, name):
    sys = MatrixGain(np.asarray(matrix, float))
    sys.set_name(name)
    return sys


def linear_actuators(blocks):
    """Diagram "actuators" of the all-linear option: every force channel's pipeline (computation delay +
    current loop) as one LinearSystem; input `force_command`, output `forces`."""
    b = DiagramBuilder()
    sys = b.AddSystem(LinearSystem(*blocks.actuator_bank(), blocks.dt))
    sys.set_name("actuator_pipeline")
    b.ExportInput(sys.get_input_port(0), "force_command")
    b.ExportOutput(sys.get_output_port(0), "forces")
    return _named(b, "actuators")
