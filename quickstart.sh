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
    python -c "import json,sys; a=json.load(open(sys.argv[1])); print(json.dumps(a.get('summary', a), indent=1)[:3000])" \
        "$OUT/report/alignment.json"
} > "$OUT/report.md"
echo "report: $OUT/report.md, figures in $OUT/report/"
