"""The real logs of the benchmarks (docs/design.md, "Real data"): the Lyft scene the raster is
timed on, and the Argoverse 2 logs whose recordings are sized.

The data folder is `$HEATVIZ_SHARED_DATA`, default `../shared/data` beside the repository, as
for the tests. `lyft_scene_id()` is the scene's id, or None when the folder lacks the store, and
`av2_scene_ids()` the AV2 logs' ids, or []; with HEATVIZ_REQUIRE_DATA=1 (as in CI) missing data
is a MissingDataError instead. Importing this module runs nothing.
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


def av2_scene_ids() -> list[str]:
    """The Argoverse 2 logs of the data folder, as scene ids ([] when it has none, or, under
    HEATVIZ_REQUIRE_DATA=1, a MissingDataError)."""
    from planner_core.sources.discover import real_log_ids

    folder = shared_data() / "av2"
    if folder.is_dir():
        return list(real_log_ids(folder))
    if data_required():
        raise MissingDataError(f"real data {folder} not found and HEATVIZ_REQUIRE_DATA asks for it "
                               f"(set HEATVIZ_SHARED_DATA to the folder holding av2/)")
    return []
