"""``kltnet_jax.eval.flow.write_report``: the JSON and markdown say what the result dict says."""

import json
import math

from kltnet_jax.eval import flow as fe


def _row(epe_all, corners, median, within, quarter, ms):
    return {
        "epe_all": epe_all,
        "epe_corners": corners,
        "epe_corners_median": median,
        "corners_within_1px": within,
        "epe_quarter": quarter,
        "ms_per_pair": ms,
        "per_pair": [{"epe_all": epe_all, "epe_corners": corners}],
    }


def _result():
    nan = float("nan")
    return {
        "config": {"data": "data/eval", "dis_preset": "fast"},
        "weights": {"source": "checkpoint", "path": "runs/flow", "step": 7, "iterations": 5},
        "grid": 2,
        "machine": {"cpu": "test"},
        "synthetic": {
            "pair_indices": [0, 3],
            "size": [120, 160],
            "pairs": 2,
            "valid_pixels": 100,
            "corners": 3,
            "max_gt_flow": 1.26,
            "mean_gt_flow": 0.456,
            "methods": {
                "kltnet": _row(0.123, 1.5, 0.0, 0.5, 0.0012, 12.34),
                "dis": _row(2.0, nan, nan, nan, 0.25, 3.0),
                "mystery": _row(0.5, 0.5, 0.5, 1.0, 0.5, 1.0),
            },
            "gt_quarter": _row(0.001, 0.02, 0.003, 1.0, 0.0, nan),
        },
    }


def test_write_report_writes_the_dict_as_json_and_markdown(tmp_path):
    result = _result()
    out = tmp_path / "sub" / "flow.json"
    text = fe.write_report(result, out)
    assert out.with_suffix(".md").read_text() == text
    record = json.loads(out.read_text())  # standard JSON: NaN written as null
    assert record["synthetic"]["methods"]["dis"]["epe_corners"] is None
    assert record["synthetic"]["gt_quarter"]["ms_per_pair"] is None
    assert record["synthetic"]["methods"]["kltnet"] == result["synthetic"]["methods"]["kltnet"]
    assert record["weights"] == result["weights"] and record["grid"] == 2
    assert list(record) == list(result)
    # NaN in the dict and null in the file make the same table.
    assert fe.format_markdown(record) == fe.format_markdown(result) == text

    lines = text.splitlines()
    assert lines[0] == (
        "CoarseFlowNet weights: checkpoint step 7 of runs/flow, 5 update iterations; "
        "DIS preset fast. EPE in full-resolution pixels (corners: GFTT on frame 0, valid GT)."
    )
    assert (
        "- held-out synthetic: 2 pair(s) at 160x120, 100 valid px, 3 corners, "
        "GT flow mean 0.46 px (= EPE of zero flow), largest 1.3 px"
    ) in lines
    assert (
        "| data | method | EPE all px | EPE corners | median corners | corners < 1 px | EPE 1/2 grid | ms/pair |"
        in lines
    )
    rows = [ln for ln in lines if ln.startswith("| synthetic |")]
    assert rows == [
        "| synthetic | CoarseFlowNet | 0.12 | 1.50 | 0.00 | 50% | 1.2e-03 | 12.3 |",
        "| synthetic | OpenCV DIS | 2.00 | n/a | n/a | n/a | 0.25 | 3.0 |",
        "| synthetic | mystery | 0.50 | 0.50 | 0.50 | 100% | 0.50 | 1.0 |",
        "| synthetic | GT block means at 1/2 res., upsampled | 1.0e-03 | 0.02 | 3.0e-03 | 100% | 0.00 | n/a |",
    ]
    assert "motorcycle" not in text  # no entry, no line


def test_report_names_exported_weights_and_both_data_sets(tmp_path):
    result = _result()
    result["weights"] = {"source": "export", "path": "w.msgpack", "iterations": 4}
    result["grid"] = 4
    result["motorcycle"] = {**result["synthetic"], "size": [496, 736], "pairs": 1}
    del result["motorcycle"]["pair_indices"]
    text = fe.write_report(result, tmp_path / "r.json")
    assert text.startswith("CoarseFlowNet weights: w.msgpack, 4 update iterations;")
    assert "- Middlebury motorcycle: 1 pair(s) at 736x496," in text
    assert "EPE 1/4 grid" in text and "GT block means at 1/4 res., upsampled" in text
    assert text.count("| synthetic |") == text.count("| motorcycle |") == 4
    assert text.index("| synthetic |") < text.index("| motorcycle |")
    assert math.isnan(result["synthetic"]["gt_quarter"]["ms_per_pair"])  # the input is not modified
