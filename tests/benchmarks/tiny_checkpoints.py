"""Tiny untrained checkpoints with the model-card fields the checkpoint benchmarks read."""

import json

from agents.networks.model import params_to_bytes

TINY_NET = dict(features=8, state_size=4, num_layers=1, embed_widths=(16,), head_widths=(16,))


def write_checkpoint(path, net, params, agent="varibased-bandit"):
    path.write_bytes(params_to_bytes(net, params))
    card = {"agent": agent, "planner_default": {"particles": 4, "depth": 1},
            "prior": {"horizon": 50}}  # fmt: skip
    path.with_suffix(".json").write_text(json.dumps(card))
