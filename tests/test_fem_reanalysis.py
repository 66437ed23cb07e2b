"""FE reanalysis (stage_sim.fem.reanalysis): warm-started modal solves of nearby designs against the cold
ARPACK solve (modal.solve_modes), the fall-backs, and the Sturm count it relies on."""

import numpy as np
import pytest
import scipy.sparse as sp

from stage_sim.design.geometry_opt import Problem
from stage_sim.fem.modal import ShiftedFactor, dof_order, rigid_body_modes, solve_modes
from stage_sim.fem import reanalysis
from stage_sim.fem.reanalysis import Reanalysis, transport
from stage_sim.geometry import build_shell_mesh
from stage_sim.layouts import CrossDiagonalGeometry as Geometry

N_MODES = 10


@pytest.fixture(scope="module")
def coarse(proposed_design):
    """The proposed design on a 20 mm mesh (fast solves; the same element code and topology rules)."""
    d = proposed_design.with_mesh(0.02, 1, 2)
    return d.with_geometry(Geometry(0.8e-3, 25e-3, 1.2e-3, 3e-3, 1.2e-3))


@pytest.fixture(scope="module")
def problem(coarse):
    return Problem(coarse, 0, 1.0, 1.0, n_modes=N_MODES, reanalysis=False)


def system(problem, theta):
    """K, M and the node positions (the rib heights move nodes) of the design at theta."""
    K, M, _, mesh = problem.system(theta)
    return K, M, mesh.nodes


def nearby(theta0, n, step=0.02, seed=3):
    """n designs, each a random relative step of up to `step` from the previous one (an optimizer's or a
    Monte Carlo sampler's sequence)."""
    rng = np.random.default_rng(seed)
    out, t = [], np.array(theta0, float)
    for _ in range(n):
        out.append(t.copy())
        t = t * (1 + step * rng.uniform(-1, 1, len(t)))
    return out


def clusters(f, rtol=1e-5):
    """Index groups of (numerically) repeated frequencies, e.g. the x-y symmetric pairs."""
    groups, cur = [], [0]
    for i in range(1, len(f)):
        if f[i] - f[i - 1] <= rtol * f[i]:
            cur.append(i)
        else:
            groups.append(cur)
            cur = [i]
    return groups + [cur]


@pytest.mark.parametrize("step", [0.002, 0.02])
def test_warm_solves_match_cold_solves_over_nearby_designs(problem, coarse, step):
    """Over six designs `step` apart (every parameter, rib heights included): every solve after the first
    is warm, the frequencies agree with the cold ARPACK solve (tol 1e-10) within 1e-6 relative (the
    issue's bound; the warm acceptance estimate is 2e-7 on frequencies), and the mode shapes agree: for
    each group of repeated frequencies (x-y pairs) the largest principal angle between the warm and
    cold M-orthonormal subspaces has sine < 1e-3 (Davis-Kahan: residual / gap, with the accepted
    residuals ~3e-4 of the eigenvalue at the smallest relative gaps here, ~0.3)."""
    ra = Reanalysis(problem.order)
    for i, theta in enumerate(nearby(coarse.geometry.vector(), 6, step)):
        K, M, nodes = system(problem, theta)
        lam, vec = ra.solve(K, M, N_MODES, nodes, theta)
        assert ra.last == ("first solve" if i == 0 else "warm"), ra.last
        lc, vc = solve_modes(K, M, N_MODES, problem.order)
        f, fc = np.sqrt(lam[6:]), np.sqrt(lc[6:])
        np.testing.assert_allclose(f, fc, rtol=1e-6)
        for g in clusters(fc):
            cols = [6 + j for j in g]
            Q = vc[:, cols].T @ (M @ vec[:, cols])  # cosines of the principal angles (both M-orthonormal)
            sines = np.sqrt(np.maximum(1 - np.linalg.svd(Q, compute_uv=False) ** 2, 0))
            assert sines.max() < 1e-3, (i, g, sines)
    assert ra.stats["warm"] == 5 and ra.stats["cold"] == 1


def test_inertia_counts_the_eigenvalues_below_a_shift(problem, coarse):
    """The LDL^T inertia of K - c M (ShiftedFactor.negative_pivots) equals the number of ARPACK eigenvalues
    below c, for c between consecutive flexible eigenvalues and between the rigid and the flexible ones."""
    K, M, _ = system(problem, coarse.geometry.vector())
    lam, _ = solve_modes(K, M, N_MODES, problem.order)
    perm = dof_order(problem.order)
    for j in (6, 7, 9, 12, 15):
        c = 0.5 * (lam[j - 1] + lam[j])
        assert ShiftedFactor((K - c * M).tocsc(), perm, c).negative_pivots() == j


def test_missed_mode_is_detected_and_solved_cold(problem, coarse, monkeypatch):
    """A start block that lacks one wanted mode (its component removed, M-orthogonally, as when a mode
    crosses in from above the block): T = A^-1 M keeps the block free of it (up to round-off), the
    iteration converges to the other modes and the next one, and the Sturm count finds one eigenvalue
    more below the cut than Ritz values: the cold solve is used and its result returned. (The iteration
    limit is raised so that the Sturm count, not the limit, is what catches it.)"""
    monkeypatch.setattr(reanalysis, "MAX_ITER", 20)
    t0, t1 = nearby(coarse.geometry.vector(), 2)
    ra = Reanalysis(problem.order)
    ra.solve(*system(problem, t0)[:2], N_MODES)  # no node positions: the block is used as stored
    K, M, _ = system(problem, t1)
    lc, vc = solve_modes(K, M, N_MODES, problem.order)
    # the highest non-repeated wanted mode: round-off brings it back into the block only at the rate
    # lambda_block_top / lambda_j per iteration (a lower one would return and dominate within a few)
    j = [g[0] for g in clusters(np.sqrt(lc[6:])) if len(g) == 1][-1]
    phi = vc[:, 6 + j]
    start = ra._starts[-1]
    start.basis = start.basis - np.outer(phi, phi @ (M @ start.basis))
    lam, vec = ra.solve(K, M, N_MODES)
    assert ra.last.startswith("missed mode"), ra.last
    np.testing.assert_allclose(np.sqrt(lam[6:]), np.sqrt(lc[6:]), rtol=1e-9)


def test_other_mesh_is_refused_and_another_pattern_is_solved_cold(problem, coarse):
    """One Reanalysis per mesh topology: a mesh of another size is a clear ValueError; the same size with
    another sparsity pattern (one added coupling) is solved cold, equal to solve_modes on it."""
    ra = Reanalysis(problem.order)
    theta = coarse.geometry.vector()
    K, M, nodes = system(problem, theta)
    ra.solve(K, M, N_MODES, nodes, theta)
    other = Problem(coarse.with_mesh(0.025, 1, 2), 0, 1.0, 1.0, n_modes=N_MODES, reanalysis=False)
    with pytest.raises(ValueError, match="one object per mesh topology"):
        ra.solve(*system(other, theta)[:2], N_MODES)
    i, j = 6 * 3 + 2, K.shape[0] - 6 * 3 + 2  # w of two far-apart nodes: structurally zero in K
    assert K[i, j] == 0
    E = sp.csc_matrix(([1e-9 * K[i, i]] * 2, ([i, j], [j, i])), shape=K.shape)
    lam, _ = ra.solve(K + E, M, N_MODES, nodes, theta)
    assert ra.last.startswith("topology changed"), ra.last
    np.testing.assert_array_equal(lam, solve_modes(K + E, M, N_MODES, problem.order)[0])


def test_start_is_the_nearest_solved_design(problem, coarse):
    """A design 10 % away is not warm-started (FAR); one 0.1 % from the first design is, from the first
    design's block (the last one, 10 % away, would be too far)."""
    t0 = coarse.geometry.vector()
    ra = Reanalysis(problem.order)
    for theta, path in ((t0, "first solve"), (t0 * 1.1, "start too far"), (t0 * 1.001, "warm")):
        K, M, nodes = system(problem, theta)
        ra.solve(K, M, N_MODES, nodes, theta)
        assert ra.last.startswith(path), ra.last


def test_transport_improves_the_start_after_a_rib_height_step(problem, coarse):
    """Rayleigh-Ritz of the previous design's modes on the design with 0.5 % taller ribs (nodes moved):
    carried to the new node positions, the first flexible eigenvalue's error is over 10x smaller than
    with the shapes read at the moved nodes as they are (6 % against 0.06 % on the default mesh)."""
    t0 = coarse.geometry.vector()
    t1 = t0 * [1.0, 1.005, 1.0, 1.0, 1.0]
    K0, M0, n0 = system(problem, t0)
    K1, M1, n1 = system(problem, t1)
    _, v0 = solve_modes(K0, M0, N_MODES, problem.order)
    lc = solve_modes(K1, M1, N_MODES, problem.order)[0]
    errors = []
    for X in (v0, transport(v0, n0, n1)):
        X = X.copy()
        X[:, :6] = rigid_body_modes(n1, np.zeros(3))
        lam_h = reanalysis._rayleigh_ritz(X, K1 @ X, M1 @ X, X.shape[1])[3]  # the unscaled pencil
        errors.append(abs(lam_h[6] / lc[6] - 1))
    assert errors[1] < 0.1 * errors[0], errors


def test_transport_carries_rigid_motion_exactly(coarse):
    """A small rigid rotation about a point, given at the nodes of one design, carried to the moved nodes
    of another (rib heights +10 %, base thinner), is the same rigid rotation at the new positions
    (u = theta x (x - p) is affine in x): equal to rigid_body_modes there to round-off."""
    mesh0 = build_shell_mesh(coarse)
    t = coarse.geometry.vector()
    mesh1 = build_shell_mesh(coarse.with_geometry(type(coarse.geometry).from_vector(t * [0.9, 1.1, 1.0, 1.1, 1.0])))
    assert np.abs(mesh1.nodes - mesh0.nodes).max() > 1e-3  # nodes did move (m)
    p = np.array([0.01, -0.02, 0.005])
    carried = transport(rigid_body_modes(mesh0.nodes, p), mesh0.nodes, mesh1.nodes)
    np.testing.assert_allclose(carried, rigid_body_modes(mesh1.nodes, p), rtol=0, atol=1e-15)


def test_optimizer_with_reanalysis_matches_cold(coarse):
    """COBYLA on the coarse mesh from the same start, warm-started FE solves against a cold solve per
    evaluation: the same optimum (mass within 1e-6 relative: the frequencies feeding the constraints
    agree to ~1e-7, so the iterates part only at round-off; the solve counts within 2 of each other for
    the same reason), some solves warm, and every solve accounted for (the reference solve included)."""
    from stage_sim.design import geometry_opt as go

    c = coarse.control
    runs = {}
    for re in (True, False):
        runs[re] = go.optimize_geometry(coarse, c.controlled_modes, c.omega_low, c.omega_high, max_eval=40,
                                        reanalysis=re)
    assert abs(runs[True].fe_solves - runs[False].fe_solves) <= 2
    assert abs(runs[True].mass / runs[False].mass - 1) < 1e-6
    paths = runs[True].fe_paths
    assert paths["warm"] > 0 and paths["warm"] + paths["cold"] == runs[True].fe_solves + 1, paths
