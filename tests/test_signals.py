"""SIGINT and SIGTERM sent to a real `python -m jaxrt` process from this one, at several moments:
while Python imports JAX, during the XLA compile, and during the render. Each must end with one
line, exit status 128 + the signal (130, 143), no traceback, no crash, and either nothing written
(before the first batch) or the finished batches as a partial EXR with its PNG and manifest."""

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

import jaxrt

from conftest import REPO

SCENE = os.path.join(REPO, "scenes", "hall_of_mirrors.toml")
TIMEOUT = 240  # seconds for one process (a compile here takes 5-15 s); a hang fails the test, not the suite


class Process:
    """`python -m jaxrt ARGS` with its stderr collected as it comes (progress bars end lines with \\r)."""

    def __init__(self, args, cwd, env=None):
        self.started = time.monotonic()
        self.proc = subprocess.Popen([sys.executable, "-m", "jaxrt", *map(str, args)], cwd=cwd, env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self.err = bytearray()
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self):
        while chunk := self.proc.stderr.read1(4096):
            self.err.extend(chunk)

    def text(self) -> str:
        return self.err.decode(errors="replace")

    def wait_for(self, pattern: str, timeout=TIMEOUT):
        """Block until stderr matches `pattern` (regex); the match."""
        while time.monotonic() - self.started < timeout:
            m = re.search(pattern, self.text())
            if m:
                return m
            assert self.proc.poll() is None, f"exited {self.proc.returncode} before {pattern!r}:\n{self.text()}"
            time.sleep(0.02)
        self.proc.kill()
        raise AssertionError(f"no {pattern!r} within {timeout} s:\n{self.text()}")

    def finish(self) -> int:
        try:
            code = self.proc.wait(TIMEOUT)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise AssertionError(f"still running {TIMEOUT} s after the signal:\n{self.text()}") from None
        self.reader.join(5)
        return code


def _assert_clean_end(p: Process, code: int, signum: int):
    text = p.text()
    assert code == 128 + signum, (code, text)  # not -11 / 139 (a segfault) nor 0 (a swallowed Ctrl-C)
    assert "Traceback" not in text and "Exception ignored" not in text, text


def _outputs(folder):
    return sorted(n for n in os.listdir(folder) if not n.startswith("."))


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_during_the_compile_exits_with_its_status_and_writes_nothing(tmp_path, signum):
    # no compile cache: the compile really runs when the signal comes
    env = {**os.environ, "JAXRT_COMPILE_CACHE": "off"}
    p = Process(["render", SCENE, "-o", tmp_path / "out.exr", "--width", 32, "--height", 32, "--no-progress"],
                tmp_path, env)
    p.wait_for(r"jaxrt: compiling")
    p.proc.send_signal(signum)
    code = p.finish()
    _assert_clean_end(p, code, signum)
    assert f"{signal.Signals(signum).name} before any batch finished; nothing written" in p.text()
    assert "rendering" not in p.text()  # it ended when the compile returned, before any batch
    assert _outputs(tmp_path) == []


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_while_python_imports_jax_exits_with_its_status(tmp_path, signum):
    p = Process(["render", SCENE, "-o", tmp_path / "out.exr", "--width", 16, "--height", 16], tmp_path)
    time.sleep(0.5)  # importing jaxrt (and JAX) takes 2-3 s here; jaxrt's handlers come first
    assert "jaxrt: building" not in p.text(), "too late: the test wants the import window"
    p.proc.send_signal(signum)
    code = p.finish()
    _assert_clean_end(p, code, signum)
    assert "nothing written" in p.text()
    assert _outputs(tmp_path) == []


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_during_the_render_writes_the_finished_batches(tmp_path, signum):
    # 16 calls of about 0.3 s (a call: 1,024 of the 128 x 128 pixels over two devices, 64 spp): the signal
    # comes once the first call is folded in, so at least one and not all are done
    out = tmp_path / "part.exr"
    p = Process(["render", SCENE, "-o", out, "--width", 128, "--height", 128, "--tile-size", 16, "--spp", 64,
                 "--devices", 2], tmp_path)
    p.wait_for(r"render:.*\b1/16\b")
    p.proc.send_signal(signum)
    code = p.finish()
    _assert_clean_end(p, code, signum)
    assert f"{signal.Signals(signum).name} received; stopping before the next batch" in p.text()
    image, header = jaxrt.read_exr(str(out))
    done, total = map(int, header["jaxrt_tiles_done"].split("/"))
    assert header["jaxrt_partial"] == "1" and 1 <= done < total == 16, header
    assert f"interrupted after {done}/16 batches; wrote the finished batches" in p.text()
    # every pixel of a finished tile is lit in this scene, every other pixel is 0
    assert (image.sum(axis=-1) > 0).sum() == done * 128 * 128 // 16 and np.isfinite(image).all()
    manifest = json.loads((tmp_path / "part.json").read_text())
    assert manifest["complete"] is False and manifest["batches_done"] == f"{done}/16"
    assert (tmp_path / "part.png").exists()


def test_a_second_signal_quits_at_once_writing_nothing_more(tmp_path):
    """Two signals sent back to back during the render: the child's Python handlers run in signal
    number order once its main thread returns to Python (SIGINT, then SIGTERM), so the first is
    noted and the second ends the process before any output is written."""
    out = tmp_path / "part.exr"
    p = Process(["render", SCENE, "-o", out, "--width", 128, "--height", 128, "--tile-size", 16, "--spp", 64,
                 "--devices", 2], tmp_path)
    p.wait_for(r"render:.*\b1/16\b")
    os.kill(p.proc.pid, signal.SIGTERM)
    os.kill(p.proc.pid, signal.SIGINT)
    code = p.finish()
    _assert_clean_end(p, code, signal.SIGTERM)
    assert "SIGINT received" in p.text() and "SIGTERM again; quitting now, nothing more written" in p.text()
    assert "wrote the finished batches" not in p.text()
    assert _outputs(tmp_path) == []
