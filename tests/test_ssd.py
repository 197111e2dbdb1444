"""Coarse SSD search (microservo.cosim.vision.ssd): the surface, its constrained minimum, the pyramid."""
import numpy as np
import pytest

from microservo.cosim.vision import ssd


def smooth_texture(seed: int, shape=(200, 200), blur_px: float = 2.0, contrast_grey: float = 40.0) -> np.ndarray:
    """Seeded band-limited periodic texture about 128 grey levels, float32."""
    rng = np.random.default_rng(seed)
    spec = np.fft.fft2(rng.normal(size=shape))
    fy, fx = np.fft.fftfreq(shape[0])[:, None], np.fft.fftfreq(shape[1])[None, :]
    spec *= np.exp(-2 * (np.pi * blur_px) ** 2 * (fx ** 2 + fy ** 2))
    img = np.real(np.fft.ifft2(spec))
    return (128 + img * (contrast_grey / img.std())).astype(np.float32)


def brute_ssd(image, template):
    t_y, t_x = template.shape
    out = np.empty((image.shape[0] - t_y + 1, image.shape[1] - t_x + 1))
    for j in range(out.shape[0]):
        for i in range(out.shape[1]):
            out[j, i] = np.sum((image[j:j + t_y, i:i + t_x].astype(float) - template) ** 2)
    return out


def test_surface_is_the_sum_of_squared_differences():
    rng = np.random.default_rng(0)
    image = rng.uniform(0, 255, (30, 26)).astype(np.float32)
    template = rng.uniform(0, 255, (8, 6)).astype(np.float32)
    s = ssd.ssd_surface(image, template)
    assert s.shape == (23, 21)
    ref = brute_ssd(image, template)
    # float32 evaluation (DFT correlation): relative error of order 1e-6 of the largest term
    np.testing.assert_allclose(s, ref, rtol=0, atol=1e-4 * ref.max())


@pytest.mark.parametrize("top_left", [(13, 9), (3, 3), (21, 21), (8, 17)])
def test_coarse_minimum_finds_an_exact_copy(top_left):
    patch = smooth_texture(1, shape=(40, 40))
    x, y = top_left
    template = patch[y:y + 16, x:x + 16].copy()
    # border 3: placements 3..21 per axis are candidates, the copy is among them
    assert ssd.coarse_minimum(patch, template, 3) == (x + 7.5, y + 7.5)


def test_coarse_minimum_keeps_its_border():
    patch = smooth_texture(2, shape=(40, 40))
    template = patch[20:36, 1:17].copy()  # the copy sits 1 px from the left edge
    for border in (1, 2, 4):
        x, y = ssd.coarse_minimum(patch, template, border)
        # the best placement allowed: the surface restricted to columns and rows border..40-16-border
        ref = brute_ssd(patch, template)[border:25 - border, border:25 - border]
        j, i = np.unravel_index(np.argmin(ref), ref.shape)
        assert (x, y) == (border + i + 7.5, border + j + 7.5)
        assert border <= x - 7.5 <= 24 - border and border <= y - 7.5 <= 24 - border
    assert ssd.coarse_minimum(patch, template, 1) == (1 + 7.5, 20 + 7.5)  # the copy itself is allowed


def test_pyramid_template_is_the_reduced_image_around_its_centre():
    # On a linear ramp pyrDown is exact away from the border: the level template holds the
    # ramp at full-resolution points centre + delta + 2**level * (u, v).
    yy, xx = np.mgrid[0:200, 0:200].astype(float)
    frame = (3.0 * xx - 2.0 * yy + 500).astype(np.float32)
    u, v = np.meshgrid(np.arange(16) - 7.5, np.arange(16) - 7.5)
    for level in (1, 2):
        s = 1 << level
        for centre in ([80.5, 90.5], [81.5, 91.5], [100.5, 77.5]):
            c = np.array(centre)
            tmpl, delta = ssd.pyramid_template(frame, c, level, 16)
            assert tmpl.shape == (16, 16) and tmpl.dtype == np.float32
            assert np.all(np.abs(delta) <= s / 2)  # the level template nearest to the centre
            px, py = c[0] + delta[0] + s * u, c[1] + delta[1] + s * v
            np.testing.assert_allclose(tmpl, 3.0 * px - 2.0 * py + 500, atol=1e-3)


def test_pyramid_search_reaches_beyond_its_radius():
    frame0 = smooth_texture(3)
    c0 = np.array([99.5, 99.5])
    levels, radius = 3, 4  # reach 4 * 2**2 = 16 px
    templates = [ssd.pyramid_template(frame0, c0, lev, 16) for lev in range(1, levels)]
    for d in ([13, -11], [-15, 6], [0, 0], [7, 15]):
        frame = np.roll(frame0, (d[1], d[0]), axis=(0, 1))  # moved exactly by d = (columns, rows)
        x0 = y0 = 40
        window = frame[y0:y0 + 120, x0:x0 + 120]
        est = ssd.pyramid_search(window, (x0, y0), c0, templates, radius)
        # level 1 is the finest level searched: its pixel is 2 px, so the estimate is within 1 px
        assert np.all(np.abs(est - (c0 + d)) <= 1.0), (d, est)
    # a single-level search of the same radius cannot reach the largest of these shifts
    frame = np.roll(frame0, (-11, 13), axis=(0, 1))
    tl = np.round(c0 - 7.5).astype(int)
    b = radius + 1
    patch = frame[tl[1] - b:tl[1] + 16 + b, tl[0] - b:tl[0] + 16 + b]
    x, y = ssd.coarse_minimum(patch, frame0[tl[1]:tl[1] + 16, tl[0]:tl[0] + 16], 1)
    assert abs(x - (b + 7.5) - 13) > 1.0


def test_zncc_search_does_not_see_the_lamp():
    patch = smooth_texture(3, shape=(40, 40))
    template = patch[12:28, 9:25].copy()
    lit = (1.2 * patch + 25.0).astype(np.float32)  # a brighter lamp and an offset
    assert ssd.coarse_minimum(lit, template, 3, "zncc") == (9 + 7.5, 12 + 7.5)
    s = ssd.zncc_surface(lit, template)
    assert s.max() == pytest.approx(1.0, abs=1e-4) and s.min() >= -1.0 - 1e-5
    np.testing.assert_allclose(ssd.zncc_surface(patch, template), s, atol=2e-4)  # invariant to gain, offset


def test_reference_search_is_the_minimum_of_the_brute_force_surface():
    """ssd_minimum_reference (the search's definition) picks the brute-force SSD's minimum over its placements."""
    rng = np.random.default_rng(4)
    for trial in range(6):
        patch = rng.uniform(0, 255, (31 + trial, 29)).astype(np.float32)
        template = rng.uniform(0, 255, (9, 9)).astype(np.float32)
        border = 1 + trial % 3
        s = brute_ssd(patch, template)[border:patch.shape[0] - border - 9 + 1, border:patch.shape[1] - border - 9 + 1]
        j, i = np.unravel_index(np.argmin(s), s.shape)
        assert ssd.ssd_minimum_reference(patch, template, border) == (border + i, border + j)


def test_ties_take_the_first_placement_and_nan_is_never_the_minimum():
    flat = np.full((40, 40), 77.25, np.float32)
    template = smooth_texture(5, shape=(16, 16))
    assert ssd.coarse_minimum(flat, template, 3) == (3 + 7.5, 3 + 7.5)  # every placement ties: the first
    patch = smooth_texture(6, shape=(40, 40))
    template = patch[10:26, 12:28].copy()
    poisoned = patch.copy()
    poisoned[15, 20] = np.nan  # inside the exact copy: every placement reading it is skipped
    x, y = ssd.coarse_minimum(poisoned, template, 3)
    assert (x, y) != (12 + 7.5, 10 + 7.5) and not (x - 7.5 <= 20 < x + 8.5 and y - 7.5 <= 15 < y + 8.5)
    assert ssd.coarse_minimum(np.full((40, 40), np.nan, np.float32), template, 3) == (3 + 7.5, 3 + 7.5)


@pytest.mark.parametrize("t", [8, 15, 16, 24])
def test_the_c_search_gives_the_numpy_search_minima(t):
    """All features in one kernel call, the same minima as the numpy definition (sizes, borders, uneven
    patches, several templates per stack)."""
    rng = np.random.default_rng([7, t])
    side = t + 2 * 11 + 3
    patches = np.stack([smooth_texture(s, shape=(side, side + 2)) for s in range(5)])
    templates = np.stack([patches[j % 5, 4:4 + t, 6:6 + t] + rng.normal(0, 3, (t, t)).astype(np.float32)
                          for j in range(7)]).astype(np.float32)
    which = np.array([6, 0, 3, 3, 1])
    for border in (1, 3, 5):
        got = ssd.coarse_minima(patches, templates, which, border)
        want = [ssd.ssd_minimum_reference(p, templates[i], border) for p, i in zip(patches, which)]
        np.testing.assert_array_equal(got, np.array(want, float) + (t - 1) / 2.0)


def test_the_double_precision_search_finds_the_minima_of_cv2_matchtemplate():
    """On seeded textured patches shifted up to 8 px, the double-precision search's minima equal those of
    cv2.matchTemplate's single-precision surface (which could only differ where two placements' SSDs are a
    few parts in a million apart)."""
    rng = np.random.default_rng(3)
    t, side = 16, 16 + 2 * 12
    agree = 0
    for k in range(40):
        img = smooth_texture(k, shape=(side + 20, side + 20))
        dx, dy = (int(v) for v in rng.integers(-8, 9, 2))
        template = img[10 + 12:10 + 12 + t, 10 + 12:10 + 12 + t].copy()
        patch = np.ascontiguousarray(img[10 + dy:10 + dy + side, 10 + dx:10 + dx + side])
        ours = ssd.coarse_minima(patch[None], template[None], [0], 4)[0]
        theirs = ssd.coarse_minimum_matchtemplate(patch, template, 4)
        np.testing.assert_array_equal(ours, theirs)
        np.testing.assert_array_equal(ours, (12 - dx + (t - 1) / 2.0, 12 - dy + (t - 1) / 2.0))
        agree += 1
    assert agree == 40


@pytest.mark.parametrize("t", [3, 4, 6, 9])
def test_the_pruned_c_search_keeps_the_first_of_equal_minima(t):
    """Grey levels of three values make many placements' SSDs equal: the kernel's pruned search (a bound from
    its best first-columns candidate) still returns numpy's first minimum in row-major order, every time."""
    rng = np.random.default_rng([33, t])
    for trial in range(150):
        patches = rng.integers(0, 3, (4, 20 + trial % 5, 22)).astype(np.float32)
        templates = rng.integers(0, 3, (4, t, t)).astype(np.float32)
        if trial % 3 == 0:  # an exact copy twice: two minima of 0, the earlier one wins
            templates[0] = patches[0, 9:9 + t, 11:11 + t]
            patches[0, 2:2 + t, 13:13 + t] = templates[0]
        which = np.array([0, 1, 2, 3])
        got = ssd.coarse_minima(patches, templates, which, 2)
        want = [ssd.ssd_minimum_reference(p, templates[i], 2) for p, i in zip(patches, which)]
        np.testing.assert_array_equal(got, np.array(want, float) + (t - 1) / 2.0, err_msg=f"trial {trial}")
