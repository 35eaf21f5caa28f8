#!/usr/bin/env bash
# Commit a consistent snapshot of a running (or stopped) experiment folder, so that a long run
# survives the end of a session on a machine whose untracked files do not last.
#
#   benchmarks/snapshot_experiment.sh benchmarks/results/codesign/bridgewalker-cpu10h
#
# The jaxvox.experiment process writing the folder (found by its command line) is paused with
# SIGSTOP while the folder is staged and continued right after, so the commit holds the files
# as a kill -9 at that moment would leave them: every file is written to a temporary name and
# renamed (jaxvox/codesign/runfolder.py), and the runner resumes from any such state
# (`python -m jaxvox.experiment --resume FOLDER`). What is committed is the index staged during
# the pause, not the working tree after it; temporary files are ignored (.gitignore).
set -euo pipefail
exp="${1:?usage: $0 EXPERIMENT_FOLDER}"
[ -f "$exp/experiment.json" ] || { echo "error: $exp/experiment.json not found" >&2; exit 2; }
name="$(basename "$exp")"
if [ -n "$(git diff --cached --name-only -- . ":(exclude)$exp")" ]; then
    echo "error: other changes are staged; commit or unstage them first" >&2; exit 2
fi
pids="$(pgrep -f "jaxvox.experiment .*$name" || true)"
for p in $pids; do kill -STOP "$p"; done
trap 'for p in $pids; do kill -CONT "$p" 2>/dev/null || true; done' EXIT
git add -A -- "$exp"
for p in $pids; do kill -CONT "$p"; done
trap - EXIT
if git diff --cached --quiet -- "$exp"; then
    echo "nothing new in $exp"
    exit 0
fi
git commit -q -m "snapshot of the running experiment $name ($(date -u +%Y-%m-%dT%H:%MZ))"
git log --oneline -1
