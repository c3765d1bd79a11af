"""Do the experts specialise by skill? Router choices vs the scripted expert's ground-truth skill labels.

On held-out demonstrations (demos.py writes a per-frame "skill" column), teacher-forced: every
n_action_steps frames of an episode (where closed-loop inference would replan), the policy encodes the
dataset frame and its router picks an expert; that chunk's label is the skill at its first frame.

    python alignment.py --policy=runs/moe/ckpt --dataset=runs/demos
    python alignment.py --policy=smolvla-tiny --num-experts=4 --dataset=runs/demos_smoke --val-fraction=1  # smoke
    python alignment.py --policy=runs/moe/ckpt --dataset=runs/demos --dense=runs/dense/ckpt   # + a dense floor

Metrics, over chunks c with expert e_c and skill s_c (N chunks; C[e, s] = #{c : e_c = e, s_c = s}):
    NMI     = I(E; S) / ((H(E) + H(S)) / 2)        arithmetic normalisation (sklearn's default), in [0, 1]
    purity  = sum_e max_s C[e, s] / N              each expert counted as its majority skill
    inverse purity = sum_s max_e C[e, s] / N       each skill counted as its majority expert
Purity alone is 1 for one expert per chunk; NMI is the number to compare. Floors, so a value can be read:
    random    experts drawn uniformly: the finite-sample NMI of no relation at all
    shuffled  the policy's own choices permuted across chunks: same expert usage, association destroyed
    init_router  the policy's own router-input features through a freshly initialised router: what the
              inputs alone (eef height, gripper state, images) give a router that learned nothing
    dense     (--dense) k-means (k = E) on a dense policy's router-input features: how much skill the
              representation carries without any routing
With top-k > 1 the top-1 expert is used. Writes <out>/alignment.json and <out>/contingency.png.
Rollouts: eval_libero's results carry per-chunk experts but no skill labels (a rollout has no script);
a results file whose chunks carry "skill" is scored too (--results).
"""

import json
import os
import sys
from dataclasses import asdict, dataclass

import numpy as np

import cli


# ------------------------------------------------------------------------------ pure metrics (numpy)
def contingency(experts, skills, num_experts=None, num_skills=None):
    """(E, S) int table: C[e, s] = number of chunks routed to expert e whose skill is s."""
    experts, skills = np.asarray(experts, dtype=np.int64), np.asarray(skills, dtype=np.int64)
    E = int(num_experts if num_experts is not None else experts.max(initial=-1) + 1)
    S = int(num_skills if num_skills is not None else skills.max(initial=-1) + 1)
    table = np.zeros((E, S), dtype=np.int64)
    np.add.at(table, (experts, skills), 1)
    return table


def _entropy(p):
    p = p[p > 0]
    return float(-(p * np.log(p)).sum())


def nmi(table):
    """Normalised mutual information of a contingency table, I / mean(H(E), H(S)).

    Both marginals constant (one expert, one skill) is perfect agreement: 1. One of them constant
    with the other not: 0 (knowing a constant tells nothing).
    """
    table = np.asarray(table, dtype=np.float64)
    n = table.sum()
    if n == 0:
        raise ValueError("empty contingency table: no chunks to score")
    p = table / n
    pe, ps = p.sum(1), p.sum(0)
    he, hs = _entropy(pe), _entropy(ps)
    if he == 0 and hs == 0:
        return 1.0
    nz = p > 0
    mi = float((p[nz] * np.log(p[nz] / np.outer(pe, ps)[nz])).sum())
    return max(0.0, mi / ((he + hs) / 2))


def purity(table):
    """Share of chunks whose expert's majority skill is their own skill."""
    table = np.asarray(table)
    return float(table.max(1).sum() / table.sum())


def inverse_purity(table):
    """Share of chunks whose skill's majority expert is their own expert."""
    table = np.asarray(table)
    return float(table.max(0).sum() / table.sum())


def scores(experts, skills, num_experts, num_skills):
    t = contingency(experts, skills, num_experts, num_skills)
    return {"nmi": nmi(t), "purity": purity(t), "inverse_purity": inverse_purity(t), "chunks": int(t.sum()),
            "contingency": t.tolist()}


def kmeans(x, k, seed=0, iters=50):
    """Plain Lloyd's k-means (k-means++ start) on rows of x (N, D) -> labels (N,)."""
    rng = np.random.default_rng(seed)
    centres = [x[rng.integers(len(x))]]
    for _ in range(1, k):
        d = np.min([((x - c) ** 2).sum(1) for c in centres], axis=0)
        centres.append(x[rng.choice(len(x), p=d / d.sum())] if d.sum() > 0 else x[rng.integers(len(x))])
    centres = np.stack(centres)
    for _ in range(iters):
        labels = ((x[:, None] - centres[None]) ** 2).sum(-1).argmin(1)
        new = np.stack([x[labels == j].mean(0) if (labels == j).any() else centres[j] for j in range(k)])
        if np.allclose(new, centres):
            break
        centres = new
    return labels


def plot_contingency(table, skill_names, path, title):
    """Heatmap of P(expert | skill): column-normalised, raw counts written in the cells."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = np.asarray(table)
    keep = table.sum(0) > 0  # skills that occur
    t, names = table[:, keep], [n for n, k in zip(skill_names, keep) if k]
    frac = t / np.maximum(t.sum(0, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(1.0 + 0.8 * len(names), 1.0 + 0.45 * len(t)))
    im = ax.imshow(frac, cmap="viridis", vmin=0, vmax=1, aspect="auto")
    for e in range(t.shape[0]):
        for s in range(t.shape[1]):
            ax.text(s, e, str(t[e, s]), ha="center", va="center", fontsize=7, color="w" if frac[e, s] < 0.6 else "k")
    ax.set_xticks(range(len(names)), names, rotation=45, ha="right")
    ax.set_yticks(range(t.shape[0]), [f"E{e}" for e in range(t.shape[0])])
    ax.set_xlabel("skill (ground truth, chunk's first frame)")
    ax.set_ylabel("expert")
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, label="P(expert | skill)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ------------------------------------------------------------------------------ running the model
@dataclass
class AlignConfig:
    policy: str = "smolvla-tiny"  # checkpoint folder / hub id, or a preset name (random init: smoke runs)
    num_experts: int = 4  # presets only: E
    top_k: int = 1  # presets only: experts per chunk
    dataset: str = "runs/demos"  # a demos.py dataset (needs the "skill" column and info.json skill_names)
    val_fraction: float = 0.05  # held-out episodes, as train.py splits them (1 = every episode)
    split_seed: int = 0  # train.py's --seed, which picks its validation episodes
    n_action_steps: int = 10  # one routing decision per this many frames (eval_libero's replanning period)
    batch_size: int = 16  # frames per forward pass
    max_chunks: int = 0  # score at most this many chunks (0 = all): quick looks
    dense: str = ""  # optional dense checkpoint: its router-input features, k-means'd, as a floor
    results: str = ""  # optional eval_libero results .jsonl whose chunks carry "skill" labels
    out: str = "outputs/alignment"  # folder for alignment.json and the heatmaps
    seed: int = 0  # random-routing floor, shuffling, noise for routers that see the noised chunk
    device: str = "auto"  # auto = cuda > mps > cpu


def chunk_rows(ds, n_action_steps, max_chunks):
    """Dataset positions of the frames where a chunk starts: frame_index % n_action_steps == 0."""
    frame = ds.column("frame_index")
    pos = np.flatnonzero(frame % n_action_steps == 0)
    return pos[:max_chunks] if max_chunks else pos


def teacher_forced(policy, ds, positions, batch_size, seed, device):
    """-> (top-1 expert per chunk (N,) or None for dense, router-input features (N, D), skill (N,))."""
    import torch

    g = torch.Generator().manual_seed(seed)
    experts, feats, skills = [], [], []
    cfg = policy.config
    with torch.no_grad():
        for i in range(0, len(positions), batch_size):
            samples = [ds[int(p)] for p in positions[i:i + batch_size]]
            batch = {k: torch.stack([s[k] for s in samples]) for k in (*cfg.image_keys, "observation.state")}
            batch["task"] = [s["task"] for s in samples]
            inp = policy.prepare(batch)
            _, _, context = policy.encode(inp)  # (B, 2 D_vlm): the router's input, eq. (2)
            feats.append(context.float().cpu().numpy())
            skills += [int(s["skill"]) for s in samples]
            if policy.router is not None:
                B = context.shape[0]
                # a router that sees the noised chunk decides at t = 1 (pure noise), as sample_actions does
                noise = torch.randn(B, cfg.chunk_size, cfg.max_action_dim, generator=g).to(device)
                suffix = (policy.backbone.embed_suffix(noise, torch.ones(B, device=device), inp["state"])
                          if cfg.router_sees_action else None)
                experts.append(policy.route(context, suffix).indices[:, 0].cpu().numpy())  # (B,) top-1
    return (np.concatenate(experts) if experts else None), np.concatenate(feats), np.asarray(skills)


def rollout_pairs(path):
    """(experts, skills) of the chunks of an eval_libero results file that carry a skill label."""
    experts, skills = [], []
    with open(path) as f:
        for line in f:
            rec = json.loads(line)
            for c in rec.get("chunks", []):
                if c.get("skill") is not None and c.get("expert") is not None and not c.get("forced"):
                    experts.append(c["expert"])
                    skills.append(c["skill"])
    if not experts:
        raise SystemExit(f"{path}: no chunk carries both 'expert' and 'skill'; rollouts have no skill labels "
                         "unless the evaluator records them, so score demonstrations (--dataset) instead")
    return np.asarray(experts), np.asarray(skills)


def align(cfg):
    from data import LeRobotDataset

    device = cli.pick_device(cfg.device)
    ds_all = LeRobotDataset(cfg.dataset)
    names = ds_all.info.get("skill_names")
    if names is None or "skill" not in ds_all.columns:
        raise SystemExit(f"{cfg.dataset} has no skill labels (a 'skill' column and info.json 'skill_names'); "
                         "make one with demos.py")
    policy = cli.load_policy(cfg.policy, device, cfg.num_experts, cfg.top_k, ds_all.stats)
    ds_all.chunk_size = policy.config.chunk_size
    ds = ds_all if cfg.val_fraction >= 1 else ds_all.split(cfg.val_fraction, seed=cfg.split_seed)[1]
    if ds is None:
        raise SystemExit(f"--val-fraction={cfg.val_fraction} holds out no episode of {cfg.dataset}; raise it (1 = all)")
    positions = chunk_rows(ds, cfg.n_action_steps, cfg.max_chunks)
    E, S = policy.config.num_experts, len(names)
    print(f"{len(ds.episode_ids)} held-out episodes, {len(positions)} chunks (every {cfg.n_action_steps} frames), "
          f"E={E}, {S} skills, device {device}")
    experts, feats, skills = teacher_forced(policy, ds, positions, cfg.batch_size, cfg.seed, device)
    rng = np.random.default_rng(cfg.seed)
    k = max(E, 2)
    report = {"config": asdict(cfg), "skill_names": names, "num_experts": E,
              "skill_counts": np.bincount(skills, minlength=S).tolist(),
              "random": scores(rng.integers(k, size=len(skills)), skills, k, S)}
    if experts is not None:
        report["moe"] = scores(experts, skills, E, S)
        report["shuffled"] = scores(rng.permutation(experts), skills, E, S)
        if not policy.config.router_sees_action:  # the same features through a freshly initialised router
            import torch
            from router import Router

            first = policy.router.mlp[0]
            torch.manual_seed(cfg.seed)
            fresh = Router(first.in_features, E, policy.config.top_k, first.out_features)
            with torch.no_grad():
                report["init_router"] = scores(fresh(torch.from_numpy(feats)).indices[:, 0].numpy(), skills, E, S)
    else:
        print("the policy is dense (no router): scoring k-means of its router-input features instead")
        report["features_kmeans"] = scores(kmeans(feats, k, cfg.seed), skills, k, S)
    if cfg.dense:
        dense = cli.load_policy(cfg.dense, device, 0, 1, ds_all.stats)
        _, dfeats, _ = teacher_forced(dense, ds, positions, cfg.batch_size, cfg.seed, device)
        report["dense_kmeans"] = scores(kmeans(dfeats, k, cfg.seed), skills, k, S)
    if cfg.results:
        re, rs = rollout_pairs(cfg.results)
        report["rollouts"] = scores(re, rs, E, S)
    os.makedirs(cfg.out, exist_ok=True)
    keys = [k for k in ("moe", "rollouts", "features_kmeans", "dense_kmeans", "init_router", "random", "shuffled") if k in report]
    report["summary"] = {k: {m: report[k][m] for m in ("nmi", "purity", "inverse_purity", "chunks")} for k in keys}
    for key in keys:
        r = report[key]
        print(f"{key:<16} NMI {r['nmi']:.3f}  purity {r['purity']:.3f}  inverse purity {r['inverse_purity']:.3f}"
              f"  ({r['chunks']} chunks)")
    main_key = "moe" if "moe" in report else "features_kmeans"
    floors = ", ".join(f"{k} {report[k]['nmi']:.2f}" for k in ("init_router", "dense_kmeans", "random") if k in report)
    plot_contingency(report[main_key]["contingency"], names, os.path.join(cfg.out, "contingency.png"),
                     f"{os.path.basename(cfg.policy.rstrip('/'))}: {main_key} NMI {report[main_key]['nmi']:.2f} ({floors})")
    with open(os.path.join(cfg.out, "alignment.json"), "w") as f:
        json.dump(report, f, indent=2)
    print(f"wrote {cfg.out}/alignment.json and contingency.png")
    return report


if __name__ == "__main__":
    align(cli.parse(AlignConfig, sys.argv[1:], doc=__doc__))
