"""analysis/analyze.py on hand-written results files whose frequencies, roles and success rates are known."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from analysis import analyze
from conftest import colour_pixels

ROOT = Path(__file__).resolve().parents[1]

# chunks per task (libero_10, E = 4): E0 reusable (0.5 on T0-T2), E1 task-specific (0.8 on T3),
# E2 everywhere, E3 largely unused (1 of 40 decisions on T0)
ROUTES = {
    0: [0] * 20 + [2] * 19 + [3],
    1: [0] * 20 + [2] * 20,
    2: [0] * 20 + [2] * 20,
    3: [1] * 32 + [2] * 8,
    4: [2] * 40,
}


def header(num_experts, policy):
    return {
        "type": "header",
        "versions": {},
        "protocol": {
            "suite": "libero_10",
            "num_experts": num_experts,
            "top_k": 1,
            "policy": policy,
            "n_action_steps": 10,
        },
    }


def episode(task, trial, experts, success, variant="free", forced=(), error=None):
    chunks = [
        {"chunk": i, "t": 10 * i, "forced": i in forced, "expert": e, "experts": None if e is None else [e]}
        for i, e in enumerate(experts)
    ]
    return {
        "type": "episode",
        "suite": "libero_10",
        "task_id": task,
        "trial": trial,
        "variant": variant,
        "chunks": chunks,
        "steps": 10 * len(experts),
        "success": success,
        "error": error,
    }


def write(path, lines):
    path.write_text(
        "".join(json.dumps(x) + "\n" for x in lines) + '{"type": "episode", "torn'
    )  # a killed run
    return str(path)


def make_runs(tmp_path):
    moe = [header(4, "runs/moe/ckpt")] + [episode(t, 0, r, success=t % 2 == 0) for t, r in ROUTES.items()]
    moe += [
        episode(0, 0, [3] * 40, success=False, variant="forced", forced=range(40)),  # excluded: forced
        episode(1, 1, [3] * 40, success=True, error="Traceback: boom"),
    ]  # excluded: error
    dense = [header(0, "runs/dense/ckpt")] + [
        episode(t, i, [None] * 5, success=i == 0) for t in ROUTES for i in (0, 1)
    ]
    return write(tmp_path / "moe.jsonl", moe), write(tmp_path / "dense.jsonl", dense)


def test_frequency_roles_and_success_table(tmp_path):
    moe, dense = make_runs(tmp_path)
    cfg = analyze.AnalyzeConfig(results=f"{moe},{dense}", out_dir=str(tmp_path / "out"))
    summary = analyze.analyze(cfg)
    run = summary["runs"][0]
    freq = np.array(run["frequency"])
    expected = np.array(
        [[0.5, 0, 0.475, 0.025], [0.5, 0, 0.5, 0], [0.5, 0, 0.5, 0], [0, 0.8, 0.2, 0], [0, 0, 1, 0]]
    )
    np.testing.assert_allclose(freq, expected)  # forced chunks and errored episodes left out
    roles = {r["expert"]: r for r in run["roles"]}
    assert [roles[e]["role"] for e in range(4)] == ["reusable", "task-specific", "reusable", "largely unused"]
    assert roles[0]["fires_on_tasks"] == [0, 1, 2] and roles[1]["fires_on_tasks"] == [3]
    table = summary["success_table"]
    assert "| libero_10 | T0 | 100.0 (1/1) | 50.0 (1/2) |" in table
    assert "| libero_10 | T1 | 0.0 (0/1) | 50.0 (1/2) |" in table
    assert "| **libero_10** | all | **60.0 (3/5)** | **50.0 (5/10)** |" in table
    (pair,) = run["manual_routing"]
    assert pair["task_id"] == 0 and pair["forced_expert"] == [3] and pair["router_chose"] == ROUTES[0]
    md = (tmp_path / "out" / "summary.md").read_text()
    assert "1/4 experts largely unused" in md and "2 reusable" in md
    # the figures by content: the heatmap's colours are the frequencies, the timelines' bar areas the routes
    import matplotlib

    viridis = matplotlib.colormaps["viridis"]  # vmax = 1 here
    half, one, p8 = (colour_pixels(run["frequency_png"], viridis(v)) for v in (0.5, 1.0, 0.8))
    assert 4 < half[0] / one[0] < 6 and 0.8 < p8[0] / one[0] < 1.25  # five cells at 0.5, one at 1 and at 0.8
    assert one[1][0] > p8[1][0] and one[1][1] > p8[1][1]  # T4/E2 is right of and below T3/E1
    area = {e: colour_pixels(run["timelines_png"], analyze.expert_color(e))[0] for e in range(4)}
    assert area[2] > area[0] > area[1] > 0 and area[3] > 0  # E2 107 chunks, E0 60, E1 32; E3 the forced run
    assert Path(summary["runs"][1]["timelines_png"]).exists() and "frequency_png" not in summary["runs"][1]


def test_timelines_pair_forced_rollouts_with_their_free_twin(tmp_path):
    _, episodes = analyze.load(make_runs(tmp_path)[0])
    rows = analyze.pick_timelines(episodes, per_task=1)
    keys = [(e["task_id"], e["trial"], e["variant"]) for e in rows]
    assert keys[:2] == [(0, 0, "free"), (0, 0, "forced")] and len(keys) == 6  # 5 tasks + the forced twin
    assert analyze.ranges([1, 2, 3, 7]) == "1-3,7"


def test_imports_nothing_of_the_model():
    code = (
        "import sys, analysis.analyze; bad = {'torch', 'policy', 'transformers'} & set(sys.modules); "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)


def test_an_expert_id_beyond_the_headers_experts_is_refused(tmp_path):
    """A chunk routed to expert 4 of a 4-expert run (or any expert of a dense one) is not that run's file."""
    import pytest

    for num_experts, expert in ((4, 4), (4, -2), (0, 0)):
        path = write(
            tmp_path / f"bad{num_experts}{expert}.jsonl",
            [header(num_experts, "p"), episode(0, 0, [expert], True)],
        )
        with pytest.raises(
            SystemExit, match=f"expert {expert}, but the header says num_experts={num_experts}"
        ):
            analyze.load(path)
    analyze.load(write(tmp_path / "good.jsonl", [header(4, "p"), episode(0, 0, [0, 3, None], True)]))


def test_the_frequency_figure_keeps_a_long_title_inside_it(tmp_path):
    """A title longer than the figure is wrapped, not clipped (quickstart_frequency.png's was cut)."""
    import matplotlib.pyplot as plt

    seen = []
    real = plt.Figure.savefig
    plt.Figure.savefig = lambda fig, *a, **k: (seen.append(fig.axes[0].get_title()), real(fig, *a, **k))[1]
    try:
        title = "expert selection frequency per task, preset cpu-long seed 0, held-out demonstrations"
        analyze.plot_frequency(
            np.full((2, 4), 0.25), [("libero_10", 0), ("libero_10", 1)], [8, 8], tmp_path / "f.png", title
        )
    finally:
        plt.Figure.savefig = real
    assert "\n" in seen[0] and seen[0].replace("\n", " ") == title
