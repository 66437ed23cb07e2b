"""Halbach-array planar motor: field, winding, force, back-EMF, commutation. SI units throughout.

Array frame (one corner actuator): u along the array's thrust axis from the array centre, depth s >= 0
below the magnet surface (the strong side faces the stator, z up). Bar j = 0..nb-1 of the array is
magnetized at (j - (nb-1)/2) * 2 pi / M from +z towards +u, so the centre bar points up (Bz is even
about the array centre). The stator winding under each array is a row of flat racetrack coils with
their legs across the thrust axis ([coils] of models/hardware.toml): coil m = 3c + p (phase p = A, B,
C, c = 0..coils_per_phase-1) is centred at (m - (3 C - 1)/2) * phase_pitch, so the winding is centred
under the array at zero displacement; its legs at -+leg_pitch/2 carry the coil current along the
array's +-transverse axis.

Model (Trumper, Williams & Nasar 1996, "Magnet arrays for synchronous machines"): an M-segment
Halbach array of remanence Br, thickness d and wavenumber k = 2 pi / period has on its strong side the
harmonics n = 1, 1 + M, 1 + 2M, ... with surface amplitude

    B_n = Br sinc(n pi / M) (1 - exp(-n k d)),      sinc(x) = sin(x) / x,              (T1)
    Bz = sum_n B_n exp(-n k s) cos(n k u),  Bu = -sum_n B_n exp(-n k s) sin(n k u).    (T2)

Force on the array is minus the Lorentz force int J x B dV on the winding. Averaging (T2) over the
winding depth g..g+h and over a leg of width w gives the thickness factor
G_n(g) = exp(-n k g) (1 - exp(-n k h)) / (n k h)                                        (W1)
and, for a leg between u = a and u = b, the leg integrals (sin(n k b) - sin(n k a)) / (n k w) for the
thrust and (cos(n k a) - cos(n k b)) / (n k w) for the vertical force.                  (W2)
Finite array: the infinite-array field (T2) is kept only over the array's length, |u| <= L/2 (each
leg's integration interval is clipped to it), and over the array's width across it (the leg length
under the array is min(active_length, array width)). Field outside the footprint (fringing) and the
end-bar field inside it are neglected; tests/test_magnetics.py bounds both against magpylib.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import ModelError

MU0 = 4e-7 * math.pi  # H/m
PACKING_LIMIT = 1.0  # bare wire on a square grid of pitch d: N d^2 <= leg area (insulation is extra)
BALANCE_TOLERANCE = math.radians(5.0)  # phase spacing must be within this of 120 electrical degrees


@dataclass(frozen=True)
class Motor:
    """One corner actuator: Halbach array over its three-phase winding (the four are identical)."""

    wavenumber: float  # k = 2 pi / period (rad/m)
    orders: np.ndarray  # (H,) harmonic orders n
    surface_field: np.ndarray  # (H,) B_n at the magnet surface, eq. (T1) (T)
    array_length: float  # along the thrust axis
    winding_thickness: float
    leg_width: float
    leg_pitch: float
    coil_centers: np.ndarray  # (3, C) stator-frame coil centres per phase (m)
    nominal_gap: float
    resistance: float  # per phase (Ohm)
    inductance: float  # per phase (H)
    surface_force_constant: float  # K(0), fundamental force per amp of one phase at zero gap (N/A)
    # precomputed for force_per_amp and fundamental_force_per_amp
    leg_centers: np.ndarray  # (2 * 3C,)
    leg_edges: np.ndarray  # (2,) [-w/2, w/2]
    leg_weights: np.ndarray  # (2 * 3C, 3): sign * turns * active_length in the leg's phase column
    leg_coefficients: np.ndarray  # (H,) B_n (1 - exp(-n k h)) / (n k h) / (n k w)
    park: np.ndarray  # (2, 6): [cos kX, sin kX] @ park = K(0) [-sum sin psi; sum cos psi] / C, flattened

    @property
    def period(self):
        return 2 * math.pi / self.wavenumber

    @property
    def travel(self):
        """Thrust-axis travel (total, m) over which every coil leg stays under the array."""
        centers = self.coil_centers.ravel()
        span = np.ptp(centers) + self.leg_pitch + self.leg_width
        return max(self.array_length - span, 0.0)

    def force_constant(self, gap):
        """Fundamental force per amp of one phase, K(g) = K(0) exp(-k g) (N/A), eq. (W1) with n = 1."""
        return self.surface_force_constant * np.exp(-self.wavenumber * np.asarray(gap, float))


def _sinc(x):
    return np.sinc(np.asarray(x) / math.pi)


def harmonic_orders(segments, count):
    """Strong-side orders n = 1, 1 + M, 1 + 2M, ... (Trumper et al. 1996)."""
    return 1 + segments * np.arange(count)


def surface_harmonics(remanence, segments, wavenumber, thickness, orders):
    """B_n of eq. (T1) (T)."""
    n = np.asarray(orders, float)
    return remanence * _sinc(n * math.pi / segments) * (1 - np.exp(-n * wavenumber * thickness))


def halbach_field(motor, u, depth):
    """Infinite-array field (Bu, Bz) of eq. (T2) at array-frame position u and depth s below the magnets."""
    nk = motor.orders * motor.wavenumber
    u = np.asarray(u, float)[..., None]
    amp = motor.surface_field * np.exp(-nk * np.asarray(depth, float)[..., None])
    return -(amp * np.sin(nk * u)).sum(-1), (amp * np.cos(nk * u)).sum(-1)


def coil_resistance(coils):
    """Per-phase resistance R = C N (2 l + pi p) r' (Ohm).

    Mean turn of a racetrack coil: two straight legs of length l = active_length and two semicircular
    end turns of diameter p = leg_pitch (the centre line of the winding); r' = resistance_per_length.
    """
    mean_turn = 2 * coils.active_length + math.pi * coils.leg_pitch
    return coils.coils_per_phase * coils.turns * mean_turn * coils.resistance_per_length


def parallel_filaments(length, distance):
    """Mutual inductance of two parallel filaments of equal length side by side (Grover 1946, Inductance
    Calculations, parallel filaments of equal length).

    M = mu0 l / (2 pi) [asinh(l/d) - sqrt(1 + d^2/l^2) + d/l]; with d = the geometric mean distance of
    a conductor's cross-section it is that conductor's partial self-inductance (Rosa 1908).
    """
    l, d = np.asarray(length, float), np.asarray(distance, float)
    return MU0 * l / (2 * math.pi) * (np.arcsinh(l / d) - np.sqrt(1 + (d / l) ** 2) + d / l)


def rectangle_inductance(side_a, side_b, gmd, distance_a=None):
    """Self-inductance of a rectangular loop by partial inductances (Ruehli 1972; Grover 1946).

    L = 2 [M(a, g) + M(b, g) - M(a, d_a) - M(b, a)] with M of `parallel_filaments`: each side's partial
    self-inductance at the conductor's GMD g minus the opposite sides' mutual terms (perpendicular sides do
    not couple); d_a = distance (mutual GMD) of the two a-sides, b by default. For a square of round wire
    it reduces to Grover's L = (2 mu0 a / pi) [ln(a / r) + r / a - 0.524] (r e^{-1/4} = GMD of a disc).
    """
    d_a = side_b if distance_a is None else distance_a
    return 2 * (parallel_filaments(side_a, gmd) + parallel_filaments(side_b, gmd)
                - parallel_filaments(side_a, d_a) - parallel_filaments(side_b, side_a))


def mutual_gmd(width, height, offset, cells=16):
    """Geometric mean distance of two width x height rectangles side by side, centres `offset` apart:
    exp(mean ln|P - Q|), midpoint rule over cells x cells points in each (offset >= width) (m)."""
    g = (np.arange(cells) + 0.5) / cells
    x, z = [v.ravel() for v in np.meshgrid(g * width, g * height, indexing="ij")]
    return float(np.exp(np.log(np.hypot(x[:, None] - x[None, :] + offset, z[:, None] - z[None, :])).mean()))


def coil_inductance(coils):
    """Per-phase air-core inductance L = C N^2 L_rect (H).

    The racetrack is taken as a rectangle of its leg length l and leg pitch p (straight end turns) and its
    N turns as one bundle (Grover 1946, GMD method): partial self-inductances at the GMD of a leg's
    w x h cross-section, 0.2235 (w + h) (Grover: rectangle), the two legs' mutual term at their mutual
    GMD (`mutual_gmd`, 1.12 p for the 7 x 15 mm legs 9.9 mm apart) instead of p. The mutual inductance
    of neighbouring coils (about -75 uH, a quarter of L, for abutting coils of the default layout, from
    their legs' centre lines) and eddy currents in the aluminium stator are neglected.
    """
    w, h, p = coils.leg_width, coils.winding_thickness, coils.leg_pitch
    per_turn = rectangle_inductance(coils.active_length, p, 0.2235 * (w + h), mutual_gmd(w, h, p))
    return coils.coils_per_phase * coils.turns ** 2 * float(per_turn)


def build_motor(design, hardware, coils=None):
    """The corner actuator of a stage design on the given hardware (`coils` overrides hardware.coils)."""
    coils = hardware.coils if coils is None else coils
    hb, mag = hardware.halbach, design.magnets
    remanence = design.magnet_material.remanence
    if remanence <= 0:
        raise ModelError(design.path, "magnets.material", mag.material,
                         "the magnet material needs a remanence > 0 T in materials.toml")
    k = 2 * math.pi / hb.period
    _check_winding(hardware.path, coils, k)
    orders = harmonic_orders(hb.segments_per_period, hb.harmonics)
    n_coils = 3 * coils.coils_per_phase
    centers = (np.arange(n_coils) - (n_coils - 1) / 2) * coils.phase_pitch  # coil m = 3 c + p
    leg_centers = (centers[:, None] + np.array([-0.5, 0.5]) * coils.leg_pitch).ravel()
    active = min(coils.active_length, mag.width)
    weights = np.zeros((2 * n_coils, 3))
    for m in range(n_coils):
        weights[2 * m:2 * m + 2, m % 3] = np.array([1.0, -1.0]) * coils.turns * active
    nk = orders * k
    h, w = coils.winding_thickness, coils.leg_width
    bn = surface_harmonics(remanence, hb.segments_per_period, k, mag.thickness, orders)
    thick = (1 - np.exp(-nk * h)) / (nk * h)  # G_n(0) of eq. (W1)
    # K(0) = 2 C N l B_1 G_1(0) sinc(k w / 2) sin(k p / 2): the fundamental of (W2) summed over a coil's legs
    k0 = (2 * coils.coils_per_phase * coils.turns * active * bn[0] * thick[0] * _sinc(k * w / 2)
          * math.sin(k * coils.leg_pitch / 2))
    s, c = np.sin(k * centers).reshape(-1, 3).sum(0), np.cos(k * centers).reshape(-1, 3).sum(0)
    park = k0 / coils.coils_per_phase * np.array([[-s, c], [c, s]]).reshape(2, 6)
    return Motor(
        wavenumber=k, orders=orders, surface_field=bn, array_length=mag.length, winding_thickness=h,
        leg_width=w, leg_pitch=coils.leg_pitch, coil_centers=centers.reshape(-1, 3).T.copy(),
        nominal_gap=hardware.stator.nominal_gap, resistance=coil_resistance(coils),
        inductance=coil_inductance(coils), surface_force_constant=float(k0), leg_centers=leg_centers,
        leg_edges=np.array([-0.5, 0.5]) * w, leg_weights=weights, leg_coefficients=bn * thick / (nk * w),
        park=park)


def _check_winding(path, coils, k):
    """A single-layer, balanced three-phase winding whose legs can hold their turns."""
    if coils.leg_pitch + coils.leg_width > coils.phase_pitch * (1 + 1e-9):
        raise ModelError(path, "coils.phase_pitch", coils.phase_pitch,
                         f"neighbouring coils would overlap: must be >= leg_pitch + leg_width = "
                         f"{coils.leg_pitch + coils.leg_width:g} m")
    spacing = (k * coils.phase_pitch) % (2 * math.pi)
    if min(abs(spacing - 2 * math.pi / 3), abs(spacing - 4 * math.pi / 3)) > BALANCE_TOLERANCE:
        period = 2 * math.pi / k
        raise ModelError(path, "coils.phase_pitch", coils.phase_pitch,
                         f"phases must be 120 electrical degrees apart (within 5 degrees): (m +- 1/3) x period "
                         f"{period:g} m, e.g. {2 * period / 3:.10g} or {4 * period / 3:.10g} m")
    if coils.turns * coils.wire_diameter ** 2 > PACKING_LIMIT * coils.leg_width * coils.winding_thickness:
        raise ModelError(path, "coils.turns", coils.turns,
                         f"{coils.turns} turns of {coils.wire_diameter:g} m wire do not fit a "
                         f"{coils.leg_width:g} x {coils.winding_thickness:g} m leg: at most "
                         f"{int(coils.leg_width * coils.winding_thickness / coils.wire_diameter ** 2)}")


# ----------------------------------------------------------------------------------------------
# force, back-EMF, commutation (vectorized over leading axes, e.g. the four arrays)
# ----------------------------------------------------------------------------------------------
def force_per_amp(motor, position, gap):
    """Gamma (..., 2, 3): [thrust; vertical] force on the array per amp of phases A, B, C (N/A).

    All harmonics, eqs. (T2), (W1), (W2), with each leg clipped to the array length. `position` is the
    array centre's displacement along its thrust axis, `gap` the magnet-to-winding distance (m).
    """
    half = motor.array_length / 2
    u = motor.leg_centers - np.asarray(position, float)[..., None]
    edges = np.minimum(np.maximum(u[..., None] + motor.leg_edges, -half), half)  # (..., legs, 2)
    nk = motor.orders * motor.wavenumber
    arg = (edges[..., None] * nk).reshape(*edges.shape[:-1], -1)  # (..., legs, [lower, upper] x H)
    weight = motor.leg_coefficients * np.exp(-nk * np.asarray(gap, float)[..., None])
    signed = np.concatenate((-weight, weight), axis=-1)[..., None]  # upper minus lower edge
    thrust, vertical = np.sin(arg) @ signed, -(np.cos(arg) @ signed)  # (W2) per leg, (..., legs, 1)
    return -np.swapaxes(np.concatenate((thrust, vertical), axis=-1), -1, -2) @ motor.leg_weights


def fundamental_force_per_amp(motor, position, gap):
    """Gamma_1 (..., 2, 3) of the infinite array's fundamental: K(g) [-sin psi_p; cos psi_p].

    psi = k (c - X) is the electrical angle of each coil centre c from the array centre X, summed over a
    phase's coils (Trumper et al. 1996, fundamental of eqs. (T2), (W1), (W2)).
    """
    theta = motor.wavenumber * np.asarray(position, float)
    scale = np.exp(-motor.wavenumber * np.asarray(gap, float))[..., None]
    cs = np.stack((np.cos(theta), np.sin(theta)), axis=-1) * scale
    return (cs @ motor.park).reshape(*theta.shape, 2, 3)


def actuator_forces(gamma, currents):
    """[thrust, vertical] (..., 2) = Gamma i."""
    return np.einsum("...fp,...p->...f", gamma, currents)


def commutate(motor, force, position, gap):
    """Phase currents (..., 3) for the desired [thrust, vertical] force (..., 2): inverse Park transform.

    For phases 120 electrical degrees apart i_p = 2/(3K) (-F_t sin psi_p + F_z cos psi_p); evaluated as the
    minimum-norm inverse i = Gamma_1^T (Gamma_1 Gamma_1^T)^-1 F of the fundamental model, which is the same
    and stays exact for a phase pitch a little off 120 degrees. Zero-sequence current is zero.
    """
    g1 = fundamental_force_per_amp(motor, position, gap)
    g1t = np.swapaxes(g1, -1, -2)
    return (g1t @ np.linalg.solve(g1 @ g1t, np.asarray(force, float)[..., None]))[..., 0]


# ----------------------------------------------------------------------------------------------
# figures of merit
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Ripple:
    """Full model (harmonics + finite array) under fundamental commutation, over a span of positions."""

    thrust_gain: float  # mean thrust / commanded, pure thrust command
    thrust_ripple: float  # peak-to-peak thrust / commanded
    thrust_to_vertical: float  # max |F_z| / F_t commanded (cross-talk)
    vertical_gain: float  # the same for a pure vertical command
    vertical_ripple: float
    vertical_to_thrust: float


def force_ripple(motor, gap=None, offset=0.0, span=None, samples=97):
    """Ripple and thrust/levitation cross-talk of commutation for array positions offset +- span/2.

    span defaults to one electrical period; `motor.travel` is the span over which every leg stays under
    the array (inside it only the harmonics act; beyond it the finite array does).
    """
    gap = motor.nominal_gap if gap is None else gap
    span = motor.period if span is None else span
    x = offset + span * (np.arange(samples) / (samples - 1) - 0.5)
    g = np.full(samples, gap)
    out = []
    for command in np.eye(2):
        f = actuator_forces(force_per_amp(motor, x, g), commutate(motor, np.tile(command, (samples, 1)), x, g))
        main, other = f @ command, f @ command[::-1]
        out += [main.mean(), np.ptp(main), np.abs(other).max()]
    return Ripple(*(float(v) for v in out))


def steady_power(motor, force, gap=None):
    """(phase current amplitude, copper loss) of one array producing |force| (N) under commutation.

    Balanced three-phase currents of amplitude I = 2|F| / (3 K(g)) dissipate P = (3/2) R I^2 at every
    position.
    """
    gap = motor.nominal_gap if gap is None else gap
    amplitude = 2 * np.linalg.norm(np.asarray(force, float), axis=-1) / (3 * motor.force_constant(gap))
    return amplitude, 1.5 * motor.resistance * amplitude ** 2


def peak_current(motor, amplifier):
    """Largest DC phase current: min(current_limit, voltage_limit / R) (A)."""
    return min(amplifier.current_limit, amplifier.voltage_limit / motor.resistance)


def peak_force(motor, amplifier, gap=None, vertical=0.0):
    """Peak thrust of one array at the amplifier limits while it carries `vertical` (N).

    Phase current amplitude sqrt(I_q^2 + I_d^2) <= peak_current; F = (3/2) K(g) I_q (fundamental); 0 when
    `vertical` alone exceeds the limit.
    """
    gap = motor.nominal_gap if gap is None else gap
    k = 1.5 * motor.force_constant(gap)
    i_d = np.asarray(vertical, float) / k
    return k * np.sqrt(np.maximum(peak_current(motor, amplifier) ** 2 - i_d ** 2, 0.0))
