"""Running an exported policy on the SO-101: LeRobot's follower arm or the simulator behind the same
interface (envs/sim_robot.py). `tpflow-jax run-arm`; see docs/EXPORT.md."""
