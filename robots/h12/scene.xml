<!-- Ground-truth scene: floor, lights, the H1-2 (h12.xml) and one obstacle.

     Collision filtering (contype/conaffinity): robot geoms 2/1, floor 1/3,
     obstacle 1/2. The robot collides with the floor and the obstacle, never
     with itself; the obstacle collides with the robot and the floor.
     The obstacle is a free sphere of radius 0.15 m and mass 0.1 kg, parked on
     the floor 5 m behind the robot until a launcher sets its state. -->
<mujoco model="h12_scene">
  <include file="h12.xml"/>
  <option timestep="0.002" integrator="implicitfast" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="1280" offheight="720"/>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.3 0.35" rgb2="0.2 0.25 0.3" width="512" height="512"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
  </asset>
  <worldbody>
    <light name="key" pos="0 0 4" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="grid" contype="1" conaffinity="3" condim="3" friction="1 0.005 0.0001"/>
    <body name="obstacle" pos="-5 0 0.15">
      <freejoint name="obstacle_free"/>
      <geom name="obstacle" type="sphere" size="0.15" mass="0.1" contype="1" conaffinity="2" rgba="0.9 0.15 0.15 1"/>
    </body>
  </worldbody>
</mujoco>
