"""Drake adapters for the planar-motor actuators: commutation, PA12 amplifiers, Halbach forces.

Timing (one sample of computation delay): the force command computed from the measurements
at t_k is commutated with the array positions of t_k and drives the current loops over
[t_{k+1}, t_{k+2}); the wrench held over that period is Phi^T i_avg, the force map times the period's
average phase currents (the plant holds its inputs per period). `ActuatorChain` does all of it in one
discrete update (the simulation's actuator block); `Commutation` and `HalbachActuators` are feed-through
blocks and `PA12Amplifiers` is the discrete, delaying one, for users composing their own diagrams (the
only difference: HalbachActuators uses the live array position instead of the one latched at t_k).

Ports (named; sizes from the design's A arrays, signal names in stage_sim.instruments): force_command
(2A: thrust and vertical force of each array); array_motion (6A) = array-centre displacements dx, dy, dz
of every array, then their velocities, stage frame (m, m/s); currents (3A) = the phases of every array;
wrench (6A) = force (N) and torque (N m) of every array on the stage, stage axes (instruments.wrench_names).
The physics is stage_sim.actuation (force map, commutation laws) and stage_sim.amplifier.
"""
from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from ..actuation import Actuators, OutsideForceMap
from ..amplifier import amplifier_step, current_loop
from ..instruments import telemetry_names
from .kernels import chain_step, predicted_readout, readout


class ActuatorModel:
    """The A corner actuators of a design on its hardware (stage_sim.actuation.Actuators) with their
    current loops, precomputed for one step per period."""

    def __init__(self, design, hardware, law=None):
        self.actuators = act = Actuators(design, hardware, law)
        self.motor = m = act.motor
        self.period = hardware.sampling.period
        self.loop = current_loop(m.resistance, m.inductance, hardware.amplifier, self.period)
        self.n_arrays = na = act.n_arrays
        self.n_forces, self.n_phases, self.n_motion, self.n_wrench = 2 * na, 3 * na, 6 * na, 6 * na

    def pose(self, motion):
        """(per-amp map values (A, 3, 6), u, v, gap (A,), rates (A, 3)) at the arrays' motion (6A)."""
        u, v, gap, rates = self.actuators.array_coordinates(motion)
        return self.actuators.per_amp(u, v, gap), u, v, gap, rates

    def commutation(self, force_command, motion):
        """Phase currents (3A,) for the force command (2A,) at the arrays' positions (the hardware's law)."""
        phi, u, v, gap, _ = self.pose(motion)
        return self.actuators.commutate(force_command, u, v, gap, phi).ravel()

    def step(self, force_command, motion, current, integral):
        """One period of the fused chain: (wrench, average currents, voltages, saturated, current, integral)."""
        phi, u, v, gap, rates = self.pose(motion)
        command = self.actuators.commutate(force_command, u, v, gap, phi).ravel()
        current, integral, voltage, saturated, average = amplifier_step(
            self.loop, current, integral, command, self.actuators.emf(phi, rates))
        return self.actuators.wrench(phi, average), average, voltage, saturated, current, integral

    def kernel_args(self):
        """Constants of kernels.chain_step after its in/out arrays."""
        lp = self.loop
        return self.actuators.kernel_args() + (lp.full, lp.probe, lp.step, lp.decay, lp.kp, lp.ki,
                                               lp.resistance, lp.current_limit, lp.voltage_limit, lp.substeps)

    def steady_state(self, forces, motion=None):
        """(current, integral, wrench): amplifier state holding the force command `forces` (2A,) at rest at
        the arrays' positions in `motion` (6A, default: the set point), and the wrench it gives."""
        motion = np.zeros(self.n_motion) if motion is None else np.asarray(motion, float)
        phi, u, v, gap, _ = self.pose(motion)
        current = self.actuators.commutate(np.asarray(forces, float), u, v, gap, phi).ravel()
        integral = self.loop.resistance / self.loop.ki * current  # v = R i: Ki x = R i at rest
        return current, integral, self.actuators.wrench(phi, current)


class _Discrete(LeafSystem):
    """Periodic discrete update at the controller period; state-held outputs (no Python on reads)."""

    def __init__(self, design, hardware, inputs, outputs, internal=()):
        """inputs/outputs/internal: (name, size) pairs; a size may be a function of the ActuatorModel."""
        super().__init__()
        self.model = ActuatorModel(design, hardware)
        size = (lambda n: n(self.model) if callable(n) else n)
        inputs, outputs, internal = ([(name, size(n)) for name, n in group] for group in (inputs, outputs, internal))
        self._inputs = [self.DeclareVectorInputPort(name, size) for name, size in inputs]
        self._groups = {}
        for name, size in outputs:
            self._groups[name] = self.DeclareDiscreteState(size)
            self.DeclareStateOutputPort(name, self._groups[name])
        for name, size in internal:
            self._groups[name] = self.DeclareDiscreteState(size)
        self.DeclarePeriodicDiscreteUpdateEvent(self.model.period, 0.0, self._update)

    def _update(self, context, state):
        raise NotImplementedError


class Commutation(LeafSystem):
    """force_command (2A) + array_motion (6A) -> current_command (3A): the hardware's commutation law at
    the arrays' positions, feed-through."""

    def __init__(self, design, hardware):
        super().__init__()
        m = self.model = ActuatorModel(design, hardware)
        self._force = self.DeclareVectorInputPort("force_command", m.n_forces)
        self._motion = self.DeclareVectorInputPort("array_motion", m.n_motion)
        self.DeclareVectorOutputPort("current_command", BasicVector(m.n_phases), self._calc)

    def _calc(self, context, output):
        output.SetFromVector(self.model.commutation(self._force.Eval(context), self._motion.Eval(context)))


class PA12Amplifiers(_Discrete):
    """current_command (3A) + array_motion (6A, back-EMF) -> currents (3A, period average), voltages,
    saturated (3A each), held over the period after the update (the one-sample delay)."""

    def __init__(self, design, hardware):
        ph = (lambda m: m.n_phases)
        super().__init__(design, hardware, [("current_command", ph), ("array_motion", lambda m: m.n_motion)],
                         [("currents", ph), ("voltages", ph), ("saturated", ph)],
                         [("current", ph), ("integral", ph)])

    def _update(self, context, state):
        command, motion = (port.Eval(context) for port in self._inputs)
        m = self.model
        phi, _, _, _, rates = m.pose(motion)
        current, integral, voltage, saturated, average = amplifier_step(
            m.loop, state.get_value(3), state.get_value(4), command, m.actuators.emf(phi, rates))
        for group, value in enumerate((average, voltage, saturated, current, integral)):
            state.set_value(group, value)

    def set_steady_state(self, context, forces, motion=None):
        """Start holding the force command `forces` (2A,) at rest (amplifier states consistent with the
        held currents)."""
        current, integral, _ = self.model.steady_state(forces, motion)
        zero = np.zeros(self.model.n_phases)
        for group, value in enumerate((current, zero, zero, current, integral)):
            context.SetDiscreteState(group, value)


class HalbachActuators(LeafSystem):
    """currents (3A) + array_motion (6A) -> wrench (6A) = the force map times the currents (eq. A1),
    feed-through."""

    def __init__(self, design, hardware):
        super().__init__()
        m = self.model = ActuatorModel(design, hardware)
        self._currents = self.DeclareVectorInputPort("currents", m.n_phases)
        self._motion = self.DeclareVectorInputPort("array_motion", m.n_motion)
        self.DeclareVectorOutputPort("wrench", BasicVector(m.n_wrench), self._calc)

    def _calc(self, context, output):
        phi = self.model.pose(self._motion.Eval(context))[0]
        output.SetFromVector(self.model.actuators.wrench(phi, self._currents.Eval(context)))


class _ChainStep:
    """kernels.chain_step with its constants and output buffers: (wrench, telemetry, amplifier state) of
    one period; an array off the force map raises OutsideForceMap naming it and the time."""

    def __init__(self, model, telemetry=None):
        """telemetry: optional buffer (view) the step writes its telemetry into."""
        self.model = model
        self.args = model.kernel_args()
        tel = np.empty(model.n_wrench + 3 * model.n_phases) if telemetry is None else telemetry
        self.out = (np.empty(model.n_wrench), tel, np.empty(2 * model.n_phases))

    def __call__(self, force, motion, amp, t):
        off = chain_step(force, motion, amp, *self.out, *self.args)
        if off >= 0:
            act = self.model.actuators
            u, v, gap, _ = act.array_coordinates(motion)
            raise OutsideForceMap(f"t = {t:.4f} s: " + act.outside_message(off, u[off], v[off], gap[off]))
        return self.out


class ActuatorChain(_Discrete):
    """Commutation, PA12Amplifiers and HalbachActuators in one discrete update (one Python callback,
    kernels.chain_step).

    force_command (2A) + array_motion (6A) -> wrench (6A) and telemetry (6A + 9A: the wrench,
    period-average currents, end-of-period voltages, saturation flags; names in `telemetry_names`), held
    over the period after the update. An array off the force map stops the run (OutsideForceMap).
    """

    def __init__(self, design, hardware):
        tel = (lambda m: m.n_wrench + 3 * m.n_phases)
        super().__init__(design, hardware, [("force_command", lambda m: m.n_forces),
                                            ("array_motion", lambda m: m.n_motion)],
                         [("wrench", lambda m: m.n_wrench), ("telemetry", tel)],
                         [("amplifier", lambda m: 2 * m.n_phases)])
        self.telemetry_names = telemetry_names(design)
        self._step = _ChainStep(self.model)
        self._force, self._motion = self._inputs

    def _update(self, context, state):
        amp = context.get_discrete_state(self._groups["amplifier"]).get_value()
        w, tel, new = self._step(self._force.Eval(context), self._motion.Eval(context), amp, context.get_time())
        state.set_value(self._groups["wrench"], w)
        state.set_value(self._groups["telemetry"], tel)
        state.set_value(self._groups["amplifier"], new)

    def set_steady_state(self, context, forces, motion=None):
        """Start holding the force command `forces` (2A,) at rest at the arrays' positions in `motion` (6A)."""
        m, g = self.model, self._groups
        current, integral, held = m.steady_state(forces, motion)
        context.SetDiscreteState(g["wrench"], held)
        tel = context.get_discrete_state(g["telemetry"]).size()
        context.SetDiscreteState(g["telemetry"], np.concatenate((np.zeros(tel - m.n_wrench - 3 * m.n_phases), held,
                                                                 current, np.zeros(2 * m.n_phases))))
        context.SetDiscreteState(g["amplifier"], np.concatenate((current, integral)))


class SensorActuatorChain(_Discrete):
    """The fast path's one Python block: the actuator chain (ActuatorChain's step) plus the sensor
    read-out, in one discrete update (one Python callback per period).

    Inputs force_command (2A), plant_outputs (the modal plant's stacked outputs: sensor readings S, array
    motion 6A, modal coordinates and rates) and setpoints ([unit noise S, reference n_c, feedforward n_c]).
    The read-out the controller uses at the next sample, clip/quantize(y_{k+1} + sigma w_{k+1})
    (sensors.SensorModel.read), is computed now from the sampled plant (y_{k+1} = C_s (Ad x_k +
    Bd_wrench W_k + gd), x_k read off the plant outputs, W_k the wrench held over the period) and held as
    the state output `measurements`: the numbers a feed-through read-out gives at t_{k+1}. Outputs wrench
    (6A) and telemetry = [measurements S, reference n_c, feedforward n_c, wrench 6A, currents, voltages,
    saturated 3A each] (one logger).
    """

    def __init__(self, design, hardware, blocks, sensors, noise):
        """blocks: control.loops.LoopBlocks (the sampled plant); sensors: sensors.SensorModel; noise (T, S)
        unit samples, one per period (the setpoints' noise track)."""
        p, cp = blocks.plant, blocks.plant.plant
        ns, nc, n_arr, n_mod = blocks.n_s, blocks.n_c, cp.C_arrays.shape[0], cp.C_modal.shape[0]
        super().__init__(design, hardware, [("force_command", lambda m: m.n_forces),
                                            ("plant_outputs", ns + n_arr + n_mod), ("setpoints", ns + 2 * nc)],
                         [("wrench", lambda m: m.n_wrench), ("telemetry", lambda m: ns + 2 * nc + m.n_wrench + 3 * m.n_phases),
                          ("measurements", ns)],
                         [("amplifier", lambda m: 2 * m.n_phases)])
        ahead = cp.C_sensors @ p.Ad  # (S, nx) on x = [eta, eta' (the C_modal rows), sensor states (C_sensors rows)]
        predict = np.zeros((ns, ns + n_arr + n_mod))
        predict[:, :ns] = ahead[:, n_mod:]
        predict[:, ns + n_arr:] = ahead[:, :n_mod]
        self._readout = (predict, np.ascontiguousarray(cp.C_sensors @ p.Bd_wrench), cp.C_sensors @ p.gd)
        self._sensors = (sensors.noise_rms, sensors.low, sensors.high, sensors.resolution)
        self._noise, self._dt = np.asarray(noise, float), blocks.dt
        self._motion = slice(ns, ns + n_arr)
        self._tel = np.empty(ns + 2 * nc + self.model.n_wrench + 3 * self.model.n_phases)  # the logged row
        self._m, self._sp = self._tel[:ns], self._tel[ns:ns + 2 * nc]  # views: written in place each period
        self._step = _ChainStep(self.model, self._tel[ns + 2 * nc:])

    def _update(self, context, state):
        g = self._groups
        force, outputs, setpoints = (port.Eval(context) for port in self._inputs)
        held = context.get_discrete_state(g["wrench"]).get_value()  # the wrench over [t_k, t_k+1)
        amp = context.get_discrete_state(g["amplifier"]).get_value()
        t = context.get_time()
        k = min(int(round(t / self._dt)) + 1, len(self._noise) - 1)
        predicted_readout(outputs, held, *self._readout, self._noise[k], *self._sensors, self._m)
        self._sp[:] = setpoints[len(self._m):]  # reference and feedforward (the noise part is not logged)
        w, _, new = self._step(force, outputs[self._motion], amp, t)
        state.set_value(g["wrench"], w)
        state.set_value(g["telemetry"], self._tel)
        state.set_value(g["measurements"], self._m)
        state.set_value(g["amplifier"], new)

    set_steady_state = ActuatorChain.set_steady_state

    def set_readout(self, context, readings, reference, feedforward):
        """Start with the read-out of the sensor readings (S,) (noise sample 0) held, and the telemetry's
        controller part [measurements, reference, feedforward] (call after set_steady_state)."""
        g = self._groups
        m = np.empty(len(readings))
        readout(np.asarray(readings, float), self._noise[0], *self._sensors, m)
        context.SetDiscreteState(g["measurements"], m)
        tel = context.get_discrete_state(g["telemetry"]).get_value().copy()
        head = np.concatenate((m, reference, feedforward))
        tel[:len(head)] = head
        context.SetDiscreteState(g["telemetry"], tel)
