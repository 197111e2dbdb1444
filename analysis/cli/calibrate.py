"""``microservo calibrate [SCENARIO.toml] --out DIR``: fit the image-to-stage map from known stage moves.

Writes DIR/calibration.json (the map, the pixel size per axis, the camera's rotation, a
flip, the shear and the residuals) and DIR/calibration.png. With ``--mm`` the routine runs
through a simulated Micro-Manager core (:func:`microservo.cosim.mm.experiments.calibrate_mm`)
and the record also holds the Micro-Manager pixel-size affine. Servo with it by setting
``controller.jacobian = "calibrated"`` and ``controller.calibration = "DIR/calibration.json"``.
"""
from __future__ import annotations

import argparse

from microservo.analysis.cli import options


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="fit the image-to-stage map from known stage moves (calibration.json)",
                       description="Move the stage by small known amounts along x and y, track the features, and "
                                   "fit the map from stage to image displacement: pixel size per axis, the camera's "
                                   "rotation, flip and shear, with residuals. Writes DIR/calibration.json and "
                                   "DIR/calibration.png.")
    options.add_scenario(p, "omit for the defaults")
    options.add_out(p)
    options.add_set(p)
    p.add_argument("--move-px", type=float, default=4.0, metavar="PX",
                   help="size of one calibration move, in pixels of the optics' model (default 4)")
    p.add_argument("--mm", action="store_true",
                   help="calibrate through a simulated Micro-Manager core (the routine any core runs: XY moves, "
                        "snapImage, the fitted affine); needs microservo[mm]")
    p.set_defaults(func=handle)


def handle(args) -> int:
    from microservo.cosim.output.calibration_file import write_calibration
    from microservo.cosim.output.terminal import format_table
    from microservo.errors import InputError

    if not 0.5 <= args.move_px <= 20:
        raise InputError(f"--move-px {args.move_px!r}: allowed 0.5 .. 20 px (the tracker must find every feature "
                         "after each move)")
    if args.mm:
        from microservo.cosim.mm.extra import load

        load("microservo calibrate --mm")
        from microservo.cosim.mm.experiments import calibrate_mm as calibrate
    else:
        from microservo.cosim.experiments.calibration import calibrate
    scenario = options.load_scenario(args)
    options.check_out(args)
    with options.output(args, "microservo calibrate") as out:
        record = calibrate(scenario, move_px=args.move_px)
        write_calibration(record, out)
    path = f"{args.out}/calibration.json"
    rows = [["pixel size x, y (µm)", ", ".join(f"{v:.5g}" for v in record["pixel_size_um"])],
            ["rotation (deg)", record["rotation_deg"]], ["flipped", record["flipped"]],
            ["shear (deg)", record["shear_deg"]], ["residual RMS / max (px)",
                                                   f"{record['residual_rms_px']:.4f} / {record['residual_max_px']:.4f}"],
            ["moves", len(record["moves_um"])], ["features", len(record["features_px"])]]
    if "affine_um_per_px" in record:
        rows.append(["Micro-Manager affine (µm/px)", ", ".join(f"{v:.5g}" for v in record["affine_um_per_px"])])
    print(format_table(["calibration", "value"], rows))
    print(f"written {path}; servo with it: --set controller.jacobian=calibrated "
          f"--set controller.calibration={path}")
    return 0
