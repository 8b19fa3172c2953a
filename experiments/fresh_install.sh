#!/usr/bin/env bash
# experiments/fresh_install.sh -- what a new user gets: a fresh clone, a new venv, `pip install -r
# requirements.txt`, then the README's two commands and the Sawyer at --limit 1.
#
#     bash experiments/fresh_install.sh public    # pip's public-index choice (PyPI): torch's CUDA build, with triton
#     bash experiments/fresh_install.sh local     # this machine's pip settings (here: local wheels, torch's CPU build)
#
# `public` runs pip in a clean environment (env -i, an empty HOME, PATH = the venv), so no pip
# settings or variables of this machine apply: that is what `pip install torch==2.13.0` does on a
# user's Linux machine.  It needs internet (about 4.8 GB).  Each command's last line is printed with
# the torch build it ran on; the venv's size and the install time come first.  Set KEEP=1 to keep
# the temp folder (its path is printed), REPO=... to clone another checkout (default: this one),
# PIP_CACHE=DIR to reuse pip's downloads between runs.
set -uo pipefail
main() {  # the whole script is read before it runs, so editing it meanwhile cannot change a running one
MODE="${1:-public}"
case "$MODE" in public|local) ;; *) echo "usage: bash experiments/fresh_install.sh public|local" >&2; exit 2 ;; esac
REPO="${REPO:-$(cd "$(dirname "$0")/.." && pwd)}"
PY="${PYTHON:-$(command -v python3)}"
TMP="$(mktemp -d /tmp/o2p2_fresh.XXXXXX)"
[ "${KEEP:-0}" = 1 ] || trap 'rm -rf "$TMP"' EXIT
echo "fresh install ($MODE) in $TMP, from $REPO ($(git -C "$REPO" rev-parse --short HEAD))"
git clone -q "$REPO" "$TMP/o2p2" || exit 1
"$PY" -m venv "$TMP/venv" || exit 1
mkdir -p "$TMP/home"
if [ "$MODE" = public ]; then
  RUN=(env -i "HOME=$TMP/home" "PATH=$TMP/venv/bin:/usr/bin:/bin" "MUJOCO_GL=${MUJOCO_GL:-egl}")
  [ -n "${PIP_CACHE:-}" ] && RUN+=("PIP_CACHE_DIR=$PIP_CACHE")
else
  RUN=(env "PATH=$TMP/venv/bin:$PATH")
fi
cd "$TMP/o2p2" || exit 1
t0=$(date +%s)
"${RUN[@]}" pip install -q -r requirements.txt > "$TMP/install.log" 2>&1 || { tail -5 "$TMP/install.log"; exit 1; }
t1=$(date +%s)
BUILD="$("${RUN[@]}" python -c 'import torch, importlib.util as u; print("torch " + torch.__version__ + ", triton " + ("yes" if u.find_spec("triton") else "no") + ", cuda available " + str(torch.cuda.is_available()))')"
echo "install: $((t1 - t0)) s, venv $(du -sh "$TMP/venv" | cut -f1), $BUILD"
status=0
step() {  # step [-x] NAME COMMAND...: run it in the clean environment, print its exit code and last line
  local expect_fail=0; [ "$1" = -x ] && { expect_fail=1; shift; }  # -x: a clean one-line refusal is the pass
  local name="$1"; shift
  local t=$(date +%s)
  "${RUN[@]}" "$@" > "$TMP/$name.log" 2>&1
  local rc=$?
  if [ $expect_fail = 1 ]; then
    [ $rc = 2 ] && [ "$(grep -c Traceback "$TMP/$name.log")" = 0 ] || status=1  # 2: the project's one-line error
  else
    [ $rc = 0 ] || status=1
  fi
  printf '%-28s rc %-3s %4ss  | %s\n' "$name" "$rc" "$(( $(date +%s) - t ))" "$(grep -v '^\s*$' "$TMP/$name.log" | tail -1)"
}
step "train.py --tiny" python train.py --tiny
step "pytest -q" python -m pytest -q
step "sawyer_eval --limit 1" python -m experiments.sawyer_eval --limit 1
step "plan.py --limit 1" python plan.py --goals goals/pyramid --limit 1
step "table1 --limit 1" python -m experiments.table1 --goals goals --limit 1 --table-methods ours
step "validate --limit 1" python -m experiments.validate results/o2p2_medium.pt --limit 1
step "assignments.check" python -m assignments.check --reference
if "${RUN[@]}" python -c 'import torch, sys; sys.exit(not torch.cuda.is_available())'; then
  step "plan.py --device cuda" python plan.py --goals goals/pyramid --limit 1 --device cuda
else  # no GPU: the one-line refusal is what passes
  step -x "plan.py --device cuda" python plan.py --goals goals/pyramid --limit 1 --device cuda
fi
echo "fresh install ($MODE): $([ $status = 0 ] && echo 'every step passed' || echo 'A STEP FAILED'), $BUILD"
return $status
}
main "$@"
