import numpy as np
import pytest

from controllers.deadband import DeadbandError, apply_deadband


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
    with pytest.raises(DeadbandError, match="deadband_px"):
        apply_deadband([[1.0, 0.0]], db)


def test_bad_shape_names_the_field():
    with pytest.raises(DeadbandError, match=r"error_px has shape \(3, 3\)"):
        apply_deadband(np.zeros((3, 3)), 1.0)
