"""Session fixtures: the example PiezoXY stage FMU (examples/piezo_stage) built into temporary folders."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

PIEZO_SOURCES = Path(__file__).resolve().parents[1] / "examples" / "piezo_stage"
#: The DefaultExperiment stepSize of the PiezoXY model descriptions, s.
PIEZO_FIXED_STEP_S = 0.001


@pytest.fixture(scope="session")
def piezo_sources() -> Path:
    """The example FMU source folder, examples/piezo_stage (read only)."""
    return PIEZO_SOURCES


@pytest.fixture(scope="session")
def piezo_fmu(tmp_path_factory) -> Path:
    """PiezoXY, FMI 2.0 Co-Simulation, any communication step."""
    from microservo.fmus.build import build_from_sources

    return build_from_sources(PIEZO_SOURCES, tmp_path_factory.mktemp("piezo2") / "PiezoXY.fmu")


@pytest.fixture(scope="session")
def piezo_fmu3(tmp_path_factory) -> Path:
    """PiezoXY, FMI 3.0 Co-Simulation, from the same sources."""
    from microservo.fmus.build import build_from_sources

    return build_from_sources(PIEZO_SOURCES, tmp_path_factory.mktemp("piezo3") / "PiezoXY3.fmu", fmi_version=3)


@pytest.fixture(scope="session")
def piezo_fixed_fmu(tmp_path_factory) -> Path:
    """PiezoXY, FMI 2.0, built as a fixed-step FMU: canHandleVariableCommunicationStepSize="false" and a
    binary that rejects any step but its DefaultExperiment stepSize (1 ms)."""
    from microservo.fmus.build import build_from_sources

    src = tmp_path_factory.mktemp("piezo_fixed_src") / "piezo_stage"
    shutil.copytree(PIEZO_SOURCES, src)
    for name, old, new in (("modelDescription.xml", 'canHandleVariableCommunicationStepSize="true"',
                            'canHandleVariableCommunicationStepSize="false"'),
                           ("piezo_config.h", "#define PZ_FIXED_COMM_STEP 0.0",
                            f"#define PZ_FIXED_COMM_STEP {PIEZO_FIXED_STEP_S!r}")):
        text = (src / name).read_text()
        assert text.count(old) == 1, (name, old)
        (src / name).write_text(text.replace(old, new))
    return build_from_sources(src, tmp_path_factory.mktemp("piezo_fixed") / "PiezoXYFixed.fmu")
