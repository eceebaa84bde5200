<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName="HardStopLink"
  guid="{9c4e1f70-2a6b-4d83-8e5f-3b7a1c0d6e92}"
  description="Second-order link with a hard stop |x1| &lt;= D and inelastic impact (cosim docs/plants.md)"
  generationTool="cosim"
  variableNamingConvention="structured"
  numberOfEventIndicators="1">

  <ModelExchange modelIdentifier="HardStopLink" canGetAndSetFMUstate="true" canSerializeFMUstate="true"/>

  <CoSimulation modelIdentifier="HardStopLink" canHandleVariableCommunicationStepSize="true" canGetAndSetFMUstate="true" canSerializeFMUstate="true"/>

  <UnitDefinitions>
    <Unit name="1"/>
    <Unit name="1/s"><BaseUnit s="-1"/></Unit>
    <Unit name="1/s2"><BaseUnit s="-2"/></Unit>
    <Unit name="s"><BaseUnit s="1"/></Unit>
  </UnitDefinitions>

  <DefaultExperiment startTime="0" stopTime="1" stepSize="0.01"/>

  <ModelVariables>
    <!-- index 1, value reference 0 -->
    <ScalarVariable name="time" valueReference="0" causality="independent" variability="continuous" description="Simulation time">
      <Real unit="s"/>
    </ScalarVariable>
    <!-- index 2, value reference 1 -->
    <ScalarVariable name="u" valueReference="1" causality="input" variability="continuous" description="Input">
      <Real unit="1" start="0" min="-100" max="100"/>
    </ScalarVariable>
    <!-- index 3, value reference 2 -->
    <ScalarVariable name="x1" valueReference="2" causality="output" variability="continuous" initial="exact" description="Position (output), |x1| &lt;= D">
      <Real unit="1" nominal="0.5" start="0"/>
    </ScalarVariable>
    <!-- index 4, value reference 3 -->
    <ScalarVariable name="x2" valueReference="3" causality="output" variability="continuous" initial="exact" description="Velocity, reset to 0 at impact">
      <Real unit="1/s" nominal="10" start="0"/>
    </ScalarVariable>
    <!-- index 5, value reference 4 -->
    <ScalarVariable name="der(x1)" valueReference="4" causality="local" variability="continuous" initial="calculated">
      <Real unit="1/s" derivative="3"/>
    </ScalarVariable>
    <!-- index 6, value reference 5 -->
    <ScalarVariable name="der(x2)" valueReference="5" causality="local" variability="continuous" initial="calculated">
      <Real unit="1/s2" derivative="4"/>
    </ScalarVariable>
    <!-- index 7, value reference 6 -->
    <ScalarVariable name="at_stop" valueReference="6" causality="output" variability="discrete" initial="calculated" description="Hard stop: +1 at +D, -1 at -D, 0 free">
      <Integer/>
    </ScalarVariable>
    <!-- index 8, value reference 7 -->
    <ScalarVariable name="z_stop" valueReference="7" causality="local" variability="continuous" initial="calculated" description="Event indicator of the stop (&gt;= 0 while its mode holds)">
      <Real/>
    </ScalarVariable>
    <!-- index 9, value reference 8 -->
    <ScalarVariable name="k" valueReference="8" causality="parameter" variability="fixed" initial="exact" description="Gain">
      <Real unit="1" start="1"/>
    </ScalarVariable>
    <!-- index 10, value reference 9 -->
    <ScalarVariable name="T" valueReference="9" causality="parameter" variability="fixed" initial="exact" description="Time constant">
      <Real unit="s" start="0.05"/>
    </ScalarVariable>
    <!-- index 11, value reference 10 -->
    <ScalarVariable name="xi" valueReference="10" causality="parameter" variability="fixed" initial="exact" description="Damping ratio">
      <Real unit="1" start="0.3"/>
    </ScalarVariable>
    <!-- index 12, value reference 11 -->
    <ScalarVariable name="D" valueReference="11" causality="parameter" variability="fixed" initial="exact" description="Stop position">
      <Real unit="1" start="0.5"/>
    </ScalarVariable>
    <!-- index 13, value reference 12 -->
    <ScalarVariable name="solver_step" valueReference="12" causality="parameter" variability="fixed" initial="exact" description="Co-Simulation internal solver step (RK4 with event localization)">
      <Real unit="s" start="0.001"/>
    </ScalarVariable>
  </ModelVariables>

  <ModelStructure>
    <Outputs>
      <Unknown index="3"/>
      <Unknown index="4"/>
      <Unknown index="7"/>
    </Outputs>
    <Derivatives>
      <Unknown index="5"/>
      <Unknown index="6"/>
    </Derivatives>
    <InitialUnknowns>
      <Unknown index="5"/>
      <Unknown index="6"/>
      <Unknown index="7"/>
    </InitialUnknowns>
  </ModelStructure>

</fmiModelDescription>
