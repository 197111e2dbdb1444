"""Property tests (hypothesis) of the pure mathematics: identities that hold for any input."""
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from microservo.controllers.deadband import apply_deadband
from microservo.controllers.projection import part_from_pixels, project_part_points

finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False)
errors = st.lists(st.tuples(finite, finite), min_size=1, max_size=8).map(lambda v: np.array(v, dtype=float))


@settings(max_examples=200, deadline=None)
@given(errors, st.floats(min_value=0, max_value=50))
def test_set_deadband_is_all_or_nothing(e, db):
    out = apply_deadband(e, db, mode="set")
    rms = np.sqrt(np.mean(np.linalg.norm(e, axis=1) ** 2))  # the documented definition, computed as the code does
    if rms <= db:
        assert np.all(out == 0)
    else:
        np.testing.assert_array_equal(out, e)


@settings(max_examples=200, deadline=None)
@given(errors, st.floats(min_value=0, max_value=50))
def test_feature_deadband_zeroes_exactly_the_features_inside(e, db):
    out = apply_deadband(e, db, mode="feature")
    inside = np.linalg.norm(e, axis=1) <= db
    assert np.all(out[inside] == 0)
    np.testing.assert_array_equal(out[~inside], e[~inside])


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(-1e-3, 1e-3), st.floats(-1e-3, 1e-3)), min_size=1, max_size=6),
       st.tuples(st.floats(-1e-2, 1e-2), st.floats(-1e-2, 1e-2), st.floats(-1e-4, 1e-4), st.floats(-np.pi, np.pi)),
       st.sampled_from([20.0, 100.0, 200.0, 500.0]))
def test_pixels_back_to_the_part_is_the_inverse_of_the_projection(points, pose, m):
    # eqs. 5/6 and the {T}->{C} turn are affine in the plane: the round trip is exact to rounding
    p = np.array(points)
    px, _ = project_part_points(p, pose, m, (87.5e-6, 87.5e-6), (640, 480))
    back = part_from_pixels(px, pose, m, (87.5e-6, 87.5e-6), (640, 480))
    np.testing.assert_allclose(back, p, atol=1e-15 + 1e-9 * np.abs(np.asarray(pose[:2])).max())
