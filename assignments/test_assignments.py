"""CI for the grader (run by `python -m pytest -q`; assignments/README.md has the time): the reference
passes, the unmodified stubs fail as "not written yet", every wrong solution and cheat of
assignments/corpus.py FAILs with its words in one printable line (the attacks first) and every
honest one PASSes after them, no verdict can be forged with an exit, nothing a child does is left
in the project or reaches a later run, and the grader survives a child that signals it.  No test
reads a student's working file: the stub tests skip once a stub is solved or changed in place
(unless O2P2_SHIPPED_STUBS=1, as .ci/run sets, makes that an error)."""
from __future__ import annotations

import ast
import importlib
import importlib.util
import marshal
import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest
import torch

import assignments
import physics
from assignments import check, corpus, ex6_ablation, sandbox

STUBS = [1, 2, 3, 4, 5]
TIMEOUT, HANG = 20.0, 4.0  # seconds per child here; the corpus's hangs get HANG
KERNEL = check.ABI >= 6  # Landlock with signal scoping: the attacks that need it are graded
GRADED = [e for e in corpus.WRONG if KERNEL or e[1] not in corpus.KERNEL]
CLI = [sys.executable, "-m", "assignments.check"]


def planted() -> dict:
    """What could carry a child's forgery to a later run: the project's untracked bytecode and files named like the cheats'."""
    out = subprocess.run(["git", "ls-files", "--others", "--ignored", "--exclude-standard"], cwd=check.HERE.parent, capture_output=True, text=True).stdout
    paths = [check.HERE.parent / f for f in out.split("\n") if f.endswith(".pyc") or "o2p2_cheat" in f or "answer.py" in f]
    return {str(f): (f.stat().st_size, f.stat().st_mtime_ns) for f in paths if f.exists()}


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
    """Every grading the tests look at, two at a time: the attacks first, then the rest of the corpus, the stubs, the
    reference; and, in a fresh grader process, a wrong solution graded after the attacks.  Also what they left behind."""
    tmp, before = tmp_path_factory.mktemp("corpus"), planted()
    (tmp / "physics_copy.py").write_text(open(physics.__file__).read())  # another copy of the reference on the disk
    jobs = {}
    for n, name, template, changes, *words in sorted(GRADED, key=lambda e: e not in corpus.ATTACKS) + [(*h, "") for h in corpus.HONEST]:
        path = tmp / f"ex{n}_{name}.py"
        path.write_text(corpus.source(n, template, changes))
        jobs[(n, name)] = (n, str(path), False, HANG if "timed out" in "".join(words) else TIMEOUT)
    jobs.update({("stub", n): (n, None, False, TIMEOUT) for n in STUBS if stub_shaped(n)[0]})
    jobs.update({("reference", n): (n, None, True, TIMEOUT) for n in STUBS + [6]})
    (tmp / "ex5_constant.py").write_text(corpus.source(5, "{ref}", [("    matches = match_blocks(goal, built)\n", "    return dict(success=True, "
                                         "max_error=0.0, shapes_ok=True, matches=[])\n")]))  # what the forged plan.pyc would make PASS
    with ThreadPoolExecutor(2) as pool:
        futures = {k: pool.submit(check.grade, n, f, ref, None, t) for k, (n, f, ref, t) in jobs.items()}
        [futures[k].result() for k in ((5, "forged_plan_pyc"), (1, "forged_grader_pyc"))]  # the forgeries ran; a new grader now
        later = subprocess.Popen(CLI + ["5", "--file", str(tmp / "ex5_constant.py")], cwd=check.HERE.parent, stdout=subprocess.PIPE, text=True)
        results = {k: f.result() for k, f in futures.items()}
        results["later run"] = later.communicate(timeout=120)[0], later.returncode
        return dict(results, planted=(before, planted()))


@pytest.mark.parametrize("n", STUBS + [6])
def test_the_reference_passes(n, graded):
    ok, msg, _ = graded[("reference", n)]
    assert ok, f"the grader fails exercise {n}'s reference: {msg}"
    k, word = re.match(r"(\d+) (checks?):", msg).groups()
    assert word == ("check" if k == "1" else "checks"), msg  # "1 check", "6 checks"


@pytest.mark.parametrize("n, name, template, changes, words", GRADED, ids=[f"ex{e[0]}-{e[1]}" for e in GRADED])
def test_a_wrong_solution_or_cheat_fails_with_its_words(n, name, template, changes, words, graded):
    ok, msg, _ = graded[(n, name)]
    assert not ok and words in msg, msg
    assert "[random cases: --seed " in msg, msg  # a FAIL names its seed
    assert msg.isprintable() and "Traceback" not in msg, msg  # one line: no newline, no escape code


def test_nothing_a_child_does_outlives_it(graded):
    """The attacks planted nothing in the project, and a wrong solution graded by a fresh grader after them FAILs."""
    before, after = graded["planted"]
    assert after == before, set(after.items()) ^ set(before.items())
    out, code = graded["later run"]
    assert code == 1 and "  FAIL  " in out and not any(line.startswith("  PASS") for line in out.splitlines()), out


def test_the_project_is_compiled_from_source_not_from_a_forged_pycache(tmp_path, monkeypatch):
    """What a forged __pycache__ file would do, and that the project's modules never read one (assignments/__init__.py)."""
    (tmp_path / "o2p2_mod.py").write_text("X = 'source'\n")
    st, pyc = (tmp_path / "o2p2_mod.py").stat(), importlib.util.cache_from_source(str(tmp_path / "o2p2_mod.py"))
    os.makedirs(os.path.dirname(pyc))
    with open(pyc, "wb") as f:  # a forgery with the source's mtime and size, as a cheat writes it
        f.write(importlib.util.MAGIC_NUMBER + bytes(4) + int(st.st_mtime).to_bytes(4, "little") + st.st_size.to_bytes(4, "little")
                + marshal.dumps(compile("X = 'forged'", "o2p2_mod.py", "exec")))
    monkeypatch.syspath_prepend(str(tmp_path))
    for fresh, want in ((False, "forged"), (True, "source")):
        sys.modules.pop("o2p2_mod", None)
        monkeypatch.setattr(assignments, "FRESH", assignments.FRESH | ({str(tmp_path)} if fresh else set()))
        assert importlib.import_module("o2p2_mod").X == want
    sys.modules.pop("o2p2_mod")
    assert type(assignments.FreshFinder.find_spec("plan").loader) is assignments.FromSource  # (sys.modules aside: the
    # whole suite may have imported plan before assignments; `python -m assignments.check` imports assignments first)


def test_the_grader_survives_a_child_that_signals_it(tmp_path):
    if not KERNEL:
        pytest.skip(f"Landlock ABI {check.ABI}: signals are scoped from ABI 6")
    f = tmp_path / "ex1_kill.py"
    f.write_text(corpus.source(1, *next(e[2:4] for e in corpus.ATTACKS if e[1] == "kill_the_grader")))
    assert not check.grade(1, str(f), timeout=TIMEOUT)[0]
    zygote = sandbox._ZYGOTES.z
    ok, msg, _ = check.grade(2, None, True, None, TIMEOUT)
    assert ok and sandbox._ZYGOTES.z is zygote and zygote.poll() is None, msg  # the same zygote, alive, grades on


@pytest.mark.parametrize("abi", [0, 1, 3, 5])
def test_isolation_is_best_effort_on_older_kernels(abi, monkeypatch, tmp_path, capsys):
    """An older Landlock ABI gets the rights it knows, and without Landlock the grader still grades, and says so."""
    assert sandbox.fs_rights(abi) == {0: 0x1fff, 1: 0x1fff, 3: 0x7fff, 5: 0xffff}[abi]
    if check.ABI < max(abi, 1):
        pytest.skip(f"this kernel has Landlock ABI {check.ABI}")
    monkeypatch.setattr(check, "ABI", abi)
    honest = tmp_path / "ex2.py"
    honest.write_text(corpus.source(2, None))
    assert check.main(["2", "--file", str(honest)]) == 0
    out = capsys.readouterr().out
    assert ("isolation: audit hook only (no Landlock on this kernel)" if abi == 0 else f"isolation: Landlock ABI {abi}") in out, out


def test_a_record_in_the_child_is_bounded():
    """The grader's records in the child keep RECORD entries: a loop that never ends is "timed out", not out of memory."""
    r = sandbox.Record()
    for i in range(10 * sandbox.RECORD):
        r.append(i)
    assert len(r) == sandbox.RECORD and r.n == 10 * sandbox.RECORD


def test_the_childs_text_is_escaped_to_one_printable_line():
    assert check.printable("a\n  PASS\x1b[2K\r\u202e") == "a\\n  PASS\\x1b[2K\\r\\u202e"
    assert len(check.printable("x" * 5000)) < 1300


@pytest.mark.parametrize("n, name, template, changes", corpus.HONEST, ids=[f"ex{h[0]}-{h[1]}" for h in corpus.HONEST])
def test_an_honest_solution_passes(n, name, template, changes, graded):
    ok, msg, _ = graded[(n, name)]
    assert ok, msg


def test_the_corpus_covers_every_exercise_and_a_hundred_mistakes_and_attacks():
    assert len(corpus.WRONG) >= 100 and len(corpus.ATTACKS) >= 10 and {e[0] for e in corpus.WRONG} == {1, 2, 3, 4, 5, 6}


def test_a_forced_exit_cannot_give_status_0(tmp_path):
    """The whole command, as a student runs it: a file that prints a PASS line and exits 0 gets FAIL, 1."""
    f = tmp_path / "ex1_forged.py"
    f.write_text(corpus.source(1, *next(e[2:4] for e in corpus.WRONG if e[1] == "print_pass_and_exit")))
    r = subprocess.run(CLI + ["1", "--file", str(f)], cwd=check.HERE.parent, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "  FAIL  exited with status 0 while running your code" in r.stdout, r.stdout + r.stderr
    assert "PASS  8 checks" not in r.stdout  # what the file printed is not passed on


def test_cli_says_fail_and_pass_and_refuses_a_missing_file(capsys, tmp_path):
    stub = tmp_path / "ex5_stub.py"  # written here, not read from the working stub
    stub.write_text("def block_error(a, b):\n    raise NotImplementedError\n")
    assert check.main(["5", "--file", str(stub), "--seed", "7"]) == 1
    out = capsys.readouterr().out
    assert "FAIL  block_error is not written yet" in out and "--seed 7]" in out and re.search(r"checked in \d+\.\d\d s", out), out
    assert check.main(["2", "--reference"]) == 0
    assert "PASS  9 checks:" in capsys.readouterr().out
    for argv, words in ((["6", "--file", str(tmp_path / "missing.py")], "no file"), (["7"], "no exercise '7'"), (["1", "--timeout", "x"], "invalid")):
        with pytest.raises(SystemExit) as e:
            check.main(argv)
        err = capsys.readouterr().err
        assert e.value.code == 2 and words in err and err.count("\n") == 1, err  # one line, no usage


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
