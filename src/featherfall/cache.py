"""Where featherfall keeps what it can make again, between runs: the database references'
figures (``motion.plausibility``) and the built-in models' meshes (``models``).

FEATHERFALL_CACHE_DIR, else $XDG_CACHE_HOME/featherfall, else ~/.cache/featherfall.  Every entry's
name carries a digest of what made it (the inputs and the code), so a stale entry is never read;
delete the folder freely.
"""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    if os.environ.get("FEATHERFALL_CACHE_DIR"):
        return Path(os.environ["FEATHERFALL_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "featherfall"


__all__ = ["cache_dir"]
