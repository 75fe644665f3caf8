"""A run directory: resolved config, CSV logs, TensorBoard, atomic checkpoints.

::

    <run_dir>/config.yaml      the resolved TrainConfig (save_config / read_config)
    <run_dir>/train.csv        losses and speed, one row per logged step
    <run_dir>/eval.csv         step, env_step, phase, success, return (+ CI), per evaluation
    <run_dir>/tb/              TensorBoard events (when tensorboard is installed and on)
    <run_dir>/checkpoint.pt    the latest checkpoint (torch.save, loaded with weights_only=True)
    <run_dir>/replay_frames.npy  replay frames on disk (image runs), flushed at checkpoints
    <run_dir>/complete.json    written when the run is finished: its last step and evaluation
    <run_dir>/machine.json     where it ran: CPU, cores, torch threads, torch, device (one
                               record per machine it ran on, first the one of its phase 1)
    <run_dir>/lock             the lock a training process holds on the run (``run_lock``)

A finished run's results are its text files (``RESULT_FILES``): ``archive_run`` copies them
out, e.g. into a repository, and a run directory holding them and no checkpoint still counts
as finished (``modem train`` refuses to overwrite it; a sweep skips it).
"""

from __future__ import annotations

import csv
import json
import os
import platform
import shutil
import socket
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from modem.errors import ModemUserError

if TYPE_CHECKING:
    from modem.config.train import TrainConfig


LOCK_FILE = "lock"


@contextmanager
def run_lock(run_dir: Path) -> Iterator[None]:
    """Hold the run directory for one writer: an advisory lock (``fcntl.flock``) on
    ``run_dir/lock``, with the holder's host, pid and start time written in it, for as long as
    the context lasts. A second training process on the same directory (a resume while the run
    trains, a sweep launched twice, a requeued job whose first instance still runs) stops with
    the holder named. The OS releases the lock when its holder's process ends, killed or not,
    so a stale lock file is simply taken over. Readers (``modem eval``, ``modem report``) take
    no lock. Where the OS has no ``fcntl`` (Windows) nothing is locked."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover
        yield
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "unknown"
            raise ModemUserError(
                f"{run_dir} is being written by another training process ({holder}); wait for "
                "it to end or stop it (its lock goes with its process), then resume"
            ) from None
        started = time.strftime("%Y-%m-%d %H:%M:%S")
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"host {socket.gethostname()}, pid {os.getpid()}, since {started}\n"
                  .encode(), 0)  # fmt: skip
        yield
    finally:
        os.close(fd)  # releases the lock; the file stays (the next holder overwrites it)


def free_space(path: Path) -> int | None:
    """Bytes free to this user on the filesystem holding ``path`` (None where unknown)."""
    try:
        st = os.statvfs(path if path.is_dir() else path.parent)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


def _size(n: int | None) -> str:
    if n is None:
        return "unknown"
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if n < 1024 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024  # type: ignore[assignment]
    return f"{n} B"  # pragma: no cover


def write_failed(path: Path, exc: BaseException) -> ModemUserError:
    """The one-line error of a write that failed (a full disk, a file-size limit, a quota):
    which file, the OS's reason and the free space left, and what to do."""
    reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
    code = f"[Errno {exc.errno}] " if isinstance(exc, OSError) and exc.errno else ""
    return ModemUserError(
        f"could not write {path}: {code}{reason} ({_size(free_space(path))} free there); the "
        "run stopped with its last good checkpoint and logs consistent with it: make room, "
        f"then continue it with resume={path.parent}"
    )


def warn_if_short_of_space(path: Path, needed: int, log) -> None:
    """Warn (``log``) when the filesystem of ``path`` has less than ``needed`` bytes free, before
    a large write (a checkpoint, the replay's frames)."""
    free = free_space(path)
    if free is not None and free < needed:
        log(f"warning: {_size(free)} free for {path}, which needs about {_size(needed)}: the "
            "write may fail (the run would stop with its last checkpoint kept)")  # fmt: skip


class CsvLog:
    """Append-only CSV; a row with new keys widens the header (the file is rewritten once). A
    write that fails (a full disk) leaves the file as it was and raises ``write_failed``."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.columns: list[str] = []
        if path.exists() and path.stat().st_size:
            with path.open() as f:
                self.columns = next(csv.reader(f), [])

    def _rewrite(self, rows: list[dict[str, Any]]) -> None:
        tmp = self.path.with_suffix(".tmp")
        try:
            with tmp.open("w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=self.columns, extrasaction="ignore")
                writer.writeheader()
                writer.writerows(rows)
            tmp.replace(self.path)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise write_failed(self.path, exc) from None

    def write(self, row: dict[str, Any]) -> None:
        new_keys = [k for k in row if k not in self.columns]
        if new_keys:
            old_rows = self.rows()
            columns = self.columns
            self.columns = self.columns + new_keys
            try:
                self._rewrite(old_rows)
            except ModemUserError:
                self.columns = columns
                raise
        size = self.path.stat().st_size if self.path.exists() else 0
        try:
            with self.path.open("a", newline="") as f:
                csv.DictWriter(f, fieldnames=self.columns, extrasaction="ignore").writerow(row)
        except OSError as exc:  # a part of the row may be on disk: cut it off
            with suppress(OSError):
                os.truncate(self.path, size)
            raise write_failed(self.path, exc) from None

    def rows(self) -> list[dict[str, str]]:
        if not self.path.exists():
            return []
        with self.path.open() as f:
            return list(csv.DictReader(f))

    def truncate_after(self, step: int, *, drop=None) -> int:
        """Drop rows whose ``step`` is beyond ``step`` (redone after a resume), and rows for which
        ``drop(row)`` is true; returns how many were dropped."""
        rows = self.rows()
        keep = [r for r in rows if int(float(r["step"])) <= step and not (drop and drop(r))]
        if len(keep) != len(rows):
            self._rewrite(keep)
        return len(rows) - len(keep)


class RunLog:
    def __init__(self, run_dir: Path, *, tensorboard: bool, wandb: bool, config: dict) -> None:
        self.dir = run_dir
        run_dir.mkdir(parents=True, exist_ok=True)
        self.train = CsvLog(run_dir / "train.csv")
        self.eval = CsvLog(run_dir / "eval.csv")
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(run_dir / "tb"))
            except ImportError:
                print("note: tensorboard is not installed; logging to CSV only")
        self.wandb = None
        if wandb:
            try:
                import wandb as wandb_module

                self.wandb = wandb_module.init(
                    project="modem", dir=str(run_dir), config=config, name=run_dir.name
                )
            except ImportError:
                print("note: wandb is not installed; logging to CSV only")

    def log(self, kind: str, row: dict[str, Any]) -> None:
        (self.train if kind == "train" else self.eval).write(row)
        step = int(row["step"])
        numeric = {k: v for k, v in row.items() if isinstance(v, (int, float)) and k != "step"}
        if self.tb is not None:
            for key, value in numeric.items():
                self.tb.add_scalar(f"{kind}/{key}", value, step)
            self.tb.flush()
        if self.wandb is not None:
            self.wandb.log({f"{kind}/{k}": v for k, v in numeric.items()}, step=step)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()


class _WriteRecorder:
    """A binary file for ``torch.save`` that keeps the OS error of a failed write (torch's zip
    writer reports it as "unexpected pos ...")."""

    def __init__(self, f) -> None:
        self.f = f
        self.error: OSError | None = None

    def write(self, data) -> int:
        try:
            return self.f.write(data)
        except OSError as exc:
            self.error = exc
            raise

    def flush(self) -> None:
        self.f.flush()


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Write atomically: a temporary file, fsync, then rename over the old checkpoint. A failed
    write (a full disk) removes the temporary file, keeps the old checkpoint and raises
    ``write_failed``; with less free space than the last checkpoint's size, a warning first."""
    if path.exists():
        warn_if_short_of_space(path, 2 * path.stat().st_size, print)
    tmp = path.with_name(path.name + ".tmp")
    recorder = None
    try:
        with tmp.open("wb") as f:
            recorder = _WriteRecorder(f)
            torch.save(state, recorder)
            f.flush()
            os.fsync(f.fileno())
        tmp.replace(path)
    except (OSError, RuntimeError) as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, RuntimeError) and (recorder is None or recorder.error is None):
            raise  # not a write that failed
        raise write_failed(path, recorder.error if recorder and recorder.error else exc) from None


def load_checkpoint(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ModemUserError(f"no checkpoint at {path}")
    try:
        return torch.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:  # torch raises several types for a corrupt or foreign file
        raise ModemUserError(f"{path}: cannot be read as a modem checkpoint ({exc})") from None


def default_run_dir(task: str, algo: str, seed: int) -> Path:
    return Path("runs") / task / algo / f"{seed}-{time.strftime('%Y%m%d-%H%M%S')}"


def save_config(cfg: TrainConfig, run_dir: Path) -> None:
    """The run's resolved config as ``run_dir/config.yaml``, written atomically: a sweep's
    other seeds read it (``modem.sweep.check_same_method``) while this run may be starting, and
    a half-written file would read as the defaults."""
    from omegaconf import OmegaConf

    from modem.config.train import to_dict

    run_dir.mkdir(parents=True, exist_ok=True)
    tmp = run_dir / "config.yaml.tmp"
    OmegaConf.save(OmegaConf.create(to_dict(cfg)), tmp)
    tmp.replace(run_dir / "config.yaml")


def run_reward_type(cfg: TrainConfig) -> str:
    """The reward a run learns from: ``reward``, else the algo's (dapg: dense), else the
    suite's default (sparse for Meta-World and Adroit, dense otherwise)."""
    from modem.config.train import env_reward
    from modem.envs.registry import suite_reward_type

    return env_reward(cfg) or suite_reward_type(cfg.task)


def saved_config(run_dir: Path) -> dict[str, Any]:
    """A run directory's config.yaml as it was saved (a plain dict)."""
    from omegaconf import OmegaConf

    path = run_dir / "config.yaml"
    if not path.is_file():
        raise ModemUserError(f"{run_dir} is not a run directory (no config.yaml)")
    return OmegaConf.to_container(OmegaConf.load(path), resolve=True)


def read_config(run_dir: Path, retired: str = "refuse") -> TrainConfig:
    """The config a run directory was started with (older layouts are mapped by from_dict;
    ``retired="drop"`` reads a run that used a retired setting, for looking at it)."""
    from modem.config.train import from_dict

    return from_dict(saved_config(run_dir), retired)


def read_config_to_look_at(
    run_dir: Path, log: Callable[[str], None], looked_at: str
) -> tuple[TrainConfig, list[str]]:
    """The config of a run that is only looked at (``modem eval``, ``modem diagnose``: never
    run again) and the retired settings it used, dropped, with a note saying so
    (``looked_at``: "evaluated", "diagnosed")."""
    from modem.config.retired import used_retired
    from modem.config.train import from_dict

    saved = saved_config(run_dir)
    retired = used_retired(saved)
    if retired:
        log(f"note: {run_dir} used {', '.join(retired)}, retired since (modem.config.retired): "
            f"it is {looked_at} as the same method without them")  # fmt: skip
    return from_dict(saved, retired="drop"), retired


COMPLETE_FILE = "complete.json"
MACHINE_FILE = "machine.json"
# what a finished run's results are: enough for `modem report`, without the checkpoint
RESULT_FILES = ("config.yaml", "eval.csv", "train.csv", COMPLETE_FILE, MACHINE_FILE)


def _cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and ":" in line:
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def machine_record(device: torch.device) -> dict[str, Any]:
    """What a run's numbers depend on beyond its config: the same run on another CPU, with
    another torch or another thread count, may round differently and so train differently
    (its BC policy included)."""
    gpu = torch.cuda.get_device_name(device) if device.type == "cuda" else None
    return {"cpu": _cpu_model(), "cores": os.cpu_count(), "threads": torch.get_num_threads(),
            "torch": torch.__version__, "device": gpu or device.type}  # fmt: skip


def machine_label(record: dict[str, Any]) -> str:
    """One line for a machine record, e.g. 'AMD EPYC, 2 cores, 1 thread, torch 2.13.0+cpu'."""
    threads = record.get("threads")
    plural = "s" if threads != 1 else ""
    parts = [str(record.get("cpu", "unknown CPU")), f"{record.get('cores')} cores",
             f"{threads} thread{plural}", f"torch {record.get('torch')}"]  # fmt: skip
    if record.get("device") not in (None, "cpu"):
        parts.append(str(record["device"]))
    return ", ".join(parts)


def _write_json_atomic(path: Path, obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` through a temporary file, so that a crash leaves the old
    file or the new one, never half of one (values JSON cannot hold are written as strings)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=str) + "\n")
    tmp.replace(path)


def record_machine(run_dir: Path, record: dict[str, Any]) -> None:
    """Add ``record`` to ``run_dir/machine.json`` unless it is the last one there (a run resumed
    on the machine it ran on adds nothing); written atomically."""
    records = read_machines(run_dir)
    if records and records[-1] == record:
        return
    _write_json_atomic(run_dir / MACHINE_FILE, {"machines": [*records, record]})


def read_machines(run_dir: Path) -> list[dict[str, Any]]:
    """The machines a run ran on, in order (empty for runs made before runs recorded them, or
    an unreadable file)."""
    path = run_dir / MACHINE_FILE
    try:
        machines = json.loads(path.read_text()).get("machines", [])
    except (OSError, ValueError, AttributeError):
        return []
    return [m for m in machines if isinstance(m, dict)] if isinstance(machines, list) else []


def mark_complete(run_dir: Path, step: int, last_eval: dict[str, Any]) -> None:
    """Record that the run in ``run_dir`` is finished (written last, atomically)."""
    record = {"complete": True, "step": int(step), "last_eval": last_eval}
    _write_json_atomic(run_dir / COMPLETE_FILE, record)


def read_complete(run_dir: Path) -> dict[str, Any] | None:
    """The completion record of a finished run, or None (unfinished, or not a run)."""
    path = run_dir / COMPLETE_FILE
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) and record.get("complete") is True else None


def archive_run(run_dir: Path, dest: Path) -> list[Path]:
    """Copy a finished run's result files (``RESULT_FILES``) into ``dest``; returns them.
    Raises ModemUserError for a run that is not finished (its results would be partial)."""
    if read_complete(run_dir) is None:
        raise ModemUserError(f"{run_dir} is not a finished run (no {COMPLETE_FILE})")
    dest.mkdir(parents=True, exist_ok=True)
    copied = []
    for name in RESULT_FILES:
        if (run_dir / name).is_file():
            shutil.copy2(run_dir / name, dest / name)
            copied.append(dest / name)
    return copied
