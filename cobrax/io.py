"""Atomic output writers: a killed job never leaves a file that looks complete."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile

import numpy as np


@contextlib.contextmanager
def atomic_path(path: str, suffix: str = ""):
    """Yield a temporary path in the target's directory; rename onto ``path`` on success."""
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=suffix or os.path.basename(path))
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, file_mode())  # mkstemp makes 0600; give the usual file mode
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


class OutputError(ValueError):
    """An output location that cannot be written (the CLI exits with status 2)."""


def _probe(folder: str) -> None:
    fd, probe = tempfile.mkstemp(dir=folder, prefix=".tmp-probe-")
    os.close(fd)
    os.unlink(probe)


def _nearest_existing(path: str) -> str:
    """``path`` if it exists, else its nearest existing ancestor."""
    d = os.path.abspath(path)
    while not os.path.exists(d):
        d = os.path.dirname(d)
    return d


def _file_above(path: str) -> str | None:
    """The nearest existing ancestor of ``path`` when it is not a folder (else None)."""
    d = os.path.dirname(os.path.abspath(path))
    while not os.path.exists(d):
        d = os.path.dirname(d)
    return None if os.path.isdir(d) else d


def check_out_dir(path: str, clear: tuple[str, ...] = ()) -> None:
    """Before any work: make sure folder ``path`` can take outputs (a probe file written and
    removed in it, or, where it does not exist yet, in its nearest existing ancestor: nothing is
    created, so a run refused later for another reason leaves no folder behind) and remove the
    files ``clear`` an earlier run left there, e.g. ``summary.json``, whose presence marks a
    complete run, so a rerun that dies midway never leaves the old one beside its new files.

    Raises:
        OutputError: naming ``path`` (an existing file, a read-only or unreachable folder).
    """
    if os.path.exists(path) and not os.path.isdir(path):
        raise OutputError(f"output folder {path}: exists and is not a folder")
    above = _file_above(path)
    if above is not None:
        raise OutputError(f"output folder {path}: cannot write there: {above} is a file")
    try:
        _probe(_nearest_existing(path))
        for name in clear:
            f = os.path.join(path, name)
            if os.path.lexists(f):
                os.unlink(f)
    except OSError as e:
        raise OutputError(f"output folder {path}: cannot write there: {e.strerror}") from None


def check_out_file(path: str) -> None:
    """Before any work: make sure file ``path`` can be written (not a folder; its folder writable
    or, where missing, creatable: nothing is created here, :func:`make_parent` does it when the
    file is written). Raises :class:`OutputError` naming ``path``."""
    if os.path.isdir(path):
        raise OutputError(f"output file {path}: is a folder")
    above = _file_above(path)
    if above is not None:
        raise OutputError(f"output file {path}: cannot write there: {above} is a file")
    d = os.path.dirname(os.path.abspath(path))
    try:
        _probe(_nearest_existing(d))
    except OSError as e:
        raise OutputError(f"output file {path}: cannot write there: {e.strerror}") from None


def make_parent(path: str) -> None:
    """Create the folder of file ``path`` (and the folders above it) where missing: called when
    the file is written, after :func:`check_out_file` passed before the work."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)


def file_mode() -> int:
    """The mode a plain ``open(path, "w")`` gives a new file: 0o666 less the umask (0o644 under
    the usual 022), where :func:`tempfile.mkstemp` gives 0o600."""
    return 0o666 & ~_umask()


def _umask() -> int:
    """The process's umask, read without changing it where the system says it (Linux), since
    setting it to read it would leave other threads' new files without one meanwhile (orbax
    writes checkpoints from its own threads)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text(path: str, text: str) -> None:
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
        f.write(text)


def write_json(path: str, obj) -> None:
    with atomic_path(path, ".json") as tmp, open(tmp, "w") as f:
        json.dump(obj, f, indent=2, default=_json_default)
        f.write("\n")


def write_npz(path: str, **arrays) -> None:
    with atomic_path(path, ".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **{k: np.asarray(v) for k, v in arrays.items()})


def load_npz(path: str) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def write_csv(path: str, header: list[str], rows: np.ndarray, fmt: str = "%.9g") -> None:
    with atomic_path(path, ".csv") as tmp:
        np.savetxt(
            tmp, np.asarray(rows), delimiter=",", header=",".join(header), comments="", fmt=fmt
        )


def save_figure(fig, path: str) -> None:
    with atomic_path(path, ".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
