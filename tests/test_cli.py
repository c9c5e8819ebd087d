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


# Per section: the keys whose value must be positive, and (row, base row) pairs whose ratio must
# be the quotient of their values.  One test per group, so the pytest-xdist workers share them.
_BENCH_CHECKS = {
    "tracker": (
        [
            ("tracker", "kltnet_ms_per_frame_25"),
            ("tracker", "kltnet_ms_per_frame_50"),
            ("tracker", "opencv_klt_ms_per_frame_50"),
            ("tracker", "first_call_s_cold"),
            ("tracker", "peak_rss_mb"),
            ("tracker", "refiner_ms"),
        ],
        [("kltnet_ms_per_frame_50", "opencv_klt_ms_per_frame_50")],
    ),
    "flow": ([("flow", "tracker_pair_ms")], [("tracker_pair_ms", "pair_ms")]),
    "data_gen": ([("data_gen", "GT flow 320x240")], []),
    "training": (
        [
            ("training", "stage1_pairs_per_s_float32"),
            ("training", "stage2_tracks_per_s_float32"),
            ("training", "stage2_step_memory_MB_float32"),
            ("training", "stage2_fit_ms_per_step_prefetch2"),
        ],
        [("stage2_fit_ms_per_step_prefetch2", "stage2_fit_ms_per_step_prefetch0")],
    ),
    "profile": (
        [("profile", "tracker_device_step"), ("profile", "stage2_loss_forward_backward")],
        [("tracker_device_step", "tracker_step_total")],
    ),
}


@pytest.mark.parametrize("sections", [("tracker",), ("flow", "data_gen"), ("training",), ("profile",)], ids="+".join)
def test_bench_other_sections_quick(sections, tmp_path, capsys):
    """Every section besides triangulation (above) runs at its quick size; the sections of one
    call go into one table and one JSON file, whose rows name the device and whose ratios compare
    rows of the same run."""
    out = tmp_path / "bench.json"
    main(["bench", *sections, "--quick", "--out", str(out)])
    payload = json.loads(out.read_text())
    rows = {(r["section"], r["name"]): r for r in payload["rows"]}
    assert {r["section"] for r in payload["rows"]} == set(sections)
    assert all(r["device"] and r["backend"] == payload["info"]["backend"] for r in payload["rows"])
    for section in sections:
        keys, ratios = _BENCH_CHECKS[section]
        for key in keys:
            assert rows[key]["value"] > 0, key
        for name, base in ratios:
            r = rows[(section, name)]
            assert r["ratio_to"] == base
            assert r["ratio"] == pytest.approx(r["value"] / rows[(section, base)]["value"]), name
    if "tracker" in sections:
        # A second fresh process loads every program of the first call from the cache the first filled.
        assert rows[("tracker", "first_call_compiled_warm")]["value"] == 0
    text = capsys.readouterr().out
    for section in sections:
        assert _BENCH_CHECKS[section][0][0][1] in text, section


@pytest.mark.parametrize(
    "argv, names",
    [
        (["track", "{tmp}/no/such/dir", "--out", "{tmp}/o"], "does not exist"),
        (["vio", "{tmp}/no/such/seq", "--out", "{tmp}/o"], "not a EuRoC sequence"),
        (["probe-refiner", "--refiner", "{tmp}/missing.msgpack", "--out", "{tmp}/p.json"], "missing.msgpack"),
        (["eval-flow", "--data", "{tmp}/no/data", "--out", "{tmp}/e.json"], "no/data"),
        (["train-flow", "--data", "{tmp}/no/data", "--workdir", "{tmp}/w"], "no/data"),
        (["train-refiner", "--data", "{tmp}/no/data", "--workdir", "{tmp}/w"], "no/data"),
        (["demo", "--frames", "3", "--out", "{tmp}/d"], "--frames"),
    ],
)
def test_commands_turn_bad_input_into_one_line(tmp_path, capsys, argv, names):
    """Each subcommand's anticipated errors end in one line naming the problem and exit code != 0
    (no traceback); the line starts with the command's name.  In this process: ``main`` raises
    ``SystemExit`` with that line, which Python prints to stderr with exit code 1 (the test below
    checks that through a real ``kltnet`` process once)."""
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    line = exc.value.code
    assert isinstance(line, str) and "\n" not in line, line
    assert line.startswith(f"kltnet {argv[0]}") and names in line, line
    assert "Traceback" not in capsys.readouterr().err


def test_bad_input_in_a_real_process_is_one_line_and_exit_code_1(tmp_path):
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-m", "kltnet_jax.cli", "track", str(tmp_path / "no/such/dir"), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 1
    assert "Traceback" not in r.stderr, r.stderr[-2000:]
    last = r.stderr.strip().splitlines()
    assert len(last) == 1 and last[0].startswith("kltnet track") and "does not exist" in last[0], r.stderr[-2000:]
