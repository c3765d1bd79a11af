#!/usr/bin/env bash
# Offline end to end on a CPU machine, no hub needed: install, record scripted LIBERO demonstrations,
# train the MoE smolvla-tiny policy for ~15 minutes, evaluate it in LIBERO, write a short report.
#
#     bash quickstart.sh                      # everything under outputs/quickstart (~25 min on 2 cores + install)
#     OUT=/tmp/qs MINUTES=5 bash quickstart.sh
#
# Each stage resumes: rerunning after an interruption keeps the finished demos, the last training
# checkpoint and the finished evaluation episodes.
set -euo pipefail
cd "$(dirname "$0")"
OUT=${OUT:-outputs/quickstart}
MINUTES=${MINUTES:-15}
export MUJOCO_GL=egl

bash install.sh .venv  # creates .venv if missing
. .venv/bin/activate
mkdir -p "$OUT"

echo "== 1/5 demonstrations: libero_object tasks 0-1, 6 each, fresh placements (not the eval init states)"
python -m sim.demos --suites=libero_object --tasks=0,1 --episodes=6 --workers=2 --out="$OUT/demos"

echo "== 2/5 training: MoE smolvla-tiny, 4 experts top-1, $MINUTES minutes of CPU"
if ls "$OUT"/moe/ckpt*/COMPLETE >/dev/null 2>&1; then  # a complete checkpoint (ckpt, or a save cut short)
    python train.py --resume "$OUT/moe" --max-minutes="$MINUTES"  # a finished run says so and exits 0
else
    python train.py --backbone smolvla-tiny --dataset="$OUT/demos" --num-experts=4 --top-k=1 --steps=4000 \
        --warmup-steps=100 --lr=5e-4 --batch-size=8 --val-fraction=0.2 --val-every=250 --save-every=250 \
        --log-every=50 --max-minutes="$MINUTES" --out-dir="$OUT" --run-name=moe
fi

echo "== 3/5 LIBERO evaluation: the 2 trained tasks x 3 fixed init states"
resume=$([ -f "$OUT/eval/quickstart.jsonl" ] && echo --resume || true)
python eval_libero.py --policy="$OUT/moe/ckpt" --suite=libero_object --tasks=0,1 --trials=3 --workers=2 \
    --video=first --out-dir="$OUT/eval" --name=quickstart $resume

echo "== 4/5 the paper's analyses (expert usage per task, timelines, success)"
python -m analysis.analyze --results="$OUT/eval/quickstart.jsonl" --out-dir="$OUT/report"

echo "== 5/5 experts vs ground-truth skills on held-out demonstrations"
python -m analysis.alignment --policy="$OUT/moe/ckpt" --dataset="$OUT/demos" --val-fraction=0.2 --out="$OUT/report"

{
    echo "# Quickstart report"
    echo
    cat "$OUT/report/summary.md"
    echo
    echo "## Alignment (held-out demonstrations)"
    # the table analysis.alignment prints, as markdown: one row per assignment and group of chunks
    python - "$OUT/report/alignment.json" <<'PY'
import json, sys
report = json.load(open(sys.argv[1]))
def num(r, key, ci=None):
    if key not in r:
        return "-"
    return f"{r[key]:.3f}" + (f" [{r[ci][0]:.3f}, {r[ci][1]:.3f}]" if ci in r else "")
cols = [("AMI", "ami", "ami_ci"), ("NMI", "nmi", None), ("NMI(task)", "nmi_task", None), ("p_shift", "p_shift", None),
        ("p_swap", "p_task_swap", None), ("CMI given time", "cmi", "cmi_ci"), ("p_CMI", "p_cmi", None),
        ("CMI given state", "cmi_state", None), ("p_CMI_state", "p_cmi_state", None)]
for group, rows in report.get("summary", {}).items():
    g = report.get("groups", {}).get(group, {})
    print(f"\n**{group}**: {g.get('episodes', '?')} episodes, {g.get('chunks', '?')} chunks\n")
    print("| assignment | " + " | ".join(c[0] for c in cols) + " |")
    print("|---" * (len(cols) + 1) + "|")
    for name, r in rows.items():
        print(f"| {name} | " + " | ".join(num(r, key, ci) for _, key, ci in cols) + " |")
PY
} > "$OUT/report.md"
echo "report: $OUT/report.md, figures in $OUT/report/"
