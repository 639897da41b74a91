"""Marginal covariances of a least-squares problem's variables, in the world frame.

The covariance of a solution of ``min ‖r(z)‖²`` (whitened residuals, the objectives of
:mod:`gtpslam_env.game`) is the Laplace approximation ``(JᵀJ)⁻¹`` at the solution: the
inverse Gauss–Newton Hessian, exactly what GTSAM's ``Marginals`` computes from the graph
linearised there. :func:`marginal_covariances` linearises the problem's graph at given
arrays with its custom terms primed (as the Python LM does, :mod:`gtpslam_env.solver.lm`),
eliminates it once into a Bayes tree (GTSAM's sparse multifrontal Cholesky) and reads
each variable's marginal block with ``Marginals.marginalCovariance`` (per key: the Bayes
tree caches the separator marginals it passes through, so the whole set costs about one
more sweep of the tree; no dense inverse of the information matrix is formed). Bundle
adjustment's vehicle positions, leaves of its graph, get theirs from their one factor and
the observer pose's marginal instead (exact, and about 3× faster than the per-key read-out:
see ``_position_marginals``).

Frames. GTSAM's Pose2 tangent is the body frame: a pose ``(p, θ)`` retracted by ``δ`` has
world position ``p + R(θ) δ_xy`` and heading ``θ + δ_θ``, so a Pose2 marginal ``Σ_body``
is in the world frame ``T Σ_body Tᵀ`` with ``T = blockdiag(R(θ), 1)``
(:func:`pose_covariance_to_world`). Point2 tangents (landmarks, bundle adjustment's
vehicle positions) are already world-frame.

What is filled in, for ``states`` ``(N, K+1, 3, 3)`` and ``landmarks`` ``(L, 2, 2)``:

- a Pose2 state variable: its world-frame 3×3 marginal;
- a Point2 position variable (``layout.positions``): the 2×2 position block, the heading
  row and column NaN (the heading is not a variable of the problem);
- a known start (``layout.free_initial[i]`` False): zeros (known exactly);
- everything else (states of players the problem does not estimate, landmarks that are
  not variables): NaN, "no covariance".
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import gtsam
import numpy as np

from gtpslam_env.game import Game, Measurements
from gtpslam_env.solver.factors import Arrays, LeastSquaresProblem, build_problem
from gtpslam_env.solver.variables import landmark_key, position_key, state_key


@dataclass(frozen=True)
class MarginalCovariances:
    """World-frame marginal covariances of a problem's variables (see the module docstring).

    ``issue`` is ``""`` when every filled block is finite and positive definite, else why
    not (the system was singular, or which blocks are not PD); the blocks are kept as
    computed either way. ``wall_time`` [s]: linearisation, elimination and read-out.
    """

    states: np.ndarray  # (N, K+1, 3, 3)
    landmarks: np.ndarray  # (L, 2, 2)
    issue: str
    wall_time: float


def rotation_to_world(theta: np.ndarray) -> np.ndarray:
    """``T = blockdiag(R(θ), 1)`` ``(..., 3, 3)``: body-frame Pose2 tangent → world-frame ``(x, y, θ)``."""
    theta = np.asarray(theta, dtype=float)
    c, s = np.cos(theta), np.sin(theta)
    t = np.zeros(theta.shape + (3, 3))
    t[..., 0, 0], t[..., 0, 1] = c, -s
    t[..., 1, 0], t[..., 1, 1] = s, c
    t[..., 2, 2] = 1.0
    return t


def pose_covariance_to_world(cov_body: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """World-frame covariances ``T Σ Tᵀ`` of GTSAM Pose2 marginals ``Σ`` ``(..., 3, 3)`` (body-frame
    tangent ``[x_body, y_body, θ]``) of poses with headings ``theta`` ``(...)``."""
    t = rotation_to_world(theta)
    return t @ np.asarray(cov_body, dtype=float) @ np.swapaxes(t, -1, -2)


def linearize_at(
    problem: LeastSquaresProblem, arrays: Arrays | None = None
) -> tuple[gtsam.GaussianFactorGraph, gtsam.Values]:
    """``problem.graph`` linearised at ``arrays`` (default ``problem.base``), custom terms primed."""
    arrays = problem.base if arrays is None else arrays
    values = problem.layout.to_values(*arrays)
    problem.prime(*arrays)
    try:
        return problem.graph.linearize(values), values
    finally:
        problem.unprime()


def marginal_covariances(
    problem: LeastSquaresProblem, arrays: Arrays | None = None, *, n_landmarks: int | None = None
) -> MarginalCovariances:
    """World-frame marginal covariances of ``problem``'s variables at ``arrays`` (default its
    ``base``; pass the solution): ``(JᵀJ)⁻¹`` of the graph linearised there.

    ``n_landmarks``: rows of the landmark output (default ``len(arrays[2])``, 0 without
    landmarks). Never raises for a singular or indefinite system: the result's ``issue``
    says what went wrong (a singular system leaves every block NaN).
    """
    start = time.perf_counter()
    arrays = problem.base if arrays is None else arrays
    states = np.asarray(arrays[0], dtype=float)
    n, k1 = states.shape[:2]
    n_lm = (0 if arrays[2] is None else len(arrays[2])) if n_landmarks is None else int(n_landmarks)
    layout = problem.layout
    out_states = np.full((n, k1, 3, 3), np.nan)
    out_lms = np.full((n_lm, 2, 2), np.nan)
    for i in range(n):
        if not layout.free_initial[i]:
            out_states[i, 0] = 0.0
    issue = ""
    if layout.keys_with_dims():
        linear, values = linearize_at(problem, arrays)
        try:
            marginals = gtsam.Marginals(linear, values)
        except RuntimeError as exc:  # an indeterminant (singular) system
            marginals = None
            issue = f"the information matrix is singular at the estimate ({_first_line(exc)})"
        if marginals is not None:
            try:
                issue = _read_out(marginals, linear, layout, states, out_states, out_lms)
            except (RuntimeError, np.linalg.LinAlgError) as exc:  # GTSAM refused a marginal
                issue = f"a marginal covariance could not be read from the Bayes tree ({_first_line(exc)})"
        del linear, values, marginals  # the Bayes tree's teardown is part of the time
    return MarginalCovariances(out_states, out_lms, issue, time.perf_counter() - start)


def _read_out(
    marginals: gtsam.Marginals, linear: gtsam.GaussianFactorGraph, layout, states: np.ndarray, out_states, out_lms
) -> str:
    bad: list[str] = []
    pose_body: dict[int, np.ndarray] = {}
    for i in layout.players:
        first = layout.first_step(i)
        keys = [state_key(i, k) for k in range(first, layout.horizon + 1)]
        body = np.array([marginals.marginalCovariance(key) for key in keys])
        pose_body.update(zip(keys, body, strict=True))
        out_states[i, first:] = pose_covariance_to_world(body, states[i, first:, 2])
        bad += [f"x[{i},{k}]" for k in first + np.flatnonzero(~positive_definite(out_states[i, first:]))]
    if layout.positions:
        i, k = np.array(layout.positions).T
        out_states[i, k, :2, :2] = _position_marginals(marginals, linear, layout, pose_body)
        bad += [f"p[{i[m]},{k[m]}]" for m in np.flatnonzero(~positive_definite(out_states[i, k, :2, :2]))]
    if layout.landmarks:
        j = np.array(layout.landmarks)
        out_lms[j] = [marginals.marginalCovariance(landmark_key(int(m))) for m in j]
        bad += [f"landmark {j[m]}" for m in np.flatnonzero(~positive_definite(out_lms[j]))]
    if not bad:
        return ""
    more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
    return f"marginal covariances not positive definite: {', '.join(bad[:5])}{more}"


def _position_marginals(
    marginals: gtsam.Marginals, linear: gtsam.GaussianFactorGraph, layout, pose_body: dict[int, np.ndarray]
) -> np.ndarray:
    """Marginal covariances ``(P, 2, 2)`` of the Point2 positions of ``layout.positions``.

    A position in exactly one linear factor ``A_p δp + A_x δx − b`` whose only other key (if
    any) is a pose with a known marginal ``Σ_x`` (bundle adjustment's inter-vehicle return: a
    non-ego position seen from the ego's pose) is a leaf of the graph: the joint density is
    ``p(δp | δx) p(δx)`` with ``δp | δx ~ N(−G δx + c, (A_pᵀA_p)⁻¹)``, ``G = (A_pᵀA_p)⁻¹A_pᵀA_x``, so
    ``Σ_p = (A_pᵀA_p)⁻¹ + G Σ_x Gᵀ`` exactly; these are computed together in NumPy. Any other
    position is read from the Bayes tree (``marginalCovariance``)."""
    keys = [position_key(i, k) for i, k in layout.positions]
    index = {key: m for m, key in enumerate(keys)}
    owners: list[list[int]] = [[] for _ in keys]
    for f in range(linear.size()):
        for key in linear.at(f).keys():
            m = index.get(key)
            if m is not None:
                owners[m].append(f)
    out = np.empty((len(keys), 2, 2))
    leaves: dict[int, list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]] = {}  # rows -> (m, A_p, A_x, Σ_x)
    for m, key in enumerate(keys):
        factor = linear.at(owners[m][0]) if len(owners[m]) == 1 else None
        fkeys = list(factor.keys()) if factor is not None else []
        others = [k for k in fkeys if k != key]
        if factor is None or len(others) > 1 or any(o not in pose_body for o in others):
            out[m] = marginals.marginalCovariance(key)
            continue
        a, _ = factor.jacobian()
        first = fkeys[0] == key  # columns in key order: Point2 2, Pose2 3
        a_p = a[:, :2] if first else a[:, 3:5]
        a_x = (a[:, 2:5] if first else a[:, :3]) if others else np.zeros((a.shape[0], 3))
        sigma_x = pose_body[others[0]] if others else np.zeros((3, 3))
        leaves.setdefault(a.shape[0], []).append((m, a_p, a_x, sigma_x))
    for group in leaves.values():
        m = np.array([g[0] for g in group])
        a_p, a_x, sigma_x = (np.array([g[j] for g in group]) for j in (1, 2, 3))
        info = np.swapaxes(a_p, 1, 2) @ a_p
        ok = np.linalg.eigvalsh(info)[:, 0] > 1e-12 * np.maximum(np.abs(info).max(axis=(1, 2)), 1e-300)
        for j in m[~ok]:  # a degenerate factor: let the Bayes tree answer (or fail) for it
            out[j] = marginals.marginalCovariance(keys[j])
        info_inv = np.linalg.inv(info[ok])
        gain = info_inv @ np.swapaxes(a_p[ok], 1, 2) @ a_x[ok]
        out[m[ok]] = info_inv + gain @ sigma_x[ok] @ np.swapaxes(gain, 1, 2)
    return out


def positive_definite(cov: np.ndarray) -> np.ndarray:
    """Per matrix of ``cov`` ``(..., d, d)``: finite and positive definite (smallest eigenvalue of
    its symmetric part > 0). ``(...)`` bool."""
    cov = np.asarray(cov, dtype=float)
    finite = np.all(np.isfinite(cov), axis=(-1, -2))
    sym = np.where(finite[..., None, None], 0.5 * (cov + np.swapaxes(cov, -1, -2)), 0.0)
    return finite & (np.linalg.eigvalsh(sym)[..., 0] > 0.0)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def potential_covariances(
    game: Game,
    states: np.ndarray,
    controls: np.ndarray,
    landmarks: np.ndarray | None,
    measurements: Measurements | None,
    n_landmarks: int,
) -> MarginalCovariances:
    """World-frame marginal covariances of the estimation game's joint potential problem
    (:func:`gtpslam_env.solver.factors.build_problem` with every player's variables) at
    ``states``/``controls``/``landmarks``: the inverse Gauss–Newton Hessian of the
    potential of ``game`` with ``measurements`` there."""
    problem = build_problem(game, None, states, controls, landmarks, measurements)
    return marginal_covariances(problem, n_landmarks=n_landmarks)


def covariance_diagnostics(cov: MarginalCovariances) -> dict[str, float | str]:
    """The ``diagnostics.extra`` entries of a covariance recovery: ``covariance_time`` [s] and
    ``covariance_issue`` (``""``: every block positive definite)."""
    return {"covariance_time": float(cov.wall_time), "covariance_issue": cov.issue}
