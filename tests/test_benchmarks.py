"""The benchmark harness runs (quick mode) and reports well-formed figures; no timing asserted."""

import json

from benchmarks.__main__ import main, table


def test_quick_benchmark_writes_json_and_table(tmp_path, capsys):
    out = tmp_path / "quick.json"
    assert main(["--quick", "--out", str(out)]) == 0
    results = json.loads(out.read_text())
    assert results["quick"] is True
    assert len(results["raster"]) == 2 and len(results["replay"]) == 2
    for r in results["raster"]:
        assert r["frames"] == 20 and r["median_ms"] > 0 and r["p90_ms"] >= r["median_ms"]
        assert r["naive_median_ms"] > 0 and r["ratio_to_naive"] > 0
    assert [r["scene"] for r in results["targets"]] == [r["scene"] for r in results["raster"]]
    assert all(r["median_ms"] > 0 for r in results["targets"])
    for r in results["replay"]:
        assert r["steps"] == 20 and r["rrd_bytes"] > 0 and r["logging_overhead_ratio"] > 0
        assert r["planner"] in ("log", "expert")
    assert [r["family"] for r in results["scene_generation"]] == ["follow", "lanechange", "intersection", "nudge",
                                                                  "slowlead"]
    assert all(r["median_ms"] > 0 and r["scenes"] == 2 for r in results["scene_generation"])
    printed = capsys.readouterr().out
    assert "raster ms/frame" in printed and "recording size" in printed and "target ms/sample" in printed
    assert table(results).count("\n") >= 6
