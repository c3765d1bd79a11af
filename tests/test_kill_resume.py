"""kill -9 during training at the moments that used to strand a run (tests/kill_resume.py has the longer,
random version): every resume ends with exactly the weights of an uninterrupted run, a finished run
resumed says so and exits 0, and no temp folder is left behind."""

import random

from kill_resume import kill_and_resume


def test_kill_9_at_startup_mid_step_after_a_swap_and_twice_in_a_row_mid_save(tmp_path):
    # mid-swap then mid-save: the second kill hits the first save after resuming from ckpt.old/.incoming
    kinds = ["startup", "mid-step", "after-swap", "mid-swap", "mid-save"]
    res = kill_and_resume(tmp_path, kinds, steps=5, rng=random.Random(0))
    assert res["max_abs_weight_diff"] == 0.0 and res["final_step"] == 5, res
    rc, out = res["resume_of_finished_run"]
    assert rc == 0 and "is finished" in out, res
    assert res["leftover_folders"] == [], res


def test_every_state_a_kill_can_leave_resolves_to_the_newest_complete_checkpoint(tmp_path):
    """The folder states between swap_in's steps, built by hand: newest_complete finds the right one, a
    partial folder (no COMPLETE) never counts, and the next save leaves only ckpt."""
    from fileio import MARKER, newest_complete, swap_in

    out = tmp_path / "ckpt"

    def save(step):
        swap_in(out, lambda d: (d / "step.txt").write_text(str(step)), step=step)

    def step_of(folder):
        return int((folder / "step.txt").read_text())

    save(1)
    save(2)
    assert step_of(out) == 2 and sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]
    (tmp_path / "ckpt").rename(
        tmp_path / "ckpt.old"
    )  # killed after ckpt -> ckpt.old, before incoming -> ckpt
    swap_in(tmp_path / "scratch", lambda d: (d / "step.txt").write_text("3"), step=3)
    (tmp_path / "scratch").rename(tmp_path / "ckpt.incoming")
    assert step_of(newest_complete(out)) == 3
    (tmp_path / "ckpt.incoming" / MARKER).unlink()  # an incoming without its marker is partial
    (tmp_path / ".ckpt.tmp.x").mkdir()  # a temp folder of a killed save
    (tmp_path / ".ckpt.incoming.y").mkdir()  # and one from the older save code
    assert step_of(newest_complete(out)) == 2
    save(4)  # the next save: back to one complete ckpt, nothing else
    assert step_of(out) == 4 and sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]


def test_a_kill_between_marking_incoming_and_moving_ckpt_aside_resumes_from_the_newer_one(tmp_path):
    """swap_in killed after `.tmp -> ckpt.incoming` (complete) and before `ckpt -> ckpt.old`: both ckpt (the
    older save) and ckpt.incoming are complete; the newer, incoming, is the run's checkpoint, and the
    next save keeps it as ckpt (not the older one that happens to hold the name)."""
    from fileio import newest_complete, recover, swap_in

    out = tmp_path / "ckpt"
    swap_in(out, lambda d: (d / "step.txt").write_text("1"), step=1)
    swap_in(tmp_path / "scratch", lambda d: (d / "step.txt").write_text("2"), step=2)
    (tmp_path / "scratch").rename(tmp_path / "ckpt.incoming")
    assert newest_complete(out) == tmp_path / "ckpt.incoming"
    recover(out)
    assert (out / "step.txt").read_text() == "2" and sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]
