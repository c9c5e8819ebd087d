"""`kltnet probe-refiner`: :func:`kltnet_jax.eval.probe_report.run_probes` on trained weights,
printed as a table and written as JSON (and Markdown beside it)."""

from __future__ import annotations

import json
from typing import Any

from kltnet_jax.eval.probe_report import ProbeConfig, format_report, run_probes

__all__ = ["ProbeConfig", "probe_main"]


def probe_main(cfg: ProbeConfig) -> dict[str, Any]:
    rep = run_probes(cfg)
    text = format_report(rep)
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    cfg.out.write_text(json.dumps(rep, indent=2, default=str))
    cfg.out.with_suffix(".md").write_text(text + "\n")
    print(text)
    print(f"\nwrote {cfg.out} and {cfg.out.with_suffix('.md')}")
    return rep
