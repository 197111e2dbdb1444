"""Compiled kernels: the compile-and-cache step, the one choice of backend per process, and one typed wrapper per kernel.

Each hot algorithm of microservo has one implementation in its own module (the SSD search in
:mod:`microservo.cosim.vision.ssd`, Lucas-Kanade in :mod:`~microservo.cosim.vision.lk`, the tracker's frame
step in :mod:`~microservo.cosim.vision.tracker`, the camera's window render and noise draws in
:mod:`microservo.cosim.microscope`, the fft focus grid in :mod:`~microservo.cosim.vision.focus`, the FMU's
per-frame sampling in :mod:`microservo.fmus.stage`). Where a C kernel pays, that module calls the kernel's
wrapper here when the compiled backend is in use, and otherwise runs its portable numpy/OpenCV body; the
choice is made once per process by :mod:`microservo.native.backend` (``MICROSERVO_NATIVE=auto|off``), and the
two are held equal by the tests, not at run time. Nothing here imports the rest of microservo but its errors.
"""
from microservo.native.backend import ENV, KERNELS, MODES, backend_of, mode, prepare, report

__all__ = ["ENV", "KERNELS", "MODES", "backend_of", "mode", "prepare", "report"]
