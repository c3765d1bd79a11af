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
        window = skill[p:p + n_action_steps][episode[p:p + n_action_steps] == episode[p]]
        labels.append(int(np.bincount(window).argmax()))
        crosses.append(bool((window != window[0]).any()))
    return np.asarray(labels, dtype=np.int64), np.asarray(crosses)


def chunk_actions(action, episode, starts, n_action_steps):
    """(N, n_action_steps * A): the actions each chunk executes, frames [start, start + n) of its episode,
    the episode's last action repeated past its end."""
    action, episode = np.asarray(action), np.asarray(episode)
    new = np.diff(episode) != 0  # episodes are contiguous runs of rows
    last = np.r_[np.flatnonzero(new), len(episode) - 1][np.r_[0, np.cumsum(new)]]  # (rows,) its episode's last row
    idx = np.minimum(np.asarray(starts)[:, None] + np.arange(n_action_steps), last[starts][:, None])  # (N, n)
    return action[idx].reshape(len(starts), -1)


def time_bins(frame, length, k):
    """E bins of normalised episode time t = frame / length in [0, 1): the pure-clock labelling."""
    return np.minimum((np.asarray(frame) / np.asarray(length) * k).astype(np.int64), k - 1)


class Chunks:
    """The held-out chunks, grouped by episode (chunks of an episode contiguous and in time order), with
    their skill, task, frame, episode length and time bin (`bins` bins of normalised episode time)."""

    def __init__(self, skill, episode, task, frame, length, bins):
        self.skill, self.episode, self.task = (np.asarray(x, dtype=np.int64) for x in (skill, episode, task))
        self.frame, self.length, self.bins = np.asarray(frame), np.asarray(length), bins
        self.tbin = time_bins(self.frame, self.length, bins)
        ids, self.start, self.ep_of, self.count = np.unique(self.episode, return_index=True, return_inverse=True,
                                                            return_counts=True)  # ep_of: (N,) episode number
        if (np.diff(self.episode) != 0).sum() != len(ids) - 1:  # as many changes as episode boundaries
            raise ValueError("chunks of one episode must be contiguous")
        self.ep_task = self.task[self.start]  # (n_ep,)

    def subset(self, sel):
        return Chunks(self.skill[sel], self.episode[sel], self.task[sel], self.frame[sel], self.length[sel], self.bins)

    def __len__(self):
        return len(self.skill)

    def circular_shifts(self, rng):
        """Index array that rolls each episode's sequence by its own uniform offset (episode structure kept)."""
        local = np.arange(len(self)) - self.start[self.ep_of]
        off = rng.integers(0, self.count)[self.ep_of]
        return self.start[self.ep_of] + (local + off) % self.count[self.ep_of]

    def task_swaps(self, rng):
        """Index array giving each episode the sequence of another episode of its task (a random permutation
        within the task), read at the same normalised time: keeps task and phase, breaks the rest."""
        donor = np.arange(len(self.start))
        for t in np.unique(self.ep_task):
            eps = np.flatnonzero(self.ep_task == t)
            donor[eps] = rng.permutation(eps)
        d = donor[self.ep_of]
        local = np.arange(len(self)) - self.start[self.ep_of]
        return self.start[d] + (local * self.count[d]) // self.count[self.ep_of]

    def resample(self, rng):
        """Chunk indices of a bootstrap resample of whole episodes (with replacement)."""
        eps = rng.integers(0, len(self.start), len(self.start))
        return np.concatenate([np.arange(self.start[e], self.start[e] + self.count[e]) for e in eps])
