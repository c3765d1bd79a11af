"""analysis/alignment.py, analysis/skill_chunks.py and analysis/mutual_information.py: the metrics on
hand-made assignments, and the router run on a tiny synthetic dataset."""

import itertools
import json

import numpy as np
import pytest

from analysis import alignment as al
from analysis import skill_chunks as chunks
from analysis import mutual_information as inf


def test_contingency_counts_pairs():
    t = inf.contingency([0, 0, 1, 2, 2, 2], [1, 1, 0, 0, 2, 2], num_experts=4, num_skills=3)
    np.testing.assert_array_equal(t, [[0, 2, 0], [1, 0, 0], [1, 0, 2], [0, 0, 0]])
    # purity: experts' majorities 2 + 1 + 2 of 6; inverse purity: skills' majorities 1 + 2 + 2 of 6
    assert inf.purity(t) == pytest.approx(5 / 6)
    assert inf.inverse_purity(t) == pytest.approx(5 / 6)


def test_perfect_alignment_gives_nmi_one_under_any_relabelling():
    skills = np.repeat(np.arange(5), 40)
    experts = np.array([3, 0, 4, 1, 2])[skills]  # a permutation of the labels: still perfect
    t = inf.contingency(experts, skills)
    assert inf.nmi(t) == pytest.approx(1.0)
    assert inf.purity(t) == 1.0 and inf.inverse_purity(t) == 1.0


def test_independent_assignment_gives_nmi_about_zero():
    rng = np.random.default_rng(0)
    t = inf.contingency(rng.integers(8, size=50_000), rng.integers(7, size=50_000))
    assert inf.nmi(t) < 0.002
    # half the chunks aligned, half random: strictly between the two
    skills = rng.integers(4, size=4000)
    experts = np.where(rng.random(4000) < 0.5, skills, rng.integers(4, size=4000))
    assert 0.1 < inf.nmi(inf.contingency(experts, skills)) < 0.9


def test_nmi_on_a_hand_built_table():
    """[[2, 0], [1, 1]]: P(E) = (1/2, 1/2), P(S) = (3/4, 1/4); I and the entropies written out in nats."""
    ln = np.log
    mi = 0.5 * ln(0.5 / (0.5 * 0.75)) + 0.25 * ln(0.25 / (0.5 * 0.75)) + 0.25 * ln(0.25 / (0.5 * 0.25))
    h_e, h_s = ln(2), -(0.75 * ln(0.75) + 0.25 * ln(0.25))
    assert al.nmi([[2, 0], [1, 1]]) == pytest.approx(mi / ((h_e + h_s) / 2), rel=1e-12)
    assert al.nmi([[1, 1], [2, 0]]) == al.nmi([[0, 2], [1, 1]]) == al.nmi([[2, 0], [1, 1]])  # label-free
    assert al.nmi([[20, 0], [10, 10]]) == pytest.approx(al.nmi([[2, 0], [1, 1]]))  # counts scale away


def test_contingency_figure_shows_the_table(tmp_path):
    """The heatmap's colours are P(expert | skill): read back from the PNG, cell by cell."""
    from conftest import colour_pixels

    table = np.array([[4, 0, 1], [0, 2, 3], [0, 0, 0]])  # P(e | s) = [[1, 0, .25], [0, 1, .75], [0, 0, 0]]
    al.plot_contingency(table, ["reach", "grasp", "lift", "unused skill"], tmp_path / "c.png", "title")
    import matplotlib

    viridis = matplotlib.colormaps["viridis"]
    full, quarter, three_q = (colour_pixels(tmp_path / "c.png", viridis(v)) for v in (1.0, 0.25, 0.75))
    assert full[0] > 0 and quarter[0] > 0 and three_q[0] > 0
    assert 1.5 < full[0] / quarter[0] < 2.5  # two cells at 1, one at 0.25 (text labels aside)
    assert quarter[1][0] == pytest.approx(three_q[1][0], abs=3)  # the same column (skill "lift") ...
    assert quarter[1][1] < three_q[1][1]  # ... E0 above E1


def test_nmi_edge_cases():
    assert inf.nmi([[5]]) == 1.0  # one expert, one skill
    assert inf.nmi([[3, 4, 5]]) == 0.0  # one expert for three skills tells nothing
    with pytest.raises(ValueError):
        inf.nmi([[0, 0]])


def test_kmeans_separates_clusters():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(0, 0.1, (30, 3)), rng.normal(5, 0.1, (30, 3))])
    labels = inf.kmeans(x, 2)
    assert len(set(labels[:30])) == 1 and len(set(labels[30:])) == 1 and labels[0] != labels[-1]


def test_kmeans_keeps_the_lowest_inertia_of_its_restarts():
    """Six overlapping blobs: one k-means++ start often stops in a poor local minimum (inertia up to 2x);
    the best of 10 lands within 1% of the best single start seen over 20 seeds, at every seed."""
    rng = np.random.default_rng(0)
    x = np.concatenate(
        [c + rng.normal(0, 0.6, (n, 2)) for c, n in zip(rng.uniform(-3, 3, (6, 2)), [60, 10, 40, 15, 30, 50])]
    )
    inertia = lambda labels: sum(
        ((x[labels == j] - x[labels == j].mean(0)) ** 2).sum() for j in np.unique(labels)
    )
    single = [inertia(inf.kmeans(x, 6, s, restarts=1)) for s in range(20)]
    assert max(single) > 1.3 * min(single)  # the trap is real
    assert all(inertia(inf.kmeans(x, 6, s)) <= 1.01 * min(single) for s in range(5))


def test_nmi_and_ami_of_a_hand_built_table():
    t = np.array([[2, 0], [1, 1]])  # N = 4: P = [[1/2, 0], [1/4, 1/4]], P(e) = (1/2, 1/2), P(s) = (3/4, 1/4)
    mi = (
        0.5 * np.log(0.5 / (0.5 * 0.75))
        + 0.25 * np.log(0.25 / (0.5 * 0.75))
        + 0.25 * np.log(0.25 / (0.5 * 0.25))
    )
    he, hs = np.log(2), -(0.75 * np.log(0.75) + 0.25 * np.log(0.25))
    assert inf.mutual_info(t) == pytest.approx(mi)
    assert inf.nmi(t) == pytest.approx(mi / ((he + hs) / 2))
    # E[I]: with row 0 = {2 chunks}, the table is [[2,0],[1,1]] w.p. 1/2 (both skill-0 picks, 3 of 6 pairs)
    # or [[1,1],[2,0]] w.p. 1/2: both have the same I, so E[I] = I and AMI = 0
    assert inf.expected_mutual_info(t) == pytest.approx(mi)
    assert inf.ami(t) == pytest.approx(0.0, abs=1e-9)


def test_ami_matches_sklearn_documented_values():
    """sklearn's test_adjusted_mutual_info_score: MI 0.41022, EMI 0.15042, AMI 0.27821 (arithmetic)."""
    a = np.array([1, 1, 1, 1, 1, 1, 2, 2, 2, 2, 2, 2, 3, 3, 3, 3, 3]) - 1
    b = np.array([1, 1, 1, 1, 2, 1, 2, 2, 2, 2, 3, 1, 3, 3, 3, 2, 2]) - 1
    t = inf.contingency(a, b)
    assert inf.mutual_info(t) == pytest.approx(0.41022, abs=5e-6)
    assert inf.expected_mutual_info(t) == pytest.approx(0.15042, abs=5e-6)
    assert inf.ami(t) == pytest.approx(0.27821, abs=5e-6)
    assert inf.ami(inf.contingency(np.tile(a, 110), np.tile(b, 110))) == pytest.approx(0.38, abs=5e-3)
    assert inf.ami(inf.contingency([0, 0, 1, 1], [1, 1, 2, 2])) == 1.0
    assert inf.ami(inf.contingency([0, 0, 0, 0], [0, 1, 2, 3])) == 0.0


def test_expected_mi_is_the_mean_over_all_pairings():
    """The hypergeometric E[I] equals the exact average of I over every permutation of one labelling."""
    experts, skills = np.array([0, 0, 0, 1, 1, 2, 2]), np.array([0, 0, 1, 1, 1, 1, 2])
    mis = [inf.mutual_info(inf.contingency(np.array(p), skills)) for p in itertools.permutations(experts)]
    assert inf.expected_mutual_info(inf.contingency(experts, skills)) == pytest.approx(np.mean(mis), rel=1e-9)


def test_chunk_label_is_the_majority_over_executed_frames():
    skill = np.array([0, 0, 1, 1, 1, 2, 2, 2, 2, 3])
    episode = np.array([0, 0, 0, 0, 0, 0, 0, 0, 1, 1])
    labels, crosses = chunks.chunk_labels(skill, episode, [0, 4, 8], 4)
    # frames 0-3: 0 0 1 1 (tie: lowest id); 4-7: 1 2 2 2; 8-9 (episode 1 ends the chunk): 2 3
    assert labels.tolist() == [0, 2, 2] and crosses.tolist() == [True, True, True]
    labels, crosses = chunks.chunk_labels(skill, episode, [5], 3)
    assert labels.tolist() == [2] and crosses.tolist() == [False]


def test_chunk_actions_are_the_executed_frames_of_its_own_episode():
    action = np.arange(10.0)[:, None] * [1.0, -1.0]  # (10, 2): row r = (r, -r)
    episode = np.array([3, 3, 3, 3, 1, 1, 1, 1, 1, 1])  # ids need not be sorted, only contiguous
    got = chunks.chunk_actions(action, episode, np.array([0, 2, 8]), 3)
    # rows 0-2; 2-3 then episode 3's last row repeated; 8-9 then row 9 repeated
    assert got[:, ::2].tolist() == [[0, 1, 2], [2, 3, 3], [8, 9, 9]] and (got[:, 1::2] == -got[:, ::2]).all()


def two_object_episodes(rng, n_episodes=30, tasks=2):
    """Skill sequences as in libero_10's two-object tasks: the same 4 skills twice, durations random,
    so a skill's time in the episode varies. -> Chunks with 4 time bins."""
    skill, episode, task, frame, length = [], [], [], [], []
    for e in range(n_episodes):
        durations = rng.integers(2, 9, size=8)
        s = np.repeat(np.tile(np.arange(4), 2), durations)
        skill += s.tolist()
        episode += [e] * len(s)
        task += [e % tasks] * len(s)
        frame += list(range(len(s)))
        length += [len(s)] * len(s)
    return chunks.Chunks(skill, episode, task, frame, length, bins=4)


def test_null_of_a_random_assignment_gives_uniform_p():
    rng = np.random.default_rng(0)
    ch = two_object_episodes(rng, n_episodes=10)
    ps = []
    for _ in range(150):
        labels = rng.integers(4, size=len(ch))
        t = inf.contingency(labels, ch.skill, 4, 4)
        null = [inf.ami(inf.contingency(labels[ch.circular_shifts(rng)], ch.skill, 4, 4)) for _ in range(49)]
        ps.append(inf.null_summary(inf.ami(t), null)["p"])
    ps = np.array(ps)
    assert 0.42 < ps.mean() < 0.58  # uniform on {1/50, ..., 1}: mean 0.51
    assert 0.04 < (ps <= 0.1).mean() < 0.18  # P(p <= 0.1) = 0.1


def test_skill_aligned_router_passes_nulls_and_a_clock_has_no_conditional_mi():
    rng = np.random.default_rng(1)
    ch = two_object_episodes(rng)
    cfg = al.AlignConfig(permutations=300, bootstrap=200, seed=0)
    out = al.score_group(ch, {"moe": np.array([2, 0, 3, 1])[ch.skill], "time_quantile": ch.tbin}, 4, 4, cfg)
    moe, clock = out["moe"], out["time_quantile"]
    assert moe["ami"] == pytest.approx(1.0)
    assert moe["null_circular_shift"]["p"] < 0.01 and moe["null_task_swap"]["p"] < 0.01
    assert moe["null_circular_shift"]["p95"] < 0.5
    assert moe["cmi_given_time"]["ci"][0] > 0.1 and moe["cmi_given_time"]["null_task_swap"]["p"] < 0.01
    assert moe["margin_over"]["time_quantile"]["beats"] and moe["ami_ci"][0] > 0.99
    assert clock["cmi_given_time"]["value"] == pytest.approx(0.0, abs=1e-12)  # a function of the bin
    assert clock["ami"] > 0.05  # the clock does carry skill (skills come in order) ...
    assert clock["null_task_swap"]["p"] > 0.05  # ... but no more than the same task's phase
    assert moe["nmi_task"] < 0.05  # one skill per expert on both tasks: not a task expert
    assert "cmi_given_state" not in moe  # no state clustering among the assignments: nothing to condition on


def test_conditioning_on_the_state_clusters_keeps_only_what_they_miss():
    """I(labels; skill | state cluster): 0 for labels the clusters determine, > 0 (beyond its null) for finer
    ones."""
    ch = two_object_episodes(np.random.default_rng(1))
    coarse = ch.skill // 2  # "state clusters" that see skill pairs only
    out = al.score_group(
        ch,
        {"moe": ch.skill, "state_kmeans": coarse, "coarser": coarse % 2},
        4,
        4,
        al.AlignConfig(permutations=200, bootstrap=100, seed=0),
    )
    assert out["state_kmeans"]["cmi_given_state"]["value"] == pytest.approx(0.0, abs=1e-12)
    assert out["coarser"]["cmi_given_state"]["value"] == pytest.approx(
        0.0, abs=1e-12
    )  # a function of the cluster
    fine = out["moe"]["cmi_given_state"]
    assert fine["value"] == pytest.approx(np.log(2), abs=0.05) and fine["null_task_swap"]["p"] < 0.01
    assert al.summarise(out["moe"])["cmi_state"] == fine["value"]


def test_held_out_episodes_come_from_the_run_and_a_mismatch_is_refused(tmp_path):
    from data.lerobot_dataset import LeRobotDataset

    ds_path = write_tiny_demos(tmp_path / "ds", episodes=3)
    ds = LeRobotDataset(ds_path)
    ckpt = tmp_path / "run" / "ckpt"
    ckpt.mkdir(parents=True)
    split = {
        "dataset": str(ds_path),
        "val_fraction": 0.3,
        "seed": 0,
        "episodes": 3,
        "fingerprint": ds.fingerprint(),
        "train_episodes": [0, 2],
        "val_episodes": [1],
    }
    (tmp_path / "run" / "split.json").write_text(json.dumps(split))
    cfg = al.AlignConfig(policy=str(ckpt), dataset=str(ds_path))
    assert al.held_out_episodes(cfg, ds)[0] == [1]
    assert al.held_out_episodes(al.AlignConfig(policy=str(ckpt), dataset=str(ds_path), episodes="train"), ds)[
        0
    ] == [0, 2]
    snapshot = tmp_path / "run" / "snapshots" / "step_000100"  # train.py --keep-every: the run's split too
    snapshot.mkdir(parents=True)
    assert al.held_out_episodes(al.AlignConfig(policy=str(snapshot), dataset=str(ds_path)), ds)[0] == [1]
    with pytest.raises(SystemExit, match="differs from the run"):
        al.held_out_episodes(al.AlignConfig(policy=str(ckpt), dataset=str(ds_path), val_fraction=0.5), ds)
    other = LeRobotDataset(write_tiny_demos(tmp_path / "other", episodes=4))
    with pytest.raises(SystemExit, match="not the dataset"):
        al.held_out_episodes(cfg, other)
    (tmp_path / "run" / "split.json").unlink()
    with pytest.raises(SystemExit, match="split.json not found"):
        al.held_out_episodes(cfg, ds)


def test_a_test_set_is_scored_whole_only_when_it_shares_no_episode_with_training(tmp_path):
    from data.lerobot_dataset import LeRobotDataset

    train = write_tiny_demos(tmp_path / "train", episodes=3, sources=["t00_seed0", "t00_seed1", "t01_seed0"])
    ckpt = tmp_path / "run" / "ckpt"
    ckpt.mkdir(parents=True)
    split = {
        "dataset": str(train),
        "val_fraction": 0.3,
        "seed": 0,
        "episodes": 3,
        "fingerprint": LeRobotDataset(train).fingerprint(),
        "train_episodes": [0, 2],
        "val_episodes": [1],
    }
    (tmp_path / "run" / "split.json").write_text(json.dumps(split))
    cfg = lambda path: al.AlignConfig(policy=str(ckpt), dataset=str(path), episodes="test")
    test = LeRobotDataset(
        write_tiny_demos(tmp_path / "test", episodes=2, sources=["t00_seed500", "t01_seed500"])
    )
    ids, info = al.held_out_episodes(cfg(test.root), test)
    assert (
        ids == [0, 1]
        and info["shared_episodes"] == 0
        and info["training_fingerprint"] == split["fingerprint"]
    )
    overlap = LeRobotDataset(
        write_tiny_demos(tmp_path / "overlap", episodes=2, sources=["t00_seed500", "t00_seed1"])
    )
    with pytest.raises(SystemExit, match="1 episodes of this dataset are in the training dataset"):
        al.held_out_episodes(cfg(overlap.root), overlap)
    unnamed = LeRobotDataset(write_tiny_demos(tmp_path / "unnamed", episodes=2))
    with pytest.raises(SystemExit, match="name their episodes' sources: this --dataset"):
        al.held_out_episodes(cfg(unnamed.root), unnamed)


def write_tiny_demos(path, episodes=2, T=12, sources=None, tasks=None, skills=None):
    """Episodes of T frames, skills 0, 1, 2 in equal thirds (or `skills`: one array each, its length the
    episode's), one task each (or `tasks`: one string each)."""
    from data.writer import write_dataset

    rng = np.random.default_rng(0)
    skills = skills or [np.repeat([0, 1, 2], T // 3)] * episodes
    eps = [
        {
            "task": tasks[i] if tasks else f"task {i}",
            "observation.images.image": rng.integers(0, 255, (len(k), 32, 32, 3), dtype=np.uint8),
            "observation.images.image2": rng.integers(0, 255, (len(k), 32, 32, 3), dtype=np.uint8),
            "observation.state": rng.normal(size=(len(k), 8)).astype(np.float32),
            "action": rng.uniform(-1, 1, (len(k), 7)).astype(np.float32),
            "skill": k,
        }
        for i, k in enumerate(skills)
    ]
    write_dataset(
        path,
        eps,
        extra_info={"skill_names": ["approach", "grasp", "lift"]}
        | ({"episode_sources": sources} if sources else {}),
    )
    return path


def test_align_runs_the_router_on_a_demo_dataset(tmp_path):
    """Teacher-forced routing of smolvla-tiny (random init) on 2 synthetic episodes: the plumbing."""
    ds = write_tiny_demos(tmp_path / "ds")
    cfg = al.AlignConfig(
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
    report = al.align(cfg)
    scores = report["groups"]["all"]["scores"]
    assert scores["moe"]["chunks"] == 6  # frames 0, 4, 8 of each episode
    assert np.array(scores["moe"]["contingency"]).sum(0).tolist() == [
        2,
        2,
        2,
    ]  # one chunk per skill per episode
    assert report["groups"]["all"]["share_crossing_skill_boundary"] == 0.0  # 4-frame chunks on 4-frame skills
    for key in ("moe", "random", "time_quantile", "state_kmeans", "action_kmeans", "init_router"):
        assert -1.0 <= scores[key]["ami"] <= 1.0 and 0.0 <= scores[key]["nmi"] <= 1.0
    assert scores["time_quantile"]["ami"] == pytest.approx(
        1.0
    )  # 3 skills in equal thirds: the clock is exact
    saved = json.loads((tmp_path / "out" / "alignment.json").read_text())
    assert saved["skill_names"] == ["approach", "grasp", "lift"]
    assert (tmp_path / "out" / "contingency_all.png").stat().st_size > 0
    usage = saved["usage_per_task"]  # no episode_sources: tasks by dataset task index
    assert usage["tasks"] == [["dataset", 0], ["dataset", 1]] and usage["chunks"] == [3, 3]
    assert np.allclose(np.sum(usage["frequency"], 1), 1.0, atol=1e-3)  # rounded to 4 places


def test_a_saved_routing_rescores_to_the_same_report_without_the_policy(tmp_path, monkeypatch):
    """align writes chunks.npz; --chunks re-scores it with no policy or dataset (both moved away) to the same
    groups and summary, the two suites' groups, the oracle, the k-means features and the task swaps' frame
    resolution included (two episodes per task, skill boundaries off the chunk grid)."""
    keys = [(s, t, i) for s in ("libero_10", "libero_object") for t in (0, 1) for i in (0, 1)]
    runs = np.random.default_rng(1).integers(2, 7, (len(keys), 3))  # frames of skills 0, 1, 2: 6-18 each
    skills = [np.repeat([0, 1, 2], r) for r in runs]
    ds = write_tiny_demos(
        tmp_path / "ds",
        episodes=len(keys),
        sources=[f"{s}_task0{t}_seed{i}" for s, t, i in keys],
        tasks=[f"{s} {t}" for s, t, _ in keys],
        skills=skills,
    )
    cfg = dict(dataset=str(ds), val_fraction=1.0, n_action_steps=4, batch_size=4, device="cpu")
    cfg |= dict(permutations=30, bootstrap=30, oracle_draws=1)
    first = al.align(al.AlignConfig(policy="smolvla-tiny", out=str(tmp_path / "a"), **cfg))
    (tmp_path / "ds").rename(tmp_path / "gone")
    monkeypatch.setattr(al, "route", lambda cfg: pytest.fail("a re-score must not route"))
    saved = str(tmp_path / "a" / "chunks.npz")
    again = al.align(al.AlignConfig(chunks=saved, out=str(tmp_path / "b"), **cfg))
    assert set(first["groups"]) == {"all", "libero_10", "libero_object"}
    assert "oracle" in first["summary"]["all"]
    assert again["groups"] == json.loads(json.dumps(first["groups"]))  # exactly: every null and interval
    assert again["summary"] == json.loads(json.dumps(first["summary"]))
    assert again["usage_per_task"] == first["usage_per_task"]
    assert again["config"]["chunks"] == saved and again["config"]["policy"] == "smolvla-tiny"
    moved = al.align(al.AlignConfig(chunks=saved, out=str(tmp_path / "c"), **cfg | {"seed": 1}))
    assert moved["summary"]["all"]["moe"]["ami"] == first["summary"]["all"]["moe"]["ami"]  # same labels
    assert moved["summary"]["all"]["moe"]["ami_ci"] != first["summary"]["all"]["moe"]["ami_ci"]  # new draws


def test_a_missing_or_foreign_chunks_file_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="does not exist"):
        al.align(al.AlignConfig(chunks=str(tmp_path / "none.npz"), out=str(tmp_path / "o")))
    np.savez(tmp_path / "old.npz", meta=np.array(json.dumps({"version": 0})))
    with pytest.raises(SystemExit, match="layout version 0"):
        al.align(al.AlignConfig(chunks=str(tmp_path / "old.npz"), out=str(tmp_path / "o")))


def test_a_router_that_sees_the_chunk_is_scored_by_the_expert_most_steps_used(tmp_path, monkeypatch):
    """router_sees_action: each chunk is sampled and its expert is router.chunk_expert of the Euler steps."""
    import router

    ds = write_tiny_demos(tmp_path / "ds")
    seen = []
    real = router.chunk_expert
    monkeypatch.setattr(router, "chunk_expert", lambda r: seen.append(r.steps) or real(r))
    cfg = al.AlignConfig(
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
    import torch
    from policy import VLAPolicy

    def load(
        spec, device, num_experts, top_k, stats=None
    ):  # VLAPolicy.load: the preset, its router seeing a_t
        p = VLAPolicy.from_preset(
            spec, num_experts=num_experts, top_k=top_k, router_sees_action=num_experts > 0
        )
        p.set_normalization(stats)
        if num_experts:  # large router logits: the Euler steps pick different experts
            torch.nn.init.normal_(p.router.mlp[2].weight, std=5.0)
        return p.eval()

    monkeypatch.setattr(VLAPolicy, "load", staticmethod(load))
    report = al.align(cfg)
    assert [tuple(s.shape) for s in seen] == [
        (4, 10),
        (2, 10),
    ]  # 6 chunks in batches of 4, 10 Euler steps each
    want = np.concatenate([real(router.Routing(s[:, :1], None, steps=s)).numpy() for s in seen])
    got = np.array(report["groups"]["all"]["scores"]["moe"]["contingency"]).sum(1)  # chunks per expert
    assert got.tolist() == np.bincount(want, minlength=4).tolist()
    assert any(
        (s != s[:, :1]).any() for s in seen
    )  # the steps disagree somewhere: the mode is not the first pick
    assert "init_router" not in report["groups"]["all"]["scores"]  # its input would lack a_t


def test_interval_of_a_random_assignment_covers_zero():
    """Bootstrap intervals over episodes do not inherit the upward shift that repeated episodes give AMI."""
    rng = np.random.default_rng(2)
    cfg = al.AlignConfig(permutations=10, bootstrap=200, seed=0)
    covered = []
    for _ in range(10):
        ch = two_object_episodes(rng, n_episodes=30)
        rep = al.score_group(ch, {"random": rng.integers(4, size=len(ch))}, 4, 4, cfg)["random"]
        assert rep["ami_resample_mean"] > rep["ami"]  # the shift the percentile interval would keep
        covered.append(rep["ami_ci"][0] <= 0 <= rep["ami_ci"][1])
    assert sum(covered) >= 8


def test_nulls_keep_each_episode_and_task():
    # episodes out of id order, of unequal length; episodes 5 and 2 share task 0, episode 9 is task 1
    episode = np.array([5, 5, 5, 5, 2, 2, 9, 9, 9])
    ch = chunks.Chunks(
        np.zeros(9),
        episode,
        [0, 0, 0, 0, 0, 0, 1, 1, 1],
        [0, 1, 2, 3, 0, 1, 0, 1, 2],
        [4] * 4 + [2] * 2 + [3] * 3,
        2,
    )
    labels = np.arange(9)
    rng = np.random.default_rng(0)
    for _ in range(20):
        idx = ch.circular_shifts(rng)
        for e in (5, 2, 9):  # a rotation of the episode's own sequence
            seq, own = labels[idx][episode == e].tolist(), labels[episode == e].tolist()
            assert sorted(seq) == own and any(seq == own[r:] + own[:r] for r in range(len(own)))
        swapped = labels[ch.task_swaps(rng)]
        assert swapped[6:].tolist() == [6, 7, 8]  # task 1 has one episode: its own sequence
        assert set(swapped[:6]) <= set(range(6))  # task 0 reads only task 0's sequences ...
        # ... at the centred normalised time: own chunk i of n reads donor chunk floor((2i + 1) m / (2n))
        assert swapped[:4].tolist() in ([0, 1, 2, 3], [4, 4, 5, 5])
        assert swapped[4:6].tolist() in ([4, 5], [1, 3])
        runs = np.array([0, 0, 1, 1, 2, 2, 2, 3, 3])  # episode 5: 0 0 1 1; episode 2: 2 2; episode 9: 2 3 3
        rolled = runs[ch.circular_shifts(rng, runs)]  # at a run start: runs stay whole
        assert rolled[:4].tolist() in ([0, 0, 1, 1], [1, 1, 0, 0]) and rolled[4:6].tolist() == [2, 2]
        assert rolled[6:].tolist() in ([2, 3, 3], [3, 3, 2])


def test_forced_losses_are_each_forced_experts_flow_matching_loss(tmp_path, monkeypatch):
    """alignment.forced_losses (the oracle's input): column e is policy.forward's loss with expert e forced,
    per chunk, on the same (noise, time) draw and padding mask; the last column is the base FFN's."""
    import torch

    import flow_matching as fm
    from data.lerobot_dataset import LeRobotDataset
    from policy import VLAPolicy

    ds = LeRobotDataset(write_tiny_demos(tmp_path / "ds"))
    policy = VLAPolicy.from_preset("smolvla-tiny", num_experts=3, top_k=1)
    policy.set_normalization(ds.stats)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():  # experts that differ (B = 0 would make every column the base's)
        for name, p in policy.named_parameters():
            if ".lora_B_" in name:
                p.copy_(0.3 * torch.randn(p.shape, generator=g))
    ds.chunk_size = policy.config.chunk_size
    pos = chunks.chunk_rows(ds, 4, 0)  # 6 chunks; the later ones' 50-step chunks are mostly padding
    L = al.forced_losses(policy.eval(), ds, pos, batch_size=4, draws=1, seed=3, device="cpu")
    assert L.shape == (6, 4)
    samples = [ds[int(p)] for p in pos]
    batch = {
        k: torch.stack([s[k] for s in samples])
        for k in (*policy.config.image_keys, "observation.state", "action", "action_is_pad")
    } | {"task": [s["task"] for s in samples]}
    g = torch.Generator().manual_seed(3)  # forced_losses' draws: batches of 4, then 2
    draws = [(torch.randn(n, 50, 32, generator=g), fm.sample_time(n, generator=g)) for n in (4, 2)]
    noise, time = torch.cat([d[0] for d in draws]), torch.cat([d[1] for d in draws])
    valid = (~batch["action_is_pad"])[:, :, None].expand(-1, -1, 7)  # (6, 50, 7)
    for e in range(4):
        force = None if e == 3 else e
        monkeypatch.setattr(
            policy,
            "route",
            lambda c, s, f=None: None if force is None else VLAPolicy.route(policy, c, s, force),
        )
        per = policy(batch, noise=noise, time=time)["per_element"][..., :7]  # (6, 50, 7)
        assert np.allclose(L[:, e], ((per * valid).sum((1, 2)) / valid.sum((1, 2))).numpy(), rtol=1e-4)
    assert np.ptp(L[:, :3], axis=1).min() > 0  # the experts fit differently


def test_kmeans_baselines_are_fit_within_the_group_they_are_scored_on():
    """Two suites far apart in state, each with 2 skills in state clusters: fit on both suites at once, k = 2
    clusters would split the suites and score AMI 0 on each; fit within a suite, they find its skills."""
    rng = np.random.default_rng(0)
    skill = np.tile(np.repeat([0, 1], 25), 2)  # (100,) suite 0's 50 chunks, then suite 1's
    suite = np.repeat([0, 1], 50)
    state = rng.normal(scale=0.1, size=(100, 8)) + 100.0 * suite[:, None] + 1.0 * skill[:, None]
    score = lambda labels, s: inf.ami(inf.contingency(labels, skill[suite == s]))
    assert score(inf.kmeans(state, 2)[suite == 0], 0) == pytest.approx(0.0, abs=1e-9)  # the trap
    for s in (0, 1):
        labels = al.cluster_within({"state_kmeans": state}, suite == s, 2, 0)["state_kmeans"]
        assert labels.shape == (50,) and score(labels, s) == pytest.approx(1.0)


@pytest.mark.parametrize("flag", ["n_action_steps=0", "batch_size=0", "permutations=0", "bootstrap=-1"])
def test_impossible_alignment_numbers_are_refused_before_any_work(flag, tmp_path):
    key, value = flag.split("=")
    cfg = al.AlignConfig(dataset=str(tmp_path / "missing"), **{key: int(value)})
    with pytest.raises(SystemExit, match=f"--{key.replace('_', '-')}={value} must be"):
        al.align(cfg)  # before the (missing) dataset is opened


def test_purity_reads_experts_and_inverse_purity_reads_skills():
    """An asymmetric table tells the axes apart: both experts' chunks are all skill 0."""
    t = np.array([[3, 0], [3, 0]])  # rows experts, columns skills
    assert inf.purity(t) == 1.0  # each expert's majority skill covers all its chunks
    assert inf.inverse_purity(t) == 0.5  # skill 0's majority expert holds 3 of its 6 chunks


def test_the_permutation_p_counts_the_observation_and_ties_against_it():
    """p = (1 + #{null >= observed}) / (1 + N): never 0, and a tie counts as at least as extreme."""
    assert inf.null_summary(5.0, [0.0, 1.0, 2.0])["p"] == pytest.approx(1 / 4)
    assert inf.null_summary(2.0, [2.0, 2.0, 0.0])["p"] == pytest.approx(3 / 4)
