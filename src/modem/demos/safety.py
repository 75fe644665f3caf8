"""Checks on untrusted demo input made before anything it declares is allocated (issue 12).

An HDF5 dataset can declare any shape while storing almost nothing (unwritten chunks, or gzip
of zeros), and h5py allocates the declared shape when it is read. So before a dataset is read
we check that its shape is the one the file's own metadata implies, that it holds numbers
stored in this file (no external or virtual storage, no links elsewhere), and that the bytes it
declares are backed by bytes on disk at no more than deflate's maximum compression ratio
(1032:1). The same ratio bounds the entries of the zip-format ``.pt`` files of the reference
implementation, and what a whole read will allocate is compared with the memory available.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Any

from modem.errors import ModemUserError

# deflate cannot compress by more than 1032:1, lzf by less; SMALL_BYTES is headroom for the
# per-chunk overhead of tiny datasets.
MAX_COMPRESSION_RATIO = 1100
SMALL_BYTES = 1 << 16
# HDF5 filter ids that bound the compression ratio: deflate, shuffle, fletcher32, lzf
ALLOWED_FILTERS = {1: "gzip", 2: "shuffle", 3: "fletcher32", 32000: "lzf"}


def checked_dataset(
    group: Any,
    key: str,
    where: str,
    expected: tuple[int | None, ...] | None = None,
    why: str = "",
    *,
    rows: tuple[int, ...] | None = None,
    strings: bool = False,
) -> Any:
    """``group[key]`` once it is known to be readable without allocating more than its file
    backs; else :class:`ModemUserError` in one line naming ``where`` (file and episode) and
    ``key``. Nothing is read.

    ``expected``: the shape it must have (None: any size in that dimension); ``why``: where
    that shape comes from (e.g. "num_samples=100 and action_dim=4"); ``rows``: the allowed
    lengths of its first dimension (other dimensions free); ``strings``: also accept strings.
    """
    import h5py

    link = group.get(key, getlink=True)
    if link is not None and not isinstance(link, h5py.HardLink):
        raise ModemUserError(f"{where}: {key} is a link to elsewhere; refusing to follow it")
    ds = group[key]
    if not isinstance(ds, h5py.Dataset):
        raise ModemUserError(f"{where}: {key} is a {type(ds).__name__}, expected a dataset")
    if ds.shape is None:
        raise ModemUserError(f"{where}: {key} is an empty (null) dataset")
    shape = tuple(int(n) for n in ds.shape)
    because = f" from {why}" if why else ""
    if expected is not None and (
        len(shape) != len(expected)
        or any(e is not None and s != e for s, e in zip(shape, expected, strict=True))
    ):
        shown = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ")"
        raise ModemUserError(
            f"{where}: {key} has shape {shape}, expected {shown}{because}; "
            "refusing to read it (the file is damaged or was not written by modem)"
        )
    if rows is not None and (not shape or shape[0] not in rows):
        shown = " or ".join(str(r) for r in rows)
        raise ModemUserError(
            f"{where}: {key} has shape {shape}, expected {shown} rows{because}; "
            "refusing to read it (the file is damaged)"
        )
    kinds = "biufSO" if strings else "biuf"
    if ds.dtype.kind not in kinds or (ds.dtype.kind in "biuf" and ds.dtype.itemsize > 8):
        raise ModemUserError(f"{where}: {key} has dtype {ds.dtype}, expected numbers or bools")
    if ds.dtype.kind == "O" and h5py.check_string_dtype(ds.dtype) is None:
        raise ModemUserError(f"{where}: {key} has dtype {ds.dtype}, expected numbers or strings")
    if ds.is_virtual or ds.external:
        raise ModemUserError(f"{where}: {key} is stored outside this file; refusing to read it")
    plist = ds.id.get_create_plist()
    compressed = False
    for i in range(plist.get_nfilters()):
        code = plist.get_filter(i)[0]
        if code not in ALLOWED_FILTERS:
            raise ModemUserError(
                f"{where}: {key} uses HDF5 filter {code}; only gzip, lzf, shuffle and "
                "fletcher32 are read"
            )
        compressed |= ALLOWED_FILTERS[code] in ("gzip", "lzf")
    declared = ds.size * ds.dtype.itemsize  # variable-length strings: their pointers
    stored = ds.id.get_storage_size()
    if declared > (MAX_COMPRESSION_RATIO if compressed else 1) * stored + SMALL_BYTES:
        raise ModemUserError(
            f"{where}: {key} declares shape {shape} ({declared / 2**20:.0f} MiB) but stores "
            f"{stored} bytes; refusing to read it (the file is damaged or crafted)"
        )
    return ds


def check_zip_sizes(path: Path, what: str) -> None:
    """Refuse a zip (e.g. a torch ``.pt``) whose entries expand beyond deflate's maximum."""
    try:
        with zipfile.ZipFile(path) as archive:
            infos = archive.infolist()
    except (zipfile.BadZipFile, OSError) as exc:
        raise ModemUserError(
            f"{path}: not a zip-format {what} ({exc}); re-save it with torch.save (torch >= 1.6)"
        ) from None
    for info in infos:
        if info.file_size > MAX_COMPRESSION_RATIO * info.compress_size + SMALL_BYTES:
            raise ModemUserError(
                f"{path}: entry {info.filename} declares {info.file_size} bytes but stores "
                f"{info.compress_size}; refusing to read it (the file is damaged or crafted)"
            )


def available_memory() -> int | None:
    """Bytes of memory available now (Linux MemAvailable), or None where it is not known."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def check_memory(nbytes: int, what: str) -> None:
    """Refuse to read ``what`` when it would take more memory than is available."""
    free = available_memory()
    if free is not None and nbytes > free:
        raise ModemUserError(
            f"{what} would take {nbytes / 2**30:.1f} GiB in memory, more than the "
            f"{free / 2**30:.1f} GiB available; read fewer episodes (max_episodes) or smaller "
            "frames, or use a machine with more memory"
        )
