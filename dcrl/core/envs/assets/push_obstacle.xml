<?xml version="1.0" encoding="utf-8"?>
<!--
  FetchPush-Obstacle (dcrl, paper Section V.A): the FetchPush table split by two brick-like walls at x = 1.25,
  leaving a 12 cm gap in the middle (y 0.69 to 0.81); see docs/tasks.md.

  "shared.xml" and "robot.xml" are gymnasium-robotics' Fetch assets: dcrl.envs.paper.load_scene resolves these
  includes, and the mesh and texture folders, against the installed gymnasium-robotics before compiling.
-->
<mujoco model="dcrl_fetch_push_obstacle">
	<compiler angle="radian"/>
	<option timestep="0.002">
		<flag warmstart="enable"/>
	</option>

	<include file="shared.xml"/>

	<asset>
		<material name="dcrl:wall_mat" specular="0" shininess="0.3" reflectance="0" rgba="0.62 0.27 0.18 1"/>
	</asset>

	<worldbody>
		<geom name="floor0" pos="0.8 0.75 0" size="0.85 0.7 1" type="plane" condim="3" material="floor_mat"/>
		<!-- target0 must be the model's first site: the Fetch render callback places it through site 0's frame. -->
		<body name="floor0" pos="0.8 0.75 0">
			<site name="target0" pos="0 0 0.5" size="0.02 0.02 0.02" rgba="1 0 0 1" type="sphere"/>
		</body>

		<include file="robot.xml"/>

		<body name="table0" pos="1.3 0.75 0.2">
			<geom name="table0" size="0.25 0.35 0.2" type="box" mass="2000" material="table_mat"/>
		</body>

		<!-- Static walls on the table top (z 0.40 to 0.50): each 4 cm thick in x, 28 cm long in y. -->
		<geom name="wall0" pos="1.25 0.95 0.45" size="0.02 0.14 0.05" type="box" condim="3" material="dcrl:wall_mat"/>
		<geom name="wall1" pos="1.25 0.55 0.45" size="0.02 0.14 0.05" type="box" condim="3" material="dcrl:wall_mat"/>

		<body name="object0" pos="1.45 1.0 0.425">
			<joint name="object0:joint" type="free" damping="0.01"/>
			<geom name="object0" size="0.025 0.025 0.025" type="box" condim="3" material="block_mat" mass="2"/>
			<site name="object0" pos="0 0 0" size="0.02 0.02 0.02" rgba="1 0 0 1" type="sphere"/>
		</body>

		<light name="light0" directional="true" ambient="0.2 0.2 0.2" diffuse="0.8 0.8 0.8" specular="0.3 0.3 0.3"
			castshadow="false" pos="0 0 4" dir="0 0 -1"/>
	</worldbody>
	<!-- The block meets a wall through a stiff contact: under the arm's push (the mocap weld is far stronger than any
	     contact), MuJoCo's default soft contact lets the block sink 3 cm into the 4 cm-thick wall. The gripper keeps
	     the default contact with the walls, as in the author's scene: it yields by about a millimetre, enough for the
	     Fetch palm (12.2 cm wide) to follow the block through the 12 cm gap. -->
	<contact>
		<pair geom1="object0" geom2="wall0" solref="0.005 1" solimp="0.99 0.999 0.001"/>
		<pair geom1="object0" geom2="wall1" solref="0.005 1" solimp="0.99 0.999 0.001"/>
	</contact>
</mujoco>
