#!/usr/bin/env bash
# Before/after of the honest-validation change on synthetic walks (README: "Validation"):
# `stepp demo` per scene seed with the old protocol (random row split, mean+3std
# calibration) and the new one (time split, p95 calibration), same backbone and size,
# then one table of the summaries.
#   scripts/compare_validation.sh [OUT_DIR] [SEEDS...]   (default: 1 2 3)
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-validation-check}"
shift || true
seeds=("${@:-1 2 3}")
seeds=(${seeds[*]})
cargo build --release -q
for seed in "${seeds[@]}"; do
  target/release/stepp demo --seeded-weights --seed "$seed" --split rows --calibration mean+3std \
    --out "$out/before-$seed" > "$out-before-$seed.log" 2>&1 || { cat "$out-before-$seed.log"; exit 1; }
  target/release/stepp demo --seeded-weights --seed "$seed" \
    --out "$out/after-$seed" > "$out-after-$seed.log" 2>&1 || { cat "$out-after-$seed.log"; exit 1; }
done
python3 - "$out" "${seeds[@]}" <<'PY'
import json, sys
out, seeds = sys.argv[1], sys.argv[2:]
print("| seed | protocol | val rows | best val loss | train loss there | acc @0.35 | IoU @0.35 | best acc (thr) | trail traversable | box / post / tree / water traversable |")
print("|---|---|---|---|---|---|---|---|---|---|")
for seed in seeds:
    for tag, name in [("before", "row split, mean+3std"), ("after", "time split, p95")]:
        s = json.load(open(f"{out}/{tag}-{seed}/summary.json"))
        c = s["classes"]
        t = lambda k: f"{100*c[k]['traversable_at_fixed']:.0f}%" if k in c else "-"
        print(f"| {seed} | {name} | {s['val_rows']} | {s['best_val_loss']:.4f} | {s['train_loss_at_best']:.4f} | "
              f"{s['fixed']['accuracy']:.3f} | {s['fixed']['iou']:.3f} | {s['best']['accuracy']:.3f} ({s['best']['threshold']:.2f}) | "
              f"{t('trail')} | {t('box')} / {t('post')} / {t('tree')} / {t('water')} |")
PY
