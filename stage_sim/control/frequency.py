"""Frequency-domain figures of sampled loops: responses, grids, margins and bandwidth (plain numpy).

Used by the tuning (control.tuning) and the analysis (control.loops); tested against python-control on
textbook loops and on the exported stage loops.
"""
from __future__ import annotations

import numpy as np


def ss_response(ss, omega, dt):
    """Frequency response of a SISO discrete (A, B, C, D) at z = e^{jwT}."""
    A, B, C, D = ss
    z = np.exp(1j * np.asarray(omega) * dt)
    n = A.shape[0]
    X = np.linalg.solve(z[:, None, None] * np.eye(n) - A, np.broadcast_to(B, (len(z), n, 1)))
    return (C @ X)[:, 0, 0] + D[0, 0]


def frequency_grid(blocks, n=1500):
    """Log grid to Nyquist, densified around every flexible resonance (peaks are 2 zeta w wide)."""
    nyq = np.pi / blocks.dt
    w = np.geomspace(2 * np.pi * 0.5, 0.999 * nyq, n)
    p = blocks.plant.plant
    extra = [wr * (1 + zeta * f) for wr, zeta in zip(p.omegas, p.damping_ratios) if wr < nyq
             for f in (-3, -2, -1, -0.5, 0, 0.5, 1, 2, 3)]
    return np.unique(np.concatenate([w, np.clip(extra, w[0], w[-1])]))


# ----------------------------------------------------------------------------------------------
def margins(omega, L):
    """Robustness figures of a loop gain L(e^{jwT}) on a grid omega (rad/s).

    Ms = max |1/(1 + L)|; phase margin at each 0 dB crossover (the smallest is reported); gain margins
    at the phase crossovers (Im L = 0, Re L < 0): the upper margin is the smallest gain increase that
    reaches -1 (from crossings with |L| < 1), the lower margin the largest decrease (from crossings with
    |L| > 1, conditionally stable loops such as PID on a double integrator); as ratios.
    """
    mag = np.abs(L)
    ms = float(np.abs(1.0 / (1.0 + L)).max())
    crossovers, pms = [], []
    for i in np.flatnonzero(np.diff(np.sign(mag - 1.0)) != 0):
        t = -np.log(mag[i]) / (np.log(mag[i + 1]) - np.log(mag[i]))
        crossovers.append(float(omega[i] * (omega[i + 1] / omega[i]) ** t))
        Lc = L[i] * (L[i + 1] / L[i]) ** t
        pms.append(float(np.degrees(np.pi - abs(np.angle(Lc)))))
    upper, lower = np.inf, 0.0
    im = L.imag
    for i in np.flatnonzero(np.sign(im[:-1]) != np.sign(im[1:])):
        t = im[i] / (im[i] - im[i + 1])
        re = L[i].real + t * (L[i + 1].real - L[i].real)
        if re < 0:
            g = 1.0 / abs(re)
            if g > 1:
                upper = min(upper, g)
            else:
                lower = max(lower, g)
    return {"ms": ms, "crossovers": crossovers, "phase_margin_deg": min(pms, default=np.inf),
            "gain_margin": float(upper), "lower_gain_margin": float(lower)}


def bandwidth(omega, L, omega_bw):
    """Control bandwidth (rad/s): the highest downward 0 dB crossover of |L| within [w_bw/4, 4 w_bw]
    (the PID's crossover; the integrator region below and resonance peaks far above are not it)."""
    mag = np.abs(L)
    down = np.flatnonzero((mag[:-1] >= 1.0) & (mag[1:] < 1.0))
    best = 0.0
    for i in down:
        t = -np.log(mag[i]) / (np.log(mag[i + 1]) - np.log(mag[i]))
        wc = omega[i] * (omega[i + 1] / omega[i]) ** t
        if omega_bw / 4 <= wc <= 4 * omega_bw:
            best = max(best, wc)
    return float(best)
