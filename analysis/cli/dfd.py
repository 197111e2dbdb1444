"""``microservo dfd``: dense depth map from a focal stack (depth from focus, section 4).

``microservo dfd SCENARIO.toml --out DIR`` acquires the stack in co-simulation (the
scenario's ``[dfd]`` section, :func:`microservo.cosim.experiments.dfd.run_dfd_scenario`)
and, since the scene's height map is known, also writes the error against the truth.

With ``--mm`` the stack is an MDA z-stack on a simulated Micro-Manager core
(:func:`microservo.cosim.mm.experiments.run_dfd_mm`), which also leaves DIR/mda.ome.tiff and
DIR/z_um.txt for ``--stack``.

``microservo dfd --stack PATH --z-step-um S --out DIR`` reads a folder of images or a
multi-page TIFF (frames in file-name order), assigns each frame its stage z (``k S``,
or one value per frame from ``--z-list``; frames are then put in increasing z), and
writes DIR/depth_um.npy, DIR/depth_sigma_um.npy (each kept pixel's expected error, µm),
DIR/depth.png (the map, the uncertainty and the coverage-versus-error curve) and
DIR/summary.json. ``--min-confidence`` picks the operating point on that curve.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from microservo.analysis.cli import options
from microservo.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "dfd", help="dense depth map from a focal stack (depth from focus)",
        description="Depth from focus: acquires a focal stack in co-simulation from SCENARIO.toml ([dfd] section; "
                    "set scene.name = \"file_serration\" for the paper's Figure 6 part, see "
                    "examples/dfd_serration_100x.toml), or reads one with --stack (a folder of images in file-name "
                    "order, or a multi-page TIFF); finds per pixel the stage z of best focus and writes "
                    "DIR/depth_um.npy (µm relative to the first frame, NaN where unreliable), DIR/depth.png and "
                    "DIR/summary.json (with the error against the ground truth for a scenario).")
    p.add_argument("scenario", nargs="?", help="scenario TOML file: acquire the stack in co-simulation "
                                               "(its [dfd] section sets frames, step, measure, ...)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="with SCENARIO: override a key, e.g. --set dfd.measure=tenengrad (repeatable)")
    p.add_argument("--save-stack", action="store_true",
                   help="with SCENARIO: also write DIR/stack.tif and DIR/z_um.txt (readable by --stack/--z-list)")
    p.add_argument("--mm", action="store_true",
                   help="with SCENARIO: acquire the stack as an MDA z-stack on a simulated Micro-Manager core "
                        "(writes DIR/mda.ome.tiff and DIR/z_um.txt too); needs microservo[mm]")
    p.add_argument("--stack", metavar="PATH", help="folder of images or multi-page TIFF, one frame per z")
    p.add_argument("--z-step-um", type=float, metavar="S",
                   help="stage step between frames, µm (frame k at z = k S)")
    p.add_argument("--z-list", metavar="FILE",
                   help="text file with the stage z (µm) of each frame in file order, one per line "
                        "(or separated by commas/spaces; '#' starts a comment); instead of --z-step-um")
    p.add_argument("--objective", default=None, help="objective of the stack (bounds the fft band by 2 NA/λ); "
                                                     "default 100X")
    options.add_out(p)
    p.add_argument("--measure", default=None, help="focus measure: fft (the default), tenengrad, variance, ...")
    p.add_argument("--interpolation", default=None, help="peak estimator: gaussian (the default), parabolic, argmax")
    p.add_argument("--window", type=int, default=None, metavar="PX", help="focus window side, odd, px (default 15)")
    p.add_argument("--min-contrast", type=float, default=None,
                   help="also mask pixels whose focus curve has peak/median below this (default: not applied; "
                        "the mask comes from the stack's own noise, see --min-confidence)")
    p.add_argument("--min-confidence", type=float, default=None, metavar="SIGMA",
                   help="keep a pixel when its focus curve's peak stands this many standard deviations of the "
                        "stack's own noise above the curve on each side (default 8; summary.json's coverage_curve "
                        "and depth.png show the coverage and expected error of other values)")
    p.set_defaults(func=handle)




#: Bounds of --z-step-um and of a --z-list value, µm.
Z_STEP_MIN_UM, Z_STEP_MAX_UM, Z_LIST_MAX_UM = 1e-4, 1e4, 1e5


def stack_z_positions_m(n_frames: int, z_step_um, z_list_um) -> tuple:
    """Stage z (m) of the frames, and the order that sorts them by z (None if already sorted).

    Exactly one of ``z_step_um`` (frame k at ``k S``) and ``z_list_um`` (one value per frame).
    """
    import numpy as np

    from microservo.cosim.vision.depth import check_z_positions, uniform_z_positions

    if (z_step_um is None) == (z_list_um is None):
        raise InputError("give the stage positions either as --z-step-um S or as --z-list FILE (exactly one)")
    if z_list_um is None:
        if not np.isfinite(z_step_um) or z_step_um <= 0:
            raise InputError(f"--z-step-um {z_step_um:g}: the step must be a positive number of µm")
        if not Z_STEP_MIN_UM <= z_step_um <= Z_STEP_MAX_UM:
            raise InputError(f"--z-step-um {z_step_um:g}: allowed {Z_STEP_MIN_UM:g} .. {Z_STEP_MAX_UM:g} µm "
                             "(from below any focus drive's resolution to a centimetre of travel)")
        return uniform_z_positions(n_frames, z_step_um * 1e-6), None
    z = np.asarray(z_list_um, float) * 1e-6
    if np.isfinite(z).all() and np.abs(z).max(initial=0.0) > Z_LIST_MAX_UM * 1e-6:
        raise InputError(f"--z-list: z = {float(z[np.argmax(np.abs(z))] * 1e6):g} µm; allowed within "
                         f"±{Z_LIST_MAX_UM:g} µm (10 cm, beyond any focus drive's travel)")
    if z.size != n_frames:
        raise InputError(f"--z-list: has {z.size} z values but the stack has {n_frames} frames; give one z per frame")
    order = np.argsort(z, kind="stable")
    zs = z[order]
    try:
        check_z_positions(zs, n_frames, name="--z-list")
    except ValueError:
        dup = float(zs[np.argmax(np.diff(zs) <= 0)] * 1e6)
        raise InputError(f"--z-list: z = {dup:g} µm appears twice (a step of zero); each frame needs its own z") from None
    return zs, (None if (order == np.arange(n_frames)).all() else order)




#: --stack options that have a [dfd] key in scenario mode.
_SCENARIO_KEYS = {"measure": "dfd.measure", "interpolation": "dfd.interpolation", "window": "dfd.window_px",
                  "z_step_um": "dfd.step_um", "objective": "optics.objective", "min_confidence": "dfd.min_confidence"}


def handle_scenario(args) -> int:
    """``microservo dfd SCENARIO.toml --out DIR``: acquire in co-simulation, map, compare with the truth."""
    from microservo.cosim.experiments.dfd import run_dfd_scenario
    from microservo.cosim.output.terminal import format_table

    for opt, key in _SCENARIO_KEYS.items():
        if getattr(args, opt) is not None:
            raise InputError(f"--{opt.replace('_', '-')}: with a scenario the setting is the key {key}; "
                            f"use --set {key}=VALUE")
    for opt in ("z_list", "min_contrast"):
        if getattr(args, opt) is not None:
            raise InputError(f"--{opt.replace('_', '-')}: applies to --stack only")
    run = run_dfd_scenario
    if args.mm:
        from microservo.cosim.mm.extra import load

        load("microservo dfd --mm")
        from microservo.cosim.mm.experiments import run_dfd_mm as run
    scenario = options.load_scenario(args)
    options.check_out(args)
    start = time.perf_counter()
    with options.output(args, "microservo dfd") as out:
        summary = run(scenario, out, save_stack=args.save_stack, progress=sys.stderr.isatty())
    wall_s = time.perf_counter() - start
    d, t = summary["depth_um"], summary["truth"]
    rows = [["scenario", f"{args.scenario}: {summary['scene']} at {summary['objective']}, seed {summary['seed']}"],
            ["frames", f"{summary['n_frames']} of {summary['image_size_px'][0]}x{summary['image_size_px'][1]} px"],
            ["step (µm)", f"{summary['step_um']:.3f} (Δ = {summary['depth_of_field_um']:.2f})"],
            ["measure / interpolation", f"{summary['method']} / {summary['interpolation']}, window {summary['window_px']} px"],
            ["coverage", f"{summary['coverage']:.1%} of pixels reliable (>= {summary['min_confidence']:g} σ)"],
            ["depth min / median / max (µm)",
             "-" if d["median"] is None else f"{d['min']:.2f} / {d['median']:.2f} / {d['max']:.2f}"],
            ["RMS error vs truth (µm, Δ)", f"{t['rms_error_um']:.3f} µm = {t['rms_error_dof']:.3f} Δ"],
            ["expected error, mean / RMS σ (µm)",
             f"{_fmt(summary['expected_error_um']['mean_sigma'])} / {_fmt(summary['expected_error_um']['rms_sigma'])}"],
            ["bias (µm)", f"{t['bias_um']:+.3f}"],
            ["time (s)", round(wall_s, 2)]]
    print(format_table(["dfd", "value"], rows))
    print(f"results in {args.out} ({', '.join(summary['files'].values())})")
    return 0


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def check_choice(option: str, value: str, known) -> str:
    if value not in known:
        raise InputError(f"{option} {value!r}: unknown; known: {', '.join(known)}")
    return value


def handle(args) -> int:
    import numpy as np

    from microservo.cosim.microscope.optics import objective
    from microservo.cosim.output.depth_map import write_depth_outputs
    from microservo.cosim.output.images import read_frames, read_z_list_um
    from microservo.cosim.output.terminal import format_table
    from microservo.cosim.vision.depth import INTERPOLATIONS, depth_from_stack
    from microservo.cosim.vision.focus import METHODS, as_stack, fft_band

    if args.scenario and args.stack:
        raise InputError("dfd: give either SCENARIO.toml (acquire in co-simulation) or --stack PATH, not both")
    if args.scenario:
        return handle_scenario(args)
    if args.overrides or args.save_stack or args.mm:
        raise InputError("--set, --save-stack and --mm apply to a SCENARIO.toml only")
    if not args.stack:
        raise InputError("dfd: give a scenario (SCENARIO.toml, acquired in co-simulation) or a focal stack with "
                        "--stack PATH (a folder of images or a multi-page TIFF)")
    if args.objective is not None and args.objective.strip() == "":
        raise InputError("--objective '': name the objective of the stack (20X, 100X, 200X, 500X), or leave the "
                         "option out for 100X")
    args.objective = args.objective or "100X"
    args.measure = check_choice("--measure", args.measure or "fft", METHODS)
    args.interpolation = check_choice("--interpolation", args.interpolation or "gaussian", INTERPOLATIONS)
    args.window = 15 if args.window is None else args.window
    if not (3 <= args.window <= 255 and args.window % 2 == 1):
        raise InputError(f"--window {args.window}: must be an odd number of pixels, 3 .. 255 (centred on a pixel)")
    if args.min_contrast is not None and not (math.isfinite(args.min_contrast) and args.min_contrast >= 1.0):
        raise InputError(f"--min-contrast {args.min_contrast!r}: must be a finite ratio >= 1 (peak / median of "
                         "a focus curve)")
    try:
        optics = objective(args.objective)
    except InputError as exc:
        raise InputError(f"--objective {args.objective!r}: {exc}") from None
    if args.measure == "fft":
        try:
            fft_band(args.window, optics)
        except InputError as exc:
            raise InputError(f"--window {args.window} (--measure fft at {args.objective}): {exc}") from None
    options.check_out(args)
    start = time.perf_counter()
    path = Path(args.stack)
    if not path.exists():
        raise InputError(f"--stack {path}: no such file or folder")
    frames = read_frames(path)  # grey, one size and dtype
    stack = as_stack(frames, min_frames=3, name=f"--stack {path}")
    raw_stack = np.stack(frames) if not isinstance(frames, np.ndarray) else frames  # its dtype: the noise floor
    z_list = read_z_list_um(args.z_list) if args.z_list else None
    z_m, order = stack_z_positions_m(stack.shape[0], args.z_step_um, z_list)
    if order is not None:
        stack = stack[order]
        raw_stack = raw_stack[order]
    if args.min_confidence is not None and not (args.min_confidence >= 0 and args.min_confidence < float("inf")):
        raise InputError(f"--min-confidence {args.min_confidence:g}: must be a finite number >= 0 (standard "
                         "deviations of the stack's noise)")
    dm = depth_from_stack(raw_stack, z_m, optics=optics, method=args.measure, interpolation=args.interpolation,
                          window_px=args.window, min_contrast=args.min_contrast, min_confidence=args.min_confidence)
    step_m = args.z_step_um * 1e-6 if args.z_step_um is not None else None
    with options.output(args, "microservo dfd") as out:
        summary = write_depth_outputs(
            dm, out, method=args.measure, window_px=args.window, step_m=step_m,
            extra={"source": str(path), "objective": args.objective, "border_px": args.window // 2,
                   "z_list": str(args.z_list) if args.z_list else None})
    wall_s = time.perf_counter() - start
    d = summary["depth_um"]
    rows = [["frames", f"{summary['n_frames']} of {summary['image_size_px'][0]}x{summary['image_size_px'][1]} px"],
            ["step (µm)", summary["step_um"]],
            ["measure / interpolation", f"{args.measure} / {args.interpolation}, window {args.window} px"],
            ["coverage", f"{summary['coverage']:.1%} of pixels reliable (>= {summary['min_confidence']:g} σ)"],
            ["expected error, mean σ (µm)", _fmt(summary["expected_error_um"]["mean_sigma"])],
            ["depth min / median / max (µm)",
             "-" if d["median"] is None else f"{d['min']:.2f} / {d['median']:.2f} / {d['max']:.2f}"],
            ["time (s)", round(wall_s, 2)]]
    print(format_table(["dfd", "value"], rows))
    print(f"results in {args.out} ({', '.join(summary['files'].values())})")
    return 0
