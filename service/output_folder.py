"""Output folders the commands write into: created when missing, or a clear error before any work."""

from __future__ import annotations

from pathlib import Path


class OutputPathError(OSError):
    """Outputs cannot be written where they were asked for: the folder cannot be created, or the file opened."""


def _why_not(folder: Path, err: OSError) -> str:
    # mkdir under a file says only "File exists" or "Not a directory": name the file in the way.
    for p in (folder, *folder.parents):
        if p.is_file():
            return f"{p} is a file"
    return err.strerror or str(err)


def output_folder(path: str | Path, what: str = "the outputs") -> Path:
    """``path`` as a folder that exists (created with its parents when missing), else OutputPathError.

    ``what`` names the outputs in the message, e.g. "the annotated video x.mp4".
    """
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputPathError(
            f"cannot write {what} into {out}: {_why_not(out, err)}; expected a folder that exists or can be created"
        ) from None
    return out
