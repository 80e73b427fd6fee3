"""BeliefTransform and make_env (model §3, §6)."""

import pytest
import torch
from torch import nn
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from dbelief import BeliefUpdate, make_env
from dbelief.rl.transforms import BeliefTransform, belief_key
from dbelief.rl.builders import belief_transform

from conftest import make_cfg

METHODS = ["normal", "bias_init", "bias_combine", "jeffrey", "proposed"]


@pytest.mark.parametrize("B", [1, 64])
@pytest.mark.parametrize("method", ["normal", "proposed"])
def test_check_env_specs(B, method):
    check_env_specs(make_env(make_cfg(f"method={method}"), batch_size=B))


@pytest.mark.parametrize("method", METHODS)
def test_beliefs_are_distributions(method):
    env = make_env(make_cfg(f"method={method}"), batch_size=32)
    td = env.rollout(20, break_when_any_done=False)
    for a, M in (("x", 13), ("y", 13), ("l", 4)):
        b = td["next", belief_key(a)]
        assert b.shape == (32, 20, M)
        assert (b >= 0).all() and torch.allclose(b.sum(-1), torch.ones(32, 20), atol=1e-5)


def test_transform_matches_filter_and_revision_by_hand():
    cfg = make_cfg("method=proposed")
    env = make_env(cfg, batch_size=4)
    t = env.transform
    td = env.reset()
    ff, rev = t.filter, t.revision
    obs = torch.stack([td["obs_x"], td["obs_y"], td["obs_l"]], -1)
    b0 = ff.unstack(ff.init(obs, ff.uniform_prior(torch.float32)))
    for a in ("x", "y", "l"):
        assert torch.allclose(td[belief_key(a)], rev(b0[a], t.biases()[a]), atol=1e-6)
    td["action"] = torch.tensor([0, 1, 2, 3])
    assert torch.equal(td["context"], td["heading"] * 2 + td["holding"].long())
    nxt = env.step(td)["next"]
    obs1 = torch.stack([nxt["obs_x"], nxt["obs_y"], nxt["obs_l"]], -1)
    prev = ff.stack({a: td[belief_key(a)] for a in ("x", "y", "l")})
    b1 = ff.unstack(ff.step(prev, td["action"], obs1, td["context"]))
    for a in ("x", "y", "l"):
        assert torch.allclose(nxt[belief_key(a)], rev(b1[a], t.biases()[a]), atol=1e-6)


def test_bias_init_starts_from_bias():
    env = make_env(make_cfg("method=bias_init"), batch_size=2)
    td = env.reset()
    t = env.transform
    Z = t.filter.filters["l"].likelihood(td["obs_l"]).float()
    expect = Z * t.biases()["l"]
    assert torch.allclose(td["belief_l"], expect / expect.sum(-1, keepdim=True), atol=1e-6)


def test_partial_reset_keeps_other_beliefs():
    env = make_env(make_cfg("method=proposed"), batch_size=6)
    td = env.reset()
    for _ in range(3):
        td["action"] = torch.full((6,), 0)
        td = env.step(td)["next"].clone()
    before = {a: td[belief_key(a)].clone() for a in ("x", "y", "l")}
    mask = torch.tensor([True, False, False, True, False, False]).unsqueeze(-1)
    td["_reset"] = mask
    out = env.reset(td)
    keep = ~mask.squeeze(-1)
    for a in ("x", "y", "l"):
        assert torch.equal(out[belief_key(a)][keep], before[a][keep])
        assert not torch.equal(out[belief_key(a)][~keep], before[a][~keep])


def test_step_and_maybe_reset_resets_only_done_envs():
    cfg = make_cfg("method=proposed", "env.start=[6,0,3]")  # every env faces the west wall
    env = make_env(cfg, batch_size=4)
    td = env.reset()
    td["action"] = torch.tensor([2, 0, 0, 0])  # env 0 crashes, the others turn
    stepped, nxt = env.step_and_maybe_reset(td)
    assert stepped["next", "done"].squeeze(-1).tolist() == [True, False, False, False]
    for a in ("x", "y", "l"):
        key = belief_key(a)
        assert torch.equal(nxt[key][1:], stepped["next", key][1:])  # carried on
    # env 0 got a fresh reset belief from its new first observation
    t = env.transform
    b0 = t.update.reset(t.observations(nxt))
    assert torch.allclose(nxt["belief_x"][0], b0[0, 0, :13])


def test_bad_method_parameters():
    with pytest.raises(Exception, match="beta must be in"):
        make_env(make_cfg("method=proposed", "method.revision.beta=1.5"), batch_size=1)
    with pytest.raises(Exception, match="threshold"):
        make_env(make_cfg("method=jeffrey", "method.revision.threshold=-1"), batch_size=1)
    with pytest.raises(Exception, match="r must be finite"):
        make_env(make_cfg("method=bias_combine", "method.revision.r=inf"), batch_size=1)
    with pytest.raises(ValueError, match="init"):
        make_env(make_cfg("method=normal", "method.init=prior"), batch_size=1)


@pytest.mark.slow
def test_knowledge_from_config(fetch_map):
    import itertools

    mats = {f"P_{o}_given_{g}": fetch_map.conditional(g, o).tolist()
            for g, o in itertools.permutations("xyl", 2)}
    env = make_env(make_cfg(), batch_size=2)
    from omegaconf import OmegaConf

    cfg = make_cfg()
    cfg.knowledge = OmegaConf.create(mats)
    same = make_env(cfg, batch_size=2)
    assert torch.allclose(same.transform.biases()["x"], env.transform.biases()["x"])
    bad = dict(mats)
    bad["P_y_given_x"] = [row[:-1] + [row[-1] + 0.5] for row in mats["P_y_given_x"]]
    cfg.knowledge = OmegaConf.create(bad)
    with pytest.raises(ValueError, match="P\\(y \\| x\\) row 0 sums to"):
        make_env(cfg, batch_size=1)
    bad = dict(mats)
    bad["P_l_given_x"] = [[0.25] * 4] * 12
    cfg.knowledge = OmegaConf.create(bad)
    with pytest.raises(ValueError, match="shape"):
        make_env(cfg, batch_size=1)
    neg = dict(mats)
    neg["P_x_given_l"] = [[-0.1, 1.1] + [0.0] * 11] + mats["P_x_given_l"][1:]
    cfg.knowledge = OmegaConf.create(neg)
    with pytest.raises(ValueError, match="negative"):
        make_env(cfg, batch_size=1)


class Squared(nn.Module):
    """A user's own revision (not padding-safe, so it is applied attribute by attribute), with
    a learnable weight: ``b² + w b*``, renormalized."""

    def __init__(self):
        super().__init__()
        self.w = nn.Parameter(torch.tensor(0.1))

    def forward(self, belief, bias):
        m = belief * belief + self.w * bias
        return m / m.sum(-1, keepdim=True)


def _envs(method: str, B: int):
    """An eager and a ``compile=true`` env of ``method``, started facing the west wall so that
    a Move ends the episode (resets in the rollout)."""
    cfg = ("env.start=[6,0,3]", "env.max_steps=6")
    if method != "user":
        # "<filter>/<method>" or a method on the default (factored) filter
        over = [f"filter={method.split('/')[0]}", f"method={method.split('/')[1]}"] if "/" in method \
            else [f"method={method}"]
        return [make_env(make_cfg(*over, f"compile={c}", *cfg), B) for c in (False, True)]
    envs = []
    for c in (False, True):
        env = make_env(make_cfg("method=proposed", *cfg), B)
        u = env.transform.update
        envs.append(TransformedEnv(env.base_env, BeliefTransform(
            BeliefUpdate(u.filter, Squared(), bias=u.knowledge), compile=c)))
    # wrapping an env that counts returns (RewardSum) composes the transforms
    first, second = (belief_transform(e) for e in envs)
    second.update.revision.load_state_dict(first.update.revision.state_dict())
    return envs


def _compare(eager, compiled, B: int, steps: int):
    td_e, td_c = eager.reset(), compiled.reset()
    gen = torch.Generator().manual_seed(0)
    resets = 0
    for _ in range(steps):
        a = torch.randint(4, (B,), generator=gen)
        td_e["action"], td_c["action"] = a, a.clone()
        s_e, td_e = eager.step_and_maybe_reset(td_e)
        s_c, td_c = compiled.step_and_maybe_reset(td_c)
        resets += int(s_e["next", "done"].sum())
        for k in ("belief_x", "belief_y", "belief_l"):
            torch.testing.assert_close(s_c["next", k], s_e["next", k], rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(td_c[k], td_e[k], rtol=1e-5, atol=1e-6)
        td_c = td_e.clone()  # both continue from the same beliefs, so rounding cannot add up
    assert belief_transform(compiled).compiled and not belief_transform(eager).compiled
    assert resets > 0


@pytest.mark.slow
@pytest.mark.parametrize("method", METHODS + ["exact/normal", "projected/normal", "projected/proposed", "user"])
def test_compiled_step_equals_eager(method, monkeypatch):
    """compile=true compiles the eager step itself, whole (``fullgraph``: no graph break), for
    every method, the exact filter, the projected filter (model §3b) and a user's own revision, and gives the eager beliefs over a
    rollout with resets. Traced with the ``aot_eager`` backend (seconds, the same graph);
    :func:`test_compiled_step_with_inductor` runs the real backend once."""
    compile = torch.compile
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: compile(fn, backend="aot_eager", fullgraph=True, **kw))
    _compare(*_envs(method, 4), B=4, steps=12)


@pytest.mark.slow
def test_compiled_step_with_inductor():
    """The default backend (Inductor's generated code, tens of seconds to compile here) on the
    paper's method, to rounding."""
    _compare(*_envs("proposed", 4), B=4, steps=8)


@pytest.mark.cuda
@pytest.mark.parametrize("method", ["normal", "jeffrey", "proposed", "projected/proposed"])
def test_cuda_belief_step_matches_cpu(method):
    """The belief update built with ``device=cuda`` gives the CPU's beliefs on the same
    observations and actions, to rounding, step after step (the GPU runs the dense prediction
    and always adds Jeffrey's spread term, the CPU its exact skips)."""
    over = [f"filter={method.split('/')[0]}", f"method={method.split('/')[1]}"] if "/" in method \
        else [f"method={method}"]
    cpu = make_env(make_cfg(*over), 1).transform.update
    gpu = make_env(make_cfg(*over, "device=cuda"), 1).transform.update
    assert gpu.prior().device.type == "cuda"
    sizes = torch.tensor([cpu.filter.sizes()[a] for a in cpu.filter.attributes])
    g = torch.Generator().manual_seed(0)
    B = 512

    def draw():
        obs = (torch.rand(B, len(sizes), generator=g) * sizes).long()
        # the action, the observation and the context heading * 2 + holding
        return torch.randint(4, (B,), generator=g), obs, torch.randint(8, (B,), generator=g)

    obs0 = draw()[1]
    b_cpu, b_gpu = cpu.reset(obs0), gpu.reset(obs0.cuda())
    torch.testing.assert_close(b_gpu.cpu(), b_cpu, rtol=1e-5, atol=1e-6)
    for _ in range(20):
        a, obs, c = draw()
        # both from the CPU's last beliefs, so that rounding cannot add up over the steps
        b_gpu = gpu.step(b_cpu.cuda(), a.cuda(), obs.cuda(), c.cuda())
        b_cpu = cpu.step(b_cpu, a, obs, c)
        assert b_gpu.device.type == "cuda"
        torch.testing.assert_close(b_gpu.cpu(), b_cpu, rtol=1e-5, atol=1e-6)


@pytest.mark.cuda
def test_cuda_tabular_training_step_runs_on_the_gpu():
    """The tabular training step (policy, env step with resets, Q-update) with ``device=cuda``:
    the beliefs, the key table and the Q-values stay on the GPU and the beliefs stay
    distributions."""
    from dbelief.rl.builders import make_learner
    from dbelief.rl.rollout import Rollout

    cfg = make_cfg("device=cuda", "env.max_steps=6")
    env = make_env(cfg, 256)
    learner = make_learner(cfg, env, total_episodes=1000)
    rollout = Rollout(env, learner.policy)
    done = 0
    for _ in range(30):
        transition = rollout.step()
        learner.update(transition)
        done += int(transition["next", "done"].sum())
    assert done > 0 and learner.table_size > 0
    assert learner.q.device.type == "cuda"
    for k in ("belief_x", "belief_y", "belief_l"):
        b = rollout.td[k]
        assert b.device.type == "cuda"
        torch.testing.assert_close(b.sum(-1), torch.ones_like(b[..., 0]), rtol=0, atol=1e-5)
