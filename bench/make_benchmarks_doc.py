"""Run the benchmark scripts in bench/ and write docs/benchmarks.md from what they print.

Run:  python bench/make_benchmarks_doc.py [--only NAME ...] [--quick] [--out PATH]
                                          [--args NAME=ARGS ...] [--timeout S] [--list]

Each ``bench/bench_*.py`` prints its figures beside a baseline it ran in the same process. This
script runs them one after the other, each as a subprocess of the project's interpreter
(``.venv/bin/python`` when it exists, else the one running this script; ``--python`` to choose),
from the repository root, and captures what they print. The document it writes holds a header
(the command that generated it and the machine: platform, CPU, CPU count, Python, numpy, OpenCV
and the other libraries the figures depend on, and ``microservo --version --verbose``) and one
section per script with its command, exit status, wall time and output.

A script that fails, times out or cannot start does not stop the others: its section records the
exit code (or the timeout) and the end of its stderr, and this script exits 1 after writing the
document. The document is replaced atomically (a temporary file beside it, then ``os.replace``), so
an interrupted run leaves the previous one whole.

``--quick`` makes each script short: a script whose argparse has ``--quick`` gets just that;
otherwise each option of :data:`QUICK_OPTIONS` that the script declares is set to its short value
(``--repeats 1``, ``--frames 20`` ...). The options a script declares are read from its source
(its ``add_argument`` calls), never by running it. ``--args NAME=ARGS`` appends arguments of your
own to one script (``--args bench_dfd="--natural ''"``).

Before the benchmarks, ``microservo build`` builds the stage FMU and the C kernels, so no
benchmark times a compilation (``--no-build`` skips it).
"""
from __future__ import annotations

import argparse
import ast
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
REPO = BENCH_DIR.parent
DEFAULT_OUT = REPO / "docs" / "benchmarks.md"

#: The order of the sections (any other bench_*.py follows, by name).
ORDER = ("bench_fmu", "bench_tracker", "bench_render", "bench_servo", "bench_dfd", "bench_natural",
         "bench_sweep", "bench_sweep_scale", "bench_robust", "bench_turned_camera", "bench_task", "bench_main")

#: A script's own quick switch: passed alone when its argparse declares it.
QUICK_FLAG = "--quick"
#: Otherwise, with ``--quick``: each of these options that a script declares, set to its short value.
QUICK_OPTIONS = (
    ("--repeats", "1"),
    ("--timing-runs", "1"),
    ("--frames", "20"),
    ("--runs", "16"),
    ("--seeds", "1"),
)

#: Lines of a failed script's stderr kept in the document.
STDERR_TAIL_LINES = 60

#: What the project's docs must not contain; a match in a script's output is reported (not changed).
_FORBIDDEN = re.compile(r"issue [0-9]+|(first|second|third|fourth|fifth|sixth|seventh|eighth) pass", re.I)

_MACHINE_SNIPPET = r"""
import json, os, platform, sys
info = {
    "platform": platform.platform(),
    "machine": platform.machine(),
    "python": f"{platform.python_version()} ({platform.python_implementation()})",
    "executable": sys.executable,
    "cpu_count": os.cpu_count(),
}
try:
    info["cpus_usable"] = len(os.sched_getaffinity(0))
except (AttributeError, OSError):
    pass
cpu = ""
try:
    with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
        for line in f:
            if line.lower().startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
except OSError:
    pass
info["cpu"] = cpu or platform.processor() or "unknown"
versions = {}
for label, module in (("numpy", "numpy"), ("OpenCV", "cv2"), ("SciPy", "scipy"), ("fmpy", "fmpy"),
                      ("python-control", "control"), ("microservo", "microservo")):
    try:
        mod = __import__(module)
        versions[label] = str(getattr(mod, "__version__", "unknown"))
    except Exception as exc:  # noqa: BLE001 - a missing library is reported, not fatal
        versions[label] = f"not importable ({type(exc).__name__})"
info["versions"] = versions
print(json.dumps(info))
"""


@dataclass
class Bench:
    name: str                  # "bench_fmu"
    path: Path
    description: str
    options: frozenset[str]    # the --options its argparse declares

    def args(self, quick: bool, extra: list[str]) -> list[str]:
        out: list[str] = []
        if quick:
            if QUICK_FLAG in self.options:
                out.append(QUICK_FLAG)
            else:
                for opt, value in QUICK_OPTIONS:
                    if opt in self.options:
                        out += [opt, value]
        return out + extra


@dataclass
class Result:
    bench: Bench
    argv: list[str]
    status: str                # "ok", "failed", "timeout", "error"
    returncode: int | None = None
    seconds: float = 0.0
    stdout: str = ""
    stderr: str = ""
    note: str = ""
    forbidden: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------- discovery

def _declared_options(source: str) -> frozenset[str]:
    """The ``--long`` option strings of every ``add_argument`` call in a script's source."""
    try:
        tree = ast.parse(source)
    except SyntaxError:
        return frozenset(re.findall(r"add_argument\(\s*[\"'](--[\w-]+)", source))
    found = set()
    for node in ast.walk(tree):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                and node.func.attr == "add_argument"):
            for arg in node.args:
                if isinstance(arg, ast.Constant) and isinstance(arg.value, str) and arg.value.startswith("--"):
                    found.add(arg.value)
    return frozenset(found)


def _description(source: str) -> str:
    try:
        doc = ast.get_docstring(ast.parse(source)) or ""
    except SyntaxError:
        doc = ""
    first = doc.strip().split("\n\n")[0] if doc.strip() else ""
    return " ".join(first.split())


def discover() -> list[Bench]:
    benches = []
    for path in BENCH_DIR.glob("bench_*.py"):
        try:
            source = path.read_text(encoding="utf-8")
        except OSError:
            source = ""
        benches.append(Bench(path.stem, path, _description(source), _declared_options(source)))
    rank = {name: i for i, name in enumerate(ORDER)}
    benches.sort(key=lambda b: (rank.get(b.name, len(ORDER)), b.name))
    return benches


def _normalize(name: str) -> str:
    stem = Path(name).name
    if stem.endswith(".py"):
        stem = stem[:-3]
    return stem if stem.startswith("bench_") else f"bench_{stem}"


# --------------------------------------------------------------------------- running

def _display(path: str | Path) -> str:
    p = Path(path)
    if not p.is_absolute():
        return str(p)
    rel = os.path.relpath(os.path.abspath(p), REPO)
    return str(p) if rel.startswith("..") else rel


def _kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def run_command(argv: list[str], timeout: float | None) -> tuple[str, int | None, float, str, str]:
    """Run ``argv`` from the repository root in its own process group; (status, code, s, out, err)."""
    start = time.perf_counter()
    try:
        proc = subprocess.Popen(argv, cwd=REPO, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, errors="replace",
                                start_new_session=True)
    except OSError as exc:
        return "error", None, 0.0, "", f"could not start: {exc}"
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        _kill_group(proc)
        out, err = proc.communicate()
        return "timeout", proc.returncode, time.perf_counter() - start, out, err
    except BaseException:          # Ctrl-C: take the script's whole group with us
        _kill_group(proc)
        proc.wait()
        raise
    finally:
        if proc.poll() is None:
            _kill_group(proc)
            proc.wait()
    seconds = time.perf_counter() - start
    return ("ok" if proc.returncode == 0 else "failed"), proc.returncode, seconds, out, err


def run_bench(bench: Bench, python: str, args: list[str], timeout: float | None) -> Result:
    argv = [python, str(bench.path), *args]
    status, code, seconds, out, err = run_command(argv, timeout)
    res = Result(bench, argv, status, code, seconds, out, err)
    if status == "timeout":
        res.note = f"timed out after {timeout:g} s and was killed"
    elif status == "failed":
        res.note = f"failed with exit code {code}"
    elif status == "error":
        res.note = err.strip()
    res.forbidden = [line for line in out.splitlines() if _FORBIDDEN.search(line)]
    return res


def machine_info(python: str) -> dict:
    status, code, _, out, err = run_command([python, "-c", _MACHINE_SNIPPET], timeout=300)
    if status == "ok":
        try:
            return json.loads(out.strip().splitlines()[-1])
        except (ValueError, IndexError):
            pass
    return {"error": f"could not ask {python} ({status}, exit {code}): {err.strip()[-500:]}"}


# --------------------------------------------------------------------------- the document

def _fence(text: str) -> str:
    longest = max((len(m) for m in re.findall(r"`+", text)), default=0)
    return "`" * max(3, longest + 1)


def _block(text: str) -> list[str]:
    text = text.rstrip("\n") or "(no output)"
    fence = _fence(text)
    return [f"{fence}text", text, fence]


def _cmd(argv: list[str]) -> str:
    return shlex.join([_display(argv[0]), _display(argv[1]), *argv[2:]])


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def render(results: list[Result], command: str, info: dict, build: tuple[str, int | None, str] | None,
           verbose_version: tuple[str, int | None, str, str] | None, quick: bool) -> str:
    lines = [
        "# Benchmarks",
        "",
        f"This page is generated by `{command}`; do not edit it by hand, run that command again.",
        "Each script in `bench/` prints its figures beside a baseline it ran in the same process on",
        "the same machine, so compare a figure with its baseline rather than with figures from another",
        "machine. The machine's other work changes the figures; the baselines change with them.",
    ]
    if quick:
        lines += ["", "These are short runs (`--quick`): fewer repeats and frames than the scripts' defaults."]
    lines += ["", "## Machine", ""]
    if "error" in info:
        lines += [info["error"]]
    else:
        cpus = str(info.get("cpu_count"))
        if "cpus_usable" in info and info["cpus_usable"] != info.get("cpu_count"):
            cpus += f" ({info['cpus_usable']} usable by the benchmarks)"
        rows = [("platform", info.get("platform", "")), ("CPU", info.get("cpu", "")), ("CPUs", cpus),
                ("Python", info.get("python", ""))]
        rows += list(info.get("versions", {}).items())
        native = os.environ.get("MICROSERVO_NATIVE")
        rows.append(("MICROSERVO_NATIVE", native if native is not None else "unset (auto)"))
        lines += ["| | |", "|---|---|"] + [f"| {_cell(k)} | {_cell(str(v))} |" for k, v in rows]
    if build is not None and build[0] != "ok":
        status, code, err = build
        lines += ["", f"`microservo build` did not succeed ({status}, exit code {code}); the first"
                      " benchmark may include a compilation. The end of its stderr:", ""]
        lines += _block("\n".join(err.splitlines()[-STDERR_TAIL_LINES:]))
    if verbose_version is not None:
        status, code, out, err = verbose_version
        lines += ["", "### `microservo --version --verbose`", ""]
        if status == "ok":
            lines += _block(out)
        else:
            lines += [f"It did not succeed ({status}, exit code {code}):", ""]
            lines += _block("\n".join((out + err).splitlines()[-STDERR_TAIL_LINES:]))
    lines += ["", "## Summary", "", "| script | what it measures | status | wall time |", "|---|---|---|---|"]
    for r in results:
        status = "ok" if r.status == "ok" else r.note
        lines.append(f"| `{r.bench.path.name}` | {_cell(r.bench.description)} | {_cell(status)} | {r.seconds:.1f} s |")
    for r in results:
        lines += ["", f"## {r.bench.path.name}", ""]
        if r.bench.description:
            lines += [r.bench.description, ""]
        outcome = "exit code 0" if r.status == "ok" else r.note
        lines += [f"`{_cmd(r.argv)}`: {outcome}, {r.seconds:.1f} s.", ""]
        lines += _block(r.stdout)
        if r.status != "ok" and r.stderr.strip():
            tail = r.stderr.rstrip("\n").splitlines()[-STDERR_TAIL_LINES:]
            lines += ["", f"The end of its stderr (last {len(tail)} lines):", ""]
            lines += _block("\n".join(tail))
    return "\n".join(lines) + "\n"


def write_atomically(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


# --------------------------------------------------------------------------- command line

def _default_python() -> str:
    venv = REPO / ".venv" / "bin" / "python"
    return str(venv) if venv.exists() else sys.executable


def _parse_extra(items: list[str], known: set[str], ap: argparse.ArgumentParser) -> dict[str, list[str]]:
    extra: dict[str, list[str]] = {}
    for item in items:
        name, sep, args = item.partition("=")
        if not sep:
            ap.error(f"--args {item!r}: give NAME=ARGS, e.g. --args bench_dfd=\"--natural ''\"")
        bench = _normalize(name)
        if bench not in known:
            ap.error(f"--args {item!r}: no bench/{bench}.py; the scripts are {', '.join(sorted(known))}")
        try:
            extra.setdefault(bench, []).extend(shlex.split(args))
        except ValueError as exc:
            ap.error(f"--args {item!r}: {exc}")
    return extra


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", action="extend", metavar="NAME", default=[],
                    help="run only these scripts (bench_fmu, fmu or bench_fmu.py; repeatable)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="the document to write (default docs/benchmarks.md)")
    ap.add_argument("--quick", action="store_true",
                    help="short runs: each script's --quick, else its --repeats 1, --frames 20 ... where it has them")
    ap.add_argument("--args", action="append", default=[], metavar="NAME=ARGS",
                    help="extra arguments for one script, shell-quoted (repeatable)")
    ap.add_argument("--python", default=_default_python(),
                    help="the interpreter the scripts run with (default .venv/bin/python, else this one)")
    ap.add_argument("--timeout", type=float, default=3600.0, metavar="S",
                    help="seconds a script may run before it is killed and recorded as timed out (default 3600)")
    ap.add_argument("--no-build", action="store_true", help="do not run `microservo build` first")
    ap.add_argument("--list", action="store_true", help="print the commands that would run, and run nothing")
    args = ap.parse_args(argv)

    benches = discover()
    known = {b.name for b in benches}
    if args.only:
        wanted = [_normalize(n) for n in args.only]
        unknown = [n for n in wanted if n not in known]
        if unknown:
            ap.error(f"--only: no bench/{unknown[0]}.py; the scripts are {', '.join(b.name for b in benches)}")
        benches = [b for b in benches if b.name in set(wanted)]
    if not benches:
        ap.error(f"no bench_*.py in {BENCH_DIR}")
    extra = _parse_extra(args.args, known, ap)
    timeout = args.timeout if args.timeout > 0 else None
    plans = [(b, b.args(args.quick, extra.get(b.name, []))) for b in benches]

    if args.list:
        for b, bargs in plans:
            print(_cmd([args.python, str(b.path), *bargs]))
            if b.description:
                print(f"    {b.description}")
        return 0

    command = shlex.join(["python", "bench/make_benchmarks_doc.py", *argv])
    print(f"machine: asking {args.python}", file=sys.stderr)
    info = machine_info(args.python)
    build = None
    if not args.no_build:
        print("building: microservo build", file=sys.stderr)
        status, code, _, _, err = run_command([args.python, "-m", "microservo", "build"], timeout)
        build = (status, code, err)
        if status != "ok":
            print(f"  microservo build: {status} (exit {code}); going on", file=sys.stderr)
    status, code, _, out, err = run_command([args.python, "-m", "microservo", "--version", "--verbose"], 600)
    verbose_version = (status, code, out, err)

    results = []
    for i, (b, bargs) in enumerate(plans, 1):
        print(f"[{i}/{len(plans)}] {_cmd([args.python, str(b.path), *bargs])}", file=sys.stderr, flush=True)
        res = run_bench(b, args.python, bargs, timeout)
        print(f"  {res.status if res.status == 'ok' else res.note}, {res.seconds:.1f} s", file=sys.stderr, flush=True)
        for line in res.forbidden:
            print(f"  warning: {b.path.name} printed a line the docs must not hold: {line.strip()!r}",
                  file=sys.stderr)
        results.append(res)

    write_atomically(args.out, render(results, command, info, build, verbose_version, args.quick))
    failed = [r for r in results if r.status != "ok"]
    print(f"wrote {args.out} ({len(results) - len(failed)} of {len(results)} scripts ok)", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
