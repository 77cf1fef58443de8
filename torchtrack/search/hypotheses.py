"""K pose hypotheses carried through time, and the track decided over a window of frames
(beyond the paper, which kept one pose).

With few views the legs are ambiguous where they cross: the pose with the legs' angles
exchanged explains the silhouettes about as well, and a wrong choice there is never revisited
by a tracker that keeps one pose. So each sequence keeps ``K`` hypotheses from frame to frame.
Every frame each kept hypothesis proposes itself and its legs swapped (``proposals``; where
fewer than ``K`` are distinct, the first one's constant-velocity prediction and random
perturbations fill up to ``2 K``; where ``K`` are, the first one's prediction takes the place of
the last one's swap, so that the onset of a fast motion, a knee raised, is followed from a start
already moving), all are fitted in one batch (each start's legs held to its own reading at the
coarse levels: ``Tracker.fit``'s ``motion``), and the ``K`` cheapest that
differ in where the legs are (``distinct``) are kept. Which of them is written is decided
``delay`` frames later by dynamic programming over the kept hypotheses of the frames between
(``PathWindow``, a fixed-lag Viterbi search): a path's cost is the sum over its frames of the
E_S of its pose (in units of ``ES_UNIT``) and of the squared acceleration of the legs' joints
(knees and ankles, in units of ``ACCEL_UNIT``) from the path's two frames before. Legs that
bounce off each other instead of crossing are continuous in position but not in velocity, and
a swap between two hypotheses is a jump; the second-order term is what tells them from the
true crossing while the silhouettes cannot. A body lost and found again by the whole-body
search (``search.recovery.replaced``) is a jump too, which the acceleration would keep the path
from ever taking (0.4 m in one frame costs some 300 points): such a node restarts the path, its
jump free, and from there E_S and smoothness decide as everywhere.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import torch

from torchtrack.body.model import JOINT_INDEX
from torchtrack.fit.tracker import Tracker

ES_UNIT = 0.01          # E_S (fraction, mean over the tracking views) worth one unit of path cost: one point
ACCEL_UNIT = 60.0       # m/s^2 of one leg joint's acceleration worth one unit (squared) of path cost
DISTINCT = 0.05         # metres: kept hypotheses differ by at least this at some knee or ankle
#: The joints whose positions tell hypotheses apart and whose accelerations the path cost penalizes
PATH_JOINTS = [JOINT_INDEX[n] for n in ("l_knee", "l_ankle", "r_knee", "r_ankle")]


def leg_points(joints: torch.Tensor) -> np.ndarray:
    """joints: (N, 17, 3) metres -> (N, J, 3) float64, the ``PATH_JOINTS``."""
    return joints[:, PATH_JOINTS].detach().double().cpu().numpy()


def accelerations(a: np.ndarray, b: np.ndarray, c: np.ndarray, fps: float) -> np.ndarray:
    """Path cost of the legs' joints at three consecutive frames: ``sum ||c - 2 b + a||^2``
    over the joints, the second difference taken as m/s^2 and divided by ``ACCEL_UNIT``.
    a, b, c: (Na, J, 3), (Nb, J, 3), (Nc, J, 3) -> (Na, Nb, Nc)"""
    second = c[None, None] - 2 * b[None, :, None] + a[:, None, None]          # (Na, Nb, Nc, J, 3)
    return ((second * (fps * fps / ACCEL_UNIT)) ** 2).sum((-1, -2))


def _smooth(a: np.ndarray, b: np.ndarray, c: np.ndarray, fps: float, restart_b: np.ndarray | None,
            restart_c: np.ndarray | None) -> np.ndarray:
    """``accelerations``, waived where the middle or last node restarts (``best_path``): (Na, Nb, Nc)"""
    cost = accelerations(a, b, c, fps)
    if restart_b is not None:
        cost = cost * ~restart_b[None, :, None] * ~restart_c[None, None, :]
    return cost


def best_path(unary: list[np.ndarray], points: list[np.ndarray], fps: float,
              restart: list[np.ndarray] | None = None) -> tuple[list[int], np.ndarray]:
    """The cheapest sequence of one hypothesis per frame (Viterbi over pairs of consecutive
    frames, since the cost is second-order): cost = sum of ``unary`` over the path's nodes +
    ``accelerations`` of every three consecutive ones, except those that jump to a restarting
    node (the two whose second difference spans the jump into it).

    unary: per frame (N_t,);  points: per frame (N_t, J, 3);  restart: per frame (N_t,) bool,
    or None (none)  ->  the path's node per frame and the cheapest cost of a path ending at
    each node of the last frame (N_last,)"""
    T = len(unary)
    if T == 1:
        return [int(np.argmin(unary[0]))], unary[0].copy()
    r = restart or [None] * T
    D = unary[0][:, None] + unary[1][None, :]                              # (N0, N1): pairs (t - 1, t)
    back = []
    for t in range(2, T):
        total = D[:, :, None] + _smooth(points[t - 2], points[t - 1], points[t], fps, r[t - 1], r[t])   # (h, i, j)
        back.append(total.argmin(0))                                       # (N_{t-1}, N_t)
        D = total.min(0) + unary[t][None, :]
    end = D.min(0)
    j = int(np.argmin(end))
    i = int(np.argmin(D[:, j]))
    path = [i, j]
    for b in reversed(back):
        path.insert(0, int(b[path[0], path[1]]))
    return path, end


def brute_force_path(unary: list[np.ndarray], points: list[np.ndarray], fps: float,
                     restart: list[np.ndarray] | None = None) -> tuple[list[int], float]:
    """``best_path`` by trying every sequence (exponential: for checking it on a few frames)."""
    best, cost = None, np.inf
    for path in itertools.product(*(range(len(u)) for u in unary)):
        c = sum(float(u[k]) for u, k in zip(unary, path))
        at = [p[k:k + 1] for p, k in zip(points, path)]                     # (1, J, 3) per frame
        free = [bool(r[k]) for r, k in zip(restart, path)] if restart else [False] * len(path)
        c += sum(float(accelerations(at[t - 2], at[t - 1], at[t], fps)[0, 0, 0]) for t in range(2, len(path))
                 if not (free[t - 1] or free[t]))
        if c < cost:
            best, cost = list(path), c
    return best, cost


def distinct(costs: np.ndarray, points: np.ndarray, count: int, apart: float = DISTINCT) -> list[int]:
    """At most ``count`` candidates, cheapest first, each farther than ``apart`` (metres, at some
    joint) from every one kept before it. costs: (N,);  points: (N, J, 3)  ->  indices"""
    kept: list[int] = []
    for i in (int(i) for i in np.argsort(costs, kind="stable")):
        if all(np.linalg.norm(points[i] - points[k], axis=-1).max() > apart for k in kept):
            kept.append(i)
        if len(kept) == count:
            break
    return kept


def proposals(tracker: Tracker, kept: torch.Tensor, previous: torch.Tensor, count: int,
              generator: torch.Generator | None) -> tuple[torch.Tensor, list[int]]:
    """The ``count`` starts fitted for one sequence's M kept hypotheses: each one and it with its
    legs swapped, then, filling up, the first one's constant-velocity prediction and random
    perturbations of it (``Tracker.hypotheses``); with no room to fill (2 M = count), the first
    one's prediction in place of the last one's swap. kept, previous: (M, 36) the kept poses,
    cheapest first, and each one's pose the frame before (2 M <= count)  ->  (count, 36) and,
    per start, the kept hypothesis it comes from"""
    starts = [tracker.hypotheses(p[None], None, kinds=("swap",)) for p in kept]
    origins = [k // 2 for k in range(2 * len(kept))]
    fill = count - 2 * len(kept)
    moving = tracker.hypotheses(kept[:1], generator, previous[:1], kinds=("velocity", "random"),
                                count=max(fill, 1) + 1)[1:]                       # (max(fill, 1), 36)
    if fill > 0:
        starts.append(moving)
        origins += [0] * fill
    else:
        starts[-1] = torch.cat([starts[-1][:1], moving])
        origins[-1] = 0
    return torch.cat(starts), origins


@dataclass
class Decided:
    """One frame as written: pose (36,), E_S per tracking view (V,), joints (17, 3), judged lost."""
    pose: torch.Tensor
    es: torch.Tensor
    joints: torch.Tensor
    lost: bool


class PathWindow:
    """The undecided frames of one sequence and the fixed-lag decision over them.

    Each frame's kept hypotheses are pushed with their E_S and leg joints; once more than
    ``delay`` frames are undecided, the oldest is decided as the best path's node there
    (``best_path`` from the last two decided frames, which the path must continue). ``flush``
    decides the rest as the best path's (the end of a sequence, or an interruption). A node
    pushed as restarting (a pose searched anew where the tracking failed) is reached without
    the acceleration of the jump to it."""

    def __init__(self, delay: int, fps: float):
        self.delay, self.fps = delay, fps
        self.anchors: list[np.ndarray] = []        # the last two decided frames' joints, each (1, J, 3)
        self.anchor_restart: list[np.ndarray] = []  # and whether each restarted, (1,) bool
        self.unary: list[np.ndarray] = []          # per undecided frame (N,)
        self.points: list[np.ndarray] = []         # (N, J, 3)
        self.restart: list[np.ndarray] = []        # (N,) bool
        self.nodes: list[list[Decided]] = []

    def __len__(self) -> int:
        return len(self.nodes)

    def _search(self, unary: list, points: list, restart: list) -> tuple[list[int], np.ndarray]:
        zeros = [np.zeros(1) for _ in self.anchors]
        path, end = best_path(zeros + unary, self.anchors + points, self.fps, self.anchor_restart + restart)
        return path[len(self.anchors):], end

    def costs(self, es: np.ndarray, points: np.ndarray, restart: np.ndarray | None = None) -> np.ndarray:
        """The cheapest path cost ending at each of a new frame's candidates, which are not pushed.
        es: (N,) mean E_S (fractions);  points: (N, J, 3);  restart: (N,) bool or None (none) -> (N,)"""
        restart = np.zeros(len(es), bool) if restart is None else restart
        return self._search(self.unary + [es / ES_UNIT], self.points + [points], self.restart + [restart])[1]

    def push(self, es: np.ndarray, points: np.ndarray, nodes: list[Decided],
             restart: np.ndarray | None = None) -> list[Decided]:
        """Add a frame's kept hypotheses; -> the frames decided by it (none while the window fills).
        es: (N,) mean E_S;  points: (N, J, 3);  nodes: N;  restart: (N,) bool or None (none)."""
        self.unary.append(es / ES_UNIT)
        self.points.append(points)
        self.restart.append(np.zeros(len(es), bool) if restart is None else restart)
        self.nodes.append(nodes)
        out = []
        while len(self.nodes) > self.delay:
            out.append(self._decide_oldest())
        return out

    def _decide_oldest(self) -> Decided:
        path, _ = self._search(self.unary, self.points, self.restart)
        k = path[0]
        self.anchors = (self.anchors + [self.points[0][k:k + 1]])[-2:]
        self.anchor_restart = (self.anchor_restart + [self.restart[0][k:k + 1]])[-2:]
        node = self.nodes[0][k]
        del self.unary[0], self.points[0], self.restart[0], self.nodes[0]
        return node

    def flush(self) -> list[Decided]:
        """Every undecided frame along the best path, oldest first; the window is left empty."""
        if not self.nodes:
            return []
        path, _ = self._search(self.unary, self.points, self.restart)
        out = [nodes[k] for nodes, k in zip(self.nodes, path)]
        self.anchors = (self.anchors + [p[k:k + 1] for p, k in zip(self.points, path)])[-2:]
        self.anchor_restart = (self.anchor_restart + [r[k:k + 1] for r, k in zip(self.restart, path)])[-2:]
        self.unary, self.points, self.restart, self.nodes = [], [], [], []
        return out
