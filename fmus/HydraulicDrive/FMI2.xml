<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName="HydraulicDrive"
  guid="{6f1c2a8e-3b7d-4c52-9a0e-1d5f4b2c7e31}"
  description="Variable-displacement pump, hydraulic motor and load with cradle limiter and relief valve (cosim docs/plants.md)"
  generationTool="cosim"
  variableNamingConvention="structured"
  numberOfEventIndicators="2">

  <ModelExchange modelIdentifier="HydraulicDrive" canGetAndSetFMUstate="true" canSerializeFMUstate="true"/>

  <CoSimulation modelIdentifier="HydraulicDrive" canHandleVariableCommunicationStepSize="true" canGetAndSetFMUstate="true" canSerializeFMUstate="true"/>

  <UnitDefinitions>
    <Unit name="MPa"><BaseUnit kg="1" m="-1" s="-2" factor="1000000"/></Unit>
    <Unit name="MPa/s"><BaseUnit kg="1" m="-1" s="-3" factor="1000000"/></Unit>
    <Unit name="N.m.s/rad"><BaseUnit kg="1" m="2" s="-1" rad="-1"/></Unit>
    <Unit name="Pa"><BaseUnit kg="1" m="-1" s="-2"/></Unit>
    <Unit name="V"><BaseUnit kg="1" m="2" s="-3" A="-1"/></Unit>
    <Unit name="kg.m2"><BaseUnit kg="1" m="2"/></Unit>
    <Unit name="m3"><BaseUnit m="3"/></Unit>
    <Unit name="m3/(s.Pa)"><BaseUnit kg="-1" m="4" s="1"/></Unit>
    <Unit name="m3/(s.rad)"><BaseUnit m="3" s="-1" rad="-1"/></Unit>
    <Unit name="m3/rad"><BaseUnit m="3" rad="-1"/></Unit>
    <Unit name="rad"><BaseUnit rad="1"/></Unit>
    <Unit name="rad/V"><BaseUnit kg="-1" m="-2" s="3" A="1" rad="1"/></Unit>
    <Unit name="rad/s"><BaseUnit s="-1" rad="1"/></Unit>
    <Unit name="rad/s2"><BaseUnit s="-2" rad="1"/></Unit>
    <Unit name="s"><BaseUnit s="1"/></Unit>
  </UnitDefinitions>

  <DefaultExperiment startTime="0" stopTime="3" stepSize="0.01"/>

  <ModelVariables>
    <!-- index 1, value reference 0 -->
    <ScalarVariable name="time" valueReference="0" causality="independent" variability="continuous" description="Simulation time">
      <Real unit="s"/>
    </ScalarVariable>
    <!-- index 2, value reference 1 -->
    <ScalarVariable name="u" valueReference="1" causality="input" variability="continuous" description="Pump control voltage (actuator range +-10 V)">
      <Real unit="V" start="0" min="-10" max="10"/>
    </ScalarVariable>
    <!-- index 3, value reference 2 -->
    <ScalarVariable name="gamma" valueReference="2" causality="output" variability="continuous" initial="exact" description="Pump cradle angle, |gamma| &lt;= D1">
      <Real unit="rad" nominal="0.3" start="0"/>
    </ScalarVariable>
    <!-- index 4, value reference 3 -->
    <ScalarVariable name="p" valueReference="3" causality="output" variability="continuous" initial="exact" description="Pressure drop across the motor, |p| &lt;= D2">
      <Real unit="MPa" nominal="20" start="0"/>
    </ScalarVariable>
    <!-- index 5, value reference 4 -->
    <ScalarVariable name="omega" valueReference="4" causality="output" variability="continuous" initial="exact" description="Shaft speed">
      <Real unit="rad/s" nominal="100" start="0"/>
    </ScalarVariable>
    <!-- index 6, value reference 5 -->
    <ScalarVariable name="phi" valueReference="5" causality="output" variability="continuous" initial="exact" description="Shaft angle (the controlled output)">
      <Real unit="rad" nominal="10" start="0"/>
    </ScalarVariable>
    <!-- index 7, value reference 6 -->
    <ScalarVariable name="der(gamma)" valueReference="6" causality="local" variability="continuous" initial="calculated">
      <Real unit="rad/s" derivative="3"/>
    </ScalarVariable>
    <!-- index 8, value reference 7 -->
    <ScalarVariable name="der(p)" valueReference="7" causality="local" variability="continuous" initial="calculated">
      <Real unit="MPa/s" derivative="4"/>
    </ScalarVariable>
    <!-- index 9, value reference 8 -->
    <ScalarVariable name="der(omega)" valueReference="8" causality="local" variability="continuous" initial="calculated">
      <Real unit="rad/s2" derivative="5"/>
    </ScalarVariable>
    <!-- index 10, value reference 9 -->
    <ScalarVariable name="der(phi)" valueReference="9" causality="local" variability="continuous" initial="calculated">
      <Real unit="rad/s" derivative="6"/>
    </ScalarVariable>
    <!-- index 11, value reference 10 -->
    <ScalarVariable name="gamma_limited" valueReference="10" causality="output" variability="discrete" initial="calculated" description="Cradle limiter: +1 on +D1, -1 on -D1, 0 free">
      <Integer/>
    </ScalarVariable>
    <!-- index 12, value reference 11 -->
    <ScalarVariable name="p_limited" valueReference="11" causality="output" variability="discrete" initial="calculated" description="Relief valve: +1 on +D2, -1 on -D2, 0 closed">
      <Integer/>
    </ScalarVariable>
    <!-- index 13, value reference 12 -->
    <ScalarVariable name="z_gamma" valueReference="12" causality="local" variability="continuous" initial="calculated" description="Event indicator of the cradle limiter (&gt;= 0 while its mode holds)">
      <Real/>
    </ScalarVariable>
    <!-- index 14, value reference 13 -->
    <ScalarVariable name="z_p" valueReference="13" causality="local" variability="continuous" initial="calculated" description="Event indicator of the relief valve (&gt;= 0 while its mode holds)">
      <Real/>
    </ScalarVariable>
    <!-- index 15, value reference 14 -->
    <ScalarVariable name="E" valueReference="14" causality="parameter" variability="fixed" initial="exact" description="Oil bulk modulus">
      <Real unit="Pa" start="1400000000"/>
    </ScalarVariable>
    <!-- index 16, value reference 15 -->
    <ScalarVariable name="V" valueReference="15" causality="parameter" variability="fixed" initial="exact" description="Volume of the high-pressure line">
      <Real unit="m3" start="0.0008"/>
    </ScalarVariable>
    <!-- index 17, value reference 16 -->
    <ScalarVariable name="G" valueReference="16" causality="parameter" variability="fixed" initial="exact" description="Pump flow per rad of cradle angle">
      <Real unit="m3/(s.rad)" start="0.003333"/>
    </ScalarVariable>
    <!-- index 18, value reference 17 -->
    <ScalarVariable name="q" valueReference="17" causality="parameter" variability="fixed" initial="exact" description="Motor displacement">
      <Real unit="m3/rad" start="6.366e-06"/>
    </ScalarVariable>
    <!-- index 19, value reference 18 -->
    <ScalarVariable name="L" valueReference="18" causality="parameter" variability="fixed" initial="exact" description="Total leakage coefficient">
      <Real unit="m3/(s.Pa)" start="2e-12"/>
    </ScalarVariable>
    <!-- index 20, value reference 19 -->
    <ScalarVariable name="J" valueReference="19" causality="parameter" variability="fixed" initial="exact" description="Load inertia referred to the motor shaft">
      <Real unit="kg.m2" start="1"/>
    </ScalarVariable>
    <!-- index 21, value reference 20 -->
    <ScalarVariable name="b" valueReference="20" causality="parameter" variability="fixed" initial="exact" description="Viscous friction">
      <Real unit="N.m.s/rad" start="0.1"/>
    </ScalarVariable>
    <!-- index 22, value reference 21 -->
    <ScalarVariable name="D1" valueReference="21" causality="parameter" variability="fixed" initial="exact" description="Cradle angle limit">
      <Real unit="rad" start="0.3"/>
    </ScalarVariable>
    <!-- index 23, value reference 22 -->
    <ScalarVariable name="D2" valueReference="22" causality="parameter" variability="fixed" initial="exact" description="Relief valve setting">
      <Real unit="MPa" start="20"/>
    </ScalarVariable>
    <!-- index 24, value reference 23 -->
    <ScalarVariable name="T_g" valueReference="23" causality="parameter" variability="fixed" initial="exact" description="Pump displacement-control time constant">
      <Real unit="s" start="0.05"/>
    </ScalarVariable>
    <!-- index 25, value reference 24 -->
    <ScalarVariable name="k" valueReference="24" causality="parameter" variability="fixed" initial="exact" description="Cradle angle per volt">
      <Real unit="rad/V" start="0.06"/>
    </ScalarVariable>
    <!-- index 26, value reference 25 -->
    <ScalarVariable name="solver_step" valueReference="25" causality="parameter" variability="fixed" initial="exact" description="Co-Simulation internal solver step (RK4 with event localization)">
      <Real unit="s" start="0.001"/>
    </ScalarVariable>
  </ModelVariables>

  <ModelStructure>
    <Outputs>
      <Unknown index="3"/>
      <Unknown index="4"/>
      <Unknown index="5"/>
      <Unknown index="6"/>
      <Unknown index="11"/>
      <Unknown index="12"/>
    </Outputs>
    <Derivatives>
      <Unknown index="7"/>
      <Unknown index="8"/>
      <Unknown index="9"/>
      <Unknown index="10"/>
    </Derivatives>
    <InitialUnknowns>
      <Unknown index="7"/>
      <Unknown index="8"/>
      <Unknown index="9"/>
      <Unknown index="10"/>
      <Unknown index="11"/>
      <Unknown index="12"/>
    </InitialUnknowns>
  </ModelStructure>

</fmiModelDescription>
