"""The layers contracts of pyproject.toml fail on a new import circle (checked on a copy
of the tree with one upward import injected; ``make test`` runs lint-imports on the real
tree)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
LINT = Path(sys.executable).with_name("lint-imports")


@pytest.mark.parametrize(
    ("module", "line", "contract"),
    [
        ("trms_hil/design/evaluate.py", "import trms_hil.design.analysis", "design toolchain"),
        ("trms_hil/design/baselines.py", "import trms_hil.design.moi", "design toolchain"),
        ("trms_hil/control/ndi.py", "import trms_hil.engine.batch", "layers of trms_hil"),
        ("trms_hil/engine/batch.py", "import trms_hil.engine.campaign", "layers of the engine"),
    ],
)
def test_an_upward_import_breaks_a_layers_contract(tmp_path, module, line, contract):
    for pkg in ("trms_hil", "sim", "firmware_iface"):
        shutil.copytree(ROOT / pkg, tmp_path / pkg,
                        ignore=shutil.ignore_patterns("__pycache__", "*.nbi", "*.nbc"))  # fmt: skip
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    target = tmp_path / module
    target.write_text(target.read_text() + f"\n{line}  # injected\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    proc = subprocess.run([str(LINT), "--config", str(tmp_path / "pyproject.toml"),
                           "--no-cache"], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 1, proc.stdout[-2000:]
    broken = [ln for ln in proc.stdout.splitlines() if ln.endswith("BROKEN")]
    assert any(contract in ln for ln in broken), broken
