"""Do the experts specialise by skill? Router choices vs the scripted expert's ground-truth skill labels.

On the held-out demonstrations of the training run (its run/split.json; another dataset is refused), or on
every episode of a test set recorded apart from training (--episodes=test: one sharing an episode with it is
refused), teacher-forced: every n_action_steps frames of an episode (where closed-loop inference replans) the
policy encodes the dataset frame and its router picks an expert. A chunk's skill is the majority skill over
the frames it executes, [t, t + n_action_steps); the share of chunks whose frames cross a skill boundary is
reported.

    python -m analysis.alignment --policy=runs/moe/ckpt --dataset=runs/demos --dense=runs/dense/ckpt
    python -m analysis.alignment --policy=smolvla-tiny --num-experts=4 --dataset=runs/demos_smoke \\
        --val-fraction=1  # smoke

Metrics over chunks c with expert e_c and skill s_c (C[e, s] = #{c : e_c = e, s_c = s}, N chunks):
    AMI   = (I - E[I]) / (mean(H(E), H(S)) - E[I])   the headline: 0 at chance whatever E, S and N;
            E[I] under the hypergeometric (permutation) model, Vinh et al. 2010, as sklearn
    NMI   = I / mean(H(E), H(S))                     beside it; NMI(expert, task) too, to tell task
            experts (high) from phase or skill experts
    CMI   = I(E; S | B), B = E bins of normalised episode time: what the expert says of the skill
            that the clock does not; and I(E; S | K), K = the state's k-means cluster: what it says
            that the state does not
    purity / inverse purity                          majority shares, for reading the heatmaps
Nulls that keep each episode's expert runs (run lengths, switch times), its task and its length
(docs/offline.md, "How the nulls are chosen"; simulated in tests/test_nulls.py). Every p is one-sided (upper
tail), p = (1 + #{null >= observed}) / (1 + N) over N draws; each null's mean, sd and excess (value - mean):
    circular shift  each episode's expert sequence rolled to start at one of its own run starts: chance
                    given the runs; its mean is the run-corrected chance level. (A uniform offset cut a run
                    and joined the last chunk to the first: it leaked for sticky labels)
    task swap       each episode keeps its expert sequence and is scored against the skill trajectory of
                    another episode of its task (a permutation within the task), read at equal normalised
                    time at frame resolution (Chunks.skill_swaps): keeps task and phase: a clock passes it
    CMI's null      the task swap again. The plug-in CMI is biased upwards with few chunks per bin and cell (a
                    random labelling scores well above 0), so its interval alone says little: read it against
                    the null's mean (cmi_null_mean, cmi_excess = CMI - mean) and p. The within-bin shuffle it
                    replaces broke the runs: sticky skill-free experts "passed" it in most replications
AMI beside its excess over each null (ami_excess_shift, ami_excess_swap; z-scores too): AMI's own adjustment
is for i.i.d. labels, and sticky labels at chance score above 0 (+0.008 in tests/test_nulls.py); the excess
reads 0 there.
Baselines (k = E labels each), with the paired bootstrap interval of the router's AMI margin over each;
the first three are the ones the router must beat (issue 13), the others are reported beside them. Each
k-means (best of 10 starts, information.kmeans) is fit and z-scored within the group it is scored on: fit
on both suites at once, its clusters go to telling the suites apart (libero_10 got 1 of 4, AMI 0):
    time_quantile   E bins of normalised episode time (a pure clock)
    state_kmeans    k-means of the z-scored 8-d state
    dense_kmeans    (--dense) k-means of a dense policy's z-scored router-input features
    action_kmeans   k-means of the z-scored actions the chunk executes (the demonstration's,
                    n_action_steps x 7): what a router that sees the noised chunk could read off it
    init_router     the policy's router-input features through a freshly initialised router (not when it
                    sees a_t)
    random          uniform labels
95% intervals: bootstrap over resamples of whole held-out episodes, centred on the estimate
(information.interval). Every number is reported for all held-out chunks and per suite (libero_10's two-object
tasks are where skill is not time). Writes <out>/alignment.json, <out>/contingency_<group>.png (P(expert |
skill)), <out>/usage_per_task.png (expert selection frequency per task on the held-out chunks) and
<out>/chunks.npz: the routed chunks (each chunk's skill, episode, every assignment and feature matrix), which
--chunks re-scores without the policy or the dataset, for a changed statistic:
    python -m analysis.alignment --chunks=experiments/results/cpu-long/chunks_test.npz --out=outputs/rescored
With top-k > 1 the top-1 expert is used. Rollouts are not scored: they have no script, so no skill labels.
"""

import json
import os
import sys
from dataclasses import asdict, dataclass

import numpy as np

import cli
from fileio import write_text
from analysis.mutual_information import (
    ami,
    conditional_mi,
    contingency,
    interval,
    inverse_purity,
    kmeans,
    nmi,
    null_summary,
    purity,
)
from analysis.skill_chunks import Chunks, chunk_actions, chunk_labels, chunk_rows


# ------------------------------------------------------------------------------ figures
def plot_contingency(table, skill_names, path, title):
    """Heatmap of P(expert | skill): column-normalised, raw counts written in the cells."""
    from analysis.analyze import heatmap

    table = np.asarray(table)
    keep = table.sum(0) > 0  # skills that occur
    t, names = table[:, keep], [n for n, k in zip(skill_names, keep) if k]
    frac = t / np.maximum(t.sum(0, keepdims=True), 1)  # (E, S) P(expert | skill)
    heatmap(
        frac,
        [[str(n) for n in row] for row in t],
        names,
        [f"E{e}" for e in range(len(t))],
        "skill (ground truth: majority over the chunk's frames)",
        "expert",
        "P(expert | skill)",
        path,
        title,
        (1.0 + 0.8 * len(names), 1.0 + 0.45 * len(t)),
        120,
        rotate_x=True,
    )


# ------------------------------------------------------------------------------ running the model
@dataclass
class AlignConfig:
    policy: str = "smolvla-tiny"  # checkpoint folder / hub id, or a preset name (random init: smoke runs)
    num_experts: int = 4  # presets only: E
    top_k: int = 1  # presets only: experts per chunk
    dataset: str = "runs/demos"  # a sim/demos.py dataset (needs the "skill" column and info.json skill_names)
    val_fraction: float = (
        0.0  # presets only: held-out share (1 = every episode); a checkpoint uses its run's split
    )
    split_seed: int = 0  # presets only: the seed that picks the held-out episodes
    episodes: str = (
        "val"  # val: held out (the result); train: in-sample (a diagnostic); test: every episode of a
    )
    # --dataset recorded apart from training (sim/demos.py --seed=<other>; refused if it shares an episode
    # with it)
    n_action_steps: int = 10  # one routing decision per this many frames (eval_libero's replanning period)
    batch_size: int = 16  # frames per forward pass
    max_chunks: int = 0  # score at most this many chunks (0 = all): quick looks
    dense: str = ""  # optional dense checkpoint: its router-input features, k-means'd, as a floor
    out: str = "outputs/alignment"  # folder for alignment.json and the heatmaps
    seed: int = 0  # random-routing floor, nulls, bootstrap, noise for routers that see the noised chunk
    permutations: int = 1000  # draws of each episode-preserving null
    bootstrap: int = 1000  # resamples of held-out episodes for the 95% intervals
    device: str = "auto"  # auto = cuda > mps > cpu
    dtype: str = "auto"  # auto (bf16 autocast on CUDA, fp32 elsewhere) | fp32 | bf16 (autocast, any device)
    oracle_draws: int = 4  # MoE: (noise, time) pairs per chunk for each forced expert's loss (0 = no oracle)
    chunks: str = ""  # re-score a saved <out>/chunks.npz: no policy, no dataset (routing flags ignored)


def frames(ds, rows, keys) -> dict:
    """The dataset rows as one batch: each key stacked, plus their task strings."""
    import torch

    samples = [ds[int(p)] for p in rows]
    return {k: torch.stack([s[k] for s in samples]) for k in keys} | {"task": [s["task"] for s in samples]}


def teacher_forced(policy, ds, positions, batch_size, seed, device, dtype="auto"):
    """-> (top-1 expert per chunk (N,) or None for dense, router-input features (N, D))."""
    import torch

    from router import chunk_expert

    g = torch.Generator().manual_seed(seed)
    experts, feats = [], []
    cfg = policy.config
    with torch.no_grad(), cli.autocast(device, dtype):
        for i in range(0, len(positions), batch_size):
            batch = frames(ds, positions[i : i + batch_size], (*cfg.image_keys, "observation.state"))
            inp = policy.prepare(batch)
            _, _, context = policy.encode(inp)  # (B, 2 D_vlm): the router's input, eq. (2)
            feats.append(context.float().cpu().numpy())
            if policy.router is not None and cfg.router_sees_action:
                # a router that sees the noised chunk fires at every Euler step: the chunk is sampled, and its
                # expert is the one most steps used (router.chunk_expert), as eval_libero records it
                noise = torch.randn(context.shape[0], cfg.chunk_size, cfg.max_action_dim, generator=g).to(
                    device
                )
                experts.append(
                    chunk_expert(policy.sample_actions(batch, noise=noise)[1]).cpu().numpy()
                )  # (B,)
            elif policy.router is not None:
                experts.append(policy.route(context, None).indices[:, 0].cpu().numpy())  # (B,) top-1
    return (np.concatenate(experts) if experts else None), np.concatenate(feats)


def forced_losses(policy, ds, positions, batch_size, draws, seed, device, dtype="auto"):
    """Each chunk's flow-matching loss on its demonstrated actions with every expert forced, and with none
    (the base FFN): -> (N, E + 1) mean over `draws` (noise, time) pairs, the same pairs for every column.

    Its argmin over the experts is the expert that fits the chunk best (the "oracle" assignment): what the
    experts learnt, apart from how well the router picks among them. It reads the chunk's future actions,
    as action_kmeans does, so it is a diagnostic, not a baseline a router could reach from its input."""
    import torch

    import flow_matching as fm

    g, cfg = torch.Generator().manual_seed(seed), policy.config
    out = []
    with torch.no_grad(), cli.autocast(device, dtype):
        for i in range(0, len(positions), batch_size):
            batch = frames(
                ds,
                positions[i : i + batch_size],
                (*cfg.image_keys, "observation.state", "action", "action_is_pad"),
            )
            inp = policy.prepare(batch, train=True)
            actions, B = inp["actions"], len(batch["task"])  # (B, H, D)
            cache, pad, context = policy.encode(inp)
            valid = (
                ~inp["is_pad"][:, :, None]
                & (torch.arange(cfg.max_action_dim, device=device) < cfg.action_dim)
            ).float()
            loss = torch.zeros(B, cfg.num_experts + 1)
            for _ in range(draws):
                noise = torch.randn(actions.shape, generator=g).to(actions)  # (B, H, D)
                time = fm.sample_time(B, generator=g).to(actions)  # (B,)
                x_t, u = fm.interpolate(actions, noise, time), fm.velocity_target(actions, noise)  # (B, H, D)
                suffix = policy.backbone.embed_suffix(x_t, time, inp["state"])
                for e in range(cfg.num_experts + 1):  # column E: no expert, the base FFN
                    routing = None if e == cfg.num_experts else policy.route(context, suffix, e)
                    v = policy.backbone.suffix_forward(suffix, cache, pad, routing).float()  # (B, H, D)
                    loss[:, e] += (((v - u) ** 2 * valid).sum((1, 2)) / valid.sum((1, 2))).cpu() / draws
            out.append(loss.numpy())
    return np.concatenate(out)


def held_out_episodes(cfg, ds):
    """Validation episode ids: a checkpoint's from its training run's split.json (refused if the dataset
    is not the one it was trained on); a preset's from --val-fraction and --split-seed."""
    from data.lerobot_dataset import split_episodes

    if not os.path.isdir(cfg.policy):
        if cfg.val_fraction <= 0:
            raise SystemExit(
                f"--policy={cfg.policy} is not a training run's checkpoint: give --val-fraction (1 = all)"
            )
        val = (
            ds.episode_ids
            if cfg.val_fraction >= 1
            else split_episodes(ds.episode_ids, cfg.val_fraction, cfg.split_seed)[1]
        )
        return val, {"source": f"--val-fraction={cfg.val_fraction} --split-seed={cfg.split_seed}"}
    parent = os.path.dirname(
        os.path.abspath(cfg.policy.rstrip("/"))
    )  # run/ckpt -> run; run/snapshots/step_N -> run
    path = os.path.join(
        os.path.dirname(parent) if os.path.basename(parent) == "snapshots" else parent, "split.json"
    )
    if not os.path.isfile(path):
        raise SystemExit(
            f"{path} not found: alignment reads the held-out episodes from the training run's saved "
            "split (train.py writes run/split.json); retrain with this train.py"
        )
    split = json.load(open(path))
    if cfg.episodes == "test":
        return ds.episode_ids, {
            "source": cfg.dataset,
            "episodes": "test",
            **disjoint_from_training(split, ds),
        }
    if split["fingerprint"] != ds.fingerprint():
        raise SystemExit(
            f"{cfg.dataset} is not the dataset {cfg.policy} was trained on ({split['dataset']}: "
            f"{split['episodes']} episodes, fingerprint {split['fingerprint']}); its held-out "
            "episodes would be wrong. Pass the training dataset as --dataset"
        )
    if cfg.val_fraction and cfg.val_fraction != split["val_fraction"]:
        raise SystemExit(
            f"--val-fraction={cfg.val_fraction} differs from the run's {split['val_fraction']}; "
            "leave it out (0 = the run's split)"
        )
    if not split["val_episodes"]:
        raise SystemExit(f"{path} holds out no episode: train with --val-fraction > 0 to score alignment")
    if cfg.episodes not in ("val", "train"):
        raise SystemExit(
            f"--episodes must be val (held out), train (in-sample) or test, not {cfg.episodes!r}"
        )
    return split[f"{cfg.episodes}_episodes"], {
        "source": path,
        "episodes": cfg.episodes,
        **{k: split[k] for k in ("dataset", "val_fraction", "seed", "fingerprint")},
    }


def disjoint_from_training(split, ds):
    """--episodes=test: --dataset was recorded apart from the training dataset (sim/demos.py --seed=<other>);
    refused unless both name their episodes' sources (sim/demos.py's stage names, placement seed included)
    and share none."""
    info = os.path.join(split["dataset"], "meta", "info.json")
    train = json.load(open(info)).get("episode_sources") if os.path.isfile(info) else None
    test = ds.info.get("episode_sources")
    if not train or not test:
        raise SystemExit(
            f"--episodes=test needs sim/demos.py datasets that name their episodes' sources: "
            f"{'the training dataset ' + info if not train else 'this --dataset'} does not"
        )
    shared = sorted(set(train) & set(test))
    if shared:
        raise SystemExit(
            f"--episodes=test: {len(shared)} episodes of this dataset are in the training dataset "
            f"({shared[:3]}...); record the test set with another sim/demos.py --seed"
        )
    return {
        "training_dataset": split["dataset"],
        "training_fingerprint": split["fingerprint"],
        "shared_episodes": 0,
    }


# ------------------------------------------------------------------------------ scoring an assignment
def conditional(labels, ch, strata, boot, perms, rng):
    """I(labels; skill | strata), its bootstrap interval and its null: the task-swap null (Chunks.skill_swaps:
    each episode keeps its labels, its skill trajectory is another same-task episode's at the same normalised
    time). The within-stratum shuffle it replaces broke the labels' runs (anti-conservative:
    tests/test_nulls.py)."""
    value = conditional_mi(labels, ch.skill, strata)
    iv = interval(value, [conditional_mi(labels[i], ch.skill[i], strata[i]) for i in boot])
    return {
        "value": value,
        "ci": iv["ci"],
        "resample_mean": iv["resample_mean"],
        "null_task_swap": cmi_null(labels, ch, strata, perms, rng),
    }


def cmi_null(labels, ch, strata, perms, rng):
    """null_summary of I(labels; skill | strata) against `perms` task swaps of the skills (skill_swaps)."""
    value = conditional_mi(labels, ch.skill, strata)
    return null_summary(value, [conditional_mi(labels, ch.skill_swaps(rng), strata) for _ in range(perms)])


def ami_nulls(labels, ch, k, S, perms, rng):
    """AMI's two nulls, each keeping every episode's expert runs, task and length (null_summary of each).

    task swap       Chunks.skill_swaps: nothing beyond task and phase. Sticky skill-free experts, clocks and
                    task + phase labellings reject at the nominal rate (tests/test_nulls.py)
    circular shift  each episode's sequence rolled to start at one of its own run starts (circular_shifts
                    with the labels: no run is cut): chance given the runs. Its mean is the run-corrected
                    chance level (ami - mean: ami_excess_shift), 0 for sticky skill-free labels
    Both p one-sided (upper tail), p = (1 + #{null >= observed}) / (1 + N)."""
    a = ami(contingency(labels, ch.skill, k, S))
    shift = null_summary(
        a, [ami(contingency(labels[ch.circular_shifts(rng, labels)], ch.skill, k, S)) for _ in range(perms)]
    )
    swap = null_summary(a, [ami(contingency(labels, ch.skill_swaps(rng), k, S)) for _ in range(perms)])
    return {"null_circular_shift": shift, "null_task_swap": swap}


def score(labels, ch, k, S, boot, perms, rng, strata):
    """One assignment (an expert, cluster or bin per chunk) against the chunks' skills.

    -> (report, per-resample AMI (len(boot),)): the resamples are shared by every assignment, so
    differences between assignments get paired intervals. strata: {name: (N,) labels} to condition on.
    """
    labels = np.asarray(labels, dtype=np.int64)
    t = contingency(labels, ch.skill, k, S)
    boot_ami = np.array([ami(contingency(labels[i], ch.skill[i], k, S)) for i in boot])
    a, n = ami(t), nmi(t)
    ami_iv, nmi_iv = (
        interval(a, boot_ami),
        interval(n, [nmi(contingency(labels[i], ch.skill[i], k, S)) for i in boot]),
    )
    rep = {
        "ami": a,
        "ami_ci": ami_iv["ci"],
        "ami_resample_mean": ami_iv["resample_mean"],
        "nmi": n,
        "nmi_ci": nmi_iv["ci"],
        "nmi_task": nmi(contingency(labels, ch.task)),
        "purity": purity(t),
        "inverse_purity": inverse_purity(t),
        **ami_nulls(labels, ch, k, S, perms, rng),
        "chunks": len(ch),
        "contingency": t.tolist(),
    }
    rep |= {f"cmi_given_{name}": conditional(labels, ch, st, boot, perms, rng) for name, st in strata.items()}
    return rep, boot_ami


def summarise(r):
    """The flat numbers of one assignment's report (the summary and the printed line). Every p is one-sided
    (upper tail), p = (1 + #{null >= observed}) / (1 + N); *_excess = value - null mean (0 at chance, runs
    and all)."""
    shift, swap = r["null_circular_shift"], r["null_task_swap"]
    out = {m: r[m] for m in ("ami", "ami_ci", "nmi", "nmi_task")} | {
        "ami_excess_shift": shift["excess"],
        "ami_z_shift": shift["z"],
        "ami_excess_swap": swap["excess"],
        "ami_z_swap": swap["z"],
        "p_shift": shift["p"],
        "p_task_swap": swap["p"],
    }
    for name, key in (("time", "cmi"), ("state", "cmi_state")):
        if f"cmi_given_{name}" in r:
            c = r[f"cmi_given_{name}"]
            out |= {
                key: c["value"],
                f"{key}_ci": c["ci"],
                f"{key}_null_mean": c["null_task_swap"]["mean"],
                f"{key}_excess": c["null_task_swap"]["excess"],
                f"p_{key}": c["null_task_swap"]["p"],
            }
    return out


def score_group(ch, assignments, k, S, cfg):
    """Every assignment of one group of chunks, and the router's paired AMI margin over each baseline."""
    rng = np.random.default_rng(cfg.seed)
    boot = [ch.resample(rng) for _ in range(cfg.bootstrap)]
    out, boots = {}, {}
    strata = {"time": ch.tbin} | (
        {"state": assignments["state_kmeans"]} if "state_kmeans" in assignments else {}
    )
    for name, labels in assignments.items():
        out[name], boots[name] = score(labels, ch, k, S, boot, cfg.permutations, rng, strata)
    if "moe" in out:
        margins = {
            b: interval(out["moe"]["ami"] - out[b]["ami"], boots["moe"] - boots[b]) for b in out if b != "moe"
        }
        out["moe"]["margin_over"] = {
            b: {"ami_diff": out["moe"]["ami"] - out[b]["ami"], "ci": m["ci"], "beats": m["ci"][0] > 1e-9}
            for b, m in margins.items()
        }
    return out


def cluster_within(features, sel, k, seed):
    """k-means of each z-scored (N, D) feature matrix on the rows `sel` (N,) alone -> name -> labels
    (sel.sum(),)."""
    zscore = lambda x: (x - x.mean(0)) / (x.std(0) + 1e-8)  # comparable scales
    return {name: kmeans(zscore(x[sel]), k, seed) for name, x in features.items()}


def check_options(cfg):
    """Refuse impossible numbers before any policy or dataset is loaded; each message names the flag."""
    rules = [
        ("n_action_steps", cfg.n_action_steps >= 1, ">= 1 (frames per routing decision)"),
        ("batch_size", cfg.batch_size >= 1, ">= 1"),
        ("max_chunks", cfg.max_chunks >= 0, ">= 0 (0 = all)"),
        ("permutations", cfg.permutations >= 1, ">= 1"),
        ("bootstrap", cfg.bootstrap >= 1, ">= 1"),
        ("oracle_draws", cfg.oracle_draws >= 0, ">= 0 (0 = no oracle)"),
        ("num_experts", cfg.num_experts >= 0, ">= 0"),
    ]
    bad = [f"--{k.replace('_', '-')}={getattr(cfg, k)} must be {why}" for k, ok, why in rules if not ok]
    if bad:
        raise SystemExit("; ".join(bad))


# ------------------------------------------------------------------------------ the routed chunks
CHUNKS_VERSION = 1  # chunks.npz's layout


@dataclass
class Routed:
    """What scoring needs, with no policy and no dataset: each chunk's skill and episode structure, every
    assignment and every feature matrix to k-means, the forced losses. Written beside alignment.json as
    chunks.npz (Routed.save) and re-scored by --chunks: a changed statistic or null re-scores a published run
    without its checkpoints or demonstrations."""

    chunks: Chunks
    crosses: np.ndarray  # (N,) the chunk's frames hold more than one skill
    suite: np.ndarray  # (N,) str: the episode's suite ("all" without sim/demos.py sources)
    task_id: np.ndarray  # (N,) the task's id in its suite (the dataset's task index without sources)
    assignments: dict  # name -> (N,) int labels (moe, init_router, oracle, time_quantile, random)
    clustered: dict  # name -> (N, D) features, k-means'd within each group when scored
    losses: np.ndarray | None  # (N, E + 1) forced-expert losses (alignment.forced_losses), or None
    meta: dict  # skill_names, split, num_experts, policy, config of the routing run

    def save(self, path):
        ch = self.chunks
        eps = ch.episode[ch.start]  # (n_ep,) in chunk order
        arrays = {
            "meta": np.array(json.dumps(self.meta | {"version": CHUNKS_VERSION})),
            **{n: getattr(ch, n) for n in ("skill", "episode", "task", "frame", "length")},
            "bins_steps": np.array([ch.bins, ch.steps]),
            "traj_episode": eps,
            "traj_length": np.array([len(ch.frame_skill[e]) for e in eps]),
            "traj_skill": np.concatenate([np.asarray(ch.frame_skill[e]) for e in eps]),
            "crosses": self.crosses,
            "suite": self.suite.astype(str),
            "task_id": self.task_id,
            **{f"assign:{n}": a for n, a in self.assignments.items()},
            **{f"feature:{n}": x for n, x in self.clustered.items()},
            **({"losses": self.losses} if self.losses is not None else {}),
        }
        tmp = str(path) + ".tmp.npz"
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, path)  # atomic: no torn file

    @staticmethod
    def load(path):
        if not os.path.isfile(path):
            raise SystemExit(f"--chunks={path} does not exist (analysis/alignment.py writes out/chunks.npz)")
        z = np.load(path, allow_pickle=False)
        meta = json.loads(str(z["meta"]))
        if meta.get("version") != CHUNKS_VERSION:
            raise SystemExit(
                f"--chunks={path} has layout version {meta.get('version')}, this code reads "
                f"{CHUNKS_VERSION}: re-run analysis/alignment.py on the policy to write it again"
            )
        lengths = z["traj_length"]
        traj = dict(zip(z["traj_episode"].tolist(), np.split(z["traj_skill"], np.cumsum(lengths)[:-1])))
        bins, steps = z["bins_steps"].tolist()
        ch = Chunks(z["skill"], z["episode"], z["task"], z["frame"], z["length"], bins, traj, steps)
        pick = lambda tag: {k.split(":", 1)[1]: z[k] for k in z.files if k.startswith(tag + ":")}
        return Routed(
            ch,
            z["crosses"],
            z["suite"],
            z["task_id"],
            pick("assign"),
            pick("feature"),
            z["losses"] if "losses" in z.files else None,
            meta,
        )


def route(cfg):
    """Teacher-forced routing of cfg.policy on the chunks of cfg.dataset's held-out (or test) episodes, with
    every baseline's labels or features -> Routed."""
    import fast
    from data.lerobot_dataset import LeRobotDataset
    from policy import VLAPolicy

    device = cli.pick_device(cfg.device)
    ds_all = LeRobotDataset(cfg.dataset)
    names = ds_all.info.get("skill_names")
    if names is None or "skill" not in ds_all.columns:
        raise SystemExit(
            f"{cfg.dataset} has no skill labels (a 'skill' column and info.json 'skill_names'); "
            "make one with sim/demos.py"
        )
    val_ids, split = held_out_episodes(cfg, ds_all)
    policy = fast.enable(VLAPolicy.load(cfg.policy, device, cfg.num_experts, cfg.top_k, ds_all.stats))
    ds_all.chunk_size = policy.config.chunk_size
    ds = ds_all.select_episodes(val_ids)
    positions = chunk_rows(ds, cfg.n_action_steps, cfg.max_chunks)
    E, S = policy.config.num_experts, len(names)
    k = max(E, 2)
    episode, frame = ds.column("episode_index"), ds.column("frame_index")
    length = np.bincount(episode)[episode]  # (frames,) each frame's episode length
    frame_skill = ds.column("skill")
    skill, crosses = chunk_labels(frame_skill, episode, positions, cfg.n_action_steps)
    trajectories = {int(e): frame_skill[episode == e] for e in np.unique(episode[positions])}  # skill_swaps
    ch = Chunks(
        skill,
        episode[positions],
        ds.column("task_index")[positions],
        frame[positions],
        length[positions],
        k,
        trajectories,
        cfg.n_action_steps,
    )
    print(
        f"{len(val_ids)} "
        f"{'training (in-sample)' if split.get('episodes') == 'train' else 'held-out'} episodes "
        f"({split['source']}), {len(ch)} chunks (every {cfg.n_action_steps} "
        f"frames), E={E}, {S} skills, device {device}"
    )
    experts, feats = teacher_forced(policy, ds, positions, cfg.batch_size, cfg.seed, device, cfg.dtype)
    state = ds.column("observation.state")[positions].astype(np.float64)  # (N, 8)
    rng = np.random.default_rng(cfg.seed)
    assignments = {"time_quantile": ch.tbin, "random": rng.integers(k, size=len(ch))}
    clustered = {"state_kmeans": state}  # name -> (N, D) features, k-means'd within each group
    if experts is not None:
        assignments["moe"] = experts
        if not policy.config.router_sees_action:  # the same features through a freshly initialised router
            import torch
            from router import Router

            first = policy.router.mlp[0]
            torch.manual_seed(cfg.seed)
            fresh = Router(first.in_features, E, policy.config.top_k, first.out_features)
            with torch.no_grad():
                assignments["init_router"] = fresh(torch.from_numpy(feats)).indices[:, 0].numpy()
    else:
        print("the policy is dense (no router): scoring k-means of its router-input features instead")
        clustered["features_kmeans"] = feats.astype(np.float64)
    if cfg.dense:
        dense = fast.enable(VLAPolicy.load(cfg.dense, device, 0, 1, ds_all.stats))
        _, dfeats = teacher_forced(dense, ds, positions, cfg.batch_size, cfg.seed, device, cfg.dtype)
        clustered["dense_kmeans"] = dfeats.astype(np.float64)
    clustered["action_kmeans"] = chunk_actions(
        ds.column("action"), episode, positions, cfg.n_action_steps
    ).astype(np.float64)
    losses = None
    if experts is not None and cfg.oracle_draws > 0:  # (N, E + 1): every expert forced, and the base FFN
        losses = forced_losses(
            policy, ds, positions, cfg.batch_size, cfg.oracle_draws, cfg.seed, device, cfg.dtype
        )
        assignments["oracle"] = losses[:, :E].argmin(1)  # the best-fitting expert per chunk
    # sim/demos.py names every episode's source "<suite>_taskNN_..."
    sources = ds_all.info.get("episode_sources")
    suite = np.array([sources[e].split("_task")[0] if sources else "all" for e in ch.episode])
    task_id = np.array(
        [int(sources[e].split("_task")[1][:2]) if sources else int(t) for e, t in zip(ch.episode, ch.task)]
    )
    meta = dict(skill_names=names, split=split, num_experts=E, policy=cfg.policy, config=asdict(cfg))
    return Routed(ch, crosses, suite, task_id, assignments, clustered, losses, meta)


def score_routed(cfg, r):
    """Every assignment of Routed r scored per group (all chunks, and each suite alone) -> the report, written
    to <cfg.out>/alignment.json with the heatmaps and the per-task usage figure."""
    ch, names, E = r.chunks, r.meta["skill_names"], r.meta["num_experts"]
    S, k = len(names), ch.bins
    experts, losses = r.assignments.get("moe"), r.losses
    suites = list(np.unique(r.suite))
    groups = {s: r.suite == s for s in suites}  # one suite: its name is the group ("all" would repeat it)
    if len(suites) != 1:
        groups = {"all": np.ones(len(ch), bool), **groups}
    rescore = ("chunks", "out", "seed", "permutations", "bootstrap")  # what a re-score sets
    config = r.meta["config"] | ({n: getattr(cfg, n) for n in rescore} if cfg.chunks else {})
    report = {
        "config": config,
        "split": r.meta["split"],
        "skill_names": names,
        "num_experts": E,
        "protocol": {
            "label": "majority skill over the chunk's executed frames",
            "time_bins": k,
            "bootstrap": f"{cfg.bootstrap} resamples of whole held-out episodes, 95% intervals centred on "
            "the estimate",
            "nulls": f"{cfg.permutations} circular shifts of each episode's sequence to "
            "one of its run starts; as many task swaps (each episode keeps its "
            "labels and is scored against the skill trajectory of another episode of "
            "its task at equal normalised time, frame resolution); the CMI's too",
            "p_values": "one-sided (upper tail), p = (1 + #{null >= observed}) / (1 + N)",
            "kmeans": "fit on the z-scored features of each group (all, each suite) alone; lowest inertia of "
            "10 k-means++ starts",
        },
        "groups": {},
    }
    for g, sel in groups.items():
        sub = ch.subset(sel)
        scored = score_group(
            sub,
            {n: a[sel] for n, a in r.assignments.items()} | cluster_within(r.clustered, sel, k, cfg.seed),
            k,
            S,
            cfg,
        )
        n_ep = len(np.unique(sub.episode))
        report["groups"][g] = {
            "episodes": n_ep,
            "chunks": int(sel.sum()),
            "share_crossing_skill_boundary": float(r.crosses[sel].mean()),
            "meets_size_target": bool(sel.sum() >= 300 and n_ep >= 30),
            "skill_counts": np.bincount(sub.skill, minlength=S).tolist(),
            "scores": scored,
        }
        if losses is not None:  # how much of the oracle's gain over the base FFN the router's picks get
            L = losses[sel]
            report["groups"][g]["forced_loss"] = {
                "base": float(L[:, E].mean()),
                "router": float(L[np.arange(len(L)), experts[sel]].mean()),
                "oracle": float(L[:, :E].min(1).mean()),
                "per_expert": L[:, :E].mean(0).tolist(),
                "router_picks_oracle": float((experts[sel] == L[:, :E].argmin(1)).mean()),
                "draws": r.meta["config"]["oracle_draws"],
            }
    if experts is not None:  # per-task expert usage on the held-out demos (analysis/analyze.py's figure)
        from analysis.analyze import plot_frequency

        task_key = [("dataset" if s == "all" else str(s), int(t)) for s, t in zip(r.suite, r.task_id)]
        tasks = sorted(set(task_key))
        row = np.array([tasks.index(t) for t in task_key])
        picks = contingency(row, experts, len(tasks), E)  # (T, E) chunks
        freq = picks / picks.sum(1, keepdims=True)
        report["usage_per_task"] = {
            "tasks": [list(t) for t in tasks],
            "frequency": freq.round(4).tolist(),
            "chunks": picks.sum(1).tolist(),
        }
        plot_frequency(
            freq,
            tasks,
            picks.sum(1),
            os.path.join(cfg.out, "usage_per_task.png"),
            "held-out demos: expert use",
        )

    main_key = "moe" if experts is not None else "features_kmeans"
    report["summary"] = {
        g: {n: summarise(s) for n, s in rg["scores"].items()} for g, rg in report["groups"].items()
    }
    for g, rg in report["groups"].items():
        print(
            f"[{g}] {rg['episodes']} episodes, {rg['chunks']} chunks, "
            f"{rg['share_crossing_skill_boundary']:.0%} cross a skill boundary"
        )
        for n, s in report["summary"][g].items():
            print(
                f"  {n:<14} AMI {s['ami']:.3f} [{s['ami_ci'][0]:.3f}, {s['ami_ci'][1]:.3f}] "
                f"(over shift null {s['ami_excess_shift']:+.3f}, "
                f"over swap null {s['ami_excess_swap']:+.3f})  NMI {s['nmi']:.3f}  "
                f"NMI(task) {s['nmi_task']:.3f}  "
                f"p_shift {s['p_shift']:.3f}  p_swap {s['p_task_swap']:.3f}  "
                f"CMI {s['cmi']:.3f} [{s['cmi_ci'][0]:.3f}, {s['cmi_ci'][1]:.3f}] "
                f"(swap null {s['cmi_null_mean']:.3f}, p {s['p_cmi']:.3f})  CMI|state {s['cmi_state']:.3f} "
                f"(null {s['cmi_state_null_mean']:.3f}, p {s['p_cmi_state']:.3f})"
            )
        print("  p: one-sided (upper tail), p = (1 + #{null >= observed}) / (1 + N)")
        m = rg["scores"][main_key]
        plot_contingency(
            m["contingency"],
            names,
            os.path.join(cfg.out, f"contingency_{g}.png"),
            f"{os.path.basename(r.meta['policy'].rstrip('/'))} [{g}]: {main_key} AMI {m['ami']:.2f} "
            f"(time bins {rg['scores']['time_quantile']['ami']:.2f}), "
            f"p_shift {m['null_circular_shift']['p']:.3f}",
        )
    write_text(os.path.join(cfg.out, "alignment.json"), json.dumps(report, indent=1))
    print(f"wrote {cfg.out}/alignment.json and contingency_*.png")
    return report


# ------------------------------------------------------------------------------ the run
def align(cfg):
    """Route (or, with --chunks, read a saved routing) and score it."""
    check_options(cfg)
    routed = Routed.load(cfg.chunks) if cfg.chunks else route(cfg)
    os.makedirs(cfg.out, exist_ok=True)
    if not cfg.chunks:
        routed.save(os.path.join(cfg.out, "chunks.npz"))
    return score_routed(cfg, routed)


if __name__ == "__main__":
    align(cli.parse(AlignConfig, sys.argv[1:], doc=__doc__))
