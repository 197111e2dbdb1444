"""Scenario files: defaults, validation of every problem at once, overrides, round trip."""

import pytest

from microservo.cosim import scenario as sc
from microservo.errors import ScenarioError


def test_empty_file_is_the_papers_100x_step(tmp_path):
    f = tmp_path / "empty.toml"
    f.write_text("")
    s = sc.load(f)
    assert s.optics.objective == "100X"
    assert s.step.px == 50.0
    assert s.q_value == 75.0  # Table 1's gain at 100X
    assert s.run.frame_rate_hz == 30.0


def test_all_problems_reported_with_key_value_and_allowed(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('[run]\nseed = -3\nduraton_s = 2\n[controller]\nlatency_frames = "one"\nl = 0\n'
                 '[optics]\nobjective = "50X"\n[nonsense]\n')
    with pytest.raises(ScenarioError) as exc:
        sc.load(f)
    text = str(exc.value)
    assert len(exc.value.problems) == 6
    assert "run.seed = -3" in text and "must be between 0 and" in text
    assert "run.duraton_s: unknown key; did you mean run.duration_s?" in text
    assert "controller.latency_frames = 'one'" in text and "integer" in text
    assert "controller.l = 0" in text and "positive definite" in text
    assert "optics.objective = '50X'" in text and "'500X'" in text
    assert "nonsense: unknown key" in text


def test_overrides_are_validated_like_file_keys():
    s = sc.load(None, ["optics.objective=20X", "controller.dofs=['x']", "run.render=full"])
    assert (s.optics.objective, s.controller.dofs, s.run.render) == ("20X", ["x"], "full")
    with pytest.raises(ScenarioError, match="controller.deadband_px = -1"):
        sc.load(None, ["controller.deadband_px=-1"])
    with pytest.raises(ScenarioError, match="must be key.path=value"):
        sc.load(None, ["controller.deadband_px"])


def test_resolved_scenario_round_trips(tmp_path):
    s = sc.load(None, ["optics.objective=500X", "step.px=20", "stage.params={x.kp = 1.5e5}"])
    f = tmp_path / "resolved.toml"
    f.write_text(sc.dumps(s))
    again = sc.load(f)
    assert again.to_dict() == s.to_dict()
    assert again.q_value == 75.0


def test_full_q_must_be_square():
    with pytest.raises(ScenarioError, match="must be square"):
        sc.from_dict({"controller": {"q": [[1.0, 0.0], [0.0]]}})


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(ScenarioError, match="file not found"):
        sc.load(tmp_path / "nope.toml")


def test_replace_keeps_the_default_q_tied_to_the_objective():
    s = sc.load(None).replace(optics__objective="20X")
    assert s.q_value == 90.0  # Table 1's 20X gain, not the 100X default's 75


def test_result_files_get_ordinary_permissions(tmp_path):
    import os

    from microservo.cosim.output.files import write_json

    p = write_json(tmp_path / "x.json", {"a": 1})
    mask = os.umask(0)
    os.umask(mask)
    assert (p.stat().st_mode & 0o777) == (0o666 & ~mask)


def test_docs_scenario_reference_is_current():
    from pathlib import Path

    doc = Path(__file__).resolve().parents[1] / "docs" / "scenarios.md"
    # regenerate with: python -c "from microservo.cosim.scenario import describe_markdown; open('docs/scenarios.md','w').write(describe_markdown())"
    assert doc.read_text() == sc.describe_markdown()


def test_stage_params_are_checked_against_the_fmu_by_name_and_type():
    s = sc.load(None, ["stage.params={x.kp = 1.5e5, alpha = 1e-5}"])  # TOML dotted keys, flattened
    assert s.stage.params == {"x.kp": 1.5e5, "alpha": 1e-5}
    with pytest.raises(ScenarioError) as exc:
        sc.load(None, ['stage.params={x.kpp = 1.0, "y.mass" = "heavy"}'])
    text = str(exc.value)
    assert "stage.params.x.kpp: unknown key; did you mean stage.params.x.kp" in text
    assert "stage.params.y.mass = 'heavy': must be a number" in text


@pytest.mark.parametrize("q, match", [([0.0], "a list of 1 diagonal entries; the 5 tracked feature"),
                                      ([[1.0]], "a 1x1 matrix; the 5 tracked feature"),
                                      ([1.0] * 8, "need 10 .x, y per feature")])
def test_a_q_of_the_wrong_size_names_controller_q_and_the_size_the_features_need(q, match):
    # found by the long fuzz profile: controller.q = [0] was reported as "Q: shape (1,)"
    with pytest.raises(ScenarioError, match=match):
        sc.from_dict({"controller": {"q": q}})
    assert sc.from_dict({"controller": {"q": [1.0] * 4}, "features": {"count": 2}}).q_value == [1.0] * 4


def test_replace_takes_a_whole_section_or_one_key_and_validates_either():
    from microservo.cosim.scenario import from_dict

    sc = from_dict({})
    whole = sc.replace(step={"px": 20.0})
    assert whole.step.px == 20.0 and whole.step.direction_deg == 0.0
    assert sc.replace(step__px=20.0) == whole
    with pytest.raises(ScenarioError, match="step.px = 900.0"):
        sc.replace(step={"px": 900.0})
