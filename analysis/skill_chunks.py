"""The chunks analysis/alignment.py scores: where a chunk starts in a demonstration, what it executes (its
majority skill, its actions), its normalised time, and the episode structure the nulls and the bootstrap
keep (circular shifts, task swaps, resamples of whole episodes).

A chunk starts every n_action_steps frames of an episode (where closed-loop inference replans) and
executes frames [start, start + n_action_steps) of that episode only.
"""

import numpy as np


def chunk_rows(ds, n_action_steps, max_chunks):
    """Dataset positions of the frames where a chunk starts: frame_index % n_action_steps == 0."""
    frame = ds.column("frame_index")
    pos = np.flatnonzero(frame % n_action_steps == 0)
    return pos[:max_chunks] if max_chunks else pos


def chunk_labels(skill, episode, starts, n_action_steps):
    """Majority skill over the frames each chunk executes, [start, start + n) within its episode, and
    whether those frames hold more than one skill (the chunk crosses a skill boundary). Ties: lowest id."""
    skill, episode = np.asarray(skill), np.asarray(episode)
    labels, crosses = [], []
    for p in starts:
        window = skill[p : p + n_action_steps][episode[p : p + n_action_steps] == episode[p]]
        labels.append(int(np.bincount(window).argmax()))
        crosses.append(bool((window != window[0]).any()))
    return np.asarray(labels, dtype=np.int64), np.asarray(crosses)


def chunk_actions(action, episode, starts, n_action_steps):
    """(N, n_action_steps * A): the actions each chunk executes, frames [start, start + n) of its episode,
    the episode's last action repeated past its end."""
    action, episode = np.asarray(action), np.asarray(episode)
    new = np.diff(episode) != 0  # episodes are contiguous runs of rows
    last = np.r_[np.flatnonzero(new), len(episode) - 1][
        np.r_[0, np.cumsum(new)]
    ]  # (rows,) its episode's last row
    idx = np.minimum(np.asarray(starts)[:, None] + np.arange(n_action_steps), last[starts][:, None])  # (N, n)
    return action[idx].reshape(len(starts), -1)


def time_bins(frame, length, k):
    """E bins of normalised episode time t = frame / length in [0, 1): the pure-clock labelling."""
    return np.minimum((np.asarray(frame) / np.asarray(length) * k).astype(np.int64), k - 1)


class Chunks:
    """The held-out chunks, grouped by episode (chunks of an episode contiguous and in time order), with
    their skill, task, frame, episode length and time bin (`bins` bins of normalised episode time).

    frame_skill: optional {episode id: (length,) skill of every frame}, with steps (frames a chunk executes):
    the skill trajectories skill_swaps reads at frame resolution. Without them a chunk stands for its frames
    and the swap reads the donor's chunk labels (chunk resolution: see skill_swaps)."""

    def __init__(self, skill, episode, task, frame, length, bins, frame_skill=None, steps=1):
        self.skill, self.episode, self.task = (np.asarray(x, dtype=np.int64) for x in (skill, episode, task))
        self.frame, self.length, self.bins = np.asarray(frame), np.asarray(length), bins
        self.tbin = time_bins(self.frame, self.length, bins)
        ids, self.start, self.ep_of, self.count = np.unique(
            self.episode, return_index=True, return_inverse=True, return_counts=True
        )  # ep_of: (N,) episode number
        if (np.diff(self.episode) != 0).sum() != len(ids) - 1:  # as many changes as episode boundaries
            raise ValueError("chunks of one episode must be contiguous")
        self.ep_task = self.task[self.start]  # (n_ep,)
        self.frame_skill, self.steps = frame_skill, steps
        if frame_skill is not None:
            traj = [np.asarray(frame_skill[e], dtype=np.int64) for e in self.episode[self.start]]  # ep. order
            S = max(int(self.skill.max(initial=0)), max(int(t.max(initial=0)) for t in traj)) + 1
            self.ep_frames = np.array([len(t) for t in traj])  # (n_ep,)
            self.ep_offset = np.r_[0, np.cumsum(self.ep_frames)[:-1]]  # (n_ep,) first row of each in _flat
            self._flat, self._S = np.concatenate(traj), S  # (F,) every frame's skill, episode after episode
            if not np.array_equal(self._read_skill(self.ep_of), self.skill):
                raise ValueError(
                    "frame_skill does not give the chunks' skills "
                    "(the majority over frames [frame, frame + steps))"
                )

    def subset(self, sel):
        return Chunks(
            self.skill[sel],
            self.episode[sel],
            self.task[sel],
            self.frame[sel],
            self.length[sel],
            self.bins,
            self.frame_skill,
            self.steps,
        )

    def __len__(self):
        return len(self.skill)

    def circular_shifts(self, rng, labels=None):
        """Index array that rolls each episode's sequence by its own random offset (episode structure kept).

        labels (N,): the offset is a uniformly drawn start of one of the episode's runs (maximal stretches of
        one label), so the rotation never cuts a run: the episode keeps its run lengths in their cyclic order
        and its number of switches (one fewer where its first and last run share a label). A uniform offset
        cuts a run in two and joins the last chunk to the first, a switch the router never made: sticky
        skill-free labels rejected against it in 5-12% of replications at 5%, 1-5.5% with run starts
        (tests/test_nulls.py)."""
        local = np.arange(len(self)) - self.start[self.ep_of]
        if labels is None:
            off = rng.integers(0, self.count)[self.ep_of]
        else:
            labels = np.asarray(labels)
            run_start = np.r_[True, labels[1:] != labels[:-1]]
            run_start[self.start] = True  # (N,) a run starts here
            rank = np.cumsum(run_start) - 1  # (N,) global run number
            first = rank[self.start]  # (n_ep,) each episode's first run
            runs = np.bincount(self.ep_of, weights=run_start, minlength=len(self.start)).astype(np.int64)
            pick = first + (rng.random(len(self.start)) * runs).astype(np.int64)  # (n_ep,) run to start at
            at = np.flatnonzero(run_start)  # (R,) chunk index of each run's start
            off = (at[pick] - self.start)[self.ep_of]
        return self.start[self.ep_of] + (local + off) % self.count[self.ep_of]

    def task_donors(self, rng):
        """(N,) each chunk's donor episode number: a uniform permutation of the episodes within each task."""
        donor = np.arange(len(self.start))
        for t in np.unique(self.ep_task):
            eps = np.flatnonzero(self.ep_task == t)
            donor[eps] = rng.permutation(eps)
        return donor[self.ep_of]

    def centred(self, d):
        """(N,) the chunk of donor episode d (N,) at each chunk's normalised time, by the centred map: own
        chunk i of n reads donor chunk floor((2 i + 1) m / (2 n)) of m, the one whose centre (j + 1/2) / m is
        nearest (i + 1/2) / n. (The old floor(i m / n) read the donor early: by -0.013 of normalised time on
        average.)"""
        local = np.arange(len(self)) - self.start[self.ep_of]
        return self.start[d] + ((2 * local + 1) * self.count[d]) // (2 * self.count[self.ep_of])

    def task_swaps(self, rng):
        """Index array giving each episode the chunk sequence of another episode of its task (a random
        permutation within the task), read at the same normalised time (centred).

        Not the published null any more: a donor of another length is resampled (chunks repeated or dropped),
        so its runs are not the ones the router had, and its switch times land on the own chunk grid with up
        to half a chunk of rounding that the observed sequence never has: extra jitter in every draw, so a
        task + phase labelling beats it (55% of replications at 5%, tests/test_nulls.py). skill_swaps keeps
        the sequence and moves the skills instead."""
        return self.centred(self.task_donors(rng))

    def _read_skill(self, d):
        """(N,) the majority skill of donor episode d (N,) over the chunk's own frames f in [f_c, e_c),
        e_c = min(f_c + steps, L_own), each read at its normalised time in the donor: donor frame
        floor((f + 1/2) L_d / L_own), the one holding frame f's centre. The donor is resampled onto the own
        frame grid, so a swapped chunk has what the own one has (as many frames, ties to the lowest id, as
        chunk_labels); d = own episode reads the chunk's own skill. (A majority over the donor's frames in
        the window instead gave the simulated task + phase labelling 6-8% at 5%: the own 10-frame windows
        tie where the donor's odd-length ones do not, and the lowest id is mostly the earlier skill.)"""
        own = self.ep_of
        L_own, L_d = self.ep_frames[own][:, None], self.ep_frames[d][:, None]
        f = self.frame[:, None] + np.arange(self.steps)  # (N, steps) the chunk's own frames
        valid = f < np.minimum(self.frame + self.steps, self.ep_frames[own])[:, None]
        j = np.minimum(((2 * f + 1) * L_d) // (2 * L_own), L_d - 1)  # (N, steps) donor frames
        skill = self._flat[self.ep_offset[d][:, None] + j]  # (N, steps)
        cell = np.arange(len(self))[:, None] * self._S + skill  # (N, steps) (chunk, skill) pairs
        counts = np.bincount(cell[valid], minlength=len(self) * self._S).reshape(len(self), self._S)  # (N, S)
        return counts.argmax(1)  # ties: the lowest id, as chunk_labels

    def skill_swaps(self, rng):
        """(N,) skills under the task-swap null: each episode keeps its own expert sequence (its runs, switch
        times, length and task exactly) and is scored against the skill trajectory of another episode of its
        task (a uniform permutation within the task), read at the same normalised time at frame resolution
        (_read_skill).

        H0: the labels say nothing of the skill beyond the task and the normalised time (phase). Under it the
        episodes' skill trajectories are exchangeable within a task and independent of the labels, so the
        observed pairing is one draw among the permuted ones (up to a frame of rounding): a clock, a task +
        phase labelling or sticky skill-free experts all pass it at the nominal rate (tests/test_nulls.py).
        Without frame_skill the donor's chunk skills are read by the centred map (chunk resolution)."""
        d = self.task_donors(rng)
        return self.skill[self.centred(d)] if self.frame_skill is None else self._read_skill(d)

    def resample(self, rng):
        """Chunk indices of a bootstrap resample of whole episodes (with replacement)."""
        eps = rng.integers(0, len(self.start), len(self.start))
        return np.concatenate([np.arange(self.start[e], self.start[e] + self.count[e]) for e in eps])
