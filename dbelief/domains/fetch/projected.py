"""The fetch domain's projected (Boyen–Koller) filter on its grid: a factored belief, predicted
and updated on the joint that the knowledge ``K(x, y, l)`` allows (model §3b).

The same step as the generic :class:`dbelief.core.projected.ProjectedFilter` on the fetch model
(a test holds the two equal), written through the factorization of ``K`` and ``Z`` over the
whole ``H x W x L`` grid: faster (docs/bench.md), and able to hold a learned ``K`` that puts
walls anywhere (the generic filter's joint is the model's free cells).

Between steps the belief is the same three marginals as the factored filter's (model §3),
``b_x (..., M_x)``, ``b_y (..., M_y)``, ``b_l (..., M_l)``. One step:

1. ``q = K f_x f_y f_l`` with factors fitted by ``sweeps`` (default 1) sweeps of iterative
   proportional fitting from ``f = b`` so that ``q``'s marginals are the stored ``b``
   (``sweeps = 0``: the plain product ``q ∝ K(x, y, l) b_x(x) b_y(y) b_l(l)``; see
   :class:`GridProjectedFilter`);
2. ``q'(c') = Σ_c T(c' | c, a, d, h) q(c)``: a Move from cell ``(x, y)`` goes to the front cell
   ``(x', y')`` with probability ``move_prob(x, y, d, h) · φ(x', y')`` and stays otherwise, where
   ``move_prob`` is ``move_success`` where model §1 lets the Move happen apart from walls (inside
   the grid, and not into the object's cell while not holding it; 0 elsewhere) and
   ``φ(x', y') = min(1, Σ_l K(x', y', l))`` is the probability that ``K`` gives the front cell
   (1 on a free cell and 0 on a wall for the map's ``K``). The area of the cell arrived at is
   ``κ(x', y', l') = K(x', y', l') / Σ_l K(x', y', l)``; a robot that stays keeps its ``l``.
   Turns and Grab leave the cell unchanged;
3. ``q''(c) ∝ q'(c) Z_x(o_x | x) Z_y(o_y | y) Z_l(o_l | l)`` (paper Eq. 8);
4. the new belief is the marginals of ``q''``.

At reset, ``q ∝ K · b_init,x · b_init,y · b_init,l`` is updated with the first observation
(steps 3-4, no prediction). The joint is never stored, nor even formed: ``Z`` and ``K`` factor
through the joint, so a step costs a few ``(..., M_x M_y)`` element-wise ops, one gather and
four ``(M_x M_y) × M_l`` matrix products (:func:`projected_step`). The Move is a gather: each
cell has at most one predecessor per (heading, holding), so the mass that enters a cell is read
from one index per env and cell (on one CPU thread at B = 4,096 faster than a scatter, than
(169 x 169) dense or sparse matrices applied per condition, and far faster than all conditions'
dense matrices at once).

Fallbacks (the normalizers that can be 0, never with the map's ``K`` on the env's own data):

- where ``K`` rules out every combination that ``b_x ⊗ b_y ⊗ b_l`` allows (step 1's normalizer
  is 0, e.g. after a revision zeroed the true values), ``q ∝ K``: the belief is dropped, not the
  knowledge, as at a reset with a uniform initial belief;
- where the prediction rules the observation out (step 3's normalizer is 0), each marginal
  becomes its normalized likelihood ``Z_i(o_i | ·)``, as the factored filter does (model §3), and
  the predictive log-likelihood is ``log`` of the dtype's smallest normal number.

Knowledge ``K``, shape ``(M_x, M_y, M_l)``, non-negative: from the map (:func:`map_knowledge`);
from pairwise conditionals ``P(u | v)`` as their *support* (:func:`knowledge_support`: a
combination is compatible where every pair allows it; this equals the map's ``K`` on the
default map, while the conditionals' values are frequencies of a uniform draw over cells, not
compatibilities); uniform (all ones: every combination compatible, no walls); or learnable
(``learnable_knowledge=True``): each cell holds a categorical over its ``M_l`` areas and "wall",
``softmax(K_logits[x, y])`` of shape ``M_l + 1``, and ``K(x, y, l)`` is its area entries, so
``Σ_l K ≤ 1`` and ``φ = 1 - P(wall)``. This is the same reading of ``K`` as the map's (a one-hot
area on a free cell, zeros on a wall) and keeps every entry in (0, 1).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

from dbelief.core.filter import FactoredBeliefFilter
from dbelief.domains.fetch.grid import ATTRIBUTES as ATTRS, MOVE

__all__ = [
    "GridProjectedFilter", "projected_step", "match_marginals", "move_tables", "map_knowledge",
    "knowledge_support", "move_geometry", "STAY",
]

#: The row of the move tables that every non-Move action uses (nothing moves). Rows
#: ``d * 2 + h`` are a Move with heading ``d`` and holding ``h``.
STAY = 8


def move_geometry(fetch_map) -> tuple[torch.Tensor, torch.Tensor]:
    """Front cell and Move rule per (heading, holding, cell), ``(4, 2, H W)`` each, from the
    map's MDP table (model §1).

    Returns ``front`` (int64: the flat index ``x' W + y'`` of the front cell, -1 off the grid)
    and ``allowed`` (bool: model §1 lets a Move from this cell happen, apart from walls: inside
    the grid and not into the object's cell while not holding it), on every cell, walls
    included (a learned ``K`` may put the robot there). A wall in front is left to the
    knowledge (``φ`` of the module docstring).
    """
    H, W = fetch_map.shape
    mdp = fetch_map.mdp()
    front = torch.where(mdp.on_grid, mdp.front_cell, -1).unsqueeze(-1).expand(H, W, 4, 2)
    allowed = mdp.on_grid.unsqueeze(-1) & ~mdp.object_blocks
    return (front.permute(2, 3, 0, 1).reshape(4, 2, H * W),
            allowed.permute(2, 3, 0, 1).reshape(4, 2, H * W))


def map_knowledge(fetch_map) -> torch.Tensor:
    """The map's ``K(x, y, l)``: 1 on each free cell with its own area, 0 elsewhere;
    ``(M_x, M_y, M_l)`` float64."""
    H, W, L = fetch_map.sizes
    area = fetch_map.tensors()["area"]
    K = torch.zeros(H, W, L, dtype=torch.float64)
    free = area >= 0
    K[free.nonzero(as_tuple=True) + (area[free],)] = 1.0
    return K


def knowledge_support(knowledge) -> torch.Tensor:
    """``K`` from pairwise conditionals as their support: ``K(x, y, l) = 1`` where every ordered
    pair allows its two values (``P(v = j | u = i) > 0``), else 0; ``(M_x, M_y, M_l)`` float64.

    Args:
        knowledge: a :class:`~dbelief.core.knowledge.Knowledge` over ``x, y, l`` (or a mapping
            ``(given, of) -> P[i, j] = P(of = j | given = i)`` with every ordered pair).
    """
    cond = knowledge.conditionals() if hasattr(knowledge, "conditionals") else dict(knowledge)
    for pair in (("x", "y"), ("y", "x"), ("x", "l"), ("l", "x"), ("y", "l"), ("l", "y")):
        if pair not in cond:
            raise ValueError(f"knowledge lacks P({pair[1]} | {pair[0]})")

    def allowed(u, v):  # (M_u, M_v): both directions of the pair allow (u, v)
        return (cond[(u, v)] > 0) & (cond[(v, u)] > 0).transpose(0, 1)

    xy, xl, yl = allowed("x", "y"), allowed("x", "l"), allowed("y", "l")
    return (xy[:, :, None] & xl[:, None, :] & yl[None, :, :]).double()


def _safe_div(num: torch.Tensor, den: torch.Tensor) -> torch.Tensor:
    """``num / den`` where ``den > 0``, else 0, with finite gradients everywhere."""
    pos = den > 0
    return torch.where(pos, num / torch.where(pos, den, torch.ones_like(den)), torch.zeros_like(num))


def move_tables(K: torch.Tensor, move_prob: torch.Tensor, front: torch.Tensor,
                front_ok: torch.Tensor, pred: torch.Tensor) -> dict[str, torch.Tensor]:
    """The step's per-condition tables for knowledge ``K`` (model §3b step 2).

    Args:
        K: ``(M_x, M_y, M_l)`` knowledge, non-negative.
        move_prob: ``(C, N)`` probability that a Move from cell ``c`` under condition ``k``
            moves, before the knowledge's ``φ`` of the front cell (``N = M_x M_y``).
        front: ``(C, N)`` int64 front cell (any valid index where ``front_ok`` is false).
        front_ok: ``(C, N)`` bool: the cell has a front cell (inside the grid).
        pred: ``(C, N)`` int64, the cell whose front cell is ``c'``, or one without a front
            cell where ``c'`` has none (so that the mass gathered from it is 0).

    Returns ``K`` ``(N, M_l)`` and ``K_t`` (its transpose), ``K_rows`` ``(M_x, M_y M_l)``,
    ``kappa`` (the arrival area ``K / Σ_l K``, ``(N, M_l)``) and ``kappa_t``, ``move`` (``(C, N)``:
    the probability that the robot in ``c`` moves, ``move_prob · φ(front)``, 0 without a front
    cell), ``stay`` (``1 - move``) and ``pred``.
    """
    H = K.shape[0]
    Kf = K.reshape(-1, K.shape[-1])
    ksum = Kf.sum(-1)
    kappa = _safe_div(Kf, ksum.unsqueeze(-1))
    m = torch.where(front_ok, move_prob * ksum.clamp(max=1.0)[front], torch.zeros_like(move_prob))
    return {
        "K": Kf, "K_t": Kf.t().contiguous(), "K_rows": K.reshape(H, -1),
        "kappa": kappa, "kappa_t": kappa.t().contiguous(),
        "move": m, "stay": 1.0 - m, "pred": pred,
    }


def match_marginals(bx, by, bl, K, sweeps: int):
    """Factors ``f_x, f_y, f_l`` whose ``K f_x f_y f_l`` has the marginals ``b_x, b_y, b_l``,
    by ``sweeps`` sweeps of iterative proportional fitting from ``f = b`` (``sweeps = 0``
    returns ``b``).

    Each sweep refits one attribute at a time: the ``x`` marginal of ``K f_x f_y f_l`` is
    ``f_x g_x`` with ``g_x(x) = Σ_{y, l} K(x, y, l) f_y(y) f_l(l)``, so ``f_x ← b_x / g_x``
    matches it exactly; then ``y``, then ``l``. Values that ``K`` and the other factors rule out
    (``g = 0``) get factor 0. ``K`` is ``(M_x, M_y, M_l)``; beliefs ``(B, M_i)``. Each ``g`` is
    one ``(B, M_j M_l) × (M_j M_l, M_i)`` product, never a ``(B, M_x M_y)`` tensor.
    """
    B, (H, W, L) = bx.shape[0], K.shape
    rows = K.reshape(H, W * L)
    cols = K.permute(1, 0, 2).reshape(W, H * L)
    fx, fy, fl = bx, by, bl
    for _ in range(sweeps):
        fx = _normalized(_safe_div(bx, (fy.unsqueeze(-1) * fl.unsqueeze(-2)).view(B, W * L) @ rows.t()))
        fy = _normalized(_safe_div(by, (fx.unsqueeze(-1) * fl.unsqueeze(-2)).view(B, H * L) @ cols.t()))
        fl = _normalized(_safe_div(bl, ((fx @ rows).view(B, W, L) * fy.unsqueeze(-1)).sum(1)))
    return fx, fy, fl


def _normalized(f: torch.Tensor) -> torch.Tensor:
    # Only the factors' ratios matter; normalizing keeps float32 far from overflow.
    return _safe_div(f, f.sum(-1, keepdim=True))


def projected_step(bx, by, bl, zx, zy, zl, cond, tables, sweeps: int = 0):
    """One projected step (model §3b steps 1-4) on flat batches.

    Args:
        bx, by, bl: ``(B, M_x)``, ``(B, M_y)``, ``(B, M_l)`` beliefs.
        zx, zy, zl: ``(B, M_x)``, ``(B, M_y)``, ``(B, M_l)`` likelihoods ``Z_i(o_i | ·)``.
        cond: ``(B,)`` int64 row of the move tables (``d * 2 + h`` for a Move, :data:`STAY`
            for anything else, and for a reset).
        tables: :func:`move_tables`, in the beliefs' dtype.
        sweeps: step 1's joint is ``K f_x f_y f_l`` with the factors of :func:`match_marginals`
            (``0``: the plain product ``K b_x b_y b_l``).

    Returns ``(bx', by', bl', log_lik)``, ``log_lik`` ``(B,)`` the predictive log-likelihood
    ``log Σ_c Z(o | c) q'(c)`` of the observation (step 3's normalizer).

    Written through the factorization of ``K`` and ``Z`` instead of the joint: with
    ``p(c) = b_x(x) b_y(y)``, ``q(c) = p(c) Σ_l K(c, l) b_l(l)`` and ``u(c) = Z_x Z_y``, the mass
    that moves into ``c'`` is ``in(c') = (move · q)(pred(c'))`` (one gather: a cell has one
    predecessor per heading) and the unnormalized posterior mass of ``c'`` is
    ``r(c') = u(c') [in(c') (κ Z_l)(c') + stay(c') p(c') (K (b_l Z_l))(c')]``; the marginals of
    ``x`` and ``y`` are sums of ``r`` and that of ``l`` is
    ``Z_l · (Σ_c' u in κ + b_l Σ_c' u stay p K)``. Every op is over ``(B, M_x M_y)`` or smaller.
    """
    B, H = bx.shape
    W, L = by.shape[-1], bl.shape[-1]
    N = H * W
    Kf, Kt, kappa = tables["K"], tables["K_t"], tables["kappa"]
    if sweeps:
        bx, by, bl = match_marginals(bx, by, bl, tables["K_rows"].view(H, W, L), sweeps)
    # Step 1's normalizer Σ K b_x b_y b_l, from (B, M_y M_l) products; where it is 0 the
    # belief is dropped (b -> 1, so q ∝ K). Deciding this on the small tensors keeps every
    # (B, N) op free of a torch.where.
    z1 = (((bx @ tables["K_rows"]).view(B, W, L) * by.unsqueeze(-1)).sum(1) * bl).sum(-1, keepdim=True)
    ok = z1 > 0
    one = torch.ones((), dtype=bx.dtype, device=bx.device)
    bx, by, bl = torch.where(ok, bx, one), torch.where(ok, by, one), torch.where(ok, bl, one)
    z1 = torch.where(ok, z1, Kf.sum())
    p = (bx.unsqueeze(-1) * by.unsqueeze(-2)).view(B, N)
    q = p * (bl @ Kt)                                   # step 1, summed over l
    moved = (tables["move"].index_select(0, cond) * q).gather(-1, tables["pred"].index_select(0, cond))
    u = (zx.unsqueeze(-1) * zy.unsqueeze(-2)).view(B, N)
    a = moved * u                                        # step 2-3: arrived, times Z_x Z_y
    s = tables["stay"].index_select(0, cond) * p * u     # stayed (its l kept), times Z_x Z_y
    r = torch.addcmul(a * (zl @ tables["kappa_t"]), s, (bl * zl) @ Kt)
    z = r.sum(-1, keepdim=True)
    pos = z > 0
    zs = torch.where(pos, z, one)
    r3 = r.view(B, H, W)
    out = []
    for m, lik in ((r3.sum(-1), zx), (r3.sum(-2), zy), (zl * (a @ kappa + bl * (s @ Kf)), zl)):
        out.append(torch.where(pos, m / zs, lik / lik.sum(-1, keepdim=True)))   # step 4
    tiny = torch.finfo(r.dtype).tiny
    log_lik = torch.log(torch.where(pos, z, torch.full_like(z, tiny))) - torch.log(z1)
    return out[0], out[1], out[2], log_lik.squeeze(-1)


class GridProjectedFilter(FactoredBeliefFilter):
    """The projected (Boyen–Koller) filter of model §3b (see the module docstring).

    Beliefs are ``b_x (..., M_x)``, ``b_y (..., M_y)``, ``b_l (..., M_l)`` over any leading
    dims, in any floating dtype and on any device (the module's tables follow the beliefs'
    dtype); actions, headings, holding flags are ``(...)``, observations ``(..., 3)`` in
    ``x, y, l`` order (or a dict by attribute). Differentiable in the beliefs, the knowledge
    (``K`` or ``K_logits``) and the transition (``move_prob``).

    Args:
        observation: ``{a: Z_a}`` with ``Z_a[f, o] = P(o | f)`` (Eq. 8), ``(M_a, M_o)``.
        knowledge: ``K(x, y, l)`` ``(M_x, M_y, M_l)``, non-negative, not all 0.
        front: ``(4, 2, M_x M_y)`` int64 front cell per (heading, holding, cell), -1 off the
            grid (:func:`move_geometry`).
        move_prob: ``(4, 2, M_x M_y)``: probability that a Move from the cell moves, before the
            knowledge's ``φ`` of the front cell (``move_success`` where allowed, else 0).
        learnable_knowledge: hold ``K`` as the trainable ``K_logits`` ``(M_x, M_y, M_l + 1)``
            (areas and "wall", a softmax per cell), initialized from ``knowledge`` (rows with
            ``Σ_l K > 1`` scaled to 1, "wall" ``1 - Σ_l K``) mixed with ``smoothing`` of the
            uniform distribution, so that no entry starts at 0.
        smoothing: see ``learnable_knowledge``, in [0, 1).
        sweeps: how step 1 builds the joint from the stored marginals (model §3b step 1):
            ``n > 0`` (default 1): ``q = K f_x f_y f_l`` with the factors of ``n`` sweeps of
            iterative proportional fitting (:func:`match_marginals`), so that ``q``'s
            marginals are the stored beliefs (the Boyen–Koller projection proper); ``0``: the
            plain product ``q ∝ K b_x b_y b_l``. ``K b_x b_y b_l`` counts the knowledge twice:
            the marginals already carry it (e.g. ``b_l`` is the area of the cells that
            ``b_x, b_y`` favour), so it is over-confident. The reset never sweeps: its
            ``b_init`` is a prior factor, not a marginal.
        chunk: on the CPU, step this many envs at a time (cache blocking; the result is the
            same); ``None``: the whole batch at once. Not used on other devices or when
            compiled.

    Raises:
        ValueError: on shapes that do not match, a negative or all-zero ``K``, ``move_prob``
            outside [0, 1], or two cells with the same front cell.

    Examples:
        >>> from dbelief.domains.fetch.grid import FetchMap
        >>> m = FetchMap(map=["1#2", "hhh"], areas="12h", hall="h", target=[0, 0], object=[0, 2])
        >>> f = GridProjectedFilter.from_map(m)
        >>> b = f.reset(torch.tensor([[1, 1, 2]]))  # dicts; init/step act on the stacked state
        >>> {a: tuple(v.shape) for a, v in b.items()}
        {'x': (1, 2), 'y': (1, 3), 'l': (1, 3)}
    """

    def __init__(
        self,
        observation: Mapping[str, torch.Tensor],
        knowledge: torch.Tensor,
        front: torch.Tensor,
        move_prob: torch.Tensor,
        learnable_knowledge: bool = False,
        smoothing: float = 1e-3,
        sweeps: int = 1,
        chunk: int | None = 1024,
    ):
        super().__init__()
        if chunk is not None and not (isinstance(chunk, int) and chunk >= 1):
            raise ValueError(f"chunk must be an integer >= 1 or None, got {chunk!r}")
        self.chunk = chunk
        if not (isinstance(sweeps, int) and sweeps >= 0):
            raise ValueError(f"sweeps must be an integer >= 0, got {sweeps!r}")
        self.sweeps = sweeps
        K = torch.as_tensor(knowledge, dtype=torch.float64)
        if K.ndim != 3:
            raise ValueError(f"knowledge must have shape (M_x, M_y, M_l), got {tuple(K.shape)}")
        if not torch.isfinite(K).all() or (K < 0).any() or not (K > 0).any():
            raise ValueError("knowledge must be finite, non-negative and not all 0")
        H, W, L = K.shape
        N = H * W
        self.sizes_ = dict(zip(ATTRS, (H, W, L)))
        for a in ATTRS:
            if a not in observation:
                raise ValueError(f"observation lacks Z_{a}")
            Z = torch.as_tensor(observation[a], dtype=torch.float64)
            if Z.ndim != 2 or Z.shape[0] != self.sizes_[a]:
                raise ValueError(
                    f"observation Z_{a} must have shape ({self.sizes_[a]}, M_o), got {tuple(Z.shape)}"
                )
            # Stored as Z^T so the likelihood of observation o is the row Z_t[o].
            self.register_buffer(f"Z_{a}", Z.t().contiguous())
        front = torch.as_tensor(front)
        move_prob = torch.as_tensor(move_prob, dtype=torch.float64)
        for name, t in (("front", front), ("move_prob", move_prob)):
            if tuple(t.shape) != (4, 2, N):
                raise ValueError(f"{name} must have shape (4, 2, {N}), got {tuple(t.shape)}")
        if front.is_floating_point() or ((front < -1) | (front >= N)).any():
            raise ValueError(f"front must hold integer cell indices in -1..{N - 1}")
        if not torch.isfinite(move_prob).all() or (move_prob < 0).any() or (move_prob > 1).any():
            raise ValueError("move_prob must lie in [0, 1]")
        move_prob = torch.where(front >= 0, move_prob, torch.zeros_like(move_prob))
        # The STAY row (every other action) moves nothing.
        front = torch.cat([front.reshape(8, N), torch.full((1, N), -1, dtype=torch.long)])
        move_prob = torch.cat([move_prob.reshape(8, N), torch.zeros(1, N, dtype=torch.float64)])
        valid = front >= 0
        # The prediction gathers the mass that enters each cell from its one predecessor
        # (cheaper than a scatter), so no two cells may share a front cell.
        counts = torch.zeros(9, N + 1, dtype=torch.long).scatter_add_(
            1, torch.where(valid, front, N), torch.ones_like(front))[:, :N]
        if (counts > 1).any():
            raise ValueError("two cells have the same front cell; the projected step needs "
                             "at most one predecessor per cell and condition")
        cells = torch.arange(N).expand(9, N)
        # Column N collects the cells without a front cell and is dropped. A cell without a
        # predecessor gathers from a cell without a front cell (whose move probability is 0);
        # one exists in any row where some cell lacks a predecessor, fronts being one-to-one.
        still = (~valid).to(torch.long).argmax(-1, keepdim=True).expand(9, N)
        pred = torch.cat([still, still[:, :1]], 1)
        pred = pred.scatter(1, torch.where(valid, front, N), cells)[:, :N]
        self.register_buffer("front", torch.where(valid, front, cells).contiguous())
        self.register_buffer("front_ok", valid)
        self.register_buffer("pred", pred.contiguous())
        self.register_buffer("move_prob", move_prob)
        self.learnable_knowledge = bool(learnable_knowledge)
        if self.learnable_knowledge:
            if not 0.0 <= float(smoothing) < 1.0:
                raise ValueError(f"smoothing must be in [0, 1), got {smoothing!r}")
            ksum = K.sum(-1, keepdim=True)
            areas = K / ksum.clamp_min(1.0)
            probs = torch.cat([areas, 1.0 - areas.sum(-1, keepdim=True)], -1)
            probs = (1 - smoothing) * probs + smoothing / (L + 1)
            self.K_logits = nn.Parameter(torch.log(probs))
        else:
            self.register_buffer("K", K)
        # Fixed knowledge: the step's tables are buffers, built here and after every
        # load_state_dict (they follow .to() with the other buffers). A learnable K has none:
        # its tables are computed from K_logits in every call, with their gradient.
        self._table_names = ()
        self.refresh()
        self.register_load_state_dict_post_hook(lambda module, keys: module.refresh())

    @classmethod
    def from_map(cls, fetch_map, knowledge="map", learnable_knowledge: bool = False,
                 smoothing: float = 1e-3, sweeps: int = 1, chunk: int | None = 1024) -> GridProjectedFilter:
        """The filter of a :class:`~dbelief.domains.fetch.grid.FetchMap`: its Eq. 8 observation model and
        Move rule (:func:`move_geometry`, ``move_success``) and the knowledge ``knowledge``:

        - ``"map"``: :func:`map_knowledge`;
        - ``"uniform"``: all ones (every combination compatible, no walls known);
        - a :class:`~dbelief.core.knowledge.Knowledge`: :func:`knowledge_support`;
        - a tensor ``(M_x, M_y, M_l)``: used as given.
        """
        H, W, L = fetch_map.sizes
        if isinstance(knowledge, str):
            if knowledge == "map":
                K = map_knowledge(fetch_map)
            elif knowledge == "uniform":
                K = torch.ones(H, W, L, dtype=torch.float64)
            else:
                raise ValueError("knowledge must be 'map', 'uniform', a Knowledge or a tensor, "
                                 f"got {knowledge!r}")
        elif hasattr(knowledge, "conditionals"):
            K = knowledge_support(knowledge)
        else:
            K = torch.as_tensor(knowledge, dtype=torch.float64)
        if tuple(K.shape) != (H, W, L):
            raise ValueError(f"knowledge has shape {tuple(K.shape)}, the map needs {(H, W, L)}")
        front, allowed = move_geometry(fetch_map)
        return cls(
            {a: fetch_map.observation_matrix(a) for a in ATTRS}, K, front,
            allowed.double() * fetch_map.move_success,
            learnable_knowledge=learnable_knowledge, smoothing=smoothing, sweeps=sweeps,
            chunk=chunk,
        )

    # ------------------------------------------------------------------ knowledge and tables
    @property
    def attributes(self) -> tuple[str, ...]:
        return ATTRS

    def sizes(self) -> dict[str, int]:
        return dict(self.sizes_)

    def knowledge(self) -> torch.Tensor:
        """``K(x, y, l)``, ``(M_x, M_y, M_l)`` (differentiable in ``K_logits`` if learnable)."""
        if self.learnable_knowledge:
            return torch.softmax(self.K_logits, -1)[..., :-1]
        return self.K

    def refresh(self) -> None:
        """Rebuild the fixed knowledge's :func:`move_tables` buffers from ``K`` and
        ``move_prob`` (called on construction and after ``load_state_dict``; call it after
        changing ``K`` or ``move_prob`` in place). A learnable ``K`` keeps no tables."""
        if self.learnable_knowledge:
            return
        with torch.no_grad():
            built = move_tables(self.K, self.move_prob, self.front, self.front_ok, self.pred)
        names = []
        for k, v in built.items():
            if k == "pred":
                continue
            name = f"table_{k}"
            if name in self._buffers:
                self._buffers[name] = v.contiguous()
            else:
                self.register_buffer(name, v.contiguous(), persistent=False)
            names.append(k)
        self._table_names = tuple(names)

    def tables(self, dtype=None) -> dict[str, torch.Tensor]:
        """:func:`move_tables` for the current knowledge and ``move_prob``, in ``dtype``: the
        buffers of :meth:`refresh` for a fixed ``K`` (no copy where the module already has that
        dtype, as after ``.to(dtype)``), computed from ``K_logits`` with grad if learnable."""
        dtype = dtype or torch.get_default_dtype()
        if self.learnable_knowledge:
            return move_tables(self.knowledge().to(dtype), self.move_prob.to(dtype), self.front,
                               self.front_ok, self.pred)
        out = {k: getattr(self, f"table_{k}").to(dtype) for k in self._table_names}
        out["pred"] = self.pred
        return out

    def likelihoods(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``Z_i(o_i | ·)`` for ``x, y, l``: ``(..., M_i)`` each; ``obs`` is ``(..., 3)``."""
        return tuple(getattr(self, f"Z_{a}")[obs[..., k]] for k, a in enumerate(ATTRS))

    # ------------------------------------------------------------------ filtering
    def _run(self, beliefs, obs, cond, sweeps):
        if isinstance(obs, Mapping):
            obs = torch.stack([obs[a] for a in ATTRS], -1)
        bx = beliefs["x"]
        batch = bx.shape[:-1]
        flat = [beliefs[a].reshape(-1, self.sizes_[a]) for a in ATTRS]
        n = flat[0].shape[0]
        tables = self.tables(bx.dtype)
        lik = [z.to(bx.dtype).reshape(n, -1) for z in self.likelihoods(obs.reshape(-1, 3))]
        args = (*flat, *lik, cond.reshape(n))
        c = self.chunk
        if c and n > c and bx.device.type == "cpu" and not torch.compiler.is_compiling():
            # Chunks of envs whose (chunk, M_x M_y) intermediates stay in the CPU's cache: at
            # B = 4096 this is several times faster than one pass over the whole batch.
            parts = [projected_step(*(v[i:i + c] for v in args), tables, sweeps) for i in range(0, n, c)]
            res = [torch.cat(v) for v in zip(*parts)]
        else:
            res = projected_step(*args, tables, sweeps)
        out = {a: v.reshape(*batch, self.sizes_[a]) for a, v in zip(ATTRS, res[:3])}
        return out, res[3].reshape(batch)

    @staticmethod
    def condition(action, context) -> torch.Tensor:
        """The move-table row of each env: its context ``d * 2 + h`` for a Move, :data:`STAY`
        otherwise."""
        context = context.long()
        return torch.where(action == MOVE, context, torch.full_like(context, STAY))

    def step_with_likelihood(self, beliefs, obs, action, context):
        """One filter step (model §3b 1-4) on dicts: ``({a: (..., M_a)}, log_lik (...))``, with
        ``log_lik = log Σ_c Z(o | c) q'(c)`` the predictive log-likelihood of ``obs``."""
        return self._run(beliefs, obs, self.condition(action, context), self.sweeps)

    def forward(self, beliefs, obs, action, context) -> dict[str, torch.Tensor]:
        """One filter step on dicts; the new beliefs ``{a: (..., M_a)}``."""
        return self.step_with_likelihood(beliefs, obs, action, context)[0]

    def step(self, state, action, obs, context) -> torch.Tensor:
        """The filter interface's step (:mod:`dbelief.core.filter`) on the stacked state
        ``(..., 3, M_max)``; ``action``, ``context`` (``d * 2 + h``) ``(...)`` of the step before
        ``obs`` ``(..., 3)``. Returns the new stacked state."""
        return self.stack(self.forward(self.unstack(state), obs, action, context))

    def init(self, obs: torch.Tensor, prior: torch.Tensor, context=None) -> torch.Tensor:
        """The filter interface's reset (model §3b, at reset: ``q ∝ K b_init Z(o^0 | ·)``, no
        sweeps) on the stacked ``prior`` ``(3, M_max)`` (or batched like ``obs`` ``(..., 3)``)."""
        return self.stack(self.reset(obs, self.unstack(prior), dtype=prior.dtype))

    def reset_step(self, obs, init: Mapping[str, torch.Tensor | None] | None = None, dtype=None):
        """``q ∝ K b_init Z(o^0 | ·)``, its marginals and the log-likelihood of ``o^0`` under
        ``K b_init``. ``init`` defaults to uniform per attribute; ``obs`` is ``(..., 3)``."""
        init = dict(init or {})
        if isinstance(obs, Mapping):
            obs = torch.stack([obs[a] for a in ATTRS], -1)
        given = [v for v in init.values() if v is not None]
        dtype = dtype or (given[0].dtype if given else torch.get_default_dtype())
        batch = obs.shape[:-1]
        b = {}
        for a, M in self.sizes_.items():
            v = init.get(a)
            v = torch.full((M,), 1.0 / M, dtype=dtype, device=obs.device) if v is None else v.to(dtype)
            b[a] = v.expand(*batch, M)
        return self._run(b, obs, torch.full(batch, STAY, dtype=torch.long, device=obs.device), 0)

    def reset(self, obs, init=None, dtype=None) -> dict[str, torch.Tensor]:
        """The reset update (model §3b); the beliefs ``{a: (..., M_a)}``."""
        return self.reset_step(obs, init, dtype)[0]
