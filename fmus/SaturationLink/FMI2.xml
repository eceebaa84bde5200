<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName="SaturationLink"
  guid="{2d9b7c41-5e8a-4f36-b1c2-7a0e9d3f5b18}"
  description="First-order link with saturation T x' = k u - x, |x| &lt;= D (cosim docs/plants.md)"
  generationTool="cosim"
  variableNamingConvention="structured"
  numberOfEventIndicators="1">

  <ModelExchange modelIdentifier="SaturationLink" canGetAndSetFMUstate="true" canSerializeFMUstate="true"/>

  <CoSimulation modelIdentifier="SaturationLink" canHandleVariableCommunicationStepSize="true" canGetAndSetFMUstate="true" canSerializeFMUstate="true"/>

  <UnitDefinitions>
    <Unit name="1"/>
    <Unit name="1/s"><BaseUnit s="-1"/></Unit>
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
    <ScalarVariable name="x" valueReference="2" causality="output" variability="continuous" initial="exact" description="Output, |x| &lt;= D">
      <Real unit="1" nominal="1" start="0"/>
    </ScalarVariable>
    <!-- index 4, value reference 3 -->
    <ScalarVariable name="der(x)" valueReference="3" causality="local" variability="continuous" initial="calculated">
      <Real unit="1/s" derivative="3"/>
    </ScalarVariable>
    <!-- index 5, value reference 4 -->
    <ScalarVariable name="x_limited" valueReference="4" causality="output" variability="discrete" initial="calculated" description="Saturation: +1 on +D, -1 on -D, 0 free">
      <Integer/>
    </ScalarVariable>
    <!-- index 6, value reference 5 -->
    <ScalarVariable name="z_x" valueReference="5" causality="local" variability="continuous" initial="calculated" description="Event indicator of the saturation (&gt;= 0 while its mode holds)">
      <Real/>
    </ScalarVariable>
    <!-- index 7, value reference 6 -->
    <ScalarVariable name="k" valueReference="6" causality="parameter" variability="fixed" initial="exact" description="Gain">
      <Real unit="1" start="2"/>
    </ScalarVariable>
    <!-- index 8, value reference 7 -->
    <ScalarVariable name="T" valueReference="7" causality="parameter" variability="fixed" initial="exact" description="Time constant">
      <Real unit="s" start="0.1"/>
    </ScalarVariable>
    <!-- index 9, value reference 8 -->
    <ScalarVariable name="D" valueReference="8" causality="parameter" variability="fixed" initial="exact" description="Saturation limit">
      <Real unit="1" start="1"/>
    </ScalarVariable>
    <!-- index 10, value reference 9 -->
    <ScalarVariable name="solver_step" valueReference="9" causality="parameter" variability="fixed" initial="exact" description="Co-Simulation internal solver step (RK4 with event localization)">
      <Real unit="s" start="0.001"/>
    </ScalarVariable>
  </ModelVariables>

  <ModelStructure>
    <Outputs>
      <Unknown index="3"/>
      <Unknown index="5"/>
    </Outputs>
    <Derivatives>
      <Unknown index="4"/>
    </Derivatives>
    <InitialUnknowns>
      <Unknown index="4"/>
      <Unknown index="5"/>
    </InitialUnknowns>
  </ModelStructure>

</fmiModelDescription>
