"""alignment.py: the metrics on hand-made assignments, and the router run on a tiny synthetic dataset."""

import json

import numpy as np
import pytest

import alignment as al


def test_contingency_counts_pairs():
    t = al.contingency([0, 0, 1, 2, 2, 2], [1, 1, 0, 0, 2, 2], num_experts=4, num_skills=3)
    np.testing.assert_array_equal(t, [[0, 2, 0], [1, 0, 0], [1, 0, 2], [0, 0, 0]])
    # purity: experts' majorities 2 + 1 + 2 of 6; inverse purity: skills' majorities 1 + 2 + 2 of 6
    assert al.purity(t) == pytest.approx(5 / 6)
    assert al.inverse_purity(t) == pytest.approx(5 / 6)


def test_perfect_alignment_gives_nmi_one_under_any_relabelling():
    skills = np.repeat(np.arange(5), 40)
    experts = np.array([3, 0, 4, 1, 2])[skills]  # a permutation of the labels: still perfect
    t = al.contingency(experts, skills)
    assert al.nmi(t) == pytest.approx(1.0)
    assert al.purity(t) == 1.0 and al.inverse_purity(t) == 1.0


def test_independent_assignment_gives_nmi_about_zero():
    rng = np.random.default_rng(0)
    t = al.contingency(rng.integers(8, size=50_000), rng.integers(7, size=50_000))
    assert al.nmi(t) < 0.002
    # half the chunks aligned, half random: strictly between the two
    skills = rng.integers(4, size=4000)
    experts = np.where(rng.random(4000) < 0.5, skills, rng.integers(4, size=4000))
    assert 0.1 < al.nmi(al.contingency(experts, skills)) < 0.9


def test_nmi_edge_cases():
    assert al.nmi([[5]]) == 1.0  # one expert, one skill
    assert al.nmi([[3, 4, 5]]) == 0.0  # one expert for three skills tells nothing
    with pytest.raises(ValueError):
        al.nmi([[0, 0]])


def test_kmeans_separates_clusters():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(0, 0.1, (30, 3)), rng.normal(5, 0.1, (30, 3))])
    labels = al.kmeans(x, 2)
    assert len(set(labels[:30])) == 1 and len(set(labels[30:])) == 1 and labels[0] != labels[-1]


def test_align_runs_the_router_on_a_demo_dataset(tmp_path):
    """Teacher-forced routing of smolvla-tiny (random init) on 2 synthetic episodes: the plumbing."""
    pytest.importorskip("policy")
    from dataset_writer import write_dataset

    rng = np.random.default_rng(0)
    T = 12
    eps = [{"task": f"task {i}", "observation.images.image": rng.integers(0, 255, (T, 32, 32, 3), dtype=np.uint8),
            "observation.images.image2": rng.integers(0, 255, (T, 32, 32, 3), dtype=np.uint8),
            "observation.state": rng.normal(size=(T, 8)).astype(np.float32),
            "action": rng.uniform(-1, 1, (T, 7)).astype(np.float32),
            "skill": np.repeat([0, 1, 2], 4)} for i in range(2)]
    write_dataset(tmp_path / "ds", eps, extra_info={"skill_names": ["approach", "grasp", "lift"]})
    cfg = al.AlignConfig(policy="smolvla-tiny", num_experts=4, dataset=str(tmp_path / "ds"), val_fraction=1.0,
                         n_action_steps=4, batch_size=4, out=str(tmp_path / "out"), device="cpu")
    report = al.align(cfg)
    assert report["moe"]["chunks"] == 6  # frames 0, 4, 8 of each episode
    assert np.array(report["moe"]["contingency"]).sum(0).tolist() == [2, 2, 2]  # one chunk per skill per episode
    for key in ("moe", "random", "shuffled", "init_router"):
        assert 0.0 <= report[key]["nmi"] <= 1.0
    saved = json.loads((tmp_path / "out" / "alignment.json").read_text())
    assert saved["skill_names"] == ["approach", "grasp", "lift"]
    assert (tmp_path / "out" / "contingency.png").stat().st_size > 0
