"""The env worker processes eval_libero.py steps in parallel: one LIBERO env per process (spawned: EGL
contexts and torch threads do not survive a fork), a request/reply pipe each, and a crash or a hang that
costs one episode, not the run. workers=0 runs the env in this process (InlineWorker), for debugging.

    workers = make_workers(n, suite_name=..., seed=..., max_steps=...)   # sim.libero_env.EpisodeRunner kwargs
    w.send("start", (task_id, trial, video_path)) / w.send("chunk", (actions, label))
    for w in wait_ready(busy, timeout, gather): reply = w.recv()          # {"frame", "done", ...}
                                                                          # or {"error"}
"""

import contextlib
import multiprocessing as mp
import multiprocessing.connection
import os
import signal
import time
import traceback

from sim import libero_env  # its EpisodeRunner, looked up at start (a test swaps in a flaky one)


def serve(runner, cmd, args):
    """One request to an EpisodeRunner: ("start", (task_id, trial, video_path)) or ("chunk", (actions,
    label)). Any exception inside the env comes back as {"error": traceback} and the env is dropped, so
    the next episode rebuilds it."""
    try:
        return runner.start(*args) if cmd == "start" else runner.run_chunk(*args)
    except Exception:
        runner.close()
        return {"error": traceback.format_exc(limit=6)}


def worker_loop(conn, runner_kwargs):
    """Body of one worker process (started with spawn by eval_libero.py): serve requests until "close".

    A hard crash (segfault in MuJoCo or EGL) kills the process; the parent notices and replaces it.
    Ctrl-C reaches every process of the terminal's group: a worker ignores it and ends quietly when the
    parent, which decides, closes it or goes away (no KeyboardInterrupt or BrokenPipeError tracebacks).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    runner = libero_env.EpisodeRunner(**runner_kwargs)
    try:
        while True:
            cmd, args = conn.recv()
            if cmd == "close":
                break
            conn.send(serve(runner, cmd, args))
    except (EOFError, BrokenPipeError, ConnectionResetError):  # the parent has gone: nobody wants the reply
        pass
    runner.close()
    conn.close()


class InlineWorker:
    """workers=0: the env runs in this process; same interface as ProcessWorker (always ready)."""

    def __init__(self, runner_kwargs):
        self.runner, self.reply = libero_env.EpisodeRunner(**runner_kwargs), None

    def send(self, cmd, args):
        self.reply = serve(self.runner, cmd, args)

    def recv(self):
        return self.reply

    def close(self):
        self.runner.close()


class ProcessWorker:
    """One env process (worker_loop). A process that dies or hangs yields an error reply and
    is replaced, so one crashing environment costs one episode, not the run."""

    def __init__(self, runner_kwargs, ctx):
        self.kwargs, self.ctx = runner_kwargs, ctx
        self._start()

    def _start(self):
        self.conn, child = self.ctx.Pipe()
        self.proc = self.ctx.Process(target=worker_loop, args=(child, self.kwargs), daemon=True)
        with worker_threads():
            self.proc.start()
        child.close()

    def send(self, cmd, args):
        self.sent_at = time.time()
        try:
            self.conn.send((cmd, args))
        except OSError:  # the process is already gone: recv() reports it and starts a new one
            pass

    def recv(self):
        """The reply if there is one; else (dead or hung, see wait_ready) an error, and a fresh process."""
        if self.conn.poll(0):
            try:
                return self.conn.recv()
            except (EOFError, OSError):  # the process died while (or before) answering
                pass
        why = f"exit code {self.proc.exitcode}" if not self.proc.is_alive() else "no reply in time"
        self.proc.kill()
        self.proc.join()
        self._start()
        return {"error": f"worker process lost ({why}); restarted"}

    def close(self):
        if self.proc.is_alive():
            self.send("close", None)
            self.proc.join(timeout=30)
        if self.proc.is_alive():
            self.proc.kill()


# One thread per env process, for Mesa's llvmpipe rasteriser (LP_NUM_THREADS) and any BLAS/OpenMP pool:
# n workers on n cores then use n threads, not n x cores threads that preempt each other mid-frame.
WORKER_THREADS = {
    "LP_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
}


@contextlib.contextmanager
def worker_threads():
    """os.environ with WORKER_THREADS (the user's own values win) while a worker process is spawned."""
    added = {k: v for k, v in WORKER_THREADS.items() if k not in os.environ}
    os.environ.update(added)
    try:
        yield
    finally:
        for k in added:
            del os.environ[k]


def wait_ready(workers: list, timeout: float, gather: float = 0.0) -> list:
    """Block until at least one busy worker has replied (or died, or exceeded `timeout` seconds), then up
    to `gather` seconds more for the others; return all that have. Workers stepping the same number of
    actions finish together, so gathering them batches their observations into one policy call, while a
    slow one (an env being built, a filmed episode) does not hold the rest back for long."""
    if any(isinstance(w, InlineWorker) for w in workers):
        return workers
    handles = {w.conn: w for w in workers} | {w.proc.sentinel: w for w in workers}
    first = None
    while True:
        wait = 5.0 if first is None else max(0.0, first + gather - time.time())
        ready = {handles[h] for h in mp.connection.wait(list(handles), timeout=wait)}
        ready |= {w for w in workers if time.time() - w.sent_at > timeout}
        if ready and first is None:
            first = time.time()
        if ready and (len(ready) == len(workers) or time.time() >= first + gather):
            return [w for w in workers if w in ready]


def make_workers(n: int, **runner_kwargs):
    """n env processes (started with spawn: EGL contexts and torch threads do not survive a fork), or
    for n = 0 one InlineWorker in this process."""
    if n == 0:
        return [InlineWorker(runner_kwargs)]
    ctx = mp.get_context("spawn")
    return [ProcessWorker(runner_kwargs, ctx) for _ in range(n)]
