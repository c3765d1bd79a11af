"""Do experts CAUSE their skills? The three tests on closed-loop manual-routing interventions (paper: Q4).

    python -m analysis.interventions runs/interventions/interventions.jsonl \\
        --alignment=runs/offline/align/alignment.json
    python -m analysis.interventions runs/interventions/interventions.jsonl --home-skills=grasp,lift,place,-
    python -m analysis.interventions RESULTS.jsonl --home-skills=... --out=outputs/q4 --permutations=5000

Reads experiments/interventions.py's results file: at each branch point b (one saved state of one episode)
every expert e = 0..E-1 was forced for the next chunk(s) from the same restored state with the same noise, and
the skill detector (sim/skill_detector.py) named what the robot did. S[b, e] = the detected skill of the first
forced chunk of e's branch; e_r(b) = the router's pick (its branch is the free policy); h_e = e's home skill,
its majority skill under the router on held-out demos (analysis/alignment.py's contingency, or --home-skills).

    1 experts differ   I(E; S) of the pooled (E, skills) table C[e, s] = #{b : S[b, e] = s}, and
                       I(E; S | task) = sum_k P(k) I(E; S | task k). Null: each branch point's outcomes kept,
                       which expert produced which shuffled (a permutation of S[b, :] within every b).
                       Also the share of branch points whose branches do not all agree.
    2 skills transfer  at the branch points where the router chose another expert (e_r(b) != e):
                       d_e(b) = 1[S[b, e] = h_e] - mean_{e' != e} 1[S[b, e'] = h_e], D_e = mean_b d_e(b):
                       e forced vs the other experts forced at the same states. Per expert and pooled over
                       every (e, b) pair. Null: the same within-branch-point permutation.
    3 recovery         at branch points after a detected missed grasp, the item not held now: holding_after
                       (and success where it was run to the end) of the grasp expert's branch vs the free
                       branch (e_r), paired on the state; exact McNemar and Newcombe's paired interval
                       (analysis/proportions.paired).
                       A branch point where the router already picked the grasp expert is a tie.
Sidedness: permutation p one-sided (upper tail), p = (1 + #{null >= observed}) / (1 + N) (null_summary);
McNemar two-sided. Intervals 95%, bootstrap over EPISODES (all of an episode's branch points together: its
branch points share a policy state history, so they are not independent draws); the MI's centred on the
estimate (mutual_information.interval: a repeated episode inflates an information measure), the rates' and
differences' percentile intervals.
The state-alone baseline of test 1: H(S | B) (skill entropy within branch points) against H(S): the share
1 - H(S | B) / H(S) is what "the state decides the skill" explains, I(E; S) / H(S) what the expert does.
Writes <out>/interventions_summary.json (atomically), interventions_heatmap.png (P(skill | forced expert))
and interventions_transfer.png. docs/interventions.md, "The three tests", has the simulations behind them.
"""

import json
import os
import sys
from pathlib import Path
from dataclasses import asdict, dataclass

import numpy as np

import cli
from fileio import write_text
from analysis.mutual_information import interval, null_summary
from analysis.proportions import paired

HEADLINE = ("sizes", "home_skills", "experts_differ", "skills_transfer", "recovery")  # what analyze.py keeps
P_RULE = "one-sided (upper tail), p = (1 + #{null >= observed}) / (1 + N)"


@dataclass
class InterventionsConfig:
    results: str = ""  # experiments/interventions.py's interventions.jsonl (also the first bare argument)
    alignment: str = ""  # analysis/alignment.py's alignment.json of the same policy: each expert's home skill
    home_skills: str = ""  # instead of --alignment: one skill per expert, comma-separated, "-" for none
    alignment_group: str = ""  # alignment.json group to read homes from; "" = "all", else its only group
    grasp_expert: int = -1  # test 3's grasp expert; -1 = the expert whose home is grasp (else most grasp)
    out: str = ""  # folder for the summary and figures; "" = the results file's folder
    permutations: int = 2000  # within-branch-point permutations per null (>= 2000 for published numbers)
    bootstrap: int = 2000  # resamples of whole episodes for the 95% intervals
    seed: int = 0  # permutations and bootstrap
    few: int = 10  # test 3 with fewer missed-grasp branch points than this is flagged as anecdotal
    films: str = ""  # experiments/interventions.py --film's GIFs; "" = films/ beside the results file
    strips: int = 3  # frame strips of at most this many filmed branch points (most distinct skills first)


# ------------------------------------------------------------------------------ reading the results
def skill_order():
    """The scripted expert's skill vocabulary (sim/scripted_expert.SKILLS), or None where the simulator's
    packages are missing (an analysis machine): then names are not checked and columns sort by name."""
    try:
        from sim.scripted_expert import SKILLS
    except ImportError:
        return None
    return list(SKILLS)


def read_interventions(path):
    """-> (header, [episode records], {"errors", "duplicates"}). A torn last line (a killed run) is skipped;
    an episode key written twice keeps its last record."""
    if not os.path.isfile(path):
        raise SystemExit(
            f"--results={path} does not exist; pass experiments/interventions.py's <out>/interventions.jsonl"
        )
    header, records = None, {}
    with open(path) as f:
        for i, line in enumerate(f):
            try:
                rec = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError):
                continue
            if i == 0:
                if rec.get("kind") != "interventions":
                    raise SystemExit(
                        f"{path}: line 1 is not an interventions header ({{'kind': 'interventions', ...}}); "
                        "is it experiments/interventions.py's results file? (eval_libero.py files go to "
                        "analysis/analyze.py)"
                    )
                header = rec
            elif "episode" in rec:
                records.setdefault(rec["episode"], []).append(rec)
    if header is None:
        raise SystemExit(f"{path} is empty: run experiments/interventions.py (or resume it) first")
    episodes = [r[-1] for r in records.values()]
    notes = {
        "errors": sum(e.get("error") is not None for e in episodes),
        "duplicates": sum(len(r) - 1 for r in records.values()),
    }
    ok = [e for e in episodes if e.get("error") is None]
    if not ok:
        raise SystemExit(f"{path} holds no finished episode without an error ({notes['errors']} with one)")
    return header, ok, notes


@dataclass
class Branches:
    """Every complete branch point of a results file as arrays (B branch points, E experts)."""

    skill: np.ndarray  # (B, E) int: detected skill id of the first forced chunk of expert e's branch
    holding: np.ndarray  # (B, E) bool: the task's object held after the forced chunk(s)
    success: np.ndarray  # (B, E) float: 1/0 success of the branch run to the end, nan when not run
    router: np.ndarray  # (B,) int: the router's pick e_r (its branch is the free policy)
    missed: np.ndarray  # (B,) bool: a missed grasp detected before the branch point
    episode: np.ndarray  # (B,) int: index into `episodes`
    task: np.ndarray  # (B,) int: index into `tasks`
    names: list  # skill id -> name
    episodes: list  # episode keys
    tasks: list  # (suite, task_id)
    incomplete: int  # branch points left out: not exactly one branch per expert


BRANCH_FIELDS = ("expert", "skills", "holding_after", "success")


def tabulate(header, episodes, path="results", extra_names=()):
    """-> Branches of the error-free episodes. A branch point needs one branch per expert 0..E-1 (else it is
    left out and counted); a malformed record is refused with what it lacks."""
    E = header.get("protocol", {}).get("num_experts")
    if not isinstance(E, int) or E < 2:
        raise SystemExit(f"{path}: the header's protocol.num_experts is {E!r}; interventions need E >= 2")
    order, seen = skill_order(), []
    rows, incomplete = [], 0
    tasks = sorted({(e["suite"], e["task_id"]) for e in episodes})
    for i, ep in enumerate(episodes):
        for j, bp in enumerate(ep.get("branch_points", [])):
            need = ("router_expert", "missed_grasp_before", "holding", "branches")
            lacking = [k for k in need if k not in bp] or [
                f"branches[{n}].{k}"
                for n, br in enumerate(bp["branches"])
                for k in BRANCH_FIELDS
                if k not in br
            ]
            if lacking:
                raise SystemExit(f"{path}: episode {ep['episode']} branch point {j} lacks {lacking[:3]}")
            if not 0 <= bp["router_expert"] < E:
                raise SystemExit(
                    f"{path}: episode {ep['episode']} branch point {j} has router_expert "
                    f"{bp['router_expert']}, but the header says num_experts={E}: not one run's file"
                )
            by = {br["expert"]: br for br in bp["branches"]}
            if (
                sorted(by) != list(range(E))
                or len(bp["branches"]) != E
                or not all(by[e]["skills"] for e in by)
            ):
                incomplete += 1
                continue
            seen += [by[e]["skills"][0] for e in range(E)]
            rows.append((i, tasks.index((ep["suite"], ep["task_id"])), bp, [by[e] for e in range(E)]))
    if not rows:
        raise SystemExit(f"{path}: no complete branch point (one branch per expert) in its episodes")
    names = sorted(
        set(seen) | set(extra_names), key=lambda s: (order.index(s) if s in (order or []) else 99, s)
    )
    sid = {s: k for k, s in enumerate(names)}
    return Branches(
        skill=np.array([[sid[br["skills"][0]] for br in b] for *_, b in rows]),
        holding=np.array([[bool(br["holding_after"]) for br in b] for *_, b in rows]),
        success=np.array(
            [[np.nan if br["success"] is None else float(br["success"]) for br in b] for *_, b in rows]
        ),
        router=np.array([bp["router_expert"] for _, _, bp, _ in rows]),
        # a recovery opportunity: a grasp was missed earlier and the item is not held now (a later grasp that
        # held is no miss to recover from)
        missed=np.array([bool(bp["missed_grasp_before"]) and not bp["holding"] for _, _, bp, _ in rows]),
        episode=np.array([i for i, *_ in rows]),
        task=np.array([k for _, k, *_ in rows]),
        names=names,
        episodes=[e["episode"] for e in episodes],
        tasks=tasks,
        incomplete=incomplete,
    )


def homes_from_alignment(path, E, group=""):
    """-> (home skill name or None per expert, P(grasp | expert) (E,) or None, where it was read).

    h_e = argmax_s C[e, s] of the router's contingency on held-out demos (alignment.json
    groups[group].scores.moe.contingency, columns skill_names); an expert that got no chunk has no home."""
    from fileio import read_json

    try:
        a = read_json(path, SystemExit, "re-run analysis/alignment.py")
    except FileNotFoundError:
        raise SystemExit(f"--alignment={path} does not exist; pass analysis/alignment.py's alignment.json")
    groups = a.get("groups", {})
    g = group or ("all" if "all" in groups else (next(iter(groups)) if len(groups) == 1 else None))
    if g not in groups or "moe" not in groups[g].get("scores", {}):
        raise SystemExit(
            f"--alignment={path}: no MoE contingency in group {g!r} (groups {sorted(groups)}): pass "
            "--alignment-group=NAME, or the raw alignment.json of an MoE policy (not publish's condensed "
            "copy)"
        )
    C = np.asarray(groups[g]["scores"]["moe"]["contingency"])  # (E, S) chunks
    if len(C) != E:
        raise SystemExit(
            f"--alignment={path} scores {len(C)} experts, the interventions ran {E}: not the same policy"
        )
    names = a["skill_names"]
    homes = [names[int(row.argmax())] if row.sum() > 0 else None for row in C]
    share = C[:, names.index("grasp")] / np.maximum(C.sum(1), 1) if "grasp" in names else None
    return homes, share, f"{path} [{g}]"


def parse_home_skills(text, E):
    """--home-skills=grasp,lift,-,place -> ["grasp", "lift", None, "place"]; one per expert."""
    homes = [None if h in ("-", "none") else h for h in text.split(",")]
    order = skill_order()
    bad = [h for h in homes if h is not None and order is not None and h not in order]
    if len(homes) != E or bad:
        raise SystemExit(
            f"--home-skills={text}: give {E} comma-separated skills (one per expert, '-' for none)"
            + (f"; {bad} are not skills ({', '.join(order)})" if bad else f", not {len(homes)}")
        )
    return homes


# ------------------------------------------------------------------------------ the statistics
def mi_batch(tables):
    """Plug-in I in nats of each (..., E, S) count table -> (...); mutual_information.mutual_info, vectorised
    over the permutations (an empty table scores 0)."""
    t = np.asarray(tables, dtype=np.float64)
    n = t.sum((-1, -2), keepdims=True)
    outer = t.sum(-1, keepdims=True) * t.sum(-2, keepdims=True)  # a_e b_s
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(t > 0, t / n * np.log(n * t / outer), 0.0)
    return np.maximum(terms.sum((-1, -2)), 0.0)


def tables(skill, S, strata=None, K=1):
    """(P, B, E) skill ids -> (P, K, E, S) counts C[p, k, e, s] = #{b in stratum k : skill[p, b, e] = s}."""
    P, B, E = skill.shape
    k = np.zeros(B, np.int64) if strata is None else np.asarray(strata)
    keys = ((np.arange(P)[:, None, None] * K + k[None, :, None]) * E + np.arange(E)) * S + skill  # (P, B, E)
    return np.bincount(keys.ravel(), minlength=P * K * E * S).reshape(P, K, E, S)


def within_branch_points(skill, rng, P):
    """(B, E) -> (P, B, E): each row's outcomes shuffled among the experts, independently per branch point and
    draw. Keeps every branch point's set of outcomes (its state's skills) and every expert's share of the
    branches; only which expert produced which outcome at a state is random: H0 "the expert has no effect"."""
    return rng.permuted(np.broadcast_to(skill, (P, *skill.shape)), axis=-1)  # (P, B, E) each row shuffled


def entropy_rows(skill, S):
    """Plug-in skill entropy of each row (B, E) -> (B,) nats: the spread of outcomes at one state."""
    counts = np.stack([(skill == s).sum(-1) for s in range(S)], -1) / skill.shape[-1]  # (B, S)
    with np.errstate(divide="ignore", invalid="ignore"):
        return -np.where(counts > 0, counts * np.log(counts), 0.0).sum(-1)


def episode_resamples(units, n, rng):
    """n bootstrap resamples of the rows (B,): whole units (episodes) drawn with replacement, each bringing
    all of its rows; units = np.arange(B) is the naive resampling of branch points."""
    groups = [np.flatnonzero(units == u) for u in np.unique(units)]
    return [
        np.concatenate([groups[i] for i in rng.integers(len(groups), size=len(groups))]) for _ in range(n)
    ]


def percentile(values):
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return [float(x) for x in np.percentile(v, [2.5, 97.5])] if len(v) else [None, None]


def experts_differ_stats(skill, task, S, K):
    """(P, B, E) -> (I(E; S) (P,), I(E; S | task) (P,)) in nats."""
    t = tables(skill, S, task, K)  # (P, K, E, S)
    weight = t.sum((-1, -2)) / t.sum((-1, -2, -3))[:, None]  # (P, K) P(task k)
    return mi_batch(t.sum(1)), (weight * mi_batch(t)).sum(-1)


def experts_differ(br, perms, boots, rng, block=250):
    """Test 1: does the detected skill depend on the forced expert at the same state?"""
    S, K = len(br.names), len(br.tasks)
    mi, cmi = (x[0] for x in experts_differ_stats(br.skill[None], br.task, S, K))
    null = [
        experts_differ_stats(within_branch_points(br.skill, rng, n), br.task, S, K)
        for n in np.diff(np.r_[0:perms:block, perms])
    ]
    null_mi, null_cmi = (np.concatenate(x) for x in zip(*null))
    boot = [experts_differ_stats(br.skill[None, i], br.task[i], S, K) for i in boots]
    boot_mi, boot_cmi = (np.array([b[k][0] for b in boot]) for k in (0, 1))
    disagree = (br.skill != br.skill[:, :1]).any(1)  # (B,) not all branches name one skill
    h_within = entropy_rows(br.skill, S)  # (B,)
    h_all = float(entropy_rows(br.skill.reshape(1, -1), S)[0])  # H(S) of every branch pooled
    return {
        "mi": null_summary(mi, null_mi) | interval(mi, boot_mi) | {"ci_percentile": percentile(boot_mi)},
        "cmi_given_task": null_summary(cmi, null_cmi) | interval(cmi, boot_cmi),
        "disagree_share": float(disagree.mean()),
        "disagree_share_ci": percentile([disagree[i].mean() for i in boots]),
        "state_alone": {
            "h_skill": h_all,
            "h_skill_given_branch_point": float(h_within.mean()),
            "share_explained_by_state": 1 - float(h_within.mean()) / h_all if h_all > 0 else None,
            "share_explained_by_expert": mi / h_all if h_all > 0 else None,
            "note": "I(E; S | B) with one branch per expert per state equals H(S | B) (every (e, b) cell "
            "holds one outcome): it is no test, and the shuffle within b leaves it unchanged; read it as "
            "what the state leaves for anything, the expert included, to explain",
        },
        "contingency": tables(br.skill[None], S)[0, 0].tolist(),
        "null": "within each branch point the E outcomes are permuted among the experts",
        "p_rule": P_RULE,
    }


def transfer_stats(skill, router, homes):
    """(P, B, E) -> per expert (own rate, others' rate, D_e) each (P, E) (nan where no home or no branch
    point), and the pooled D over every (e, b) pair (P,). See the module docstring, test 2."""
    P, B, E = skill.shape
    own, others, diff = (np.full((P, E), np.nan) for _ in range(3))
    total, count = np.zeros(P), 0
    for e, h in enumerate(homes):
        sel = router != e  # (B,) the states where e is an intervention
        if h is None or not sel.any():
            continue
        hit = skill[:, sel] == h  # (P, b, E)
        mine, rest = hit[..., e], (hit.sum(-1) - hit[..., e]) / (E - 1)  # (P, b)
        own[:, e], others[:, e] = mine.mean(1), rest.mean(1)
        diff[:, e] = own[:, e] - others[:, e]
        total, count = total + (mine - rest).sum(1), count + sel.sum()
    return own, others, diff, total / max(count, 1)


def skills_transfer(br, homes, perms, boots, rng, block=250):
    """Test 2: forced where the router chose another, does e make its home skill more than the others do?"""
    ids = [None if h is None or h not in br.names else br.names.index(h) for h in homes]
    own, others, diff, pooled = (x[0] for x in transfer_stats(br.skill[None], br.router, ids))
    null = [
        transfer_stats(within_branch_points(br.skill, rng, n), br.router, ids)
        for n in np.diff(np.r_[0:perms:block, perms])
    ]
    null_diff, null_pooled = np.concatenate([x[2] for x in null]), np.concatenate([x[3] for x in null])
    boot = [transfer_stats(br.skill[None, i], br.router[i], ids) for i in boots]
    per = []
    for e, h in enumerate(homes):
        n = int((br.router != e).sum())
        rep = {"expert": e, "home": h, "branch_points": n}
        if h is not None and n:
            rep |= {
                "rate_forced": float(own[e]),
                "rate_forced_ci": percentile([b[0][0, e] for b in boot]),
                "rate_others": float(others[e]),
                "rate_others_ci": percentile([b[1][0, e] for b in boot]),
                "difference": float(diff[e]),
                "difference_ci": percentile([b[2][0, e] for b in boot]),
                "p": null_summary(diff[e], null_diff[:, e])["p"],
            }
        per.append(rep)
    scored = [r for r in per if "difference" in r]
    return {
        "per_expert": per,
        "pooled": {
            "difference": float(pooled),
            "difference_ci": percentile([b[3][0] for b in boot]),
            "pairs": int(sum(r["branch_points"] for r in scored)),
            "experts": len(scored),
            **{k: v for k, v in null_summary(pooled, null_pooled).items() if k in ("p", "mean", "n")},
        },
        "homes": homes,
        "null": "within each branch point the E outcomes are permuted among the experts",
        "p_rule": P_RULE,
    }


def pick_grasp_expert(homes, grasp_share, given):
    """-> (expert, why) for test 3: --grasp-expert, else the expert whose home is grasp (several: the one with
    the highest grasp share), else the highest P(grasp | expert) on held-out demos, else None."""
    if given >= 0:
        return given, f"--grasp-expert={given}"
    home = [e for e, h in enumerate(homes) if h == "grasp"]
    if home and (len(home) == 1 or grasp_share is None):
        return home[0], "its home skill is grasp" + (" (the first of several)" if len(home) > 1 else "")
    if grasp_share is not None and grasp_share.max() > 0:
        pool = home or range(len(homes))
        e = max(pool, key=lambda x: grasp_share[x])
        return int(e), (
            f"home grasp, highest grasp share ({grasp_share[e]:.2f}) of those"
            if home
            else "no expert's home is grasp; it has the highest grasp share P(grasp | expert) = "
            f"{grasp_share[e]:.2f}"
        )
    return None, "no expert's home is grasp and no grasp share is known: pass --grasp-expert=N"


def recovery(br, grasp, why, boots, few):
    """Test 3: after a missed grasp, does forcing the grasp expert recover more than the free policy?"""
    sel = np.flatnonzero(br.missed)
    rep = {
        "branch_points": int(len(sel)),
        "episodes": int(len(np.unique(br.episode[sel]))),
        "grasp_expert": grasp,
        "grasp_expert_why": why,
    }
    if grasp is None or not len(sel):
        return rep | {"note": why if grasp is None else "no branch point after a detected missed grasp"}
    rep["router_picked_grasp_expert"] = int((br.router[sel] == grasp).sum())  # ties: the same branch
    if len(sel) < few:
        rep["note"] = f"only {len(sel)} branch points after a missed grasp (< {few}): anecdotal"
    free_expert = br.router
    for name, x in (("holding_after", br.holding.astype(np.float64)), ("success", br.success)):
        rows = np.arange(len(x))
        d = x[rows, grasp] - x[rows, free_expert]  # (B,) +1 recovered by the grasp expert only, -1 free only
        d[~br.missed] = np.nan  # nan also where a branch was not run to the end
        keep = [int(b) for b in sel if np.isfinite(d[b])]
        if not keep:
            rep[name] = None
            continue
        forced = {b: bool(x[b, grasp]) for b in keep}
        free = {b: bool(x[b, free_expert[b]]) for b in keep}
        rep[name] = paired(forced, free) | {
            "rate_grasp_expert": float(np.mean(list(forced.values()))),
            "rate_free": float(np.mean(list(free.values()))),
            # the pairs of one episode share its history: an interval that resamples episodes beside them
            "difference_ci95_episode_bootstrap": percentile(
                [np.nanmean(d[i]) if np.isfinite(d[i]).any() else np.nan for i in boots]
            ),
            "mcnemar": "exact, two-sided: p = min(1, 2 P(X <= min(b, c))), X ~ Bin(b + c, 1/2) on the b + c "
            "discordant pairs",
        }
    return rep


# ------------------------------------------------------------------------------ figures
def film_labels(episodes, forced_chunks):
    """{film prefix: {"free" | "E<e>": text}}: what the skill detector named in each filmed rollout's forced
    chunks (experiments/interventions.py's film names), drawn on the strips."""
    out = {}
    for ep in episodes:
        free = {c["chunk"]: c["skill"] for c in ep.get("free", {}).get("chunks", [])}
        for bp in ep.get("branch_points", []):
            c = bp["chunk"]
            key = f"{ep['suite']}_t{ep['task_id']:02d}_trial{ep['trial']:02d}_c{c:02d}"
            skills = [free.get(k, "?") for k in range(c, c + forced_chunks)]
            out[key] = {"free": f"free (router E{bp['router_expert']}): {', '.join(skills)}"}
            for br in bp["branches"]:
                out[key][f"E{br['expert']}"] = f"E{br['expert']} forced: {', '.join(br['skills'])}"
    return out


def film_strips(films, out, labels=None, most=None, frames=5, scale=0.6):
    """<films>/<prefix>_{free,E0,E1,...}.gif (experiments/interventions.py --film) -> <out>/strip_<prefix>.png
    per branch point: one row per rollout (the free one, then each forced expert), `frames` frames evenly
    spaced over the forced chunks, the agent-view half of each at `scale` (its banner names the active
    expert), labels[prefix][row] (film_labels: the detected skills) written under each row's first frame;
    `most` strips at most, the branch points whose rollouts name the most distinct skills first."""
    from PIL import Image, ImageDraw

    groups = {}
    for p in sorted(Path(films).glob("*.gif")):
        prefix, _, who = p.stem.rpartition("_")
        groups.setdefault(prefix, {})[who] = p
    labels = labels or {}

    def distinct(prefix):  # skills named by its rollouts (labels: "who: skill, skill")
        return len({x.split(": ", 1)[-1] for x in labels.get(prefix, {}).values()})

    written = []
    for prefix in sorted(groups, key=lambda p: (-distinct(p), p))[:most]:
        gifs, rows = groups[prefix], []
        for who in ["free"] + sorted((w for w in gifs if w != "free"), key=lambda w: int(w[1:])):
            im, tiles = Image.open(gifs[who]), []
            for k in np.linspace(0, im.n_frames - 1, frames).round().astype(int):
                im.seek(int(k))
                f = im.convert("RGB")
                w, h = f.size
                tiles.append(f.crop((0, 0, w // 2, h)).resize((round(w / 2 * scale), round(h * scale))))
            row = Image.fromarray(np.concatenate([np.asarray(t) for t in tiles], 1))  # (h', frames w', 3)
            text = labels.get(prefix, {}).get(who)
            if text:
                d = ImageDraw.Draw(row)
                d.rectangle((0, row.height - 14, 8 + 6 * len(text), row.height), fill=(0, 0, 0))
                d.text((4, row.height - 13), text, fill=(255, 255, 255))
            rows.append(np.asarray(row))
        path = os.path.join(out, f"strip_{prefix}.png")
        Image.fromarray(np.concatenate(rows, 0)).save(path)
        written.append(path)
    return written


def plot_heatmap(table, names, path, title):
    """P(detected skill | forced expert): row-normalised, counts written in the cells (alignment's style)."""
    from analysis.analyze import heatmap

    table = np.asarray(table)
    keep = table.sum(0) > 0  # skills that occur
    t = table[:, keep]
    frac = t / np.maximum(t.sum(1, keepdims=True), 1)  # (E, S)
    heatmap(
        frac,
        [[str(n) for n in row] for row in t],
        [n for n, k in zip(names, keep) if k],
        [f"E{e}" for e in range(len(t))],
        "detected skill (first forced chunk)",
        "forced expert",
        "P(skill | forced expert)",
        path,
        title,
        (1.5 + 0.8 * keep.sum(), 1.2 + 0.45 * len(t)),
        120,
        rotate_x=True,
    )


def plot_transfer(per_expert, path, title):
    """Per expert: the rate of its home skill forced by it vs by the others at the same states, 95% bars."""
    import matplotlib.pyplot as plt

    rows = [r for r in per_expert if "difference" in r]
    if not rows:
        return False
    fig, ax = plt.subplots(figsize=(1.5 + 0.9 * len(rows), 3.2))
    x = np.arange(len(rows))
    for off, key, lab in ((-0.2, "rate_forced", "forced expert e"), (0.2, "rate_others", "other experts")):
        v = np.array([r[key] for r in rows])
        ci = np.array([[np.nan if c is None else c for c in r[f"{key}_ci"]] for r in rows])  # (n, 2)
        ax.bar(x + off, v, 0.38, label=lab, yerr=np.abs(ci.T - v), capsize=3)
    ax.set_xticks(x, [f"E{r['expert']}\n{r['home']}" for r in rows], fontsize=8)
    ax.set_ylabel("P(detected = e's home skill)")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


# ------------------------------------------------------------------------------ report
def fmt_ci(ci, f=".3f"):
    """[lo, hi] -> "[lo, hi]"; [x, lo, hi] -> "x [lo, hi]"."""
    text = "[-, -]" if ci[-2] is None else f"[{ci[-2]:{f}}, {ci[-1]:{f}}]"
    return f"{ci[0]:{f}} {text}" if len(ci) == 3 else text


def lines(summary):
    """The three tests, one line each (printed here and by analysis/analyze.py)."""
    s, t1, t2, t3 = (
        summary["sizes"],
        summary["experts_differ"],
        summary["skills_transfer"],
        summary["recovery"],
    )
    m, st = t1["mi"], t1["state_alone"]
    share = lambda x: "-" if x is None else f"{x:.0%}"  # noqa: E731
    out = [
        f"interventions: {s['episodes']} episodes, {s['branch_points']} branch points, E={s['experts']}",
        f"  1 experts differ: I(E;S) {m['observed']:.3f} nats {fmt_ci(m['ci'])} (within-branch-point null "
        f"mean {m['mean']:.3f}, p {m['p']:.4f}, N={m['n']}); "
        f"I(E;S|task) {t1['cmi_given_task']['observed']:.3f} (p {t1['cmi_given_task']['p']:.4f}); "
        f"branches disagree at {fmt_ci([t1['disagree_share'], *t1['disagree_share_ci']], '.0%')} of branch "
        f"points; of H(S) = {st['h_skill']:.3f} nats the state alone explains "
        f"{share(st['share_explained_by_state'])}, the expert {share(st['share_explained_by_expert'])}",
    ]
    if t2 is None:
        out.append("  2 skills transfer: no home skills (pass --alignment or --home-skills)")
    else:
        p = t2["pooled"]
        out.append(
            f"  2 skills transfer: pooled D {p['difference']:+.3f} {fmt_ci(p['difference_ci'])} over "
            f"{p['pairs']} (expert, branch point) pairs, p {p['p']:.4f}; "
            + "; ".join(
                f"E{r['expert']}({r['home']}) {r['rate_forced']:.2f} vs {r['rate_others']:.2f}, "
                f"p {r['p']:.4f}"
                for r in t2["per_expert"]
                if "difference" in r
            )
        )
    h = t3.get("holding_after")
    if not h:
        out.append(f"  3 recovery: {t3.get('note', 'not tested')} ({t3['branch_points']} branch points)")
    else:
        ci = h["difference_ci95_newcombe"]
        out.append(
            f"  3 recovery: {t3['branch_points']} branch points after a missed grasp ({t3['episodes']} "
            f"episodes), grasp expert E{t3['grasp_expert']}: holding_after {h['rate_grasp_expert']:.2f} "
            f"vs free "
            f"{h['rate_free']:.2f}, diff {h['difference']:+.2f} [{ci[0]:+.2f}, {ci[1]:+.2f}] (Newcombe), "
            f"discordant {h['first_only']}:{h['second_only']}, ties {h['same_outcome']} (router picked it "
            f"{t3['router_picked_grasp_expert']}), McNemar exact two-sided p {h['mcnemar_exact_p']:.4f}"
            + (f"; {t3['note']}" if "note" in t3 else "")
        )
    out.append(f"  p: permutation {P_RULE}; McNemar two-sided; intervals 95%, episode bootstrap")
    return out


def find_summary(spec, folders):
    """analysis/analyze.py's --interventions -> (summary or None, where from). spec: an
    interventions_summary.json, an interventions.jsonl (analysed here with the defaults: no home skills, so
    tests 2 and 3 wait for --alignment), or a folder; "" looks in `folders` (the eval results' folders). In a
    folder the summary is read when it is newer than the results file beside it, else the results are
    analysed again with the options the summary was made with."""
    if spec.endswith((".json", ".jsonl")) and not os.path.isfile(spec):
        raise SystemExit(f"--interventions={spec} does not exist; pass a summary, a results file or a folder")
    if spec.endswith(".json"):
        from fileio import read_json

        return read_json(spec, SystemExit, "re-run python -m analysis.interventions"), spec
    if spec.endswith(".jsonl"):
        return analyse(InterventionsConfig(results=spec, out=os.path.dirname(os.path.abspath(spec)))), spec
    for folder in [spec] if spec else folders:
        summary, results = (
            os.path.join(folder, n) for n in ("interventions_summary.json", "interventions.jsonl")
        )
        fresh = os.path.isfile(summary) and (
            not os.path.isfile(results) or os.path.getmtime(summary) >= os.path.getmtime(results)
        )
        if fresh or not os.path.isfile(results):
            if os.path.isfile(summary):
                return find_summary(summary, [])
            continue
        if os.path.isfile(summary):  # stale: the run went on since; re-run it with the options it had
            old = find_summary(summary, [])[0].get("config", {})
            return analyse(InterventionsConfig(**old | {"results": results, "out": folder})), results
        return find_summary(results, [])
    if spec:
        raise SystemExit(
            f"--interventions={spec}: no interventions_summary.json or interventions.jsonl in it"
        )
    return None, None


def check_options(cfg):
    rules = [
        ("permutations", cfg.permutations >= 1, ">= 1 (2000 or more for published numbers)"),
        ("bootstrap", cfg.bootstrap >= 1, ">= 1"),
        ("few", cfg.few >= 0, ">= 0"),
    ]
    bad = [f"--{k}={getattr(cfg, k)} must be {why}" for k, ok, why in rules if not ok]
    if cfg.alignment and cfg.home_skills:
        bad.append("give --alignment or --home-skills, not both")
    if not cfg.results:
        bad.append("the results file is required: python -m analysis.interventions RESULTS.jsonl")
    if bad:
        raise SystemExit("; ".join(bad))


def analyse(cfg):
    check_options(cfg)
    header, episodes, notes = read_interventions(cfg.results)
    E = header.get("protocol", {}).get("num_experts")
    homes, share, source = [None] * (E if isinstance(E, int) else 0), None, None
    if cfg.alignment:
        homes, share, source = homes_from_alignment(cfg.alignment, E, cfg.alignment_group)
    elif cfg.home_skills:
        homes, source = parse_home_skills(cfg.home_skills, E), "--home-skills"
    if not 0 <= cfg.grasp_expert < E and cfg.grasp_expert != -1:
        raise SystemExit(
            f"--grasp-expert={cfg.grasp_expert}: an expert id 0..{E - 1}, or -1 (from the homes)"
        )
    br = tabulate(header, episodes, cfg.results, [h for h in homes if h])
    rng = np.random.default_rng(cfg.seed)
    boots = episode_resamples(br.episode, cfg.bootstrap, rng)
    grasp, why = pick_grasp_expert(homes, share, cfg.grasp_expert)
    summary = {
        "results": cfg.results,
        "config": asdict(cfg),
        "protocol": header.get("protocol", {}),
        "sizes": {
            "episodes": int(len(np.unique(br.episode))),
            "branch_points": int(len(br.router)),
            "experts": E,
            "incomplete_branch_points_left_out": br.incomplete,
            "episodes_with_error_left_out": notes["errors"],
            "duplicate_episode_records": notes["duplicates"],
        },
        "skill_names": br.names,
        "home_skills": {"skills": homes, "source": source},
        "experts_differ": experts_differ(br, cfg.permutations, boots, rng),
        "skills_transfer": skills_transfer(br, homes, cfg.permutations, boots, rng) if any(homes) else None,
        "recovery": recovery(br, grasp, why, boots, cfg.few),
        "intervals": f"95%, {cfg.bootstrap} resamples of whole episodes (all their branch points together)",
        "p_rule": f"permutation: {P_RULE}, {cfg.permutations} within-branch-point shuffles; McNemar "
        "two-sided",
    }
    out = cfg.out or os.path.dirname(os.path.abspath(cfg.results))
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:
        raise SystemExit(f"--out={out}: cannot create it ({e.strerror or e}); choose a writable folder")
    proto = summary["protocol"]
    name = f"{proto.get('backbone', 'policy')}, {proto.get('router_input', '?')} router"
    m = summary["experts_differ"]["mi"]
    summary["figures"] = {"heatmap": os.path.join(out, "interventions_heatmap.png")}
    plot_heatmap(
        summary["experts_differ"]["contingency"],
        br.names,
        summary["figures"]["heatmap"],
        f"{name}: forced expert vs detected skill, I {m['observed']:.3f} nats, p {m['p']:.4f}",
    )
    if summary["skills_transfer"] and plot_transfer(
        summary["skills_transfer"]["per_expert"],
        os.path.join(out, "interventions_transfer.png"),
        f"{name}: home skill when forced vs others at the same states",
    ):
        summary["figures"]["transfer"] = os.path.join(out, "interventions_transfer.png")
    films = cfg.films or os.path.join(os.path.dirname(os.path.abspath(cfg.results)), "films")
    if os.path.isdir(films) and cfg.strips:
        labels = film_labels(episodes, int(proto.get("forced_chunks", 1)))
        summary["figures"]["strips"] = film_strips(films, out, labels, cfg.strips)
    write_text(os.path.join(out, "interventions_summary.json"), json.dumps(summary, indent=1))
    print("\n".join(lines(summary)))
    print(f"wrote {out}/interventions_summary.json and the PNGs")
    return summary


if __name__ == "__main__":
    argv = sys.argv[1:]
    if argv and not argv[0].startswith("-"):  # the results file as the first bare argument
        argv = [f"--results={argv[0]}", *argv[1:]]
    analyse(cli.parse(InterventionsConfig, argv, doc=__doc__))
