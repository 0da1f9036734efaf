"""The Franka Panda on its table: model, kinematics, IK, planning, and the benchmark's task distribution.

- `panda_model`: MJCF builder (`panda_scene_xml`, `load_panda_scene`), geom naming and id helpers.
- `workspace`: where the TCP may be (task region, height limits, start-goal distance).
- `kinematics`: `PandaKinematics` (FK to the 9-D TCP pose, configuration validity).
- `ik`: `TcpTargetTracker` (per control step) and `solve_ik` (to convergence), with mink.
- `planning`: `JointSpacePlanner` (OMPL RRT / RRTConnect, dense re-check).
- `arm_model`: what the policy knows of the arm without MuJoCo (the tracker's objective, `ArmModel`);
  `arm_path`: the Panda's `ArmPathPredictor`, where the links go along a TCP plan (MuJoCo).
- `tasks`: `sample_task` (start/goal poses and configurations).
"""
