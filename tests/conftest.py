"""Test-wide settings; must run before jax is imported anywhere."""

import os
import pathlib

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Compilation dominates a JAX test's run time on small CPU machines.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")
# Two host devices so that sharding tests can run on a CPU-only machine.
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    ).strip()

SHARED_DATA = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> pathlib.Path:
    """Root of the small real data sets; skips the test when they are absent."""
    root = pathlib.Path(os.environ.get("SELFSUP_JAX_SHARED_DATA", SHARED_DATA))
    if not root.is_dir():
        pytest.skip(f"shared real data not found at {root}")
    return root
