"""The files a sweep's scenarios name, sent to a cluster's workers by content: no shared file system needed.

A scenario names files by path (:data:`microservo.cosim.scenario.FILE_KEYS`: its own stage FMU,
its manipulator's FMU, a scene's texture and height map, a calibration). An FMU named by its source
folder travels as the .fmu built from it here, in the sweep's process (through the cache); the
workers then run that build, so they must be machines of this one's kind (architecture, platform). On a Dask cluster the sweep's process reads
each file once and names it by the SHA-256 of its bytes; every task carries, instead of the
paths, ``files``: key -> (hash, the file's suffix). Before the runs are submitted, :func:`ship`
asks every worker which of the hashes it lacks (:func:`missing`) and sends each worker only those
(:func:`store`), which it keeps in its store, ``$MICROSERVO_CACHE_DIR/files/<hash><suffix>``
(default ``~/.cache/microservo/files``): a worker that has a file by hash (from an earlier sweep,
or another path naming the same bytes) is not sent it again. A worker then runs the task
from its store (:func:`localize`); one that lacks a file (it joined the cluster after the
sweep started) returns a row whose error begins with :data:`MISSING`, and the sweep ships the
file again and resubmits the run.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

from microservo.cosim.output.files import atomic_write_bytes
from microservo.cosim.scenario import FILE_KEYS
from microservo.errors import InputError, MicroservoError
from microservo.fmus.build import fmu_file
from microservo.native.build import sha256_file

#: How a run's error starts when its worker lacks a file it was to be sent.
MISSING = "files missing on this worker: "


class FilesMissing(MicroservoError):
    """A task's file is not in this worker's store."""


def store_dir() -> Path:
    """``$MICROSERVO_CACHE_DIR/files`` or ``~/.cache/microservo/files``."""
    env = os.environ.get("MICROSERVO_CACHE_DIR")
    return (Path(env).expanduser() if env else Path.home() / ".cache" / "microservo") / "files"


def task_files(scenario: dict, base_dir: str, hashes: dict) -> dict:
    """``{"section.key": [hash, suffix]}`` of the files ``scenario`` (a task's plain data) names, each hashed
    once per path through ``hashes`` (path -> hash, filled here)."""
    out = {}
    for section, key in FILE_KEYS:
        value = scenario.get(section, {}).get(key)
        if value:
            path = (Path(base_dir) / value).resolve()
            if path not in hashes:
                if path.is_dir():  # an FMU source folder: its build travels (module docstring)
                    built = fmu_file(path)
                    hashes[path] = hashes[built] = sha256_file(built)
                elif not path.is_file():
                    raise InputError(f"{section}.{key} = {value!r}: no such file ({path})")
                else:
                    hashes[path] = sha256_file(path)
            out[f"{section}.{key}"] = [hashes[path], ".fmu" if path.is_dir() else path.suffix]
    return out


def wanted_files(hashes: dict) -> dict:
    """``(hash, suffix) -> path`` of the files hashed by :func:`task_files`: what :func:`ship` sends (a source
    folder's build, not the folder)."""
    return {(d, p.suffix): p for p, d in hashes.items() if not p.is_dir()}


def _path(digest: str, suffix: str) -> Path:
    return store_dir() / f"{digest}{suffix}"


def missing(wanted: list) -> list:
    """On a worker: the ``(hash, suffix)`` pairs of ``wanted`` that its store lacks."""
    return [[d, x] for d, x in wanted if not _path(d, x).is_file()]


def store(blobs: list) -> int:
    """On a worker: keep each ``(hash, suffix, bytes)`` of ``blobs`` in its store (atomically, checked against
    its hash); returns how many were written."""
    for digest, suffix, data in blobs:
        if hashlib.sha256(data).hexdigest() != digest:
            raise MicroservoError(f"a file sent as {digest}{suffix}: its bytes do not have that hash")
        atomic_write_bytes(_path(digest, suffix), data)
    return len(blobs)


def localize(scenario: dict, files: dict) -> dict:
    """``scenario`` (plain data) with every file of ``files`` (:func:`task_files`) at its path in this worker's
    store; raises :class:`FilesMissing` naming those the store lacks."""
    out = {sec: dict(v) if isinstance(v, dict) else v for sec, v in scenario.items()}
    lacking = []
    for name, (digest, suffix) in files.items():
        path = _path(digest, suffix)
        if not path.is_file():
            lacking.append(f"{name} (SHA-256 {digest[:16]})")
        section, key = name.split(".", 1)
        out[section][key] = str(path)
    if lacking:
        raise FilesMissing(MISSING + ", ".join(lacking))
    return out


def ship(client, wanted: dict) -> int:
    """Send every worker of the Dask ``client`` the files of ``wanted`` (:func:`wanted_files`) it lacks; returns
    how many files were sent (counted per worker)."""
    if not wanted:
        return 0
    lacks = client.run(missing, [list(k) for k in sorted(wanted)])
    sent = 0
    data: dict = {}
    for worker, absent in lacks.items():
        if not absent:
            continue
        blobs = []
        for d, x in absent:
            if (d, x) not in data:
                data[(d, x)] = Path(wanted[(d, x)]).read_bytes()
            blobs.append((d, x, data[(d, x)]))
        client.run(store, blobs, workers=[worker])
        sent += len(blobs)
    return sent
