"""The paired held-out comparison of two checkpoints (``benchmarks/checkpoints.py``)."""

import json

import jax
import numpy as np
import pytest

from agents.networks.model import NetworkConfig, init_params
from agents.training.tasks import bandit_family
from agents.training.train import evaluate, held_out_cells, preset
from agents.training.varibased import VariBAsED, VariBAsEDConfig
from benchmarks import checkpoints
from tests.benchmarks.tiny_checkpoints import TINY_NET, write_checkpoint

TASKS = 6


@pytest.fixture(scope="module")
def tiny():
    family = bandit_family(arms=(2, 3), horizon=10)
    net = NetworkConfig(family.action_kind, family.action_dim, family.state_dim, **TINY_NET)
    alg = VariBAsED(net, family, VariBAsEDConfig(particles=4, depth=1))
    params = [init_params(net, jax.random.key(seed)) for seed in (0, 1)]
    return alg, params


def test_a_checkpoint_against_itself_ties_and_another_is_judged_task_by_task(tiny):
    alg, (first, second) = tiny
    cells = held_out_cells(alg, first, TASKS)
    assert [(c.group.size, c.mode) for c in cells] == [(2, "cumulative"), (3, "cumulative")]
    assert all(c.cumulative_regret.shape == (TASKS,) for c in cells)
    same = checkpoints.compare_cells("tiny", 10, cells, held_out_cells(alg, first, TASKS))
    for entry in [*same["cells"], same["mean_over_cells"]]:
        assert entry["verdict"] == "tie"
        assert entry["cumulative_regret"]["difference"]["mean"] == 0
    other = held_out_cells(alg, second, TASKS)
    report = checkpoints.compare_cells("tiny", 10, cells, other)
    assert [(e["agent"], e["arms"], e["dims"]) for e in report["cells"]] == [
        ("tiny[cumulative]", 2, None), ("tiny[cumulative]", 3, None)]  # fmt: skip
    means = evaluate(alg, second, TASKS)  # the training's own evaluation, on the same tasks
    for entry, cell in zip(report["cells"], other, strict=True):
        after = entry["cumulative_regret"]["after"]
        assert after == pytest.approx(means[cell.name]["cumulative_regret"], abs=1e-5)
        paired = cell.cumulative_regret - cells[other.index(cell)].cumulative_regret
        assert entry["cumulative_regret"]["difference"]["mean"] == pytest.approx(paired.mean())
    overall = report["mean_over_cells"]["cumulative_regret"]
    assert overall["after"] == pytest.approx(np.mean([c.cumulative_regret for c in other]))
    assert overall["difference"]["mean"] != 0


def test_the_cli_compares_checkpoints_of_one_agent_and_writes_json(tmp_path):
    family, _, _ = preset("varibased-bandit", 4, 1)  # k = 2..5 arms, horizon 50, cumulative
    net = NetworkConfig(family.action_kind, family.action_dim, family.state_dim, **TINY_NET)
    first, second = (init_params(net, jax.random.key(seed)) for seed in (0, 1))
    before, after, stranger = (tmp_path / name / "agent.msgpack" for name in "abc")
    for path in (before, after, stranger):
        path.parent.mkdir()
    write_checkpoint(before, net, first)
    write_checkpoint(after, net, second)
    write_checkpoint(stranger, net, second, agent="varibased")
    with pytest.raises(SystemExit, match="of varibased-bandit and varibased"):
        checkpoints.main([str(before), str(stranger)])
    (tmp_path / "d").mkdir()
    with pytest.raises(SystemExit, match="no model card"):
        checkpoints.main([str(before), str(tmp_path / "d" / "agent.msgpack")])
    out = tmp_path / "compare.json"
    checkpoints.main([str(before), str(after), "--tasks", "2", "--json", str(out)])
    report = json.loads(out.read_text())
    assert [e["arms"] for e in report["cells"]] == [2, 3, 4, 5]
    assert (report["tasks"], report["particles"], report["depth"]) == (2, 4, 1)
    assert report["mean_over_cells"]["verdict"] in ("better", "worse", "tie")
