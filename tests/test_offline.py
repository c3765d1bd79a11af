"""experiments/: the recipe's set parsing, its stage skipping, and the Wilson intervals it publishes."""

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import offline  # noqa: E402
import publish  # noqa: E402


def test_wilson_interval_known_values():
    # Wilson 1927 / Agresti & Coull 1998: 0/10 -> [0, 0.2775], 5/10 -> [0.2366, 0.7634], 10/10 -> [0.7225, 1]
    assert publish.wilson(0, 10) == pytest.approx([0.0, 0.2775], abs=1e-4)
    assert publish.wilson(5, 10) == pytest.approx([0.2366, 0.7634], abs=1e-4)
    assert publish.wilson(10, 10) == pytest.approx([0.7225, 1.0], abs=1e-4)
    lo, hi = publish.wilson(81, 100)
    assert lo < 0.81 < hi and hi - lo < 0.16


def test_sets_parse_and_bad_ones_are_refused():
    assert offline.parse_sets("libero_10:0,7:6;libero_object:all:4") == [("libero_10", "0,7", 6), ("libero_object", "all", 4)]
    with pytest.raises(SystemExit, match="suite:tasks:count"):
        offline.parse_sets("libero_10:0,7")


def test_newer_decides_whether_a_stage_reruns(tmp_path):
    import os

    a, b = tmp_path / "in", tmp_path / "out"
    a.write_text("x")
    assert not offline.newer([b], [a])  # no output yet
    b.write_text("y")
    os.utime(a, (1, 1))
    assert offline.newer([b], [a])
    os.utime(a, (b.stat().st_mtime + 10,) * 2)  # the input changed after: rerun
    assert not offline.newer([b], [a])


def test_success_table_reads_results_with_intervals(tmp_path):
    path = tmp_path / "moe_libero_object.jsonl"
    lines = [{"type": "header", "protocol": {"suite": "libero_object", "num_experts": 4}}]
    lines += [{"type": "episode", "task_id": t, "trial": i, "variant": "free", "error": None, "success": i < t + 1}
              for t in (0, 1) for i in range(3)]
    lines.append({"type": "episode", "task_id": 0, "trial": 3, "variant": "free", "error": "crash", "success": False})
    path.write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    res = publish.success([("moe", path)])["moe"]["libero_object"]
    assert res["tasks"]["0"]["k"] == 1 and res["tasks"]["0"]["n"] == 3  # the errored episode is not counted
    assert res["pooled"] == {"k": 3, "n": 6, "rate": 0.5, "wilson95": publish.wilson(3, 6)}
