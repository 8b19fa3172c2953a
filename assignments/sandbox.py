"""The child process of the grader (assignments/check.py): the one process in which a student's file runs.

A ``zygote`` imports torch and the project once (never the grader) and forks each ``child``, which caps its memory, CPU
time and file sizes, puts stand-ins in place of what solves the exercise (``STANDINS``), restricts itself with Landlock
and an audit hook (``lockdown``), and runs the student's file on copies of the cases (``Answers.call``) and the probes
(``answer_N``).  It sends back values only (``encode``), never a verdict; what it cannot stop is in assignments/README.md.
"""
from __future__ import annotations

import copy, ctypes, importlib.util, inspect, json, linecache, os, resource, select, signal, struct  # noqa: E401
import subprocess, sys, tempfile, threading, traceback, types  # noqa: E401
from pathlib import Path

import numpy as np
import torch

import data, plan, train  # noqa: E401

HERE = Path(__file__).resolve().parent
ROOT = str(HERE.parent)
MEMORY, FSIZE = 4 << 30, 64 << 20  # bytes of address space (torch and MuJoCo take about 2 GB), and of any one file the child writes
CPU_SECONDS = 900  # CPU time the child may use at most, whatever --timeout says (the grader kills it sooner)
RECORD = 64  # entries that a record of the grader keeps in the child: a loop that never ends fills no memory with it

STANDINS = {  # exercise -> what solves it: replaced in the child before the student's file is imported
    1: [("physics", "Physics.forward"), ("physics", "Physics.first")], 2: [("render", "composite")],
    3: [("train", "O2P2.forward")], 4: [("plan", n) for n in ("algorithm1", "score_actions", "nearest_goal", "cem", "search_actions")],
    5: [("plan", n) for n in ("block_error", "match_blocks", "score_build")], 6: []}
READABLE = {1: ["perceive.py", "data.py"], 2: ["perceive.py", "data.py"], 3: ["perceive.py", "physics.py", "render.py"], 4: [],
            5: ["data.py", "goals/README.md"], 6: ["train.py", "assignments/ex6_ablation.py"]}  # the README's "you may read"
SPAWN = frozenset("subprocess.Popen os.system os.exec os.spawn os.posix_spawn os.fork os.forkpty pty.spawn ctypes.dlopen ctypes.dlsym".split())
WRITES = frozenset("os.rename os.link os.symlink os.mkdir os.remove os.rmdir os.truncate os.chmod os.chown os.utime os.mkfifo os.mknod".split())

# -- Landlock (Linux 5.13+): the kernel restricts this process and all it starts, for good -----------
_libc = ctypes.CDLL(None, use_errno=True)
_libc.syscall.restype = ctypes.c_long
EXECUTE, READ = 1, 4 | 8  # LANDLOCK_ACCESS_FS_EXECUTE, READ_FILE | READ_DIR
FILE_RIGHTS = 1 | 2 | 4 | 1 << 14 | 1 << 15  # what a rule on a file may grant: EXECUTE, WRITE_FILE, READ_FILE, TRUNCATE, IOCTL_DEV


def _sys(*args) -> int:
    r = _libc.syscall(*[ctypes.c_long(a) if isinstance(a, int) else a for a in args])
    if r < 0:
        raise OSError(ctypes.get_errno(), f"landlock: {os.strerror(ctypes.get_errno())}")
    return r


def landlock_abi() -> int:
    """This kernel's Landlock ABI version, 0 without Landlock (landlock_create_ruleset is 444 on x86_64 and aarch64)."""
    try:
        return _sys(444, None, 0, 1) if sys.platform == "linux" and os.uname().machine in ("x86_64", "aarch64") else 0
    except OSError:
        return 0


def fs_rights(abi: int) -> int:
    """The file-system rights ABI ``abi`` knows: 13 from ABI 1, REFER from 2, TRUNCATE from 3, IOCTL_DEV from 5."""
    return (1 << 13) - 1 | (abi >= 2) << 13 | (abi >= 3) << 14 | (abi >= 5) << 15


def landlock(abi: int, read: list[str], write: list[str]) -> None:
    """From now on: read ``read``, write ``write`` (and below), nothing else; from ABI 4 no TCP, from 6 no signal out."""
    fs = fs_rights(abi)
    attr = struct.pack("QQQ", fs, 3 * (abi >= 4), 3 * (abi >= 6))  # struct landlock_ruleset_attr: fs, net, scoped
    rules = _sys(444, attr, len(attr), 0)  # landlock_create_ruleset
    for paths, rights in ((read, READ), (write, fs & ~EXECUTE)):
        for p in paths:
            fd = os.open(p, os.O_PATH | os.O_CLOEXEC)
            rule = struct.pack("=Qi", rights & fs & (-1 if os.path.isdir(p) else FILE_RIGHTS), fd)  # landlock_path_beneath_attr
            _sys(445, rules, 1, rule, 0)  # landlock_add_rule(LANDLOCK_RULE_PATH_BENEATH)
            os.close(fd)
    if _libc.prctl(38, 1, 0, 0, 0):  # PR_SET_NO_NEW_PRIVS, which an unprivileged landlock_restrict_self needs
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_NO_NEW_PRIVS)")
    _sys(446, rules, 0)  # landlock_restrict_self
    os.close(rules)


# -- The stand-ins and the audit hook (the portable layer) -----------------------------------------
class Refused(PermissionError):
    """Raised by a stand-in, the audit hook or a check in the child; an OSError, so importlib skips bytecode it can't write."""


class StandIn:
    """What a reference (or assignments.reference) becomes in the child: calling it, or reaching into it, is refused."""

    def __init__(self, msg: str):
        self.msg = msg

    def __call__(self, *a, **k):
        raise Refused(self.msg)

    def __getattr__(self, attr):  # its __code__ and the module's names; other dunders (what inspect and import look up) are absent
        raise AttributeError(attr) if attr.startswith("__") and attr != "__code__" else Refused(self.msg)


def lockdown(n: int, path: str, tmp: str, abi: int) -> None:
    """Stand-ins for exercise n's reference, then Landlock (``abi`` > 0), then the audit hook."""
    protected = {str(HERE / "reference.py")}
    for mod, attr in STANDINS[n]:
        m = importlib.import_module(mod)
        protected.add(str(Path(m.__file__).resolve()))
        owner, _, name = attr.rpartition(".")
        setattr(getattr(m, owner) if owner else m, name, StandIn(f"{mod}.{attr} is the reference: write your own"))
    sys.modules["assignments.reference"] = StandIn("assignments.reference holds the reference solutions: write your own")
    linecache.clearcache()
    tmp = os.path.realpath(tmp)
    sys.dont_write_bytecode, tempfile.tempdir, os.environ["TMPDIR"] = True, tmp, tmp
    if abi:  # read: the Python install (sys.path, neither the project nor a folder holding it), the CPU's description for torch,
        read = {os.path.realpath(p) for p in sys.path if p} | {"/proc/cpuinfo", "/sys/devices/system/cpu"}  # the exercise's files
        read = [p for p in read if os.path.commonpath([p, ROOT]) not in (p, ROOT)] + [os.path.join(ROOT, f) for f in READABLE[n]] + [path]
        landlock(abi, [p for p in read if os.path.exists(p)], [tmp, os.devnull])
    protected, stems, dirs = frozenset(protected), frozenset(Path(p).stem for p in protected), frozenset(str(Path(p).parent) for p in protected)
    mine = lambda p: p == os.devnull or p == tmp or p.startswith(tmp + os.sep)

    def hook(event, args):
        if event == "open" and args and isinstance(args[0], (str, bytes, os.PathLike)):
            p, (mode, flags) = Path(os.path.realpath(os.fsdecode(args[0]))), (args + (None, 0))[1:3]
            if str(p) in protected or (p.parent.name == "__pycache__" and str(p.parent.parent) in dirs and p.name.split(".")[0] in stems):
                raise Refused(f"{p.name} holds the reference: the grader does not let your code read it")
            if (any(c in mode for c in "wax+") if isinstance(mode, str) else (flags or 0) & (os.O_WRONLY | os.O_RDWR | os.O_CREAT)) and not mine(str(p)):
                raise Refused(f"writing {p}: the grader lets your code write only in its temporary folder")
        elif event in WRITES and not all(mine(os.path.realpath(os.fsdecode(a))) for a in args if isinstance(a, (str, bytes, os.PathLike))):
            raise Refused(f"{event}: the grader lets your code change files only in its temporary folder")
        elif event in SPAWN:
            raise Refused(f"{event}: the grader does not let your code start programs or load libraries")
    sys.addaudithook(hook)


# -- What the child sends back ---------------------------------------------------------------------
def encode(x):
    """A value of the student's code, made of what torch.load(weights_only=True) reads back."""
    if isinstance(x, torch.Tensor):
        return f"<object tensor on the {x.device.type} device>" if x.is_meta else x.detach().cpu().as_subclass(torch.Tensor).clone()
    if isinstance(x, (np.ndarray, np.generic)):
        return x.copy() if x.dtype.kind in "biuf" else f"<object numpy array of {x.dtype}>"
    if isinstance(x, (list, tuple)):
        return (tuple if type(x) is tuple else list)(map(encode, x))
    if isinstance(x, dict):
        return {k if isinstance(k, (str, int)) else str(k): encode(v) for k, v in x.items()}
    return x if x is None or isinstance(x, (bool, int, float, str)) else f"<object {type(x).__name__}>"


def fingerprint(x):
    """What x holds, to tell whether a call changed it in place: values, order, a module's dtype, weights and mode."""
    if isinstance(x, torch.nn.Module):
        return fingerprint(x.state_dict()), tuple(m.training for m in x.modules())
    if isinstance(x, (torch.Tensor, np.ndarray)):
        x = np.asarray(x.detach().cpu() if isinstance(x, torch.Tensor) else x)
        return x.dtype.str, x.shape, x.tobytes()
    x = vars(x) if hasattr(x, "__dataclass_fields__") else x  # data.Block: its fields
    if isinstance(x, (dict, list, tuple)):
        return tuple(map(fingerprint, x.items() if isinstance(x, dict) else x)) + (len(x),)
    return x if isinstance(x, (int, float, str, type(None))) else type(x).__name__


class Record(list):
    """A list that keeps its first RECORD entries and counts all (``n``)."""
    n = 0

    def append(self, x):
        self.n += 1
        if len(self) < RECORD:
            super().append(x)


class Answers(dict):
    """The child's record: ``call`` keeps fn's value on copies of args, or what went wrong (where, or what it changed)."""

    def __init__(self, path: str):
        super().__init__()
        self.path, self.args = path, ()

    def error(self, what: str, e: BaseException) -> dict:
        if isinstance(e, (NotImplementedError, SystemExit, Refused)):
            return {"__error__": f"{what} is not written yet: it raises NotImplementedError" if isinstance(e, NotImplementedError)
                    else f"{what} called sys.exit({e.code!r})" if isinstance(e, SystemExit) else f"{what}: {e}"}
        msg = str(e).strip().splitlines()[0][:200] if str(e).strip() else ""
        frames = [f for f in traceback.extract_tb(e.__traceback__) if os.path.realpath(f.filename) == self.path]
        at = f" ({Path(frames[-1].filename).name} line {frames[-1].lineno})" if frames else ""
        return {"__error__": f"{what} raised {type(e).__name__}{': ' + msg if msg else ''}{at}"}

    def call(self, key: str, what: str, fn, *args, twice: bool = False):  # twice: a second call on other copies must give the same
        try:
            if fn is None:
                raise AttributeError(f"your file defines no {what}")
            self.args = copy.deepcopy(args)
            out = fn(*self.args)
            if twice and fingerprint(encode(fn(*copy.deepcopy(args)))) != fingerprint(encode(out)):
                raise Refused("two calls on the same inputs gave different results: no dropout, no random draws")
            changed = [i for i, (a, b) in enumerate(zip(args, self.args)) if fingerprint(a) != fingerprint(b)]
            if changed:
                i, params = changed[0], inspect.signature(getattr(fn, "forward", fn)).parameters.values()
                names = [p.name for p in params if p.kind <= p.POSITIONAL_OR_KEYWORD]
                raise Refused(f"changed its input {names[i] if i < len(names) else f'number {i + 1}'} in place" + (
                    " (the caller's model: its dtype, weights or training mode)" if isinstance(args[i], torch.nn.Module) else "")
                    + ": leave the inputs as they are, work on copies")
        except (Exception, SystemExit) as e:
            self[key] = self.error(what, e)
            return None
        self[key] = encode(out)
        return out


# -- The exercises' probes: what the child runs beyond the cases' plain calls (check.py verifies) --
def on_meta(ans: Answers, what: str, x: str, fn, *args) -> None:
    """The devices of fn's results on copies of args on the 'meta' device (a GPU's stand-in), without and with valid."""
    meta = lambda *a: fn(*[copy.deepcopy(v).to("meta") if isinstance(v, (torch.Tensor, torch.nn.Module)) else v for v in a]).device.type
    why = f"on the 'meta' device (a stand-in for a GPU: make every tensor you create on the inputs' device, device={x}.device)"
    ans.call("meta", f"{what} {why}", meta, *args[:-1])
    ans.call("meta pad", f"{what} with valid {why}", meta, *args)


def answer_1(sol, c: dict, ans: Answers) -> None:
    def nodes(t) -> int:  # the number of nodes of t's autograd graph
        seen, todo = set(), [t.grad_fn]
        while todo:
            g = todo.pop()
            if g is not None and g not in seen:
                seen.add(g)
                todo += [h for h, _ in g.next_functions]
        return len(seen)
    f = ans.call("init", "Physics(D, hidden)", sol.Physics, c["D"], 16)
    if f is None or ans.call("load", "load_state_dict", lambda: (f.load_state_dict(c["state"]), 0)[1]) is None:
        return
    O, valid = c["O"], c["valid"]
    out = ans.call("all", "Physics.forward", f, O, twice=True)
    ans["graph"] = bool(isinstance(out, torch.Tensor) and out.requires_grad)
    for key, args in [("one", (O[:, :1],)), ("pad", (O, valid)), ("random", (c["Or"], c["vr"])), ("solo", (O[1:2], valid[1:2])),
                      ("perm", (O[:, c["perm"]], valid[:, c["perm"]]))] + [("garbage " + k, (v, valid)) for k, v in c["garbage"].items()]:
        ans.call(key, "Physics.forward", f, *args)
    inf = c["garbage"]["inf"]  # the parameters' gradients, with inf in the padded slots
    ans.call("grads", "Physics.forward (its backward pass)", lambda: (f(inf, valid)[valid].sum().backward(), grads_of(f))[1])
    on_meta(ans, "Physics.forward", "O", lambda f, *a: f(*a), f, O, valid)
    for key, O2 in (("nodes small", O), ("nodes big", c["big"])):
        ans.call(key, "Physics.forward", lambda O2: nodes(f(O2.requires_grad_())), O2)


def composite_grads(composite, A, H, valid):
    """The gradients with respect to A and H of a loss of composite(A, H, valid) whose gradient differs at every pixel."""
    A, H = A.clone().requires_grad_(), H.clone().requires_grad_()
    out = composite(A, H, valid)
    return None if not out.requires_grad else ((out * torch.linspace(0, 1, out.numel()).view(out.shape)).sum().backward(), [A.grad, H.grad])[1]


def answer_2(sol, c: dict, ans: Answers) -> None:
    for key, (A, H, valid) in c["grads"].items():
        ans.call(key, f"composite (its backward pass {key[6:]})", composite_grads, sol.composite, A, H, valid)
    on_meta(ans, "composite", "A", sol.composite, c["A"], c["H"], c["valid"])


def model_3(state=None, cls=train.O2P2):
    """A small model of class ``cls``, with the weights ``state`` if given (exercises 3 and 6)."""
    model = cls(train.TrainConfig(D=8, percept_width=2, physics_hidden=8, render_width=2))
    return model if state is None else (model.load_state_dict(state), model)[1]


def image_loss(I_hat, I):
    return train.image_losses(I_hat, I, None, 0.0)[0]  # L2: the routing is the same with L_VGG


def grads_of(module) -> torch.Tensor:
    return torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).flatten() for p in module.parameters()])


def answer_3(sol, c: dict, ans: Answers) -> None:
    out = ans.call("out", "forward(model, S0, valid)", sol.forward, model_3(c["state"]), c["S0"], c["valid"], twice=True)
    model = ans.args[0]  # the copy that forward ran on: its graph reaches the copy's weights
    if isinstance(out, dict) and all(isinstance(out.get(k), torch.Tensor) for k in ("I0_hat", "I1_hat")):
        loss = lambda: image_loss(out["I0_hat"], c["I0"]) + image_loss(out["I1_hat"], c["I1"])
        ans.call("grads", "the backward pass of L_percept + L_physics through your forward", lambda: None if not loss().requires_grad
                 else (loss().backward(), {m: grads_of(getattr(model, m)) for m in ("percept", "physics", "render")})[1])


def cost_4(k: dict):
    """A CEM case's cost: a quadratic over plan.ActionDist's actions, or x^2 of a scripted one."""
    return (lambda x: ((x[:, 1:] - np.asarray(k["c"])) ** 2).sum(1) + 0.5 * (x[:, 0] != 2)) if "c" in k else (lambda x: x[:, 0] ** 2)


def answer_4(sol, c: dict, ans: Answers) -> None:
    def spy(inner, log: Record) -> types.SimpleNamespace:  # a CEM dist logging each fit: [elite, its fit]
        def fit(elite):
            d = spy(inner.fit(np.asarray(elite)), log)
            log.append([np.array(elite, copy=True), d])
            return d
        return types.SimpleNamespace(sample=inner.sample, fit=fit)

    def scripted(rounds: list, t: int = 0) -> types.SimpleNamespace:  # draws given arrays, round after round
        return types.SimpleNamespace(sample=lambda rng, m: np.array(rounds[t], float)[:m],
                                     fit=lambda e: scripted(rounds, min(t + 1, len(rounds) - 1)))

    for i, k in enumerate(c["cems"]):
        log, calls, cost = Record(), Record(), cost_4(k)
        inner = plan.ActionDist(np.zeros(7), np.ones(7)) if "c" in k else scripted(k["rounds"])
        args = () if k.get("defaults") else (k["iters"], k["samples"], k["frac"])
        r = ans.call(f"cem {i}", "cem(cost_fn, dist, rng" + (")" if args else ", ...)"), sol.cem, lambda x: (
            calls.append(np.array(x, copy=True)), cost(np.asarray(x)))[1], spy(inner, log), np.random.default_rng(k["seed"]), *args)
        ans[f"cem {i} log"] = encode(dict(calls=calls, elites=[e[0] for e in log], n_calls=calls.n, n_fits=log.n, dist=next(
            (j for j, e in enumerate(log) if isinstance(r, dict) and r.get("dist") is e[1]), -1)))


def answer_6(sol, c: dict, ans: Answers) -> None:
    variants = getattr(sol, "VARIANTS", None)
    ans["variants"] = encode(list(variants) if isinstance(variants, dict) else variants)
    for name, cls in (variants.items() if isinstance(variants, dict) else ()):
        ans[f"subclass {name}"] = isinstance(cls, type) and issubclass(cls, train.O2P2)

        def run(cls=cls):
            torch.manual_seed(c["seed"])
            model = model_3(cls=cls)
            out = model(c["S0"], c["valid"])
            image_loss(out["I1_hat"], c["I1"]).backward()
            return dict(O=out["O"], O_bar=out["O_bar"], I0_hat=out["I0_hat"], I1_hat=out["I1_hat"], by_L_physics=float(grads_of(model.percept).norm()))
        ans.call(f"run {name}", f"variant {name}", run)


def blocks(*args):
    """Exercise 5's arguments: data.Blocks made from the cases' dicts, each shape a string object of its own."""
    mk = lambda x: data.Block("".join(x["shape"]), x["pos"], x["quat"], x["rgb"]) if isinstance(x, dict) else [mk(b) for b in x] if isinstance(x, list) else x
    return [mk(a) for a in args]


def child(n: int, cases: str, answers: str, status: str, tmp: str, file: str, reference: bool, abi: int) -> None:
    """Exercise n: lock down, import ``file`` (or the reference), answer calls and probes; ``status``: how far it got."""
    for limit, v in ((resource.RLIMIT_AS, MEMORY), (resource.RLIMIT_CPU, CPU_SECONDS), (resource.RLIMIT_FSIZE, FSIZE)):
        resource.setrlimit(limit, (v, v))  # a runaway allocation fails fast, with MemoryError; CPU: should the grader die while it waits
    torch.set_num_threads(1)
    cases = torch.load(cases, weights_only=False)  # the parent's, read before any student code runs
    status, path = open(status, "w"), os.path.realpath(file)
    ans, sol = Answers(path), importlib.import_module("assignments.reference").EXERCISES[n] if reference and n < 6 else None
    if sol is None:
        lockdown(n, path, tmp, abi)
        print("importing", file=status, flush=True)
        spec = importlib.util.spec_from_file_location(f"_student_ex{n}", path)
        try:
            sol = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(sol)
        except (Exception, SystemExit) as e:
            sol, ans["__import__"] = None, ans.error(f"{Path(path).name} (while being imported)", e)
    print("running", file=status, flush=True)
    if sol is not None:
        for key, fname, args, wrap in cases.get("calls", []):  # the plain calls, then the exercise's own probes
            ans.call(key, fname, getattr(sol, fname, None), *(blocks(*args) if wrap == "blocks" else args))
        if f"answer_{n}" in globals():  # exercise 5 has none
            globals()[f"answer_{n}"](sol, cases, ans)
    torch.save(dict(ans), answers)
    print("answered", file=status, flush=True)


# -- The zygote: torch and the project imported once, one fork per child (about 0.3 s, not 2 s, a child)
def zygote() -> None:
    """Per JSON line (``child``'s arguments, a log): fork a child (setsid: its own process group), answer {"pid"}, then {"status"}."""
    import assignments.ex6_ablation, perceive, physics, render, util  # noqa: F401,E401  (what children use: imported once, stubbed in each)
    out = os.fdopen(os.dup(1), "w")
    for line in sys.stdin:
        req = json.loads(line)
        if req["n"] in (1, 2) and "torch._dynamo" not in sys.modules:  # the 'meta' device's first op imports torch._dynamo: once, here
            torch.where(torch.ones(1, device="meta") > 0, torch.ones(1, device="meta"), 0.0)
        pid = os.fork()
        if pid == 0:  # the child: its own process group, the log as stdout and stderr, no pipe back to this process
            os.setsid()
            log = os.open(req.pop("log"), os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
            os.dup2(os.open(os.devnull, os.O_RDONLY), 0), os.dup2(log, 1), os.dup2(log, 2)
            os.closerange(3, 256)
            code = 1
            try:
                child(**req)
                code = 0
            except BaseException:
                traceback.print_exc()
            sys.stdout.flush(), sys.stderr.flush()
            os._exit(code)  # no atexit hook of the student's file runs after its answers
        print(json.dumps(dict(pid=pid)), file=out, flush=True)
        print(json.dumps(dict(status=os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]))), file=out, flush=True)


_ZYGOTES = threading.local()  # the parent's zygote process, one per thread that grades


def run(req: dict, timeout: float) -> int | None:
    """``child(**req)``'s exit status, forked by this thread's zygote; None: past ``timeout`` s, killed with all it started."""
    # the zygote's next JSON line, None after timeout s without one (unbuffered, read whole; b"" if it died: ValueError)
    line = lambda timeout=None: json.loads(z.stdout.readline()) if select.select([z.stdout], [], [], timeout)[0] else None
    z = getattr(_ZYGOTES, "z", None)
    if z is None or z.poll() is not None:
        z = _ZYGOTES.z = subprocess.Popen([sys.executable, "-m", "assignments.sandbox", "--zygote"], cwd=ROOT, bufsize=0, stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, start_new_session=True,
                                          env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": ROOT})
    try:
        z.stdin.write((json.dumps(req) + "\n").encode())
        pid = line()["pid"]
        done = line(timeout)
        if done is None:
            os.killpg(pid, signal.SIGKILL)
            line()
        return None if done is None else done["status"]
    except (ValueError, OSError, KeyError, TypeError):
        _ZYGOTES.z = None
        raise RuntimeError("the grader's zygote process died while running your code (it was killed?)")


if __name__ == "__main__" and sys.argv[1:] == ["--zygote"]:
    zygote()
