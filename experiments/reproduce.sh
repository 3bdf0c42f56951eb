#!/usr/bin/env bash
# Reproduce the paper's figures with the shipped configs and refresh the images
# the README shows (experiments/figures/). Usage:
#   bash experiments/reproduce.sh            # the toy figures 4, 5 and 6 and
#                                            # the Fig. 4 sensitivity map and
#                                            # the plate's head-to-head
#   bash experiments/reproduce.sh fig9       # any subset, by config name (fig9
#                                            # also renders the arm's pictures)
# Finished cells are reused from runs/<name>/; add --force via R3JAX_FORCE=1.
set -euo pipefail
cd "$(dirname "$0")/.."
names=("$@")
[ ${#names[@]} -gt 0 ] || names=(fig4 fig5 fig6 fig4_sensitivity compare_plate)
for name in "${names[@]}"; do
  r3jax run "configs/$name.yaml" --out "runs/$name" ${R3JAX_FORCE:+--force}
  cp "runs/$name"/*.png experiments/figures/
  if [ "$name" = fig9 ]; then
    python3 experiments/render_wam.py --out experiments/figures
    python3 experiments/render_wam.py --out experiments/figures --run runs/fig9
  fi
done
