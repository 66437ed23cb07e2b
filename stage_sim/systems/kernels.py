"""Per-step kernels of the two Python blocks of the loop, compiled with numba (JIT, cached on disk).

numpy's per-call overhead on these few-element arrays costs ~50 us per 100 us controller period;
the kernels evaluate the very same equations in ~1 us each.

`chain_step`, the fused actuator step (commutation -> PA12 -> Halbach) of ActuatorModel.step: the harmonic force series fitted from
magnetics.force_per_amp, the fundamental inverse Park of magnetics.commutate, back-EMF Gamma^T v, and
amplifier.amplifier_step (probe check, exact linear period map, sub-stepped saturation), all from
coefficients computed by those functions (tests/test_actuator_systems.py checks equality). Positions
outside the travel return ok = False and the caller uses the numpy path.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def chain_step(force, motion, amp, out_force, out_telemetry, out_amp,
               pos_idx, vert_idx, nk, coef, park, kappa, gap0, half_travel,
               full, probe, step, decay, kp, ki, resistance, lim_i, lim_v, substeps):
    """One controller period for the A arrays (A = len(pos_idx)); writes the forces (2A), the telemetry
    (forces 2A, period-average currents 3A, end-of-period voltages 3A, saturation flags 3A) and the
    amplifier state (currents 3A, integrals 3A); returns False if any array is outside the travel (then
    nothing is written). Motion: displacements 3A then velocities 3A."""
    H = nk.shape[0]
    na = pos_idx.shape[0]
    nph, nf = 3 * na, 2 * na
    v_off, c_off, v_tel, s_tel = 3 * na, nf, nf + nph, nf + 2 * nph
    gamma = np.empty((na, 2, 3))
    command = np.empty(nph)
    emf = np.empty(nph)
    for a in range(na):
        x = motion[pos_idx[a]]
        if abs(x) > half_travel:
            return False
        gap = gap0 + motion[vert_idx[a]]
        for j in range(6):
            gamma[a, j // 3, j % 3] = 0.0
        g1 = np.zeros(6)
        for h in range(H):
            e = math.exp(-nk[h] * gap)
            c, s = e * math.cos(nk[h] * x), e * math.sin(nk[h] * x)
            for j in range(6):
                gamma[a, j // 3, j % 3] += c * coef[2 * h, j] + s * coef[2 * h + 1, j]
            if h == 0:
                for j in range(6):
                    g1[j] = c * park[0, j] + s * park[1, j]
                norm2 = c * c + s * s
        ft, fz = force[2 * a], force[2 * a + 1]
        vt, vz = motion[pos_idx[a] + v_off], motion[vert_idx[a] + v_off]
        for p in range(3):
            command[3 * a + p] = (g1[p] * ft + g1[3 + p] * fz) / (kappa * norm2)
            emf[3 * a + p] = gamma[a, 0, p] * vt + gamma[a, 1, p] * vz
    # amplifier_step: probe the voltage and current on the sub-step grid of the linear loop
    n = substeps + 1
    linear = True
    r = np.empty(nph)
    clamped = np.zeros(nph)
    for p in range(nph):
        r[p] = min(max(command[p], -lim_i), lim_i)
        if r[p] != command[p]:
            clamped[p] = 1.0
        z0, z1, z2, z3 = amp[p], amp[nph + p], r[p], emf[p]
        for j in range(2 * n):
            v = z0 * probe[0, j] + z1 * probe[1, j] + z2 * probe[2, j] + z3 * probe[3, j]
            if (j < n and abs(v) > lim_v) or (j >= n and abs(v) > lim_i):
                linear = False
    average = np.empty(nph)
    if linear:
        for p in range(nph):
            z0, z1, z2, z3 = amp[p], amp[nph + p], r[p], emf[p]
            out_amp[p] = z0 * full[0, 0] + z1 * full[1, 0] + z2 * full[2, 0] + z3 * full[3, 0]
            out_amp[nph + p] = z0 * full[0, 1] + z1 * full[1, 1] + z2 * full[2, 1] + z3 * full[3, 1]
            out_telemetry[v_tel + p] = z0 * full[0, 2] + z1 * full[1, 2] + z2 * full[2, 2] + z3 * full[3, 2]
            average[p] = z0 * full[0, 3] + z1 * full[1, 3] + z2 * full[2, 3] + z3 * full[3, 3]
            out_telemetry[s_tel + p] = clamped[p]
    else:
        for p in range(nph):
            i, xi, sat = amp[p], amp[nph + p], clamped[p] > 0
            total = 0.5 * i
            for _ in range(substeps):
                v = kp * (r[p] - i) + ki * xi
                over = abs(v) > lim_v
                lin_i = i * step[0, 0] + xi * step[1, 0] + r[p] * step[2, 0] + emf[p] * step[3, 0]
                lin_x = i * step[0, 1] + xi * step[1, 1] + r[p] * step[2, 1] + emf[p] * step[3, 1]
                held = (min(max(v, -lim_v), lim_v) - emf[p]) / resistance
                i_next = held + (i - held) * decay if over else lin_i
                limited = abs(i_next) > lim_i
                if not (over or limited):
                    xi = lin_x
                i = min(max(i_next, -lim_i), lim_i)
                total += i
                sat = sat or over or limited
            out_amp[p], out_amp[nph + p] = i, xi
            out_telemetry[v_tel + p] = min(max(kp * (r[p] - i) + ki * xi, -lim_v), lim_v)
            average[p] = (total - 0.5 * i) / substeps
            out_telemetry[s_tel + p] = 1.0 if sat else 0.0
    for a in range(na):
        for f in range(2):
            acc = 0.0
            for p in range(3):
                acc += gamma[a, f, p] * average[3 * a + p]
            out_force[2 * a + f] = acc
            out_telemetry[2 * a + f] = acc
    for p in range(nph):
        out_telemetry[c_off + p] = average[p]
    return True


@njit(cache=True)
def readout(y, w, sigma, low, high, resolution, out):
    """sensors.SensorModel.read(y + sigma w): clip to the measuring range, quantize to the resolution."""
    for i in range(y.shape[0]):
        v = min(max(y[i] + sigma[i] * w[i], low[i]), high[i])
        out[i] = np.round(v / resolution[i]) * resolution[i]
