"""Renders and sweeps across processes (`jaxrt.processes`, `jax.distributed` over gloo on the
loopback address): the same bits as one process, a dead member's end and a group that never
assembles reported in one line within a bounded time, and the group's arguments validated.
Every process here is started and waited for (or killed) by the test, with a timeout."""

import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np

import jaxrt
from conftest import REPO, run_cli

SCENE = os.path.join(REPO, "scenes", "cornell_area_light.toml")
RENDER = ["render", SCENE, "--width", "48", "--height", "32", "--spp", "4", "--no-progress", "--devices", "1",
          "--adaptive-error", "0.05", "--max-spp", "16"]
SWEEP = ["sweep", SCENE, "--width", "32", "--height", "24", "--spp", "2", "--no-progress", "--devices", "1",
         "--param", "camera.fov=30:50:5"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _group(argv, out_flag, out, n=2, timeout=240, env=None):
    """Run `argv` as processes 0..n-1 of a group (process 1 through the environment variables, as a
    launcher would set them); returns their CompletedProcess-like (returncode, stderr)."""
    port = _free_port()
    procs = []
    for i in range(n):
        flags = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n), "--process-id", str(i)]
        extra_env = {}
        if i == 1:  # the same group named by the environment
            flags, extra_env = [], {"JAXRT_COORDINATOR": f"127.0.0.1:{port}", "JAXRT_NUM_PROCESSES": str(n),
                                    "JAXRT_PROCESS_ID": "1"}
        procs.append(subprocess.Popen([sys.executable, "-m", "jaxrt", *argv, out_flag, out, *flags], cwd=REPO,
                                      env={**os.environ, **extra_env, **(env or {})}, stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True))
    try:
        return [(p.wait(timeout=timeout), p.communicate()[1]) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()


def test_two_processes_render_and_sweep_the_same_bits_as_one(tmp_path):
    """An adaptive render (the rounds choose their pixels from the group's summed statistics) and a
    sweep of 5 variants (3 calls of 2: the processes take calls 0, 2 and 1), by 2 processes and by
    one fresh process: every EXR the same bits, and only process 0 writes."""
    one, two = tmp_path / "one", tmp_path / "two"
    one.mkdir()
    two.mkdir()
    code = (f"import sys; from jaxrt.cli import main; "
            f"sys.exit(main({[*RENDER, '-o', str(one / 'r.exr')]!r}) or main({[*SWEEP, '-o', str(one / 'sweep')]!r}))")
    ref = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300, check=False)
    assert ref.returncode == 0, ref.stderr[-2000:]
    for argv, flag, out in ((RENDER, "-o", str(two / "r.exr")), (SWEEP, "-o", str(two / "sweep"))):
        results = _group(argv, flag, out)
        assert [r[0] for r in results] == [0, 0], [r[1][-1500:] for r in results]
        assert "process 1 of 2: done; process 0 writes the outputs" in results[1][1]
    # The EXR files byte for byte: the image, the spp channel (a call computed twice or dropped
    # changes it even where the mean survives), the variance channels and the calls-done attribute.
    read = lambda path: open(path, "rb").read()
    assert read(one / "r.exr") == read(two / "r.exr")
    assert int(jaxrt.read_exr(str(one / "r.exr"))[1]["jaxrt_adaptive_rounds"]) > 0  # the rounds' sync ran
    variants = sorted(v for v in os.listdir(one / "sweep") if v.endswith(".exr"))
    assert len(variants) == 5 and sorted(v for v in os.listdir(two / "sweep") if v.endswith(".exr")) == variants
    for v in variants:
        assert read(one / "sweep" / v) == read(two / "sweep" / v), v
    import json

    assert json.load(open(two / "r.json"))["processes"] == 2


def test_a_dead_member_ends_the_group_in_one_line_within_a_bounded_time(tmp_path):
    """Member 1 (run without a supervisor, as the work a supervisor's child does) is killed once it
    renders; member 0 is ended by JAX's coordination service after its heartbeat timeout (10 s) and
    its supervisor says so in one line: exit 1, no Python traceback, nothing written."""
    port = _free_port()
    argv = [sys.executable, "-m", "jaxrt", "render", SCENE, "--width", "128", "--height", "128", "--spp", "64",
            "--no-progress", "--devices", "1", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
            "-o", str(tmp_path / "dead.exr")]
    p0 = subprocess.Popen([*argv, "--process-id", "0"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    p1 = subprocess.Popen([*argv, "--process-id", "1"], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                          text=True, env={**os.environ, "JAXRT_SUPERVISED": "1"})
    try:
        deadline = time.monotonic() + 240
        for line in p1.stderr:
            if "jaxrt: rendering" in line or time.monotonic() > deadline:
                break
        p1.send_signal(signal.SIGKILL)
        killed = time.monotonic()
        _, err = p0.communicate(timeout=120)
        waited = time.monotonic() - killed
    finally:
        for p in (p0, p1):
            if p.poll() is None:
                p.kill()
    assert p0.returncode == 1, err[-2000:]
    assert "jaxrt: error: process 0 of 2" in err and "stopped or stopped responding" in err, err[-2000:]
    assert "Traceback" not in err and "Check failure stack trace" not in err
    assert waited < 60, waited  # the heartbeat timeout is 10 s (measured: ended 8 s after the kill)
    assert not os.path.exists(tmp_path / "dead.exr")


def test_a_group_that_never_assembles_is_reported_after_the_join_timeout(tmp_path):
    """Process 1 of 2 with no process 0: one line naming the coordinator and --join-timeout, exit 1,
    within a bounded time (measured 17 s for --join-timeout 5: JAX's registration retries)."""
    port = _free_port()
    start = time.monotonic()
    run = subprocess.run([sys.executable, "-m", "jaxrt", *RENDER, "-o", str(tmp_path / "x.exr"), "--coordinator",
                          f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", "1", "--join-timeout", "3"],
                         cwd=REPO, capture_output=True, text=True, timeout=120, check=False)
    assert run.returncode == 1, run.stderr[-2000:]
    assert f"process 1 of 2 (coordinator 127.0.0.1:{port}): the group did not assemble" in run.stderr
    assert "Check failure stack trace" not in run.stderr and "Traceback" not in run.stderr
    assert time.monotonic() - start < 90


def test_group_arguments_are_checked_before_any_work(tmp_path, monkeypatch, capsys):
    """Each bad group is one line naming the flag or variable, exit 2, nothing written (in-process:
    the check comes before a child would be started)."""
    out = str(tmp_path / "x.exr")
    cases = [
        (["--coordinator", "localhost", "--num-processes", "2", "--process-id", "0"], {}, "--coordinator: expected HOST:PORT"),
        (["--coordinator", "127.0.0.1:99999", "--num-processes", "2", "--process-id", "0"], {}, "a port in 1..65535"),
        (["--coordinator", "127.0.0.1:5000", "--num-processes", "2", "--process-id", "2"], {}, "--process-id"),
        (["--coordinator", "127.0.0.1:5000", "--num-processes", "0", "--process-id", "0"], {}, "--num-processes"),
        (["--num-processes", "2", "--process-id", "1"], {}, "needs the HOST:PORT of process 0"),
        ([], {"JAXRT_COORDINATOR": "127.0.0.1:5000", "JAXRT_NUM_PROCESSES": "two", "JAXRT_PROCESS_ID": "0"},
         "JAXRT_NUM_PROCESSES: expected an integer"),
        # a valid group with --beams (which renders in one process), refused before joining: run
        # as a supervisor's child would be, so that no child is started here
        (["--beams", "--coordinator", "127.0.0.1:5000", "--num-processes", "2", "--process-id", "0"],
         {"JAXRT_SUPERVISED": "1"}, "--beams: beam tracing renders in one process"),
    ]
    for flags, env, message in cases:
        for k, v in env.items():
            monkeypatch.setenv(k, v)
        result = run_cli(["render", SCENE, "-o", out, *flags], tmp_path, capsys)
        for k in env:
            monkeypatch.delenv(k)
        assert result.returncode == 2, (flags, result.stderr)
        assert message in result.stderr and "Traceback" not in result.stderr, (flags, result.stderr)
        assert not os.path.exists(out)


def test_sigterm_to_one_member_stops_the_group_and_process_0_writes_the_partial_image(tmp_path):
    """SIGTERM to member 1 (its supervisor passes it on) while the group renders: member 1 stops at
    its next call, the group ends the stage together, process 0 writes a partial EXR (and PNG and
    manifest) and both exit 143. The EXR holds whole calls: every pixel has 0 or all 128 samples,
    and as many have them as the finished calls cover."""
    port = _free_port()
    out = tmp_path / "term.exr"
    argv = [sys.executable, "-m", "jaxrt", "render", SCENE, "--width", "256", "--height", "256", "--spp", "128",
            "--no-progress", "--devices", "1", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "-o", str(out)]
    procs = [subprocess.Popen([*argv, "--process-id", str(i)], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for i in range(2)]
    try:
        for line in procs[1].stderr:
            if "jaxrt: rendering" in line:
                break
        time.sleep(1.0)
        procs[1].send_signal(signal.SIGTERM)
        results = [p.communicate(timeout=240) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert [p.returncode for p in procs] == [143, 143], [r[1][-1500:] for r in results]
    assert "marked partial" in results[0][1] and "Traceback" not in results[0][1] + results[1][1]
    import OpenEXR

    header = OpenEXR.File(str(out)).header()
    done, total = map(int, header["jaxrt_tiles_done"].split("/"))
    assert header["jaxrt_partial"] == "1" and 0 < done < total, header["jaxrt_tiles_done"]
    spp = OpenEXR.File(str(out)).channels()["spp"].pixels
    assert set(np.unique(spp).tolist()) <= {0.0, 128.0}
    assert np.count_nonzero(spp) == done * (256 * 256 // total)  # whole calls, each of the same size
    assert os.path.exists(out.with_suffix(".png")) and os.path.exists(out.with_suffix(".json"))
