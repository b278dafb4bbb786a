"""Subprocess for tests/test_checkpoint_kill.py: train, then hang in the middle of a checkpoint save.

    python tests/helpers/kill_mid_save.py WORKDIR [BLOCK_AT_SAVE]

Trains the shared state-only tiny config (8 steps, checkpoint every 4). Test-only patch, in this
process only: orbax's JSON item handler (used for the `meta` item, ocp.args.JsonSave) performs
its real write, then on save number BLOCK_AT_SAVE (default 2) prints `MID_SAVE <step> <item dir>`,
flushes and blocks forever. At that point orbax has written the step into its temporary
"<step>.orbax-checkpoint-tmp-<time>" directory but not yet written commit_success.txt nor renamed
it to "<step>" (AtomicRenameTemporaryPath.finalize runs after every item's save has committed).
The parent test then SIGKILLs this process.
"""
from __future__ import annotations

import sys
import threading
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from orbax.checkpoint._src.handlers import json_checkpoint_handler as jch  # noqa: E402

from tests.helpers.common import state_cfg  # noqa: E402
from tpflow_jax.train import train  # noqa: E402

WORKDIR = Path(sys.argv[1])
BLOCK_AT = int(sys.argv[2]) if len(sys.argv) > 2 else 2
_real_save_fn = jch.JsonCheckpointHandler._save_fn
_calls = [0]


async def _save_then_hang(self, x, directory):
    await _real_save_fn(self, x, directory)  # the real write into the temporary step directory
    _calls[0] += 1
    if _calls[0] == BLOCK_AT:
        step = x["data_state"]["count"]
        print(f"MID_SAVE {step} {directory}", flush=True)
        threading.Event().wait()  # never returns: the parent kills us here


jch.JsonCheckpointHandler._save_fn = _save_then_hang

if __name__ == "__main__":
    train(state_cfg(), WORKDIR, progress=False)
    print("FINISHED", flush=True)  # only reached if the patch never fired
