r"""The optical microscope's image Jacobian (eqs. 5-14) and the probe-station stage Jacobian.

Derivation (camera frame {C} as in :mod:`microservo.controllers.projection`; SI units)
--------------------------------------------------------------------------
Eqs. (5), (6): ``x_s = m X_C / s_x``, ``y_s = m Y_C / s_y`` with ``m = g c / (f_o' f_e')``
(eq. 4) and ``c + f_e'`` constant, so ``c_dot = -fe_dot`` (eq. 7). Differentiating,

    d(ln m)/dt = c_dot/c - fo_dot/f_o' - fe_dot/f_e' = -fo_dot/f_o' - fe_dot (c + f_e')/(c f_e')

(eqs. 8, 9). A camera moving with linear velocity ``v`` and angular velocity ``Omega``
(both in {C}) sees a fixed point move by ``P_dot = -v - Omega x P`` (eqs. 10-12):

    X_C_dot = -v_x - w_y Z_C + w_z Y_C,     Y_C_dot = -v_y - w_z X_C + w_x Z_C.

Substituting ``X_C = x_s s_x / m`` and ``Y_C = y_s s_y / m`` gives, per feature, the
two rows of the Jacobian, columns ``(v_x, v_y, v_z, w_x, w_y, w_z, fo_dot, fe_dot)``:

=========  ==========  ==========  ===  =============  ==============  ==============  =============  ========================
row        v_x         v_y         v_z  w_x            w_y             w_z             fo_dot         fe_dot
=========  ==========  ==========  ===  =============  ==============  ==============  =============  ========================
x_s_dot    -m/s_x      0           0    0              -m Z_C/s_x      +s_y y_s/s_x    -x_s/f_o'      -x_s (c+f_e')/(c f_e')
y_s_dot    0           -m/s_y      0    +m Z_C/s_y     0               -s_x x_s/s_y    -y_s/f_o'      -y_s (c+f_e')/(c f_e')
=========  ==========  ==========  ===  =============  ==============  ==============  =============  ========================

Units: px/m for the v columns, px/rad for the w columns (Z_C in m), px/m for the
focal-rate columns. The v_z column is exactly zero: the microscope projection is
scaled orthographic, so motion along the optical axis does not move a feature.
Z_C (depth of the feature below the focal plane, negative above it) enters only the
w_x, w_y columns; it is measured from the origin of {C}, which sits in the focal
plane, so a camera rotation is about an axis through that plane.

Where this differs from the printed eq. (13)
    The un-numbered equations just before (13) agree with the table above. The
    matrix (13) itself is garbled: its rows have six entries for eight columns,
    the v_x entry is printed ``+m/s_x`` (camera motion gives ``-m/s_x``; the printed
    first two entries ``+m/s_x, -m/s_y`` are those of *part* motion in the task
    frame, i.e. :func:`stage_jacobian`'s x, y columns), the w_x entry of the second
    row is printed 0 and its Z_C term sits under w_y, and the signs of the
    ``-m Z_C/s_x``, ``-s_x x_s/s_y`` and ``-x_s/f_o'``, ``-y_s/f_o'`` entries are lost.

Stage Jacobian and the {C}/{T} sign convention
----------------------------------------------
The probe station moves the PART, not the camera. {C} is {T} turned by pi about
X_T (``X_C = X_T``, ``Y_C = -Y_T``, ``Z_C = -(Z_T - focus_z)``), so a part velocity
``(x_T_dot, y_T_dot, z_T_dot)`` is ``w = (x_T_dot, -y_T_dot, -z_T_dot)`` in {C}, and a
chuck rotation ``theta_dot`` (counter-clockwise about +Z_T, axis through the stage's
(X, Y)) is an angular velocity ``omega = (0, 0, -theta_dot)`` in {C} about the axis
point ``A_C = (X, -Y, .)``. A part moving with ``P_dot = w + omega x (P - A)`` looks the
same as a camera moving with ``Omega = -omega`` and ``v = -w + omega x A``; each stage
dof is therefore a fixed combination of the image-Jacobian columns:

    x:      -J[v_x]                       -> x_s_dot = +m/s_x * x_T_dot
    y:      +J[v_y]                       -> y_s_dot = -m/s_y * y_T_dot
    z:      +J[v_z] = 0
    theta:  -Y J[v_x] - X J[v_y] + J[w_z]  -> x_s_dot = -(m/s_x)(Y_T - Y), y_s_dot = -(m/s_y)(X_T - X)

The camera mount
----------------
A camera turned on its mount and/or read out mirrored (``optics.camera_rotation_rad``,
``optics.camera_flip``; convention in :mod:`microservo.controllers.projection`) sees
``(x_s, y_s)_mounted = M (x_s, y_s)_square`` with the constant matrix
``M = diag(1/s) F R diag(s)`` (:func:`~microservo.controllers.projection.mount_pixel_matrix`).
So each feature's two rows are ``M`` times the square camera's rows, evaluated at the
square camera's coordinates of that feature, ``M^-1 (x_s, y_s)_mounted``; the {C}
columns keep their meaning. With the mount this is the true Jacobian of the frames
the camera renders; ``stage_jacobian(points, optics.without_mount(), ...)`` is the one
a controller computes from the datasheet when it does not know the mount.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from microservo.controllers.projection import image_centre_px, is_mounted, mount_pixel_matrix
from microservo.errors import InputError
from microservo.fmus.axes import AXES

#: Column names of :func:`image_jacobian`, in order (camera motion in {C}, focal-length rates).
CAMERA_COLUMNS = ("v_x", "v_y", "v_z", "omega_x", "omega_y", "omega_z", "fdot_o", "fdot_e")

def _points(points_px) -> np.ndarray:
    p = np.asarray(points_px, dtype=float)
    if p.ndim == 1 and p.shape == (2,):
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] == 0:
        raise InputError(f"points_px has shape {np.shape(points_px)}; allowed: (M, 2) pixel "
                            "(column, row) pairs with M >= 1")
    if not np.all(np.isfinite(p)):
        bad = np.flatnonzero(~np.all(np.isfinite(p), axis=1)).tolist()
        raise InputError(f"points_px has non-finite coordinates at feature(s) {bad}; allowed: finite pixels")
    return p


def _depths(Z_c, n_points: int) -> np.ndarray:
    z = np.asarray(Z_c, dtype=float)
    if z.ndim == 0:
        z = np.full(n_points, float(z))
    elif z.shape != (n_points,):
        raise InputError(f"Z_c has shape {z.shape}; allowed: a scalar or one depth per point, "
                            f"shape ({n_points},)")
    if not np.all(np.isfinite(z)):
        raise InputError(f"Z_c contains non-finite values {z.tolist()}; allowed: finite metres")
    return z


def dof_indices(dofs: Sequence[str], columns: Sequence[str] = AXES) -> list[int]:
    """Column indices of the names ``dofs`` among ``columns`` (default :data:`AXES`).

    Raises :class:`InputError` for an unknown, repeated or empty selection.
    """
    if isinstance(dofs, str):
        dofs = (dofs,)
    dofs = tuple(dofs)
    if not dofs:
        raise InputError(f"dofs is empty; allowed: a non-empty selection from {tuple(columns)}")
    unknown = [d for d in dofs if d not in columns]
    if unknown:
        raise InputError(f"dofs {unknown} unknown; allowed: names from {tuple(columns)}")
    if len(set(dofs)) != len(dofs):
        raise InputError(f"dofs {dofs} repeats a name; allowed: each of {tuple(columns)} at most once")
    return [list(columns).index(d) for d in dofs]


def select_dofs(J, dofs: Sequence[str], columns: Sequence[str] = AXES) -> np.ndarray:
    """The columns of ``J`` (whose columns are named ``columns``) for the controlled ``dofs``.

    E.g. ``select_dofs(image_jacobian(p, o), ("v_x", "v_y"), CAMERA_COLUMNS)`` or, with
    the default names, ``select_dofs(stage_jacobian(p, o, pose, AXES), ("x", "y"))``.
    """
    J = np.asarray(J, dtype=float)
    if J.ndim != 2 or J.shape[1] != len(columns):
        raise InputError(f"J has shape {J.shape}; allowed: (2M, {len(columns)}) with columns {tuple(columns)}")
    return J[:, dof_indices(dofs, columns)]


def image_jacobian(points_px, optics, Z_c=0.0) -> np.ndarray:
    """Image Jacobian of the optical microscope, eqs. (8)-(14), derived from eqs. (5)-(12).

    Parameters
    ----------
    points_px : array_like, shape (M, 2)
        Feature positions in pixels as (column, row); the image centre
        (:func:`microservo.controllers.projection.image_centre_px`) is subtracted to get (x_s, y_s).
    optics : object
        With ``magnification`` (m), ``pixel_pitch_m`` (s_x, s_y in m), ``image_size``
        (W, H in px), ``tube_length_m`` (g, unused: it cancels), ``eyepiece_image_distance_m``
        (c), ``objective_focal_m`` (f_o') and ``eyepiece_focal_m`` (f_e'), all metres.
        m is taken from ``optics.magnification`` (the value the camera renders with).
        Optional ``camera_rotation_rad`` and ``camera_flip`` (default 0, "none") are the
        camera mount (module docstring).
    Z_c : float or array_like, shape (M,)
        Camera-frame depth of each feature in metres (0 in the focal plane).

    Returns
    -------
    numpy.ndarray, shape (2M, 8)
        Rows ``(x_s1_dot, y_s1_dot, x_s2_dot, ...)`` in px/s per unit of the columns
        :data:`CAMERA_COLUMNS` = (v_x, v_y, v_z [m/s], w_x, w_y, w_z [rad/s],
        fo_dot, fe_dot [m/s]): camera motion in {C} and focal-length rates with
        ``c_dot = -fe_dot`` (eq. 7). The matrix, entry by entry, and where it differs
        from the printed eq. (13), is in the module docstring.
    """
    p = _points(points_px)
    z = _depths(Z_c, len(p))
    m = float(optics.magnification)
    sx, sy = (float(s) for s in optics.pixel_pitch_m)
    c = float(optics.eyepiece_image_distance_m)
    fo = float(optics.objective_focal_m)
    fe = float(optics.eyepiece_focal_m)
    cx, cy = image_centre_px(optics.image_size)
    rot, flip = getattr(optics, "camera_rotation_rad", 0.0), getattr(optics, "camera_flip", "none")
    mount = mount_pixel_matrix(rot, flip, (sx, sy)) if is_mounted(rot, flip) else None
    if mount is None:
        xs, ys = p[:, 0] - cx, p[:, 1] - cy
    else:  # the square camera's sensor coordinates of each feature
        xs, ys = np.linalg.solve(mount, (p - (cx, cy)).T)
    k_e = (c + fe) / (c * fe)

    J = np.zeros((2 * len(p), 8))
    jx, jy = J[0::2], J[1::2]          # views: x_s rows and y_s rows
    jx[:, 0] = -m / sx
    jx[:, 4] = -m * z / sx
    jx[:, 5] = sy * ys / sx
    jx[:, 6] = -xs / fo
    jx[:, 7] = -xs * k_e
    jy[:, 1] = -m / sy
    jy[:, 3] = m * z / sy
    jy[:, 5] = -sx * xs / sy
    jy[:, 6] = -ys / fo
    jy[:, 7] = -ys * k_e
    if mount is not None:
        J[0::2], J[1::2] = mount[0, 0] * jx + mount[0, 1] * jy, mount[1, 0] * jx + mount[1, 1] * jy
    return J


def stage_twists(stage_pose, dofs: Sequence[str] = ("x", "y")) -> np.ndarray:
    """Equivalent camera twists ``(v; Omega)`` in {C}, shape (6, len(dofs)), of unit stage rates.

    Column j is the camera motion (v in m/s, Omega in rad/s per unit rate of ``dofs[j]``)
    that moves every feature as the stage dof does (module docstring). ``stage_pose`` is
    ``(X, Y, Z, theta)`` in {T}, metres and radians; only (X, Y), the chuck axis, matters.
    """
    pose = np.asarray(stage_pose, dtype=float).ravel()
    if pose.shape != (4,) or not np.all(np.isfinite(pose)):
        raise InputError(f"stage_pose is {np.asarray(stage_pose).tolist()}; allowed: four finite "
                            "numbers (X, Y, Z in m, theta in rad)")
    X, Y = pose[0], pose[1]
    table = {
        "x": (-1.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        "y": (0.0, 1.0, 0.0, 0.0, 0.0, 0.0),
        "z": (0.0, 0.0, 1.0, 0.0, 0.0, 0.0),
        "theta": (-Y, -X, 0.0, 0.0, 0.0, 1.0),
    }
    return np.array([table[AXES[i]] for i in dof_indices(dofs)]).T


def stage_jacobian(points_px, optics, stage_pose, dofs: Sequence[str] = ("x", "y"), Z_c=0.0) -> np.ndarray:
    """Pixel velocities per unit stage velocity in the task frame {T}, shape (2M, len(dofs)).

    Built from the :func:`image_jacobian` columns of the equivalent camera motion
    (:func:`stage_twists`): ``J_stage = J_image[:, :6] @ twists``.

    Parameters
    ----------
    points_px : array_like, shape (M, 2)
        Feature pixels (column, row).
    optics : object
        As for :func:`image_jacobian`.
    stage_pose : array_like, shape (4,)
        ``(X, Y, Z, theta)``: the chuck's rotation axis sits at (X, Y) (metres).
    dofs : sequence of str
        From :data:`AXES`: ``x``, ``y``, ``z`` (u in m/s, column in px/m) and
        ``theta`` (rad/s, column in px/rad), in the order wanted.
    Z_c : float or array_like, shape (M,)
        Feature depths (m); they do not affect these dofs but are passed on.

    Notes
    -----
    Sign convention: ``x_s_dot = +(m/s_x) x_T_dot`` and ``y_s_dot = -(m/s_y) y_T_dot``
    (image rows run along -Y_T); the ``z`` column is exactly zero.
    """
    twists = stage_twists(stage_pose, dofs)
    return image_jacobian(points_px, optics, Z_c)[:, :6] @ twists
