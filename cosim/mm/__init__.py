"""Micro-Manager: the co-simulated microscope as pymmcore-plus devices, and the controllers on any Micro-Manager core.

Needs the optional extra ``pip install 'microservo[mm]'`` (:mod:`microservo.cosim.mm.extra`
says what is missing); :mod:`~microservo.cosim.mm.scope`, :mod:`~microservo.cosim.mm.affine`
and :mod:`~microservo.cosim.mm.safety` import without it.

* :mod:`~microservo.cosim.mm.scope`: the simulated microscope the devices drive (stage FMU, camera, clock);
* :mod:`~microservo.cosim.mm.devices` and :mod:`~microservo.cosim.mm.core`: its Micro-Manager devices,
  ``make_core(scenario)`` and ``sim_core(scenario)``;
* :mod:`~microservo.cosim.mm.frames`, :mod:`~microservo.cosim.mm.servo`,
  :mod:`~microservo.cosim.mm.calibration`, :mod:`~microservo.cosim.mm.autofocus`,
  :mod:`~microservo.cosim.mm.focal_stack`: the controllers on any ``CMMCorePlus``, moving
  only through :mod:`~microservo.cosim.mm.safety`;
* :mod:`~microservo.cosim.mm.experiments`: ``servo-mm``, ``calibrate --mm`` and ``dfd --mm`` on a simulated core.
"""
