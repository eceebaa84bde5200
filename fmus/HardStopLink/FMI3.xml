<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="3.0"
  modelName="HardStopLink"
  instantiationToken="{9c4e1f70-2a6b-4d83-8e5f-3b7a1c0d6e92}"
  description="Second-order link with a hard stop |x1| &lt;= D and inelastic impact (cosim docs/plants.md)"
  generationTool="cosim"
  variableNamingConvention="structured">

  <ModelExchange modelIdentifier="HardStopLink" canGetAndSetFMUState="true" canSerializeFMUState="true"/>

  <CoSimulation modelIdentifier="HardStopLink" canHandleVariableCommunicationStepSize="true" canGetAndSetFMUState="true" canSerializeFMUState="true"/>

  <UnitDefinitions>
    <Unit name="1"/>
    <Unit name="1/s"><BaseUnit s="-1"/></Unit>
    <Unit name="1/s2"><BaseUnit s="-2"/></Unit>
    <Unit name="s"><BaseUnit s="1"/></Unit>
  </UnitDefinitions>

  <DefaultExperiment startTime="0" stopTime="1" stepSize="0.01"/>

  <ModelVariables>
    <Float64 name="time" valueReference="0" causality="independent" variability="continuous" unit="s" description="Simulation time"/>
    <Float64 name="u" valueReference="1" causality="input" unit="1" start="0" min="-100" max="100" description="Input"/>
    <Float64 name="x1" valueReference="2" causality="output" initial="exact" unit="1" nominal="0.5" start="0" description="Position (output), |x1| &lt;= D"/>
    <Float64 name="x2" valueReference="3" causality="output" initial="exact" unit="1/s" nominal="10" start="0" description="Velocity, reset to 0 at impact"/>
    <Float64 name="der(x1)" valueReference="4" causality="local" unit="1/s" derivative="2"/>
    <Float64 name="der(x2)" valueReference="5" causality="local" unit="1/s2" derivative="3"/>
    <Int32 name="at_stop" valueReference="6" causality="output" variability="discrete" description="Hard stop: +1 at +D, -1 at -D, 0 free"/>
    <Float64 name="z_stop" valueReference="7" causality="local" description="Event indicator of the stop (&gt;= 0 while its mode holds)"/>
    <Float64 name="k" valueReference="8" causality="parameter" variability="fixed" unit="1" start="1" description="Gain"/>
    <Float64 name="T" valueReference="9" causality="parameter" variability="fixed" unit="s" start="0.05" description="Time constant"/>
    <Float64 name="xi" valueReference="10" causality="parameter" variability="fixed" unit="1" start="0.3" description="Damping ratio"/>
    <Float64 name="D" valueReference="11" causality="parameter" variability="fixed" unit="1" start="0.5" description="Stop position"/>
    <Float64 name="solver_step" valueReference="12" causality="parameter" variability="fixed" unit="s" start="0.001" description="Co-Simulation internal solver step (RK4 with event localization)"/>
  </ModelVariables>

  <ModelStructure>
    <Output valueReference="2"/>
    <Output valueReference="3"/>
    <Output valueReference="6"/>
    <ContinuousStateDerivative valueReference="4"/>
    <ContinuousStateDerivative valueReference="5"/>
    <InitialUnknown valueReference="4"/>
    <InitialUnknown valueReference="5"/>
    <InitialUnknown valueReference="6"/>
    <EventIndicator valueReference="7"/>
  </ModelStructure>

</fmiModelDescription>
