"""The child process of the grader (assignments/check.py): the one process in which a student's file runs.

    python -m assignments.check 1      # the grader starts one child per exercise, through a zygote

The zygote (``zygote``, at the end) imports torch and the project once and forks each child, so a
child starts in a fraction of a second.  In order, ``child`` caps its memory and CPU time, reads
the parent's cases, puts stand-ins in place of what solves
the exercise (``STANDINS``) and of assignments.reference, and adds an audit hook that refuses to
open their source or bytecode, to write inside the project and to start programs (an audit hook
cannot be removed).  Then it imports the student's file, runs it on the cases (``Answers.call``:
the value, or the exception as a message that names its line in the file) and writes the answers,
made of what ``torch.load(weights_only=True)`` reads back (``encode``).  It gives no verdict: the
parent computes the reference answers itself and compares.  What it cannot stop is in
assignments/README.md.
"""
from __future__ import annotations

import importlib
import importlib.util
import linecache
import os
import sys
import time
import traceback
import types
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
MEMORY = 4 << 30  # bytes of address space the child may map (torch and MuJoCo take about 2 GB)
CPU_SECONDS = 900  # CPU time the child may use at most, whatever --timeout says (the grader kills it sooner)


STANDINS = {  # exercise -> what solves it: replaced in the child before the student's file is imported
    1: [("physics", "Physics.forward"), ("physics", "Physics.first")], 2: [("render", "composite")],
    3: [("train", "O2P2.forward")], 4: [("plan", n) for n in ("algorithm1", "score_actions", "nearest_goal", "cem", "search_actions")],
    5: [("plan", n) for n in ("block_error", "match_blocks", "score_build")], 6: []}


class Refused(PermissionError):
    """Raised by a stand-in or the audit hook.  An OSError, so that importlib quietly skips the bytecode
    cache it may not write."""


class StandIn:
    """What a reference becomes in the child: calling it, or reaching for its code, is refused."""

    def __init__(self, name: str):
        self.msg = f"{name} is the reference: write your own"

    def __call__(self, *a, **k):
        raise Refused(self.msg)

    @property
    def __code__(self):
        raise Refused(self.msg)


class RefusedModule(types.ModuleType):
    def __getattr__(self, attr):
        if attr.startswith("__"):  # what inspect and import look up on every module: absent, not refused
            raise AttributeError(attr)
        raise Refused("assignments.reference holds the reference solutions: write your own")


def lockdown(n: int) -> None:
    """Stand-ins for exercise n's reference, then the audit hook."""
    protected = {str(HERE / "reference.py")}
    for mod, attr in STANDINS[n]:
        m = importlib.import_module(mod)
        protected.add(str(Path(m.__file__).resolve()))
        owner, _, name = attr.rpartition(".")
        setattr(getattr(m, owner) if owner else m, name, StandIn(f"{mod}.{attr}"))
    sys.modules["assignments.reference"] = RefusedModule("assignments.reference")
    stems, dirs, root = {Path(p).stem for p in protected}, {str(Path(p).parent) for p in protected}, str(HERE.parent)
    linecache.clearcache()
    spawn = {"subprocess.Popen", "os.system", "os.exec", "os.spawn", "os.posix_spawn", "os.fork", "os.forkpty", "pty.spawn"}

    def hook(event, args):
        if event == "open" and args and isinstance(args[0], (str, bytes, os.PathLike)):
            p = Path(os.path.realpath(os.fsdecode(args[0])))
            if str(p) in protected or (p.parent.name == "__pycache__" and str(p.parent.parent) in dirs and p.name.split(".")[0] in stems):
                raise Refused(f"{p.name} holds the reference: the grader does not let your code read it")
            mode, flags = (args + (None, 0))[1:3]
            writes = any(c in mode for c in "wax+") if isinstance(mode, str) else bool((flags or 0) & (os.O_WRONLY | os.O_RDWR | os.O_CREAT))
            if writes and str(p).startswith(root):
                raise Refused(f"writing {p} inside the project: the grader does not let your code change files")
        elif event in spawn:
            raise Refused(f"{event}: the grader does not let your code start programs")
    sys.addaudithook(hook)


def encode(x):
    """A value of the student's code, made of what torch.load(weights_only=True) reads back."""
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().as_subclass(torch.Tensor).clone()
    if isinstance(x, (np.ndarray, np.generic)):
        return x.copy() if x.dtype.kind in "biuf" else f"<object numpy array of {x.dtype}>"
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    if isinstance(x, (list, tuple)):
        return tuple(map(encode, x)) if type(x) is tuple else list(map(encode, x))
    if isinstance(x, dict):
        return {k if isinstance(k, (str, int)) else str(k): encode(v) for k, v in x.items()}
    return f"<object {type(x).__name__}>"


class Answers(dict):
    """The child's record: ``ans.call(key, what, fn, *args)`` runs the student's fn and keeps its value, or
    the exception as a message that names its line in the student's file; it returns the raw value."""

    def __init__(self, path: str):
        super().__init__()
        self.path = path

    def error(self, what: str, e: BaseException) -> dict:
        if isinstance(e, (NotImplementedError, SystemExit, Refused)):
            return {"__error__": f"{what} is not written yet: it raises NotImplementedError" if isinstance(e, NotImplementedError)
                    else f"{what} called sys.exit({e.code!r})" if isinstance(e, SystemExit) else f"{what}: {e}"}
        msg = str(e).strip().splitlines()[0][:200] if str(e).strip() else ""
        frames = [f for f in traceback.extract_tb(e.__traceback__) if os.path.realpath(f.filename) == self.path]
        at = f" ({Path(frames[-1].filename).name} line {frames[-1].lineno})" if frames else ""
        return {"__error__": f"{what} raised {type(e).__name__}{': ' + msg if msg else ''}{at}"}

    def call(self, key: str, what: str, fn, *args):
        try:
            out = fn(*args)
        except (Exception, SystemExit) as e:
            self[key] = self.error(what, e)
            return None
        self[key] = encode(out)
        return out


def child(n: int, cases_path: str, answers_path: str, status_path: str, path: str, student: bool, sol=None, probe=None) -> None:
    """Exercise n in this process: lock down (``student``), import the file at ``path`` (or take ``sol``,
    the reference), answer the cases' plain ``calls`` and then ``probe``'s, write the answers.  The
    status file says how far it got: importing, running, answered."""
    import resource
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY, MEMORY))  # a runaway allocation fails fast, with MemoryError
    resource.setrlimit(resource.RLIMIT_CPU, (CPU_SECONDS, CPU_SECONDS))  # a backstop, should the grader die while it waits
    torch.set_num_threads(1)
    cases = torch.load(cases_path, weights_only=False)  # the parent's, read before any student code runs
    status, path, ans = open(status_path, "w"), os.path.realpath(path), Answers(os.path.realpath(path))
    if student:
        lockdown(n)
        print("importing", file=status, flush=True)
        spec = importlib.util.spec_from_file_location(f"_student_ex{n}", path)
        try:
            sol = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(sol)
        except (Exception, SystemExit) as e:
            name, sol = Path(path).name, None
            ans["__import__"] = {"__error__": f"{name} called sys.exit({e.code!r}) while being imported" if isinstance(e, SystemExit)
                                 else f"{name}, while being imported: {e}" if isinstance(e, Refused)
                                 else ans.error(f"{name} does not import:", e)["__error__"].replace(" raised", "")}
    print("running", file=status, flush=True)
    if sol is not None:
        for key, fname, args, wrap in cases.get("calls", []):  # the plain calls, then the exercise's own probes
            ans.call(key, fname, WRAPS[wrap], getattr(sol, fname, None) or missing(fname), *args)
        if probe is not None:
            probe(sol, cases, ans)
    with open(answers_path, "wb") as f:
        torch.save(dict(ans), f)
    print("answered", file=status, flush=True)


def missing(fname: str):
    def absent(*a):
        raise AttributeError(f"your file defines no {fname}")
    return absent


def blocks(fn, *args):
    """Exercise 5's functions on data.Blocks made from the cases' dicts."""
    from data import Block
    mk = lambda x: Block(x["shape"], x["pos"], x["quat"], x["rgb"]) if isinstance(x, dict) else [mk(b) for b in x] if isinstance(x, list) else x
    return fn(*map(mk, args))


def watched(fn, goal, built, *a) -> dict:
    """Exercise 5's functions on Blocks: the answer, and whether they changed their inputs."""
    g, b = blocks(lambda *x: x, goal, built)
    snap = lambda: [(id(x), x.shape, x.pos.tolist(), x.rgb.tolist()) for x in g + b] + [len(g)]
    before = snap()
    out = fn(g, b, *a)
    return dict(out=out, mutated=snap() != before)


WRAPS = {"": lambda fn, *a: fn(*a), "blocks": blocks, "watched": watched}  # how a plain call runs the student's function


# ----------------------------------------------------------------------------------------------
# The zygote: torch and the project imported once, one fork per child (about 0.3 s, not 2 s, a child)
# ----------------------------------------------------------------------------------------------
def zygote() -> None:
    """``python -m assignments.sandbox --zygote``: read one JSON request a line (argv for
    ``python -m assignments.check``, a log path), fork a child that runs it in a new process group with its
    output in the log and none of this process's pipes, and answer {"pid"} at once and {"status"} when
    it ends.  It imports the project but never assignments.reference, and runs no torch op itself."""
    import json
    import physics, render, train, plan, data  # noqa: F401,E401  (what the children use: imported once, stubbed in each child)
    from assignments import check
    out = os.fdopen(os.dup(1), "w")
    for line in sys.stdin:
        req = json.loads(line)
        pid = os.fork()
        if pid == 0:  # the child: its own process group, the log as stdout and stderr, no pipe back to this process
            os.setsid()
            log = os.open(req["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
            os.dup2(os.open(os.devnull, os.O_RDONLY), 0), os.dup2(log, 1), os.dup2(log, 2)
            os.closerange(3, 256)
            try:
                code = check.main(req["argv"])
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else 1
            except BaseException:
                traceback.print_exc()
                code = 1
            sys.stdout.flush(), sys.stderr.flush()
            os._exit(code)
        print(json.dumps(dict(pid=pid)), file=out, flush=True)
        _, status = os.waitpid(pid, 0)
        print(json.dumps(dict(status=os.waitstatus_to_exitcode(status))), file=out, flush=True)


class Zygote:
    """The parent's handle on one zygote process (one per thread that grades)."""

    def __init__(self):
        import subprocess
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(HERE.parent)}
        self.p = subprocess.Popen([sys.executable, "-m", "assignments.sandbox", "--zygote"], cwd=HERE.parent, env=env, bufsize=0,
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, start_new_session=True)
        self.buf = b""

    def line(self, timeout: float | None = None) -> dict | None:
        """The zygote's next JSON line, or None after ``timeout`` seconds without one."""
        import json
        import select
        end = None if timeout is None else time.monotonic() + timeout
        while b"\n" not in self.buf:
            wait = None if end is None else max(end - time.monotonic(), 0)
            if not select.select([self.p.stdout], [], [], wait)[0]:
                return None
            chunk = os.read(self.p.stdout.fileno(), 4096)
            if not chunk:
                raise RuntimeError("the grader's zygote process ended")
            self.buf += chunk
        text, self.buf = self.buf.split(b"\n", 1)
        return json.loads(text)

    def run(self, argv: list[str], log: str, timeout: float) -> int | None:
        """The exit status of ``python -m assignments.check *argv`` in a forked child (None: it ran past
        ``timeout`` seconds and was killed)."""
        import json
        import signal
        self.p.stdin.write((json.dumps(dict(argv=argv, log=log)) + "\n").encode())
        pid = self.line()["pid"]
        done = self.line(timeout)
        if done is None:
            os.killpg(pid, signal.SIGKILL)  # the child and anything it started
            self.line()
        return None if done is None else done["status"]


_ZYGOTES = __import__("threading").local()


def run(argv: list[str], log: str, timeout: float) -> int | None:
    """``Zygote.run`` on this thread's zygote, started on first use and again if it died."""
    z = getattr(_ZYGOTES, "z", None)
    if z is None or z.p.poll() is not None:
        z = _ZYGOTES.z = Zygote()
    try:
        return z.run(argv, log, timeout)
    except (RuntimeError, ValueError, BrokenPipeError, KeyError):
        _ZYGOTES.z = None
        raise RuntimeError("the grader's zygote process died while running your code (it was killed?)")


if __name__ == "__main__" and sys.argv[1:] == ["--zygote"]:
    zygote()
