"""Hostile input through the command line's entry point, in-process (hypothesis).

Every scenario key is fuzzed from the schema itself, so a key added tomorrow is fuzzed the day
it is added; so are the commands' options and input files. The invariant of every case:

* the exit code is 0, 1 or 2, and nothing is a bug report (no traceback);
* exit 2 names the key or the option the case set;
* no case allocates more than :data:`MEMORY_BUDGET_BYTES` of address space beyond what the
  process had, and none takes longer than :data:`TIME_BUDGET_S`;
* no numeric RuntimeWarning (an overflow or invalid value that a user would see printed).

Profiles: ``ci`` (the default: a few hundred cases, under a minute) and ``long`` (thousands,
by hand: ``MICROSERVO_FUZZ=long .venv/bin/python -m pytest tests/test_fuzz.py``).
"""
from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import os
import resource
import signal

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from microservo.analysis.cli import main
from microservo.cosim import scenario as sc_mod

settings.register_profile("ci", max_examples=60, deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
settings.register_profile("long", max_examples=1500, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
PROFILE = os.environ.get("MICROSERVO_FUZZ", "ci")
pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")

#: Address space a case may add to the process, bytes.
MEMORY_BUDGET_BYTES = 3 * 2 ** 30
#: Wall time a case may take, s (a short run: the cases shorten every run to 0.1 s).
TIME_BUDGET_S = 60

KEYS = [f"{sec.name}.{f.name}" for sec in dataclasses.fields(sc_mod.Scenario) if sec.name not in sc_mod.NOT_SECTIONS
        for f in dataclasses.fields(sec.default_factory().__class__)]


class CaseTimeout(BaseException):
    """A case ran past its time budget (BaseException: the CLI's bug handler must not swallow it)."""


def toml(v) -> str:
    """A TOML literal of ``v`` (what `--set key=...` takes)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml(x) for x in v) + "]"
    return "{" + ", ".join(f"{k} = {toml(x)}" for k, x in v.items()) + "}"


scalars = st.one_of(
    st.integers(min_value=-10 ** 30, max_value=10 ** 30),
    st.sampled_from([0, -1, 1, 2, 7, 16, 33, 10 ** 400, 2 ** 63]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-300, 1e300, -1e300, 0.5, 1.5, 1e6, float("nan"), float("inf")]),
    st.booleans(),
    st.text(max_size=12),
    st.sampled_from(["", "x", "20X", "custom", "none", "horizontal", "roi", "full", "fft", "delta", "auto"]),
)
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                         st.dictionaries(st.sampled_from(["x", "y", "a"]), inner,
                                                                         max_size=2)), max_leaves=6)


@contextlib.contextmanager
def budgets():
    """The case's memory and time budgets (address-space limit, an alarm)."""
    with open("/proc/self/status") as f:
        vm_kb = int(next(line for line in f if line.startswith("VmSize:")).split()[1])
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    resource.setrlimit(resource.RLIMIT_AS, (vm_kb * 1024 + MEMORY_BUDGET_BYTES, hard))

    def alarm(signum, frame):
        raise CaseTimeout()

    old = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(TIME_BUDGET_S)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def run_cli(argv) -> tuple[int, str]:
    err = io.StringIO()
    with budgets(), contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse's own usage errors
            rc = exc.code
    return rc, err.getvalue()


def check(rc, err: str, names) -> None:
    assert rc in (0, 1, 2), (rc, err[-2000:])
    assert "Traceback" not in err and "internal error" not in err, err[-3000:]
    if rc == 2 and "usage:" not in err:
        assert any(n in err for n in names), (names, err[-1000:])


@pytest.mark.slow
@settings(settings.get_profile(PROFILE))
@given(key=st.sampled_from(KEYS), value=values)
def test_any_value_of_any_scenario_key(tmp_path_factory, key, value):
    out = tmp_path_factory.mktemp("fz")
    rc, err = run_cli(["run", "--out", str(out / "r"), "--set", f"{key}={toml(value)}",
                       "--set", "run.duration_s=0.1"])
    check(rc, err, [key, key.split(".")[1]])


@pytest.mark.slow
@settings(settings.get_profile(PROFILE))
@given(pairs=st.lists(st.tuples(st.sampled_from(KEYS), values), min_size=2, max_size=3))
def test_combinations_of_keys(tmp_path_factory, pairs):
    out = tmp_path_factory.mktemp("fz")
    argv = ["run", "--out", str(out / "r"), "--set", "run.duration_s=0.1"]
    for k, v in pairs:
        argv += ["--set", f"{k}={toml(v)}"]
    rc, err = run_cli(argv)
    check(rc, err, [k for k, _ in pairs] + [k.split(".")[1] for k, _ in pairs] + ["--set"])


@settings(settings.get_profile(PROFILE))
@given(data=st.one_of(st.binary(max_size=200), st.text(max_size=200).map(str.encode),
                      st.sampled_from([b"\xff\xfe bad", b"[run]\nseed = " + b"9" * 5000,
                                       b"a = " + b"[" * 3000 + b"]" * 3000, b"[stage.params]\n" + b"a." * 1500 + b"b = 1",
                                       b"[run]\nduration_s = 1e400", b"[optics\n"])))
def test_any_bytes_as_a_scenario_file(tmp_path_factory, data):
    d = tmp_path_factory.mktemp("fz")
    (d / "s.toml").write_bytes(data)
    rc, err = run_cli(["run", str(d / "s.toml"), "--out", str(d / "r"), "--set", "run.duration_s=0.1"])
    check(rc, err, [str(d / "s.toml"), "s.toml", "run.", "stage."])


option_values = st.one_of(st.text(max_size=20), st.sampled_from(["", "0", "-1", "nan", "inf", "1e300", "1:2:3",
                                                                 "1e-300:1e300:5", "1:2:3000000000000", "20X,99X",
                                                                 "a,b", "1,1;", ";", "1e9,1e9"]))


@pytest.mark.slow
@settings(settings.get_profile(PROFILE))
@given(option=st.sampled_from(["--q-range", "--objectives", "--sweep-q-factors", "--sweep-l"]), value=option_values)
def test_analyze_options(tmp_path_factory, option, value):
    d = tmp_path_factory.mktemp("fz")
    rc, err = run_cli(["analyze", "--out", str(d / "a"), "--ideal-stage", "--objectives", "100X", option, value])
    check(rc, err, [option])


@settings(settings.get_profile(PROFILE))
@given(option=st.sampled_from(["--z-step-um", "--window", "--objective", "--measure", "--interpolation",
                               "--min-contrast"]), value=option_values)
@pytest.mark.slow
def test_dfd_stack_options(tmp_path_factory, option, value):
    import numpy as np
    import tifffile

    d = tmp_path_factory.mktemp("fz")
    rng = np.random.default_rng(0)
    tifffile.imwrite(d / "stack.tif", rng.integers(0, 255, (4, 32, 32), dtype=np.uint8), photometric="minisblack")
    argv = ["dfd", "--stack", str(d / "stack.tif"), "--out", str(d / "o")]
    argv += [option, value] if option == "--z-step-um" else ["--z-step-um", "1", option, value]
    rc, err = run_cli(argv)
    check(rc, err, [option, "--stack", "stack"])


@settings(settings.get_profile(PROFILE))
@given(features=option_values, out=st.sampled_from(["tracks.csv", "", "."]))
def test_track_options(tmp_path_factory, features, out):
    import numpy as np
    import tifffile

    d = tmp_path_factory.mktemp("fz")
    rng = np.random.default_rng(1)
    tifffile.imwrite(d / "frames.tif", rng.integers(0, 255, (3, 64, 64), dtype=np.uint8), photometric="minisblack")
    rc, err = run_cli(["track", str(d / "frames.tif"), "--features", features, "--out",
                       str(d / out) if out else ""])
    check(rc, err, ["--features", "--out", "feature", "FRAMES"])


@pytest.mark.parametrize("body", [b"\xff\xfe\x00", b"format = 1\n[tolerances.x]\nvalue = nan\n", b"[[[",
                                  b"format = 99\n", b"a = " + b"[" * 3000 + b"]" * 3000])
def test_check_baseline_files(tmp_path, body):
    (tmp_path / "b.toml").write_bytes(body)
    rc, err = run_cli(["check", "--baseline", str(tmp_path / "b.toml")])
    check(rc, err, ["b.toml", "--baseline", "baseline"])
