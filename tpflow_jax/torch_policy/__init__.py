"""Torch mirror of the TP-Flow inference path, loaded from a `tpflow-jax export` folder; imports without jax.

One file per concept, each mirroring its JAX counterpart in tpflow_jax/model/: layers, encoders
(observation encoder), support (support tokens), prototype, prior, velocity; model.py assembles
them with the shared ODE solvers (tpflow_jax/solvers.py), weights.py loads flax-layout weights,
policy.py is the LeRobot-style policy, program.py the optional torch.export of the online path.
"""
from tpflow_jax.torch_policy.model import TPFlowTorch
from tpflow_jax.torch_policy.policy import TPFlowTorchPolicy

__all__ = ["TPFlowTorch", "TPFlowTorchPolicy"]
