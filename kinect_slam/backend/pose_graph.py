"""Keyframe pose graph in GTSAM: iSAM2 online, Levenberg-Marquardt at the end.

One Pose3 per keyframe (T_world_keyframe); odometry edges are BetweenFactorPose3 with Gaussian
noise from the registration's information; loop edges get a Cauchy robust model on top; a tight
prior holds the first keyframe. Only this module and backend/bundle.py import gtsam.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import gtsam
import numpy as np

from kinect_slam.geometry import invert, rotation_angle

log = logging.getLogger(__name__)

ODOMETRY, LOOP, WINDOW = 'odometry', 'loop', 'window'
ROBUST = (LOOP, WINDOW)  # verified registrations between non-consecutive keyframes
# an information's most negative eigenvalue beyond this share of its largest is no rounding
INDEFINITE = 1e-8


def anchor(key: int, T_world_keyframe: np.ndarray) -> gtsam.PriorFactorPose3:
    """The tight prior that holds a graph's first keyframe where it is (1e-4 rad and m)."""
    return gtsam.PriorFactorPose3(key, gtsam.Pose3(T_world_keyframe),
                                  gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-4] * 6)))


@dataclass
class Edge:
    """T_i_j: pose of keyframe j in keyframe i; information 6x6 (rx, ry, rz, tx, ty, tz),
    GTSAM's tangent convention (right perturbation T_i_j exp(xi))."""

    i: int
    j: int
    T_i_j: np.ndarray
    information: np.ndarray
    kind: str
    active: bool = True

    def to_dict(self) -> dict:
        return {'i': self.i, 'j': self.j, 'kind': self.kind, 'active': self.active,
                'T_i_j': self.T_i_j.tolist(), 'information': self.information.tolist()}

    @classmethod
    def from_dict(cls, values: dict) -> 'Edge':
        return cls(values['i'], values['j'], np.asarray(values['T_i_j'], dtype=np.float64),
                   np.asarray(values['information'], dtype=np.float64), values['kind'],
                   values['active'])


def sound(edge: Edge) -> Edge:
    """The edge, or a copy holding a weak information (1 m and 1 rad) where its own is grossly
    indefinite. Rounding leaves an information a little off positive semi-definite (between_
    factor projects it back); far off, it is broken (a covariance inverted where it was near
    singular), and its positive part is no measurement either. Kept, such an edge pulls the
    graph along whatever its positive part says: an odometry window solved on one ran a metre
    away (docs/measurements.md, Tracking on hard data). Weak, it keeps the graph connected, as
    Slam._tracking_information does with a non-finite one."""
    values = np.linalg.eigvalsh(0.5 * (edge.information + edge.information.T))
    if values[0] >= -INDEFINITE * max(values[-1], 0.0):
        return edge
    log.warning('edge %d-%d (%s): information not positive semi-definite (eigenvalues %.3g to '
                '%.3g): a weak one is used', edge.i, edge.j, edge.kind, values[0], values[-1])
    return Edge(edge.i, edge.j, edge.T_i_j, np.eye(6), edge.kind, edge.active)


def left_to_right_information(T: np.ndarray, information_left: np.ndarray) -> np.ndarray:
    """Information of T for the right perturbation T exp(xi) from that of exp(xi) T.

    exp(xi_left) T = T exp(Ad_{T^-1} xi_left), so xi_left = Ad_T xi_right and
    Lambda_right = Ad_T^T Lambda_left Ad_T (rotation-first ordering on both sides).
    """
    adjoint = gtsam.Pose3(T).AdjointMap()
    return adjoint.T @ information_left @ adjoint


class PoseGraph:
    """Keyframe poses with odometry and loop constraints."""

    def __init__(self, loop_cauchy_scale: float = 1.0, information_scale: float = 1.0,
                 relinearize_threshold: float = 0.01):
        self.loop_cauchy_scale = loop_cauchy_scale
        # registration information treats residuals as independent; scale it to realism
        self.information_scale = information_scale
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(relinearize_threshold)
        params.relinearizeSkip = 1
        self._params = params
        self.isam = gtsam.ISAM2(params)
        self.edges: list[Edge] = []
        self.poses: dict[int, np.ndarray] = {}
        self._pending_graph = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()
        self.update_ms: list[float] = []

    def __len__(self) -> int:
        return len(self.poses)

    def add_keyframe(self, key: int, T_world_keyframe: np.ndarray) -> None:
        """A new variable with its initial guess; the first one also gets the prior."""
        if not self.poses:
            self._pending_graph.add(anchor(key, T_world_keyframe))
        self._pending_values.insert(key, gtsam.Pose3(T_world_keyframe))
        self.poses[key] = T_world_keyframe.copy()

    def add_edge(self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray,
                 kind: str = ODOMETRY) -> Edge:
        """Add T_i_j with its (right-perturbation, rotation-first) information.

        Raises ValueError (and adds nothing) when either holds a non-finite value."""
        return self.add(Edge(i, j, T_i_j, information, kind))

    def add(self, edge: Edge) -> Edge:
        """Add a copy of `edge` (add_edge); returns the copy the graph holds."""
        if not (np.all(np.isfinite(edge.T_i_j)) and np.all(np.isfinite(edge.information))):
            raise ValueError(f'edge {edge.i}-{edge.j}: non-finite transform or information')
        edge = sound(edge)
        edge = Edge(edge.i, edge.j, edge.T_i_j.copy(), edge.information.copy(), edge.kind,
                    edge.active)
        self.edges.append(edge)
        self._pending_graph.add(self._factor(edge))
        return edge

    def _factor(self, edge: Edge, robust: bool = True) -> gtsam.BetweenFactorPose3:
        return between_factor(edge, self.loop_cauchy_scale, self.information_scale, robust)

    def update(self, extra_iterations: int = 0) -> None:
        """One iSAM2 step with what was added since the last one."""
        start = time.perf_counter()
        try:
            self.isam.update(self._pending_graph, self._pending_values)
            for _ in range(extra_iterations):
                self.isam.update()
        finally:  # what failed is not offered again with every later keyframe
            self._pending_graph = gtsam.NonlinearFactorGraph()
            self._pending_values = gtsam.Values()
        estimate = self.isam.calculateEstimate()
        for key in self.poses:
            self.poses[key] = estimate.atPose3(key).matrix()
        self.update_ms.append((time.perf_counter() - start) * 1e3)

    def residual(self, edge: Edge) -> tuple[float, float]:
        """(translation m, rotation deg) between an edge and the current poses."""
        error = invert(edge.T_i_j) @ invert(self.poses[edge.i]) @ self.poses[edge.j]
        return float(np.linalg.norm(error[:3, 3])), float(np.degrees(rotation_angle(error)))

    def optimize_batch(self, max_loop_residual_m: float = 0.1, max_loop_residual_deg: float = 5.0,
                       max_chi2: float = 50.0) -> list[Edge]:
        """Levenberg-Marquardt on the whole graph, in two stages. Returns the removed edges.

        A robust kernel bounds the pull of a loop edge, so from a drifted start a true loop
        with a large residual would barely move the graph. The verified loops are therefore
        first solved as Gaussian. A wrong loop then shows as strain: its own residual, or the
        whitened error (chi^2, scaled information) of the edges it bends; while any edge is
        strained beyond max_chi2, or a loop edge disagrees by more than the metric limits, the
        worst loop edge is removed and the graph solved again. The survivors are then solved with
        their Cauchy model from that start, where they sit in the kernel's quadratic zone.
        iSAM2 is rebuilt on the result.
        """
        removed: list[Edge] = []
        while True:
            values = self._solve(robust=False)
            loops = [e for e in self.edges if e.kind in ROBUST and e.active]
            if not loops:
                break
            chi2 = {id(e): 2.0 * self._factor(e, robust=False).error(values)
                    for e in self.edges if e.active}
            strained = max(chi2.values()) > max_chi2
            off = [e for e in loops if self.residual(e)[0] > max_loop_residual_m
                   or self.residual(e)[1] > max_loop_residual_deg]
            if not strained and not off:
                break
            worst = max(off or loops, key=lambda e: chi2[id(e)])
            log.warning('loop edge %d-%d removed: residual %.3f m / %.2f deg, chi2 %.1f after '
                        'optimization', worst.i, worst.j, *self.residual(worst), chi2[id(worst)])
            worst.active = False
            removed.append(worst)
        self._solve(robust=True)
        self.rebuild()
        return removed

    def _solve(self, robust: bool) -> gtsam.Values:
        graph, values = self._full_problem(robust)
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(100)
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        for key in self.poses:
            self.poses[key] = result.atPose3(key).matrix()
        return result

    def _full_problem(self, robust: bool = True
                      ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        graph = gtsam.NonlinearFactorGraph()
        first = min(self.poses)
        graph.add(anchor(first, self.poses[first]))
        for edge in self.edges:
            if edge.active:
                graph.add(self._factor(edge, robust))
        values = gtsam.Values()
        for key, pose in self.poses.items():
            values.insert(key, gtsam.Pose3(pose))
        return graph, values

    def state(self) -> list[dict]:
        """The edges, JSON-able (the poses are the keyframes')."""
        return [edge.to_dict() for edge in self.edges]

    def restore(self, poses: dict[int, np.ndarray], state: list[dict]) -> None:
        """The graph of saved poses (T_world_keyframe) and state() edges, ready for updates."""
        self.poses = {key: np.array(T, dtype=np.float64) for key, T in poses.items()}
        self.edges = [Edge.from_dict(values) for values in state]
        if self.poses:
            self.rebuild()

    def rebuild(self) -> None:
        """A fresh iSAM2 holding every active edge, linearized at the current poses."""
        graph, values = self._full_problem()
        self.isam = gtsam.ISAM2(self._params)
        self.isam.update(graph, values)
        self._pending_graph = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()


def between_factor(edge: Edge, cauchy_scale: float, information_scale: float,
                   robust: bool = True) -> gtsam.BetweenFactorPose3:
    """The factor of an edge: its information scaled by information_scale, made positive
    semi-definite, and under a Cauchy kernel of cauchy_scale for the ROBUST kinds."""
    information = 0.5 * (edge.information + edge.information.T) * information_scale
    # positive semi-definite (rounding can leave tiny negative eigenvalues, which make
    # iSAM2's system indeterminate), and degenerate directions kept solvable
    values, vectors = np.linalg.eigh(information)
    if values[0] < 0:
        information = (vectors * np.maximum(values, 0.0)) @ vectors.T
    information += np.eye(6) * 1e-6
    noise = gtsam.noiseModel.Gaussian.Information(information)
    if edge.kind in ROBUST and robust:
        noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Cauchy.Create(cauchy_scale), noise)
    return gtsam.BetweenFactorPose3(edge.i, edge.j, gtsam.Pose3(edge.T_i_j), noise)


class LocalWindow:
    """The odometry-only counterpart of the pose graph: the last `size` keyframes with the edges
    among them, solved by Levenberg-Marquardt whenever a keyframe joins. The oldest keyframe
    in the window holds still (a tight prior), so the window corrects the recent keyframes
    relative to the older map instead of floating; keyframes that leave keep their last pose.
    """

    def __init__(self, size: int, cauchy_scale: float = 1.0, information_scale: float = 1.0):
        self.size = size
        self.cauchy_scale, self.information_scale = cauchy_scale, information_scale
        self.poses: dict[int, np.ndarray] = {}
        self.edges: list[Edge] = []
        self.solve_ms: list[float] = []

    def add(self, key: int, T_world_keyframe: np.ndarray, edges: list[Edge],
            current: dict[int, np.ndarray] | None = None) -> dict[int, np.ndarray]:
        """Keyframe `key` joins with its edges (to keyframes in the window; others are dropped);
        returns the optimized T_world_keyframe of every keyframe in the window. current: the
        window keyframes' poses as they are now (moved by a pose graph since), if any."""
        self.poses.update({k: np.array(T, dtype=np.float64) for k, T in (current or {}).items()
                           if k in self.poses})
        self.poses[key] = np.array(T_world_keyframe, dtype=np.float64)
        while len(self.poses) > self.size:
            del self.poses[min(self.poses)]
        self.edges = [e for e in self.edges + [sound(edge) for edge in edges]
                      if e.i in self.poses and e.j in self.poses]
        if len(self.poses) < 3 or not any(e.kind == WINDOW for e in self.edges):
            return dict(self.poses)  # a chain of tracking edges alone has nothing to correct
        start = time.perf_counter()
        graph = gtsam.NonlinearFactorGraph()
        oldest = min(self.poses)
        graph.add(anchor(oldest, self.poses[oldest]))
        for edge in self.edges:
            graph.add(between_factor(edge, self.cauchy_scale, self.information_scale))
        values = gtsam.Values()
        for k, pose in self.poses.items():
            values.insert(k, gtsam.Pose3(pose))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(20)
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        for k in self.poses:
            self.poses[k] = result.atPose3(k).matrix()
        self.solve_ms.append((time.perf_counter() - start) * 1e3)
        return dict(self.poses)
