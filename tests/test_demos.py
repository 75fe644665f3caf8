"""Demo format, readers, validation, legacy pickles and the collection sources."""

from __future__ import annotations

import json
import os
import pickle
import re
import subprocess
import sys
from pathlib import Path

import h5py
import imageio.v3 as iio
import numpy as np
import pytest

from modem.cli import main
from modem.demos.check import check_file, find_problems, task_dims, validate
from modem.demos.format import DemoEpisode, DemoSet, load_demos, save_demos
from modem.errors import ModemUserError

SRC = Path(__file__).resolve().parents[1] / "src"
SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
DATA = Path(os.environ.get("MODEM_DATA", SHARED_DATA))
needs_hand_dapg = pytest.mark.skipif(
    not (DATA / "hand_dapg").is_dir(),
    reason=f"hand_dapg data not found at {DATA}/hand_dapg: set MODEM_DATA to run these tests",
)


def synthetic_set(task="mw-assembly", episodes=2, t=100, size=16, success_at=50) -> DemoSet:
    rng = np.random.default_rng(0)
    eps = []
    for i in range(episodes):
        success = np.zeros(t, dtype=bool)
        success[success_at:] = True
        eps.append(
            DemoEpisode(
                frames=rng.integers(0, 255, (t + 1, 3, size, size), dtype=np.uint8),
                proprio=rng.standard_normal((t + 1, 8)).astype(np.float32),
                states=rng.standard_normal((t + 1, 39)).astype(np.float32),
                actions=rng.uniform(-1, 1, (t, 4)).astype(np.float32),
                rewards=success.astype(np.float32) - 1,
                success=success,
                sim_states=rng.standard_normal((t + 1, 20)),
                seed=i,
                info={"k": i},
            )
        )
    return DemoSet(
        task=task,
        suite="metaworld",
        source="test",
        image_size=size,
        camera="corner2",
        action_repeat=2,
        episodes=eps,
        episode_length=t,
    )


# -- format ---------------------------------------------------------------------------------
def test_round_trip(tmp_path):
    demos = synthetic_set()
    path = save_demos(demos, tmp_path / "d.hdf5")
    assert not list(tmp_path.glob("*.tmp"))  # written atomically
    back = load_demos(path)
    assert (back.task, back.source, back.image_size, back.action_repeat) == (
        "mw-assembly",
        "test",
        16,
        2,
    )
    assert back.versions["mujoco"]
    for a, b in zip(demos.episodes, back.episodes, strict=True):
        for key in ("frames", "proprio", "states", "actions", "rewards", "success", "sim_states"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
        assert (b.seed, b.info, b.first_success) == (a.seed, a.info, 51)
    with h5py.File(path) as f:  # robomimic-style layout
        assert f["data/demo_0/obs/rgb"].shape == (101, 3, 16, 16)
        assert f["data/demo_0"].attrs["num_samples"] == 100
        assert f["data/demo_0/obs/rgb"].compression == "gzip"


def test_a_save_leaves_another_writers_temporary_file_alone(tmp_path):
    """Two runs collecting one demo cache at once (a sweep, jobs=2): each writes its own
    temporary file, so neither truncates the other's half-written one."""
    other = tmp_path / "d.hdf5.1.tmp"  # pid 1's write in progress
    other.write_bytes(b"half written")
    path = save_demos(synthetic_set(), tmp_path / "d.hdf5")
    assert other.read_bytes() == b"half written"
    assert load_demos(path).task == "mw-assembly"


def test_resize_on_load(tmp_path):
    path = save_demos(synthetic_set(size=32), tmp_path / "d.hdf5")
    back = load_demos(path, image_size=16)
    assert back.image_size == 16 and back.episodes[0].frames.shape == (101, 3, 16, 16)
    assert back.episodes[0].frames.dtype == np.uint8


def test_frames_compress(tmp_path):
    # real rendered frames compress well: 5 episodes of 64 px Meta-World are a few MB
    from modem.demos.sources import collect

    demos = collect("mw-reach", n=1, image_size=64)
    path = save_demos(demos, tmp_path / "d.hdf5")
    raw = demos.episodes[0].frames.nbytes
    assert path.stat().st_size < raw * 0.8


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: None, "not found"),
        (lambda p: p.write_text("hello"), "not an HDF5 file"),
        (lambda p: h5py.File(p, "w").close(), "not a modem demo file"),
    ],
)
def test_load_errors(tmp_path, make, message):
    path = tmp_path / "x.hdf5"
    make(path)
    with pytest.raises(ModemUserError, match=message):
        load_demos(path)


# -- check ----------------------------------------------------------------------------------
def _break(demos: DemoSet, how: str) -> DemoSet:
    ep = demos.episodes[1]
    if how == "shape":
        ep.proprio = ep.proprio[:, :5]
    elif how == "nan":
        ep.states[3, 2] = np.nan
    elif how == "range":
        ep.actions[7, 1] = 1.5
    elif how == "length":
        demos.episodes[1] = DemoEpisode(
            frames=ep.frames[:51],
            proprio=ep.proprio[:51],
            states=ep.states[:51],
            actions=ep.actions[:50],
            rewards=ep.rewards[:50],
            success=ep.success[:50],
            sim_states=ep.sim_states[:51],
        )
    elif how == "failed":
        ep.success[:] = False
    return demos


@pytest.mark.parametrize(
    ("how", "message"),
    [
        ("shape", r"data/demo_1: obs/proprio has shape \(101, 5\), expected \(101, 8\)"),
        ("nan", "data/demo_1: obs/state contains NaN"),
        ("range", r"data/demo_1: actions outside \[-1, 1\] \(max \|a\| = 1.5\)"),
        ("length", "data/demo_1: 50 steps, but the set says episode_length=100"),
        ("failed", "data/demo_1: the episode never succeeds"),
    ],
)
def test_check_finds_each_problem(tmp_path, how, message, capsys):
    path = save_demos(_break(synthetic_set(), how), tmp_path / "bad.hdf5")
    problems = check_file(path)
    assert len(problems) >= 1 and all(p.startswith(str(path)) for p in problems)
    assert any(re.search(message, p) for p in problems), problems
    assert main(["demos", "check", str(path)]) == 1
    err = capsys.readouterr().err
    assert str(path) in err and "check failed" in err


def test_check_missing_key_and_wrong_task(tmp_path):
    path = save_demos(synthetic_set(), tmp_path / "d.hdf5")
    assert check_file(path) == []
    assert any("checked against 'mw-push'" in p for p in check_file(path, "mw-push"))
    with h5py.File(path, "a") as f:
        del f["data/demo_0/actions"]
    problems = check_file(path)
    assert problems == [f"{path}: data/demo_0 is missing actions"]


def test_load_with_task_validates(tmp_path):
    path = save_demos(_break(synthetic_set(), "range"), tmp_path / "d.hdf5")
    assert load_demos(path)  # no task: read as is
    with pytest.raises(ModemUserError, match=rf"{path} do not fit mw-assembly"):
        load_demos(path, task="mw-assembly")


def test_validate_raises_with_all_problems():
    demos = _break(_break(synthetic_set(), "nan"), "range")
    with pytest.raises(ModemUserError, match="do not fit mw-assembly") as info:
        validate(demos, "mw-assembly")
    assert "NaN" in str(info.value) and "outside" in str(info.value)
    assert find_problems(synthetic_set(), task_dims("mw-assembly")) == []


# -- restricted unpicklers --------------------------------------------------------------------
class Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_legacy_unpickler_refuses_other_classes(tmp_path):
    from modem.demos.legacy import load_dapg_policy, load_human_demos

    path = tmp_path / "evil.pickle"
    path.write_bytes(pickle.dumps([{"observations": Evil()}]))
    with pytest.raises(ModemUserError, match="refusing to load"):
        load_human_demos(path)
    with pytest.raises(ModemUserError, match="refusing to load"):
        load_dapg_policy(path)
    with pytest.raises(ModemUserError, match="not found"):
        load_human_demos(tmp_path / "missing.pickle")


def test_human_demo_loader_on_plain_numpy(tmp_path):
    from modem.demos.legacy import load_human_demos

    demo = {
        "observations": np.zeros((5, 39)),
        "actions": np.zeros((5, 28)),
        "init_state_dict": {"qpos": np.zeros(30)},
    }
    path = tmp_path / "demos.pickle"
    path.write_bytes(pickle.dumps([demo], protocol=3))
    assert load_human_demos(path)[0]["actions"].shape == (5, 28)
    path.write_bytes(pickle.dumps({"not": "a list"}))
    with pytest.raises(ModemUserError, match="expected a list"):
        load_human_demos(path)


@needs_hand_dapg
@pytest.mark.parametrize(("task", "dims"), [("door", (39, 28)), ("hammer", (46, 26))])
def test_dapg_policies_load_without_mjrl(task, dims):
    import sys

    from modem.demos.legacy import load_dapg_policy

    policy = load_dapg_policy(DATA / "hand_dapg" / f"{task}-v0.pickle")
    assert (policy.obs_dim, policy.act_dim) == dims
    assert "mjrl" not in sys.modules
    assert policy.act(np.zeros(dims[0])).shape == (dims[1],)


def test_data_dir_errors(monkeypatch, tmp_path):
    from modem.demos.sources import data_dir

    monkeypatch.delenv("MODEM_DATA", raising=False)
    with pytest.raises(ModemUserError, match="set MODEM_DATA"):
        data_dir()
    with pytest.raises(ModemUserError, match="has no hand_dapg"):
        data_dir(tmp_path)
    (tmp_path / "hand_dapg").mkdir()
    monkeypatch.setenv("MODEM_DATA", str(tmp_path))
    assert data_dir() == tmp_path / "hand_dapg"


# -- reference folder reader ----------------------------------------------------------------
def write_reference_folder(root: Path, task: str, episodes=2, t=6, size=12) -> Path:
    import torch

    folder = root / "demonstrations" / task
    (folder / "frames").mkdir(parents=True)
    rng = np.random.default_rng(1)
    for e in range(episodes):
        names = []
        for i in range(t + 1):
            name = f"{e}_{i}.png"
            iio.imwrite(folder / "frames" / name, rng.integers(0, 255, (size, size, 3), np.uint8))
            names.append(name)
        data = {
            "frames": names,
            "states": rng.standard_normal((t + 1, 39)),
            "actions": rng.uniform(-1.2, 1.2, (t, 4)),
            "infos": [{"success": float(i >= 3)} for i in range(t)],
            "rewards": [0.5] * t,
        }
        torch.save(data, folder / f"{e}.pt")
    return folder


def test_reference_folder_reader(tmp_path):
    from modem.demos.readers import read_reference_folder

    folder = write_reference_folder(tmp_path, "mw-assembly")
    demos = read_reference_folder(tmp_path, "mw-assembly")  # <root>/demonstrations/<task>
    assert len(demos.episodes) == 2 and demos.image_size == 12
    ep = demos.episodes[0]
    assert ep.frames.shape == (7, 3, 12, 12) and ep.frames.dtype == np.uint8
    np.testing.assert_array_equal(ep.proprio, ep.states[:, [0, 1, 2, 3, 18, 19, 20, 21]])
    np.testing.assert_array_equal(ep.rewards, [-1, -1, -1, 0, 0, 0])  # success - 1
    assert ep.actions.min() >= -1 and ep.actions.max() <= 1  # clipped like the reference
    assert np.array_equal(
        iio.imread(folder / "frames" / "0_0.png").transpose(2, 0, 1), ep.frames[0]
    )
    out = tmp_path / "converted.hdf5"
    assert main(["demos", "convert", str(folder), "task=mw-assembly", f"out={out}"]) == 0
    assert load_demos(out).episodes[1].frames.shape == (7, 3, 12, 12)


def test_reference_reader_refuses_code_in_pt_files(tmp_path):
    import torch

    from modem.demos.readers import read_reference_folder

    folder = tmp_path / "mw-assembly"
    folder.mkdir()
    torch.save({"frames": [], "payload": Evil()}, folder / "0.pt")
    with pytest.raises(ModemUserError, match="cannot be read as a reference demo file"):
        read_reference_folder(folder, "mw-assembly")
    (folder / "0.pt").unlink()
    torch.save({"frames": []}, folder / "0.pt")
    with pytest.raises(ModemUserError, match="missing keys states, actions, infos"):
        read_reference_folder(folder, "mw-assembly")


# -- Minari reader ----------------------------------------------------------------------------
def test_minari_reader_replays_adroit_datasets(tmp_path, monkeypatch):
    import minari
    from minari.data_collector import EpisodeBuffer

    from modem.demos.readers import read_minari
    from modem.envs import make_env

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    # a D4RL-like door dataset at the simulator rate: infos carry qpos/qvel/door_body_pos
    env = make_env("adroit-door", obs="state", action_repeat=1, episode_length=200)
    rng = np.random.default_rng(0)
    buffers = []
    for e in range(2):
        obs, _ = env.reset(seed=e)
        states, observations, actions = [env.core.initial_state()], [obs["state"]], []
        for _ in range(30):
            a = rng.uniform(-1, 1, 28).astype(np.float32)
            obs, *_ = env.step(a)
            actions.append(a)
            observations.append(obs["state"])
            states.append(env.core.initial_state())
        infos = {k: np.stack([s[k] for s in states]) for k in states[0]}
        infos["success"] = np.zeros(31, dtype=bool)
        buffers.append(
            EpisodeBuffer(
                id=e,
                observations=np.stack(observations).astype(np.float64),
                actions=np.stack(actions),
                rewards=[-1.0] * 30,
                terminations=[False] * 30,
                truncations=[False] * 29 + [True],
                infos=infos,
            )
        )
    minari.create_dataset_from_buffers(
        "test/door/random-v0",
        buffers,
        action_space=env.action_space,
        observation_space=env.observation_space["state"],
        data_format="hdf5",
    )
    demos = read_minari("test/door/random-v0", "adroit-door", image_size=16)
    assert len(demos.episodes) == 2 and demos.action_repeat == 2
    ep = demos.episodes[0]
    assert ep.frames.shape == (101, 3, 16, 16) and len(ep) == 100
    assert ep.info["proprio_max_abs_dev"] < 1e-4  # the replay reproduces the recording
    with pytest.raises(ModemUserError, match="could not be loaded"):
        read_minari("test/nothing-v0", "adroit-door")
    # `demos check` reads the dataset as convert does (a state-only replay)
    assert check_file("test/door/random-v0", "adroit-door", require_success=False) == []
    assert any("never succeeds" in p for p in check_file("test/door/random-v0", "adroit-door"))


# -- every verb reads what convert reads (issue 12) ------------------------------------------
def test_check_and_show_read_a_reference_folder(tmp_path, capsys):
    folder = write_reference_folder(tmp_path, "mw-assembly", t=100)
    converted = tmp_path / "converted.hdf5"
    assert main(["demos", "convert", str(folder), "task=mw-assembly", f"out={converted}"]) == 0
    capsys.readouterr()
    assert check_file(converted) == []
    for given in (tmp_path, folder):  # <root>/demonstrations/<task>, or <task>/ itself
        assert check_file(given) == []
        assert main(["demos", "check", str(given)]) == 0
        assert capsys.readouterr().out.strip() == f"{given}: ok"
    assert main(["demos", "show", str(converted), f"out={tmp_path / 'a.png'}", "columns=4"]) == 0
    from_file = capsys.readouterr().out
    assert main(["demos", "show", str(folder), f"out={tmp_path / 'b.png'}", "columns=4"]) == 0
    from_folder = capsys.readouterr().out
    assert from_folder.splitlines()[:-1] == from_file.splitlines()[:-1]  # same table
    assert "success 2/2" in from_folder
    np.testing.assert_array_equal(iio.imread(tmp_path / "a.png"), iio.imread(tmp_path / "b.png"))
    assert iio.imread(tmp_path / "b.png").shape == (2 * 12, 4 * 12, 3)
    # a folder's problems are those of its converted file (here: 6-step episodes)
    short = write_reference_folder(tmp_path / "short", "mw-assembly", t=6)
    out = tmp_path / "short.hdf5"
    assert main(["demos", "convert", str(short), "task=mw-assembly", f"out={out}"]) == 0
    problems = [p.split(": ", 1)[1] for p in check_file(short)]
    assert problems == [p.split(": ", 1)[1] for p in check_file(out)]
    assert "data/demo_0: 6 steps, but mw-assembly episodes have 100" in problems


def test_reference_folder_whose_task_is_not_its_name(tmp_path, capsys):
    folder = write_reference_folder(tmp_path, "mw-assembly", t=100)
    renamed = folder.rename(tmp_path / "my demos")
    for verb in ("check", "show"):
        assert main(["demos", verb, str(renamed)]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "is a reference-format demo folder" in err, err
        assert f"modem demos {verb} '{renamed}' task=T" in err
        assert f"modem demos convert '{renamed}' task=T out=demos.hdf5" in err
        assert "not found" not in err
    assert main(["demos", "check", str(renamed), "task=mw-assembly"]) == 0
    assert main(["demos", "show", str(renamed), "task=mw-assembly"]) == 0
    assert (tmp_path / "my demos.png").is_file()  # the sheet goes beside the folder
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["demos", "check", str(empty)]) == 1  # a problem of what was given
    assert main(["demos", "show", str(empty)]) == 2
    assert capsys.readouterr().err.count("is a folder without reference demos") == 2


def write_state_minari(root: Path, dataset_id: str, episodes=2, t=100) -> str:
    """A state-only Minari dataset of mw-reach-shaped episodes (39-d states, 4-d actions)."""
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(2)
    buffers = []
    for e in range(episodes):
        success = np.zeros(t + 1, dtype=bool)
        success[40:] = True
        buffers.append(
            EpisodeBuffer(
                id=e,
                observations=rng.standard_normal((t + 1, 39)),
                actions=rng.uniform(-1, 1, (t, 4)).astype(np.float32),
                rewards=list(success[1:].astype(float) - 1),
                terminations=[False] * t,
                truncations=[False] * (t - 1) + [True],
                infos={"success": success},
            )
        )
    minari.create_dataset_from_buffers(
        dataset_id,
        buffers,
        action_space=gym.spaces.Box(-1, 1, (4,), np.float32),
        observation_space=gym.spaces.Box(-np.inf, np.inf, (39,), np.float64),
        data_format="hdf5",
    )
    return dataset_id


def test_check_and_show_read_a_minari_dataset(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.chdir(tmp_path)
    dataset = write_state_minari(tmp_path, "test/reach/state-v0")
    assert check_file(dataset, "mw-reach") == []
    assert main(["demos", "check", dataset, "task=mw-reach"]) == 0
    assert main(["demos", "show", dataset, "task=mw-reach"]) == 0
    out = capsys.readouterr().out
    assert "source minari:test/reach/state-v0" in out and "success 2/2" in out
    assert "no frames in this set (state-only)" in out
    for verb in ("check", "show"):  # without the task: one line saying how
        assert main(["demos", verb, dataset]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and f"{dataset} is a Minari dataset id" in err, err
        assert f"modem demos {verb} {dataset} task=T" in err
        assert f"modem demos convert {dataset} task=T out=demos.hdf5" in err
    assert main(["demos", "check", "test/nothing-v0", "task=mw-reach"]) == 1
    assert "could not be loaded" in capsys.readouterr().err
    assert main(["demos", "check", "runs/missing.hdf5"]) == 1
    assert "demo file not found" in capsys.readouterr().err


# -- untrusted files: nothing a file declares is allocated before it is checked (issue 12) -----
CRAFTED_CHECK = """
import contextlib, io, json, resource, sys, time
resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))  # a 145 GiB read cannot happen
from modem.cli import main
from modem.demos.check import check_file
from modem.demos.format import load_demos
from modem.demos.inputs import read_any
from modem.errors import ModemUserError

path, out = sys.argv[1], {}
for name, call in [
    ("load_demos", lambda: load_demos(path)),
    ("training", lambda: load_demos(path, image_size=8, max_episodes=5, task="mw-assembly")),
    ("show", lambda: read_any(path, verb="show")),
]:
    start = time.perf_counter()
    try:
        call()
        out[name] = "no error"
    except ModemUserError as exc:
        out[name] = str(exc)
    out[name + "_s"] = time.perf_counter() - start
start = time.perf_counter()
out["check_file"] = check_file(path)
out["check_file_s"] = time.perf_counter() - start
for verb in ("show", "check"):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        out[verb + "_rc"] = main(["demos", verb, path])
    out[verb + "_err"] = err.getvalue()
print(json.dumps(out))
"""


def craft(path: Path, key: str = "actions", consistent: bool = False) -> Path:
    """A valid demo file whose data/demo_1/<key> is replaced by a dataset declaring 10**9 rows
    (chunked, gzip, nothing written: a few KB on disk). ``consistent``: num_samples and every
    other dataset of the episode declare 10**9 rows too, so only the bytes stored give it away."""
    save_demos(synthetic_set(), path)
    rows = 10**9
    with h5py.File(path, "a") as f:
        g = f["data/demo_1"]
        names = list(REPLACEABLE) if consistent else [key]
        for name in names:
            old = g[name]
            n = rows + 1 if name.startswith("obs/") or name == "states" else rows
            shape, dtype = (n, *old.shape[1:]), old.dtype
            del g[name]
            g.create_dataset(
                name,
                shape=shape,
                maxshape=(None, *shape[1:]),
                chunks=True,
                compression="gzip",
                dtype=dtype,
            )
        if consistent:
            g.attrs["num_samples"] = rows
    return path


REPLACEABLE = ("actions", "rewards", "success", "obs/proprio", "obs/state", "obs/rgb", "states")


@pytest.mark.parametrize(
    ("key", "consistent", "message"),
    [
        (
            "actions",
            False,
            r"data/demo_1: actions has shape \(1000000000, 4\), expected \(100, 4\)",
        ),
        ("obs/rgb", False, r"data/demo_1: obs/rgb has shape \(1000000001, 3, 16, 16\)"),
        ("success", False, r"data/demo_1: success has shape \(1000000000,\), expected \(100\)"),
        (None, True, r"data/demo_1: actions declares shape \(1000000000, 4\) \(15259 MiB\) but "),
    ],
)
def test_crafted_sizes_are_refused_before_reading(tmp_path, key, consistent, message):
    path = craft(tmp_path / "crafted.hdf5", key or "actions", consistent)
    assert path.stat().st_size < 2_000_000  # the file is small; what it declares is not
    run = subprocess.run(
        [sys.executable, "-c", CRAFTED_CHECK, str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(SRC)},
    )
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    for name in ("load_demos", "training", "show"):
        text = out[name]
        assert text.startswith(f"{path}: ") and "\n" not in text, (name, text)
        assert re.search(message, text), (name, text)
        assert out[name + "_s"] < 5, (name, out[name + "_s"])
    assert out["check_file"] == [out["load_demos"]] and out["check_file_s"] < 5
    assert out["show_rc"] == 2 and out["show_err"] == f"modem: error: {out['load_demos']}\n"
    assert out["check_rc"] == 1
    assert out["check_err"] == f"modem: check failed: {out['load_demos']}\n"


def test_crafted_metadata_and_links_are_refused(tmp_path):
    path = save_demos(synthetic_set(), tmp_path / "d.hdf5")
    other = save_demos(synthetic_set(), tmp_path / "other.hdf5")
    with h5py.File(path, "a") as f:
        del f["data/demo_0/actions"]
        f["data/demo_0/actions"] = h5py.ExternalLink(str(other), "data/demo_0/actions")
    with pytest.raises(ModemUserError, match=r"data/demo_0: actions is a link to elsewhere"):
        load_demos(path)
    path = save_demos(synthetic_set(), tmp_path / "e.hdf5")
    with h5py.File(path, "a") as f:
        f["data/demo_1"].attrs["num_samples"] = "many"
    with pytest.raises(ModemUserError, match=r"data/demo_1: attribute num_samples='many' is not"):
        load_demos(path)
    with h5py.File(path, "a") as f:
        f["data/demo_1"].attrs["num_samples"] = 100
        f["data"].move("demo_1", "episode_one")
    with pytest.raises(ModemUserError, match=r"data/episode_one is not named demo_<i>"):
        load_demos(path)
    with h5py.File(path, "a") as f:
        f["data"].move("episode_one", "demo_1")
        f["data/demo_1"].attrs["info"] = "{not json"
    with pytest.raises(ModemUserError, match=r"data/demo_1: attribute info is not a JSON object"):
        load_demos(path)


def test_reading_more_than_memory_holds_is_refused(tmp_path, monkeypatch):
    from modem.demos import safety

    path = save_demos(synthetic_set(), tmp_path / "d.hdf5")
    assert load_demos(path)
    monkeypatch.setattr(safety, "available_memory", lambda: 50_000)
    with pytest.raises(ModemUserError, match=r"the 2 episodes would take 0.0 GiB in memory, more"):
        load_demos(path)


def test_reference_files_that_disagree_are_refused(tmp_path):
    import torch

    from modem.demos.readers import _load_pt, read_reference_folder

    folder = write_reference_folder(tmp_path, "mw-assembly")
    data = _load_pt(folder / "1.pt")
    torch.save({**data, "states": np.zeros((1000, 39))}, folder / "1.pt")
    with pytest.raises(
        ModemUserError,
        match=r"1.pt: lengths disagree with the 6 actions: "
        r"states has 1000 \(expected 7\)",
    ):
        read_reference_folder(folder, "mw-assembly")
    torch.save({**data, "frames": ["../../secret.png", *data["frames"][1:]]}, folder / "1.pt")
    with pytest.raises(ModemUserError, match=r"frame name '../../secret.png' is not a file name"):
        read_reference_folder(folder, "mw-assembly")
    iio.imwrite(folder / "frames" / "big.png", np.zeros((24, 12, 3), np.uint8))
    torch.save({**data, "frames": [*data["frames"][:-1], "big.png"]}, folder / "1.pt")
    with pytest.raises(
        ModemUserError, match=r"frames differ in size \(\(12, 12\) and \(12, 24\)\)"
    ):
        read_reference_folder(folder, "mw-assembly")
    torch.save(data, folder / "1.pt")
    raw = bytearray((folder / "1.pt").read_bytes())
    central = raw.index(b"PK\x01\x02")  # first entry's uncompressed size: 4 GiB
    raw[central + 24 : central + 28] = (0xFFFFFFF0).to_bytes(4, "little")
    (folder / "1.pt").write_bytes(bytes(raw))
    with pytest.raises(ModemUserError, match=r"1.pt: entry .* declares 4294967280 bytes"):
        read_reference_folder(folder, "mw-assembly")
    (folder / "1.pt").write_bytes(pickle.dumps(data["actions"]))  # not a zip: refused unread
    with pytest.raises(ModemUserError, match=r"1.pt: not a zip-format torch file"):
        read_reference_folder(folder, "mw-assembly")


def test_crafted_minari_dataset_is_refused(tmp_path, monkeypatch):
    from modem.demos.readers import read_minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    dataset = write_state_minari(tmp_path, "test/reach/crafted-v0")
    main_file = tmp_path / "minari" / dataset / "data" / "main_data.hdf5"
    with h5py.File(main_file, "a") as f:
        del f["episode_1/actions"]
        f["episode_1"].create_dataset(
            "actions",
            shape=(10**9, 4),
            maxshape=(None, 4),
            chunks=True,
            compression="gzip",
            dtype=np.float32,
        )
    with pytest.raises(ModemUserError) as info:
        read_minari(dataset, "mw-reach")
    text = str(info.value)
    assert "\n" not in text and str(main_file) in text
    assert re.search(r"episode_1: actions has shape \(1000000000, 4\), expected 100 rows", text)


# -- sources ----------------------------------------------------------------------------------
def test_metaworld_scripted_source_records_what_it_probed(tmp_path):
    from modem.demos.sources import collect

    demos = collect("mw-reach", n=2, source="scripted", image_size=32, seed=3)
    assert [ep.seed for ep in demos.episodes] == [3, 4]
    assert all(ep.succeeded for ep in demos.episodes)
    assert demos.info["success_rate"] == 1.0
    path = save_demos(demos, tmp_path / "reach.hdf5")
    assert check_file(path) == []
    # the recorded (rendered) episode is the one the state-only probe ran
    again = collect("mw-reach", n=1, source="scripted", image_size=None, seed=3)
    np.testing.assert_array_equal(again.episodes[0].actions, demos.episodes[0].actions)
    assert again.episodes[0].frames is None


def test_collect_input_errors():
    from modem.demos.sources import collect

    with pytest.raises(ModemUserError, match="source=expert is for adroit"):
        collect("mw-reach", source="expert")
    with pytest.raises(ModemUserError, match="source=human is for adroit-door"):
        collect("adroit-pen", source="human")
    with pytest.raises(ModemUserError, match="source='magic' is not allowed"):
        collect("mw-reach", source="magic")
    with pytest.raises(ModemUserError, match="needs the trainer"):
        collect("mw-reach", source="checkpoint")
    with pytest.raises(ModemUserError, match="n=0"):
        collect("mw-reach", n=0)


@needs_hand_dapg
def test_adroit_expert_source(tmp_path):
    from modem.demos.sources import collect

    demos = collect("adroit-pen", n=1, source="expert", image_size=16, data=DATA)
    assert demos.episodes[0].succeeded and len(demos.episodes[0]) == 50
    assert check_file(save_demos(demos, tmp_path / "pen.hdf5")) == []


@needs_hand_dapg
def test_adroit_human_source_replays_close_to_the_recording(tmp_path):
    from modem.demos.sources import collect

    demos = collect("adroit-door", n=1, source="human", image_size=16, data=DATA)
    ep = demos.episodes[0]
    assert ep.succeeded and len(ep) == 100 and ep.frames.shape == (101, 3, 16, 16)
    assert ep.info["door_hinge_max_abs_dev"] < 0.05
    assert demos.info["successes"] >= 5  # enough for the default n=5
    assert check_file(save_demos(demos, tmp_path / "door.hdf5")) == []


def test_mpc_source_beats_random_actions():
    from modem.demos.mpc import collect_mpc
    from modem.envs import make_env

    demos = collect_mpc(
        "walker-run", n=1, image_size=None, episode_length=15, samples=32, horizon=4
    )
    env = make_env("walker-run", obs="state", episode_length=15)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    random_return = sum(env.step(rng.uniform(-1, 1, 6).astype(np.float32))[1] for _ in range(15))
    assert demos.info["returns"][0] > random_return + 1.0
    assert demos.episodes[0].frames is None and len(demos.episodes[0]) == 15


def test_cli_collect_show(tmp_path, capsys):
    out = tmp_path / "reach.hdf5"
    assert main(["demos", "collect", "task=mw-reach", "n=1", "image_size=16", f"out={out}"]) == 0
    text = capsys.readouterr().out
    assert "success 1/1" in text and "saved" in text and "success rate" in text
    assert main(["demos", "show", str(out), f"out={tmp_path / 'sheet.png'}", "columns=4"]) == 0
    assert iio.imread(tmp_path / "sheet.png").shape == (16, 64, 3)
    assert main(["demos", "check", str(out)]) == 0
    assert main(["demos", "collect", "task=mw-reach", "n=many"]) == 2
    assert main(["demos", "show"]) == 2
    assert main(["demos", "frobnicate"]) == 2


class StopAfter:
    """An ``on_episode`` that keeps the set so far where a collection would, then stops the
    collection after ``episodes`` episodes as a kill would."""

    def __init__(self, path: Path, episodes: int) -> None:
        self.path, self.episodes = path, episodes

    def __call__(self, so_far: DemoSet) -> None:
        save_demos(so_far, self.path)
        if len(so_far.episodes) >= self.episodes:
            raise KeyboardInterrupt


def same_episodes(a: DemoSet, b: DemoSet) -> bool:
    return len(a.episodes) == len(b.episodes) and all(
        x.seed == y.seed
        and np.array_equal(x.actions, y.actions)
        and np.array_equal(x.states, y.states)
        for x, y in zip(a.episodes, b.episodes, strict=True)
    )


@pytest.mark.parametrize(
    "task, source, kwargs",
    [
        ("mw-reach", "scripted", {}),
        ("walker-run", "mpc", dict(episode_length=6, samples=16, horizon=3, iterations=2)),
    ],
)
def test_a_stopped_collection_continues_where_it_stopped(tmp_path, task, source, kwargs):
    from modem.demos.partial import collect_resumable, partial_path
    from modem.demos.sources import collect

    whole = collect(task, n=3, source=source, image_size=None, **kwargs)
    out = tmp_path / "set.hdf5"
    partial = partial_path(out)
    with pytest.raises(KeyboardInterrupt):
        collect(task, n=3, source=source, image_size=None, on_episode=StopAfter(partial, 2),
                **kwargs)  # fmt: skip
    assert len(load_demos(partial).episodes) == 2 and not out.exists()
    said: list[str] = []
    demos = collect_resumable(task, out, n=3, source=source, image_size=None, log=said.append,
                              **kwargs)  # fmt: skip
    assert "continuing from the 2 episodes" in said[0]
    assert same_episodes(demos, whole) and same_episodes(load_demos(out), whole)
    assert not partial.exists()  # removed once the whole set is saved
    if source == "mpc":  # the planner's random state went on from the stop: same episodes
        assert demos.info["returns"] == whole.info["returns"]
        assert "mpc_rng_state" not in demos.info


def test_a_partial_set_of_other_settings_is_not_continued(tmp_path):
    from modem.demos.partial import collect_resumable, partial_path

    out = tmp_path / "set.hdf5"
    save_demos(synthetic_set(task="mw-assembly", episodes=1), partial_path(out))
    said: list[str] = []
    demos = collect_resumable("mw-reach", out, n=1, source="scripted", image_size=None,
                              log=said.append)  # fmt: skip
    assert "not this collection; collecting afresh" in said[0]
    assert demos.task == "mw-reach" and not partial_path(out).exists()
    partial_path(out).write_bytes(b"not hdf5")
    said.clear()
    collect_resumable("mw-reach", out, n=1, source="scripted", image_size=None, log=said.append)
    assert "unreadable" in said[0]
