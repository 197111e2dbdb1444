"""The parts of a run, built from a validated scenario: optics, scene, camera, tracker, stage, control law.

Units change here: the scenario's µm, px and mm/s become the SI the parts take.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from microservo.controllers.calibration import calibrated_jacobian
from microservo.controllers.jacobian import stage_jacobian
from microservo.controllers.law import ControlledActiveVision, image_space_weight
from microservo.cosim.microscope import scene as scenes
from microservo.cosim.microscope.camera import Camera
from microservo.cosim.microscope.optics import Optics, objective
from microservo.cosim.output.calibration_file import load_calibration
from microservo.cosim.scenario import CUSTOM_OBJECTIVE, MANIPULATOR_AXES, Scenario
from microservo.cosim.vision.tracker import SSDTracker
from microservo.errors import InputError
from microservo.fmus.build import fmu_file
from microservo.fmus.interface import Stage
from microservo.fmus.mapped import MappedStage
from microservo.fmus.mapping import resolve_mapping
from microservo.fmus.stage import StageFMU

#: Full-well capacity of the camera when ``camera.shot_noise`` is on, electrons.
FULL_WELL_E = 20000.0


def stage_params(scenario: Scenario) -> dict:
    """FMU parameters implied by the scenario: the thermal settings, then ``[stage] params`` (SI)."""
    params: dict = {}
    if scenario.thermal.dT_K:
        params["dT_amp"] = scenario.thermal.dT_K
        params["tau_thermal"] = scenario.thermal.tau_s
    params.update(scenario.stage.params)
    return params


def build_optics(scenario: Scenario) -> Optics:
    """The microscope of ``[optics]`` seen through the camera of ``[camera]``.

    A catalog objective (Table 1) keeps its magnification and NA; ``optics.objective =
    "custom"`` is built from ``magnification`` or, by eq. 4, from the four lens lengths
    (the scenario's checks guarantee one or the other, and the NA). Both take the
    wavelength, the camera's pixel pitch and size, and its mount (``camera.rotation_deg``,
    ``camera.flip``). With every default this is ``objective(name)`` itself.
    """
    o = scenario.optics
    common = _camera_fields(scenario)
    if o.objective != CUSTOM_OBJECTIVE:
        return dataclasses.replace(objective(o.objective), **common)
    if o.magnification > 0:
        return Optics.from_magnification(CUSTOM_OBJECTIVE, o.magnification, o.numerical_aperture, **common)
    return Optics.from_train(CUSTOM_OBJECTIVE, o.tube_length_mm * 1e-3, o.eyepiece_image_distance_mm * 1e-3,
                             o.objective_focal_mm * 1e-3, o.eyepiece_focal_mm * 1e-3, o.numerical_aperture,
                             **common)


def _camera_fields(scenario: Scenario) -> dict:
    o, c = scenario.optics, scenario.camera
    return {"wavelength_m": o.wavelength_um * 1e-6,
            "pixel_pitch_m": (c.pixel_pitch_um * 1e-6, c.pixel_pitch_um * 1e-6),
            "image_size": (c.width_px, c.height_px),
            "camera_rotation_rad": math.radians(c.rotation_deg), "camera_flip": c.flip}


def catalog_optics(scenario: Scenario, name: str) -> Optics:
    """The catalog objective ``name`` (Table 1) seen through the scenario's camera and its mount: the rig of
    ``scenario`` with that objective fitted instead of its own."""
    return dataclasses.replace(objective(name), **_camera_fields(scenario))


def build_scene(scenario: Scenario) -> scenes.Scene:
    """The scenario's scene (``[scene]``): a procedural one, or the user's texture and height map."""
    s = scenario.scene
    if s.name != "image":
        return getattr(scenes, s.name)()
    base = Path(scenario.base_dir)
    image = base / s.image
    if not image.is_file():
        raise InputError(f"scene.image = {s.image!r}: no such file ({image})")
    if s.height_map and not (base / s.height_map).is_file():
        raise InputError(f"scene.height_map = {s.height_map!r}: no such file ({base / s.height_map})")
    if s.height_map and not s.height_scale_um > 0:
        raise InputError(f"scene.height_scale_um = {s.height_scale_um!r}: with a height map it must be > 0 µm")
    hm = str(base / s.height_map) if s.height_map else None
    return scenes.from_image(str(image), s.pixel_size_um * 1e-6, height_map_path=hm,
                             height_scale_m=s.height_scale_um * 1e-6 if hm else 1.0)


def build_camera(scenario: Scenario, optics: Optics, scene: scenes.Scene, noise_bank=None) -> Camera:
    """The camera of ``[camera]`` (noise, bit depth, exposure), its noise seeded by ``run.seed``.
    Its size, pitch and mount are those of ``optics`` (:func:`build_optics`); ``noise_bank``: its
    bank made beforehand (:class:`~microservo.cosim.microscope.camera.Camera`)."""
    c = scenario.camera
    return Camera(optics, scene, seed=scenario.run.seed, read_noise_grey=c.read_noise_grey,
                  full_well_e=FULL_WELL_E if c.shot_noise else None, bit_depth=c.bit_depth,
                  exposure_s=c.exposure_s, psf=c.psf, noise_bank=noise_bank)


def build_tracker(scenario: Scenario, bit_depth: int | None = None) -> SSDTracker:
    """The SSD tracker of ``[features]``, its grey-level thresholds for ``bit_depth`` (default
    ``camera.bit_depth``): its ``match``, and its ``warp`` ("auto": rigid when ``controller.dofs`` servos theta)."""
    f = scenario.features
    warp = f.warp
    if warp == "auto":
        warp = "rigid" if "theta" in scenario.controller.dofs else "translation"
    bits = scenario.camera.bit_depth if bit_depth is None else int(bit_depth)
    return SSDTracker(template_size=f.template_px, search_radius_px=f.search_radius_px,
                      full_scale_grey=2 ** bits - 1, match=f.match, warp=warp)


def build_stage(scenario: Scenario) -> Stage:
    """The scenario's stage: the built-in StageServo with :func:`stage_params` when ``stage.fmu`` is
    empty, else your own FMU (relative to the scenario file) mapped as ``[stage]`` says, its
    ``params`` applied, or with ``stage.ssp`` your SSP system of FMUs
    (:class:`microservo.fmus.ssp.system.SystemStage`). What the mapping found worth saying once is the stage's ``notes``
    (empty for the built-in stage); nothing is printed here.
    """
    st = scenario.stage
    if st.ssp:
        from microservo.fmus.ssp.read import resolve_system
        from microservo.fmus.ssp.system import SystemStage

        driven = list(scenario.controller.dofs) + (["z"] if scenario.focus.enabled else [])
        return SystemStage(resolve_system(Path(scenario.base_dir) / st.ssp, st.command, st.inputs, st.outputs,
                                          st.encoder_outputs, driven, key="stage", value=st.ssp))
    if not st.fmu:
        stage = StageFMU(stage_params(scenario))
        stage.notes = ()
        return stage
    driven = list(scenario.controller.dofs) + (["z"] if scenario.focus.enabled else [])
    mapping = resolve_mapping(fmu_file(Path(scenario.base_dir) / st.fmu), st.command, st.inputs, st.outputs,
                              st.encoder_outputs, st.params, driven, key="stage")
    return MappedStage(mapping)


def build_manipulator(scenario: Scenario) -> MappedStage:
    """The part's positioner of ``[manipulator]``: its FMU (a .fmu, or a source folder built through the cache;
    relative to the scenario file) mapped onto x, y and z, all three driven, its ``params`` applied.

    The result is a :class:`~microservo.fmus.interface.Stage`: ``step_samples(h, n, x_target=[x, y, z, 0],
    mode=MODE_POSITION)`` in metres, and ``state().x_true`` (true position, drift included) beside ``x_enc``
    (its encoders). What the mapping found worth saying once is its ``notes``.

    Raises
    ------
    InputError
        The scenario has no manipulator (``manipulator.fmu`` empty).
    ScenarioError
        A problem of the mapping, naming its key (``manipulator.inputs.z``, ...).
    """
    m = scenario.manipulator
    if not m.fmu:
        raise InputError("manipulator.fmu = '': the scenario has no manipulator; allowed: the path of its .fmu or "
                         "FMU source folder, e.g. \"manipulator_xyz\" from a scenario in examples/ (docs/manipulator.md)")
    mapping = resolve_mapping(fmu_file(Path(scenario.base_dir) / m.fmu), m.command, m.inputs, m.outputs,
                              m.encoder_outputs, m.params, MANIPULATOR_AXES, key="manipulator")
    return MappedStage(mapping, instance_name="manipulator")


def velocity_limits(scenario: Scenario) -> np.ndarray:
    """Per controlled dof, the servo command's limit: ``controller.v_max_mm_s`` in m/s, none for THETA."""
    v = scenario.controller.v_max_mm_s * 1e-3
    return np.array([v if d != "theta" else np.inf for d in scenario.controller.dofs])


def build_law(scenario: Scenario, J0: np.ndarray) -> ControlledActiveVision:
    """The eq. 17 law of the scenario.

    ``controller.l`` is in image units: ``L = l J0^T J0``
    (:func:`microservo.controllers.law.image_space_weight`), J0 the stage Jacobian at frame 0.
    """
    n_rows = J0.shape[0]
    q = np.asarray(scenario.q_value, dtype=float)
    if q.ndim == 1:
        q = np.diag(q)
    if q.ndim == 2 and q.shape != (n_rows, n_rows):
        raise InputError(f"controller.q: a {q.shape[0]}x{q.shape[1]} matrix was given but {n_rows // 2} features "
                         f"need {n_rows}x{n_rows}")
    L = image_space_weight(J0, scenario.controller.l)
    T = 1.0 / scenario.run.frame_rate_hz
    return ControlledActiveVision(Q=q, L=L, T=T, v_max=velocity_limits(scenario))


#: ``controller.map_flip`` as a 2x2 mirror of a feature's image motion (columns, rows).
MAP_FLIPS = {"none": np.eye(2), "horizontal": np.diag([-1.0, 1.0]), "vertical": np.diag([1.0, -1.0])}


def map_error_matrix(scale=(1.0, 1.0), rotation_rad: float = 0.0, flip: str = "none", matrix=None) -> np.ndarray:
    """The 2x2 error ``E`` of the controller's map: ``E = F R(rotation) diag(scale)``, or ``matrix`` itself.

    ``scale`` is (columns, rows) or one number for both (a pixel-size error).

    ``F`` the mirror of ``flip`` (:data:`MAP_FLIPS`), ``R`` the counter-clockwise rotation in the
    image (column, row) plane. The controller believes a stage motion moves a feature ``E`` times
    what its map (model or calibrated) says: ``J_ctrl = (I_M kron E) J_map``.
    """
    if matrix is not None and len(matrix):
        return np.asarray(matrix, dtype=float).reshape(2, 2)
    c, s = math.cos(rotation_rad), math.sin(rotation_rad)
    return MAP_FLIPS[flip] @ np.array([[c, -s], [s, c]]) @ np.diag(np.broadcast_to(np.asarray(scale, dtype=float), (2,)))


def scenario_map_error(scenario: Scenario) -> np.ndarray:
    """``controller.map_*`` of a scenario as :func:`map_error_matrix`."""
    c = scenario.controller
    return map_error_matrix(c.map_scale, math.radians(c.map_rotation_deg), c.map_flip, c.map_error)


def apply_map_error(J: np.ndarray, E: np.ndarray) -> np.ndarray:
    """``(I_M kron E) J``: each feature's two rows of a (2M, n) Jacobian through the 2x2 error ``E``."""
    J = np.asarray(J, dtype=float)
    return np.kron(np.eye(J.shape[0] // 2), E) @ J


class ControllerJacobian:
    """The image Jacobian the controller uses (``controller.jacobian``), which is not the true one.

    ``"model"``: eqs. 5-14 from the optics without the camera's mounting (what the datasheet
    gives; a rotated or flipped camera makes it wrong). ``"calibrated"``: the map that
    ``microservo calibrate`` fitted (``controller.calibration``), for the translation dofs.
    ``"online"``: this object gives the starting map (the calibrated one where a calibration is
    given, else the model's); the master then estimates it (:mod:`microservo.controllers.online_map`).
    Either is then taken through the map error of ``controller.map_*``
    (:func:`scenario_map_error`, :func:`apply_map_error`; the identity by default).
    """

    def __init__(self, scenario: Scenario, optics: Optics):
        c = scenario.controller
        self.dofs = tuple(c.dofs)
        self.error = scenario_map_error(scenario)
        self._exact = bool(np.array_equal(self.error, np.eye(2)))
        self.model_optics = optics.without_mount()
        self.calibration = None
        self.online = c.jacobian == "online"
        if c.jacobian == "calibrated" or (self.online and c.calibration):
            self.calibration = load_calibration(Path(scenario.base_dir) / c.calibration)
            calibrated_jacobian(self.calibration[1], self.calibration[0], 1, self.dofs)  # the dofs are covered

    @property
    def constant(self) -> bool:
        """True when J does not depend on where the features are (no rotation dof, or a calibrated map) nor on
        what the run has seen (an online map changes)."""
        return not self.online and (self.calibration is not None or "theta" not in self.dofs)

    def __call__(self, points_px, pose) -> np.ndarray:
        """(2M, n) px/m (px/rad) at the features ``points_px`` (M, 2) for the stage pose (encoders)."""
        if self.calibration is not None:
            J = calibrated_jacobian(self.calibration[1], self.calibration[0], len(points_px), self.dofs)
        else:
            J = stage_jacobian(points_px, self.model_optics, pose, dofs=self.dofs)
        return J if self._exact else apply_map_error(J, self.error)


def mount_sentence(optics) -> str:
    """The sentence a run and the preflight give for a mounted camera servoed with the model map."""
    how = []
    if optics.camera_rotation_rad:
        how.append(f"rotated {math.degrees(optics.camera_rotation_rad):g} deg (camera.rotation_deg)")
    if optics.camera_flip != "none":
        how.append(f"flipped {optics.camera_flip} (camera.flip)")
    return (f"the camera is {' and '.join(how)} against the stage axes, and controller.jacobian = 'model' does not "
            "know it: run `microservo calibrate` and servo with controller.jacobian = 'calibrated'")
