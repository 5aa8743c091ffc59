"""The paired comparison of two agents-benchmark reports (``benchmarks/compare.py``)."""

import json

import numpy as np
import pytest

from benchmarks import compare

TASKS = 40


def _row(agent, regrets, seed=7, dims=1, arms=None):
    regrets = np.asarray(regrets, float)
    return {
        "agent": agent, "prior": "fourier", "dims": dims, "arms": arms, "steps": 20,
        "seed": seed, "tasks": regrets.size,
        "per_task": {"cumulative_regret": regrets.tolist(),
                     "final_simple_regret": (regrets / 10).tolist()},
    }  # fmt: skip


def test_paired_differences_judge_a_change_the_spread_between_tasks_would_hide():
    rng = np.random.default_rng(0)
    base = rng.exponential(10.0, TASKS)  # tasks differ far more than the change
    shift = rng.normal(-0.5, 0.1, TASKS)
    before = {"results": [_row("varibased", base), _row("gp-ucb", base, dims=2),
                          _row("varibased", base, arms=3)]}  # fmt: skip
    after = {"results": [_row("varibased", base + shift), _row("gp-ucb", base, dims=2),
                         _row("varibased", base, dims=4),
                         _row("varibased", base, arms=2)]}  # fmt: skip
    entries = compare.compare(before, after)  # the same dims but other arms is another cell
    assert [(e["agent"], e["dims"]) for e in entries] == [("varibased", 1), ("gp-ucb", 2)]
    better, same = entries
    assert better["verdict"] == "better"
    difference = better["cumulative_regret"]["difference"]
    assert difference["mean"] == pytest.approx(shift.mean())
    assert difference["lo"] < shift.mean() < difference["hi"] < 0
    assert same["verdict"] == "tie" and same["final_simple_regret"]["difference"]["mean"] == 0
    assert [e["agent"] for e in compare.compare(before, after, ("gp",))] == ["gp-ucb"]
    worse = compare.compare(after, before, ("varibased",))
    assert worse[0]["verdict"] == "worse"


def test_rows_of_other_tasks_are_refused_and_the_cli_writes_json(tmp_path):
    before = {"results": [_row("varibased", np.arange(TASKS), seed=1)]}
    after = {"results": [_row("varibased", np.arange(TASKS), seed=2)]}
    with pytest.raises(ValueError, match="not the same"):
        compare.compare(before, after)
    paths = []
    for name, report in (("before", before), ("after", before)):
        paths.append(tmp_path / f"{name}.json")
        paths[-1].write_text(json.dumps(report))
    out = tmp_path / "compare.json"
    compare.main([*map(str, paths), "--json", str(out)])
    assert json.loads(out.read_text())[0]["verdict"] == "tie"
