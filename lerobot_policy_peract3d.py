"""LeRobot discovery module: importing it registers the `peract3d` policy config and the `robosuite_drawer` and `libero_rgbd` envs.

LeRobot's CLIs import every installed distribution whose name starts with `lerobot_policy_`. Keep this cheap:
no robosuite and no model code is imported here.
"""

import lerobot_peract3d.configuration_peract3d  # noqa: F401  (registers PerAct3DConfig as "peract3d")
import lerobot_peract3d.sim.drawer.env_config  # noqa: F401  (registers RobosuiteDrawerEnv as "robosuite_drawer")
import lerobot_peract3d.sim.libero.env_config  # noqa: F401  (registers LiberoRGBDEnv as "libero_rgbd")
