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
        table = report[key]["contingency"]
        assert report[key]["nmi"] == pytest.approx(al.nmi(table)) and report[key]["purity"] == pytest.approx(al.purity(table))
    saved = json.loads((tmp_path / "out" / "alignment.json").read_text())
    assert saved["skill_names"] == ["approach", "grasp", "lift"]
    assert (tmp_path / "out" / "contingency.png").stat().st_size > 0
