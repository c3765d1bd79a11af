"""The paper's analyses (Sec. 4) from eval_libero.py results files; imports nothing of the model.

    python -m analysis.analyze --results=outputs/eval/libero_10-moe.jsonl
    python -m analysis.analyze --results=outputs/eval/libero_10-moe.jsonl,outputs/eval/libero_10-dense.jsonl
    python -m analysis.analyze --results=outputs/eval/libero_10-moe-force3c4-6.jsonl --timelines=3
    python -m analysis.analyze --results=outputs/eval/libero_10-moe.jsonl --interventions=runs/interventions

Per MoE results file, in out_dir:
    <name>_frequency.png   per-task selection frequency of every expert (Fig. 3 as a heatmap)
    <name>_timelines.png   episodes drawn as expert timelines, one colour per expert (Fig. 2); a
                           forced rollout is drawn under its free twin, forced chunks hatched (Sec. 4.4)
and for all files together summary.md (printed too) + summary.json: the expert roles, the success
table MoE vs dense per task and suite, the manual-routing pairs, and the three closed-loop intervention
tests (analysis/interventions.py) where an interventions_summary.json or interventions.jsonl is given
(--interventions) or lies beside a results file.

Definitions (thresholds are options; the paper gives no numbers, these are ours):
    frequency f[t, e] = share of task t's routing decisions that picked expert e (top-k: each of the k
        picks counts, so a row sums to k). Free chunks only: forced chunks and failed (error) episodes
        are left out.
    largely unused: f[t, e] < unused_threshold (0.05) on every task (paper: 6/16 largely unused)
    fires on t: f[t, e] >= fire_threshold (0.15)
    reusable: fires on >= reusable_min_tasks (3) tasks (paper: 35-45% on five tasks);
    task-specific: fires on 1 or 2 tasks (paper: ~66% on one task); diffuse: used, fires nowhere.
"""

import json
import os
import sys
import textwrap
from dataclasses import dataclass

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt
import numpy as np

import cli
from analysis import interventions
from sim import video


@dataclass
class AnalyzeConfig:
    results: str = ""  # comma-separated eval_libero.py results files (MoE and dense runs alike)
    out_dir: str = ""  # where figures and summary go; default: <first results file's folder>/analysis
    unused_threshold: float = 0.05  # largely unused: selection frequency below this on every task
    fire_threshold: float = (
        0.15  # an expert fires on a task when it takes at least this share of its decisions
    )
    reusable_min_tasks: int = 3  # firing on at least this many tasks = reusable; 1 to this-1 = task-specific
    timelines: int = 1  # episodes per task drawn as timelines (forced/free pairs are all drawn)
    interventions: str = ""  # interventions_summary.json, interventions.jsonl or their folder; "" = beside
    # the results files (analysis/interventions.py's three tests)


def read_results(path: str):
    """-> (header dict or None, [episode records]); a torn last line (a killed run) is skipped."""
    header, episodes = None, []
    with open(path) as f:
        for line in f:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if rec.get("type") == "header":
                header = header or rec
            elif rec.get("type") == "episode":
                episodes.append(rec)
    return header, episodes


PROTOCOL_FIELDS = ("policy", "num_experts", "top_k")
CHUNK_FIELDS = ("chunk", "t", "forced", "expert")
EPISODE_FIELDS = ("suite", "task_id", "trial", "variant", "success", "error", "steps", "chunks")


def load(path: str):
    """-> (header, [episode records]) of one results file: a header and at least one whole episode."""
    if not os.path.isfile(path):
        raise SystemExit(
            f"--results: {path} "
            + ("is a folder" if os.path.isdir(path) else "does not exist")
            + "; pass eval_libero.py results files (outputs/eval/<name>.jsonl)"
        )
    try:
        header, episodes = read_results(path)
    except UnicodeDecodeError:
        raise SystemExit(f"{path} is not text: is it an eval_libero.py results file (JSON lines)?") from None
    if header is None:
        with open(path) as f:
            first = f.readline()
        if '"interventions"' in first:
            raise SystemExit(f"{path} is an interventions results file: pass it as --interventions={path}")
        raise SystemExit(f"{path} has no header line: is it an eval_libero.py results file?")
    lacking = [k for k in PROTOCOL_FIELDS if k not in header.get("protocol", {})]
    if lacking:
        raise SystemExit(f"{path}: its header's protocol lacks {lacking}; rewrite it with eval_libero.py")
    for i, e in enumerate(episodes):
        lacking = [k for k in EPISODE_FIELDS if k not in e] or [
            f"chunks[{j}].{k}" for j, c in enumerate(e.get("chunks", [])) for k in CHUNK_FIELDS if k not in c
        ][:3]
        if lacking:
            raise SystemExit(f"{path}: episode record {i} lacks {lacking}; rewrite it with eval_libero.py")
    if not episodes:
        raise SystemExit(f"{path} holds no finished episodes yet: run (or --resume) its evaluation first")
    num_experts = header["protocol"]["num_experts"]
    bad = [
        (i, c["expert"])
        for i, e in enumerate(episodes)
        for c in e["chunks"]
        if c["expert"] is not None and not 0 <= c["expert"] < num_experts
    ]
    if bad:
        raise SystemExit(
            f"{path}: episode {bad[0][0]} has a chunk routed to expert {bad[0][1]}, but the header says "
            f"num_experts={num_experts} ({f'ids 0..{num_experts - 1}' if num_experts else 'a dense run'}): "
            "the file is not one run's"
        )
    return header, episodes


def label(header: dict) -> str:
    p = header["protocol"]
    kind = f"MoE E={p['num_experts']} k={p['top_k']}" if p["num_experts"] > 0 else "dense"
    return f"{kind} ({p['policy']})"


def selection_frequency(episodes: list, num_experts: int):
    """-> (tasks [(suite, task_id)], f (T, E) share of decisions, decisions per task (T,))."""
    tasks = sorted({(e["suite"], e["task_id"]) for e in episodes})
    picks = np.zeros((len(tasks), num_experts))
    decisions = np.zeros(len(tasks))
    for e in episodes:
        if e["error"] is not None or e["variant"] != "free":
            continue
        row = tasks.index((e["suite"], e["task_id"]))
        for c in e["chunks"]:
            if c["expert"] is None or c["forced"]:
                continue
            decisions[row] += 1
            for x in c.get("experts", [c["expert"]]):
                picks[row, x] += 1
    return tasks, picks / np.maximum(decisions, 1)[:, None], decisions


def expert_roles(freq: np.ndarray, tasks: list, cfg: AnalyzeConfig) -> list:
    """One dict per expert: role, the tasks it fires on, its mean and max frequency."""
    roles = []
    for e in range(freq.shape[1]):
        fires = [tasks[t][1] for t in np.flatnonzero(freq[:, e] >= cfg.fire_threshold)]
        if freq[:, e].max(initial=0) < cfg.unused_threshold:
            role = "largely unused"
        elif len(fires) >= cfg.reusable_min_tasks:
            role = "reusable"
        elif fires:
            role = "task-specific"
        else:
            role = "diffuse"
        roles.append(
            {
                "expert": e,
                "role": role,
                "fires_on_tasks": fires,
                "mean_freq": round(float(freq[:, e].mean()), 3),
                "max_freq": round(float(freq[:, e].max(initial=0)), 3),
            }
        )
    return roles


def task_name(task, single_suite: bool) -> str:
    suite, t = task
    return f"T{t}" if single_suite else f"{suite.replace('libero_', '')}:T{t}"


def heatmap(
    values, cells, xticks, yticks, xlabel, ylabel, bar_label, path, title, size, dpi, vmax=1.0, rotate_x=False
):
    """values (rows, cols) coloured on [0, vmax], cells[r][c] written in each cell ("" for none)."""
    fig, ax = plt.subplots(figsize=size)
    im = ax.imshow(values, cmap="viridis", vmin=0, vmax=vmax, aspect="auto")
    for r, row in enumerate(cells):
        for c, text in enumerate(row):  # white on dark cells, black on light ones
            ax.text(
                c,
                r,
                text,
                ha="center",
                va="center",
                fontsize=7,
                color="white" if values[r, c] < 0.6 * vmax else "black",
            )
    ax.set_xticks(
        range(len(xticks)),
        xticks,
        fontsize=8,
        rotation=45 if rotate_x else 0,
        ha="right" if rotate_x else "center",
    )
    ax.set_yticks(range(len(yticks)), yticks, fontsize=8)
    ax.set_xlabel(xlabel)
    if ylabel:
        ax.set_ylabel(ylabel)
    ax.set_title(textwrap.fill(title, width=int(10 * size[0])), fontsize=9)  # ~10 characters per inch
    fig.colorbar(im, ax=ax).set_label(bar_label, labelpad=8)  # clear of the bar's tick labels
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def plot_frequency(freq, tasks, decisions, path, title):
    """Per-task expert selection frequency (the paper's Fig. 2): rows tasks, columns experts."""
    single = len({s for s, _ in tasks}) == 1
    T, E = freq.shape
    cells = [[f"{f:.2f}" if f >= 0.01 else "" for f in row] for row in freq]  # visible cells only
    heatmap(
        freq,
        cells,
        [f"E{e}" for e in range(E)],
        [f"{task_name(k, single)} (n={int(n)})" for k, n in zip(tasks, decisions)],
        "expert",
        None,
        "selection frequency",
        path,
        title,
        (1.0 + 0.45 * E, 1.0 + 0.4 * T),
        130,
        max(freq.max(initial=0), 1e-9),
    )


def expert_color(e):
    """The GIFs' colour of expert e (libero_env.expert_color), as matplotlib's 0-1 RGB."""
    return tuple(c / 255 for c in video.expert_color(e))


def ranges(ids: list) -> str:
    """[1, 2, 3, 7] -> "1-3,7" (the --force-chunks syntax)."""
    out, start = [], None
    for i, x in enumerate(ids):
        start = x if start is None else start
        if i + 1 == len(ids) or ids[i + 1] != x + 1:
            out.append(f"{start}-{x}" if x > start else str(x))
            start = None
    return ",".join(out)


def pick_timelines(episodes: list, per_task: int) -> list:
    """The first `per_task` free episodes of each task, plus every forced episode under its free twin."""
    ok = [e for e in episodes if e["error"] is None]
    forced = {(e["suite"], e["task_id"], e["trial"]) for e in ok if e["variant"] == "forced"}
    rows, seen = [], {}
    for e in sorted(ok, key=lambda e: (e["suite"], e["task_id"], e["trial"], e["variant"] != "free")):
        key = (e["suite"], e["task_id"], e["trial"])
        if key in forced or seen.setdefault(e["task_id"], 0) < per_task:
            rows.append(e)
            if key not in forced:
                seen[e["task_id"]] += 1
    return rows


def plot_timelines(rows: list, path: str, title: str):
    """Fig. 2 style: one horizontal bar per episode, chunk c spans [t_c, t_{c+1}) in env steps."""
    fig, ax = plt.subplots(figsize=(10, 1.4 + 0.32 * len(rows)))
    longest = max(ep["steps"] for ep in rows)
    used = set()
    for y, ep in enumerate(rows):
        chunks = ep["chunks"]
        for i, c in enumerate(chunks):
            end = chunks[i + 1]["t"] if i + 1 < len(chunks) else ep["steps"]
            ax.broken_barh(
                [(c["t"], max(end - c["t"], 0.5))],
                (y - 0.4, 0.8),
                facecolors=expert_color(c["expert"]),
                edgecolor="black" if c["forced"] else "none",
                hatch="///" if c["forced"] else None,
                linewidth=0.6,
            )
            used.add(c["expert"])
        ax.text(
            ep["steps"] + 0.01 * longest, y, "success" if ep["success"] else "fail", va="center", fontsize=7
        )
    ax.set_yticks(
        range(len(rows)), [f"T{e['task_id']} trial {e['trial']} {e['variant']}" for e in rows], fontsize=7
    )
    ax.invert_yaxis()
    ax.set_xlim(0, 1.1 * longest)  # room for the success / fail labels
    ax.set_xlabel("env step (after the settle steps)")
    handles = [
        plt.Rectangle((0, 0), 1, 1, color=expert_color(e)) for e in sorted(used, key=lambda x: (x is None, x))
    ]
    names = ["dense" if e is None else f"E{e}" for e in sorted(used, key=lambda x: (x is None, x))]
    ax.legend(
        handles,
        names,
        loc="upper left",
        bbox_to_anchor=(1.01, 1),
        fontsize=7,
        title="expert (hatched: forced)",
        title_fontsize=7,
    )
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def success_table(runs: list) -> str:
    """Markdown: one row per (suite, task) and one per suite mean; one column per results file.

    Free episodes only (forced rollouts are an intervention, not the policy); errors are not counted.
    """
    cells, suites = {}, {}
    for i, (header, episodes) in enumerate(runs):
        for e in episodes:
            if e["error"] is None and e["variant"] == "free":
                cells.setdefault((e["suite"], e["task_id"], i), []).append(e["success"])
                suites.setdefault(e["suite"], set()).add(e["task_id"])
    names = [label(h) for h, _ in runs]
    lines = ["| suite | task | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(runs)]

    def cell(values):
        return f"{100 * np.mean(values):.1f} ({sum(values)}/{len(values)})" if values else "-"

    for suite in sorted(suites):
        for t in sorted(suites[suite]):
            lines.append(
                f"| {suite} | T{t} | "
                + " | ".join(cell(cells.get((suite, t, i), [])) for i in range(len(runs)))
                + " |"
            )
        pooled = [sum((cells.get((suite, t, i), []) for t in suites[suite]), []) for i in range(len(runs))]
        lines.append(f"| **{suite}** | all | " + " | ".join(f"**{cell(v)}**" for v in pooled) + " |")
    return "\n".join(lines)


def manual_routing_pairs(episodes: list) -> list:
    """Forced rollouts beside their free twins (same task, init state and noise)."""
    free = {
        (e["suite"], e["task_id"], e["trial"]): e
        for e in episodes
        if e["variant"] == "free" and e["error"] is None
    }
    pairs = []
    for f in episodes:
        twin = free.get((f["suite"], f["task_id"], f["trial"]))
        if f["variant"] != "forced" or f["error"] is not None or twin is None:
            continue
        forced_ids = [c["chunk"] for c in f["chunks"] if c["forced"]]
        pairs.append(
            {
                "task_id": f["task_id"],
                "trial": f["trial"],
                "forced_chunks": forced_ids,
                "forced_expert": sorted({c["expert"] for c in f["chunks"] if c["forced"]}),
                "router_chose": [c["expert"] for c in twin["chunks"] if c["chunk"] in forced_ids],
                "free": {"success": twin["success"], "steps": twin["steps"]},
                "forced": {"success": f["success"], "steps": f["steps"]},
            }
        )
    return pairs


def analyze(cfg: AnalyzeConfig) -> dict:
    paths = [p for p in cfg.results.split(",") if p]
    if not paths:
        raise SystemExit("--results=FILE[,FILE...] is required (eval_libero.py results files)")
    runs = [load(p) for p in paths]
    out_dir = cfg.out_dir or os.path.join(os.path.dirname(os.path.abspath(paths[0])), "analysis")
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as e:
        raise SystemExit(
            f"--out-dir={out_dir}: cannot create it ({e.strerror or e}); choose a writable folder"
        )
    md, summary = [], {"runs": [], "success_table": success_table(runs)}
    for path, (header, episodes) in zip(paths, runs):
        stem, p = os.path.splitext(os.path.basename(path))[0], header["protocol"]
        run = {
            "file": path,
            "label": label(header),
            "episodes": len(episodes),
            "errors": sum(e["error"] is not None for e in episodes),
        }
        rows = pick_timelines(episodes, cfg.timelines)
        if rows:
            run["timelines_png"] = os.path.join(out_dir, f"{stem}_timelines.png")
            plot_timelines(rows, run["timelines_png"], f"{label(header)}: expert per chunk")
        if p["num_experts"] > 0:
            tasks, freq, decisions = selection_frequency(episodes, p["num_experts"])
            roles = expert_roles(freq, tasks, cfg)
            run["frequency_png"] = os.path.join(out_dir, f"{stem}_frequency.png")
            plot_frequency(
                freq, tasks, decisions, run["frequency_png"], f"{label(header)}: selection frequency"
            )
            run.update(roles=roles, frequency=freq.round(4).tolist(), tasks=[list(t) for t in tasks])
            count = {
                r: sum(x["role"] == r for x in roles)
                for r in ("reusable", "task-specific", "diffuse", "largely unused")
            }
            md += [
                f"## {stem}: {label(header)}",
                "",
                f"{count['largely unused']}/{p['num_experts']} experts largely unused (below "
                f"{cfg.unused_threshold:.0%} of the decisions on every task); {count['reusable']} reusable "
                f"(fire, >= {cfg.fire_threshold:.0%}, on >= {cfg.reusable_min_tasks} tasks), "
                f"{count['task-specific']} "
                f"task-specific (fire on 1-{cfg.reusable_min_tasks - 1}), {count['diffuse']} diffuse.",
                "",
                "| expert | role | fires on tasks | mean freq | max freq |",
                "|---|---|---|---|---|",
            ]
            md += [
                f"| E{r['expert']} | {r['role']} | "
                f"{', '.join(f'T{t}' for t in r['fires_on_tasks']) or '-'} | "
                f"{r['mean_freq']:.3f} | {r['max_freq']:.3f} |"
                for r in roles
            ]
            md.append("")
        run["manual_routing"] = manual_routing_pairs(episodes)
        if run["manual_routing"]:
            md += [
                f"### manual routing ({stem})",
                "",
                "| task | trial | chunks | router chose | forced | free: success, steps | "
                "forced: success, steps |",
                "|---|---|---|---|---|---|---|",
            ]
            md += [
                f"| T{q['task_id']} | {q['trial']} | {ranges(q['forced_chunks'])} | {q['router_chose']} | "
                f"{q['forced_expert']} | "
                f"{q['free']['success']}, {q['free']['steps']} | "
                f"{q['forced']['success']}, {q['forced']['steps']} |"
                for q in run["manual_routing"]
            ]
            md.append("")
        summary["runs"].append(run)
    md += ["## Success rate (%, free episodes)", "", summary["success_table"], ""]
    found, where = interventions.find_summary(
        cfg.interventions, [os.path.dirname(os.path.abspath(p)) for p in paths]
    )
    if found:  # Q4: do the experts cause their skills? (the closed-loop branching runs)
        summary["interventions"] = {
            "file": where,
            **{k: found[k] for k in interventions.HEADLINE if k in found},
        }
        md += [
            f"## Closed-loop interventions ({where})",
            "",
            "    " + "\n    ".join(interventions.lines(found)),
            "",
        ]
    with open(os.path.join(out_dir, "summary.md"), "w") as f:
        f.write("\n".join(md))
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    print("\n".join(md))
    print(f"wrote {out_dir}/summary.md, summary.json and the PNGs")
    return summary


if __name__ == "__main__":
    analyze(cli.parse(AnalyzeConfig, sys.argv[1:], doc=__doc__))
