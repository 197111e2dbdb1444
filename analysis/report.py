"""The control-design report: one self-contained HTML file, its PNG figures and report.json.

:func:`build_report` runs, in order (each a section of the HTML and a key of the JSON):

1. ``table1`` -- the paper's servo experiment (:func:`microservo.cosim.experiments.table1.servo_experiment`,
   ``repeats`` seeds per objective) beside Table 1's values, and Figure 5 (seed 1 steps);
2. ``prediction_vs_cosimulation`` -- :func:`microservo.analysis.compare.compare_paper` (seed 1);
3. ``design`` -- python-control figures per objective: poles, damping, margins, largest
   stable latency; pole maps as Q varies; predicted steps;
3a. ``stage_fit`` -- the built-in stage identified from its own response
   (:mod:`microservo.analysis.identify`) beside its physical model: orders, NRMSE, the fit plot, a
   held 1 mm/s command, and the predicted settling at each objective with either model;
4. ``latency`` -- the predicted figures for 0..3 frames of latency, and the latency / gain
   sweep of :func:`microservo.analysis.compare.sweep` (where prediction and co-simulation part, and why);
4a. ``robustness`` -- :mod:`microservo.analysis.robust`: the margins table (gain, phase, disk; the
   rotation, scale and delay each objective tolerates; the flips), the calibration-error maps at
   0, 0.5 and 1 frame of extra delay, the fractional-latency curve, the jitter's Monte-Carlo settling
   beside seeded co-simulation, and (not ``quick``) the design search of :mod:`microservo.analysis.search`;
5. ``thermal`` -- the thermal hold (``microservo.analysis.check.BUILTIN_SCENARIOS["thermal_hold"]``,
   90 s simulated; 10 s with ``quick``): encoder-only drift beside the servo's hold;
6. ``depth_from_defocus`` -- Figure 6 from :func:`microservo.cosim.experiments.figure6.dfd_experiment`
   (skipped with ``quick``, where the JSON holds ``{"included": false, "skipped_quick": true}``);
7. ``sweep`` (only with ``sweep_dir``) -- a finished sweep (:mod:`microservo.cosim.batch.summary`):
   the per-point percentile table, the accept verdicts and the heat map.

``quick`` (for tests): one seed per objective, a coarser pole map, a two-case sweep at
20X, a 10 s thermal hold, no depth from defocus. Every figure is a PNG in ``out`` and is embedded in
the HTML as base64, so the page has no external reference and opens offline.
"""
from __future__ import annotations

import base64
import html
import math
from concurrent.futures import Executor, ThreadPoolExecutor
from pathlib import Path

import control
import numpy as np

from microservo import __version__
from microservo.analysis import compare as cmp
from microservo.analysis import plots
from microservo.analysis.analyze import analyze
from microservo.analysis.check import BUILTIN_SCENARIOS, metrics_of, scenario_of
from microservo.analysis.design import design_from_scenario, design_matrices
from microservo.analysis.design_stage import held_velocity_response, stage_for
from microservo.analysis.prediction import SETTLING_BAND, closed_loop, figures, step_response
from microservo.cosim import scenario as scenario_mod
from microservo.cosim.batch import columns
from microservo.cosim.batch import summary as sweep_summary
from microservo.cosim.experiments.figure6 import Figure6Job, dfd_experiment
from microservo.cosim.experiments.table1 import servo_experiment
from microservo.cosim.output.files import atomic_write_text, write_json
from microservo.cosim.output.plots import plot_figure5, plot_thermal
from microservo.cosim.output.run import run_and_write
from microservo.cosim.output.terminal import progress as progress_bar
from microservo.cosim.paper_table import OBJECTIVES, PAPER_DFD_REPEATABILITY_UM, PAPER_SETTLING_TIME_S
from microservo.errors import InputError

#: Latencies of the sensitivity table (frames).
LATENCIES = (0, 1, 2, 3)
QUICK_THERMAL_DURATION_S = 10.0
QUICK_SWEEP_CASES = ({"latency_frames": 0, "l": 0.002}, {"latency_frames": 1, "l": 0.02})


def _fmt(v, digits: int = 4) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (float, np.floating)):
        return "–" if not math.isfinite(v) else f"{v:.{digits}g}"
    return html.escape(str(v))


def html_table(headers, rows) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in headers)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def embed_png(path: Path, alt: str) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return f'<figure><img alt="{html.escape(alt)}" src="data:image/png;base64,{data}"><figcaption>{html.escape(alt)}</figcaption></figure>'


def table1_section(out: Path, repeats: int, progress: bool, executor: Executor | None = None) -> tuple[dict, str]:
    servo = servo_experiment(OBJECTIVES, repeats, out=out, progress=progress, executor=executor)
    records = servo.records
    fig = plot_figure5(servo.curves, out / "figure5_step_responses.png", PAPER_SETTLING_TIME_S)
    rows = []
    for r in records:
        p = r["paper"]
        rows.append([r["objective"], p["numerical_aperture"], r["numerical_aperture"], r["gain_q"],
                     p["resolution_um"], r["resolution_um"], p["depth_of_field_um"], r["depth_of_field_um"],
                     p["step_um"], r["step_um"], p["settling_time_s"], r["settling_time_s"], r["overshoot_pct"],
                     p["repeatability_um"], r["repeatability_um"], ", ".join(r["statuses"])])
    body = ("<p>The paper's 50 px step at each objective with Table 1's Q and the scenario defaults, "
            f"{repeats} seed(s) each (seeds {', '.join(map(str, range(1, repeats + 1)))}); settling is the median, "
            "overshoot and steady-state error the largest, repeatability the largest distance between final positions. "
            "Paper / model side by side." + (" With one seed there is no repeatability to measure (shown as -)." if repeats == 1 else "")
            + "</p>"
            + html_table(["TM", "NA paper", "NA model", "Q", "R µm paper", "R µm model", "Δ µm paper", "Δ µm model",
                          "step µm paper", "step µm model", "settle s paper", "settle s median", "overshoot % max",
                          "repeat. µm paper", "repeat. µm model", "status"], rows)
            + embed_png(fig, "Figure 5: the 50 px step at four objectives (seed 1)"))
    return {"records": records, "repeats": repeats, "figure": fig.name}, body


def compare_section(out: Path, progress: bool) -> tuple[dict, str, list]:
    cs = cmp.compare_paper(progress=progress)
    path = out / "prediction_vs_cosimulation.png"
    plots.plot_comparisons(cs, path, "Prediction (python-control, stage model) vs co-simulation (seed 1)")
    body = ("<p>Predicted (python-control: eq. 15 closed by eq. 17 with the stage PID model) and co-simulated "
            "(FMU, camera, tracker; seed 1) step figures, by one definition (microservo.cosim.metrics: control.step_info on the "
            "frame samples, band max(2 %, deadband)). Tolerances: settling one vision period; overshoot the band "
            "(2 %-points).</p>" + html_table(cmp.TABLE_HEADERS, cmp.table_rows(cs))
            + embed_png(path, "Prediction vs co-simulation at the four objectives"))
    return {"comparisons": [c.as_dict() for c in cs], "figure": path.name}, body, cs


def design_section(out: Path, quick: bool) -> tuple[dict, str]:
    q_values = np.logspace(-2, 3, 21 if quick else 41)
    result = analyze(scenario_mod.load(None), OBJECTIVES, q_values)
    results = result.data["objectives"]
    pole_png, step_png = out / "pole_map.png", out / "predicted_steps.png"
    plots.plot_pole_map(result.loci, pole_png,
                        title="Closed-loop poles as Q varies (l = 0.02 image units, no latency, stage model)")
    plots.plot_steps(result.steps, step_png, result.first.step_px, SETTLING_BAND)
    rows = [[o, f["q_per_px2"], f["spectral_radius"], f["min_damping"], f["rise_time_s"], f["settling_time_s"],
             f["overshoot_pct"], f["gain_margin_db"], f["phase_margin_deg"], f["max_stable_latency_frames"]]
            for o, f in results.items()]
    body = ("<p>python-control figures of the paper's design at each objective (stage PID model from the FMU's "
            "parameters; margins loop-at-a-time, the smallest over the axes).</p>"
            + html_table(["objective", "Q 1/px²", "|z| max", "min damping", "rise s", "settle s", "overshoot %",
                          "GM dB", "PM deg", "max stable latency (frames)"], rows)
            + embed_png(pole_png, "Pole maps: closed-loop poles as Q varies, unit circle drawn")
            + embed_png(step_png, "Predicted 50 px step responses"))
    data = {"stage": result.data["stage"], "objectives": results, "pole_map": result.data["pole_map"],
            "figures": [pole_png.name, step_png.name]}
    return data, body


#: The held command of the stage-model comparison: speed (m/s) and frames.
HELD_V_M_S, HELD_FRAMES = 1e-3, 10


def stage_fit_section(out: Path) -> tuple[dict, str]:
    """The default scenario's stage identified, beside its physical model (the one the other sections use)."""
    sc = scenario_mod.load(None)
    base = design_from_scenario(sc)
    phys = stage_for(base.replace(stage_model="physical"))
    ident = stage_for(base.replace(stage_model="identified"))
    idn = ident.identification
    png = out / "stage_fit.png"
    plots.plot_stage_fit(idn, png)
    axes = {}
    for d, gp, gi in zip(base.dofs, phys, ident):
        yp, yi = (held_velocity_response(g, base.T_s, HELD_V_M_S, HELD_FRAMES) for g in (gp, gi))
        axes[d] = {**ident.summary()["axes"][d], "physical_states": int(control.ss(gp).nstates),
                   "held_step_max_diff_um": float(np.max(np.abs(yi - yp)) * 1e6)}
    objectives = {}
    for obj in OBJECTIVES:
        d = design_from_scenario(sc, obj)
        fp, fi = figures(d, phys), figures(d, ident)
        objectives[obj] = {k: {"physical": fp[k], "identified": fi[k]}
                           for k in ("settling_time_s", "overshoot_pct", "spectral_radius")}
        J = design_matrices(d).J
        yp, yi = (step_response(closed_loop(d, g), J, d.T_s, d.step_px, n_frames=15)[1]
                  for g in (phys, ident))
        objectives[obj]["step_max_diff_px"] = float(np.max(np.abs(yi - yp)))
    rows = [[d, f"{a['orders']['na']}, {a['orders']['nb']}, {a['orders']['nk']}", a["method"],
             a["nrmse"]["estimation"]["increment"], a["nrmse"]["validation"]["increment"],
             a["nrmse"]["validation"]["position"], a["velocity_gain"], a["physical_states"],
             a["held_step_max_diff_um"]] for d, a in axes.items()]
    obj_rows = [[o, v["settling_time_s"]["physical"], v["settling_time_s"]["identified"],
                 v["spectral_radius"]["physical"], v["spectral_radius"]["identified"], v["step_max_diff_px"]]
                for o, v in objectives.items()]
    body = (f"<p>Any stage's closed loop can be identified from its own response: each axis is driven through the "
            f"master's command path with a small bias speed and a seeded random binary perturbation (seeds "
            f"{axes[base.dofs[0]]['seeds']['estimation']} / {axes[base.dofs[0]]['seeds']['validation']} for estimation "
            "/ validation), and a discrete model at the vision period is fitted on the per-frame increment, the "
            "integrator exact (microservo.analysis.identify). NRMSE is 1 − ‖y − ŷ‖/‖y − mean y‖ of the model's free "
            "run. For the built-in StageServo the analysis uses its physical model; here the identified one is set "
            "beside it: the largest difference of the position over a "
            f"{HELD_V_M_S * 1e3:g} mm/s command held {HELD_FRAMES} frames (frame times), and the predicted "
            "step with either model (frame times; a settling time a frame apart with a step difference of a few "
            "hundredths of a pixel is a response on the edge of the band).</p>"
            + html_table(["axis", "na, nb, nk", "method", "NRMSE incr. est.", "NRMSE incr. val.", "NRMSE pos. val.",
                          "velocity gain", "physical states", "held step Δ µm"], rows)
            + html_table(["objective", "settle s physical", "settle s identified", "|z| max physical",
                          "|z| max identified", "step max |Δ| px"], obj_rows)
            + embed_png(png, "Stage identification: measured vs model on the validation record"))
    return {"stage": idn.stage_name, "command": idn.command, "T_s": idn.T, "seconds": idn.seconds_runs + idn.seconds_fit,
            "held_command": {"v_m_s": HELD_V_M_S, "frames": HELD_FRAMES}, "axes": axes, "objectives": objectives,
            "figure": png.name}, body


def latency_section(out: Path, quick: bool, progress: bool) -> tuple[dict, str]:
    table, stage = [], None
    for obj in OBJECTIVES:
        d0 = design_from_scenario(scenario_mod.load(None, cmp.paper_overrides(obj)))
        stage = stage_for(d0) if stage is None else stage
        for lat in LATENCIES:
            f = figures(d0.replace(latency_frames=lat), stage)
            table.append({k: f[k] for k in ("objective", "latency_frames", "spectral_radius", "stable", "min_damping",
                                            "settling_time_s", "overshoot_pct", "gain_margin_db", "phase_margin_deg")})
    lat_png = out / "latency_sensitivity.png"
    plots.plot_latency_sensitivity(table, lat_png, "Latency sensitivity (predicted, Table 1 Q, l = 0.02)")
    if quick:
        sweep = cmp.sweep(objectives=("20X",), cases=QUICK_SWEEP_CASES, ablate=True, progress=progress)
    else:
        sweep = cmp.sweep(progress=progress)
    sweep_png = out / "latency_gain_sweep.png"
    plots.plot_comparisons(sweep, sweep_png, "Latency / gain sweep: prediction vs co-simulation (seed 1)")
    abl_rows = [[c.label, m, a["settling_time_s"], a["overshoot_pct"], a["rms_diff_px"]]
                for c in sweep for m, a in c.ablations.items()]
    body = ("<p>Predicted figures as latency grows (Table 1 Q, l = 0.02; stage model).</p>"
            + html_table(["objective", "latency", "|z| max", "stable", "min damping", "settle s", "overshoot %",
                          "GM dB", "PM deg"], [list(r.values()) for r in table])
            + embed_png(lat_png, "Largest closed-loop pole vs latency")
            + "<h3>Where prediction and co-simulation part</h3>"
            "<p>Each case is co-simulated (seed 1) and re-run with one left-out mechanism removed at a time "
            "(deadband 0; a_max 660 m/s²; v/current/voltage limits lifted; 8·10⁶ counts/mm); the reason named is the "
            "mechanism whose removal alone brings the parted figure back within tolerance (else the one closing most "
            "of the gap). With one frame of latency the loop is lightly damped and the settling time moves by half "
            "periods (~3 frames) for small amplitude changes.</p>"
            + html_table(cmp.TABLE_HEADERS, cmp.table_rows(sweep))
            + "<p>The same cases without each mechanism (settling s, overshoot %, RMS difference from the "
              "prediction, px):</p>"
            + html_table(["case", "removed", "settle s", "overshoot %", "rms Δ px"], abl_rows)
            + embed_png(sweep_png, "Latency / gain sweep: predicted (line) vs co-simulated (markers)"))
    return {"latencies": list(LATENCIES), "predicted": table, "sweep": [c.as_dict() for c in sweep],
            "figures": [lat_png.name, sweep_png.name]}, body


#: The jitter of the robustness section: 10 ms of computation and up to 20 ms more, uniform.
JITTER_OVERRIDES = ("timing.compute_s=0.010", "timing.jitter_s=0.020", "timing.jitter_distribution='uniform'")


def robustness_section(out: Path, quick: bool, progress: bool) -> tuple[dict, str]:
    """The calibration-error maps, the margins table, latency and jitter, and (not ``quick``) the design search."""
    from microservo.analysis import robust, search
    from microservo.cosim.loop.master import run_scenario
    from microservo.cosim.metrics import step_metrics

    sc = scenario_mod.load(None)
    objectives = ("100X",) if quick else OBJECTIVES
    grid = {} if not quick else {"scales": robust.MAP_SCALES[::3], "rotations_deg": robust.MAP_ROTATIONS_DEG[::3]}
    rob = robust.robustness(sc, OBJECTIVES, maps=False)
    mapped = robust.robustness(sc, objectives, maps=True, **grid)
    map_png, lat_png, jit_png = out / "calibration_maps.png", out / "latency_fractional.png", out / "jitter_settling.png"
    plots.plot_calibration_maps({k: v["maps"] for k, v in mapped.items()}, map_png)
    plots.plot_latency_curves({k: v["latency"] for k, v in mapped.items()}, lat_png)
    jsc = scenario_mod.load(None, list(JITTER_OVERRIDES))
    seeds = 2 if quick else 5
    jitter, cosim = {}, {}
    for name in objectives:
        d = design_from_scenario(jsc, name)
        jitter[name] = robust.jitter_monte_carlo(d, samples=30 if quick else robust.MC_SAMPLES)
        runs = []
        for seed in range(1, seeds + 1):
            r = run_scenario(jsc.replace(optics__objective=name, run__seed=seed))
            m = step_metrics(r.vision.t_s, r.vision.error_px, r.step_vector_px, jsc.controller.deadband_px)
            runs.append(m.settling_time_s if r.status == "ok" and math.isfinite(m.settling_time_s) else None)
        cosim[name] = runs
    plots.plot_jitter(jitter, jit_png, cosim, "Settling with 10 ms compute and up to 20 ms uniform jitter")
    data = {"margins": {k: v["margins"] for k, v in rob.items()}, "figures": {k: v["figures"] for k, v in rob.items()},
            "maps": {k: v["maps"] for k, v in mapped.items()}, "latency": {k: v["latency"] for k, v in mapped.items()},
            "jitter": {"overrides": list(JITTER_OVERRIDES), "monte_carlo": jitter, "cosim_settling_s": cosim,
                       "cosim_seeds": list(range(1, seeds + 1))},
            "figures_files": [map_png.name, lat_png.name, jit_png.name]}
    jrows = [[k, m["p50_s"], m["p95_s"], m["max_s"], m["settled_fraction"], m["worst_case"]["settling_time_s"],
              m["no_jitter"]["settling_time_s"], ", ".join("–" if v is None else f"{v:.3g}" for v in cosim[k])]
             for k, m in jitter.items()]
    body = ("<p>The controller's map is the true one through an error E (controller.map_*: scale, rotation, flip, or "
            "a 2×2 matrix); the rig's delay is the exposure's midpoint, readout and computation, a fractional frame "
            "(modified z-transform of the stage model), plus per-frame jitter ([timing]). Margins below: gain/phase "
            "(loop at a time), the symmetric disk margin α (python-control's disk_margins, per axis, smallest shown) "
            "and what the design tolerates: the largest rotation error, the uniform scale range, the extra delay "
            "and each mirror's verdict. \"run settle s\" and \"run settle range s\": the scenario's run "
            "predicted on the stage FMU over seeded draws of the tracker's measurement noise (measured on the "
            "scenario's frames), their median and range; a wide range says the run's settling depends on "
            "sub-pixel noise (a loop at rest at the edge of the settling band), and a run lies anywhere in it.</p>"
            + html_table(robust.MARGIN_HEADERS, robust.margin_rows(rob))
            + embed_png(map_png, "Stability (red boundary) and predicted settling over scale × rotation error, at "
                                 "0, 0.5 and 1 frame of extra delay; + the nominal design")
            + embed_png(lat_png, "Largest closed-loop pole as a fractional delay grows")
            + "<p>Jitter (" + html.escape(" ".join(JITTER_OVERRIDES)) + "): the Monte-Carlo settling percentiles of "
              "the time-varying linear loop (the master's seeded draws), the worst case (the LTI loop at the largest "
              f"delay) and the co-simulated settling of seeds 1..{seeds}.</p>"
            + html_table(["objective", "MC p50 s", "MC p95 s", "MC max s", "settled fraction", "worst case s",
                          "no jitter s", "co-simulated s"], jrows)
            + embed_png(jit_png, "Settling under jitter: Monte Carlo, worst case, co-simulation"))
    if quick:
        data["design_search"] = {"included": False, "skipped_quick": True}
        body += "<p class='hook'><b>Design search not included</b> in --quick; run `microservo design`.</p>"
        return data, body
    rec = search.design_search(sc, OBJECTIVES, out / "design_search", top=2, seeds=3, progress=progress)
    srows = []
    for name, res in rec["objectives"].items():
        ch, t1 = res["chosen"], res["table1_cosim"]
        srows.append([name, None if ch is None else ch["q"], None if ch is None else ch["predicted"]["settling_time_s"],
                      None if ch is None else ch["settling_median_s"], None if ch is None else ch["overshoot_max_pct"],
                      search.table1_q(name), res["table1"]["settling_time_s"], None if t1 is None else t1["settling_median_s"],
                      None if t1 is None else t1["overshoot_max_pct"]])
    data["design_search"] = {"included": True, **{k: v for k, v in rec.items() if k != "objectives"},
                             "objectives": {k: {kk: vv for kk, vv in v.items() if kk != "rows"} | {"rows": v["rows"]}
                                            for k, v in rec["objectives"].items()}}
    body += ("<h3>Design search</h3><p>The fastest Q per objective under the default constraints of `microservo "
             f"design` ({html.escape(str(rec['constraints']))}), searched on the linear model, its best two "
             "candidates and Table 1's Q co-simulated with seeds 1..3 (the sweep engine).</p>"
             + html_table(["objective", "Q found", "predicted settle s", "co-sim median s", "co-sim OS % max",
                           "Q Table 1", "T1 predicted s", "T1 co-sim median s", "T1 OS % max"], srows))
    return data, body


def thermal_section(out: Path, quick: bool) -> tuple[dict, str]:
    sc = scenario_of("thermal_hold")
    if quick:
        sc = sc.replace(run__duration_s=QUICK_THERMAL_DURATION_S)
    res = run_and_write(sc, None)
    summary, th = res.summary, res.summary["thermal"]
    png = out / "thermal.png"
    plot_thermal(res.run, th, summary["object_pixel_um"], png)
    rows = [["duration (s)", th["duration_s"]], ["ΔT (K), τ (s)", f"{th['dT_K']} K, {th['tau_s']} s"],
            ["expected growth α L ΔT (µm)", th["expected_drift_um"]],
            ["encoder-only drift (µm)", th["encoder_only_drift_um"]],
            ["encoder-only drift (px)", th["encoder_only_drift_px"]],
            ["visual servo max error after 1 s (px)", th["visual_servo_max_error_px"]],
            ["visual servo max error (µm)", th["visual_servo_max_error_um"]],
            ["deadband (px)", th["deadband_px"]], ["hold margin (px)", th["hold_margin_px"]],
            ["held within deadband + margin", th["held_within_deadband"]],
            ["servo's encoder correction x, y (µm)", ", ".join(f"{v:.3f}" for v in th["visual_servo_encoder_correction_um"])]]
    note = (f" Shortened to {QUICK_THERMAL_DURATION_S:g} s simulated (--quick)." if quick else "")
    body = ("<p>The thermal hold (examples/thermal_hold.toml as built-in overrides: "
            f"{html.escape(' '.join(BUILTIN_SCENARIOS['thermal_hold']))}).{note} Encoder-only positioning holds its "
            "count while the screws grow; the visual servo sees the part and moves the encoder to cancel it.</p>"
            + html_table(["metric", "value"], rows) + embed_png(png, "Thermal growth: encoder-only drift vs visual servo"))
    th_json = {k: v for k, v in th.items() if k != "encoder_only_series"}
    return {"scenario": "thermal_hold", "duration_s": float(sc.run.duration_s), "seed": int(sc.run.seed),
            "quick": quick, "summary": th_json, "metrics": metrics_of(summary),
            "encoder_only_series": th["encoder_only_series"], "figure": png.name}, body


def dfd_repeats(repeats: int) -> int:
    """Figure 6's seeded stacks for a report of ``repeats`` seeds: at least two (a repeatability needs two)."""
    return max(2, repeats)


def dfd_section(out: Path, progress: bool, repeats: int = 5, quick: bool = False,
                result: dict | None = None) -> tuple[dict, str]:
    """Figure 6 (depth from defocus, :func:`microservo.cosim.experiments.figure6.dfd_experiment` into
    ``out``/dfd, or its ``result`` computed there beforehand); skipped with ``quick``."""
    if quick:
        return ({"included": False, "skipped_quick": True},
                "<p class='hook'><b>Not included:</b> skipped in --quick (it acquires several seeded 30-frame "
                "focal stacks); run the report without --quick for the paper's Figure 6 (focal stack at 100X in "
                "steps of Δ = 8.6 µm, depth map of a file serration, repeatability ≈ 8 µm).</p>")
    dfd_dir = out / "dfd"
    if result is None:
        result = dfd_experiment(dfd_dir, dfd_repeats(repeats), progress=progress)
    pngs = sorted(dfd_dir.rglob("*.png"))
    scalars = [[k, v] for k, v in result.items() if isinstance(v, (int, float, str, bool)) or v is None]
    body = (f"<p>Depth from defocus; the paper reports a repeatability of about {PAPER_DFD_REPEATABILITY_UM:g} µm.</p>"
            + html_table(["quantity", "value"], scalars)
            + "".join(embed_png(p, p.stem.replace("_", " ")) for p in pngs))
    return {"included": True, "paper_repeatability_um": PAPER_DFD_REPEATABILITY_UM,
            "result": result, "figures": [str(p.relative_to(out)) for p in pngs]}, body


def _task_rows(sm) -> tuple[list, list]:
    """A task sweep's table (:func:`microservo.cosim.batch.summary.task_table`), a failing point's reasons shown."""
    headers, rows = sweep_summary.task_table(sm)
    return headers, [r[:-1] + ["pass" if p["passed"] else f"FAIL: {p['why']}"] for r, p in zip(rows, sm.points)]


def sweep_section(out: Path, sweep_dir) -> tuple[dict, str]:
    """A finished sweep in ``sweep_dir``: its per-point table, verdicts and heat map (drawn into ``out``)."""
    sm = sweep_summary.summarize(sweep_dir)
    keys = sm.meta["grid_keys"]
    rows = []
    task = columns.is_task(sm.metrics)
    for p in [] if task else sm.points:
        st = p["statistics"]
        rows.append([p["point"], *(p["values"][k] for k in keys), f"{p['runs']}/{p['expected_runs']}", p["ok_fraction"],
                     st["settling_time_s"]["median"], st["settling_time_s"]["p95"], st["overshoot_pct"]["max"],
                     st["steady_state_error_um"]["p95"], *(p["criteria"][c] for c in sm.criteria),
                     "pass" if p["passed"] else f"FAIL: {p['why']}"])
    png = sweep_summary.write_heatmap(sm, out / f"sweep_{sm.heatmap.file_name}")
    verdicts = "".join(f"<li>{html.escape(line)}</li>" for line in sweep_summary.verdict_lines(sm))
    body = (f"<p>The sweep {html.escape(str(sm.meta['sweep_file']))} ({html.escape(str(sweep_dir))}): "
            f"{sm.meta['total_runs']} runs, {sm.meta['runs_per_point']} per point (samples × repeats); statistics over "
            "the runs of a point, percentiles by numpy's linear definition, "
            + ("a task's time, placement errors (µm) and each phase's time; a phase a task did not reach has no time "
               "(nan).</p>" if task else "a run that did not settle counted as an infinite settling time (shown as "
               "–).</p>")
            + (html_table(*_task_rows(sm)) if task else
               html_table(["point", *keys, "runs", "ok fraction", "settle median s", "settle p95 s", "overshoot max %",
                           "sse p95 µm", *sm.criteria, "verdict"], rows))
            + f"<ul>{verdicts}</ul>"
            + (embed_png(png, f"{sm.heatmap.quantity} over {sm.heatmap.x} × {sm.heatmap.y}") if png else
               "<p>No heat map: the sweep has fewer than two grid keys.</p>"))
    data = {"dir": str(sweep_dir), **sm.as_dict(), "figure": png.name if png else None}
    return data, body


CSS = """body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:0.85em}th,td{border:1px solid #bbb;padding:3px 7px;text-align:right}
th{background:#eee}td:first-child{text-align:left}figure{margin:1em 0}img{max-width:100%}
figcaption{font-size:0.85em;color:#555}.hook{background:#fff6d5;border:1px solid #e0c060;padding:0.6em}
code{background:#f3f3f3;padding:0 3px}"""


def build_report(out_dir, repeats: int = 5, quick: bool = False, progress: bool = False, sweep_dir=None,
                 executor: Executor | None = None) -> dict:
    """Run everything, write ``out_dir``/report.html, report.json and the PNGs; return the JSON dict.

    ``sweep_dir``: also a section on the sweep whose results are there (``microservo report --sweep DIR``).
    ``executor`` (a ``concurrent.futures.Executor``, e.g. :func:`microservo.cosim.batch.executor.open_pool`'s):
    Table 1's runs and Figure 6's stacks go to it, the stacks first (the longest tasks, queued here before the
    runs; a thread collects them while the other sections compute here); the report does not depend on
    where they ran."""
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise InputError(f"--repeats {repeats!r}: must be a whole number >= 1")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if quick:
        repeats = 1
    names = ["Table 1 and Figure 5", "prediction vs co-simulation", "design figures and pole maps",
             "stage identification", "latency sensitivity", "robustness", "thermal growth", "depth from defocus"]
    stages = progress_bar(len(names), "report", "stage", enabled=progress, leave=True)
    inner = False  # the stage bar is the report's progress; runs inside stay quiet
    sections, data = [], {}
    side = ThreadPoolExecutor(1) if executor is not None and not quick else None
    dfd_future = (side.submit(Figure6Job(out / "dfd", dfd_repeats(repeats), executor=executor).result)
                  if side is not None else None)
    try:
        d, body = table1_section(out, repeats, inner, executor)
        data["table1"] = d
        sections.append(("table1", names[0], body))
        stages.update(1)
        d, body, _ = compare_section(out, inner)
        data["prediction_vs_cosimulation"] = d
        sections.append(("compare", names[1], body))
        stages.update(1)
        d, body = design_section(out, quick)
        data["design"] = d
        sections.append(("design", "Design figures: poles, margins, pole maps", body))
        stages.update(1)
        d, body = stage_fit_section(out)
        data["stage_fit"] = d
        sections.append(("stage_fit", "Stage model: identified from the stage's response vs physical", body))
        stages.update(1)
        d, body = latency_section(out, quick, inner)
        data["latency"] = d
        sections.append(("latency", "Latency sensitivity and where the prediction parts", body))
        stages.update(1)
        d, body = robustness_section(out, quick, inner)
        data["robustness"] = d
        sections.append(("robustness", "Robustness: calibration error, fractional latency, jitter, disk margins, "
                                       "design search", body))
        stages.update(1)
        d, body = thermal_section(out, quick)
        data["thermal"] = d
        sections.append(("thermal", "Thermal growth: encoder-only vs visual servo", body))
        stages.update(1)
        d, body = dfd_section(out, inner, repeats, quick, None if dfd_future is None else dfd_future.result())
        data["depth_from_defocus"] = d
        sections.append(("dfd", "Depth from defocus (Figure 6)", body))
        stages.update(1)
        if sweep_dir is not None:
            d, body = sweep_section(out, sweep_dir)
            data["sweep"] = d
            sections.append(("sweep", "Sweep: per-point statistics and acceptance", body))
    finally:
        stages.close()
        if side is not None:
            side.shutdown(wait=True, cancel_futures=True)
    meta = {"tool": "microservo report", "version": __version__, "quick": quick, "repeats": repeats,
            "seeds": list(range(1, repeats + 1)), "compare_seed": 1, "T_s": 1 / 30}
    report = {**meta, **data}
    write_json(out / "report.json", report)
    toc = "".join(f"<li><a href='#{sid}'>{html.escape(title)}</a></li>" for sid, title, _ in sections)
    parts = "".join(f"<section id='{sid}'><h2>{html.escape(title)}</h2>{body}</section>" for sid, title, body in sections)
    page = (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>microservo control-design report</title>"
            f"<style>{CSS}</style></head><body><h1>microservo control-design report</h1>"
            f"<p>microservo {html.escape(__version__)}; {'quick run (--quick): ' if quick else ''}{repeats} seed(s) per "
            f"objective for Table 1, seed 1 for the comparisons. Every number here is also in report.json.</p>"
            f"<ol>{toc}</ol>{parts}</body></html>\n")
    atomic_write_text(out / "report.html", page)
    return report
