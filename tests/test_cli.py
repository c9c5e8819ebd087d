import json

import pytest

from kltnet_jax.cli import main


def test_bench_triangulation_quick_writes_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    main(["bench", "triangulation", "--quick", "--out", str(out)])
    payload = json.loads(out.read_text())
    rows = {r["name"]: r for r in payload["rows"] if r["section"] == "triangulation"}
    for name in ("forward.hand_loop", "forward_grad.hand_loop", "forward.optx[qr]", "forward_grad.optx[qr]"):
        assert rows[name]["unit"] == "tracks/s" and rows[name]["value"] > 0, name
    ratio = rows["forward_grad.optx[qr]"]
    assert ratio["ratio_to"] == "forward_grad.hand_loop" and ratio["ratio"] > 0
    assert rows["abs_diff_optx_vs_hand_loop.p50"]["value"] < 1e-4
    assert "forward_grad.optx[qr]" in capsys.readouterr().out


def test_bench_unknown_section_exits(tmp_path):
    with pytest.raises(SystemExit):
        main(["bench", "nope", "--out", str(tmp_path / "b.json")])
