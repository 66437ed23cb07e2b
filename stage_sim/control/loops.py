"""The sampled closed loop as block state spaces, and its analysis.

`loop_blocks` is the single builder of the loop: the sampled plant (with sensor bandwidth), the
actuator pipeline (computation delay + closed current loop), T_y, the controller bank and T_u. The Drake
diagram (stage_sim.diagram) is wired from these very matrices, and the analysis here (SISO loop gains
L_k = [T_y P T_u]_kk C_k with sampling and delay, margins, and the MIMO closed-loop eigenvalues with all
the cross-coupling) uses them too: what is analyzed is the loop that is simulated (tests compare a
Drake simulation of the linear diagram with the closed-loop matrix to round-off).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import block_diag

from ..plant import build_plant, discretize, zoh
from .decoupling import channel_names, decoupling
from .siso import PID, digital_response, discrete_state_space


def actuator_pipeline(design, hardware):
    """(A, B, C, D) of one force channel's actuator pipeline in its linear regime (amplifier.pipeline_ss):
    hardware.sampling.delay_samples of computation delay (1: DESIGN.md; 0: the paper's sampling-only
    analysis), then the PA12 current loop of the design's motor, the period-average current held;
    commutation and the fundamental Halbach force map compose to the identity, so forces follow force
    commands through the same dynamics as the currents."""
    from ..amplifier import current_loop, pipeline_ss
    from ..magnetics import build_motor

    motor = build_motor(design, hardware)
    loop = current_loop(motor.resistance, motor.inductance, hardware.amplifier, hardware.sampling.period)
    delay = hardware.sampling.delay_samples
    if delay not in (0, 1):
        from ..errors import ModelError

        raise ModelError(hardware.path, "sampling.delay_samples", delay, "0 (analysis and linear "
                         "simulation only) or 1 (DESIGN.md default)")
    return pipeline_ss(loop, 1, delay)


@dataclass(frozen=True)
class LoopBlocks:
    design: object
    hardware: object
    dt: float
    plant: object  # plant.DiscretePlant
    T_y: np.ndarray  # (n_c, 7)
    T_u: np.ndarray  # (8, n_c)
    channels: tuple
    controllers: tuple  # PID per channel
    actuator: tuple  # (A, B, C, D) of one channel's pipeline
    tuning: tuple = field(default=())  # per-channel tuning reports

    @property
    def n_c(self):
        return len(self.channels)

    @property
    def sensor_names(self) -> tuple:
        """Names of the sensor readings, in the order of T_y's columns."""
        from ..plant import SENSOR_NAMES

        return SENSOR_NAMES

    @property
    def force_names(self) -> tuple:
        """Names of the force channels, in the order of T_u's rows."""
        from ..plant import FORCE_CHANNELS

        return FORCE_CHANNELS

    def controller_bank(self):
        """Block-diagonal discrete (A, B, C, D) of the SISO controllers."""
        parts = [discrete_state_space(c, self.dt) for c in self.controllers]
        return tuple(block_diag(*[p[i] for p in parts]) for i in range(4))

    def actuator_bank(self):
        return tuple(block_diag(*[m] * 8) for m in self.actuator)

    def closed_loop_matrix(self):
        """A_cl of x = [plant, actuators, controllers] with zero references (MIMO, all coupling)."""
        p = self.plant
        Aa, Ba, Ca, Da = self.actuator_bank()
        Ac, Bc, Cc, Dc = self.controller_bank()
        Cs = p.plant.C_sensors
        E = -self.T_y @ Cs  # e = E x_p
        npl, na, nc = p.Ad.shape[0], Aa.shape[0], Ac.shape[0]
        # u = T_u (Cc x_c + Dc E x_p); F = Ca x_a + Da u
        U = np.hstack([self.T_u @ Dc @ E, np.zeros((8, na)), self.T_u @ Cc])
        Fm = np.hstack([np.zeros((8, npl)), Ca, np.zeros((8, nc))]) + Da @ U
        A = np.zeros((npl + na + nc,) * 2)
        A[:npl] = p.Bd @ Fm
        A[:npl, :npl] += p.Ad
        A[npl:npl + na] = Ba @ U
        A[npl:npl + na, npl:npl + na] += Aa
        A[npl + na:, :npl] = Bc @ E
        A[npl + na:, npl + na:] = Ac
        return A

    def closed_loop_input(self, r, ff):
        """Constant term c of x_{k+1} = A_cl x_k + c for constant reference r and feedforward ff
        (gravity included), same state order as closed_loop_matrix."""
        p = self.plant
        Aa, Ba, Ca, Da = self.actuator_bank()
        Ac, Bc, Cc, Dc = self.controller_bank()
        u = self.T_u @ (Dc @ r + ff)
        return np.concatenate([p.gd + p.Bd @ Da @ u, Ba @ u, Bc @ r])

    def equilibrium(self, r, ff):
        """Closed-loop fixed point (x_plant, x_actuators, x_controller) holding r with feedforward ff:
        the stage levitating at rest, statically deformed by the forces that carry it."""
        A = self.closed_loop_matrix()
        x = np.linalg.solve(np.eye(A.shape[0]) - A, self.closed_loop_input(r, ff))
        npl, na = self.plant.Ad.shape[0], 8 * self.actuator[0].shape[0]
        return x[:npl], x[npl:npl + na], x[npl + na:]

    def channel_plant(self, k, tol=1e-9):
        """SISO discrete (A, B, C, D) from channel effort u_k to decoupled measurement y_k.

        This is the paper's SISO channel P_kk: the channel's own coordinate plus every uncontrolled
        flexible mode that is both excited by u_k and seen in y_k (spill-over), through the sensor
        filters and the actuator pipeline. The other channels' rigid coordinates are statically
        decoupled (T_y S_c = I, B_c T_u = I) and are left out: their marginally stable double
        integrators are controlled by their own loops, which only the MIMO analysis sees.
        """
        cp = self.plant.plant
        ne = cp.n_eta
        obs = self.T_y[k] @ cp.S_eta  # (ne,)
        ctrl = cp.B[ne:2 * ne] @ self.T_u[:, k]  # modal accelerations per unit effort
        keep = (np.abs(obs) > tol * np.abs(obs).max()) & (np.abs(ctrl) > tol * np.abs(ctrl).max())
        keep[:6] = False
        if k < 6:
            keep[k] = True
        modes = np.flatnonzero(keep)
        idx = np.concatenate([modes, ne + modes, 2 * ne + np.arange(7)])
        Ad, Bd = zoh(cp.A[np.ix_(idx, idx)], cp.B[idx] @ self.T_u[:, [k]], self.dt)
        Aa, Ba, Ca, Da = self.actuator
        npl, na = len(idx), Aa.shape[0]
        A = np.zeros((npl + na, npl + na))
        A[:npl, :npl] = Ad
        A[:npl, npl:] = Bd @ Ca
        A[npl:, npl:] = Aa
        B = np.zeros((npl + na, 1))
        B[:npl] = Bd @ Da
        B[npl:] = Ba
        C = np.zeros((1, npl + na))
        C[0, :npl] = self.T_y[k] @ cp.C_sensors[:, idx]
        return A, B, C, np.zeros((1, 1))

    def channel_response(self, k, omega):
        """P_kk(e^{jwT}) of channel_plant(k) on omega (rad/s)."""
        return ss_response(self.channel_plant(k), omega, self.dt)

    def frequency_response(self, omega):
        """G(e^{jwT}) (F, n_c, n_c): decoupled plant from channel efforts to decoupled readings."""
        p = self.plant
        z = np.exp(1j * np.asarray(omega) * self.dt)
        n = p.Ad.shape[0]
        X = np.linalg.solve(z[:, None, None] * np.eye(n) - p.Ad, np.broadcast_to(p.Bd @ self.T_u,
                                                                             (len(z), n, self.n_c)))
        G = np.einsum("ij,fjk->fik", self.T_y @ p.plant.C_sensors, X)
        Aa, Ba, Ca, Da = self.actuator
        na = Aa.shape[0]
        h = np.array([(Ca @ np.linalg.solve(zz * np.eye(na) - Aa, Ba))[0, 0] + Da[0, 0] for zz in z])
        return G * h[:, None, None]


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
    zeta = blocks.plant.plant.damping_ratio
    extra = [wr * (1 + zeta * f) for wr in blocks.plant.plant.omegas if wr < nyq
             for f in (-3, -2, -1, -0.5, 0, 0.5, 1, 2, 3)]
    return np.unique(np.concatenate([w, np.clip(extra, w[0], w[-1])]))


def loop_blocks(design, hardware, model=None, controllers=None):
    """Build the loop; controllers=None tunes every channel (control.tuning, paper eq. 8)."""
    from ..fem import modal_analysis
    from ..geometry import build_stage

    if model is None:
        model = modal_analysis(build_stage(design), max(design.control.n_modes, 20))
    dt = 1.0 / hardware.sampling.frequency
    plant = discretize(build_plant(model, design, hardware), dt)
    T_y, T_u = decoupling(plant.plant, design)
    names = channel_names(design)
    blocks = LoopBlocks(design, hardware, dt, plant, T_y, T_u, names,
                        tuple(PID(1.0, 2 * np.pi * 10.0) for _ in names), actuator_pipeline(design, hardware))
    if controllers is not None:
        return LoopBlocks(**{**blocks.__dict__, "controllers": tuple(controllers)})
    from .tuning import tune_all

    pids, reports = tune_all(blocks, design.control.max_sensitivity)
    return LoopBlocks(**{**blocks.__dict__, "controllers": tuple(pids), "tuning": tuple(reports)})


# ----------------------------------------------------------------------------------------------
# margins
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


def loop_gains(blocks, omega=None):
    """omega, SISO loop gains L_k = P_kk C_k (F, n_c), the full decoupled plant G (F, n_c, n_c), C."""
    omega = frequency_grid(blocks) if omega is None else omega
    G = blocks.frequency_response(omega)
    C = np.stack([digital_response(c, omega, blocks.dt) for c in blocks.controllers], axis=1)
    P = np.stack([blocks.channel_response(k, omega) for k in range(blocks.n_c)], axis=1)
    return omega, P * C, G, C


def mimo_stability(blocks):
    """Spectral radius of the full closed loop (stable < 1) and the MIMO sensitivity peak."""
    rho = float(np.abs(np.linalg.eigvals(blocks.closed_loop_matrix())).max())
    omega, _, G, C = loop_gains(blocks)
    I = np.eye(blocks.n_c)
    S = np.linalg.inv(I + G * C[:, None, :])  # G diag(C)
    sigma = np.linalg.svd(S, compute_uv=False)[:, 0]
    return {"spectral_radius": rho, "stable": rho < 1.0, "mimo_ms": float(sigma.max())}


def loop_table(design, hardware, blocks=None):
    """Per channel: bandwidth, Ms, gain margin, phase margin (plus the MIMO check). Public API."""
    blocks = blocks or loop_blocks(design, hardware)
    omega, L, _, _ = loop_gains(blocks)
    rows = []
    for k, name in enumerate(blocks.channels):
        m = margins(omega, L[:, k])
        c = blocks.controllers[k]
        rows.append({"channel": name, "bandwidth_hz": bandwidth(omega, L[:, k], c.omega_bw) / (2 * np.pi),
                     "ms": m["ms"], "omega_bw": c.omega_bw,
                     "gain_margin_db": 20 * np.log10(m["gain_margin"]),
                     "lower_gain_margin_db": 20 * np.log10(m["lower_gain_margin"]) if m["lower_gain_margin"] > 0
                     else -np.inf, "phase_margin_deg": m["phase_margin_deg"],
                     "crossovers_hz": [w / (2 * np.pi) for w in m["crossovers"]], "kp": c.kp})
    return {"design": design.name, "channels": rows, "mimo": mimo_stability(blocks)}


def export_loops(path, blocks):
    """NPZ with every channel's SISO plant and controller (discrete A, B, C, D; dt), plus T_y, T_u and the
    MIMO closed-loop matrix, so another tool (python-control, MATLAB) can recompute the margins."""
    from ..io import atomic_write
    from .siso import discrete_state_space

    data = {"dt": blocks.dt, "channels": np.array(blocks.channels), "T_y": blocks.T_y, "T_u": blocks.T_u,
            "closed_loop_A": blocks.closed_loop_matrix()}
    for k, name in enumerate(blocks.channels):
        for tag, ss in (("plant", blocks.channel_plant(k)), ("controller", discrete_state_space(blocks.controllers[k], blocks.dt))):
            for m, mat in zip("ABCD", ss):
                data[f"{name}_{tag}_{m}"] = mat
    atomic_write(path, lambda tmp: np.savez(tmp, **data))
