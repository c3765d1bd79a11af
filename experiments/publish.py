"""The offline recipe's last stage: its run folder -> experiments/results/<preset>[_seed<N>]/ (results.json,
table.md and the figures); the headline run (HEADLINE: cpu-long, seed 0) is the README's.

Every number carries the command, the commit and the package versions that produced it. A tree with
uncommitted changes to tracked files is refused; --allow-dirty publishes anyway, to names with a _dirty suffix
(experiments/results/<preset>[_seed<N>]_dirty/), never over a clean record.

Success rates come with Wilson 95% intervals, pairs with McNemar and Newcombe (analysis/proportions.py).
Competence claims are read off intervals, not point estimates (competence()):
    ">= 50%"                 the Wilson 95% lower bound >= 0.5 (beside it the exact one-sided binomial
                             p = P(X >= k | n, 1/2), upper tail)
    "MoE within 10 points"   the lower bound of the paired 95% interval for MoE - dense (Newcombe's hybrid
                             score interval for paired proportions, his method 10) above -0.10:
                             non-inferiority
proportions.episodes_for_rate and episodes_for_paired_margin size an evaluation for them (docs/offline.md).
"""

import json
import os
import shutil
import subprocess
from dataclasses import asdict
from pathlib import Path

import numpy as np

from fileio import write_text
from analysis.proportions import binomial_upper_p, cell, paired

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"  # one folder per published run: <preset>[_seed<N>]/


def git_state():
    """-> (HEAD commit, whether tracked files differ from it): the record names its code."""
    head = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    return head, bool(dirty)


def git_commit():
    head, dirty = git_state()
    return head + ("+uncommitted changes" if dirty else "")


def record_suffix(allow_dirty):
    """The results' name suffix: "" on a clean tree, "_dirty" with allow_dirty, otherwise refused (a results
    file names the code that made it)."""
    if not git_state()[1]:
        return ""
    if not allow_dirty:
        raise SystemExit(
            "publish: the tree has uncommitted changes to tracked files; commit them (the "
            "record names its commit) or pass --allow-dirty to publish to *_dirty files"
        )
    return "_dirty"


def success(results_files):
    """{run: {suite: {"tasks": {task: {k, n, rate, wilson95}}, "pooled": {...}}}} of free, error-free
    episodes."""
    from analysis.analyze import read_results

    out = {}
    for name, path in results_files:
        if not Path(path).exists():
            continue
        header, episodes = read_results(str(path))
        per = {}
        for e in episodes:
            if e["error"] is None and e["variant"] == "free":
                per.setdefault(e["task_id"], []).append(bool(e["success"]))
        suite = header["protocol"]["suite"]
        out.setdefault(name, {})[suite] = {
            "tasks": {str(t): cell(v) for t, v in sorted(per.items())},
            "pooled": cell(sum(per.values(), [])),  # tasks/trials: the first invocation's
            "protocol": {k: v for k, v in header["protocol"].items() if k not in ("tasks", "trials")},
        }
    return out


def training(out):
    runs = {}
    for name in ("moe", "dense"):
        log = out / name / "log.jsonl"
        if not log.exists():
            continue
        recs = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
        train = [r for r in recs if "fm_loss" in r]
        val = [(r["step"], r["val_fm_loss"]) for r in recs if "val_fm_loss" in r]
        runs[name] = {
            "steps": train[-1]["step"] + 1 if train else 0,
            "val_fm_loss": val,
            "train_fm_loss_last": train[-1]["fm_loss"] if train else None,
            "ms_per_step_median": float(np.median([r["dt_ms"] for r in train[1:]]))
            if len(train) > 1
            else None,
            "train": [(r["step"], r["fm_loss"]) for r in train],
        }
    return runs


def first_trials(path, trials=None):
    """{(task, trial): success} of a results file's free, error-free episodes on init states 0..trials-1
    (None: all)."""
    from analysis.analyze import read_results

    return {
        (e["task_id"], e["trial"]): bool(e["success"])
        for e in read_results(str(path))[1]
        if e["error"] is None and e["variant"] == "free" and (trials is None or e["trial"] < trials)
    }


def learning_curve(c, out):
    """{run: [{step, k, n, rate, wilson95}]}: success on init states 0..curve_trials-1 of the first eval set,
    for each kept policy and (the last point) the final one, whose full evaluation holds those same
    episodes."""
    from experiments import recipe

    suite = recipe.parse_sets(c.eval_sets)[0][0]
    curve = {}
    points = [
        (name, int(path.stem.split("_step_")[1][:6]), path)
        for name, *_, path, _, extra in recipe.curve_jobs(c, out)
        if not extra
    ]
    points += [(name, c.steps, path) for name, s, _, _, path in recipe.eval_jobs(c, out) if s == suite]
    for name, step, path in points:
        if not path.exists():
            continue
        curve.setdefault(name, []).append({"step": step, **cell(first_trials(path, c.curve_trials).values())})
    return {n: sorted(v, key=lambda p: p["step"]) for n, v in curve.items()}


def competence(moe, dense, pair, target=0.5, margin=0.10):
    """The competence claims read off intervals: ">= target" when the Wilson 95% lower bound is (the exact
    one-sided binomial p beside it), "MoE within `margin` of dense" when the paired 95% interval's lower bound
    for MoE - dense is above -margin (non-inferiority). moe, dense: cell()s; pair: paired(MoE, dense)."""
    out = {}
    if moe:
        out["moe_rate_test"] = {
            "rate": moe["rate"],
            "wilson95": moe["wilson95"],
            "target": target,
            "reached": bool(moe["wilson95"][0] >= target),
            "p_one_sided_binomial": binomial_upper_p(moe["k"], moe["n"], target),
            "rule": f"Wilson 95% lower bound >= {target}; p one-sided (upper tail), P(X >= k | n, {target})",
        }
    if pair:
        lo, hi = pair["difference_ci95_newcombe"]
        out["moe_minus_dense"] = {
            "difference": pair["difference"],
            "ci95": [lo, hi],
            "margin": -margin,
            "non_inferior": bool(lo > -margin),
            "episodes": pair["episodes"],
            "rule": f"paired 95% interval (Newcombe, method 10): lower bound > {-margin}",
        }
    return out


def moe_vs_dense(c, out):
    """{suite: paired(MoE, dense)} on every eval set: the same fixed init states and noise seeds."""
    from experiments import recipe

    files = {(n, s): path for n, s, _, _, path in recipe.eval_jobs(c, out) if path.exists()}
    return {
        s: paired(first_trials(files["moe", s]), first_trials(files["dense", s]))
        for n, s in files
        if n == "moe" and ("dense", s) in files
    }


def bf16_effect(c, out):
    """{run: {fp32, bf16: {k, n, rate, wilson95}, paired_fp32_first}}: the final policy in bf16 autocast
    against its own fp32 evaluation, on the same episodes (init states 0..bf16_trials-1 of the first eval set;
    same noise seeds)."""
    from experiments import recipe

    suite, effect = recipe.parse_sets(c.eval_sets)[0][0], {}
    for name in ("moe", "dense"):
        paths = [out / "eval" / f"{name}_{suite}.jsonl", out / "eval" / f"bf16_{name}_{suite}.jsonl"]
        if not all(p.exists() for p in paths):
            continue
        fp32, bf16 = (first_trials(p, c.bf16_trials or c.curve_trials) for p in paths)
        keys = sorted(set(fp32) & set(bf16))
        effect[name] = {
            "fp32": cell(fp32[x] for x in keys),
            "bf16": cell(bf16[x] for x in keys),
            "paired_fp32_first": paired(fp32, bf16),
        }
    return effect


def plot_learning_curve(curve, png, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3))
    for name, pts in sorted(curve.items()):
        s, r = np.array([p["step"] for p in pts]), np.array([p["rate"] for p in pts])
        lo, hi = np.array([p["wilson95"] for p in pts]).T
        ax.errorbar(
            s, r, yerr=[r - lo, hi - r], fmt="o-", capsize=3, label=f"{name} (n = {pts[-1]['n']} per point)"
        )
    ax.set_xlabel("optimiser step")
    save_success_axes(fig, ax, png, title)


def save_success_axes(fig, ax, png, title):
    """The success figures' common finish: a 0-1 axis with Wilson intervals, title, legend, PNG."""
    import matplotlib.pyplot as plt

    ax.set_ylim(0, 1)
    ax.set_ylabel("success (Wilson 95%)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)


def plot(results, train_runs, out_png_success, out_png_curves, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3))
    for i, (name, suites) in enumerate(sorted(results.items())):
        for suite, s in suites.items():
            tasks = list(s["tasks"]) + ["all"]
            cells = [s["tasks"][t] for t in s["tasks"]] + [s["pooled"]]
            x = np.arange(len(tasks)) + 0.2 * (2 * i - 1)
            rate = np.array([c["rate"] for c in cells])
            lo, hi = np.array([c["wilson95"] for c in cells]).T
            ax.bar(x, rate, 0.4, label=f"{name} ({suite})", yerr=[rate - lo, hi - rate], capsize=3)
            ax.set_xticks(np.arange(len(tasks)), [f"T{t}" if t != "all" else "all" for t in tasks])
    save_success_axes(fig, ax, out_png_success, title)
    fig, ax = plt.subplots(figsize=(6, 3))
    for name, r in train_runs.items():
        if r["train"]:
            s, l = np.array(r["train"]).T
            ax.plot(s, l, alpha=0.4, label=f"{name} train")
        if r["val_fm_loss"]:
            s, l = np.array(r["val_fm_loss"]).T
            ax.plot(s, l, "o-", label=f"{name} val (held-out episodes)")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("flow-matching loss")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(out_png_curves, dpi=120)
    plt.close(fig)


def targets(res, align, test=None, pairs=None):
    """The issue's targets, each with what was reached (specialisation on the held-out and the test set).
    Competence from intervals (competence()): pairs is moe_vs_dense()'s {suite: paired(MoE, dense)}."""
    moe = res.get("moe", {}).get("libero_object", {}).get("pooled")
    dense = res.get("dense", {}).get("libero_object", {}).get("pooled")
    pair = (pairs or {}).get("libero_object")
    judged = competence(moe, dense, pair)
    t = {
        "competence": {
            "moe_libero_object": moe,
            "dense_libero_object": dense,
            **judged,
            "reached_50pct_over_100_episodes": bool(
                moe and moe["n"] >= 100 and judged["moe_rate_test"]["reached"]
            ),
            "moe_within_10_points_of_dense": bool(judged.get("moe_minus_dense", {}).get("non_inferior")),
        }
    }
    for key, a in (("specialisation_libero_10", align), ("specialisation_libero_10_test_set", test)):
        g = (a or {}).get("groups", {}).get("libero_10")
        if g:
            t[key] = specialisation(g)
    return t


TARGET_BASELINES = (
    "time_quantile",
    "state_kmeans",
    "dense_kmeans",
)  # issue 13's; the others are reported beside


def specialisation(g):
    """Issue 13's specialisation target on one group's scores. Every p is one-sided (upper tail),
    p = (1 + #{null >= observed}) / (1 + N), against nulls that keep each episode's runs, task and length
    (alignment.ami_nulls, alignment.cmi_null; docs/offline.md, "How the nulls are chosen")."""
    m = g["scores"]["moe"]
    shift, swap, cmi = m["null_circular_shift"], m["null_task_swap"], m["cmi_given_time"]
    if "null_task_swap" not in cmi or "excess" not in shift:
        raise SystemExit(
            "alignment.json predates issue 32's nulls (its CMI null was the within-bin shuffle): "
            "delete it and re-run the align and testset stages"
        )
    cmi_null = cmi["null_task_swap"]
    return {
        "ami": m["ami"],
        "ami_ci": m["ami_ci"],
        "p_circular_shift": shift["p"],
        "p_task_swap": swap["p"],
        "ami_excess_over_shift_null": shift["excess"],
        "ami_excess_over_task_swap_null": swap["excess"],
        "beats": {b: v["beats"] for b, v in m["margin_over"].items()},
        "cmi": cmi["value"],
        "cmi_ci": cmi["ci"],
        "cmi_null_task_swap": cmi_null,
        # CMI counts as > 0 only above its null (the plug-in estimate is biased up), with p < 0.01
        "cmi_excess_over_null_ci": [x - cmi_null["mean"] for x in cmi["ci"]],
        "reached": bool(
            shift["p"] < 0.01
            and all(m["margin_over"].get(b, {}).get("beats") for b in TARGET_BASELINES)
            and cmi["ci"][0] > cmi_null["mean"]
            and cmi_null["p"] < 0.01
        ),
        "p_rule": "one-sided (upper tail), p = (1 + #{null >= observed}) / (1 + N)",
        # not a target: what the expert says of the skill that the state's k-means clusters do not
        "cmi_given_state_cluster": m.get("cmi_given_state"),
        "size": {
            "episodes": g["episodes"],
            "chunks": g["chunks"],
            "meets_300_chunks_30_episodes": g["meets_size_target"],
        },
    }


def table_md(doc):
    """The results as markdown tables (pasted into docs/offline.md; regenerated by every publish)."""
    pct = lambda c: (
        f"{100 * c['rate']:.0f}% ({c['k']}/{c['n']}; "
        f"{100 * c['wilson95'][0]:.0f}-{100 * c['wilson95'][1]:.0f})"
    )
    lines = [
        f"Preset `{doc['preset']}`, `{doc['command']}`, commit {doc['commit']}.",
        "",
        "| success (Wilson 95%) | " + " | ".join(doc["success"]) + " |",
        "|---|" + "---|" * len(doc["success"]),
    ]
    rows = sorted(
        {(s, t) for r in doc["success"].values() for s, v in r.items() for t in list(v["tasks"]) + ["all"]}
    )
    comp = doc.get("targets", {}).get("competence", {})
    for s, t in rows:
        cells = [doc["success"][n].get(s, {}) for n in doc["success"]]
        lines.append(
            f"| {s} {'T' + t if t != 'all' else '**all**'} | "
            + " | ".join(
                pct(c["pooled"] if t == "all" else c["tasks"][t])
                if c and (t == "all" or t in c["tasks"])
                else "-"
                for c in cells
            )
            + " |"
        )
    if comp.get("moe_rate_test"):
        r = comp["moe_rate_test"]
        lines += [
            "",
            f"Competence: MoE {100 * r['rate']:.0f}%, Wilson 95% [{100 * r['wilson95'][0]:.1f}, "
            f"{100 * r['wilson95'][1]:.1f}]: >= {100 * r['target']:.0f}% "
            f"{'shown' if r['reached'] else 'not shown'} (lower bound); exact binomial p = "
            f"{r['p_one_sided_binomial']:.3f}, one-sided (upper tail), "
            f"P(X >= k | n, {r['target']})",
        ]
    if comp.get("moe_minus_dense"):
        r = comp["moe_minus_dense"]
        lines += [
            "",
            f"MoE - dense on the same {r['episodes']} episodes: "
            f"{100 * r['difference']:+.0f} points, paired 95% [{100 * r['ci95'][0]:+.1f}, "
            f"{100 * r['ci95'][1]:+.1f}] (Newcombe, method 10): "
            f"within {-100 * r['margin']:.0f} points "
            f"{'shown' if r['non_inferior'] else 'not shown'} (lower bound)",
        ]
    for name, rows_ in (
        ("held-out", doc["alignment"]),
        ("test set (recorded apart)", doc.get("alignment_test_set")),
        ("in-sample (training episodes)", doc.get("alignment_in_sample_training_episodes")),
    ):
        if not rows_:
            continue
        for g, r in rows_["summary"].items():
            size = rows_.get("groups", {}).get(g)
            lines += [
                "",
                f"Alignment, {name}, group `{g}`"
                + (f" ({size['episodes']} episodes, {size['chunks']} chunks)" if size else ""),
                "",
                P_RULE,
                "",
                "| labels | AMI [95%] | AMI - shift null | AMI - swap null | NMI | NMI(task) | p shift "
                "| p task swap | CMI given time [95%] | CMI swap-null mean, p "
                "| CMI given state cluster (null mean, p) |",
                "|---|---|---|---|---|---|---|---|---|---|---|",
            ]
            num = lambda v, key: format(v[key], "+.3f") if key in v else "-"  # older records lack the excess
            lines += [
                f"| {n} | {v['ami']:.3f} [{v['ami_ci'][0]:.3f}, {v['ami_ci'][1]:.3f}] | "
                f"{num(v, 'ami_excess_shift')} | {num(v, 'ami_excess_swap')} | {v['nmi']:.3f} | "
                f"{v['nmi_task']:.3f} | {v['p_shift']:.3f} | {v['p_task_swap']:.3f} | "
                f"{v['cmi']:.3f} [{v['cmi_ci'][0]:.3f}, {v['cmi_ci'][1]:.3f}] | "
                f"{v['cmi_null_mean']:.3f}, {v['p_cmi']:.3f} | "
                + (
                    f"{v['cmi_state']:.3f} ({v['cmi_state_null_mean']:.3f}, {v['p_cmi_state']:.3f}) |"
                    if "cmi_state" in v
                    else "- |"
                )
                for n, v in r.items()
            ]
            forced = size and size.get("forced_loss")
            if forced:  # alignment.forced_losses: is the limit the router's picks or what the experts learnt?
                lines += [
                    "",
                    f"Flow-matching loss with each chunk's expert forced ({forced['draws']} draws): base FFN "
                    f"{forced['base']:.3f}, the router's picks {forced['router']:.3f}, the best-fitting "
                    f"expert (oracle) {forced['oracle']:.3f}; the router picks the oracle's expert for "
                    f"{100 * forced['router_picks_oracle']:.0f}% of chunks",
                ]
            margins = size and size.get("margins_over_baselines")
            if margins:
                lines += [
                    "",
                    "MoE's AMI margin [95%, paired]: "
                    + "; ".join(
                        f"over {b} {m['ami_diff']:+.3f} [{m['ci'][0]:+.3f}, {m['ci'][1]:+.3f}]"
                        for b, m in margins.items()
                    ),
                ]
    return "\n".join(lines) + "\n"


def condensed(align):
    """alignment.json without the per-chunk scores: summary, sizes, the MoE's margins and every null."""
    return align and {
        k: align[k]
        for k in ("split", "protocol", "skill_names", "num_experts", "summary", "usage_per_task")
        if k in align
    } | {
        "groups": {
            g: {k: v for k, v in r.items() if k != "scores"}
            | {
                "margins_over_baselines": r["scores"].get("moe", {}).get("margin_over"),
                "nulls": {
                    n: {
                        k: s[k]
                        for k in (
                            "null_circular_shift",
                            "null_task_swap",
                            "cmi_given_time",
                            "cmi_given_state",
                        )
                        if k in s
                    }
                    for n, s in r["scores"].items()
                },
            }
            for g, r in align["groups"].items()
        }
    }


P_RULE = (
    "p: one-sided (upper tail), p = (1 + #{null >= observed}) / (1 + N); nulls that keep each "
    "episode's expert runs, task and length (analysis/alignment.py)"
)
HEADLINE = ("cpu-long", 0)  # the preset and seed behind the README's results: experiments/results/cpu-long/


def publish(c, out, argv, timing):
    from analysis.analyze import read_results
    from eval_libero import package_versions

    from experiments import recipe

    dirty = record_suffix(getattr(c, "allow_dirty", False))  # refused on a dirty tree unless --allow-dirty
    seed = f"_seed{c.seed}" if c.seed else ""  # a second seed of the recipe publishes beside the first
    run_dir = RESULTS / f"{c.preset}{seed}{dirty}"  # a dirty tree's record says so in its folder's name
    prefix = run_dir.relative_to(ROOT).as_posix()  # the figures' paths as the results file records them
    commit = git_commit()  # before this stage rewrites the tracked figures
    res = success([(n, r) for n, _, _, _, r in recipe.eval_jobs(c, out)])
    pairs = moe_vs_dense(c, out)
    train_runs = training(out)
    align_path, train_path = out / "alignment" / "alignment.json", out / "alignment_train" / "alignment.json"
    align = json.loads(align_path.read_text()) if align_path.exists() else None
    test_path = out / "alignment_test" / "alignment.json"
    test = json.loads(test_path.read_text()) if test_path.exists() else None
    in_sample = json.loads(train_path.read_text()) if train_path.exists() else None
    demos_report = out / "demos_report.json"
    info = out / "demos" / "meta" / "info.json"
    dataset = None
    if info.exists():
        i = json.loads(info.read_text())
        dataset = {
            "episodes": i["total_episodes"],
            "frames": i["total_frames"],
            "image_size": i["features"]["observation.images.image"]["shape"][:2],
            "expert_success_rate": i.get("expert_success_rate"),
        }
        if demos_report.exists():
            r = json.loads(demos_report.read_text())
            dataset.update(
                cpu_seconds_per_demo=r["cpu_seconds_per_demo"],
                worker_wall_seconds_per_demo=r["worker_wall_seconds_per_demo"],
            )
    run_dir.mkdir(parents=True, exist_ok=True)
    figures = {}
    if res or train_runs:
        figures["success"], figures["curves"] = f"{prefix}/success.png", f"{prefix}/curves.png"
        plot(
            res,
            train_runs,
            ROOT / figures["success"],
            ROOT / figures["curves"],
            f"offline recipe, preset {c.preset}",
        )
    curve = learning_curve(c, out)
    if any(len(v) > 1 for v in curve.values()):
        figures["learning_curve"] = f"{prefix}/learning_curve.png"
        plot_learning_curve(
            curve,
            ROOT / figures["learning_curve"],
            f"success vs steps, preset {c.preset}, init states 0..{c.curve_trials - 1} of every task",
        )
    for folder, tag in (("alignment", ""), ("alignment_test", "test_")):
        for png in sorted((out / folder).glob("contingency_*.png")):
            figures[tag + png.stem] = f"{prefix}/{tag}{png.name}"
            shutil.copy(png, ROOT / figures[tag + png.stem])
    if (out / "alignment" / "usage_per_task.png").exists():
        figures["moe_expert_usage_per_task_heldout_demos"] = f"{prefix}/usage_heldout.png"
        shutil.copy(
            out / "alignment" / "usage_per_task.png",
            ROOT / figures["moe_expert_usage_per_task_heldout_demos"],
        )
    chunks = {}  # the routed chunks: a changed statistic re-scores this run (analysis/alignment.py --chunks)
    for folder, name in (("alignment", "chunks_heldout.npz"), ("alignment_test", "chunks_test.npz")):
        if (out / folder / "chunks.npz").exists():
            chunks[folder] = f"{prefix}/{name}"
            shutil.copy(out / folder / "chunks.npz", ROOT / chunks[folder])
    freq = out / "analysis" / "moe_libero_object_frequency.png"
    if freq.exists():
        figures["moe_expert_usage_per_task_rollouts"] = f"{prefix}/frequency.png"
        shutil.copy(freq, ROOT / figures["moe_expert_usage_per_task_rollouts"])
    doc = {
        "what": "docs/offline.md",
        "preset": c.preset,
        "config": asdict(c),
        "command": "python -m experiments.offline "
        + " ".join(a for a in argv if not a.startswith("--stages")),
        "published_by": "python -m experiments.offline " + " ".join(argv),
        "commit": commit,
        "eval_commands_first_invocation": {
            n: read_results(str(r))[0]["command"] for n, _, _, _, r in recipe.eval_jobs(c, out) if r.exists()
        },
        "versions": package_versions(),
        "machine": {"cpus": os.cpu_count(), "loadavg_at_publish": os.getloadavg()},
        "stage_wall_seconds": timing,
        "dataset": dataset,
        "training": {n: {k: v for k, v in r.items() if k != "train"} for n, r in train_runs.items()},
        "success": res,
        "moe_vs_dense_paired": pairs,
        "learning_curve": curve,
        "bf16_vs_fp32_success": bf16_effect(c, out),
        "alignment": condensed(align),
        "alignment_test_set": condensed(test),
        "alignment_in_sample_training_episodes": in_sample
        and {"note": "training episodes: in-sample, not a held-out result", "summary": in_sample["summary"]},
        "targets": targets(res, align, test, pairs),
        "figures": figures,
        "routed_chunks": chunks,
    }
    write_text(run_dir / "table.md", table_md(doc))
    write_text(run_dir / "results.json", json.dumps(doc, indent=1))
    print(f"wrote {prefix}/results.json and {len(figures)} figures")
    return doc
