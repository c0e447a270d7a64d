"""Output files: checked before a bake, and each written whole or not at all."""

import os
import tempfile
from pathlib import Path

from .errors import WarpradError


def check_output_path(output_path, source_path):
    """Refuse, before any work, an output path that is the input, a folder, or in a folder that cannot be written."""
    out = Path(output_path)
    if source_path and out.resolve() == Path(source_path).resolve():
        raise WarpradError(out, "output path is the input file; choose another -o")
    folder = out.resolve().parent
    if not folder.is_dir():
        raise WarpradError(out, "output folder does not exist")
    if out.is_dir():
        raise WarpradError(out, "output path is a folder")
    try:  # find out before the bake, not after it, that nothing can be written here
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise WarpradError(out, f"cannot write: {exc.strerror}") from None


def write_atomic(path, write):
    """Write a file whole or not at all: ``write(f)`` fills a temporary file beside ``path``
    (binary), which is then given the usual file mode and renamed over ``path``."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.resolve().parent)
    except OSError as exc:
        raise WarpradError(path, f"cannot write: {exc.strerror}") from None
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual file mode
        os.replace(tmp, path)
    except OSError as exc:
        raise WarpradError(path, f"cannot write: {exc.strerror}") from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
