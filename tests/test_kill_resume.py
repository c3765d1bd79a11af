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
