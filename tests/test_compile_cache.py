"""Where the command line keeps compiled programs, and what it does when it cannot. (That a second
process compiles nothing and writes the same bits is checked on the README's first command, in
test_render.py.)"""

import os

import jax
import pytest

import jaxrt.compile_cache as cc


def test_the_cache_folder_follows_the_environment_and_can_be_turned_off(monkeypatch, tmp_path):
    monkeypatch.delenv(cc.ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cc.default_cache_dir() == str(tmp_path / "xdg" / "jaxrt" / "xla")
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cc.default_cache_dir() == str(tmp_path / "home" / ".cache" / "jaxrt" / "xla")
    monkeypatch.setenv(cc.ENV, str(tmp_path / "mine"))
    assert cc.default_cache_dir() == str(tmp_path / "mine")
    for off in ("", "off", "OFF", "0", "none"):
        monkeypatch.setenv(cc.ENV, off)
        assert cc.default_cache_dir() is None


def test_a_folder_in_use_stays_and_one_that_cannot_be_made_is_a_warning(monkeypatch, tmp_path, capsys):
    in_use = jax.config.jax_compilation_cache_dir  # conftest's, for the whole run
    if not in_use:
        pytest.skip(f"the suite runs without a compile cache ({cc.ENV} turns it off)")
    assert os.path.isdir(in_use)
    assert cc.use_compile_cache(str(tmp_path / "other")) == in_use  # JAX opens its cache once
    assert not (tmp_path / "other").exists()

    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    monkeypatch.setattr(cc, "active_cache_dir", lambda: None)  # as in a process with no cache yet
    assert cc.use_compile_cache(str(blocker / "cache")) is None
    err = capsys.readouterr().err
    assert "compile cache" in err and str(blocker / "cache") in err and "without a cache" in err
    assert jax.config.jax_compilation_cache_dir == in_use  # unchanged


def test_the_cli_flags_choose_the_folder_or_none(monkeypatch, tmp_path):
    from jaxrt import cli

    asked = []
    monkeypatch.setattr(cc, "use_compile_cache", asked.append)
    monkeypatch.setenv(cc.ENV, str(tmp_path / "env"))
    for argv, expected in ((["render"], str(tmp_path / "env")),
                           (["render", "--compile-cache", str(tmp_path / "flag")], str(tmp_path / "flag")),
                           (["sweep", "--param", "camera.fov=30:40:2", "-o", "x", "--no-compile-cache"], None),
                           (["fit", "s.toml", "t.exr", "--compile-cache", "c", "--no-compile-cache"], None)):
        asked.clear()
        cli._configure_host(cli._parser().parse_args(argv))
        assert asked == ([] if expected is None else [expected]), argv
