"""The projected (Boyen–Koller) filter of model §3b: hand-computed steps, the cell dynamics of
model §1, the factorized step against the joint it stands for, invariants, gradients, batching,
compile, the exact filter where the projection is exact, and belief quality on a rollout."""

import math

import pytest
import torch
from torch.autograd import gradcheck

from dbelief import ExactFilter, FactoredFilter, FetchEnv, Knowledge, GridProjectedFilter
from dbelief.domains.fetch.projected import (
    STAY, knowledge_support, map_knowledge, match_marginals, move_tables, projected_step,
)
from dbelief.domains.fetch import FetchMap
from dbelief.rl.trajectories import BehaviourPolicy, ShortestPathPolicy, collect, nll_per_step

D = torch.float64
MOVE, TURN_LEFT, GRAB = 2, 0, 3
NORTH, EAST, SOUTH, WEST = range(4)


def tiny_map(**kw):
    # y:  0   1   2
    # x=0 '1' '#' '2'   (target (0, 0), object (0, 2))
    # x=1 'h' 'h' 'h'   areas "12h": l = 0 room1, 1 room2, 2 hall
    return FetchMap(map=["1#2", "hhh"], areas="12h", hall="h", target=[0, 0], object=[0, 2], **kw)


def point(x, y, l, sizes=(2, 3, 3), batch=()):
    out = {}
    for a, v, M in zip("xyl", (x, y, l), sizes):
        b = torch.zeros(*batch, M, dtype=D)
        b[..., v] = 1.0
        out[a] = b
    return out


def t(*v):
    return torch.tensor(v if len(v) > 1 else v[0])


def joint_prediction(f, beliefs, action, context):
    """The normalized predicted joint ``q'(x, y, l)`` of model §3b steps 1-2, formed on the
    joint ``(..., M_x, M_y, M_l)``: the reference that the filter's factorized step (which never
    forms it) is held to. Pushes mass along the front cells, where the step pulls it from the
    predecessors."""
    H, W, L = (f.sizes()[a] for a in "xyl")
    tab = f.tables(beliefs["x"].dtype)
    K = tab["K"].reshape(H, W, L)
    b = [beliefs[a] for a in "xyl"]
    if f.sweeps:
        batch = b[0].shape[:-1]
        b = [v.reshape(*batch, -1) for v in match_marginals(
            *(v.reshape(-1, v.shape[-1]) for v in b), K, f.sweeps)]
    q = K * b[0][..., :, None, None] * b[1][..., None, :, None] * b[2][..., None, None, :]
    q = (q / q.sum((-3, -2, -1), keepdim=True)).reshape(*q.shape[:-3], H * W, L)
    cond = f.condition(action, context)
    moving = (tab["move"][cond].unsqueeze(-1) * q).sum(-1, keepdim=True)
    mass = torch.zeros_like(moving).scatter_add(-2, f.front[cond].unsqueeze(-1), moving)
    q2 = mass * tab["kappa"] + tab["stay"][cond].unsqueeze(-1) * q
    return q2.reshape(*q2.shape[:-2], H, W, L)


def random_beliefs(g, sizes, batch, dtype=D):
    return {a: torch.distributions.Dirichlet(torch.full((M,), 0.7, dtype=dtype)).sample(batch)
            for a, M in zip("xyl", sizes)}


def observe(g, truth_x, truth_y, truth_l, sizes):
    """An observation inside the Eq. 8 window of the true values (so never ruled out)."""
    out = []
    for v, M in zip((truth_x, truth_y, truth_l), sizes):
        out.append((v + torch.randint(-2, 3, v.shape, generator=g)).clamp(0, M - 1))
    return torch.stack(out, -1)


# ---------------------------------------------------------------- hand-computed steps
@pytest.mark.parametrize("cell, heading, holding, action, expect", [
    ((1, 1), NORTH, False, MOVE, (1, 1, 2)),   # into the wall (0, 1): stays
    ((1, 1), WEST, False, MOVE, (1, 0, 2)),    # into a free hall cell
    ((1, 1), SOUTH, False, MOVE, (1, 1, 2)),   # off the grid: stays
    ((1, 2), NORTH, False, MOVE, (1, 2, 2)),   # into the object's cell, not holding: stays
    ((1, 2), NORTH, True, MOVE, (0, 2, 1)),    # holding: moves, and the area is room2's
    ((1, 0), NORTH, True, MOVE, (0, 0, 0)),    # into room1
    ((1, 1), WEST, False, TURN_LEFT, (1, 1, 2)),
    ((1, 1), WEST, False, GRAB, (1, 1, 2)),
])
def test_point_mass_prediction(cell, heading, holding, action, expect):
    f = GridProjectedFilter.from_map(tiny_map())
    q = joint_prediction(f, point(*cell, 2), t(action), t(heading * 2 + int(holding)))
    want = torch.zeros(2, 3, 3, dtype=D)
    want[expect] = 1.0
    assert torch.equal(q, want)


def test_move_success_and_a_hand_computed_update():
    f = GridProjectedFilter.from_map(tiny_map(move_success=0.75))
    b = point(1, 1, 2, batch=(1,))
    q = joint_prediction(f, b, t([MOVE]), t([WEST * 2]))  # context heading * 2 + holding
    assert q[0, 1, 0, 2] == 0.75 and q[0, 1, 1, 2] == 0.25 and q.sum() == 1.0
    # o = (1, 0, 2); Eq. 8 with p = 0.3: Z_x(1 | 1) = 0.3 (window {0, 1}); Z_y(0 | 0) = 0.3,
    # Z_y(0 | 1) = 0.7 / 2 (window {0, 1, 2}); Z_l(2 | 2) = 0.3.
    post, log_lik = f.step_with_likelihood(b, t([1, 0, 2]), t([MOVE]), t([WEST * 2]))
    w0, w1 = 0.75 * 0.3 * 0.3 * 0.3, 0.25 * 0.3 * 0.35 * 0.3
    assert torch.allclose(post["y"], torch.tensor([[w0, w1, 0.0]], dtype=D) / (w0 + w1))
    assert torch.equal(post["x"], torch.tensor([[0.0, 1.0]], dtype=D))
    assert torch.allclose(post["l"], torch.tensor([[0.0, 0.0, 1.0]], dtype=D))
    assert torch.allclose(log_lik, torch.tensor([math.log(w0 + w1)], dtype=D))


def test_soft_knowledge_moves_with_the_front_cells_probability():
    m = tiny_map()
    K = map_knowledge(m)
    K[1, 0] = torch.tensor([0.2, 0.0, 0.3], dtype=D)   # (1, 0): free with probability 0.5
    f = GridProjectedFilter.from_map(m, knowledge=K)
    q = joint_prediction(f, point(1, 1, 2), t(MOVE), t(WEST * 2))
    assert torch.allclose(q[1, 0], torch.tensor([0.2, 0.0, 0.3], dtype=D))
    assert torch.allclose(q[1, 1], torch.tensor([0.0, 0.0, 0.5], dtype=D))
    assert torch.allclose(q.sum(), torch.tensor(1.0, dtype=D))


def test_reset_is_knowledge_times_likelihood(fetch_map):
    f = GridProjectedFilter.from_map(fetch_map)
    obs = t([[7, 3, 3], [0, 0, 0]])
    b, log_lik = f.reset_step(obs, dtype=D)
    K = map_knowledge(fetch_map)
    Z = [fetch_map.observation_matrix(a)[:, obs[:, k]].t() for k, a in enumerate("xyl")]
    q = K * Z[0][:, :, None, None] * Z[1][:, None, :, None] * Z[2][:, None, None, :]
    n = q.sum((1, 2, 3))
    assert torch.allclose(b["x"], q.sum((2, 3)) / n[:, None])
    assert torch.allclose(b["l"], q.sum((1, 2)) / n[:, None])
    assert torch.allclose(log_lik, torch.log(n / K.sum()))
    # the knowledge fixes the area: an observation x = 7 (rows 5..9) is mostly hall
    assert b["l"][0, 3] > 0.95 and b["l"][1, 3] == 0


# ---------------------------------------------------------------- dynamics = the env's
def test_moves_are_the_env_steps_for_every_cell(env_kwargs):
    """A point-mass prediction lands where a FetchEnv step moves, for every free cell, heading
    and holding flag (move_success 1)."""
    env = FetchEnv(**env_kwargs, batch_size=[1], seed=0)
    m = env.map
    states = [(x, y, d, h) for x, y in m.free_cells for d in range(4) for h in (0, 1)
              if (x, y) != m.object or h]
    B = len(states)
    env = FetchEnv(**env_kwargs, batch_size=[B], seed=0, return_state=True)
    td = env.reset()
    x, y, d, h = (torch.tensor(v) for v in zip(*states))
    st = env.state()
    st.update(x=x, y=y, d=d, h=h.bool(), t=torch.zeros(B, dtype=torch.long))
    env.load_state(st)
    nxt = env.step(td.set("action", torch.full((B,), MOVE)))["next"]
    f = GridProjectedFilter.from_map(m)
    H, W, L = m.sizes
    area = torch.tensor([m.area_of(int(a), int(b)) for a, b in zip(x, y)])
    b = {"x": torch.nn.functional.one_hot(x, H).double(), "y": torch.nn.functional.one_hot(y, W).double(),
         "l": torch.nn.functional.one_hot(area, L).double()}
    q = joint_prediction(f, b, torch.full((B,), MOVE), d * 2 + h)
    cell = q.sum(-1).flatten(1).argmax(-1)
    assert torch.equal(q.flatten(1).max(-1).values, torch.ones(B, dtype=D))
    assert torch.equal(cell, nxt["state", "x"] * W + nxt["state", "y"])
    assert nxt["terminated"].any()  # collisions among them: the table's blocked moves


# ---------------------------------------------------------------- the factorized step
@pytest.mark.parametrize("sweeps", [0, 2])
def test_step_equals_its_joint(fetch_map, sweeps):
    """The step's marginals and log-likelihood are those of q' Z on the joint, for a soft
    (learnable) K, move_success < 1 and random beliefs."""
    m = FetchMap(map=list(fetch_map.map), move_success=0.8)
    f = GridProjectedFilter.from_map(m, learnable_knowledge=True, sweeps=sweeps)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        f.K_logits.normal_(generator=g)
    B = 64
    b = random_beliefs(g, m.sizes, (B,))
    obs = torch.stack([torch.randint(M, (B,), generator=g) for M in m.sizes], -1)
    a, c = (torch.randint(n, (B,), generator=g) for n in (4, 8))
    with torch.no_grad():
        post, log_lik = f.step_with_likelihood(b, obs, a, c)
        q = joint_prediction(f, b, a, c)
    zx, zy, zl = f.likelihoods(obs)
    joint = q * zx[:, :, None, None] * zy[:, None, :, None] * zl[:, None, None, :]
    n = joint.sum((1, 2, 3))
    assert torch.allclose(log_lik, torch.log(n))
    for k, (a_, dims) in enumerate((("x", (2, 3)), ("y", (1, 3)), ("l", (1, 2)))):
        assert torch.allclose(post[a_], joint.sum(dims) / n[:, None]), a_


def test_invariants_and_fallbacks(fetch_map):
    f = GridProjectedFilter.from_map(fetch_map)
    g = torch.Generator().manual_seed(2)
    for dtype in (torch.float32, D):
        B = 200
        b = random_beliefs(g, fetch_map.sizes, (B,), dtype)
        obs = torch.stack([torch.randint(M, (B,), generator=g) for M in fetch_map.sizes], -1)
        a, c = (torch.randint(n, (B,), generator=g) for n in (4, 8))
        post, log_lik = f.step_with_likelihood(b, obs, a, c)
        for v in post.values():
            assert v.dtype == dtype and (v >= 0).all()
            assert torch.allclose(v.sum(-1), torch.ones(B, dtype=dtype), atol=1e-5)
        assert torch.isfinite(log_lik).all() and (log_lik <= 0).all()
    # An observation the prediction rules out (a hall cell, then o_x = 0): the normalized Z.
    b = point(10, 6, 3, sizes=fetch_map.sizes, batch=(1,))
    post, log_lik = f.step_with_likelihood(b, t([[0, 6, 3]]), t([TURN_LEFT]), t([0]))
    Zx = fetch_map.observation_matrix("x")[:, 0]
    assert torch.allclose(post["x"][0], Zx / Zx.sum())
    assert log_lik.item() == math.log(torch.finfo(D).tiny)
    # A belief that K rules out entirely (area room1 in the hall): q ∝ K, as a reset.
    b = point(10, 6, 0, sizes=fetch_map.sizes, batch=(1,))
    post = f(b, t([[10, 6, 3]]), t([TURN_LEFT]), t([0]))
    assert torch.allclose(post["x"], f.reset(t([[10, 6, 3]]), dtype=D)["x"])


def test_uniform_knowledge_without_walls_factorizes():
    # No walls, holding (so the object blocks nothing), K all ones: x and y move
    # independently, the arrival area is uniform, and with a uniform b_l the predicted joint is
    # the product of the factored filter's exact predictions.
    m = FetchMap(map=["hhhhh"] * 4, areas="12h", hall="h", target=[0, 0], object=[3, 4])
    f = GridProjectedFilter.from_map(m, knowledge="uniform")
    fa = FactoredFilter.from_model(m.model())
    g = torch.Generator().manual_seed(3)
    B = 32
    b = random_beliefs(g, m.sizes, (B,))
    b["l"] = torch.full((B, 3), 1 / 3, dtype=D)
    a, d = torch.randint(4, (B,), generator=g), torch.randint(4, (B,), generator=g)
    c = d * 2 + 1  # holding
    q = joint_prediction(f, b, a, c)
    px, py = (fa.filters[k].predict(b[k], a, c) for k in "xy")
    want = px[:, :, None, None] * py[:, None, :, None] * b["l"][:, None, None, :]
    assert torch.allclose(q, want)
    obs = observe(g, px.argmax(-1), py.argmax(-1), torch.zeros(B, dtype=torch.long), m.sizes)
    post = f(b, obs, a, c)
    fact = fa.unstack(fa(fa.stack(b), obs, a, c))
    for k in "xy":
        assert torch.allclose(post[k], fact[k])


# ---------------------------------------------------------------- knowledge
def test_knowledge_support_of_the_default_map_is_the_maps(fetch_map):
    K = map_knowledge(fetch_map)
    assert K.shape == (13, 13, 4) and K.sum() == fetch_map.n_free == 149
    assert torch.equal(K[2, 6], torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=D))   # corridor
    assert torch.equal(knowledge_support(Knowledge.from_model(fetch_map.model())), K)
    f = GridProjectedFilter.from_map(fetch_map, knowledge=Knowledge.from_model(fetch_map.model()))
    assert torch.equal(f.knowledge(), K)


def test_user_knowledge_support_and_learnable_knowledge(fetch_map):
    kn = Knowledge.from_model(fetch_map.model()).conditionals()
    # A user who says the hall is only in rows 8..12: P(l = hall | x) = 0 for x = 6, 7.
    P = kn[("x", "l")].clone()
    P[6:8] = torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=D)
    kn[("x", "l")] = P
    K = knowledge_support(Knowledge(kn))
    assert K[6:8].sum() == 0 and torch.equal(K[8:], map_knowledge(fetch_map)[8:])
    f = GridProjectedFilter.from_map(fetch_map, learnable_knowledge=True, smoothing=1e-3)
    assert f.K_logits.shape == (13, 13, 5)
    Kl = f.knowledge()
    assert (Kl > 0).all() and (Kl.sum(-1) < 1).all()
    assert torch.allclose(Kl, map_knowledge(fetch_map), atol=1e-3)
    b = f.reset(t([[7, 3, 3]]), dtype=D)
    b, log_lik = f.step_with_likelihood(b, t([[8, 3, 3]]), t([MOVE]), t([SOUTH * 2]))
    log_lik.sum().backward()
    assert torch.isfinite(f.K_logits.grad).all() and f.K_logits.grad.abs().sum() > 0
    uniform = GridProjectedFilter.from_map(fetch_map, knowledge="uniform").knowledge()
    assert torch.equal(uniform, torch.ones(13, 13, 4, dtype=D))


def test_match_marginals_reproduces_the_beliefs(fetch_map):
    # Marginals of a random joint on K's support are matched by K f_x f_y f_l (which
    # K b_x b_y b_l, the 0-sweep joint, does not do).
    g = torch.Generator().manual_seed(4)
    K = map_knowledge(fetch_map)
    joint = K * torch.rand(8, *K.shape, generator=g, dtype=D)
    joint = joint / joint.sum((1, 2, 3), keepdim=True)
    b = [joint.sum(dims) for dims in ((2, 3), (1, 3), (1, 2))]

    def marginals(f):
        q = K * f[0][:, :, None, None] * f[1][:, None, :, None] * f[2][:, None, None, :]
        q = q / q.sum((1, 2, 3), keepdim=True)
        return [q.sum(dims) for dims in ((2, 3), (1, 3), (1, 2))]

    assert not torch.allclose(marginals(b)[2], b[2], atol=1e-2)
    matched = marginals(match_marginals(*b, K, 50))
    for got, want in zip(matched, b):
        assert torch.allclose(got, want, atol=1e-6)


def test_errors(fetch_map):
    with pytest.raises(ValueError, match="knowledge must be 'map'"):
        GridProjectedFilter.from_map(fetch_map, knowledge="walls")
    with pytest.raises(ValueError, match="knowledge has shape"):
        GridProjectedFilter.from_map(fetch_map, knowledge=torch.ones(3, 3, 3))
    with pytest.raises(ValueError, match="non-negative"):
        GridProjectedFilter.from_map(fetch_map, knowledge=-map_knowledge(fetch_map))
    with pytest.raises(ValueError, match="sweeps"):
        GridProjectedFilter.from_map(fetch_map, sweeps=-1)
    with pytest.raises(ValueError, match="chunk"):
        GridProjectedFilter.from_map(fetch_map, chunk=0)
    with pytest.raises(ValueError, match="smoothing"):
        GridProjectedFilter.from_map(fetch_map, learnable_knowledge=True, smoothing=1.0)
    f = GridProjectedFilter.from_map(fetch_map)
    with pytest.raises(ValueError, match="move_prob"):
        GridProjectedFilter({a: getattr(f, f"Z_{a}").t() for a in "xyl"}, f.K, f.front[:8].view(4, 2, -1),
                        torch.full((4, 2, 169), 2.0))


# ---------------------------------------------------------------- gradients, batching, compile
@pytest.mark.parametrize("sweeps", [0, 1])
def test_gradcheck_belief_knowledge_transition(sweeps):
    m = tiny_map(move_success=0.9)
    f = GridProjectedFilter.from_map(m, learnable_knowledge=True)
    g = torch.Generator().manual_seed(5)
    B = 3
    bel = random_beliefs(g, m.sizes, (B,))
    obs = torch.stack([torch.randint(M, (B,), generator=g) for M in m.sizes], -1)
    lik = [z.double() for z in f.likelihoods(obs)]
    cond = t(STAY, 0 * 2 + 1, 3 * 2 + 0)  # a turn, Move north holding, Move west
    logits = torch.randn(2, 3, 4, generator=g, dtype=D, requires_grad=True)
    move = f.move_prob.clone().requires_grad_(True)
    inputs = tuple(bel[a].clone().requires_grad_(True) for a in "xyl")

    def fn(bx, by, bl, logits, move):
        tables = move_tables(torch.softmax(logits, -1)[..., :-1], move, f.front, f.front_ok, f.pred)
        return projected_step(bx, by, bl, *lik, cond, tables, sweeps)

    assert gradcheck(fn, (*inputs, logits, move), eps=1e-6, atol=1e-5)


def test_batched_over_two_leading_dims(fetch_map):
    f = GridProjectedFilter.from_map(fetch_map, chunk=4)   # several chunks, and one shorter
    g = torch.Generator().manual_seed(6)
    b = random_beliefs(g, fetch_map.sizes, (2, 5))
    obs = torch.stack([torch.randint(M, (2, 5), generator=g) for M in fetch_map.sizes], -1)
    a, c = (torch.randint(n, (2, 5), generator=g) for n in (4, 8))
    post, log_lik = f.step_with_likelihood(b, obs, a, c)
    assert post["y"].shape == (2, 5, 13) and log_lik.shape == (2, 5)
    whole = GridProjectedFilter.from_map(fetch_map, chunk=None)
    flat, flat_ll = whole.step_with_likelihood({k: v.reshape(10, -1) for k, v in b.items()}, obs.reshape(10, 3),
                               a.reshape(10), c.reshape(10))
    for k in "xyl":
        assert torch.allclose(post[k].reshape(10, -1), flat[k])
    assert torch.allclose(log_lik.reshape(10), flat_ll)
    stacked = f.step(f.stack(b), a, obs, c)   # the filter interface, stacked state
    assert stacked.shape == (2, 5, 3, 13) and torch.equal(f.unstack(stacked)["l"], post["l"])
    assert (stacked[..., 0, 13:] == 0).all() and (stacked[..., 2, 4:] == 0).all()   # padding
    init = f.init(obs, f.uniform_prior(D))
    assert torch.equal(f.unstack(init)["y"], f.reset(obs, dtype=D)["y"])


@pytest.mark.slow
def test_compiled_equals_eager(fetch_map):
    f = GridProjectedFilter.from_map(fetch_map, sweeps=1)
    g = torch.Generator().manual_seed(7)
    B = 16
    b = random_beliefs(g, fetch_map.sizes, (B,), torch.float32)
    obs = torch.stack([torch.randint(M, (B,), generator=g) for M in fetch_map.sizes], -1)
    a, c = (torch.randint(n, (B,), generator=g) for n in (4, 8))
    eager = f.step_with_likelihood(b, obs, a, c)
    compiled = torch.compile(f.step_with_likelihood, dynamic=False)(b, obs, a, c)
    for k in "xyl":
        assert torch.allclose(compiled[0][k], eager[0][k], atol=1e-6)
    assert torch.allclose(compiled[1], eager[1], atol=1e-5)


# ---------------------------------------------------------------- against the exact filter
@pytest.mark.parametrize("sweeps", [0, 1])
def test_agrees_with_the_exact_filter_from_a_point_mass(fetch_map, sweeps):
    m = FetchMap(map=list(fetch_map.map), move_success=0.75)
    f, ex = GridProjectedFilter.from_map(m, sweeps=sweeps), ExactFilter(m.model())
    g = torch.Generator().manual_seed(8)
    cells = torch.tensor(m.free_cells)
    pick = torch.randint(len(cells), (300,), generator=g)
    x, y = cells[pick].unbind(-1)
    area = m.tensors()["area"][x, y]
    a, c = (torch.randint(n, (300,), generator=g) for n in (4, 8))
    b = {k: torch.nn.functional.one_hot(v, M).double() for k, v, M in zip("xyl", (x, y, area), m.sizes)}
    joint = torch.nn.functional.one_hot(m.cell_index()[x, y], ex.size).double()
    obs = observe(g, x, y, area, m.sizes)
    post = f(b, obs, a, c)
    want = ex.marginals(ex(joint, obs, a, c))
    for k in "xyl":
        assert torch.allclose(post[k], want[k]), k


@pytest.mark.parametrize("sweeps", [0, 1])
def test_generic_projected_filter_equals_the_grid_one_along_a_rollout(env_kwargs, sweeps):
    """dbelief.core.projected.ProjectedFilter on the fetch model (its joint over the free
    cells) is GridProjectedFilter with the map's K (factorized over the whole grid), step by
    step along a random rollout of the default map, resets included."""
    from dbelief.core.projected import ProjectedFilter

    env = FetchEnv(**env_kwargs, batch_size=[24], seed=12, return_state=True)
    m = env.map
    policy = BehaviourPolicy(ShortestPathPolicy(m), 0.5, 4, torch.Generator().manual_seed(1))
    data = collect(env, policy, 40)
    assert data["first"][:, 1:].any()   # episodes end and restart inside the rollout
    obs, act, first = data["obs"], data["action"], data["first"]
    context = data["heading"] * 2 + data["holding"].long()
    generic, grid = ProjectedFilter(m.model(), sweeps=sweeps), GridProjectedFilter.from_map(m, sweeps=sweeps)
    assert generic.attributes == grid.attributes and generic.sizes() == grid.sizes()
    for dtype, tol in ((D, 1e-9), (torch.float32, 1e-5)):
        bg = bm = None
        for step in range(data.batch_size[1]):
            o = obs[:, step]
            rg, rm = generic.init(o, generic.uniform_prior(dtype)), grid.init(o, grid.uniform_prior(dtype))
            if step:
                keep = ~first[:, step, None, None]
                prev = (act[:, step - 1], o, context[:, step - 1])
                rg = torch.where(keep, generic.step(bg, *prev), rg)
                rm = torch.where(keep, grid.step(bm, *prev), rm)
            bg, bm = rg, rm
            assert bg.dtype == bm.dtype == dtype and bg.shape == bm.shape == (24, 3, 13)
            torch.testing.assert_close(bg, bm, rtol=0, atol=tol, msg=lambda e: f"{dtype} step {step}: {e}")


def test_rollout_nll_far_below_the_factored_filter(env_kwargs):
    env = FetchEnv(**env_kwargs, batch_size=[48], seed=11, return_state=True)
    policy = BehaviourPolicy(ShortestPathPolicy(env.map), 0.2, 4, torch.Generator().manual_seed(0))
    data = collect(env, policy, 80)
    pf, fa = GridProjectedFilter.from_map(env.map), FactoredFilter.from_model(env.map.model())
    nll = {"projected": 0.0, "factored": 0.0}
    obs, act, first = (data[k] for k in ("obs", "action", "first"))
    context = data["heading"] * 2 + data["holding"].long()
    for step in range(data.batch_size[1]):
        o = obs[:, step]
        bp, bf = pf.init(o, pf.uniform_prior(D)), fa.init(o, fa.uniform_prior(D))
        if step:
            prev = (act[:, step - 1], o, context[:, step - 1])
            keep = ~first[:, step, None, None]
            bp = torch.where(keep, pf.step(bp_prev, *prev), bp)
            bf = torch.where(keep, fa.step(bf_prev, *prev), bf)
        bp_prev, bf_prev = bp, bf
        truth = data["state"][:, step]
        nll["projected"] += nll_per_step(pf.unstack(bp), truth).mean().item() / data.batch_size[1]
        nll["factored"] += nll_per_step(fa.unstack(bf), truth).mean().item() / data.batch_size[1]
    assert nll["projected"] < nll["factored"] - 0.6, nll


def test_docstring_examples():
    import doctest

    import dbelief.domains.fetch.projected as module

    assert doctest.testmod(module).failed == 0


# ---------------------------------------------------------------- the filter config group
def test_tables_are_rebuilt_on_load_state_dict(fetch_map):
    """The step's tables are buffers derived from K (no cache keyed on storage): loading another
    K rebuilds them, and a learnable K has none (computed with grad in every call)."""
    f = GridProjectedFilter.from_map(fetch_map)
    other = GridProjectedFilter.from_map(fetch_map, knowledge="uniform")
    assert not torch.equal(f.tables(D)["move"], other.tables(D)["move"])
    f.load_state_dict(other.state_dict())
    for k, v in other.tables(D).items():
        assert torch.equal(f.tables(D)[k], v), k
    assert "table_move" not in f.state_dict()   # derived, never saved
    learn = GridProjectedFilter.from_map(fetch_map, learnable_knowledge=True)
    assert learn.tables(D)["move"].requires_grad and not hasattr(learn, "table_move")


@pytest.mark.parametrize("source", ["map", "support", "uniform"])
def test_make_env_with_the_projected_filter(source):
    from conftest import make_cfg
    from dbelief import make_env

    cfg = make_cfg("filter=projected", f"filter.knowledge={source}", "method=proposed", "dtype=float64")
    env = make_env(cfg, batch_size=6)
    f = env.transform.filter
    assert isinstance(f, GridProjectedFilter) and f.sweeps == 1
    want = torch.ones(13, 13, 4, dtype=D) if source == "uniform" else map_knowledge(env.base_env.map)
    assert torch.equal(f.knowledge(), want)   # support of the pairwise knowledge = the map's K
    td = env.rollout(8, break_when_any_done=False)
    for a, M in zip("xyl", (13, 13, 4)):
        b = td["next", f"belief_{a}"]
        assert b.shape == (6, 8, M) and torch.allclose(b.sum(-1), torch.ones(6, 8, dtype=D))
    assert set(td["next"].keys()) >= {"belief_x", "belief_y", "belief_l"}
    assert "belief_cell" not in td["next"].keys()
    with pytest.raises(ValueError, match="filter.knowledge must be map, support, uniform or a knowledge.pt"):
        make_env(make_cfg("filter=projected", "filter.knowledge=walls"), batch_size=1)
    with pytest.raises(ValueError, match="filter.sweeps"):
        make_env(make_cfg("filter=projected", "filter.sweeps=-1"), batch_size=1)


@pytest.mark.slow
def test_train_records_the_filter(tmp_path):
    import json

    from conftest import tiny
    from dbelief.cli.train import train

    train(tiny("learner=qmdp", "method=normal", "filter=projected", tmp_path=tmp_path))
    record = json.loads((tmp_path / "eval.json").read_text())
    assert record["filter"] == "projected" and record["method"] == "normal"
