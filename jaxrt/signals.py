"""SIGINT and SIGTERM for the command line: at once while nothing is finished, at a safe point after.

Python's default SIGINT handler raises KeyboardInterrupt at whatever bytecode runs next. Inside a
JAX or XLA callback (a compile, a gc callback) that exception was swallowed ("Exception ignored in
gc callback": the render ran on and exited 0) or unwound through C++ (the process segfaulted after
"nothing written"), and SIGTERM, what `timeout` and batch schedulers send, killed the process with
no message and no partial output. So the CLI installs its own handlers (`cli_signals()`, as its
first step; `python -m jaxrt` and the `jaxrt` script even before JAX is imported):

* **Before the first batch is dispatched** (loading, building, compiling) nothing is finished,
  so a signal ends the process at once: one line, nothing written, exit status 128 + the signal
  (130 for SIGINT, 143 for SIGTERM), through `os._exit`, which unwinds nothing through C++.
  Python runs signal handlers between bytecodes of the main thread, so during an XLA compile the
  exit comes when the compile returns.
* **Once a host loop runs** (`keep_finished_work()`, called by `driver.HostLoop`) the first signal
  is only noted, with one line at once. The loop checks `raise_if_pending()` before each batch it
  dispatches and raises `Interrupted` (a KeyboardInterrupt) there, in plain Python, so the
  finished batches are written (marked partial) and the exit status is 128 + the signal.
* **A second signal** ends the process at once, nothing more written.

Outside the CLI (the Python API) nothing changes: Ctrl-C raises KeyboardInterrupt as usual, and
the host loop keeps the finished batches of that too.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading

HANDLED = (signal.SIGINT, signal.SIGTERM)
_state = {"mode": None, "pending": None}  # mode: None (not installed), "exit" (nothing to keep) or "defer"


class Interrupted(KeyboardInterrupt):
    """A noted SIGINT or SIGTERM, raised at a safe point (the exit status: `exit_code()`)."""

    def __init__(self, signum: int):
        super().__init__(signal_name(signum))
        self.signum = signum


def signal_name(signum: int) -> str:
    return signal.Signals(signum).name


def _say(text: str) -> None:
    try:
        print(f"jaxrt: {text}", file=sys.stderr, flush=True)
    except (OSError, ValueError):  # a closed or full stderr must not stop the exit
        pass


def _handle(signum, frame) -> None:
    if _state["mode"] == "exit":
        _say(f"{signal_name(signum)} before any batch finished; nothing written")
        os._exit(128 + signum)
    if _state["pending"] is not None:
        _say(f"{signal_name(signum)} again; quitting now, nothing more written")
        os._exit(128 + signum)
    _state["pending"] = signum
    _say(f"{signal_name(signum)} received; stopping before the next batch and writing the finished ones "
         "(send it again to quit at once)")


def install() -> bool:
    """Install the CLI's handlers in "nothing to keep yet" mode; False off the main thread (where
    Python allows no handlers) or where they are already installed."""
    if threading.current_thread() is not threading.main_thread() or _state["mode"] is not None:
        return False
    _state.update(mode="exit", pending=None, old={s: signal.signal(s, _handle) for s in HANDLED})
    return True


def adopt(signum: int) -> None:
    """Take a signal another process of a group received as this one's (for `exit_code`), unless
    one was noted here."""
    if _state["mode"] is not None and _state["pending"] is None:  # the CLI's handlers are installed
        _state["pending"] = signum


def reclaim() -> None:
    """Install the handlers again where a library replaced them: `jax.distributed.initialize`
    registers a SIGTERM handler of its own (its preemption notifier), which swallowed SIGTERM."""
    if _state["mode"] is not None and threading.current_thread() is threading.main_thread():
        for s in HANDLED:
            signal.signal(s, _handle)


def uninstall() -> None:
    if _state["mode"] is not None:
        for s, handler in _state.pop("old").items():
            signal.signal(s, handler)
        _state.update(mode=None, pending=None)


@contextlib.contextmanager
def cli_signals():
    """The CLI's handlers for the duration of a command (see the module docstring)."""
    installed = install()
    try:
        yield
    finally:
        if installed:
            uninstall()


def keep_finished_work() -> None:
    """From now on there is work to keep: signals are noted, not acted on at once."""
    if _state["mode"] == "exit":
        _state["mode"] = "defer"


def nothing_to_keep() -> None:
    """Back to ending at once (a fit after its start grid): a signal noted meanwhile ends it now."""
    if _state["mode"] == "defer":
        _state["mode"] = "exit"
        if _state["pending"] is not None:
            _handle(_state["pending"], None)


def exit_code() -> int:
    """128 + the signal noted, or 130 (SIGINT) for a KeyboardInterrupt raised any other way."""
    return 128 + (_state["pending"] or signal.SIGINT)


def raise_if_pending() -> None:
    """Raise `Interrupted` if a signal was noted: called where stopping is safe."""
    if _state["pending"] is not None:
        raise Interrupted(_state["pending"])


def started_as_cli() -> bool:
    """Whether this process is the `jaxrt` command (`jaxrt ...` or `python -m jaxrt ...`)."""
    argv = getattr(sys, "orig_argv", sys.argv)
    return os.path.basename(sys.argv[0] or "") == "jaxrt" or argv[1:3] == ["-m", "jaxrt"]
