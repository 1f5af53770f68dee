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


class CliResult:
    def __init__(self, returncode, stdout, stderr):
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


def run_cli(args, cwd, capsys):
    """`jaxrt ARGS` in this process (compiled programs are shared with the module's other tests;
    a fresh process would pay a start and a compile): exit code, stdout and stderr like subprocess.run."""
    from jaxrt.cli import main

    capsys.readouterr()
    old = os.getcwd()
    os.chdir(cwd)
    try:
        code = main([str(a) for a in args])
    except SystemExit as e:  # argparse's usage errors
        code = e.code
    finally:
        os.chdir(old)
    out = capsys.readouterr()
    return CliResult(code, out.out, out.err)
