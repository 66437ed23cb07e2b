"""Per-channel tuning, paper eq. (8): K_p and the target bandwidth w_bw "are determined such that the
control bandwidth is maximized while satisfying ||S_k||inf <= 2".

For a target w_bw the Table 1 rules fix w_i, w_d, w_lp and z_lp; K_p = g / |P_kk(w_bw) C_1(w_bw)| with
g = 1 putting the 0 dB crossover at w_bw (Butler 2011). Both w_bw and g are searched (a log grid, then two
zoomed grids): with sampling and delay the best crossover lies somewhat below w_bw, where the low-pass
lags less (measured on the default hardware: ~85 Hz at g ~0.7 against ~46 Hz at g = 1, both Ms <= 2).
The bandwidth is the loop's 0 dB crossover near w_bw (frequency.bandwidth). Sensitivity peaks are evaluated on
frequency.frequency_grid (densified at every resonance), including sampling, the computation delay and the
sensor and current-loop bandwidths; stability is checked from the SISO closed-loop eigenvalues (a peak
bound alone does not imply stability).
"""
from __future__ import annotations

import numpy as np

from ..errors import ModelError
from .frequency import bandwidth, frequency_grid
from .siso import PID, discrete_state_space, unit_gain_response

GAIN_FACTORS = np.geomspace(0.4, 1.6, 25)


def siso_closed_loop_radius(plant_ss, pid, dt):
    """Spectral radius of the SISO loop (plant_ss in feedback with the digital PID)."""
    Ap, Bp, Cp, _ = plant_ss
    Ac, Bc, Cc, Dc = discrete_state_space(pid, dt)
    n, m = Ap.shape[0], Ac.shape[0]
    A = np.zeros((n + m, n + m))
    A[:n, :n] = Ap - Bp @ Dc @ Cp
    A[:n, n:] = Bp @ Cc
    A[n:, :n] = -Bc @ Cp
    A[n:, n:] = Ac
    return float(np.abs(np.linalg.eigvals(A)).max())


def tune_channel(blocks, k, ms_max, omega):
    """Tuned PID for channel k (None if nothing is feasible) and a small report."""
    dt = blocks.dt
    plant_ss = blocks.channel_plant(k)
    P = blocks.channel_response(k, omega)
    best = {"bandwidth": 0.0}

    def consider(wbw_grid, g_grid):
        P_bw = blocks.channel_response(k, wbw_grid)
        for wbw, pb in zip(wbw_grid, P_bw):
            C1 = unit_gain_response(wbw, omega, dt)
            k1 = 1.0 / abs(pb * unit_gain_response(wbw, np.array([wbw]), dt)[0])
            L1 = C1 * P
            for g in g_grid:
                L = g * k1 * L1
                ms = float(np.abs(1.0 / (1.0 + L)).max())
                if ms > ms_max:
                    continue
                bw = bandwidth(omega, L, wbw)
                if bw <= best["bandwidth"]:
                    continue
                pid = PID(g * k1, wbw)
                if siso_closed_loop_radius(plant_ss, pid, dt) < 1.0:
                    best.update(bandwidth=bw, pid=pid, ms=ms, g=g)

    top = 0.45 * np.pi / dt
    consider(np.geomspace(2 * np.pi * 5.0, top, 90), GAIN_FACTORS)
    for span in (1.08, 1.02):  # zoom around the best point
        if "pid" not in best:
            break
        w0, g0 = best["pid"].omega_bw, best["g"]
        consider(np.minimum(np.geomspace(w0 / span, w0 * span, 9), top), np.geomspace(g0 / span, g0 * span, 9))
    if "pid" not in best:
        return None, {"channel": blocks.channels[k], "feasible": False,
                      "reason": f"no bandwidth up to {top / 2 / np.pi:.0f} Hz meets ||S||inf <= {ms_max} "
                                "with a stable loop"}
    pid = best["pid"]
    return pid, {"channel": blocks.channels[k], "feasible": True, "bandwidth": best["bandwidth"],
                 "omega_bw": pid.omega_bw, "kp": pid.kp, "gain_factor": best["g"], "ms": best["ms"]}


def tune_all(blocks, ms_max):
    """Tune every channel of a LoopBlocks (with placeholder controllers); returns (pids, reports)."""
    omega = frequency_grid(blocks)
    pids, reports = [], []
    for k in range(blocks.n_c):
        pid, rep = tune_channel(blocks, k, ms_max, omega)
        if pid is None:
            raise ModelError(blocks.design.path, f"control.max_sensitivity (channel {blocks.channels[k]})",
                             ms_max, rep["reason"])
        pids.append(pid)
        reports.append(rep)
    return pids, reports
