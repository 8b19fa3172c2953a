"""CI for the assignment checkers (run by `python -m pytest -q`, ~2 s on 2 cores): every checker
fails on the unmodified stubs, and passes on the reference (the project's own code)."""
from __future__ import annotations

import ast
import pytest

from assignments import check, ex6_ablation

STUBS = [1, 2, 3, 4, 5]


def _functions(n):
    return [x for x in ast.walk(ast.parse((check.HERE / check.CHECKS[n][1]).read_text())) if isinstance(x, ast.FunctionDef)]


def _raises_not_implemented(f) -> bool:
    return any(isinstance(s, ast.Raise) and "NotImplementedError" in ast.unparse(s) for s in f.body)


def skip_if_solved(n):
    """A student who solves exercise n in place keeps the suite green: the stub tests skip (the
    checker still proves the reference, test_checker_passes_on_the_reference)."""
    solved = [f.name for f in _functions(n) if not _raises_not_implemented(f)]
    if solved:
        pytest.skip(f"{check.CHECKS[n][1]}: {', '.join(solved)} no longer raise NotImplementedError "
                    f"(solved in place; `python -m assignments.check {n}` checks it)")


@pytest.mark.parametrize("n", STUBS)
def test_checker_fails_on_the_stub(n):
    skip_if_solved(n)
    ok, msg, _ = check.run(n)
    assert not ok, f"checker {n} passed the unmodified stub"
    assert "not written yet" in msg and "NotImplementedError" in msg, msg  # fails for the right reason


@pytest.mark.parametrize("n", STUBS + [6])
def test_checker_passes_on_the_reference(n):
    ok, msg, _ = check.run(n, reference=True)
    assert ok, f"checker {n} fails on the project's own code: {msg}"


@pytest.mark.parametrize("n", STUBS)
def test_stub_holds_no_solution(n):
    """Every function of a stub is a docstring, comments, an optional shape unpack and the raise."""
    skip_if_solved(n)
    for f in _functions(n):
        body = [s for s in f.body if not (isinstance(s, ast.Expr) and isinstance(s.value, ast.Constant))]
        shape = lambda s: isinstance(s, ast.Assign) and isinstance(s.value, ast.Attribute) and s.value.attr == "shape"
        assert body and all(shape(s) for s in body[:-1]), f"{f.name} in stub {n} has code beyond the raise"
        last = body[-1]
        assert isinstance(last, ast.Raise) and "NotImplementedError" in ast.unparse(last), f"{f.name} in stub {n}"


def test_cli_says_fail_and_pass(capsys):
    assert check.main(["5"]) == 1
    assert "FAIL  block_error is not written yet" in capsys.readouterr().out
    assert check.main(["2", "--reference"]) == 0
    assert "PASS" in capsys.readouterr().out


def test_exercise_6_script_smoke(capsys):
    with pytest.raises(SystemExit) as e:
        ex6_ablation.main(["--help"])
    assert e.value.code == 0 and "--variants" in capsys.readouterr().out
    m = dict(mse_I0=0.01, mse_I1=0.02, mse_I1_nophysics=0.03, mse_I1_copyI0=0.025,
             probe=dict(held_ratio=0.9, match_held=0.5, match_all=0.8, colour_err=20.0))
    t = ex6_ablation.table({"physics": dict(metrics=m, steps=10), "nophysics": dict(metrics={**m, "probe": {}}, steps=12)})
    assert t.count("\n") == 3 and "| physics | 10 | 0.01000 |" in t and "| nophysics | 12 |" in t
