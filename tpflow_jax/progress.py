"""Progress bars (tqdm); TPFLOW_NO_PROGRESS=1 turns every bar off (tests, logs). Where stderr is not a terminal
(a log file, CI), a bar redraws at most every 30 s instead of several times a second, so a log holds a few
frames per phase rather than thousands."""
from __future__ import annotations

import os
import sys

LOG_INTERVAL_S = 30.0


def progress_bar(total: int, desc: str, initial: int = 0, enabled: bool = True):
    from tqdm import tqdm

    off = not enabled or os.environ.get("TPFLOW_NO_PROGRESS") == "1"
    interactive = hasattr(sys.stderr, "isatty") and sys.stderr.isatty()
    return tqdm(total=total, initial=initial, desc=desc, disable=off, dynamic_ncols=True,
                mininterval=0.1 if interactive else LOG_INTERVAL_S)
