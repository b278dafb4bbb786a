"""TP-Flow model: `TPFlowModel` and pure wrappers in `tpflow_jax.model.api`."""
from tpflow_jax.model.tpflow import TPFlowModel

__all__ = ["TPFlowModel"]
