"""``microservo paper --out DIR``: the paper's experiments reproduced (Table 1, Figures 5 and 6).

The 50-pixel step at the four objectives with Table 1's gains, each repeated
with ``--repeats`` seeds for repeatability; every other setting is the
scenario default, the same for all four objectives (nothing tuned per objective).
Writes DIR/paper.json, DIR/figure5_step_responses.png and, per objective and
seed, the run's own files under DIR/runs/<objective>/seed<k>/.

Figure 6 (:func:`microservo.cosim.experiments.figure6.dfd_experiment`, ``--dfd-repeats`` seeded stacks; 0 skips it): depth
from focus of the file serration at 100X in steps of Δ, into DIR/dfd/ and
paper.json["dfd"] beside the paper's ≈8 µm repeatability (``--set`` does not apply to it).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from microservo.errors import InputError

OBJECTIVES = ("20X", "100X", "200X", "500X")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("paper", help="reproduce the paper: Table 1, Figures 5 and 6 (the main job)",
                       description="The paper's visual-servo experiment: a 50 px step at 20X, 100X, 200X and 500X "
                                   "with Table 1's Q, repeated with seeds; prints paper vs measured side by side.")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--repeats", type=int, default=5, help="seeded repeats per objective for repeatability (default 5)")
    p.add_argument("--objectives", default=",".join(OBJECTIVES), help="comma-separated subset, e.g. 20X,500X")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key for every servo run (e.g. controller.latency_frames=1)")
    p.add_argument("--dfd-repeats", type=int, default=5, metavar="N",
                   help="seeded focal stacks for Figure 6 (depth from focus, repeatability); 0 skips it (default 5)")
    p.set_defaults(func=handle)


def parse_objectives(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in OBJECTIVES]
    if bad or not names:
        raise InputError(f"--objectives {text!r}: unknown objective(s) {bad}; known: {', '.join(OBJECTIVES)}")
    return names


def servo_experiment(out: Path, objectives, repeats: int, overrides=(), progress: bool = False) -> list[dict]:
    """Run the step at each objective ``repeats`` times; returns one record per objective."""
    from microservo.analysis.cli.run import execute, load_scenario
    from microservo.cosim.loop.master import build_optics
    from microservo.cosim.metrics import repeatability
    from microservo.cosim.paper_table import PAPER_SETTLING_TIME_S, TABLE1

    if repeats < 1:
        raise InputError(f"--repeats {repeats}: must be at least 1")
    records = []
    jobs = [(o, k) for o in objectives for k in range(repeats)]
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(jobs), unit="run", desc="paper")
    for obj in objectives:
        summaries = []
        for k in range(repeats):
            sc = load_scenario(None, [f"optics.objective={obj}", f"run.seed={k + 1}", *overrides])
            summaries.append(execute(sc, out / "runs" / obj / f"seed{k + 1}", progress=False))
            if bar is not None:
                bar.update(1)
        optics = build_optics(sc)
        finals = np.array([s["final_true_position_um"] for s in summaries])
        settle = np.array([s["settling_time_s"] if s["settling_time_s"] is not None else np.nan for s in summaries],
                          dtype=float)
        paper = TABLE1[obj]
        records.append({
            "objective": obj,
            "numerical_aperture": optics.numerical_aperture,
            "resolution_um": optics.resolution_m * 1e6,
            "depth_of_field_um": optics.depth_of_field_m * 1e6,
            "gain_q": sc.q_value,
            "step_px": summaries[0]["step_px"],
            "step_um": summaries[0]["step_um"],
            "settling_time_s": float(np.median(settle)),
            "settling_time_s_all": settle.tolist(),
            "overshoot_pct": float(np.max([s["overshoot_pct"] for s in summaries])),
            "steady_state_error_um": float(np.max([s["steady_state_error_um"] for s in summaries])),
            "repeatability_um": repeatability(finals),
            "statuses": [s["status"] for s in summaries],
            "seeds": list(range(1, repeats + 1)),
            "paper": {**paper, "settling_time_s": PAPER_SETTLING_TIME_S},
        })
    if bar is not None:
        bar.close()
    return records


def plot_figure5(out: Path, objectives) -> Path:
    """Figure 5-like: the four step responses (seed 1) on one axes, in px."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from microservo.cosim.output.files import save_figure

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for i, obj in enumerate(objectives):
        rows = list(csv.DictReader(open(out / "runs" / obj / "seed1" / "vision.csv")))
        t = np.array(sorted({float(r["t_s"]) for r in rows}))
        ex = np.array([[float(r["error_x_px"]) for r in rows if float(r["t_s"]) == tk] for tk in t])
        y = 50.0 + np.nanmean(ex, axis=1)
        ax.plot(t, y, "-o", ms=3, color=f"C{i}", label=obj)
    ax.axhspan(49, 51, color="0.88", label="±1 px (2 %, the deadband)")
    ax.axvline(0.1, color="k", ls=":", label="paper: ≈0.1 s")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("feature displacement [px]")
    ax.set_title("50 px step at four objectives (cf. the paper's Figure 5)")
    ax.grid(True, alpha=0.4)
    ax.legend(fontsize=8, loc="lower right")
    return save_figure(fig, out / "figure5_step_responses.png")


def table(records) -> str:
    from microservo.cosim.output.terminal import format_table

    rows = []
    for r in records:
        p = r["paper"]
        rows.append([r["objective"], r["numerical_aperture"], r["gain_q"], f"{p['resolution_um']} / {r['resolution_um']:.2f}",
                     f"{p['depth_of_field_um']} / {r['depth_of_field_um']:.1f}", f"{p['step_um']} / {r['step_um']:.2f}",
                     f"{p['settling_time_s']} / {r['settling_time_s']:.3f}", f"{r['overshoot_pct']:.1f}",
                     f"{p['repeatability_um']} / " + (f"{r['repeatability_um']:.3f}" if np.isfinite(r['repeatability_um'])
                                                      else "n/a (1 run)")])
    return format_table(["TM", "NA", "Q", "R µm paper/model", "Δ µm", "step µm", "settle s", "overshoot %",
                         "rep. µm"], rows)


def handle(args) -> int:
    from microservo.cosim.output.files import prepare_out_dir, write_json

    out = prepare_out_dir(args.out)
    objectives = parse_objectives(args.objectives)
    if args.dfd_repeats < 0:
        raise InputError(f"--dfd-repeats {args.dfd_repeats}: must be >= 0 (0 skips Figure 6)")
    records = servo_experiment(out, objectives, args.repeats, args.overrides, progress=sys.stderr.isatty())
    plot_figure5(out, objectives)
    dfd = None
    if args.dfd_repeats:
        from microservo.cosim.experiments.figure6 import dfd_experiment
        from microservo.cosim.experiments.figure6 import table as dfd_table

        dfd = dfd_experiment(out / "dfd", args.dfd_repeats, progress=sys.stderr.isatty())
    write_json(out / "paper.json", {"servo": records, "repeats": args.repeats, "overrides": args.overrides,
                                    **({"dfd": dfd} if dfd is not None else {})})
    print(table(records))
    if dfd is not None:
        print(f"\nFigure 6: file serration at 100X, {dfd['n_frames']} frames of {dfd['image_size_px']} px in steps of "
              f"Δ = {dfd['depth_of_field_um']:.2f} µm (paper: {dfd['paper_step_um']} µm), {dfd['repeats']} seeded stacks; "
              f"paper: repeatability ≈ {dfd['paper_repeatability_um']:g} µm")
        print(dfd_table(dfd))
        print(f"headline {dfd['measure']}/{dfd['interpolation']}: repeatability {dfd['repeatability_um']:.2f} µm "
              f"(RMS of per-pixel SD), RMS error {dfd['rms_error_um']:.2f} µm = {dfd['rms_error_dof']:.3f} Δ")
    print(f"results in {out}: paper.json, figure5_step_responses.png, runs/"
          + (", dfd/ (figure6_depth_map.png, depth_um.npy, ...)" if dfd is not None else ""))
    return 0
