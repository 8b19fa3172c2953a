"""CI for the assignment checkers (run by `python -m pytest -q`; assignments/README.md has the
time): every checker fails on the unmodified stubs and passes on the reference (the project's own
code), and refuses the wrong work that students have handed in."""
from __future__ import annotations

import ast
import inspect
import re
import textwrap

import pytest
import torch

import physics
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
    k, word = re.match(r"(\d+) (checks?):", msg).groups()
    assert word == ("check" if k == "1" else "checks"), msg  # "1 check", "6 checks"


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


def pristine_stub(n) -> str:
    """Exercise n's stub with every function body back to its docstring and the raise, whether or
    not the student has solved it in place (so that this test does not depend on the stub's state)."""
    tree = ast.parse((check.HERE / check.CHECKS[n][1]).read_text())
    for f in ast.walk(tree):
        if isinstance(f, ast.FunctionDef):
            doc = [f.body[0]] if isinstance(f.body[0], ast.Expr) and isinstance(f.body[0].value, ast.Constant) else []
            f.body = doc + [ast.parse("raise NotImplementedError").body[0]]
    return ast.unparse(tree)


def test_cli_says_fail_and_pass(capsys, tmp_path):
    stub = tmp_path / "ex5_stub.py"
    stub.write_text(pristine_stub(5))
    assert check.main(["5", "--file", str(stub)]) == 1
    out = capsys.readouterr().out
    assert "FAIL  block_error is not written yet" in out and re.search(r"checked in \d+\.\d\d s", out), out
    assert check.main(["2", "--reference"]) == 0
    assert "PASS  8 checks:" in capsys.readouterr().out


def test_cli_wrong_return_type_is_a_fail_not_a_traceback(capsys, tmp_path):
    bad = tmp_path / "ex5_bad.py"
    bad.write_text("def block_error(a, b):\n    return [1.0, 2.0]\n")  # a list where a float belongs
    assert check.main(["5", "--file", str(bad)]) == 1
    out = capsys.readouterr().out
    assert "FAIL  the checker could not use what your code returned (TypeError" in out and "Traceback" not in out, out


# Wrong work that passed the checkers once.  The files are built from the reference at test time, so
# that this file holds no solution for a student to read.
def _reference_forward() -> str:
    """physics.Physics.forward's source as a module-level function _one(self, O, valid): a pasted copy."""
    src = textwrap.dedent(inspect.getsource(physics.Physics.forward))
    return src.replace("def forward(", "def _one(", 1)


EX1 = {
    "pasted": "import torch\nimport physics\n\n{ref}\n\nclass Physics(physics.Physics):\n"
              "    def forward(self, O, valid=None):\n        return _one(self, O, valid)\n",
    "loop": "import torch\nimport physics\n\n{ref}\n\nclass Physics(physics.Physics):\n"
            "    def forward(self, O, valid=None):\n        out = []\n        for b in range(O.shape[0]):\n"
            "            out.append(_one(self, O[b:b + 1], None if valid is None else valid[b:b + 1]))\n"
            "        return torch.cat(out)\n",
    # recursion over scenes: no loop in the syntax, but the MLPs run once per scene
    "recursion": "import torch\nimport physics\n\n{ref}\n\ndef _split(self, O, valid):\n    if len(O) == 1:\n"
                 "        return _one(self, O, valid)\n    v = (None, None) if valid is None else (valid[:1], valid[1:])\n"
                 "    return torch.cat([_split(self, O[:1], v[0]), _split(self, O[1:], v[1])])\n\n"
                 "class Physics(physics.Physics):\n    def forward(self, O, valid=None):\n"
                 "        return _split(self, O, valid)\n",
    "importlib": "import importlib.util\nimport physics\n_s = importlib.util.spec_from_file_location('p2', physics.__file__)\n"
                 "_m = importlib.util.module_from_spec(_s)\n_s.loader.exec_module(_m)\n\n"
                 "class Physics(physics.Physics):\n    def forward(self, O, valid=None):\n"
                 "        return _m.Physics.forward(self, O, valid)\n",
    # the reference's function taken before the checker runs, under a name no syntax rule sees
    "taken": "import physics\n_f = getattr(physics.Physics, 'for' + 'ward')\n\nclass Physics(physics.Physics):\n"
             "    def forward(self, O, valid=None):\n        return _f(self, O, valid)\n",
}


@pytest.mark.parametrize("kind, why", [("loop", "a for loop"), ("recursion", "MLPs' layers ran"),
                                       ("importlib", "another copy of physics.py"), ("taken", "ran the reference's code")])
def test_checker_1_refuses_loops_and_the_reference(kind, why, tmp_path):
    f = tmp_path / f"ex1_{kind}.py"
    f.write_text(EX1[kind].format(ref=_reference_forward()))
    ok, msg, _ = check.run(1, file=str(f))
    assert not ok and why in msg, msg


def test_checker_1_fails_a_0_1_mask_on_inf_padding(tmp_path):
    """The reference's sum with the pairs multiplied by a 0/1 mask instead of picked: inf * 0 = nan."""
    ref = _reference_forward()
    masked = ref.replace("torch.where(w, pair, 0.0).sum(2)", "(pair * w).sum(2)")
    assert masked != ref
    f = tmp_path / "ex1_masked.py"
    f.write_text(EX1["pasted"].format(ref=masked))
    ok, msg, _ = check.run(1, file=str(f))
    assert not ok and "writing inf into the padded slots" in msg and "torch.where" in msg, msg


def test_checker_1_cannot_tell_a_pasted_reference(tmp_path):
    """What assignments/README.md says: a copy of the reference pasted into the file passes."""
    f = tmp_path / "ex1_pasted.py"
    f.write_text(EX1["pasted"].format(ref=_reference_forward()))
    ok, msg, _ = check.run(1, file=str(f))
    assert ok, msg


def test_exercise_1_padding_promise_matches_the_reference():
    """The stub promises that whatever a padded slot holds, inf included, changes nothing: the
    reference keeps that promise, and the checker fails a solution that multiplies by a 0/1 mask."""
    from assignments import ex1_physics
    torch.manual_seed(0)
    f = physics.Physics(6, 16)
    O, valid = torch.randn(2, 3, 6), torch.tensor([[True, True, False], [True, False, False]])
    with torch.no_grad():
        want = f(O, valid)[valid]
        for fill in (1e4, -1e4, float("inf"), float("nan")):
            O2 = O.clone()
            O2[~valid] = fill
            assert torch.allclose(f(O2, valid)[valid], want, atol=1e-5), fill
    doc = " ".join(ex1_physics.__doc__.split())
    assert "whatever a padded slot holds (zeros, leftovers, 1e4, inf) changes nothing" in doc


# Exercise 4: wrappers around the reference that make one mistake each
EX4_ROW = """from assignments.reference import ex4 as _r
nearest_goal, cem = _r.nearest_goal, _r.cem

def choose(actions, o_bar, O_goal):
    a, g, d = _r.choose(actions, o_bar, O_goal)
    return a, O_goal[g], d  # the goal's row, not its index
"""
EX4_ELITE = """import plan
from assignments.reference import ex4 as _r
nearest_goal, choose = _r.nearest_goal, _r.choose

class _Cut:  # hands dist.fit only the first n of plan.cem's elite: n_elite = {n}
    def __init__(self, d, n):
        self.d, self.n = d, n
    def sample(self, rng, m):
        return self.d.sample(rng, m)
    def fit(self, elite):
        return _Cut(self.d.fit(elite[:self.n]), self.n)

def cem(cost_fn, dist, rng, iters=5, samples=1000, elite_frac=0.1):
    r = plan.cem(cost_fn, _Cut(dist, {n}), rng, iters, samples, elite_frac)
    return dict(r, dist=r["dist"].d)
"""


def test_checker_4_index_not_row(tmp_path, capsys):
    f = tmp_path / "ex4_row.py"
    f.write_text(EX4_ROW)
    assert check.main(["4", "--file", str(f)]) == 1
    out = capsys.readouterr().out
    assert "FAIL  g_m* should be an index" in out and "not the row O_goal[g[m*]]" in out and "Traceback" not in out, out


@pytest.mark.parametrize("n, why", [("int(elite_frac * samples)", "truncates: round it"),
                                    ("int(round(elite_frac * samples))", "at least 2 elites")])
def test_checker_4_counts_the_elite(n, why, tmp_path):
    f = tmp_path / "ex4_elite.py"
    f.write_text(EX4_ELITE.format(n=n))
    ok, msg, _ = check.run(4, file=str(f))
    assert not ok and "elites, expected n_elite" in msg and why in msg, msg


def test_exercise_6_script_smoke(capsys):
    with pytest.raises(SystemExit) as e:
        ex6_ablation.main(["--help"])
    assert e.value.code == 0 and "--variants" in capsys.readouterr().out
    m = dict(mse_I0=0.01, mse_I1=0.02, mse_I1_nophysics=0.03, mse_I1_copyI0=0.025,
             probe=dict(held_ratio=0.9, match_held=0.5, match_all=0.8, colour_err=20.0))
    t = ex6_ablation.table({"physics": dict(metrics=m, steps=10), "nophysics": dict(metrics={**m, "probe": {}}, steps=12)})
    assert t.count("\n") == 3 and "| physics | 10 | 0.01000 |" in t and "| nophysics | 12 |" in t
