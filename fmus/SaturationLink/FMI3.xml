<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="3.0"
  modelName="SaturationLink"
  instantiationToken="{2d9b7c41-5e8a-4f36-b1c2-7a0e9d3f5b18}"
  description="First-order link with saturation T x' = k u - x, |x| &lt;= D (cosim docs/plants.md)"
  generationTool="cosim"
  variableNamingConvention="structured">

  <ModelExchange modelIdentifier="SaturationLink" canGetAndSetFMUState="true" canSerializeFMUState="true"/>

  <CoSimulation modelIdentifier="SaturationLink" canHandleVariableCommunicationStepSize="true" canGetAndSetFMUState="true" canSerializeFMUState="true"/>

  <UnitDefinitions>
    <Unit name="1"/>
    <Unit name="1/s"><BaseUnit s="-1"/></Unit>
    <Unit name="s"><BaseUnit s="1"/></Unit>
  </UnitDefinitions>

  <DefaultExperiment startTime="0" stopTime="1" stepSize="0.01"/>

  <ModelVariables>
    <Float64 name="time" valueReference="0" causality="independent" variability="continuous" unit="s" description="Simulation time"/>
    <Float64 name="u" valueReference="1" causality="input" unit="1" start="0" min="-100" max="100" description="Input"/>
    <Float64 name="x" valueReference="2" causality="output" initial="exact" unit="1" nominal="1" start="0" description="Output, |x| &lt;= D"/>
    <Float64 name="der(x)" valueReference="3" causality="local" unit="1/s" derivative="2"/>
    <Int32 name="x_limited" valueReference="4" causality="output" variability="discrete" description="Saturation: +1 on +D, -1 on -D, 0 free"/>
    <Float64 name="z_x" valueReference="5" causality="local" description="Event indicator of the saturation (&gt;= 0 while its mode holds)"/>
    <Float64 name="k" valueReference="6" causality="parameter" variability="fixed" unit="1" start="2" description="Gain"/>
    <Float64 name="T" valueReference="7" causality="parameter" variability="fixed" unit="s" start="0.1" description="Time constant"/>
    <Float64 name="D" valueReference="8" causality="parameter" variability="fixed" unit="1" start="1" description="Saturation limit"/>
    <Float64 name="solver_step" valueReference="9" causality="parameter" variability="fixed" unit="s" start="0.001" description="Co-Simulation internal solver step (RK4 with event localization)"/>
  </ModelVariables>

  <ModelStructure>
    <Output valueReference="2"/>
    <Output valueReference="4"/>
    <ContinuousStateDerivative valueReference="3"/>
    <InitialUnknown valueReference="3"/>
    <InitialUnknown valueReference="4"/>
    <EventIndicator valueReference="5"/>
  </ModelStructure>

</fmiModelDescription>
