"""experiments/: the recipe's set parsing, its stage skipping, and the Wilson intervals it publishes."""

import json
import shutil

import numpy as np
import pytest

from analysis import proportions
from experiments import offline, publish


def test_wilson_interval_known_values():
    # Wilson 1927 / Agresti & Coull 1998: 0/10 -> [0, 0.2775], 5/10 -> [0.2366, 0.7634], 10/10 -> [0.7225, 1]
    assert proportions.wilson(0, 10) == pytest.approx([0.0, 0.2775], abs=1e-4)
    assert proportions.wilson(5, 10) == pytest.approx([0.2366, 0.7634], abs=1e-4)
    assert proportions.wilson(10, 10) == pytest.approx([0.7225, 1.0], abs=1e-4)
    lo, hi = proportions.wilson(81, 100)
    assert lo < 0.81 < hi and hi - lo < 0.16


def test_sets_parse_and_bad_ones_are_refused():
    assert offline.parse_sets("libero_10:0,7:6;libero_object:all:4") == [
        ("libero_10", "0,7", 6),
        ("libero_object", "all", 4),
    ]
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


def test_a_stages_time_is_on_disk_while_it_runs_and_after_it_fails(tmp_path):
    """A driver killed inside a stage keeps the seconds it ran (stage_seconds.json, summed over sessions)."""
    import time

    path, timing, seen = tmp_path / "stage_seconds.json", {"train": 10.0}, []

    def stage():
        time.sleep(0.35)
        seen.append(json.loads(path.read_text())["train"])  # what a kill now would leave
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError, match="killed"):
        offline.timed("train", timing, path, stage, every=0.1)
    final = json.loads(path.read_text())["train"]
    # written mid-stage, on top of the earlier sessions' 10 s (no tighter bound: load delays the ticker)
    assert 10.0 < seen[0] <= final
    assert final >= 10.35 and not list(tmp_path.glob(".*tmp"))


def test_success_table_reads_results_with_intervals(tmp_path):
    path = tmp_path / "moe_libero_object.jsonl"
    lines = [{"type": "header", "protocol": {"suite": "libero_object", "num_experts": 4}}]
    lines += [
        {"type": "episode", "task_id": t, "trial": i, "variant": "free", "error": None, "success": i < t + 1}
        for t in (0, 1)
        for i in range(3)
    ]
    lines.append(
        {"type": "episode", "task_id": 0, "trial": 3, "variant": "free", "error": "crash", "success": False}
    )
    path.write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    res = publish.success([("moe", path)])["moe"]["libero_object"]
    assert res["tasks"]["0"]["k"] == 1 and res["tasks"]["0"]["n"] == 3  # the errored episode is not counted
    assert res["pooled"] == {"k": 3, "n": 6, "rate": 0.5, "wilson95": proportions.wilson(3, 6)}


def test_learning_curve_reads_kept_policies_and_the_final_evaluation(tmp_path):
    c = offline.RecipeConfig(
        preset="cpu", eval_sets="libero_object:all:10", steps=300, keep_every=100, curve_trials=2
    )

    def results(path, successes):  # successes[t][i]: task t, init state i
        lines = [{"type": "header", "protocol": {"suite": "libero_object"}}]
        lines += [
            {"type": "episode", "task_id": t, "trial": i, "variant": "free", "error": None, "success": ok}
            for t, row in enumerate(successes)
            for i, ok in enumerate(row)
        ]
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("\n".join(json.dumps(x) for x in lines) + "\n")

    for step in (
        100,
        200,
        300,
    ):  # the step-300 snapshot is the final policy: evaluated by `eval`, not `curve`
        (tmp_path / "moe" / "snapshots" / f"step_{step:06d}").mkdir(parents=True)
    jobs = list(offline.curve_jobs(c, tmp_path))
    assert [(j[0], j[3], j[4].name, j[6]) for j in jobs] == [
        ("moe", 2, "curve_moe_step_000100_libero_object.jsonl", []),
        ("moe", 2, "curve_moe_step_000200_libero_object.jsonl", []),
        ("moe", 2, "bf16_moe_libero_object.jsonl", ["--dtype=bf16"]),
        ("dense", 2, "bf16_dense_libero_object.jsonl", ["--dtype=bf16"]),
    ]
    results(jobs[0][4], [[False, False]] * 2)
    results(jobs[1][4], [[True, False], [False, False]])
    results(
        tmp_path / "eval" / "moe_libero_object.jsonl", [[True, True] + [False] * 8, [True] * 10]
    )  # 4/4 on states 0, 1
    curve = publish.learning_curve(c, tmp_path)["moe"]
    assert [(p["step"], p["k"], p["n"]) for p in curve] == [(100, 0, 4), (200, 1, 4), (300, 4, 4)]
    assert curve[1]["wilson95"] == proportions.wilson(1, 4)


def test_bf16_effect_pairs_the_same_episodes(tmp_path):
    c = offline.RecipeConfig(preset="cpu", eval_sets="libero_object:all:10", curve_trials=2)
    for name, rows in (
        ("moe", [[True, False, True], [True, True, True]]),
        ("bf16_moe", [[True, True], [False, True]]),
    ):
        lines = [{"type": "header", "protocol": {"suite": "libero_object"}}]
        lines += [
            {"type": "episode", "task_id": t, "trial": i, "variant": "free", "error": None, "success": ok}
            for t, row in enumerate(rows)
            for i, ok in enumerate(row)
        ]
        (tmp_path / "eval").mkdir(exist_ok=True)
        (tmp_path / "eval" / f"{name}_libero_object.jsonl").write_text(
            "\n".join(json.dumps(x) for x in lines) + "\n"
        )
    e = publish.bf16_effect(c, tmp_path)
    assert list(e) == ["moe"]  # dense was not evaluated in bf16
    assert (e["moe"]["fp32"]["k"], e["moe"]["bf16"]["k"], e["moe"]["fp32"]["n"]) == (3, 3, 4)
    pair = e["moe"]["paired_fp32_first"]  # T0 trial 1: bf16 only; T1 trial 0: fp32 only
    assert (pair["same_outcome"], pair["first_only"], pair["second_only"], pair["both"]) == (2, 1, 1, 2)


def test_paired_outcomes_and_the_exact_mcnemar_p():
    a = {i: i < 9 for i in range(12)}  # 9 successes
    b = {i: i == 0 or i >= 9 for i in range(12)}  # 4 successes, 1 shared with a
    r = proportions.paired(a, b)
    assert (r["episodes"], r["both"], r["first_only"], r["second_only"], r["same_outcome"]) == (
        12,
        1,
        8,
        3,
        1,
    )
    assert r["mcnemar_exact_p"] == pytest.approx(2 * (1 + 11 + 55 + 165) / 2**11)  # 2 P(Bin(11, 1/2) <= 3)
    assert proportions.paired(a, a)["mcnemar_exact_p"] == 1.0  # no discordant pair
    assert proportions.paired({i: i < 10 for i in range(10)}, {i: False for i in range(10)})[
        "mcnemar_exact_p"
    ] == pytest.approx(2 / 1024)


def test_train_command_carries_the_recipes_backbone_and_what_is_trained(tmp_path):
    for preset, train, shift in (
        ("cpu-shift", "all", 0.0625),
        ("cpu", "all", 0.0),
        ("cpu-frozen", "expert", 0.0),
        ("mini", "expert", 0.0),
    ):
        c = offline.RecipeConfig(**{**offline.PRESETS[preset], "preset": preset})
        cmd = offline.train_cmd(c, tmp_path, "dense", 0)
        assert f"--train={train}" in cmd and "--backbone=smolvla-tiny" in cmd and "--num-experts=0" in cmd
        assert f"--random-shift={shift}" in cmd and "--router-sees-action" not in cmd
    c = offline.RecipeConfig(**{**offline.PRESETS["cpu-long-sees"], "preset": "cpu-long-sees"})
    assert "--router-sees-action" in offline.train_cmd(c, tmp_path, "moe", 4)  # the MoE's router only
    assert "--router-sees-action" not in offline.train_cmd(c, tmp_path, "dense", 0)
    c = offline.RecipeConfig(**{**offline.PRESETS["cpu-long-state"], "preset": "cpu-long-state"})
    assert "--router-input=state" in offline.train_cmd(c, tmp_path, "moe", 4)
    assert not any(a.startswith("--router") for a in offline.train_cmd(c, tmp_path, "dense", 0))
    assert "--balance-suites" not in offline.train_cmd(c, tmp_path, "moe", 4)
    c = offline.RecipeConfig(**{**offline.PRESETS["cpu-long-state-bal"], "preset": "cpu-long-state-bal"})
    assert all(
        "--balance-suites" in offline.train_cmd(c, tmp_path, n, e) for n, e in (("moe", 4), ("dense", 0))
    )  # both


def test_the_specialisation_target_counts_the_issues_baselines_only():
    margin = lambda lo: {"ami_diff": 0.1, "ci": [lo, 0.2], "beats": lo > 0}
    null = lambda p, mean: {"p": p, "mean": mean, "excess": 0.3 - mean}
    m = {
        "ami": 0.3,
        "ami_ci": [0.2, 0.4],
        "null_circular_shift": null(0.001, 0.01),
        "null_task_swap": null(0.001, 0.1),
        "cmi_given_time": {"value": 0.3, "ci": [0.2, 0.4], "null_task_swap": null(0.001, 0.04)},
        "margin_over": {b: margin(0.01) for b in ("time_quantile", "state_kmeans", "dense_kmeans")}
        | {"init_router": margin(-0.1), "action_kmeans": margin(-0.1)},
    }  # reported, not targets
    g = {"scores": {"moe": m}, "episodes": 30, "chunks": 300, "meets_size_target": True}
    assert publish.specialisation(g)["reached"]
    m["margin_over"]["state_kmeans"] = margin(-0.01)
    assert not publish.specialisation(g)["reached"]
    del m["margin_over"]["state_kmeans"]  # not computed: not reached
    assert not publish.specialisation(g)["reached"]
    m["margin_over"]["state_kmeans"] = margin(0.01)
    m["cmi_given_time"]["null_task_swap"]["mean"] = 0.25  # the CMI's interval reaches below its null's mean
    assert not publish.specialisation(g)["reached"]
    assert "one-sided (upper tail)" in publish.specialisation(g)["p_rule"]


def test_wilson_uses_the_exact_normal_quantile():
    from statistics import NormalDist

    assert proportions.Z95 == pytest.approx(NormalDist().inv_cdf(0.975), abs=1e-15)
    exact = proportions.wilson(51, 100, z=NormalDist().inv_cdf(0.975))
    assert proportions.wilson(51, 100) == pytest.approx(exact, abs=1e-15)
    assert proportions.wilson(51, 100) != proportions.wilson(51, 100, z=1.96)


def test_competence_is_judged_on_intervals():
    """Issue 32's numbers: 51/100 does not show >= 50% (lower bound 41.3%, one-sided p = 0.46); the re-run's
    MoE 61 vs dense 64 (both 46, MoE only 15, dense only 18) has the paired interval [-14, +8]: not within
    10 points."""
    cell = lambda k, n: proportions.cell([True] * k + [False] * (n - k))
    pair = {
        "episodes": 100,
        "difference": -0.03,
        "difference_ci95_newcombe": proportions.paired_difference_ci(46, 15, 18, 21),
    }
    c = publish.competence(cell(51, 100), cell(47, 100), pair)
    assert not c["moe_rate_test"]["reached"]
    assert c["moe_rate_test"]["p_one_sided_binomial"] == pytest.approx(0.460, abs=1e-3)
    assert c["moe_minus_dense"]["ci95"] == pytest.approx([-0.140, 0.081], abs=1e-3)
    assert not c["moe_minus_dense"]["non_inferior"]
    assert publish.competence(cell(61, 100), None, None)["moe_rate_test"]["reached"]  # lower bound 51.2%
    t = publish.targets(
        {
            "moe": {"libero_object": {"pooled": cell(61, 100)}},
            "dense": {"libero_object": {"pooled": cell(64, 100)}},
        },
        None,
        None,
        {"libero_object": pair},
    )["competence"]
    assert t["reached_50pct_over_100_episodes"] and not t["moe_within_10_points_of_dense"]
    a = {i: i < 61 for i in range(100)}  # paired() carries it: 46 both, 15 first only, 18 second only
    b = {i: i < 46 or 61 <= i < 79 for i in range(100)}
    r = proportions.paired(a, b)
    assert (r["both"], r["first_only"], r["second_only"]) == (46, 15, 18)
    assert r["difference"] == pytest.approx(-0.03)
    assert r["difference_ci95_newcombe"] == pair["difference_ci95_newcombe"]


def test_the_paired_interval_covers_at_about_95_percent():
    """Newcombe's method 10 on 100 pairs (success 0.6 and 0.63, discordant 0.33): coverage of the true
    difference over 2000 simulated tables near 95%; the same interval with phi = 0 (unpaired) is wider."""
    rng = np.random.default_rng(0)
    probs = [0.45, 0.15, 0.18, 0.22]  # both, first only, second only, neither: p1 - p2 = -0.03
    tables = rng.multinomial(100, probs, size=2000)
    cis = np.array([proportions.paired_difference_ci(*t) for t in tables])
    cover = ((cis[:, 0] <= -0.03) & (-0.03 <= cis[:, 1])).mean()
    print(f"paired 95% interval coverage at 100 pairs: {cover:.3f}")
    assert 0.93 <= cover <= 0.97
    # no discordant pair at p1 = p2 = 1/2: phi = 1 and a zero-width interval (the docstring says so)
    assert proportions.paired_difference_ci(50, 0, 0, 50) == pytest.approx([0.0, 0.0], abs=1e-9)
    assert proportions.paired_difference_ci(0, 0, 0, 0) == [-1.0, 1.0]


def test_episodes_a_claim_needs():
    """Power: the first n at which a true rate clears the Wilson lower bound >= 50% w.p. 0.8, checked by
    simulation; and the normal-approximation pairs for non-inferiority at -10 points."""
    n = proportions.episodes_for_rate(0.6)
    assert proportions.rate_power(n, 0.6) >= 0.8
    assert all(proportions.rate_power(m, 0.6) < 0.8 for m in range(1, n))
    rng = np.random.default_rng(0)
    k = rng.binomial(n, 0.6, size=20000)
    simulated = np.mean([proportions.wilson(int(x), n)[0] >= 0.5 for x in k])
    assert simulated == pytest.approx(proportions.rate_power(n, 0.6), abs=0.01)
    assert proportions.episodes_for_rate(0.5) is None and proportions.rate_power(500, 0.563) >= 0.8
    pairs = proportions.episodes_for_paired_margin(0.0, 0.33)
    assert 240 <= pairs <= 280  # (1.96 + 0.84)^2 0.33 / 0.1^2 = 259
    assert proportions.episodes_for_paired_margin(-0.10, 0.33) is None
    need = lambda difference: proportions.episodes_for_paired_margin(difference, 0.33)
    assert need(-0.03) > 500 > need(-0.02)  # 500 pairs show -10 at 80% power down to a true -2.8 points


def test_every_published_record_from_uncommitted_code_says_so_in_its_name():
    """experiments/results/: a results.json whose commit has uncommitted changes lives in a *_dirty folder,
    and only such a one does (the rule publish.record_suffix keeps for new records, held for the old)."""
    records = sorted(publish.RESULTS.glob("*/results.json"))
    assert len(records) >= 10
    for f in records:
        dirty = "uncommitted" in json.loads(f.read_text())["commit"]
        assert dirty == f.parent.name.endswith("_dirty"), f


def test_publishing_refuses_a_dirty_tree_unless_allowed(tmp_path, monkeypatch):
    import subprocess

    run = lambda *a: subprocess.run(["git", *a], cwd=tmp_path, check=True, capture_output=True)
    run("init", "-q")
    (tmp_path / "f.py").write_text("x = 1\n")
    run("add", "f.py")
    run("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "one")
    monkeypatch.setattr(publish, "ROOT", tmp_path)
    assert publish.record_suffix(False) == "" and "+" not in publish.git_commit()
    (tmp_path / "f.py").write_text("x = 2\n")  # an uncommitted change to a tracked file
    with pytest.raises(SystemExit, match="uncommitted changes"):
        publish.record_suffix(False)
    assert publish.record_suffix(True) == "_dirty" and publish.git_commit().endswith("+uncommitted changes")
    c = offline.RecipeConfig(preset="cpu-long", seed=0, allow_dirty=False)
    with pytest.raises(SystemExit, match="uncommitted changes"):  # the stage stops before writing anything
        publish.publish(c, tmp_path / "run", [], {})
    ran = []
    monkeypatch.setitem(offline.STAGES, "demos", lambda *a: ran.append("demos"))
    with pytest.raises(SystemExit, match="uncommitted changes"):  # the recipe refuses before its first stage
        offline.main([f"--out={tmp_path / 'run'}", "--stages=demos,publish"])
    assert ran == []
    offline.main([f"--out={tmp_path / 'run'}", "--stages=demos,publish", "--publish=false"])
    assert ran == ["demos"]  # nothing to publish: no check


def test_publish_reads_the_held_out_and_the_test_set_alignment(tmp_path):
    from analysis import alignment as al
    from test_alignment import write_tiny_demos

    ds = write_tiny_demos(
        tmp_path / "ds", sources=["libero_10_task00_seed0000500", "libero_10_task07_seed0000500"]
    )
    report = al.align(
        al.AlignConfig(
            policy="smolvla-tiny",
            num_experts=4,
            dataset=str(ds),
            val_fraction=1.0,
            n_action_steps=4,
            batch_size=4,
            out=str(tmp_path / "out"),
            device="cpu",
            permutations=20,
            bootstrap=20,
        )
    )
    t = publish.targets({}, report, report)
    assert set(t) == {"competence", "specialisation_libero_10", "specialisation_libero_10_test_set"}
    assert t["specialisation_libero_10_test_set"]["size"] == {
        "episodes": 2,
        "chunks": 6,
        "meets_300_chunks_30_episodes": False,
    }
    doc = {
        "preset": "x",
        "command": "c",
        "commit": "0",
        "success": {},
        "alignment": publish.condensed(report),
        "alignment_test_set": publish.condensed(None),
    }
    assert "Alignment, held-out, group `libero_10` (2 episodes, 6 chunks)" in publish.table_md(doc)
    assert "test set" not in publish.table_md(doc)
    doc["alignment_test_set"] = publish.condensed(report)
    assert (
        "Alignment, test set (recorded apart), group `libero_10` (2 episodes, 6 chunks)"
        in publish.table_md(doc)
    )
    assert "the router picks the oracle's expert for" in publish.table_md(
        doc
    )  # alignment's forced-expert losses
    assert "oracle" in doc["alignment"]["summary"]["libero_10"]


def test_publish_commits_the_routed_chunks_beside_the_numbers(tmp_path, monkeypatch):
    """The results folder gets each alignment's chunks.npz, so a changed statistic re-scores the run."""
    from analysis import alignment as al
    from test_alignment import write_tiny_demos

    ds = write_tiny_demos(tmp_path / "ds", sources=["libero_10_task00_seed0", "libero_10_task07_seed0"])
    run = tmp_path / "run"
    cfg = dict(dataset=str(ds), val_fraction=1.0, n_action_steps=4, device="cpu", out=str(run / "alignment"))
    al.align(al.AlignConfig(policy="smolvla-tiny", permutations=5, bootstrap=5, oracle_draws=0, **cfg))
    shutil.copytree(run / "alignment", run / "alignment_test")  # the test set's folder: the same layout
    monkeypatch.setattr(publish, "ROOT", tmp_path)
    monkeypatch.setattr(publish, "RESULTS", tmp_path / "results")
    monkeypatch.setattr(publish, "git_commit", lambda: "0" * 40)
    monkeypatch.setattr(publish, "record_suffix", lambda allow_dirty: "")  # a clean tree
    doc = publish.publish(offline.RecipeConfig(preset="cpu-long"), run, [], {})
    assert doc["routed_chunks"] == {
        "alignment": "results/cpu-long/chunks_heldout.npz",
        "alignment_test": "results/cpu-long/chunks_test.npz",
    }
    again = al.align(
        al.AlignConfig(
            chunks=str(tmp_path / doc["routed_chunks"]["alignment_test"]), out=str(tmp_path / "re")
        )
    )
    assert (
        again["summary"]["libero_10"]["moe"]["ami"]
        == doc["alignment_test_set"]["summary"]["libero_10"]["moe"]["ami"]
    )


def test_bf16_trials_widens_the_bf16_evaluation_and_its_pairing_alone(tmp_path):
    """bf16_trials: the final policy's bf16 episodes (and their pairing) grow; the kept policies' curve does
    not."""
    c = offline.RecipeConfig(
        preset="cpu",
        eval_sets="libero_object:all:10",
        steps=300,
        keep_every=100,
        curve_trials=2,
        bf16_trials=3,
    )
    (tmp_path / "moe" / "snapshots" / "step_000100").mkdir(parents=True)
    jobs = list(offline.curve_jobs(c, tmp_path))
    assert [(j[4].name, j[3]) for j in jobs] == [
        ("curve_moe_step_000100_libero_object.jsonl", 2),
        ("bf16_moe_libero_object.jsonl", 3),
        ("bf16_dense_libero_object.jsonl", 3),
    ]
    for name, rows in (("moe", [[True, False, True, True]]), ("bf16_moe", [[True, False, False]])):
        lines = [{"type": "header", "protocol": {"suite": "libero_object"}}]
        lines += [
            {"type": "episode", "task_id": 0, "trial": i, "variant": "free", "error": None, "success": ok}
            for i, ok in enumerate(rows[0])
        ]
        (tmp_path / "eval").mkdir(exist_ok=True)
        (tmp_path / "eval" / f"{name}_libero_object.jsonl").write_text(
            "\n".join(json.dumps(x) for x in lines) + "\n"
        )
    e = publish.bf16_effect(c, tmp_path)["moe"]  # init states 0..2: fp32 2/3, bf16 1/3
    assert (e["fp32"]["k"], e["fp32"]["n"], e["bf16"]["k"]) == (2, 3, 1) and e["paired_fp32_first"][
        "first_only"
    ] == 1
