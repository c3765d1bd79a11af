"""analysis/interventions.py on synthetic results files in experiments/interventions.py's schema: the three
tests hold their size where the experts do nothing, find experts that cause their home skill, count the
recovery pairs as McNemar does, and resample episodes, not branch points. No simulator."""

import json

import numpy as np
import pytest

from analysis import interventions as iv
from analysis.mutual_information import mutual_info

SKILLS = ["approach", "grasp", "lift", "transport", "place", "release"]
HOMES = ["grasp", "lift", "transport", "place"]  # expert e's home skill (E = 4)
E = 4


def header(num_experts=E):
    return {
        "kind": "interventions",
        "protocol": {"policy": "runs/moe/ckpt", "num_experts": num_experts, "n_action_steps": 10},
    }


def branch(e, skill, holding=False, success=None):
    return {
        "expert": e,
        "skills": [skill],
        "step_skills": [],
        "motion": {"eef": [0, 0, 0], "object": [0, 0, 0], "gripper": 0.0},
        "holding_after": holding,
        "success": success,
        "steps": 10,
    }


def episode(key, task, points):
    """points: [(router expert, missed grasp before, [branch per expert])]."""
    return {
        "episode": key,
        "suite": "libero_object",
        "task_id": task,
        "trial": int(key.split("/")[-1]),
        "task": f"task {task}",
        "free": {"success": False, "steps": 100, "chunks": []},
        "branch_points": [
            {
                "chunk": 2 * j,
                "t": 20 * j,
                "router_expert": r,
                "probs": [1 / E] * E,
                "missed_grasp_before": m,
                "holding": bool(held),
                "branches": b,
            }
            for j, (r, m, b, *held) in enumerate(points)
        ],
        "error": None,
    }


def simulate(rng, effect=0.0, episodes=20, points=4, tasks=2, concentration=0.1):
    """Episode records in the schema. At each branch point the state has a skill distribution p_b, drifting
    along the episode (Dirichlet(concentration) draws: most states all but decide the skill, as a restored
    state with the same noise does); every expert's branch draws its skill from p_b, except that with
    probability `effect` expert e makes its home skill. The router picks, 6 times in 10, the expert whose
    home is the state's likeliest skill (routing follows the phase), else any expert."""
    out, alpha = [], np.full(len(SKILLS), concentration)
    for i in range(episodes):
        p, pts = rng.dirichlet(alpha), []
        for _ in range(points):
            p = 0.3 * p + 0.7 * rng.dirichlet(alpha)  # the state drifts within the episode
            drawn = np.searchsorted(np.cumsum(p) / p.sum(), rng.random(E))  # (E,) a skill id per branch
            home = rng.random(E) < effect
            skills = [HOMES[e] if home[e] else SKILLS[min(drawn[e], len(SKILLS) - 1)] for e in range(E)]
            likeliest = SKILLS[int(p.argmax())]
            router = HOMES.index(likeliest) if likeliest in HOMES and rng.random() < 0.6 else rng.integers(E)
            pts.append((int(router), False, [branch(e, s) for e, s in enumerate(skills)]))
        out.append(episode(f"libero_object/{i % tasks}/{i}", i % tasks, pts))
    return out


def branches(records):
    return iv.tabulate(header(), records, extra_names=HOMES)


def one_resample(br):
    return [np.arange(len(br.router))]  # the intervals are not under test here: one cheap "resample"


def rejection_rate(effect, reps, seed, perms=500):
    """Share of `reps` simulated files on which each test rejects at alpha 0.05: test 1's I(E; S) and
    I(E; S | task), test 2 pooled, and test 2 for every expert at once."""
    rng = np.random.default_rng(seed)
    rejected = {"mi": 0, "cmi": 0, "transfer": 0, "transfer_every_expert": 0}
    for _ in range(reps):
        br = branches(simulate(rng, effect))
        t1 = iv.experts_differ(br, perms, one_resample(br), rng)
        t2 = iv.skills_transfer(br, HOMES, perms, one_resample(br), rng)
        rejected["mi"] += t1["mi"]["p"] < 0.05
        rejected["cmi"] += t1["cmi_given_task"]["p"] < 0.05
        rejected["transfer"] += t2["pooled"]["p"] < 0.05
        rejected["transfer_every_expert"] += all(r["p"] < 0.05 for r in t2["per_expert"])
    return {k: v / reps for k, v in rejected.items()}


def test_experts_without_effect_reject_at_the_nominal_rate():
    """(a) 200 replications of 20 episodes x 4 branch points x 4 experts whose skill depends on the state
    alone: I(E; S), I(E; S | task) and test 2's pooled D against the within-branch-point shuffle reject at
    about 5%."""
    rate = rejection_rate(0.0, reps=200, seed=1)
    print(f"rejection rate at alpha 0.05 over 200 replications: {rate}")
    assert all(0.02 <= rate[k] <= 0.08 for k in ("mi", "cmi", "transfer")), rate


def test_experts_that_cause_their_home_skill_are_found():
    """(b) each expert makes its home skill with probability 0.6: tests 1 and 2 (pooled and every expert)
    reject in every one of 20 replications."""
    rate = rejection_rate(0.6, reps=20, seed=2)
    print(f"power at alpha 0.05 over 20 replications: {rate}")
    assert all(v == 1.0 for v in rate.values()), rate


def test_transfer_reads_the_home_skill_against_the_other_experts_at_the_same_states():
    """Test 2's rates on a hand-made file: E0 (home grasp) forced at 2 states where the router chose E1."""
    rec = [
        episode(
            "libero_object/0/0",
            0,
            [
                (1, False, [branch(0, "grasp"), branch(1, "lift"), branch(2, "grasp"), branch(3, "place")]),
                (1, False, [branch(0, "grasp"), branch(1, "lift"), branch(2, "lift"), branch(3, "lift")]),
                (0, False, [branch(0, "lift"), branch(1, "grasp"), branch(2, "grasp"), branch(3, "grasp")]),
            ],
        )
    ]
    br = branches(rec)
    t2 = iv.skills_transfer(br, ["grasp", None, None, None], 100, one_resample(br), np.random.default_rng(0))
    e0 = t2["per_expert"][0]
    # the third state is the router's own pick (not an intervention for E0): left out
    assert e0["branch_points"] == 2 and e0["rate_forced"] == 1.0
    assert e0["rate_others"] == pytest.approx((1 / 3 + 0) / 2) and t2["pooled"]["pairs"] == 2


def recovery_file(discordant_grasp=8, discordant_free=2, ties_router=3, ties_other=4):
    """Missed-grasp branch points: the grasp expert E1 holds after the chunk where the free branch does not
    (discordant_grasp), the reverse (discordant_free), the router picked E1 (a tie), both fail (a tie)."""
    pts = []
    for kind, n in (("g", discordant_grasp), ("f", discordant_free), ("r", ties_router), ("t", ties_other)):
        for _ in range(n):
            router = 1 if kind == "r" else 0
            hold = {"g": (False, True), "f": (True, False), "r": (True, True), "t": (False, False)}[kind]
            b = [
                branch(e, "grasp", holding=hold[0] if e == router else hold[1] if e == 1 else False)
                for e in range(E)
            ]
            pts.append((router, True, b))
    pts.append((0, False, [branch(e, "lift", holding=True) for e in range(E)]))  # no missed grasp: left out
    pts.append((0, True, [branch(e, "lift", holding=True) for e in range(E)], True))  # missed, then held: out
    return [episode(f"libero_object/0/{i}", 0, pts[i::5]) for i in range(5)]


def test_recovery_counts_the_pairs_and_its_mcnemar_p_is_the_exact_binomial():
    """(c) 8 of 10 discordant pairs recovered by the grasp expert; the router's own picks of it are ties."""
    br = branches(recovery_file())
    rng = np.random.default_rng(0)
    grasp, why = iv.pick_grasp_expert(HOMES, None, -1)
    assert grasp == 0 and "home" in why  # HOMES[0] is grasp; this file's grasp expert is E1
    grasp, why = iv.pick_grasp_expert([None, "grasp", None, None], None, -1)
    rep = iv.recovery(br, grasp, why, iv.episode_resamples(br.episode, 200, rng), few=10)
    h = rep["holding_after"]
    assert rep["branch_points"] == 17 and rep["router_picked_grasp_expert"] == 3
    assert (h["first_only"], h["second_only"], h["same_outcome"]) == (8, 2, 7)
    assert h["rate_grasp_expert"] == pytest.approx(11 / 17) and h["rate_free"] == pytest.approx(5 / 17)
    assert h["mcnemar_exact_p"] == pytest.approx(2 * (1 + 10 + 45) / 2**10)  # 2 P(X <= 2), X ~ Bin(10, 1/2)
    lo, hi = h["difference_ci95_newcombe"]
    assert lo < 6 / 17 < hi and rep["success"] is None  # no branch was run to the end
    scipy_stats = pytest.importorskip("scipy.stats")
    assert h["mcnemar_exact_p"] == pytest.approx(scipy_stats.binomtest(8, 10, 0.5).pvalue, abs=1e-12)


def test_few_missed_grasps_are_flagged_and_none_is_said():
    br = branches(recovery_file(2, 1, 1, 1))
    rep = iv.recovery(br, 1, "given", one_resample(br), few=10)
    assert "anecdotal" in rep["note"] and rep["holding_after"]["first_only"] == 2
    br = branches(simulate(np.random.default_rng(0), episodes=3))
    assert "no branch point" in iv.recovery(br, 1, "given", one_resample(br), few=10)["note"]


def test_the_bootstrap_resamples_episodes_not_branch_points():
    """(d) each episode's 10 branch points all disagree or all agree: resampling episodes gives an interval
    about sqrt(10) times wider than resampling branch points (which would pretend 200 independent states)."""
    rng = np.random.default_rng(0)
    rec = []
    for i in range(20):
        skills = ["grasp", "lift", "grasp", "grasp"] if i % 2 else ["lift"] * 4
        rec.append(
            episode(
                f"libero_object/0/{i}",
                0,
                [(0, False, [branch(e, s) for e, s in enumerate(skills)]) for _ in range(10)],
            )
        )
    br = branches(rec)
    widths = {}
    for name, units in (("episodes", br.episode), ("branch points", np.arange(len(br.router)))):
        t1 = iv.experts_differ(br, 10, iv.episode_resamples(units, 1000, rng), rng)
        widths[name] = np.diff(t1["disagree_share_ci"])[0]
    print(f"disagree-share interval widths: {widths}")
    assert widths["episodes"] > 2 * widths["branch points"], widths


def test_the_batched_mi_is_the_plain_one_and_the_shuffle_stays_within_branch_points():
    rng = np.random.default_rng(0)
    br = branches(simulate(rng, 0.3))
    t = iv.tables(br.skill[None], len(br.names))[0, 0]
    assert iv.mi_batch(t) == pytest.approx(mutual_info(t))
    shuffled = iv.within_branch_points(br.skill, rng, 5)  # (5, B, E)
    assert (np.sort(shuffled, -1) == np.sort(br.skill, -1)[None]).all()  # each state's outcomes kept
    assert (shuffled != br.skill[None]).any()


def write(path, lines):
    path.write_text("".join(json.dumps(x) + "\n" for x in lines) + '{"episode": "torn')  # a killed run
    return str(path)


def test_the_command_writes_the_summary_and_figures(tmp_path):
    rng = np.random.default_rng(3)
    rec = simulate(rng, 0.6, episodes=10) + recovery_file()
    for i, r in enumerate(rec):
        r["episode"] = f"libero_object/{r['task_id']}/{i}"
    rec.append({**rec[0], "episode": "libero_object/0/99", "error": "Traceback: boom"})
    path = write(tmp_path / "interventions.jsonl", [header()] + rec)
    align = {
        "skill_names": SKILLS,
        "groups": {
            "all": {
                "scores": {
                    "moe": {
                        "contingency": [
                            [0, 9, 1, 0, 0, 0],
                            [0, 2, 8, 0, 0, 0],
                            [0, 0, 0, 7, 0, 0],
                            [0, 0, 0, 0, 6, 1],
                        ]
                    }
                }
            }
        },
    }
    (tmp_path / "alignment.json").write_text(json.dumps(align))
    from PIL import Image

    (tmp_path / "films").mkdir()  # --film's GIFs of the first episode's first branch point: free + E experts
    prefix = f"libero_object_t{rec[0]['task_id']:02d}_trial{rec[0]['trial']:02d}_c00"
    for who in ["free"] + [f"E{e}" for e in range(E)]:
        frames = [Image.new("RGB", (40, 20), (30 * k, 0, 0)) for k in range(4)]
        frames[0].save(tmp_path / "films" / f"{prefix}_{who}.gif", save_all=True, append_images=frames[1:])
    cfg = iv.InterventionsConfig(
        results=path, alignment=str(tmp_path / "alignment.json"), permutations=200, bootstrap=100
    )
    s = iv.analyse(cfg)
    on_disk = json.loads((tmp_path / "interventions_summary.json").read_text())
    assert on_disk["sizes"] == s["sizes"] and s["sizes"]["episodes_with_error_left_out"] == 1
    assert s["home_skills"]["skills"] == HOMES and s["recovery"]["grasp_expert"] == 0
    assert s["experts_differ"]["mi"]["p"] < 0.05 and s["skills_transfer"]["pooled"]["p"] < 0.05
    assert (tmp_path / "interventions_heatmap.png").stat().st_size > 0
    assert (tmp_path / "interventions_transfer.png").stat().st_size > 0
    assert any("McNemar" in line for line in iv.lines(s))
    (strip,) = s["figures"]["strips"]  # one row per rollout, 5 frames of the agent-view (left) half each
    assert strip.endswith(f"strip_{prefix}.png") and Image.open(strip).size == (5 * 12, (E + 1) * 12)
    assert iv.film_strips(tmp_path / "films", tmp_path, most=0) == []  # --strips=0: none
    labels = iv.film_labels(rec[:1], forced_chunks=1)[prefix]
    assert labels["E1"] == f"E1 forced: {rec[0]['branch_points'][0]['branches'][1]['skills'][0]}"


def test_bad_inputs_say_what_to_change(tmp_path):
    other = write(tmp_path / "eval.jsonl", [{"type": "header", "protocol": {}}])
    with pytest.raises(SystemExit, match="not an interventions header"):
        iv.read_interventions(other)
    with pytest.raises(SystemExit, match="give 4 comma-separated skills"):
        iv.parse_home_skills("grasp,lift", 4)
    with pytest.raises(SystemExit, match="not skills"):
        iv.parse_home_skills("grasp,lift,gasp,-", 4)
    path = write(tmp_path / "i.jsonl", [header()] + simulate(np.random.default_rng(0), episodes=2))
    with pytest.raises(SystemExit, match="--alignment or --home-skills, not both"):
        iv.analyse(iv.InterventionsConfig(results=path, alignment="a.json", home_skills="grasp"))
    with pytest.raises(SystemExit, match="--alignment=.* does not exist"):
        iv.analyse(iv.InterventionsConfig(results=path, alignment=str(tmp_path / "none.json")))


def test_analyze_reports_the_three_tests_beside_its_results(tmp_path):
    """analysis/analyze.py finds the interventions beside an eval results file: a fresh summary is read, a
    stale one (the run went on) is made again with the options it was made with."""
    import os

    from analysis import analyze
    from test_analyze import episode as eval_episode
    from test_analyze import header as eval_header

    results = write(
        tmp_path / "moe.jsonl", [eval_header(4, "runs/moe/ckpt"), eval_episode(0, 0, [0, 1], True)]
    )
    path = write(tmp_path / "interventions.jsonl", [header()] + simulate(np.random.default_rng(0), 0.6, 6))
    with pytest.raises(SystemExit, match="pass it as --interventions="):
        analyze.load(path)
    iv.analyse(
        iv.InterventionsConfig(results=path, home_skills=",".join(HOMES), permutations=50, bootstrap=20)
    )
    summary = tmp_path / "interventions_summary.json"
    os.utime(path, (0, 0))  # the summary is newer: read as it is
    before = summary.stat().st_mtime_ns
    out = analyze.analyze(analyze.AnalyzeConfig(results=results, out_dir=str(tmp_path / "a")))
    assert out["interventions"]["skills_transfer"]["homes"] == HOMES and summary.stat().st_mtime_ns == before
    assert "2 skills transfer: pooled D" in (tmp_path / "a" / "summary.md").read_text()
    os.utime(summary, (0, 0))  # now the results are newer: analysed again with --home-skills and 50 draws
    out = analyze.analyze(analyze.AnalyzeConfig(results=results, out_dir=str(tmp_path / "a")))
    s = json.loads(summary.read_text())
    assert s["config"]["permutations"] == 50 and s["home_skills"]["source"] == "--home-skills"
    assert out["interventions"]["experts_differ"]["mi"]["n"] == 50
