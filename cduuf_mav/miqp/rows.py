"""The MIQP (17) of one tick as matrices: the one statement of its rows, bounds and objective.

Every backend translates a :class:`Rows` into its own solver's terms (the way qpsolvers
translates one ``Problem`` per solver); the independent feasibility check
(``TickProblem.max_violation``) evaluates the same rows. Nothing else states (17).

Variables, one vector x with these columns (``Index``; 0-based UAV i, USV j):

  u[i, a]      3 i + a                      acceleration, ENU m/s^2
  delta[i, j]  3 n_a + i n_s + j            CLF slack
  alpha[j, i]  3 n_a + n_a n_s + j n_a + i  binary assignment (absent in a fixed-assignment form)
  s[i]         after alpha                  priced matched slack (only with ``w_match`` > 0)

Rows, each block ``cols @ x (<= or ==) rhs`` with a fixed number of entries per row, in this
order (the entries of a row in the order listed):

  17b    (i, j)        b[i, j] . u_i - delta_ij <= clf_rhs[i, j]
  17c    p             g[p] . u_i - g[p] . u_k <= cbf_rhs[p]                (n_pairs > 0)
  17d    (i, j, m != j) delta_ij - delta_im / kappa + dmax alpha_ji <= dmax  (scaled by 1/kappa)
                        kappa delta_ij - delta_im + kappa dmax alpha_ji <= kappa dmax  (as written)
  17d'   (i, j)        delta_ij + dmax alpha_ji <= cap + dmax               (cap finite)
  17d''  (i, j)        delta_ij - s_i + dmax alpha_ji <= dmax               (w_match > 0)
  17i    (i, j)        g[i, j] . u_i + M_ij alpha_ji <= corr_rhs[i, j] + M_ij  (corridor on)
                        the approach corridor's barrier, held for the matched pair only:
                        M_ij = max(0, max over u_i's box of g . u_i - corr_rhs[i, j]), so that
                        with alpha_ji = 0 the row is implied by the bounds
  17e    i             sum_j alpha_ji == 1 (controlled UAV), 0 (uncontrolled)
  17f    j             sum_i alpha_ji <= 1

Bounds: lb <= u <= ub (17g and the surface barrier, ``TickProblem.u_bounds``),
0 <= delta <= dmax (17h), 0 <= alpha <= 0 for an unavailable USV or a forbidden pair (hard
compatibility), else <= 1, 0 <= s <= dmax. Objective (17a): sum_k p_k x_k^2 + c . x + const,
with p = 1 on u, l on a compatible pair's delta, w on s; c = C on an incompatible pair's
alpha. ``TICK_ENTRIES`` names what changes from tick to tick within one fleet shape (so that a
backend can update a built model in place); everything else is fixed by ``layout_key``.

:meth:`Rows.fixed` is the convex QP of one assignment: alpha substituted by its constants, the
big-M rows of unmatched pairs dropped (with alpha_ji = 0 they read ``... <= delta_max``, implied
by the bounds) and (17e), (17f) dropped (they constrain alpha alone).

Pure numpy; the layout of each fleet shape is built once and cached.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from cduuf_mav.miqp.problem import TickProblem

BIG_M_BLOCKS = ("17d", "17d'", "17d''", "17i")  # rows whose last entry is alpha_ji's big-M term
# what a tick changes within one layout: entries (block -> which entries of each row), right
# sides (blocks), bounds of u and alpha, and the objective (p, c: with M)
TICK_ENTRIES = {"17b": slice(0, 3), "17c": slice(0, 6), "17i": slice(0, 4)}
TICK_RHS = ("17b", "17c", "17i", "17e")


@dataclass(frozen=True)
class Block:
    """Rows ``sum_k vals[r, k] x[cols[r, k]] (<= or ==) rhs[r]`` of one family of (17)."""

    name: str
    cols: np.ndarray  # (rows, entries) int
    vals: np.ndarray  # (rows, entries) float
    rhs: np.ndarray  # (rows,)
    equal: bool = False

    @property
    def n_rows(self) -> int:
        return int(self.rhs.shape[0])

    def lhs(self, x: np.ndarray) -> np.ndarray:
        """(rows,) the rows' left sides at x."""
        return np.einsum("rk,rk->r", self.vals, x[self.cols]) if self.cols.size else np.zeros(self.n_rows)


@dataclass(frozen=True)
class Index:
    """Column of each variable in x; ``alpha`` is None in a fixed-assignment form, ``s`` empty
    without the priced matched slack."""

    u: np.ndarray  # (n_a, 3)
    delta: np.ndarray  # (n_a, n_s)
    alpha: np.ndarray | None  # (n_s, n_a)
    s: np.ndarray  # (n_a,) or (0,)

    @property
    def n(self) -> int:
        return int(self.u.size + self.delta.size + (0 if self.alpha is None else self.alpha.size) + self.s.size)


@dataclass(frozen=True)
class Span:
    """Where one block lives in the flat arrays: rows [r0, r1), ``width`` entries per row from
    entry e0."""

    name: str
    r0: int
    r1: int
    width: int
    e0: int
    equal: bool = False


def _flatten(blocks: tuple[Block, ...]) -> tuple[tuple[Span, ...], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(spans, row, col, val, rhs) of blocks laid end to end."""
    spans, rows, cols, vals, rhs = [], [], [], [], []
    r0 = e0 = 0
    for b in blocks:
        w = int(b.cols.shape[1]) if b.cols.ndim == 2 else 0
        spans.append(Span(b.name, r0, r0 + b.n_rows, w, e0, b.equal))
        rows.append(np.repeat(np.arange(r0, r0 + b.n_rows), w))
        cols.append(b.cols.reshape(-1))
        vals.append(b.vals.reshape(-1))
        rhs.append(b.rhs)
        r0 += b.n_rows
        e0 += b.n_rows * w
    cat = np.concatenate
    return (tuple(spans), cat(rows).astype(int) if rows else np.zeros(0, int), cat(cols).astype(int) if cols else np.zeros(0, int),
            cat(vals).astype(float) if vals else np.zeros(0), cat(rhs).astype(float) if rhs else np.zeros(0))


@dataclass(frozen=True)
class Rows:
    """(17) of one tick over x (see the module docstring), stored flat: entry k of the matrix
    is ``val[k]`` at (``row[k]``, ``col[k]``), rows in block order, entries in order within a
    row; ``blocks`` gives the same as one :class:`Block` (views) per family. ``assign`` is set
    in a fixed-assignment form (then there are no alpha columns)."""

    spans: tuple[Span, ...]
    row: np.ndarray  # (nnz,)
    col: np.ndarray  # (nnz,)
    val: np.ndarray  # (nnz,)
    rhs: np.ndarray  # (rows,)
    index: Index
    lb: np.ndarray  # (n,)
    ub: np.ndarray  # (n,)
    p: np.ndarray  # (n,) objective: sum p x^2 + c . x + const
    c: np.ndarray  # (n,)
    quad_unit: np.ndarray  # (n,) p of a variable when priced (1 on u, l on delta, w on s)
    const: float = 0.0
    assign: np.ndarray | None = None

    @classmethod
    def from_blocks(cls, blocks: tuple[Block, ...], **kw) -> Rows:
        spans, row, col, val, rhs = _flatten(blocks)
        return cls(spans=spans, row=row, col=col, val=val, rhs=rhs, **kw)

    @property
    def n(self) -> int:
        return self.index.n

    @property
    def equal(self) -> np.ndarray:
        """(rows,) bool: equality rows."""
        out = np.zeros(self.rhs.size, dtype=bool)
        for sp in self.spans:
            if sp.equal:
                out[sp.r0:sp.r1] = True
        return out

    @property
    def blocks(self) -> tuple[Block, ...]:
        out = []
        for sp in self.spans:
            n_r = sp.r1 - sp.r0
            e = slice(sp.e0, sp.e0 + n_r * sp.width)
            out.append(Block(sp.name, self.col[e].reshape(n_r, sp.width), self.val[e].reshape(n_r, sp.width),
                             self.rhs[sp.r0:sp.r1], sp.equal))
        return tuple(out)

    @property
    def binary(self) -> np.ndarray:
        """(n,) bool: the alpha columns."""
        out = np.zeros(self.n, dtype=bool)
        if self.index.alpha is not None:
            out[self.index.alpha.ravel()] = True
        return out

    def block(self, name: str) -> Block | None:
        for b in self.blocks:
            if b.name == name:
                return b
        return None

    def objective(self, x: np.ndarray) -> float:
        """(17a) at x."""
        return float(np.dot(self.p, x * x) + np.dot(self.c, x) + self.const)

    def max_violation(self, x: np.ndarray) -> float:
        """Largest violation at x of every row and bound (0 when feasible), in the rows' units."""
        r = np.bincount(self.row, weights=self.val * x[self.col], minlength=self.rhs.size) - self.rhs
        for sp in self.spans:
            if sp.equal:
                r[sp.r0:sp.r1] = np.abs(r[sp.r0:sp.r1])
        return float(max(0.0, np.max(r, initial=0.0), np.max(x - self.ub), np.max(self.lb - x)))

    def coo(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(row, col, val, rhs, equal) of every row in order, entries in order within a row."""
        return self.row, self.col, self.val, self.rhs, self.equal

    def fixed(self, assign: np.ndarray) -> Rows:
        """The convex QP of ``assign`` ((n_a,) 0-based USV per UAV, -1 none): alpha's columns
        substituted by the constants, unmatched big-M rows and (17e), (17f) dropped (see the
        module docstring). The caller checks that ``assign`` is admissible."""
        idx = self.index
        assert idx.alpha is not None, "already a fixed-assignment form"
        assign = np.asarray(assign, dtype=int)
        a_val = np.zeros(self.n)
        on = np.flatnonzero(assign >= 0)
        a_val[idx.alpha[assign[on], on]] = 1.0
        al0 = int(idx.alpha.min()) if idx.alpha.size else self.n
        n_al = idx.alpha.size
        remap = np.arange(self.n)
        remap[al0 + n_al:] -= n_al  # s after alpha
        keep_col = np.ones(self.n, dtype=bool)
        keep_col[idx.alpha.ravel()] = False
        blocks = []
        for b in self.blocks:
            if b.name in ("17e", "17f"):
                continue
            if b.name in BIG_M_BLOCKS:
                m = a_val[b.cols[:, -1]] == 1.0
                blocks.append(Block(b.name, remap[b.cols[m, :-1]], b.vals[m, :-1],
                                    b.rhs[m] - b.vals[m, -1] * a_val[b.cols[m, -1]]))
            else:
                blocks.append(Block(b.name, remap[b.cols], b.vals, b.rhs, b.equal))
        const = self.const + float(np.dot(self.c[~keep_col], a_val[~keep_col]))
        new_idx = Index(u=idx.u, delta=idx.delta, alpha=None, s=remap[idx.s])
        return Rows.from_blocks(tuple(blocks), index=new_idx, lb=self.lb[keep_col], ub=self.ub[keep_col],
                                p=self.p[keep_col], c=self.c[keep_col], quad_unit=self.quad_unit[keep_col], const=const,
                                assign=assign.copy())

    def split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
        """(u (n_a, 3), delta (n_a, n_s), alpha (n_s, n_a) or None, s (n_a,) or (0,)) from x."""
        idx = self.index
        return x[idx.u], x[idx.delta], (None if idx.alpha is None else x[idx.alpha]), x[idx.s]


def layout_key(prob: TickProblem, scaled: bool) -> tuple:
    """What the layout (columns, fixed entries, fixed right sides) depends on."""
    n_p = prob.n_pairs
    return (prob.n_a, prob.n_s, n_p, prob.cbf_pairs[:n_p].tobytes(), prob.has_cap, float(prob.matched_slack_cap),
            prob.has_soft_cap, float(prob.kappa), float(prob.delta_max), bool(scaled), prob.has_corridor)


@dataclass(frozen=True)
class _Layout:
    index: Index
    spans: tuple[Span, ...]
    row: np.ndarray
    col: np.ndarray
    val: np.ndarray  # the fixed entries; the tick's (TICK_ENTRIES) filled per tick at ``tick_val``
    rhs: np.ndarray  # the fixed right sides; the tick's (TICK_RHS) at ``tick_rhs``
    tick_val: dict[str, np.ndarray]  # block -> positions in val of its tick entries, row-major
    tick_rhs: dict[str, slice]
    lb: np.ndarray
    ub: np.ndarray
    quad_unit_u: np.ndarray  # (n,) 1 on u, 0 elsewhere (l and w are added per tick)
    # the last tick's objective (p, c, quad_unit) and alpha bounds, by what they depend on (M and
    # the weights; availability and forbid): both change only with an event (read-only arrays)
    memo: dict = field(default_factory=dict)


_LAYOUTS: dict[tuple, _Layout] = {}
_LAYOUTS_KEPT = 16


def _build_layout(prob: TickProblem, scaled: bool) -> _Layout:
    n_a, n_s, n_p = prob.n_a, prob.n_s, prob.n_pairs
    dm, kap = float(prob.delta_max), float(prob.kappa)
    nu, nd, nal = 3 * n_a, n_a * n_s, n_s * n_a
    iu = np.arange(nu).reshape(n_a, 3)
    idl = nu + np.arange(nd).reshape(n_a, n_s)
    ial = nu + nd + np.arange(nal).reshape(n_s, n_a)
    isv = nu + nd + nal + np.arange(n_a if prob.has_soft_cap else 0)
    n = nu + nd + nal + isv.size
    ii, jj = np.repeat(np.arange(n_a), n_s), np.tile(np.arange(n_s), n_a)  # (i, j) order
    blocks = []
    # (17b): the u entries and the right side are the tick's
    cols = np.column_stack([iu[ii], idl[ii, jj]])
    vals = np.column_stack([np.zeros((nd, 3)), np.full(nd, -1.0)])
    blocks.append(Block("17b", cols, vals, np.zeros(nd)))
    if n_p:  # (17c): entries and right side are the tick's
        pairs = np.asarray(prob.cbf_pairs[:n_p], dtype=int)
        blocks.append(Block("17c", np.column_stack([iu[pairs[:, 0]], iu[pairs[:, 1]]]), np.zeros((n_p, 6)),
                            np.zeros(n_p)))
    if n_s > 1:  # (17d), (i, j, m != j)
        t_i, t_j, t_m = (a.ravel() for a in np.meshgrid(np.arange(n_a), np.arange(n_s), np.arange(n_s), indexing="ij"))
        keep = t_m != t_j
        t_i, t_j, t_m = t_i[keep], t_j[keep], t_m[keep]
        cols = np.column_stack([idl[t_i, t_j], idl[t_i, t_m], ial[t_j, t_i]])
        r = t_i.size
        if scaled:
            vals = np.column_stack([np.ones(r), np.full(r, -(1.0 / kap)), np.full(r, dm)])
            rhs = np.full(r, dm)
        else:
            vals = np.column_stack([np.full(r, kap), np.full(r, -1.0), np.full(r, kap * dm)])
            rhs = np.full(r, kap * dm)
        blocks.append(Block("17d", cols, vals, rhs))
    if prob.has_cap:  # (17d')
        blocks.append(Block("17d'", np.column_stack([idl[ii, jj], ial[jj, ii]]),
                            np.column_stack([np.ones(nd), np.full(nd, dm)]), np.full(nd, float(prob.matched_slack_cap) + dm)))
    if prob.has_soft_cap:  # (17d'')
        blocks.append(Block("17d''", np.column_stack([idl[ii, jj], isv[ii], ial[jj, ii]]),
                            np.column_stack([np.ones(nd), np.full(nd, -1.0), np.full(nd, dm)]), np.full(nd, dm)))
    if prob.has_corridor:  # (17i): every entry and the right side are the tick's
        blocks.append(Block("17i", np.column_stack([iu[ii], ial[jj, ii]]), np.zeros((nd, 4)), np.zeros(nd)))
    blocks.append(Block("17e", ial.T.copy(), np.ones((n_a, n_s)), np.zeros(n_a), equal=True))
    blocks.append(Block("17f", ial.copy(), np.ones((n_s, n_a)), np.ones(n_s)))
    spans, row, col, val, rhs = _flatten(tuple(blocks))
    tick_val, tick_rhs = {}, {}
    for sp in spans:
        pos = sp.e0 + np.arange((sp.r1 - sp.r0) * sp.width).reshape(sp.r1 - sp.r0, sp.width)
        if sp.name in TICK_ENTRIES:
            tick_val[sp.name] = pos[:, TICK_ENTRIES[sp.name]].ravel()
        if sp.name in TICK_RHS:
            tick_rhs[sp.name] = slice(sp.r0, sp.r1)
    lb = np.zeros(n)
    ub = np.empty(n)
    ub[idl.ravel()] = dm
    ub[ial.ravel()] = 1.0
    ub[isv] = dm
    qu = np.zeros(n)
    qu[iu.ravel()] = 1.0
    return _Layout(Index(u=iu, delta=idl, alpha=ial, s=isv), spans, row, col, val, rhs, tick_val, tick_rhs, lb, ub, qu)


def build_rows(prob: TickProblem, scaled: bool | None = None) -> Rows:
    """(17) of ``prob`` as :class:`Rows`; (17d) scaled by 1/kappa when ``scaled`` (default:
    ``prob.scale_17d``; the same feasible set either way)."""
    scaled = bool(prob.scale_17d) if scaled is None else bool(scaled)
    key = layout_key(prob, scaled)
    lay = _LAYOUTS.get(key)
    if lay is None:
        if len(_LAYOUTS) >= _LAYOUTS_KEPT:
            _LAYOUTS.pop(next(iter(_LAYOUTS)))
        lay = _LAYOUTS[key] = _build_layout(prob, scaled)
    idx = lay.index
    n_a, n_p = prob.n_a, prob.n_pairs
    val, rhs = lay.val.copy(), lay.rhs.copy()
    val[lay.tick_val["17b"]] = np.asarray(prob.clf_b, dtype=float).ravel()
    rhs[lay.tick_rhs["17b"]] = np.asarray(prob.clf_rhs, dtype=float).ravel()
    if "17c" in lay.tick_val:
        g = np.asarray(prob.cbf_g[:n_p], dtype=float)
        val[lay.tick_val["17c"]] = np.concatenate([g, -g], axis=1).ravel()
        rhs[lay.tick_rhs["17c"]] = np.asarray(prob.cbf_rhs[:n_p], dtype=float)
    rhs[lay.tick_rhs["17e"]] = np.asarray(prob.controlled, dtype=float)
    lo, hi = prob.u_bounds()
    if "17i" in lay.tick_val:
        assert prob.corridor_g is not None and prob.corridor_rhs is not None
        cg = np.asarray(prob.corridor_g, dtype=float).reshape(-1, 3)  # (i, j) order
        crhs = np.asarray(prob.corridor_rhs, dtype=float).ravel()
        ii = np.repeat(np.arange(n_a), prob.n_s)
        top = np.maximum(cg * lo[ii], cg * hi[ii]).sum(axis=1)
        big_m = np.maximum(top - crhs, 0.0)
        val[lay.tick_val["17i"]] = np.column_stack([cg, big_m]).ravel()
        rhs[lay.tick_rhs["17i"]] = crhs + big_m
    assert idx.alpha is not None
    avail = np.asarray(prob.available, dtype=bool)
    forbid = None if prob.forbid is None else np.asarray(prob.forbid, dtype=bool)
    key_a = avail.tobytes() + (b"" if forbid is None else forbid.tobytes())
    memo_a = lay.memo.get("alpha")  # (key, value) in one entry: one atomic read and write
    if memo_a is None or memo_a[0] != key_a:
        allowed = np.repeat(avail[:, None], n_a, axis=1)
        if forbid is not None:
            allowed &= ~forbid
        memo_a = lay.memo["alpha"] = (key_a, allowed.ravel().astype(float))
    lb, ub = lay.lb.copy(), lay.ub.copy()
    lb[idx.u.ravel()] = lo.ravel()
    ub[idx.u.ravel()] = hi.ravel()
    ub[idx.alpha.ravel()] = memo_a[1]
    mt = np.asarray(prob.m, dtype=np.int8).T  # (n_a, n_s)
    key_o = mt.tobytes() + np.array([prob.l_slack, prob.w_match, prob.c_assign], dtype=np.float64).tobytes()
    memo_o = lay.memo.get("obj")
    if memo_o is None or memo_o[0] != key_o:
        qu = lay.quad_unit_u.copy()
        qu[idx.delta.ravel()] = prob.l_slack
        qu[idx.s] = prob.w_match
        p = qu.copy()
        p[idx.delta.ravel()] = np.where(mt.ravel() > 0, prob.l_slack, 0.0)
        c = np.zeros(idx.n)
        c[idx.alpha.ravel()] = prob.c_assign * (1 - mt.T.astype(int)).ravel()
        for arr in (p, c, qu):
            arr.flags.writeable = False
        memo_o = lay.memo["obj"] = (key_o, (p, c, qu))
    p, c, qu = memo_o[1]
    return Rows(spans=lay.spans, row=lay.row, col=lay.col, val=val, rhs=rhs, index=idx, lb=lb, ub=ub, p=p, c=c,
                quad_unit=qu)


def pack(rows: Rows, u: np.ndarray, delta: np.ndarray, alpha: np.ndarray | None, s: np.ndarray | None = None) -> np.ndarray:
    """x of ``rows`` from its parts; ``s`` defaults to the matched slack max_j alpha_ji delta_ij."""
    idx = rows.index
    x = np.empty(idx.n)
    x[idx.u] = u
    x[idx.delta] = delta
    if idx.alpha is not None:
        assert alpha is not None
        x[idx.alpha] = alpha
    if idx.s.size:
        if s is None:
            al = alpha if alpha is not None else _alpha_of(rows)
            s = np.max(np.where(al.T > 0.5, delta, 0.0), axis=1) if delta.size else np.zeros(idx.s.size)
        x[idx.s] = s
    return x


def _alpha_of(rows: Rows) -> np.ndarray:
    n_a, n_s = rows.index.delta.shape
    out = np.zeros((n_s, n_a))
    if rows.assign is not None:
        on = np.flatnonzero(rows.assign >= 0)
        out[rows.assign[on], on] = 1.0
    return out
