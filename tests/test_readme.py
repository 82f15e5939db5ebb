"""The README's Python examples run as written (from the project root)."""

import os
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_readme_python_blocks_run(monkeypatch):
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) >= 3
    monkeypatch.chdir(ROOT)
    namespace = {}
    for block in blocks:
        exec(compile(block, "README.md", "exec"), namespace)  # noqa: S102 - our own documentation
    assert namespace["res"].x.shape == (64, 10)
    assert namespace["e"].shape == (16,)
    assert len(namespace["rows"]) == 1 + 4 and namespace["summary"]["groups"][1]["n"] == 4
    assert os.path.exists(ROOT / "meshes" / "duck_coarse.obj")
