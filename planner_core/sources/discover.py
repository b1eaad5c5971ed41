"""The real logs under a folder, as scene ids (`heatviz eval --scenes-from FOLDER`): every
Argoverse 2 sensor log or motion-forecasting scenario folder and every scene of every L5Kit
`.zarr` store, found by their files, in sorted path order."""

from __future__ import annotations

import os
from pathlib import Path

from planner_core.sources import SceneIdError

AV2_MARKERS = ("annotations.feather", "annotations_with_ego.feather")  # a sensor log's tracks
EXPECTED = ("Argoverse 2 log folders (annotations.feather) or scenario folders (scenario_*.parquet), "
            "or L5Kit .zarr stores")


def is_av2_folder(filenames: list[str]) -> bool:
    """Whether a folder holding `filenames` is an AV2 sensor log or scenario (av2.find_files
    then checks the rest of its files)."""
    return any(name in AV2_MARKERS or (name.startswith("scenario_") and name.endswith(".parquet"))
               for name in filenames)


def real_log_ids(folder: Path) -> tuple[str, ...]:
    """Scene ids of the real logs under `folder` (itself included); SceneIdError when it is
    no folder or holds none, LogReadError naming a `.zarr` store whose scenes cannot be read."""
    from planner_core.sources.lyft import list_scenes

    folder = Path(folder).expanduser()
    if not folder.is_dir():
        state = "does not exist" if not folder.exists() else "is not a folder"
        raise SceneIdError(f"{folder} {state}; expected a folder holding {EXPECTED}")
    ids: list[str] = []
    visited: set[str] = set()
    for dirpath, dirnames, filenames in os.walk(folder, followlinks=True):
        here = Path(dirpath)
        dirnames.sort()
        real = os.path.realpath(here)
        if real in visited:  # a link back up the tree
            dirnames.clear()
            continue
        visited.add(real)
        if here.suffix == ".zarr":
            ids += [f"lyft:{here}#{scene.index}" for scene in list_scenes(here)]
            dirnames.clear()
        elif is_av2_folder(filenames):
            ids.append(f"av2:{here}")
            dirnames.clear()
        else:
            dirnames[:] = [name for name in dirnames if not name.startswith(".")]
    if not ids:
        raise SceneIdError(f"no real logs under {folder}; expected {EXPECTED} in it or its subfolders")
    return tuple(ids)
