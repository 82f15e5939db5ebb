"""Sweeps over several processes with ``torch.distributed`` (launched by ``torchrun``).

``torchrun --nproc_per_node K -m fftorch sweep ARGS`` runs the same sweep as ``fftorch sweep ARGS``
split over K ranks (and ``--nnodes``/``--rdzv-*`` across machines). The protocol:

1. every rank builds the configuration from its own arguments; the ranks compare digests of
   their configurations (``all_gather_object``) and all stop with the same one-line error when
   they differ or when one of them cannot read a mesh;
2. rank 0 takes the folder's lock (:class:`~fftorch.experiments.folder.FolderLock`, held for
   every rank until the merge is done; the other ranks never touch it, and a folder another sweep
   is using stops every rank with the same one-line error), checks the output folder (a folder
   from another configuration is refused), records the
   invocation, reads the rows already there, and assigns the *missing* work units to ranks:
   longest first to the least-loaded rank, cost = graph nodes x seeds
   (:func:`assign`, deterministic); the assignment is broadcast;
3. every rank solves its units on ``cuda:LOCAL_RANK`` when the device is CUDA (else the CPU) and
   appends its rows to its own ``runs.part-rankR.csv``, fsync'ed per batch (crash-safe as a local
   sweep);
4. after a barrier rank 0 merges every ``runs*.csv`` into ``runs.csv`` in plan order, each row
   once, and merges the fields (:func:`fftorch.experiments.folder.finalize`).

A rank that dies (``kill -9``) makes torchrun stop the others; rerunning the command, with the same
or another number of ranks (or without torchrun), solves only the rows still missing. Process
group: gloo on the CPU, nccl on GPUs. Barriers wait up to ``FFTORCH_DIST_TIMEOUT`` seconds
(default a week), since ranks finish their shares at different times.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
from pathlib import Path

import torch

__all__ = ["in_torchrun", "assign", "distributed_sweep", "unit_costs"]


def in_torchrun() -> bool:
    """Whether this process was started by torchrun (or another launcher setting RANK/WORLD_SIZE)."""
    return "RANK" in os.environ and "WORLD_SIZE" in os.environ


def unit_costs(config, units, meshes: dict | None = None) -> list[float]:
    """Cost of each unit: nodes of its graph times its number of seeds (``meshes``: the loaded
    meshes by name; default: read from the files)."""
    from fftorch.mesh import load_mesh

    if meshes is None:
        paths = dict(zip(config.mesh_names, config.meshes))
        meshes = {name: load_mesh(paths[name]) for name in dict.fromkeys(u.mesh for u in units)}
    size = {"primal": lambda m: m.n_vertices, "dual": lambda m: m.n_faces}
    return [float(size[u.graph](meshes[u.mesh]) * len(u.seeds)) for u in units]


def assign(costs: list[float], world_size: int) -> list[list[int]]:
    """Greedy longest-processing-time split: items by decreasing cost (ties: lower index first),
    each to the rank with the least load so far (ties: lower rank). Returns sorted indices per rank."""
    load = [0.0] * world_size
    parts = [[] for _ in range(world_size)]
    for k in sorted(range(len(costs)), key=lambda k: (-costs[k], k)):
        r = min(range(world_size), key=lambda r: (load[r], r))
        parts[r].append(k)
        load[r] += costs[k]
    return [sorted(p) for p in parts]


def _digest(config) -> str:
    return hashlib.sha256(json.dumps(config.identity(), sort_keys=True).encode()).hexdigest()


def _timeout() -> datetime.timedelta:
    return datetime.timedelta(seconds=float(os.environ.get("FFTORCH_DIST_TIMEOUT", 7 * 24 * 3600)))


def distributed_sweep(config, out, *, batch: int, device_type: str, backend: str = "auto", progress: bool = False, log=print) -> int:
    """Run this rank's share of the sweep (see the module docstring); returns the new rows of all ranks.

    ``device_type`` is ``"cpu"`` or ``"cuda"`` (CUDA ranks use ``cuda:LOCAL_RANK``); ``backend``:
    the L-BFGS backend of ``lbfgs`` runs (:func:`fftorch.experiments.sweep.sweep`; each rank
    resolves ``auto`` itself, and each row records the backend it used).
    """
    import torch.distributed as dist

    from fftorch.experiments.errors import SweepError
    from fftorch.experiments.folder import complete_keys, finalize, open_folder
    from fftorch.experiments.plan import pending, plan
    from fftorch.experiments.sweep import check_backend, sweep
    from fftorch.mesh import load_mesh

    rank, world = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    local = int(os.environ.get("LOCAL_RANK", rank))
    if device_type == "cuda":
        if not torch.cuda.is_available():
            raise SweepError("--device cuda requested but CUDA is not available on this machine")
        device = torch.device("cuda", local % torch.cuda.device_count())
        torch.cuda.set_device(device)
        group_backend = "nccl"
    else:
        device = torch.device("cpu")
        group_backend = "gloo"
    own = not dist.is_initialized()
    if own:
        dist.init_process_group(backend=group_backend, timeout=_timeout())
    lock = None  # rank 0's hold on the folder, for every rank
    try:
        # 1. the same configuration on every rank, and a native backend that runs on each
        try:
            mine = (_digest(config), None)
            check_backend(config, backend, device)  # before rank 0 touches the folder
        except (OSError, ValueError) as exc:
            mine = (None, f"rank {rank}: {exc}")
        every = [None] * world
        dist.all_gather_object(every, mine)
        errors = [e for _, e in every if e]
        if errors:
            raise SweepError(errors[0])
        if len({d for d, _ in every}) != 1:
            odd = [r for r, (d, _) in enumerate(every) if d != every[0][0]]
            raise SweepError(f"ranks {', '.join(map(str, odd))} have a different sweep configuration from rank 0 (check their arguments and mesh files)")
        # 2. rank 0 prepares the folder and splits the missing units
        message = [None]
        if rank == 0:
            try:
                meshes = {name: load_mesh(path) for name, path in zip(config.mesh_names, config.meshes)}  # once
                extra = {"world_size": world, "backend": group_backend}
                lock = open_folder(config, out, device=device, batch=batch, backend=backend, extra=extra, meshes=meshes)
                units = [u for u, _ in pending(plan(config), complete_keys(out, config))]  # as sweep() decides
                parts = assign(unit_costs(config, units, meshes), world)
                message = [{"units": [[units[k].index for k in p] for p in parts]}]
            except (OSError, ValueError) as exc:
                message = [{"error": str(exc)}]
        dist.broadcast_object_list(message, src=0)
        if "error" in message[0]:
            raise SweepError(message[0]["error"])
        mine_units = message[0]["units"][rank]
        # 3. this rank's units, into its own rows file
        n = 0
        if mine_units:
            rows = sweep(
                config,
                out,
                batch=batch,
                device=device,
                backend=backend,
                progress=progress and rank == 0,
                units=mine_units,
                rows_file=f"runs.part-rank{rank}.csv",
                finish=False,
                setup=False,
            )
            n = sum(1 for _ in rows)
        # 4. merge (the gather is the barrier: every rank has finished its share)
        counts = [None] * world
        dist.all_gather_object(counts, n)
        if rank == 0:
            complete = finalize(out, config)
            log(
                f"{sum(counts)} new rows from {world} ranks ({', '.join(map(str, counts))}); merged into {Path(out) / 'runs.csv'}"
                + ("" if complete else " (incomplete: rerun to finish)")
            )
        dist.barrier()
        return sum(counts)
    finally:
        if lock is not None:
            lock.release()
        if own:
            dist.destroy_process_group()
