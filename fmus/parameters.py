"""The StageServo FMU's parameters as its model description declares them (no build needed)."""
from __future__ import annotations

import xml.etree.ElementTree as ET
from functools import lru_cache
from importlib import resources


@lru_cache(maxsize=1)
def _parameters() -> dict[str, tuple[str, float, float, float]]:
    """name -> (type, start, min, max) of every parameter of the model description."""
    root = ET.fromstring((resources.files("microservo.fmus") / "src" / "modelDescription.xml").read_bytes())
    out = {}
    for var in root.iter("ScalarVariable"):
        if var.get("causality") != "parameter":
            continue
        for kind in ("Real", "Integer"):
            el = var.find(kind)
            if el is not None and el.get("start") is not None:
                out[var.get("name")] = (kind, float(el.get("start")), float(el.get("min", "-inf")),
                                        float(el.get("max", "inf")))
    return out


@lru_cache(maxsize=1)
def _defaults() -> dict[str, float]:
    return {k: v[1] for k, v in _parameters().items()}


def parameter_defaults() -> dict[str, float]:
    """Start value of every Real/Integer ``causality="parameter"`` variable of
    ``fmus/src/modelDescription.xml``, by name (SI units; encoders in counts per mm / rev)."""
    return dict(_defaults())


def parameter_problems(params: dict, key: str = "stage.params") -> list[str]:
    """Every value of ``params`` that is not a number within its parameter's min..max (an Integer one
    a whole number), one sentence each naming ``key.<name>``; names that are not parameters are the
    caller's to report."""
    out = []
    for name, value in params.items():
        info = _parameters().get(name)
        if info is None:
            continue
        kind, _, lo, hi = info
        try:
            v = float(value)
        except (TypeError, ValueError, OverflowError):
            v = float("nan")
        if isinstance(value, bool) or not (lo <= v <= hi) or (kind == "Integer" and not v.is_integer()):
            what = "a whole number" if kind == "Integer" else "a number"
            out.append(f"{key}.{name} = {value!r}: must be {what} between {lo:g} and {hi:g} (the physical range "
                       "of the built-in stage's parameter; `microservo fmu info` lists them)")
    return out
