"""LeRobotDataset in and out, without the `lerobot` package (pyarrow + PyAV: extra `tpflow-jax[lerobot]`).

| module | concept |
| --- | --- |
| `table.py` | parquet / JSON-lines access with errors naming file and column; `LeRobotDatasetError` |
| `meta.py` | the v2.0 / v2.1 / v3.0 layouts: info.json, task table, where each episode's frames and videos are |
| `units.py` | SO-101 joint order and units (degrees vs range_m100_100): detection, conversion |
| `video.py` | decoding episodes' frames into a memory-mapped cache; mp4 writing |
| `reader.py` | `load_lerobot`: recordings -> demonstrations grouped by task (the trainer's `DemoSource` input) |
| `stats.py`, `writer.py` | LeRobot-format statistics; `write_lerobot`: episodes -> a LeRobotDataset (atomic) |
| `convert.py` | `convert_sim_demos`: our simulated demos -> a v3.0 (or v2.1) LeRobotDataset |

docs/LEROBOT.md describes the mapping, units, cache and errors.
"""
from tpflow_jax.data.lerobot.convert import convert_sim_demos, sim_state_to_lerobot
from tpflow_jax.data.lerobot.meta import open_dataset
from tpflow_jax.data.lerobot.reader import load_lerobot
from tpflow_jax.data.lerobot.table import LeRobotDatasetError
from tpflow_jax.data.lerobot.writer import Episode, Spec, write_lerobot

__all__ = ["Episode", "LeRobotDatasetError", "Spec", "convert_sim_demos", "load_lerobot", "open_dataset",
           "sim_state_to_lerobot", "write_lerobot"]
