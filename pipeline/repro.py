"""``python -m pipeline.repro [--jobs N] [TARGET ...]``: ``dvc repro`` with independent
stages run side by side, one core each.

DVC runs one stage at a time. For a pipeline with independent branches its documentation
says to launch ``dvc repro`` for each branch at once ("Parallel stage execution",
https://dvc.org/doc/command-reference/repro). This does that over the whole graph: every
stage that needs to run gets its own ``dvc --wait-for-lock repro -s STAGE`` as soon as its
upstream stages are done, with at most ``--jobs`` cores in use. The stages, their outputs,
``dvc.lock`` and the cache are DVC's, exactly as after ``dvc repro``. A final plain ``dvc
repro`` checks that everything is up to date (and runs whatever is not); when nothing needed
to run, DVC's status said so and nothing more runs.

Why: most stages already use both cores (2 trial workers, 2 training processes), but each
leaves some idle, and starting the workers costs seconds of imports. Run alone, a training
stage splits 3 seeds 2 + 1 over two processes. Run side by side with another one, each
trains its 3 seeds as one ensemble in one process, which costs about 1.6x the split's wall
time on one core instead of two (``bench train``: ``side_by_side_to_one_after_other``).

Cores: a stage started while others are ready or running gets one
(``CUTTING_DYNAMICS_MAX_WORKERS=1``: at most one collect, train or mpc worker); a stage started
alone gets every free core (its configured workers, at most that many). Outputs do not depend
on the number of workers, so the files are those of ``dvc repro``.

Order: among the ready stages, the one with the most stages downstream first (it unblocks
the most), then dvc.yaml's order.

Each stage's output goes to ``.dvc/tmp/repro/<stage>.log``; this prints a line when a stage
starts and when it ends. When a stage fails, no new stage starts, the running ones finish
(DVC commits them), the failed stage's log tail is printed and the exit code is 1. Ctrl-C or
SIGTERM stops the running stages (SIGINT to each, DVC commits nothing of an interrupted stage)
and exits 130.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, Iterable, List, Optional, Sequence, Set, TextIO, Tuple

from pipeline.config import MAX_WORKERS_ENV
from pipeline.errors import EXIT_INTERRUPTED, ArgumentParser, UserError, cli

LOG_DIR = Path(".dvc") / "tmp" / "repro"
POLL_S = 0.1


@dataclass
class StageGraph:
    """The pipeline's stages in dvc.yaml order, each one's upstream stages, and the stages
    that need to run (DVC's changed stages and everything downstream of them)."""

    order: List[str]
    upstream: Dict[str, Set[str]]
    pending: Set[str]

    def downstream_counts(self) -> Dict[str, int]:
        """How many stages depend on each stage, directly or not."""
        below: Dict[str, Set[str]] = {s: set() for s in self.order}
        for stage in reversed(self.topological()):
            for up in self.upstream[stage]:
                below[up] |= below[stage] | {stage}
        return {s: len(b) for s, b in below.items()}

    def topological(self) -> List[str]:
        """The stages, each after its upstream stages (dvc.yaml's order among the free ones)."""
        done: List[str] = []
        seen: Set[str] = set()
        left = list(self.order)
        while left:
            free = [s for s in left if self.upstream[s] <= seen]
            if not free:
                raise UserError(f"dvc.yaml: the stages {', '.join(left)} depend on each other in a cycle")
            for s in free:
                seen.add(s)
                done.append(s)
            left = [s for s in left if s not in seen]
        return done


def load_graph(root: Path, targets: Sequence[str] = ()) -> StageGraph:
    """The stage graph of the DVC project at ``root`` (DVC's own index and status), limited to
    ``targets`` and their upstream stages when given."""
    from dvc.exceptions import DvcException
    from dvc.repo import Repo

    try:
        # in root: DVC names a stage relative to the working directory, and the stage
        # processes run there
        with contextlib.chdir(root), Repo(".") as repo:
            graph = repo.index.graph
            order = [s.addressing for s in repo.index.stages]
            upstream = {s: set() for s in order}
            for stage, dep in graph.edges:  # DVC's edges go from a stage to one it depends on
                upstream[stage.addressing].add(dep.addressing)
            changed = set(repo.status())
    except DvcException as exc:
        raise UserError(f"{root / 'dvc.yaml'}: {exc}") from exc
    g = StageGraph(order, upstream, set())
    wanted = set(order)
    if targets:
        unknown = [t for t in targets if t not in upstream]
        if unknown:
            raise UserError(f"repro: no stage named {', '.join(unknown)} in dvc.yaml (have {', '.join(order)})")
        wanted = set()
        stack = list(targets)
        while stack:
            s = stack.pop()
            if s not in wanted:
                wanted.add(s)
                stack.extend(upstream[s])
    pending = set(changed) & wanted
    for stage in g.topological():  # downstream of a stage that runs may change too
        if stage in wanted and upstream[stage] & pending:
            pending.add(stage)
    g.pending = pending
    return g


@dataclass
class Scheduler:
    """Which pending stage starts when, and on how many cores (no processes: see :func:`run`).

    A stage is ready when none of its upstream stages is pending, running or failed. At each
    call of :meth:`launches` the ready stages start in priority order while cores are free,
    the ``i``-th of ``n`` with ``max(1, free // (n - i))`` of the free cores (one each when
    several are ready, all of them for a stage that starts alone)."""

    graph: StageGraph
    jobs: int
    running: Dict[str, int] = field(default_factory=dict)  # stage -> its cores
    finished: Set[str] = field(default_factory=set)
    failed: Set[str] = field(default_factory=set)

    def __post_init__(self) -> None:
        if self.jobs < 1:
            raise UserError(f"repro: --jobs must be >= 1, got {self.jobs}")
        counts = self.graph.downstream_counts()
        index = {s: i for i, s in enumerate(self.graph.order)}
        self._priority = {s: (-counts[s], index[s]) for s in self.graph.order}

    def _blocked(self, stage: str) -> bool:
        return any(u in self.graph.pending and u not in self.finished for u in self.graph.upstream[stage])

    def ready(self) -> List[str]:
        """The pending stages that can start now, best first."""
        if self.failed:
            return []
        todo = [s for s in self.graph.pending if s not in self.finished and s not in self.running]
        return sorted((s for s in todo if not self._blocked(s)), key=self._priority.__getitem__)

    def launches(self) -> List[Tuple[str, int]]:
        """``[(stage, cores)]`` to start now; they count as running from here on."""
        ready = self.ready()
        out: List[Tuple[str, int]] = []
        for i, stage in enumerate(ready):
            free = self.jobs - sum(self.running.values())
            if free <= 0:
                break
            cores = max(1, free // (len(ready) - i))
            self.running[stage] = cores
            out.append((stage, cores))
        return out

    def finish(self, stage: str, ok: bool) -> None:
        del self.running[stage]
        (self.finished if ok else self.failed).add(stage)

    def done(self) -> bool:
        """Nothing runs and nothing more can start."""
        return not self.running and not self.ready()


def _lock_in_dvc_yaml_order(root: Path, order: Sequence[str]) -> None:
    """``dvc.lock``'s stages in dvc.yaml's order, as a plain ``dvc repro`` from nothing writes
    them (DVC appends a stage when it first commits it, i.e. in the order they ended here)."""
    from dvc.repo import Repo
    from dvc.utils.serialize import modify_yaml

    path = root / "dvc.lock"
    if not path.exists():
        return
    index = {s: i for i, s in enumerate(order)}
    with Repo(str(root)) as repo, repo.lock, modify_yaml(str(path)) as data:
        stages = data.get("stages") or {}
        names = sorted(stages, key=lambda s: index.get(s, len(index)))
        if list(stages) != names:
            data["stages"] = {s: stages[s] for s in names}


def _stop(running: Iterable[Tuple[subprocess.Popen, float, TextIO]], grace_s: float = 30.0) -> None:
    """Stop the stages after a Ctrl-C: SIGINT to each stage's process group (DVC stops its
    command and commits nothing of it), SIGKILL to whatever still runs ``grace_s`` later."""
    running = list(running)
    for proc, _, _ in running:
        _signal_group(proc, signal.SIGINT)
    deadline = time.monotonic() + grace_s
    for proc, _, log in running:
        try:
            proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            _signal_group(proc, signal.SIGKILL)
            proc.wait()
        log.close()


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:  # it has ended
        pass


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _dvc(*args: str) -> List[str]:
    return [sys.executable, "-m", "dvc", *args]


def _tail(path: Path, lines: int = 30) -> str:
    try:
        return "".join(path.read_text(errors="replace").splitlines(keepends=True)[-lines:])
    except OSError:
        return ""


def run(root: Path, jobs: int, targets: Sequence[str] = (), out: TextIO = sys.stdout,
        clock: Callable[[], float] = time.perf_counter, env: Optional[Dict[str, str]] = None) -> Dict[str, object]:
    """Reproduce the pipeline at ``root`` with up to ``jobs`` cores (module docstring).

    Returns ``{"stages": {stage: seconds}, "cores": {stage: cores}, "order": [stages in
    start order], "total_s", "failed": [stages]}``; the seconds of a stage are its ``dvc repro
    -s`` process's, DVC's start-up and caching included. ``env``: the stages' environment
    (default this process's)."""
    root = Path(root)
    if jobs < 1:
        raise UserError(f"repro: --jobs must be >= 1, got {jobs}")
    start = clock()
    graph = load_graph(root, targets)
    sched = Scheduler(graph, jobs)
    log_dir = root / LOG_DIR
    log_dir.mkdir(parents=True, exist_ok=True)
    procs: Dict[str, Tuple[subprocess.Popen, float, TextIO]] = {}
    times: Dict[str, float] = {}
    cores: Dict[str, int] = {}
    started: List[str] = []

    def say(msg: str) -> None:
        print(f"repro [{clock() - start:7.1f} s] {msg}", file=out, flush=True)

    say(f"{len(graph.pending)} of {len(graph.order)} stages to run, {jobs} cores")
    try:
        while not sched.done():
            for stage, n in sched.launches():
                stage_env = dict(os.environ if env is None else env, **{MAX_WORKERS_ENV: str(n)})
                log = open(log_dir / f"{stage}.log", "w")
                # its own process group: a Ctrl-C is forwarded by _stop, to the stage's whole tree
                proc = subprocess.Popen(_dvc("--wait-for-lock", "repro", "-s", stage), cwd=root, env=stage_env,
                                        stdout=log, stderr=subprocess.STDOUT, text=True, start_new_session=True)
                procs[stage] = (proc, clock(), log)
                cores[stage] = n
                started.append(stage)
                say(f"start {stage} ({n} core{'s' if n > 1 else ''})")
            time.sleep(POLL_S)
            for stage, (proc, t0, log) in list(procs.items()):
                rc = proc.poll()
                if rc is None:
                    continue
                log.close()
                del procs[stage]
                times[stage] = clock() - t0
                sched.finish(stage, rc == 0)
                if rc == 0:
                    say(f"done {stage} in {times[stage]:.1f} s")
                else:
                    path = log_dir / f"{stage}.log"
                    say(f"FAILED {stage} (exit {rc}) after {times[stage]:.1f} s; its log, {path}:\n{_tail(path)}")
    except KeyboardInterrupt:
        _stop(procs.values())
        raise
    if not started:  # DVC's status said so already
        say("Data and pipelines are up to date.")
    elif not sched.failed:
        _lock_in_dvc_yaml_order(root, graph.order)
        # DVC's own check: every stage up to date (it runs whatever is not)
        check = subprocess.run(_dvc("repro", *targets), cwd=root, env=env, text=True, capture_output=True)
        if check.returncode != 0:
            say(f"FAILED the final dvc repro (exit {check.returncode}):\n{check.stdout[-3000:]}{check.stderr[-3000:]}")
            sched.failed.add("dvc repro")
        else:
            say(check.stdout.strip().splitlines()[-1] if check.stdout.strip() else "dvc repro: done")
    total = clock() - start
    say(f"total {total:.1f} s" + (f"; failed: {', '.join(sorted(sched.failed))}" if sched.failed else ""))
    return {"stages": times, "cores": cores, "order": started, "total_s": total, "failed": sorted(sched.failed)}


@cli
def main(argv: Optional[List[str]] = None) -> int:
    parser = ArgumentParser(prog="python -m pipeline.repro", description=__doc__.split("\n\n")[0])
    parser.add_argument("targets", nargs="*", metavar="TARGET", help="stages to reproduce with their upstream (default: all)")
    parser.add_argument("--jobs", "-j", type=int, default=os.cpu_count() or 1,
                        help="cores to use (default: this machine's, %(default)s)")
    parser.add_argument("--cd", default=".", help="the DVC project (default: .)")
    args = parser.parse_args(argv)
    # Ctrl-C and SIGTERM stop the stages (_stop), also where the shell started this with
    # SIGINT ignored (a background job): the stages run in process groups of their own
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _interrupt)
    root = Path(args.cd)
    if not (root / "dvc.yaml").exists():
        raise FileNotFoundError(f"{root / 'dvc.yaml'}: no DVC pipeline here")
    try:
        result = run(root, args.jobs, args.targets)
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    return 1 if result["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
