"""experiments/interventions.py with a random-init 2-expert smolvla-tiny (non-zero LoRA B: the experts act
differently) on one real libero_object episode of 20 steps, two branch points, branches run to the end:
the results file's schema, the router's own pick repeating the free rollout bit for bit, films, resume,
and the refusals. About 100 env steps in one process (--workers=0)."""

import json

import numpy as np
import pytest
import torch

from conftest import require

require("libero.libero", "libero")
from experiments import interventions as iv  # noqa: E402
from sim.scripted_expert import SKILLS  # noqa: E402


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    from policy import VLAPolicy

    root = tmp_path_factory.mktemp("ck")
    torch.manual_seed(0)
    moe = VLAPolicy.from_preset("smolvla-tiny", num_experts=2)
    for name, p in moe.named_parameters():
        if "lora_B" in name:  # zero at init: every expert would be the base FFN
            torch.nn.init.normal_(p, std=0.5)
    torch.nn.init.normal_(moe.router.mlp[2].weight, std=2.0)  # a router with preferences
    moe.save_pretrained(root / "moe")
    VLAPolicy.from_preset("smolvla-tiny", num_experts=0).save_pretrained(root / "dense")
    return root


def config(checkpoints, out, **kw):
    base = dict(
        policy=str(checkpoints / "moe"),
        out=str(out),
        suites="libero_object:0:1",
        max_steps=20,  # two chunks of 10
        branch_every=1,
        max_branch_points=2,
        workers=0,
        device="cpu",
        film=1,
        forced_chunks=1,
        to_end=True,
    )
    return iv.InterventionsConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def ran(checkpoints, tmp_path_factory):
    out = tmp_path_factory.mktemp("iv")
    trace = []
    path = iv.run(config(checkpoints, out), trace=trace)
    return out, path, trace


def test_results_file_has_the_schema(ran):
    out, path, _ = ran
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    assert len(lines) == 2
    header, ep = lines
    assert header["kind"] == "interventions"
    proto = header["protocol"]
    assert (
        proto["num_experts"] == 2
        and proto["suites"] == ["libero_object"]
        and proto["tasks"] == {"libero_object": [0]}
    )
    assert proto["n_action_steps"] == 10 and proto["forced_chunks"] == 1 and proto["to_end"] is True
    assert "every 1-th chunk" in proto["branch_chunks"] and "at most 2" in proto["branch_chunks"]
    for key in ("policy", "backbone", "router_input", "trials", "seed", "versions", "command"):
        assert key in proto, key
    assert ep["episode"] == "libero_object/0/0" and ep["error"] is None
    assert (ep["suite"], ep["task_id"], ep["trial"]) == ("libero_object", 0, 0) and ep["task"]
    free = ep["free"]
    assert free["steps"] == 20 and free["success"] is False  # random weights: no success in 20 steps
    assert [c["chunk"] for c in free["chunks"]] == [0, 1] and [c["t"] for c in free["chunks"]] == [0, 10]
    for c in free["chunks"]:
        assert c["skill"] in SKILLS and c["expert"] in (0, 1) and len(c["probs"]) == 2
    points = ep["branch_points"]
    assert [(p["chunk"], p["t"]) for p in points] == [(0, 0), (1, 10)]
    for p, c in zip(points, free["chunks"]):
        assert p["router_expert"] == c["expert"] and p["probs"] == c["probs"]
        assert p["exact"] is True  # the router's own pick, forced, repeated the free chunk bit for bit
        assert isinstance(p["missed_grasp_before"], bool) and isinstance(p["holding"], bool)
        assert [b["expert"] for b in p["branches"]] == [0, 1]
        for b in p["branches"]:
            assert len(b["skills"]) == 1 and b["skills"][0] in SKILLS
            assert len(b["step_skills"]) == 10 and all(0 <= s < len(SKILLS) for s in b["step_skills"])
            assert set(b["motion"]) == {"eef", "object", "gripper"} and len(b["motion"]["eef"]) == 3
            assert isinstance(b["holding_after"], bool)
            assert b["success"] is False and b["steps"] == 20  # run to the end of the budget
            assert np.abs(b["motion"]["eef"]).max() > 1e-4  # the detector saw the restored, moving arm
    # the film of the first branch point: the free rollout and each forced expert
    films = sorted(f.name for f in (out / "films").iterdir())
    assert films == [f"libero_object_t00_trial00_c00_{w}.gif" for w in ("E0", "E1", "free")]


def test_the_router_pick_repeats_the_free_rollout_and_the_other_expert_does_not(ran):
    """Bit for bit: the branch forcing the router's own pick at chunk c is the free rollout from c on
    (actions and sim states, every chunk to the end); the other expert's forced chunk acts differently."""
    _, path, trace = ran
    ep = json.loads(path.read_text().splitlines()[1])
    free = {c: (a, s) for kind, c, _, a, s in trace if kind == "free"}
    assert sorted(free) == [0, 1]
    for p in ep["branch_points"]:
        c, e_r = p["chunk"], p["router_expert"]
        for e in (0, 1):
            branch = [(cc, a, s) for kind, cc, _, a, s in trace if kind == ("branch", c, e)]
            assert [cc for cc, _, _ in branch] == list(range(c, 2))
            if e == e_r:
                for cc, a, s in branch:
                    assert np.array_equal(a, free[cc][0]) and np.array_equal(s, free[cc][1]), (c, cc)
            else:
                assert not np.allclose(branch[0][1], free[c][0], atol=1e-3), "forcing changed nothing"


def test_rerun_skips_the_finished_episode_and_a_changed_protocol_is_refused(ran, checkpoints, capsys):
    """The same weights resume from another folder (the protocol records their sha1, not only the path)."""
    import shutil

    out, path, _ = ran
    before = path.read_text()
    moved = shutil.copytree(checkpoints / "moe", checkpoints / "moe_moved", dirs_exist_ok=True)
    trace = []
    iv.run(config(checkpoints, out, policy=str(moved)), trace=trace)
    assert path.read_text() == before and trace == []  # nothing ran
    assert "resume: 1 finished episodes kept" in capsys.readouterr().out
    with pytest.raises(SystemExit, match=r"another protocol: forced_chunks: 1 there, 2 now"):
        iv.run(config(checkpoints, out, forced_chunks=2))
    assert path.read_text() == before


def test_dense_checkpoint_and_bad_options_are_refused(checkpoints, tmp_path):
    with pytest.raises(SystemExit, match="dense .* no experts to force"):
        iv.run(config(checkpoints, tmp_path / "d", policy=str(checkpoints / "dense")))
    with pytest.raises(SystemExit, match="--forced-chunks=3"):
        iv.run(config(checkpoints, tmp_path / "f", forced_chunks=3))
    with pytest.raises(SystemExit, match="unknown suite 'libero_nope'"):
        iv.run(config(checkpoints, tmp_path / "s", suites="libero_nope:0:1"))
    assert not (tmp_path / "d").exists()  # refused before anything is written
