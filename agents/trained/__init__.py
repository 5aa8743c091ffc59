"""Hosted agents that load a shipped checkpoint from ``agents/checkpoints/``."""
