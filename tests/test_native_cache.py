"""Building the kernels before the first run, cached by machine: the cache is read before a compiler is looked for,
a library of another architecture (with a valid checksum) is rebuilt or refused with a message, ``$CC`` is a
command line, cache files are group-readable, ``MICROSERVO_NATIVE`` picks the backend once, and a machine without
a compiler runs from a warm cache or with its own prebuilt stage FMU.
"""
from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from microservo.errors import BuildError, CacheRepairedWarning
from microservo.native import backend, build

KERNEL = "ssd_search"


@pytest.fixture
def cache(tmp_path, monkeypatch) -> Path:
    """An empty cache of this test's own."""
    folder = tmp_path / "cache"
    monkeypatch.setenv("MICROSERVO_CACHE_DIR", str(folder))
    return folder


def no_compiler(monkeypatch, tmp_path) -> None:
    """This process (and its children) see no C compiler: an empty PATH and no $CC."""
    empty = tmp_path / "empty-path"
    empty.mkdir(exist_ok=True)
    monkeypatch.setenv("PATH", str(empty))
    monkeypatch.delenv("CC", raising=False)
    assert build.compiler_command() is None


def make_foreign(path: Path, machine: int = 183) -> None:
    """Turn the library at ``path`` into one for another ELF machine (183: aarch64, 62: x86_64), with a checksum
    beside it that matches (as a cache shared with another kind of machine would hold)."""
    data = bytearray(path.read_bytes())
    order = "little" if data[5] == 1 else "big"
    if int.from_bytes(data[18:20], order) == machine:
        machine = 62
    data[18:20] = machine.to_bytes(2, order)
    path.write_bytes(bytes(data))
    path.with_name(path.name + ".sha256").write_text(f"{build.sha256_file(path)}  {path.name}\n")
    assert build.cache_problem(path) is None and build.foreign_library(path) is not None


def test_a_kernel_is_cached_under_the_machine_and_the_compiler(cache):
    path = backend.library_path(KERNEL)
    assert path.parent == cache / "kernels" and path.name.startswith(f"{KERNEL}-") and path.suffix == ".so"
    assert build.cache_problem(path) is None and build.foreign_library(path) is None
    again = backend.library_path(KERNEL)
    assert again == path and again.stat().st_mtime_ns == path.stat().st_mtime_ns  # found, not rebuilt


def test_the_cache_is_read_before_a_compiler_is_looked_for(cache, monkeypatch, tmp_path):
    path = backend.library_path(KERNEL)
    no_compiler(monkeypatch, tmp_path)
    assert backend.library_path(KERNEL) == path


def test_without_a_compiler_or_a_cache_the_message_says_what_to_install(cache, monkeypatch, tmp_path):
    no_compiler(monkeypatch, tmp_path)
    with pytest.raises(BuildError, match=r"no C compiler is found; install a C compiler .*microservo build") as err:
        backend.library_path(KERNEL)
    assert "your own prebuilt FMU" in str(err.value)


def test_a_foreign_architecture_library_is_rebuilt_where_a_compiler_is_found(cache):
    path = backend.library_path(KERNEL)
    make_foreign(path)
    with pytest.warns(CacheRepairedWarning, match="built for another machine"):
        again = backend.library_path(KERNEL)
    assert again == path and build.foreign_library(path) is None
    import ctypes

    assert ctypes.CDLL(str(path))["ssd_minima"]  # it loads


def test_a_foreign_architecture_library_is_refused_without_a_compiler(cache, monkeypatch, tmp_path):
    path = backend.library_path(KERNEL)
    make_foreign(path)
    no_compiler(monkeypatch, tmp_path)
    with pytest.raises(BuildError) as err:
        backend.library_path(KERNEL)
    msg = str(err.value)
    assert "was built for another machine" in msg and str(path) in msg and "install a C compiler" in msg


def test_a_library_of_another_platform_is_another_cache_entry(cache, monkeypatch):
    path = backend.library_path(KERNEL)
    monkeypatch.setattr(build, "machine_tag", lambda: "aarch64-linux")
    other = backend.library_path(KERNEL)
    assert other != path and other.exists()


def test_cc_is_honoured_as_a_command_line(cache, monkeypatch, tmp_path):
    gcc = shutil.which("gcc") or shutil.which("cc")
    log = tmp_path / "cc.log"
    wrapper = tmp_path / "mycc"
    wrapper.write_text(f'#!/bin/sh\necho "$@" >> {log}\nexec {gcc} "$@"\n')
    wrapper.chmod(0o755)
    default = backend.library_path(KERNEL)
    monkeypatch.setenv("CC", f"{wrapper} -O0 -DMICROSERVO_CC_TEST=1")
    path = backend.library_path(KERNEL)
    assert path != default  # another compiler identity: another file
    calls = log.read_text().splitlines()
    compile_line = [c for c in calls if "-shared" in c]
    assert compile_line and compile_line[0].startswith("-O0 -DMICROSERVO_CC_TEST=1 ")
    assert any(c.endswith("--version") for c in calls)  # its identity is asked of it


def test_cc_that_is_not_on_path_is_named(monkeypatch):
    monkeypatch.setenv("CC", "no-such-cc-xyz -O2")
    with pytest.raises(BuildError, match=r"\$CC='no-such-cc-xyz -O2' is not on PATH"):
        build.find_compiler()


def test_cache_files_are_readable_by_the_group(cache):
    old = os.umask(0o077)
    try:
        path = backend.library_path(KERNEL)
    finally:
        os.umask(old)
    for f in (path, path.with_name(path.name + ".sha256")):
        mode = stat.S_IMODE(f.stat().st_mode)
        assert mode & stat.S_IRGRP and not mode & stat.S_IROTH, (f, oct(mode))


def _python(*code_or_args, env=None, module=False) -> subprocess.CompletedProcess:
    args = [sys.executable, "-m", "microservo", *code_or_args] if module else [sys.executable, "-c", *code_or_args]
    return subprocess.run(args, capture_output=True, text=True, env=env, timeout=600)


def _env(**kw) -> dict:
    env = dict(os.environ)
    for k, v in kw.items():
        if v is None:
            env.pop(k, None)
        else:
            env[k] = v
    return env


def test_native_off_runs_the_portable_code_everywhere(cache):
    proc = _python("import json; from microservo import native; print(json.dumps(native.prepare()))",
                   env=_env(MICROSERVO_NATIVE="off"))
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert set(report) == set(backend.KERNELS) and all(v == "portable (MICROSERVO_NATIVE=off)" for v in report.values())
    assert not (cache / "kernels").exists()  # nothing was built


def test_a_bad_native_mode_is_one_line_naming_the_variable(cache):
    proc = _python("--version", "--verbose", env=_env(MICROSERVO_NATIVE="fast"), module=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "MICROSERVO_NATIVE='fast' is not allowed; one of auto, off" in proc.stderr


def test_build_without_a_compiler_or_a_cache_says_what_to_install(cache, tmp_path):
    empty = tmp_path / "empty-path"
    empty.mkdir()
    proc = _python("build", env=_env(PATH=str(empty), CC=None), module=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert "install a C compiler" in proc.stderr and "microservo build" in proc.stderr


@pytest.mark.slow
def test_run_works_without_a_compiler_from_a_warm_cache(cache, tmp_path):
    """``microservo build`` on a machine with a compiler, then ``run`` with none: everything from the cache, every
    kernel compiled, and the run's timings.json says so."""
    built = _python("build", env=_env(), module=True)
    assert built.returncode == 0, built.stderr
    assert "7 of 7 kernels compiled" in built.stdout
    empty = tmp_path / "empty-path"
    empty.mkdir()
    out = tmp_path / "run"
    proc = _python("run", "--out", str(out), env=_env(PATH=str(empty), CC=None), module=True)
    assert proc.returncode == 0, proc.stderr
    timings = json.loads((out / "timings.json").read_text())
    assert timings["backends"] == {name: "compiled" for name in backend.KERNELS}
    assert json.loads((out / "summary.json").read_text())["status"] == "ok"


@pytest.mark.slow
def test_your_prebuilt_stage_fmu_runs_without_a_compiler_or_a_cache(piezo_fmu, cache, tmp_path):
    """No compiler and an empty cache: a scenario whose stage is the user's own prebuilt FMU runs the whole job,
    its kernels on the portable code, and says so in one line."""
    from test_own_stage_run import scenario_file

    scenario = scenario_file(tmp_path, piezo_fmu)
    empty = tmp_path / "empty-path"
    empty.mkdir()
    out = tmp_path / "run"
    proc = _python("run", str(scenario), "--out", str(out), env=_env(PATH=str(empty), CC=None), module=True)
    assert proc.returncode == 0, proc.stderr
    assert "0 of 7 kernels compiled" in proc.stderr and "no C compiler, and not in the cache" in proc.stderr
    assert json.loads((out / "summary.json").read_text())["status"] == "ok"
    timings = json.loads((out / "timings.json").read_text())
    assert set(timings["backends"].values()) == {"portable (no C compiler, and not in the cache)"}
    assert not list(cache.glob("**/*.so"))
