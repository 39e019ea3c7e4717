"""Output folders that cannot be written are refused at once, with the file in the way named."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from service.output_folder import OutputPathError, output_folder


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "crashcast", *args], capture_output=True, text=True, timeout=600)


def test_output_folder_creates_missing_parents_and_names_a_file_in_the_way(tmp_path: Path) -> None:
    deep = tmp_path / "a" / "b"
    assert output_folder(deep) == deep and deep.is_dir()
    assert output_folder(deep) == deep  # an existing folder is fine
    blocker = tmp_path / "file"
    blocker.write_text("keep me")
    for path in (blocker, blocker / "sub" / "deeper"):
        with pytest.raises(OutputPathError, match=f"cannot write the plots into {path}: {blocker} is a file"):
            output_folder(path, "the plots")
    assert blocker.read_text() == "keep me"


def test_commands_refuse_an_output_folder_under_a_file(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("keep me")
    scene = tmp_path / "scene"
    ok = _cli("synth", "steady", "--out", str(scene), "--duration", "1", "--width", "192", "--height", "108", "--quiet")
    assert ok.returncode == 0, ok.stderr
    analysis = tmp_path / "analysis"
    video, cal = str(scene / "video.mp4"), str(scene / "calibration.json")
    ok = _cli("analyze", video, "-c", cal, "-o", str(analysis), "-q")
    assert ok.returncode == 0, ok.stderr
    runs = {
        "synth": ("synth", "steady", "--out", str(blocker / "s"), "--duration", "1", "--quiet"),
        "synth-suite": ("synth-suite", "--out", str(blocker / "s"), "--quiet"),
        "eval --plots": ("eval", str(scene), str(analysis), "--plots", str(blocker / "p")),
        "analyze --out": ("analyze", video, "-c", cal, "-o", str(blocker)),
    }
    for name, args in runs.items():
        res = _cli(*args)
        assert res.returncode == 2, (name, res.stderr)
        assert f"{blocker} is a file" in res.stderr and "Traceback" not in res.stderr, (name, res.stderr)
    assert blocker.read_text() == "keep me"
    assert not (analysis / "eval.json").exists()  # the refused eval scored nothing
