"""Output files: where a bake may write, and writing a run's files all together or not at all.

Rules (docs/input-errors.md lists the messages):

- An output is a regular file. A device node, FIFO, socket or folder at the path is
  refused, as is a path that names the input stage, a layer the stage is composed of
  (checked when writing, once the stage has been read), or another output of the same
  run (compared after following symlinks, and by inode for hard links).
- A symlink is followed: its target is replaced, atomically, in the target's folder,
  and the link stays a link. A dangling link creates its target.
- An existing read-only file (no write permission for this user, or no write bit at
  all) is refused rather than replaced: the mode is how its owner said "keep this".
- Each file is written to a temporary ``.NAME.XXXXXXXX.tmp`` in the folder of the file
  it replaces (so the rename cannot cross a filesystem), and :class:`OutputTransaction`
  renames all of a run's temporaries into place only once every one is written. Any
  failure, or a signal, before that removes the temporaries and leaves the previous
  files as they were. The renames themselves run with SIGINT, SIGTERM and SIGHUP held
  back; should one rename fail, the files already renamed get their previous version
  back (kept as a hard link while committing) or, where there was none, are removed.
- A replaced file keeps its permission bits; a new file gets 0666 less the umask.
"""

import errno
import os
import secrets
import signal
import stat
import threading
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from .errors import WarpradError

HELD_SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name))


@dataclass(frozen=True)
class OutputTarget:
    path: Path  # as the caller named it (used in messages)
    real: Path  # the file that is written: symlinks followed
    label: str  # what it is, for messages: "output", "preview", "form factors"


def check_output(path, label: str = "output") -> OutputTarget:
    """Refuse a path a regular file cannot be written to, before any work is done for it."""
    path = Path(path)
    real = Path(os.path.realpath(path))
    folder = real.parent
    if not folder.is_dir():
        raise WarpradError(path, f"{label} folder does not exist")
    try:
        st = os.stat(real)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise WarpradError(path, f"cannot write: {exc.strerror}") from None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise WarpradError(path, f"{label} path is a folder")
        if not stat.S_ISREG(st.st_mode):
            raise WarpradError(
                path, f"{label} path is a {_kind(st.st_mode)}, not a regular file; warprad writes only regular files"
            )
        if not st.st_mode & 0o222 or not os.access(real, os.W_OK):
            raise WarpradError(
                path,
                f"{label} file is read-only (mode {stat.S_IMODE(st.st_mode):04o}); "
                "make it writable or remove it to have it replaced",
            )
    _probe_folder(path, folder)
    return OutputTarget(path, real, label)


def check_outputs(outputs: dict, source=None, input_layers=()) -> dict:
    """``{label: path or None}`` -> ``{label: OutputTarget}``; also refuses outputs that are the
    input ``source``, a layer the stage is composed of (``input_layers``: sublayers, references,
    payloads), or each other (same file after symlinks, or the same inode)."""
    targets = {label: check_output(path, label) for label, path in outputs.items() if path is not None}
    seen = []
    if source is not None and Path(source).exists():
        seen.append(("input", Path(os.path.realpath(source))))
    seen += [("layer", Path(os.path.realpath(layer))) for layer in input_layers if layer and Path(layer).exists()]
    for label, target in targets.items():
        for other_label, other in seen:
            if _same_file(target.real, other):
                if other_label == "input":
                    raise WarpradError(target.path, f"{label} path is the input file; choose another path")
                if other_label == "layer":
                    raise WarpradError(
                        target.path, f"{label} path is a layer the input stage is composed of; choose another path"
                    )
                raise WarpradError(
                    target.path, f"{label} path is the same file as the {other_label} path; give them different paths"
                )
        seen.append((label, target.real))
    return targets


def write_atomic(path, write, label: str = "output"):
    """Write one file whole or not at all: ``write(binary file object)`` fills a temporary, renamed into place."""
    with OutputTransaction() as transaction:
        transaction.add(check_output(path, label), write)
        transaction.commit()


class OutputTransaction:
    """Files staged as temporaries beside their targets and renamed into place together by :meth:`commit`.

    Used as a context manager: leaving it without a commit (an error, KeyboardInterrupt,
    a signal turned into an exception) removes every temporary.
    """

    def __init__(self):
        self._staged: list[tuple[str, OutputTarget]] = []
        self._committed = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if not self._committed:
            with held_signals():
                self._remove_temporaries()
        return False

    def add(self, target, write):
        """Write one file's temporary now (``write(binary file object)``); it replaces the target at commit."""
        if not isinstance(target, OutputTarget):
            target = check_output(target)
        tmp = str(target.real.parent / f".{target.real.name}.{secrets.token_hex(4)}.tmp")
        self._staged.append((tmp, target))  # before it exists: an interrupt from here on removes it
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "wb") as f:
                write(f)
                f.flush()
                os.fsync(f.fileno())
            os.chmod(tmp, _mode_for(target.real))
        except OSError as exc:
            raise WarpradError(target.path, f"cannot write: {exc.strerror or exc}") from None

    def commit(self):
        """Rename every temporary onto its target; on a failed rename put back what was there.

        A signal held back during the renames is raised once they are done, marked
        ``outputs_written = True`` so the caller can say that the outputs are in place.
        """
        try:
            self._rename_all()
        except KeyboardInterrupt as exc:
            exc.outputs_written = self._committed
            raise

    def _rename_all(self):
        with held_signals():
            previous = {}  # target -> (it existed, a hard link to its old version or None)
            try:
                for _, target in self._staged:
                    previous[target.real] = (target.real.exists(), _hard_link_backup(target.real))
                done = []
                for tmp, target in self._staged:
                    try:
                        os.replace(tmp, target.real)
                    except OSError as exc:
                        _roll_back(done, previous)
                        raise WarpradError(target.path, f"cannot write: {exc.strerror}") from None
                    done.append(target.real)
                self._committed = True
            finally:
                for _, backup in previous.values():
                    if backup is not None and os.path.lexists(backup):
                        os.unlink(backup)
                self._remove_temporaries()

    def _remove_temporaries(self):
        for tmp, _ in self._staged:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
        self._staged = []


@contextmanager
def held_signals():
    """Hold SIGINT, SIGTERM and SIGHUP back while the body runs (renames, clean-up), then act on the first.

    Only the main thread can set handlers; elsewhere the body runs as is.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending, previous = [], {}
    for signum in HELD_SIGNALS:
        previous[signum] = signal.signal(signum, lambda number, frame: pending.append(number))
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)
        if pending:
            handler = previous[pending[0]]
            if callable(handler):
                handler(pending[0], None)
            elif handler in (signal.SIG_DFL, None):
                signal.raise_signal(pending[0])


def _roll_back(done, previous):
    """Put back the old version of each target already renamed onto (remove it where there was none)."""
    for real in done:
        existed, backup = previous[real]
        try:
            if backup is not None:
                os.replace(backup, real)
            elif not existed:
                os.unlink(real)
        except OSError:
            pass


def _hard_link_backup(real: Path):
    """A hard link to the current target (restored if a later rename fails), or None."""
    if not real.exists():
        return None
    backup = str(real.parent / f".{real.name}.{secrets.token_hex(4)}.bak.tmp")
    try:
        os.link(real, backup)
    except OSError:  # a filesystem without hard links: the rename is still atomic per file
        return None
    return backup


def _mode_for(real: Path) -> int:
    try:
        return stat.S_IMODE(os.stat(real).st_mode)
    except OSError:
        return 0o666 & ~_umask()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _probe_folder(path, folder: Path):
    """Create and remove a temporary where the output's temporary will go: find out now that it cannot be written."""
    probe = folder / f".warprad-probe.{secrets.token_hex(4)}.tmp"
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        os.unlink(probe)
    except OSError as exc:
        if exc.errno == errno.EEXIST:
            return
        raise WarpradError(path, f"cannot write: {exc.strerror}") from None


def _same_file(a: Path, b: Path) -> bool:
    if os.path.normcase(a) == os.path.normcase(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISCHR, "character device"),
        (stat.S_ISBLK, "block device"),
        (stat.S_ISFIFO, "FIFO"),
        (stat.S_ISSOCK, "socket"),
    ):
        if test(mode):
            return name
    return "special file"
