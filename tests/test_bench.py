"""The benchmark's quick mode and its numpy baseline (no timing is asserted)."""

import json

import torch
import pytest
from hydra import compose, initialize_config_dir

from dbelief.cli import bench

from conftest import CONF, TINY


def quick_cfg(tmp_path):
    return compose("bench", overrides=[
        "bench.quick=true", "bench.quick_sizes=[1,8]", "bench.quick_train_sizes=[8]", "bench.quick_projected_sizes=[8]",
        "bench.quick_dqn_sizes=[8]", "bench.dqn_overrides=['learner.learning_starts=16','learner.batch_size=8']",
        "bench.warmup=1", "bench.repeats=2", "bench.min_time_s=0.01", "bench.dqn_update_envs=8",
        f"output_dir={tmp_path}",
    ])


def test_numpy_baseline_does_the_same_work(tmp_path):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        assert bench.check_numpy_matches(quick_cfg(tmp_path), steps=150) < 1e-6


@pytest.mark.slow
def test_quick_bench_records(tmp_path):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = quick_cfg(tmp_path)
        result = bench.run(cfg)
    recs = result["records"]
    whats = {(r["what"], r["method"], r["B"]) for r in recs}
    assert ("numpy_loop", "proposed", 1) in whats
    for m in ("normal", "proposed"):
        for B in (1, 8):
            assert ("make_env", m, B) in whats and ("bare", m, B) in whats
    assert ("tabular_train", "proposed", 8) in whats
    projected = {(r["what"], r["method"], r["B"]) for r in recs if r["filter"] == "projected"}
    assert projected == {(w, m, 8) for w in ("make_env", "bare") for m in ("normal", "proposed")}
    dqn = [r for r in recs if r["what"] == "dqn_train"]
    # one row at B = 8: timed beside the plain update, not a second time on its own
    assert [r["B"] for r in dqn] == [8] and dqn[0]["updates_per_s"] > 0
    (update,) = [r for r in recs if r["what"] == "dqn_update"]
    assert [r["what"] for r in recs].count("dqn_plain") == 1
    shares = [update[f"share_{k}"] for k in ("sample", "loss", "backward_step", "target")]
    assert min(shares) >= 0 and abs(sum(shares) - 1) < 0.01
    assert bench.dqn_markdown(recs).count("\n") == 2
    for r in recs:
        assert r["steps_per_s"] > 0 and r["peak_rss_mb"] > 0
        assert set(r) >= {"what", "filter", "method", "B", "steps_per_s", "peak_rss_mb"}
    table = bench.markdown(recs)
    assert table.count("\n") == len(recs) + 1
    json.dumps(recs)


@pytest.mark.parametrize("log_input", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_plain_dqn_reference_computes_the_learners_td_loss(tmp_path, log_input):
    """The bench's plain update reads the learner's own input (with its log features too)."""
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = quick_cfg(tmp_path)
        cfg.bench.dqn_overrides = [*cfg.bench.dqn_overrides, f"learner.log_input={log_input}"]
        learner = bench._dqn_learner(cfg, "cpu")
    assert learner.net.log_input is log_input
    target = list(learner.loss.target_value_network_params.values(True, True))
    with torch.no_grad():
        target[0].mul_(0.5)  # a target that differs from the online network
    plain = bench.PlainDoubleDQN(learner)
    plain.net.load_state_dict(learner.net.mlp.state_dict())  # the same layers, indices 0, 2, 4
    plain.target_net.load_state_dict(dict(zip(plain.target_net.state_dict(), target)))
    batch = learner._sample()
    rows = [batch.get(k) for k in learner.stored_keys]
    torch.testing.assert_close(plain.loss(rows), learner.loss_of(batch))


@pytest.mark.slow
def test_train_job_row_runs_the_training_command(tmp_path):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("bench", overrides=[f"bench.job_overrides={TINY!r}".replace("'", '"')])
    job = bench.bench_train_job(cfg)
    assert job["env_steps"] > 0 and job["wall_s"] > 0 and job["steps_per_s"] > 0
    assert job["command"].startswith("python -m dbelief.train train.progress=false")


@pytest.mark.slow
def test_compile_rows_time_compiled_beside_eager(tmp_path, monkeypatch):
    """``make_env_compiled`` rows carry the eager figure they were interleaved with and the
    ratio of the two (traced with the ``aot_eager`` backend here: seconds, the same graph)."""
    compile = torch.compile
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: compile(fn, backend="aot_eager", **kw))
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = quick_cfg(tmp_path)
        cfg.bench.compile_sizes = [8]
        records = []
        bench.add_compile_rows(cfg, "cpu", lambda what, method, B, rate, **extra: records.append(
            {"what": what, "method": method, "B": B, "steps_per_s": rate, **extra}), quick=False)
    assert [(r["method"], r["B"]) for r in records] == [(m, 8) for m in cfg.bench.methods]
    for r in records:
        assert r["steps_per_s"] > 0 and r["eager_steps_per_s"] > 0
        # vs_eager is the ratio rounded to 2 decimals; eager_steps_per_s is rounded to 0.1
        assert abs(r["vs_eager"] - r["steps_per_s"] / r["eager_steps_per_s"]) <= 0.006
    assert bench.compile_markdown(records).count("\n") == len(records) + 1


@pytest.mark.slow
def test_fast_path_pairs_compute_what_their_general_paths_compute(tmp_path):
    """Each ``fast_path`` row times a fast path beside the general path it stands in for; on
    the row's inputs the two give the same values (the env pair: the same rollout), and the
    quick bench writes one row per pair with its speed-up."""
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        pairs = bench.fast_path_pairs(16, torch.device("cpu"))
        assert set(pairs) == {"bayes_update", "predict", "normalize r=1", "jeffrey fixed",
                              "grid projected", "BeliefEnv"}
        for name, (fast, general) in pairs.items():
            got, ref = fast(), general()
            if name == "BeliefEnv":
                got, ref = got["next", "belief_x"], ref["next", "belief_x"]
            torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-6, msg=lambda m: f"{name}: {m}")
        records = []
        bench.add_fast_path_rows(quick_cfg(tmp_path), "cpu", lambda what, method, B, rate, **extra: records.append(
            {"what": what, "method": method, "B": B, "steps_per_s": rate, **extra}), quick=True)
    assert [r["method"] for r in records] == list(pairs) and {r["B"] for r in records} == {64}
    for r in records:
        assert abs(r["speedup"] - r["steps_per_s"] / r["general_steps_per_s"]) <= 0.006
    assert bench.fast_path_markdown(records).count("\n") == len(records) + 1


def test_generated_map_rows_step_the_generated_env(tmp_path, monkeypatch):
    """A ``make_env_generated`` row times the env that ``env=generated`` builds at that size."""
    built = []
    make = bench.make_env
    monkeypatch.setattr(bench, "make_env", lambda cfg, B: built.append(make(cfg, B)) or built[-1])
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        rate = bench.bench_generated(quick_cfg(tmp_path), 13, 2, 8, "cpu")
    assert rate > 0
    (env,) = built
    assert env.base_env.map.shape == (13, 13) and env.base_env.map.sizes[2] == 4
    assert env.batch_size == torch.Size([8])


@pytest.mark.parametrize("filter, method", [("factored", "proposed"), ("exact", "normal")])
def test_rocksample_rows_step_the_rocksample_env(tmp_path, monkeypatch, filter, method):
    """A ``make_env_rocksample`` row times the env of ``env=rocksample`` on that instance, with the
    random policy over its 5 + k actions; the exact filter from the model's start distribution."""
    built = []
    make = bench.make_env
    monkeypatch.setattr(bench, "make_env", lambda cfg, B: built.append(make(cfg, B)) or built[-1])
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        rate = bench.bench_rocksample(quick_cfg(tmp_path), "7_8", 8, "cpu", method=method, filter=filter)
    assert rate > 0
    (env,) = built
    assert env.base_env.rules.name == "7_8" and env.action_spec.space.n == 13
    assert ("belief_cell" in env.reset().keys()) == (filter == "exact")
