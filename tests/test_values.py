"""Values that must be refused (issue 12, "Values that must be refused"): L-BFGS options, seeds and
the command line's integer options, each refused with one message naming the field or option and
its limit, never silently truncated or wrapped. Valid values keep working unchanged.
"""

from __future__ import annotations

import contextlib
import io
import math
import re

import numpy as np
import pytest
import torch

from fftorch.cli import main
from fftorch.graph import build_graph
from fftorch.init import initial_field
from fftorch.mesh import load_mesh
from fftorch.data import model_path
from fftorch.solvers.base import LBFGSOptions

INT32_MAX = 2**31 - 1
INT64_MAX = 2**63 - 1


# --------------------------------------------------------------------------------------------
# LBFGSOptions


def test_options_defaults_and_repr_unchanged():
    o = LBFGSOptions()
    assert (o.history_size, o.max_iter, o.max_eval, o.tolerance_grad, o.tolerance_change, o.line_search, o.lr) == (10, 2000, None, 1e-7, 1e-9, "strong_wolfe", 1.0)
    assert repr(o) == "LBFGSOptions(history_size=10, max_iter=2000, max_eval=None, tolerance_grad=1e-07, tolerance_change=1e-09, line_search='strong_wolfe', lr=1.0)"
    assert o.eval_limit == 2500


@pytest.mark.parametrize(
    "kw",
    [
        dict(history_size=0),
        dict(history_size=INT32_MAX),
        dict(max_iter=1, max_eval=1),
        dict(max_iter=INT32_MAX, max_eval=INT32_MAX),
        dict(tolerance_grad=0, tolerance_change=0.0),
        dict(lr=0.05, line_search="none"),
        dict(lr=np.float32(0.5)),
    ],
)
def test_options_valid_values_accepted(kw):
    o = LBFGSOptions(**kw)
    for k, v in kw.items():
        assert getattr(o, k) == v


def test_options_numpy_integers_become_python_ints():
    o = LBFGSOptions(history_size=np.int64(5), max_iter=np.int32(7), max_eval=np.uint16(9))
    assert (o.history_size, o.max_iter, o.max_eval) == (5, 7, 9)
    assert all(type(v) is int for v in (o.history_size, o.max_iter, o.max_eval))
    assert o == LBFGSOptions(history_size=5, max_iter=7, max_eval=9)


@pytest.mark.parametrize(
    "kw, exc, pattern",
    [
        (dict(history_size=1.5), TypeError, r"history_size must be an integer"),
        (dict(history_size=2.0), TypeError, r"history_size must be an integer"),
        (dict(history_size=True), TypeError, r"history_size must be an integer"),
        (dict(history_size="3"), TypeError, r"history_size must be an integer"),
        (dict(history_size=-1), ValueError, r"history_size must be >= 0"),
        (dict(history_size=2**32 + 1), ValueError, r"history_size must be <= 2147483647"),
        (dict(history_size=INT32_MAX + 1), ValueError, r"history_size must be <= 2147483647"),
        (dict(max_iter=math.inf), TypeError, r"max_iter must be an integer"),
        (dict(max_iter=10.0), TypeError, r"max_iter must be an integer"),
        (dict(max_iter=0), ValueError, r"max_iter must be >= 1"),
        (dict(max_iter=INT32_MAX + 1), ValueError, r"max_iter must be <= 2147483647"),
        (dict(max_eval=0), ValueError, r"max_eval must be >= 1"),
        (dict(max_eval=math.inf), TypeError, r"max_eval must be an integer"),
        (dict(max_eval=2**40), ValueError, r"max_eval must be <= 2147483647"),
        (dict(tolerance_grad=math.nan), ValueError, r"tolerance_grad must be a finite number"),
        (dict(tolerance_grad=math.inf), ValueError, r"tolerance_grad must be a finite number"),
        (dict(tolerance_grad=-1e-9), ValueError, r"tolerance_grad must be a finite number >= 0"),
        (dict(tolerance_change=math.nan), ValueError, r"tolerance_change must be a finite number"),
        (dict(tolerance_change=-1.0), ValueError, r"tolerance_change must be a finite number >= 0"),
        (dict(tolerance_change="0"), TypeError, r"tolerance_change must be a number"),
        (dict(lr=math.nan), ValueError, r"lr must be a finite number"),
        (dict(lr=0), ValueError, r"lr must be a finite number > 0"),
        (dict(lr=-0.5), ValueError, r"lr must be a finite number > 0"),
        (dict(lr=math.inf), ValueError, r"lr must be a finite number"),
        (dict(lr=True), TypeError, r"lr must be a number"),
        (dict(line_search="armijo"), ValueError, r'Invalid line_search "armijo"'),
        (dict(line_search=None), ValueError, r'Invalid line_search "None"'),
    ],
)
def test_options_refused(kw, exc, pattern):
    with pytest.raises(exc, match=pattern) as info:
        LBFGSOptions(**kw)
    assert "\n" not in str(info.value)


def test_options_replace_is_validated_too():
    from dataclasses import replace

    with pytest.raises(ValueError, match="history_size must be <= 2147483647"):
        replace(LBFGSOptions(), history_size=4294967297)


# --------------------------------------------------------------------------------------------
# seeds


@pytest.fixture(scope="module")
def graph():
    return build_graph(load_mesh(model_path("duck_coarse")), "primal")


@pytest.mark.parametrize(
    "seeds, exc, pattern",
    [
        ([1.7], TypeError, r"seeds must be integers, got 1\.7"),
        ([1.2, 1.7], TypeError, r"seeds must be integers"),
        ([3.0], TypeError, r"seeds must be integers"),
        (1.7, TypeError, r"seeds must be integers"),
        ([True], TypeError, r"seeds must be integers"),
        (["1"], TypeError, r"seeds must be integers"),
        ("12", TypeError, r"seeds must be integers"),
        (np.array([0.5, 1.5]), TypeError, r"seeds must be integers"),
        (torch.tensor([0.5]), TypeError, r"seeds must be integers"),
        ([-1], ValueError, r"seeds must be non-negative integers <= 2\*\*63-1"),
        ([INT64_MAX + 1], ValueError, r"seeds must be non-negative integers <= 2\*\*63-1 = 9223372036854775807"),
        ([], ValueError, r"seeds must not be empty"),
    ],
)
def test_seeds_refused(graph, seeds, exc, pattern):
    with pytest.raises(exc, match=pattern):
        initial_field(graph, "random", seeds)


def test_seeds_refused_by_solve(graph):
    from fftorch.solvers.dispatch import solve

    with pytest.raises(TypeError, match="seeds must be integers"):
        solve(graph, "lbfgs", "random", [1.2, 1.7], LBFGSOptions(max_iter=2))
    with pytest.raises(ValueError, match=r"2\*\*63-1"):
        solve(graph, "lbfgs", "random", range(INT64_MAX, INT64_MAX + 2), LBFGSOptions(max_iter=2))


def test_seeds_valid_forms_give_the_same_field(graph):
    ref = initial_field(graph, "random", [0, 3, 5])
    for seeds in ([0, 3, 5], (0, 3, 5), np.array([0, 3, 5]), [np.int64(0), np.int32(3), np.uint8(5)], torch.tensor([0, 3, 5])):
        assert torch.equal(initial_field(graph, "random", seeds), ref)
    assert torch.equal(initial_field(graph, "random", 3), ref[1:2])
    assert torch.equal(initial_field(graph, "random", np.int64(3)), ref[1:2])
    assert torch.equal(initial_field(graph, "random", range(3, 4)), ref[1:2])
    # the largest seed is accepted and draws like any other
    big = initial_field(graph, "random", [INT64_MAX])
    assert big.shape == ref[:1].shape and torch.isfinite(big).all()


def test_duplicate_seeds_still_allowed(graph):
    theta = initial_field(graph, "random", [4, 4])
    assert theta.shape[0] == 2 and torch.equal(theta[0], theta[1])


# --------------------------------------------------------------------------------------------
# command line


from test_cli import assert_one_error_line as _one_line, run  # noqa: E402  (the CLI tests' helpers)


def assert_one_error_line(rc, out, err, pattern):
    _one_line(rc, out, err, pattern)
    assert "Overflow" not in err


@pytest.mark.parametrize(
    "args, pattern",
    [
        (["--history", 4294967297], r"argument --history: .*<= 2\*\*31-1 = 2147483647.*'4294967297'"),
        (["--history", INT32_MAX + 1], r"argument --history: .*2147483647"),
        (["--history", "1.5"], r"argument --history: expected a positive integer"),
        (["--max-iter", 2**31], r"argument --max-iter: .*2147483647"),
        (["--max-eval", 2**40], r"argument --max-eval: .*2147483647"),
        (["--seed", INT64_MAX, "--batch", 2], r"--seed 9223372036854775807 with --batch 2: .*2\*\*63-1.*--seed <= 9223372036854775806"),
        (["--seed", INT64_MAX - 5, "--batch", 7], r"--seed .* with --batch 7: .*--seed <= 9223372036854775801"),
        (["--seed", INT64_MAX + 1], r"argument --seed: .*2\*\*63-1 = 9223372036854775807"),
        (["--seed", "1.7"], r"argument --seed: expected a non-negative integer"),
        (["--seed", -1], r"argument --seed: expected a non-negative integer"),
        (["--batch", 0], r"argument --batch: expected a positive integer"),
    ],
)
def test_cli_solve_refuses(tmp_path, args, pattern):
    out = tmp_path / "out.npz"
    rc, o, e = run(["solve", "duck_coarse", "--max-iter", 2, *args, "--out", out])
    assert_one_error_line(rc, o, e, pattern)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_cli_largest_valid_seed_and_history_run(tmp_path):
    out = tmp_path / "out.npz"
    rc, o, e = run(["solve", "duck_coarse", "--max-iter", 2, "--history", 3, "--seed", INT64_MAX - 1, "--batch", 2, "--out", out, "--quiet"])
    assert rc == 0, e
    with np.load(out) as d:
        assert d["seeds"].tolist() == [INT64_MAX - 1, INT64_MAX]


def test_sweep_refuses_int32_overflow_in_a_run_before_writing(tmp_path):
    """``lbfgs[m=4294967297]`` would run as m = 1 in int32: refused while parsing, no folder made."""
    from fftorch.cli import main

    out = tmp_path / "s"
    for run in ("lbfgs[m=4294967297]:random", "lbfgs[max_iter=2147483648]:random"):
        assert main(["sweep", "duck_coarse", "--runs", run, "--seeds", "1", "--out", str(out), "--quiet"]) == 2
        assert not out.exists()
    from fftorch.experiments.runs import parse_run

    assert dict(parse_run("lbfgs[m=2147483647]:random").params)["m"] == 2**31 - 1
