"""Depth from focus in co-simulation: a scenario's focal stack, its depth map against the
scene's ground truth, and the paper's Figure 6 experiment (section 5.3).

Acquisition (:func:`acquire_scenario_stack`)
    The scenario's parts -- objective ``[optics]``, scene ``[scene]``, camera noise
    ``[camera]`` seeded by ``run.seed``, StageServo FMU with ``[stage]`` parameters --
    and :func:`microservo.cosim.loop.focal_stack.acquire_focal_stack`: the FMU's Z position move to
    each z of the ``[dfd]`` stack (X, Y, THETA held at 0), a frame at the true pose,
    the encoder z recorded. The depth map uses the **encoder** z (what a real system
    knows).

Ground truth (:func:`truth_stage_z`)
    A part point at height h is in focus when the stage is at ``Z = focus_z - h``
    (:mod:`microservo.cosim.vision.depth`); the truth of pixel (column, row) is that Z for the part
    point the pixel sees (:func:`microservo.controllers.projection.part_from_pixels`), with h read
    from the scene's height map (0 for flat scenes).

Stack placement (``[dfd] z_start_um = "auto"``)
    The stack is centred on the range of in-focus stage z over the field of view
    (at 100X the serration's heights in view are 15..220 µm: a 30-frame stack of
    Δ = 8.61 µm spans 258 µm and covers them with about a step to spare at each end).

Figure 6 (:func:`dfd_experiment`)
    The file serration at 100X, 30 frames of 640x480 px in steps of Δ (eq. 19,
    8.61 µm; the paper: 8.6 µm), read noise 2 grey levels plus shot noise (the
    scenario defaults), repeated with seeds 1..R. Each repeat has its own camera
    noise and its own stack start: ``z_start`` shifted by a seeded uniform offset in
    ±Δ/2 (``default_rng([seed, 0xDFD])``), as a real stack never starts at the same z;
    this is what makes argmax's quantization show in its repeatability. Per focus
    measure x interpolation:

    * **RMS error**: root mean square of ``depth - truth`` over the reliable pixels of
      every repeat pooled (µm, and in units of Δ); bias = its mean; coverage = mean
      fraction of reliable pixels;
    * **repeatability**: the per-pixel sample standard deviation (ddof = 1) of the
      depth over the R repeats, over the pixels reliable in all R, summarised as its
      root mean square (the pooled standard deviation, headline) and its median (µm).

    The paper reports a repeatability of about 8 µm (≈ Δ) without saying which
    statistic; its images were 400x6 px strips, ours are whole 640x480 frames.
"""
from __future__ import annotations

import io
import time
from pathlib import Path

import numpy as np

from microservo.cosim.output.files import atomic_write_bytes, save_figure, write_json
from microservo.cosim.vision.depth import INTERPOLATIONS, depth_errors, depth_from_focus, write_depth_outputs
from microservo.cosim.vision.focus import METHODS, focus_measure
from microservo.errors import InputError

#: The headline row of the Figure 6 table (the paper's frequency measure, Nayar & Nakagawa's interpolation).
HEADLINE = ("fft", "gaussian")
#: Scenario overrides of the paper's Figure 6 experiment (the rest are the defaults).
FIGURE6_OVERRIDES = ("optics.objective=100X", "scene.name=file_serration", "dfd.n_frames=30",
                     'dfd.step_um="delta"', 'dfd.z_start_um="auto"', "dfd.window_px=15")
PAPER_STEP_UM = 8.6


# --------------------------------------------------------------------------- parts

def truth_stage_z(optics, scene, pose, focus_z_m: float = 0.0) -> np.ndarray:
    """Stage z of best focus per pixel (metres, (H, W)): ``focus_z - h(part point of the pixel)``.

    ``pose`` is the stage pose (X, Y, Z, theta) of the frame; Z does not change which
    part point a pixel sees (scaled orthographic projection), X, Y and theta do.
    """
    from microservo.controllers.projection import part_from_pixels

    w, h = optics.image_size
    cols, rows = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    pp = part_from_pixels(np.stack([cols, rows], -1), pose, optics.magnification, optics.pixel_pitch_m,
                          optics.image_size)
    if not scene.has_height:
        return np.full((h, w), float(focus_z_m))
    if hasattr(scene, "height_at"):
        height = scene.height_at(pp[..., 0], pp[..., 1])
    else:  # any scene: its raster at every pixel's part point (a 2x2 raster per pixel would be slow; use the grid)
        x0, y0 = pp[0, 0]
        dx = float(pp[0, 1, 0] - pp[0, 0, 0])
        dy = float(pp[0, 0, 1] - pp[1, 0, 1])
        if abs(float(pose[3])) > 0 or dx <= 0 or dy <= 0:
            raise InputError("ground truth for a rotated pose needs a scene with height_at(x, y)")
        _, height = scene.raster((dx, dy), (float(x0), float(y0)), (h, w))
        height = np.zeros((h, w)) if height is None else height
    return float(focus_z_m) - np.asarray(height, dtype=float)


def stack_z_positions(scenario, optics, truth_m, z_offset_m: float = 0.0) -> np.ndarray:
    """Stage z of each frame (metres) from the ``[dfd]`` section (module docstring)."""
    from microservo.cosim.vision.depth import uniform_z_positions

    d = scenario.dfd
    step_m = optics.depth_of_field_m if d.step_um == "delta" else float(d.step_um) * 1e-6
    if not (np.isfinite(step_m) and step_m > 0):
        raise InputError(f"dfd.step_um = {d.step_um!r}: the step must be 'delta' or a number > 0 µm")
    if d.z_start_um == "auto":
        centre = 0.5 * (float(np.min(truth_m)) + float(np.max(truth_m)))
        start = centre - 0.5 * (d.n_frames - 1) * step_m
    else:
        start = float(d.z_start_um) * 1e-6
    return uniform_z_positions(d.n_frames, step_m, start + float(z_offset_m))


def acquire_scenario_stack(scenario, *, z_offset_m: float = 0.0, progress: bool = False):
    """The ``[dfd]`` focal stack of ``scenario`` in co-simulation, and its ground truth.

    Returns ``(stack, truth_m, optics)``: a :class:`microservo.cosim.loop.focal_stack.FocalStack`
    (frames uint8 (K, H, W), encoder and true z), the per-pixel stage z of best focus
    (metres, (H, W)) and the objective.
    """
    from microservo.cosim.loop.focal_stack import acquire_focal_stack
    from microservo.cosim.loop.master import build_optics, build_scene, scenario_stage_params
    from microservo.cosim.microscope.camera import Camera
    from microservo.fmus.stage import StageFMU

    sc = scenario
    optics = build_optics(sc)
    scene = build_scene(sc)
    if sc.dfd.window_px > min(optics.image_size):
        raise InputError(f"dfd.window_px = {sc.dfd.window_px}: larger than the "
                               f"{optics.image_size[0]}x{optics.image_size[1]} px image")
    camera = Camera(optics, scene, seed=sc.run.seed, read_noise_grey=sc.camera.read_noise_grey,
                    full_well_e=20000.0 if sc.camera.shot_noise else None)
    truth = truth_stage_z(optics, scene, (0.0, 0.0, 0.0, 0.0), camera.focus_z_m)
    z = stack_z_positions(sc, optics, truth, z_offset_m)
    with StageFMU(scenario_stage_params(sc)) as stage:
        stack = acquire_focal_stack(stage, camera, z)
    return stack, truth, optics


def depth_accuracy(dm, truth_m, delta_m: float) -> dict:
    """Ground-truth comparison of a depth map over its reliable pixels (µm at this edge)."""
    e = depth_errors(dm.depth_m, truth_m, dm.reliable)
    um = 1e6
    return {"n_px": e["n"], "coverage": dm.coverage, "rms_error_um": e["rms_m"] * um,
            "rms_error_dof": e["rms_m"] / delta_m, "bias_um": e["bias_m"] * um,
            "median_abs_error_um": e["median_abs_m"] * um, "p95_abs_error_um": e["p95_abs_m"] * um,
            "depth_of_field_um": delta_m * um,
            "meaning": "error = depth - truth over reliable pixels, stage z of best focus; truth from the scene's "
                       "height map: z = focus_z - h"}


def run_dfd_scenario(scenario, out_dir, *, save_stack: bool = False, progress: bool = False) -> dict:
    """``microservo dfd SCENARIO.toml``: acquire, map, compare with the truth, write the files.

    Writes ``depth_um.npy``, ``depth.png``, ``summary.json`` (:func:`microservo.cosim.vision.depth.write_depth_outputs`,
    with a ``"truth"`` block), ``truth_um.npy`` (the true stage z of best focus, µm relative to
    the first frame, like ``depth_um.npy``), ``scenario.toml`` and, with ``save_stack``,
    ``stack.tif`` (multi-page) and ``z_um.txt`` (encoder z per frame), which
    ``microservo dfd --stack stack.tif --z-list z_um.txt`` reads back.
    """
    from microservo.analysis.cli.dfd import depth_from_stack
    from microservo.cosim import scenario as scenario_mod
    from microservo.cosim.output.files import atomic_write_text

    start = time.perf_counter()
    d = scenario.dfd
    stack, truth, optics = acquire_scenario_stack(scenario, progress=progress)
    t_acq = time.perf_counter() - start
    dm = depth_from_stack(stack.frames, stack.z_encoder_m, optics=optics, method=d.measure,
                          interpolation=d.interpolation, window_px=d.window_px)
    acc = depth_accuracy(dm, truth, optics.depth_of_field_m)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    z0 = float(stack.z_encoder_m[0])
    buf = io.BytesIO()
    np.save(buf, ((truth - z0) * 1e6).astype(np.float64))
    atomic_write_bytes(out / "truth_um.npy", buf.getvalue())
    files = {"truth_um": "truth_um.npy", "scenario": "scenario.toml"}
    if save_stack:
        from microservo.cosim.output.images import write_frames

        write_frames(out / "stack.tif", list(stack.frames))
        atomic_write_text(out / "z_um.txt", "# encoder z of each frame, µm (microservo dfd --z-list)\n"
                          + "\n".join(f"{v * 1e6:.4f}" for v in stack.z_encoder_m) + "\n")
        files.update(stack="stack.tif", z_list="z_um.txt")
    atomic_write_text(out / "scenario.toml", scenario_mod.dumps(scenario))
    step_m = float(np.median(np.diff(stack.meta["z_requested_m"])))  # the commanded step (encoder z is quantized)
    summary = write_depth_outputs(
        dm, out, method=d.measure, window_px=d.window_px, step_m=step_m, seed=scenario.run.seed,
        extra={"source": "co-simulation", "objective": scenario.optics.objective, "scene": scenario.scene.name,
               "border_px": d.window_px // 2, "depth_of_field_um": optics.depth_of_field_m * 1e6,
               "in_focus_range_um": [float((truth.min() - z0) * 1e6), float((truth.max() - z0) * 1e6)],
               "z_encoder_um": (stack.z_encoder_m * 1e6).tolist(), "truth": acc,
               "acquisition_s": round(t_acq, 3), "wall_time_s": round(time.perf_counter() - start, 3)})
    summary["files"].update(files)
    write_json(out / "summary.json", summary)
    return summary


# --------------------------------------------------------------------------- Figure 6

def repeatability(depths: np.ndarray, reliable: np.ndarray) -> dict:
    """Spread of depth maps of one scene over repeated stacks (metres in, µm out).

    ``depths`` (R, H, W), ``reliable`` (R, H, W). Over the pixels reliable in all R maps:
    the per-pixel sample standard deviation (ddof = 1); returns its root mean square
    (``rms_sd_um``, the pooled standard deviation), its median (``median_sd_um``) and
    the number of pixels (``n_px``). NaN for R < 2 or no common pixel.
    """
    r = depths.shape[0]
    ok = np.logical_and.reduce(reliable, axis=0)
    n = int(ok.sum())
    if r < 2 or n == 0:
        return {"rms_sd_um": float("nan"), "median_sd_um": float("nan"), "n_px": n}
    sd = np.std(depths[:, ok], axis=0, ddof=1)
    return {"rms_sd_um": float(np.sqrt(np.mean(sd ** 2)) * 1e6), "median_sd_um": float(np.median(sd) * 1e6),
            "n_px": n}


def dfd_experiment(out, repeats: int = 5, progress: bool = False, *, first_seed: int = 1,
                   methods=METHODS, interpolations=INTERPOLATIONS) -> dict:
    """The paper's Figure 6, reproduced and measured (module docstring).

    Writes into ``out``: ``figure6_depth_map.png`` (seed ``first_seed``, fft/gaussian: a
    sharpest-frame composite, the height map with a colour bar, a profile across the
    ridge against the truth), and that map's ``depth_um.npy``, ``depth.png``,
    ``summary.json``. Returns the record for paper.json (scalars first: the headline).
    """
    from microservo.cosim import scenario as scenario_mod
    from microservo.cosim.loop.master import build_optics

    if isinstance(repeats, bool) or int(repeats) != repeats or repeats < 1:
        raise InputError(f"repeats = {repeats!r}: must be an integer >= 1 (>= 2 for a repeatability)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    seeds = [first_seed + i for i in range(int(repeats))]
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(seeds) + len(methods), unit="step", desc="dfd", leave=False)
    stacks, offsets = [], []
    for s in seeds:
        sc = scenario_mod.load(None, [*FIGURE6_OVERRIDES, f"run.seed={s}"])
        rng = np.random.default_rng([s, 0xDFD])
        off = float(rng.uniform(-0.5, 0.5))
        delta = build_optics(sc).depth_of_field_m
        stack, truth, optics = acquire_scenario_stack(sc, z_offset_m=off * delta)
        stacks.append(stack)
        offsets.append(off * delta)
        if bar is not None:
            bar.update(1)
    t_acq = time.perf_counter() - t_start
    w = sc.dfd.window_px
    rows, head_maps = [], None
    t_maps = time.perf_counter()
    for m in methods:
        per_it = {it: ([], []) for it in interpolations}
        for i, stack in enumerate(stacks):
            f = focus_measure(stack.frames, m, window_px=w, optics=optics)
            for it in interpolations:
                dm = depth_from_focus(f, stack.z_encoder_m, it, method=m, border_px=w // 2)
                per_it[it][0].append(dm.depth_m.astype(np.float32))
                per_it[it][1].append(dm.reliable)
                if (m, it) == HEADLINE and i == 0:
                    head_maps = dm
            del f
        for it in interpolations:
            d = np.stack(per_it[it][0]).astype(float)
            ok = np.stack(per_it[it][1])
            err = (d - truth[None])[ok]
            rms = float(np.sqrt(np.mean(err ** 2))) if err.size else float("nan")
            rep = repeatability(d, ok)
            rows.append({"measure": m, "interpolation": it, "coverage": float(ok.mean()),
                         "rms_error_um": rms * 1e6, "rms_error_dof": rms / optics.depth_of_field_m,
                         "bias_um": float(err.mean()) * 1e6 if err.size else float("nan"),
                         "repeatability_um": rep["rms_sd_um"], "repeatability_median_um": rep["median_sd_um"],
                         "repeatability_n_px": rep["n_px"]})
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    t_maps = time.perf_counter() - t_maps
    head = next((r for r in rows if (r["measure"], r["interpolation"]) == HEADLINE), rows[0])
    delta_um = optics.depth_of_field_m * 1e6
    if head_maps is not None:
        fs0 = stacks[0]
        write_depth_outputs(head_maps, out, method=HEADLINE[0], window_px=w, seed=seeds[0],
                            extra={"source": "microservo paper: Figure 6", "objective": "100X",
                                   "scene": "file_serration", "truth": depth_accuracy(head_maps, truth,
                                                                                      optics.depth_of_field_m)})
        plot_figure6(out / "figure6_depth_map.png", fs0.frames, head_maps, truth, optics, head)
    from microservo.cosim.paper_table import PAPER_DFD_REPEATABILITY_UM

    return {
        "measure": head["measure"], "interpolation": head["interpolation"],
        "repeatability_um": head["repeatability_um"], "paper_repeatability_um": PAPER_DFD_REPEATABILITY_UM,
        "rms_error_um": head["rms_error_um"], "rms_error_dof": head["rms_error_dof"], "bias_um": head["bias_um"],
        "coverage": head["coverage"], "depth_of_field_um": delta_um, "paper_step_um": PAPER_STEP_UM,
        "n_frames": int(stacks[0].frames.shape[0]), "image_size_px": f"{optics.image_size[0]}x{optics.image_size[1]}",
        "window_px": w, "repeats": len(seeds),
        "acquisition_s": round(t_acq, 2), "depth_maps_s": round(t_maps, 2),
        "seeds": seeds, "z_start_offsets_um": [o * 1e6 for o in offsets],
        "z_first_frame_um": [float(s.z_encoder_m[0] * 1e6) for s in stacks],
        "in_focus_range_um": [float(truth.min() * 1e6), float(truth.max() * 1e6)],
        "statistics": {
            "rms_error": "sqrt(mean((depth - truth)^2)) over the reliable pixels of all repeats pooled",
            "repeatability": "per-pixel sample SD (ddof 1) of the depth over the repeats, over pixels reliable "
                             "in all of them; its RMS (pooled SD, the headline) and its median",
            "repeats_differ_in": "camera noise seed and a seeded start offset of the stack, uniform in +-Δ/2",
        },
        "table": rows,
        "figure": "figure6_depth_map.png",
    }


def plot_figure6(path, frames, dm, truth_m, optics, head: dict) -> Path:
    """Figure 6-like: sharpest-frame composite, height map with a colour bar, ridge profile vs truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    composite = np.take_along_axis(frames, dm.peak_index[None].astype(np.intp), axis=0)[0]
    height_um = -dm.depth_m * 1e6  # h = focus_z - z_best, focus_z = 0
    truth_h_um = -truth_m * 1e6
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.3), gridspec_kw={"width_ratios": [1, 1.15, 1.1]})
    ax = axes[0]
    ax.imshow(composite, cmap="gray", vmin=0, vmax=255)
    ax.set_title("sharpest frame per pixel (composite)", fontsize=9)
    ax.set_xlabel("column [px]")
    ax.set_ylabel("row [px]")
    ax = axes[1]
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.6")
    im = ax.imshow(np.ma.masked_invalid(height_um), cmap=cmap, interpolation="nearest")
    cb = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    cb.set_label("surface height [µm]")
    ax.set_title(f"dense depth map ({head['measure']}, {head['interpolation']}; grey: masked)", fontsize=9)
    ax.set_xlabel("column [px]")
    ax = axes[2]
    x_um = (np.arange(height_um.shape[1]) - (height_um.shape[1] - 1) / 2) * optics.object_pixel_m[0] * 1e6
    with np.errstate(all="ignore"):
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            prof = np.nanmedian(height_um, axis=0)
    ax.plot(x_um, np.median(truth_h_um, axis=0), "k-", lw=1, label="ground truth (scene height map)")
    ax.plot(x_um, prof, ".", ms=2, color="C1", label="depth from focus (median over rows)")
    ax.set_xlabel("position across the ridge [µm]")
    ax.set_ylabel("height [µm]")
    ax.set_title(f"RMS error {head['rms_error_um']:.2f} µm = {head['rms_error_dof']:.3f} Δ, "
                 f"repeatability {head['repeatability_um']:.2f} µm (paper ≈ 8)", fontsize=9)
    ax.grid(True, alpha=0.4)
    ax.legend(fontsize=8, loc="lower center")
    fig.suptitle(f"File serration at {optics.name}: {frames.shape[0]} frames in steps of "
                 f"Δ = {optics.depth_of_field_m * 1e6:.2f} µm (cf. the paper's Figure 6)", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def table(result: dict) -> str:
    """The Figure 6 table (every measure x interpolation) as text, headline marked."""
    from microservo.cosim.output.terminal import format_table

    rows = []
    for r in result["table"]:
        mark = " *" if (r["measure"], r["interpolation"]) == (result["measure"], result["interpolation"]) else ""
        rows.append([r["measure"] + mark, r["interpolation"], f"{r['coverage']:.1%}", f"{r['rms_error_um']:.2f}",
                     f"{r['rms_error_dof']:.3f}", f"{r['bias_um']:+.2f}", f"{r['repeatability_um']:.2f}",
                     f"{r['repeatability_median_um']:.2f}"])
    return format_table(["measure", "interpolation", "coverage", "RMS err µm", "RMS err Δ", "bias µm",
                         "rep. µm (RMS SD)", "rep. µm (median SD)"], rows)
