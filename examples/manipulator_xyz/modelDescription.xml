<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="ManipulatorXYZ" guid="{3505b95c-5547-58e1-b5ee-761cdafd4310}" description="ManipulatorXYZ: XYZ closed-loop piezo positioner carrying a micro-gripper (2nd order, slew limit, travel clamp, encoder, thermal drift per axis)" generationTool="microservo examples/manipulator_xyz (written by hand)" variableNamingConvention="flat" numberOfEventIndicators="0">
  <CoSimulation modelIdentifier="ManipulatorXYZ" canHandleVariableCommunicationStepSize="true" canGetAndSetFMUstate="true" canSerializeFMUstate="true" canNotUseMemoryManagementFunctions="true">
    <SourceFiles>
      <File name="piezo_model.c" />
      <File name="manipulator_model.c" />
      <File name="manipulator_access.c" />
      <File name="fmi2_cosim.c" />
    </SourceFiles>
  </CoSimulation>
  <UnitDefinitions>
    <Unit name="mm">
      <BaseUnit m="1" factor="0.001" />
      <DisplayUnit name="um" factor="1000.0" />
    </Unit>
    <Unit name="um">
      <BaseUnit m="1" factor="1e-06" />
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
    <ScalarVariable name="setpoint_z" valueReference="3" causality="input" variability="continuous" description="Z position set-point">
      <Real unit="mm" start="0.0" />
    </ScalarVariable>
    <ScalarVariable name="position_x" valueReference="11" causality="output" variability="continuous" description="X true position of the gripper (drift included)">
      <Real declaredType="Position" />
    </ScalarVariable>
    <ScalarVariable name="position_y" valueReference="12" causality="output" variability="continuous" description="Y true position of the gripper (drift included)">
      <Real declaredType="Position" />
    </ScalarVariable>
    <ScalarVariable name="position_z" valueReference="13" causality="output" variability="continuous" description="Z true position of the gripper (drift included)">
      <Real declaredType="Position" />
    </ScalarVariable>
    <ScalarVariable name="encoder_x" valueReference="14" causality="output" variability="continuous" description="X encoder reading (quantized, no drift)">
      <Real unit="mm" />
    </ScalarVariable>
    <ScalarVariable name="encoder_y" valueReference="15" causality="output" variability="continuous" description="Y encoder reading (quantized, no drift)">
      <Real unit="mm" />
    </ScalarVariable>
    <ScalarVariable name="encoder_z" valueReference="16" causality="output" variability="continuous" description="Z encoder reading (quantized, no drift)">
      <Real unit="mm" />
    </ScalarVariable>
    <ScalarVariable name="drift_x" valueReference="17" causality="output" variability="continuous" description="X thermal drift now">
      <Real unit="mm" />
    </ScalarVariable>
    <ScalarVariable name="drift_y" valueReference="18" causality="output" variability="continuous" description="Y thermal drift now">
      <Real unit="mm" />
    </ScalarVariable>
    <ScalarVariable name="drift_z" valueReference="19" causality="output" variability="continuous" description="Z thermal drift now">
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
    <ScalarVariable name="at_limit_z" valueReference="33" causality="output" variability="discrete" description="Z set-point beyond the travel or axis on a hard stop">
      <Boolean />
    </ScalarVariable>
    <ScalarVariable name="omega_n_hz_x" valueReference="101" causality="parameter" variability="fixed" description="X closed-loop natural frequency">
      <Real unit="Hz" min="0.001" max="100000.0" start="40.0" />
    </ScalarVariable>
    <ScalarVariable name="omega_n_hz_y" valueReference="102" causality="parameter" variability="fixed" description="Y closed-loop natural frequency">
      <Real unit="Hz" min="0.001" max="100000.0" start="40.0" />
    </ScalarVariable>
    <ScalarVariable name="omega_n_hz_z" valueReference="103" causality="parameter" variability="fixed" description="Z closed-loop natural frequency">
      <Real unit="Hz" min="0.001" max="100000.0" start="25.0" />
    </ScalarVariable>
    <ScalarVariable name="zeta_x" valueReference="111" causality="parameter" variability="fixed" description="X closed-loop damping ratio">
      <Real min="0.0" max="100.0" start="0.8" />
    </ScalarVariable>
    <ScalarVariable name="zeta_y" valueReference="112" causality="parameter" variability="fixed" description="Y closed-loop damping ratio">
      <Real min="0.0" max="100.0" start="0.8" />
    </ScalarVariable>
    <ScalarVariable name="zeta_z" valueReference="113" causality="parameter" variability="fixed" description="Z closed-loop damping ratio">
      <Real min="0.0" max="100.0" start="0.9" />
    </ScalarVariable>
    <ScalarVariable name="slew_mm_s_x" valueReference="121" causality="parameter" variability="tunable" description="X set-point slew-rate limit">
      <Real unit="mm/s" start="5.0" />
    </ScalarVariable>
    <ScalarVariable name="slew_mm_s_y" valueReference="122" causality="parameter" variability="tunable" description="Y set-point slew-rate limit">
      <Real unit="mm/s" start="5.0" />
    </ScalarVariable>
    <ScalarVariable name="slew_mm_s_z" valueReference="123" causality="parameter" variability="tunable" description="Z set-point slew-rate limit">
      <Real unit="mm/s" start="2.0" />
    </ScalarVariable>
    <ScalarVariable name="travel_mm_x" valueReference="131" causality="parameter" variability="fixed" description="X travel limit, +-travel_mm (set-point and hard stop)">
      <Real unit="mm" start="0.15" />
    </ScalarVariable>
    <ScalarVariable name="travel_mm_y" valueReference="132" causality="parameter" variability="fixed" description="Y travel limit, +-travel_mm (set-point and hard stop)">
      <Real unit="mm" start="0.15" />
    </ScalarVariable>
    <ScalarVariable name="travel_mm_z" valueReference="133" causality="parameter" variability="fixed" description="Z travel limit, +-travel_mm (set-point and hard stop)">
      <Real unit="mm" start="0.1" />
    </ScalarVariable>
    <ScalarVariable name="encoder_resolution_nm_x" valueReference="141" causality="parameter" variability="fixed" description="X encoder count size (0: unquantized)">
      <Real unit="nm" start="2.0" />
    </ScalarVariable>
    <ScalarVariable name="encoder_resolution_nm_y" valueReference="142" causality="parameter" variability="fixed" description="Y encoder count size (0: unquantized)">
      <Real unit="nm" start="2.0" />
    </ScalarVariable>
    <ScalarVariable name="encoder_resolution_nm_z" valueReference="143" causality="parameter" variability="fixed" description="Z encoder count size (0: unquantized)">
      <Real unit="nm" start="2.0" />
    </ScalarVariable>
    <ScalarVariable name="drift_um_x" valueReference="151" causality="parameter" variability="fixed" description="X thermal drift's final value d (drift = d (1 - exp(-t/tau)), in the position, not the encoder)">
      <Real unit="um" start="1.5" />
    </ScalarVariable>
    <ScalarVariable name="drift_um_y" valueReference="152" causality="parameter" variability="fixed" description="Y thermal drift's final value d (drift = d (1 - exp(-t/tau)), in the position, not the encoder)">
      <Real unit="um" start="-1.0" />
    </ScalarVariable>
    <ScalarVariable name="drift_um_z" valueReference="153" causality="parameter" variability="fixed" description="Z thermal drift's final value d (drift = d (1 - exp(-t/tau)), in the position, not the encoder)">
      <Real unit="um" start="0.4" />
    </ScalarVariable>
    <ScalarVariable name="drift_tau_s_x" valueReference="161" causality="parameter" variability="fixed" description="X thermal drift's time constant tau">
      <Real unit="s" start="10.0" />
    </ScalarVariable>
    <ScalarVariable name="drift_tau_s_y" valueReference="162" causality="parameter" variability="fixed" description="Y thermal drift's time constant tau">
      <Real unit="s" start="10.0" />
    </ScalarVariable>
    <ScalarVariable name="drift_tau_s_z" valueReference="163" causality="parameter" variability="fixed" description="Z thermal drift's time constant tau">
      <Real unit="s" start="10.0" />
    </ScalarVariable>
  </ModelVariables>
  <ModelStructure>
    <Outputs>
      <Unknown index="4" dependencies="" />
      <Unknown index="5" dependencies="" />
      <Unknown index="6" dependencies="" />
      <Unknown index="7" dependencies="" />
      <Unknown index="8" dependencies="" />
      <Unknown index="9" dependencies="" />
      <Unknown index="10" dependencies="" />
      <Unknown index="11" dependencies="" />
      <Unknown index="12" dependencies="" />
      <Unknown index="13" dependencies="" />
      <Unknown index="14" dependencies="" />
      <Unknown index="15" dependencies="" />
      <Unknown index="16" dependencies="" />
    </Outputs>
    <InitialUnknowns>
      <Unknown index="4" />
      <Unknown index="5" />
      <Unknown index="6" />
      <Unknown index="7" />
      <Unknown index="8" />
      <Unknown index="9" />
      <Unknown index="10" />
      <Unknown index="11" />
      <Unknown index="12" />
      <Unknown index="13" />
      <Unknown index="14" />
      <Unknown index="15" />
      <Unknown index="16" />
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
