"""Your own stage FMU mapped onto the stage axes: what the scenario's [stage] table asks of the FMU, checked."""
from __future__ import annotations

from pathlib import Path

from fmpy import read_model_description


def mapping_problems(path: Path, command: str, inputs: dict, outputs: dict, encoder_outputs: dict, params: dict,
                     driven_axes, key: str = "stage") -> list[str]:
    """Every problem of mapping the FMU at ``path`` as the scenario asks, one sentence each naming the key."""
    try:
        md = read_model_description(str(path))
    except Exception as exc:  # not a zip, no model description, unparsable XML
        return [f"{key}.fmu = {str(path)!r}: not a readable FMU ({exc})"]
    names = {v.name: v for v in md.modelVariables}
    out = []
    for table, causality in (("inputs", "input"), ("outputs", "output"), ("encoder_outputs", "output")):
        for axis, var in {"inputs": inputs, "outputs": outputs, "encoder_outputs": encoder_outputs}[table].items():
            v = names.get(var)
            if v is None or v.causality != causality:
                cands = sorted(n for n, w in names.items() if w.causality == causality)
                out.append(f"{key}.{table}.{axis} = {var!r}: not an {causality} of the FMU; its {causality}s: "
                           f"{', '.join(cands) or '(none)'}")
    for axis in driven_axes:
        if axis not in inputs:
            out.append(f"{key}.inputs.{axis}: the servo drives axis {axis!r} but the FMU has no input mapped to it")
        if axis not in outputs:
            out.append(f"{key}.outputs.{axis}: the servo drives axis {axis!r} but no FMU output reports its position")
    for name in params:
        v = names.get(name)
        if v is None or v.causality != "parameter":
            out.append(f"{key}.params.{name}: not a parameter of the FMU")
    return out
