"""Pure-JAX task priors: what campaigns look like (training, tests, demos)."""

from __future__ import annotations

from typing import Any

from simulators.bandit import Bandit
from simulators.fourier import Fourier
from simulators.gp import GaussianProcess
from simulators.gridworld import GridWorld
from simulators.pool import Pool

PRIORS: dict[str, type] = {
    "fourier": Fourier,
    "gp": GaussianProcess,
    "bandit": Bandit,
    "gridworld": GridWorld,
}


def make(name: str, **settings: Any) -> Any:
    """The prior ``name`` with its static ``settings``. ``"pool"`` wraps another:
    ``make("pool", csv=PATH)`` loads a table, ``make("pool", base="gp", size=..., dims=...)``
    samples candidates from a continuous prior (settings other than size/horizon go to it)."""
    if name == "pool":
        csv = settings.pop("csv", None)
        if csv is not None:
            return Pool.from_csv(csv, **settings)
        pool_settings = {k: settings.pop(k) for k in ("size", "horizon") if k in settings}
        base = make(settings.pop("base", "fourier"), **settings)
        if not hasattr(base, "value"):
            raise ValueError(f"a pool needs a continuous prior, not {type(base).__name__}")
        return Pool(base=base, **pool_settings)
    if name not in PRIORS:
        raise KeyError(f"unknown prior {name!r}; priors: {sorted([*PRIORS, 'pool'])}")
    return PRIORS[name](**settings)


def names() -> list[str]:
    return sorted([*PRIORS, "pool"])
