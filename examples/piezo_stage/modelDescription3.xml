<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="3.0" modelName="PiezoXY" instantiationToken="{91d2ee34-f6ab-5e9b-a194-970374f553f0}" description="PiezoXY closed-loop 2-axis piezo stage (2nd order, slew limit, travel clamp, encoder)" generationTool="microservo examples/piezo_stage (written by hand)" variableNamingConvention="flat">
  <CoSimulation modelIdentifier="PiezoXY" canHandleVariableCommunicationStepSize="true" canGetAndSetFMUState="true" canSerializeFMUState="true" hasEventMode="false" providesIntermediateUpdate="false" />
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
    <Float64Type name="Position" quantity="Length" unit="mm" displayUnit="um" />
  </TypeDefinitions>
  <LogCategories>
    <Category name="logStatusError" description="errors: bad arguments, calls in the wrong state" />
    <Category name="logEvents" description="initialization" />
  </LogCategories>
  <DefaultExperiment startTime="0.0" stopTime="0.1" stepSize="0.001" />
  <ModelVariables>
    <Float64 name="time" valueReference="0" causality="independent" variability="continuous" description="simulation time" unit="s" />
    <Float64 name="setpoint_x" valueReference="1" causality="input" variability="continuous" description="X position set-point" unit="mm" start="0.0" />
    <Float64 name="setpoint_y" valueReference="2" causality="input" variability="continuous" description="Y position set-point" unit="mm" start="0.0" />
    <Float64 name="position_x" valueReference="11" causality="output" variability="continuous" description="X position" declaredType="Position" />
    <Float64 name="position_y" valueReference="12" causality="output" variability="continuous" description="Y position" declaredType="Position" />
    <Float64 name="encoder_x" valueReference="13" causality="output" variability="continuous" description="X encoder reading (quantized)" unit="mm" />
    <Float64 name="encoder_y" valueReference="14" causality="output" variability="continuous" description="Y encoder reading (quantized)" unit="mm" />
    <Int32 name="ticks" valueReference="21" causality="output" variability="discrete" description="internal 10 kHz steps since initialization (mod 2^31)" />
    <Boolean name="at_limit_x" valueReference="31" causality="output" variability="discrete" description="X set-point beyond the travel or axis on a hard stop" />
    <Boolean name="at_limit_y" valueReference="32" causality="output" variability="discrete" description="Y set-point beyond the travel or axis on a hard stop" />
    <Float64 name="omega_n_hz" valueReference="101" causality="parameter" variability="fixed" description="closed-loop natural frequency" unit="Hz" min="0.001" max="100000.0" start="60.0" />
    <Float64 name="zeta" valueReference="102" causality="parameter" variability="fixed" description="closed-loop damping ratio" min="0.0" max="100.0" start="0.7" />
    <Float64 name="slew_mm_s" valueReference="103" causality="parameter" variability="tunable" description="set-point slew-rate limit" unit="mm/s" start="20.0" />
    <Float64 name="travel_mm" valueReference="104" causality="parameter" variability="fixed" description="travel limit, +-travel_mm (set-point and hard stop)" unit="mm" start="0.1" />
    <Float64 name="encoder_resolution_nm" valueReference="105" causality="parameter" variability="fixed" description="encoder count size (0: unquantized)" unit="nm" start="1.0" />
    <Float64 name="omega_n_rad_s" valueReference="111" causality="calculatedParameter" variability="fixed" description="2 pi omega_n_hz" initial="calculated" unit="rad/s" />
  </ModelVariables>
  <ModelStructure>
    <Output valueReference="11" dependencies="" />
    <Output valueReference="12" dependencies="" />
    <Output valueReference="13" dependencies="" />
    <Output valueReference="14" dependencies="" />
    <Output valueReference="21" dependencies="" />
    <Output valueReference="31" dependencies="" />
    <Output valueReference="32" dependencies="" />
    <InitialUnknown valueReference="11" />
    <InitialUnknown valueReference="12" />
    <InitialUnknown valueReference="13" />
    <InitialUnknown valueReference="14" />
    <InitialUnknown valueReference="21" />
    <InitialUnknown valueReference="31" />
    <InitialUnknown valueReference="32" />
    <InitialUnknown valueReference="111" />
  </ModelStructure>
</fmiModelDescription>
