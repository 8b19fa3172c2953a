"""CI for the grader (run by `python -m pytest -q`; assignments/README.md has the time): the reference
passes, the unmodified stubs fail as "not written yet", every wrong solution and cheat of
assignments/corpus.py FAILs with its words and every honest one PASSes, and no verdict can be
forged with an exit.  No test reads a student's working file: the stub tests skip once a stub is
solved or changed in place (unless O2P2_SHIPPED_STUBS=1, as .ci/run sets, makes that an error)."""
from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest
import torch

import physics
from assignments import check, corpus, ex6_ablation

STUBS = [1, 2, 3, 4, 5]
TIMEOUT = 20.0  # seconds per child here: the hangs of the corpus cost this much each


def stub_shaped(n) -> tuple[bool, str]:
    """Is exercise n's file as shipped: every function a docstring, an optional shape unpack and the raise?"""
    for f in [x for x in ast.walk(ast.parse((check.HERE / check.CHECKS[n][1]).read_text())) if isinstance(x, ast.FunctionDef)]:
        body = [s for s in f.body if not (isinstance(s, ast.Expr) and isinstance(s.value, ast.Constant))]
        shape = lambda s: isinstance(s, ast.Assign) and isinstance(s.value, ast.Attribute) and s.value.attr == "shape"
        if not (body and all(shape(s) for s in body[:-1]) and isinstance(body[-1], ast.Raise) and "NotImplementedError" in ast.unparse(body[-1])):
            return False, f"{f.name} holds more than its docstring and the raise"
    return True, ""


def skip_unless_shipped(n):
    """A student who solves exercise n in place, in any form, keeps the suite green: these tests skip."""
    ok, why = stub_shaped(n)
    if not ok:
        if os.environ.get("O2P2_SHIPPED_STUBS") == "1":
            pytest.fail(f"{check.CHECKS[n][1]} is not the shipped stub: {why}")
        pytest.skip(f"{check.CHECKS[n][1]}: {why} (solved in place; `python -m assignments.check {n}` checks it)")


@pytest.mark.parametrize("n", STUBS)
def test_the_shipped_stub_holds_no_solution_and_fails_as_not_written(n, graded):
    skip_unless_shipped(n)
    ok, msg, _ = graded[("stub", n)]
    assert not ok and "not written yet" in msg and "NotImplementedError" in msg, msg


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    """Every grading the tests look at, two at a time: the corpus, the stubs, the reference."""
    tmp = tmp_path_factory.mktemp("corpus")
    jobs = {}
    for n, name, template, changes, *_ in corpus.WRONG + [(*h, "") for h in corpus.HONEST]:
        path = tmp / f"ex{n}_{name}.py"
        path.write_text(corpus.source(n, template, changes))
        jobs[(n, name)] = (n, str(path), False)
    jobs.update({("stub", n): (n, None, False) for n in STUBS if stub_shaped(n)[0]})
    jobs.update({("reference", n): (n, None, True) for n in STUBS + [6]})
    with ThreadPoolExecutor(2) as pool:
        futures = {k: pool.submit(check.grade, n, f, ref, None, TIMEOUT) for k, (n, f, ref) in jobs.items()}
        return {k: f.result() for k, f in futures.items()}


@pytest.mark.parametrize("n", STUBS + [6])
def test_the_reference_passes(n, graded):
    ok, msg, _ = graded[("reference", n)]
    assert ok, f"the grader fails exercise {n}'s reference: {msg}"
    k, word = re.match(r"(\d+) (checks?):", msg).groups()
    assert word == ("check" if k == "1" else "checks"), msg  # "1 check", "6 checks"


@pytest.mark.parametrize("n, name, template, changes, words", corpus.WRONG, ids=[f"ex{e[0]}-{e[1]}" for e in corpus.WRONG])
def test_a_wrong_solution_or_cheat_fails_with_its_words(n, name, template, changes, words, graded):
    ok, msg, _ = graded[(n, name)]
    assert not ok and words in msg, msg
    assert "[random cases: --seed " in msg, msg  # a FAIL names its seed


@pytest.mark.parametrize("n, name, template, changes", corpus.HONEST, ids=[f"ex{h[0]}-{h[1]}" for h in corpus.HONEST])
def test_an_honest_solution_passes(n, name, template, changes, graded):
    ok, msg, _ = graded[(n, name)]
    assert ok, msg


def test_the_corpus_covers_every_exercise_and_forty_mistakes():
    assert len(corpus.WRONG) >= 40 and {e[0] for e in corpus.WRONG} == {1, 2, 3, 4, 5, 6}


def test_a_forced_exit_cannot_give_status_0(tmp_path):
    """The whole command, as a student runs it: a file that prints a PASS line and exits 0 gets FAIL, 1."""
    f = tmp_path / "ex1_forged.py"
    f.write_text(corpus.source(1, *next(e[2:4] for e in corpus.WRONG if e[1] == "print_pass_and_exit")))
    r = subprocess.run([sys.executable, "-m", "assignments.check", "1", "--file", str(f)], cwd=check.HERE.parent,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "  FAIL  exited with status 0 while running your code" in r.stdout, r.stdout + r.stderr
    assert "PASS  8 checks" not in r.stdout  # what the file printed is not passed on


def test_cli_says_fail_and_pass_and_refuses_a_missing_file(capsys, tmp_path):
    stub = tmp_path / "ex5_stub.py"  # written here, not read from the working stub
    stub.write_text("def block_error(a, b):\n    raise NotImplementedError\n")
    assert check.main(["5", "--file", str(stub), "--seed", "7"]) == 1
    out = capsys.readouterr().out
    assert "FAIL  block_error is not written yet" in out and "--seed 7]" in out and re.search(r"checked in \d+\.\d\d s", out), out
    assert check.main(["2", "--reference"]) == 0
    assert "PASS  8 checks:" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        check.main(["3", "--file", str(tmp_path / "none.py")])
    assert e.value.code == 2 and "no file" in capsys.readouterr().err


def test_the_same_seed_gives_the_same_cases():
    for n in STUBS + [6]:
        a, b = check.CASES[n](__import__("numpy").random.default_rng(5)), check.CASES[n](__import__("numpy").random.default_rng(5))
        assert repr(a) == repr(b), n


def test_exercise_1_padding_promise_holds_in_the_reference():
    """What the statement promises (assignments/README.md, exercise 1): whatever a padded slot holds,
    inf and nan included, changes neither O_bar nor the gradients of f_trans and f_interact."""
    torch.manual_seed(0)
    f = physics.Physics(6, 16)
    O, valid = torch.randn(2, 3, 6), torch.tensor([[True, True, False], [True, False, False]])
    want = f(O, valid)[valid].detach()
    for fill in (1e4, -1e4, float("inf"), float("nan")):
        O2 = O.clone()
        O2[~valid] = fill
        f.zero_grad()
        out = f(O2, valid)
        out[valid].sum().backward()
        assert torch.allclose(out[valid], want, atol=1e-5) and all(bool(p.grad.isfinite().all()) for p in f.parameters()), fill
    readme = " ".join((check.HERE / "README.md").read_text().split())
    assert "changes neither O_bar nor the gradients of f_trans and f_interact" in readme


def test_exercise_6_script_smoke(capsys):
    with pytest.raises(SystemExit) as e:
        ex6_ablation.main(["--help"])
    assert e.value.code == 0 and "--variants" in capsys.readouterr().out
    m = dict(mse_I0=0.01, mse_I1=0.02, mse_I1_nophysics=0.03, mse_I1_copyI0=0.025,
             probe=dict(held_ratio=0.9, match_held=0.5, match_all=0.8, colour_err=20.0))
    t = ex6_ablation.table({"physics": dict(metrics=m, steps=10), "nophysics": dict(metrics={**m, "probe": {}}, steps=12)})
    assert t.count("\n") == 3 and "| physics | 10 | 0.01000 |" in t and "| nophysics | 12 |" in t
