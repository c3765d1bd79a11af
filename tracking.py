"""Experiment tracking: Weights & Biases and/or TensorBoard, or nothing (the default).

    tracker = Tracker(run_dir, name, config, wandb=True, tensorboard=False, job_type="train")
    tracker.log(step, {"loss": 0.31, "lr": 1e-4})            # scalars, the names of train.py's log.jsonl
    tracker.log_histogram(step, "val_expert_usage", counts)   # counts[e]: how often expert e was picked
    tracker.log_image(step, "expert_frequency", "fig.png")
    tracker.finish()

Both backends get the same names. Neither is a dependency: `pip install wandb` (extra `wandb`) or
`pip install tensorboard` (extra `tensorboard`); asking for one that is not installed is an error that
says so. wandb follows its own environment: WANDB_MODE=offline writes the run under
run_dir/wandb/offline-run-*/ with no network (`wandb sync` uploads it later), WANDB_PROJECT names the
project (default vla-moe). TensorBoard event files go to run_dir/tensorboard/ (`tensorboard --logdir`).
With both off every method returns at once, so callers never test whether tracking is on.
"""

import math
from pathlib import Path

import numpy as np


class Tracker:
    def __init__(
        self,
        run_dir,
        name: str,
        config: dict | None = None,
        wandb: bool = False,
        tensorboard: bool = False,
        job_type: str = "train",
    ):
        self.wandb = self.tb = None
        run_dir = Path(run_dir)
        if wandb:
            try:
                import wandb as wb
            except ImportError:
                raise SystemExit(
                    "--wandb needs the wandb package: pip install wandb (or the project's "
                    "[wandb] extra); WANDB_MODE=offline logs without an account"
                ) from None
            import os

            run_dir.mkdir(parents=True, exist_ok=True)
            self.wandb = wb.init(
                project=os.environ.get("WANDB_PROJECT", "vla-moe"),
                name=name,
                dir=str(run_dir),
                config=config or {},
                job_type=job_type,
            )
            self._wb = wb
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                raise SystemExit(
                    "--tensorboard needs the tensorboard package: pip install tensorboard (or the "
                    "project's [tensorboard] extra)"
                ) from None
            self.tb = SummaryWriter(log_dir=str(run_dir / "tensorboard"))

    def log(self, step: int, values: dict):
        """Scalars at `step`; non-numbers (None, strings) and non-finite values are left out."""
        scalars = {
            k: float(v)
            for k, v in values.items()
            if k != "step" and isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        }
        if self.wandb is not None:
            self.wandb.log(scalars, step=step)
        if self.tb is not None:
            for k, v in scalars.items():
                self.tb.add_scalar(k, v, step)

    def log_histogram(self, step: int, name: str, counts):
        """A histogram over expert ids: counts (E,), bar e = how often expert e was picked."""
        if self.wandb is None and self.tb is None:
            return
        counts = np.asarray(counts, dtype=np.float64)
        edges = np.arange(len(counts) + 1, dtype=np.float64)  # bin e = [e, e + 1)
        if self.wandb is not None:
            self.wandb.log({name: self._wb.Histogram(np_histogram=(counts, edges))}, step=step)
        if self.tb is not None:
            ids = np.arange(len(counts), dtype=np.float64)
            self.tb.add_histogram_raw(
                name,
                min=0.0,
                max=float(len(counts) - 1),
                num=int(counts.sum()),
                sum=float((ids * counts).sum()),
                sum_squares=float((ids**2 * counts).sum()),
                bucket_limits=edges[1:].tolist(),
                bucket_counts=counts.tolist(),
                global_step=step,
            )

    def log_image(self, step: int, name: str, path):
        """An image file (a PNG figure) at `step`."""
        if self.wandb is not None:
            self.wandb.log({name: self._wb.Image(str(path))}, step=step)
        if self.tb is not None:
            from PIL import Image

            self.tb.add_image(name, np.asarray(Image.open(path).convert("RGB")), step, dataformats="HWC")

    def finish(self):
        if self.wandb is not None:
            self.wandb.finish()
            self.wandb = None
        if self.tb is not None:
            self.tb.close()
            self.tb = None
