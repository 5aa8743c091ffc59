"""Design-space frame: validation names the field; transforms round-trip and stay in bounds."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agents.space import DesignSpace, DesignSpaceError, Objective

SPACE = DesignSpace.build(
    [
        {"name": "temp", "type": "continuous", "low": 20.0, "high": 90.0},
        {"name": "conc", "type": "continuous", "low": 1e-3, "high": 1.0, "log_scale": True},
        {"name": "stirs", "type": "integer", "low": 1, "high": 9},
        {"name": "cat", "type": "categorical", "choices": ["Pd", "Pt", "Ni"]},
    ]
)

values = st.fixed_dictionaries(
    {
        "temp": st.floats(20.0, 90.0),
        "conc": st.floats(1e-3, 1.0),
        "stirs": st.integers(1, 9),
        "cat": st.sampled_from(["Pd", "Pt", "Ni"]),
    }
)


@given(values)
def test_encode_decode_round_trip(params):
    u = SPACE.encode(params)
    assert u.shape == (SPACE.frame_dim,) == (6,)
    assert np.all((u >= 0) & (u <= 1))
    back = SPACE.decode(u)
    assert back["cat"] == params["cat"] and back["stirs"] == params["stirs"]
    assert math.isclose(back["temp"], params["temp"], rel_tol=1e-9, abs_tol=1e-9)
    assert math.isclose(back["conc"], params["conc"], rel_tol=1e-9)


@given(st.lists(st.floats(-0.5, 1.5), min_size=6, max_size=6))
def test_project_gives_valid_points_that_are_fixed(coords):
    u = SPACE.project(np.array(coords))
    assert np.all((u >= 0) & (u <= 1))
    decoded = SPACE.decode(u)
    np.testing.assert_allclose(SPACE.encode(decoded), u, atol=1e-9)
    np.testing.assert_allclose(SPACE.project(u), u, atol=1e-12)


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"temp": float("nan"), "conc": 0.1, "stirs": 2, "cat": "Pd"}, "parameters.temp"),
        ({"temp": 95.0, "conc": 0.1, "stirs": 2, "cat": "Pd"}, "parameters.temp"),
        ({"temp": 30.0, "conc": 0.1, "stirs": 2.5, "cat": "Pd"}, "parameters.stirs"),
        ({"temp": 30.0, "conc": 0.1, "stirs": 2, "cat": "Fe"}, "parameters.cat"),
        ({"temp": 30.0, "conc": 0.1, "stirs": 2, "cat": "Pd", "x": 1}, "parameters"),
        ({"temp": 30.0, "conc": 0.1, "cat": "Pd"}, "parameters"),
    ],
)
def test_bad_values_name_the_field(params, field):
    with pytest.raises(DesignSpaceError) as err:
        SPACE.encode(params)
    assert err.value.field == field


@pytest.mark.parametrize(
    ("parameters", "field"),
    [
        ([{"name": "a", "type": "continuous", "low": 1.0, "high": 1.0}], "parameters[0].high"),
        ([{"name": "a", "type": "continuous", "low": -1, "high": 1, "log_scale": True}],
         "parameters[0].low"),
        ([{"name": "a", "type": "categorical", "choices": ["x"]}], "parameters[0].choices"),
        ([{"name": "a", "type": "weird"}], "parameters[0].type"),
        ([{"name": "a", "low": 0, "high": 1}, {"name": "a", "low": 0, "high": 1}], "parameters"),
        ([], "parameters"),
    ],
)
def test_bad_spaces_name_the_field(parameters, field):
    with pytest.raises(DesignSpaceError) as err:
        DesignSpace.build(parameters)
    assert err.value.field == f"design_space.{field}"


def test_pool_is_encoded_and_validated():
    space = DesignSpace.build(
        [{"name": "x", "low": 0, "high": 10}], candidates=[{"x": 0.0}, {"x": 5.0}, {"x": 10.0}]
    )
    np.testing.assert_allclose(space.pool[:, 0], [0.0, 0.5, 1.0])
    with pytest.raises(DesignSpaceError) as err:
        DesignSpace.build([{"name": "x", "low": 0, "high": 10}], candidates=[{"x": 11.0}])
    assert err.value.field == "design_space.candidates[0].x"


def test_objective_frame_maximises():
    assert Objective("yield", "minimize").to_frame(3.0) == -3.0
    assert Objective("yield", "maximize").to_frame(3.0) == 3.0
