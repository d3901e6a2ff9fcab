"""Where the files that ship with affviz live (``static/`` in the repository, ``affviz.static`` when installed)."""
from __future__ import annotations

import os
from pathlib import Path


def static_dir() -> Path:
    try:
        import affviz.static as static

        return Path(static.__file__).parent
    except ImportError:  # running from a checkout without installing
        return Path(__file__).resolve().parents[1] / "static"


STATIC = static_dir()
DEMO_DATASET = STATIC / "demo"
MODEL_WEIGHTS = STATIC / "models"


def user_cache(*parts: str) -> Path:
    """affviz's folder in the user's cache (what is kept between runs but may be deleted at any time):
    ``$AFFVIZ_CACHE``, else ``$XDG_CACHE_HOME/affviz``, else ``~/.cache/affviz``; ``parts`` below it."""
    env = os.environ.get("AFFVIZ_CACHE")
    base = Path(env) if env else Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "affviz"
    return base.joinpath(*parts)
