"""The trained-agent evaluation's bookkeeping: learning-curve parsing and plots, which agents
get a cumulative row, the target checks and the written report."""

import json

import pytest

from benchmarks import agents, harness
from benchmarks.plots import held_out_points, plot_learning_curve


def test_held_out_points_parse_string_entries_and_drop_training_only_ones(tmp_path):
    entries = [
        {"loss": 1.0, "env_steps": 10, "wall_s": 1.5},  # training losses only
        "{'env_steps': 20, 'wall_s': 3.0, 'simple_regret@10': 0.5, 'gp/D=1': {'x': 1}}",
        {"env_steps": 30, "wall_s": 4.0, "held_out_cumulative_regret": 12.0},
        {"env_steps": 40, "wall_s": 5.0, "held_out_cumulative_regret": None},
    ]
    points = held_out_points(entries)
    assert points == [
        {"env_steps": 20.0, "wall_s": 3.0, "simple_regret@10": 0.5},
        {"env_steps": 30.0, "wall_s": 4.0, "held_out_cumulative_regret": 12.0},
    ]
    path = plot_learning_curve("rl2", points, tmp_path / "curve.png")
    assert path.read_bytes()[:4] == b"\x89PNG"


def test_string_entries_are_literals_never_code():
    with pytest.raises(ValueError):
        held_out_points(["__import__('os').getcwd()"])


def test_reward_setting_is_detected_from_the_belief():
    assert agents.takes_reward_setting("varibased", 2)
    assert not agents.takes_reward_setting("random", 2)


def _row(agent, simple_at_10, cumulative):
    return {
        "agent": agent,
        "prior": "gp",
        "dims": 2,
        "arms": None,
        "steps": 20,
        "simple_regret": {"10": {"median": simple_at_10}},
        "cumulative_regret": {"mean": cumulative},
    }


def test_targets_compare_against_the_better_gp_and_gp_ei():
    rows = [
        _row("varibased", 0.30, 9.0),
        _row("rl2", 0.10, 5.0),  # not a target row: must not stand in for varibased
        _row("gp-ei", 0.25, 10.0),
        _row("gp-ucb", 0.40, 8.0),
        _row("varibased[cumulative]", 0.35, 6.5),
    ]
    cumulative, simple = agents.targets(rows)
    assert (cumulative["value"], cumulative["reference"]) == (6.5, 8.0)
    assert not cumulative["met"]  # 6.5 > 0.8 x 8.0
    assert (simple["value"], simple["reference"]) == (0.30, 0.25)
    assert not simple["met"]
    rows[-1] = _row("varibased[cumulative]", 0.35, 6.0)
    assert agents.targets(rows)[0]["met"]


def test_report_is_written_rounded_with_one_regret_plot_per_cell(tmp_path):
    cells = [
        harness.run_benchmark(["random"], prior, dims=1, steps=5, tasks=4, seed=3)["results"]
        for prior in ("fourier", "gp")
    ]
    rows = [row for cell in cells for row in cell]
    out = tmp_path / "agents.json"
    agents.write_report({"results": rows, "targets": []}, out, tmp_path / "plots")
    written = json.loads(out.read_text())["results"]
    exact = rows[0]["per_task"]["cumulative_regret"]
    assert written[0]["per_task"]["cumulative_regret"] == [float(f"{x:.4g}") for x in exact]
    pngs = sorted(p.name for p in (tmp_path / "plots").glob("*.png"))
    assert pngs == ["simple_regret_fourier_d1_t5.png", "simple_regret_gp_d1_t5.png"]
