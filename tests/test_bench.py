"""The benchmark's quick mode and its numpy baseline (no timing is asserted)."""

import json

from hydra import compose, initialize_config_dir

from dbelief.cli import bench

from conftest import CONF


def quick_cfg(tmp_path):
    return compose("bench", overrides=[
        "bench.quick=true", "bench.quick_sizes=[1,8]", "bench.quick_train_sizes=[8]", "bench.quick_projected_sizes=[8]",
        "bench.quick_dqn_sizes=[8]", "bench.dqn_overrides=['learner.learning_starts=16','learner.batch_size=8']",
        "bench.warmup=1", "bench.repeats=2", "bench.min_time_s=0.01", f"output_dir={tmp_path}",
    ])


def test_numpy_baseline_does_the_same_work(tmp_path):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        assert bench.check_numpy_matches(quick_cfg(tmp_path), steps=150) < 1e-6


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
    assert dqn and dqn[0]["updates_per_s"] > 0
    for r in recs:
        assert r["steps_per_s"] > 0 and r["peak_rss_mb"] > 0
        assert set(r) >= {"what", "filter", "method", "B", "steps_per_s", "peak_rss_mb"}
    table = bench.markdown(recs)
    assert table.count("\n") == len(recs) + 1
    json.dumps(recs)
