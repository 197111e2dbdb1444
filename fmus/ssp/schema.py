"""The SSP 1.0 XML schema (the Modelica Association's XSD files, vendored in ``schema/`` with their
BSD 2-Clause notice) and validation of an SSD or SSV document against it with ``xmlschema``.
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from microservo.errors import SetupError

SCHEMA_DIR = Path(__file__).resolve().parent / "schema"
#: The namespaces of SSP 1.0.
NS = {"ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
      "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
      "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
      "ssm": "http://ssp-standard.org/SSP1/SystemStructureParameterMapping"}
_FILES = {"ssd": "SystemStructureDescription.xsd", "ssv": "SystemStructureParameterValues.xsd"}


@lru_cache(maxsize=None)
def _schema(kind: str):
    try:
        import xmlschema
    except ImportError:
        raise SetupError("validating against the SSP schema needs xmlschema: pip install 'microservo[ssp]'") from None
    return xmlschema.XMLSchema10(str(SCHEMA_DIR / _FILES[kind]))


def problems(document: bytes | str, kind: str = "ssd", limit: int = 10) -> list[str]:
    """Every reason (up to ``limit``) why ``document`` (the XML text) is not a valid SSP 1.0 ``kind``
    document (``"ssd"``: SystemStructureDescription, ``"ssv"``: ParameterSet); [] when it is."""
    schema = _schema(kind)
    text = document.decode("utf-8") if isinstance(document, bytes) else document
    out = []
    for err in schema.iter_errors(text):
        out.append(f"{err.path or '/'}: {err.reason}")
        if len(out) >= limit:
            break
    return out
