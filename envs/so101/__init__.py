"""SO-101 follower arm: MJCF (so101.xml, scene.xml), constants and pure-JAX kinematics."""
