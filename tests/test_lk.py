"""Inverse-compositional Lucas-Kanade (microservo.cosim.vision.lk) on exactly shifted and rotated textures."""
import numpy as np
import pytest

from microservo.cosim.vision import lk

N = 64  # texture period (px)


def spectrum(seed: int, blur_px: float = 2.0, contrast_grey: float = 40.0) -> np.ndarray:
    """Seeded band-limited N x N periodic texture, held as its spectrum."""
    rng = np.random.default_rng(seed)
    spec = np.fft.fft2(rng.normal(size=(N, N)))
    f = np.fft.fftfreq(N)
    spec *= np.exp(-2 * (np.pi * blur_px) ** 2 * (f[None, :] ** 2 + f[:, None] ** 2))
    return spec * (contrast_grey / np.real(np.fft.ifft2(spec)).std())


def sample(spec, x, y) -> np.ndarray:
    """The texture at points (x, y) (px, any shape): its Fourier series, no interpolation."""
    f = np.fft.fftfreq(N)
    ky, kx = np.nonzero(np.abs(spec) > 1e-4 * np.abs(spec).max())
    coef = spec[ky, kx] / spec.size
    phase = 2j * np.pi * (np.outer(x.ravel(), f[kx]) + np.outer(y.ravel(), f[ky]))
    return 128 + np.real(np.exp(phase) @ coef).reshape(x.shape)


def moved(spec, theta=0.0, shift=(0.0, 0.0), centre=(31.5, 31.5)) -> np.ndarray:
    """The texture turned by theta (rad, +column towards +row) about ``centre``, then moved by ``shift``.

    A shift alone is applied to the spectrum (Fourier shift theorem); with a rotation the series is
    summed at the back-rotated points of rows and columns 12..51 (what the tests read), 0 elsewhere.
    """
    if theta == 0.0:
        f = np.fft.fftfreq(N)
        ph = np.exp(-2j * np.pi * (f[None, :] * shift[0] + f[:, None] * shift[1]))
        return 128 + np.real(np.fft.ifft2(spec * ph))
    yy, xx = np.mgrid[12:52, 12:52].astype(float)
    qx, qy = xx - centre[0] - shift[0], yy - centre[1] - shift[1]
    c, s = np.cos(theta), np.sin(theta)
    out = np.zeros((N, N))
    out[12:52, 12:52] = sample(spec, c * qx + s * qy + centre[0], -s * qx + c * qy + centre[1])
    return out


def template_of(image, size=16, centre=31.5, rotation=False):
    """Template centred at (centre, centre), flattened, and its gain."""
    tl = int(centre - (size - 1) / 2)
    big = image[tl - 1:tl + size + 1, tl - 1:tl + size + 1]
    gx, gy = lk.central_gradients(big)
    return big[1:-1, 1:-1].ravel(), lk.prepare_gain(gx, gy, rotation)


def test_template_grid_is_centred_row_major():
    u, v = lk.template_grid(4)
    np.testing.assert_array_equal(u[:4], [-1.5, -0.5, 0.5, 1.5])
    np.testing.assert_array_equal(v[::4], [-1.5, -0.5, 0.5, 1.5])
    assert u.sum() == 0 and v.sum() == 0


def test_central_gradients_of_a_ramp():
    yy, xx = np.mgrid[0:10, 0:12].astype(float)
    gx, gy = lk.central_gradients(3.0 * xx - 2.0 * yy + 0.5 * xx * yy)
    assert gx.shape == gy.shape == (8, 10)
    np.testing.assert_allclose(gx, 3.0 + 0.5 * yy[1:-1, 1:-1])
    np.testing.assert_allclose(gy, -2.0 + 0.5 * xx[1:-1, 1:-1])


@pytest.mark.parametrize("rotation", [False, True])
def test_gain_is_the_left_inverse_of_the_steepest_descent_images(rotation):
    rng = np.random.default_rng(0)
    gx, gy = rng.normal(size=(2, 16, 16))
    g = lk.prepare_gain(gx, gy, rotation)
    u, v = lk.template_grid(16)
    cols = [gx.ravel(), gy.ravel()] + ([-v * gx.ravel() + u * gy.ravel()] if rotation else [])
    sd = np.stack(cols, axis=1)
    assert g.shape == (len(cols), 256)
    np.testing.assert_allclose(g @ sd, np.eye(len(cols)), atol=1e-12)


def test_translation_recovers_integer_shifts_exactly():
    spec = spectrum(1)
    tmpl, gain = template_of(moved(spec))
    for d in ([2.0, -3.0], [0.0, 0.0], [-1.0, 1.0]):
        img = moved(spec, shift=d).astype(np.float32)
        c, r, inside, conv = lk.refine_translation(img[None], tmpl[None], gain[None], [[31.5 + d[0], 31.5 + d[1]]],
                                                   iterations=5, tolerance_px=1e-4)
        # bilinear sampling at whole pixels is exact: only float32 rounding of the image remains
        np.testing.assert_allclose(c[0], [31.5 + d[0], 31.5 + d[1]], atol=1e-4)
        assert inside[0] and conv[0] and r[0] < 1e-6


def test_translation_recovers_subpixel_fourier_shifts():
    starts, truth, tmpls, gains, imgs = [], [], [], [], []
    rng = np.random.default_rng(100)
    for seed in range(10):
        spec = spectrum(seed)
        tmpl, gain = template_of(moved(spec), size=24)
        d = rng.uniform(-0.5, 0.5, 2) + rng.integers(-3, 4, 2)
        imgs.append(moved(spec, shift=d).astype(np.float32))
        tmpls.append(tmpl)
        gains.append(gain)
        truth.append(31.5 + d)
        starts.append(np.round(31.5 + d))  # the integer start a coarse search would give
    c, r, inside, conv = lk.refine_translation(np.stack(imgs), np.stack(tmpls), np.stack(gains), np.array(starts),
                                               iterations=20, tolerance_px=1e-4)
    assert inside.all() and conv.all()
    # noise-free: only the bias of bilinear interpolation and central-difference gradients remains
    assert np.abs(c - np.array(truth)).max() < 0.02


def test_rigid_recovers_rotation_and_shift():
    rng = np.random.default_rng(8)
    for seed in range(6):
        spec = spectrum(seed)
        tmpl, gain = template_of(moved(spec), rotation=True)
        tmpl_t, gain_t = template_of(moved(spec))
        theta, d = rng.uniform(-0.08, 0.08), rng.uniform(-1.5, 1.5, 2)
        img = moved(spec, theta, d).astype(np.float32)[None]
        start = np.round(31.5 + d)[None]
        c, a, r, inside, conv = lk.refine_rigid(img, tmpl[None], gain[None], start, np.zeros(1),
                                                iterations=20, tolerance_px=1e-4)
        assert inside[0] and conv[0]
        assert abs(a[0] - theta) < 5e-3, (theta, a)
        assert np.abs(c[0] - (31.5 + d)).max() < 0.03
        # the translation-only fit leaves the unmodelled rotation in its residual
        _, r_t, _, _ = lk.refine_translation(img, tmpl_t[None], gain_t[None], start, iterations=20, tolerance_px=1e-4)
        assert r[0] < r_t[0]


@pytest.mark.parametrize("rotation", [False, True])
def test_first_step_gives_up_after_one_iteration(rotation):
    spec = spectrum(3)
    tmpl, gain = template_of(moved(spec), rotation=rotation)
    img = moved(spec, shift=(0.3, -0.2)).astype(np.float32)[None]
    starts = np.array([[31.5 + 2.5, 31.5 - 2.0]])  # far enough that the first update exceeds 0.5 px

    def run(**kw):
        if rotation:
            c, _, r, inside, conv = lk.refine_rigid(img, tmpl[None], gain[None], starts, np.zeros(1),
                                                    tolerance_px=1e-4, **kw)
            return c, r, inside, conv
        return lk.refine_translation(img, tmpl[None], gain[None], starts, tolerance_px=1e-4, **kw)

    one = run(iterations=1)
    gave_up = run(iterations=10, first_step_px=0.5)
    for a, b in zip(one, gave_up):
        np.testing.assert_array_equal(a, b)  # stopped after exactly one update
    assert not gave_up[3][0]
    # a residual bound below the start's residual does the same; generous bounds do not stop it
    np.testing.assert_array_equal(run(iterations=10, first_step_px=100.0, first_residual=0.0)[0], one[0])
    c, _, _, conv = run(iterations=10, first_step_px=100.0)
    assert conv[0] and np.abs(c[0] - [31.8, 31.3]).max() < 0.03


@pytest.mark.parametrize("rotation", [False, True])
def test_start_at_the_edge_is_not_inside(rotation):
    spec = spectrum(4)
    tmpl, gain = template_of(moved(spec), rotation=rotation)
    img = np.stack([moved(spec).astype(np.float32)] * 3)
    # template half-width 7.5: a centre at 9.5 reads columns 2..18 (with the bilinear neighbour)
    starts = np.array([[9.5, 31.5], [31.5, 31.5], [31.5, 64 - 9.5]])
    kw = dict(iterations=3, tolerance_px=1e-4, border_px=3)
    if rotation:
        c, _, r, inside, _ = lk.refine_rigid(img, tmpl[None].repeat(3, 0), gain[None].repeat(3, 0), starts,
                                             np.zeros(3), **kw)
    else:
        c, r, inside, _ = lk.refine_translation(img, tmpl[None].repeat(3, 0), gain[None].repeat(3, 0), starts, **kw)
    np.testing.assert_array_equal(inside, [False, True, False])
    assert np.isnan(r[[0, 2]]).all() and r[1] < 1e-6


def test_projected_gain_ignores_gain_and_bias_and_still_inverts_the_motion():
    spec = spectrum(4)
    img = moved(spec)
    big = img[23 - 1:23 + 17, 23 - 1:23 + 17]
    gx, gy = lk.central_gradients(big)
    tmpl = big[1:-1, 1:-1].ravel()
    basis = lk.appearance_basis(tmpl)
    np.testing.assert_allclose(basis @ basis.T, np.eye(2), atol=1e-12)  # orthonormal
    for warp, k in lk.WARP_PARAMS.items():
        g = lk.prepare_gain(gx, gy, warp=warp, appearance=basis)
        assert g.shape == (k, 256)
        # a gain or a bias of the image moves nothing ...
        np.testing.assert_allclose(g @ np.ones(256), 0.0, atol=1e-10)
        np.testing.assert_allclose(g @ tmpl, 0.0, atol=1e-8)
        # ... and the steepest-descent images are still inverted: G SD = I
        u, v = lk.template_grid(16)
        cols = [gx.ravel(), gy.ravel()]
        if warp != "translation":
            cols += ([u * gx.ravel() + v * gy.ravel()] if warp == "similarity" else [])
            cols.append(-v * gx.ravel() + u * gy.ravel())
        np.testing.assert_allclose(g @ np.stack(cols, 1), np.eye(k), atol=1e-9)


def test_translation_with_gain_and_bias_recovers_the_shift_and_the_lamp():
    spec = spectrum(5)
    tmpl, _ = template_of(moved(spec))
    big = moved(spec)[23:41, 23:41]  # the template of template_of with its gradient border
    gx, gy = lk.central_gradients(big)
    basis = lk.appearance_basis(tmpl)
    gain = lk.prepare_gain(gx, gy, appearance=basis)
    for d, g, b in (([2.0, -3.0], 1.3, 20.0), ([-1.0, 1.0], 0.75, -15.0)):
        img = (g * moved(spec, shift=d) + b).astype(np.float32)
        c, r, inside, conv, gn = lk.refine_translation(img[None], tmpl[None], gain[None], [[31.5 + d[0] + 0.4,
                                                       31.5 + d[1] - 0.3]], iterations=20, tolerance_px=1e-5,
                                                       appearance=basis[None])
        assert inside[0] and conv[0]
        np.testing.assert_allclose(c[0], [31.5 + d[0], 31.5 + d[1]], atol=1e-3)  # whole pixels: exact
        assert gn[0] == pytest.approx(g, rel=1e-4) and r[0] < 1e-4
        # without the compensation the same start is pulled off or cannot fit
        _, g_plain = template_of(moved(spec))
        c2, r2, _, _ = lk.refine_translation(img[None], tmpl[None], g_plain[None], [[31.5 + d[0] + 0.4,
                                             31.5 + d[1] - 0.3]], iterations=20, tolerance_px=1e-5)
        assert r2[0] > 100.0


@pytest.mark.parametrize("warp", ["rigid", "similarity"])
def test_matrix_warp_recovers_rotation_scale_and_shift(warp):
    rng = np.random.default_rng(9)
    for seed in range(4):
        spec = spectrum(seed)
        tmpl, _ = template_of(moved(spec))
        big = moved(spec)[23:41, 23:41]  # the template of template_of with its gradient border
        gx, gy = lk.central_gradients(big)
        gain = lk.prepare_gain(gx, gy, warp=warp)
        theta, d = rng.uniform(-0.08, 0.08), rng.uniform(-1.5, 1.5, 2)
        scale = rng.uniform(0.96, 1.04) if warp == "similarity" else 1.0
        # the texture turned and scaled about the centre: sampled from its Fourier series
        yy, xx = np.mgrid[0:N, 0:N].astype(float)
        qx, qy = xx - 31.5 - d[0], yy - 31.5 - d[1]
        c, s = np.cos(theta), np.sin(theta)
        img = sample(spec, (c * qx + s * qy) / scale + 31.5, (-s * qx + c * qy) / scale + 31.5).astype(np.float32)
        start = np.round(31.5 + d)[None]
        cc, mats, r, inside, conv, gn = lk.refine_warp(img[None], tmpl[None], gain[None], start, np.eye(2)[None],
                                                        iterations=30, tolerance_px=1e-5, warp=warp)
        assert inside[0] and conv[0]
        assert np.arctan2(mats[0, 1, 0], mats[0, 0, 0]) == pytest.approx(theta, abs=3e-3)
        assert np.hypot(mats[0, 0, 0], mats[0, 1, 0]) == pytest.approx(scale, abs=3e-3)
        assert np.abs(cc[0] - (31.5 + d)).max() < 0.03
        np.testing.assert_array_equal(gn, 1.0)
