"""One checkpoint at several planner budgets (``benchmarks/planning_budget.py``)."""

import json

import jax
import numpy as np
import pytest

from agents.networks.model import NetworkConfig, init_params
from agents.trained.varibased import VariBAsEDBanditAgent
from agents.training.train import preset
from benchmarks import planning_budget
from benchmarks.checkpoints import held_out
from benchmarks.planning_budget import Budget, parse_budgets
from tests.benchmarks.tiny_checkpoints import TINY_NET, write_checkpoint


def test_budgets_parse_in_order_and_bad_ones_are_refused():
    assert parse_budgets("8x1, 32x4") == [Budget(8, 1), Budget(32, 4)]
    assert Budget(32, 4).name == "32x4"
    for bad in ("8-2", "8x", "x2", "0x2", "8x0", "ax2"):
        with pytest.raises(ValueError, match="budget"):
            parse_budgets(bad)


@pytest.fixture
def checkpoint(tmp_path):
    """An untrained ``varibased-bandit`` checkpoint whose card's default budget is 4x1."""
    family, _, _ = preset("varibased-bandit", 4, 1)
    net = NetworkConfig(family.action_kind, family.action_dim, family.state_dim, **TINY_NET)
    path = tmp_path / "agent.msgpack"
    write_checkpoint(path, net, init_params(net, jax.random.key(0)))
    return path


def test_every_budget_is_paired_against_the_default_and_drawn(checkpoint, tmp_path, capsys):
    out, plot = tmp_path / "budgets.json", tmp_path / "budgets.png"
    argv = [str(checkpoint), "--budgets", "2x1,4x1,2x1", "--tasks", "2"]
    planning_budget.main([*argv, "--json", str(out), "--plot", str(plot)])
    report = json.loads(out.read_text())
    assert (report["agent"], report["default"], report["tasks"]) == ("varibased-bandit", "4x1", 2)
    assert report["uniform_share"] == VariBAsEDBanditAgent.uniform_share  # the hosted agent's
    rows = report["budgets"]
    assert [row["budget"] for row in rows] == ["4x1", "2x1"]  # the default first, once
    default = rows[0]
    assert default["relative_cost"] == 1.0
    assert default["mean_over_cells"]["verdict"] == "tie"
    assert default["mean_over_cells"]["cumulative_regret"]["difference"]["mean"] == 0
    for row in rows:
        assert [cell["arms"] for cell in row["cells"]] == [2, 3, 4, 5]
        assert row["decision_seconds"] > 0 and row["roots"] == planning_budget.ROOTS
        before = row["mean_over_cells"]["cumulative_regret"]["before"]
        assert before == default["mean_over_cells"]["cumulative_regret"]["after"]
    assert plot.stat().st_size > 0
    assert "planner budgets against the default 4x1" in capsys.readouterr().out


def test_the_uniform_share_is_played_recorded_and_checked(checkpoint, tmp_path):
    def regrets(share):
        cells = held_out(checkpoint, "varibased-bandit", 4, 1, 4, 11, share)
        return np.stack([cell.cumulative_regret for cell in cells])

    assert not np.array_equal(regrets(0.0), regrets(0.9))
    out = tmp_path / "budgets.json"
    argv = [str(checkpoint), "--budgets", "4x1", "--tasks", "2"]  # the default's row alone
    planning_budget.main([*argv, "--uniform-share", "0.5", "--json", str(out)])
    assert json.loads(out.read_text())["uniform_share"] == 0.5
    with pytest.raises(SystemExit):
        planning_budget.main([*argv, "--uniform-share", "1"])
