"""``microservo check`` of a task scenario: metrics per phase in a baseline the user owns, and a regression named."""
from __future__ import annotations

import math
import tomllib
from pathlib import Path

import tomli_w

from microservo.analysis import check as ck
from microservo.analysis.cli import main

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "assembly_place_chip.toml"
PHASES = [{"kind": "acquire"}, {"kind": "servo", "name": "fine"}, {"kind": "release", "retract_um": 10.0},
          {"kind": "verify", "name": "verify", "tolerance_um": 0.3}]


def write_task(path: Path, **manipulator_params) -> Path:
    data = tomllib.loads(EXAMPLE.read_text(encoding="utf-8"))
    data["manipulator"]["fmu"] = str(EXAMPLE.parent / data["manipulator"]["fmu"])
    data["manipulator"]["params"].update(manipulator_params)
    data["optics"]["objective"] = "500X"
    data["part"]["start_um"] = [18.0, -12.0, 0.0]
    data["mechanics"]["adhesion_retract_um"] = 0.0
    data["task"] = PHASES
    path.write_text(tomli_w.dumps(data), encoding="utf-8")
    return path


def test_a_task_is_checked_per_phase_and_a_slower_manipulator_fails_on_the_phase_it_slows(tmp_path, capsys):
    rig = write_task(tmp_path / "place.toml")
    base = tmp_path / "baseline.toml"
    assert main(["check", "--update", "--baseline", str(base), str(rig)]) == 0
    rec = ck.load_baseline(base).scenarios["place"]
    m = rec["metrics"]
    assert set(m) == {"task_time_s", "placement_error_um", "placement_height_error_um", "phase.acquire0.time_s",
                      "phase.fine.time_s", "phase.fine.error_um", "phase.release2.time_s", "phase.verify.time_s",
                      "phase.verify.error_um"}
    assert m["placement_error_um"] < 0.3 and m["phase.fine.time_s"] < 0.5 and not math.isnan(m["task_time_s"])
    capsys.readouterr()
    assert main(["check", "--baseline", str(base), str(rig)]) == 0
    capsys.readouterr()
    # a manipulator ten times slower to slew: the servo phase takes longer, and the check says which
    write_task(rig, slew_mm_s_x="0.05 mm/s", slew_mm_s_y="0.05 mm/s")
    assert main(["check", "--baseline", str(base), str(rig)]) == 1
    out = capsys.readouterr().out
    bad = [line for line in out.splitlines() if line.startswith("REGRESSION")]
    assert any("place: phase.fine.time_s regressed" in line for line in bad), out
    assert "changed since the baseline: manipulator.params.slew_mm_s_x" in out
