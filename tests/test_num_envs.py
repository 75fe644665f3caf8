"""num_envs (issue 13): episodes in environment workers, planned in one batched call.

num_envs=1 builds no worker and runs the one-env loop; num_envs=2 runs the same episodes
(seeds, layouts, log rows, evaluation steps); evaluation in workers equals evaluation in this
process; a worker that is killed, hangs or whose simulator diverges is replaced and its episode
dropped and logged; a SIGKILLed run leaves no worker behind and resumes; bad values."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from modem.config.train import TrainConfig, check
from modem.entry import evaluate_checkpoint, train
from modem.envs import ModemEnv, make_env
from modem.envs.workers import EnvWorkers
from modem.errors import ModemUserError
from modem.runlog import load_checkpoint
from modem.runner import EVAL_SEED_BASE, Runner, start_workers, train_env_kwargs
from tiny import rows, train_until_evaluated

TASK = "gym:ModemTestPointReach-v0"  # conftest: 20 interaction steps an episode, numpy-rendered
RUN = dict(
    task=TASK, obs="state", demos=2, demo_source="scripted", steps=120, seed_steps=40,
    pretrain_updates=5, bc_updates=10, batch_size=8, samples=8, elites=2, iterations=1,
    mlp_dim=16, enc_dim=8, latent_dim=4, horizon=2, eval_every=40, eval_episodes=4,
    eval_parallel=3, checkpoint_every=40, tensorboard=False, horizon_warmup=40,
    demo_fraction_steps=100, threads=1,
)  # fmt: skip
TDMPC = {**RUN, "algo": "tdmpc", "demos": 0}


@pytest.fixture(autouse=True)
def _threads(keep_torch_threads):
    """The runs here use threads=1 (conftest.keep_torch_threads restores the count)."""


@pytest.fixture(scope="module")
def point_demos(point_state_demos) -> str:
    return point_state_demos  # conftest: two state-only PointReach demos


def steps_and_phases(path: Path) -> list[tuple[int, str]]:
    return [(int(float(r["step"])), r["phase"]) for r in rows(path)]


def first_states(run: Path) -> np.ndarray:
    """The first state of every replay episode, in the order the episodes were added."""
    replay = load_checkpoint(run / "checkpoint.pt")["replay"]
    n = int(replay["num_episodes"])
    return replay["states"].numpy().reshape(n, -1, replay["states"].shape[-1])[:, 0]


def alive(pid: int) -> bool:
    """A process that runs (not a zombie: a killed child nobody reaped yet has ended)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


def children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                status = (entry / "status").read_text()
            except OSError:
                continue
            ppid = next(line for line in status.splitlines() if line.startswith("PPid:"))
            if int(ppid.split()[1]) == pid:
                out.append(int(entry.name))
    return out


@pytest.fixture(scope="module")
def one_and_two(point_demos, tmp_path_factory) -> dict[int, tuple[Path, list[int]]]:
    """The same MoDem run with num_envs=1 and num_envs=2, with the reset seeds of their
    training episodes. num_envs=1 must never start a worker or the batched collection."""
    out = {}
    mp = pytest.MonkeyPatch()
    try:
        for n in (1, 2):
            seeds: list[int] = []
            if n == 1:
                mp.setattr(EnvWorkers, "__init__", pool_forbidden)
                mp.setattr(Runner, "run_episodes", pool_forbidden)
                mp.setattr(ModemEnv, "reset", recording(ModemEnv.reset, seeds, one=True))
            else:
                mp.undo()
                mp.setattr(EnvWorkers, "reset", recording(EnvWorkers.reset, seeds, one=False))
            cfg = TrainConfig(**RUN, num_envs=n, demo_dir=point_demos,
                              run_dir=str(tmp_path_factory.mktemp(f"n{n}") / "r"))  # fmt: skip
            out[n] = (train(cfg, log=lambda _: None), seeds)
    finally:
        mp.undo()
    return out


def pool_forbidden(*args, **kwargs):
    raise AssertionError("num_envs=1 must not start environment workers")


def recording(method, seeds: list[int], *, one: bool):
    def wrapped(self, *args, **kwargs):
        given = [kwargs.get("seed")] if one else list(args[0])
        seeds.extend(s for s in given if s is not None and s < EVAL_SEED_BASE)
        return method(self, *args, **kwargs)

    return wrapped


def test_two_envs_run_the_episodes_of_one(one_and_two):
    (run1, seeds1), (run2, seeds2) = one_and_two[1], one_and_two[2]
    assert seeds1 == [1_000_003 + i for i in range(6)]  # seed 1: episodes 0..5 (120 steps)
    assert seeds2 == seeds1
    np.testing.assert_array_equal(first_states(run2), first_states(run1))  # same layouts
    evals = [(0, "bc"), (40, "seed"), (80, "interact"), (120, "interact")]
    assert steps_and_phases(run1 / "eval.csv") == steps_and_phases(run2 / "eval.csv") == evals
    assert steps_and_phases(run1 / "train.csv") == steps_and_phases(run2 / "train.csv")
    ckpt1, ckpt2 = (load_checkpoint(r / "checkpoint.pt") for r in (run1, run2))
    assert ckpt1["agent_updates"] == ckpt2["agent_updates"]  # one update per interaction step
    for key in ("step", "episode", "phase", "last_eval_step"):
        assert ckpt2["progress"][key] == ckpt1["progress"][key]
    # the BC policy is deterministic: its evaluation (in the workers) is the in-process one
    assert rows(run1 / "eval.csv")[0]["return"] == rows(run2 / "eval.csv")[0]["return"]


def test_evaluation_in_workers_equals_evaluation_in_this_process(one_and_two):
    """eval_parallel=3 planned side by side: 3 envs in this process, or spread over 2 workers
    (slots 0 and 2 in the first): the same episodes, the same planning, the same results."""
    run = one_and_two[2][0]
    quiet = dict(log=lambda _: None)
    in_process = evaluate_checkpoint(run, episodes=4, num_envs=1, **quiet)
    in_workers = evaluate_checkpoint(run, episodes=4, num_envs=2, **quiet)
    assert in_workers == in_process
    assert in_workers["episodes"] == 4
    assert in_workers["return_ci_high"] > in_workers["return_ci_low"]  # 4 different episodes


def test_a_dead_workers_reason_is_read_after_it_is_reaped():
    """A killed worker whose pipe broke is joined before its exit code is read: unreaped, a
    dead process's exit code reads as None (seen under load, where the next send to the
    killed worker failed before anything had reaped it)."""
    from modem.envs.workers import _ended

    class Unreaped:
        exitcode = None

        def join(self, timeout=None):
            self.exitcode = -signal.SIGKILL

    assert _ended(Unreaped()) == "the worker ended (killed by signal SIGKILL)"


def test_a_killed_worker_is_replaced_and_its_episode_dropped(tmp_path, monkeypatch):
    collect, step = Runner.run_episodes, EnvWorkers.step
    state = {"batch": 0, "t": 0}

    def counting_batches(self, act, count):
        state["batch"], state["t"] = state["batch"] + 1, 0
        return collect(self, act, count)

    def kill_mid_episode(self, actions):
        state["t"] += 1
        if state["batch"] == 3 and state["t"] == 10:  # episodes 4 and 5, before step 10
            state["killed"] = self.pids[1]
            os.kill(self.pids[1], signal.SIGKILL)
            while alive(state["killed"]):
                time.sleep(0.01)
        state["last"] = self.pids[1]
        return step(self, actions)

    monkeypatch.setattr(Runner, "run_episodes", counting_batches)
    monkeypatch.setattr(EnvWorkers, "step", kill_mid_episode)
    lines: list[str] = []
    run = train(TrainConfig(**TDMPC, num_envs=2, run_dir=str(tmp_path / "r")), log=lines.append)
    dropped = [line for line in lines if "episode dropped" in line]
    assert dropped == [
        "episode 6: its environment worker failed (the worker ended (killed by signal "
        "SIGKILL)); episode dropped, run continues"
    ]
    assert "environment worker 1 replaced (the worker ended (killed by signal SIGKILL))" in lines
    assert state["last"] != state["killed"]  # a new worker took its place
    failures = [r for r in rows(run / "train.csv") if r.get("worker_failure") == "1"]
    assert [int(r["step"]) for r in failures] == [109]  # 80 + 20 (episode 4) + 9 steps taken
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert ckpt["progress"]["episode"] == 7  # one more episode (index 6) for the lost steps
    assert ckpt["replay"]["num_episodes"] == 6  # all but the dropped one
    assert steps_and_phases(run / "eval.csv") == [(40, "seed"), (80, "interact"),
                                                 (129, "interact")]  # fmt: skip


def test_a_diverging_simulator_drops_the_episode_and_replaces_the_worker(tmp_path):
    lines: list[str] = []
    cfg = TrainConfig(**{**TDMPC, "task": "gym:ModemTestDivergingReach-v0"}, num_envs=2,
                      run_dir=str(tmp_path / "r"))  # fmt: skip
    run = train(cfg, log=lines.append)
    # episode 2 (seed 1_000_005, divisible by 5) diverges at its 5th simulator step, which is
    # interaction step 3 (action_repeat 2); it is the first of phase 3's first pair (slot 0)
    assert "episode 3: simulator instability at step 3; episode dropped, run continues" in lines
    assert "environment worker 0 replaced (simulator instability)" in lines
    unstable = [r for r in rows(run / "train.csv") if r.get("unstable_episode") == "1"]
    assert [int(r["step"]) for r in unstable] == [43]  # 40 (seeding) + 3
    # then 63, pairs to 83 (evaluated: the 80 boundary) and 103, one episode to 123
    assert steps_and_phases(run / "eval.csv") == [(40, "seed"), (83, "interact"),
                                                 (123, "interact")]  # fmt: skip


def test_a_hung_worker_times_out_and_env_errors_are_raised_in_step():
    cfg = TrainConfig(**TDMPC)
    pool = EnvWorkers(train_env_kwargs(cfg, 0), 2, step_timeout=1.0)
    try:
        pool.reset([3, 4])
        hung = pool.pids[1]
        os.kill(hung, signal.SIGSTOP)
        start = time.monotonic()
        out = pool.step({0: np.zeros(2, np.float32), 1: np.zeros(2, np.float32)})
        assert time.monotonic() - start < 10
        assert out[0] is not None and out[1] is None
        assert pool.failed == {1: "no answer in time; the worker was killed"}
        assert pool.restart_failed() == [(1, "no answer in time; the worker was killed")]
        assert pool.pids[1] != hung and not alive(hung)
        with pytest.raises(ModemUserError, match="action has shape"):
            pool.step({0: np.zeros(3, np.float32)})  # the env's own check, raised here
        obs = pool.reset([3, 4])  # both workers still answer, each its own
        local = make_env(**train_env_kwargs(cfg, 0))
        for o, seed in zip(obs, (3, 4), strict=True):
            np.testing.assert_array_equal(o["state"], local.reset(seed=seed)[0]["state"])
    finally:
        pool.close()


def test_a_sigkilled_run_leaves_no_workers_and_resumes(tmp_path):
    run = tmp_path / "run"
    settings = {**TDMPC, "task": "gym:conftest:ModemTestPointReach-v0", "steps": 160,
                "num_envs": 2}  # fmt: skip
    args = [f"{k}={v}" for k, v in settings.items()]
    tests = str(Path(__file__).parent)  # gym:conftest:<id> imports conftest, as a user's module
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([tests, os.environ.get("PYTHONPATH", "")])}
    proc = train_until_evaluated(run, args, env, step=40, timeout=120)
    workers = children(proc.pid)  # the two env workers and multiprocessing's resource tracker
    assert len(workers) >= 2 and all(alive(p) for p in workers)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 20
    while time.time() < deadline and any(alive(p) for p in workers):
        time.sleep(0.1)
    assert not [p for p in workers if alive(p)], "worker processes outlived their run"
    out = subprocess.run(
        [sys.executable, "-m", "modem.cli", "train", f"resume={run}"],
        env=env, capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert "resuming" in out.stdout
    steps = [s for s, _ in steps_and_phases(run / "eval.csv")]
    assert steps == [40, 80, 120, 160]


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"num_envs": 0}, "num_envs=0 is not allowed; it must be >= 1"),
        ({"num_envs": -2}, "num_envs=-2 is not allowed; it must be >= 1"),
        ({"num_envs": 2, "algo": "dapg"}, "num_envs=2 is not supported by algo=dapg: .*dapg.work"),
        ({"num_envs": 2, "algo": "ferm", "obs": "rgb+state"}, "not supported by algo=ferm"),
    ],
)  # fmt: skip
def test_bad_num_envs(changes, message):
    cfg = TrainConfig(**{**RUN, **changes})
    with pytest.raises(ModemUserError, match=message) as err:
        check(cfg)
    assert "\n" not in str(err.value)


def test_more_envs_than_cores_is_a_warning(monkeypatch):
    monkeypatch.setattr("modem.runner.available_cores", lambda: 1)
    lines: list[str] = []
    pool = start_workers(replace(TrainConfig(**TDMPC), num_envs=2), 2, lines.append)
    try:
        assert len(pool) == 2 and pool.task_spec.episode_length == 20
    finally:
        pool.close()
    assert lines == [
        "warning: num_envs=2 is more than the 1 cores this process may use; the workers share "
        "them (slower per worker, the same results)"
    ]


def test_slots_spread_over_workers_answer_in_slot_order():
    cfg = TrainConfig(**TDMPC)
    pool = EnvWorkers(train_env_kwargs(cfg, 0), 2, envs=5)
    try:
        assert len(pool) == 5 and pool.processes == 2 and pool.worker_of(4) == 0
        local = make_env(**train_env_kwargs(cfg, 0))
        seeds = [11, 12, 13, 14, 15]
        obs = pool.reset(seeds)
        for o, seed in zip(obs, seeds, strict=True):
            np.testing.assert_array_equal(o["state"], local.reset(seed=seed)[0]["state"])
        out = pool.step({4: np.ones(2, np.float32), 1: -np.ones(2, np.float32)})
        assert list(out) == [4, 1]
        local.reset(seed=15)
        np.testing.assert_array_equal(out[4][0]["state"], local.step(np.ones(2))[0]["state"])
    finally:
        pool.close()


def test_workers_split_the_software_renderer_threads(monkeypatch):
    """Each of N workers gets cores // N llvmpipe threads (at least 1), unless you set them."""
    from modem.envs.workers import worker_environ

    monkeypatch.delenv("LP_NUM_THREADS", raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 16)
    assert worker_environ(1) == {"LP_NUM_THREADS": "16"}
    assert worker_environ(4) == {"LP_NUM_THREADS": "4"}
    assert worker_environ(32) == {"LP_NUM_THREADS": "1"}
    monkeypatch.setenv("LP_NUM_THREADS", "3")
    assert worker_environ(4) == {}


@pytest.mark.parametrize("num_envs", [1, 2])
def test_a_user_env_that_terminates_trains_in_full_length_episodes(tmp_path, num_envs):
    """An env that ends its episodes early (terminated=True) trains, in one process and in
    workers: its episodes are stored at full length (the absorbing terminal state)."""
    cfg = TrainConfig(**{**TDMPC, "task": "gym:ModemTestTerminatingReach-v0", "steps": 80,
                         "eval_every": 80, "checkpoint_every": 80},
                      num_envs=num_envs, run_dir=str(tmp_path / "r"))  # fmt: skip
    run = train(cfg, log=lambda _: None)
    replay = load_checkpoint(run / "checkpoint.pt")["replay"]
    assert int(replay["num_episodes"]) == 4  # 80 steps of 20-step episodes
    states = replay["states"].numpy().reshape(4, 21, -1)
    rewards = replay["rewards"].numpy().reshape(4, 20)  # -distance; 0 only when absorbing
    absorbing = [r == 0 for r in rewards]
    assert any(a[-1] for a in absorbing), "no episode reached the origin and terminated"
    for s, a in zip(states, absorbing, strict=True):
        if a.any():  # from the termination on: zeros, and the terminal state repeated
            first = int(np.argmax(a))
            assert a[first:].all() and (s[first + 1 :] == s[first]).all()
    assert steps_and_phases(run / "eval.csv")[-1] == (80, "interact")


def test_side_by_side_episodes_log_which_controller_acted_each(tmp_path, point_demos):
    """With the handover drawn per episode (remedies=anchored), train.csv says of each
    phase-3 episode whether the BC controller acted it (``bc_episode``), with num_envs=2 as with
    one environment: what the replays of archived runs read."""
    from modem.config.train import apply_preset

    keys = {"remedies", "num_envs", "demo_dir", "run_dir"}
    cfg = TrainConfig(**RUN, remedies="anchored", num_envs=2, demo_dir=point_demos,
                      run_dir=str(tmp_path / "r"))  # fmt: skip
    run = train(apply_preset(cfg, keys), frozenset(keys), log=lambda _: None)
    episodes = [r for r in rows(run / "train.csv") if r["phase"] == "interact"]
    assert episodes and all(r["bc_episode"] in ("0.0", "1.0") for r in episodes)
