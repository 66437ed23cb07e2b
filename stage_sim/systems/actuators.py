"""Drake adapters for the planar-motor actuators: commutation, PA12 amplifiers, Halbach forces.

Timing (one sample of computation delay): the force command computed from the measurements
at t_k is commutated with the array positions of t_k and drives the current loops over
[t_{k+1}, t_{k+2}); the force held over that period is Gamma i_avg, the force per amp times the period's
average phase currents (the plant holds forces per period). `ActuatorChain` does all of it in one
discrete update (the simulation's actuator block); `Commutation` and `HalbachActuators` are feed-through
blocks and `PA12Amplifiers` is the discrete, delaying one, for users composing their own diagrams (the
only difference: HalbachActuators uses the live array position instead of the one latched at t_k).

Ports (named; sizes from the design's A arrays, signal names in stage_sim.instruments): force channels
(2A: thrust and vertical force of each array); array_motion (6A) = array-centre displacements dx, dy, dz
of every array, then their velocities, stage frame (m, m/s); currents (3A) = the phases of every array.
The physics is stage_sim.magnetics and stage_sim.amplifier; ActuatorModel only precomputes it for a
fast step.
"""
from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from ..amplifier import amplifier_step, current_loop
from ..instruments import motion_indices
from ..magnetics import build_motor, force_per_amp


class ActuatorModel:
    """The four corner actuators of a design on its hardware, precomputed for one step per period.

    Inside the travel (every coil leg under its array) the force per amp is the exact harmonic series
    Gamma(x, g) = sum_n exp(-n k g) (P_n cos n k x + Q_n sin n k x) of magnetics.force_per_amp, whose 2 x 3
    coefficient matrices are fitted once (residual checked to 1e-9); outside it force_per_amp is called.
    """

    def __init__(self, design, hardware):
        m = self.motor = build_motor(design, hardware)
        self.period = hardware.sampling.period
        self.loop = current_loop(m.resistance, m.inductance, hardware.amplifier, self.period)
        self.n_arrays = na = len(design.arrays)
        self.n_forces, self.n_phases, self.n_motion = 2 * na, 3 * na, 6 * na
        self._position, self._vertical = motion_indices(design)
        self._velocity = np.column_stack(motion_indices(design)) + 3 * na  # (A, 2): thrust-axis, vertical rates
        self._nk = m.orders * m.wavenumber
        self._half_travel = m.travel / 2
        x = np.linspace(-1, 1, 4 * len(m.orders) + 3) * self._half_travel
        gamma = force_per_amp(m, x, np.zeros_like(x)).reshape(len(x), 6)
        z = np.exp(1j * np.outer(x, self._nk))
        basis = np.column_stack([z.real, z.imag])[:, np.argsort(np.r_[0:2 * len(m.orders):2, 1:2 * len(m.orders):2])]
        self._coef, *_ = np.linalg.lstsq(basis, gamma, rcond=None)  # rows interleaved [cos_n, sin_n]
        scale = np.abs(gamma).max()
        self._fast = self._half_travel > 0 and np.abs(basis @ self._coef - gamma).max() < 1e-9 * scale
        # fundamental (infinite array) for the commutation: Gamma_1 = exp(-k g) [cos kx, sin kx] @ park
        A, B = m.park.reshape(2, 2, 3)
        gram = [A @ A.T, B @ B.T, A @ B.T + B @ A.T]
        kappa = gram[0][0, 0]
        self._balanced = all(np.allclose(g, kappa * np.eye(2) * (i < 2), atol=1e-8 * kappa) for i, g in enumerate(gram))
        self._kappa = kappa

    def coordinates(self, motion):
        """(thrust-axis position (A,), gap (A,)) of the arrays from array_motion."""
        return motion[self._position], self.motor.nominal_gap + motion[self._vertical]

    def _harmonics(self, x, gap):
        return np.exp(np.outer(x, 1j * self._nk) - np.outer(gap, self._nk))  # (4, H): e^{-nkg} e^{i nkx}

    def gamma(self, x, gap, harmonics=None):
        """Force per amp (A, 2, 3) of the full model at the arrays' positions."""
        if not self._fast or np.abs(x).max() > self._half_travel:
            return force_per_amp(self.motor, x, gap)
        z = self._harmonics(x, gap) if harmonics is None else harmonics
        return (z.view(float) @ self._coef).reshape(-1, 2, 3)

    def commutation(self, force_command, x, gap, harmonics=None):
        """Phase currents (3A,): inverse Park on the fundamental, i = Gamma_1^+ F (magnetics.commutate)."""
        z = self._harmonics(x, gap) if harmonics is None else harmonics
        g1 = (np.ascontiguousarray(z[:, 0]).view(float).reshape(-1, 2) @ self.motor.park).reshape(-1, 2, 3)
        f = force_command.reshape(-1, 2, 1)
        if self._balanced:  # Gamma_1 Gamma_1^T = kappa exp(-2kg) I for phases 120 degrees apart
            return (np.swapaxes(g1, 1, 2) @ f).ravel() / np.repeat(self._kappa * np.abs(z[:, 0]) ** 2, 3)
        g1t = np.swapaxes(g1, 1, 2)
        return (g1t @ np.linalg.solve(g1 @ g1t, f)).ravel()

    def emf(self, gamma, motion):
        """Back-EMF per phase (3A,) = Gamma^T v (reciprocity)."""
        return (np.swapaxes(gamma, 1, 2) @ motion[self._velocity][:, :, None]).ravel()

    @staticmethod
    def forces(gamma, currents):
        return (gamma @ currents.reshape(-1, 3, 1)).ravel()

    def step(self, force_command, motion, current, integral):
        """One period of the fused chain: (forces, average currents, voltages, saturated, current, integral)."""
        x, gap = self.coordinates(motion)
        z = self._harmonics(x, gap)
        gamma = self.gamma(x, gap, z)
        command = self.commutation(force_command, x, gap, z)
        current, integral, voltage, saturated, average = amplifier_step(
            self.loop, current, integral, command, self.emf(gamma, motion))
        return self.forces(gamma, average), average, voltage, saturated, current, integral

    def kernel_args(self):
        """Constants of kernels.chain_step (None when it does not apply: unbalanced winding)."""
        if not (self._fast and self._balanced):
            return None
        lp = self.loop
        return (self._position, self._vertical, self._nk, self._coef, self.motor.park, self._kappa,
                self.motor.nominal_gap, self._half_travel, lp.full, lp.probe, lp.step, lp.decay, lp.kp, lp.ki,
                lp.resistance, lp.current_limit, lp.voltage_limit, lp.substeps)

    def steady_state(self, forces, motion=None):
        """Amplifier state (current, integral) holding `forces` (2A,) at rest, at the array positions of
        `motion` (6A, default: the set point)."""
        x, gap = self.coordinates(np.zeros(self.n_motion) if motion is None else np.asarray(motion, float))
        current = self.commutation(np.asarray(forces, float), x, gap)
        return current, self.loop.resistance / self.loop.ki * current  # v = R i: Ki x = R i at rest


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
    """force_command (2A) + array_motion (6A) -> current_command (3A): inverse Park per array, feed-through."""

    def __init__(self, design, hardware):
        super().__init__()
        m = self.model = ActuatorModel(design, hardware)
        self._force = self.DeclareVectorInputPort("force_command", m.n_forces)
        self._motion = self.DeclareVectorInputPort("array_motion", m.n_motion)
        self.DeclareVectorOutputPort("current_command", BasicVector(m.n_phases), self._calc)

    def _calc(self, context, output):
        x, gap = self.model.coordinates(self._motion.Eval(context))
        output.SetFromVector(self.model.commutation(self._force.Eval(context), x, gap))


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
        x, gap = m.coordinates(motion)
        current, integral, voltage, saturated, average = amplifier_step(
            m.loop, state.get_value(3), state.get_value(4), command, m.emf(m.gamma(x, gap), motion))
        for group, value in enumerate((average, voltage, saturated, current, integral)):
            state.set_value(group, value)

    def set_steady_state(self, context, forces, motion=None):
        """Start holding `forces` (2A,) at rest (amplifier states consistent with the held currents)."""
        current, integral = self.model.steady_state(forces, motion)
        zero = np.zeros(self.model.n_phases)
        for group, value in enumerate((current, zero, zero, current, integral)):
            context.SetDiscreteState(group, value)


class HalbachActuators(LeafSystem):
    """currents (3A) + array_motion (6A) -> forces (2A) = Gamma(position, gap) i, feed-through."""

    def __init__(self, design, hardware):
        super().__init__()
        m = self.model = ActuatorModel(design, hardware)
        self._currents = self.DeclareVectorInputPort("currents", m.n_phases)
        self._motion = self.DeclareVectorInputPort("array_motion", m.n_motion)
        self.DeclareVectorOutputPort("forces", BasicVector(m.n_forces), self._calc)

    def _calc(self, context, output):
        x, gap = self.model.coordinates(self._motion.Eval(context))
        output.SetFromVector(self.model.forces(self.model.gamma(x, gap), self._currents.Eval(context)))


class ActuatorChain(_Discrete):
    """Commutation, PA12Amplifiers and HalbachActuators in one discrete update (one Python callback).

    force_command (2A) + array_motion (6A) -> forces (2A) and telemetry (2A + 9A: the forces, period-average
    currents, end-of-period voltages, saturation flags; names in `telemetry_names`), held over the period
    after the update.
    """

    def __init__(self, design, hardware):
        from ..instruments import telemetry_names

        tel = (lambda m: m.n_forces + 3 * m.n_phases)
        super().__init__(design, hardware, [("force_command", lambda m: m.n_forces),
                                            ("array_motion", lambda m: m.n_motion)],
                         [("forces", lambda m: m.n_forces), ("telemetry", tel)],
                         [("amplifier", lambda m: 2 * m.n_phases)])
        self.telemetry_names = telemetry_names(design)
        self._kernel = self.model.kernel_args()
        m = self.model
        self._out = (np.empty(m.n_forces), np.empty(tel(m)), np.empty(2 * m.n_phases))
        self._force, self._motion = self._inputs
        if self._kernel is not None:
            from .kernels import chain_step

            self._step = chain_step

    def _update(self, context, state):
        force, motion = self._force.Eval(context), self._motion.Eval(context)
        amp = context.get_discrete_state(2).get_value()
        f, tel, new = self._out
        if self._kernel is None or not self._step(force, motion, amp, f, tel, new, *self._kernel):
            n = self.model.n_phases
            f, average, voltage, saturated, current, integral = self.model.step(force, motion, amp[:n], amp[n:])
            tel = np.concatenate((f, average, voltage, saturated))
            new = np.concatenate((current, integral))
        state.set_value(0, f)
        state.set_value(1, tel)
        state.set_value(2, new)

    def set_steady_state(self, context, forces, motion=None):
        """Start holding `forces` (2A,) at rest at the arrays' positions in `motion` (6A)."""
        m = self.model
        current, integral = m.steady_state(forces, motion)
        x, gap = m.coordinates(np.zeros(m.n_motion) if motion is None else np.asarray(motion, float))
        held = m.forces(m.gamma(x, gap), current)  # what those currents give through the full force map
        context.SetDiscreteState(0, held)
        context.SetDiscreteState(1, np.concatenate((held, current, np.zeros(2 * m.n_phases))))
        context.SetDiscreteState(2, np.concatenate((current, integral)))
