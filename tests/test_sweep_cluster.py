"""Sweeps on a Dask cluster of separate processes on loopback, as a lab runs one: `dask scheduler` and two
`dask worker` processes started here, each worker in its own folder with its own HOME and cache, and in a
mount namespace of its own (``unshare``) where the folder holding the sweeps' files is an empty tmpfs: the
workers cannot read it, so the files it names reach them by content. One test kills a worker mid-sweep,
one the sweep's own process."""
from __future__ import annotations

import math
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from microservo.cosim.batch import spec
from microservo.cosim.batch.results import RESULTS_FILE, Results
from microservo.cosim.batch.sweep import run_sweep

pytestmark = pytest.mark.slow
distributed = pytest.importorskip("dask.distributed")

DASK = str(Path(sys.executable).with_name("dask"))
START_TIMEOUT_S = 120

TEXTURE_SWEEP = """
[scene]
name = "image"
image = "part.png"
pixel_size_um = 0.5

[run]
duration_s = 0.3
render = "roi"

[sweep]
repeats = 2

[sweep.grid]
"controller.q" = {qs}
"""

PLAIN_SWEEP = """
[run]
duration_s = 0.6
render = "roi"

[sweep]
repeats = 6
accept = ["status.ok_fraction >= 1"]

[sweep.grid]
"controller.q" = [60.0, 75.0, 90.0]
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def table(out: Path) -> dict:
    """id -> row without wall_s (NaN as None, so that rows compare with ==)."""
    with Results.open(out / RESULTS_FILE) as db:
        rows = db.rows()
    return {r["id"]: {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items() if k != "wall_s"}
            for r in rows}


def rows_in(db: Path) -> int:
    if not db.exists():
        return 0
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1) as c:
            return c.execute("SELECT COUNT(*) FROM runs").fetchone()[0]
    except sqlite3.Error:
        return 0


def wait_for(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)


def hiding(folder: Path) -> list | None:
    """The command prefix that runs a command in a mount namespace of its own where ``folder`` is an empty
    tmpfs (``unshare``; a user namespace too where this is not root), or None where that cannot be done here."""
    unshare = shutil.which("unshare")
    if unshare is None:
        return None
    prefix = [unshare, "-m", "--propagation", "private"] + ([] if os.geteuid() == 0 else ["-r"])
    prefix += ["sh", "-c", 'mount -t tmpfs none "$0" && exec "$@"', str(folder)]
    probe = subprocess.run(prefix + ["sh", "-c", f'test ! -e "{folder}/probe"'], capture_output=True, timeout=60)
    return prefix if probe.returncode == 0 else None


class Cluster:
    """A scheduler and workers, each its own process (session) on 127.0.0.1, killed by :meth:`close`."""

    def __init__(self, root: Path):
        self.root = root
        self.procs: list[subprocess.Popen] = []
        self.address = f"tcp://127.0.0.1:{free_port()}"
        (root / "logs").mkdir(parents=True)
        self.files = root / "client"  # where the sweeps' own files are, hidden from the workers
        self.files.mkdir()
        (self.files / "probe").write_text("the workers must not see this")
        self.hide = hiding(self.files)
        self.scheduler = self._start("scheduler", [DASK, "scheduler", "--host", "127.0.0.1", "--port",
                                                   self.address.rsplit(":", 1)[1], "--no-dashboard"], os.environ, None)
        self.client = distributed.Client(self.address, timeout=START_TIMEOUT_S)
        # the workers' cache: a copy of this process's built FMU and kernels (a machine of the same kind), theirs
        from microservo.fmus.stage import StageFMU
        from microservo.native import backend
        from microservo.native.build import cache_dir

        StageFMU().close()
        backend.prepare()
        self.cache_src = cache_dir()

    def _start(self, name: str, cmd: list, env, cwd) -> subprocess.Popen:
        log = open(self.root / "logs" / f"{name}.log", "wb")
        p = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        log.close()
        self.procs.append(p)
        return p

    def add_worker(self, name: str) -> subprocess.Popen:
        """A worker in its own folder, HOME and cache, the sweeps' folder hidden from it (where it can be)."""
        home = self.root / name
        cache = home / "cache"
        shutil.copytree(self.cache_src, cache, ignore=shutil.ignore_patterns("rasters", "files"))
        (home / "work").mkdir()
        env = {k: v for k, v in os.environ.items() if k not in ("MICROSERVO_CACHE_DIR", "HOME", "PWD")}
        env.update(HOME=str(home), MICROSERVO_CACHE_DIR=str(cache))
        n = len(self.client.scheduler_info()["workers"])
        p = self._start(name, (self.hide or []) + [DASK, "worker", self.address, "--nthreads", "1", "--no-nanny", "--no-dashboard",
                               "--host", "127.0.0.1", "--name", name, "--local-directory", str(home / "dask"),
                               "--death-timeout", "60"], env, home / "work")
        self.client.wait_for_workers(n + 1, timeout=START_TIMEOUT_S)
        return p

    def pids(self) -> dict:
        """Worker address -> its process id."""
        return self.client.run(os.getpid)

    def close(self) -> None:
        try:
            self.client.close(timeout=10)
        finally:
            for p in self.procs:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(timeout=30)


@pytest.fixture(scope="module")
def cluster():
    root = Path(tempfile.mkdtemp(prefix="microservo-cluster."))
    c = None
    try:
        c = Cluster(root / "c")
        c.add_worker("w0")
        c.add_worker("w1")
        yield c
    finally:
        if c is not None:
            c.close()
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    """The plain sweep (18 runs) and its table from the local pool."""
    d = tmp_path_factory.mktemp("plain")
    f = d / "plain.toml"
    f.write_text(PLAIN_SWEEP)
    sw = spec.load(f)
    run_sweep(sw, d / "local", workers=2)
    return f, sw, table(d / "local")


def texture_sweep(folder: Path, corner: int = 0, qs: str = "[60.0, 90.0]"):
    """A sweep file in ``folder`` naming a texture beside it (its corner pixel ``corner``: other bytes, the same
    runs): the loaded sweep."""
    import cv2

    folder.mkdir()
    rng = np.random.default_rng(5)
    tex = np.clip(cv2.GaussianBlur(rng.uniform(0, 255, (600, 800)).astype(np.float32), (0, 0), 2.0), 0, 255)
    tex[0, 0] = corner
    cv2.imwrite(str(folder / "part.png"), tex.astype(np.uint8))
    f = folder / "texture.toml"
    f.write_text(TEXTURE_SWEEP.format(qs=qs))
    return spec.load(f)


def test_workers_that_cannot_read_the_sweeps_folder_run_its_files_sent_by_content(cluster, tmp_path):
    if cluster.hide is None:
        pytest.skip("no mount namespace here (unshare) to hide the sweep's folder from the workers")
    folder = cluster.files / "mine"
    sw = texture_sweep(folder)
    assert (cluster.files / "probe").is_file() and (folder / "part.png").is_file()
    assert not any(cluster.client.run(os.path.exists, str(cluster.files / "probe")).values())
    assert not any(cluster.client.run(os.access, str(folder / "part.png"), os.R_OK).values())
    assert set(cluster.client.run(os.getcwd).values()) == {str(cluster.root / w / "work") for w in ("w0", "w1")}
    run_sweep(sw, tmp_path / "local", workers=2)
    done = run_sweep(sw, tmp_path / "cluster", scheduler=cluster.address)
    assert (done.ran, done.failed, done.files_sent) == (4, 0, 2)  # one texture, to each of the 2 workers
    assert table(tmp_path / "cluster") == table(tmp_path / "local")
    assert {r["status"] for r in table(tmp_path / "local").values()} == {"ok"}
    # another sweep naming the same bytes (a copy, under another name): the workers have them by hash
    shutil.copy(folder / "part.png", folder / "copy.png")
    f2 = folder / "again.toml"
    f2.write_text(TEXTURE_SWEEP.format(qs="[75.0]").replace('"part.png"', '"copy.png"'))
    again = run_sweep(spec.load(f2), tmp_path / "again", scheduler=cluster.address)
    assert (again.ran, again.failed, again.files_sent) == (2, 0, 0)


def test_a_worker_killed_mid_sweep_leaves_every_run_once_in_the_table(cluster, plain, tmp_path):
    _, sw, local = plain
    out = tmp_path / "killed_worker"
    result: dict = {}

    def sweep():
        try:
            result["done"] = run_sweep(sw, out, scheduler=cluster.address)
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            result["error"] = exc

    t = threading.Thread(target=sweep, daemon=True)
    t.start()
    wait_for(lambda: rows_in(out / RESULTS_FILE) >= 3 or not t.is_alive(), START_TIMEOUT_S, "3 rows")
    processing = cluster.client.processing()
    busy = [w for w, keys in processing.items() if keys]
    assert busy and t.is_alive(), (processing, result)
    pid = cluster.pids()[busy[0]]
    os.kill(pid, signal.SIGKILL)
    killed_at = rows_in(out / RESULTS_FILE)
    t.join(timeout=300)
    assert not t.is_alive() and "error" not in result, result
    done = result["done"]
    assert killed_at < len(sw.runs) == done.ran and done.failed == 0
    assert len(cluster.client.scheduler_info()["workers"]) == 1
    rows = table(out)
    with sqlite3.connect(out / RESULTS_FILE) as c:
        assert c.execute("SELECT COUNT(*), COUNT(DISTINCT id) FROM runs").fetchone() == (len(sw.runs),) * 2
    assert rows == local
    cluster.add_worker("w2")  # two workers again for what follows


def test_the_sweep_process_killed_mid_sweep_resumes_on_the_cluster(cluster, plain, tmp_path):
    f, sw, local = plain
    out = tmp_path / "killed_sweep"
    cmd = [sys.executable, "-m", "microservo", "sweep", str(f), "--out", str(out), "--scheduler", cluster.address]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        wait_for(lambda: rows_in(out / RESULTS_FILE) >= 3 or proc.poll() is not None, START_TIMEOUT_S, "3 rows")
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        assert proc.returncode == -signal.SIGKILL, proc.stderr.read()
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    n = rows_in(out / RESULTS_FILE)
    assert 3 <= n < len(sw.runs)
    resumed = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert f"{len(sw.runs)} runs ({n} already done, {len(sw.runs) - n} run now" in resumed.stdout
    assert table(out) == local


def test_a_worker_lacking_a_file_gets_it_and_its_run_again(cluster, tmp_path, monkeypatch):
    """As a worker that joined after the sweep sent its files: here no worker is sent them up front."""
    from microservo.cosim.batch import files

    if cluster.hide is None:
        pytest.skip("no mount namespace here (unshare) to hide the sweep's folder from the workers")
    sw = texture_sweep(cluster.files / "late", corner=255)  # bytes no worker has
    real_ship, calls = files.ship, []

    def ship_later(client, wanted):
        calls.append(len(wanted))
        return 0 if len(calls) == 1 else real_ship(client, wanted)

    monkeypatch.setattr(files, "ship", ship_later)
    done = run_sweep(sw, tmp_path / "late", scheduler=cluster.address)
    rows = table(tmp_path / "late")
    assert (done.ran, done.failed, done.files_sent) == (4, 0, 2) and len(calls) >= 2, [r["error"] for r in rows.values()]
    assert len(rows) == 4 and {r["status"] for r in rows.values()} == {"ok"}
    monkeypatch.undo()
    run_sweep(sw, tmp_path / "local", workers=2)
    assert rows == table(tmp_path / "local")
