"""The paper's Table 1 (Vikramaditya & Nelson) as data, shipped with the code.

Kept in code so the installed tool needs no file outside the package; a test
checks it against ../shared/paper/table1.csv. Units are the table's (µm, px).
The paper reports settling "approximately 0.1 s" at all four objectives (Figure 5)
and a depth-from-defocus repeatability of about 8 µm (section 5.3).
"""
from __future__ import annotations

TABLE1 = {
    "20X": {"total_magnification": 20, "numerical_aperture": 0.055, "gain_q": 90, "resolution_um": 5.0,
            "depth_of_field_um": 220.8, "step_px": 50, "step_um": 218.75, "repeatability_um": 8.75},
    "100X": {"total_magnification": 100, "numerical_aperture": 0.28, "gain_q": 75, "resolution_um": 1.0,
             "depth_of_field_um": 8.6, "step_px": 50, "step_um": 43.21, "repeatability_um": 1.73},
    "200X": {"total_magnification": 200, "numerical_aperture": 0.42, "gain_q": 100, "resolution_um": 0.7,
             "depth_of_field_um": 3.3, "step_px": 50, "step_um": 21.875, "repeatability_um": 0.875},
    "500X": {"total_magnification": 500, "numerical_aperture": 0.42, "gain_q": 75, "resolution_um": 0.7,
             "depth_of_field_um": 2.2, "step_px": 50, "step_um": 8.75, "repeatability_um": 0.35},
}
PAPER_SETTLING_TIME_S = 0.1
PAPER_DFD_REPEATABILITY_UM = 8.0
