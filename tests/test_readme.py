"""The README's Python examples run as written, each block on its own, from another folder.

Each ```python block gets a fresh namespace and a fresh working directory, so a block that relies
on a name or a file from an earlier block, or on being run from the checkout, fails here.
"""

import re
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
BLOCKS = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)


def test_readme_has_examples():
    assert len(BLOCKS) >= 3


@pytest.mark.parametrize("k", range(len(BLOCKS)))
def test_readme_block_runs_alone(k, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # shipped models resolve by name, not by the working directory
    namespace = {"__name__": f"readme_block_{k}"}
    exec(compile(BLOCKS[k], f"README.md block {k + 1}", "exec"), namespace)  # noqa: S102 - our own documentation
    checks = {
        "res": lambda r: r.x.shape[0] == len(r.fun) and bool(r.success.all()),
        "e": lambda e: bool(torch.isfinite(e).all()),
        "summary": lambda s: len(s["groups"]) >= 1,
    }
    for name, ok in checks.items():
        if name in namespace:
            assert ok(namespace[name]), name
