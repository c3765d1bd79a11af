"""Can the alignment tests call noise a result? Simulations with the project's own functions (issue 32).

Each simulation draws fresh held-out episodes per replication (chunks.Chunks from frame-level skills through
chunks.chunk_labels, as alignment.align builds them), scores a labelling with alignment's nulls and counts
how often p <= 0.05. With 19 null draws p is a multiple of 1/20, and p <= 0.05 means that no draw reached
the observed value: an exchangeable null rejects exactly 5% of the time, so 200 replications land in 2-8%
with probability ~0.95 (sd 1.5 points) and a leak of a few points shows. Each prints its rates (pytest -s).
The seeds are fixed: the rates printed are the ones asserted.

The episodes imitate libero_10's two-object tasks, where skill is not time: 4 skills done twice, each
task's 7 boundaries drawn once, each episode's jittered by N(0, 0.03) of normalised time, 100-200 frames,
a chunk every 10 frames, 4 time bins; 16 episodes of 4 tasks (~220 chunks; published groups: 250-840).
"""

import numpy as np
import pytest

from analysis import alignment as al
from analysis import mutual_information as inf
from analysis import skill_chunks as chunks

STEPS, TASKS, EPISODES, BINS, DRAWS = 10, 4, 16, 4, 19


def episodes(rng, jitter=0.03, n_episodes=EPISODES, frames=(100, 200)):
    """-> (Chunks with frame-level skills, each task's 7 template boundaries (TASKS, 7))."""
    templates = np.sort(rng.uniform(0.05, 0.95, (TASKS, 7)), 1)
    trajectories, tasks = {}, []
    for e in range(n_episodes):
        L = int(rng.integers(frames[0], frames[1] + 1))
        edges = np.sort(templates[e % TASKS] + rng.normal(0, jitter, 7))
        trajectories[e] = np.searchsorted(edges, np.arange(L) / L, side="right") % 4  # (L,) skill per frame
        tasks.append(np.full(L, e % TASKS))
    skill, task = np.concatenate(list(trajectories.values())), np.concatenate(tasks)
    episode = np.repeat(np.arange(n_episodes), [len(t) for t in trajectories.values()])
    frame = np.concatenate([np.arange(len(t)) for t in trajectories.values()])
    length = np.bincount(episode)[episode]
    pos = np.flatnonzero(frame % STEPS == 0)
    labels, _ = chunks.chunk_labels(skill, episode, pos, STEPS)
    ch = chunks.Chunks(labels, episode[pos], task[pos], frame[pos], length[pos], BINS, trajectories, STEPS)
    return ch, templates


def sticky(ch, rng, stay, k=4):
    """Skill-free experts: per episode a Markov chain keeping its expert w.p. stay, else drawing uniformly."""
    redraw = rng.random(len(ch)) > stay
    redraw[ch.start] = True
    last = np.maximum.accumulate(np.where(redraw, np.arange(len(ch)), 0))  # (N,) the chunk that set it
    return rng.integers(k, size=len(ch))[last]


def normalised_time(ch):
    return ch.frame / ch.length


def old_label_swap(ch, rng, centred):
    """The task swap as published before issue 32: each episode takes the label sequence of a same-task
    episode, resampled to its own length by floor(i m / n) (lagging) or floor((2 i + 1) m / (2 n))."""
    if centred:
        return ch.task_swaps(rng)
    d = ch.task_donors(rng)
    local = np.arange(len(ch)) - ch.start[ch.ep_of]
    return ch.start[d] + (local * ch.count[d]) // ch.count[ch.ep_of]


def old_nulls(labels, ch, k, rng):
    """name -> one draw of each null that issue 32 replaced (all but the first for AMI)."""
    ami = lambda idx: inf.ami(inf.contingency(labels[idx], ch.skill, k, 4))
    within = lambda: labels[inf.within_strata(ch.tbin, rng)]
    return {
        "OLD_cmi_within_bin": lambda: inf.conditional_mi(within(), ch.skill, ch.tbin),
        "OLD_ami_uniform_shift": lambda: ami(ch.circular_shifts(rng)),
        "OLD_ami_label_swap_lagging": lambda: ami(old_label_swap(ch, rng, False)),
        "OLD_ami_label_swap_centred": lambda: ami(old_label_swap(ch, rng, True)),
    }


def rejection_rates(make, reps, seed, k=4, old=(), n_episodes=EPISODES, frames=(100, 200)):
    """Share of `reps` replications with p <= 0.05: AMI against the task swap and the circular shift (at run
    starts), CMI given the time bin against the task swap; old: names of old_nulls() to run too."""
    rng = np.random.default_rng(seed)
    hits = {}
    for _ in range(reps):
        ch, templates = episodes(rng, n_episodes=n_episodes, frames=frames)
        labels = make(ch, templates, rng)
        nulls = al.ami_nulls(labels, ch, k, 4, DRAWS, rng)
        p = {
            "ami_task_swap": nulls["null_task_swap"]["p"],
            "ami_circular_shift": nulls["null_circular_shift"]["p"],
            "cmi_task_swap": al.cmi_null(labels, ch, ch.tbin, DRAWS, rng)["p"],
        }
        observed = {
            "ami": inf.ami(inf.contingency(labels, ch.skill, k, 4)),
            "cmi": inf.conditional_mi(labels, ch.skill, ch.tbin),
        }
        draws = old_nulls(labels, ch, k, rng)
        for name in old:
            value = observed["cmi" if "cmi" in name else "ami"]
            p[name] = inf.null_summary(value, [draws[name]() for _ in range(DRAWS)])["p"]
        for name, value in p.items():
            hits[name] = hits.get(name, 0) + int(value <= 0.05)
    return {name: h / reps for name, h in hits.items()}


def test_the_simulated_chunks_are_what_alignment_scores():
    """The frame-level skills give back the chunk labels, and the swap's identity reads them unchanged."""
    ch, _ = episodes(np.random.default_rng(0))
    assert np.array_equal(ch._read_skill(ch.ep_of), ch.skill)
    swapped = ch.skill_swaps(np.random.default_rng(1))
    assert swapped.shape == ch.skill.shape and not np.array_equal(swapped, ch.skill)
    assert np.bincount(ch.tbin, minlength=BINS).min() > 20


@pytest.mark.parametrize("stay", [0.8, 0.9, 0.95])
def test_sticky_skill_free_experts_reject_at_the_nominal_rate(stay):
    """Experts independent of skill, in runs (mean run 5, 10, 20 chunks): the headline tests reject 2-8%."""
    rates = rejection_rates(lambda ch, _, rng: sticky(ch, rng, stay), reps=200, seed=int(stay * 100))
    print(f"sticky experts, stay {stay}: rejection at 5% {rates}")
    for test in ("ami_task_swap", "ami_circular_shift", "cmi_task_swap"):
        assert 0.02 <= rates[test] <= 0.08, test


def test_the_replaced_nulls_fail_the_sticky_simulation():
    """The simulations can fail: the CMI's within-bin shuffle (it breaks the runs) rejects sticky skill-free
    experts far above 5% (100 replications at stay 0.9, episodes of 200-400 frames)."""
    rates = rejection_rates(
        lambda ch, _, rng: sticky(ch, rng, 0.9),
        reps=100,
        seed=7,
        old=("OLD_cmi_within_bin", "OLD_ami_uniform_shift"),
        frames=(200, 400),
    )
    print(f"sticky experts, stay 0.9, old and new nulls: rejection at 5% {rates}")
    assert rates["OLD_cmi_within_bin"] > 0.5 and rates["cmi_task_swap"] <= 0.08
    assert rates["ami_circular_shift"] <= 0.08  # the uniform offset: 7-12% across seeds, printed


@pytest.mark.parametrize("clock", ["shifted by 1/8 bin", "5 bins"])
def test_a_clock_with_other_bin_edges_is_not_beyond_time(clock):
    """A pure clock whose edges are not the conditioning bins' has CMI > 0 given the bin; it must not read as
    skill beyond time (the within-bin shuffle called it so in most replications)."""
    t = normalised_time
    if clock == "5 bins":
        make, k = (lambda ch, _, rng: np.minimum((t(ch) * 5).astype(np.int64), 4)), 5
    else:
        make, k = (lambda ch, _, rng: np.minimum((t(ch) * BINS + 1 / 8).astype(np.int64), BINS - 1)), 4
    rates = rejection_rates(make, reps=200, seed=11 + k, k=k, old=("OLD_cmi_within_bin",))
    print(f"clock {clock}: rejection at 5% {rates}")
    assert rates["cmi_task_swap"] <= 0.08 and rates["ami_task_swap"] <= 0.08
    assert rates["OLD_cmi_within_bin"] > 0.5  # what the old null made of it
    assert rates["ami_circular_shift"] > 0.9  # a clock does carry skill beyond chance


def test_an_exact_task_and_phase_labelling_with_boundary_jitter_is_not_beyond_phase():
    """Labels = the task's template skill at the chunk's normalised time: all that task and phase say, nothing
    of the episode's own (jittered) boundaries. The label-sequence swaps rejected it."""

    def task_phase(ch, templates, rng):
        shifted = (templates + np.arange(TASKS)[:, None]).ravel()  # task t's boundaries moved into [t, t + 1)
        passed = np.searchsorted(shifted, ch.task + normalised_time(ch), side="right") - 7 * ch.task
        return passed % 4  # the template's skill: boundaries passed, skills 0-3 twice

    rates = rejection_rates(task_phase, reps=300, seed=21)  # 300: it was the last to leak (docs/offline.md)
    old = rejection_rates(
        task_phase, reps=100, seed=22, old=("OLD_ami_label_swap_lagging", "OLD_ami_label_swap_centred")
    )
    print(f"task + phase labelling, jitter 0.03: rejection at 5% {rates}; the old label-sequence swaps {old}")
    assert rates["ami_task_swap"] <= 0.08 and rates["cmi_task_swap"] <= 0.08
    # swapping the label sequences (the old null) rejected it: resampling a donor to the own length moves its
    # switches by up to half a chunk, jitter that every draw has and the observed labels never have
    assert old["OLD_ami_label_swap_lagging"] > old["OLD_ami_label_swap_centred"] > 0.15


def test_a_labelling_that_carries_skill_beyond_time_is_rejected():
    """Half the chunks labelled with their own skill (so the episode's own boundaries), half at random."""

    def half_skill(ch, _, rng):
        return np.where(rng.random(len(ch)) < 0.5, ch.skill, rng.integers(4, size=len(ch)))

    rates = rejection_rates(half_skill, reps=50, seed=31)
    print(f"skill beyond time (half the chunks): rejection at 5% {rates}")
    assert rates["ami_task_swap"] >= 0.9 and rates["cmi_task_swap"] >= 0.9


def test_the_excess_over_the_nulls_reads_zero_for_sticky_labels():
    """AMI's E[I] is for i.i.d. labels: sticky skill-free labels sit above 0; AMI - each null's mean not."""
    rng = np.random.default_rng(41)
    raw, shift, swap = [], [], []
    for _ in range(150):
        ch, _ = episodes(rng)
        nulls = al.ami_nulls(sticky(ch, rng, 0.95), ch, 4, 4, DRAWS, rng)
        raw.append(nulls["null_circular_shift"]["observed"])
        shift.append(nulls["null_circular_shift"]["excess"])
        swap.append(nulls["null_task_swap"]["excess"])
    se = lambda x: np.std(x) / np.sqrt(len(x))
    print(
        f"sticky experts, stay 0.95: mean AMI {np.mean(raw):+.4f} (se {se(raw):.4f}); "
        f"AMI - shift-null mean {np.mean(shift):+.4f} ({se(shift):.4f}); "
        f"AMI - swap-null mean {np.mean(swap):+.4f} ({se(swap):.4f})"
    )
    assert np.mean(raw) > 4 * se(raw)  # chance is not 0 for AMI itself ...
    assert abs(np.mean(shift)) < 3 * se(shift) and abs(np.mean(swap)) < 3 * se(swap)  # ... but for the excess


def test_the_task_swap_reads_the_donor_at_centred_normalised_time():
    """Chunk-resolution swap (no frame-level skills): own chunk i of n reads donor chunk
    floor((2i + 1) m / (2n)); the old floor(i m / n) read the donor early on average."""
    n, m = 7, 10
    ch = chunks.Chunks(
        np.r_[np.zeros(n), np.ones(m)],
        np.r_[np.zeros(n), np.ones(m)],
        np.zeros(n + m),
        np.r_[np.arange(n), np.arange(m)],
        np.r_[np.full(n, n), np.full(m, m)],
        2,
    )
    rng = np.random.default_rng(0)
    while True:  # a draw where the two episodes swap
        idx = ch.task_swaps(rng)
        if idx[0] >= n:
            break
    donor = idx[:n] - n  # donor chunk read by own chunks 0..6
    assert donor.tolist() == [(2 * i + 1) * m // (2 * n) for i in range(n)]
    lag = ((donor + 0.5) / m - (np.arange(n) + 0.5) / n).mean()
    assert abs(lag) < 0.5 / m
    assert ch.skill_swaps(np.random.default_rng(0)).shape == (n + m,)  # no frame skills: chunk resolution


def test_the_skill_swap_reads_the_donor_skill_at_the_same_normalised_time_frame_by_frame():
    """Episode 0: 10 frames, skills 0^5 1^5; episode 1: 20 frames, 0^5 1^15; a chunk every 5 frames, one task.
    Swapped, own frame f of L reads the donor's frame floor((f + 1/2) L_d / L), then the majority."""
    traj = {0: np.repeat([0, 1], [5, 5]), 1: np.repeat([0, 1], [5, 15])}
    frames, lengths, eps = [0, 5, 0, 5, 10, 15], [10, 10, 20, 20, 20, 20], [0, 0, 1, 1, 1, 1]
    skill, _ = chunks.chunk_labels(
        np.concatenate([traj[0], traj[1]]), np.repeat([0, 1], [10, 20]), [0, 5, 10, 15, 20, 25], 5
    )
    ch = chunks.Chunks(skill, eps, [0] * 6, frames, lengths, 2, traj, 5)
    assert ch.skill.tolist() == [0, 1, 0, 1, 1, 1]
    rng = np.random.default_rng(0)
    draws = {tuple(ch.skill_swaps(rng)) for _ in range(20)}
    # swapped: episode 0's chunk 0 reads episode 1's frames 1, 3, 5, 7, 9 (skills 0 0 1 1 1) and chunk 1
    # frames 11-19; episode 1's chunks read episode 0's frames 0 0 1 1 2 | 2 3 3 4 4 | 5 5 6 6 7 | 7 8 8 9 9
    assert draws == {(0, 1, 0, 1, 1, 1), (1, 1, 0, 0, 1, 1)}
    with pytest.raises(ValueError, match="frame_skill does not give"):
        chunks.Chunks([1, 1, 0, 1, 1, 1], eps, [0] * 6, frames, lengths, 2, traj, 5)
