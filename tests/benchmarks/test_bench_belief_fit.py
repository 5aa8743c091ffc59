"""The belief-fit diagnostic: every agent's predictive scored on the same uniform designs."""

import numpy as np

from benchmarks import belief_fit


def test_every_agent_sees_the_same_designs_and_a_gp_learns_from_them(tmp_path):
    rows = belief_fit.cell_rows("gp", 1, tasks=3, seed=5, steps=6, agents=["random", "gp-ucb"])
    assert [r["agent"] for r in rows] == ["random", "gp-ucb"]
    for row in rows:
        assert all(len(row[m]) == 6 for m in belief_fit.MEASURES)
        assert all(0.0 <= c["mean"] <= 1.0 for c in row["coverage"])
    gp_rmse = [c["mean"] for c in rows[1]["rmse"]]
    assert gp_rmse[-1] < 0.5 * gp_rmse[0]  # six points of a 1-D GP pin most of it down
    assert belief_fit.plot(rows, tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"
    assert belief_fit.table(rows).row_count == 2


def test_designs_are_uniform_in_the_frame_and_outcomes_deterministic():
    suite = belief_fit.build_suite("fourier", dims=2, arms=2, steps=4, tasks=5, seed=1)
    designs, outcomes = belief_fit.random_designs(suite, 4, seed=1)
    again = belief_fit.random_designs(suite, 4, seed=1)
    assert designs.shape == (5, 4, 2) and outcomes.shape == (5, 4)
    assert ((designs >= 0) & (designs <= 1)).all()
    np.testing.assert_array_equal(outcomes, again[1])
