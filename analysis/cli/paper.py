"""``microservo paper --out DIR``: the paper's experiments reproduced (Table 1, Figures 5 and 6): the main job.

Writes DIR/paper.json, DIR/figure5_step_responses.png, per objective and seed the run's
own files under DIR/runs/<objective>/seed<k>/ (their PNGs with ``--run-plots``), and Figure 6
(``--dfd-repeats`` seeded stacks, 0 skips it) into DIR/dfd/ and paper.json["dfd"] (``--set``
does not apply to it). The runs and Figure 6 share ``--workers`` local processes (default: the
machine's cores; 1 runs everything in this process), or the Dask cluster of ``--scheduler``; the
numbers do not depend on it.
"""
from __future__ import annotations

import argparse
import contextlib
import sys
from concurrent.futures import ThreadPoolExecutor

from microservo.analysis.cli import options
from microservo.errors import InputError

#: Bounds of --repeats (runs per objective) and --dfd-repeats (focal stacks held in memory at once).
MAX_REPEATS, MAX_DFD_REPEATS = 1000, 50
#: What the workers run (imported by each as it starts, while this process imports its own share).
WORKER_MODULES = ("microservo.cosim.experiments.figure6", "microservo.cosim.experiments.table1")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("paper", help="reproduce the paper: Table 1, Figures 5 and 6 (the main job)",
                       description="The paper's visual-servo experiment: a 50 px step at 20X, 100X, 200X and 500X "
                                   "with Table 1's Q, repeated with seeds, and depth from focus of a file serration "
                                   "(Figure 6); prints paper vs measured side by side.")
    options.add_out(p)
    p.add_argument("--repeats", type=int, default=5, help="seeded repeats per objective for repeatability (default 5)")
    p.add_argument("--objectives", default=None, help="comma-separated subset, e.g. 20X,500X (default: all four)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key for every servo run (e.g. controller.latency_frames=1)")
    options.add_pool(p, "the runs and Figure 6")
    p.add_argument("--run-plots", action="store_true",
                   help="also draw each run's step_response.png under runs/ (the slowest part of a short run)")
    p.add_argument("--dfd-repeats", type=int, default=5, metavar="N",
                   help="seeded focal stacks for Figure 6 (depth from focus, repeatability); 0 skips it (default 5)")
    p.set_defaults(func=handle)


def handle(args) -> int:
    from microservo.cosim.batch.executor import check_scheduler, default_workers, open_pool
    from microservo.cosim.batch.process import preload
    from microservo.cosim.paper_table import OBJECTIVES, PAPER_SETTLING_TIME_S

    objectives = options.parse_objectives(args.objectives, OBJECTIVES)
    if not 1 <= args.repeats <= MAX_REPEATS:
        raise InputError(f"--repeats {args.repeats}: must be an integer 1 .. {MAX_REPEATS} (seeded runs per objective)")
    if not 0 <= args.dfd_repeats <= MAX_DFD_REPEATS:
        raise InputError(f"--dfd-repeats {args.dfd_repeats}: must be 0 .. {MAX_DFD_REPEATS} (0 skips Figure 6; each "
                         "stack's 15 depth maps are held until the table is made, about 25 MB a stack)")
    check_scheduler(args.scheduler, args.workers)
    options.check_out(args)
    tty = sys.stderr.isatty()
    workers = args.workers or default_workers()
    with contextlib.ExitStack() as stack:
        pooled = args.scheduler is not None or workers > 1
        executor = stack.enter_context(open_pool(args.scheduler, args.workers or None)).executor if pooled else None
        if executor is not None:  # the workers start (spawn, imports) while this process imports and checks
            for _ in range(workers):
                executor.submit(preload, *WORKER_MODULES)
        from microservo.analysis.preflight import run_preflight
        from microservo.cosim.experiments import figure6, table1
        from microservo.cosim.output.files import write_json
        from microservo.cosim.output.plots import plot_figure5

        table1.check_designs(objectives, args.repeats, args.overrides, run_preflight)  # before Figure 6 starts
        out = stack.enter_context(options.output(args, "microservo paper"))
        # Figure 6's stacks first (the longest tasks), the runs queued behind them on the same pool; a
        # thread collects the stacks (and draws their figures) while this one collects the runs
        side = stack.enter_context(ThreadPoolExecutor(1)) if executor is not None and args.dfd_repeats else None
        dfd_future = (side.submit(figure6.Figure6Job(out / "dfd", args.dfd_repeats, executor=executor).result)
                      if side is not None else None)
        servo = table1.servo_experiment(objectives, args.repeats, args.overrides, out=out, progress=tty, plots=args.run_plots, executor=executor)
        figure5 = servo.curves
        plot_figure5(figure5, out / "figure5_step_responses.png", PAPER_SETTLING_TIME_S)
        if dfd_future is not None:
            dfd = dfd_future.result()
        else:
            dfd = figure6.dfd_experiment(out / "dfd", args.dfd_repeats, progress=tty) if args.dfd_repeats else None
        write_json(out / "paper.json", {"servo": servo.records, "repeats": args.repeats, "overrides": args.overrides,
                                        "figure5": figure5, **({"dfd": dfd} if dfd is not None else {})})
    out = args.out
    print(table1.table(servo.records))
    if dfd is not None:
        print(f"\nFigure 6: file serration at 100X, {dfd['n_frames']} frames of {dfd['image_size_px']} px in steps of "
              f"Δ = {dfd['depth_of_field_um']:.2f} µm (paper: {dfd['paper_step_um']} µm), {dfd['repeats']} seeded "
              f"stacks; paper: repeatability ≈ {dfd['paper_repeatability_um']:g} µm")
        print(figure6.table(dfd))
        print(f"headline {dfd['measure']}/{dfd['interpolation']}: repeatability {dfd['repeatability_um']:.2f} µm "
              f"(RMS of per-pixel SD), RMS error {dfd['rms_error_um']:.2f} µm = {dfd['rms_error_dof']:.3f} Δ")
    print(f"results in {out}: paper.json, figure5_step_responses.png, runs/"
          + (", dfd/ (figure6_depth_map.png, depth_um.npy, ...)" if dfd is not None else ""))
    return 0
