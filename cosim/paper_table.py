"""The paper's Table 1 (Vikramaditya & Nelson) and its other reported numbers: the one copy in the code.

Units are the table's (µm, px); ``gain_q`` is the diagonal of Q in 1/px². A test checks
the table against ``../shared/paper/table1.csv``. The optics catalog, the scenario's
default Q and the analysis all read it from here.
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
#: The paper's objectives, in Table 1's order.
OBJECTIVES: tuple[str, ...] = tuple(TABLE1)
#: Table 1's experimentally tuned diagonal of Q per objective, 1/px².
TABLE1_Q: dict[str, float] = {name: float(row["gain_q"]) for name, row in TABLE1.items()}
#: Settling time of the 50 px step, "approximately 0.1 s" at all four objectives (Figure 5).
PAPER_SETTLING_TIME_S = 0.1
#: Focal-stack step of Figure 6 at 100X, µm (the depth of field Δ).
PAPER_DFD_STEP_UM = 8.6
#: Repeatability of depth from defocus, "about 8 µm" (section 5.3).
PAPER_DFD_REPEATABILITY_UM = 8.0
