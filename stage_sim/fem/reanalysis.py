"""FE reanalysis: the free-free modes of a sequence of nearby designs on one mesh topology (optimizer
iterates, finite-difference steps), each solve warm-started from an earlier one.

    ra = Reanalysis(order)                  # order: node permutation (modal.nested_dissection) or None
    lam, vec = ra.solve(K, M, n_modes, nodes, point)   # as modal.solve_modes: lowest 6 + n_modes
                                            # pairs, sorted, vec mass-normalized (N, 6 + n_modes)
    ra.last, ra.stats                       # "warm" or why the cold solve was used; counts

Method: LOBPCG (Knyazev 2001, SIAM J. Sci. Comput. 23:517) on K phi = lambda M phi, started from the
p = 6 + n_modes + GUARD Ritz vectors of the nearest of the last KEEP solved designs (carried to this
design's node positions, `transport`) and preconditioned by a stored sparse LU of A0 = K0 - sigma M0
(sigma < 0) of an earlier design: the numeric factorization is reused, not only its ordering, while the
design stays within FAR of it and the iterations stay short (else it is renewed at the current design).
Each iteration: residuals R = K X - M X Lambda, one block solve W = A0^-1 R of the columns not accepted,
Rayleigh-Ritz on span[X, W, P] in the A inner product (M is singular).

Acceptance (each eigenvalue's relative error bound below RTOL): with x M-normalized, mu = lambda - sigma
and eps^2 = r^T A^-1 r / mu, the Ritz value lies within eps^2 (1 + 1 / g) (relative) of an eigenvalue,
g the relative gap to the rest of the spectrum (_error_bounds; A^-1 applied as A0^-1). Completeness and
the gap above: the LDL^T inertia of K - c M, c just above the wanted Ritz values, must equal the number
of Ritz values below c (all accepted), so no mode that the start block missed (a mode crossing in from
above) goes unnoticed, and the next eigenvalue lies above c: the final bounds take c as the nearest
eigenvalue above (Sturm sequence check; one factorization per warm solve, two if the first count
disagrees, plus the preconditioner's when it is renewed).

Validity (else the cold solve, modal.solve_modes, is used and the reason named in `last`): a start
within FAR, the same sparsity pattern, converged within MAX_ITER iterations, the first flexible
eigenvalue above 2 |sigma|, the Sturm count and the bounds with its cut. Mode shapes of a warm solve
are accurate to ~1e-3 (subspace angle; the cold solve's: ~1e-8): enough for the optimizer's MAC
tracking (threshold 0.5) and the eigenvalue-sensitivity gradients, not covered by the 1e-6 on the
frequencies.
"""
from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from .modal import (EigenSolverError, ShiftedFactor, check_matrices, check_separation, default_shift, dof_order,
                    problem_scales, rigid_body_modes, solve_modes)

GUARD = 6  # Ritz vectors carried above the wanted ones: they speed up the top wanted ones and give the gap
RTOL = 1e-6  # accepted relative error bound on each eigenvalue of the shifted pencil, mu = lambda - sigma:
# on lambda RTOL (1 + |sigma| / lambda) <= 1.1 RTOL, on the frequencies half of that (1e-6 asked)
CLUSTERS = (1e-3, 1e-2, 5e-2)  # relative spacings below which Ritz values are taken as one cluster
GAP = 1e-3  # relative gap between consecutive Ritz values at which the Sturm cut c is placed
SHIFT_WARM = 0.1  # preconditioner shift sigma = -SHIFT_WARM x the first flexible eigenvalue
STURM_POINTS = (0.5, 0.2)  # where in the gap above the wanted Ritz values the Sturm count is taken
STURM_SPAN = 0.1  # ... a gap counted at most this wide (relative to the last wanted eigenvalue)
FAR = 0.02  # a start whose parameters differ by more (relative) is not tried (4-6 iterations: a cold solve's time)
NEAREST = 2  # stored designs (within FAR) whose blocks together start a solve
KEEP = 16  # solved designs kept as starts (each block ~p N doubles: 4 MB on the default mesh)
MAX_ITER = 6  # block iterations before giving up on the warm start (then slower than a cold solve)
RENEW_ITER = 5  # a warm solve that took more iterations renews the stored factorization (next solve)
# ... as does a design more than RENEW_FAR from the factor's: A0^-1 stands for A^-1 in the bounds, and
# within a few % of the parameters the two norms differ by well under the 1.8x margin between the
# accepted bound (5.5e-7 on frequencies) and the 1e-6 asked (a 5 % thicker base: K ~15 % stiffer)
RENEW_FAR = 0.05
DROP = 1e-10  # basis directions whose A-norm^2 (Gram eigenvalue) is below DROP of the largest: dropped


def _rayleigh_ritz(B, KB, MB, p):
    """Rayleigh-Ritz on span B (N, m), given KB = K B and MB = M B (the scaled pencil, A = K + M SPD): the
    p lowest Ritz values lambda (ascending), their M-normalized vectors with K and M products, and the
    coefficients C (vectors = B C). Posed as the largest nu = x^T M x / x^T A x (nu = 1 / (1 + lambda)) in
    the A inner product: M is singular (massless drilling rotations), and directions of the basis that
    carry almost no mass then sit at nu ~ 0 instead of at lambda ~ 1 / eps, where their stiffness would
    swamp the small eigenvalues in round-off (seen: an accepted mode 2e-5 off). The basis is
    A-orthonormalized in the small space: eigenvectors of the Gram matrix scaled to a unit diagonal,
    directions below DROP (dependent within round-off) dropped (SVQB, Stathopoulos & Wu 2002, SIAM J.
    Sci. Comput. 23:2165)."""
    G = B.T @ (KB + MB)
    d = 1.0 / np.sqrt(np.abs(np.diag(G)))
    w, U = np.linalg.eigh(0.5 * (G + G.T) * np.outer(d, d))
    keep = w > DROP * w.max()
    Z = d[:, None] * U[:, keep] / np.sqrt(w[keep])
    H = Z.T @ (B.T @ MB) @ Z
    nu, V = np.linalg.eigh(0.5 * (H + H.T))
    nu, V = nu[::-1][:p], V[:, ::-1][:, :p]
    if len(nu) < p or not nu[-1] > 0:
        raise np.linalg.LinAlgError(f"the block spans fewer than {p} directions with mass")
    C = Z @ V / np.sqrt(nu)  # x^T M x = nu for x^T A x = 1: M-normalized
    return B @ C, KB @ C, MB @ C, 1.0 / nu - 1.0, C


def _error_bounds(mu, eps2, above=None):
    """Relative error bound of each Ritz value mu (ascending, > 0) of the pencil (A, M), A SPD, from
    eps2 = r^T A^-1 r / mu of its M-normalized residual r: expanding x in the eigenvectors,
    |mu - mu_j| / mu <= eps2 (1 + 1 / g), g the relative gap to the other eigenvalues. For a cluster of
    Ritz values the sum of their eps2 with the gap to the nearest Ritz value outside it bounds every
    value in it (quadratic residual bound for clusters, Mathias 1998, SIAM J. Matrix Anal. Appl.
    19:541). Clusters are runs closer than each of CLUSTERS (relative); the smallest bound is kept.
    above: a value (mu units) known to lie at or below every eigenvalue above these Ritz values (the
    Sturm cut), outside every cluster: gaps are also taken to it."""
    best = np.full(len(mu), np.inf)
    for tol in CLUSTERS:
        label = np.cumsum(np.concatenate([[True], np.diff(mu) > tol * mu[1:]])) - 1
        for c in range(label[-1] + 1):
            inside = label == c
            other = mu[~inside] if above is None else np.append(mu[~inside], above)
            if len(other) == 0:
                continue
            gap = np.min(np.abs(other[:, None] - mu[inside][None, :]), axis=0) / mu[inside]
            best[inside] = np.minimum(best[inside], eps2[inside].sum() * (1.0 + 1.0 / gap))
    return best


def transport(X, old, new):
    """Shell mode shapes X (6 n, m), DOFs (u_x, u_y, u_z, theta_x, theta_y, theta_z) per node, carried
    from node positions `old` to `new` (n, 3) m: each node's translation moves with its own rotation,
    u += theta x (new - old) (small rotations). Old shapes read at moved rib nodes otherwise strain the
    stiff rib planes: the Rayleigh-Ritz values of the previous modes after a 0.5 % rib-height step were
    off by 6 %, with the transport by 0.06 % (default mesh)."""
    Y = X.reshape(len(new), 6, -1).copy()
    Y[:, :3] += np.cross(Y[:, 3:], (new - old)[:, :, None], axis=1)
    return Y.reshape(X.shape)


def _sturm_point(lam_h, cut, f):
    """The Sturm cut c (lambda units of the scaled pencil): the fraction f of the gap above the top
    accepted Ritz value lam_h[cut - 1], counted at most STURM_SPAN wide (the Ritz value above the gap may
    be a poor upper bound, a guard far from converged)."""
    top = lam_h[cut - 1]
    return top + f * min(lam_h[cut] - top, STURM_SPAN * top)


def _accepted(mu, eps2, cut, lam_h):
    """Columns whose error bound is within RTOL: below the cut with the planned Sturm point as the next
    eigenvalue (as proved after the count), the rest (guards) never; without a cut, by Ritz-value gaps."""
    if cut is None:
        return _error_bounds(mu, eps2) <= RTOL
    conv = np.zeros(len(mu), bool)
    conv[:cut] = _error_bounds(mu[:cut], eps2[:cut], above=_sturm_point(lam_h, cut, STURM_POINTS[0]) + 1.0) <= RTOL
    return conv


def _distance(a, b):
    """Largest relative change from parameters b to a."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))


def _cut(lam_h, k):
    """Index j >= k of the first Ritz value at least GAP (relative) above its predecessor, or None."""
    for j in range(k, len(lam_h)):
        if lam_h[j] - lam_h[j - 1] >= GAP * abs(lam_h[j]):
            return j
    return None


@dataclass
class _Start:
    """A solved design of the sequence: its point (parameters), Ritz block (N, p), node positions."""
    point: np.ndarray
    basis: np.ndarray
    nodes: np.ndarray


class Reanalysis:
    """Warm-started modal solves for one mesh topology (see the module docstring). Not thread-safe:
    one object per sequence of designs (each worker process its own)."""

    def __init__(self, order=None, n_rigid=6, guard=GUARD):
        self.order, self.perm = order, dof_order(order)
        self.n_rigid, self.guard = n_rigid, guard
        self._starts = deque(maxlen=KEEP)  # the last KEEP solved designs (_Start), oldest first
        self._pattern = None
        self._first = None  # first flexible eigenvalue of the last solve (rad/s)^2
        self._factor = None  # (ShiftedFactor of A0 = (K0 - sigma M0) / (|sigma| m), sigma, m, point) or None
        self._renew = True  # factor A at the next warm solve's own design first
        self.last = None
        self.stats = Counter()
        self.iterations = 0  # block iterations of the last warm solve

    def solve(self, K, M, n_modes, nodes=None, point=None):
        """Lowest n_rigid + n_modes eigenpairs (lam (rad/s)^2 sorted, vec (N, k) M-normalized) of
        K phi = lam M phi: warm when valid, else modal.solve_modes (the reason in self.last).

        nodes: (n_nodes, 3) m, this design's shell node positions (6 DOFs per node), if the design moves
        nodes (rib heights): the start block is carried to them (transport) and its rigid columns
        replaced by the exact rigid-body fields (modal.rigid_body_modes).
        point: the design's parameters (any vector): the start is the stored design nearest to it in
        the largest relative change (an optimizer returns near earlier iterates); None, the last one."""
        K, M = check_matrices(K, M)
        if self.perm is not None and len(self.perm) != K.shape[0]:
            raise ValueError(f"Reanalysis of a {len(self.perm)}-DOF mesh asked for a {K.shape[0]}-DOF one: "
                             "one object per mesh topology")
        k = self.n_rigid + int(n_modes)
        near = self._nearest(point)
        start = near[0] if near else None
        reason = self._cannot_warm(K, M, k, nodes, start, point)
        if reason is None:
            # the start: the nearest designs' blocks together (Rayleigh-Ritz then interpolates between
            # them), each carried to this design's nodes, their rigid columns replaced by the exact ones
            blocks = [s.basis if nodes is None else transport(s.basis, s.nodes, nodes) for s in near
                      if s is start or _distance(point, s.point) <= FAR]
            rigid = blocks[0][:, : self.n_rigid] if nodes is None else rigid_body_modes(nodes, np.zeros(3))
            basis = np.hstack([rigid[:, : self.n_rigid]] + [b[:, self.n_rigid:] for b in blocks])
            try:
                lam, vec, reason = self._warm(K, M, k, basis, point)
            except np.linalg.LinAlgError as exc:
                reason = f"dense linear algebra failed: {exc}"
            except EigenSolverError as exc:  # a singular K - c M, rigid modes not separated
                reason = f"warm solve failed: {exc.reason}"
            if reason is None:
                self._keep(point, self._block, nodes)
                self.last = "warm"
                self.stats["warm"] += 1
                return lam, vec
        self.last = reason
        self.stats["cold"] += 1
        self.stats[reason.split(":")[0]] += 1  # the kind of reason (the text before the colon)
        lam, vec = solve_modes(K, M, n_modes, self.order, self.n_rigid)
        rng = np.random.default_rng(54321)  # guard vectors: any start; they improve over the sequence
        if self._pattern is None or not self._same_pattern(K, M):
            self._starts.clear()
            self._pattern = tuple(a.copy() for a in self._signature(K, M))
        self._keep(point, np.hstack([vec, rng.standard_normal((K.shape[0], self.guard))]), nodes)
        self._first = lam[self.n_rigid]
        self._renew = True
        return lam, vec

    # ------------------------------------------------------------------------------------------
    def _keep(self, point, basis, nodes):
        self._starts.append(_Start(None if point is None else np.array(point, float), basis,
                                   None if nodes is None else np.array(nodes)))

    def _nearest(self, point):
        """Up to NEAREST stored designs, nearest first (point None: the last one only)."""
        if not self._starts:
            return []
        if point is None or any(s.point is None or s.point.shape != np.shape(point) for s in self._starts):
            return [self._starts[-1]]
        order = np.argsort([_distance(point, s.point) for s in self._starts], kind="stable")
        return [self._starts[i] for i in order[:NEAREST]]

    @staticmethod
    def _signature(K, M):
        return (K.indptr, K.indices, M.indptr, M.indices)

    def _same_pattern(self, K, M):
        return all(a.shape == b.shape and np.array_equal(a, b) for a, b in zip(self._pattern, self._signature(K, M)))

    def _cannot_warm(self, K, M, k, nodes, start, point):
        if start is None:
            return "first solve"
        if start.basis.shape[0] != K.shape[0] or not self._same_pattern(K, M):
            return "topology changed: another sparsity pattern"
        if point is not None and start.point is not None and _distance(point, start.point) > FAR:
            return f"start too far: parameters {100 * _distance(point, start.point):.1f} % from the nearest solved design"
        if k + self.guard > start.basis.shape[1]:
            return "more modes asked than the start block holds"
        if (nodes is None) != (start.nodes is None) or (nodes is not None and 6 * len(nodes) != K.shape[0]):
            return "node positions: given for one design of the sequence only, or not 6 DOFs per node"
        return None

    def _preconditioner(self, K, M, point):
        """The stored factorization (factor, sigma, m_scale, point), renewed at this design when flagged
        or when the factor's design is more than RENEW_FAR from this one."""
        far = (point is not None and self._factor is not None and self._factor[3] is not None
               and _distance(point, self._factor[3]) > RENEW_FAR)
        if self._renew or self._factor is None or far:
            # shift: a fraction of the last first flexible eigenvalue (never above the cold solve's shift):
            # the flexible eigenvalues then stay well above the round-off of the rigid ones
            sigma = min(default_shift(K, M), -SHIFT_WARM * self._first)
            m_scale = float(M.diagonal().max())
            A = K * (1.0 / (abs(sigma) * m_scale)) + M * (1.0 / m_scale)
            self._factor = (ShiftedFactor(A, self.perm, sigma), sigma, m_scale,
                            None if point is None else np.array(point, float))
            self._renew = False
            self.stats["factorizations"] += 1
        return self._factor

    def _warm(self, K, M, k, basis, point):
        """(lam, vec, None) from the start block (N, p), or (None, None, reason); the converged block in
        self._block."""
        lu, sigma, m_scale, _ = self._preconditioner(K, M, point)
        Kh, Mh = K * (1.0 / (abs(sigma) * m_scale)), M * (1.0 / m_scale)  # as the factor: order one
        p = k + self.guard
        X, KX, MX, lam_h, _ = _rayleigh_ritz(basis, Kh @ basis, Mh @ basis, p)
        P = KP = MP = None
        conv = np.zeros(p, bool)
        eps2 = np.full(p, np.inf)  # squared relative residuals (A^-1 norm), per column
        W = np.zeros_like(X)
        for it in range(1, MAX_ITER + 1):
            R = KX - MX * lam_h
            mu = lam_h + 1.0  # eigenvalues of the shifted pencil (A, M), > 0
            cut = _cut(lam_h, k)
            todo, checked = ~conv, np.zeros(p, bool)  # soft locking: accepted columns not solved again ...
            while todo.any():
                a = np.flatnonzero(todo)
                W[:, a] = lu.solve(R[:, a])
                eps2[a] = np.maximum(np.einsum("ij,ij->j", R[:, a], W[:, a]), 0.0) / mu[a]
                checked |= todo
                conv = _accepted(mu, eps2, cut, lam_h)
                # ... until all are accepted: then the stale ones once (Rayleigh-Ritz mixes and re-sorts
                # every column, so an accepted column may since hold another vector)
                todo = np.zeros(p, bool)
                if cut is not None and np.all(conv[:cut]):
                    todo[:cut] = ~checked[:cut]
            if cut is not None and np.all(conv[:cut]):
                break
            # expand by the preconditioned residuals of the pairs not accepted (all solved for just now)
            a = np.flatnonzero(~conv)
            blocks = [(X, KX, MX), (W[:, a], Kh @ W[:, a], Mh @ W[:, a])]
            if P is not None:
                blocks.append((P, KP, MP))
            B, KB, MB = (np.hstack(parts) for parts in zip(*blocks))
            X, KX, MX, lam_h, C = _rayleigh_ritz(B, KB, MB, p)
            # P: the step, the new block's part outside the old one (Knyazev's LOBPCG direction)
            P, KP, MP = B[:, p:] @ C[p:], KB[:, p:] @ C[p:], MB[:, p:] @ C[p:]
        else:
            return None, None, f"no convergence: {MAX_ITER} block iterations"
        self.iterations = it
        first = lam_h[min(self.n_rigid, p - 1)]
        if first < 2.0:
            return None, None, "first flexible eigenvalue below 2 |sigma| (the preconditioner's shift)"
        perm = self.perm if self.perm is not None else np.arange(K.shape[0])
        for f in STURM_POINTS:  # a second point, nearer the wanted ones, when the count disagrees
            c = _sturm_point(lam_h, cut, f)
            count = ShiftedFactor(Kh - c * Mh, perm, c * abs(sigma)).negative_pivots()
            self.stats["sturm counts"] += 1
            if count == cut:
                break
        if count is None:
            return None, None, "inertia not available: the factorization of K - c M pivoted"
        if count < cut:
            return None, None, f"inertia unreliable: {count} negative pivots, fewer than the {cut} accepted Ritz values"
        if count > cut:
            return None, None, f"missed mode: {count} eigenvalues below the cut, {cut} Ritz values"
        # proved: the next eigenvalue lies above c, which bounds the gap of the top accepted ones
        if not np.all(_error_bounds(mu[:cut], eps2[:cut], above=c + 1.0) <= RTOL):
            return None, None, "gap not proved: error bounds above RTOL with the Sturm cut as the next eigenvalue"
        lam = abs(sigma) * lam_h[:k]
        check_separation(lam, self.n_rigid, problem_scales(K, M)[1])
        self._block, self._first = X, abs(sigma) * first
        self._renew = it > RENEW_ITER
        vec = X[:, :k] / np.sqrt(np.einsum("ij,ij->j", X[:, :k], M @ X[:, :k]))
        return lam, vec, None
