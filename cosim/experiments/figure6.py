"""The paper's Figure 6 experiment (section 5.3): depth from focus of the file serration at 100X, repeated with seeds.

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

import time
from concurrent.futures import Executor, ThreadPoolExecutor
from pathlib import Path

import numpy as np

from microservo.cosim import components
from microservo.cosim import scenario as scenario_mod
from microservo.cosim.experiments.dfd import acquire_scenario_stack, depth_accuracy
from microservo.cosim.output.depth_map import write_depth_outputs
from microservo.cosim.output.files import save_figure, write_json
from microservo.cosim.output.plots import figure6_figure, retitle_figure6
from microservo.cosim.output.terminal import format_table
from microservo.cosim.output.terminal import progress as progress_bar
from microservo.cosim.paper_table import PAPER_DFD_REPEATABILITY_UM, PAPER_DFD_STEP_UM
from microservo.cosim.vision.depth import INTERPOLATIONS, depth_maps, stack_model, stack_shared
from microservo.cosim.vision.focus import METHODS, focus_measure
from microservo.errors import InputError

#: The headline row of the Figure 6 table (the paper's frequency measure, Nayar & Nakagawa's interpolation).
HEADLINE = ("fft", "gaussian")
#: Threads computing the table's rows after the last stack (beside the one drawing the figure).
ROW_THREADS = 2
#: Scenario overrides of the paper's Figure 6 experiment (the rest are the defaults).
FIGURE6_OVERRIDES = ("optics.objective=100X", "scene.name=file_serration", "dfd.n_frames=30",
                     'dfd.step_um="delta"', 'dfd.z_start_um="auto"', "dfd.window_px=15")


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


def stack_result(seed: int, head: bool = False, methods=METHODS, interpolations=INTERPOLATIONS) -> dict:
    """One seeded stack of the experiment (in a pool's worker or in-process): acquired, every focus
    measure taken once, every interpolation's depth map and reliability (float32 depth, metres).

    With ``head`` (the first seed's), the stack's frames and the headline map with every detail come
    back too, for the figure and the files :func:`write_head_outputs` writes (drawn where matplotlib
    is already imported: the process that makes the figure, not a pool's worker).
    """
    t0 = time.perf_counter()
    sc = scenario_mod.load(None, [*FIGURE6_OVERRIDES, f"run.seed={seed}"])
    rng = np.random.default_rng([seed, 0xDFD])
    off = float(rng.uniform(-0.5, 0.5))
    delta = components.build_optics(sc).depth_of_field_m
    stack, truth, optics = acquire_scenario_stack(sc, z_offset_m=off * delta)
    t1 = time.perf_counter()
    w = sc.dfd.window_px
    per, head_maps = {}, None
    shared = stack_shared(stack.frames)  # what the measures of one stack share (noise draws, texture)
    grey = shared["probe"].stack  # the frames as float32, converted once for every measure
    workspace = {}  # the depth maps' scratch arrays, reused from measure to measure
    for m in methods:
        f = focus_measure(grey, m, window_px=w, optics=optics)
        model = stack_model(stack.frames, m, measures=f, window_px=w, optics=optics, shared=shared)
        detail = m == HEADLINE[0] and head  # the map written out: every detail of it
        maps = depth_maps(f, stack.z_encoder_m, interpolations, method=m, border_px=w // 2, detail=detail,
                          workspace=workspace, **model)
        for it, dm in maps.items():
            per[m, it] = (dm.depth_m.astype(np.float32), dm.reliable)
        if detail and HEADLINE[1] in maps:
            head_maps = maps[HEADLINE[1]]
        del f, maps
    return {"seed": seed, "offset_m": off * delta, "z_first_m": float(stack.z_encoder_m[0]), "maps": per,
            "truth_m": truth, "optics": optics, "window_px": w, "n_frames": int(stack.frames.shape[0]),
            "frames": stack.frames if head else None, "head_map": head_maps,
            "acquisition_s": t1 - t0, "depth_maps_s": time.perf_counter() - t1}


def write_head_outputs(st: dict, out) -> None:
    """The headline map's files of a :func:`stack_result` made with ``head``: ``depth_um.npy``,
    ``depth_sigma_um.npy``, ``depth.png`` and ``summary.json`` in ``out``."""
    if st["head_map"] is None:
        return
    write_depth_outputs(st["head_map"], Path(out), method=HEADLINE[0], window_px=st["window_px"], seed=st["seed"],
                        extra={"source": "microservo paper: Figure 6", "objective": "100X",
                               "scene": "file_serration", "truth": depth_accuracy(st["head_map"], st["truth_m"],
                                                                                  st["optics"].depth_of_field_m)})


class Figure6Job:
    """Figure 6's stacks under way: :func:`stack_result` of each seed, submitted to ``executor`` (a
    ``concurrent.futures.Executor``) when the job is made, the first seed's first (the longest task:
    it also brings back its frames and headline map), or computed in this process by :meth:`result`
    without one. Made where the pool's queue is filled, so the stacks are queued before what is
    submitted after them; :meth:`result` can then wait for them from another thread."""

    def __init__(self, out, repeats: int = 5, *, first_seed: int = 1, methods=METHODS,
                 interpolations=INTERPOLATIONS, executor: Executor | None = None):
        if isinstance(repeats, bool) or int(repeats) != repeats or repeats < 1:
            raise InputError(f"repeats = {repeats!r}: must be an integer >= 1 (>= 2 for a repeatability)")
        self.out = Path(out)
        self.seeds = [first_seed + i for i in range(int(repeats))]
        self.methods, self.interpolations = tuple(methods), tuple(interpolations)
        self._args = [(s, s == self.seeds[0], self.methods, self.interpolations) for s in self.seeds]
        self._futures = (None if executor is None else
                         [executor.submit(stack_result, *a) for a in self._args])

    def result(self, progress: bool = False) -> dict:
        """The record of :func:`dfd_experiment`, with its files written into ``out``."""
        out, seeds, methods, interpolations = self.out, self.seeds, self.methods, self.interpolations
        out.mkdir(parents=True, exist_ok=True)
        bar = progress_bar(len(seeds), "dfd", "stack", enabled=progress)
        if self._futures is not None:
            results = (f.result() for f in self._futures)
        else:
            results = (stack_result(*a) for a in self._args)
        stacks, draft = [], None
        for st in results:
            if not stacks:  # the first seed's files and figure, drawn while the other stacks compute
                write_head_outputs(st, out)
                draft = _draft_figure(st)
            stacks.append(st)
            bar.update(1)
        bar.close()
        return _record(stacks, out, seeds, methods, interpolations, draft)


#: The headline row before the table is known: the figure's title laid out with these (retitle_figure6).
_PLACEHOLDER_HEAD = {"measure": HEADLINE[0], "interpolation": HEADLINE[1], "rms_error_um": 0.0,
                     "rms_error_dof": 0.0, "repeatability_um": 0.0}


def _draft_figure(st: dict):
    """Figure 6's figure of the first stack (:func:`stack_result` with ``head``), laid out with a
    placeholder title, or None without a headline map."""
    if st["head_map"] is None:
        return None
    return figure6_figure(st["frames"], st["head_map"], st["truth_m"], st["optics"], _PLACEHOLDER_HEAD)


def dfd_experiment(out, repeats: int = 5, progress: bool = False, *, first_seed: int = 1,
                   methods=METHODS, interpolations=INTERPOLATIONS, executor: Executor | None = None) -> dict:
    """The paper's Figure 6, reproduced and measured (module docstring).

    Writes into ``out``: ``figure6_depth_map.png`` (seed ``first_seed``, fft/gaussian: a
    sharpest-frame composite, the height map with a colour bar, a profile across the
    ridge against the truth), and that map's ``depth_um.npy``, ``depth.png``,
    ``summary.json``. Returns the record for paper.json (scalars first: the headline).
    With ``executor`` (a ``concurrent.futures.Executor``) the stacks (:func:`stack_result`) go
    to it; the record does not depend on where they ran (:class:`Figure6Job`).
    """
    return Figure6Job(out, repeats, first_seed=first_seed, methods=methods, interpolations=interpolations,
                      executor=executor).result(progress)


def _record(stacks: list, out: Path, seeds: list, methods, interpolations, draft=None) -> dict:
    """The Figure 6 table and record of the finished stacks (:func:`dfd_experiment`)."""
    optics, truth, w = stacks[0]["optics"], stacks[0]["truth_m"], stacks[0]["window_px"]

    def row(m, it):
        d = np.stack([st["maps"][m, it][0] for st in stacks]).astype(float)
        ok = np.stack([st["maps"][m, it][1] for st in stacks])
        err = (d - truth[None])[ok]
        rms = float(np.sqrt(np.mean(err ** 2))) if err.size else float("nan")
        rep = repeatability(d, ok)
        return {"measure": m, "interpolation": it, "coverage": float(ok.mean()),
                "rms_error_um": rms * 1e6, "rms_error_dof": rms / optics.depth_of_field_m,
                "bias_um": float(err.mean()) * 1e6 if err.size else float("nan"),
                "repeatability_um": rep["rms_sd_um"], "repeatability_median_um": rep["median_sd_um"],
                "repeatability_n_px": rep["n_px"]}

    keys = [(m, it) for m in methods for it in interpolations]
    first = HEADLINE if HEADLINE in keys else keys[0]
    done = {first: row(*first)}
    head = done[first]

    def draw_figure():
        fig = draft
        if not retitle_figure6(fig, head):  # another title's length: laid out afresh
            fig = figure6_figure(stacks[0]["frames"], stacks[0]["head_map"], truth, optics, head)
        save_figure(fig, out / "figure6_depth_map.png")

    # the figure (it needs the headline row only) beside the other rows, which share the cores
    # (numpy lets go of the GIL in their array operations); each row is the same on any thread
    with ThreadPoolExecutor(1 + ROW_THREADS) as pool:
        figure = pool.submit(draw_figure) if draft is not None else None
        pending = {key: pool.submit(row, *key) for key in keys if key not in done}
        done.update((key, f.result()) for key, f in pending.items())
        if figure is not None:
            figure.result()
    rows = [done[key] for key in keys]
    write_json(out / "timings.json", {"acquisition_s": sum(st["acquisition_s"] for st in stacks),
                                      "depth_maps_s": sum(st["depth_maps_s"] for st in stacks)})
    delta_um = optics.depth_of_field_m * 1e6
    return {
        "measure": head["measure"], "interpolation": head["interpolation"],
        "repeatability_um": head["repeatability_um"], "paper_repeatability_um": PAPER_DFD_REPEATABILITY_UM,
        "rms_error_um": head["rms_error_um"], "rms_error_dof": head["rms_error_dof"], "bias_um": head["bias_um"],
        "coverage": head["coverage"], "depth_of_field_um": delta_um, "paper_step_um": PAPER_DFD_STEP_UM,
        "n_frames": stacks[0]["n_frames"], "image_size_px": f"{optics.image_size[0]}x{optics.image_size[1]}",
        "window_px": w, "repeats": len(seeds),
        "seeds": seeds, "z_start_offsets_um": [st["offset_m"] * 1e6 for st in stacks],
        "z_first_frame_um": [st["z_first_m"] * 1e6 for st in stacks],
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


def table(result: dict) -> str:
    """The Figure 6 table (every measure x interpolation) as text, headline marked."""
    rows = []
    for r in result["table"]:
        mark = " *" if (r["measure"], r["interpolation"]) == (result["measure"], result["interpolation"]) else ""
        rows.append([r["measure"] + mark, r["interpolation"], f"{r['coverage']:.1%}", f"{r['rms_error_um']:.2f}",
                     f"{r['rms_error_dof']:.3f}", f"{r['bias_um']:+.2f}", f"{r['repeatability_um']:.2f}",
                     f"{r['repeatability_median_um']:.2f}"])
    return format_table(["measure", "interpolation", "coverage", "RMS err µm", "RMS err Δ", "bias µm",
                         "rep. µm (RMS SD)", "rep. µm (median SD)"], rows)
