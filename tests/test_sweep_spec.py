"""Sweep files: enumeration (grid, zip, samples, repeats, seeds), sampled values, stable run ids, and every problem at once."""
import hashlib
import json
import math

import numpy as np
import pytest
from scipy.stats import norm

from microservo.analysis.cli import EXIT_INPUT, main
from microservo.cosim import scenario as scenario_mod
from microservo.cosim.batch import ids, spec
from microservo.errors import ScenarioError

BASE = """
[run]
duration_s = 0.3
seed = 3

[stage.params]
y.F_coulomb = 4
"""


def write(path, text):
    path.write_text(text)
    return path


def test_product_of_grid_times_samples_times_repeats_in_a_fixed_order(tmp_path):
    f = write(tmp_path / "s.toml", BASE + """
[sweep]
repeats = 2
[sweep.grid]
"optics.objective" = ["20X", "500X"]
"controller.latency_frames" = [0, 1, 2]
[sweep.sample]
method = "lhs"
count = 3
seed = 11
[sweep.sample.axes]
"camera.read_noise_grey" = { uniform = [1.0, 3.0] }
"stage.params.x.counts_per_mm" = { normal = [8000, 200] }
""")
    sw = spec.load(f)
    assert len(sw.points) == 6 and len(sw.samples) == 3 and len(sw.runs) == 6 * 3 * 2
    assert sw.parameter_columns == ["optics.objective", "controller.latency_frames", "camera.read_noise_grey",
                                    "stage.params.x.counts_per_mm"]
    # the last grid key varies fastest, then samples, then repeats
    assert [p["controller.latency_frames"] for p in sw.points] == [0, 1, 2, 0, 1, 2]
    assert [(t.point, t.sample, t.repeat) for t in sw.runs[:4]] == [(0, 0, 0), (0, 0, 1), (0, 1, 0), (0, 1, 1)]
    # seeds run.seed + repeat; the same samples at every point (common random numbers)
    assert {t.seed for t in sw.runs} == {3, 4}
    for s in range(3):
        drawn = {json.dumps({k: t.params[k] for k in sw.parameter_columns[2:]}) for t in sw.runs if t.sample == s}
        assert len(drawn) == 1
    # each run's scenario carries its values; sampled stage parameters merge into the base file's
    t = sw.runs[-1]
    sc = scenario_mod.from_dict(t.scenario, base_dir=t.base_dir)
    assert sc.optics.objective == "500X" and sc.controller.latency_frames == 2 and sc.run.seed == 4
    assert sc.camera.read_noise_grey == t.params["camera.read_noise_grey"]
    assert sc.stage.params == {"y.F_coulomb": 4, "x.counts_per_mm": t.params["stage.params.x.counts_per_mm"]}
    assert len({t.id for t in sw.runs}) == len(sw.runs)
    assert spec.load(f).fingerprint() == sw.fingerprint()  # deterministic


def test_zip_takes_the_lists_side_by_side(tmp_path):
    sw = spec.load(write(tmp_path / "z.toml", """
[sweep]
combine = "zip"
[sweep.grid]
"optics.objective" = ["20X", "100X", "200X"]
"controller.q" = [90, 75, 100]
"""))
    assert [(p["optics.objective"], p["controller.q"]) for p in sw.points] == [("20X", 90), ("100X", 75), ("200X", 100)]
    assert len(sw.runs) == 3


def test_latin_hypercube_puts_one_sample_in_each_stratum_of_each_distribution(tmp_path):
    n = 16
    sw = spec.load(write(tmp_path / "l.toml", f"""
[sweep.sample]
method = "lhs"
count = {n}
seed = 5
[sweep.sample.axes]
"camera.read_noise_grey" = {{ uniform = [1.0, 3.0] }}
"stage.params.x.counts_per_mm" = {{ normal = [8000, 200] }}
"controller.latency_frames" = {{ uniform = [0, 2] }}
"""))
    noise = np.array([s["camera.read_noise_grey"] for s in sw.samples])
    counts = np.array([s["stage.params.x.counts_per_mm"] for s in sw.samples])
    # uniform: x = lo + u (hi - lo), one u per stratum [k/n, (k+1)/n)
    assert sorted(np.floor((noise - 1.0) / 2.0 * n).astype(int)) == list(range(n))
    # normal: x = mean + sd Phi^-1(u): one value between each pair of the n-quantiles
    strata = np.searchsorted(norm.ppf(np.arange(1, n) / n, 8000, 200), counts)
    assert sorted(strata) == list(range(n))
    # an integer key takes rounded values
    lat = [s["controller.latency_frames"] for s in sw.samples]
    assert all(isinstance(v, int) for v in lat) and set(lat) <= {0, 1, 2}


def test_sobol_needs_a_power_of_two_and_draws_reproducibly(tmp_path):
    text = """
[sweep.sample]
method = "sobol"
count = {n}
seed = 7
[sweep.sample.axes]
"camera.read_noise_grey" = {{ uniform = [1.0, 3.0] }}
"""
    a = spec.load(write(tmp_path / "a.toml", text.format(n=8)))
    b = spec.load(write(tmp_path / "b.toml", text.format(n=8)))
    assert a.samples == b.samples and len(a.samples) == 8
    assert all(1.0 <= s["camera.read_noise_grey"] <= 3.0 for s in a.samples)
    with pytest.raises(ScenarioError, match="power of 2"):
        spec.load(write(tmp_path / "c.toml", text.format(n=10)))


def test_a_run_has_the_same_id_in_every_sweep_file_that_contains_it(tmp_path):
    (tmp_path / "one").mkdir()
    (tmp_path / "two").mkdir()
    a = spec.load(write(tmp_path / "one" / "a.toml", """
[run]
duration_s = 0.3
[stage.params]
x.F_coulomb = 5
[sweep]
repeats = 2
[sweep.grid]
"optics.objective" = ["20X", "100X"]
"""))
    b = spec.load(write(tmp_path / "two" / "b.toml", """
[run]
duration_s = 0.3
seed = 2
[optics]
objective = "100X"
[sweep]
[sweep.grid]
"controller.latency_frames" = [1, 0]
"stage.params.x.F_coulomb" = [5.0]
"""))
    in_a = {(t.params["optics.objective"], t.seed): t.id for t in a.runs}
    in_b = {(t.params["controller.latency_frames"], t.seed): t.id for t in b.runs}
    # 100X, latency 0, seed 2, F_coulomb 5 (int in one file, float in the other): the same run
    assert in_a[("100X", 2)] == in_b[(0, 2)]
    assert len(set(in_a.values()) & set(in_b.values())) == 1
    # the id is the first 16 hex of SHA-256 of the canonical JSON of the resolved scenario
    t = next(t for t in b.runs if t.params["controller.latency_frames"] == 0)
    sc = scenario_mod.from_dict(t.scenario, base_dir=t.base_dir)
    data = sc.to_dict()
    data["stage"]["params"] = {"x.F_coulomb": 5.0}
    text = json.dumps(data, sort_keys=True, separators=(",", ":"))
    assert t.id == hashlib.sha256(text.encode()).hexdigest()[:16] == ids.run_id(sc)
    assert ids.run_id(sc.replace(run__seed=3)) != t.id


def test_every_problem_of_a_bad_sweep_file_in_one_error(tmp_path):
    f = write(tmp_path / "bad.toml", """
[run]
duration_s = 0.3
[sweep]
repeat = 2
combine = "zip"
accept = ["settling_time_s.p95 <= 0.133", "overshoot.max <= 5", "settling_time_s.p101 < 1", "status.ok_fraction >= x"]
[sweep.grid]
"controller.qq" = [1, 2]
"controller.q" = [75, -1]
"optics.objective" = ["20X", "30X", "100X"]
[sweep.sample]
method = "sobol"
count = 10
[sweep.sample.axes]
"optics.objective" = { uniform = [0, 1] }
"camera.read_noise_grey" = { normal = [2, 0] }
""")
    with pytest.raises(ScenarioError) as exc:
        spec.load(f)
    text = "\n".join(exc.value.problems)
    for expected in ('sweep.repeat: unknown key; did you mean repeats?',
                     "sweep.combine = 'zip': every grid list must have the same length",
                     "sweep.accept[1] = 'overshoot.max <= 5': unknown metric 'overshoot'",
                     "sweep.accept[2] = 'settling_time_s.p101 < 1': unknown statistic 'p101'",
                     "sweep.accept[3]",
                     'sweep.grid."controller.qq": unknown key path; did you mean controller.q',
                     'sweep.grid."controller.q"[1] = -1: controller.q = -1',
                     'sweep.grid."optics.objective"[1] = \'30X\': optics.objective',
                     "sweep.sample.count = 10: with method = 'sobol' it must be a power of 2",
                     'sweep.sample.axes."optics.objective": also in [sweep.grid]',
                     'sweep.sample.axes."camera.read_noise_grey"'):
        assert expected in text, (expected, text)
    assert len(exc.value.problems) == 11


def test_sampled_ends_and_combinations_are_checked_by_building_the_scenario(tmp_path):
    with pytest.raises(ScenarioError) as exc:
        spec.load(write(tmp_path / "e.toml", """
[sweep.sample]
method = "lhs"
count = 4
[sweep.sample.axes]
"camera.read_noise_grey" = { uniform = [-1.0, 3.0] }
"""))
    assert exc.value.problems == ['sweep.sample.axes."camera.read_noise_grey" = { uniform = [-1, 3] }, at its end '
                                  '-1.0: camera.read_noise_grey = -1.0 [grey levels]: must be between 0 and 65535 (at most the 16-bit full scale)']
    # each value alone is fine, the combination is not (the error at t = 0 is the step)
    with pytest.raises(ScenarioError) as exc:
        spec.load(write(tmp_path / "c.toml", """
[controller]
diverge_px = 400
[sweep]
[sweep.grid]
"step.px" = [50, 300]
"controller.diverge_px" = [100, 400]
"""))
    assert len(exc.value.problems) == 1
    assert exc.value.problems[0].startswith("sweep point 2 (step.px=300, controller.diverge_px=100), sample 0: "
                                            "controller.diverge_px = 100.0: must exceed step.px = 300.0")
    assert math.isclose(spec.load(write(tmp_path / "ok.toml", "[sweep]\n")).runs[0].seed, 1)


def test_a_bad_sweep_file_exits_2_with_every_problem_and_no_traceback(tmp_path, capsys):
    f = write(tmp_path / "bad.toml", """
[optics]
objective = "55X"
[sweep]
repeats = 0
[sweep.grid]
"controller.latency_frames" = []
""")
    assert main(["sweep", str(f), "--out", str(tmp_path / "out")]) == EXIT_INPUT
    err = capsys.readouterr().err
    assert err.startswith("microservo: error:") and "Traceback" not in err
    assert "3 problem(s)" in err and "optics.objective = '55X'" in err and "sweep.repeats = 0" in err
    assert 'sweep.grid."controller.latency_frames" = []' in err
    assert not (tmp_path / "out").exists()  # nothing was started
    assert main(["sweep", str(tmp_path / "none.toml"), "--out", str(tmp_path / "out")]) == EXIT_INPUT
    assert main(["sweep", str(tmp_path / "bad.toml"), "--out", str(tmp_path / "o"), "--scheduler", "tcp:/x"]) == EXIT_INPUT


def test_key_paths_quoted_or_written_as_toml_dotted_keys_are_one_sweep(tmp_path):
    quoted = spec.load(write(tmp_path / "q.toml", """
[sweep.grid]
"optics.objective" = ["20X", "100X"]
"stage.params.x.F_coulomb" = [2.5]
[sweep.sample]
method = "lhs"
count = 2
[sweep.sample.axes]
"camera.read_noise_grey" = { uniform = [1.0, 3.0] }
"""))
    dotted = spec.load(write(tmp_path / "d.toml", """
[sweep.grid]
optics.objective = ["20X", "100X"]
stage.params.x.F_coulomb = [2.5]
[sweep.sample]
method = "lhs"
count = 2
[sweep.sample.axes]
camera.read_noise_grey = { uniform = [1.0, 3.0] }
"""))
    assert dotted.parameter_columns == quoted.parameter_columns
    assert [t.id for t in dotted.runs] == [t.id for t in quoted.runs]


def test_the_tolerance_example_samples_the_pixel_size_the_controller_assumes():
    # controller.map_scale takes one number (both axes), so a sampled axis can be a pixel-size error
    from pathlib import Path

    from microservo.cosim import components

    s = spec.load(Path(__file__).parents[1] / "examples" / "tolerance_montecarlo.toml")
    scales = [t.scenario["controller"]["map_scale"] for t in s.runs]
    assert all(0.98 <= v <= 1.02 for v in scales) and max(scales) - min(scales) > 0.03
    E = components.scenario_map_error(scenario_mod.from_dict(s.runs[0].scenario))
    assert np.allclose(E, np.diag([scales[0]] * 2))
