"""The exploration diagnostic: per-step regrets of proposals, of the belief's argmax and of
the best so far, and the share of proposals that exploit that argmax."""

import numpy as np

from benchmarks import exploration


def test_rows_hold_consistent_per_step_measures(tmp_path):
    (row,) = exploration.cell_rows("fourier", 1, tasks=3, seed=5, steps=4, agents=["gp-ucb"])
    assert row["agent"] == "gp-ucb" and row["steps"] == 4
    proposal, argmax, simple = (
        np.array([c["mean"] for c in row[m]]) for m in ("proposal", "belief_argmax", "simple")
    )
    assert proposal.shape == argmax.shape == simple.shape == (4,)
    assert (proposal >= 0).all() and (argmax >= 0).all()
    assert (np.diff(simple) <= 1e-12).all() and (simple <= proposal + 1e-12).all()
    assert simple[0] == proposal[0]  # one experiment: the best so far is the proposal
    assert all(0.0 <= share <= 1.0 for share in row["exploit_share"])
    coverage = np.array([c["mean"] for c in row["coverage"]])
    assert coverage.shape == (4,) and ((coverage >= 0) & (coverage <= 1)).all()
    assert np.isfinite([c["mean"] for c in row["belief_nll"]]).all()
    assert exploration.plot([row], tmp_path / "e.png").read_bytes()[:4] == b"\x89PNG"
    assert exploration.table([row]).row_count == 1


def test_calibration_scores_a_matching_predictive_above_an_overconfident_one():
    rng = np.random.default_rng(0)
    truth = rng.normal(size=(2, 50))  # [N, G]
    shape = (2, 3, 50)  # [N, T, G]
    calibrated = {"mean": np.zeros(shape), "std": np.ones(shape)}
    overconfident = {"mean": np.zeros(shape), "std": np.full(shape, 0.1)}
    good = exploration.calibration(calibrated, truth)
    bad = exploration.calibration(overconfident, truth)
    assert good["coverage"].shape == good["belief_nll"].shape == (2, 3)
    assert good["coverage"].mean() > 0.85 and bad["coverage"].mean() < 0.3
    assert (good["belief_nll"] < bad["belief_nll"]).all()


def test_grid_covers_the_unit_cube():
    one, two = exploration.query_grid(1), exploration.query_grid(2)
    assert one.shape == (256, 1) and one.min() == 0.0 and one.max() == 1.0
    assert two.shape == (1024, 2) and two.min() >= 0.0 and two.max() <= 1.0
