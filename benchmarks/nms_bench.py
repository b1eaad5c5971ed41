"""The heatmap planners' goal search: non-maximum suppression over the goal search box.

`measure_nms(repeats)` times `planner_core.models.heatmap.nms_topk` (separable window maxima by
shifted elementwise maxima) against the same search with torch's square `max_pool2d`, on a
batch-1 heatmap of the default raster grid with -inf outside M2d's search box, under replay's
thread policy. Both must pick the same goals (checked). Importing this module runs nothing.
"""

from __future__ import annotations

import time

import numpy as np
import torch
import torch.nn.functional as F

from planner_core.bev.frame import BevConfig
from planner_core.bev.raster import RasterConfig, channel_names
from planner_core.models.heatmap import HeatmapPlannerConfig, nms_topk
from planner_core.models.zoo import default_model_config
from planner_core.runtime.threads import inference_threads, spare_core_threads


def max_pool_nms_topk(heatmap: torch.Tensor, k: int, radius_px: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The baseline: the same local maxima found with one square max_pool2d."""
    pooled = F.max_pool2d(heatmap[:, None], 2 * radius_px + 1, 1, radius_px)[:, 0]
    peaks = torch.where(heatmap >= pooled, heatmap, torch.full_like(heatmap, -torch.inf))
    scores, flat = peaks.flatten(1).topk(k, dim=1)
    w = heatmap.shape[-1]
    return torch.stack([flat // w, flat % w], -1), scores


def _median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        fn()
        times.append(1e3 * (time.perf_counter() - started))
    return float(np.median(times))


def measure_nms(repeats: int = 200) -> dict:
    config = default_model_config("M2d", len(channel_names(RasterConfig())), BevConfig())
    assert isinstance(config, HeatmapPlannerConfig)
    r0, c0, r1, c1 = config.goal_search_box
    heatmap = torch.full((1, *config.bev.shape), -torch.inf)
    heatmap[:, r0:r1, c0:c1] = torch.rand(1, r1 - r0, c1 - c0, generator=torch.Generator().manual_seed(0))
    k, radius = config.top_k, config.nms_radius_px
    threads = spare_core_threads()
    with inference_threads(threads):
        ours = _median_ms(lambda: nms_topk(heatmap, k, radius), repeats)
        baseline = _median_ms(lambda: max_pool_nms_topk(heatmap, k, radius), repeats)
    same = all(torch.equal(a, b) for a, b in zip(nms_topk(heatmap, k, radius), max_pool_nms_topk(heatmap, k, radius)))
    return {"shape": list(config.bev.shape), "k": k, "radius_px": radius, "repeats": repeats, "threads": threads,
            "median_ms": ours, "max_pool_median_ms": baseline, "speedup": baseline / ours, "same_goals": same}
