"""The nine-sequence table: ATE SE(3) (keyframes, mean of 3 IMU seeds) of the R2 campaign's rows
beside the R6 campaign's and KLT's from ../vio_nine_sequences_2026-12-17/vio_ablation.json."""

import json
import statistics
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE.parent
NINE = json.loads((RESULTS / "vio_nine_sequences_2026-12-17" / "vio_ablation.json").read_text())
R2_SEQ0 = RESULTS / "campaign_r2_mix_8000_2026-12-18" / "vio"
ROWS = ("KLT", "R2mix-lk", "R6mix-lk", "R2mix-lkH", "R6mix-lkH")
KEY = "keyframes/ate_se3_rmse_m"


def _r2(seq: str, row: str) -> dict:
    p = (R2_SEQ0 / seq / row) if "_0000" not in seq else (HERE / seq.replace("3_0000", "3_seq_0000") / row)
    return json.loads((p / "metrics.json").read_text())


def ate_cm(seq: str, row: str) -> float:
    m = _r2(seq, row) if row.startswith("R2") else NINE[seq][row]
    return 100 * m["stats"][KEY]["mean"]


seqs = list(NINE)
table = {s: {r: ate_cm(s, r) for r in ROWS} for s in seqs}
print("| sequence | " + " | ".join(ROWS) + " |")
print("|---|" + "---:|" * len(ROWS))
for s in seqs:
    best = min(table[s].values())
    print(f"| {s} | " + " | ".join(f"**{v:.2f}**" if v == best else f"{v:.2f}" for v in table[s].values()) + " |")
print()
print("| row | mean cm | median cm | worst cm | mean on vio / vio_fast / vio_lowtex (3 each) |")
print("|---|---:|---:|---:|---|")
for r in ROWS:
    v = [table[s][r] for s in seqs]
    by = [
        statistics.mean(table[s][r] for s in seqs if s.split("3_")[0] == p) for p in ("vio", "vio_fast", "vio_lowtex")
    ]
    print(
        f"| {r} | {statistics.mean(v):.2f} | {statistics.median(v):.2f} | {max(v):.2f} | "
        + " / ".join(f"{x:.2f}" for x in by)
        + " |"
    )
print()
for a, b in (("R6mix-lk", "R2mix-lk"), ("R6mix-lkH", "R2mix-lkH")):
    wins = sum(table[s][a] < table[s][b] for s in seqs)
    print(f"- {a} below {b} on {wins} of {len(seqs)} sequences")
