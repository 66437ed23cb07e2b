"""Co-design optimizers: eq. (1) geometry (Drake NloptSolver), gradients, mode tracking; eqs. (2)-(5)."""

import numpy as np
import pytest

from stage_sim.layouts import CrossDiagonalGeometry as Geometry
from stage_sim.design.geometry_opt import Problem, optimize_geometry
from stage_sim.design.placement import (gramian, group_signs, objective, observability, optimize_actuators,
                                        optimize_sensors, sensor_domain, sensor_points)
from stage_sim.instruments import footprints


@pytest.fixture(scope="module")
def coarse(proposed_design):
    """A coarse-mesh (20 mm) version of the proposed design: fast FE solves for optimizer tests."""
    d = proposed_design.with_mesh(0.02, 1, 2)
    return d.with_geometry(Geometry(0.8e-3, 25e-3, 1.2e-3, 3e-3, 1.2e-3))


def test_eigenvalue_gradients_match_finite_differences(coarse):
    """d(omega)/d(theta) from phi^T (dK - lambda dM) phi equals central differences of the FE
    frequencies within 1 % (forward-difference element matrices, step 1e-3 relative)."""
    p = Problem(coarse, 1, 2 * np.pi * 50, 2 * np.pi * 600, n_modes=6)
    theta = coarse.geometry.vector()
    ev = p.evaluate(theta)
    dm, dg = p.gradients(theta, ev)
    for j in range(5):
        h = 1e-3 * theta[j] if theta[j] > 0 else 1e-5
        tp, tm = theta.copy(), theta.copy()
        tp[j] += h
        tm[j] = max(tm[j] - h, 0.0)
        gp, gm = (p.constraint_values(p.evaluate(t)) for t in (tp, tm))
        fd = (gp - gm) / (tp[j] - tm[j])
        scale = np.abs(fd).max()
        np.testing.assert_allclose(dg[:3, j], fd[:3], rtol=0.01, atol=0.01 * scale)
        mp, mm = p.evaluate(tp).mass, p.evaluate(tm).mass
        assert dm[j] == pytest.approx((mp - mm) / (tp[j] - tm[j]), rel=1e-3, abs=1e-6)


def test_controlled_mode_tracked_by_shape(coarse):
    """Mode tracking by MAC, not by index: take the 4th flexible mode of the starting design as the
    'controlled' shape; a 1.5 mm base moves that mode to 2nd place, and the tracking follows it there
    (MAC > 0.9) instead of keeping index 3."""
    p = Problem(coarse, 1, 2 * np.pi * 50, 2 * np.pi * 600, n_modes=6)
    ev = p.evaluate(coarse.geometry.vector())
    p.reference = ev.shapes.reshape(-1, 6, ev.shapes.shape[1])[p.base, 2][:, [3]]
    moved = p._solve(np.array([1.5e-3, 25e-3, 1.2e-3, 3e-3, 1.2e-3]))
    assert moved.controlled[0] == 1 and moved.mac[0] > 0.9, (moved.controlled, moved.mac)


def test_infeasible_problem_is_reported(coarse):
    """A controlled mode below 1 Hz cannot be met: the result says so and names the constraint."""
    r = optimize_geometry(coarse, 1, 2 * np.pi * 1.0, 2 * np.pi * 600, max_eval=30, n_modes=6)
    assert not r.feasible
    assert "controlled mode 1 <= 1 Hz" in r.message


def test_cobyla_and_slsqp_reach_the_same_optimum(coarse):
    """Eq. (1) on the coarse mesh, proposed targets: both algorithms end feasible at the same mass
    (0.5 %); SLSQP needs fewer FE solves (reported). Started again at COBYLA's optimum, the first search
    (a box of +-5 % of each range, at most START_BUDGET evaluations) ends there: feasible, mass within
    0.1 %, in at most START_BUDGET + 1 FE solves, where the far start needed the whole-range search."""
    from stage_sim.design.geometry_opt import START_BUDGET

    a = optimize_geometry(coarse, 1, 2 * np.pi * 50, 2 * np.pi * 600, "LN_COBYLA", max_eval=250, n_modes=6)
    near = optimize_geometry(coarse, 1, 2 * np.pi * 50, 2 * np.pi * 600, "LN_COBYLA", x0=a.theta, max_eval=250,
                             n_modes=6)
    print(f"\nCOBYLA from its optimum: {near.fe_solves} FE solves, {near.mass:.5f} kg")
    assert a.fe_solves > START_BUDGET + 1 and near.feasible, near.message
    assert near.fe_solves <= START_BUDGET + 1
    assert near.mass == pytest.approx(a.mass, rel=1e-3)
    b = optimize_geometry(coarse, 1, 2 * np.pi * 50, 2 * np.pi * 600, "LD_SLSQP", max_eval=60, n_modes=6)
    print(f"\nCOBYLA {a.mass:.4f} kg in {a.fe_solves} FE solves; SLSQP {b.mass:.4f} kg in {b.fe_solves} "
          f"FE solves + {b.gradient_solves} gradient passes")
    assert a.feasible and b.feasible, (a.message, b.message)
    assert b.mass == pytest.approx(a.mass, rel=0.005)
    assert a.mass < 1.6  # lighter than the starting design


def test_gramian_formula():
    """W = ||v||^2 / (4 zeta w) (eqs. 4-5) and J = sum controlled - gamma sum uncontrolled (eqs. 2-3)."""
    v = np.array([[1.0, 0.1], [-1.0, 0.2]])
    W = gramian(v, np.array([100.0, 400.0]), 0.01)
    np.testing.assert_allclose(W, [2.0 / 4.0, 0.05 / 16.0])
    assert objective(W, 1, 50.0) == pytest.approx(0.5 - 50 * 0.05 / 16.0)


def test_sensor_placement_beats_grid_search(proposed_design, proposed_modes):
    """Eq. (3) with NloptSolver over D_s finds at least the best point of a 12 x 12 grid of D_s."""
    d = proposed_design
    r = optimize_sensors(proposed_modes, d)
    zeta, n = d.control.damping_ratio, d.control.n_modes
    signs, dirs = group_signs(d), np.tile([0.0, 0.0, 1.0], (4, 1))
    best = -np.inf
    for x0, x1, y0, y1 in sensor_domain(d):
        for x in np.linspace(x0, x1, 12):
            for y in np.linspace(y0, y1, 12):
                best = max(best, objective(observability(proposed_modes, n, sensor_points(signs, (x, y)), dirs, zeta), 1))
    assert r.objective >= best - 1e-9 * abs(best)
    inner = np.abs(footprints(d)).min()
    assert not (r.xy[0] > inner and r.xy[1] > inner)  # never on a magnet array
    moved = {s.name: s.position for s in r.design.sensors}
    assert moved["z3"] == pytest.approx((-r.xy[0], -r.xy[1], 0.0))  # the group keeps its quadrants


def test_actuator_placement_eq2(proposed_design, proposed_modes):
    """Eq. (2) for movable z actuators at (+-x_a, +-y_a): the controllability of the twist is largest
    where the twist moves most, the stage corners' region (both coordinates beyond 100 mm)."""
    rect = [(0.01, 0.14, 0.01, 0.14)]
    r = optimize_actuators(proposed_modes, proposed_design, rect, np.array([[0.0], [0.0], [1.0]]), gamma=0.0)
    assert r.xy[0] > 0.1 and r.xy[1] > 0.1
