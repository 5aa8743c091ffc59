"""Belief snapshots: every array comes back with its dtype, shape and bytes, snapshots in
the earlier npz format still load, and what cannot be stored without pickle is refused."""

import io

import numpy as np
import pytest

from agents.base import dumps_belief, loads_belief


def _belief() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {
        "t": np.array(3, np.int32),  # 0-d
        "best": np.float32(0.25),
        "nll": np.zeros((0,), np.float32),  # empty
        "carry_0": (rng.normal(size=(2, 3)) + 1j * rng.normal(size=(2, 3))).astype(np.complex64),
        "x": rng.uniform(size=(4, 2)),
        "y": np.array([1.0, np.nan, -np.inf]),
        "seed": np.array(2**40, np.int64),
        "big_endian": np.arange(3, dtype=">i4"),
        "reward": np.array("best_found"),
        "transposed": np.arange(6.0).reshape(2, 3).T,  # not C-contiguous
    }


def _assert_same(got: dict, want: dict) -> None:
    assert list(got) == list(want)
    for name, value in want.items():
        value = np.asarray(value)
        assert got[name].dtype == value.dtype, name
        assert got[name].shape == value.shape, name
        assert got[name].tobytes() == value.tobytes(), name


def test_round_trip_keeps_every_array():
    belief = _belief()
    back = loads_belief(dumps_belief(belief))
    _assert_same(back, belief)
    back["x"][0, 0] = 7.0  # writable, as the service's agents expect
    assert dumps_belief(back) != dumps_belief(belief)


def test_snapshots_written_as_npz_still_load():
    belief = _belief()
    buffer = io.BytesIO()
    np.savez(buffer, **belief)  # the format of snapshots written before
    _assert_same(loads_belief(buffer.getvalue()), belief)


def test_objects_and_foreign_blobs_are_refused():
    with pytest.raises(ValueError, match="Python objects"):
        dumps_belief({"bad": np.array([{"a": 1}], dtype=object)})
    with pytest.raises(ValueError, match="not a serialised belief"):
        loads_belief(b"garbage")
