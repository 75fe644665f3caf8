"""Environments in worker processes, stepped side by side (``num_envs`` > 1; issue 13).

:class:`EnvWorkers` runs ``envs`` :class:`~modem.envs.ModemEnv` slots in ``processes`` worker
processes (slot k in worker k mod processes) and steps them together: ``reset(seeds)`` and
``step(actions)`` send every worker its commands first and then collect the answers, so the
workers simulate and render at the same time while this process waits (or plans). Training
uses one slot per worker; evaluation uses ``eval_parallel`` slots spread over the workers, so
its planning batch is as wide as in one process. :class:`LocalEnvs` is the same interface over
envs of this process (stepped in turn), which is what ``num_envs=1`` evaluates with.

The process model:

- Workers are started with the ``spawn`` context: a fresh interpreter that builds its envs
  with :func:`~modem.envs.make_env`, so each worker has its own MuJoCo and its own headless GL
  context (``MUJOCO_GL``, chosen once by :mod:`modem.envs.rendering` in this process, is
  inherited by the workers, which then import MuJoCo with it). ``spawn`` rather than
  ``forkserver`` so that a worker is a child of this process (a forkserver's children are the
  forkserver's); workers import neither torch nor the agent.
- A worker dies with its parent: ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` on Linux (when started
  from the main thread, as the signal follows the starting thread), a watchdog thread that
  exits when the parent process is gone, ``daemon`` processes (terminated at a normal exit),
  and an end of file on its pipe ends its loop. So a SIGKILLed run leaves no worker behind.
- A worker that dies, or does not answer within ``step_timeout`` seconds (then it is killed),
  gives ``None`` in place of its slots' answers and is listed in :attr:`EnvWorkers.failed`;
  :meth:`EnvWorkers.restart_failed` replaces it with a new worker. Nothing ever waits without
  a timeout. An exception raised by an env inside a worker is raised here (as in one process).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import pickle
import signal
import sys
import threading
import time
import weakref
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from modem.envs.base import ModemEnv, TaskSpec
from modem.errors import ModemUserError

START_TIMEOUT_S = 600.0  # building a worker's envs: imports, model compilation, GL contexts
STEP_TIMEOUT_S = 120.0  # one reset or one interaction step (rendering included)
_POLL_S = 0.5  # how often a wait checks that the worker is still alive
_PR_SET_PDEATHSIG = 1  # linux/prctl.h

Observation = dict[str, np.ndarray]
StepResult = tuple[Observation, float, bool, bool, dict[str, Any]]


# -- the worker process --------------------------------------------------------------------
def _die_with_parent(parent_pid: int, deathsig: bool) -> None:
    if deathsig and sys.platform.startswith("linux"):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before the line above
        os._exit(1)

    def watchdog() -> None:
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watchdog, name="modem-parent-watchdog", daemon=True).start()


def _register_gym_spec(gym_spec: bytes | None) -> None:
    """A ``gym:`` task registered in the parent only (e.g. by a script or a test's conftest):
    register the parent's EnvSpec here too (its entry point is imported by reference)."""
    if gym_spec is None:
        return
    from gymnasium.envs.registration import registry

    try:
        spec = pickle.loads(gym_spec)
    except Exception as exc:  # whatever importing the entry point's module raised
        raise ModemUserError(
            f"a gym: task registered in the training process only cannot be built in a worker "
            f"process ({type(exc).__name__}: {exc}); register it in an importable module and "
            "name it task=gym:<module>:<id>, or use num_envs=1"
        ) from None
    registry.setdefault(spec.id, spec)


def _worker_main(
    conn,
    env_kwargs: dict[str, Any],
    slots: list[int],
    gym_spec: bytes | None,
    parent_pid: int,
    deathsig: bool,
    environ: Mapping[str, str] | None = None,
) -> None:
    """Build one env per slot, then answer lists of ``(slot, "reset", seed)`` /
    ``(slot, "step", action)`` commands with the list of their results, until ``close`` or
    the end of the pipe. Answers are ``("ok", results)`` or ``("error", (type name, text))``.
    ``environ``: variables set before anything renders (:func:`worker_environ`)."""
    _die_with_parent(parent_pid, deathsig)
    os.environ.update(environ or {})
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    try:
        _register_gym_spec(gym_spec)
        from modem.envs import make_env

        envs = {slot: make_env(**env_kwargs) for slot in slots}
    except BaseException as exc:  # reported to the parent, which raises it
        conn.send(("error", (type(exc).__name__, str(exc))))
        return
    conn.send(("ok", envs[slots[0]].task_spec))
    while True:
        try:
            commands = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            break
        if commands == "close":
            break
        try:
            results = [envs[slot].reset(seed=arg) if name == "reset" else envs[slot].step(arg)
                       for slot, name, arg in commands]  # fmt: skip
        except Exception as exc:
            conn.send(("error", (type(exc).__name__, str(exc))))
            continue
        conn.send(("ok", results))
    for env in envs.values():
        env.close()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)  # nothing left to tear down: skip the interpreter's (slow under load) teardown


# -- this process's side ---------------------------------------------------------------------
class WorkerError(RuntimeError):
    """The env raised inside a worker (the worker itself is fine)."""


def _gym_spec_bytes(task: str) -> bytes | None:
    """The pickled EnvSpec of a ``gym:`` task as registered in this process, or None."""
    if not task.startswith("gym:"):
        return None
    from gymnasium.envs.registration import registry

    spec = registry.get(task[4:].split(":")[-1])
    if spec is None:
        return None
    try:
        return pickle.dumps(spec)
    except (pickle.PicklingError, AttributeError, TypeError):  # e.g. a lambda entry point:
        return None  # the worker then makes the id as it can


def _stop(processes: list, connections: list) -> None:
    for conn in connections:
        if conn is None or conn.closed:
            continue
        with contextlib.suppress(OSError):  # a worker that is gone: nothing to tell it
            conn.send("close")
    for proc in processes:
        if proc is None:
            continue
        proc.join(timeout=5)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=5)
    for conn in connections:
        if conn is not None:
            conn.close()


def _ended(proc) -> str:
    """Why worker process ``proc``, whose pipe closed, failed: it is joined first (a dead
    process's exit code is known only once it is reaped; before, it reads as None)."""
    proc.join(timeout=5)
    return f"the worker ended ({_exit_reason(proc)})"


def _exit_reason(proc) -> str:
    code = proc.exitcode
    if code is not None and code < 0:
        return f"killed by signal {signal.Signals(-code).name}"
    return f"exit code {code}"


def worker_environ(processes: int) -> dict[str, str]:
    """What a worker sets before it renders: the software renderer's threads (Mesa llvmpipe,
    behind headless EGL and OSMesa on a machine without a GPU, ``LP_NUM_THREADS``; it starts
    one per core by default) split between the workers, so that N workers rendering side by
    side do not each claim every core. Unchanged when you set ``LP_NUM_THREADS`` yourself; a
    GPU's EGL ignores it."""
    if "LP_NUM_THREADS" in os.environ:
        return {}
    return {"LP_NUM_THREADS": str(max(1, (os.cpu_count() or 1) // processes))}


class EnvWorkers:
    """``envs`` environments ``make_env(**env_kwargs)`` (default one per worker) in
    ``processes`` spawned worker processes; slot k lives in worker k mod ``processes``."""

    def __init__(
        self,
        env_kwargs: dict[str, Any],
        processes: int,
        *,
        envs: int | None = None,
        step_timeout: float = STEP_TIMEOUT_S,
        start_timeout: float = START_TIMEOUT_S,
    ) -> None:
        envs = processes if envs is None else envs
        if not 1 <= processes <= envs:
            raise ValueError(f"processes={processes}, envs={envs}: 1 <= processes <= envs")
        self.env_kwargs = dict(env_kwargs)
        self.slots = envs
        self.step_timeout = step_timeout
        self.start_timeout = start_timeout
        self._ctx = mp.get_context("spawn")
        self._gym_spec = _gym_spec_bytes(str(env_kwargs.get("task", "")))
        # the death signal follows the thread that starts the worker: only from the main thread
        self._deathsig = threading.current_thread() is threading.main_thread()
        self._daemon = not mp.current_process().daemon  # daemons may not have children
        self._procs: list[Any] = [None] * processes
        self._conns: list[Any] = [None] * processes
        self.failed: dict[int, str] = {}  # worker -> why it needs replacing
        # closes the workers when this object goes away without close()
        self._finalizer = weakref.finalize(self, _stop, self._procs, self._conns)
        for w in range(processes):
            self._launch(w)
        specs = [self._await_ready(w) for w in range(processes)]
        self.task_spec: TaskSpec = specs[0]

    def __len__(self) -> int:
        """The number of env slots."""
        return self.slots

    @property
    def processes(self) -> int:
        return len(self._procs)

    @property
    def pids(self) -> list[int]:
        """The process id of each worker."""
        return [p.pid for p in self._procs]

    def worker_of(self, slot: int) -> int:
        return slot % len(self._procs)

    def failure(self, slot: int) -> str | None:
        """Why the worker of ``slot`` failed (None: it did not)."""
        return self.failed.get(self.worker_of(slot))

    # -- starting and replacing workers ----------------------------------------------------
    def _launch(self, w: int) -> None:
        parent_conn, child_conn = self._ctx.Pipe()
        slots = list(range(w, self.slots, len(self._procs)))
        proc = self._ctx.Process(
            target=_worker_main,
            args=(child_conn, self.env_kwargs, slots, self._gym_spec, os.getpid(),
                  self._deathsig, worker_environ(len(self._procs))),
            name=f"modem-env-{w}",
            daemon=self._daemon,
        )  # fmt: skip
        proc.start()
        child_conn.close()  # ours closed: the worker's death is an end of file here
        self._procs[w], self._conns[w] = proc, parent_conn

    def _await_ready(self, w: int) -> TaskSpec:
        task = self.env_kwargs.get("task")
        answer = self._receive(w, time.monotonic() + self.start_timeout)
        if answer is None:
            reason = self.failed.pop(w)
            raise RuntimeError(f"environment worker {w} ended while building {task}: {reason}")
        if answer[0] == "error":
            self._raise(w, answer[1])
        return answer[1]

    def restart_failed(self) -> list[tuple[int, str]]:
        """Replace every worker listed in :attr:`failed` by a new one (killing the old one if
        it still runs); returns the workers replaced and why."""
        done = []
        for w, reason in sorted(self.failed.items()):
            self._kill(w)
            self._conns[w].close()
            self._launch(w)
            done.append((w, reason))
        self.failed.clear()
        for w, _ in done:
            self._await_ready(w)
        return done

    def retire(self, slot: int, reason: str) -> None:
        """Mark the worker of ``slot`` to be replaced at the next :meth:`restart_failed` (e.g.
        its simulator became unstable); its slots are not used until then."""
        self.failed.setdefault(self.worker_of(slot), reason)

    def _kill(self, w: int) -> None:
        proc = self._procs[w]
        if proc.is_alive():
            proc.kill()
        proc.join(timeout=10)

    def close(self) -> None:
        self._finalizer()

    # -- talking to the workers ------------------------------------------------------------
    def _receive(self, w: int, deadline: float) -> tuple[str, Any] | None:
        """Worker ``w``'s answer ``(kind, payload)``, or None when it died or ran past
        ``deadline`` (then it is killed); either way it is listed in :attr:`failed`."""
        conn, proc = self._conns[w], self._procs[w]
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self._kill(w)
                self.failed[w] = "no answer in time; the worker was killed"
                return None
            try:
                if conn.poll(min(remaining, _POLL_S)):
                    return conn.recv()
            except (EOFError, OSError):
                self.failed[w] = _ended(proc)
                return None
            if not proc.is_alive():
                self.failed[w] = _ended(proc)
                return None

    @staticmethod
    def _raise(w: int, payload: tuple[str, str]) -> None:
        name, text = payload
        if name.endswith("ModemUserError"):
            raise ModemUserError(text)
        raise WorkerError(f"environment worker {w}: {name}: {text}")

    def _call(self, commands: Mapping[int, tuple[str, Any]]) -> dict[int, Any]:
        """Send each worker the commands of its slots, then collect every answer (None for
        the slots of a failed worker); an exception raised by an env is raised once all
        answers are in."""
        per_worker: dict[int, list[tuple[int, str, Any]]] = {}
        for slot, (name, arg) in commands.items():
            per_worker.setdefault(self.worker_of(slot), []).append((slot, name, arg))
        sent = []
        for w, batch in per_worker.items():
            if w in self.failed:
                continue
            try:
                self._conns[w].send(batch)
                sent.append(w)
            except (BrokenPipeError, OSError):
                self.failed[w] = _ended(self._procs[w])
        deadline = time.monotonic() + self.step_timeout
        answers = {w: self._receive(w, deadline) for w in sent}
        results: dict[int, Any] = {}
        error = None
        for w, batch in per_worker.items():
            answer = answers.get(w)
            if answer is not None and answer[0] == "error":
                error = error or (w, answer[1])
                answer = None
            for i, (slot, _, _) in enumerate(batch):
                results[slot] = None if answer is None else answer[1][i]
        if error is not None:
            self._raise(*error)
        return {slot: results[slot] for slot in commands}

    def reset(self, seeds: Sequence[int]) -> list[Observation | None]:
        """Reset slots 0..len(seeds)-1, slot k with ``seeds[k]``; their observations (None for
        a slot whose worker failed)."""
        answers = self._call({k: ("reset", int(s)) for k, s in enumerate(seeds)})
        return [None if a is None else a[0] for a in answers.values()]

    def step(self, actions: Mapping[int, np.ndarray]) -> dict[int, StepResult | None]:
        """Step slot k with ``actions[k]``; ``(obs, reward, terminated, truncated, info)`` per
        slot (None for one whose worker failed)."""
        return self._call({k: ("step", np.asarray(a)) for k, a in actions.items()})


class LocalEnvs:
    """The :class:`EnvWorkers` interface over envs of this process, stepped in turn."""

    def __init__(self, envs: Sequence[ModemEnv]) -> None:
        self.envs = list(envs)
        self.task_spec = self.envs[0].task_spec
        self.failed: dict[int, str] = {}  # envs in this process do not fail

    def __len__(self) -> int:
        return len(self.envs)

    def failure(self, slot: int) -> str | None:
        return None

    def reset(self, seeds: Sequence[int]) -> list[Observation | None]:
        return [self.envs[k].reset(seed=int(s))[0] for k, s in enumerate(seeds)]

    def step(self, actions: Mapping[int, np.ndarray]) -> dict[int, StepResult | None]:
        return {k: self.envs[k].step(a) for k, a in actions.items()}

    def restart_failed(self) -> list[tuple[int, str]]:
        return []

    def retire(self, slot: int, reason: str) -> None:
        pass


EnvGroup = EnvWorkers | LocalEnvs
