"""fftorch._heap: the C heap kept during CPU solves (glibc), given back after them, never changing a result."""

import os
import platform
import subprocess
import sys
import threading

import pytest
import torch

from fftorch import _heap

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A 64-seed L-BFGS run on the torch path: its working set shrinks as seeds finish, and glibc's own
# thresholds keep giving the heap's freed top back and faulting it in again (124k minor faults
# measured on duck_coarse's primal graph; 14k with the heap kept). Its bits are printed too.
CHILD = r"""
import hashlib, resource, fftorch
g = fftorch.build_graph(fftorch.load_mesh("meshes/duck_coarse.obj"), "primal")
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
r = fftorch.solve(g, "lbfgs", seeds=range(64), backend="torch")
during = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
print(during, hashlib.sha256(r.theta.numpy().tobytes()).hexdigest())
"""


def _child(**env):
    full = {k: v for k, v in os.environ.items() if k not in _heap.USER_SETTINGS + ("FFTORCH_KEEP_HEAP",)}
    out = subprocess.run([sys.executable, "-c", CHILD], env={**full, **env}, cwd=ROOT, check=True, capture_output=True, text=True).stdout.split()
    return int(out[0]), out[1]


@pytest.mark.skipif(not GLIBC, reason="the heap is kept on glibc only")
def test_kept_heap_stops_the_page_faults_and_changes_no_bit():
    kept_faults, kept_bits = _child()
    os_faults, os_bits = _child(FFTORCH_KEEP_HEAP="0")
    assert 3 * kept_faults < os_faults, (kept_faults, os_faults)
    assert kept_bits == os_bits


class _Recorder:
    def __init__(self):
        self.calls = []

    def mallopt(self, param, value):
        self.calls.append(("mallopt", param, value))
        return 1

    def malloc_trim(self, pad):
        self.calls.append(("malloc_trim", pad))
        return 1


@pytest.fixture
def recorder(monkeypatch):
    rec = _Recorder()
    monkeypatch.setattr(_heap, "_libc", None)
    monkeypatch.setattr(_heap, "_depth", 0)
    monkeypatch.setattr(_heap.ctypes, "CDLL", lambda *a, **k: rec)
    monkeypatch.setattr(_heap, "heap_tuning", lambda: None)
    return rec


def test_settings_once_and_trim_when_the_outermost_block_ends(recorder):
    cpu = torch.device("cpu")
    with _heap.kept_heap(cpu):
        with _heap.kept_heap(cpu):
            pass
        assert recorder.calls == [("mallopt", _heap.M_MMAP_THRESHOLD, _heap.MMAP_THRESHOLD), ("mallopt", _heap.M_TRIM_THRESHOLD, _heap.TRIM_THRESHOLD)]
    assert recorder.calls[2:] == [("malloc_trim", 0)]
    with _heap.kept_heap("cpu"):
        pass
    assert [c[0] for c in recorder.calls] == ["mallopt", "mallopt", "malloc_trim", "malloc_trim"]  # set once per process


def test_concurrent_blocks_trim_once_after_the_last(recorder):
    inside, release = threading.Barrier(3), threading.Event()

    def work():
        with _heap.kept_heap("cpu"):
            inside.wait()
            release.wait()

    threads = [threading.Thread(target=work) for _ in range(2)]
    for t in threads:
        t.start()
    with _heap.kept_heap("cpu"):
        inside.wait()
        release.set()
        for t in threads:
            t.join()
        assert ("malloc_trim", 0) not in recorder.calls
    assert recorder.calls.count(("malloc_trim", 0)) == 1


def test_nothing_changes_off_the_cpu(recorder):
    with _heap.kept_heap(torch.device("cuda")):
        pass
    assert recorder.calls == []


def test_a_block_that_raises_still_gives_the_heap_back(recorder):
    with pytest.raises(KeyError):
        with _heap.kept_heap("cpu"):
            raise KeyError("x")
    assert recorder.calls[-1] == ("malloc_trim", 0)
    assert _heap._depth == 0


@pytest.mark.parametrize("env", [{"FFTORCH_KEEP_HEAP": "0"}, {"MALLOC_TOP_PAD_": "1"}, {"GLIBC_TUNABLES": "glibc.malloc.trim_threshold=1"}])
def test_user_settings_are_left_alone(monkeypatch, env):
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    why = _heap.heap_tuning()
    assert why is not None and next(iter(env)) in why
    monkeypatch.setattr(_heap, "_libc", None)
    monkeypatch.setattr(_heap.ctypes, "CDLL", lambda *a, **k: pytest.fail("glibc touched"))
    with _heap.kept_heap("cpu"):
        pass
    assert _heap._libc is False
