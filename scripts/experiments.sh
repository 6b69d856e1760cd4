#!/usr/bin/env bash
# Runs every experiment (gcq experiment NAME) with one preset and collects their
# results.md files into one Markdown file. Usage: scripts/experiments.sh [quick|full] [OUT.md]
# Set up first (scripts/setup.sh). Each experiment resumes where an interrupted one stopped.
set -euo pipefail
cd "$(dirname "$0")/.."
preset=${1:-quick}
out=${2:-runs/experiments/all-$preset.md}
./scripts/setup.sh
gcq=./build/gcq
mkdir -p runs/experiments
{
  echo "# GCQ experiments ($preset preset)"
  echo
} > "$out.tmp"
for name in codes init-length pred-length action-noise scaling compare static; do
  extra=()
  # pred-length evaluates the model that init-length trained.
  [ "$name" = pred-length ] && extra=(--run "runs/experiments/init-length-$preset/base")
  "$gcq" experiment "$name" --preset "$preset" "${extra[@]}" >/dev/null
  sed 's/^# /## /; s/^## Ours/### Ours/; s/^## The paper/### The paper/' "runs/experiments/$name-$preset/results.md" >> "$out.tmp"
  echo >> "$out.tmp"
  echo "(report: runs/experiments/$name-$preset/report.html)" >> "$out.tmp"
  echo >> "$out.tmp"
done
mv "$out.tmp" "$out"
echo "wrote $out"
