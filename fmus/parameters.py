"""The StageServo FMU's parameters as its model description declares them (no build needed)."""
from __future__ import annotations

import xml.etree.ElementTree as ET
from functools import lru_cache
from importlib import resources


@lru_cache(maxsize=1)
def _defaults() -> dict[str, float]:
    root = ET.fromstring((resources.files("microservo.fmus") / "src" / "modelDescription.xml").read_bytes())
    out = {}
    for var in root.iter("ScalarVariable"):
        if var.get("causality") != "parameter":
            continue
        for kind in ("Real", "Integer"):
            el = var.find(kind)
            if el is not None and el.get("start") is not None:
                out[var.get("name")] = float(el.get("start"))
    return out


def parameter_defaults() -> dict[str, float]:
    """Start value of every Real/Integer ``causality="parameter"`` variable of
    ``fmus/src/modelDescription.xml``, by name (SI units; encoders in counts per mm / rev)."""
    return dict(_defaults())
