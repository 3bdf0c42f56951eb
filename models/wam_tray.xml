<!--
Barrett WAM (7 DoF) hanging from the ceiling with a circular tray and a ball:
the arm task of Hachiya, Peters and Sugiyama (2009), Sec. 4.

Written by hand from Barrett's published DH and inertia table (libbarrett
config/wam7w.conf; reproduced in docs/design.md, D15). Every link body's
frame IS the standard-DH frame i (T_i = Rz(theta_i) Tz(d_i) Tx(a_i)
Rx(alpha_i)), so each <inertial> is the table's row verbatim (centre of
mass and inertia about it, in frame i). With eulerseq="zyx" a body's
euler="theta 0 alpha" is Rz(theta) Rx(alpha) and its pos is
Rz(theta) (a, 0, d). Joint i turns about z_{i-1}, which in frame i is the
axis (0, sin alpha_i, cos alpha_i) through the point
-(a_i, d_i sin alpha_i, d_i cos alpha_i); its angle is theta_i.

Only two joints move (paper: "we control only two degrees of freedom: the
wrist angle and the elbow angle; all the remaining joints are fixed"):

  elbow (J4)  pitch. Held at pi/2 + alpha_pitch, so alpha_pitch = 0 puts the
              forearm horizontal (the paper's footnote: "the angle of elbow
              alpha_pitch is offset by pi/2").
  wrist (J5)  roll, alpha_roll = q5. J5 turns about the forearm's axis. With
              the forearm horizontal the tray can face up only with the wrist
              pitch J6 at about +pi/2; J7's axis is then the tray's normal, so
              J7 would only spin the tray in its own plane and cannot roll it.
              J5 is the one wrist joint that tilts the tray about the forearm.

The fixed joints have no <joint> at all (cheapest for MJX: nv = 2 + 6); their
angles are baked into the bodies' euler: J1 = J2 = J3 = 0 (upper arm hanging
straight down), J6 = 1.57 (the published limit; pi/2 would be 0.8 mrad beyond
it, so at alpha = (0, 0) the tray's normal is 0.8 mrad off vertical), J7 = 0.
compiler fusestatic merges the fixed links into their moving parents, so the
compiled model has 3 bodies besides the world (forearm, wrist+tray, ball).

Mount: the base plate is on the ceiling at z = 2 m with its z axis pointing
down (euler x = pi); frame 0 (the shoulder) is 0.346 m below the plate. At
alpha = (0, 0) the elbow's axis passes through (0.045, 0, 1.104) m and the
tray's centre is at (0.345, 0, 1.150) m, 0.30 m in front of that axis.

Tray: a disc of rim radius 0.15 m and 10 mm thickness, 0.5 kg, mounted 30 mm
above the tool plate and turned by pi about the tool axis so that its frame
(site "tray_centre") is aligned with the world at alpha = (0, 0):
  x = along the forearm, away from the robot  (the pitch axis, x_pitch)
  y = along the elbow's axis                   (the roll axis, x_roll)
  z = the tray's normal.
Positive alpha_pitch / alpha_roll tilt the tray so that gravity pushes the
ball towards -x / -y, the sign of the toy plate (Sec. 3.3), which makes
positive gains on x and xdot restoring. The collision geom is a thin BOX of
half-size 0.15 x 0.15 x 0.005 m (MJX has no plane on a moving body, and its
sphere-cylinder test diverges for a thin disc): its inscribed circle is the
rim, beyond which r3jax.tasks.wam counts the ball as off the tray. The
visible disc (group 1, with a white dot at the centre) has no collision; the
box is in the hidden group 3.

Ball: radius 25 mm, 0.1 kg (a solid sphere of 1.5 g/cm^3, a rubber ball),
free joint, no gravity compensation. Contact: the single explicit <pair>
(ball, tray), condim 3 with sliding friction 1, so the ball rolls without
slipping at any tilt below atan(3.5 mu) = 74 deg; no rolling or torsional
friction (condim 6 would add solver rows). Every geom has contype =
conaffinity = 0, so no other pair is ever tested.

Actuators: <position kp="20" kv="1"> is tau = 20 (a - q) - 1 qdot, the
stable reading of the paper's PD law (docs/design.md, D10); ctrlrange is
the joint range and forcerange the published torque limit (15 / 5 Nm).
gravcomp="1" on every arm body, as the paper's simulator compensated gravity.
The joints are not limited (limit rows would cost MJX solver work every step
whether active or not); ctrlrange keeps the targets inside the joint range.

Solver: 2 ms steps, implicitfast, Newton with iterations="2"
ls_iterations="4" (MuJoCo's default tolerance); benchmarks/README.md gives
the measured accuracy and speed of these settings and of the alternatives.
-->
<mujoco model="wam_tray">
  <compiler angle="radian" eulerseq="zyx" autolimits="true" fusestatic="true"/>

  <option timestep="0.002" integrator="implicitfast" solver="Newton"
          iterations="2" ls_iterations="4" cone="pyramidal"/>

  <visual>
    <global offwidth="1280" offheight="960"/>
  </visual>

  <default>
    <geom contype="0" conaffinity="0"/>
    <default class="arm">
      <geom group="1" rgba="0.78 0.78 0.8 1"/>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" width="512" height="512"
             rgb1="0.25 0.27 0.3" rgb2="0.32 0.34 0.38"/>
    <material name="floor" texture="grid" texrepeat="8 8"/>
    <texture name="sky" type="skybox" builtin="gradient" width="256" height="256"
             rgb1="0.55 0.6 0.68" rgb2="0.12 0.13 0.16"/>
  </asset>

  <worldbody>
    <light pos="0.5 -1.5 3.0" dir="-0.2 0.6 -1" diffuse="0.8 0.8 0.8"/>
    <light pos="-1.0 1.0 1.5" dir="0.5 -0.3 -0.4" diffuse="0.3 0.3 0.3"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor" group="0"/>
    <geom name="ceiling" type="box" pos="0 0 2.03" size="0.6 0.6 0.03"
          rgba="0.5 0.5 0.55 1" group="0"/>

    <!-- Base plate on the ceiling, z pointing down. -->
    <body name="base" pos="0 0 2" euler="0 0 3.141592653589793">
      <geom class="arm" type="box" pos="0 0 0.05" size="0.1 0.1 0.05"/>

      <!-- J1 base yaw, fixed at 0: a = 0, alpha = -pi/2, d = 0. -->
      <body name="link1" pos="0 0 0.346" euler="0 0 -1.5707963267948966"
            gravcomp="1">
        <inertial pos="-0.00443 0.12189 -0.00066" mass="10.7677"
                  fullinertia="0.13488 0.11328 0.09046 -0.00213 -0.00012 0.00069"/>
        <geom class="arm" type="cylinder" fromto="0 0 -0.09 0 0 0.09" size="0.09"/>
        <geom class="arm" type="cylinder" fromto="0 0.1 0 0 0.246 0" size="0.06"/>

        <!-- J2 shoulder pitch, fixed at 0: a = 0, alpha = +pi/2, d = 0. -->
        <body name="link2" euler="0 0 1.5707963267948966" gravcomp="1">
          <inertial pos="-0.00237 0.03106 0.01542" mass="3.8749"
                    fullinertia="0.02141 0.01378 0.01559 0.00027 0.00002 -0.00182"/>
          <geom class="arm" type="sphere" size="0.085"/>

          <!-- J3 upper-arm twist, fixed at 0: a = 0.045, alpha = -pi/2,
               d = 0.55. The upper arm runs along z_2, i.e. -y_3. -->
          <body name="link3" pos="0.045 0 0.55" euler="0 0 -1.5707963267948966"
                gravcomp="1">
            <inertial pos="-0.03826 0.20751 0.00003" mass="1.8023"
                      fullinertia="0.05911 0.00325 0.05927 -0.0025 0.00001 -0.00002"/>
            <geom class="arm" type="capsule" fromto="-0.045 0.47 0 -0.045 0.06 0"
                  size="0.045"/>

            <!-- J4 elbow (controlled, pitch): a = -0.045, alpha = +pi/2, d = 0. -->
            <body name="link4" pos="-0.045 0 0" euler="0 0 1.5707963267948966"
                  gravcomp="1">
              <joint name="elbow" pos="0.045 0 0" axis="0 1 0" range="-0.9 3.1"
                     limited="false"/>
              <inertial pos="0.00553 0.00007 0.11928" mass="2.1727"
                        fullinertia="0.01067 0.01059 0.00282 0.00005 -0.00136 -0.00011"/>
              <geom class="arm" type="cylinder" fromto="0.045 -0.06 0 0.045 0.06 0"
                    size="0.055"/>
              <geom class="arm" type="capsule" fromto="0 0 0.04 0 0 0.25"
                    size="0.04"/>

              <!-- J5 wrist yaw (controlled, roll about the forearm):
                   a = 0, alpha = -pi/2, d = 0.30. -->
              <body name="link5" pos="0 0 0.3" euler="0 0 -1.5707963267948966"
                    gravcomp="1">
                <joint name="wrist" pos="0 0.3 0" axis="0 -1 0" range="-4.76 1.24"
                       limited="false"/>
                <inertial pos="0.00005 0.02886 0.00148" mass="0.3566"
                          fullinertia="3.71e-4 1.94e-4 3.82e-4 0 0 -1.6e-5"/>
                <geom class="arm" type="sphere" size="0.045"/>

                <!-- J6 wrist pitch, fixed at 1.57: a = 0, alpha = +pi/2, d = 0. -->
                <body name="link6" euler="1.57 0 1.5707963267948966" gravcomp="1">
                  <inertial pos="-0.00006 -0.01686 0.02419" mass="0.4092"
                            fullinertia="5.49e-4 2.38e-4 4.51e-4 0 0 -4.4e-5"/>
                  <geom class="arm" type="capsule" fromto="0 0 0 0 0 0.045"
                        size="0.03"/>

                  <!-- J7 wrist twist, fixed at 0: a = 0, alpha = -pi/2,
                       d = 0.0609. -->
                  <body name="link7" pos="0 0 0.0609"
                        euler="0 0 -1.5707963267948966" gravcomp="1">
                    <inertial pos="0.00015 0.00007 -0.00335" mass="0.0755"
                              fullinertia="3.9e-5 3.9e-5 7.6e-5 0 0 0"/>

                    <!-- Tool plate: alpha = +pi/2 after J7. -->
                    <body name="tool" euler="0 0 1.5707963267948966" gravcomp="1">
                      <geom class="arm" type="cylinder" fromto="0 0 -0.005 0 0 0.005"
                            size="0.035"/>
                      <geom class="arm" type="capsule" fromto="0 0 0.005 0 0 0.022"
                            size="0.012"/>

                      <!-- Tray: centre 30 mm above the tool plate, turned by pi
                           about the tool axis (see the header). -->
                      <body name="tray" pos="0 0 0.03" euler="3.141592653589793 0 0"
                            gravcomp="1">
                        <inertial pos="0 0 0" mass="0.5"
                                  diaginertia="0.002817 0.002817 0.005625"/>
                        <geom name="tray" type="box" size="0.15 0.15 0.005"
                              group="3" rgba="0.2 0.6 0.9 0.3"/>
                        <geom name="tray_disc" type="cylinder" size="0.15 0.005"
                              group="1" rgba="0.15 0.45 0.75 1"/>
                        <!-- A white dot marks the centre in pictures. -->
                        <geom name="tray_mark" type="cylinder" size="0.006 0.0051"
                              group="1" rgba="1 1 1 1"/>
                        <site name="tray_centre" size="0.004" rgba="1 1 1 1"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <!-- Placed by r3jax.tasks.wam.Wam.reset; this pose (resting on the centre
         of the level tray, keyframe "level") only matters for viewers. -->
    <body name="ball" pos="0.345 0 1.18">
      <freejoint name="ball"/>
      <geom name="ball" type="sphere" size="0.025" mass="0.1" friction="1 0 0"
            rgba="0.9 0.35 0.1 1"/>
    </body>
  </worldbody>

  <contact>
    <pair name="ball_tray" geom1="ball" geom2="tray" condim="3"
          friction="1 1 0.005 0.0001 0.0001"/>
  </contact>

  <actuator>
    <position name="elbow" joint="elbow" kp="20" kv="1" ctrlrange="-0.9 3.1"
              forcerange="-15 15"/>
    <position name="wrist" joint="wrist" kp="20" kv="1" ctrlrange="-4.76 1.24"
              forcerange="-5 5"/>
  </actuator>

  <keyframe>
    <!-- alpha = (roll, pitch) = (0, 0): the tray level, forearm horizontal. -->
    <key name="level" qpos="1.5707963267948966 0  0.345 0 1.18 1 0 0 0"
         ctrl="1.5707963267948966 0"/>
  </keyframe>
</mujoco>
