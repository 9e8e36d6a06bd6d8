"""recipes/gpu_comparison.sh's checkpoint round trip: the device machine returns files of at most 16 MiB, so `pack`
splits the runs' checkpoints into 15-MiB parts and `unpack` rebuilds the run folders from them and `collect`'s
archive on a fresh machine, byte for byte."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "recipes" / "gpu_comparison.sh"


def _phase(root: Path, *args: str, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(root / "recipes" / SCRIPT.name), *args], capture_output=True, text=True,
                          env={**os.environ, "OUT": str(out)}, check=True)


@pytest.mark.slow
def test_pack_splits_checkpoints_into_parts_that_unpack_rebuilds(tmp_path):
    root = tmp_path / "repo"
    (root / "recipes").mkdir(parents=True)
    shutil.copy(SCRIPT, root / "recipes" / SCRIPT.name)
    run = root / "runs" / "gpu" / "cart_stem_contact" / "sac-sb3" / "stack_0x5" / "train_sac" / "20261223-000000"
    run.mkdir(parents=True)
    checkpoint = os.urandom(20 * 2**20)  # incompressible: two parts
    (run / "checkpoint.pt").write_bytes(checkpoint)
    (run / "config.json").write_text('{"seed": 0}')
    out = tmp_path / "out"
    _phase(root, "collect", out=out)
    _phase(root, "pack", out=out)
    parts = sorted(out.glob("checkpoints.tgz.part-*"))
    assert len(parts) == 2 and all(part.stat().st_size <= 15 * 2**20 for part in parts)

    shutil.rmtree(root / "runs")
    result = _phase(root, "unpack", str(out), out=out)
    assert "checkpoints unpacked: 1" in result.stdout
    assert (run / "checkpoint.pt").read_bytes() == checkpoint
    assert (run / "config.json").read_text() == '{"seed": 0}'
