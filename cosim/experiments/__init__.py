"""The paper's experiments reproduced: Table 1 / Figure 5 (the servo step) and Figure 6 (depth from focus)."""
