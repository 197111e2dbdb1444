"""``microservo sweep SWEEP.toml --out DIR`` and ``microservo sweep-report DIR``: a batch of runs, its results table and verdict.

``sweep`` runs every run of a sweep file (a scenario plus a ``[sweep]`` table, docs/sweeps.md)
on local processes (``--workers``, default the machine's cores) or a Dask cluster
(``--scheduler local`` or ``tcp://HOST:PORT``), appending each finished run to
DIR/results.sqlite, then reports as ``sweep-report`` does: the per-point table, the accept
verdict, DIR/heatmap_<metric>_<statistic>.png, DIR/results.parquet and DIR/sweep_summary.json.
Exit 0 when every point passes its accept criteria, 1 when a point fails (each is named) or
a worker died, 2 on bad input.
"""
from __future__ import annotations

import argparse
import sys

from microservo.analysis.cli import options


def _add_report_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--metric", default=None, metavar="METRIC.STAT",
                   help="heat-map quantity, e.g. overshoot_pct.max (default settling_time_s.median; a task "
                        "sweep's placement_error_um.median)")
    p.add_argument("--x", default=None, metavar="KEY", help="heat-map x axis: a grid key (default controller.q "
                                                           "when Q and latency are swept, else the first grid key)")
    p.add_argument("--y", default=None, metavar="KEY", help="heat-map y axis: a grid key (default "
                                                           "controller.latency_frames, else the second grid key)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help="run a sweep file: grids, samples and seeds of a scenario, with acceptance",
                       description="Run every run of a sweep file (a scenario TOML with a [sweep] table: grid, "
                                   "sample, repeats, accept; docs/sweeps.md) and judge each point. Results go to "
                                   "DIR/results.sqlite as runs finish. Exit 0 when every point passes, 1 when one "
                                   "fails, 2 on bad input.")
    p.add_argument("sweep", help="sweep TOML file")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="output folder: results.sqlite (appended as runs finish), the report files; runs/ with "
                        "--keep-runs")
    options.add_pool(p)
    p.add_argument("--resume", action="store_true", help="finish the sweep in DIR: skip the runs already there")
    p.add_argument("--force", action="store_true", help="delete the results already in DIR and start over")
    p.add_argument("--keep-runs", action="store_true",
                   help="also write every run's own files into DIR/runs/<id>/ (as `microservo run` does)")
    _add_report_options(p)
    p.set_defaults(func=handle)

    r = sub.add_parser("sweep-report", help="report a sweep's results: per-point table, verdict, heat map, Parquet",
                       description="Judge the sweep in DIR (its results.sqlite): per point the percentile table "
                                   "and the accept verdict; writes DIR/heatmap_<metric>_<statistic>.png, "
                                   "DIR/results.parquet and DIR/sweep_summary.json. Exit 0 when every point "
                                   "passes, 1 when one fails or runs are missing, 2 on bad input.")
    r.add_argument("dir", metavar="DIR", help="the --out folder of a sweep")
    _add_report_options(r)
    r.set_defaults(func=handle_report)


def report(out, x, y, metric) -> int:
    """Summarize the sweep in ``out``, print the table and the verdict, write the files; the exit code."""
    from microservo.cosim.batch import summary as summary_mod
    from microservo.cosim.batch.results import RESULTS_FILE

    summary = summary_mod.summarize(out, x=x, y=y, metric=metric)
    written = summary_mod.write_outputs(summary)
    print(summary_mod.table(summary))
    print("\n".join(summary_mod.verdict_lines(summary)))
    files = [RESULTS_FILE] + [v.name for v in written.values() if not isinstance(v, str)]
    print(f"results in {out}: {', '.join(files)}")
    for note in (v for v in written.values() if isinstance(v, str)):
        print(note)
    return 0 if summary.passed else 1


def handle(args) -> int:
    from concurrent.futures import BrokenExecutor

    from microservo.cosim.batch import spec, summary
    from microservo.cosim.batch.executor import check_scheduler
    from microservo.cosim.batch.results import RESULTS_FILE
    from microservo.cosim.batch.sweep import run_sweep

    check_scheduler(args.scheduler, args.workers)
    sweep = spec.load(args.sweep)
    summary.heatmap_choice(sweep.grid_keys, args.x, args.y, args.metric, sweep.metrics)  # fails before any run
    options.prepare_out(args.out)
    try:
        done = run_sweep(sweep, args.out, workers=args.workers, scheduler=args.scheduler, resume=args.resume,
                         force=args.force, keep_runs=args.keep_runs, progress=sys.stderr.isatty())
    except BrokenExecutor as exc:
        print(f"microservo: a worker process died ({exc}); the runs finished so far are in "
              f"{args.out}/{RESULTS_FILE}: `microservo sweep {args.sweep} --out {args.out} --resume` runs the rest",
              file=sys.stderr)
        return 1
    print(f"sweep: {done.total} runs ({done.skipped} already done, {done.ran} run now on {done.pool}, "
          f"{done.failed} raised) in {done.wall_s:.1f} s")
    return report(args.out, args.x, args.y, args.metric)


def handle_report(args) -> int:
    return report(args.dir, args.x, args.y, args.metric)
