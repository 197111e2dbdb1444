"""Scenario files: TOML in, a frozen, validated :class:`Scenario` out.

Every key has a documented default, so a file names only what it changes; an
empty file is the paper's 100X, 50-pixel step. The schema *is* the dataclasses
below: each field's metadata carries its doc string, its unit and its check.
Validation collects every problem of a file (unknown key, wrong type, value out
of range) and raises one :class:`ScenarioError` that names each key path, the
value found and what is allowed.

Units at this edge are the user's: µm, px, mm/s, frames, seconds. The master
converts to SI when it builds the parts.
"""
from __future__ import annotations

import dataclasses
import difflib
import functools
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

from microservo.cosim.paper_table import OBJECTIVES, TABLE1_Q
from microservo.cosim.task.spec import DEFAULT_TIMEOUT_S, KINDS, parse_phases, task_problems
from microservo.errors import BuildError, InputError, ScenarioError
from microservo.fmus.axes import AXES
from microservo.fmus.build import fmu_file
from microservo.fmus.mapping import mapping_problems
from microservo.fmus.parameters import parameter_defaults, parameter_problems

#: Fields of :class:`Scenario` that are not ``[section]`` tables.
NOT_SECTIONS = ("base_dir", "task")
SCENES = ("electrostatic_column", "file_serration", "image")
#: Frames in one run at most (duration x frame rate): the record is held in memory.
MAX_FRAMES = 100_000
#: The built-in stage's PID ticks per vision frame at least (the stage model holds the command a tick).
MIN_TICKS_PER_FRAME = 4
#: Z travel of a focal stack at most, µm.
MAX_STACK_UM = 1e4
#: ``optics.objective`` of an objective given by its own keys.
CUSTOM_OBJECTIVE = "custom"
#: The default Q of a custom objective: Table 1's gain at 100X and 500X (with ``l`` in image units
#: the closed-loop pole does not depend on the magnification, so the paper's gain carries over).
CUSTOM_Q = 75.0
#: Keys of ``[optics]`` that describe a custom objective (0 = not given).
CUSTOM_OPTICS_KEYS = ("magnification", "numerical_aperture", "tube_length_mm", "eyepiece_image_distance_mm",
                      "objective_focal_mm", "eyepiece_focal_mm")
LENS_KEYS = ("tube_length_mm", "eyepiece_image_distance_mm", "objective_focal_mm", "eyepiece_focal_mm")
FLIPS = ("none", "horizontal", "vertical")
COMMANDS = ("velocity", "position")
JACOBIANS = ("model", "calibrated", "online")
# The allowed values of the fields below are the schema's own, so that loading a scenario imports no
# camera or vision code; tests/test_scenario_options.py checks each against the module that uses it.
#: ``features.match``: how templates are compared (``microservo.cosim.vision.tracker.MATCHES``).
MATCHES = ("ssd", "zncc")
#: ``features.warp``: the template warp the tracker fits (``microservo.cosim.vision.tracker.WARPS``);
#: "auto" = rigid when controller.dofs has theta.
WARPS = ("auto", "translation", "rigid", "similarity")
#: ``camera.psf``: the defocus model (``microservo.cosim.microscope.camera.PSFS``).
PSFS = ("gaussian", "pupil")
#: ``dfd.measure`` and ``focus.method``: the focus measures (``microservo.cosim.vision.focus.METHODS``).
METHODS = ("fft", "tenengrad", "variance", "normalized_variance", "sml")
#: ``dfd.interpolation``: the peak of a focus curve (``microservo.cosim.vision.depth.INTERPOLATIONS``).
INTERPOLATIONS = ("gaussian", "parabolic", "argmax")
#: ``dfd.min_confidence``'s default, σ (``microservo.cosim.vision.depth.DEFAULT_MIN_CONFIDENCE``).
DEFAULT_MIN_CONFIDENCE = 8.0


def _f(default, doc, check=None, unit=""):
    """A schema field: default value, doc string, optional check returning an error text or None."""
    return field(default=default, metadata={"doc": doc, "check": check, "unit": unit})


def _ff(factory, doc, check=None, unit=""):
    return field(default_factory=factory, metadata={"doc": doc, "check": check, "unit": unit})


def _positive(v):
    return None if v > 0 and math.isfinite(v) else "must be a finite number > 0"


def _non_negative(v):
    return None if v >= 0 and math.isfinite(v) else "must be a finite number >= 0"


def _one_of(options):
    def check(v):
        return None if v in options else f"must be one of {', '.join(map(repr, options))}"
    return check


def _between(lo, hi, why: str = ""):
    """``lo <= v <= hi`` (NaN fails); ``why`` says what the bounds are (appended to the message)."""
    def check(v):
        return None if lo <= v <= hi else f"must be between {lo:g} and {hi:g}" + (f" ({why})" if why else "")
    return check


def _dofs(v):
    bad = [d for d in v if d not in AXES]
    if bad or not v:
        return f"must be a non-empty list drawn from {list(AXES)}"
    if len(set(v)) != len(v):
        return "must not repeat a degree of freedom"
    return None


def _number(v) -> bool:
    """A finite int or float (not a bool, not beyond a float's range)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def _points(v):
    if len(v) > 16:
        return f"has {len(v)} points; the tracker follows at most 16 templates"
    for p in v:
        if not (isinstance(p, list) and len(p) == 2 and all(_number(c) for c in p)):
            return "must be a list of [x_px, y_px] pairs of finite numbers"
    return None


#: Bounds of a map-error entry (the controller's map against the true one).
MAP_ERROR_MAX = 100.0


def _map_scale(v):
    if _number(v):
        v = [v, v]
    if not (isinstance(v, list) and len(v) == 2 and all(_number(x) for x in v)):
        return "must be one finite number (the same scale on both axes) or [scale_columns, scale_rows]"
    if not all(1.0 / MAP_ERROR_MAX <= abs(x) <= MAP_ERROR_MAX for x in v):
        return f"each scale must have a magnitude in {1.0 / MAP_ERROR_MAX:g} .. {MAP_ERROR_MAX:g} (0 is no map at all)"
    return None


def _map_error(v):
    if v == []:
        return None
    if not (isinstance(v, list) and len(v) == 2 and all(isinstance(r, list) and len(r) == 2 and all(_number(x) for x in r)
                                                        for r in v)):
        return "must be empty or a 2x2 matrix [[e11, e12], [e21, e22]] of finite numbers"
    if max(abs(x) for r in v for x in r) > MAP_ERROR_MAX:
        return f"entries must have a magnitude <= {MAP_ERROR_MAX:g}"
    det = v[0][0] * v[1][1] - v[0][1] * v[1][0]
    if abs(det) < 1.0 / MAP_ERROR_MAX ** 2:
        return f"is singular (det = {det:g}): the controller's map must be invertible"
    return None


#: Bounds of Q's entries, 1/px^2: beyond the top the eq. 17 solve is a deadbeat design in all but its rounding.
Q_MAX = 1e9
#: Bounds of l, s^2: the pole l/(T^2 q + l) is within rounding of 0 below and of 1 above for any frame rate.
L_MIN, L_MAX = 1e-12, 1e6


def _q(v):
    if v is None:
        return None
    if _number(v):
        return None if 0 <= v <= Q_MAX else f"a scalar Q must be in 0 .. {Q_MAX:g} (Q is positive semi-definite)"
    if isinstance(v, list) and v and all(_number(r) for r in v):
        return None if 0 <= min(v) and max(v) <= Q_MAX else f"a diagonal Q must have entries in 0 .. {Q_MAX:g}"
    if isinstance(v, list) and v and all(isinstance(r, list) and r and all(_number(x) for x in r) for r in v):
        if max(abs(x) for r in v for x in r) > Q_MAX:
            return f"a full Q must have entries of magnitude <= {Q_MAX:g}"
        return None  # square and definite: checked with the feature count (cross-checks) and by the controller
    return "must be a finite number, a list (diagonal) or a list of lists (full matrix) of finite numbers"


def _l(v):
    if _number(v):
        return None if L_MIN <= v <= L_MAX else f"a scalar l must be in {L_MIN:g} .. {L_MAX:g} (L is positive definite)"
    if isinstance(v, list) and v and all(_number(r) for r in v):
        return None if L_MIN <= min(v) and max(v) <= L_MAX else f"a diagonal l must have entries in {L_MIN:g} .. {L_MAX:g}"
    return "must be a finite number or one finite number per controlled dof (image-space weight, L = l J^T J)"


@dataclass(frozen=True)
class RunSection:
    seed: int = _f(1, "seed of every random draw in the run (noise, start jitter)",
                   _between(0, 2 ** 63 - 1, "a 64-bit integer, as every result file records it"))
    duration_s: float = _f(1.0, "simulated time (at most one hour)", _between(1e-3, 3600.0), "s")
    frame_rate_hz: float = _f(30.0, "vision frame rate; the servo loop is closed at this rate (paper: 30 Hz)",
                              _between(0.1, 1000.0, "a camera's frame rate: a frame lasts 1/rate of stage time and the "
                                                    "stage's PID must tick several times in it"), "Hz")
    render: str = _f("roi", "'full' renders whole frames; 'roi' renders only the tracker's windows (same pixels there)",
                     _one_of(("full", "roi")))
    stage_samples_per_frame: int = _f(10, "stage-rate samples recorded per vision frame (the PID runs at its own rate regardless)",
                                      _between(1, 1000))
    start_jitter_px: float = _f(0.5, "seeded uniform offset of the start pose, +/- this many pixels per axis",
                                _between(0.0, 100.0, "a placement uncertainty; more moves the part out of the frame"),
                                "px")


@dataclass(frozen=True)
class OpticsSection:
    """Either an objective of the catalog (Table 1) or your own: ``objective = "custom"`` (implied
    when a custom key is given) with ``numerical_aperture`` and either ``magnification`` or the
    four lens lengths of eq. 4. Resolution and depth of field follow from eqs. 18/19."""
    objective: str = _f("100X", "objective from the catalog (Table 1), or 'custom' for the keys below",
                        _one_of((*OBJECTIVES, CUSTOM_OBJECTIVE)))
    magnification: float = _f(0.0, "custom objective: total magnification m (0 = from the lens data below)",
                              _between(0.0, 1e4))
    numerical_aperture: float = _f(0.0, "custom objective: numerical aperture, in air below 1", _between(0.0, 0.999))
    wavelength_um: float = _f(0.55, "illumination wavelength λ0 (Table 1: 0.55 µm)", _between(0.2, 2.0), "µm")
    tube_length_mm: float = _f(0.0, "custom objective, eq. 4: tube length g (0 = give the magnification)",
                               _between(0.0, 1e4), "mm")
    eyepiece_image_distance_mm: float = _f(0.0, "custom objective, eq. 4: eyepiece-to-sensor distance c",
                                           _between(0.0, 1e4), "mm")
    objective_focal_mm: float = _f(0.0, "custom objective, eq. 4: objective focal length f_o'", _between(0.0, 1e4), "mm")
    eyepiece_focal_mm: float = _f(0.0, "custom objective, eq. 4: eyepiece focal length f_e'", _between(0.0, 1e4), "mm")


@dataclass(frozen=True)
class SceneSection:
    name: str = _f("electrostatic_column", "procedural scene, or 'image' for a user's texture", _one_of(SCENES))
    image: str = _f("", "with name = 'image': path of a PNG/TIFF texture (relative to the scenario file)")
    pixel_size_um: float = _f(1.0, "with name = 'image': physical size of one texture pixel",
                              _between(1e-3, 1e4, "from a nanometre to a centimetre per texture pixel"), "µm")
    height_map: str = _f("", "with name = 'image': optional height-map image (grey 0..255 -> 0..height_scale_um)")
    height_scale_um: float = _f(0.0, "with name = 'image': height of a white height-map pixel",
                                _between(0.0, 1e4, "up to a centimetre of relief"), "µm")


@dataclass(frozen=True)
class FeaturesSection:
    count: int = _f(5, "features chosen automatically when points_px is empty (paper: up to 5)",
                    _between(1, 16, "the tracker follows at most 16 templates"))
    points_px: list = _ff(list, "feature positions [[x, y], ...] in frame 0 (pixels, (0,0) = centre of top-left pixel); empty = automatic", _points, "px")
    template_px: int = _f(16, "SSD template size (paper: 16x16)", _between(4, 128), "px")
    search_radius_px: int = _f(8, "SSD search radius around the predicted position", _between(1, 128), "px")
    reach_px: int = _f(96, "where a feature is not within search_radius_px of its prediction, the tracker searches "
                           "again this far around it before it reports the feature lost (0: no wider search; else "
                           "at least search_radius_px)", _between(0, 512), "px")
    match: str = _f("ssd", "template comparison: 'ssd' (the paper's) or 'zncc' (zero-mean normalised: the coarse "
                           "search by ZNCC and Lucas-Kanade fitting a gain and a bias, so a drifting or flickering "
                           "lamp does not bias the estimate)", _one_of(MATCHES))
    warp: str = _f("auto", "template warp fitted: 'translation', 'rigid' (and rotation), 'similarity' (rotation and "
                           "scale), or 'auto' = rigid when controller.dofs servos theta, else translation",
                   _one_of(WARPS))


@dataclass(frozen=True)
class StepSection:
    px: float = _f(50.0, "commanded step of the desired feature positions (Table 1: 50 px); at most 500 px, "
                         "so that features can stay in the 640x480 frame", _between(0.0, 500.0), "px")
    direction_deg: float = _f(0.0, "step direction in the image, degrees from +column towards +row", _between(-360, 360), "deg")


@dataclass(frozen=True)
class ControllerSection:
    q: Any = _f(None, "diagonal weight of eq. 16/17: a number, a diagonal list or a full matrix; default: Table 1's "
                      f"gain for the objective ({CUSTOM_Q:g} for a custom one)", _q)
    l: Any = _f(0.02, "control-energy weight of eq. 16/17 on the command expressed in image units (object-space px/s), "
                      "so L = l J0^T J0 (J0: the stage Jacobian at frame 0); a number or one number per dof; "
                      "one value for every objective (see README: the paper's units)", _l, "s^2")
    dofs: list = _ff(lambda: ["x", "y"], "stage degrees of freedom the visual servo drives", _dofs)
    latency_frames: int = _f(0, "whole frames between imaging and applying the command (0 = eq. 15's timing)", _between(0, 30), "frames")
    deadband_px: float = _f(1.0, "tracker deadband: feature errors within this norm count as zero (Table 1's "
                                 "repeatability is 2 px wide)", _between(0.0, 100.0, "a fraction of the frame"), "px")
    deadband_mode: str = _f("set", "'set': the deadband acts on the RMS error of the feature set (all or nothing); "
                                   "'feature': on each feature alone", _one_of(("set", "feature")))
    v_max_mm_s: float = _f(10.0, "velocity limit of the servo command (scales the whole vector)",
                           _between(1e-6, 1e4, "from a nanometre per second to ten metres per second"), "mm/s")
    jacobian: str = _f("model", "the image-to-stage map the controller uses: 'model' (from the optics, eqs. 5-14), "
                                "'calibrated' (from controller.calibration), or 'online' (estimated while it servos "
                                "by Broyden's update, from the calibrated map when controller.calibration is given, "
                                "else the model's; x and y dofs only)", _one_of(JACOBIANS))
    calibration: str = _f("", "with jacobian = 'calibrated': calibration.json written by `microservo calibrate`, "
                              "relative to the scenario file")
    diverge_px: float = _f(200.0, "a feature error above this stops the run safely (status 'diverged')",
                           _between(1e-3, 1e5, "more than any frame is wide"), "px")
    map_scale: Any = field(default_factory=lambda: [1.0, 1.0], metadata={
        "doc": "error of the controller's image-to-stage map: its image motion scaled along image columns and "
               "rows, or one number for both (1 = right; 1.02 = a pixel size 2 % off; -1 on both = the sign "
               "error of positive feedback, on one = a reflection)", "check": _map_scale, "unit": "",
        "any_type": True})
    map_rotation_deg: float = _f(0.0, "error of the controller's map: its image motion turned by this angle "
                                      "(counter-clockwise in the image)", _between(-360.0, 360.0), "deg")
    map_flip: str = _f("none", "error of the controller's map: mirrored ('horizontal': columns, 'vertical': rows; a "
                               "reflection, det < 0)", _one_of(FLIPS))
    map_error: list = _ff(list, "the controller's map error as a general 2x2 matrix E [[e11, e12], [e21, e22]] "
                                "applied to each feature's image motion (replaces map_scale, map_rotation_deg and "
                                "map_flip; empty = built from them: E = flip R(rotation) diag(scale))", _map_error)


@dataclass(frozen=True)
class CameraSection:
    width_px: int = _f(640, "sensor width", _between(16, 8192), "px")
    height_px: int = _f(480, "sensor height", _between(16, 8192), "px")
    pixel_pitch_um: float = _f(87.5, "effective pixel pitch on the sensor, frame-grabber resampling included "
                                     "(the paper's rig: 87.5 µm, see README)", _between(0.1, 1000.0), "µm")
    bit_depth: int = _f(8, "grey levels are 0 .. 2^bit_depth - 1; frames and files keep the depth", _one_of((8, 10, 12, 16)),
                        "bits")
    exposure_s: float = _f(0.0, "exposure time ending at the frame time: the image integrates the stage's true motion "
                                "over it (0 = instantaneous)", _between(0.0, 10.0), "s")
    rotation_deg: float = _f(0.0, "how the camera sits on the microscope: image columns turned from the stage's +X "
                                  "by this angle, counter-clockwise as seen in the image", _between(-360.0, 360.0), "deg")
    flip: str = _f("none", "mirror of the image relative to the stage axes: 'none', 'horizontal' (columns reversed) "
                           "or 'vertical' (rows reversed)", _one_of(FLIPS))
    read_noise_grey: float = _f(2.0, "read-noise standard deviation, in grey levels of the camera's bit depth",
                                _between(0.0, 65535.0, "at most the 16-bit full scale"), "grey levels")
    shot_noise: bool = _f(True, "add photon shot noise")
    psf: str = _f("gaussian", "defocus model: 'gaussian' (width from eq. 19's geometry, fast) or 'pupil' (the "
                              "incoherent PSF of the objective's circular pupil of NA at optics.wavelength_um, "
                              "Airy pattern in focus; slower per blur level)", _one_of(PSFS))


#: The rig's delays at most, s (a second of readout or computation is no servo).
MAX_DELAY_S = 1.0
JITTER_DISTRIBUTIONS = ("uniform", "late")


@dataclass(frozen=True)
class TimingSection:
    """When the command of frame k reaches the stage: ``kT + latency_frames T + readout_s + compute_s + j_k``
    (``j_k`` the seeded jitter); with ``camera.exposure_s`` the image is the motion over the exposure (its midpoint
    half an exposure before the frame time). All zero: eq. 15's timing."""
    readout_s: float = _f(0.0, "camera readout: the frame reaches the tracker this long after the frame time",
                          _between(0.0, MAX_DELAY_S), "s")
    compute_s: float = _f(0.0, "tracking and the control law: the command reaches the stage this long after readout",
                          _between(0.0, MAX_DELAY_S), "s")
    jitter_s: float = _f(0.0, "per-frame extra delay of the command, at most this (drawn as jitter_distribution says, "
                              "seeded by run.seed); less than a frame period, so commands keep their order",
                         _between(0.0, MAX_DELAY_S), "s")
    jitter_distribution: str = _f("uniform", "'uniform': the extra delay uniform in [0, jitter_s]; 'late': jitter_s "
                                             "with probability late_probability, else 0",
                                  _one_of(JITTER_DISTRIBUTIONS))
    late_probability: float = _f(0.5, "with jitter_distribution = 'late': the fraction of frames whose command is late",
                                 _between(0.0, 1.0))


@dataclass(frozen=True)
class ThermalSection:
    dT_K: float = _f(0.0, "amplitude of the lead screws' temperature rise (0 = off)", _between(0.0, 100.0), "K")
    tau_s: float = _f(60.0, "time constant of the temperature rise", _between(1e-3, 1e6, "a millisecond to 11 days"),
                      "s")
    compare_encoder_only: bool = _f(True, "also run encoder-only positioning (no vision) and report its drift")


def _axis_map(v):
    bad = [k for k in v if k not in AXES]
    if bad:
        return f"keys must be axis names from {list(AXES)}; got {bad}"
    if not all(isinstance(x, str) and x for x in v.values()):
        return "values must be the FMU's variable names (non-empty strings)"
    return None


@dataclass(frozen=True)
class OwnFmuSection:
    """The keys that map your own positioner FMU onto the axes (docs/own_stage_fmu.md), shared by [stage] and
    [manipulator]."""
    fmu: str = _f("", "path of your own FMU (FMI 2.0 or 3.0 co-simulation), relative to the scenario file: a .fmu, "
                      "or a source folder (a model description and its C sources), built through the cache on first "
                      "use")
    command: str = _f("velocity", "what the master sends your FMU's inputs: 'velocity' (the command u) or 'position' "
                                  "(a set-point, integrating u T each frame); the built-in stage takes velocity",
                      _one_of(COMMANDS))
    inputs: dict = _ff(dict, "your FMU: axis name -> input variable, e.g. { x = \"setpoint_x\" }", _axis_map)
    outputs: dict = _ff(dict, "your FMU: axis name -> output variable of the true position", _axis_map)
    encoder_outputs: dict = _ff(dict, "your FMU: axis name -> output variable of the encoder reading (optional; "
                                      "without it the controller sees the position outputs)", _axis_map)
    params: dict = _ff(dict, "FMU parameters by name, SI units (`microservo fmu info` lists an FMU's)")
    travel_um: float = _f(0.0, "your FMU: the range of each servoed axis about its start (+/-), which the "
                               "identification of its closed loop for the analysis keeps within; 0 = +/-1000 µm",
                          _between(0.0, 1e6), "µm")
    max_speed_mm_s: float = _f(0.0, "your FMU: the fastest it moves, the identification's speed budget; "
                                    "0 = its parameter <axis>.v_max if it has one, else 10 mm/s", _between(0.0, 1e4),
                               "mm/s")


@dataclass(frozen=True)
class StageSection(OwnFmuSection):
    """The stage: the built-in StageServo FMU, or your own FMU mapped onto the axes
    (docs/own_stage_fmu.md)."""
    fmu: str = _f("", "path of your own stage FMU (FMI 2.0 or 3.0 co-simulation), relative to the scenario file: a "
                      ".fmu, or a source folder built through the cache on first use; empty = the built-in StageServo")
    params: dict = _ff(dict, "FMU parameters by name, SI units (`microservo fmu info` lists the built-in stage's)")
    ssp: str = _f("", "path of an SSP 1.0 system of FMUs run as the stage (docs/ssp.md), relative to the scenario file; "
                      "inputs/outputs then name the system's connectors and its parameter sets give the parameters")


#: The axes a manipulator moves, all of them driven.
MANIPULATOR_AXES = ("x", "y", "z")


@dataclass(frozen=True)
class ManipulatorSection(OwnFmuSection):
    """The part's positioner (docs/manipulator.md): a second FMU of your own, an XYZ positioner carrying the
    gripper, mapped onto x, y and z as [stage] maps the stage's; the microscope is fixed above both."""
    fmu: str = _f("", "path of the manipulator's FMU (FMI 2.0 or 3.0 co-simulation), relative to the scenario "
                      "file: a .fmu, or a source folder built through the cache on first use (e.g. the example "
                      "examples/manipulator_xyz); empty = no manipulator")
    command: str = _f("position", "what the master sends the FMU's inputs: 'position' (set-points) or 'velocity'",
                      _one_of(COMMANDS))


def _odd_window(v):
    return None if v >= 3 and v % 2 == 1 else "must be an odd integer >= 3 (the window is centred on a pixel)"


def _auto_or(word, check):
    """A key that is either the string ``word`` or a finite number passing ``check``."""
    def chk(v):
        if v == word:
            return None
        if not _number(v):
            return f"must be {word!r} or a finite number"
        return check(float(v))
    return chk


def _finite(v):
    return None if math.isfinite(v) else "must be a finite number"


def _retemplate_gain(v):
    return None if v == 0 or (v >= 1 and math.isfinite(v)) else "must be 0 (never) or a finite factor >= 1"


def _direction(v):
    return None if v in (1, -1) else "must be 1 (first probe towards +z) or -1"


@dataclass(frozen=True)
class DfdSection:
    """``microservo dfd SCENARIO.toml``: a focal stack acquired in co-simulation (scene from [scene],
    objective from [optics], seed from [run], noise from [camera]); for the paper's Figure 6 set
    ``scene.name = "file_serration"`` (examples/dfd_serration_100x.toml)."""
    n_frames: int = _f(30, "frames in the focal stack", _between(3, 1000), "frames")
    step_um: Any = field(default="delta", metadata={
        "doc": "stage Z step between frames: 'delta' = the objective's depth of field (eq. 19; 8.6 µm at 100X) "
               "or a number > 0", "check": _auto_or("delta", _between(1e-3, 1e3, "a nanometre to a millimetre")),
        "unit": "µm", "any_type": True})
    z_start_um: Any = field(default="auto", metadata={
        "doc": "stage Z of the first frame: 'auto' centres the stack on the stage z at which the scene's "
               "heights in view are in focus, or a number",
        "check": _auto_or("auto", _between(-1e5, 1e5, "within 10 cm of the start")), "unit": "µm",
        "any_type": True})
    measure: str = _f("fft", f"focus measure: {', '.join(METHODS)} (fft is the paper's)", _one_of(METHODS))
    interpolation: str = _f("gaussian", "peak of each pixel's focus curve: gaussian (Nayar & Nakagawa), parabolic, argmax",
                            _one_of(INTERPOLATIONS))
    window_px: int = _f(15, "focus window side (odd)", _odd_window, "px")
    min_confidence: float = _f(DEFAULT_MIN_CONFIDENCE, "a pixel's depth is kept when its focus curve's peak stands "
                               "this many standard deviations of the stack's own noise above the curve on each "
                               "side (summary.json's coverage_curve shows the coverage and expected error of "
                               "other values)", _between(0.0, 1e6), "σ")


@dataclass(frozen=True)
class FocusSection:
    """The focus servo (section 5.3): Z servoed on the focus measure of one tracked feature
    (microservo.controllers.focus_servo.HillClimbFocus), beside the eq. 17 servo of X/Y."""
    enabled: bool = _f(False, "servo the stage's Z axis on the focus measure of one feature")
    feature: int = _f(0, "index of the tracked feature whose window is brought into focus", _between(0, 15))
    start_defocus_um: float = _f(12.0, "the Z step: stage z at t = 0 minus the z at which the feature is in focus "
                                       "(the tracker must still find texture in frame 0: about 2 Δ at most)",
                                 _between(-1e3, 1e3, "a millimetre; see also the cross-check against Δ"), "µm")
    method: str = _f("fft", "focus measure of the feature's window (microservo.cosim.vision.focus)",
                     _one_of(METHODS))
    window_px: int = _f(15, "side of the focus window centred on the tracked feature (odd)", _odd_window, "px")
    step_dof: float = _f(0.5, "probe step of the hill climb, in units of the objective's depth of field Δ (a step "
                              "of 1 Δ blurs 2.9 px at 500X, where the SSD templates then lose the features; "
                              "0.5 Δ works at all four objectives)", _between(0.05, 10.0), "Δ")
    first_direction: int = _f(1, "direction of the first probe: 1 = +z, -1 = -z", _direction)
    max_probes: int = _f(30, "samples of the focus curve allowed before the search gives up and holds its best",
                         _between(3, 1000))
    band_dof: float = _f(0.25, "settling band of the focus step metrics, |z_true - z_focus| <= band_dof Δ",
                         _between(0.01, 10.0), "Δ")
    retemplate_gain: float = _f(1.2, "re-cut the SSD templates at the tracked positions whenever the feature's focus "
                                     "measure exceeds this factor times its value when they were cut (templates follow "
                                     "the sharpening image); 0 = never", _retemplate_gain)


def _xyz_um(v):
    ok = isinstance(v, list) and len(v) == 3 and all(_number(x) and abs(x) <= 1e5 for x in v)
    return None if ok else "must be [x_um, y_um, z_um], finite, within +/-1e5 µm"


def _xy_um(v):
    ok = isinstance(v, list) and len(v) == 2 and all(_number(x) and abs(x) <= 1e5 for x in v)
    return None if ok else "must be [x_um, y_um], finite, within +/-1e5 µm"


def _per_objective(shape: str):
    """A table objective -> offset: ``shape`` "xy" ([x_um, y_um]) or "z" (a number of µm)."""
    def check(v):
        for name, off in v.items():
            if name not in OBJECTIVES:
                return f"names {name!r}; the keys must be catalog objectives ({', '.join(OBJECTIVES)})"
            bad = _xy_um(off) if shape == "xy" else (None if _number(off) and abs(off) <= 1e4 else
                                                      "must be a finite number of µm within +/-1e4")
            if bad:
                return f"{name}: {bad}"
        return None
    return check


@dataclass(frozen=True)
class PartSection:
    """A task's part (docs/tasks.md): a textured square chip held by the manipulator."""
    size_um: float = _f(100.0, "side of the square chip", _between(1.0, 1e4), "µm")
    thickness_um: float = _f(2.0, "the chip's thickness: its imaged top face is this far above its lower face",
                             _between(0.0, 1e4), "µm")
    seed: int = _f(7, "seed of the chip's texture", _between(0, 2 ** 63 - 1))
    texture_contrast: float = _f(1.0, "contrast of the chip's texture (logit units)", _between(0.0, 10.0))
    place_um: list = _ff(lambda: [0.0, 0.0], "where the chip's centre belongs, in the target's coordinates "
                                           "(scene coordinates: the origin is the scene's centre)", _xy_um, "µm")
    start_um: list = _ff(lambda: [1200.0, -900.0, 40.0], "the chip's start against its place: x, y of its centre and "
                                                     "the height of its lower face above the target's surface",
                         _xyz_um, "µm")


@dataclass(frozen=True)
class TurretSection:
    """A task's objective turret (docs/tasks.md): the errors an objective change brings."""
    change_s: float = _f(1.0, "time an objective change takes (no frames meanwhile)", _between(0.0, 60.0), "s")
    parcentric_um: dict = _ff(dict, "per objective, the optical axis' offset in the object plane, e.g. "
                                    "{ \"500X\" = [3.0, -2.0] }", _per_objective("xy"), "µm")
    parfocal_um: dict = _ff(dict, "per objective, the focal plane's offset along Z, e.g. { \"500X\" = 2.5 }",
                            _per_objective("z"), "µm")
    offsets_known: bool = _f(True, "the controller knows the offsets above (a calibrated turret) and predicts the "
                                   "features through them after a change")
    focus_speed_um_s: float = _f(500.0, "speed of the microscope's focus drive", _between(1.0, 1e5), "µm/s")


@dataclass(frozen=True)
class MechanicsSection:
    """A task's micro-mechanics (docs/tasks.md), seeded by ``run.seed``."""
    adhesion_retract_um: float = _f(0.0, "adhesion at release: the part stays on the gripper until it has "
                                         "retracted this far (0 = no adhesion)", _between(0.0, 1e4), "µm")
    adhesion_jump_um: float = _f(0.0, "adhesion at release: then the part jumps by a random offset of up to this "
                                      "size (uniform direction and length)", _between(0.0, 1e3), "µm")
    snap_gap_um: float = _f(0.0, "electrostatic snap: within this gap above the target the part jumps towards the "
                                 "target (0 = none)", _between(0.0, 1e3), "µm")
    snap_jump_um: float = _f(0.0, "electrostatic snap: the size of the jump's lateral part (random direction)",
                             _between(0.0, 1e3), "µm")


@dataclass(frozen=True)
class Scenario:
    run: RunSection = field(default_factory=RunSection)
    optics: OpticsSection = field(default_factory=OpticsSection)
    scene: SceneSection = field(default_factory=SceneSection)
    features: FeaturesSection = field(default_factory=FeaturesSection)
    step: StepSection = field(default_factory=StepSection)
    controller: ControllerSection = field(default_factory=ControllerSection)
    camera: CameraSection = field(default_factory=CameraSection)
    timing: TimingSection = field(default_factory=TimingSection)
    thermal: ThermalSection = field(default_factory=ThermalSection)
    stage: StageSection = field(default_factory=StageSection)
    manipulator: ManipulatorSection = field(default_factory=ManipulatorSection)
    dfd: DfdSection = field(default_factory=DfdSection)
    focus: FocusSection = field(default_factory=FocusSection)
    part: PartSection = field(default_factory=PartSection)
    turret: TurretSection = field(default_factory=TurretSection)
    mechanics: MechanicsSection = field(default_factory=MechanicsSection)
    #: the phases of a task (``[[task]]``, :mod:`microservo.cosim.task.spec`); empty for a step scenario
    task: tuple = ()
    #: where relative paths in the file are resolved (not a key of the file)
    base_dir: str = field(default=".", compare=False)

    @property
    def q_value(self):
        """Q as given, or Table 1's gain for the objective (:data:`CUSTOM_Q` for a custom one)."""
        if self.controller.q is not None:
            return self.controller.q
        return TABLE1_Q.get(self.optics.objective, CUSTOM_Q)

    def to_dict(self, resolve_q: bool = True) -> dict:
        """The resolved scenario as plain data (every key, defaults filled in; with
        ``resolve_q`` the default Q is written as Table 1's value for the objective)."""
        out = {}
        for sec in dataclasses.fields(self):
            if sec.name in NOT_SECTIONS:
                continue
            section = getattr(self, sec.name)
            out[sec.name] = {f.name: getattr(section, f.name) for f in dataclasses.fields(section)}
        if resolve_q and out["controller"]["q"] is None:
            out["controller"]["q"] = self.q_value
        if self.task:
            out["task"] = [{"kind": p.kind, "name": p.name, "timeout_s": p.timeout_s, **p.keys} for p in self.task]
        return out

    def replace(self, **sections) -> "Scenario":
        """A copy with whole sections (``stage={...}``, ``task=[...]``: the phases) or ``section__key=value``
        entries replaced (validated)."""
        data = self.to_dict(resolve_q=False)  # a default Q stays "Table 1's for the objective"
        for key, value in sections.items():
            sec, _, name = key.partition("__")
            if name:
                data[sec][name] = value
            else:
                data[sec] = value
        return from_dict(data, base_dir=self.base_dir)


def _type_ok(value, default, fieldname: str) -> str | None:
    if fieldname in ("q", "l"):
        return None
    if isinstance(default, bool):
        return None if isinstance(value, bool) else "must be true or false"
    if isinstance(default, int):
        if not isinstance(value, int) or isinstance(value, bool):
            return "must be an integer"
        return None if abs(value) < 2 ** 63 else "is too large (beyond a 64-bit integer)"
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return "must be a number"
        return None if _number(value) or (isinstance(value, float) and not math.isinf(value)) else \
            "must be a finite number"
    if isinstance(default, str):
        return None if isinstance(value, str) else "must be a string"
    if isinstance(default, list):
        return None if isinstance(value, list) else "must be a list"
    if isinstance(default, dict):
        return None if isinstance(value, dict) else "must be a table"
    return None


def _coerce(value, default):
    if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


@functools.lru_cache(maxsize=1)
def _sections() -> dict:
    """Section name -> (its dataclass, its fields by name), in the Scenario's order."""
    out = {}
    for f in dataclasses.fields(Scenario):
        if f.name not in NOT_SECTIONS:
            cls = f.default_factory().__class__
            out[f.name] = (cls, {g.name: g for g in dataclasses.fields(cls)})
    return out


def from_dict(data: dict, source: str = "scenario", base_dir: str | Path = ".") -> Scenario:
    """Validate plain data (as read from TOML) into a frozen Scenario; all problems at once."""
    problems: list[str] = []
    sections = _sections()
    if not isinstance(data, dict):
        raise ScenarioError(["the scenario must be a table of sections"], source)
    phases, phase_problems = parse_phases(data.get("task", []))
    problems += phase_problems
    for key in data:
        if key == "task":
            continue
        if key not in sections:
            problems.append(_unknown(key, list(sections)))
    built = {}
    for name, (cls, fields) in sections.items():
        given = data.get(name, {})
        if not isinstance(given, dict):
            problems.append(f"{name} = {given!r}: must be a table [{name}]")
            given = {}
        kwargs = {}
        for key, value in given.items():
            if key not in fields:
                problems.append(_unknown(f"{name}.{key}", [f"{name}.{k}" for k in fields]))
                continue
            f = fields[key]
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            err = None if f.metadata.get("any_type") else _type_ok(value, default, key)
            if err is None and f.metadata.get("check") is not None:
                try:
                    err = f.metadata["check"](value)
                except TypeError:
                    err = "has the wrong type"
            if err:
                unit = f" [{f.metadata['unit']}]" if f.metadata.get("unit") else ""
                problems.append(f"{name}.{key} = {_show(value)}{unit}: {err}")
                continue
            kwargs[key] = _coerce(value, default)
        if name in ("stage", "manipulator") and "params" in kwargs:
            try:
                kwargs["params"] = _flatten_params(kwargs["params"], section=name)
            except ScenarioError as exc:
                problems.extend(exc.problems)
                kwargs.pop("params")
        built[name] = cls(**kwargs)
    if not problems:
        problems += _cross_checks(built, data, Path(base_dir))
        if phases:
            problems += task_problems(built)
    if problems:
        raise ScenarioError(problems, source)
    return Scenario(**built, task=phases, base_dir=str(base_dir))


#: How deep ``stage.params`` tables may nest (``x.R`` is one level: TOML's dotted keys).
MAX_PARAM_DEPTH = 4


def _flatten_params(params: dict, prefix: str = "", depth: int = 0, section: str = "stage") -> dict:
    """``{x = {R = 1}}`` (what TOML makes of ``x.R = 1``) -> ``{"x.R": 1}`` (``section``: for the messages)."""
    flat = {}
    for key, value in params.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            if depth >= MAX_PARAM_DEPTH:
                raise ScenarioError([f"{section}.params.{name}: nested more than {MAX_PARAM_DEPTH} levels; parameter "
                                     "names are like x.mass"])
            flat.update(_flatten_params(value, prefix=f"{name}.", depth=depth + 1, section=section))
        else:
            flat[name] = value
    return flat


def _show(value, limit: int = 60) -> str:
    """``repr(value)``, shortened for a message."""
    try:
        text = repr(value)
    except ValueError:  # an int too long to print
        return "<a number with too many digits>"
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _stage_param_problems(params: dict) -> list[str]:
    """``stage.params`` against the built-in StageServo's parameters."""
    known = parameter_defaults()
    out = []
    for name, value in params.items():
        if name not in known:
            out.append(_unknown(f"stage.params.{name}", [f"stage.params.{k}" for k in known]))
        elif isinstance(value, bool) or not isinstance(value, (int, float)):
            out.append(f"stage.params.{name} = {value!r}: must be a number (SI units; see `microservo fmu info`)")
    return out + parameter_problems({k: v for k, v in params.items() if k in known and isinstance(v, (int, float))
                                     and not isinstance(v, bool)})


def _optics_problems(s: dict, given: dict) -> list[str]:
    """A catalog objective or a custom one, not both; a custom one complete. Sets ``objective`` to
    'custom' in ``s`` when custom keys are given without naming the objective."""
    o = s["optics"]
    custom = [k for k in CUSTOM_OPTICS_KEYS if getattr(o, k) != 0]
    named = given.get("objective") if isinstance(given, dict) else None
    if custom and named is not None and named != CUSTOM_OBJECTIVE:
        return [f"optics.objective = {named!r} and optics.{custom[0]} = {getattr(o, custom[0])!r}: name either a "
                f"catalog objective or a custom one (optics.objective = '{CUSTOM_OBJECTIVE}', or leave it out)"]
    if custom and named is None:
        o = s["optics"] = dataclasses.replace(o, objective=CUSTOM_OBJECTIVE)
    if o.objective != CUSTOM_OBJECTIVE:
        return []
    out = []
    given_as = (f"optics.{custom[0]} = {getattr(o, custom[0])!r} makes a custom objective, which"
                if custom else "optics.objective = 'custom':")
    if not o.numerical_aperture > 0:
        out.append(f"{given_as} needs optics.numerical_aperture (0 < NA < 1)")
    lens = [k for k in LENS_KEYS if getattr(o, k) > 0]
    if o.magnification > 0 and lens:
        out.append(f"optics.magnification = {o.magnification!r} and optics.{lens[0]}: give either the magnification "
                   "or the eq. 4 lens data, not both")
    elif not o.magnification > 0 and len(lens) != len(LENS_KEYS):
        missing = [f"optics.{k}" for k in LENS_KEYS if k not in lens]
        out.append(f"{given_as} needs optics.magnification, or all four eq. 4 lens lengths (missing: "
                   f"{', '.join(missing)})")
    return out


def _stage_problems(s: dict, base_dir: Path) -> list[str]:
    """The built-in stage's parameters, or your own FMU's mapping (:mod:`microservo.fmus.mapping`), or your
    SSP system's (:mod:`microservo.fmus.ssp.read`)."""
    st = s["stage"]
    if st.ssp:
        return _ssp_problems(s, base_dir)
    if not st.fmu:
        out = [f"stage.{k} = {getattr(st, k)!r}: only with your own stage.fmu (the built-in stage maps itself)"
               for k in ("inputs", "outputs", "encoder_outputs") if getattr(st, k)]
        return out + _stage_param_problems(st.params)
    path, problem = _own_fmu(st, "stage", base_dir)
    if problem:
        return [problem]
    out = []
    if s["thermal"].dT_K > 0:
        out.append(f"thermal.dT_K = {s['thermal'].dT_K!r}: thermal growth is modelled by the built-in StageServo "
                   f"only, not by your FMU {st.fmu!r}; set thermal.dT_K = 0 or stage.fmu = ''")
    driven = list(s["controller"].dofs) + (["z"] if s["focus"].enabled else [])
    return out + mapping_problems(path, st.command, st.inputs, st.outputs, st.encoder_outputs, st.params,
                                  driven, key="stage")


def _own_fmu(section: OwnFmuSection, key: str, base_dir: Path) -> tuple[Path | None, str | None]:
    """The .fmu that ``{key}.fmu`` names (a source folder built through the cache:
    :func:`microservo.fmus.build.fmu_file`), or the problem with it."""
    path = base_dir / section.fmu
    if not path.exists():
        return None, f"{key}.fmu = {section.fmu!r}: no such file or folder ({path})"
    try:
        return fmu_file(path), None
    except (InputError, BuildError) as exc:
        return None, f"{key}.fmu = {section.fmu!r}: {exc}"


def _manipulator_problems(s: dict, base_dir: Path) -> list[str]:
    """``[manipulator]``: nothing but its FMU's keys when it has one, and their mapping onto x, y and z."""
    m = s["manipulator"]
    if not m.fmu:
        return [f"manipulator.{k} = {_show(getattr(m, k))}: only with a manipulator.fmu (empty: no manipulator)"
                for k in ("inputs", "outputs", "encoder_outputs", "params", "travel_um", "max_speed_mm_s")
                if getattr(m, k)]
    path, problem = _own_fmu(m, "manipulator", base_dir)
    if problem:
        return [problem]
    return mapping_problems(path, m.command, m.inputs, m.outputs, m.encoder_outputs, m.params, MANIPULATOR_AXES,
                            key="manipulator")


def _ssp_problems(s: dict, base_dir: Path) -> list[str]:
    """``stage.ssp``: the system checked against the [stage] table, every problem at once."""
    from microservo.fmus.ssp.read import check_system

    st = s["stage"]
    out = []
    if st.fmu:
        out.append(f"stage.fmu = {st.fmu!r} and stage.ssp = {st.ssp!r}: name either an FMU or an SSP system")
    if st.params:
        out.append(f"stage.params = {_show(st.params)}: with stage.ssp the parameters are the SSP's parameter sets; "
                   "allowed: none here (bind a parameter set to the component in the SSD)")
    if s["thermal"].dT_K > 0:
        out.append(f"thermal.dT_K = {s['thermal'].dT_K!r}: thermal growth is modelled by the built-in StageServo "
                   f"only, not by your SSP {st.ssp!r}; set thermal.dT_K = 0")
    path = base_dir / st.ssp
    if not path.is_file():
        return out + [f"stage.ssp = {st.ssp!r}: no such file ({path})"]
    driven = list(s["controller"].dofs) + (["z"] if s["focus"].enabled else [])
    return out + check_system(path, st.command, st.inputs, st.outputs, st.encoder_outputs, driven, key="stage",
                              value=st.ssp)[1]


def _cross_checks(s: dict, data: dict, base_dir: Path) -> list[str]:
    """Problems between keys (``s`` maps section names to built sections; ``data`` is what was given)."""
    out = _optics_problems(s, data.get("optics", {}))
    out += _stage_problems(s, base_dir)
    out += _manipulator_problems(s, base_dir)
    cam, run, step, ctrl = s["camera"], s["run"], s["step"], s["controller"]
    frames = run.duration_s * run.frame_rate_hz
    if frames > MAX_FRAMES:
        out.append(f"run.duration_s = {run.duration_s!r} at run.frame_rate_hz = {run.frame_rate_hz!r}: {frames:.0f} "
                   f"frames; a run holds at most {MAX_FRAMES} (shorten it or lower the rate)")
    if not s["stage"].fmu and not s["stage"].ssp:
        pid = float(s["stage"].params.get("pid_rate_hz", parameter_defaults()["pid_rate_hz"]))
        if _number(pid) and pid > 0 and pid / run.frame_rate_hz < MIN_TICKS_PER_FRAME:
            out.append(f"run.frame_rate_hz = {run.frame_rate_hz!r}: the stage's PID (stage.params.pid_rate_hz = "
                       f"{pid:g} Hz) must tick at least {MIN_TICKS_PER_FRAME} times per frame; allowed up to "
                       f"{pid / MIN_TICKS_PER_FRAME:g} Hz")
    full = 2 ** cam.bit_depth - 1
    if cam.read_noise_grey > full:
        out.append(f"camera.read_noise_grey = {cam.read_noise_grey!r}: more than the full scale of a "
                   f"{cam.bit_depth}-bit camera ({full} grey levels)")
    d = s["dfd"]
    if d.step_um != "delta" and d.n_frames * float(d.step_um) > MAX_STACK_UM:
        out.append(f"dfd.n_frames = {d.n_frames} x dfd.step_um = {d.step_um!r}: a stack of "
                   f"{d.n_frames * float(d.step_um):g} µm; allowed at most {MAX_STACK_UM:g} µm of Z travel")
    if cam.exposure_s > 1.0 / run.frame_rate_hz:
        out.append(f"camera.exposure_s = {cam.exposure_s!r}: longer than a frame period (1 / run.frame_rate_hz = "
                   f"{1.0 / run.frame_rate_hz:.6g} s); allowed 0 .. one period")
    fe = s["features"]
    if 0 < fe.reach_px < fe.search_radius_px:
        out.append(f"features.reach_px = {fe.reach_px!r}: less than features.search_radius_px = "
                   f"{fe.search_radius_px!r}; give 0 (no wider search) or at least the search radius")
    margin = s["features"].template_px + 2 * s["features"].search_radius_px + 8
    for axis, size, comp in (("x", cam.width_px, math.cos), ("y", cam.height_px, math.sin)):
        reach = 1.2 * abs(step.px * comp(math.radians(step.direction_deg)))
        if reach + margin > size:
            out.append(f"step.px = {step.px!r} at {step.direction_deg} deg: the step (plus 20 % overshoot) reaches "
                       f"{reach:.0f} px along {axis}, more than the {size} px frame leaves for the features "
                       f"(template and search margins {margin} px)")
    if step.px >= ctrl.diverge_px:
        out.append(f"controller.diverge_px = {ctrl.diverge_px!r}: must exceed step.px = {step.px!r} (the error at "
                   "t = 0 is the step, so the run would stop as diverged at once)")
    if ctrl.jacobian == "online" and set(ctrl.dofs) - {"x", "y"}:
        out.append(f"controller.jacobian = 'online': estimates the map of the x and y dofs only; controller.dofs = "
                   f"{list(ctrl.dofs)!r} (drop {', '.join(sorted(set(ctrl.dofs) - {'x', 'y'}))})")
    if ctrl.jacobian == "calibrated":
        if not ctrl.calibration:
            out.append("controller.calibration = '': with controller.jacobian = 'calibrated' the calibration.json "
                       "written by `microservo calibrate` is required")
        elif not (base_dir / ctrl.calibration).is_file():
            out.append(f"controller.calibration = {ctrl.calibration!r}: no such file ({base_dir / ctrl.calibration})")
    elif ctrl.calibration and ctrl.jacobian == "online":
        if not (base_dir / ctrl.calibration).is_file():
            out.append(f"controller.calibration = {ctrl.calibration!r}: no such file ({base_dir / ctrl.calibration})")
    elif ctrl.calibration:
        out.append(f"controller.calibration = {ctrl.calibration!r}: used only with controller.jacobian = 'calibrated' "
                   "or 'online' (its starting map)")
    scene = s["scene"]
    if scene.name == "image" and not scene.image:
        out.append("scene.image = '': with scene.name = 'image' a texture path is required")
    q = ctrl.q
    if isinstance(q, list):
        rows = 2 * (len(s["features"].points_px) or s["features"].count)
        if q and all(isinstance(r, list) for r in q):
            if any(len(r) != len(q) for r in q):
                out.append(f"controller.q: a full matrix must be square, got rows of lengths {[len(r) for r in q]}")
            elif len(q) != rows:
                out.append(f"controller.q: a {len(q)}x{len(q)} matrix; the {rows // 2} tracked feature(s) need "
                           f"{rows}x{rows} (or a scalar, or a list of {rows} diagonal entries)")
        elif len(q) != rows:
            out.append(f"controller.q = {q!r}: a list of {len(q)} diagonal entries; the {rows // 2} tracked "
                       f"feature(s) need {rows} (x, y per feature), or a scalar, or a {rows}x{rows} matrix")
    fc = s["focus"]
    if fc.enabled:
        n_feat = len(s["features"].points_px) or s["features"].count
        if fc.feature >= n_feat:
            out.append(f"focus.feature = {fc.feature}: out of range; {n_feat} feature(s) are tracked, "
                       f"allowed 0..{n_feat - 1}")
        if "z" in ctrl.dofs:
            out.append("focus.enabled = true: the focus servo drives Z, so controller.dofs must not contain 'z'")
    if ctrl.map_error and (ctrl.map_scale not in (1, [1, 1]) or ctrl.map_rotation_deg != 0.0 or ctrl.map_flip != "none"):
        out.append(f"controller.map_error = {ctrl.map_error!r}: a general error matrix replaces controller.map_scale, "
                   "map_rotation_deg and map_flip; give either the matrix or those keys")
    tm = s["timing"]
    period = 1.0 / run.frame_rate_hz
    if tm.jitter_s >= period:
        out.append(f"timing.jitter_s = {tm.jitter_s!r}: must be shorter than a frame period (1 / run.frame_rate_hz = "
                   f"{period:.6g} s), so that commands reach the stage in the order they were computed")
    total = ctrl.latency_frames * period + tm.readout_s + tm.compute_s + tm.jitter_s
    if total > 30 * period:
        out.append(f"controller.latency_frames = {ctrl.latency_frames} with timing.readout_s + compute_s + jitter_s = "
                   f"{tm.readout_s + tm.compute_s + tm.jitter_s:g} s: a delay of {total / period:.1f} frames; allowed "
                   "at most 30 frames")
    if isinstance(ctrl.l, list):
        n = len(ctrl.l)
        if n != len(ctrl.dofs):
            out.append(f"controller.l has {n} entries: must match controller.dofs ({len(ctrl.dofs)} entries: {ctrl.dofs})")
    return out


def _unknown(key: str, known: list[str]) -> str:
    close = difflib.get_close_matches(key, known, n=3)
    hint = f"; did you mean {', '.join(close)}?" if close else f"; known: {', '.join(known)}"
    return f"{key}: unknown key{hint}"


def parse_override(text: str) -> tuple[list[str], Any]:
    """``key.path=value`` (value in TOML syntax; a bare word is taken as a string)."""
    if "=" not in text:
        raise ScenarioError([f"--set {text!r}: must be key.path=value, e.g. controller.latency_frames=1"], "command line")
    key, _, raw = text.partition("=")
    path = key.strip().split(".")
    if len(path) != 2 or not all(path):
        raise ScenarioError([f"--set {text!r}: the key must be section.key, e.g. optics.objective"], "command line")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    except (ValueError, RecursionError):  # a number of thousands of digits, arrays nested thousands deep
        raise ScenarioError([f"--set {key.strip()}: the value is not a number, string or list this key can "
                             "hold (too many digits, or nested too deeply)"], "command line") from None
    return path, value


def load(path: str | Path | None = None, overrides: list[str] = ()) -> Scenario:
    """Read, override and validate a scenario file (None: the defaults, the paper's 100X step)."""
    data: dict = {}
    source = "command line" if overrides else "defaults"
    base = Path(".")
    if path is not None:
        p = Path(path)
        source = str(p)
        base = p.parent
        try:
            text = p.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ScenarioError([f"file not found: {p}"], source) from None
        except UnicodeDecodeError as exc:
            raise ScenarioError([f"not a text file in UTF-8 (byte {exc.start}: {exc.reason}); TOML files are "
                                 "UTF-8"], source) from None
        except OSError as exc:
            raise ScenarioError([f"cannot read {p}: {exc.strerror}"], source) from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ScenarioError([f"not valid TOML: {exc}"], source) from None
        except (ValueError, RecursionError):
            raise ScenarioError(["not a scenario: a number of thousands of digits, or arrays/tables nested "
                                 "thousands deep"], source) from None
    for item in overrides:
        (sec, key), value = parse_override(item)
        data.setdefault(sec, {})
        if not isinstance(data[sec], dict):
            raise ScenarioError([f"--set {item!r}: {sec} is not a table"], "command line")
        data[sec][key] = value
    return from_dict(data, source=source, base_dir=base)


#: The (section, key) of every scenario key that names a file (relative to the scenario's folder).
FILE_KEYS = (("scene", "image"), ("scene", "height_map"), ("stage", "fmu"), ("stage", "ssp"),
             ("controller", "calibration"), ("manipulator", "fmu"))


def dumps(scenario: Scenario) -> str:
    """The resolved scenario as TOML (every key, defaults filled in), re-loadable by :func:`load`."""
    data = scenario.to_dict()
    # paths in the file are relative to it: write them absolute, so the resolved copy
    # re-runs from wherever it is saved
    for section, key in FILE_KEYS:
        if data[section][key]:
            data[section][key] = str((Path(scenario.base_dir) / data[section][key]).resolve())
    return tomli_w.dumps(data)


def describe_markdown() -> str:
    """The scenario reference as Markdown tables (docs/scenarios.md is this, and a test keeps it so)."""
    out = ["# Scenario keys", "",
           "Every key of a scenario file, its default and unit. A file names only what it changes;",
           "an empty file is the paper's 100X, 50-pixel step. `--set section.key=value` overrides a key",
           "on the command line. Generated from `cosim/scenario.py` by `microservo.cosim.scenario.describe_markdown()`.", ""]
    for sec in dataclasses.fields(Scenario):
        if sec.name in NOT_SECTIONS:
            continue
        out += [f"## [{sec.name}]", "", "| key | default | unit | meaning |", "|---|---|---|---|"]
        for f in dataclasses.fields(sec.default_factory().__class__):
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            shown = "Table 1's gain" if (sec.name, f.name) == ("controller", "q") else f"`{default!r}`"
            doc = f.metadata["doc"].replace("|", "\\|")
            out.append(f"| `{f.name}` | {shown} | {f.metadata.get('unit', '')} | {doc} |")
        out.append("")
    out += ["## [[task]]", "", "The phases of a task, in order (docs/tasks.md). Every phase takes `kind`, `name` "
            f"(default: kind and index) and `timeout_s` (default {DEFAULT_TIMEOUT_S:g} s).", "",
            "| kind | keys and their defaults |", "|---|---|"]
    for kind, keys in KINDS.items():
        shown = ", ".join(f"`{k} = {json.dumps(v)}`" for k, v in keys.items()) or "(none)"
        out.append(f"| `{kind}` | {shown} |")
    out.append("")
    return "\n".join(out)
