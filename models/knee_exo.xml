<!--
  exo-mj: 1-DOF hydraulically actuated knee exoskeleton on a bench rig.

  Paper: S. Chen, "Adaptive robust cascade force control of 1-DOF joint exoskeleton for human
  performance augmentation" (the "paper" below).  Sources of every value: models/README.md;
  errata of the paper and measured facts: docs/notes.md.

  Frame: the knee axis is the world y axis at the thigh origin.  q = 0 is the shank hanging
  straight down, so gravity acts as -m*g*l_c*sin(q) (paper Eq. 1).  q > 0 swings the foot
  forward (-x), i.e. knee extension on a seated rig whose thigh points from the knee to +x.

  What a user may edit (see models/README.md): the payload body (mass, position, inertia), the
  HMI tendon stiffness, the shank inertial, joint damping/range, every <numeric> below (the
  valve as its data sheet gives it: valve_*), and the keyframe.  Names used by code must not change: bodies thigh, shank, payload, human_limb; joints
  knee, human_knee; tendon hmi; actuators cylinder, knee_friction; sites cyl_base, cyl_rod;
  sensors knee_q, knee_qdot, human_q, hmi_deflection, cylinder_torque.
-->
<mujoco model="knee_exo">
  <compiler angle="radian" autolimits="true"/>

  <!-- 1 ms physics step, chosen from the work-precision diagram of exo-mj bench (its precision option,
       over human seeds 0-2; docs/performance.md): the largest step at which the pressure error
       against a stiff Radau solution of Eq. 1 stays below 1 % of Ps (0.15 %) and every Table 1 row
       of every seed stays within 0.5 % of the finest step's (0.23 %; 2 ms: 1.1 % of Ps and 1.0 %).
       Euler (or implicitfast) is required: the hydraulic plugin writes act_dot so that MuJoCo's
       explicit activation update lands exactly on its leapfrog pressure step.
       Contacts are off: every geom is visual (class "visual", contype 0), so MuJoCo's collision
       pass finds nothing and only costs time (7 % of a run; results are bit-identical).  Remove
       the flag if you add a geom that should touch something. -->
  <option timestep="0.001" integrator="Euler" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>

  <default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="1" mass="0"/>
    </default>
    <default class="exo_joint">
      <!-- End stops: soft joint limits, time constant 4 ms, critically damped. -->
      <joint type="hinge" axis="0 1 0" limited="true" solreflimit="0.004 1"/>
    </default>
  </default>

  <custom>
    <!-- ===== Hydraulic cylinder and valve (SI).  Paper "Comparative experiment" section. ===== -->
    <numeric name="hyd_supply_pressure_pa" data="4.6e6"/>      <!-- Ps, paper -->
    <numeric name="hyd_return_pressure_pa" data="0.05e6"/>     <!-- Pr, paper -->
    <numeric name="hyd_area_1_m2" data="3.142e-4"/>            <!-- A1, paper (20 mm bore) -->
    <numeric name="hyd_area_2_m2" data="1.131e-4"/>            <!-- A2, paper -->
    <numeric name="hyd_volume_1_m3" data="9.896e-5"/>          <!-- Vh1 at q = 0 incl. hoses, paper -->
    <numeric name="hyd_volume_2_m3" data="2.0595e-5"/>         <!-- Vh2 at q = 0 incl. hoses, paper -->
    <!-- Effective bulk modulus of oil + hoses + entrained air.  Not the paper's off-line 8.7e7
         (that value puts the oil-column mode at ~35 rad/s, below the paper's own loop gains;
         docs/notes.md §2).  7e8 Pa is the effective value used for knee-exoskeleton cylinders in the
         literature and about half of pure mineral oil (1.4-1.6e9 Pa). -->
    <numeric name="hyd_bulk_modulus_pa" data="7.0e8"/>
    <!-- Moment arm h: not given by the paper.  0.05 m is typical of knee-exoskeleton cylinder
         mounts and gives a peak torque h*A1*Ps = 72 N*m, the order of knee torques in gait. -->
    <numeric name="hyd_moment_arm_m" data="0.05"/>
    <!-- ===== Servo valve, entered as its data sheet gives it (exo_mj.rig derives kq1, kq2, the
         null-leakage conductance and the spool bandwidth at load; sources and derivation in
         models/README.md "Valve"). =====
         A Moog G771-class two-stage servo valve (ISO 10372-02, the smallest published rating of
         a standard industrial servo valve that covers this rig's 1.9 L/min at 0.1 m/s piston speed). -->
    <!-- Rated flow 4 L/min at 35 bar per metering land (70 bar valve drop), data sheet. -->
    <numeric name="valve_rated_flow_m3_s" data="6.666666666666667e-05"/>
    <numeric name="valve_rated_dp_pa" data="7.0e6"/>
    <!-- Symmetric (critically lapped, closed-centre) spool: the same flow gain on both ports. -->
    <numeric name="valve_flow_ratio" data="1.0"/>
    <!-- Spool leakage at null, ports blocked, at 210 bar.  The leakage table of the data sheet was
         not available; this is the spool leakage that gives the published null pressure gain of
         servo valves, 60 % of Ps per 1 % of input (middle of "normally 60-80 %").  Its pilot
         flow drains to tank and never reaches the ports, so it is 0 here: replace both with the
         sheet's internal leakage and pilot flow when you have them. -->
    <numeric name="valve_internal_leakage_m3_s" data="4.08e-6"/>
    <numeric name="valve_pilot_flow_m3_s" data="0.0"/>
    <numeric name="valve_leakage_dp_pa" data="2.1e7"/>
    <!-- Spool bandwidth: 0-100 % step in 4 ms at 210 bar (data sheet) is a first-order tau of
         1.74 ms (90 % rise = 2.3 tau), 91 Hz; the nozzle-flapper pilot's flow scales with
         sqrt(supply), so at this rig's 46 bar the spool is sqrt(46/210) = 0.47 times as fast: 43 Hz. -->
    <numeric name="valve_bandwidth_hz" data="43.0"/>
    <!-- Cross-piston leakage, chamber 1 <-> 2: PTFE piston seals of servo cylinders are close to
         leak-free; 1e-14 m^3/(s*Pa) is 2.7 mL/min at the full 4.55 MPa across the piston, the
         single-mL/min level precision cylinders are specified at (models/README.md "Cylinder"). -->
    <numeric name="hyd_leakage_m3_s_pa" data="1.0e-14"/>
    <!-- Laminar region of the orifice: flow ~ dP/sqrt(dP_lam) for |dP| << dP_lam, so dQ/dP stays
         finite at dP = 0 (as Simscape Fluids / Modelica orifices do).  5e4 Pa ~ 1 % of Ps. -->
    <numeric name="hyd_laminar_dp_pa" data="5.0e4"/>
    <numeric name="hyd_valve_limit" data="1.0"/>               <!-- |u| <= 1 (+-10 V command) -->
    <!-- Cavitation floor of both chambers (absolute pressure, ~vapour/air-release level). -->
    <numeric name="hyd_cavitation_pa" data="1.0e3"/>
    <!-- A chamber above this is non-physical for this rig (35 MPa cylinder rating): the run is
         stopped as diverged. Intensification can legitimately reach A1/A2*Ps = 12.8 MPa. -->
    <numeric name="hyd_max_pressure_pa" data="3.5e7"/>
    <!-- Coulomb friction A of the paper's A*S(qdot), S = (2/pi)*atan(900*qdot).
         A = 0.164/3.4 N*m from the paper's off-line estimate theta6/theta3, the only figure
         measured on the rig; a PTFE-sealed cylinder of this size is estimated at ~25 N
         (1.25 N*m), 26 times more (models/README.md "Cylinder"). -->
    <numeric name="knee_coulomb_nm" data="0.048235294117647064"/>
    <numeric name="knee_coulomb_slope_s_rad" data="900"/>
  </custom>

  <worldbody>
    <light name="key" pos="0.3 -1.5 1.5" dir="-0.2 1 -0.8"/>
    <!-- Scene for rendering only (exo_mj.render, exo-mj render/view): a floor and a backdrop
         behind the rig, both visual (class "visual": no contact, no mass), a shadowless fill
         light from above (the key light's spot leaves the floor dark), and a fixed side
         camera looking along +y at the knee's plane of motion (x forward, z up), 1.3 m away;
         fovy 45 deg shows z from about -0.1 to 1.0 m: thigh, shank and foot end. -->
    <light name="fill" directional="true" dir="0 0.4 -1" diffuse="0.35 0.35 0.35" specular="0 0 0" castshadow="false"/>
    <geom name="floor" class="visual" type="plane" size="1.5 1.5 0.05" rgba="0.82 0.84 0.86 1"/>
    <geom name="backdrop" class="visual" type="box" pos="0 0.6 0.75" size="1.5 0.01 0.75" rgba="0.93 0.94 0.95 1"/>
    <camera name="side" pos="0.1 -1.3 0.45" xyaxes="1 0 0 0 0 1" fovy="45"/>
    <!-- Fixed thigh link of the bench rig; the knee is at its origin. -->
    <body name="thigh" pos="0 0 0.6">
      <geom name="thigh_link" class="visual" type="capsule" fromto="0 0 0 0.42 0 0" size="0.045"
            rgba="0.55 0.57 0.6 1"/>
      <site name="cyl_base" pos="0.22 0.07 0.06" size="0.012"/>

      <!-- Robotic shank.  Its mass properties reproduce the paper's off-line estimates for the
           unloaded joint: J = 1/theta3 = 0.294 kg*m^2, m*g*l_c = theta4/theta3 = 6.088 N*m,
           B = theta5/theta3 = 0.441 N*m*s/rad.  mass 1.8 kg (assumed) at l_c = 0.3448 m gives
           6.088 N*m; I_yy = 0.045 kg*m^2 about the COM is a 0.55 m tube; the armature
           0.03514 kg*m^2 lumps what the geometry leaves out (knee housing, force-sensor mount,
           reflected piston/rod mass) so that the total is exactly 0.29412 kg*m^2. -->
      <body name="shank">
        <joint name="knee" class="exo_joint" range="-0.6 1.5" damping="0.4411764705882353"
               armature="0.03513806399557377"/>
        <inertial pos="0 0 -0.34478623253582774" mass="1.8" diaginertia="0.045 0.045 0.004"/>
        <geom name="shank_link" class="visual" type="capsule" fromto="0 0 0 0 0 -0.46" size="0.035"
              rgba="0.2 0.45 0.8 1"/>
        <geom name="knee_housing" class="visual" type="cylinder" size="0.055 0.05" quat="0.7071068 0.7071068 0 0"
              rgba="0.3 0.3 0.32 1"/>
        <site name="cyl_rod" pos="0 0.07 -0.05" size="0.012"/>
        <!-- Payload clamp at 0.40 m.  Mass 0 = no payload; the paper's Set4 mounts 1.72 kg
             (edit mass here, or give exo-mj run the option payload-kg 1.72). Point mass by default. -->
        <body name="payload" pos="0 0 -0.40">
          <inertial pos="0 0 0" mass="0" diaginertia="0 0 0"/>
          <geom name="payload_box" class="visual" type="box" size="0.05 0.06 0.04" rgba="0.85 0.45 0.15 0.9"/>
        </body>
      </body>

      <!-- The human's limb, coaxial with the knee.  Two human models (models/README.md,
           "Human impedance"):
           * motion (default): the limb is a motion source on the intent q_h(t); the loader sets
             its armature to 1e6 kg*m^2 and switches the muscle off, so the interface spring's
             reaction on it is negligible (< 1e-6 rad/s^2);
           * impedance: the limb has the inertia of the person's hand and arm, J_h = armature
             below = 1.0 kg effective hand mass at the 0.3 m lever arm of the force sensor
             (1.0*0.3^2), and actuator human_muscle pulls it toward the intent.
           The body's own mass does not matter (its weight is carried by the human). -->
      <body name="human_limb">
        <joint name="human_knee" type="hinge" axis="0 1 0" armature="0.09"/>
        <inertial pos="0 0 -0.3" mass="0.01" diaginertia="1e-5 1e-5 1e-5"/>
        <geom name="human_shank" class="visual" type="capsule" fromto="0 -0.09 -0.05 0 -0.09 -0.42" size="0.05"
              rgba="0.93 0.76 0.62 0.45"/>
      </body>
    </body>
  </worldbody>

  <tendon>
    <!-- Human-machine interface (hand + force sensor + strap) as a linear spring on q_h - q:
         T_hm = K*(q_h - q) (paper Eq. 1).  K is not given in SI by the paper.  40 N*m/rad is a
         relaxed human hand/arm endpoint stiffness of ~450 N/m acting at the ~0.3 m lever arm of
         the force sensor (450*0.3^2).  Set 0 to detach the human. -->
    <fixed name="hmi" stiffness="40" springlength="0">
      <joint joint="human_knee" coef="1"/>
      <joint joint="knee" coef="-1"/>
    </fixed>
  </tendon>

  <actuator>
    <!-- Valve-controlled cylinder.  ctrl = valve command u; act = [P1 (Pa), P2 (Pa), x_v];
         force = -h*(A1*P1 - A2*P2) on the knee (gear 1, N*m).  dyntype/biastype "user": the
         Python plugin exo_mj.hydraulics computes both (paper Eq. 1). -->
    <general name="cylinder" joint="knee" dyntype="user" actdim="3" biastype="user" gaintype="fixed"
             gainprm="0" ctrlrange="-1 1"/>
    <!-- The paper's smooth Coulomb friction -A*S(qdot), applied by the same plugin. -->
    <general name="knee_friction" joint="knee" biastype="user" gaintype="fixed" gainprm="0"
             ctrlrange="0 0"/>
    <!-- The human's muscle (used by the impedance human only): an integrated set point r
         (act, rad; ctrl = its rate) with torque kp*(r - q_h) - kv*qdot_h on the limb.  The plant
         leads r by kv/kp*qdot_intent, so this is stiffness K_h = kp about the intent and damping
         B_h = kv about its velocity.  Postural hand/arm impedance at the handle, 300 N/m and
         10 N*s/m (models/README.md), at the 0.3 m lever arm: kp = 300*0.3^2, kv = 10*0.3^2. -->
    <intvelocity name="human_muscle" joint="human_knee" kp="27" kv="0.9" actrange="-10 10"/>
  </actuator>

  <sensor>
    <jointpos name="knee_q" joint="knee"/>
    <jointvel name="knee_qdot" joint="knee"/>
    <jointpos name="human_q" joint="human_knee"/>
    <tendonpos name="hmi_deflection" tendon="hmi"/>
    <actuatorfrc name="cylinder_torque" actuator="cylinder"/>
  </sensor>

  <keyframe>
    <!-- At rest, hanging; pressures at the zero-load null of a matched valve: P1 + P2 = Ps + Pr
         and A1*P1 = A2*P2 (exo_mj.hydraulics.null_pressures).  The simulation recomputes them
         for the actual initial angle, payload and human spring. -->
    <key name="home" qpos="0 0" qvel="0 0" act="1230786.3327872688 3419213.667212731 0"/>
  </keyframe>
</mujoco>
