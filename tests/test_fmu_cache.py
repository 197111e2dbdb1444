"""The FMU cache verifies what it serves: a truncated, emptied, garbage or replaced .fmu, a folder in its place,
or a truncated library in the extraction is rebuilt (said once), never loaded; two builds at once both end whole."""
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from microservo.errors import CacheRepairedWarning
from microservo.fmus import build


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("MICROSERVO_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


def steps(fmu: Path) -> float:
    """x after one 30 Hz period at 1 mm/s, in a child process (a bad library must not crash the tests)."""
    code = ("import sys; from microservo.fmus.stage import StageFMU\n"
            "with StageFMU(fmu=sys.argv[1]) as s: print(s.step(1/30, v_cmd=[1e-3, 0, 0, 0]).x_true[0])")
    proc = subprocess.run([sys.executable, "-c", code, str(fmu)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return float(proc.stdout)


def spoil(fmu: Path, how: str) -> None:
    if how == "truncated":
        data = fmu.read_bytes()
        fmu.write_bytes(data[: len(data) // 2])
    elif how == "empty":
        fmu.write_bytes(b"")
    elif how == "garbage":
        fmu.write_bytes(b"not a zip at all" * 100)
    elif how == "no library":
        with zipfile.ZipFile(fmu) as zin:
            items = [(i, zin.read(i)) for i in zin.infolist() if not i.filename.startswith("binaries/")]
        with zipfile.ZipFile(fmu, "w") as zout:
            for i, data in items:
                zout.writestr(i, data)
    elif how == "truncated library":
        with zipfile.ZipFile(fmu) as zin:
            items = [(i, zin.read(i)) for i in zin.infolist()]
        with zipfile.ZipFile(fmu, "w") as zout:
            for i, data in items:
                zout.writestr(i, data[: len(data) // 3] if i.filename.startswith("binaries/") else data)
    elif how == "folder":
        fmu.unlink()
        fmu.mkdir()
        (fmu / "x").write_text("")


@pytest.mark.slow
@pytest.mark.parametrize("how", ["truncated", "empty", "garbage", "no library", "truncated library", "folder"])
def test_a_spoiled_cache_entry_is_rebuilt_and_said_once(cache, how):
    fmu = build.build_fmu()
    good = steps(fmu)
    spoil(fmu, how)
    assert build.cache_problem(fmu) is not None
    with pytest.warns(CacheRepairedWarning, match=f"the cached {fmu.name}"):
        again = build.build_fmu()
    assert again == fmu and build.cache_problem(fmu) is None and steps(fmu) == good


def test_a_truncated_library_in_the_extraction_is_extracted_again(cache):
    fmu = build.build_fmu()
    good = steps(fmu)
    st = fmu.stat()
    so = next((fmu.with_name(f"{fmu.stem}-{st.st_size}-{st.st_mtime_ns}.d") / "binaries").rglob("*.so"))
    so.write_bytes(so.read_bytes()[:1000])
    assert steps(fmu) == good                     # no SIGBUS: the extraction is checked and redone


def test_the_cli_rebuilds_and_notes_it(cache, capsys):
    from microservo.analysis.cli import main

    fmu = build.build_fmu()
    fmu.write_bytes(b"")
    assert main(["fmu", "build"]) == 0
    out = capsys.readouterr()
    assert out.out.strip() == str(fmu) and "microservo: note: the cached" in out.err and "rebuilt" in out.err


def test_two_builds_at_once_both_end_whole(cache):
    code = "from microservo.fmus.build import build_fmu; print(build_fmu())"
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(2)]
    outs = [p.communicate() for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    paths = {o[0].strip() for o in outs}
    assert len(paths) == 1 and build.cache_problem(Path(paths.pop())) is None
