"""dbelief.cli.belief_eval: every method on one held-out recording, its outputs, and
that a bad params file fails before anything is written."""

import json

import pytest

from dbelief.cli.belief_eval import belief_eval
from dbelief.rl.params import ParamsError

from conftest import make_cfg

TINY = ["fit.num_envs=8", "fit.steps=20", "fit.window=10", "fit.max_epochs=2", "fit.progress=false",
        "belief_eval.num_envs=10", "belief_eval.steps=30"]


@pytest.mark.slow
def test_every_filter_and_method_on_the_same_recording(tmp_path):
    summary = belief_eval(make_cfg(*TINY, config="belief_eval"), out=tmp_path)
    revisions = ["normal", "bias_init", "bias_combine", "jeffrey", "proposed", "learned"]
    methods = [f"{f}/{m}" for f in ("factored", "projected") for m in revisions] + ["exact/normal"]
    methods.append("projected/observation_fit")   # K fitted from observations alone
    assert list(summary) == methods
    saved = json.loads((tmp_path / "belief_eval.json").read_text())
    assert saved == summary
    for r in saved.values():
        assert set(r) == {"nll", "brier", "accuracy", "ece"}
        assert 0 <= r["accuracy"] <= 1 and 0 <= r["ece"] <= 1 and r["nll"] > 0
    table = (tmp_path / "belief_eval.md").read_text()
    assert all(f"| {m} |" in table for m in methods)
    assert (tmp_path / "reliability.png").stat().st_size > 1000
    # learned was fitted first, for each filter: the factored filter's revision and knowledge,
    # the projected filter's K; and K once more from observations alone
    assert (tmp_path / "fit" / "factored" / "params.pt").is_file()
    assert (tmp_path / "fit" / "projected" / "knowledge.pt").is_file()
    assert json.loads((tmp_path / "fit" / "projected_observation" / "fit.json").read_text())["loss"] == "observation"
    details = json.loads((tmp_path / "belief_eval_details.json").read_text())
    assert sum(b["count"] for b in details["results"]["exact/normal"]["reliability"]) == 3 * 10 * 30
    for f in ("exact", "projected"):   # (on 300 steps the two are within noise of each other)
        assert saved[f"{f}/normal"]["nll"] < saved["factored/normal"]["nll"] - 0.3


def test_bad_params_fail_before_writing(tmp_path):
    (tmp_path / "junk.pt").write_text("junk")
    out = tmp_path / "run"
    with pytest.raises(ParamsError, match="not a readable params file"):
        belief_eval(make_cfg(*TINY, f"belief_eval.params={tmp_path / 'junk.pt'}", config="belief_eval"), out=out)
    assert not out.exists()
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        belief_eval(make_cfg(*TINY, "belief_eval.methods=[normal,nope]", config="belief_eval"), out=out)
    with pytest.raises(ValueError, match="unknown filter 'joint'"):
        belief_eval(make_cfg(*TINY, "belief_eval.filters=[factored,joint]", config="belief_eval"), out=out)


@pytest.mark.slow
def test_revision_override_sets_beta_and_r(tmp_path):
    """belief_eval.revision.beta/r replace the revision's values: with beta = 1e-6 and r = 1
    (Eq. 7: (1 - beta) b + beta b*, renormalized) bias_combine is the plain filter to within
    1e-5 nats; at the default beta = 0.5 it is not."""
    common = [*TINY, "belief_eval.filters=[factored]", "belief_eval.methods=[normal,bias_combine]",
              "belief_eval.observation_fit=false"]
    weak = belief_eval(make_cfg(*common, "belief_eval.revision.beta=1e-6", "belief_eval.revision.r=1.0",
                                config="belief_eval"), out=tmp_path / "weak")
    assert weak["factored/bias_combine"]["nll"] == pytest.approx(weak["factored/normal"]["nll"], abs=1e-5)
    strong = belief_eval(make_cfg(*common, config="belief_eval"), out=tmp_path / "strong")
    assert strong["factored/normal"] == weak["factored/normal"]
    assert strong["factored/bias_combine"]["nll"] > strong["factored/normal"]["nll"] + 0.1
    with pytest.raises(ValueError, match="beta"):
        belief_eval(make_cfg(*common, "belief_eval.revision.beta=1.5", config="belief_eval"), out=tmp_path / "bad")
    assert not (tmp_path / "bad").exists()
