"""A design search: the Q (and deadband) that settles fastest under stated robustness constraints, confirmed by co-simulation.

The search runs on the linear model (eq. 15 closed by eq. 17 with the stage model,
:mod:`microservo.analysis.robust`): for each objective, each Q of a log-spaced grid (the
scenario's ``l`` held; with the image-space weight and a scalar Q the gain depends only on
``g = T^2 q / (T^2 q + l)``, so searching Q at a fixed l searches every (Q, l)) is kept when

* the loop is stable and its predicted step overshoots at most ``max_overshoot_pct``;
* its smallest per-axis disk margin is at least ``min_disk_margin``;
* it stays stable at every corner of the calibration-error box (uniform scale in
  ``scale_box``, rotation within ``+-rotation_deg``) at the smallest and the largest extra delay
  of ``extra_delay_frames`` (on top of the scenario's own delay).

Among those kept, the fastest predicted settling wins (settling times fall on frames, so ties go
to the larger disk margin). The best ``top`` candidates and Table 1's hand-tuned Q are then
co-simulated with seeds through the sweep engine (:func:`microservo.cosim.batch.sweep.run_sweep`,
one point per candidate, ``seeds`` repeats), optionally at several deadbands; the confirmed
design is the candidate whose runs all end "ok" with the smallest median co-simulated settling
time and an overshoot within the limit.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from microservo.analysis import models, robust
from microservo.analysis.design import DesignInputs, design_from_scenario, design_matrices
from microservo.analysis.design_stage import stage_for
from microservo.cosim import scenario as scenario_mod
from microservo.cosim.batch import spec as sweep_spec
from microservo.cosim.batch.results import RESULTS_FILE, Results
from microservo.cosim.batch.sweep import run_sweep
from microservo.cosim.paper_table import TABLE1_Q
from microservo.cosim.scenario import CUSTOM_Q
from microservo.errors import InputError

#: Q grid of the search (1/px^2): log-spaced from Q_LOW to Q_HIGH.
Q_LOW, Q_HIGH, Q_POINTS = 1.0, 1e4, 81


@dataclass(frozen=True)
class Constraints:
    """What a design must meet (module docstring)."""

    max_overshoot_pct: float = 5.0
    min_disk_margin: float = 0.5
    scale_box: tuple = (0.8, 1.25)
    rotation_deg: float = 10.0
    extra_delay_frames: tuple = (0.0, 0.5)

    def check(self) -> None:
        lo, hi = self.scale_box
        if not (0 < lo <= 1.0 <= hi < math.inf):
            raise InputError(f"--scale-box {lo}:{hi}: must be LO:HI with 0 < LO <= 1 <= HI (a uniform scale error)")
        if not 0.0 <= self.rotation_deg < 180.0:
            raise InputError(f"--rotation-deg {self.rotation_deg}: must be in [0, 180) deg")
        a, b = self.extra_delay_frames
        if not 0.0 <= a <= b <= 30.0:
            raise InputError(f"--extra-delay-frames {a}:{b}: must be LO:HI frames with 0 <= LO <= HI <= 30")
        if not (self.max_overshoot_pct >= 0 and 0 <= self.min_disk_margin < 2.0):
            raise InputError(f"--max-overshoot {self.max_overshoot_pct} / --min-disk-margin {self.min_disk_margin}: "
                             "overshoot >= 0 %, disk margin in [0, 2)")


def evaluate(design: DesignInputs, stage, c: Constraints) -> dict:
    """The linear figures of one design and whether it meets ``c`` (with the reason when it does not)."""
    loop = robust.Loop.of(design, stage)
    sys = loop.system()
    rho = float(np.max(np.abs(sys.poles()), initial=0.0))
    row = {"q_per_px2": float(np.asarray(design.q, dtype=float)), "spectral_radius": rho,
           "settling_time_s": None, "overshoot_pct": None, "disk_margin": None, "robust": False, "meets": False}
    mats = design_matrices(design)
    T = design.T_s
    row["g"] = float(np.mean(np.real(np.linalg.eigvals(T * mats.K @ mats.J_ctrl))))
    if rho >= 1.0:
        row["why"] = "unstable"
        return row
    ts, over = robust.step_settling(sys, loop.J, T)
    row.update(settling_time_s=ts, overshoot_pct=over)
    disks = [models.disk_margin(models.axis_loop(loop.J, mats.K, T, i, loop.stage, loop.frames))[0]
             for i in range(loop.J.shape[1])]
    row["disk_margin"] = float(min(disks))
    corners = [robust.error_matrix(s, a) for s in c.scale_box for a in (-c.rotation_deg, c.rotation_deg)]
    loops = [robust.Loop.of(design, stage, x * T) for x in sorted(set(c.extra_delay_frames))]
    row["robust"] = all(lp.radius(E) < 1.0 for lp in loops for E in corners)
    why = []
    if ts is None:
        why.append("does not settle")
    if over > c.max_overshoot_pct:
        why.append(f"overshoot {over:.1f} % > {c.max_overshoot_pct:g} %")
    if row["disk_margin"] < c.min_disk_margin:
        why.append(f"disk margin {row['disk_margin']:.3f} < {c.min_disk_margin:g}")
    if not row["robust"]:
        why.append("unstable in the calibration-error box or the delay range")
    row["meets"] = not why
    row["why"] = "; ".join(why) if why else None
    return row


def search_objective(design: DesignInputs, stage, c: Constraints, q_values) -> dict:
    """Every Q of ``q_values`` evaluated (:func:`evaluate`), the feasible ones ranked (module docstring)."""
    rows = [evaluate(design.replace(q=float(q)), stage, c) for q in q_values]
    feasible = sorted((r for r in rows if r["meets"]), key=lambda r: (r["settling_time_s"], -r["disk_margin"]))
    return {"objective": design.objective, "rows": rows, "ranked": [r["q_per_px2"] for r in feasible],
            "best": feasible[0] if feasible else None}


def distinct_candidates(result: dict, top: int) -> list[float]:
    """The best ``top`` feasible Q with distinct predicted settling times (the fastest of each)."""
    out, seen = [], set()
    by_q = {r["q_per_px2"]: r for r in result["rows"]}
    for q in result["ranked"]:
        ts = by_q[q]["settling_time_s"]
        if ts not in seen:
            seen.add(ts)
            out.append(q)
        if len(out) == top:
            break
    return out


def table1_q(objective: str) -> float:
    return float(TABLE1_Q.get(objective, CUSTOM_Q))


def confirm(scenario, points: list[dict], out_dir: Path, seeds: int, workers: int | None = None,
            progress: bool = False, scheduler: str | None = None) -> list[dict]:
    """Co-simulate ``points`` (each ``{"objective", "q", "deadband_px"}``) with ``seeds`` seeds via the sweep engine
    (on ``workers`` and ``scheduler``: :func:`microservo.cosim.batch.executor.open_pool`).

    One zipped grid point per entry; returns per point the statuses and the median, 95th percentile
    and maximum of the co-simulated settling time (s; inf for a run that did not settle) and the
    largest overshoot (%).
    """
    base = scenario.to_dict()
    base["sweep"] = {"repeats": int(seeds), "combine": "zip",
                     "grid": {"optics.objective": [p["objective"] for p in points],
                              "controller.q": [float(p["q"]) for p in points],
                              "controller.deadband_px": [float(p["deadband_px"]) for p in points]}}
    sweep = sweep_spec.from_dict(base, source="microservo design", base_dir=scenario.base_dir)
    run_sweep(sweep, out_dir, workers=workers, scheduler=scheduler, force=True, progress=progress)
    db = Results.open(Path(out_dir) / RESULTS_FILE)
    try:
        rows = db.rows()
    finally:
        db.close()
    out = []
    for i, p in enumerate(points):
        mine = [r for r in rows if r["point"] == i]
        settle = np.array([r["settling_time_s"] for r in mine], dtype=float)
        settle = np.where(np.isnan(settle), np.inf, settle)
        over = np.array([r["overshoot_pct"] for r in mine], dtype=float)
        statuses = [r["status"] for r in mine]
        out.append({**p, "runs": len(mine), "statuses": statuses, "ok_fraction": statuses.count("ok") / max(1, len(mine)),
                    "settling_median_s": _finite(np.median(settle)) if len(settle) else None,
                    "settling_p95_s": _finite(np.percentile(settle, 95)) if len(settle) else None,
                    "settling_max_s": _finite(np.max(settle)) if len(settle) else None,
                    "overshoot_max_pct": _finite(np.nanmax(over)) if np.any(np.isfinite(over)) else None})
    return out


def _finite(v):
    v = float(v)
    return v if math.isfinite(v) else None


def design_search(scenario, objectives, out_dir, constraints: Constraints = Constraints(), q_values=None,
                  top: int = 3, seeds: int = 3, deadbands=None, workers: int | None = None,
                  progress: bool = False, scheduler: str | None = None) -> dict:
    """The search at each objective, the confirmation of its best candidates and Table 1's Q (module docstring).

    Writes the sweep of the confirmation into ``out_dir/confirmation``; returns the JSON-ready
    record: constraints, per objective the searched rows, the candidates with their predicted and
    co-simulated figures, the confirmed design and Table 1's beside it.
    """
    constraints.check()
    if not (isinstance(top, int) and top >= 1 and isinstance(seeds, int) and 1 <= seeds <= 100):
        raise InputError(f"--top {top!r} / --seeds {seeds!r}: whole numbers, top >= 1 and 1 <= seeds <= 100")
    q_values = np.geomspace(Q_LOW, Q_HIGH, Q_POINTS) if q_values is None else np.asarray(q_values, dtype=float)
    deadbands = [float(scenario.controller.deadband_px)] if not deadbands else [float(v) for v in deadbands]
    results, points, stage = {}, [], None
    for name in objectives:
        d = design_from_scenario(scenario, name)
        stage = stage_for(d) if stage is None else stage
        res = search_objective(d, stage, constraints, q_values)
        cands = distinct_candidates(res, top)
        t1 = table1_q(name)
        res["table1"] = evaluate(d.replace(q=t1), stage, constraints)
        res["candidates"] = cands
        results[name] = res
        for q in cands + ([t1] if t1 not in cands else []):
            for db in deadbands:
                points.append({"objective": name, "q": q, "deadband_px": db, "table1": q == t1 and q not in cands})
    confirmed = (confirm(scenario, points, Path(out_dir) / "confirmation", seeds, workers, progress, scheduler)
                 if points else [])
    for name, res in results.items():
        mine = [p for p in confirmed if p["objective"] == name]
        by_q = {r["q_per_px2"]: r for r in res["rows"]}
        for p in mine:
            p["predicted"] = by_q.get(p["q"], res["table1"]) if not p["table1"] else res["table1"]
        ok = [p for p in mine if not p["table1"] and p["ok_fraction"] == 1.0 and p["settling_median_s"] is not None
              and (p["overshoot_max_pct"] or 0.0) <= constraints.max_overshoot_pct]
        ok.sort(key=lambda p: (p["settling_median_s"], -(p["predicted"]["disk_margin"] or 0.0)))
        res["confirmation"] = mine
        res["chosen"] = ok[0] if ok else None
        t1 = [p for p in mine if p["q"] == table1_q(name)]
        res["table1_cosim"] = t1[0] if t1 else None
    return {"constraints": asdict(constraints), "q_grid": [float(q) for q in q_values], "top": top, "seeds": seeds,
            "deadbands_px": deadbands, "l": scenario.controller.l, "objectives": results}


def write_scenarios(scenario, record: dict, out_dir: Path) -> list[Path]:
    """A scenario file per objective with its chosen design (Q, deadband), one `microservo run` accepts."""
    from microservo.cosim.output.files import atomic_write_text

    paths = []
    for name, res in record["objectives"].items():
        ch = res["chosen"]
        if ch is None:
            continue
        sc = scenario.replace(optics__objective=name, controller__q=float(ch["q"]),
                              controller__deadband_px=float(ch["deadband_px"]))
        path = Path(out_dir) / f"design_{name}.toml"
        head = (f"# microservo design: {name}, Q = {ch['q']:.6g} 1/px^2 (Table 1: {table1_q(name):g}), "
                f"predicted settling {ch['predicted']['settling_time_s']} s, co-simulated median "
                f"{ch['settling_median_s']} s over {ch['runs']} seeded runs\n")
        atomic_write_text(path, head + scenario_mod.dumps(sc))
        paths.append(path)
    return paths
