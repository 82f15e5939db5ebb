"""The duck outline meshed at a given size, for the benchmarks (cached as OBJ files)."""

from __future__ import annotations

import math
from pathlib import Path

from fftorch.mesh import generate_mesh, write_obj

#: The duck at edge length 0.0176 has 9,896 vertices; vertices scale as 1 / h^2.
REF_H, REF_V = 0.0176, 9896


def duck_mesh(vertices: int, cache: Path) -> Path:
    """``cache/duck_VERTICES.obj``: the duck with about ``vertices`` vertices, generated once."""
    path = Path(cache) / f"duck_{vertices}.obj"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        write_obj(path, *generate_mesh("duck", REF_H * math.sqrt(REF_V / vertices)))
    return path
