"""Shared fixtures: small configs and synthetic batches."""

from __future__ import annotations

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from twister_jax.types import Batch  # noqa: E402


def random_batch(rng: np.random.Generator, B: int, T: int, num_actions: int,
                 first_rate: float = 0.05) -> Batch:
    """Uniform noise frames, random one-hot actions, normal rewards, some episode starts."""
    return Batch(
        obs=rng.integers(0, 256, (B, T, 64, 64, 3), dtype=np.uint8),
        action=np.eye(num_actions, dtype=np.float32)[rng.integers(0, num_actions, (B, T))],
        reward=rng.normal(size=(B, T)).astype(np.float32),
        is_first=rng.random((B, T)) < first_rate,
        is_terminal=rng.random((B, T)) < 0.02,
    )


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: a test of a minute or more, scheduled first")
    config.addinivalue_line("markers", "extra: left out of `make test`, run by `make test-all`")


def pytest_collection_modifyitems(config, items):
    """The slow tests first, so that with several workers none of them starts last."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture
def key():
    return jax.random.PRNGKey(0)
