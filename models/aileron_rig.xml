<!--
  rigsim: aileron actuator test rig with two EMAs in active/active mode.

  Conventions (SI units throughout):
  - x axis: EMA stroke axis (rods extend towards +x); y axis: aileron hinge axis; z: up.
  - surface_hinge: aileron deflection delta [rad], positive about +y (a rod extension
    pushes the horn pin towards +x and deflects the surface positively).
  - emaN_housing_slide: housing displacement x_h [m] in its structure attachment.
  - emaN_motor: motor rotor angle phi [rad] relative to the housing.
  - emaN_rod_slide: rod position x_rod [m] relative to the housing (what the LVDT measures).

  Compliant elements are tendons, so that each one can be a clearance joint: a two-value
  springlength is a dead-band spring (no force inside the band, stiffness x overshoot outside).
  - emaN_structure_spring (fixed, length = x_h): beam spring k_h to the wing structure (Eq. 16).
  - emaN_gearbox (fixed, length = r*phi - x_rod): lumped gear + ball screw stiffness k_GB, d_GB
    (Eq. 4), r = lead / (2*pi*i) in m per motor rad.
  - emaN_surface_link (spatial, rod end site to horn pin site): beam spring k_s to the surface.
    Its rest length is the link length; its direction changes with deflection, which gives the
    hinge kinematics' varying effective lever arm.

  The physical numbers written here are those of the default parameter set
  (rigsim/data/default_rig.toml); rigsim.model.build_model writes the resolved parameters
  into this template through mujoco.MjSpec, and a test checks that the two agree, so the file
  also loads on its own (python -m mujoco.viewer \-\-mjcf models/aileron_rig.xml).

  Load actuators: the rig's two hydraulic servo actuators act on load levers through a
  slider-crank (cylinder axis along +x, connecting rod to the lever pin). Their effective
  moment arm changes with deflection; the load control divides the demanded hinge moment by
  data.actuator_moment, as the real rig's load control does.

  Gravity is off: the rig's surface is mass-balanced about its hinge, and any weight moment is
  part of the applied hinge moment T_h. Contacts are off: parts touch only through joints and
  tendons (contacts would cost 5x the step time and model nothing here). Auto-reset is off: MuJoCo
  would silently reset a state whose acceleration is not finite and carry on from rest; rigsim instead
  lets the bad value through to its own divergence check, which names the state and the step.
-->
<mujoco model="aileron_rig">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="1e-4" gravity="0 0 0" integrator="implicitfast" noslip_iterations="10">
    <flag contact="disable" autoreset="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0"/>
    <site size="0.008"/>
  </default>

  <worldbody>
    <light name="key_light" pos="0.3 -1.5 1.5" dir="-0.2 1 -1"/>
    <geom name="ground_plate" type="box" pos="-0.3 0 -0.45" size="0.9 0.6 0.01" rgba="0.35 0.35 0.38 1"/>

    <!-- Aileron shaft with the rig's heavy disk: inertia J_s about the hinge axis (y). -->
    <body name="surface" pos="0 0 0">
      <joint name="surface_hinge" type="hinge" axis="0 1 0" damping="5"/>
      <inertial pos="0 0 0" mass="40" diaginertia="4 8 4"/>
      <geom name="surface_shaft" type="cylinder" fromto="0 -0.45 0 0 0.45 0" size="0.03" rgba="0.7 0.7 0.75 1"/>
      <geom name="surface_disk" type="cylinder" fromto="0 -0.02 0 0 0.02 0" size="0.4" rgba="0.55 0.6 0.7 0.6"/>
      <geom name="ema1_horn" type="capsule" fromto="0 -0.3 0 0 -0.3 0.12" size="0.012" rgba="0.9 0.6 0.1 1"/>
      <geom name="ema2_horn" type="capsule" fromto="0 0.3 0 0 0.3 0.12" size="0.012" rgba="0.9 0.6 0.1 1"/>
      <site name="ema1_horn_pin" pos="0 -0.3 0.12"/>
      <site name="ema2_horn_pin" pos="0 0.3 0.12"/>
      <geom name="load1_lever" type="capsule" fromto="0 -0.1 0 0 -0.1 -0.25" size="0.012" rgba="0.3 0.5 0.9 1"/>
      <geom name="load2_lever" type="capsule" fromto="0 0.1 0 0 0.1 -0.25" size="0.012" rgba="0.3 0.5 0.9 1"/>
      <site name="load1_crank_pin" pos="0 -0.1 -0.25"/>
      <site name="load2_crank_pin" pos="0 0.1 -0.25"/>
    </body>

    <!-- EMA 1 (inboard). The rod end sits link_length_m behind the horn pin at zero stroke. -->
    <body name="ema1_housing" pos="-0.45 -0.3 0.12">
      <joint name="ema1_housing_slide" type="slide" axis="1 0 0"/>
      <inertial pos="0 0 0" mass="11" diaginertia="0.1 0.1 0.1"/>
      <geom name="ema1_housing_body" type="cylinder" fromto="-0.2 0 0 0.1 0 0" size="0.045" rgba="0.2 0.45 0.3 1"/>
      <body name="ema1_rotor" pos="-0.12 0 0">
        <joint name="ema1_motor" type="hinge" axis="1 0 0" damping="1e-4" frictionloss="0.05"/>
        <inertial pos="0 0 0" mass="1" diaginertia="3e-4 1.5e-4 1.5e-4"/>
        <geom name="ema1_rotor_marker" type="box" pos="0 0 0.03" size="0.01 0.005 0.01" rgba="1 1 1 1"/>
      </body>
      <body name="ema1_rod" pos="0.35 0 0">
        <joint name="ema1_rod_slide" type="slide" axis="1 0 0" range="-0.052 0.052" solreflimit="0.002 1"/>
        <inertial pos="0 0 0" mass="4" diaginertia="0.01 0.01 0.01"/>
        <geom name="ema1_rod_body" type="cylinder" fromto="-0.3 0 0 0 0 0" size="0.015" rgba="0.8 0.8 0.85 1"/>
        <site name="ema1_rod_end" pos="0 0 0"/>
      </body>
    </body>

    <!-- EMA 2 (outboard). -->
    <body name="ema2_housing" pos="-0.45 0.3 0.12">
      <joint name="ema2_housing_slide" type="slide" axis="1 0 0"/>
      <inertial pos="0 0 0" mass="11" diaginertia="0.1 0.1 0.1"/>
      <geom name="ema2_housing_body" type="cylinder" fromto="-0.2 0 0 0.1 0 0" size="0.045" rgba="0.25 0.3 0.55 1"/>
      <body name="ema2_rotor" pos="-0.12 0 0">
        <joint name="ema2_motor" type="hinge" axis="1 0 0" damping="1e-4" frictionloss="0.05"/>
        <inertial pos="0 0 0" mass="1" diaginertia="3e-4 1.5e-4 1.5e-4"/>
        <geom name="ema2_rotor_marker" type="box" pos="0 0 0.03" size="0.01 0.005 0.01" rgba="1 1 1 1"/>
      </body>
      <body name="ema2_rod" pos="0.35 0 0">
        <joint name="ema2_rod_slide" type="slide" axis="1 0 0" range="-0.052 0.052" solreflimit="0.002 1"/>
        <inertial pos="0 0 0" mass="4" diaginertia="0.01 0.01 0.01"/>
        <geom name="ema2_rod_body" type="cylinder" fromto="-0.3 0 0 0 0 0" size="0.015" rgba="0.8 0.8 0.85 1"/>
        <site name="ema2_rod_end" pos="0 0 0"/>
      </body>
    </body>

    <!-- Hydraulic load actuator cylinder bases; the site z axis is the cylinder axis (+x). -->
    <site name="load1_cylinder_base" pos="-0.6 -0.1 -0.25" zaxis="1 0 0"/>
    <site name="load2_cylinder_base" pos="-0.6 0.1 -0.25" zaxis="1 0 0"/>
  </worldbody>

  <tendon>
    <fixed name="ema1_structure_spring" stiffness="1e8" damping="2000" springlength="0 0">
      <joint joint="ema1_housing_slide" coef="1"/>
    </fixed>
    <fixed name="ema2_structure_spring" stiffness="1e8" damping="2000" springlength="0 0">
      <joint joint="ema2_housing_slide" coef="1"/>
    </fixed>
    <fixed name="ema1_gearbox" stiffness="2e8" damping="3000" springlength="0 0">
      <joint joint="ema1_motor" coef="1.98943678865e-4"/>
      <joint joint="ema1_rod_slide" coef="-1"/>
    </fixed>
    <fixed name="ema2_gearbox" stiffness="2e8" damping="3000" springlength="0 0">
      <joint joint="ema2_motor" coef="1.98943678865e-4"/>
      <joint joint="ema2_rod_slide" coef="-1"/>
    </fixed>
    <spatial name="ema1_surface_link" stiffness="1e8" damping="2000" springlength="0.1 0.1" rgba="0.9 0.2 0.2 1" width="0.006">
      <site site="ema1_rod_end"/>
      <site site="ema1_horn_pin"/>
    </spatial>
    <spatial name="ema2_surface_link" stiffness="1e8" damping="2000" springlength="0.1 0.1" rgba="0.9 0.2 0.2 1" width="0.006">
      <site site="ema2_rod_end"/>
      <site site="ema2_horn_pin"/>
    </spatial>
  </tendon>

  <actuator>
    <motor name="ema1_motor_torque" joint="ema1_motor" gear="1"/>
    <motor name="ema2_motor_torque" joint="ema2_motor" gear="1"/>
    <general name="load1_cylinder" cranksite="load1_crank_pin" slidersite="load1_cylinder_base" cranklength="0.6"/>
    <general name="load2_cylinder" cranksite="load2_crank_pin" slidersite="load2_cylinder_base" cranklength="0.6"/>
  </actuator>

  <sensor>
    <jointpos name="surface_deflection" joint="surface_hinge"/>
    <jointvel name="surface_rate" joint="surface_hinge"/>
    <jointpos name="ema1_rod_position" joint="ema1_rod_slide"/>
    <jointpos name="ema2_rod_position" joint="ema2_rod_slide"/>
    <jointpos name="ema1_housing_position" joint="ema1_housing_slide"/>
    <jointpos name="ema2_housing_position" joint="ema2_housing_slide"/>
    <jointvel name="ema1_motor_speed" joint="ema1_motor"/>
    <jointvel name="ema2_motor_speed" joint="ema2_motor"/>
    <tendonpos name="ema1_surface_link_length" tendon="ema1_surface_link"/>
    <tendonpos name="ema2_surface_link_length" tendon="ema2_surface_link"/>
    <actuatorfrc name="load1_cylinder_force" actuator="load1_cylinder"/>
    <actuatorfrc name="load2_cylinder_force" actuator="load2_cylinder"/>
  </sensor>
</mujoco>
