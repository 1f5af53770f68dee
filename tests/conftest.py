import os

# Two host devices for the sharding tests (must be set before JAX starts its backend); everything
# else runs on the default device as before.
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

# Strict JAX in tests: implicit rank promotion hides shape bugs.
jax.config.update("jax_numpy_rank_promotion", "raise")

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED_MESHES = os.path.join(os.path.dirname(REPO), "shared", "meshes")


@pytest.fixture
def key():
    return jax.random.key(1234)


@pytest.fixture
def rng():
    return np.random.default_rng(20261214)


BUILTIN_SPOT = os.path.join(REPO, "jaxrt", "data", "spot.obj")  # byte-identical to ../shared/meshes/spot.obj


def shared_mesh(name: str) -> str:
    """Path of a mesh in ../shared/meshes; the test is skipped when it is absent."""
    path = os.path.join(SHARED_MESHES, name)
    if not os.path.isfile(path):
        pytest.skip(f"{path} not present")
    return path
