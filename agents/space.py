"""Design spaces and the one place that maps them to and from the agent frame.

The agent frame is the unit cube: a continuous or integer parameter is one coordinate in
[0, 1] (log-scaled first when asked), a categorical parameter with c choices is a one-hot
block of c coordinates. Outcomes enter the frame sign-flipped so every agent maximises.
The service validates requests with these classes and every agent reads the frame only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

ParameterType = Literal["continuous", "integer", "categorical"]
Goal = Literal["maximize", "minimize"]


class DesignSpaceError(ValueError):
    """Bad design space or bad parameter values; ``field`` names the offending field."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


@dataclass(frozen=True)
class Parameter:
    name: str
    type: ParameterType
    low: float | None = None
    high: float | None = None
    log_scale: bool = False
    choices: tuple[Any, ...] | None = None

    @property
    def width(self) -> int:
        """Number of frame coordinates this parameter occupies."""
        return len(self.choices) if self.type == "categorical" else 1

    def check(self, where: str) -> None:
        if not self.name:
            raise DesignSpaceError(f"{where}.name", "must be a non-empty string")
        if self.type == "categorical":
            if not self.choices or len(self.choices) < 2:
                raise DesignSpaceError(f"{where}.choices", "needs at least two choices")
            if len(set(self.choices)) != len(self.choices):
                raise DesignSpaceError(f"{where}.choices", "choices must be distinct")
            return
        if self.low is None or self.high is None:
            raise DesignSpaceError(where, f"a {self.type} parameter needs 'low' and 'high'")
        if not (math.isfinite(self.low) and math.isfinite(self.high)):
            raise DesignSpaceError(where, "'low' and 'high' must be finite numbers")
        if not self.low < self.high:
            raise DesignSpaceError(f"{where}.high", "must be greater than 'low'")
        if self.log_scale and self.low <= 0:
            raise DesignSpaceError(f"{where}.low", "must be positive for a log-scale parameter")
        if self.type == "integer" and (self.low != int(self.low) or self.high != int(self.high)):
            raise DesignSpaceError(where, "integer bounds must be whole numbers")

    def _scaled(self, value: float) -> float:
        return math.log(value) if self.log_scale else value

    def encode(self, value: Any, where: str) -> np.ndarray:
        """One parameter value -> its frame coordinates (validated)."""
        if self.type == "categorical":
            if value not in self.choices:
                raise DesignSpaceError(where, f"{value!r} is not one of {list(self.choices)}")
            one_hot = np.zeros(self.width)
            one_hot[self.choices.index(value)] = 1.0
            return one_hot
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise DesignSpaceError(where, f"expected a number, got {value!r}")
        if not math.isfinite(value):
            raise DesignSpaceError(where, "must be a finite number")
        if not self.low <= value <= self.high:
            raise DesignSpaceError(where, f"{value} is outside [{self.low}, {self.high}]")
        if self.type == "integer" and value != int(value):
            raise DesignSpaceError(where, f"{value} is not a whole number")
        lo, hi = self._scaled(self.low), self._scaled(self.high)
        return np.array([(self._scaled(float(value)) - lo) / (hi - lo)])

    def snap(self, coords: np.ndarray) -> np.ndarray:
        """Frame coordinates [..., width] -> the nearest coordinates of a valid value."""
        if self.type == "categorical":
            return np.eye(self.width)[np.argmax(coords, axis=-1)]
        if self.type == "continuous":
            return np.clip(coords, 0.0, 1.0)
        lo, hi = self._scaled(self.low), self._scaled(self.high)
        scaled = lo + np.clip(coords, 0.0, 1.0) * (hi - lo)
        value = np.round(np.exp(scaled) if self.log_scale else scaled)
        value = np.clip(value, self.low, self.high)
        return ((np.log(value) if self.log_scale else value) - lo) / (hi - lo)

    def decode(self, coords: np.ndarray) -> Any:
        """Frame coordinates -> the nearest valid parameter value."""
        if self.type == "categorical":
            return self.choices[int(np.argmax(coords))]
        lo, hi = self._scaled(self.low), self._scaled(self.high)
        scaled = lo + float(np.clip(coords[0], 0.0, 1.0)) * (hi - lo)
        value = math.exp(scaled) if self.log_scale else scaled
        value = min(max(value, self.low), self.high)
        return int(round(value)) if self.type == "integer" else value


@dataclass(frozen=True)
class DesignSpace:
    parameters: tuple[Parameter, ...]
    candidates: tuple[Mapping[str, Any], ...] | None = None
    _pool: np.ndarray | None = field(default=None, compare=False, repr=False)

    @classmethod
    def build(
        cls,
        parameters: Sequence[Mapping[str, Any] | Parameter],
        candidates: Sequence[Mapping[str, Any]] | None = None,
    ) -> DesignSpace:
        """Validate and build; raises ``DesignSpaceError`` naming the offending field."""
        params = []
        for i, p in enumerate(parameters):
            param = p if isinstance(p, Parameter) else _parameter_from_mapping(p, i)
            param.check(f"design_space.parameters[{i}]")
            params.append(param)
        if not params:
            raise DesignSpaceError("design_space.parameters", "needs at least one parameter")
        names = [p.name for p in params]
        if len(set(names)) != len(names):
            raise DesignSpaceError("design_space.parameters", "parameter names must be unique")
        space = cls(tuple(params))
        if candidates is None:
            return space
        if len(candidates) == 0:
            raise DesignSpaceError("design_space.candidates", "a pool needs at least one candidate")
        pool = np.stack(
            [space.encode(c, f"design_space.candidates[{i}]") for i, c in enumerate(candidates)]
        )
        return cls(tuple(params), tuple(dict(c) for c in candidates), pool)

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.parameters]

    @property
    def frame_dim(self) -> int:
        return sum(p.width for p in self.parameters)

    @property
    def is_pool(self) -> bool:
        return self.candidates is not None

    @property
    def pool(self) -> np.ndarray:
        """Candidates in the frame, shape [N, frame_dim] (pool campaigns only)."""
        if self._pool is None:
            raise DesignSpaceError("design_space.candidates", "this campaign has no pool")
        return self._pool

    @property
    def blocks(self) -> list[tuple[Parameter, slice]]:
        """Each parameter with the slice of frame coordinates it occupies."""
        out, start = [], 0
        for p in self.parameters:
            out.append((p, slice(start, start + p.width)))
            start += p.width
        return out

    def encode(self, values: Mapping[str, Any], where: str = "parameters") -> np.ndarray:
        """A parameter dict -> frame vector [frame_dim]; validates names and values."""
        if not isinstance(values, Mapping):
            raise DesignSpaceError(where, "must be an object of parameter values")
        unknown = sorted(set(values) - set(self.names))
        if unknown:
            raise DesignSpaceError(where, f"unknown parameter(s) {unknown}; expected {self.names}")
        missing = [n for n in self.names if n not in values]
        if missing:
            raise DesignSpaceError(where, f"missing parameter(s) {missing}")
        coords = [p.encode(values[p.name], f"{where}.{p.name}") for p in self.parameters]
        return np.concatenate(coords)

    def decode(self, u: np.ndarray) -> dict[str, Any]:
        """Frame vector -> parameter dict (rounded, clipped, arg-maxed)."""
        u = np.asarray(u, dtype=float)
        return {p.name: p.decode(u[s]) for p, s in self.blocks}

    def project(self, u: np.ndarray) -> np.ndarray:
        """Snap frame points [..., frame_dim] to valid ones: integers onto their grid,
        categoricals onto a vertex; the relax-then-round step of continuous optimisers."""
        u = np.clip(np.array(u, dtype=float), 0.0, 1.0)
        for p, s in self.blocks:
            u[..., s] = p.snap(u[..., s])
        return u

    def to_json(self) -> dict[str, Any]:
        params = []
        for p in self.parameters:
            entry = {k: v for k, v in vars(p).items() if v is not None}
            if p.choices is not None:
                entry["choices"] = list(p.choices)
            params.append(entry)
        candidates = list(self.candidates) if self.candidates is not None else None
        return {"parameters": params, "candidates": candidates}


def _parameter_from_mapping(p: Mapping[str, Any], i: int) -> Parameter:
    where = f"design_space.parameters[{i}]"
    if not isinstance(p, Mapping):
        raise DesignSpaceError(where, "must be an object")
    kind = p.get("type", "continuous")
    if kind not in ("continuous", "integer", "categorical"):
        raise DesignSpaceError(f"{where}.type", "must be continuous, integer or categorical")
    choices = p.get("choices")
    return Parameter(
        name=str(p.get("name", "")),
        type=kind,
        low=None if p.get("low") is None else float(p["low"]),
        high=None if p.get("high") is None else float(p["high"]),
        log_scale=bool(p.get("log_scale", False)),
        choices=tuple(choices) if choices is not None else None,
    )


@dataclass(frozen=True)
class Objective:
    name: str
    goal: Goal = "maximize"

    def to_frame(self, value: float) -> float:
        """Raw outcome -> the agent frame, where larger is always better."""
        return value if self.goal == "maximize" else -value

    def from_frame(self, value: float) -> float:
        return self.to_frame(value)
