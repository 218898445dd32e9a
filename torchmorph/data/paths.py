"""Where the shared face data lives: ``$TORCHMORPH_DATA``, else ``../shared/data`` beside a
source checkout."""
from __future__ import annotations

import os
from pathlib import Path

from ..errors import MissingFileError

ENV_VAR = "TORCHMORPH_DATA"


def data_dir() -> Path:
    """The folder of the shared face data (it may not exist)."""
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "shared" / "data"


def data_file(*parts: str) -> Path:
    """A file under :func:`data_dir`; raises :class:`MissingFileError` saying how to point to it."""
    p = data_dir().joinpath(*parts)
    if not p.is_file():
        raise MissingFileError(p, f"face data file (set ${ENV_VAR} to the data folder)")
    return p
