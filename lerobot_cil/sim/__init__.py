"""`cil_town`: a small embedded driving simulator for recording, training and benchmarking.

Modules, one job each (highway-env style): `town` (procedural road networks and props),
`vehicle` (kinematic bicycle), `traffic` (other cars), `planner` (routes and commands),
`expert` (scripted driver), `infractions`, `world` (an episode), `weather`, `render`
(Panda3D software rendering), `env` (Gymnasium), `config_env` (LeRobot env type `cil_town`),
`collect` and `benchmark` (the CLI tools), `topdown` (map images).

Nothing is imported here, so that importing a submodule stays cheap.
"""
