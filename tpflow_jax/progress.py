"""Progress bars (tqdm); TPFLOW_NO_PROGRESS=1 turns every bar off (tests, logs)."""
from __future__ import annotations

import os


def progress_bar(total: int, desc: str, initial: int = 0, enabled: bool = True):
    from tqdm import tqdm

    off = not enabled or os.environ.get("TPFLOW_NO_PROGRESS") == "1"
    return tqdm(total=total, initial=initial, desc=desc, disable=off, dynamic_ncols=True)
