import numpy as np
import pytest

from microservo.controllers.deadband import apply_deadband
from microservo.errors import InputError


def test_zeroes_within_the_disc_and_keeps_the_rest_unchanged():
    e = np.array([[1.2, 1.5], [2.0, 0.0], [1.5, 1.5], [-3.0, 0.5]])
    out = apply_deadband(e, 2.0)
    # norms: 1.92 (inside), 2.0 (on the edge: inside), 2.12 (outside although each axis < 2), 3.04
    np.testing.assert_array_equal(out, [[0, 0], [0, 0], [1.5, 1.5], [-3.0, 0.5]])
    np.testing.assert_array_equal(e[0], [1.2, 1.5])  # input not modified


def test_single_vector_zero_deadband_and_nan_rows():
    np.testing.assert_array_equal(apply_deadband([0.1, 0.0], 0.0), [0.1, 0.0])
    np.testing.assert_array_equal(apply_deadband([0.0, 0.0], 0.0), [0.0, 0.0])
    out = apply_deadband([[np.nan, np.nan], [0.5, 0.0]], 1.0)
    assert np.isnan(out[0]).all() and (out[1] == 0).all()


@pytest.mark.parametrize("db", [-1.0, np.inf, np.nan, "two"])
def test_bad_deadband_names_the_field(db):
    with pytest.raises(InputError, match="deadband_px"):
        apply_deadband([[1.0, 0.0]], db)


def test_bad_shape_names_the_field():
    with pytest.raises(InputError, match=r"error_px has shape \(3, 3\)"):
        apply_deadband(np.zeros((3, 3)), 1.0)


def test_set_mode_zeroes_all_or_nothing_by_rms_norm():
    import numpy as np

    from microservo.controllers.deadband import apply_deadband

    e = np.array([[0.9, 0.0], [1.2, 0.0], [0.8, 0.0]])  # RMS norm 0.980 <= 1: all zero
    assert np.all(apply_deadband(e, 1.0, mode="set") == 0.0)
    # per feature, the 1.2 px feature alone passes
    np.testing.assert_array_equal(apply_deadband(e, 1.0, mode="feature"), [[0, 0], [1.2, 0], [0, 0]])
    e2 = e * 1.05  # RMS norm 1.029 > 1: every error passes unchanged
    np.testing.assert_array_equal(apply_deadband(e2, 1.0, mode="set"), e2)


def test_unknown_mode_is_refused():
    import pytest

    from microservo.controllers.deadband import apply_deadband

    with pytest.raises(InputError, match="mode='square'"):
        apply_deadband([[0.0, 0.0]], 1.0, mode="square")
