"""The real Lyft scene for the raster benchmark (docs/design.md, "Real data").

The data folder is `$HEATVIZ_SHARED_DATA`, default `../shared/data` beside the repository, as
for the tests. `lyft_scene_id()` is the scene's id, or None when the folder lacks the store; with
HEATVIZ_REQUIRE_DATA=1 (as in CI) a missing store is a MissingDataError instead. Importing this
module runs nothing.
"""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LYFT_STORE = Path("lyft") / "single_scene.zarr"


class MissingDataError(ValueError):
    """The real data a benchmark needs is not there while HEATVIZ_REQUIRE_DATA asks for it."""


def shared_data() -> Path:
    return Path(os.environ.get("HEATVIZ_SHARED_DATA", REPO.parent / "shared" / "data")).resolve()


def lyft_scene_id(index: int = 0) -> str | None:
    """`lyft:<store>#<index>` when the store is in the data folder, else None (or, under
    HEATVIZ_REQUIRE_DATA=1, a MissingDataError)."""
    store = shared_data() / LYFT_STORE
    if store.exists():
        return f"lyft:{store}#{index}"
    if data_required():
        raise MissingDataError(f"real data {store} not found and HEATVIZ_REQUIRE_DATA asks for it "
                               f"(set HEATVIZ_SHARED_DATA to the folder holding lyft/)")
    return None


_YES, _NO = ("1", "true", "yes", "on"), ("", "0", "false", "no", "off")


def data_required() -> bool:
    """Whether HEATVIZ_REQUIRE_DATA asks for the real data, read as the tests read it
    (tests/real_data.py): 1, true, yes or on in any case; a value neither yes nor no is an error."""
    raw = os.environ.get("HEATVIZ_REQUIRE_DATA", "")
    value = raw.strip().lower()
    if value not in _YES + _NO:
        raise MissingDataError(f"HEATVIZ_REQUIRE_DATA={raw!r} is neither yes ({', '.join(_YES)}) nor no "
                               f"({', '.join(v for v in _NO if v)} or empty)")
    return value in _YES


def missing_note() -> str:
    return (f"Lyft raster skipped: {shared_data() / LYFT_STORE} not found "
            f"(set HEATVIZ_SHARED_DATA to the folder holding lyft/)")
