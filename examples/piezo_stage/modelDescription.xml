<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="PiezoXY" guid="{91d2ee34-f6ab-5e9b-a194-970374f553f0}" description="PiezoXY closed-loop 2-axis piezo stage (2nd order, slew limit, travel clamp, encoder)" generationTool="microservo examples/piezo_stage (written by hand)" variableNamingConvention="flat" numberOfEventIndicators="0">
  <CoSimulation modelIdentifier="PiezoXY" canHandleVariableCommunicationStepSize="true" canGetAndSetFMUstate="true" canSerializeFMUstate="true" canNotUseMemoryManagementFunctions="true">
    <SourceFiles>
      <File name="piezo_model.c" />
      <File name="piezo_access.c" />
      <File name="fmi2_cosim.c" />
    </SourceFiles>
  </CoSimulation>
  <UnitDefinitions>
    <Unit name="mm">
      <BaseUnit m="1" factor="0.001" />
      <DisplayUnit name="um" factor="1000.0" />
    </Unit>
    <Unit name="mm/s">
      <BaseUnit m="1" s="-1" factor="0.001" />
    </Unit>
    <Unit name="nm">
      <BaseUnit m="1" factor="1e-09" />
    </Unit>
    <Unit name="Hz">
      <BaseUnit s="-1" />
    </Unit>
    <Unit name="rad/s">
      <BaseUnit rad="1" s="-1" />
    </Unit>
    <Unit name="s">
      <BaseUnit s="1" />
    </Unit>
  </UnitDefinitions>
  <TypeDefinitions>
    <SimpleType name="Position">
      <Real quantity="Length" unit="mm" displayUnit="um" />
    </SimpleType>
  </TypeDefinitions>
  <LogCategories>
    <Category name="logStatusError" description="errors: bad arguments, calls in the wrong state" />
    <Category name="logEvents" description="initialization" />
  </LogCategories>
  <DefaultExperiment startTime="0.0" stopTime="0.1" stepSize="0.001" />
  <ModelVariables>
    <ScalarVariable name="setpoint_x" valueReference="1" causality="input" variability="continuous" description="X position set-point">
      <Real unit="mm" start="0.0" />
    </ScalarVariable>
    <ScalarVariable name="setpoint_y" valueReference="2" causality="input" variability="continuous" description="Y position set-point">
      <Real unit="mm" start="0.0" />
    </ScalarVariable>
    <ScalarVariable name="position_x" valueReference="11" causality="output" variability="continuous" description="X position">
      <Real declaredType="Position" />
    </ScalarVariable>
    <ScalarVariable name="position_y" valueReference="12" causality="output" variability="continuous" description="Y position">
      <Real declaredType="Position" />
    </ScalarVariable>
    <ScalarVariable name="encoder_x" valueReference="13" causality="output" variability="continuous" description="X encoder reading (quantized)">
      <Real unit="mm" />
    </ScalarVariable>
    <ScalarVariable name="encoder_y" valueReference="14" causality="output" variability="continuous" description="Y encoder reading (quantized)">
      <Real unit="mm" />
    </ScalarVariable>
    <ScalarVariable name="ticks" valueReference="21" causality="output" variability="discrete" description="internal 10 kHz steps since initialization (mod 2^31)">
      <Integer />
    </ScalarVariable>
    <ScalarVariable name="at_limit_x" valueReference="31" causality="output" variability="discrete" description="X set-point beyond the travel or axis on a hard stop">
      <Boolean />
    </ScalarVariable>
    <ScalarVariable name="at_limit_y" valueReference="32" causality="output" variability="discrete" description="Y set-point beyond the travel or axis on a hard stop">
      <Boolean />
    </ScalarVariable>
    <ScalarVariable name="omega_n_hz" valueReference="101" causality="parameter" variability="fixed" description="closed-loop natural frequency">
      <Real unit="Hz" min="0.001" max="100000.0" start="60.0" />
    </ScalarVariable>
    <ScalarVariable name="zeta" valueReference="102" causality="parameter" variability="fixed" description="closed-loop damping ratio">
      <Real min="0.0" max="100.0" start="0.7" />
    </ScalarVariable>
    <ScalarVariable name="slew_mm_s" valueReference="103" causality="parameter" variability="tunable" description="set-point slew-rate limit">
      <Real unit="mm/s" start="20.0" />
    </ScalarVariable>
    <ScalarVariable name="travel_mm" valueReference="104" causality="parameter" variability="fixed" description="travel limit, +-travel_mm (set-point and hard stop)">
      <Real unit="mm" start="0.1" />
    </ScalarVariable>
    <ScalarVariable name="encoder_resolution_nm" valueReference="105" causality="parameter" variability="fixed" description="encoder count size (0: unquantized)">
      <Real unit="nm" start="1.0" />
    </ScalarVariable>
    <ScalarVariable name="omega_n_rad_s" valueReference="111" causality="calculatedParameter" variability="fixed" description="2 pi omega_n_hz" initial="calculated">
      <Real unit="rad/s" />
    </ScalarVariable>
  </ModelVariables>
  <ModelStructure>
    <Outputs>
      <Unknown index="3" dependencies="" />
      <Unknown index="4" dependencies="" />
      <Unknown index="5" dependencies="" />
      <Unknown index="6" dependencies="" />
      <Unknown index="7" dependencies="" />
      <Unknown index="8" dependencies="" />
      <Unknown index="9" dependencies="" />
    </Outputs>
    <InitialUnknowns>
      <Unknown index="3" />
      <Unknown index="4" />
      <Unknown index="5" />
      <Unknown index="6" />
      <Unknown index="7" />
      <Unknown index="8" />
      <Unknown index="9" />
      <Unknown index="15" />
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
