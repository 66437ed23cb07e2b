"""APEX PA12 current amplifiers: an analog PI current loop around each phase coil's R-L with back-EMF.

Per phase (SI units): L di/dt = v - R i - e,  v = sat_V(Kp (r - i) + Ki x),  dx/dt = r - i,
with Kp = L w_c and Ki = R w_c, so that the PI zero cancels the coil pole and the unsaturated closed
loop is i / r = w_c / (s + w_c) (w_c = hardware.amplifier.current_loop_bandwidth). The command r is
clamped to +-current_limit, the output voltage to +-voltage_limit, and the PA12's current limit holds
|i| <= current_limit; while a limit binds the integrator is frozen (anti-windup).

Discretization over one controller period T (the closed loop's 1/w_c = 53 us is shorter than T):
r and e are held over the period (zero-order hold). Without saturation the period is advanced with the
exact exponential of the linear closed loop. The voltage and current are checked on a grid of
`substeps` instants; where a limit would bind, the period is instead advanced in `substeps` steps,
each exact for its regime (linear loop, or R-L at the limit voltage with the integrator frozen), the
regime being decided at the start of each sub-step.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

SUBSTEPS = 10  # per controller period: 10 us at 10 kHz


@dataclass(frozen=True)
class CurrentLoop:
    resistance: float  # Ohm
    inductance: float  # H
    kp: float  # V/A
    ki: float  # V/(A s)
    voltage_limit: float
    current_limit: float
    period: float
    substeps: int
    full: np.ndarray  # (4, 4): row [i, x, r, e] -> [i, x, v] one period later and the period-average
    #                  current (exact, linear loop)
    probe: np.ndarray  # (4, 2 (n + 1)): [i, x, r, e] -> v, then i, at the n + 1 sub-step instants
    step: np.ndarray  # (4, 2): [i, x, r, e] -> [i, x] one sub-step later (exact, linear loop)
    decay: float  # exp(-R h / L) over one sub-step


def _zoh(a, b, t):
    """Exact zero-order-hold map over t as a (4, 2) right factor: [s, u] @ map = s(t)."""
    n, m = a.shape[0], b.shape[1]
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = a, b
    e = expm(aug * t)
    return np.vstack((e[:n, :n].T, e[:n, n:].T))


def current_loop(resistance, inductance, amplifier, period, substeps=SUBSTEPS):
    """PI gains and the exact transition maps of one phase's current loop (see module docstring)."""
    r, ind = resistance, inductance
    kp, ki = ind * amplifier.current_loop_bandwidth, r * amplifier.current_loop_bandwidth
    a = np.array([[-(kp + r) / ind, ki / ind], [-1.0, 0.0]])  # state [i, x]
    b = np.array([[kp / ind, -1.0 / ind], [1.0, 0.0]])  # input [r, e]
    volt = np.array([-kp, ki])  # v = [-kp, ki] . [i, x] + kp r
    direct = np.array([0.0, 0.0, kp, 0.0])
    h = period / substeps
    maps = [_zoh(a, b, j * h) for j in range(substeps + 1)]
    probe = np.column_stack([m @ volt + direct for m in maps] + [m[:, 0] for m in maps])
    # period average of i: augment the state with its integral (z' = i) and sample z(T) / T exactly
    a3 = np.zeros((3, 3))
    a3[:2, :2], a3[2, 0] = a, 1.0
    average = _zoh(a3, np.vstack((b, np.zeros((1, 2)))), period)[:, 2] / period
    average = np.delete(average, 2)  # rows [i, x, r, e] (the integral starts at zero)
    full = np.column_stack((maps[-1], maps[-1] @ volt + direct, average))
    return CurrentLoop(r, ind, kp, ki, amplifier.voltage_limit, amplifier.current_limit, period, substeps,
                       full, probe, maps[1], float(np.exp(-r * h / ind)))


def amplifier_step(loop, current, integral, command, emf):
    """Advance the phases (arrays of any equal shape) by one period.

    Returns (current, integral, voltage at the period's end, saturated, average current over the
    period): saturated is 1.0 where the command was clamped, or the voltage or current limit bound
    during the period. The average (exact in the linear regime, trapezoidal over the sub-steps when a
    limit binds) is the force-equivalent current of the period: the plant holds forces per period.
    """
    lim_i, lim_v = loop.current_limit, loop.voltage_limit
    r = np.clip(command, -lim_i, lim_i)
    z = np.stack((current, integral, r, emf), axis=-1)
    n = loop.substeps + 1
    probe = np.abs(z @ loop.probe)
    clamped = r != command
    if probe[..., :n].max() <= lim_v and probe[..., n:].max() <= lim_i:
        out = z @ loop.full
        return out[..., 0], out[..., 1], out[..., 2], clamped.astype(float), out[..., 3]
    i, x, saturated = np.asarray(current, float), np.asarray(integral, float), clamped
    total = 0.5 * i
    for _ in range(loop.substeps):
        v = loop.kp * (r - i) + loop.ki * x
        over = np.abs(v) > lim_v
        linear = np.stack((i, x, r, emf), axis=-1) @ loop.step
        held = (np.clip(v, -lim_v, lim_v) - emf) / loop.resistance  # R-L steady current at the limit
        i_next = np.where(over, held + (i - held) * loop.decay, linear[..., 0])
        limited = np.abs(i_next) > lim_i
        x = np.where(over | limited, x, linear[..., 1])
        i = np.clip(i_next, -lim_i, lim_i)
        total = total + i
        saturated = saturated | over | limited
    v = np.clip(loop.kp * (r - i) + loop.ki * x, -lim_v, lim_v)
    return i, x, v, saturated.astype(float), (total - 0.5 * i) / loop.substeps


def closed_loop_ss(loop, phases):
    """Unsaturated closed current loops as a discrete state space at loop.period, current command ->
    current, for `phases` independent phases: x = [i_1, x_1, i_2, x_2, ...], y = currents (A, B, C, D)."""
    eye = np.eye(phases)
    return (np.kron(eye, loop.full[:2, :2].T), np.kron(eye, loop.full[2:3, :2].T),
            np.kron(eye, [[1.0, 0.0]]), np.zeros((phases, phases)))


def pipeline_ss(loop, channels, delay_samples=1):
    """The amplifiers' linear regime as the sampled actuator pipeline of `channels` channels, (A, B, C, D)
    at loop.period; with delay_samples = 1 exactly what systems.actuators.ActuatorChain computes without
    limits: the command u_k computed at sample k drives the loop over [t_{k+1}, t_{k+2}) (one sample of
    computation delay) and the output held over that period is its average current. State per channel
    after update k: [i(t_{k+2}), x(t_{k+2}), average over [t_{k+1}, t_{k+2})]; y = the average (D = 0).
    delay_samples = 0 (the paper's analysis: sampling only) applies u_k over [t_k, t_{k+1}) at once:
    states [i, x] at t_{k+1}, y = the average of [t_k, t_{k+1}) with D != 0.
    """
    F = loop.full  # out = [i, x, r, e] @ full -> [i_end, x_end, v_end, i_average]
    if delay_samples == 1:
        A1 = np.array([[F[0, 0], F[1, 0], 0.0], [F[0, 1], F[1, 1], 0.0], [F[0, 3], F[1, 3], 0.0]])
        B1 = np.array([[F[2, 0]], [F[2, 1]], [F[2, 3]]])
        C1, D1 = np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 1))
    elif delay_samples == 0:
        A1 = np.array([[F[0, 0], F[1, 0]], [F[0, 1], F[1, 1]]])
        B1 = np.array([[F[2, 0]], [F[2, 1]]])
        C1, D1 = np.array([[F[0, 3], F[1, 3]]]), np.array([[F[2, 3]]])
    else:
        raise ValueError("delay_samples must be 0 or 1")
    eye = np.eye(channels)
    return np.kron(eye, A1), np.kron(eye, B1), np.kron(eye, C1), np.kron(eye, D1)
