<?xml version="1.0" encoding="UTF-8"?>
<fmiBuildDescription fmiVersion="3.0">
  <BuildConfiguration modelIdentifier="PiezoXY">
    <SourceFileSet language="C99">
      <SourceFile name="piezo_model.c" />
      <SourceFile name="piezo_access.c" />
      <SourceFile name="fmi3_cosim.c" />
    </SourceFileSet>
  </BuildConfiguration>
</fmiBuildDescription>
