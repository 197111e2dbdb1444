<?xml version="1.0" encoding="UTF-8"?>
<fmiBuildDescription fmiVersion="3.0">
  <BuildConfiguration modelIdentifier="ManipulatorXYZ">
    <SourceFileSet language="C99">
      <SourceFile name="piezo_model.c" />
      <SourceFile name="manipulator_model.c" />
      <SourceFile name="manipulator_access.c" />
      <SourceFile name="fmi3_cosim.c" />
    </SourceFileSet>
  </BuildConfiguration>
</fmiBuildDescription>
