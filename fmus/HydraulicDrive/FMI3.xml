<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="3.0"
  modelName="HydraulicDrive"
  instantiationToken="{6f1c2a8e-3b7d-4c52-9a0e-1d5f4b2c7e31}"
  description="Variable-displacement pump, hydraulic motor and load with cradle limiter and relief valve (cosim docs/plants.md)"
  generationTool="cosim"
  variableNamingConvention="structured">

  <ModelExchange modelIdentifier="HydraulicDrive" canGetAndSetFMUState="true" canSerializeFMUState="true"/>

  <CoSimulation modelIdentifier="HydraulicDrive" canHandleVariableCommunicationStepSize="true" canGetAndSetFMUState="true" canSerializeFMUState="true"/>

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
    <Float64 name="time" valueReference="0" causality="independent" variability="continuous" unit="s" description="Simulation time"/>
    <Float64 name="u" valueReference="1" causality="input" unit="V" start="0" min="-10" max="10" description="Pump control voltage (actuator range +-10 V)"/>
    <Float64 name="gamma" valueReference="2" causality="output" initial="exact" unit="rad" nominal="0.3" start="0" description="Pump cradle angle, |gamma| &lt;= D1"/>
    <Float64 name="p" valueReference="3" causality="output" initial="exact" unit="MPa" nominal="20" start="0" description="Pressure drop across the motor, |p| &lt;= D2"/>
    <Float64 name="omega" valueReference="4" causality="output" initial="exact" unit="rad/s" nominal="100" start="0" description="Shaft speed"/>
    <Float64 name="phi" valueReference="5" causality="output" initial="exact" unit="rad" nominal="10" start="0" description="Shaft angle (the controlled output)"/>
    <Float64 name="der(gamma)" valueReference="6" causality="local" unit="rad/s" derivative="2"/>
    <Float64 name="der(p)" valueReference="7" causality="local" unit="MPa/s" derivative="3"/>
    <Float64 name="der(omega)" valueReference="8" causality="local" unit="rad/s2" derivative="4"/>
    <Float64 name="der(phi)" valueReference="9" causality="local" unit="rad/s" derivative="5"/>
    <Int32 name="gamma_limited" valueReference="10" causality="output" variability="discrete" description="Cradle limiter: +1 on +D1, -1 on -D1, 0 free"/>
    <Int32 name="p_limited" valueReference="11" causality="output" variability="discrete" description="Relief valve: +1 on +D2, -1 on -D2, 0 closed"/>
    <Float64 name="z_gamma" valueReference="12" causality="local" description="Event indicator of the cradle limiter (&gt;= 0 while its mode holds)"/>
    <Float64 name="z_p" valueReference="13" causality="local" description="Event indicator of the relief valve (&gt;= 0 while its mode holds)"/>
    <Float64 name="E" valueReference="14" causality="parameter" variability="fixed" unit="Pa" start="1400000000" description="Oil bulk modulus"/>
    <Float64 name="V" valueReference="15" causality="parameter" variability="fixed" unit="m3" start="0.0008" description="Volume of the high-pressure line"/>
    <Float64 name="G" valueReference="16" causality="parameter" variability="fixed" unit="m3/(s.rad)" start="0.003333" description="Pump flow per rad of cradle angle"/>
    <Float64 name="q" valueReference="17" causality="parameter" variability="fixed" unit="m3/rad" start="6.366e-06" description="Motor displacement"/>
    <Float64 name="L" valueReference="18" causality="parameter" variability="fixed" unit="m3/(s.Pa)" start="2e-12" description="Total leakage coefficient"/>
    <Float64 name="J" valueReference="19" causality="parameter" variability="fixed" unit="kg.m2" start="1" description="Load inertia referred to the motor shaft"/>
    <Float64 name="b" valueReference="20" causality="parameter" variability="fixed" unit="N.m.s/rad" start="0.1" description="Viscous friction"/>
    <Float64 name="D1" valueReference="21" causality="parameter" variability="fixed" unit="rad" start="0.3" description="Cradle angle limit"/>
    <Float64 name="D2" valueReference="22" causality="parameter" variability="fixed" unit="MPa" start="20" description="Relief valve setting"/>
    <Float64 name="T_g" valueReference="23" causality="parameter" variability="fixed" unit="s" start="0.05" description="Pump displacement-control time constant"/>
    <Float64 name="k" valueReference="24" causality="parameter" variability="fixed" unit="rad/V" start="0.06" description="Cradle angle per volt"/>
    <Float64 name="solver_step" valueReference="25" causality="parameter" variability="fixed" unit="s" start="0.001" description="Co-Simulation internal solver step (RK4 with event localization)"/>
  </ModelVariables>

  <ModelStructure>
    <Output valueReference="2"/>
    <Output valueReference="3"/>
    <Output valueReference="4"/>
    <Output valueReference="5"/>
    <Output valueReference="10"/>
    <Output valueReference="11"/>
    <ContinuousStateDerivative valueReference="6"/>
    <ContinuousStateDerivative valueReference="7"/>
    <ContinuousStateDerivative valueReference="8"/>
    <ContinuousStateDerivative valueReference="9"/>
    <InitialUnknown valueReference="6"/>
    <InitialUnknown valueReference="7"/>
    <InitialUnknown valueReference="8"/>
    <InitialUnknown valueReference="9"/>
    <InitialUnknown valueReference="10"/>
    <InitialUnknown valueReference="11"/>
    <EventIndicator valueReference="12"/>
    <EventIndicator valueReference="13"/>
  </ModelStructure>

</fmiModelDescription>
