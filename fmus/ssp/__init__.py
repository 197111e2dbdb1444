"""SSP 1.0 (System Structure and Parameterization): the stage as a system of FMUs, written and read.

:mod:`~microservo.fmus.ssp.schema` holds the standard's XML schema (vendored in ``schema/``) and
validates a document against it; :mod:`~microservo.fmus.ssp.export` writes an archive;
:mod:`~microservo.fmus.ssp.read` reads and checks one; :mod:`~microservo.fmus.ssp.system` steps
its components as one stage.
"""
