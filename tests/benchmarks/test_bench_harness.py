"""The benchmark harness on tiny real runs: JSON schema, regret bookkeeping, shared tasks."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from agents.baselines.random import RandomAgent
from benchmarks import harness
from benchmarks.plots import write_plots

TINY = {"dims": 1, "arms": 2, "steps": 5, "tasks": 4, "seed": 3}


def test_cli_writes_the_documented_schema(tmp_path):
    out, plots = tmp_path / "bench.json", tmp_path / "plots"
    args = "--agents random --prior fourier --dims 1 --steps 5 --tasks 4 --seed 3"
    result = CliRunner().invoke(
        harness.app, [*args.split(), "--json", str(out), "--plots", str(plots)]
    )
    assert result.exit_code == 0, result.output
    (row,) = json.loads(out.read_text())["results"]
    assert {"agent", "prior", "dims", "arms", "steps", "tasks"} <= row.keys()
    assert (row["agent"], row["prior"], row["dims"], row["steps"], row["tasks"]) == (
        "random",
        "fourier",
        1,
        5,
        4,
    )
    assert list(row["simple_regret"]) == ["1", "5"]  # steps 1, 5, 10, 20 and T, up to T = 5
    for summary in row["simple_regret"].values():
        assert summary.keys() == {"median", "lo", "hi"}
        assert 0.0 <= summary["lo"] <= summary["hi"]
    assert row["cumulative_regret"].keys() == {"mean", "lo", "hi"}
    assert row["cumulative_regret"]["mean"] > 0.0  # random search does not find the optimum
    assert row["seconds_per_proposal"]["median"] > 0.0
    assert "bayes_regret" not in row
    pngs = sorted(plots.glob("*.png"))
    assert len(pngs) == 2 and all(p.read_bytes()[:4] == b"\x89PNG" for p in pngs)


def test_regrets_are_non_negative_and_simple_regret_never_increases():
    report = harness.run_benchmark(["random"], "fourier", **{**TINY, "steps": 12})
    (row,) = report["results"]
    medians = [s["median"] for s in row["simple_regret_curve"]]
    assert min(medians) >= 0.0 and np.all(np.diff(medians) <= 0.0)
    assert np.min(row["per_task"]["cumulative_regret"]) >= 0.0
    assert row["simple_regret"]["12"]["median"] == medians[-1]


def test_every_agent_faces_the_same_tasks_and_keys():
    suite = harness.build_suite("fourier", **TINY)
    again = harness.build_suite("fourier", **TINY)
    other = harness.build_suite("fourier", **{**TINY, "seed": 4})
    assert np.array_equal(suite.optimum, again.optimum)
    assert not np.allclose(suite.optimum, other.optimum)
    first = harness.run_agent(RandomAgent(), suite, 5, seed=3)
    second = harness.run_agent(RandomAgent(), again, 5, seed=3)
    assert np.array_equal(first.values, second.values)
    # distinct campaigns get distinct seeds and keys: the tasks' first proposals differ
    assert len({harness.campaign_seed(3, i) for i in range(suite.size)}) == suite.size
    assert len(np.unique(first.values[:, 0])) == suite.size


def test_bandit_rows_carry_the_bayes_regret_of_the_exact_dp():
    report = harness.run_benchmark(["random"], "bandit", **{**TINY, "steps": 10, "tasks": 64})
    (row,) = report["results"]
    regret = row["bayes_regret"]
    assert regret["bayes_optimal_value"] == pytest.approx(16861 / 2800)  # k = 2, T = 10
    # uniform pulls earn 10 x E[p] = 5 in expectation under Beta(1, 1) arms
    assert abs(regret["mean"] - (16861 / 2800 - 5.0)) < 4.0 * regret["se"]
    assert row["arms"] == 2 and row["dims"] == 1


def test_synthetic_pool_reports_experiments_to_the_top_of_the_pool():
    report = harness.run_benchmark(["random"], "pool", **{**TINY, "dims": 2, "steps": 20})
    (row,) = report["results"]
    hits = row["experiments_to_quantile"]
    assert hits["top_fraction"] == harness.POOL_TOP_FRACTION
    assert 1.0 <= hits["lo"] <= hits["median"] <= hits["hi"] <= 21.0
    assert 0.0 <= hits["reached"] <= 1.0


def test_steps_to_top_counts_experiments_until_a_top_candidate():
    pool_values = np.array([np.arange(100.0), np.arange(100.0)])  # top 1% = the value 99
    values = np.array([[5.0, 99.0, 3.0], [1.0, 2.0, 3.0]])
    assert harness.steps_to_top(values, pool_values, 0.01).tolist() == [2, 4]


def test_csv_pool_is_one_fixed_task(tmp_path):
    rng = np.random.default_rng(0)
    table = np.column_stack([rng.uniform(10, 20, 40), rng.integers(0, 5, 40), rng.normal(size=40)])
    csv = tmp_path / "pool.csv"
    np.savetxt(csv, table, delimiter=",", header="temperature,ratio,yield", comments="")
    report = harness.run_benchmark(["random"], "pool", **TINY, pool_csv=csv)
    assert report["task_optima"] == pytest.approx([table[:, 2].max()] * TINY["tasks"], rel=1e-6)
    (row,) = report["results"]
    assert row["dims"] == 2 and row["cumulative_regret"]["mean"] > 0.0


def test_unsupported_settings_fail_with_a_clear_message():
    with pytest.raises(ValueError, match="episodic"):
        harness.run_benchmark(["random"], "gridworld", **TINY)
    with pytest.raises(ValueError, match="unknown agent 'nope'"):
        harness.run_benchmark(["nope"], "fourier", **TINY)
    result = CliRunner().invoke(harness.app, ["--prior", "moon"])
    assert result.exit_code != 0


def test_campaign_length_and_reward_reach_agents_that_declare_them():
    belief, takes = harness.configure_belief(
        {"x": np.zeros(1), "horizon": np.array(20)}, 7, "cumulative"
    )
    assert int(belief["horizon"]) == 7 and not takes
    belief, takes = harness.configure_belief({"reward": np.array("best_found")}, 7, "cumulative")
    assert str(belief["reward"]) == "cumulative" and takes


def test_plots_from_rows(tmp_path):
    report = harness.run_benchmark(["random"], "bandit", **{**TINY, "tasks": 3})
    paths = write_plots(report["results"], tmp_path)
    assert [p.name for p in paths] == ["simple_regret_bandit_k2_t5.png", "latency_bandit_k2_t5.png"]
