"""JAX's persistent compilation cache, on by default for the command line.

Every `jaxrt` process used to compile its render program from scratch (5-9 s, more on a busy
machine). XLA can store compiled executables on disk keyed by the program, the XLA flags (so the
FMA mode is part of the key) and the devices; a second run of the same scene with the same options
then loads the program instead of compiling it. The cache holds only compiled code, never images,
so a hit gives the same bits as a compile.

Where it lives, first match wins:

* ``--no-compile-cache``: nowhere (``JAXRT_COMPILE_CACHE=off`` or an empty value does the same);
* ``--compile-cache DIR``;
* ``$JAXRT_COMPILE_CACHE``;
* ``$XDG_CACHE_HOME/jaxrt/xla``, else ``~/.cache/jaxrt/xla``.

It is capped at `MAX_BYTES` (least recently used programs are dropped first). Python callers opt in
with `use_compile_cache(path)`; the library never turns it on by itself.
"""

from __future__ import annotations

import os
import sys

ENV = "JAXRT_COMPILE_CACHE"
MAX_BYTES = 2 * 1024**3  # a render program is 1-20 MB on disk; this keeps hundreds of them
OFF = {"", "0", "off", "none", "false"}


def default_cache_dir() -> str | None:
    """The cache folder the CLI uses when no flag names one (None: the environment turned it off)."""
    value = os.environ.get(ENV)
    if value is not None:
        return None if value.strip().lower() in OFF else os.path.expanduser(value)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxrt", "xla")


_counts = {"/jax/compilation_cache/cache_hits": 0, "/jax/compilation_cache/cache_misses": 0}
_listening = False


def _count(event: str, **_) -> None:
    if event in _counts:
        _counts[event] += 1


def cache_counts() -> tuple[int, int]:
    """(programs loaded from the cache, programs compiled and stored) in this process so far."""
    return _counts["/jax/compilation_cache/cache_hits"], _counts["/jax/compilation_cache/cache_misses"]


def describe_counts() -> str:
    """' (N programs from the cache, M compiled)' once a cache is in use, else ''."""
    if not active_cache_dir():
        return ""
    hits, misses = cache_counts()
    return f" ({hits} program{'s' * (hits != 1)} from the cache, {misses} compiled)"


def active_cache_dir() -> str | None:
    """The folder this process's compiled programs are stored in, or None."""
    import jax

    return jax.config.jax_compilation_cache_dir


def use_compile_cache(path: str | None) -> str | None:
    """Store and reuse compiled programs in `path` (None: leave the cache as it is). Returns the
    folder in use. Every program is stored, however quickly it compiled, so that a second run
    compiles nothing. A folder that cannot be created is a warning, not an error: the render does
    not need the cache. Once a folder is in use in this process it stays (JAX opens its cache once),
    so a second call with another folder keeps the first."""
    import jax

    current = active_cache_dir()
    if path is None or current:
        return current
    try:
        os.makedirs(path, exist_ok=True)
        if not os.access(path, os.W_OK):
            raise PermissionError(f"{path} is not writable")
    except OSError as e:
        print(f"jaxrt: warning: compile cache {path}: {e}; compiling without a cache", file=sys.stderr)
        return None
    global _listening
    if not _listening:
        jax.monitoring.register_event_listener(_count)
        _listening = True
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    return path
