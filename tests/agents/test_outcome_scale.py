"""The campaign's outcome frame: invariant to the lab's units, the prior's before data."""

import jax.numpy as jnp
import numpy as np
import pytest

from agents import outcome_scale

REFERENCE = {"mean": [0.1, 0.4, 0.6], "std": [1.0, 0.5, 0.45]}


def test_the_frame_gives_the_agents_own_mean_and_spread_at_each_count():
    outcomes = np.array([3.0, 5.0, 4.5, 9.0])
    for n in (2, 3, 4):
        shift, scale = outcome_scale.campaign_frame(outcomes[:n], REFERENCE, 0.6, 0.7)
        z = (outcomes[:n] - shift) / scale
        at = min(n, 3) - 1
        assert z.mean() == pytest.approx(REFERENCE["mean"][at])
        assert z.std(ddof=1) == pytest.approx(REFERENCE["std"][at])


@pytest.mark.parametrize("n", [1, 2, 4])
def test_the_network_sees_the_same_outcomes_in_any_units(n):
    outcomes = np.array([3.0, 5.0, 4.5, 9.0])[:n]
    shift, scale = outcome_scale.campaign_frame(outcomes, REFERENCE, 0.6, 0.7)
    other_shift, other_scale = outcome_scale.campaign_frame(30 * outcomes - 7, REFERENCE, 0.6, 0.7)
    np.testing.assert_allclose(
        (30 * outcomes - 7 - other_shift) / other_scale, (outcomes - shift) / scale, rtol=1e-9
    )


def test_without_data_or_spread_the_priors_statistics_fill_in():
    assert outcome_scale.campaign_frame(np.zeros(0), REFERENCE, 0.6, 0.7) == (0.6, 0.7)
    shift, scale = outcome_scale.campaign_frame(np.array([2.0, 2.0]), REFERENCE, 0.6, 0.7)
    assert scale == 0.7 and (2.0 - shift) / scale == pytest.approx(REFERENCE["mean"][1])


def test_reference_statistics_are_running_means_and_spreads_over_campaigns():
    outcomes = np.array([[0.0, 2.0, 4.0], [2.0, 2.0, 2.0]])
    ref = outcome_scale.reference_statistics(outcomes)
    assert ref["mean"] == pytest.approx([1.0, 1.5, 2.0])
    assert ref["std"] == pytest.approx([1.0, np.sqrt(2) / 2, 1.0], abs=1e-5)


def test_replay_folds_the_step_over_the_first_count_observations_only():
    def step(state, action, outcome):
        return {"total": state["total"] + action.sum() * outcome, "t": state["t"] + 1}

    history = outcome_scale.with_observation(outcome_scale.empty_history(2), [1.0, 2.0], 3.0)
    history = outcome_scale.with_observation(history, [0.5, 0.5], -1.0)
    actions, outcomes, count = outcome_scale.padded_history(*history.values())
    assert actions.shape == (outcome_scale.SHORTEST_REPLAY, 2) and count == 2
    start = {"total": jnp.float32(0.0), "t": jnp.int32(0)}
    replay = outcome_scale.stepwise(step)
    end = replay(start, jnp.asarray(actions), jnp.asarray(outcomes), count)
    assert float(end["total"]) == pytest.approx(9.0 - 1.0) and int(end["t"]) == 2
