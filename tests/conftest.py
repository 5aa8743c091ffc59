"""Suite-wide settings: JAX on the CPU, 64-bit off, deterministic hypothesis profile."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

from hypothesis import settings  # noqa: E402

settings.register_profile("basil", max_examples=25, deadline=None, derandomize=True)
settings.load_profile("basil")
