"""Shared fixtures: small configs and synthetic batches."""

from __future__ import annotations

import os

# One CPU device, and LLVM -O0: most tests are bound by compilation, and -O0 compiles their
# programs faster than -O1 or the default -O2 for slower steps (test_gradients.py and
# test_tssm.py: 98 s against 128 s at -O1 on 2 cores). The few tests bound by the steps they run
# ask for more where they jit them (OPTIMISED). Subprocesses that the tests start inherit both
# (so that a CLI run and an in-process run of one config share their compiled programs), except
# the catch learning run of test_train.py, which runs at the default -O2 as `make train` does.
TEST_OPT_FLAG = "--xla_backend_optimization_level=0"
OPTIMISED = {"xla_backend_optimization_level": 2}
"""`jax.jit(..., compiler_options=OPTIMISED)`: a program that a test runs many times, compiled
at XLA's default -O2 (the flag above sets the level of every other compilation)."""
_flags = os.environ.get("XLA_FLAGS", "")
for _flag in ("--xla_force_host_platform_device_count=1", TEST_OPT_FLAG):
    if _flag.split("=")[0] not in _flags:
        _flags = f"{_flags} {_flag}".strip()
os.environ["XLA_FLAGS"] = _flags
# The suite is the CPU's (what CI runs), also on a machine with a GPU; JAX_PLATFORMS=cuda
# overrides it.
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from jax.experimental.compilation_cache import compilation_cache as jax_cache  # noqa: E402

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
    config.addinivalue_line("markers", "slow(seconds): a test of a minute or more (about `seconds` "
                            "on 2 CPU cores), scheduled first")
    config.addinivalue_line("markers", "extra: left out of `make test`, run by `make test-all`")


def cost(item) -> float:
    """The `slow` marker's estimate of a test's seconds (60 when not given), else 0."""
    marker = item.get_closest_marker("slow")
    return 0.0 if marker is None else marker.kwargs.get("seconds", 60.0)


def xdist_group(item) -> str | None:
    marker = item.get_closest_marker("xdist_group")
    return None if marker is None else (marker.args or (marker.kwargs.get("name"),))[0]


def pytest_collection_modifyitems(config, items):
    """Longest first, so that with several workers none of them starts a long test last (make
    test hands out tests and `xdist_group`s a few at a time in this order: --dist loadgroup). A
    group counts as long as its tests together, and its tests run in order of their own cost."""
    group_cost: dict[str, float] = {}
    for item in items:
        if (group := xdist_group(item)) is not None:
            group_cost[group] = group_cost.get(group, 0.0) + cost(item)
    items.sort(key=lambda item: (-group_cost.get(xdist_group(item), cost(item)), -cost(item)))


@pytest.fixture(scope="session", autouse=True)
def session_compilation_cache(tmp_path_factory):
    """One persistent compilation cache for every process of the session (the workers of a
    parallel run and the subprocesses they start, through the same options' environment
    variables), so that a program or an op-by-op primitive compiled by one of them is loaded by
    the others. Fresh each session, like CI's."""
    base = tmp_path_factory.getbasetemp()
    path = (base.parent if "PYTEST_XDIST_WORKER" in os.environ else base) / "jax-cache"
    settings = {"jax_compilation_cache_dir": str(path),
                "jax_persistent_cache_min_compile_time_secs": 0}
    old = {name: getattr(jax.config, name) for name in settings}
    old_env = {name.upper(): os.environ.get(name.upper()) for name in settings}
    for name, value in settings.items():
        jax.config.update(name, value)
        os.environ[name.upper()] = str(value)
    jax_cache.reset_cache()  # re-read the config at the next compilation
    yield path
    for name, value in old.items():
        jax.config.update(name, value)
    for name, value in old_env.items():
        if value is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = value
    jax_cache.reset_cache()


@pytest.fixture
def key():
    return jax.random.PRNGKey(0)
