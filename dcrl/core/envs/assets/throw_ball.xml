<?xml version="1.0" encoding="utf-8"?>
<!--
  FetchThrowBall (dcrl, paper Section V.A): a larger table (x 0.70 to 1.95, y 0.30 to 1.20) in front of a robot whose
  base is moved back (slide0 = 0.05, set by the env), and a light bouncy rubber ball; see docs/tasks.md.

  "shared.xml" and "robot.xml" are gymnasium-robotics' Fetch assets: dcrl.envs.paper.load_scene resolves these
  includes, and the mesh and texture folders, against the installed gymnasium-robotics before compiling.
-->
<mujoco model="dcrl_fetch_throw_ball">
	<compiler angle="radian"/>
	<option timestep="0.002">
		<flag warmstart="enable"/>
	</option>

	<include file="shared.xml"/>

	<asset>
		<material name="dcrl:ball_mat" specular="0.5" shininess="0.5" reflectance="0" rgba="0.95 0.75 0.1 1"/>
	</asset>

	<worldbody>
		<geom name="floor0" pos="1.0 0.75 0" size="1.1 0.75 1" type="plane" condim="3" material="floor_mat"/>
		<!-- target0 must be the model's first site: the Fetch render callback places it through site 0's frame. -->
		<body name="floor0" pos="1.0 0.75 0">
			<site name="target0" pos="0 0 0.5" size="0.02 0.02 0.02" rgba="1 0 0 1" type="sphere"/>
		</body>

		<include file="robot.xml"/>

		<!-- friction 1 and condim 6 (sliding, torsional and rolling friction): the ball rolls, it does not skate. -->
		<body name="table0" pos="1.324 0.75 0.2">
			<geom name="table0" size="0.625 0.45 0.2" type="box" condim="6" friction="1 0.005 0.0001" mass="2000"
				material="table_mat"/>
		</body>

		<!-- Radius 3 cm, density 200 kg/m^3 (about 23 g); solref 0.02 0.1 is an under-damped contact: it bounces.
		     It starts resting on the far corner of the table; every reset puts it between the fingers. -->
		<body name="object0" pos="1.7 1.1 0.43">
			<joint name="object0:joint" type="free" damping="0.01"/>
			<geom name="object0" type="sphere" size="0.03" condim="6" density="200" solref="0.02 0.1"
				material="dcrl:ball_mat"/>
			<site name="object0" pos="0 0 0" size="0.01" rgba="1 0 0 0" type="sphere"/>
		</body>

		<light name="light0" directional="true" ambient="0.2 0.2 0.2" diffuse="0.8 0.8 0.8" specular="0.3 0.3 0.3"
			castshadow="false" pos="0 0 4" dir="0 0 -1"/>
	</worldbody>

	<actuator>
		<position name="robot0:l_gripper_finger_joint" joint="robot0:l_gripper_finger_joint" ctrllimited="true"
			ctrlrange="0 0.2" kp="30000" user="1"/>
		<position name="robot0:r_gripper_finger_joint" joint="robot0:r_gripper_finger_joint" ctrllimited="true"
			ctrlrange="0 0.2" kp="30000" user="1"/>
	</actuator>
</mujoco>
