import os

import jax
import numpy as np
import pytest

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


def shared_mesh(name: str) -> str:
    """Path of a mesh in ../shared/meshes; the test is skipped when it is absent."""
    path = os.path.join(SHARED_MESHES, name)
    if not os.path.isfile(path):
        pytest.skip(f"{path} not present")
    return path
