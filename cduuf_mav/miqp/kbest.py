"""Assignments in increasing order of a per-pair lower bound (Murty's k-best partition, lazy),
for a branch and bound over assignments whose bounds tighten as the search goes.

A node is a subspace of assignments (pairs forced, pairs forbidden); its key is a lower bound
of every assignment in it: the linear assignment (``scipy.optimize.linear_sum_assignment``) of
the cost matrix with the node's constraints once evaluated, its parent's key before. The cost
matrix may only grow during the search (bounds tightened); a node's key stays a valid lower
bound, and its stored minimiser stays the minimiser as long as none of its own pairs grew (all
other assignments' costs can only have grown too), which is what ``pop`` checks. Pure numpy and
scipy.
"""

from __future__ import annotations

import heapq
import itertools
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment


@dataclass(order=True)
class Node:
    key: float
    seq: int
    forced: tuple[tuple[int, int], ...] = field(compare=False)
    forbidden: frozenset[tuple[int, int]] = field(compare=False)
    assign: np.ndarray | None = field(default=None, compare=False)  # (rows,) column per row once evaluated


def constrained_lap(cost: np.ndarray, forced: tuple[tuple[int, int], ...],
                    forbidden: frozenset[tuple[int, int]]) -> tuple[float, np.ndarray] | None:
    """min over injective row -> column maps with ``forced`` pairs and without ``forbidden``
    ones of the sum of ``cost`` (inf = not allowed): (value, column per row), None if none."""
    n_r, n_c = cost.shape
    c = cost.copy()
    for r, j in forbidden:
        c[r, j] = np.inf
    fr = [r for r, _ in forced]
    fc = [j for _, j in forced]
    base = float(sum(cost[r, j] for r, j in forced))
    if not np.isfinite(base):
        return None
    rows = np.setdiff1d(np.arange(n_r), fr)
    cols = np.setdiff1d(np.arange(n_c), fc)
    out = -np.ones(n_r, dtype=int)
    for r, j in forced:
        out[r] = j
    if rows.size:
        sub = c[np.ix_(rows, cols)]
        if not np.all(np.isfinite(sub).any(axis=1)):
            return None
        try:
            ri, ci = linear_sum_assignment(sub)
        except ValueError:  # infeasible
            return None
        if ri.size != rows.size or not np.all(np.isfinite(sub[ri, ci])):
            return None
        out[rows[ri]] = cols[ci]
        base += float(sub[ri, ci].sum())
    return base, out


class KBest:
    """The open subspaces of a search, smallest key first. ``cost`` is shared with the caller,
    who may raise its entries between calls (never lower them)."""

    def __init__(self, cost: np.ndarray) -> None:
        self.cost = cost
        self._heap: list[Node] = []
        self._seq = itertools.count()
        self.laps = 0
        heapq.heappush(self._heap, Node(-np.inf, next(self._seq), (), frozenset()))

    def lower_bound(self) -> float:
        """A lower bound of the cost of every assignment not yet returned (inf when none is left)."""
        return self._heap[0].key if self._heap else float("inf")

    def __len__(self) -> int:
        return len(self._heap)

    def pop(self, prune_at: float = float("inf")) -> tuple[float, np.ndarray] | None:
        """The next (bound, assignment) in increasing bound order, its subspace partitioned
        (Murty) and the parts kept; subspaces whose bound is >= ``prune_at`` are dropped. None when
        nothing below ``prune_at`` is left. One call may evaluate several nodes (a LAP each)."""
        while self._heap:
            node = heapq.heappop(self._heap)
            if node.key >= prune_at:
                self._heap.clear()  # every other key is at least this one
                return None
            if node.assign is not None:
                rows = np.arange(node.assign.size)
                now = float(self.cost[rows, node.assign].sum())
                if now <= node.key:  # still its subspace's minimiser (see the module docstring)
                    self._split(node)
                    return node.key, node.assign
            got = constrained_lap(self.cost, node.forced, node.forbidden)
            self.laps += 1
            if got is None:
                continue
            # the key as pop's check computes it (the same sum, so that a fresh node passes it)
            node.assign = got[1]
            node.key = max(float(self.cost[np.arange(got[1].size), got[1]].sum()), node.key)
            if node.key < prune_at:
                heapq.heappush(self._heap, node)
        return None

    def _split(self, node: Node) -> None:
        assert node.assign is not None
        forced = list(node.forced)
        done = {r for r, _ in forced}
        for r in range(node.assign.size):
            if r in done:
                continue
            j = int(node.assign[r])
            child = Node(node.key, next(self._seq), tuple(forced), node.forbidden | {(r, j)})
            heapq.heappush(self._heap, child)
            forced.append((r, j))
