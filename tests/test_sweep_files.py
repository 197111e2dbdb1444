"""A sweep's files by content: hashed once per path, stored by hash on a worker, a task's paths pointed at the store."""
import hashlib

import pytest

from microservo.cosim.batch import files
from microservo.errors import InputError, MicroservoError


@pytest.fixture()
def store(tmp_path, monkeypatch):
    monkeypatch.setenv("MICROSERVO_CACHE_DIR", str(tmp_path / "worker_cache"))
    return tmp_path / "worker_cache" / "files"


def test_files_are_named_by_hash_once_per_path_and_the_same_bytes_once(tmp_path, store):
    (tmp_path / "a.png").write_bytes(b"texture")
    (tmp_path / "b.png").write_bytes(b"texture")  # the same bytes under another name
    (tmp_path / "cal.json").write_bytes(b"{}")
    digest = hashlib.sha256(b"texture").hexdigest()
    hashes: dict = {}
    one = files.task_files({"scene": {"image": "a.png", "height_map": ""}, "controller": {"calibration": "cal.json"},
                            "stage": {"fmu": ""}}, str(tmp_path), hashes)
    two = files.task_files({"scene": {"image": str(tmp_path / "b.png")}}, "/elsewhere", hashes)
    assert one == {"scene.image": [digest, ".png"], "controller.calibration": [hashlib.sha256(b"{}").hexdigest(), ".json"]}
    assert two == {"scene.image": [digest, ".png"]}
    wanted = files.wanted_files(hashes)
    assert len(hashes) == 3 and len(wanted) == 2 and (digest, ".png") in wanted
    with pytest.raises(InputError, match=r"scene.image = 'nope.png': no such file"):
        files.task_files({"scene": {"image": "nope.png"}}, str(tmp_path), hashes)


def test_a_worker_stores_what_it_lacks_and_runs_from_its_store(store):
    digest = hashlib.sha256(b"texture").hexdigest()
    pairs = [[digest, ".png"]]
    assert files.missing(pairs) == pairs
    task = {"scene": {"image": "/client/only/part.png", "name": "image"}, "run": {"seed": 3}}
    with pytest.raises(files.FilesMissing, match=r"^files missing on this worker: scene.image \(SHA-256 "):
        files.localize(task, {"scene.image": [digest, ".png"]})
    with pytest.raises(MicroservoError, match="do not have that hash"):
        files.store([(digest, ".png", b"other bytes")])
    assert files.missing(pairs) == pairs
    assert files.store([(digest, ".png", b"texture")]) == 1
    assert files.missing(pairs) == []
    local = files.localize(task, {"scene.image": [digest, ".png"]})
    assert local["scene"] == {"image": str(store / f"{digest}.png"), "name": "image"} and local["run"] == {"seed": 3}
    assert task["scene"]["image"] == "/client/only/part.png"  # the task itself unchanged
    assert (store / f"{digest}.png").read_bytes() == b"texture"
