"""What a task leaves behind: its timeline of phases and its per-frame record, frozen at the end."""
from __future__ import annotations

import numpy as np


class TaskFailed(Exception):
    """A phase could not meet its end condition: the task stops there (its record is kept)."""


class PhaseResult:
    """One phase as it ran: start and end (s), objective, whether it met its end condition, its last error
    (px and µm; NaN for a phase without one), what it found (``info``) and its per-frame error trace."""

    def __init__(self, phase, start_s: float, objective: str):
        self.phase, self.start_s, self.objective = phase, float(start_s), objective
        self.end_s = self.settled_s = None
        self.settled, self.message, self.done = False, "", False
        self.error_px = [float("nan")] * 2
        self.error_um = [float("nan")] * 2
        self.info: dict = {}
        self.errors: list = []  # (t_s, |e| µm, prediction misses)

    def trace(self, t_s: float, e_px, e_um, misses: int) -> None:
        if not self.errors:
            self.info.setdefault("start_error_px", [float(v) for v in e_px])
        self.error_px, self.error_um = [float(v) for v in e_px], [float(v) for v in e_um]
        self.errors.append((float(t_s), float(np.hypot(*e_um)), int(misses)))

    def settle(self, t_s: float, e_px, e_um) -> None:
        self.settled_s = float(t_s)
        self.error_px, self.error_um = [float(v) for v in e_px], [float(v) for v in e_um]

    def finish(self, runner, settled: bool, message: str = "") -> None:
        self.end_s, self.settled, self.done = runner.t, bool(settled), True
        self.message = message or self.message
        self.objective_end = runner.objective

    def to_dict(self) -> dict:
        p = self.phase
        return {"name": p.name, "kind": p.kind, "keys": p.keys, "objective": self.objective,
                "objective_end": getattr(self, "objective_end", self.objective), "start_s": self.start_s,
                "end_s": self.end_s, "duration_s": None if self.end_s is None else self.end_s - self.start_s,
                "settled": self.settled, "settled_s": self.settled_s, "error_px": self.error_px,
                "error_um": self.error_um, "frames_with_misses": sum(1 for e in self.errors if e[2] > 0),
                "message": self.message, **({"info": self.info} if self.info else {})}


#: Columns of the per-frame record (``frames``), in µm and s.
FRAME_COLUMNS = ("t_s", "phase", "objective", "measured_error_um", "true_x_um", "true_y_um", "true_z_um",
                 "stage_x_um", "stage_y_um", "stage_z_um", "manip_x_um", "manip_y_um", "manip_z_um", "focus_z_um",
                 "held")


class TaskRecord:
    """The task's record: the phases, every frame's state, the events of the micro-mechanics, the verdict."""

    def __init__(self, scenario):
        self.scenario = scenario
        self.phases: list[PhaseResult] = []
        self.rows: list[tuple] = []
        self.events: list[dict] = []
        self.status, self.message = "running", ""
        self.final_error_um = None
        self.placement_gap_error_um = None

    def true_error_um(self, runner) -> list[float]:
        """The part's true placement error (µm): its centre against its place (x, y), and its lower face's
        height above the target against the gap the last move_z asked for (z)."""
        poses = runner._poses(False)
        dx, dy = (poses.part[:2] - poses.target[:2] - runner.place_m) * 1e6
        gap = poses.part[2] - runner.thickness_m - poses.target[2]
        return [float(dx), float(dy), float((gap - runner.desired_gap_m) * 1e6)]

    def frame(self, runner, phase, measured) -> None:
        st, mn = runner.stage.state(), runner.manip.state()
        true = self.true_error_um(runner)
        self.rows.append((runner.t, "" if phase is None else phase.name, runner.objective,
                          float("nan") if measured is None else float(np.hypot(*measured)), *true,
                          *(st.x_true[:3] * 1e6).tolist(), *(mn.x_true[:3] * 1e6).tolist(), runner.focal * 1e6,
                          bool(runner.held)))

    def event(self, runner, kind: str, text: str) -> None:
        self.events.append({"t_s": runner.t, "kind": kind, "message": text})

    def finish(self, runner, status: str, message: str) -> None:
        self.status, self.message = status, message
        self.final_error_um = self.true_error_um(runner)
        self.total_s = runner.t

    def to_dict(self) -> dict:
        """The timeline as ``task.json`` holds it."""
        total = self.total_s
        share = {p.phase.name: (p.end_s - p.start_s) / total if total else 0.0 for p in self.phases if p.end_s is not None}
        fe = self.final_error_um
        return {"status": self.status, "message": self.message, "seed": self.scenario.run.seed,
                "total_time_s": total, "phases": [p.to_dict() for p in self.phases], "phase_share": share,
                "final_error_um": {"x": fe[0], "y": fe[1], "z": fe[2], "lateral": float(np.hypot(fe[0], fe[1]))},
                "placement_gap_error_um": self.placement_gap_error_um, "events": self.events}
