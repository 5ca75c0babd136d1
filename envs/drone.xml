<!--
  The paper's quadrotor (spec-drone.md) as one rigid body for MuJoCo / MJX.

  Frame: MuJoCo world x = north, y = west, z = up (so NED = (x, -y, -z)); body x forward,
  y left, z up (NED body = (x, -y, -z)). See envs/drone.py for the conversions.

  Mass and inertia are given explicitly (inertiafromgeom="false"): the spec's body is a solid
  sphere (mass 6, radius 0.5) plus four point-mass rotors (1 each) at arm length 2 on the body
  x and y axes, i.e. m = 10, Jx = Jy = 2*6*0.5^2/5 + 2*2^2*1 = 8.6, Jz = 0.6 + 4*2^2*1 = 16.6
  (the reference code's values). The geoms are visual only: no contacts (contype and
  conaffinity 0, contact and constraint solver disabled); the ground h = 0 is a bounds check
  in envs/drone.py, not a collision.

  Timestep 0.02 s (50 Hz, one MuJoCo step per agent step) with MuJoCo's semi-implicit Euler;
  see the module docstring of envs/drone.py for why.
-->
<mujoco model="rsajax_drone">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.02" integrator="Euler" gravity="0 0 -9.80665" density="0" viscosity="0">
    <flag contact="disable" constraint="disable" eulerdamp="disable"/>
  </option>
  <worldbody>
    <body name="drone" pos="0 0 1">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="10" diaginertia="8.6 8.6 16.6"/>
      <geom name="center" type="sphere" size="0.5" contype="0" conaffinity="0" rgba="0.2 0.2 0.8 1"/>
      <geom name="arm_x" type="capsule" fromto="-2 0 0 2 0 0" size="0.05" contype="0" conaffinity="0"/>
      <geom name="arm_y" type="capsule" fromto="0 -2 0 0 2 0" size="0.05" contype="0" conaffinity="0"/>
      <site name="rotor_front" pos="2 0 0" size="0.1"/>
      <site name="rotor_back" pos="-2 0 0" size="0.1"/>
      <site name="rotor_left" pos="0 2 0" size="0.1"/>
      <site name="rotor_right" pos="0 -2 0" size="0.1"/>
    </body>
  </worldbody>
</mujoco>
